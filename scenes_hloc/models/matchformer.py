"""MatchFormer (Wang et al., ACCV 2022): network in LoFTR's data-dict style, and the hloc matcher wrapper.

Variants (official checkpoints, from the Google-Drive folder linked in the MatchFormer README):

| variant   | file                    | stem | attention | coarse / fine |
|-----------|-------------------------|------|-----------|---------------|
| lite_la   | indoor-lite-LA.ckpt     | 4    | linear    | 192 ch @1/8, 128 @1/4 |
| large_la  | outdoor-large-LA.ckpt   | 2    | linear    | 256 ch @1/8, 128 @1/2 |
| lite_sea  | outdoor-lite-SEA.ckpt   | 4    | SEA       | 192 ch @1/8, 128 @1/4 |
| large_sea | indoor-large-SEA.ckpt   | 2    | SEA       | 256 ch @1/8, 128 @1/2 |
"""

import torch
import torch.nn as nn
import torch.nn.functional as F

from .checkpoint import load_weights
from .coarse_matching import CoarseMatching
from ..config import merge
from .fine_matching import FineMatching
from .fine_preprocess import FinePreprocess
from .matchformer_backbone import MatchFormerBackbone
from .wrapper import check_conf, precision_context

ARCH = "matchformer"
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
}
OFFICIAL_EMBED_DIMS = [128, 192, 256, 512]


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
                     "num_heads": spec["num_heads"], "sr_ratios": spec["sr_ratios"], "tile_tokens": tile_tokens},
        "coarse": {"thr": thr, "border_rm": border_rm, "dsmax_temperature": 0.1},
        "fine_preprocess": {"d_model_c": coarse_dim, "d_model_f": dims[0], "window_size": 5,
                            "concat_coarse_feat": True},
    }


def build_network(variant, weights=None, match_threshold=0.2, border_rm=0, tile_tokens=4096, coarse=None):
    """(network, checkpoint header or None): the raw network of a variant, its coarse-matching config
    updated by ``coarse`` (training options), with the checkpoint ``weights`` loaded (None: random init)."""
    config = network_config(variant, match_threshold, border_rm, tile_tokens)
    config["coarse"].update(coarse or {})
    network = MatchFormer(config)
    header = load_weights(network, weights, ARCH, variant, candidates=variant_shapes()) if weights else None
    return network, header


class MatchFormer(nn.Module):
    """The network; state-dict keys equal the official ones without ``matcher.``."""

    def __init__(self, config):
        super().__init__()
        self.config = config
        self.backbone = MatchFormerBackbone(config["backbone"])
        self.coarse_matching = CoarseMatching(config["coarse"])
        self.fine_preprocess = FinePreprocess(config["fine_preprocess"])
        self.fine_matching = FineMatching()

    @staticmethod
    def size_problem(height, width):
        """Why the network cannot take an (height, width) image, or None."""
        return "H and W must be multiples of 8" if height % 8 or width % 8 else None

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
        problem = self.size_problem(*image0.shape[2:])
        if problem:
            raise ValueError(f"MatchFormer cannot take images of size {tuple(image0.shape[2:])}: {problem}")
        n = image0.shape[0]
        data.update(bs=n, hw0_i=image0.shape[2:], hw1_i=image1.shape[2:])
        feat_c, feat_f = self.backbone(torch.cat([image0, image1]))
        data.update(hw0_c=feat_c.shape[2:], hw1_c=feat_c.shape[2:], hw0_f=feat_f.shape[2:], hw1_f=feat_f.shape[2:])
        tokens = feat_c.permute(0, 2, 3, 1).flatten(1, 2)
        feat_c0, feat_c1 = tokens[:n], tokens[n:]
        feat_f0, feat_f1 = feat_f[:n], feat_f[n:]
        data.update(feat_c0=feat_c0, feat_c1=feat_c1, feat_f0=feat_f0, feat_f1=feat_f1)

        mask_c0 = data["mask0"].flatten(-2) if "mask0" in data else None
        mask_c1 = data["mask1"].flatten(-2) if "mask1" in data else None
        self.coarse_matching(feat_c0, feat_c1, data, mask_c0, mask_c1)
        windows0, windows1 = self.fine_preprocess(feat_f0, feat_f1, feat_c0, feat_c1, data)
        self.fine_matching(windows0, windows1, data)
        return data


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
    return (f"MatchFormer {variant} needs its official checkpoint '{file}' (from {DRIVE_HINT}) or a scenes_hloc "
            f"checkpoint of that variant. Pass its path as conf model.weights, e.g. "
            f"get_conf('matchformer_{variant}', weights='/path/to/{file}'), or with the CLI's --weights flag. "
            f"Nothing is downloaded automatically.")


