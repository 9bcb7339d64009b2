"""SCENES epipolar losses: supervision from a fundamental matrix alone.

Coordinates are pixels of the network's input tensors (after any resize / pad), hloc's
convention. A coarse cell (row r, column c) is represented by its grid point (c·w, r·w) — the
cell's top-left pixel, where LoFTR-family coarse matches sit and the fine windows are centred —
with w = the cell width in pixels (input height / coarse height). F maps image0 to image1
(x1ᵀ F x0 = 0) in these input pixels; the network's image0 is the coarse (unrefined) side.

Beyond the paper (its conclusion's future work; both off by default):
- the **segment**: with the relative pose (R, t) behind F and the intrinsics K0, K1 of the inputs (pose
  supervision, or a bootstrapped F with the collection's intrinsics: its pose recovered from E = K1ᵀ F K0 and
  the inliers), the match of x0 lies on the part of its epipolar line swept by depths in front of both
  cameras (and within ``depth_range``), from the epipole K1·t (depth → 0) towards the vanishing point
  K1·R·K0⁻¹·x0 (depth → ∞); candidate cells are those within θ·w/2 of that segment;
- the **band**: the tolerance θ·w/2 widened per cell by ``band_k`` times the first-order standard deviation
  of the point-to-line distance under F's uncertainty: from the pose noise for pose supervision
  (``pose_sigma_deg``: the RMS angle of the rotation error and of the translation-direction error,
  isotropic), from the RANSAC inliers' residuals for a bootstrapped F (``geometry.fundamental_uncertainty``).
"""
import math

import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from kornia.geometry.epipolar import compute_correspond_epilines, left_to_right_epipolar_distance

from ..geometry import fundamental_from_pose

defaults = {
    "theta": math.sqrt(2),  # on-line radius in half cell widths: the line passes through the cell
    "argmax": True,  # False = the whole line is positive (the paper's diverging ablation)
    # a row whose best on-line confidence is below this gets no positive, and its on-line cells no negative (0: every
    # row, the paper): cells whose match is occluded or out of view are not taught a match along their line. At 0.1
    # and 0.01 the demo's students passed more matches at a lower inlier ratio (docs/demo.md)
    "positive_min_conf": 0.0,
    "coarse_loss": "bce",  # 'bce' (MatchFormer in the paper) or 'focal' (LoFTR sparse focal, ASpanFormer)
    "focal_alpha": 0.25,
    "focal_gamma": 2.0,
    "fine_loss": "linear",  # 'linear' (paper), 'huber' or 'cauchy'
    "fine_scale": 1.0,  # pixels: the transition of the robust fine losses
    "fine_within_reach": True,  # fine loss only on matches refinement can bring onto their line (False: paper)
    "lambda": 0.5,  # total = (1 - lambda) * coarse + lambda * fine
    "segment": False,  # candidates near the positive-depth segment of the line only (needs the pose behind F)
    "depth_range": None,  # [near, far] in the model's units for the segment; None: (0, inf)
    "band": "fixed",  # 'fixed' (θ·w/2) or 'propagated' (+ band_k·σ of the distance under F's uncertainty)
    "band_k": 1.0,
    "pose_sigma_deg": [1.0, 1.0],  # RMS rotation and translation-direction error of the supervising poses
}


def grid_points(hw_c, cell_size, device=None, dtype=torch.float32):
    """Grid points [H_c·W_c, 2] (x, y) of a coarse grid, row-major; ``cell_size`` (w_x, w_y) in pixels."""
    height, width = hw_c
    ys, xs = torch.meshgrid(torch.arange(height, device=device, dtype=dtype),
                            torch.arange(width, device=device, dtype=dtype), indexing="ij")
    return torch.stack([xs.reshape(-1) * cell_size[0], ys.reshape(-1) * cell_size[1]], -1)


def signed_line_distance(F, points0, points1):
    """Signed distance [N, L, S] of points1 [S, 2] to the epipolar lines F·points0 of points0 [L, 2]; F: [N, 3, 3].
    Also returns the unit-normal lines [N, L, 3]."""
    lines = compute_correspond_epilines(points0.expand(len(F), -1, -1), F)  # [N, L, 3], unit normals
    homogeneous1 = torch.cat([points1, torch.ones_like(points1[:, :1])], -1)
    return lines @ homogeneous1.T, lines


