"""Does ``adapt``'s guard keep the better model? Its choices under each reference F, checked against ground truth.

    python benchmarks/bench_guard.py --model SPARSE RUN [RUN ...] [--references teacher sift ...]
                                     [--max-pairs N] [--long-side PX] [--output outputs/bench_guard]

RUN is an ``adapt`` output folder of images that the COLMAP model SPARSE poses (the folders of
``benchmarks/bench_adapt.py --split val``, with its ``drone_seed-S_x2/sparse``, or ``drone_bare_seed-S_x2/sparse``
with ``--domain synth_drone_bare``; a demo run's ``OUTPUT/adapt`` with ``OUTPUT/data/place/sparse`` and
``--long-side 640``). The guard scores a candidate's matches against a reference F
(``evaluate.agreement_row``, inliers within ``guard.threshold`` px) over the first ``guard.max_pairs`` held-out
pairs that the reference supervises (``--max-pairs``: another number, 0 all of them), and keeps a fine-tuned
checkpoint only where it beats the base. Each RUN's base, its last checkpoint (``runs/adapted/last.pt``) and its
BatchNorm-only control match every held-out pair once; those matches are scored against the F of every reference:

- ``teacher``: the run's own held-out F (``supervision-holdout.h5``: RANSAC on the teacher's matches, the base
  itself by default, so the base agrees with them from the start);
- a registry matcher (``sift``, ``aliked+lightglue``, ...): RANSAC on its matches with the run's bootstrap
  settings, a reference that neither candidate made;
- ``ground-truth``: F from SPARSE's poses (what the guard would do if it knew).

Three scores (``guard.score``) are compared: ``inliers`` (the guard's first score), ``median_error_px`` and
``fit_uncertainty_px`` (the median error over the root of the inlier count).
The verdict is the relative-pose AUC@10 of the candidates over all held-out pairs against SPARSE's poses
(``evaluate.evaluate_matches``, as ``scenes-hloc evaluate``). A decision (the last checkpoint, the guard's own choice
``best.pt`` where it is neither the base nor the last, or the BatchNorm-only control ``runs/bn_only/model.pt`` of
``--bn-only``, against the base) is right where the score keeps the candidate with the higher AUC@10. Matches and
reference F are cached, and per-run JSON written, in --output under the run folder's name; a run of the same name
from another place (the bare hall's folders are named as the hall's) is refused there.
"""
import argparse
import json
from pathlib import Path

import numpy as np

from scenes_hloc import evaluate
from scenes_hloc.io import atomic_write
from scenes_hloc.io.colmap import posed_images, read_model
from scenes_hloc.io.pairs import parse_pairs
from scenes_hloc.io.supervision import read_supervision
from scenes_hloc.models.checkpoint import read_checkpoint
from scenes_hloc.pipelines import adapt, adapt_demo
from scenes_hloc.training import bootstrap

SCORES = ("inliers", "median_error_px", "fit_uncertainty_px")  # the guard's candidate scores


def claim_cache(output, run):
    """Record which run folder the caches named ``run.name`` in ``output`` belong to; refuse another of that name."""
    record = output / f"{run.name}_run.txt"
    source = str(run.resolve())
    if not record.exists():
        with atomic_write(record) as tmp:
            tmp.write_text(source)
    elif record.read_text() != source:
        raise ValueError(f"{output} holds the cached matches and F of {record.read_text()}, not of {source}, which "
                         "has the same folder name; give another --output.")


def held_out_matches(conf, weights, image_dir, pairs, cache):
    """``evaluate.match_pairs`` of a candidate on the pairs, as the guard's agreement matches them, kept in the npz
    ``cache`` for reruns (one set of matches is scored against every reference)."""
    if cache.exists():
        stored = np.load(cache)
        return {pair: (stored[f"{i}/0"], stored[f"{i}/1"]) for i, pair in enumerate(pairs)}
    matches = evaluate.match_pairs(image_dir, pairs, conf, weights, desc=Path(weights).name)
    with atomic_write(cache) as tmp:
        with open(tmp, "wb") as handle:
            np.savez(handle, **{f"{i}/{k}": matches[pair][k] for i, pair in enumerate(pairs) for k in (0, 1)})
    return matches


