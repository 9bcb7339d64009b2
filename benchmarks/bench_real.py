"""Every shipped conf and the peers on the posed collections the package assembles from packaged data.

    python benchmarks/bench_real.py [--opencv-data DIR] [--visp-data DIR] [--multiview DIR]
                                    [--output outputs/bench_real] [--confs CONF ...] [--weights CONF=PATH ...]
                                    [--device cpu] [--threads N]

Collections (built once into --output and reused; each module says where its photographs come from):
``opencv_stereo`` (``scenes_hloc/data/stereo_rig.py``): 13 photographed pairs of a calibrated stereo rig,
OpenCV's sample data (Apache-2.0 / BSD-3-Clause; Debian package ``opencv-doc``, folder examples/data), given as
``--opencv-data``. ``visp_castle`` (``scenes_hloc/data/posed_sequence.py``): 40 **rendered** images of a textureless
castle model with their poses, ViSP's ``mbt-depth/Castle-simu`` (GPL-2; Debian package ``visp-images-data``, folder
ViSP-images), given as ``--visp-data``: a domain none of the package's models saw, not photographs. Both are test
collections: no training and no choice of a setting uses them. ``--multiview`` adds the validation scenes (licence
class b) of a pack of real multi-view photographs (``scenes_hloc/data/real_multiview.py``; poses by SIFT SfM, the
sources' ground truth where they ship one), read in place, in a table of their own with its own mean: the
collections that settings are chosen on.
A ``--confs`` entry ``CONF@R`` is the conf matching at a long side of R (its ``preprocessing.resize_max``), and
``CONF@R:U`` also upsamples images whose long side is below U to U (``model.min_long_side``): the sizes a conf's
own are chosen from, each a row of its own. An entry of the package's own matchers may end in ``,KEY=VALUE``
model-conf settings (YAML values), as ``scenes,match_threshold=0.1``: a setting of the shipped network measured
beside it. Any entry may hold ``,grey``: the photographs read in grey (as a grey camera's), which every conf takes.
Scores come from ``scenes_hloc.evaluate.main`` (essential-matrix RANSAC at 0.5 px, AUC of the pose error,
precision at 5e-4 in normalised coordinates); a conf's scores on a collection are kept in
``--output/COLLECTION/scores/CONF.json`` and read back on a rerun with the same ``--weights`` on the same install
(library versions). Prints one table and writes ``results.md``, ``results.json`` and ``results.png`` (AUC@10).
"""
import argparse
import copy
import json
import re
import statistics
from pathlib import Path

import yaml

from bench_matchers import add_matcher_arguments, build_error, cached_summary, made_with, matcher_setup, run
from scenes_hloc.data import posed_sequence, real_multiview, stereo_rig
from scenes_hloc.data.prepare import recorded_libraries
from scenes_hloc.io import atomic_write
from scenes_hloc.io.pairs import parse_pairs
from scenes_hloc.models import ARCHITECTURES, architecture, confs
from scenes_hloc.viz import plot_bars

GREY = "grey"  # the --confs setting of reading the images in grey
DEFAULT_CONFS = ["sift", "scenes", "scenes_real", "scenes_photo", "scenes_base", "scenes_synth_drone", "xfeat",
                 "xfeat+lighterglue", "disk+lightglue", "aliked+lightglue"]


def collection(folder, images=None, model=None, pairs=None, scores=None):
    """{"images", "model", "pairs", "scores"} of a posed collection: the common layout under ``folder`` unless given."""
    folder = Path(folder)
    return {"folder": folder, "images": images or folder / "images", "model": model or folder / "sparse",
            "pairs": pairs or folder / "pairs.txt", "scores": scores or folder / "scores"}


def sized_conf(entry):
    """(registry name, conf) of a ``--confs`` entry: ``CONF``, ``CONF@R`` or ``CONF@R:U`` (R, U: long sides in px),
    then ``,grey`` (the images read in grey) and any ``,KEY=VALUE`` model-conf settings (see the module's doc)."""
    head, *settings = entry.split(",")
    name, _, size = head.partition("@")
    conf = copy.deepcopy(confs[name]) if name in confs else None
    if conf is None or (size and not re.fullmatch(r"\d+(:\d+)?", size)):
        raise SystemExit(f"--confs takes CONF, CONF@R or CONF@R:U (R, U: long sides in px) with CONF a registry conf "
                         f"(scenes-hloc matchers), then any ,KEY=VALUE model settings; got '{entry}'")
    if size:
        resize_max, _, min_long_side = size.partition(":")
        conf["preprocessing"]["resize_max"] = int(resize_max)
        if min_long_side:
            conf["model"]["min_long_side"] = int(min_long_side)
    if GREY in settings:
        settings.remove(GREY)
        conf["preprocessing"]["grayscale"] = True
    if settings and conf["model"]["name"] not in ARCHITECTURES:
        raise SystemExit(f"--confs '{entry}': ,KEY=VALUE settings apply to the package's own matchers only")
    keys = set(architecture(conf["model"]["name"]).Matcher.default_conf) if settings else set()
    for setting in settings:
        key, sep, value = setting.partition("=")
        if not sep or key not in keys:
            raise SystemExit(f"--confs '{entry}': '{setting}' is not KEY=VALUE with KEY one of {name}'s model conf "
                             f"keys ({', '.join(sorted(keys))})")
        conf["model"][key] = yaml.safe_load(value)
    return name, conf


