"""A weight-free global descriptor, so that retrieval runs on a fresh machine (nothing to download).

Dense oriented-gradient energy (8 orientations, soft-binned) at 3 scales, pooled with generalised
mean (GeM, p=3) over a 1x1 + 2x2 + 4x4 spatial pyramid, square-rooted (Hellinger), then centred
per descriptor and L2-normalised: the dot product of two descriptors is the correlation of their
gradient statistics, so unrelated views score near 0 as with learned descriptors. Much weaker
than NetVLAD on real imagery; meant for small or synthetic collections and tests.
"""
import math

import torch
import torch.nn.functional as F
from torch import nn


class GradientGeM(nn.Module):
    default_conf = {"orientations": 8, "scales": 3, "pyramid": [1, 2, 4], "p": 3.0}

    def __init__(self, conf=None):
        super().__init__()
        self.conf = {**self.default_conf, **(conf or {})}
        sobel = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]]) / 8
        self.register_buffer("kernels", torch.stack([sobel, sobel.t()])[:, None])

    def _orientation_energy(self, gray):
        gradient = F.conv2d(F.pad(gray, (1, 1, 1, 1), mode="replicate"), self.kernels)
        magnitude = gradient.norm(dim=1, keepdim=True)
        angle = torch.atan2(gradient[:, 1:], gradient[:, :1]) % math.pi  # contrast-polarity invariant
        bins = self.conf["orientations"]
        centres = torch.arange(bins, device=gray.device).view(1, -1, 1, 1) * math.pi / bins
        distance = torch.remainder(angle - centres + math.pi / 2, math.pi) - math.pi / 2
        weights = torch.clamp(1 - distance.abs() * bins / math.pi, min=0)
        return magnitude * weights

    def forward(self, data):
        image = data["image"]
        gray = image.mean(1, keepdim=True) if image.shape[1] > 1 else image
        parts = []
        for scale in range(self.conf["scales"]):
            energy = self._orientation_energy(gray).clamp(min=1e-6)
            for cells in self.conf["pyramid"]:
                pooled = F.adaptive_avg_pool2d(energy ** self.conf["p"], cells) ** (1 / self.conf["p"])
                parts.append(pooled.flatten(1))
            if scale + 1 < self.conf["scales"]:
                gray = F.avg_pool2d(gray, 2)
        desc = torch.cat(parts, 1).sqrt()
        return {"global_descriptor": F.normalize(desc - desc.mean(1, keepdim=True), dim=1)}