def reference_fundamentals(reference, run, recorded, model, output, scale):
    """{pair: F} of one reference over the held-out pairs it supervises."""
    if reference == "teacher":
        return read_supervision(run / "supervision-holdout.h5")
    path = output / f"{run.name}_supervision-{reference}.h5"
    if reference == "ground-truth":
        return read_supervision(adapt.pose_supervision(model, run / "pairs-holdout.txt", path))
    conf = recorded["conf"]
    teacher = {"conf": reference, "weights": None, "long_side": conf["teacher"]["long_side"]}
    settings = dict(conf["bootstrap"], ransac_threshold=conf["bootstrap"]["ransac_threshold"] * scale)
    bootstrap.main(settings, bootstrap.teacher_matcher(teacher), recorded["inputs"]["images"],
                   run / "pairs-holdout.txt", path)
    return read_supervision(path)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--model", type=Path, required=True, help="COLMAP model posing the runs' images")
    parser.add_argument("--references", nargs="+", default=["teacher", "sift", "ground-truth"])
    parser.add_argument("--max-pairs", type=int, help="held-out pairs scored (default: the run's guard.max_pairs; "
                        "0: every supervised one)")
    parser.add_argument("--output", type=Path, default=Path("outputs/bench_guard"))
    parser.add_argument("--long-side", type=int, help="the candidates match at this long side (the demo's runs: "
                        "640, its matching size; default: the base conf's run size)")
    args = parser.parse_args()
    args.output.mkdir(parents=True, exist_ok=True)
    images = posed_images(read_model(args.model), args.model)

    verdicts = ["| run | held-out pairs | base | bn_only | last | best (step) |", "|---|---|---|---|---|---|"]
    decisions = ["| run | challenger (AUC@10 − base's) | reference (scored of supervised pairs) | score | base | challenger "
                 "| keeps | right |", "|---|---|---|---|---|---|---|---|"]
    tally = {}  # (challenger kind, reference, score) -> [whether each decision kept the one of the higher AUC@10]
    for run in args.runs:
        claim_cache(args.output, run)
        recorded = json.loads((run / "adapt-config.json").read_text())
        conf, image_dir = recorded["conf"], recorded["inputs"]["images"]
        _, long_side = adapt.list_collection(image_dir)
        scale = long_side / adapt.REFERENCE_LONG_SIDE
        threshold = conf["guard"]["threshold"] * scale
        pairs = parse_pairs(run / "pairs-holdout.txt")
        max_pairs = conf["guard"]["max_pairs"] if args.max_pairs is None else args.max_pairs
        adapted = run / "runs" / "adapted"
        candidates = {"base": conf["base"]["weights"], "bn_only": run / "runs" / "bn_only" / "model.pt",
                      "last": adapted / "last.pt"}
        steps = {row: read_checkpoint(adapted / f"{row}.pt")[1]["meta"]["step"] for row in ("best", "last")}
        if steps["best"] not in (0, steps["last"]):  # the guard kept an intermediate checkpoint
            candidates["best"] = adapted / "best.pt"
        candidates = {row: str(weights) for row, weights in candidates.items() if Path(weights).exists()}
        with adapt_demo.run_size(conf["base"]["conf"], args.long_side):
            matches = {row: held_out_matches(conf["base"]["conf"], weights, image_dir, pairs,
                                             args.output / f"{run.name}_matches-{row}.npz")
                       for row, weights in candidates.items()}
        pose = {row: evaluate.summarize([evaluate.evaluate_matches(*matches[row][pair], images[pair[0]],
                                                                   images[pair[1]]) for pair in pairs])
                for row in candidates}
        verdicts.append(f"| {run.name} | {len(pairs)} | "
                        + " | ".join(f"{pose[row]['auc@10']:.1f}" if row in pose else "–"
                                     for row in ("base", "bn_only", "last"))
                        + (f" | {pose['best']['auc@10']:.1f} ({steps['best']}) |" if "best" in pose else " | – |"))
        result = {"threshold_px": threshold, "pose": pose, "references": {}}
        for reference in args.references:
            fundamentals = reference_fundamentals(reference, run, recorded, args.model, args.output, scale)
            supervised = [pair for pair in pairs if pair in fundamentals]
            scored = sorted(supervised)[:max_pairs or None]
            rows = {row: [evaluate.agreement_row(*matches[row][pair], fundamentals[pair], threshold,
                                                 conf["bootstrap"]["min_inliers"]) for pair in scored]
                    for row in candidates}
            summaries = {row: evaluate.summarize_agreement(rows[row]) for row in candidates}
            result["references"][reference] = {"supervised": len(supervised), "scored": scored,
                                               "summaries": summaries, "rows": rows}
            if not scored:  # a peer can give no F at all on a textureless collection
                decisions.append(f"| {run.name} | – | {reference} (0 of {len(pairs)}: supervises none) "
                                 "| – | – | – | – | – |")
                continue
            for challenger in (row for row in ("last", "best", "bn_only") if row in candidates):
                gap = pose[challenger]["auc@10"] - pose["base"]["auc@10"]
                right = challenger if gap > 0 else "base"
                kind = "bn_only (--bn-only)" if challenger == "bn_only" else "fine-tuned (the default path)"
                for score in SCORES:
                    values = [summaries[row][score] for row in ("base", challenger)]
                    keeps = challenger if evaluate.better(score, values[1], values[0]) else "base"
                    tally.setdefault((kind, reference, score), []).append(keeps == right)
                    decisions.append(f"| {run.name} | {challenger} ({gap:+.1f}) | {reference} ({len(scored)} of "
                                     f"{len(supervised)}) "
                                     f"| {score} | {values[0]:.4g} | {values[1]:.4g} | {keeps} | "
                                     f"{'yes' if keeps == right else 'no'} |")
        suffix = "" if args.max_pairs is None else f"_pairs-{args.max_pairs or 'all'}"
        with atomic_write(args.output / f"{run.name}{suffix}.json") as tmp:
            tmp.write_text(json.dumps(result, indent=1, default=str))
    print("Relative-pose AUC@10 over the held-out pairs (the verdict)\n\n" + "\n".join(verdicts))
    print("\nThe guard's decisions (each challenger against the base)\n\n" + "\n".join(decisions))
    print("\n| challenger | reference | score | right decisions |\n|---|---|---|---|")
    for (kind, reference, score), right in sorted(tally.items()):
        print(f"| {kind} | {reference} | {score} | {sum(right)} of {len(right)} |")


if __name__ == "__main__":
    main()
