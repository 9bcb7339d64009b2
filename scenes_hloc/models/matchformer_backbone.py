"""MatchFormer backbone: four interleaved extract-and-match attention stages, then a top-down FPN.

Returns the FPN level at 1/8 as coarse features and the finest level as fine features:
lite (stage-1 stride 4) -> (192 ch @1/8, 128 ch @1/4); large (stride 2) -> (256 ch @1/8, 128 ch @1/2).
With ``fine_stem`` (the package's own extension, not in MatchFormer) a lite backbone gains a fifth FPN level at
1/2: a two-convolution stem on the image, fused with the 1/4 level, so that matches refine on a lattice twice as
fine for a fraction of the large layout's cost (whose first attention stage runs at 1/2).
"""
import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import merge
from .matchformer_blocks import AttentionStage, grid_view, token_view

default_config = {
    "stem_stride": 4,            # 4: lite, 2: large
    "attention": "linear",       # "linear" (LA) or "spatial_reduction" (SEA)
    "num_heads": [8, 8, 8, 8],
    "sr_ratios": [1, 1, 1, 1],   # SEA only
    "embed_dims": [128, 192, 256, 512],
    "in_channels": 1,
    "tile_tokens": 4096,         # tokens (whole batch) per row tile; a speed knob only
    "fine_stem": 0,              # channels of a convolutional stem at 1/2 for the fine level (0: none)
}

# self (False) / cross (True) attention per block of each stage
CROSS_PATTERN = [(False, False, True), (False, False, True), (False, True, True), (False, True, True)]


def conv1x1(cin, cout):
    return nn.Conv2d(cin, cout, 1, bias=False)


def conv3x3(cin, cout):
    return nn.Conv2d(cin, cout, 3, padding=1, bias=False)


def fpn_refinement(cin, cmid, cout):
    return nn.Sequential(conv3x3(cin, cmid), nn.BatchNorm2d(cmid), nn.LeakyReLU(), conv3x3(cmid, cout))


def run_pointwise(conv, grid):
    """A 1x1 conv as a matrix product on the channels-last tokens (oneDNN's 1x1 path can be slow)."""
    _, _, H, W = grid.shape
    return grid_view(F.linear(token_view(grid), conv.weight.flatten(1)), H, W)


def run_refinement(block, x):
    """``block(x)`` for an FPN [conv3x3, BN, LeakyReLU, conv3x3] block."""
    conv, bn, _, conv_out = block
    if bn.training or torch.is_grad_enabled():
        return block(x)
    # BatchNorm folded into the conv before it (one pass fewer)
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    weight = conv.weight * scale[:, None, None, None]
    bias = bn.bias - bn.running_mean * scale
    y = F.leaky_relu_(F.conv2d(x, weight, bias, padding=1), 0.01)
    return conv_out(y)


class MatchFormerBackbone(nn.Module):
    def __init__(self, config=None):
        super().__init__()
        self.config = conf = merge(default_config, config, source="MatchFormer backbone config")
        dims = conf["embed_dims"]
        in_dims = [conf["in_channels"]] + dims[:-1]
        for k in range(4):
            stage = AttentionStage(
                in_dims[k], dims[k], 7 if k == 0 else 3, conf["stem_stride"] if k == 0 else 2,
                conf["attention"], conf["num_heads"][k], conf["sr_ratios"][k], CROSS_PATTERN[k], conf["tile_tokens"])
            self.add_module(f"AttentionBlock{k + 1}", stage)
        self.layer4_outconv = conv1x1(dims[3], dims[3])
        self.layer3_outconv = conv1x1(dims[2], dims[3])
        self.layer3_outconv2 = fpn_refinement(dims[3], dims[3], dims[2])
        self.layer2_outconv = conv1x1(dims[1], dims[2])
        self.layer2_outconv2 = fpn_refinement(dims[2], dims[2], dims[1])
        self.layer1_outconv = conv1x1(dims[0], dims[1])
        self.layer1_outconv2 = fpn_refinement(dims[1], dims[1], dims[0])
        # the FPN level at 1/8: c2 for stride-4 stems (lite), c3 for stride-2 stems (large)
        self.coarse_level = {4: 2, 2: 3}[conf["stem_stride"]]
        self.fine_stride = conf["stem_stride"]
        if conf["fine_stem"]:
            if conf["stem_stride"] != 4:
                raise ValueError(f"fine_stem adds a 1/2 level to a lite (stride-4) backbone, not to stride "
                                 f"{conf['stem_stride']}, whose finest level is 1/2 already")
            stem = conf["fine_stem"]
            self.layer0 = nn.Sequential(
                nn.Conv2d(conf["in_channels"], stem, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(stem),
                nn.LeakyReLU(), conv3x3(stem, stem), nn.BatchNorm2d(stem), nn.LeakyReLU())
            self.layer0_outconv = conv1x1(stem, dims[0])
            self.layer0_outconv2 = fpn_refinement(dims[0], dims[0], dims[0])
            # a residual on the upsampled 1/4 level, zero at the start: an extended network starts from its
            # parent's fine features (interpolated), not from noise
            nn.init.zeros_(self.layer0_outconv2[-1].weight)
            self.fine_stride = 2

    def forward(self, x):
        """x: [2N, 1, H, W] (image0s then image1s), H and W multiples of 8.

        Returns (coarse [2N, Cc, H/8, W/8], fine [2N, Cf, H/s, W/s]) with s = ``fine_stride`` (the stem
        stride, or 2 with ``fine_stem``) and Cf the first stage's width.
        """
        out1 = self.AttentionBlock1(x)
        out2 = self.AttentionBlock2(out1)
        out3 = self.AttentionBlock3(out2)
        out4 = self.AttentionBlock4(out3)

        def up(c, like):
            return F.interpolate(c, size=like.shape[2:], mode="bilinear", align_corners=True)

        c4 = run_pointwise(self.layer4_outconv, out4)
        c3 = run_refinement(self.layer3_outconv2, run_pointwise(self.layer3_outconv, out3) + up(c4, out3))
        c2 = run_refinement(self.layer2_outconv2, run_pointwise(self.layer2_outconv, out2) + up(c3, out2))
        c1 = run_refinement(self.layer1_outconv2, run_pointwise(self.layer1_outconv, out1) + up(c2, out1))
        coarse = c2 if self.coarse_level == 2 else c3
        if not self.config["fine_stem"]:
            return coarse, c1
        stem = self.layer0(x)
        c1_up = up(c1, stem)
        return coarse, c1_up + run_refinement(self.layer0_outconv2, run_pointwise(self.layer0_outconv, stem) + c1_up)
