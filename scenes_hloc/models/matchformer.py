"""MatchFormer (Wang et al., ACCV 2022): network in LoFTR's data-dict style, and the hloc matcher wrapper.

Variants (official checkpoints, from the Google-Drive folder linked in the MatchFormer README):

| variant   | file                    | stem | attention | coarse / fine |
|-----------|-------------------------|------|-----------|---------------|
| lite_la   | indoor-lite-LA.ckpt     | 4    | linear    | 192 ch @1/8, 128 @1/4 |
| large_la  | outdoor-large-LA.ckpt   | 2    | linear    | 256 ch @1/8, 128 @1/2 |
| lite_sea  | outdoor-lite-SEA.ckpt   | 4    | SEA       | 192 ch @1/8, 128 @1/4 |
| large_sea | indoor-large-SEA.ckpt   | 2    | SEA       | 256 ch @1/8, 128 @1/2 |

and the package's own, trained here: ``mini_la`` (lite-LA at widths 64/128/192/256: 128 ch @1/8, 64 @1/4) and
``mini_la_half``, mini_la with a convolutional fine level at 1/2 (64 ch; ``fine_stem`` in the backbone), and
``mini_la_half_w9``, the same with a 9 x 9 fine window; both start from a mini_la checkpoint (their ``extends``):
the new layers are initialised, everything else is loaded.
"""

import sys

import torch

from .checkpoint import load_weights
from .coarse_matching import CoarseMatching
from .fine_matching import FineMatching
from .fine_preprocess import FinePreprocess
from .matchformer_backbone import MatchFormerBackbone
from .wrapper import (ADAPT_END_TO_END, DetectorFreeMatcher, LoFTRFamilyNetwork, fit_to_multiple,
                      official_weights_message, pad_to)

ARCH = "matchformer"
FAMILY = "MatchFormer"
ADAPT = ADAPT_END_TO_END  # adapt fine-tunes every weight
DRIVE_HINT = "the Google-Drive folder linked in the MatchFormer README (github.com/jamycheung/MatchFormer)"

VARIANTS = {
    "lite_la": {"file": "indoor-lite-LA.ckpt", "stem_stride": 4, "attention": "linear",
                "num_heads": [8, 8, 8, 8], "sr_ratios": [1, 1, 1, 1]},
    "large_la": {"file": "outdoor-large-LA.ckpt", "stem_stride": 2, "attention": "linear",
                 "num_heads": [8, 8, 8, 8], "sr_ratios": [1, 1, 1, 1]},
    "lite_sea": {"file": "outdoor-lite-SEA.ckpt", "stem_stride": 4, "attention": "spatial_reduction",
                 "num_heads": [1, 2, 4, 8], "sr_ratios": [8, 4, 2, 1]},
    "large_sea": {"file": "indoor-large-SEA.ckpt", "stem_stride": 2, "attention": "spatial_reduction",
                  "num_heads": [1, 2, 4, 8], "sr_ratios": [4, 2, 2, 1]},
    # the package's own reduced-width lite-LA, trained here (no official file)
    "mini_la": {"file": None, "stem_stride": 4, "attention": "linear", "num_heads": [8, 8, 8, 8],
                "sr_ratios": [1, 1, 1, 1], "embed_dims": [64, 128, 192, 256]},
    "mini_la_half": {"file": None, "stem_stride": 4, "attention": "linear", "num_heads": [8, 8, 8, 8],
                     "sr_ratios": [1, 1, 1, 1], "embed_dims": [64, 128, 192, 256], "fine_stem": 32,
                     "extends": "mini_la"},
}
# the same with a 9 x 9 fine window: at 1/2 it reaches 8 px as mini_la's 5 x 5 window does at 1/4 (5 x 5 at 1/2, as
# in LoFTR, reaches 4 px, half a coarse cell: the edge of the window for a correct coarse match's farthest target)
VARIANTS["mini_la_half_w9"] = {**VARIANTS["mini_la_half"], "window_size": 9}
# state keys of the layers that a variant adds to the one it extends (initialised when starting from that one)
EXTENSION_KEYS = ("backbone.layer0",)
OFFICIAL_EMBED_DIMS = [128, 192, 256, 512]
# registry confs of the official variants (weights: pass the official file or a fine-tuned checkpoint)
CONFS = {f"matchformer_{variant}": {"model": {"name": ARCH, "variant": variant, "weights": None},
                                    "preprocessing": {"grayscale": True, "resize_max": 1024}}
         for variant, spec in VARIANTS.items() if spec["file"]}


def network_config(variant, thr=0.2, border_rm=0, tile_tokens=4096):
    """Network config of a variant (README configs: window 5, concat coarse features, dual-softmax 0.1)."""
    if variant not in VARIANTS:
        raise KeyError(f"Unknown MatchFormer variant '{variant}'; available: {', '.join(VARIANTS)}")
    spec = VARIANTS[variant]
    dims = spec.get("embed_dims", OFFICIAL_EMBED_DIMS)
    # the coarse level is the FPN output at 1/8: stage 2's width for stride-4 stems, stage 3's for stride 2
    coarse_dim = dims[1] if spec["stem_stride"] == 4 else dims[2]
    return {
        "backbone": {"stem_stride": spec["stem_stride"], "attention": spec["attention"], "embed_dims": dims,
                     "num_heads": spec["num_heads"], "sr_ratios": spec["sr_ratios"], "tile_tokens": tile_tokens,
                     "fine_stem": spec.get("fine_stem", 0)},
        "coarse": {"thr": thr, "border_rm": border_rm, "dsmax_temperature": 0.1},
        "fine_preprocess": {"d_model_c": coarse_dim, "d_model_f": dims[0], "window_size": spec.get("window_size", 5),
                            "concat_coarse_feat": True},
    }


