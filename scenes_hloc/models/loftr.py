"""LoFTR (Sun et al., CVPR 2021): network in its own data-dict style, on the shared LoFTR-family heads, and
the hloc matcher wrapper.

Variants (dual-softmax releases; the optimal-transport ``*_ot`` ones are not supported):

| variant    | official file (LoFTR README)  | kornia's file             | position encoding |
|------------|-------------------------------|---------------------------|-------------------|
| outdoor    | outdoor_ds.ckpt               | loftr_outdoor.ckpt        | original          |
| indoor     | indoor_ds.ckpt                | loftr_indoor.ckpt         | original          |
| indoor_new | indoor_ds_new.ckpt            | loftr_indoor_ds_new.ckpt  | fixed             |

Official files are Lightning checkpoints (``state_dict`` with the ``matcher.`` prefix); kornia's hold the same
state dict without the prefix, and ``kornia.feature.LoFTR(...).state_dict()`` saved as is loads too. The
network takes any two sizes that are multiples of 8 (the wrapper resizes to them); nothing is downloaded.
"""
import sys

from .checkpoint import load_weights
from .coarse_matching import CoarseMatching
from .fine_matching import FineMatching
from .fine_preprocess import FinePreprocess
from .loftr_transformer import LocalFeatureTransformer
from .resnet_fpn import PositionEncodingSine, ResNetFPN_8_2
from .wrapper import ADAPT_END_TO_END, FitEachMatcher, LoFTRFamilyNetwork, official_weights_message

ARCH = "loftr"
FAMILY = "LoFTR"
ADAPT = ADAPT_END_TO_END  # adapt fine-tunes every weight
HINT = "the Google-Drive folder linked in the LoFTR README (github.com/zju3dv/LoFTR), or kornia's copy of it"
# the released models are saved without the position encoding's buffer; some copies carry it (not a weight)
IGNORED_KEYS = ("pos_encoding.pe",)

VARIANTS = {
    "outdoor": {"file": "outdoor_ds.ckpt", "original_encoding": True, "train_coarse_percent": 0.3},
    "indoor": {"file": "indoor_ds.ckpt", "original_encoding": True, "train_coarse_percent": 0.2},
    "indoor_new": {"file": "indoor_ds_new.ckpt", "original_encoding": False, "train_coarse_percent": 0.2},
}
# registry confs, hloc's ``loftr`` semantics (long side 1024, coarse threshold 0.2)
CONFS = {f"loftr_{variant}": {"model": {"name": ARCH, "variant": variant, "weights": None},
                              "preprocessing": {"grayscale": True, "resize_max": 1024}}
         for variant in VARIANTS}


def network_config(variant, thr=0.2, border_rm=2):
    """Network config of a released variant (LoFTR's test config: ResNet-FPN 8/2, 4 x self/cross coarse
    layers of width 256, one fine self/cross pair of width 128, window 5, dual-softmax temperature 0.1)."""
    if variant not in VARIANTS:
        raise KeyError(f"Unknown LoFTR variant '{variant}'; available: {', '.join(VARIANTS)}")
    spec = VARIANTS[variant]
    return {
        "backbone": {"initial_dim": 128, "block_dims": [128, 196, 256]},
        "original_encoding": spec["original_encoding"],
        "coarse_transformer": {"d_model": 256, "nhead": 8, "layer_names": ["self", "cross"] * 4},
        "coarse": {"thr": thr, "border_rm": border_rm, "dsmax_temperature": 0.1,
                   "train_coarse_percent": spec["train_coarse_percent"]},
        "fine_preprocess": {"d_model_c": 256, "d_model_f": 128, "window_size": 5, "concat_coarse_feat": True},
        "fine_transformer": {"d_model": 128, "nhead": 8, "layer_names": ["self", "cross"]},
    }


def build_network(variant, weights=None, match_threshold=0.2, border_rm=None, coarse=None):
    """(network, checkpoint header or None): the raw network of a variant, its coarse-matching config
    updated by ``coarse`` (training options), with the checkpoint ``weights`` loaded (None: random init).
    ``border_rm`` None: the released test config's 2 cells."""
    config = network_config(variant, match_threshold, 2 if border_rm is None else border_rm)
    config["coarse"].update(coarse or {})
    network = LoFTR(config)
    header = load_weights(network, weights, ARCH, variant, ignore=IGNORED_KEYS) if weights else None
    return network, header


class LoFTR(LoFTRFamilyNetwork):
    """The network; state-dict keys equal the official ones without ``matcher.`` (and kornia's)."""

    def __init__(self, config):
        super().__init__(fine_stride=2, window=config["fine_preprocess"]["window_size"])
        self.config = config
        self.backbone = ResNetFPN_8_2(config["backbone"])
        self.pos_encoding = PositionEncodingSine(config["coarse_transformer"]["d_model"],
                                                 original=config["original_encoding"])
        self.loftr_coarse = LocalFeatureTransformer(config["coarse_transformer"])
        self.coarse_matching = CoarseMatching(config["coarse"])
        self.fine_preprocess = FinePreprocess(config["fine_preprocess"])
        self.loftr_fine = LocalFeatureTransformer(config["fine_transformer"])
        self.fine_matching = FineMatching()

    def forward(self, data):
        """data: image0 [N, 1, H0, W0], image1 [N, 1, H1, W1] in [0, 1], multiples of 8; optional coarse padding
        masks mask0 [N, H0/8, W0/8], mask1 [N, H1/8, W1/8] (True = valid, both or none) and scale0, scale1 [N, 2].

        Adds LoFTR's keys: bs, hw{0,1}_{i,c,f}, feat_c0 [N, L, 256], feat_c1 [N, S, 256], feat_f0/feat_f1
        [N, 128, H/2, W/2], conf_matrix, b_ids, i_ids, j_ids, gt_mask, m_bids, mkpts0_c, mkpts1_c, mconf, W,
        expec_f [M, 3] (x, y, std), mkpts0_f, mkpts1_f. Only image1's points are refined.
        """
        self.check_sizes(data)
        feat_c0, feat_c1 = (self.pos_encoding(feat)[0].flatten(2).transpose(1, 2) for feat in self.extract(data))
        mask_c0 = data["mask0"].flatten(-2) if "mask0" in data else None
        mask_c1 = data["mask1"].flatten(-2) if "mask1" in data else None
        feat_c0, feat_c1 = self.loftr_coarse(feat_c0, feat_c1, mask_c0, mask_c1)
        return self.match(feat_c0, feat_c1, data, mask_c0, mask_c1)


def missing_weights_message(variant):
    file = VARIANTS[variant]["file"] if variant in VARIANTS else "<variant>.ckpt"
    return official_weights_message(FAMILY, variant, file, HINT, f"loftr_{variant}")


class Matcher(FitEachMatcher):
    """hloc dense-matcher contract for any two image sizes (see scenes_hloc.models); sizes: multiples of 8."""

    architecture = sys.modules[__name__]
    default_conf = {**FitEachMatcher.default_conf, "name": ARCH, "variant": "outdoor"}
