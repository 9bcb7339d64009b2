"""``scenes-hloc <command>``: argument parsing only; every command calls one ``main``."""
import argparse
import os
import sys
from pathlib import Path

from .config import number_argument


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


def _export(args):
    from .models.checkpoint import export_weights
    print(f"Wrote {export_weights(args.sources, args.destination, half=not args.float32)}")


def _aachen(args):
    from .pipelines import aachen
    results = aachen.main(args.dataset, args.outputs, num_covis=args.num_covis, num_loc=args.num_loc, conf=args.conf,
                          weights=args.weights, retrieval=args.retrieval, finetune_model=args.finetune,
                          base_conf=args.base_conf, base_weights=args.base_weights, megadepth=args.megadepth,
                          device=args.device, num_workers=args.num_workers)
    print(f"Submission file: {results}")


def _match(args):
    from . import match_dense
    features, matches = match_dense.run_from_args(args)
    print(f"Features: {features}\nMatches: {matches}")


def _demo(args):
    if args.paper:
        from .pipelines import demo
        rows = demo.ROWS + (demo.EVAL_SIZE_ROWS if args.eval_size_row else ()) \
            + tuple(f"scenes_pose_{name}" for name in args.ablation or ())
        overrides = {k: getattr(args, k) for k in ("steps", "lr", "seed", "split") if getattr(args, k) is not None}
        demo.main(args.output, rows=rows, overrides=overrides)
        return
    from .pipelines import adapt_demo
    overrides = {k: getattr(args, k) for k in ("seed", "split") if getattr(args, k) is not None}
    if args.steps is not None:  # the guard scores the student twice, as at the default
        overrides["adapt"] = {"train": {"steps": args.steps, "eval_every": max(1, args.steps // 2)}}
    adapt_demo.main(args.output, overrides)


def _matchers(args):
    from .models import catalogue
    print(catalogue.format_rows(markdown=args.markdown))


def _adapt(args):
    from .pipelines import adapt
    options = {
        "base": {"conf": args.base, "weights": args.weights and str(args.weights)},
        "teacher": {"conf": args.teacher, "weights": args.teacher_weights and str(args.teacher_weights),
                    "long_side": args.teacher_long_side},
        "pairs": {"retrieval": args.retrieval, "num_matched": args.num_matched, "min_score": args.min_score,
                  "sequential": args.sequential},
        "holdout": args.holdout, "rounds": args.rounds, "bn_only": args.bn_only,
        "bootstrap": {"min_matches": args.min_matches, "min_inliers": args.min_inliers},
        "train": {"steps": args.steps, "lr": args.lr, "long_side": args.long_side, "crop": args.crop,
                  "batchnorm": args.batchnorm, "seed": args.seed, "loss": args.loss, "minutes": args.minutes},
        "guard": {"score": args.guard_score},
    }
    conf = {section: ({k: v for k, v in values.items() if v is not None} if isinstance(values, dict) else values)
            for section, values in options.items() if values is not None}
    if args.crop == 0:  # the whole images
        conf["train"]["crop"] = None
    adapted = adapt.main({k: v for k, v in conf.items() if v != {}}, args.images, args.output, pairs=args.pairs,
                         model=args.model, eval_model=args.eval_model, eval_pairs=args.eval_pairs, device=args.device)
    print(f"Adapted model: scenes-hloc evaluate --conf {adapted['conf']} --weights {adapted['weights']} ...")


def _prepare_euroc(args):
    from .data import euroc
    output = euroc.main(args.root, args.output, args.test_sequences, args.train_sequences, args.image_size,
                        args.overlap_range, args.pairs_per_sequence, args.candidates_per_sequence, args.frame_step,
                        args.grid_step, args.max_gap_s, seed=args.seed)
    print(f"Prepared EuRoC-MAV in {output}")


def _prepare_san_francisco(args):
    from .data import san_francisco
    output = san_francisco.main(args.images, args.poses, args.output, args.longest_side,
                                overlap_range=args.overlap_range, max_pairs=args.max_pairs,
                                max_distance=args.max_distance, min_distance=args.min_distance,
                                grid_step=args.grid_step, seed=args.seed)
    print(f"Prepared San Francisco Landmarks in {output}")


def _prepare_stereo_rig(args):
    from .data import stereo_rig
    output = stereo_rig.main(args.source, args.output, args.collection)
    print(f"Wrote the posed stereo collection to {output}")


def _prepare_posed_sequence(args):
    from .data import posed_sequence
    output = posed_sequence.main(args.source, args.output, args.collection)
    print(f"Wrote the posed sequence collection to {output}")


def _prepare_image_sequence(args):
    from .data import image_sequence
    output = image_sequence.main(args.collection, args.source, args.output, device=args.device)
    print(f"Wrote the image sequence with its teacher's F to {output}")


def _prepare_photo_planes(args):
    from .data import photo_planes
    overrides = {k: v for k, v in (("views_per_photo", args.views), ("seed", args.seed),
                                   ("image_size", args.image_size), ("focal", args.focal)) if v is not None}
    output = photo_planes.main(overrides, args.source, args.output)
    print(f"Wrote the photo-plane collection to {output}")


def _optional_int(value):
    return None if value.lower() == "none" else int(value)


CONF = "CONF"  # the metavar of every matcher-conf option: the names are listed once, by `scenes-hloc matchers`
SEE_CONFS = "(names: scenes-hloc matchers)"


def _conf_option(group, flag, names, help, **options):
    """A matcher-conf option: validated against ``names`` (a wrong one is refused, listing them), shown as CONF."""
    group.add_argument(flag, choices=names, metavar=CONF, help=f"{help} {SEE_CONFS}", **options)


def _device_option(group, what="torch device"):
    group.add_argument("--device", metavar="DEVICE", help=f"{what} (default: cuda if available, else cpu)")


def _command(commands, name, help, description, usage=None):
    """A subcommand whose help lists its required options first (group 'required', after -h), then the groups it
    adds: (parser, required group)."""
    command = commands.add_parser(name, help=help, description=description, usage=usage)
    command._optionals.title = "help"  # argparse's own group, which holds -h alone here
    return command, command.add_argument_group("required")


def collection_command(commands, name, module, default, run, summary, description, source_help):
    """A prepare-* subcommand that builds one of ``module.confs``' collections from --source into --output."""
    prep, required = _command(commands, name, summary, description)
    required.add_argument("--source", type=Path, required=True, metavar="DIR", help=source_help)
    required.add_argument("--output", type=Path, required=True, metavar="DIR")
    options = prep.add_argument_group("options")
    options.add_argument("--collection", choices=sorted(module.confs), default=default,
                         help=f"which collection (default {default})")
    prep.set_defaults(run=run)
    return prep, options


def build_parser():
    from .models import confs
    names = sorted(confs)
    parser = argparse.ArgumentParser(
        prog="scenes-hloc", description="SCENES: epipolar fine-tuning of detector-free matchers, as an hloc plugin. "
        "Start with `scenes-hloc demo`; adapt a matcher to your images with `scenes-hloc adapt`.")
    parser.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    commands = parser.add_subparsers(dest="command", required=True, metavar="command")

    from .pipelines import adapt_demo
    from .pipelines.demo import ABLATIONS, conf as paper_conf
    demo, _ = _command(
        commands, "demo", "the product in minutes: adapt the default matcher to a rendered place, before/after table",
        "Render a new place (no downloads), adapt the default matcher to its images without poses as "
        "`scenes-hloc adapt` does (bootstrapped, with its BatchNorm-only control), match posed pairs of another "
        "trajectory through match_dense, reconstruct them with pycolmap, and print the before/after table; "
        "pictures and JSON go to the output folder. --paper: the paper's protocol in miniature (about an hour).",
        usage="scenes-hloc demo [--output DIR] [--seed S] [--split test|val] [--steps N]\n"
              "       scenes-hloc demo --paper [--output DIR] [--ablation NAME ...] [--eval-size-row] [--lr LR] ...")
    group = demo.add_argument_group("options")
    group.add_argument("--output", type=Path, metavar="DIR", help="output folder (default: a fresh temporary folder)")
    group.add_argument("--seed", type=int, metavar="S",
                       help=f"seed of the renders and the training (default {adapt_demo.conf['seed']})")
    group.add_argument("--split", choices=["test", "val"],
                       help="score the test pairs (default) or the validation trajectory's (to choose settings)")
    group.add_argument("--steps", type=number_argument(integer=True, minimum=1), metavar="N",
                       help=f"fine-tuning steps of the adapted model and its control (default "
                       f"{adapt_demo.conf['adapt']['train']['steps']}; --paper: {paper_conf['steps']})")
    paper = demo.add_argument_group("the paper's protocol in miniature (--paper; about 1 h on a 2-core AVX2 CPU)")
    paper.add_argument("--paper", action="store_true",
                       help="SIFT, the shipped base, pose and bootstrapped SCENES with their controls, as the paper")
    paper.add_argument("--ablation", choices=list(ABLATIONS), action="append", metavar="NAME",
                       help="add the row of this variant of pose-supervised SCENES (repeatable): "
                            + ", ".join(ABLATIONS))
    paper.add_argument("--eval-size-row", action="store_true",
                       help="add pose fine-tuning at the matching size (640x480) and its BatchNorm-only control")
    paper.add_argument("--lr", type=number_argument(minimum=0), metavar="LR",
                       help=f"learning rate of every fine-tuned row (default {paper_conf['lr']:g})")
    demo.set_defaults(run=_demo)

    from . import extract_global
    from .evaluate import AGREEMENT_SCORES
    from .pipelines.adapt import confs as adapt_confs
    defaults = adapt_confs["default"]
    adapt, required = _command(
        commands, "adapt", "adapt a matcher to your own images (no poses, no depth needed) in one command",
        "Pairs by retrieval, F per pair from a teacher's matches (the base itself by default: SCENES "
        "bootstrapping) or from a COLMAP model's poses, SCENES fine-tuning with a guard on held-out "
        "pairs (the base is kept when no checkpoint beats it), a BatchNorm-only control, and a report. "
        "Rerun the same command to resume.", usage="scenes-hloc adapt --images DIR --output DIR [options]")
    required.add_argument("--images", type=Path, required=True, metavar="DIR", help="folder of the images to adapt to")
    required.add_argument("--output", type=Path, required=True, metavar="DIR",
                          help="output folder (model.pt, adapted.json, report.md)")
    group = adapt.add_argument_group("matchers")
    _conf_option(group, "--base", names, f"matcher to adapt (default {defaults['base']['conf']})")
    group.add_argument("--weights", type=Path, metavar="CKPT", help="its checkpoint (default: the conf's own)")
    _conf_option(group, "--teacher", names, "matcher whose matches give F (default: the base, as in the paper)")
    group.add_argument("--teacher-weights", type=Path, metavar="CKPT", help="the teacher's checkpoint")
    group.add_argument("--teacher-long-side", type=number_argument(integer=True, minimum=64), metavar="PX",
                       help=f"long side the teacher matches at (default {defaults['teacher']['long_side']})")
    group = adapt.add_argument_group("pairs and supervision")
    group.add_argument("--model", type=Path, metavar="SPARSE",
                       help="COLMAP model of the images: F from its poses instead (weak supervision)")
    group.add_argument("--pairs", type=Path, metavar="FILE", help="hloc pairs file to train on instead of retrieval")
    group.add_argument("--retrieval", choices=sorted(extract_global.confs),
                       help=f"global descriptor (default {defaults['pairs']['retrieval']})")
    group.add_argument("--num-matched", type=number_argument(integer=True, minimum=0), metavar="K",
                       help=f"retrieved neighbours per image (default {defaults['pairs']['num_matched']}; 0: none)")
    group.add_argument("--min-score", type=number_argument(), metavar="S",
                       help=f"retrieval similarity floor (default {defaults['pairs']['min_score']})")
    group.add_argument("--sequential", type=number_argument(integer=True, minimum=0), metavar="N",
                       help="also pair each image with its next N in name order (video-like folders)")
    group.add_argument("--holdout", type=number_argument(above=0, maximum=0.5), metavar="SHARE",
                       help=f"share of the images held out for the guard and the report (default "
                            f"{defaults['holdout']})")
    group.add_argument("--min-matches", type=number_argument(integer=True, minimum=0), metavar="N",
                       help=f"teacher matches a pair needs (default {defaults['bootstrap']['min_matches']})")
    group.add_argument("--min-inliers", type=number_argument(integer=True, minimum=0), metavar="N",
                       help=f"teacher RANSAC inliers a pair needs (default {defaults['bootstrap']['min_inliers']})")
    group.add_argument("--rounds", type=number_argument(integer=True, minimum=1), metavar="R",
                       help="bootstrapping rounds: F re-estimated by the student at each (default 1)")
    group = adapt.add_argument_group("fine-tuning and the guard")
    group.add_argument("--steps", type=number_argument(integer=True, minimum=1), metavar="N",
                       help=f"fine-tuning steps (default {defaults['train']['steps']})")
    group.add_argument("--minutes", type=number_argument(above=0), metavar="M",
                       help="time budget of the whole run instead of --steps: a few steps are timed on the images, "
                            "and the steps that fit (a multiple of the guard's evaluation interval) are chosen; "
                            "report.md says how the budget was split")
    group.add_argument("--lr", type=number_argument(minimum=0), metavar="LR",
                       help="learning rate (default: the base's architecture's, with what it trains: every weight at "
                            "3e-5; XFeat-LoFTR's coarse transformer alone at 1e-3)")
    group.add_argument("--long-side", type=number_argument(integer=True, minimum=64), metavar="PX",
                       help="long side the training images are brought to (default: the one the base matches at)")
    group.add_argument("--crop", type=number_argument(integer=True, minimum=0), metavar="PX",
                       help="train on PX x PX windows of those images, both on one teacher match: the matching scale "
                            f"for the cost of a window (default {defaults['train']['crop']}; 0: the whole images)")
    group.add_argument("--batchnorm", choices=["frozen", "train"],
                       help=f"BatchNorm statistics while training weights (default {defaults['train']['batchnorm']})")
    group.add_argument("--loss", choices=["epipolar", "distill"],
                       help="'epipolar': SCENES' losses on the teacher's F; 'distill': the correspondence losses on "
                            f"the teacher's inlier matches (default {defaults['train']['loss']})")
    group.add_argument("--guard-score", choices=AGREEMENT_SCORES, metavar="SCORE",
                       help=f"held-out score the guard keeps the best checkpoint by: {', '.join(AGREEMENT_SCORES)} "
                            f"(default {defaults['guard']['score']}; folders made before this option: inliers)")
    group.add_argument("--bn-only", action="store_true",
                       help="only re-estimate BatchNorm statistics on the images (no weight update)")
    group.add_argument("--seed", type=int, metavar="S", help="training seed (default 0)")
    group = adapt.add_argument_group("report and device")
    group.add_argument("--eval-model", type=Path, metavar="SPARSE",
                       help="COLMAP model with poses for the report's pose benchmark")
    group.add_argument("--eval-pairs", type=Path, metavar="FILE", help="its pairs file (with --eval-model)")
    _device_option(group)
    adapt.set_defaults(run=_adapt)

    matchers = commands.add_parser(
        "matchers", help="list the matcher confs: what each is for, what data its weights saw",
        description="Every registry conf that --conf, --base and --teacher take, with what it is for, what data its "
                    "weights saw and where the weights come from.")
    matchers.add_argument("--markdown", action="store_true", help="print a markdown table")
    matchers.set_defaults(run=_matchers)

    evaluate, required = _command(
        commands, "evaluate", "relative-pose benchmark (AUC@5/10/20, precision) of a posed collection",
        "Relative-pose AUC and matching precision of matches on a posed collection "
        "(image folder + COLMAP model + hloc pairs file).",
        usage="scenes-hloc evaluate --images DIR --model SPARSE --pairs FILE "
              "(--conf CONF [--weights CKPT] | --features F.h5 --matches M.h5) [options]")
    required.add_argument("--images", type=Path, required=True, metavar="DIR",
                          help="image folder (names as in the model)")
    required.add_argument("--model", type=Path, required=True, metavar="SPARSE",
                          help="COLMAP sparse model folder with the poses")
    required.add_argument("--pairs", type=Path, required=True, metavar="FILE", help="hloc pairs file of the pairs")
    source = required.add_mutually_exclusive_group(required=True)
    _conf_option(source, "--conf", names, "run this matcher on the fly")
    source.add_argument("--features", type=Path, metavar="F.h5", help="hloc features.h5 (with --matches)")
    group = evaluate.add_argument_group("options")
    group.add_argument("--matches", type=Path, metavar="M.h5", help="hloc matches.h5 (with --features)")
    group.add_argument("--weights", type=Path, metavar="CKPT", help="checkpoint for a --conf matcher")
    group.add_argument("--epi-threshold", type=number_argument(above=0), default=5e-4, metavar="T",
                       help="precision threshold on the squared symmetric epipolar distance "
                            "(normalised coordinates; 5e-4 indoor, 1e-4 outdoor)")
    group.add_argument("--ransac-threshold", type=number_argument(above=0), default=0.5, metavar="PX",
                       help="essential-matrix RANSAC threshold (px)")
    group.add_argument("--out", type=Path, metavar="JSON", help="results JSON")
    _device_option(group)
    evaluate.set_defaults(run=_evaluate)

    from . import match_dense
    match, required = _command(
        commands, "match", "dense matching of a pairs file into hloc features.h5 / matches.h5 (hloc's match_dense)",
        "Dense matches quantised into hloc keypoints, exactly as hloc.match_dense does.",
        usage="scenes-hloc match --pairs FILE --image_dir DIR (--export_dir DIR | --features F.h5 --matches M.h5) "
              "[options]")
    match_dense.add_arguments(match, required)
    match.set_defaults(run=_match)

    finetune, required = _command(
        commands, "finetune", "SCENES fine-tuning (or pre-training) from a YAML config; runs under torchrun too",
        "Train a matcher with the epipolar losses (pose / bootstrap supervision) and/or the original "
        "correspondence losses (depth), as the config says. Under `torchrun --nproc_per_node K` "
        "it trains with DistributedDataParallel.")
    required.add_argument("--config", type=Path, required=True, metavar="YAML",
                          help="training config, e.g. configs/euroc_matchformer_lite_pose.yaml")
    group = finetune.add_argument_group("options")
    group.add_argument("--resume", action="store_true", help="continue from the output folder's last.pt")
    _device_option(group)
    finetune.set_defaults(run=_finetune)

    boot, required = _command(
        commands, "bootstrap", "fundamental matrices from a base matcher's matches (supervision without poses)",
        "Match every pair with a base matcher, estimate F by RANSAC and write the supervision h5 "
        "(resumable; shards over ranks under torchrun).",
        usage="scenes-hloc bootstrap --images DIR --pairs FILE --conf CONF --output H5 [options]")
    required.add_argument("--images", type=Path, required=True, metavar="DIR", help="image folder")
    required.add_argument("--pairs", type=Path, required=True, metavar="FILE", help="hloc pairs file")
    _conf_option(required, "--conf", names, "base matcher", required=True)
    required.add_argument("--output", type=Path, required=True, metavar="H5", help="supervision h5")
    group = boot.add_argument_group("options")
    group.add_argument("--weights", type=Path, metavar="CKPT", help="checkpoint of the base matcher")
    group.add_argument("--ransac-threshold", type=number_argument(above=0), metavar="PX",
                       help="F RANSAC threshold in pixels (default 0.5)")
    group.add_argument("--min-matches", type=number_argument(integer=True, minimum=0), metavar="N",
                       help="keep pairs with at least this many matches (default 100)")
    group.add_argument("--min-inliers", type=number_argument(integer=True, minimum=0), metavar="N",
                       help="keep pairs with at least this many inliers (default 20)")
    _device_option(group)
    boot.set_defaults(run=_bootstrap)

    export = commands.add_parser(
        "export", help="weights of a training checkpoint without optimizer state (float16), as shipped",
        description="Strip a scenes_hloc training checkpoint (last.pt / model.pt) down to its weights; given several "
                    "runs of one architecture (e.g. seeds from one start), write their average (a weight soup).")
    export.add_argument("sources", type=Path, nargs="+", metavar="CKPT", help="scenes_hloc checkpoint(s)")
    export.add_argument("destination", type=Path, metavar="OUT", help="output weights file")
    export.add_argument("--float32", action="store_true", help="keep float32 storage (default: float16)")
    export.set_defaults(run=_export)

    aachen, required = _command(
        commands, "aachen", "Aachen Day-Night v1.1 localisation and submission file",
        "Dense-matching hloc pipeline on the documented Aachen v1.1 layout: triangulated db model, "
        "retrieval, localisation, results file for visuallocalization.net.",
        usage="scenes-hloc aachen --dataset DIR --outputs DIR [options]")
    required.add_argument("--dataset", type=Path, required=True, metavar="DIR",
                          help="root with images_upright/, 3D-models/aachen_v_1_1/, queries/")
    required.add_argument("--outputs", type=Path, required=True, metavar="DIR", help="output folder")
    group = aachen.add_argument_group("matching and retrieval")
    group.add_argument("--conf", default="scenes_aachen", choices=sorted(match_dense.confs), metavar=CONF,
                       help="match_dense conf: a matcher conf, or one with the suffix _aachen (default scenes_aachen) "
                            f"{SEE_CONFS}")
    group.add_argument("--weights", type=Path, metavar="CKPT", help="checkpoint of the conf's matcher")
    group.add_argument("--retrieval", choices=sorted(extract_global.confs),
                       help="global descriptor (default: netvlad if its checkpoint is cached, else gradient_gem)")
    group.add_argument("--num-covis", type=number_argument(integer=True, minimum=1), default=20, metavar="N",
                       help="db pairs per image by co-visibility (default 20)")
    group.add_argument("--num-loc", type=number_argument(integer=True, minimum=1), default=50, metavar="N",
                       help="retrieved db images per query (default 50)")
    group = aachen.add_argument_group("fine-tuning first (--finetune)")
    group.add_argument("--finetune", action="store_true",
                       help="first fine-tune the base matcher with SCENES on the db images (bootstrapped F)")
    _conf_option(group, "--base-conf", names,
                 "matcher to fine-tune (default: configs/aachen_matchformer_lite_bootstrap.yaml's)")
    group.add_argument("--base-weights", type=Path, metavar="CKPT", help="its checkpoint")
    group.add_argument("--megadepth", type=Path, metavar="DIR",
                       help="original-domain collection mixed into fine-tuning batches")
    group = aachen.add_argument_group("device")
    _device_option(group)
    group.add_argument("--num-workers", type=number_argument(integer=True, minimum=0), metavar="N",
                       help="data loader workers")
    aachen.set_defaults(run=_aachen)

    synth, required = _command(
        commands, "synth", "render a synthetic posed collection (images, COLMAP model, depth, pairs)",
        "Render piecewise-planar textured scenes along a camera trajectory.")
    required.add_argument("--config", type=Path, required=True, metavar="YAML",
                          help="domain config, e.g. configs/synth_indoor.yaml")
    required.add_argument("--output", type=Path, required=True, metavar="DIR", help="output folder")
    group = synth.add_argument_group("options")
    group.add_argument("--num-images", type=number_argument(integer=True, minimum=4), metavar="N",
                       help="override the config's number of images")
    group.add_argument("--seed", type=int, metavar="S", help="override the config's seed")
    synth.set_defaults(run=_synth)

    from .data import euroc, san_francisco
    prep, required = _command(
        commands, "prepare-euroc", "EuRoC-MAV (ASL layout) -> posed collection (undistorted 640x480, COLMAP model, "
        "pairs)", "Undistort and crop EuRoC-MAV sequences, compose body and camera poses, and select pairs "
        "with the paper's hemisphere pseudo-overlap.",
        usage="scenes-hloc prepare-euroc --root DIR --output DIR [options]")
    required.add_argument("--root", type=Path, required=True, metavar="DIR",
                          help="folder of the sequence folders (MH_01_easy, ...)")
    required.add_argument("--output", type=Path, required=True, metavar="DIR")
    group = prep.add_argument_group("selection")
    group.add_argument("--test-sequences", nargs="+", default=list(euroc.TEST_SEQUENCES), metavar="NAME")
    group.add_argument("--train-sequences", nargs="+", metavar="NAME", help="default: every other sequence found")
    group.add_argument("--image-size", type=int, nargs=2, default=[640, 480], metavar=("W", "H"))
    group.add_argument("--overlap-range", type=float, nargs=2, default=list(euroc.OVERLAP_RANGE),
                       metavar=("LOW", "HIGH"))
    group.add_argument("--pairs-per-sequence", type=_optional_int, default=euroc.PAIRS_PER_SEQUENCE, metavar="N")
    group.add_argument("--candidates-per-sequence", type=_optional_int, default=2_000_000, metavar="N")
    group.add_argument("--frame-step", type=int, default=1, metavar="N")
    group.add_argument("--grid-step", type=int, default=16, metavar="PX")
    group.add_argument("--max-gap-s", type=float, default=0.05, metavar="S",
                       help="drop frames in longer ground-truth gaps")
    group.add_argument("--seed", type=int, default=0, metavar="S")
    prep.set_defaults(run=_prepare_euroc)

    prep, required = _command(
        commands, "prepare-sf", "San Francisco Landmarks (images + GPS poses CSV) -> collection with box-heuristic "
        "pairs", "Resize San Francisco images (long side 640; padding to 640x640 happens at training) and "
        "select pairs with the paper's street-box heuristic on GPS poses.",
        usage="scenes-hloc prepare-sf --images DIR --poses CSV --output DIR [options]")
    required.add_argument("--images", type=Path, required=True, metavar="DIR")
    required.add_argument("--poses", type=Path, required=True, metavar="CSV",
                          help="CSV with header: " + ",".join(san_francisco.COLUMNS))
    required.add_argument("--output", type=Path, required=True, metavar="DIR")
    group = prep.add_argument_group("selection")
    group.add_argument("--longest-side", type=int, default=640, metavar="PX")
    group.add_argument("--overlap-range", type=float, nargs=2, default=list(san_francisco.OVERLAP_RANGE),
                       metavar=("LOW", "HIGH"))
    group.add_argument("--max-pairs", type=int, default=san_francisco.MAX_PAIRS, metavar="N")
    group.add_argument("--max-distance", type=float, default=50.0, metavar="M")
    group.add_argument("--min-distance", type=float, default=1.0, metavar="M")
    group.add_argument("--grid-step", type=int, default=16, metavar="PX")
    group.add_argument("--seed", type=int, default=0, metavar="S")
    prep.set_defaults(run=_prepare_san_francisco)

    from .data import image_sequence, posed_sequence, stereo_rig
    collection_command(commands, "prepare-stereo-rig", stereo_rig, "opencv_stereo", _prepare_stereo_rig,
                       "a stereo rig's chessboard photographs -> posed collection of real photographs",
                       "Calibrate the rig from its board photographs, undistort them and write a COLMAP model and "
                       "the left/right pairs (docs/real_photographs.md).",
                       "folder of the photographs (opencv_stereo: OpenCV's samples/data)")
    collection_command(commands, "prepare-posed-sequence", posed_sequence, "visp_castle", _prepare_posed_sequence,
                       "an image sequence with its camera poses -> posed collection",
                       "Check the poses against the images (SIFT), write the images with a COLMAP model and pairs "
                       "turned by a rotation floor (docs/real_photographs.md).",
                       "folder of the sequence (visp_castle: ViSP-images/mbt-depth/Castle-simu)")
    _, options = collection_command(
        commands, "prepare-image-sequence", image_sequence, "visp_cube", _prepare_image_sequence,
        "an unposed image sequence -> frame pairs with a teacher's F (real multi-view pairs for pre-training)",
        "Write the frames with pairs a few frames apart, F per pair from a shipped matcher's matches, the last "
        "frames held out for validation (docs/pretraining.md: real multi-view pairs).",
        "folder of the sequence (visp_cube: the ViSP-images folder of visp-images-data)")
    _device_option(options, "torch device of the teacher")

    planes, required = _command(
        commands, "prepare-photo-planes",
        "photographs -> posed collection with exact depth (each a plane seen by random cameras)",
        "Render every photograph of a folder as a textured plane from random viewpoints, with depth maps, "
        "a COLMAP model and pairs (docs/pretraining.md: photographs).")
    required.add_argument("--source", required=True, metavar="DIR",
                          help="folder of photographs, or 'skimage' for the photographs scikit-image ships")
    required.add_argument("--output", type=Path, required=True, metavar="DIR")
    group = planes.add_argument_group("options")
    group.add_argument("--views", type=number_argument(integer=True, minimum=2), metavar="N",
                       help="views per photograph (default 6)")
    group.add_argument("--image-size", type=number_argument(integer=True, minimum=16), nargs=2, metavar=("W", "H"),
                       help="view size (default 320 240)")
    group.add_argument("--focal", type=number_argument(above=0), metavar="PX", help="focal length in px (default 250)")
    group.add_argument("--seed", type=int, metavar="S", help="seed of the viewpoints and sensor effects (default 0)")
    planes.set_defaults(run=_prepare_photo_planes)
    return parser


def main(argv=None):
    """Run one command; an error it raises is printed as one line (exit status 1), its traceback only with
    ``--debug`` or the environment variable SCENES_HLOC_DEBUG=1."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "evaluate" and (args.features is None) != (args.matches is None):
        parser.error("evaluate: --features and --matches go together")
    if args.command == "demo" and not args.paper:
        given = [flag for flag, value in (("--ablation", args.ablation), ("--eval-size-row", args.eval_size_row),
                                          ("--lr", args.lr)) if value not in (None, False)]
        if given:
            parser.error(f"demo: {', '.join(given)}: options of the paper's protocol, which runs with --paper")
    try:
        args.run(args)
    except KeyboardInterrupt:
        raise
    except Exception as error:
        if args.debug or os.environ.get("SCENES_HLOC_DEBUG") == "1":
            raise
        message = str(error).strip().strip("'\"") or type(error).__name__
        print(f"scenes-hloc {args.command}: error: {message} ({type(error).__name__}; --debug shows the traceback)",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