def build_network(variant, weights=None, match_threshold=0.2, border_rm=None, coarse=None, tile_tokens=4096):
    """(network, checkpoint header or None): the raw network of a variant, its coarse-matching config
    updated by ``coarse`` (training options), with the checkpoint ``weights`` loaded (None: random init).
    ``border_rm`` None: the README configs' 0."""
    config = network_config(variant, match_threshold, border_rm or 0, tile_tokens)
    config["coarse"].update(coarse or {})
    network = MatchFormer(config)
    header = None
    if weights:
        header = load_weights(network, weights, ARCH, variant, candidates=variant_shapes(),
                              parent=VARIANTS[variant].get("extends"), new_keys=EXTENSION_KEYS)
    return network, header


class MatchFormer(LoFTRFamilyNetwork):
    """The network; state-dict keys equal the official ones without ``matcher.``."""

    def __init__(self, config):
        backbone = MatchFormerBackbone(config["backbone"])
        # the fine level is the stem's resolution (1/4 or 1/2), or 1/2 with a fine stem
        super().__init__(fine_stride=backbone.fine_stride, window=config["fine_preprocess"]["window_size"])
        self.config = config
        self.backbone = backbone
        self.coarse_matching = CoarseMatching(config["coarse"])
        self.fine_preprocess = FinePreprocess(config["fine_preprocess"])
        self.fine_matching = FineMatching()

    def forward(self, data):
        """data: image0, image1 [N, 1, H, W] in [0, 1], equal sizes, multiples of 8; optional coarse
        padding masks mask0, mask1 [N, H/8, W/8] (True = valid) and scale0, scale1 [N, 2].

        Adds LoFTR's keys: bs, hw{0,1}_{i,c,f}, feat_c0/feat_c1 [N, L, C], feat_f0/feat_f1
        [N, 128, Hf, Wf], conf_matrix, b_ids, i_ids, j_ids, gt_mask, m_bids, mkpts0_c, mkpts1_c, mconf,
        W, expec_f, mkpts0_f, mkpts1_f. Only image1's points are refined.
        """
        image0, image1 = data["image0"], data["image1"]
        if image0.shape != image1.shape:
            raise ValueError(f"MatchFormer needs equal image sizes, got {tuple(image0.shape)} and "
                             f"{tuple(image1.shape)}; the Matcher wrapper pads pairs to a common size")
        self.check_sizes(data)
        feat_c0, feat_c1 = (feat.flatten(2).transpose(1, 2) for feat in self.extract(data))
        mask_c0 = data["mask0"].flatten(-2) if "mask0" in data else None
        mask_c1 = data["mask1"].flatten(-2) if "mask1" in data else None
        return self.match(feat_c0, feat_c1, data, mask_c0, mask_c1)


def variant_shapes():
    """{variant: {state key: shape}} of all variants, built without allocating weights."""
    with torch.device("meta"):
        return {name: {k: v.shape for k, v in MatchFormer(network_config(name)).state_dict().items()}
                for name in VARIANTS}


def missing_weights_message(variant):
    file = VARIANTS[variant]["file"] if variant in VARIANTS else "<variant>.ckpt"
    if file is None:  # the package's own variant: no official release exists
        return (f"MatchFormer {variant} has no official checkpoint; pass a scenes_hloc checkpoint of it as conf "
                f"model.weights or with the CLI's --weights flag (conf 'scenes_base' names the shipped one).")
    return official_weights_message(FAMILY, variant, file, DRIVE_HINT, f"matchformer_{variant}")


class Matcher(DetectorFreeMatcher):
    """hloc dense-matcher contract for any two image sizes (see scenes_hloc.models)."""

    architecture = sys.modules[__name__]
    default_conf = {
        **DetectorFreeMatcher.default_conf,
        "name": ARCH,
        "variant": "lite_la",
        "tile_tokens": 4096,      # speed knob of the backbone
        # upscale (bilinear) images whose long side is shorter than this, None or 0 = never: a lite-layout
        # network refines on a 1/4-resolution lattice, 4 px apart at the input size; run at three times
        # its render size, the shipped base's matches land on a 4/3 px lattice of the original image
        "min_long_side": None,
    }
    network_options = ("tile_tokens",)

    def fit(self, image0, image1):
        """Both images to multiples of 8 (upscaled to ``min_long_side``), zero-padded to a common size (the
        network takes equal sizes), with coarse padding masks when either was padded."""
        fitted = [fit_to_multiple(image, min_long_side=self.conf["min_long_side"]) for image in (image0, image1)]
        height = max(image.shape[2] for image, _ in fitted)
        width = max(image.shape[3] for image, _ in fitted)
        padded = [pad_to(image, height, width) for image, _ in fitted]
        net_input = {"image0": padded[0][0], "image1": padded[1][0]}
        if any(image.shape[2:] != (height, width) for image, _ in fitted):
            net_input["mask0"], net_input["mask1"] = padded[0][1], padded[1][1]
        return net_input, (fitted[0][1], fitted[1][1])
