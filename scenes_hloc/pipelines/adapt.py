"""``scenes-hloc adapt``: adapt a matcher to a folder of images in one command (SCENES bootstrapping).

1. pairs: global-descriptor retrieval (``gradient_gem``; NetVLAD with its weights) top-k above a similarity
   floor, plus sequential neighbours for video-like folders, or a given pairs file. The last ``holdout``
   share of the images (in name order: a block of a sequence) is held out: pairs are made within the
   training images and within the held-out ones, never across.
2. supervision: F per pair by RANSAC on a teacher's matches: the base itself (the paper's bootstrapping)
   or any registry matcher (a stronger teacher: beyond the paper); with a COLMAP model, F from its poses
   (weak supervision). Held-out pairs get F the same way: the reference of the guard.
3. fine-tuning: the SCENES losses from the base (``train.loss: distill``: the original correspondence losses on
   the teacher's RANSAC inliers instead, a distillation of the teacher: beyond the paper); the student is scored
   on the held-out pairs against their F (``guard.score``, by default the F-fit uncertainty: per pair the median
   epipolar error over the root of the inlier count) at the start and every ``eval_every`` steps, and the best
   checkpoint is kept, the base included: when no checkpoint beats the base, the output is the base and says so.
4. the control: the same steps with BatchNorm statistics re-estimated and no weight update (``--bn-only``
   makes that the output: a cheap adaptation in its own right, kept only where it beats the base too).
5. ``OUTPUT/model.pt``, ``OUTPUT/adapted.json`` (``{"conf", "weights", ...}``: ``scenes-hloc evaluate --conf
   CONF --weights OUTPUT/model.pt`` and ``match_dense`` use it as it is) and ``report.md`` with its PNGs:
   the held-out measures that need no ground truth (agreement with the held-out F, a pycolmap
   reconstruction of the held-out images) and, with ``eval_model`` / ``eval_pairs``, the relative-pose
   benchmark (over all its pairs, and apart over those among training images and those with a held-out image),
   each for the base, the BatchNorm-only control and the adapted model, and beside them a teacher other than the
   base (its agreement with the held-out F, which were fitted to its own matches, and its pose benchmark), so
   that a user sees where the teacher is the better matcher for their images.

``train.minutes`` (``--minutes N``): a time budget for the whole run instead of ``train.steps``. Before the
fine-tuning, a few real steps of the configured size are timed on the user's pairs (and one guard evaluation);
the steps are what fits in the budget left (``budget_steps``), recorded in ``budget.json`` before training, so
that a resumed run reads its choice back instead of timing again.

Every step resumes: rerunning the same command after a kill continues where it stopped; another configuration
into an existing output folder is refused, naming what changed. Under ``torchrun --nproc_per_node K`` the
supervision is sharded over the ranks and the fine-tuning runs with DistributedDataParallel, as in
``bootstrap`` and ``finetune``; rank 0 makes the pairs and the report. Thresholds in pixels are given for a long
side of 640 and scaled to the images' median long side.
"""
import contextlib
import copy
import json
import math
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from .. import config as config_io
from .. import evaluate, extract_global, logger, match_dense, pairs_from_retrieval, reconstruction
from ..data.depth import relative_transform
from ..geometry import epipolar_errors, fundamental_from_pose
from ..io import atomic_write, check_own_folder, exclusive
from ..io.colmap import posed_images, read_model
from ..io.pairs import parse_pairs, unique_unordered, unwritable_names, write_pairs
from ..io.supervision import read_supervision, write_supervision
from ..matching import match_image_pair, read_image
from ..models import ARCHITECTURES, architecture, get_conf, is_sparse_trainable, load_model
from ..models.checkpoint import read_checkpoint, save_checkpoint
from ..models.wrapper import ADAPT_END_TO_END
from ..training import bootstrap, distributed, trainer
from ..viz import plot_matches

REFERENCE_LONG_SIDE = 640  # the pixel thresholds below are for this long side
MIN_IMAGES = 8
MIN_TRAIN_PAIRS = 4  # supervised training pairs below which there is nothing to learn from
MIN_HOLDOUT_PAIRS = 2  # supervised held-out pairs the guard needs
SUPERVISIONS = {"epipolar": "bootstrap", "distill": "distill"}  # train.loss -> the trainer's supervision of the h5
LOSS_NAMES = {"epipolar": "SCENES' epipolar losses", "distill": "the correspondence losses on the teacher's matches"}
# what adapt writes in its output folder (``check_own_folder``): runs/ holds the trainer's, report/ the rows' measures
WRITES = ("adapt-config.json", "adapted.json", "model.pt", "base.pt", "*.pt.tmp", "report.md", "matches_*.png",
          "pairs-*.txt", "supervision-*.h5", "supervision-*.h5.rank*", "global-feats-*.h5", "runs", "report",
          "budget.json")
# --minutes: the steps timed (after the warm-up ones, which load the data and the network's first buffers), the
# allowance per report row for what is not matching (pycolmap's mapping of the held-out images, loading the
# models), and the share of the training time kept back (the step time varies; checkpoints are written)
WARMUP_STEPS, TIMED_STEPS = 1, 3
MAPPING_S = 15.0
RESERVE = 0.1

ARCHITECTURE = "architecture"  # a train key the base's architecture decides (resolve)
MATCHING = "matching"  # train.long_side: the long side the base's conf matches at (resolve)

confs = {
    "default": {
        "base": {"conf": "scenes", "weights": None},  # the package's default; weights None: the conf's own
        # conf None: the base (bootstrapping); every teacher matches at this long side (the paper's run size)
        "teacher": {"conf": None, "weights": None, "long_side": 640},
        "pairs": {"retrieval": "gradient_gem", "num_matched": 5, "min_score": 0.24, "sequential": 0},
        "holdout": 0.2,
        "bootstrap": {"min_matches": 100, "min_inliers": 20, "ransac_threshold": 2.0},  # px at a long side of 640
        "rounds": 1,  # > 1: iterative bootstrapping, F re-estimated by the student at each round
        # minutes: a time budget for the whole run (None: train.steps); the steps follow from measured step times
        # lr, train_only "architecture": what the base's architecture fine-tunes (its module's ADAPT: every weight
        # at 3e-5 for the networks trained end to end; XFeat-LoFTR's transformer alone at 1e-3); train_only: None
        # (every weight) or parameter-name prefixes; long_side "matching": the base conf's run size; crop N: each
        # step trains on N x N windows cut from the images at long_side (data.crops: the matching scale for the
        # cost of a window), None: on the whole images. Windows of 320 at the matching size were above whole
        # images at 320 on both seeds of a validation scene, for 1.05x the time (docs/adapt.md)
        "train": {"long_side": MATCHING, "crop": 320, "steps": 200, "batch_size": 2, "lr": ARCHITECTURE,
                  "train_only": ARCHITECTURE, "lambda": 0.5, "batchnorm": "frozen", "eval_every": 100, "seed": 0,
                  "minutes": None, "positive_min_conf": 0.0,  # losses.epipolar's: 0, every row gets a positive
                  # {prefix: factor}: trained parameters named so train at lr x factor (the trainer's optim.lr_scale),
                  # e.g. a pretrained backbone's last blocks un-frozen in train_only at a small share of lr
                  "lr_scale": {},
                  "loss": "epipolar"},  # 'epipolar' (SCENES, F alone) or 'distill' (the teacher's inlier matches)
        # threshold: px at a long side of 640; max_pairs: held-out pairs scored; score: an agreement key, the
        # candidate's F-fit uncertainty (median error over the root of the inliers: counts and precision on one
        # scale), kept over the median error by the rule counted on six runs of two validation domains (docs/adapt.md)
        "guard": {"threshold": 2.0, "max_pairs": 8, "score": "fit_uncertainty_px"},
        "bn_only": False,
    },
}

