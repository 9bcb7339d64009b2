"""``adapt`` as a user runs it, on a folder of unposed images, with its wall time: the demo's new domain rendered,
or a grid of settings over the scenes of the real multi-view pack and over seeds.

    python benchmarks/bench_adapt.py [--split test|val] [--num-images 40] [--seed 11] [--eval-pairs 30] [--scale 2]
                                     [--domain synth_drone] [--output outputs/bench_adapt] [--base CONF]
                                     [--teacher CONF] [--steps N] [--lr LR] [--batchnorm frozen|train]
                                     [--long-side PX] [--rounds R]
    python benchmarks/bench_adapt.py --multiview DIR [--licence-class a|b|all] [--scenes NAME ...]
                                     [--output outputs/bench_adapt_multiview] [--train-seeds 0 1 2]
                                     [--long-side 320 480 640] [--crop 320] [--steps 200 400] [--lr 3e-5 1e-4]
                                     [--batchnorm frozen train] [--loss epipolar distill] [--rounds 1 3]
                                     [--teacher base aliked+lightglue] [--teacher-long-side 640 960]
                                     [--minutes N] [--eval-every N] [--eval-pairs N]
                                     [--train-only PREFIX ...] [--lr-scale PREFIX=FACTOR ...]

The demo's hall (``synth_drone``, or another domain config of ``configs/`` with --domain), rendered for --seed at
--scale times the demo's 320x240, by default 640x480 as photographs are nearer the matcher's 960 px run size than
the demo's renders (or reused from an earlier render in --output), gives a trajectory of images: the first
--num-images of the --split trajectory are copied into a plain folder (no poses, no depth) and adapted with
``scenes-hloc adapt``'s defaults; the collection's poses serve only the report's relative-pose benchmark on the
first --eval-pairs pairs among those images. Choose settings with ``--split val`` (the validation trajectory),
report with ``--split test``.

``--multiview DIR``: the scenes of the real multi-view pack (``scenes_hloc/data/real_multiview.py``), read in
place: each scene's ``images/`` is the user's folder, its pseudo-ground-truth model and ``pairs.txt`` serve only
the report's pose benchmark (all its pairs, or the first --eval-pairs). The pack's scenes are validation data,
the collections settings are chosen on, never those a result is reported on; the weights adapted here stay in
--output as measurements (class-b photographs never train weights that are shipped; ``--licence-class a`` keeps
the scenes that may also be adaptation targets of shipped weights). Every axis option takes several values and the
grid is their product (an axis not given: ``adapt``'s default; --train-only and --lr-scale apply to every setting),
each setting run for every scene and every --train-seeds seed. Per setting, a table: per scene the AUC@10 of the
base, the BatchNorm-only control and the adapted output (the guard's choice: the base where it kept it) as mean ±
std over the seeds, the teacher's where it is not the base, and the per-seed gains of the output and of the control
over the base. A run's summary is kept in ``--output/SCENE/SETTING/seed-S/result.json`` beside its adapt folder: a
rerun reads it back, and a run killed midway resumes in its adapt folder.
"""
import argparse
import itertools
import json
import shutil
import statistics
import time
from pathlib import Path

from bench_matchers import install_versions, made_with
from scenes_hloc.data import real_multiview
from scenes_hloc.io import atomic_write
from scenes_hloc.io.pairs import parse_pairs, write_pairs
from scenes_hloc.pipelines import adapt, demo

# grid axes: option destination -> (where the value goes in adapt's conf, its label in folder names)
AXES = {"long_side": (("train", "long_side"), "long_side"), "crop": (("train", "crop"), "crop"),
        "steps": (("train", "steps"), "steps"),
        "lr": (("train", "lr"), "lr"), "batchnorm": (("train", "batchnorm"), "batchnorm"),
        "loss": (("train", "loss"), "loss"), "rounds": (("rounds",), "rounds"),
        "teacher": (("teacher", "conf"), "teacher"), "teacher_long_side": (("teacher", "long_side"), "teacher_ls")}
ROWS = ("base", "bn_only", "adapted", "teacher")


def prefix_factor(text):
    """A --lr-scale item PREFIX=FACTOR as (prefix, factor)."""
    prefix, _, factor = text.rpartition("=")
    try:
        return prefix, float(factor)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected PREFIX=FACTOR (e.g. backbone.=0.03), got {text!r}") from None


