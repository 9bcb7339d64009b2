"""ASpanFormer (Chen et al., ECCV 2022): network in LoFTR's data-dict style, and the hloc matcher wrapper.

One architecture, two released test configs (checkpoints in ``weights_aspanformer.tar``, folder ``weights/``,
from the Google-Drive link in the ml-aspanformer README):

| variant | file         | coarsest level | position-encoding scaling | border removal |
|---------|--------------|----------------|---------------------------|----------------|
| indoor  | indoor.ckpt  | [15, 20]       | none                      | 0              |
| outdoor | outdoor.ckpt | [36, 36]       | x 832/1152                | 2              |

Size rules of the network: H and W multiples of 32; per image the coarsest-level pooling
``ds = floor(coarse grid / coarsest level)`` must be >= 1 and divide the coarse grid. The Matcher wrapper
resizes and pads any image to such a size.
"""

import sys

import torch
import torch.nn as nn

from ..losses import aspan_flow
from .aspanformer_coarse import CoarseFlowTransformer
from .checkpoint import load_weights
from .coarse_matching import CoarseMatching
from .fine_matching import FineMatching
from .fine_preprocess import FinePreprocess
from .loftr_transformer import LocalFeatureTransformer
from .resnet_fpn import PositionEncodingSine, ResNetFPN_8_2
from .wrapper import ADAPT_END_TO_END, DetectorFreeMatcher, LoFTRFamilyNetwork

ARCH = "aspanformer"
FAMILY = "ASpanFormer"
ADAPT = ADAPT_END_TO_END  # adapt fine-tunes every weight
DRIVE_HINT = "weights_aspanformer.tar (Google-Drive link in the ml-aspanformer README, github.com/apple/ml-aspanformer)"
SIZE_MULTIPLE = 32
COARSE_STRIDE = LoFTRFamilyNetwork.coarse_stride
# the official loader drops these constants from the file; BatchNorm counters are not needed for inference
CONSTANT_KEYS = ("sample_offset",)
OPTIONAL_KEYS = ("num_batches_tracked",)

VARIANTS = {
    "indoor": {"file": "indoor.ckpt", "coarsest_level": [15, 20], "train_res": [480, 640], "test_res": None,
               "border_rm": 0},
    "outdoor": {"file": "outdoor.ckpt", "coarsest_level": [36, 36], "train_res": [832, 832],
                "test_res": [1152, 1152], "border_rm": 2},
}
# registry confs (weights: pass the official file or a fine-tuned checkpoint)
CONFS = {f"aspanformer_{variant}": {"model": {"name": ARCH, "variant": variant, "weights": None},
                                    "preprocessing": {"grayscale": True, "resize_max": 1024}}
         for variant in VARIANTS}


def network_config(variant, thr=0.2, border_rm=None):
    """Network config of a released test config; ``border_rm`` None keeps the variant's value."""
    if variant not in VARIANTS:
        raise KeyError(f"Unknown ASpanFormer variant '{variant}'; available: {', '.join(VARIANTS)}")
    spec = VARIANTS[variant]
    return {
        "backbone": {"initial_dim": 128, "block_dims": [128, 196, 256]},
        "pos_encoding": {"train_res": spec["train_res"], "test_res": spec["test_res"]},
        "coarsest_level": spec["coarsest_level"],
        "coarse_transformer": {"d_model": 256, "d_flow": 128, "nhead": 8, "nsample": [2, 8], "radius_scale": 5,
                               "ini_layer_num": 2, "layer_num": 4},
        "coarse": {"thr": thr, "border_rm": spec["border_rm"] if border_rm is None else border_rm,
                   "learnable_temperature": True, "train_coarse_percent": 0.2 if variant == "indoor" else 0.3},
        "fine_preprocess": {"d_model_c": 256, "d_model_f": 128, "window_size": 5, "concat_coarse_feat": True},
        "fine_transformer": {"d_model": 128, "nhead": 8, "layer_names": ["self", "cross"]},
    }