def to_grayscale(image):
    """[N, C, H, W] -> [N, 1, H, W] (ITU-R 601 luma for RGB, as OpenCV's grayscale decode)."""
    if image.shape[1] == 1:
        return image
    weights = image.new_tensor([0.299, 0.587, 0.114])[None, :, None, None]
    return (image * weights).sum(1, keepdim=True)


def fit_to_multiple(image, multiple=8, min_long_side=None):
    """Resize [N, 1, H, W] to multiples of ``multiple``: down (area filter) if needed, or first up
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
    """Zero-pad [N, 1, h, w] bottom/right to (height, width); returns (image, coarse mask [N, H/8, W/8])."""
    n, _, h, w = image.shape
    padded = F.pad(image, (0, width - w, 0, height - h))
    mask = torch.zeros(n, height // 8, width // 8, dtype=torch.bool, device=image.device)
    mask[:, :h // 8, :w // 8] = True
    return padded, mask


def to_original(points, scale):
    """Pixel-centre rescaling from the resized image back to the original one."""
    if scale == (1.0, 1.0):
        return points
    return (points + 0.5) * points.new_tensor(scale) - 0.5


def inside(points, height, width):
    return ((points >= -0.5) & (points <= points.new_tensor([width - 0.5, height - 0.5]))).all(1)


class Matcher(nn.Module):
    """hloc dense-matcher contract for any two image sizes (see scenes_hloc.models)."""

    default_conf = {
        "name": ARCH,
        "variant": "lite_la",
        "weights": None,          # official .ckpt or scenes_hloc checkpoint of the variant
        "match_threshold": 0.2,
        "border_rm": 0,
        "precision": "fp32",      # "fp32": exact (official math); "bf16": fast (bfloat16 autocast)
        "tile_tokens": 4096,      # speed knob of the backbone
        # upscale (bilinear) images whose long side is shorter than this, None or 0 = never: a lite-layout
        # network refines on a 1/4-resolution lattice, 4 px apart at the input size; run at three times
        # its render size, the shipped base's matches land on a 4/3 px lattice of the original image
        "min_long_side": None,
    }

    def __init__(self, conf):
        super().__init__()
        self.conf = conf = merge(self.default_conf, conf, source="matchformer model conf")
        check_conf(conf, "MatchFormer", VARIANTS, missing_weights_message)
        variant = conf["variant"]
        self.net, self.checkpoint_header = build_network(variant, conf["weights"], conf["match_threshold"],
                                                         conf["border_rm"], conf["tile_tokens"])
        self.net.eval()

    @torch.inference_mode()
    def forward(self, data):
        """data: image0 [1, C, H0, W0], image1 [1, C, H1, W1], float in [0, 1].

        Returns keypoints0 [M, 2] (sub-pixel refined), keypoints1 [M, 2] in each image's pixels
        (origin at the top-left pixel's centre) and scores [M]. Matches whose points fall outside
        their image (refinement can leave it at the border) are dropped.
        """
        # the network refines its image1, the contract's image0: swap on the way in and out
        images = [to_grayscale(data["image1"]), to_grayscale(data["image0"])]
        sizes = [tuple(image.shape[2:]) for image in images]
        fitted = [fit_to_multiple(image, min_long_side=self.conf["min_long_side"]) for image in images]
        height = max(image.shape[2] for image, _ in fitted)
        width = max(image.shape[3] for image, _ in fitted)
        net_input = {}
        padded = [pad_to(image, height, width) for image, _ in fitted]
        net_input["image0"], net_input["image1"] = padded[0][0], padded[1][0]
        if any(image.shape[2:] != (height, width) for image, _ in fitted):
            net_input["mask0"], net_input["mask1"] = padded[0][1], padded[1][1]
        with precision_context(self.conf["precision"], net_input["image0"].device):
            out = self.net(net_input)
        refined = to_original(out["mkpts1_f"].float(), fitted[1][1])
        other = to_original(out["mkpts0_f"].float(), fitted[0][1])
        keep = inside(refined, *sizes[1]) & inside(other, *sizes[0])
        return {"keypoints0": refined[keep], "keypoints1": other[keep], "scores": out["mconf"][keep]}
