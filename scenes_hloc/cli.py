"""``scenes-hloc <command>``: argument parsing only; every command calls one ``main``."""
import argparse
import sys
from pathlib import Path


def _evaluate(args):
    from . import evaluate
    results = evaluate.main(args.images, args.model, args.pairs, features=args.features, matches=args.matches,
                            conf=args.conf, weights=args.weights, output=args.out, epi_threshold=args.epi_threshold,
                            ransac_threshold=args.ransac_threshold, device=args.device)
    print(evaluate.format_table(results, title=f"relative pose: {args.conf or args.matches}"))


def _synth(args):
    from .data import synthetic
    output = synthetic.main(args.config, args.output, num_images=args.num_images, seed=args.seed)
    print(f"Wrote the synthetic collection to {output}")


def _finetune(args):
    from .training import trainer
    final = trainer.main(args.config, resume=args.resume, device=args.device)
    print(f"Fine-tuned weights: {final}")


def _bootstrap(args):
    from .training import bootstrap
    conf = {**bootstrap.confs["paper"], **{k: v for k, v in (("ransac_threshold", args.ransac_threshold),
                                                                ("min_matches", args.min_matches),
                                                                ("min_inliers", args.min_inliers)) if v is not None}}
    output = bootstrap.main(conf, args.conf, args.images, args.pairs, args.output, weights=args.weights,
                            device=args.device)
    print(f"Supervision written to {output}")


def build_parser():
    from .models import confs
    parser = argparse.ArgumentParser(
        prog="scenes-hloc", description="SCENES: epipolar fine-tuning of detector-free matchers, as an hloc plugin.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="command")

    evaluate = commands.add_parser(
        "evaluate", help="relative-pose benchmark (AUC@5/10/20, precision) of a posed collection",
        description="Relative-pose AUC and matching precision of matches on a posed collection "
                    "(image folder + COLMAP model + hloc pairs file).")
    evaluate.add_argument("--images", type=Path, required=True, help="image folder (names as in the model)")
    evaluate.add_argument("--model", type=Path, required=True, help="COLMAP sparse model folder with the poses")
    evaluate.add_argument("--pairs", type=Path, required=True, help="hloc pairs file of the pairs to evaluate")
    source = evaluate.add_mutually_exclusive_group(required=True)
    source.add_argument("--conf", choices=sorted(confs), help="run this matcher conf on the fly")
    source.add_argument("--features", type=Path, help="hloc features.h5 (with --matches)")
    evaluate.add_argument("--matches", type=Path, help="hloc matches.h5 (with --features)")
    evaluate.add_argument("--weights", type=Path, help="checkpoint for --conf matchers that need weights")
    evaluate.add_argument("--epi-threshold", type=float, default=5e-4,
                          help="precision threshold on the squared symmetric epipolar distance "
                               "(normalised coordinates; 5e-4 indoor, 1e-4 outdoor)")
    evaluate.add_argument("--ransac-threshold", type=float, default=0.5, help="essential-matrix RANSAC threshold (px)")
    evaluate.add_argument("--device", help="torch device (default: cuda if available, else cpu)")
    evaluate.add_argument("--out", type=Path, help="results JSON")
    evaluate.set_defaults(run=_evaluate)

    synth = commands.add_parser(
        "synth", help="render a synthetic posed collection (images, COLMAP model, depth, pairs)",
        description="Render piecewise-planar textured scenes along a camera trajectory.")
    synth.add_argument("--config", type=Path, required=True, help="domain config, e.g. configs/synth_indoor.yaml")
    synth.add_argument("--output", type=Path, required=True, help="output folder")
    synth.add_argument("--num-images", type=int, help="override the config's number of images")
    synth.add_argument("--seed", type=int, help="override the config's seed")
    synth.set_defaults(run=_synth)

    finetune = commands.add_parser(
        "finetune", help="SCENES fine-tuning (or pre-training) from a YAML config; runs under torchrun too",
        description="Train a matcher with the epipolar losses (pose / bootstrap supervision) and/or the original "
                    "correspondence losses (depth), as the config says. Under `torchrun --nproc_per_node K` "
                    "it trains with DistributedDataParallel.")
    finetune.add_argument("--config", type=Path, required=True, help="training config, e.g. configs/euroc_pose.yaml")
    finetune.add_argument("--resume", action="store_true", help="continue from the output folder's last.pt")
    finetune.add_argument("--device", help="torch device (default: cuda if available, else cpu)")
    finetune.set_defaults(run=_finetune)

    boot = commands.add_parser(
        "bootstrap", help="fundamental matrices from a base matcher's matches (supervision without poses)",
        description="Match every pair with a base matcher, estimate F by RANSAC and write the supervision h5 "
                    "(resumable; shards over ranks under torchrun).")
    boot.add_argument("--images", type=Path, required=True, help="image folder")
    boot.add_argument("--pairs", type=Path, required=True, help="hloc pairs file")
    boot.add_argument("--conf", choices=sorted(confs), required=True, help="base matcher conf")
    boot.add_argument("--weights", type=Path, help="checkpoint of the base matcher")
    boot.add_argument("--output", type=Path, required=True, help="supervision h5")
    boot.add_argument("--ransac-threshold", type=float, help="F RANSAC threshold in pixels (default 0.5)")
    boot.add_argument("--min-matches", type=int, help="keep pairs with at least this many matches (default 100)")
    boot.add_argument("--min-inliers", type=int, help="keep pairs with at least this many inliers (default 20)")
    boot.add_argument("--device", help="torch device (default: cuda if available, else cpu)")
    boot.set_defaults(run=_bootstrap)
    return parser


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "evaluate" and (args.features is None) != (args.matches is None):
        parser.error("evaluate: --features and --matches go together")
    args.run(args)


if __name__ == "__main__":
    sys.exit(main())
