"""LoFTR-family fine preprocessing: W x W fine-feature windows around matched coarse cells.

Only the windows of the matches are gathered (instead of unfolding the whole fine map): same values as
LoFTR's zero-padded unfold, without its W²-times larger intermediate.
"""
import torch
import torch.nn as nn

from ..config import merge

default_config = {
    "d_model_c": 256,
    "d_model_f": 128,
    "window_size": 5,
    "concat_coarse_feat": True,
}


def gather_windows(feat, b_ids, cell_ids, coarse_width, window, stride):
    """[M, W*W, C] windows of ``feat`` [N, C, Hf, Wf], zero outside the map.

    Window of coarse cell (y, x) is centred on fine pixel (y*stride, x*stride); window index is
    row-major (dy, dx), dy, dx in [-W//2, W//2].
    """
    Hf, Wf = feat.shape[2:]
    offsets = torch.arange(window, device=feat.device) - window // 2
    ys = ((cell_ids // coarse_width) * stride)[:, None, None] + offsets[None, :, None]
    xs = ((cell_ids % coarse_width) * stride)[:, None, None] + offsets[None, None, :]
    inside = ((ys >= 0) & (ys < Hf) & (xs >= 0) & (xs < Wf)).flatten(1)
    ys = ys.clamp(0, Hf - 1).expand(-1, window, window).flatten(1)
    xs = xs.clamp(0, Wf - 1).expand(-1, window, window).flatten(1)
    # indexing the (N, H, W, C) view picks whole channel vectors without copying the map
    return feat.permute(0, 2, 3, 1)[b_ids[:, None], ys, xs] * inside[..., None].to(feat.dtype)


class FinePreprocess(nn.Module):
    def __init__(self, config=None):
        super().__init__()
        self.config = conf = merge(default_config, config, source="fine_preprocess config")
        if conf["concat_coarse_feat"]:
            self.down_proj = nn.Linear(conf["d_model_c"], conf["d_model_f"])
            self.merge_feat = nn.Linear(2 * conf["d_model_f"], conf["d_model_f"])

    def forward(self, feat_f0, feat_f1, feat_c0, feat_c1, data):
        """feat_f0, feat_f1: [N, Cf, Hf, Wf]; feat_c0: [N, L, Cc], feat_c1: [N, S, Cc] (before the 1/√C scaling).

        Uses data b_ids, i_ids, j_ids, hw0_c, hw0_f, hw1_c; writes data["W"].
        Returns the windows of image0 and image1, each [M, W*W, Cf].
        """
        window = self.config["window_size"]
        stride = data["hw0_f"][0] // data["hw0_c"][0]
        data["W"] = window
        b_ids = data["b_ids"]
        if len(b_ids) == 0:
            empty = feat_f0.new_empty(0, window ** 2, self.config["d_model_f"])
            return empty, empty
        win0 = gather_windows(feat_f0, b_ids, data["i_ids"], data["hw0_c"][1], window, stride)
        win1 = gather_windows(feat_f1, b_ids, data["j_ids"], data["hw1_c"][1], window, stride)
        if not self.config["concat_coarse_feat"]:
            return win0, win1
        coarse = self.down_proj(torch.cat([feat_c0[b_ids, data["i_ids"]], feat_c1[b_ids, data["j_ids"]]], 0))
        windows = torch.cat([win0, win1], 0)
        merged = self.merge_feat(torch.cat([windows, coarse[:, None].expand(-1, window ** 2, -1)], -1))
        return merged.chunk(2, 0)
