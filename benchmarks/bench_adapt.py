"""``adapt`` as a user runs it, on a folder of unposed images of the demo's new domain, with its wall time.

    python benchmarks/bench_adapt.py [--split test|val] [--num-images 40] [--seed 11] [--eval-pairs 30] [--scale 2]
                                     [--domain synth_drone] [--output outputs/bench_adapt] [--base CONF]
                                     [--teacher CONF] [--steps N] [--lr LR] [--batchnorm frozen|train]
                                     [--long-side PX] [--rounds R]

The demo's hall (``synth_drone``, or another domain config of ``configs/`` with --domain), rendered for --seed at
--scale times the demo's 320x240, by default 640x480 as photographs are nearer the matcher's 960 px run size than
the demo's renders (or reused from an earlier render in --output), gives a trajectory of images: the first
--num-images of the --split trajectory are copied into a plain folder (no poses, no depth) and adapted with
``scenes-hloc adapt``'s defaults; the collection's poses serve only the report's relative-pose benchmark on the
first --eval-pairs pairs among those images. Choose settings with ``--split val`` (the validation trajectory),
report with ``--split test``.
"""
import argparse
import shutil
import time
from pathlib import Path

from bench_matchers import made_with
from scenes_hloc.io.pairs import parse_pairs, write_pairs
from scenes_hloc.pipelines import adapt, demo


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--split", choices=["test", "val"], default="test")
    parser.add_argument("--num-images", type=int, default=40)
    parser.add_argument("--seed", type=int, default=demo.conf["seed"])
    parser.add_argument("--eval-pairs", type=int, default=30)
    parser.add_argument("--scale", type=int, default=2, help="render size: this times the demo's 320x240")
    parser.add_argument("--domain", default="synth_drone", help="the rendered domain's config in configs/ "
                        "(synth_drone_bare: the hall nearly textureless, where the base matches little)")
    parser.add_argument("--output", type=Path, default=Path("outputs/bench_adapt"))
    parser.add_argument("--base", help=f"matcher conf to adapt (default: adapt's, {adapt.confs['default']['base']['conf']})")
    parser.add_argument("--teacher", help="teacher conf (default: the base)")
    parser.add_argument("--steps", type=int)
    parser.add_argument("--lr", type=float)
    parser.add_argument("--batchnorm", choices=["frozen", "train"])
    parser.add_argument("--long-side", type=int, help="training long side (px)")
    parser.add_argument("--rounds", type=int, help="bootstrapping rounds (F re-estimated by the student)")
    args = parser.parse_args()

    width, height = demo.conf["image_size"]
    settings = {**demo.conf, "seed": args.seed, "image_size": [width * args.scale, height * args.scale],
                "focal": demo.conf["focal"] * args.scale}
    rendered = demo.render(args.domain,
                           args.output / f"{args.domain.removeprefix('synth_')}_seed-{args.seed}_x{args.scale}",
                           settings, test_fraction=settings["test_fraction"], val_fraction=settings["val_fraction"])
    pairs = parse_pairs(rendered / f"pairs-{args.split}.txt")
    names = sorted({name for pair in pairs for name in pair})[:args.num_images]
    folder = args.output / f"images_{args.split}_seed-{args.seed}_x{args.scale}_{len(names)}"
    if not folder.exists():
        staging = folder.with_name(folder.name + ".tmp")
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
        for name in names:
            shutil.copy(rendered / "images" / name, staging / name)
        staging.rename(folder)
    chosen = set(names)
    eval_pairs = write_pairs(args.output / f"eval-pairs_{args.split}_seed-{args.seed}_x{args.scale}.txt",
                             [p for p in pairs if p[0] in chosen and p[1] in chosen][:args.eval_pairs])
    overrides = {"train": {k: getattr(args, k) for k in ("steps", "lr", "batchnorm", "long_side")
                           if getattr(args, k) is not None}}
    if args.rounds is not None:
        overrides["rounds"] = args.rounds
    if args.base:
        overrides["base"] = {"conf": args.base}
    if args.teacher:
        overrides["teacher"] = {"conf": args.teacher}
    label = "_".join(f"{k}-{v}" for k, v in sorted({**overrides["train"], "base": args.base,
                                                     "teacher": args.teacher, "rounds": args.rounds}.items())
                     if v is not None) or "defaults"
    start = time.perf_counter()
    result = adapt.main(overrides, folder, args.output / f"adapt_{args.split}_seed-{args.seed}_x{args.scale}_{label}",
                        eval_model=rendered / "sparse", eval_pairs=eval_pairs)
    print(f"{len(names)} images of the {args.split} trajectory (seed {args.seed}, {settings['image_size']}), "
          f"{len(parse_pairs(eval_pairs))} "
          f"posed pairs for the benchmark; {overrides}; selected: {result['selected']} (step {result['best_step']}); "
          f"{(time.perf_counter() - start) / 60:.1f} min this call")
    print(made_with({args.domain: rendered}))
    print(adapt.report_table(result["rows"]))


if __name__ == "__main__":
    main()