OPEN_KEYS = ("train.lr_scale",)  # sections whose keys are the user's (parameter-name prefixes)
# what a folder did for a key that its record lacks (added since): the default, except where the default changed
RECORD_DEFAULTS = config_io.merge(confs["default"], {"guard": {"score": "inliers"},
                                                    "train": {"train_only": None, "crop": None}},
                                  "adapt record defaults")


def list_collection(image_dir):
    """Sorted image names and their median long side (px)."""
    names = extract_global.list_images(image_dir)
    spaced = unwritable_names(names)
    if spaced:  # found now, not when the first pairs file is written after the retrieval
        raise ValueError(f"{image_dir}: {len(spaced)} image names hold whitespace, which hloc's pairs files use "
                         f"between names: {spaced[:5]}. Rename them.")
    if len(names) < MIN_IMAGES:
        raise ValueError(f"{image_dir} holds {len(names)} images; adapting needs at least {MIN_IMAGES} "
                         "that show the same places from several views.")
    sides = [max(read_image(Path(image_dir) / name, grayscale=True).shape) for name in names[:: max(1, len(names) // 20)]]
    return names, float(np.median(sides))


def split_names(names, holdout):
    """(training names, held-out names): the held-out block is the last ``holdout`` share in name order."""
    count = max(3, int(round(holdout * len(names))))
    return names[:-count], names[-count:]


def sequential_pairs(names, window):
    return [(names[i], names[j]) for i in range(len(names)) for j in range(i + 1, min(i + 1 + window, len(names)))]


def build_pairs(conf, image_dir, subsets, output, pairs_file=None, device=None):
    """{subset: pairs file} with the pairs of each subset of names (retrieval + sequential, or a given file)."""
    files = {}
    if pairs_file is not None:
        given = unique_unordered(parse_pairs(pairs_file))
        for subset, names in subsets.items():
            members = set(names)
            files[subset] = write_pairs(output / f"pairs-{subset}.txt",
                                        [p for p in given if p[0] in members and p[1] in members])
        return files
    options = conf["pairs"]
    descriptors = None
    if options["num_matched"]:
        retrieval = extract_global.confs[options["retrieval"]]
        descriptors = extract_global.main(retrieval, image_dir, output, device=device)
    for subset, names in subsets.items():
        pairs = []
        if descriptors is not None:
            retrieved = output / f"pairs-{subset}-retrieval.txt"
            pairs_from_retrieval.main(descriptors, retrieved, options["num_matched"], query_list=names, db_list=names,
                                      min_score=options["min_score"])
            pairs += parse_pairs(retrieved)
        pairs += sequential_pairs(names, options["sequential"])
        files[subset] = write_pairs(output / f"pairs-{subset}.txt", unique_unordered(pairs))
    return files


def pose_supervision(model, pairs, output):
    """The supervision h5 of ``pairs`` with F from the COLMAP model's poses (pairs of unposed images skipped)."""
    images = posed_images(read_model(model), model)
    results = {}
    for name0, name1 in parse_pairs(pairs):
        if name0 in images and name1 in images:
            T = relative_transform(images[name0], images[name1])
            F = fundamental_from_pose(*(torch.from_numpy(x) for x in (images[name0]["K"], images[name1]["K"],
                                                                       T[:3, :3], T[:3, 3]))).numpy()
            results[(name0, name1)] = (F / np.linalg.norm(F), 0, 0, True, None)
    with atomic_write(output) as tmp:
        write_supervision(tmp, results)
    return output


def supervise(conf, image_dir, pairs, output, teacher, model=None, device=None):
    """{pair: F} of the accepted pairs of a pairs file (also in the supervision h5 ``output``), from poses or
    from the teacher."""
    if model is not None:
        if distributed.is_main():
            pose_supervision(model, pairs, output)
        distributed.barrier()
    else:
        bootstrap.main(conf["bootstrap"], bootstrap.teacher_matcher(teacher), image_dir, pairs, output, device=device)
    return read_supervision(output)


def finetune_config(conf, output, image_dir, image_size, update):
    """The trainer config of the adapted model (update 'weights') or of the BatchNorm-only control."""
    train = conf["train"]
    config = {
        "seed": train["seed"], "output": str(output / "runs" / ("bn_only" if update == "batchnorm" else "adapted")),
        "model": {"conf": conf["base"]["conf"], "weights": conf["base"]["weights"], "train_pad_num_gt_min": 100},
        "data": {"image_size": image_size, "crop": [train["crop"]] * 2 if train["crop"] else None,
                 "train": [{"collection": str(output), "images": str(Path(image_dir).resolve()),
                            "pairs": "pairs-train.txt", "supervision": SUPERVISIONS[train["loss"]],
                            "bootstrap": "supervision-train.h5"}]},
        "loss": {"lambda": train["lambda"], "coarse_loss": "bce", "positive_min_conf": train["positive_min_conf"]},
        "optim": {"lr": train["lr"], "weight_decay": 0.01, "batch_size": train["batch_size"], "steps": train["steps"],
                  "warmup_steps": min(20, train["steps"] // 5), "grad_clip": 0.5, "precision": "bf16",
                  "update": update, "batchnorm": train["batchnorm"],
                  # the control re-estimates every BatchNorm layer's statistics: no part of it is frozen
                  "train_only": train["train_only"] if update == "weights" else None,
                  "lr_scale": train["lr_scale"] if update == "weights" else {}},
        "schedule": {"checkpoint_every": train["eval_every"], "log_every": 10, "eval_every": 0},
        "bootstrap": conf["bootstrap"],
    }
    if update == "weights":
        config["data"]["eval"] = {"collection": str(output), "images": str(Path(image_dir).resolve()),
                                  "pairs": "pairs-holdout-scored.txt", "supervision": "bootstrap",
                                  "bootstrap": "supervision-holdout.h5", "max_pairs": conf["guard"]["max_pairs"],
                                  "threshold": conf["guard"]["threshold"],
                                  "min_inliers": conf["bootstrap"]["min_inliers"]}
        config["schedule"].update(eval_every=train["eval_every"], keep_best=conf["guard"]["score"])
        every = round_length(conf)
        if every:
            config["schedule"].update(bootstrap_every=every, bootstrap_long_side=conf["teacher"]["long_side"])
    return config


def round_length(conf):
    """Steps between the student's re-estimations of F (iterative bootstrapping); 0 for a single round."""
    if conf["rounds"] > 1 and conf["supervision"] == "bootstrap":
        return math.ceil(conf["train"]["steps"] / conf["rounds"])
    return 0


def separate_teacher(conf):
    """Whether F came from a teacher other than the base itself (the report then has a teacher row)."""
    if conf["supervision"] != "bootstrap":
        return False

    def matcher(role):
        weights = conf[role]["weights"] or get_conf(conf[role]["conf"])["model"].get("weights")
        return conf[role]["conf"], weights and str(Path(weights).resolve())
    return matcher("teacher") != matcher("base")


def time_steps(conf, output, image_dir, image_size, update, device=None):
    """Seconds per trainer step on the user's pairs at the configured size and batch: ``WARMUP_STEPS`` +
    ``TIMED_STEPS`` real steps of the fine-tuning (update 'weights') or of the control ('batchnorm') into
    ``runs/timing-<update>``, the median of the timed ones as the trainer's log measured them (the batch's loading
    included). A rerun finds the finished steps and reads their log back. None on ranks other than 0."""
    probe = copy.deepcopy(conf)
    probe["train"]["steps"] = WARMUP_STEPS + TIMED_STEPS
    config = finetune_config(probe, output, image_dir, image_size, update)
    config["output"] = str(output / "runs" / f"timing-{update}")
    config["data"].pop("eval", None)  # the guard's evaluation is timed apart (``measure_costs``)
    config["schedule"] = {"checkpoint_every": probe["train"]["steps"], "log_every": 1, "eval_every": 0}
    trainer.main(config, resume=True, device=device)
    if not distributed.is_main():
        return None
    world_size = torch.distributed.get_world_size() if torch.distributed.is_initialized() else 1
    records = [r for r in trainer._read_log(Path(config["output"]) / "log.jsonl")
               if r["kind"] == "train" and r["step"] > WARMUP_STEPS]
    # log_every 1: each record's rate is the batch over the seconds of its one step
    return float(np.median([conf["train"]["batch_size"] * world_size / r["pairs_per_s"] for r in records]))


def measure_costs(conf, output, image_dir, image_size, base_weights, holdout_reference, device=None):
    """What a time budget is split by, measured on the user's images: seconds per fine-tuning step and per control
    step (None where the run has none) and of one guard evaluation (the base's agreement with the scored held-out
    F, as the guard scores step 0; kept as the report's measure of the base, which ``--bn-only`` reads). Collective
    under torchrun (the timed steps); the evaluation is rank 0's, and only rank 0's dict holds the seconds."""
    measured = {"warmup_steps": WARMUP_STEPS, "timed_steps": TIMED_STEPS, "image_size": image_size,
                "step_s": None, "control_step_s": None}
    if not conf["bn_only"]:
        measured["step_s"] = time_steps(conf, output, image_dir, image_size, "weights", device)
    if not is_sparse_trainable(conf["base"]["conf"]):
        measured["control_step_s"] = time_steps(conf, output, image_dir, image_size, "batchnorm", device)
    if distributed.is_main():
        scored = dict(sorted(holdout_reference.items())[:conf["guard"]["max_pairs"]])
        tic = time.perf_counter()
        evaluate.agreement(image_dir, scored, conf["base"]["conf"], base_weights, conf["guard"]["threshold"],
                           conf["bootstrap"]["min_inliers"], output=output / "report" / "base" / "agreement.json",
                           device=device)
        measured.update(evaluation_s=time.perf_counter() - tic, evaluated_pairs=len(scored))
    return measured


def budget_steps(conf, spent_s, measured, counts):
    """The steps that fit in ``train.minutes`` for the whole run, and how the budget was split (a dict).

    The budget covers the whole command. What it has spent so far (the pairs, the supervision, the timing itself)
    is measured; what follows is estimated from the measured times:
    - per step: a fine-tuning step and a control step (the same-steps control), and the guard's share of an
      evaluation every ``eval_every`` steps;
    - once: the guard's evaluation of the base at step 0; with ``rounds`` > 1 the student's re-estimations of F
      (matching every training pair, at the guard's per-pair cost: the base's run size, an upper bound where the
      teacher's long side is smaller);
    - the report: per row the SfM of the held-out images (a matching of the scored pairs and ``MAPPING_S``), the
      agreements the guard did not score (the control's, a separate teacher's: one evaluation each), the two
      pictures and, with an ``eval_model``, the pose benchmark's pairs of every row.
    ``RESERVE`` of what is left is kept back; the rest over the cost of a step gives the steps, rounded down to a
    multiple of ``eval_every`` (the guard's checkpoints). Fewer than ``eval_every`` steps: a ValueError naming the
    fewest minutes that fit them.

    measured: ``measure_costs``; counts: {"train_pairs": pairs listed for training, "eval_pairs": the pose
    benchmark's (0 without one)}.
    """
    train = conf["train"]
    every, budget_s = train["eval_every"], 60.0 * train["minutes"]
    evaluation_s = measured["evaluation_s"]
    pair_s = evaluation_s / max(1, measured["evaluated_pairs"])
    control = measured["control_step_s"] is not None
    guarded = not conf["bn_only"]
    teacher = separate_teacher(conf)
    rows = 1 + control + guarded
    step_s = (measured["step_s"] or 0.0) + (measured["control_step_s"] or 0.0)
    per_step_s = step_s + (evaluation_s / every if guarded else 0.0)
    rounds = conf["rounds"] - 1 if conf["rounds"] > 1 and conf["supervision"] == "bootstrap" else 0
    allowance = {
        "guard_start_s": evaluation_s if guarded else 0.0,
        "rounds_s": rounds * counts["train_pairs"] * pair_s,
        "report_s": (rows * (evaluation_s + MAPPING_S) + (control + teacher) * evaluation_s + 2 * pair_s
                     + (rows + teacher) * counts["eval_pairs"] * pair_s),
    }
    fixed_s = spent_s + sum(allowance.values())
    training_s = (budget_s - fixed_s) * (1 - RESERVE)
    fits = max(0, int(training_s // per_step_s)) if per_step_s > 0 else 0
    steps = fits // every * every
    if steps < every:
        minimum = math.ceil((fixed_s + every * per_step_s / (1 - RESERVE)) / 6) / 10
        raise ValueError(
            f"--minutes {train['minutes']:g} is too little for these images: {spent_s / 60:.1f} min went to the "
            f"pairs, the supervision and the timing, the guard's first evaluation, the rounds and the report need "
            f"about {(fixed_s - spent_s) / 60:.1f} min, and the fewest steps the guard scores (train.eval_every "
            f"{every}) about {every * per_step_s / 60:.1f} min at {per_step_s:.2f} s per step (measured at "
            f"{measured['image_size'][0]}x{measured['image_size'][1]}). Give at least --minutes {minimum:g} (rerun "
            "into the same output folder: the pairs and the supervision are kept), a smaller --long-side or a "
            "smaller train.eval_every.")
    allowance["reserve_s"] = (budget_s - fixed_s) * RESERVE
    return {"minutes": train["minutes"], "budget_s": budget_s, "spent_s": spent_s, "measured": measured,
            "allowance": allowance, "per_step_s": per_step_s, "fits_steps": fits, "steps": steps,
            "estimated_total_s": fixed_s + steps * per_step_s}


def timed_budget(conf, output, image_dir, image_size, base_weights, holdout_reference, counts, started, device=None):
    """The plan of ``budget_steps`` for this folder: read back from ``budget.json`` where an earlier call of the
    command chose it (a resumed run keeps its steps), else measured, chosen and recorded there before training."""
    path = output / "budget.json"
    if path.exists():
        return json.loads(path.read_text())
    measured = measure_costs(conf, output, image_dir, image_size, base_weights, holdout_reference, device)
    refusal = None
    if distributed.is_main():
        try:
            plan = budget_steps(conf, time.perf_counter() - started, measured, counts)
        except ValueError as error:
            refusal = error
        else:
            with atomic_write(path) as tmp:
                tmp.write_text(json.dumps(plan, indent=1))
    distributed.barrier()
    if refusal is not None:
        raise refusal
    if not path.exists():
        raise ValueError(f"rank 0 chose no steps for --minutes {conf['train']['minutes']:g}: see its message.")
    return json.loads(path.read_text())


def budget_text(plan, conf):
    """The report's account of a time budget's split."""
    measured, allowance = plan["measured"], plan["allowance"]
    size = "x".join(map(str, measured["image_size"]))
    timed = ", ".join(f"{measured[key]:.2f} s per {what} step" for key, what in
                      (("step_s", "fine-tuning"), ("control_step_s", "control")) if measured[key] is not None)
    return (f"Time budget: --minutes {plan['minutes']:g} ({plan['budget_s']:.0f} s) for the whole run. The pairs, "
            f"the supervision and the timing took {plan['spent_s'] / 60:.1f} min; measured on the images at {size} "
            f"({measured['timed_steps']} steps after {measured['warmup_steps']} warm-up): {timed}, "
            f"{measured['evaluation_s']:.1f} s per guard evaluation ({measured['evaluated_pairs']} held-out pairs). "
            f"Kept for the guard's first evaluation {allowance['guard_start_s'] / 60:.1f} min, for the rounds "
            f"{allowance['rounds_s'] / 60:.1f} min, for the report {allowance['report_s'] / 60:.1f} min, and "
            f"{allowance['reserve_s'] / 60:.1f} min in reserve ({RESERVE:.0%} of the rest): {plan['fits_steps']} "
            f"steps fit at {plan['per_step_s']:.2f} s each (the control's and the guard's share included), "
            f"**{plan['steps']} steps chosen** (a multiple of the guard's eval_every, "
            f"{conf['train']['eval_every']}), the run estimated at {plan['estimated_total_s'] / 60:.1f} min.")


def training_size(long_side, image_dir, names):
    """[W, H]: the long side given, the median aspect of the images, both multiples of 32."""
    shapes = [read_image(Path(image_dir) / name, grayscale=True).shape for name in names[:: max(1, len(names) // 20)]]
    aspect = float(np.median([h / w for h, w in shapes]))
    short = max(32, int(round(long_side * min(aspect, 1 / aspect) / 32)) * 32)
    return [long_side, short] if aspect <= 1 else [short, long_side]


def dense_conf(matcher_conf, weights):
    """The match_dense conf of a registry matcher with these weights, at the registry conf's run size."""
    dense = copy.deepcopy(match_dense.confs["scenes_base"])
    registry = get_conf(matcher_conf)
    dense["model"].update(conf=matcher_conf, weights=str(weights))
    if is_sparse_trainable(matcher_conf):  # LightGlue has no coarse threshold, and its detector reads colour
        dense["model"]["match_threshold"] = None
    dense["preprocessing"].update(resize_max=registry["preprocessing"]["resize_max"],
                                  grayscale=registry["preprocessing"]["grayscale"])
    return dense


def sfm_summary(output, image_dir, pairs, names, matcher_conf, weights, device=None):
    """hloc-format matching of the held-out pairs, then a pycolmap reconstruction of the held-out images."""
    features, matches = match_dense.main(dense_conf(matcher_conf, weights), pairs, image_dir, export_dir=output,
                                         device=device)
    # one thread: a few images, and the report's rows then repeat (several threads can change the model)
    model = reconstruction.main(output, image_dir, pairs, features, matches, image_list=names,
                                camera_mode=reconstruction.pycolmap.CameraMode.AUTO, mapper_options={"num_threads": 1})
    if model is None:
        return {"images": len(names), "registered": 0, "points": 0, "track_length": None, "reprojection_error_px": None}
    return {"images": len(names), "registered": model.num_reg_images(), "points": model.num_points3D(),
            "track_length": model.compute_mean_track_length(),
            "reprojection_error_px": model.compute_mean_reprojection_error()}


def cached(path, compute):
    """JSON of ``path``, computed and written (atomically) if it is missing."""
    if path.exists():
        return json.loads(path.read_text())
    value = compute()
    with atomic_write(path) as tmp:
        tmp.write_text(json.dumps(value, indent=1))
    return value


def pose_by_subset(measured, holdout_names):
    """The pose benchmark's summary over all its pairs, with ``subsets``: the summaries over the pairs among
    training images and over those with a held-out image (None where there are none). The fine-tuning saw the
    training images and the guard sees only the held-out ones, so the two can disagree."""
    held_out = set(holdout_names)
    split = {"training": [], "held_out": []}
    for row in measured["pairs"]:
        split["held_out" if held_out & set(row["pair"].split(" ")) else "training"].append(row)
    return {**{k: v for k, v in measured.items() if k != "pairs"},
            "subsets": {name: evaluate.summarize(rows) if rows else None for name, rows in split.items()}}


def match_picture(path, image_dir, pair, F, matcher_conf, weights, threshold, title):
    image0, image1 = (read_image(Path(image_dir) / name) for name in pair)
    conf = get_conf(matcher_conf, weights=str(weights))
    kpts0, kpts1, _ = match_image_pair(load_model(conf["model"]), image0, image1, conf["preprocessing"])
    plot_matches(path, image0, image1, kpts0, kpts1, epipolar_errors(kpts0, kpts1, F), threshold, title=title)


def row_label(name, row):
    return f"{name} ({row['matcher']})" if "matcher" in row else name


def teacher_row(conf, image_dir, output, holdout, eval_model, eval_pairs, holdout_names, device=None):
    """The teacher's measures beside the rows: its agreement with the held-out F and, with ``eval_model``, its
    pose benchmark, each as its registry conf runs it (its run size: as a user would match with it, not at the
    supervision's long side). Its SfM is not made."""
    teacher, folder = conf["teacher"], output / "report" / "teacher"
    held = cached(folder / "agreement.json", lambda: evaluate.agreement(
        image_dir, holdout, teacher["conf"], teacher["weights"], conf["guard"]["threshold"],
        conf["bootstrap"]["min_inliers"], device=device))
    row = {"matcher": teacher["conf"], "weights": teacher["weights"],
           "agreement": {k: held.get(k) for k in evaluate.AGREEMENT_KEYS}, "sfm": None}
    if eval_model is not None:
        pose_file = folder / "pose.json"
        measured = json.loads(pose_file.read_text()) if pose_file.exists() else evaluate.main(
            image_dir, eval_model, eval_pairs, conf=teacher["conf"], weights=teacher["weights"], output=pose_file,
            device=device)
        row["pose"] = pose_by_subset(measured, holdout_names)
    return row


def teacher_text(conf, rows, selected, source):
    """The report's line on the teacher: how far the output is from it, and where the teacher is the better
    matcher for these images. By AUC@10 where both have the pose benchmark, else by the guard's score."""
    if conf["supervision"] != "bootstrap":
        return f"F came from {source}: there is no teacher to compare with."
    if "teacher" not in rows:
        return ("The teacher is the base itself (bootstrapping, as in the paper): its agreement with the held-out F "
                "is the base row's.")
    name, teacher, output = conf["teacher"]["conf"], rows["teacher"], rows[selected]
    score = conf["guard"]["score"]
    if "pose" in teacher and "pose" in output:
        key, theirs, ours = "AUC@10", teacher["pose"]["auc@10"], output["pose"]["auc@10"]
        better = theirs > ours
    else:
        key, theirs, ours = f"held-out {score}", teacher["agreement"][score], output["agreement"][score]
        better = evaluate.better(score, theirs, ours)
    shown = (lambda value: "none" if value is None else format(value, ".4g"))
    compared = f"{key}: the teacher {shown(theirs)}, the output {shown(ours)}"
    caveat = (f"The held-out F were fitted to the teacher's own matches (at a long side of "
              f"{conf['teacher']['long_side']}), which favours it on the agreement measures"
              + ("; the pose benchmark does not." if key == "AUC@10" else
                 ": --eval-model and --eval-pairs add a pose benchmark that does not."))
    if better:
        return (f"**The teacher {name} matches these images better than the adapted model** (the output: {selected}; "
                f"{compared}): use it (`--conf {name}`), or give the adaptation more (a larger --minutes or --steps, "
                f"a larger --long-side). {caveat}")
    return f"The output ({selected}) matches these images at least as well as its teacher {name} ({compared}). {caveat}"


def report_table(rows):
    """Markdown table of the measures of every row."""
    lines = ["| model | agreement (%) | inliers / pair | inlier ratio (%) | matches / pair | median error (px) | "
             "fit uncertainty (px) | SfM registered | points | track length | reproj. error (px) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    fmt = (lambda v, spec: "–" if v is None else format(v, spec))
    for name, row in rows.items():
        held, sfm = row["agreement"], row["sfm"]
        structure = ("– | – | – | –" if sfm is None else  # a teacher's row: its SfM is not made
                     f"{sfm['registered']}/{sfm['images']} | {sfm['points']} | "
                     f"{fmt(sfm['track_length'], '.2f')} | {fmt(sfm['reprojection_error_px'], '.2f')}")
        lines.append(f"| {row_label(name, row)} | {held['agreement']:.1f} | {held['inliers']:.1f} | "
                     f"{held['inlier_ratio']:.1f} | {held['matches']:.1f} | {fmt(held['median_error_px'], '.3f')} | "
                     f"{fmt(held['fit_uncertainty_px'], '.4f')} | {structure} |")
    if all("pose" in row for row in rows.values()):
        subsets = next(iter(rows.values()))["pose"]["subsets"]
        count = (lambda name: subsets[name]["n_pairs"] if subsets[name] else 0)
        lines += ["", f"| model | AUC@5 | AUC@10 | AUC@20 | P (%) | AUC@10, pairs among training images "
                      f"({count('training')}) | AUC@10, pairs with a held-out image ({count('held_out')}) |",
                  "|---|---|---|---|---|---|---|"]
        for name, row in rows.items():
            pose = row["pose"]
            by_subset = " | ".join(fmt(subset and subset["auc@10"], ".1f") for subset in pose["subsets"].values())
            lines.append(f"| {row_label(name, row)} | {pose['auc@5']:.1f} | {pose['auc@10']:.1f} "
                         f"| {pose['auc@20']:.1f} | {pose['precision']:.1f} | {by_subset} |")
    return "\n".join(lines)


def base_checkpoint(conf, output):
    """The base's weights as a file: its checkpoint, or for a sparse conf's bundled weights their export."""
    if conf["base"]["weights"] is not None:
        return Path(conf["base"]["weights"])
    path = output / "base.pt"
    if distributed.is_main() and not path.exists():
        name = conf["base"]["conf"]
        save_checkpoint(path, load_model(get_conf(name)["model"], "cpu"), name, "lightglue")
    distributed.barrier()
    return path


def resolve(conf, teacher_conf, model):
    """The configuration with its defaults filled in: base weights, teacher, supervision, what the base's
    architecture fine-tunes and the long side it matches at."""
    conf = copy.deepcopy(conf)
    sparse = is_sparse_trainable(conf["base"]["conf"])
    if sparse and conf["bn_only"]:
        raise config_io.ConfigError(f"--bn-only re-estimates BatchNorm statistics, and '{conf['base']['conf']}' has "
                                    "none to adapt (LightGlue on a frozen detector).")
    if conf["base"]["weights"] is None:
        conf["base"]["weights"] = get_conf(conf["base"]["conf"])["model"].get("weights")
    if conf["base"]["weights"] is not None or not sparse:  # a sparse conf without weights: its bundled ones
        if conf["base"]["weights"] is None or not Path(conf["base"]["weights"]).is_file():
            raise FileNotFoundError(f"Base weights {conf['base']['weights']} of '{conf['base']['conf']}' do not "
                                    "exist; pass the checkpoint (--weights).")
        conf["base"]["weights"] = str(Path(conf["base"]["weights"]).resolve())
    if teacher_conf is None or teacher_conf.get("conf") is None:
        conf["teacher"].update(conf["base"])
    model_name = get_conf(conf["base"]["conf"])["model"]["name"]
    fine_tuned = architecture(model_name).ADAPT if model_name in ARCHITECTURES else ADAPT_END_TO_END
    for key in ("lr", "train_only"):
        if conf["train"][key] == ARCHITECTURE:
            conf["train"][key] = copy.deepcopy(fine_tuned[key])
    if conf["train"]["long_side"] == MATCHING:
        conf["train"]["long_side"] = get_conf(conf["base"]["conf"])["preprocessing"]["resize_max"]
    conf["supervision"] = "pose" if model is not None else "bootstrap"
    if conf["train"]["loss"] == "distill" and (model is not None or sparse):
        raise config_io.ConfigError(
            "train.loss 'distill' learns the teacher's matches with the detector-free networks' correspondence losses; "
            + (f"with a COLMAP model ({model}) F comes from its poses and there are no matches." if model is not None
               else f"'{conf['base']['conf']}' is trained with its epipolar loss only."))
    return conf


def check_weights(conf):
    """Load the base and the teacher once before any work: a wrong checkpoint (not one, or another architecture's)
    is refused at once, not after the retrieval, where they first match."""
    for name, weights in dict.fromkeys((conf[role]["conf"], conf[role]["weights"]) for role in ("base", "teacher")):
        load_model(get_conf(name, weights=weights)["model"], "cpu")


def check_crop(conf, image_dir, size):
    """Refuse training windows larger than the images at the training long side (``size``: ``training_size``)."""
    crop = conf["train"]["crop"]
    if crop is not None and crop > min(size):
        raise config_io.ConfigError(
            f"adapt conf: 'train.crop' {crop} does not fit the images of {image_dir} at a long side of "
            f"{conf['train']['long_side']} ({size[0]}x{size[1]}): give a larger --long-side, a smaller --crop, or "
            "--crop 0 (the whole images).")


def check(conf, source="adapt conf"):
    number = config_io.check_number
    number(conf["holdout"], "holdout", source, above=0, maximum=0.5)
    number(conf["rounds"], "rounds", source, integer=True, minimum=1)
    number(conf["pairs"]["num_matched"], "pairs.num_matched", source, integer=True, minimum=0)
    number(conf["pairs"]["sequential"], "pairs.sequential", source, integer=True, minimum=0)
    number(conf["guard"]["threshold"], "guard.threshold", source, above=0)
    number(conf["guard"]["max_pairs"], "guard.max_pairs", source, integer=True, minimum=1)
    if conf["guard"]["score"] not in evaluate.AGREEMENT_SCORES:
        raise config_io.ConfigError(f"{source}: 'guard.score' must be one of {list(evaluate.AGREEMENT_SCORES)}, got "
                                    f"{conf['guard']['score']!r}.")
    if conf["train"]["long_side"] != MATCHING:
        number(conf["train"]["long_side"], "train.long_side", source, integer=True, minimum=64)
    if conf["train"]["crop"] is not None:
        number(conf["train"]["crop"], "train.crop", source, integer=True, minimum=64)
    number(conf["teacher"]["long_side"], "teacher.long_side", source, integer=True, minimum=64)
    number(conf["train"]["eval_every"], "train.eval_every", source, integer=True, minimum=1)
    if conf["train"]["lr"] != ARCHITECTURE:
        number(conf["train"]["lr"], "train.lr", source, minimum=0)
    train_only = conf["train"]["train_only"]
    prefixes = isinstance(train_only, list) and train_only and all(isinstance(p, str) and p for p in train_only)
    if train_only not in (ARCHITECTURE, None) and not prefixes:
        raise config_io.ConfigError(f"{source}: 'train.train_only' must be '{ARCHITECTURE}' (what the base's "
                                    "architecture fine-tunes), null (every weight) or a list of parameter-name "
                                    f"prefixes, got {train_only!r}.")
    if conf["train"]["minutes"] is not None:
        number(conf["train"]["minutes"], "train.minutes", source, above=0)
    number(conf["train"]["positive_min_conf"], "train.positive_min_conf", source, minimum=0, maximum=1)
    config_io.check_prefix_factors(conf["train"]["lr_scale"], "train.lr_scale", source)
    if conf["train"]["loss"] not in SUPERVISIONS:
        raise config_io.ConfigError(f"{source}: 'train.loss' must be one of {sorted(SUPERVISIONS)}, got "
                                    f"{conf['train']['loss']!r}.")
    if conf["train"]["loss"] == "distill" and conf["rounds"] > 1:
        raise config_io.ConfigError(f"{source}: 'rounds' > 1 re-estimates F with the student, and train.loss "
                                    "'distill' learns the fixed teacher's matches; use one of them.")
    if conf["bn_only"] and conf["rounds"] > 1:
        raise config_io.ConfigError(f"{source}: 'rounds' > 1 re-estimates F with the student, and bn_only trains "
                                    "none (BatchNorm statistics only); use one of them.")
    if conf["pairs"]["retrieval"] not in extract_global.confs:
        raise config_io.ConfigError(f"{source}: 'pairs.retrieval' must be one of {sorted(extract_global.confs)}, "
                                    f"got {conf['pairs']['retrieval']!r}.")
    if not conf["pairs"]["num_matched"] and not conf["pairs"]["sequential"]:
        raise config_io.ConfigError(f"{source}: no pairs: give pairs.num_matched (retrieval) or pairs.sequential.")


def main(conf, image_dir, output, pairs=None, model=None, eval_model=None, eval_pairs=None, device=None):
    """Adapt ``conf["base"]`` to the images of ``image_dir`` into ``output``; returns the adapted.json dict.

    conf: a name of ``confs`` or overrides of its keys; pairs: an hloc pairs file to train on instead of
    retrieval; model: a COLMAP model of (some of) the images, for F from poses; eval_model + eval_pairs:
    the relative-pose benchmark of the report.
    """
    start = time.perf_counter()
    overrides = confs[conf] if isinstance(conf, str) else conf
    conf = config_io.merge(confs["default"], overrides, "adapt conf", OPEN_KEYS)
    check(conf)
    given = overrides.get("train") or {}
    if given.get("minutes") is not None and "steps" in given:
        raise config_io.ConfigError("adapt conf: give train.steps (--steps) or train.minutes (--minutes), not both: "
                                    "with a time budget the steps follow from the measured step time.")
    if (eval_model is None) != (eval_pairs is None):
        raise ValueError("eval_model and eval_pairs go together (the relative-pose benchmark of the report).")
    image_dir, output = Path(image_dir), Path(output)
    if not image_dir.is_dir():
        raise FileNotFoundError(f"Image folder {image_dir} does not exist.")
    conf = resolve(conf, overrides.get("teacher"), model)
    check_own_folder(output, "scenes-hloc adapt", WRITES, inputs=(image_dir, pairs, model, eval_model, eval_pairs))
    # the inputs are checked before the folder records its configuration: a refused run leaves no record that
    # would refuse its rerun with other settings
    collection = list_collection(image_dir)
    image_size = training_size(conf["train"]["long_side"], image_dir, split_names(collection[0], conf["holdout"])[0])
    check_crop(conf, image_dir, image_size)
    check_weights(conf)
    inputs = {"images": str(image_dir.resolve()), "pairs": pairs and str(Path(pairs).resolve()),
              "model": model and str(Path(model).resolve())}
    output.mkdir(parents=True, exist_ok=True)
    _, _, device = distributed.setup(device)
    # one run per output folder: rank 0 holds the lock, the other ranks follow its barriers
    with exclusive([output / "adapted.json"], timeout=0) if distributed.is_main() else contextlib.nullcontext():
        recorded = output / "adapt-config.json"
        current = json.loads(json.dumps({"conf": conf, "inputs": inputs}))
        if recorded.exists():
            previous = json.loads(recorded.read_text())
            # a time budget may change until it has chosen the steps (budget.json): a budget refused as too small
            # is raised in the same folder, keeping its pairs and supervision
            budgets = (previous["conf"]["train"].get("minutes"), conf["train"]["minutes"])
            ignore = (("conf.train.minutes",) if None not in budgets and not (output / "budget.json").exists()
                      else ())
            # a key the folder's record lacks and the conf holds at its default is an option added since
            config_io.check_unchanged(previous, current, str(recorded), ignore, defaults={"conf": RECORD_DEFAULTS})
        distributed.barrier()
        if distributed.is_main():
            with atomic_write(recorded) as tmp:
                tmp.write_text(json.dumps(current, indent=1))
        _adapt(conf, image_dir, collection, image_size, output, pairs, model, eval_model, eval_pairs, device, start)
        distributed.barrier()
    logger.info("Adapted in %.1f min: %s", (time.perf_counter() - start) / 60, output / "adapted.json")
    return json.loads((output / "adapted.json").read_text())


def _adapt(conf, image_dir, collection, image_size, output, pairs, model, eval_model, eval_pairs, device,
           started=None):
    """collection: ``list_collection(image_dir)``; image_size: the training images' [W, H] (``training_size`` of
    the training names); started: ``time.perf_counter()`` when the command began (what a time budget has spent
    before this call's work)."""
    start = time.perf_counter()
    started = start if started is None else started

    def lap(step):
        logger.info("Adapt: %s (%.1f min)", step, (time.perf_counter() - start) / 60)

    names, long_side = collection
    scale = long_side / REFERENCE_LONG_SIDE
    conf = copy.deepcopy(conf)
    conf["bootstrap"]["ransac_threshold"] *= scale
    conf["guard"]["threshold"] *= scale
    train_names, holdout_names = split_names(names, conf["holdout"])
    subsets = {"train": train_names, "holdout": holdout_names}
    if distributed.is_main():
        build_pairs(conf, image_dir, subsets, output, pairs, device)
    distributed.barrier()
    files = {subset: output / f"pairs-{subset}.txt" for subset in subsets}

    # 2. supervision of the training pairs and of the held-out pairs
    reference = {}
    for subset in ("train", "holdout"):
        if not parse_pairs(files[subset]):
            raise ValueError(f"No {subset} pairs among the {len(train_names if subset == 'train' else holdout_names)} "
                             f"{subset} images of {image_dir} (retrieval floor {conf['pairs']['min_score']}); give "
                             "--sequential N for an image sequence, or --pairs.")
        reference[subset] = supervise(conf, image_dir, files[subset], output / f"supervision-{subset}.h5",
                                      conf["teacher"], model, device)
    source = "the poses of " + str(model) if model is not None else f"the teacher '{conf['teacher']['conf']}'"
    for subset, minimum in (("train", MIN_TRAIN_PAIRS), ("holdout", MIN_HOLDOUT_PAIRS)):
        listed = len(parse_pairs(files[subset]))
        logger.info("Supervision: %s gave F for %d of %d %s pairs", source, len(reference[subset]), listed, subset)
        if len(reference[subset]) < minimum:
            raise ValueError(
                f"{source} gave F for only {len(reference[subset])} of the {listed} {subset} pairs of {image_dir} "
                f"(at least {minimum} needed; bootstrapping keeps pairs with >= {conf['bootstrap']['min_matches']} "
                f"matches and >= {conf['bootstrap']['min_inliers']} inliers): do the images share views? A stronger "
                "--teacher, --sequential N, more retrieval pairs or lower --min-matches may help.")

    lap("pairs and supervision")
    # the held-out pairs the guard and the report score: the first supervised ones
    if distributed.is_main():
        write_pairs(output / "pairs-holdout-scored.txt", sorted(reference["holdout"])[:conf["guard"]["max_pairs"]])

    # 3-4. fine-tuning with the guard, and the BatchNorm-only control
    weights = {"base": base_checkpoint(conf, output)}
    budget = None
    if conf["train"]["minutes"] is not None:
        counts = {"train_pairs": len(parse_pairs(files["train"])),
                  "eval_pairs": len(parse_pairs(eval_pairs)) if eval_pairs is not None else 0}
        budget = timed_budget(conf, output, image_dir, image_size, weights["base"], reference["holdout"], counts,
                              started, device)
        conf["train"]["steps"] = budget["steps"]
        lap(f"timing: {budget['steps']} steps fit in {conf['train']['minutes']:g} min")
    if not is_sparse_trainable(conf["base"]["conf"]):
        weights["bn_only"] = trainer.main(finetune_config(conf, output, image_dir, image_size, "batchnorm"),
                                          resume=True, device=device)
        lap("BatchNorm-only control")
    scores, best_step = {}, None  # rows the guard scored: the base at step 0, the adapted model at its best step
    if not conf["bn_only"]:
        config = finetune_config(conf, output, image_dir, image_size, "weights")
        trainer.main(config, resume=True, device=device)
        run = Path(config["output"])
        best_step = trainer.best_evaluation(run, conf["guard"]["score"])[0]
        weights["adapted"] = run / "best.pt"
        scores = {"base": run / "eval" / "step000000.json", "adapted": run / "eval" / f"step{best_step:06d}.json"}

    lap("fine-tuning with the guard")
    if distributed.is_main():
        run = {"names": names, "subsets": subsets, "files": files, "reference": reference, "source": source,
               "image_size": image_size, "weights": weights, "scores": scores, "best_step": best_step,
               "budget": budget}
        report(conf, image_dir, output, run, eval_model, eval_pairs, device, lap)


def report(conf, image_dir, output, run, eval_model, eval_pairs, device, lap):
    """The held-out measures of every row, the guard's choice into model.pt, report.md and adapted.json.

    run: what the steps before found and made (names, subsets, files, reference F's, weights of every row, the
    guard's scores and best step)."""
    names, files, reference, source = run["names"], run["files"], run["reference"], run["source"]
    train_names, holdout_names = run["subsets"]["train"], run["subsets"]["holdout"]
    image_size, weights, scores, best_step = run["image_size"], run["weights"], run["scores"], run["best_step"]
    holdout = dict(sorted(reference["holdout"].items())[:conf["guard"]["max_pairs"]])
    scored = output / "pairs-holdout-scored.txt"
    base_conf = conf["base"]["conf"]
    paired = sorted({name for pair in holdout for name in pair})  # what SfM of the scored pairs can register
    rows = {}
    for row, row_weights in weights.items():
        folder = output / "report" / row
        held = cached(scores.get(row, folder / "agreement.json"), lambda: evaluate.agreement(
            image_dir, holdout, base_conf, row_weights, conf["guard"]["threshold"], conf["bootstrap"]["min_inliers"],
            device=device))
        rows[row] = {
            "agreement": {k: held.get(k) for k in evaluate.AGREEMENT_KEYS},  # scores of older folders: absent
            "sfm": cached(folder / "sfm.json", lambda: sfm_summary(folder / "sfm", image_dir, scored, paired,
                                                                    base_conf, row_weights, device)),
        }
        lap(f"held-out measures of {row}")
        if eval_model is not None:
            pose_file = folder / "pose.json"
            measured = json.loads(pose_file.read_text()) if pose_file.exists() else {}
            if "pairs" not in measured:  # folders from before the split by subset kept the summary alone
                measured = evaluate.main(image_dir, eval_model, eval_pairs, conf=base_conf, weights=row_weights,
                                         output=pose_file, device=device)
            rows[row]["pose"] = pose_by_subset(measured, holdout_names)
            lap(f"pose benchmark of {row}")
    if separate_teacher(conf):
        rows["teacher"] = teacher_row(conf, image_dir, output, holdout, eval_model, eval_pairs, holdout_names, device)
        lap("held-out measures of the teacher")

    # the output: the candidate the guard keeps
    candidate = "bn_only" if conf["bn_only"] else "adapted"
    if conf["bn_only"]:
        score = conf["guard"]["score"]
        kept = evaluate.better(score, rows["bn_only"]["agreement"][score], rows["base"]["agreement"][score])
        best_step = conf["train"]["steps"] if kept else 0
    else:
        kept = best_step > 0
    selected = candidate if kept else "base"
    final = output / "model.pt"
    with atomic_write(final) as tmp:
        shutil.copyfile(weights[selected], tmp)
    read_checkpoint(final)  # the copy must load
    for row in ("base", candidate):
        pair = next(iter(holdout))
        match_picture(output / f"matches_{row}.png", image_dir, pair, holdout[pair], base_conf, weights[row],
                      conf["guard"]["threshold"], f"{row} (against the held-out F)")
    verdict = (f"The guard kept **{selected}** (best held-out {conf['guard']['score']} at step {best_step})." if kept else
               f"No {candidate} checkpoint beat the base on the held-out pairs: **the output is the base**, unchanged.")
    teacher = teacher_text(conf, rows, selected, run["source"])
    budget = f"{budget_text(run['budget'], conf)}\n\n" if run.get("budget") else ""
    frozen = f"BatchNorm {conf['train']['batchnorm']}" if "bn_only" in rows else "the detector frozen"
    parts = conf["train"]["train_only"]
    trained = ("LightGlue" if "bn_only" not in rows else "every weight" if parts is None
               else "only " + ", ".join(f"{prefix}*" for prefix in parts)) + f" at lr {conf['train']['lr']:g}"
    control = "; bn_only = the same steps with BatchNorm statistics only (no weight update)" if "bn_only" in rows else ""
    crop = conf["train"]["crop"]
    windows = f"{crop}x{crop} windows of the images at " if crop else ""
    rounds, every = "", round_length(conf)
    if every:
        refreshed = ", ".join(map(str, range(every, conf["train"]["steps"], every)))
        rounds = f" in {conf['rounds']} rounds (F re-estimated by the student at step {refreshed})"
    markdown = (f"# Adaptation of {base_conf} to {image_dir}\n\n"
                f"{len(names)} images ({len(train_names)} training, {len(holdout_names)} held out), supervision from "
                f"{source}: F for {len(reference['train'])} of {len(parse_pairs(files['train']))} training pairs; "
                f"{conf['train']['steps']} steps at {windows}{image_size[0]}x{image_size[1]}{rounds}, {trained}, "
                f"{frozen}, {LOSS_NAMES[conf['train']['loss']]}.\n\n{budget}{verdict}\n\n"
                f"Held-out pairs ({len(holdout)}) scored against their F (inliers within "
                f"{conf['guard']['threshold']:.2f} px; the guard's score: {conf['guard']['score']}); SfM of their "
                f"{len(paired)} images{control}.\n\n"
                f"{report_table(rows)}\n\n{teacher}\n\n"
                f"Pictures: {', '.join(f'matches_{r}.png' for r in ('base', candidate))} (green: within the threshold "
                "of the held-out F).\n")
    with atomic_write(output / "report.md") as tmp:
        tmp.write_text(markdown)
    adapted = {"conf": base_conf, "weights": str(final.resolve()), "selected": selected, "best_step": best_step,
               "base_weights": conf["base"]["weights"], "teacher": conf["teacher"], "supervision": conf["supervision"],
               "image_size": image_size, "steps": conf["train"]["steps"], "budget": run.get("budget"), "rows": rows}
    with atomic_write(output / "adapted.json") as tmp:
        tmp.write_text(json.dumps(adapted, indent=1))
    print(markdown)
    return adapted
