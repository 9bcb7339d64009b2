"""SCENES fine-tuning (and pre-training): ``scenes-hloc finetune --config configs/X.yaml``.

One loop serves every supervision mode. Each batch mixes pairs of the configured datasets by
their weights; per sample, F-supervised pairs (``pose`` / ``bootstrap``) get the epipolar losses
``(1 - λ)·coarse + λ·fine``, ``depth`` pairs the original correspondence losses and ``distill`` pairs the same
losses on a teacher's matches (the inliers of a bootstrap supervision h5); ASpanFormer adds its
flow loss on the ground-truth coarse pairs of depth samples and on the pseudo ground truth (the selected
on-line cells) of F-supervised ones. Batches are a
pure function of (seed, step, rank), and every rank's generator states are checkpointed, so a resumed run
sees exactly the batches and draws it would have seen (``data.augment``'s photometric draws included);
resuming refuses a changed configuration, but not an option added to the code since at its default.
``optim.update: batchnorm`` is the control that separates the losses from their side effects: the same
batches go through the network in train mode without gradients, so only the BatchNorm statistics adapt;
``optim.batchnorm: frozen`` is its converse, weights trained with the base's BatchNorm statistics kept.
With ``data.eval`` checkpoints are scored on held-out pairs, against their poses or, without any, against
reference F's (a teacher's); ``schedule.keep_best`` keeps the best of them in ``best.pt``, the starting
weights (scored at step 0) included, so a run that never beats its start says so.
Under ``torchrun --nproc_per_node K`` the same command trains with DistributedDataParallel.
"""
import contextlib
import functools
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from .. import config as config_io
from .. import logger
from ..data import crops, photometric
from ..data.pairs_dataset import SUPERVISIONS, PairDataset
from ..io import atomic_write, check_own_folder, exclusive
from ..io.pairs import parse_pairs, write_pairs
from ..io.supervision import read_supervision
from ..losses import aspan_flow, correspondence, epipolar, keypoint_epipolar
from ..memory import apply_configured_policy
from ..models import ARCHITECTURES, SPARSE_TRAINABLE, architecture, get_conf, is_sparse_trainable
from ..models.checkpoint import checkpoint_payload, read_checkpoint, write_checkpoint
from ..models.wrapper import autocast as precision_autocast
from ..viz import plot_curves
from . import bootstrap, distributed

defaults = {
    "seed": 0,
    "output": "outputs/finetune",
    "model": {
        "conf": "matchformer_lite_la",  # matcher conf of the architecture (scenes_hloc.models.confs)
        "weights": None,  # base checkpoint (official or scenes_hloc); None = the architecture's start (random init for
        # pre-training; XFeat-LoFTR: XFeat's released features)
        "train_pad_num_gt_min": 200,  # LoFTR's ground-truth pads per batch (depth supervision)
        "train_coarse_percent": None,  # share of coarse candidates refined in training; None: the network's
    },
    "data": {
        "image_size": [640, 480],  # every input resized to [W, H] ...
        "resize_max": None,  # ... or long side scaled to N and padded to N x N
        "crop": None,  # [W, H]: each step trains on windows of that size cut from the inputs (data.crops)
        "num_workers": 0,
        "train": [],  # datasets, see DATASET_DEFAULTS
        "eval": None,  # {"collection", "images", "model", "pairs", "max_pairs", "epi_threshold"}
        "augment": dict(photometric.defaults),  # photometric augmentation of the training inputs (off at 0)
    },
    "loss": {**epipolar.defaults, "flow_weight": aspan_flow.FLOW_WEIGHT,  # ASpanFormer's flow loss
             "correspondence": dict(correspondence.defaults),
             "keypoint": dict(keypoint_epipolar.defaults)},  # the sparse matchers' epipolar loss
    "optim": {
        "lr": 1e-4, "weight_decay": 0.01, "betas": [0.9, 0.999],
        "warmup_steps": 0, "warmup_start": 0.1,  # linear warm-up from warmup_start·lr
        "decay": "constant",  # 'constant' or 'cosine' (to 0.1·lr at the last step)
        "grad_clip": 0.5, "batch_size": 2, "steps": 1000,
        "precision": "bf16",  # 'bf16' autocast (AMX / AVX-512 CPUs, GPUs; fp32 where bf16 is not native) or 'fp32'
        "update": "weights",  # 'weights' (train) or 'batchnorm' (statistics only: no loss, no weight update)
        "batchnorm": "train",  # BatchNorm statistics while training weights: 'train' (re-estimated) or 'frozen'
        # None: every parameter trains; else the names' prefixes of the parameters that train, e.g. a variant's
        # added layers (the rest, BatchNorm statistics included, stays as loaded)
        "train_only": None,
        # {prefix: factor}: the parameters whose names start with prefix train at lr x factor (the longest prefix
        # decides), e.g. a pretrained backbone's last blocks at a small share of the lr of the layers trained here
        "lr_scale": {},
    },
    # keep_best: None, or the evaluation key (e.g. 'auc@10', 'inliers', 'fit_uncertainty_px') whose best checkpoint
    # becomes best.pt (the highest, or for errors and uncertainties the lowest: evaluate.better)
    # bootstrap_long_side: the long side the current model matches at when bootstrap_every re-estimates F (None:
    # its conf's run size; adapt sets its teachers' size, so that every round's F comes from matches at one size)
    "schedule": {"checkpoint_every": 100, "log_every": 10, "eval_every": 0, "bootstrap_every": 0,
                 "bootstrap_long_side": None, "keep_best": None},
    "bootstrap": dict(bootstrap.confs["paper"]),
}

