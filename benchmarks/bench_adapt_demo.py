"""``scenes-hloc demo`` over several seeds: does the adapted row beat the base and the BatchNorm-only control on each?

    python benchmarks/bench_adapt_demo.py [--seeds 3] [--first-seed 11] [--split test|val]
                                          [--output outputs/bench_adapt_demo] [--domain NAME] [--steps N] [--images N]
                                          [--eval-pairs N] [--lr LR] [--long-side PX] [--crop PX]
                                          [--positive-min-conf C] [--train-only all|PREFIX ...] [--report]
                                          [--last]

Seed i is the first seed + i (the demo's 11, 12, 13): each renders its own place (room, trajectories, sensor noise) and
adapts to it; every run is ``adapt_demo.main(OUTPUT/<settings>_seed-S, overrides)``, i.e. ``scenes-hloc demo
--seed S --output ...`` (without pictures and SfM unless --report). Choose settings with ``--split val`` (the
third trajectory); ``--split test`` is the check docs/demo.md reports. Both splits of one seed share its folder
and its adaptation (the split only picks the scored pairs), so an interrupted run resumes and the test check
after a validation sweep only scores. ``--last`` also scores each run's last fine-tuned checkpoint beside the rows,
whatever the guard kept: whether a refused student was worse, or the guard misjudged it.
"""
import argparse
from pathlib import Path

from bench_adapt import spread
from scenes_hloc.io.pairs import parse_pairs
from scenes_hloc.pipelines import adapt_demo


def label(overrides):
    train = overrides.get("adapt", {}).get("train", {})
    flat = {**{k: v for k, v in train.items() if k != "eval_every"},
            **{k: v for k, v in overrides.items() if k not in ("adapt", "split", "report", "seed")}}
    flat = {k: "all" if k == "train_only" and v is None else v for k, v in flat.items()}
    return "_".join(f"{k}-{'+'.join(v) if isinstance(v, list) else v}" for k, v in sorted(flat.items())) or "defaults"


def last_step(folder, settings):
    """The pose summary of a demo run's last fine-tuned checkpoint, whatever the guard kept, scored on the run's pairs
    as the demo scores its rows (``match_dense`` at its matching size; cached in the split's ``rows/last``)."""
    split, conf_name = settings["split"], settings["adapt"]["base"]["conf"]
    pairs = folder / f"pairs-{split}.txt"
    names = sorted({name for pair in parse_pairs(pairs) for name in pair})
    with adapt_demo.run_size(conf_name, settings["match_long_side"]):
        return adapt_demo.score_row("last", conf_name, folder / "adapt" / "runs" / "adapted" / "model.pt",
                                    folder / "data" / "place", pairs, names, folder / split, report=False)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--first-seed", type=int, default=adapt_demo.conf["seed"])
    parser.add_argument("--split", choices=["test", "val"], default="test")
    parser.add_argument("--output", type=Path, default=Path("outputs/bench_adapt_demo"))
    parser.add_argument("--domain", help="the place's domain config in configs/ (default: the demo's hall)")
    parser.add_argument("--steps", type=int, help="fine-tuning steps (and the control's)")
    parser.add_argument("--images", type=int, help="images of the user's folder")
    parser.add_argument("--eval-pairs", type=int, help="posed pairs scored")
    parser.add_argument("--lr", type=float, help="fine-tuning learning rate (default: the base architecture's)")
    parser.add_argument("--long-side", type=int, help="training input long side")
    parser.add_argument("--crop", type=int, help="train on windows of PX x PX of the images at --long-side")
    parser.add_argument("--positive-min-conf", type=float,
                        help="coarse rows below this best on-line confidence get no positive (default 0: every row)")
    parser.add_argument("--train-only", nargs="+", metavar="PREFIX",
                        help="parameter-name prefixes that train, or 'all' (default: the base architecture's)")
    parser.add_argument("--report", action="store_true", help="also pictures and SfM")
    parser.add_argument("--last", action="store_true",
                        help="also score the last fine-tuned checkpoint, whatever the guard kept (a 'last' column)")
    args = parser.parse_args()
    overrides = {"split": args.split, "report": args.report,
                 **{k: getattr(args, k) for k in ("domain", "images", "eval_pairs") if getattr(args, k) is not None}}
    train = {k: getattr(args, k) for k in ("lr", "long_side", "crop", "positive_min_conf")
             if getattr(args, k) is not None}
    if args.steps is not None:
        train.update(steps=args.steps, eval_every=max(1, args.steps // 2))
    if args.train_only is not None:
        train["train_only"] = None if args.train_only == ["all"] else args.train_only
    if train:
        overrides["adapt"] = {"train": train}
    runs = []
    for index in range(args.seeds):
        seed = args.first_seed + index
        folder = args.output / f"{label(overrides)}_seed-{seed}"
        runs.append(adapt_demo.main(folder, {**overrides, "seed": seed}))
        if args.last:
            runs[-1]["rows"]["last"] = last_step(folder, runs[-1]["conf"])

    keys = adapt_demo.GAIN_KEYS
    print(f"\nscenes-hloc demo over seeds, {args.split} split, {overrides}")
    shown = adapt_demo.ROWS + (("last",) if args.last else ())
    print("| seed | guard kept | " + " | ".join(f"{row} AUC@10" for row in shown)
          + " | adapted − base | adapted − bn_only | above both | minutes |")
    print("|---|---|" + "---|" * (len(shown) + 4))
    for run in runs:
        rows, gains = run["rows"], run["gains"]
        above = gains["base"]["auc@10"] > 0 and gains["bn_only"]["auc@10"] > 0
        print(f"| {run['conf']['seed']} | {run['selected']} (step {run['best_step']}) | "
              + " | ".join(f"{rows[row]['auc@10']:.1f}" for row in shown)
              + f" | {gains['base']['auc@10']:+.1f} | {gains['bn_only']['auc@10']:+.1f} | {'yes' if above else 'NO'}"
              f" | {run['minutes']:.1f} |")
    print("\nmean ± std over the seeds (AUC@5 / AUC@10 / AUC@20 / P):")
    for row in shown:
        print(f"- {row}: " + " / ".join(spread([run["rows"][row][k] for run in runs]) for k in keys))
    for reference in ("base", "bn_only"):
        print(f"- adapted − {reference}: " + " / ".join(spread([run["gains"][reference][k] for run in runs])
                                                        for k in keys))
    passed = all(run["gains"]["base"]["auc@10"] > 0 and run["gains"]["bn_only"]["auc@10"] > 0 for run in runs)
    print(f"\nadapted above the base and above bn_only (AUC@10) on every seed: {'yes' if passed else 'NO'}")


if __name__ == "__main__":
    main()