def line_direction(lines):
    """Unit direction u = (-b, a) [N, L, 2] along each unit-normal line (a, b, c) [N, L, 3]."""
    return torch.stack([-lines[..., 1], lines[..., 0]], -1)


def segment_extent(lines, points0, K0, K1, R, t, depth_range=None):
    """Where on its epipolar line the match of each image0 point can lie: (τ_min, τ_max) [N, L] in pixels along
    the line direction u = (-b, a) of each unit line (a, b, c), τ = x·u.

    lines: [N, L, 3] from ``signed_line_distance``; points0: [L, 2] pixels; K0, K1: [N, 3, 3]; R: [N, 3, 3],
    t: [N, 3] (x1 = R x0 + t); depth_range: (near, far) depths in camera 0 (None: (0, ∞)). With s = 1/depth
    the match is the homogeneous point m + s·n (m = K1·R·K0⁻¹·x0, n = K1·t), in front of camera 1 where its
    third coordinate is positive; an end where that coordinate reaches 0 lies at infinity (τ = ±∞). A point
    with no valid depth gets the empty extent (+∞, −∞).
    """
    near, far = (0.0, math.inf) if depth_range is None else (float(depth_range[0]), float(depth_range[1]))
    rays = torch.cat([points0, torch.ones_like(points0[:, :1])], -1) @ torch.linalg.inv(K0).transpose(-1, -2)
    m = rays @ (K1 @ R).transpose(-1, -2)  # [N, L, 3]
    n = (K1 @ t[..., None])[..., 0][:, None, :].expand_as(m)  # [N, L, 3]
    mz, nz = m[..., 2], n[..., 2]
    inf = torch.full_like(mz, math.inf)
    lo = torch.full_like(mz, 1 / far if far != math.inf else 0.0)
    hi = torch.full_like(mz, 1 / near if near > 0 else math.inf)
    horizon = -mz / nz.where(nz != 0, torch.ones_like(nz))  # s where the point crosses camera 1's plane
    lo_at_horizon = (nz > 0) & (horizon >= lo)
    hi_at_horizon = (nz < 0) & (horizon <= hi)
    lo, hi = torch.where(lo_at_horizon, horizon, lo), torch.where(hi_at_horizon, horizon, hi)
    empty = (lo >= hi) | ((nz == 0) & (mz <= 0))
    u = line_direction(lines)

    def along(s, at_horizon):
        point = torch.where(torch.isinf(s)[..., None], n, m + s.nan_to_num(posinf=0.0)[..., None] * n)
        numerator = (point[..., :2] * u).sum(-1)
        at_infinity = at_horizon | (point[..., 2] <= 0)
        infinite = torch.where(numerator >= 0, inf, -inf)
        return torch.where(at_infinity, infinite, numerator / point[..., 2].where(~at_infinity, torch.ones_like(s)))

    tau_lo, tau_hi = along(lo, lo_at_horizon), along(hi, hi_at_horizon)
    tau_min = torch.where(empty, inf, torch.minimum(tau_lo, tau_hi))
    tau_max = torch.where(empty, -inf, torch.maximum(tau_lo, tau_hi))
    return tau_min, tau_max


def rotate_about(axis_angle, vectors):
    """Rotation matrices [N, 3, 3] of axis-angle vectors [N, 3] applied to vectors [N, 3] (→ [N, 3])."""
    return (axis_angle_to_rotation_matrix(axis_angle) @ vectors[..., None])[..., 0]


def unit_fundamental(K0, K1, R, t):
    F = fundamental_from_pose(K0, K1, R, t)
    return F / F.flatten(-2).norm(dim=-1)[..., None, None]


