"""LoFTR-family fine matching: expectation (and std) of a 5x5 heatmap around each coarse match."""
import math

import torch
import torch.nn as nn
import torch.nn.functional as F


def normalized_grid(window, device):
    """(x, y) coordinates [W, W] each, in [-1, 1]; x varies along columns."""
    line = torch.linspace(-1, 1, window, device=device)
    return line[None, :].expand(window, window), line[:, None].expand(window, window)


class FineMatching(nn.Module):
    """Refines image1's points; image0's points stay at the coarse cell corners."""

    def forward(self, feat_f0, feat_f1, data):
        """feat_f0, feat_f1: [M, W*W, C] windows (M counts training pads).

        Writes expec_f [M, 3] = (x, y, std) with x, y in [-1, 1] window units, and mkpts0_f, mkpts1_f
        [M', 2] (pads dropped) in input pixels (times scale0/scale1 when present).
        """
        M, WW, C = feat_f0.shape
        window = int(math.isqrt(WW))
        if M == 0:
            data.update(expec_f=feat_f0.new_empty(0, 3, dtype=torch.float32),
                        mkpts0_f=data["mkpts0_c"], mkpts1_f=data["mkpts1_c"])
            return
        with torch.autocast(device_type=feat_f0.device.type, enabled=False):
            centre = feat_f0[:, WW // 2].float()
            sim = torch.einsum("mc,mrc->mr", centre, feat_f1.float())
            heatmap = F.softmax(sim / C ** 0.5, 1).view(M, window, window)
            grid_x, grid_y = normalized_grid(window, heatmap.device)
            expec_x = (heatmap * grid_x).sum((1, 2))
            expec_y = (heatmap * grid_y).sum((1, 2))
            var_x = (heatmap * grid_x ** 2).sum((1, 2)) - expec_x ** 2
            var_y = (heatmap * grid_y ** 2).sum((1, 2)) - expec_y ** 2
            std = var_x.clamp(min=1e-10).sqrt() + var_y.clamp(min=1e-10).sqrt()
            data["expec_f"] = torch.stack([expec_x, expec_y, std], 1)

        scale = data["hw0_i"][0] / data["hw0_f"][0]
        scale1 = scale * data["scale1"][data["b_ids"]] if "scale1" in data else scale
        offset = torch.stack([expec_x, expec_y], 1) * (window // 2) * scale1
        data["mkpts0_f"] = data["mkpts0_c"]
        data["mkpts1_f"] = data["mkpts1_c"] + offset[:len(data["mconf"])]