DATASET_DEFAULTS = {
    "collection": None,  # folder with images/, sparse/, depth/, pairs files (the common layout)
    "render": None,  # {"config": synth YAML, "overrides": {...}}: render the collection if it is missing
    "images": "images", "model": "sparse", "pairs": "pairs-train.txt",
    "supervision": "pose",  # 'pose', 'bootstrap', 'depth' or 'distill'
    "bootstrap": None,  # supervision h5 (bootstrap, distill), relative to the collection
    "weight": 1.0,  # share of the batch samples drawn from this dataset
    "pose_noise_deg": 0.0,  # perturb the supervising rotation and translation direction (ablation)
    "max_pairs": None,
}
UPDATES = ("weights", "batchnorm")
FLOAT64_KEYS = ("F", "F_directions", "K0", "K1", "T_0to1", "R_supervision", "t_supervision")  # used in float32
EVAL_DEFAULTS = {"collection": None, "render": None, "images": "images", "model": "sparse", "pairs": "pairs-test.txt",
                 "max_pairs": 50, "epi_threshold": 5e-4,
                 # 'pose': relative-pose benchmark on the model's poses; 'bootstrap': agreement with the F's of
                 # the supervision h5 ``bootstrap`` (inliers within ``threshold`` px, pairs with >= min_inliers)
                 "supervision": "pose", "bootstrap": None, "threshold": 1.0, "min_inliers": 20}
EVAL_SUPERVISIONS = ("pose", "bootstrap")
# what a run writes in its output folder (``check_own_folder``); .tmp: a checkpoint being written
WRITES = ("config.json", "log.jsonl", "last.pt", "best.pt", "model.pt", "*.pt.tmp", "curves-*.png", "eval",
          "eval-pairs.txt", "bootstrap-*-step*.h5", "bootstrap-*-step*.h5.rank*")


def load_config(config):
    conf = config_io.load(config, defaults, open_keys=("optim.lr_scale",))
    source = config if not isinstance(config, dict) else "config dict"
    if not isinstance(conf["data"]["train"], list) or not conf["data"]["train"]:
        raise config_io.ConfigError(f"{source}: data.train must list at least one dataset.")
    conf["data"]["train"] = [config_io.merge(DATASET_DEFAULTS, d, f"{source}: data.train[{i}]")
                             for i, d in enumerate(conf["data"]["train"])]
    if conf["data"]["eval"] is not None:
        conf["data"]["eval"] = config_io.merge(EVAL_DEFAULTS, conf["data"]["eval"], f"{source}: data.eval")
    check_values(conf, source)
    return conf


def check_values(conf, source):
    """Type and range of every option the loop divides by, counts with or feeds to the optimiser, named
    with its key, so that a typo fails before any work instead of as a TypeError (or a silent NaN) later."""
    number = functools.partial(config_io.check_number, source=source)
    optim, schedule, loss, data = conf["optim"], conf["schedule"], conf["loss"], conf["data"]
    choices = {"optim.precision": (optim["precision"], ("bf16", "fp32")), "optim.update": (optim["update"], UPDATES),
               "optim.decay": (optim["decay"], ("constant", "cosine")),
               "optim.batchnorm": (optim["batchnorm"], ("train", "frozen")),
               "loss.coarse_loss": (loss["coarse_loss"], ("bce", "focal")),
               "loss.fine_loss": (loss["fine_loss"], ("linear", "huber", "cauchy")),
               "loss.band": (loss["band"], ("fixed", "propagated"))}
    for key, (value, allowed) in choices.items():
        if value not in allowed:
            raise config_io.ConfigError(f"{source}: '{key}' must be one of {allowed}, got {value!r}.")
    number(conf["seed"], "seed", integer=True)
    for key in ("steps", "batch_size"):
        number(optim[key], f"optim.{key}", integer=True, minimum=1)
    number(optim["warmup_steps"], "optim.warmup_steps", integer=True, minimum=0)
    number(optim["lr"], "optim.lr", minimum=0)
    number(optim["weight_decay"], "optim.weight_decay", minimum=0)
    number(optim["grad_clip"], "optim.grad_clip", above=0)
    number(optim["warmup_start"], "optim.warmup_start", minimum=0, maximum=1)
    if optim["train_only"] is not None and (not isinstance(optim["train_only"], list) or not optim["train_only"]
                                            or not all(isinstance(p, str) and p for p in optim["train_only"])):
        raise config_io.ConfigError(f"{source}: 'optim.train_only' must be null or a list of parameter-name prefixes, "
                                    f"got {optim['train_only']!r}.")
    config_io.check_prefix_factors(optim["lr_scale"], "optim.lr_scale", source)
    if not isinstance(optim["betas"], list) or len(optim["betas"]) != 2:
        raise config_io.ConfigError(f"{source}: 'optim.betas' must be two numbers, got {optim['betas']!r}.")
    for index, beta in enumerate(optim["betas"]):
        number(beta, f"optim.betas[{index}]", minimum=0, maximum=0.999999)
    for key in ("checkpoint_every", "log_every"):
        number(schedule[key], f"schedule.{key}", integer=True, minimum=1)
    for key in ("eval_every", "bootstrap_every"):
        number(schedule[key], f"schedule.{key}", integer=True, minimum=0)
    if schedule["bootstrap_long_side"] is not None:
        number(schedule["bootstrap_long_side"], "schedule.bootstrap_long_side", integer=True, minimum=64)
    number(loss["lambda"], "loss.lambda", minimum=0, maximum=1)
    number(loss["theta"], "loss.theta", above=0)
    number(loss["fine_scale"], "loss.fine_scale", above=0)
    number(loss["positive_min_conf"], "loss.positive_min_conf", minimum=0, maximum=1)
    check_segment_and_band(loss, source)
    check_sparse(conf, source)
    if data["image_size"] is not None:
        if not isinstance(data["image_size"], list) or len(data["image_size"]) != 2:
            raise config_io.ConfigError(f"{source}: 'data.image_size' must be [width, height], got "
                                        f"{data['image_size']!r}.")
        for index, side in enumerate(data["image_size"]):
            number(side, f"data.image_size[{index}]", integer=True, minimum=8)
    if data["resize_max"] is not None:
        number(data["resize_max"], "data.resize_max", integer=True, minimum=8)
    if data["crop"] is not None:
        if not isinstance(data["crop"], list) or len(data["crop"]) != 2:
            raise config_io.ConfigError(f"{source}: 'data.crop' must be null or [width, height], got {data['crop']!r}.")
        for index, side in enumerate(data["crop"]):
            number(side, f"data.crop[{index}]", integer=True, minimum=8)
        inputs = data["image_size"] or [data["resize_max"]] * 2
        if data["crop"][0] > inputs[0] or data["crop"][1] > inputs[1]:
            raise config_io.ConfigError(f"{source}: 'data.crop' {data['crop']} is larger than the inputs "
                                        f"({inputs[0]}x{inputs[1]}): windows are cut from them.")
    number(data["num_workers"], "data.num_workers", integer=True, minimum=0)
    for key in photometric.defaults:
        number(data["augment"][key], f"data.augment.{key}", minimum=0, maximum=1 if key == "probability" else None)
    for index, spec in enumerate(data["train"]):
        if spec["supervision"] not in SUPERVISIONS:
            raise config_io.ConfigError(f"{source}: 'data.train[{index}].supervision' must be one of {SUPERVISIONS}, "
                                        f"got {spec['supervision']!r}.")
        number(spec["weight"], f"data.train[{index}].weight", above=0)
        number(spec["pose_noise_deg"], f"data.train[{index}].pose_noise_deg", minimum=0)
        if spec["max_pairs"] is not None:
            number(spec["max_pairs"], f"data.train[{index}].max_pairs", integer=True, minimum=1)
    check_evaluation(data["eval"], schedule["keep_best"], source)