def settings(args):
    """[(label, adapt overrides)] of the grid: the product of the axes' values (an axis not given: the default)."""
    given = {name: getattr(args, name) for name in AXES if getattr(args, name)}
    grid = []
    for values in itertools.product(*given.values()):
        overrides, labels = {}, {}
        for name, value in zip(given, values):
            if name == "teacher" and value == "base":  # bootstrapping from the base itself: the default
                continue
            path, label = AXES[name]
            labels[label] = value
            section = overrides
            for key in path[:-1]:
                section = section.setdefault(key, {})
            section[path[-1]] = None if name == "crop" and value == 0 else value  # crop 0: the whole images
        if args.base is not None:
            overrides["base"], labels["base"] = {"conf": args.base}, args.base
        for key in ("minutes", "eval_every"):
            if getattr(args, key) is not None:
                overrides.setdefault("train", {})[key] = labels[key] = getattr(args, key)
        if args.train_only is not None:
            overrides.setdefault("train", {})["train_only"] = args.train_only
            labels["train_only"] = "+".join(args.train_only)
        if args.lr_scale:
            overrides.setdefault("train", {})["lr_scale"] = args.lr_scale
            labels["lr_scale"] = "+".join(f"{prefix}{factor:g}" for prefix, factor in args.lr_scale.items())
        grid.append(("_".join(f"{k}-{v}" for k, v in sorted(labels.items())) or "defaults", overrides))
    return grid


def refused(overrides):
    """adapt's message where it refuses a setting of the grid before any work, else None."""
    try:
        adapt.check(adapt.config_io.merge(adapt.confs["default"], overrides, "grid setting", adapt.OPEN_KEYS))
    except adapt.config_io.ConfigError as error:
        return str(error)
    train = overrides.get("train", {})
    if train.get("minutes") is not None and "steps" in train:
        return "--minutes and --steps: the steps follow from the time budget"
    return None


def run_summary(result, elapsed_s):
    """What a grid's table needs of one adapt run (its adapted.json dict)."""
    rows = result["rows"]
    output = result["selected"]
    return {"auc@10": {row: rows[row]["pose"]["auc@10"] for row in ROWS if row in rows},
            "held_out_auc@10": {row: (rows[row]["pose"]["subsets"]["held_out"] or {}).get("auc@10")
                                for row in ROWS if row in rows},
            "output": output, "output_auc@10": rows[output]["pose"]["auc@10"], "best_step": result["best_step"],
            "steps": result.get("steps"), "minutes": elapsed_s / 60, "versions": install_versions()}


def run_scene(scene, label, overrides, seed, args):
    """One adapt run of the grid (read back from its result.json where an earlier call finished it)."""
    folder = args.output / scene["name"] / label / f"seed-{seed}"
    cache = folder / "result.json"
    conf = {**overrides, "train": {**overrides.get("train", {}), "seed": seed}}
    if cache.exists():  # made with today's defaults, or refused naming what changed (a default since, say)
        recorded = json.loads((folder / "adapt" / "adapt-config.json").read_text())["conf"]
        current = adapt.resolve(adapt.config_io.merge(adapt.confs["default"], conf, "grid setting", adapt.OPEN_KEYS),
                                conf.get("teacher"), None)
        adapt.config_io.check_unchanged(recorded, json.loads(json.dumps(current)), str(cache),
                                        defaults=adapt.RECORD_DEFAULTS)
        return json.loads(cache.read_text())
    folder.mkdir(parents=True, exist_ok=True)
    pairs = parse_pairs(scene["pairs"])
    eval_pairs = write_pairs(folder / "eval-pairs.txt", pairs[:args.eval_pairs] if args.eval_pairs else pairs)
    start = time.perf_counter()
    result = adapt.main(conf, scene["images"], folder / "adapt", eval_model=scene["model"], eval_pairs=eval_pairs)
    summary = run_summary(result, time.perf_counter() - start)
    with atomic_write(cache) as tmp:
        tmp.write_text(json.dumps(summary, indent=1))
    return summary


def spread(values):
    """'mean ± std' over seeds (std 0 for one seed), '–' for none."""
    values = [v for v in values if v is not None]
    if not values:
        return "–"
    return f"{statistics.mean(values):.1f} ± {statistics.stdev(values) if len(values) > 1 else 0.0:.1f}"


