"""LoFTR's feature extractor, shared by LoFTR and ASpanFormer: the ResNet-FPN 8/2 and the sinusoidal coarse
position encoding."""
import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import merge

default_config = {
    "initial_dim": 128,
    "block_dims": [128, 196, 256],
}


def conv1x1(in_dim, out_dim, stride=1):
    return nn.Conv2d(in_dim, out_dim, kernel_size=1, stride=stride, bias=False)


def conv3x3(in_dim, out_dim, stride=1):
    return nn.Conv2d(in_dim, out_dim, kernel_size=3, stride=stride, padding=1, bias=False)


class BasicBlock(nn.Module):
    def __init__(self, in_dim, out_dim, stride=1):
        super().__init__()
        self.conv1 = conv3x3(in_dim, out_dim, stride)
        self.conv2 = conv3x3(out_dim, out_dim)
        self.bn1 = nn.BatchNorm2d(out_dim)
        self.bn2 = nn.BatchNorm2d(out_dim)
        self.relu = nn.ReLU(inplace=True)
        # the released models project the shortcut only where the block downsamples
        self.downsample = nn.Sequential(conv1x1(in_dim, out_dim, stride), nn.BatchNorm2d(out_dim)) if stride != 1 else None

    def forward(self, x):
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        if self.downsample is not None:
            x = self.downsample(x)
        return self.relu(x + y)


def fpn_head(in_dim, mid_dim, out_dim):
    return nn.Sequential(conv3x3(in_dim, mid_dim), nn.BatchNorm2d(mid_dim), nn.LeakyReLU(), conv3x3(mid_dim, out_dim))


def upsample2x(x):
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=True)


class ResNetFPN_8_2(nn.Module):
    """Grayscale image -> coarse features @1/8 (block_dims[2] ch) and fine features @1/2 (block_dims[0] ch)."""

    def __init__(self, config=None):
        super().__init__()
        self.config = conf = merge(default_config, config, source="resnet-fpn backbone config")
        initial, (dim1, dim2, dim3) = conf["initial_dim"], conf["block_dims"]
        self.conv1 = nn.Conv2d(1, initial, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(initial)
        self.relu = nn.ReLU(inplace=True)
        self.layer1 = nn.Sequential(BasicBlock(initial, dim1, 1), BasicBlock(dim1, dim1, 1))
        self.layer2 = nn.Sequential(BasicBlock(dim1, dim2, 2), BasicBlock(dim2, dim2, 1))
        self.layer3 = nn.Sequential(BasicBlock(dim2, dim3, 2), BasicBlock(dim3, dim3, 1))
        self.layer3_outconv = conv1x1(dim3, dim3)
        self.layer2_outconv = conv1x1(dim2, dim3)
        self.layer2_outconv2 = fpn_head(dim3, dim3, dim2)
        self.layer1_outconv = conv1x1(dim1, dim2)
        self.layer1_outconv2 = fpn_head(dim2, dim2, dim1)

    def forward(self, x):
        """x: [N, 1, H, W] -> (coarse [N, 256, H/8, W/8], fine [N, 128, H/2, W/2])."""
        x0 = self.relu(self.bn1(self.conv1(x)))
        x1 = self.layer1(x0)
        x2 = self.layer2(x1)
        x3 = self.layer3(x2)
        # the coarse output is the bare 1x1 projection: no activation
        x3_out = self.layer3_outconv(x3)
        x2_out = self.layer2_outconv2(self.layer2_outconv(x2) + upsample2x(x3_out))
        x1_out = self.layer1_outconv2(self.layer1_outconv(x1) + upsample2x(x2_out))
        return x3_out, x1_out


def sine_position_encoding(height, width, channels, scale=(1.0, 1.0), device=None, original=False):
    """[1, channels, height, width] sinusoidal encoding of 1-based cell positions.

    Channel 4k/4k+1 hold sin/cos(x·f_k), 4k+2/4k+3 sin/cos(y·f_k) with f_k = 10000^(-2k/(C/2)) (LoFTR's fixed
    variant); ``original`` gives the frequencies LoFTR was first released with, f_k = exp(-2k): its code divided
    by C with a floor division by 2 (``-log(10000) / C // 2`` = -1), and its outdoor / indoor checkpoints were
    trained with that (zju3dv/LoFTR issue 41). scale = (sy, sx) multiplies the positions (test-to-train
    resolution ratio).
    """
    ones = torch.ones(height, width, device=device)
    y = ones.cumsum(0)[None] * scale[0]
    x = ones.cumsum(1)[None] * scale[1]
    rate = (-math.log(10000.0) / channels) // 2 if original else -math.log(10000.0) / (channels // 2)
    frequency = torch.exp(torch.arange(0, channels // 2, 2, device=device).float() * rate)[:, None, None]
    pe = torch.stack([torch.sin(x * frequency), torch.cos(x * frequency),
                      torch.sin(y * frequency), torch.cos(y * frequency)], 1)
    return pe.reshape(1, channels, height, width)


class PositionEncodingSine(nn.Module):
    """Adds the encoding to coarse features and returns it too (ASpanFormer also feeds it as position input).

    train_res / test_res ([H, W] in pixels): when both are set, positions are scaled by train/test so the
    encoding at the test resolution spans the range seen in training. ``original``: LoFTR's first-release
    frequencies (see ``sine_position_encoding``). Holds no state.
    """

    def __init__(self, d_model, train_res=None, test_res=None, original=False):
        super().__init__()
        self.d_model = d_model
        self.original = original
        if train_res is not None and test_res is not None:
            self.scale = (train_res[0] / test_res[0], train_res[1] / test_res[1])
        else:
            self.scale = (1.0, 1.0)
        self._cache = {}

    def encoding(self, height, width, device):
        key = (height, width, str(device))
        if key not in self._cache:
            self._cache[key] = sine_position_encoding(height, width, self.d_model, self.scale, device, self.original)
        return self._cache[key]

    def forward(self, feat):
        """feat: [N, C, H, W] -> (feat + pe [N, C, H, W], pe [1, C, H, W])."""
        pe = self.encoding(feat.shape[2], feat.shape[3], feat.device).to(feat.dtype)
        return feat + pe, pe