def check_sparse(conf, source):
    """A sparse matcher learns from F alone (pose or bootstrap supervision) and has no BatchNorm statistics to
    re-estimate (its detector is frozen)."""
    if not is_sparse_trainable(conf["model"]["conf"]):
        return
    for index, spec in enumerate(conf["data"]["train"]):
        if spec["supervision"] in ("depth", "distill"):
            raise config_io.ConfigError(f"{source}: model.conf '{conf['model']['conf']}' is trained with the keypoint "
                                        f"epipolar loss (pose or bootstrap supervision); data.train[{index}] is "
                                        f"{spec['supervision']}-supervised.")
    if conf["optim"]["update"] == "batchnorm":
        raise config_io.ConfigError(f"{source}: optim.update 'batchnorm' re-estimates BatchNorm statistics, and "
                                    f"model.conf '{conf['model']['conf']}' has none to train (its detector is frozen).")


def check_segment_and_band(loss, source):
    """The options of the segment and the propagated band (what they need of the data: ``build_datasets``)."""
    config_io.check_number(loss["band_k"], "loss.band_k", source, minimum=0)
    sigma = loss["pose_sigma_deg"]
    if not isinstance(sigma, list) or len(sigma) != 2:
        raise config_io.ConfigError(f"{source}: 'loss.pose_sigma_deg' must be [rotation, translation] degrees, "
                                    f"got {sigma!r}.")
    for index, value in enumerate(sigma):
        config_io.check_number(value, f"loss.pose_sigma_deg[{index}]", source, minimum=0)
    depth_range = loss["depth_range"]
    if depth_range is not None:
        if (not isinstance(depth_range, list) or len(depth_range) != 2
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in depth_range)
                or not 0 <= depth_range[0] < depth_range[1]):
            raise config_io.ConfigError(f"{source}: 'loss.depth_range' must be [near, far] with 0 <= near < far "
                                        f"(far may be .inf), got {depth_range!r}.")


def check_evaluation(spec, keep_best, source):
    from ..evaluate import AGREEMENT_SCORES, SUMMARY_KEYS
    if spec is not None:
        if spec["supervision"] not in EVAL_SUPERVISIONS:
            raise config_io.ConfigError(f"{source}: 'data.eval.supervision' must be one of {EVAL_SUPERVISIONS}, got "
                                        f"{spec['supervision']!r}.")
        if spec["supervision"] == "bootstrap" and spec["bootstrap"] is None:
            raise config_io.ConfigError(f"{source}: 'data.eval.supervision: bootstrap' needs 'data.eval.bootstrap', "
                                        "the supervision h5 of the held-out pairs.")
        config_io.check_number(spec["threshold"], "data.eval.threshold", source, above=0)
    if keep_best is None:
        return
    if spec is None:
        raise config_io.ConfigError(f"{source}: 'schedule.keep_best' needs 'data.eval' (the pairs it is scored on).")
    keys = ([k for k in SUMMARY_KEYS if k != "n_pairs"] if spec["supervision"] == "pose"
            else list(AGREEMENT_SCORES))
    if keep_best not in keys:
        raise config_io.ConfigError(f"{source}: 'schedule.keep_best' must be one of {keys} for "
                                    f"'{spec['supervision']}' evaluation, got {keep_best!r}.")


def dataset_specs(conf):
    """The specs of the training datasets and of the evaluation's, if any."""
    return conf["data"]["train"] + ([conf["data"]["eval"]] if conf["data"]["eval"] else [])


def render_missing_collections(conf):
    """Render every collection the config names but the disk lacks (main rank only): a synthetic room (``config``:
    its YAML) or photo planes (``config: photo_planes``, ``overrides``: its settings, ``source`` and the
    ``licence`` of a folder's photographs). A collection on disk is reused when it was rendered with these settings
    and refused, naming the changed keys, when not: the renderers record them."""
    from ..data import photo_planes, synthetic
    for spec in dataset_specs(conf):
        root = Path(spec["collection"])
        if spec["render"] is None:
            continue
        render = config_io.merge({"config": None, "overrides": {}}, spec["render"], "data render spec",
                                 open_keys=("overrides",))
        if render["config"] == "photo_planes":
            settings = dict(render["overrides"])
            source, licence = settings.pop("source", "skimage"), settings.pop("licence", None)
            photo_planes.main(settings, source, root, licences=licence)
            continue
        base = config_io.resolve_bases(render["config"])
        synthetic.main(config_io.deep_update(base, render["overrides"]), root)


def _path(collection, value):
    return None if value is None else Path(collection) / value