def gains(runs, row):
    """Per-seed gains over the base (AUC@10) of a row: the output ('output') or one of ROWS."""
    values = [(run["output_auc@10"] if row == "output" else run["auc@10"].get(row)) for run in runs]
    return [None if value is None else value - run["auc@10"]["base"] for value, run in zip(values, runs)]


def grid_table(label, per_scene, seeds):
    """The table of one setting: {scene: [summary per seed]}."""
    signed = (lambda values: " / ".join("–" if v is None else f"{v:+.1f}" for v in values))
    lines = [f"Setting {label} (seeds {', '.join(map(str, seeds))}):", "",
             "| scene | base | bn_only | adapted (output) | teacher | output − base, per seed | "
             "bn_only − base, per seed | kept (step) | min / run |", "|---|---|---|---|---|---|---|---|---|"]
    every = {"output": [], "bn_only": []}
    for scene, runs in per_scene.items():
        column = (lambda row: spread([run["auc@10"].get(row) for run in runs]))
        output, control = gains(runs, "output"), gains(runs, "bn_only")
        every["output"] += [v for v in output if v is not None]
        every["bn_only"] += [v for v in control if v is not None]
        kept = ", ".join(f"{run['output']} ({run['best_step']})" for run in runs)
        lines.append(f"| {scene} | {column('base')} | {column('bn_only')} | "
                     f"{spread([run['output_auc@10'] for run in runs])} | {column('teacher')} | {signed(output)} | "
                     f"{signed(control)} | {kept} | {statistics.mean(run['minutes'] for run in runs):.1f} |")
    lines += ["", f"Over the {len(per_scene)} scenes and their seeds: output − base {spread(every['output'])}, "
                  f"bn_only − base {spread(every['bn_only'])} AUC@10."]
    return "\n".join(lines)


def multiview(args):
    licence = None if args.licence_class == "all" else args.licence_class
    scenes = real_multiview.scenes(args.multiview, licence_class=licence)
    if args.scenes:
        unknown = sorted(set(args.scenes) - {scene["name"] for scene in scenes})
        if unknown:
            raise SystemExit(f"--scenes {unknown}: not among the pack's {args.licence_class} scenes "
                             f"{[scene['name'] for scene in scenes]}")
        scenes = [scene for scene in scenes if scene["name"] in args.scenes]
    seeds = args.train_seeds or [adapt.confs["default"]["train"]["seed"]]
    tables, versions = [], set()
    for label, overrides in settings(args):
        refusal = refused(overrides)
        if refusal:  # a combination adapt refuses (e.g. distill with rounds): said, and the grid goes on
            tables.append(f"Setting {label}: not run, adapt refuses it: {refusal}")
            print(tables[-1] + "\n", flush=True)
            continue
        per_scene = {}
        for scene in scenes:
            per_scene[scene["name"]] = [run_scene(scene, label, overrides, seed, args) for seed in seeds]
            versions |= {json.dumps(run["versions"], sort_keys=True) for run in per_scene[scene["name"]]}
        tables.append(grid_table(label, per_scene, seeds))
        print(tables[-1] + "\n", flush=True)
    classes = ", ".join(f"{scene['name']} ({scene['licence_class']})" for scene in scenes)
    footer = (f"Scenes (licence class) of {args.multiview.name}/: {classes}. AUC@10 over "
              f"{'the first ' + str(args.eval_pairs) if args.eval_pairs else 'all'} of each scene's pairs against its "
              f"pseudo-ground-truth poses (SIFT SfM; the sources' ground truth where they ship one). Measured with: "
              + " | ".join(sorted(versions)))
    print(footer)
    with atomic_write(args.output / "results.md") as tmp:
        tmp.write_text("\n\n".join(tables + [footer]) + "\n")