def pose_fundamental_directions(K0, K1, R, t, pose_sigma, step=1e-4):
    """The first-order uncertainty [N, 5, 3, 3] of the unit-norm F of a pose under isotropic pose noise (float64):
    rotation errors of RMS angle pose_sigma[0] (radians) about any axis (variance σ²/3 per axis), translation
    directions turned by RMS pose_sigma[1] about the two axes perpendicular to t (σ²/2 each); each a one-σ
    perturbation of F by central differences of ``step`` radians. K0, K1, R: [N, 3, 3]; t: [N, 3]."""
    K0, K1, R, t = (x.double() for x in (K0, K1, R, t))
    eye = torch.eye(3, dtype=torch.float64, device=R.device)
    unit_t = t / t.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    helper = torch.where((unit_t[:, :1].abs() < 0.9), eye[0], eye[1])
    a = torch.linalg.cross(unit_t, helper)
    a = a / a.norm(dim=-1, keepdim=True)
    b = torch.linalg.cross(unit_t, a)
    perturbations = [(axis.expand_as(t), None, pose_sigma[0] / math.sqrt(3)) for axis in eye]
    perturbations += [(None, axis, pose_sigma[1] / math.sqrt(2)) for axis in (a, b)]
    directions = []
    for rotation_axis, translation_axis, axis_sigma in perturbations:
        ends = []
        for sign in (1, -1):
            R_k, t_k = R, t
            if rotation_axis is not None:
                R_k = axis_angle_to_rotation_matrix(sign * step * rotation_axis) @ R
            else:
                t_k = rotate_about(sign * step * translation_axis, t)
            ends.append(unit_fundamental(K0, K1, R_k, t_k))
        directions.append(axis_sigma * (ends[0] - ends[1]) / (2 * step))
    return torch.stack(directions, 1)


def line_distance_std(F, directions, points0, points1):
    """First-order standard deviation [N, L, S] (pixels, float64) of the signed distance of points1 [S, 2] to the
    epipolar lines F·points0 of points0 [L, 2], for F [N, 3, 3] with independent one-σ perturbations
    ``directions`` [N, K, 3, 3] (in F's scale: ``pose_fundamental_directions``, or
    ``geometry.fundamental_uncertainty`` of a bootstrapped F). With l = F·x0, d = x1·l / |l_xy| and for each
    direction D, δl = D·x0: δd = x1·δl / |l_xy| − d · (l_xy·δl_xy) / |l_xy|²."""
    F, directions = F.double(), directions.double()
    homogeneous0 = torch.cat([points0, torch.ones_like(points0[:, :1])], -1).double()
    homogeneous1 = torch.cat([points1, torch.ones_like(points1[:, :1])], -1).double()
    lines = homogeneous0 @ F.transpose(-1, -2)  # [N, L, 3]
    norm = lines[..., :2].norm(dim=-1).clamp(min=1e-12)[..., None]  # [N, L, 1]
    distance = lines @ homogeneous1.T / norm  # [N, L, S]
    variance = torch.zeros_like(distance)
    for k in range(directions.shape[1]):  # one direction at a time: [N, L, S] temporaries only
        delta = homogeneous0 @ directions[:, k].transpose(-1, -2)  # [N, L, 3]
        along = (lines[..., :2] * delta[..., :2]).sum(-1, keepdim=True) / norm ** 2  # [N, L, 1]
        variance += (delta @ homogeneous1.T / norm - distance * along) ** 2
    return variance.sqrt()


def band_directions(pose, bootstrapped, F_directions, pose_sigma_deg):
    """The uncertainty [N, K, 3, 3] of each sample's unit-norm F for ``band: propagated``: F_directions [N, K, 3, 3]
    (the dataset's, from a bootstrapped F's RANSAC inliers) where ``bootstrapped`` [N] is True, the pose noise
    ``pose_sigma_deg`` (rotation, translation direction; degrees) of ``pose`` = (K0, K1, R, t) elsewhere."""
    sigma = [math.radians(x) for x in pose_sigma_deg]
    from_pose = pose_fundamental_directions(*pose, sigma).to(F_directions.dtype)
    padding = F_directions.shape[1] - from_pose.shape[1]
    from_pose = torch.cat([from_pose, from_pose.new_zeros(len(from_pose), padding, 3, 3)], 1)
    return torch.where(bootstrapped.bool()[:, None, None, None], F_directions, from_pose)