def build_datasets(conf, bootstrap_files=None):
    """One PairDataset per configured training dataset (bootstrap files may be overridden). A bootstrap dataset
    reads its collection's intrinsics only for ``loss.segment`` (the pose recovered from F), and needs the
    inliers of every pair for it and for ``loss.band: propagated``; a distill dataset reads the same file's F and
    inliers (the teacher's matches) and no model."""
    size = {"image_size": conf["data"]["image_size"] if conf["data"]["resize_max"] is None else None,
            "resize_max": conf["data"]["resize_max"]}
    loss = conf["loss"]
    # the images as the matcher's conf reads them: grey, or colour for the networks on colour features
    grayscale = get_conf(conf["model"]["conf"])["preprocessing"].get("grayscale", True)
    datasets = []
    for index, spec in enumerate(conf["data"]["train"]):
        root = Path(spec["collection"])
        pairs = parse_pairs(root / spec["pairs"])[:spec["max_pairs"]]
        supervision_file = (bootstrap_files or {}).get(index) or _path(root, spec["bootstrap"])
        bootstrapped = spec["supervision"] == "bootstrap"
        model = root / spec["model"]
        reads_model = spec["supervision"] in ("pose", "depth") or (bootstrapped and loss["segment"])
        if bootstrapped and loss["segment"] and not model.is_dir():
            raise config_io.ConfigError(
                f"data.train[{index}]: 'loss.segment' with bootstrap supervision recovers the pose behind F with the "
                f"collection's intrinsics, and its COLMAP model {model} does not exist.")
        datasets.append(PairDataset(root / spec["images"], pairs, spec["supervision"],
                                    model=model if reads_model else None,
                                    bootstrap=supervision_file, depth_root=root,
                                    pose_noise_deg=spec["pose_noise_deg"], seed=conf["seed"],
                                    grayscale=grayscale, **size))
        missing = datasets[-1].pairs_without_inliers
        if (loss["band"] == "propagated" or loss["segment"]) and missing:
            raise config_io.ConfigError(
                f"data.train[{index}]: 'loss.band: propagated' and 'loss.segment' take a bootstrapped F's "
                f"uncertainty and pose from its RANSAC inliers (more than 7), and {supervision_file} stores none for "
                f"{len(missing)} pairs (e.g. {missing[0]}); rerun the bootstrap into a new file.")
    return datasets


class MixtureBatches(torch.utils.data.Sampler):
    """Batches of (dataset, index) for steps [start, stop), drawn per (seed, step, rank) by weight."""

    def __init__(self, sizes, weights, batch_size, seed, start, stop, rank=0):
        self.offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        self.sizes, self.batch_size, self.seed, self.rank = sizes, batch_size, seed, rank
        self.probabilities = np.asarray(weights, np.float64) / np.sum(weights)
        self.start, self.stop = start, stop

    def batch(self, step):
        rng = np.random.default_rng((self.seed, step, self.rank))
        datasets = rng.choice(len(self.sizes), size=self.batch_size, p=self.probabilities)
        return [int(self.offsets[d] + rng.integers(self.sizes[d])) for d in datasets]

    def __iter__(self):
        return (self.batch(step) for step in range(self.start, self.stop))

    def __len__(self):
        return self.stop - self.start


def build_network(conf):
    """(raw network, arch, variant) of the conf's matcher, with the base weights if given, in a process whose
    memory policy is applied (``memory.apply_configured_policy``)."""
    apply_configured_policy()
    matcher = get_conf(conf["model"]["conf"])["model"]
    if matcher["name"] in SPARSE_TRAINABLE:
        from ..models import lightglue_peers
        # without early stopping and point pruning, which would drop the log-assignment the loss needs
        options = {**matcher, "weights": conf["model"]["weights"], "depth_confidence": -1, "width_confidence": -1}
        return lightglue_peers.Matcher(options), matcher["name"], "lightglue"
    if matcher["name"] not in ARCHITECTURES:
        raise config_io.ConfigError(f"model.conf '{conf['model']['conf']}' is a {matcher['name']} conf; the trainer "
                                    f"trains the detector-free architectures' confs ({', '.join(ARCHITECTURES)}) "
                                    f"and the sparse {', '.join(SPARSE_TRAINABLE)}.")
    coarse = {"train_pad_num_gt_min": conf["model"]["train_pad_num_gt_min"]}
    if conf["model"]["train_coarse_percent"] is not None:
        coarse["train_coarse_percent"] = conf["model"]["train_coarse_percent"]
    options = {key: matcher[key] for key in ("match_threshold", "border_rm") if key in matcher}
    network, _ = architecture(matcher["name"]).build_network(matcher["variant"], conf["model"]["weights"],
                                                          coarse=coarse, **options)
    return network, matcher["name"], matcher["variant"]


def check_input_size(conf, network):
    """Fail before training when the configured input size (a window's, with ``data.crop``) does not fit the
    network."""
    if conf["data"]["crop"] is not None:
        width, height = conf["data"]["crop"]
    elif conf["data"]["image_size"] is not None:
        width, height = conf["data"]["image_size"]
    else:
        width = height = conf["data"]["resize_max"]
    problem = network.size_problem(height, width)
    if problem:
        raise config_io.ConfigError(f"data input size {width}x{height} does not fit model.conf "
                                    f"'{conf['model']['conf']}': {problem}")


def _schedule(conf):
    optim, steps = conf["optim"], conf["optim"]["steps"]

    def factor(step):
        if step < optim["warmup_steps"]:
            return optim["warmup_start"] + (1 - optim["warmup_start"]) * step / optim["warmup_steps"]
        if optim["decay"] == "cosine":
            progress = (step - optim["warmup_steps"]) / max(1, steps - optim["warmup_steps"])
            return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))
        return 1.0
    return factor


def coarse_masks(batch, hw_c):
    """Pixel validity masks [N, H, W] -> coarse [N, Hc, Wc] (nearest), or None without padding."""
    if bool(batch["mask0"].all()) and bool(batch["mask1"].all()):
        return None
    return [F.interpolate(batch[k][:, None].float(), size=tuple(hw_c), mode="nearest")[:, 0].bool()
            for k in ("mask0", "mask1")]