def synthetic(args):
    width, height = demo.conf["image_size"]
    settings_ = {**demo.conf, "seed": args.seed, "image_size": [width * args.scale, height * args.scale],
                 "focal": demo.conf["focal"] * args.scale}
    rendered = demo.render(args.domain,
                           args.output / f"{args.domain.removeprefix('synth_')}_seed-{args.seed}_x{args.scale}",
                           settings_, test_fraction=settings_["test_fraction"], val_fraction=settings_["val_fraction"])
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
                             [p for p in pairs if p[0] in chosen and p[1] in chosen][:args.eval_pairs or 30])
    seeds = args.train_seeds or [None]
    for (label, overrides), seed in itertools.product(settings(args), seeds):
        if seed is not None:  # a training seed other than the default: its own folder
            overrides = {**overrides, "train": {**overrides.get("train", {}), "seed": seed}}
            label = f"{label}_train-seed-{seed}"
        start = time.perf_counter()
        result = adapt.main(overrides, folder,
                            args.output / f"adapt_{args.split}_seed-{args.seed}_x{args.scale}_{label}",
                            eval_model=rendered / "sparse", eval_pairs=eval_pairs)
        print(f"{len(names)} images of the {args.split} trajectory (seed {args.seed}, {settings_['image_size']}), "
              f"{len(parse_pairs(eval_pairs))} posed pairs for the benchmark; {overrides}; selected: "
              f"{result['selected']} (step {result['best_step']}); {(time.perf_counter() - start) / 60:.1f} min "
              "this call")
        print(made_with({args.domain: rendered}))
        print(adapt.report_table(result["rows"]))


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--multiview", type=Path, help="the real multi-view pack's folder: the grid over its scenes")
    parser.add_argument("--licence-class", choices=["a", "b", "all"], default="all",
                        help="--multiview: the scenes of this licence class (default all)")
    parser.add_argument("--scenes", nargs="+", help="--multiview: these scenes only")
    parser.add_argument("--split", choices=["test", "val"], default="test")
    parser.add_argument("--num-images", type=int, default=40)
    parser.add_argument("--seed", type=int, default=demo.conf["seed"], help="the rendering's seed")
    parser.add_argument("--eval-pairs", type=int, help="posed pairs of the pose benchmark (default: 30 of the "
                        "rendered trajectory; --multiview: all of each scene's)")
    parser.add_argument("--scale", type=int, default=2, help="render size: this times the demo's 320x240")
    parser.add_argument("--domain", default="synth_drone", help="the rendered domain's config in configs/ "
                        "(synth_drone_bare: the hall nearly textureless, where the base matches little)")
    parser.add_argument("--output", type=Path,
                        help="default outputs/bench_adapt (--multiview: outputs/bench_adapt_multiview)")
    parser.add_argument("--base",
                        help=f"matcher conf to adapt (default: adapt's, {adapt.confs['default']['base']['conf']})")
    parser.add_argument("--teacher", nargs="+", help="teacher confs ('base': the base itself, the default)")
    parser.add_argument("--teacher-long-side", type=int, nargs="+", help="long sides the teacher matches at")
    parser.add_argument("--steps", type=int, nargs="+")
    parser.add_argument("--lr", type=float, nargs="+")
    parser.add_argument("--batchnorm", choices=["frozen", "train"], nargs="+")
    parser.add_argument("--loss", choices=["epipolar", "distill"], nargs="+")
    parser.add_argument("--long-side", type=int, nargs="+", help="training long sides (px)")
    parser.add_argument("--crop", type=int, nargs="+", help="training windows (px, square) of the images at the "
                                                             "long side; 0: the whole images")
    parser.add_argument("--rounds", type=int, nargs="+", help="bootstrapping rounds (F re-estimated by the student)")
    parser.add_argument("--minutes", type=float, help="adapt's time budget instead of --steps")
    parser.add_argument("--eval-every", type=int, help="the guard's interval (default adapt's)")
    parser.add_argument("--train-only", nargs="+", metavar="PREFIX",
                        help="parameter-name prefixes that train, for every setting (default: the base architecture's)")
    parser.add_argument("--lr-scale", nargs="+", metavar="PREFIX=FACTOR", type=prefix_factor, default=[],
                        help="trained parameters named PREFIX... train at lr x FACTOR, for every setting")
    parser.add_argument("--train-seeds", type=int, nargs="+",
                        help="training seeds, each a run of every setting (default: adapt's, 0)")
    args = parser.parse_args()
    args.lr_scale = dict(args.lr_scale)
    if args.output is None:
        args.output = Path("outputs/bench_adapt_multiview" if args.multiview else "outputs/bench_adapt")
    if args.multiview is not None:
        multiview(args)
    else:
        synthetic(args)


if __name__ == "__main__":
    main()
