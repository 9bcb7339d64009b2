"""SCENES epipolar losses: supervision from a fundamental matrix alone.

Coordinates are pixels of the network's input tensors (after any resize / pad), hloc's
convention. A coarse cell (row r, column c) is represented by its grid point (c·w, r·w) — the
cell's top-left pixel, where LoFTR-family coarse matches sit and the fine windows are centred —
with w = the cell width in pixels (input height / coarse height). F maps image0 to image1
(x1ᵀ F x0 = 0) in these input pixels; the network's image0 is the coarse (unrefined) side.
"""
import math

import torch
from kornia.geometry.epipolar import compute_correspond_epilines, left_to_right_epipolar_distance

defaults = {
    "theta": math.sqrt(2),  # on-line radius in half cell widths: the line passes through the cell
    "argmax": True,  # False = the whole line is positive (the paper's diverging ablation)
    "coarse_loss": "bce",  # 'bce' (MatchFormer in the paper) or 'focal' (LoFTR sparse focal, ASpanFormer)
    "focal_alpha": 0.25,
    "focal_gamma": 2.0,
    "fine_loss": "linear",  # 'linear' (paper), 'huber' or 'cauchy'
    "fine_scale": 1.0,  # pixels: the transition of the robust fine losses
    "fine_within_reach": True,  # fine loss only on matches refinement can bring onto their line (False: paper)
    "lambda": 0.5,  # total = (1 - lambda) * coarse + lambda * fine
}


def grid_points(hw_c, cell_size, device=None, dtype=torch.float32):
    """Grid points [H_c·W_c, 2] (x, y) of a coarse grid, row-major; ``cell_size`` (w_x, w_y) in pixels."""
    height, width = hw_c
    ys, xs = torch.meshgrid(torch.arange(height, device=device, dtype=dtype),
                            torch.arange(width, device=device, dtype=dtype), indexing="ij")
    return torch.stack([xs.reshape(-1) * cell_size[0], ys.reshape(-1) * cell_size[1]], -1)


def epipolar_cell_mask(F, hw0_c, hw1_c, cell_size0, cell_size1, theta=defaults["theta"], mask1=None):
    """Which image1 cells each image0 cell's epipolar line passes through.

    F: [N, 3, 3]; hw*_c: coarse grid sizes; cell_size*: (w_x, w_y) pixels per cell; mask1: [N, S]
    valid (non-padded) image1 cells. A cell is on the line when its grid point lies within
    theta·w/2 of it (w = the larger cell side). Returns [N, L, S] bool.
    """
    points0 = grid_points(hw0_c, cell_size0, F.device, F.dtype)
    points1 = grid_points(hw1_c, cell_size1, F.device, F.dtype)
    lines = compute_correspond_epilines(points0.expand(len(F), -1, -1), F)  # [N, L, 3], unit normals
    homogeneous1 = torch.cat([points1, torch.ones_like(points1[:, :1])], -1)
    distance = (lines @ homogeneous1.T).abs()  # [N, L, S]
    on_line = distance <= theta * max(cell_size1) / 2
    if mask1 is not None:
        on_line = on_line & mask1[:, None, :].bool()
    return on_line


def epipolar_pseudo_ground_truth(conf_matrix, on_line, argmax=True):
    """The pseudo ground truth of the coarse epipolar loss.

    conf_matrix: [N, L, S] matching confidences; on_line: [N, L, S] from ``epipolar_cell_mask``.
    With ``argmax`` each row's target is its single highest-confidence on-line cell (ties: the
    lowest index); otherwise every on-line cell. Returns (target [N, L, S] bool, rows [N, L] bool:
    rows whose line crosses image1).
    """
    rows = on_line.any(-1)
    if not argmax:
        return on_line, rows
    masked = conf_matrix.detach().masked_fill(~on_line, -math.inf)
    best = masked.argmax(-1, keepdim=True)
    target = torch.zeros_like(on_line).scatter_(-1, best, True) & rows[..., None]
    return target, rows


def coarse_epipolar_loss(conf_matrix, target, rows, conf=None):
    """Classification loss of the coarse confidences against the pseudo ground truth.

    'bce': binary cross-entropy of each valid row (one classification of an image0 cell over all image1
    cells: summed over the row), averaged over the rows;
    'focal': LoFTR's sparse focal loss on the positive entries of the valid rows only (mean).
    Only ``rows`` count in either form: a target entry outside them (a depth-supervised sample of a mixed
    batch, a row whose line misses image1) is ignored. Returns a scalar (0 when no row is valid, keeping
    the graph).
    """
    conf = {**defaults, **(conf or {})}
    p = conf_matrix.clamp(1e-6, 1 - 1e-6)
    if not rows.any():
        return conf_matrix.sum() * 0
    if conf["coarse_loss"] == "bce":
        entry = -(target * p.log() + (~target) * (1 - p).log())
        return entry[rows].sum(-1).mean()
    if conf["coarse_loss"] == "focal":
        positives = p[target & rows[..., None]]
        return (-conf["focal_alpha"] * (1 - positives) ** conf["focal_gamma"] * positives.log()).mean()
    raise ValueError(f"Unknown coarse_loss '{conf['coarse_loss']}'; expected 'bce' or 'focal'.")


def fine_epipolar_loss(mkpts0_f, mkpts1_f, F, batch_ids, conf=None, mkpts1_c=None, reach=None):
    """Mean robustified pixel distance of refined matches to their epipolar lines.

    mkpts0_f, mkpts1_f: [M, 2] in input pixels; F: [N, 3, 3]; batch_ids: [M] pair of each match.
    g is linear in the paper; 'huber' / 'cauchy' use ``fine_scale`` pixels as the transition.
    With ``fine_within_reach``, the coarse points mkpts1_c [M, 2] and ``reach`` (the fine window's
    radius in pixels), only matches whose coarse point lies within reach of its line count: refinement
    cannot move the others onto the line, and pulling their heatmaps to the window's edge only
    distorts the features (a departure from the paper, which averages over all matches).
    """
    conf = {**defaults, **(conf or {})}
    if conf["fine_within_reach"] and mkpts1_c is not None and len(mkpts0_f):
        coarse_distance = left_to_right_epipolar_distance(mkpts0_f[:, None], mkpts1_c[:, None], F[batch_ids])[:, 0]
        keep = coarse_distance <= reach
        mkpts0_f, mkpts1_f, batch_ids = mkpts0_f[keep], mkpts1_f[keep], batch_ids[keep]
    if len(mkpts0_f) == 0:
        return mkpts1_f.sum() * 0
    distance = left_to_right_epipolar_distance(mkpts0_f[:, None], mkpts1_f[:, None], F[batch_ids])[:, 0]
    scale = conf["fine_scale"]
    if conf["fine_loss"] == "linear":
        return distance.mean()
    if conf["fine_loss"] == "huber":
        return torch.where(distance < scale, 0.5 * distance ** 2 / scale, distance - 0.5 * scale).mean()
    if conf["fine_loss"] == "cauchy":
        return (scale * torch.log1p(distance / scale)).mean()
    raise ValueError(f"Unknown fine_loss '{conf['fine_loss']}'; expected 'linear', 'huber' or 'cauchy'.")


def combine(coarse, fine, lam):
    """(1 - λ)·coarse + λ·fine; λ = 0 or 1 drops the other term entirely (paper ablations)."""
    if lam == 0:
        return coarse
    if lam == 1:
        return fine
    return (1 - lam) * coarse + lam * fine