def network_inputs(batch, coarse_stride):
    """(the network's data dict: images and coarse padding masks, coarse grid size) of a batch."""
    data = {"image0": batch["image0"], "image1": batch["image1"]}
    hw_c = (batch["image0"].shape[2] // coarse_stride, batch["image0"].shape[3] // coarse_stride)
    masks = coarse_masks(batch, hw_c)
    if masks is not None:
        data["mask0"], data["mask1"] = masks
    return data, hw_c


def batchnorm_layers(network):
    return [m for m in network.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]


@torch.no_grad()
def batchnorm_step(network, batch, autocast, world_size):
    """The BatchNorm-only control: one train-mode forward without gradients (running statistics move,
    weights do not); under torchrun the ranks' statistics are averaged so that they stay one model."""
    data, _ = network_inputs(batch, network.coarse_stride)
    with autocast:
        network(data)
    if world_size > 1:
        for module in batchnorm_layers(network):
            for buffer in (module.running_mean, module.running_var):
                torch.distributed.all_reduce(buffer)
                buffer /= world_size
    return {"matches": torch.tensor(float(len(data["mconf"])) / len(batch["image0"]))}


def training_loss(network, batch, loss_conf, autocast):
    """Forward one batch (under ``autocast``) and return (loss, {term: value}) for its mix of supervisions.

    The losses themselves run in float32: the epipolar distances need the precision. What the losses need
    of the architecture (coarse stride, fine reach, its own extra loss) comes from ``network``'s contract
    (``models.wrapper.LoFTRFamilyNetwork``).
    """
    if getattr(network, "assignment", None) is not None:
        return keypoint_training_loss(network, batch, loss_conf["keypoint"], autocast)
    data, hw_c = network_inputs(batch, network.coarse_stride)
    has_correspondences = batch["has_depth"].bool() | batch["has_matches"].bool()
    if has_correspondences.any():
        truth = {k: batch[k] for k in ("image0", "image1", "depth0", "depth1", "K0", "K1", "T_0to1", "has_depth",
                                       "matches0", "matches1", "matches_valid", "has_matches")}
        truth.update(hw0_c=hw_c, hw1_c=hw_c)
        correspondence.coarse_ground_truth(truth, loss_conf["correspondence"]["depth_tolerance"])
        data.update({k: v for k, v in truth.items() if k.startswith("spv_") or k == "conf_matrix_gt"})
    with autocast:
        network(data)

    terms, total = {}, 0.0
    supervised_pairs = []  # the coarse cell pairs the batch supervises (for the architecture's own loss)
    epipolar_rows = batch["epipolar"].bool()
    if epipolar_rows.any():
        cell = (batch["image0"].shape[3] / hw_c[1], batch["image0"].shape[2] / hw_c[0])
        Fm = batch["F"].to(data["conf_matrix"].dtype)
        mask1 = data["mask1"].flatten(1) if "mask1" in data else None
        on_line = candidate_cells(batch, Fm, hw_c, cell, loss_conf, mask1)
        if "mask0" in data:
            on_line &= data["mask0"].flatten(1)[:, :, None]
        target, rows = epipolar.epipolar_pseudo_ground_truth(data["conf_matrix"], on_line, loss_conf["argmax"],
                                                             loss_conf["positive_min_conf"])
        rows &= epipolar_rows[:, None]
        coarse = epipolar.coarse_epipolar_loss(data["conf_matrix"], target, rows, loss_conf, on_line)
        supervised_pairs.append((target & rows[..., None]).nonzero(as_tuple=True))
        predicted = epipolar_rows[data["m_bids"]]
        fine = epipolar.fine_epipolar_loss(data["mkpts0_f"][predicted], data["mkpts1_f"][predicted], Fm,
                                           data["m_bids"][predicted], loss_conf, data["mkpts1_c"][predicted],
                                           network.fine_reach)
        total = total + epipolar.combine(coarse, fine, loss_conf["lambda"])
        terms.update(coarse_epipolar=coarse.detach(), fine_epipolar=fine.detach())
    if has_correspondences.any():
        correspondence_loss, correspondence_terms = correspondence.total_loss(data, loss_conf["correspondence"])
        total = total + correspondence_loss
        terms.update(correspondence_terms)
        supervised_pairs.append((data["spv_b_ids"], data["spv_i_ids"], data["spv_j_ids"]))
    pairs = [torch.cat(ids) for ids in zip(*supervised_pairs)] if supervised_pairs else [data["b_ids"][:0]] * 3
    for name, value in network.auxiliary_loss(data, pairs, loss_conf).items():
        total = total + value
        terms[name] = value.detach()
    terms["matches"] = torch.tensor(float(len(data["mconf"])) / len(batch["image0"]))
    return total, terms


def candidate_cells(batch, F, hw_c, cell, loss_conf, mask1=None):
    """``epipolar.epipolar_cell_mask`` [N, L, S] of a batch's F [N, 3, 3] under the loss conf: the pose behind F for
    the segment, and for the propagated band each sample's uncertainty of F (``epipolar.band_directions``)."""
    pose = tuple(batch[k].to(F.dtype) for k in ("K0", "K1", "R_supervision", "t_supervision"))
    directions = None
    if loss_conf["band"] == "propagated":
        directions = epipolar.band_directions(pose, batch["bootstrapped"], batch["F_directions"],
                                              loss_conf["pose_sigma_deg"])
    return epipolar.epipolar_cell_mask(F, hw_c, hw_c, cell, cell, mask1, pose, directions, loss_conf)


def keypoint_training_loss(network, batch, loss_conf, autocast):
    """A sparse matcher's loss (``losses.keypoint_epipolar``): each pair's images cropped to their valid part (no
    keypoint in the padding), matched with gradients, and its log-assignment's NLL of the pseudo ground truth
    under the pair's F; the mean over the batch, and the image0 keypoints with a target per pair."""
    losses, targeted = [], []
    for b in range(len(batch["image0"])):
        images = []
        for side in "01":
            valid = batch[f"mask{side}"][b]
            height, width = int(valid.any(1).sum()), int(valid.any(0).sum())
            images.append(batch[f"image{side}"][b:b + 1, :, :height, :width])
        with autocast:
            kpts0, kpts1, log_assignment = network.assignment(*images)
        log_assignment = log_assignment.float()
        targets0, unmatched1 = keypoint_epipolar.keypoint_targets(kpts0, kpts1, batch["F"][b], log_assignment[:-1, :-1],
                                                                  loss_conf["band"])
        losses.append(keypoint_epipolar.assignment_loss(log_assignment, targets0, unmatched1, loss_conf["balance"]))
        targeted.append((targets0 >= 0).sum())
    loss = torch.stack(losses).mean()
    return loss, {"keypoint_epipolar": loss.detach(), "matches": torch.stack(targeted).float().mean()}


class TrainingObjective(torch.nn.Module):
    """network + losses as one module, so DDP sees the loss as the forward output and finds the
    parameters a batch leaves unused (e.g. the fine head when no coarse match was made)."""

    def __init__(self, network, loss_conf, autocast):
        super().__init__()
        self.network, self.loss_conf, self.autocast = network, loss_conf, autocast

    def forward(self, batch):
        return training_loss(self.network, batch, self.loss_conf, self.autocast)


def _weights_payload(network, identity, conf, step):
    """Package checkpoint of the network; identity = (arch, variant)."""
    return checkpoint_payload(network, *identity, {"matcher_conf": conf["model"]["conf"]},
                              {"step": step, "seed": conf["seed"]})


def generator_states(device, world_size):
    """Every rank's CPU (and CUDA) generator state, in rank order, gathered on every rank."""
    state = {"cpu": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    if world_size == 1:
        return [state]
    states = [None] * world_size
    torch.distributed.all_gather_object(states, state)
    return states


def restore_generator_states(states, rank, world_size, device, checkpoint):
    if len(states) != world_size:
        raise config_io.ConfigError(f"{checkpoint} was written by a {len(states)}-process run; resume it with as "
                                    f"many (torchrun --nproc_per_node {len(states)}), not {world_size}.")
    torch.set_rng_state(states[rank]["cpu"])
    if device.type == "cuda" and "cuda" in states[rank]:
        torch.cuda.set_rng_state(states[rank]["cuda"], device)


def check_resumable(output, conf):
    """Refuse to resume ``output`` with another configuration than the one it was started with.

    ``optim.steps`` may change (extending a run) unless the lr decay depends on it.
    """
    previous_path = output / "config.json"
    if not previous_path.exists():
        return
    previous = json.loads(previous_path.read_text())
    current = json.loads(json.dumps(conf, default=str))
    ignore = () if conf["optim"]["decay"] == "cosine" else ("optim.steps",)
    config_io.check_unchanged(previous, current, f"{previous_path} (the run being resumed)", ignore,
                              defaults=json.loads(json.dumps(defaults, default=str)))


def evaluate_checkpoint(conf, checkpoint, step, output):
    """Score a checkpoint on the eval pairs (the first ``max_pairs``): the relative-pose benchmark, or the
    agreement of its matches with the reference F's (``supervision: bootstrap``)."""
    from .. import evaluate
    spec = conf["data"]["eval"]
    root = Path(spec["collection"])
    pairs_file = output / "eval-pairs.txt"
    if not pairs_file.exists():
        write_pairs(pairs_file, parse_pairs(root / spec["pairs"])[:spec["max_pairs"]])
    scores = output / "eval" / f"step{step:06d}.json"
    if spec["supervision"] == "bootstrap":
        reference = read_supervision(root / spec["bootstrap"])
        fundamentals = {pair: reference[pair] for pair in parse_pairs(pairs_file) if pair in reference}
        return evaluate.agreement(root / spec["images"], fundamentals, conf["model"]["conf"], weights=checkpoint,
                                  threshold=spec["threshold"], min_inliers=spec["min_inliers"], output=scores)
    return evaluate.main(root / spec["images"], root / spec["model"], pairs_file, conf=conf["model"]["conf"],
                         weights=checkpoint, epi_threshold=spec["epi_threshold"], output=scores)


def best_evaluation(output, key):
    """(step, score) of the checkpoint in ``output``/best.pt as the log scored it, or None."""
    best = output / "best.pt"
    if not best.exists():
        return None
    step = read_checkpoint(best)[1]["meta"]["step"]
    scored = [r for r in _read_log(output / "log.jsonl") if r["kind"] == "eval" and r["step"] == step]
    return (step, scored[-1][key]) if scored else None


def _read_log(path):
    """The records of a JSONL log; a torn last line (the process died while writing it) is dropped."""
    if not path.exists():
        return []
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    records = []
    for number, line in enumerate(lines, 1):
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as error:
            if number < len(lines):
                raise ValueError(f"{path}: line {number} is not a JSON record ({error}).") from error
            logger.warning("%s: dropped its torn last line (%d characters)", path, len(line))
    return records


def plot_log(output):
    """curves-loss.png and (with evaluations) curves-eval.png from the JSONL log."""
    records = _read_log(output / "log.jsonl")
    train = [r for r in records if r["kind"] == "train"]
    keys = [k for k in ("loss", "coarse_epipolar", "fine_epipolar", "coarse_gt", "fine_gt") if any(k in r for r in train)]
    if train:
        # a term is absent from steps whose batch had no sample of its supervision
        plot_curves(output / "curves-loss.png",
                    {k: ([r["step"] for r in train], [r.get(k, math.nan) for r in train]) for k in keys},
                    title="training losses", log_y=True)
    evals = [r for r in records if r["kind"] == "eval"]
    shown = [k for k in ("auc@5", "auc@10", "auc@20", "precision", "agreement", "inlier_ratio") if k in evals[-1]] \
        if evals else []
    if evals:
        plot_curves(output / "curves-eval.png", {k: ([r["step"] for r in evals], [r[k] for r in evals]) for k in shown},
                    title="evaluation (%)")


def main(config, resume=False, device=None):
    """Train as ``config`` says; returns the path of the final checkpoint (``model.pt``)."""
    conf = load_config(config)
    rank, world_size, device = distributed.setup(device)
    output = Path(conf["output"])
    # the collections it renders or reads may lie in the folder (e.g. OUTPUT/data)
    check_own_folder(output, "scenes-hloc finetune", WRITES,
                     inputs=[spec["collection"] for spec in dataset_specs(conf)])
    # one run per output folder: a second one is refused at once, its checkpoints would interleave
    with exclusive([output / "last.pt"], timeout=0) if distributed.is_main() else contextlib.nullcontext():
        return _train(conf, output, resume, rank, world_size, device)


def _train(conf, output, resume, rank, world_size, device):
    output.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(conf["seed"] + rank)
    network, arch, variant = build_network(conf)
    check_input_size(conf, network)
    identity = (arch, variant)
    network.to(device).train()
    if conf["optim"]["batchnorm"] == "frozen" and conf["optim"]["update"] == "weights":
        freeze_batchnorm(network)
    trained = restrict_training(network, conf["optim"]["train_only"])
    optimizer = torch.optim.AdamW(learning_rate_groups(network, trained, conf["optim"]), lr=conf["optim"]["lr"],
                                  betas=tuple(conf["optim"]["betas"]),
                                  weight_decay=conf["optim"]["weight_decay"])
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _schedule(conf))
    last, start = output / "last.pt", 0
    checkpointed = None  # the step of this run's last.pt: the one resumed from, then each checkpoint's
    if resume and last.exists():
        check_resumable(output, conf)
        state, header = read_checkpoint(last)
        network.load_state_dict(state)
        optimizer.load_state_dict(header["optimizer"])
        scheduler.load_state_dict(header["scheduler"])
        start = checkpointed = header["meta"]["step"]
        if start < conf["optim"]["steps"]:  # a finished run draws nothing more: any world size may read it back
            restore_generator_states(header["rng"], rank, world_size, device, last)
        logger.info("Resumed from %s at step %d", last, start)
    elif resume:
        logger.info("No checkpoint in %s: starting from scratch", output)
    if distributed.is_main():
        render_missing_collections(conf)
        with atomic_write(output / "config.json") as tmp:
            tmp.write_text(json.dumps(conf, indent=1, default=str))
    distributed.barrier()

    steps = conf["optim"]["steps"]
    log_path = output / "log.jsonl"
    if distributed.is_main() and log_path.exists():
        # records past the resumed step belong to the lost part of the interrupted run
        kept = [r for r in _read_log(log_path) if r["step"] <= start]
        with atomic_write(log_path) as tmp:
            tmp.write_text("".join(json.dumps(r) + "\n" for r in kept))
    autocast = precision_autocast(conf["optim"]["precision"], device)
    statistics_only = conf["optim"]["update"] == "batchnorm"
    objective = None if statistics_only else TrainingObjective(network, conf["loss"], autocast)
    if world_size > 1 and objective is not None:
        objective = DistributedDataParallel(objective, find_unused_parameters=True)
    schedule = conf["schedule"]
    every_bootstrap = schedule["bootstrap_every"]
    step = start
    if schedule["keep_best"] is not None and start == 0:  # the starting weights are the first candidate
        _checkpoint(conf, network, identity, optimizer, scheduler, 0, output, world_size, device, evaluate=True)
        checkpointed = 0
    while step < steps:
        # iterative bootstrapping: from each boundary on, F comes from the checkpoint of that boundary (the
        # file names follow from the step, so a resumed run finds, or completes, the round it was in)
        bootstrap_files = {}
        if every_bootstrap and step >= every_bootstrap:
            bootstrap_files = refresh_bootstrap(conf, last, step - step % every_bootstrap, output)
        datasets = build_datasets(conf, bootstrap_files)
        stop = steps
        if every_bootstrap:
            stop = min(steps, (step // every_bootstrap + 1) * every_bootstrap)
        sampler = MixtureBatches([len(d) for d in datasets], [s["weight"] for s in conf["data"]["train"]],
                                 conf["optim"]["batch_size"], conf["seed"], step, stop, rank)
        loader = torch.utils.data.DataLoader(torch.utils.data.ConcatDataset(datasets), batch_sampler=sampler,
                                             num_workers=conf["data"]["num_workers"],
                                             # its own generator: creating the iterator must not consume the
                                             # global RNG, or a resumed run would diverge from an uninterrupted one
                                             generator=torch.Generator().manual_seed(conf["seed"] + step))
        progress = tqdm(loader, total=len(sampler), initial=0, desc=f"train {step}->{stop}", disable=not distributed.is_main())
        tic = time.perf_counter()
        for batch in progress:
            batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
            if conf["data"]["crop"] is not None:  # before float32: F follows the windows' offsets in float64
                batch = crops.crop_batch(batch, conf["data"]["crop"],
                                         photometric.batch_generator(conf["seed"], step, rank, crops.CROP_STREAM))
            for key in FLOAT64_KEYS:
                batch[key] = batch[key].float()
            if conf["data"]["augment"]["probability"] > 0:
                generator = photometric.batch_generator(conf["seed"], step, rank)
                for side in (0, 1):
                    batch[f"image{side}"] = photometric.photometric(batch[f"image{side}"], batch[f"mask{side}"],
                                                                    conf["data"]["augment"], generator)
            if statistics_only:
                record = batchnorm_step(network, batch, autocast, world_size)
            else:
                loss, terms = objective(batch)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = torch.nn.utils.clip_grad_norm_(network.parameters(), conf["optim"]["grad_clip"])
                if not torch.isfinite(grad_norm):  # the same on every rank: DDP has averaged the gradients
                    saved, then = (("no checkpoint has been written yet", "rerun") if checkpointed is None else
                                   (f"last.pt holds the last checkpoint (step {checkpointed})", "--resume"))
                    raise FloatingPointError(
                        f"{output}: step {step + 1} gave a non-finite loss or gradient (loss "
                        f"{float(loss.detach()):.4g}, gradient norm {float(grad_norm):.4g}); no weight was updated, "
                        f"{saved}. Lower optim.lr or raise optim.warmup_steps, then {then}.")
                optimizer.step()
                scheduler.step()
                record = {"loss": loss.detach(), "lr": scheduler.get_last_lr()[0], "grad_norm": grad_norm, **terms}
            step += 1
            if distributed.is_main() and (step % schedule["log_every"] == 0 or step == stop):
                elapsed, tic = time.perf_counter() - tic, time.perf_counter()
                record = {"kind": "train", "step": step, **{k: float(v) for k, v in record.items()},
                          "pairs_per_s": conf["optim"]["batch_size"] * world_size
                          * min(schedule["log_every"], step - start) / elapsed}
                with open(log_path, "a") as log:
                    log.write(json.dumps(record) + "\n")
                progress.set_postfix({k: f"{record[k]:.3f}" for k in ("loss", "matches") if k in record})
            evaluation_due = conf["data"]["eval"] is not None and schedule["eval_every"] and (
                step % schedule["eval_every"] == 0 or step == steps)
            if step % schedule["checkpoint_every"] == 0 or step == stop or evaluation_due:
                _checkpoint(conf, network, identity, optimizer, scheduler, step, output, world_size, device,
                            evaluation_due)
                checkpointed = step
    final = output / "model.pt"
    if distributed.is_main():
        write_checkpoint(final, _weights_payload(network, identity, conf, step))
        plot_log(output)
        logger.info("Final weights in %s", final)
    distributed.barrier()
    return final


def freeze_batchnorm(network):
    """BatchNorm layers in eval mode: they normalise with their running statistics and leave them as they are
    (their affine weights still train)."""
    for module in batchnorm_layers(network):
        module.eval()


def restrict_training(network, prefixes):
    """The parameters that train: all with ``prefixes`` None, else those whose names start with one of them. The
    others get no gradient, and the BatchNorm layers among them keep their statistics (eval mode), so that the
    frozen part stays exactly the loaded network."""
    named = dict(network.named_parameters())
    if prefixes is None:
        return list(named.values())
    unmatched = [prefix for prefix in prefixes if not any(name.startswith(prefix) for name in named)]
    if unmatched:
        raise config_io.ConfigError(f"optim.train_only: no parameter name starts with {unmatched}; the network's "
                                    f"top-level modules are {sorted({name.split('.')[0] for name in named})}.")

    def trains(name):
        return any(name.startswith(prefix) for prefix in prefixes)

    for name, module in network.named_modules():
        if isinstance(module, torch.nn.modules.batchnorm._BatchNorm) and not trains(name + "."):
            module.eval()
    for name, parameter in named.items():
        parameter.requires_grad_(trains(name))
    return [parameter for name, parameter in named.items() if trains(name)]


def learning_rate_groups(network, trained, optim):
    """AdamW's parameter groups: the trained parameters at ``optim.lr`` times their ``optim.lr_scale`` factor."""
    scales = optim["lr_scale"]
    trained_ids = {id(parameter) for parameter in trained}
    named = [(name, p) for name, p in network.named_parameters() if id(p) in trained_ids]
    unmatched = [prefix for prefix in scales if not any(name.startswith(prefix) for name, _ in named)]
    if unmatched:
        raise config_io.ConfigError(f"optim.lr_scale: no trained parameter's name starts with {unmatched} (what "
                                    f"trains is set by optim.train_only: {optim['train_only']}).")
    groups = {}
    for name, parameter in named:
        prefix = max((p for p in scales if name.startswith(p)), key=len, default=None)
        groups.setdefault(prefix, []).append(parameter)
    return [{"params": params, "lr": optim["lr"] * (1.0 if prefix is None else scales[prefix])}
            for prefix, params in groups.items()]


def parameters_in_sync(network, world_size):
    """True when every rank holds the same parameters (max over ranks of |checksum - rank 0's|)."""
    if world_size == 1:
        return True
    checksum = torch.stack([p.detach().double().sum() for p in network.parameters()]).cpu()
    reference = checksum.clone()
    torch.distributed.broadcast(reference, 0)
    difference = (checksum - reference).abs().max()
    torch.distributed.all_reduce(difference, op=torch.distributed.ReduceOp.MAX)
    return bool(difference == 0)


def _checkpoint(conf, network, identity, optimizer, scheduler, step, output, world_size, device, evaluate=False):
    """last.pt with every rank's generator states (collective: every rank calls it), then the evaluation."""
    in_sync = parameters_in_sync(network, world_size)
    generators = generator_states(device, world_size)
    if not distributed.is_main():
        return
    state = _weights_payload(network, identity, conf, step)
    state.update(optimizer=optimizer.state_dict(), scheduler=scheduler.state_dict(), rng=generators)
    write_checkpoint(output / "last.pt", state)
    record = {"kind": "checkpoint", "step": step, "ranks_in_sync": in_sync, "world_size": world_size}
    with open(output / "log.jsonl", "a") as log:
        log.write(json.dumps(record) + "\n")
        if evaluate:
            results = evaluate_checkpoint(conf, output / "last.pt", step, output)
            log.write(json.dumps({"kind": "eval", "step": step, **{k: v for k, v in results.items() if k != "pairs"}})
                      + "\n")
    key = conf["schedule"]["keep_best"]
    if evaluate and key is not None:
        # the log holds the score before best.pt changes, so a crash between the two keeps them consistent
        best = best_evaluation(output, key)
        from ..evaluate import better
        if best is None or better(key, results[key], best[1]):
            write_checkpoint(output / "best.pt", _weights_payload(network, identity, conf, step))
            logger.info("Best checkpoint so far: step %d (%s %.3g)", step, key, results[key])
    plot_log(output)


def refresh_bootstrap(conf, checkpoint, step, output):
    """Iterative bootstrapping: re-estimate F of every bootstrap dataset with the current model."""
    student = conf["model"]["conf"]
    if conf["schedule"]["bootstrap_long_side"] is not None:
        student = bootstrap.teacher_matcher({"conf": student, "weights": str(checkpoint),
                                             "long_side": conf["schedule"]["bootstrap_long_side"]})
    files = {}
    for index, spec in enumerate(conf["data"]["train"]):
        if spec["supervision"] != "bootstrap":
            continue
        root = Path(spec["collection"])
        files[index] = bootstrap.main(conf["bootstrap"], student, root / spec["images"],
                                      root / spec["pairs"], output / f"bootstrap-{index}-step{step:06d}.h5",
                                      weights=checkpoint)
    return files
