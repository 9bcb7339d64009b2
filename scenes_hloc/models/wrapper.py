"""The contract every detector-free architecture follows, and what its wrappers share.

An architecture module (``matchformer``, ``aspanformer``, ``loftr``, ``xfeat_loftr``; listed once in
``scenes_hloc.models``) exports ``ARCH`` (its model name), ``FAMILY`` (its display name), ``VARIANTS``, ``CONFS``
(its registry confs), ``build_network(variant, weights=None, match_threshold=0.2, border_rm=None, coarse=None,
**options)`` -> (network, checkpoint header), ``missing_weights_message(variant)``, ``ADAPT`` (what ``adapt``
fine-tunes: ``ADAPT_END_TO_END`` below, or its own) and a ``Matcher`` subclass of ``DetectorFreeMatcher``. Its network
subclasses ``LoFTRFamilyNetwork``: the losses read what they need from it (coarse stride, fine window and reach, an
optional extra loss) instead of knowing its internals.
"""
import contextlib
import functools

import torch
import torch.nn as nn
import torch.nn.functional as F

from .. import logger
from ..config import merge
from .checkpoint import CheckpointError

PRECISIONS = ("fp32", "bf16")  # exact (the official math) / fast (bfloat16 autocast)
# what ``adapt`` fine-tunes of a network trained end to end (its train.lr / train.train_only "architecture"):
# every weight (train_only None, else parameter-name prefixes) at the small lr of the paper's fine-tuning
ADAPT_END_TO_END = {"train_only": None, "lr": 3e-5}


def check_conf(conf, family, variants, missing_weights_message):
    """Raise a clear error for an unknown precision or variant, or missing weights."""
    if conf["precision"] not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got '{conf['precision']}'")
    if conf["variant"] not in variants:
        raise KeyError(f"Unknown {family} variant '{conf['variant']}'; available: {', '.join(variants)}")
    if not conf["weights"]:
        raise ValueError(missing_weights_message(conf["variant"]))


@functools.lru_cache(maxsize=None)
def bf16_is_native(device_type):
    """Whether bfloat16 runs natively on this device type: CUDA with bf16 support, or a CPU with AVX-512.

    Elsewhere (an AVX2 CPU) PyTorch emulates bf16 matmuls about 100x slower than fp32, and oneDNN has no
    bf16 convolution at all (autocast fails at the first large one); there the fast mode runs in fp32.
    """
    if device_type == "cuda":
        native = torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    else:
        native = device_type == "cpu" and torch.backends.cpu.get_cpu_capability().startswith("AVX512")
    if not native:
        logger.warning("bf16 is not native on this %s (CPU capability %s): the bf16 modes run in fp32",
                       device_type, torch.backends.cpu.get_cpu_capability())
    return native


def autocast(precision, device):
    """bf16 autocast for 'bf16' where bf16 is native (``bf16_is_native``), nothing otherwise (exact fp32)."""
    device = torch.device(device)
    enabled = precision == "bf16" and bf16_is_native(device.type)
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=enabled)


def precision_context(precision, device):
    """bf16 autocast in fast mode (where native), nothing in exact mode."""
    if precision == "bf16":
        return autocast(precision, device)
    return contextlib.nullcontext()