def epipolar_cell_mask(F, hw0_c, hw1_c, cell_size0, cell_size1, mask1=None, pose=None, F_directions=None, conf=None):
    """Which image1 cells each image0 cell's epipolar line passes through.

    F: [N, 3, 3]; hw*_c: coarse grid sizes; cell_size*: (w_x, w_y) pixels per cell; mask1: [N, S]
    valid (non-padded) image1 cells. A cell is on the line when its grid point lies within
    theta·w/2 of it (w = the larger cell side; theta from the loss ``conf``). The conf's ``segment`` measures
    the distance to the segment instead, from ``pose`` = (K0, K1, R, t) ([N, 3, 3], [N, 3, 3], [N, 3, 3],
    [N, 3]: the relative pose behind F, in input pixels); ``band: propagated`` widens the tolerance by
    ``band_k`` standard deviations of the distance under ``F_directions`` [N, K, 3, 3] (``line_distance_std``).
    Returns [N, L, S] bool.
    """
    conf = {**defaults, **(conf or {})}
    points0 = grid_points(hw0_c, cell_size0, F.device, F.dtype)
    points1 = grid_points(hw1_c, cell_size1, F.device, F.dtype)
    signed, lines = signed_line_distance(F, points0, points1)
    distance = signed.abs()
    tolerance = conf["theta"] * max(cell_size1) / 2
    if conf["segment"]:
        if pose is None:
            raise ValueError("loss.segment needs the relative pose behind F (pose supervision, or bootstrapped F "
                             "with the collection's intrinsics).")
        tau_min, tau_max = segment_extent(lines.double(), points0.double(), *(x.double() for x in pose),
                                          conf["depth_range"])
        tau1 = line_direction(lines).double() @ points1.double().T  # [N, L, S]
        excess = (tau_min[..., None] - tau1).clamp(min=0) + (tau1 - tau_max[..., None]).clamp(min=0)
        distance = torch.hypot(distance.double(), excess).to(F.dtype)
    if conf["band"] == "propagated":
        if F_directions is None:
            raise ValueError("loss.band 'propagated' needs the uncertainty of F (F_directions).")
        tolerance = tolerance + conf["band_k"] * line_distance_std(F, F_directions, points0, points1).to(F.dtype)
    on_line = distance <= tolerance
    if mask1 is not None:
        on_line = on_line & mask1[:, None, :].bool()
    return on_line


def epipolar_pseudo_ground_truth(conf_matrix, on_line, argmax=True, min_conf=0.0):
    """The pseudo ground truth of the coarse epipolar loss.

    conf_matrix: [N, L, S] matching confidences; on_line: [N, L, S] from ``epipolar_cell_mask``.
    With ``argmax`` each row's target is its single highest-confidence on-line cell (ties: the
    lowest index); otherwise every on-line cell. With ``argmax`` and ``min_conf`` > 0, a row whose best on-line
    confidence is below ``min_conf`` gets no target (``coarse_epipolar_loss`` then leaves its on-line cells out).
    Returns (target [N, L, S] bool, rows [N, L] bool: rows whose line crosses image1).
    """
    rows = on_line.any(-1)
    if not argmax:
        return on_line, rows
    masked = torch.where(on_line, conf_matrix.detach(), -math.inf)
    best_conf, best = masked.max(-1, keepdim=True)
    labelled = rows[..., None] & (best_conf >= min_conf)
    target = torch.zeros_like(on_line).scatter_(-1, best, True) & labelled
    return target, rows


def coarse_epipolar_loss(conf_matrix, target, rows, conf=None, on_line=None):
    """Classification loss of the coarse confidences against the pseudo ground truth.

    'bce': binary cross-entropy of each valid row (one classification of an image0 cell over all image1
    cells: summed over the row), averaged over the rows; given ``on_line`` [N, L, S], a valid row without a target
    (``positive_min_conf``) has only its off-line cells as negatives: its match lies somewhere on the line, or
    nowhere in image1;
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
        # a row's sum −Σ_j log(1 − p_j) − Σ_targets [log p − log(1 − p)]: one pass over the [N, L, S] entries
        # instead of an entry-wise mix of both logs (training at 640×480 spends seconds in such passes)
        negatives = torch.log1p(-p)
        unlabelled = rows & ~target.any(-1) if on_line is not None else None
        if unlabelled is not None and unlabelled.any():  # none with the paper's loss: no [N, L, S] pass to make
            negatives = negatives.masked_fill(on_line & unlabelled[..., None], 0.0)
        negatives = negatives.sum(-1)[rows].sum()
        positives = p[target & rows[..., None]]
        return -(negatives + (positives.log() - torch.log1p(-positives)).sum()) / rows.sum()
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