def coarsest_pooling(coarse_size, coarsest_level):
    """[ds_y, ds_x] for a coarse grid: the pooling that brings it near ``coarsest_level`` cells."""
    return [int(size // level) for size, level in zip(coarse_size, coarsest_level)]


def size_problem(height, width, coarsest_level):
    """Why the network cannot take an (height, width) image, or None."""
    if height % SIZE_MULTIPLE or width % SIZE_MULTIPLE:
        return f"H and W must be multiples of {SIZE_MULTIPLE}"
    coarse = (height // COARSE_STRIDE, width // COARSE_STRIDE)
    ds = coarsest_pooling(coarse, coarsest_level)
    if min(ds) < 1:
        return (f"the coarse grid {coarse} must be at least the coarsest level {list(coarsest_level)}, i.e. the "
                f"image at least {[COARSE_STRIDE * level for level in coarsest_level]} px")
    if coarse[0] % ds[0] or coarse[1] % ds[1]:
        return f"the coarsest-level pooling {ds} must divide the coarse grid {coarse}"
    return None


def build_network(variant, weights=None, match_threshold=0.2, border_rm=None, coarse=None):
    """(network, checkpoint header or None): the raw network of a variant, its coarse-matching config
    updated by ``coarse`` (training options), with the checkpoint ``weights`` loaded (None: random init)."""
    config = network_config(variant, match_threshold, border_rm)
    config["coarse"].update(coarse or {})
    network = ASpanFormer(config)
    header = (load_weights(network, weights, ARCH, variant, ignore=CONSTANT_KEYS, optional=OPTIONAL_KEYS)
              if weights else None)
    return network, header


class ASpanFormer(LoFTRFamilyNetwork):
    """The network; state-dict keys equal the official ones without ``matcher.``."""

    def __init__(self, config):
        super().__init__(fine_stride=2, window=config["fine_preprocess"]["window_size"])
        self.config = config
        self.coarsest_level = config["coarsest_level"]
        self.backbone = ResNetFPN_8_2(config["backbone"])
        self.pos_encoding = PositionEncodingSine(config["coarse_transformer"]["d_model"], **config["pos_encoding"])
        self.loftr_coarse = CoarseFlowTransformer(config["coarse_transformer"])
        self.coarse_matching = CoarseMatching(config["coarse"])
        self.fine_preprocess = FinePreprocess(config["fine_preprocess"])
        self.loftr_fine = LocalFeatureTransformer(config["fine_transformer"])
        self.fine_matching = FineMatching()

    def size_problem(self, height, width):
        """Why the network cannot take an (height, width) image, or None."""
        return size_problem(height, width, self.coarsest_level)

    def forward(self, data):
        """data: image0 [N, 1, H0, W0], image1 [N, 1, H1, W1] in [0, 1] (sizes: see the module doc);
        optional coarse padding masks mask0 [N, H0/8, W0/8], mask1 [N, H1/8, W1/8] (True = valid, both
        or none) and scale0, scale1 [N, 2].

        Adds LoFTR's keys: bs, hw{0,1}_{i,c,f}, feat_c0 [N, L, 256], feat_c1 [N, S, 256], feat_f0/feat_f1
        [N, 128, H/2, W/2], ds0, ds1, predict_flow = (flow0 [4, N, H0c, W0c, 4], flow1 [4, N, H1c, W1c, 4])
        (per global-local layer: x, y in the other image's coarse cells, log var x, y), conf_matrix
        (+ log_conf_matrix with gradients), b_ids, i_ids, j_ids, gt_mask, m_bids, mkpts0_c, mkpts1_c, mconf,
        W, expec_f [M, 3] (x, y, std), mkpts0_f, mkpts1_f. Only image1's points are refined.
        """
        self.check_sizes(data)
        feat_c0, feat_c1 = self.extract(data)
        ds0 = coarsest_pooling(data["hw0_c"], self.coarsest_level)
        ds1 = coarsest_pooling(data["hw1_c"], self.coarsest_level)
        mask0, mask1 = data.get("mask0"), data.get("mask1")
        (feat_c0, pe0), (feat_c1, pe1) = self.pos_encoding(feat_c0), self.pos_encoding(feat_c1)
        feat_c0, feat_c1, flow0, flow1 = self.loftr_coarse(feat_c0, feat_c1, pe0, pe1, mask0, mask1, ds0, ds1)
        feat_c0, feat_c1 = feat_c0.flatten(2).transpose(1, 2), feat_c1.flatten(2).transpose(1, 2)
        data.update(ds0=ds0, ds1=ds1, predict_flow=(flow0, flow1))
        mask_c0 = mask0.flatten(-2) if mask0 is not None else None
        mask_c1 = mask1.flatten(-2) if mask1 is not None else None
        return self.match(feat_c0, feat_c1, data, mask_c0, mask_c1)

    def auxiliary_loss(self, data, coarse_pairs, loss_conf):
        """ASpanFormer's flow loss: its flow predictions must point along the supervised coarse pairs."""
        flows = [flow.float() for flow in data["predict_flow"]]
        return {"flow": aspan_flow.flow_loss({**data, "predict_flow": flows}, loss_conf["flow_weight"], coarse_pairs)}


def missing_weights_message(variant):
    file = VARIANTS[variant]["file"] if variant in VARIANTS else "<variant>.ckpt"
    return (f"ASpanFormer {variant} needs its official checkpoint 'weights/{file}' from {DRIVE_HINT}, or a "
            f"scenes_hloc checkpoint of that variant. Extract the tar and pass the file's path as conf "
            f"model.weights, e.g. get_conf('aspanformer_{variant}', weights='/path/to/weights/{file}'), or with "
            f"the CLI's --weights flag. Nothing is downloaded automatically.")


def valid_extent(size, level):
    """Smallest image extent >= size the network takes along an axis with this coarsest level."""
    extent = max(size, COARSE_STRIDE * level)
    while True:
        extent = -(-extent // SIZE_MULTIPLE) * SIZE_MULTIPLE
        coarse = extent // COARSE_STRIDE
        if coarse % (coarse // level) == 0:
            return extent
        extent += 1


def fit_to_network(image, coarsest_level):
    """Resize [N, 1, H, W] down to multiples of 32 (area filter), then zero-pad bottom/right to the next size
    the network takes.

    Returns (image, coarse mask [N, H'/8, W'/8] or None when nothing was padded, (sx, sy) = original size /
    resized size per axis).
    """
    height, width = image.shape[2:]
    new_h = max(SIZE_MULTIPLE, height // SIZE_MULTIPLE * SIZE_MULTIPLE)
    new_w = max(SIZE_MULTIPLE, width // SIZE_MULTIPLE * SIZE_MULTIPLE)
    scale = (1.0, 1.0)
    if (new_h, new_w) != (height, width):
        image = nn.functional.interpolate(image, size=(new_h, new_w), mode="area")
        scale = (width / new_w, height / new_h)
    padded_h, padded_w = valid_extent(new_h, coarsest_level[0]), valid_extent(new_w, coarsest_level[1])
    if (padded_h, padded_w) == (new_h, new_w):
        return image, None, scale
    mask = torch.zeros(image.shape[0], padded_h // COARSE_STRIDE, padded_w // COARSE_STRIDE, dtype=torch.bool,
                       device=image.device)
    mask[:, :new_h // COARSE_STRIDE, :new_w // COARSE_STRIDE] = True
    return nn.functional.pad(image, (0, padded_w - new_w, 0, padded_h - new_h)), mask, scale


class Matcher(DetectorFreeMatcher):
    """hloc dense-matcher contract for any two image sizes (see scenes_hloc.models)."""

    architecture = sys.modules[__name__]
    default_conf = {**DetectorFreeMatcher.default_conf, "name": ARCH, "variant": "indoor"}

    def __init__(self, conf):
        super().__init__(conf)
        # oneDNN convolutions are fastest on channels-last tensors (same math, other memory order)
        self.net.to(memory_format=torch.channels_last)

    def fit(self, image0, image1):
        """Each image to a size the network takes (``fit_to_network``); coarse masks for both when either
        was padded."""
        level = self.net.coarsest_level
        (image0, mask0, scale0), (image1, mask1, scale1) = (fit_to_network(image, level) for image in (image0, image1))
        net_input = {"image0": image0, "image1": image1}
        if mask0 is not None or mask1 is not None:
            net_input["mask0"] = mask0 if mask0 is not None else full_mask(image0)
            net_input["mask1"] = mask1 if mask1 is not None else full_mask(image1)
        return net_input, (scale0, scale1)


def full_mask(image):
    n, _, height, width = image.shape
    return torch.ones(n, height // COARSE_STRIDE, width // COARSE_STRIDE, dtype=torch.bool, device=image.device)