class LoFTRFamilyNetwork(nn.Module):
    """A LoFTR-style network: coarse matches at ``coarse_stride`` px, image1's points refined by the
    expectation over a ``window`` x ``window`` patch of a fine map of ``fine_stride`` px.

    forward(data) takes image0, image1 [N, 1, H, W] (or [N, 3, H, W] for a network on colour features; optional
    coarse masks mask0, mask1 [N, Hc, Wc]) and adds LoFTR's data-dict keys (conf_matrix, b_ids, i_ids, j_ids,
    m_bids, mkpts0_c, mkpts1_c, mconf, W, expec_f, mkpts0_f, mkpts1_f, ...).
    """

    coarse_stride = 8

    def __init__(self, fine_stride, window):
        super().__init__()
        self.fine_stride = fine_stride
        self.window = window

    @property
    def fine_reach(self):
        """How far (px) refinement may move a point from its coarse cell: the window's radius."""
        return (self.window // 2) * self.fine_stride

    def size_problem(self, height, width):
        """Why the network cannot take an (height, width) image, or None."""
        step = self.coarse_stride
        return f"H and W must be multiples of {step}" if height % step or width % step else None

    def check_sizes(self, data):
        for name in ("image0", "image1"):
            problem = self.size_problem(*data[name].shape[2:])
            if problem:
                raise ValueError(f"{type(self).__name__} cannot take {name} of size {tuple(data[name].shape[2:])}: "
                                 f"{problem}; the Matcher wrapper resizes (and pads) any image to a valid size")

    def extract(self, data):
        """Backbone features of image0 and image1 (one pass when their sizes are equal).

        Returns coarse features [N, C, H0c, W0c], [N, C, H1c, W1c]; writes bs, hw{0,1}_{i,c,f} and the fine
        features feat_f0, feat_f1 [N, Cf, Hf, Wf].
        """
        image0, image1 = data["image0"], data["image1"]
        n = image0.shape[0]
        data.update(bs=n, hw0_i=image0.shape[2:], hw1_i=image1.shape[2:])
        if image0.shape == image1.shape:
            feat_c, feat_f = self.backbone(torch.cat([image0, image1]))
            (feat_c0, feat_c1), (feat_f0, feat_f1) = feat_c.split(n), feat_f.split(n)
        else:
            (feat_c0, feat_f0), (feat_c1, feat_f1) = self.backbone(image0), self.backbone(image1)
        data.update(hw0_c=feat_c0.shape[2:], hw1_c=feat_c1.shape[2:], hw0_f=feat_f0.shape[2:],
                    hw1_f=feat_f1.shape[2:], feat_f0=feat_f0, feat_f1=feat_f1)
        return feat_c0, feat_c1

    def match(self, feat_c0, feat_c1, data, mask_c0=None, mask_c1=None):
        """The shared heads on transformed coarse tokens feat_c0 [N, L, C], feat_c1 [N, S, C] (masks [N, L],
        [N, S]): coarse matching, the fine windows (through the fine transformer ``loftr_fine`` where the
        architecture has one), fine matching."""
        data.update(feat_c0=feat_c0, feat_c1=feat_c1)
        self.coarse_matching(feat_c0, feat_c1, data, mask_c0, mask_c1)
        windows0, windows1 = self.fine_preprocess(data["feat_f0"], data["feat_f1"], feat_c0, feat_c1, data)
        fine_transformer = getattr(self, "loftr_fine", None)
        if fine_transformer is not None and len(windows0):
            windows0, windows1 = fine_transformer(windows0, windows1)
        self.fine_matching(windows0, windows1, data)
        return data

    def auxiliary_loss(self, data, coarse_pairs, loss_conf):
        """{term: loss} of the architecture's own extra supervision (none by default).

        coarse_pairs: (b_ids, i_ids, j_ids) of the coarse cell pairs the batch supervises.
        """
        return {}


def official_weights_message(family, variant, file, source, conf_name):
    """What to pass when a variant's official checkpoint ``file`` (released in ``source``) is missing."""
    return (f"{family} {variant} needs its official checkpoint '{file}' (from {source}) or a scenes_hloc "
            f"checkpoint of that variant. Pass its path as conf model.weights, e.g. "
            f"get_conf('{conf_name}', weights='/path/to/{file}'), or with the CLI's --weights flag. "
            f"Nothing is downloaded automatically.")


def to_grayscale(image):
    """[N, C, H, W] -> [N, 1, H, W] (ITU-R 601 luma for RGB, as OpenCV's grayscale decode)."""
    if image.shape[1] == 1:
        return image
    weights = image.new_tensor([0.299, 0.587, 0.114])[None, :, None, None]
    return (image * weights).sum(1, keepdim=True)


def fit_to_multiple(image, multiple=8, min_long_side=None):
    """Resize [N, C, H, W] to multiples of ``multiple``: down (area filter) if needed, or first up
    (bilinear) so that the long side is at least ``min_long_side`` when that is given.

    Returns (image, (sx, sy)) with s = original size / new size per axis.
    """
    height, width = image.shape[2:]
    factor = max(1.0, (min_long_side or 0) / max(height, width))
    new_h = max(multiple, round(height * factor) // multiple * multiple)
    new_w = max(multiple, round(width * factor) // multiple * multiple)
    if (new_h, new_w) == (height, width):
        return image, (1.0, 1.0)
    resized = F.interpolate(image, size=(new_h, new_w), mode="bilinear" if factor > 1 else "area")
    return resized, (width / new_w, height / new_h)


def pad_to(image, height, width):
    """Zero-pad [N, 1, h, w] bottom/right to (height, width); returns (image, coarse mask [N, H/s, W/s]) with
    s the coarse stride."""
    stride = LoFTRFamilyNetwork.coarse_stride
    n, _, h, w = image.shape
    padded = F.pad(image, (0, width - w, 0, height - h))
    mask = torch.zeros(n, height // stride, width // stride, dtype=torch.bool, device=image.device)
    mask[:, :h // stride, :w // stride] = True
    return padded, mask


def to_original(points, scale):
    """Pixel-centre rescaling from the resized image back to the original one."""
    if scale == (1.0, 1.0):
        return points
    return (points + 0.5) * points.new_tensor(scale) - 0.5


def inside(points, height, width):
    return ((points >= -0.5) & (points <= points.new_tensor([width - 0.5, height - 0.5]))).all(1)


class DetectorFreeMatcher(nn.Module):
    """hloc dense-matcher contract for any two image sizes (see scenes_hloc.models) around a LoFTR-family
    network: swap (the network refines its image1, the contract's image0), grayscale, fit to the network's
    sizes, run in the conf's precision, rescale to the original pixels, drop points outside their image.

    Subclasses set ``architecture`` (their module) and ``default_conf`` and implement ``fit``.
    """

    architecture = None
    default_conf = {
        "name": None,
        "variant": None,
        "weights": None,          # official checkpoint or scenes_hloc checkpoint of the variant
        "match_threshold": 0.2,
        "border_rm": None,        # None: the variant's
        "precision": "fp32",      # "fp32": exact (official math); "bf16": fast (bfloat16 autocast)
    }
    network_options = ()  # conf keys passed on to build_network
    grayscale = True  # the network takes grey images (converted here); False: the images as given (RGB)

    def __init__(self, conf):
        super().__init__()
        arch = self.architecture
        self.conf = conf = merge(self.default_conf, conf, source=f"{arch.ARCH} model conf")
        check_conf(conf, arch.FAMILY, arch.VARIANTS, arch.missing_weights_message)
        self.net, self.checkpoint_header = arch.build_network(
            conf["variant"], conf["weights"], match_threshold=conf["match_threshold"], border_rm=conf["border_rm"],
            coarse={"conf_matrix": False}, **{key: conf[key] for key in self.network_options})
        started_from = (self.checkpoint_header or {}).get("variant", conf["variant"])
        if started_from != conf["variant"]:
            raise CheckpointError(
                f"{conf['weights']} holds {arch.ARCH} {started_from} weights, which {conf['variant']} starts from to "
                f"train its added layers; matching would use those untrained. Pass a trained {conf['variant']} "
                f"checkpoint (or use a {started_from} conf).")
        self.net.eval()

    def fit(self, image0, image1):
        """(network input dict, (scale0, scale1)) for [1, C, H, W] images; scale = original / fitted."""
        raise NotImplementedError

    @torch.inference_mode()
    def forward(self, data):
        """data: image0 [1, C, H0, W0], image1 [1, C, H1, W1], float in [0, 1].

        Returns keypoints0 [M, 2] (sub-pixel refined), keypoints1 [M, 2] in each image's pixels (origin at
        the top-left pixel's centre) and scores [M]. Matches whose points fall outside their image
        (refinement can leave it at the border, padding can hold some) are dropped.
        """
        images = [data["image1"], data["image0"]]
        images = [to_grayscale(image) for image in images] if self.grayscale else images
        sizes = [tuple(image.shape[2:]) for image in images]
        net_input, (scale0, scale1) = self.fit(*images)
        with precision_context(self.conf["precision"], net_input["image0"].device):
            out = self.net(net_input)
        refined = to_original(out["mkpts1_f"].float(), scale1)
        other = to_original(out["mkpts0_f"].float(), scale0)
        keep = inside(refined, *sizes[1]) & inside(other, *sizes[0])
        return {"keypoints0": refined[keep], "keypoints1": other[keep], "scores": out["mconf"][keep]}


class FitEachMatcher(DetectorFreeMatcher):
    """A matcher whose network takes two sizes: each image is resized to multiples of ``size_multiple`` on its
    own, so nothing is padded (``min_long_side``: upscale images whose long side is shorter; None or 0 = never)."""

    size_multiple = LoFTRFamilyNetwork.coarse_stride
    default_conf = {**DetectorFreeMatcher.default_conf, "min_long_side": None}

    def fit(self, image0, image1):
        (image0, scale0), (image1, scale1) = (
            fit_to_multiple(image, self.size_multiple, min_long_side=self.conf["min_long_side"])
            for image in (image0, image1))
        return {"image0": image0, "image1": image1}, (scale0, scale1)