def score(posed, entry, conf, weights, args):
    """evaluate's summary of ``conf`` (the ``--confs`` entry ``entry``) on a ``collection`` (cached), with time per
    pair."""
    def measure():
        results, seconds = run(conf, posed["images"], posed["model"], posed["pairs"], weights, args.device)
        return {**{key: results[key] for key in ("auc@5", "auc@10", "auc@20", "precision", "n_pairs")},
                "matches": statistics.mean(row["n_matches"] for row in results["pairs"]), "seconds_per_pair": seconds}
    # the conf as well as the weights: a conf's long side changes its scores as much as its weights do
    return cached_summary(posed["scores"] / f"{entry}.json", weights, measure, conf=conf)


def table_lines(title, collections, table, note):
    """A markdown table of every conf's scores on ``collections`` ({name: collection}), with their mean AUC@10, under
    a title line and a ``note`` line."""
    counts = ", ".join(f"{c} ({len(parse_pairs(p['pairs']))} pairs)" for c, p in collections.items())
    header = "| conf | " + " | ".join(f"{c} AUC@5 / 10 / 20, P" for c in collections) + " | mean AUC@10 |"
    lines = [f"{title}: {counts}", note, "", header,
             "|---" * (len(collections) + 2) + "|"]
    for name, rows in table.items():
        rows = [rows[c] for c in collections]
        cells = [f"{r['auc@5']:.1f} / **{r['auc@10']:.1f}** / {r['auc@20']:.1f}, {r['precision']:.1f}" for r in rows]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {statistics.mean(r['auc@10'] for r in rows):.1f} |")
    return lines + [""]


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--opencv-data", type=Path, help="OpenCV's samples/data folder (left01.jpg, ...)")
    parser.add_argument("--visp-data", type=Path,
                        help="ViSP's images data folder (ViSP-images, with mbt-depth/Castle-simu)")
    parser.add_argument("--multiview", type=Path,
                        help="the real multi-view pack (one folder per scene): its validation scenes, in place")
    parser.add_argument("--output", type=Path, default=Path("outputs/bench_real"))
    parser.add_argument("--confs", nargs="+", default=DEFAULT_CONFS)
    add_matcher_arguments(parser)
    args = parser.parse_args()
    if args.opencv_data is None and args.visp_data is None and args.multiview is None:
        parser.error("give at least one collection's source: --opencv-data, --visp-data and/or --multiview")
    entries = {entry: sized_conf(entry) for entry in args.confs}
    weights = matcher_setup(args, sorted({name for name, _ in entries.values()}))
    test, validation = {}, {}
    if args.opencv_data is not None:
        test["opencv_stereo"] = collection(stereo_rig.main(args.opencv_data, args.output / "opencv_stereo",
                                                           "opencv_stereo"))
    if args.visp_data is not None:
        test["visp_castle"] = collection(posed_sequence.main(args.visp_data / "mbt-depth" / "Castle-simu",
                                                             args.output / "visp_castle", "visp_castle"))
    if args.multiview is not None:
        for scene in real_multiview.scenes(args.multiview, licence_class="b"):
            validation[scene["name"]] = collection(args.multiview / scene["name"], scene["images"], scene["model"],
                                                   scene["pairs"], args.output / "multiview" / scene["name"] / "scores")
    collections = {**validation, **test}

    table, skipped = {}, []
    for entry, (name, conf) in entries.items():
        reason = build_error(conf, weights.get(name), args.device)
        if reason is not None:
            skipped.append(f"skipped {entry}: {reason}")
            continue
        # the cache keys on the file the conf runs with: the registry's default may point at another file later
        resolved = weights.get(name) or conf["model"].get("weights")
        table[entry] = {c: score(posed, entry, conf, resolved, args) for c, posed in collections.items()}

    lines = []
    if validation:
        lines += table_lines("Validation scenes (real photographs, licence class b)", validation, table,
                             f"Photographs and poses read in place from {args.multiview.name}/")
    if test:
        lines += table_lines("Test collections", test, table, made_with({c: p["folder"] for c, p in test.items()}))
    text = "\n".join(lines + skipped) + "\n"
    print("\n" + text)
    args.output.mkdir(parents=True, exist_ok=True)
    with atomic_write(args.output / "results.md") as tmp:
        tmp.write_text(text)
    with atomic_write(args.output / "results.json") as tmp:
        tmp.write_text(json.dumps({"collections": {c: str(p["folder"]) for c, p in collections.items()},
                                   "validation": list(validation), "test": list(test),
                                   "made_with": {c: recorded_libraries(p["folder"]) for c, p in collections.items()},
                                   "scores": table}, indent=2))
    plot_bars(args.output / "results.png", {name: {c: r["auc@10"] for c, r in rows.items()}
                                            for name, rows in table.items()},
              title="relative-pose AUC@10 on posed collections (benchmarks/bench_real.py)")


if __name__ == "__main__":
    main()
