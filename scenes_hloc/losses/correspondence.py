"""The original LoFTR-family losses, supervised by correspondences from depth and pose (or a teacher's matches).

Used to pre-train a base model, to mix original-domain pairs into SCENES batches and to distil a peer's
matches. Coordinates are input pixels; coarse cells are represented by their grid points (index · cell size).
"""
import torch

from ..geometry import warp_points_with_depth
from .epipolar import grid_points

defaults = {
    "coarse_loss": "nll",  # 'nll' (log-space dual softmax: trains from scratch), 'focal' (LoFTR), 'ce'
    "focal_alpha": 0.25,
    "focal_gamma": 2.0,
    "depth_tolerance": 0.2,  # relative depth error of the occlusion test (LoFTR: 20 %)
    "fine_correct_threshold": 1.0,  # window units: fine GT must fall inside the window
    "coarse_weight": 1.0,  # 0 where the coarse level does not train (e.g. frozen by the trainer's optim.train_only)
    "fine_weight": 1.0,
}


def _nearest_cell(points, cell, hw_c):
    """(row-major index [...] of the grid point nearest to each point [..., 2], inside the grid [...])."""
    x, y = (points[..., 0] / cell[0]).round().long(), (points[..., 1] / cell[1]).round().long()
    inside = (x >= 0) & (x < hw_c[1]) & (y >= 0) & (y < hw_c[0])
    return y.clamp(0, hw_c[0] - 1) * hw_c[1] + x.clamp(0, hw_c[1] - 1), inside


def depth_correspondences(data, grids, depth_tolerance):
    """LoFTR's rule: grid points warped by depth and pose both ways must round-trip.

    grids: ((points0 [N, L, 2], cell0, hw0_c), (points1 [N, S, 2], cell1, hw1_c)). Returns (warped grid
    points w_pt0 [N, L, 2], warp valid [N, L], positive [N, L], their image1 cells j [N, L]).
    """
    (points0, cell0, hw0_c), (points1, cell1, hw1_c) = grids
    T_1to0 = torch.linalg.inv(data["T_0to1"].double())
    w_pt0, valid0 = warp_points_with_depth(points0, data["depth0"], data["K0"], data["K1"], data["T_0to1"],
                                           data["depth1"], depth_tolerance)
    w_pt1, valid1 = warp_points_with_depth(points1, data["depth1"], data["K1"], data["K0"], T_1to0,
                                           data["depth0"], depth_tolerance)
    j_of_i, inside0 = _nearest_cell(w_pt0, cell1, hw1_c)
    i_of_j, inside1 = _nearest_cell(w_pt1, cell0, hw0_c)
    valid0, valid1 = valid0 & inside0, valid1 & inside1
    round_trip = torch.gather(i_of_j, 1, j_of_i) == torch.arange(points0.shape[1], device=points0.device)
    positive = valid0 & torch.gather(valid1, 1, j_of_i) & round_trip
    positive[:, 0] = False  # LoFTR never supervises cell 0 (it is where invalid warps collapse)
    return w_pt0, valid0, positive, j_of_i


def _first_of_each(keys):
    """bool [M]: True at the first occurrence of each value of keys [M]."""
    unique, inverse = torch.unique(keys, return_inverse=True)
    first = torch.full((len(unique),), len(keys), dtype=torch.long, device=keys.device)
    first.scatter_reduce_(0, inverse, torch.arange(len(keys), device=keys.device), "amin")
    keep = torch.zeros(len(keys), dtype=torch.bool, device=keys.device)
    keep[first] = True
    return keep


def match_correspondences(data, grids):
    """Correspondences from given matches (a teacher's, distillation) instead of depth.

    Reads matches0, matches1 [N, K, 2] (input pixels) with matches_valid [N, K]. Each match supervises the
    grid point nearest to its image0 end, warped by the match's translation (grid point − match0 + match1:
    the grid point lies within half a cell of the match, where the local warp is close to a translation);
    per grid point the nearest match counts, and per image1 cell only the nearest of those, so the positives
    are one-to-one like depth's round trip. Returns what ``depth_correspondences`` returns.
    """
    (points0, cell0, hw0_c), (_, cell1, hw1_c) = grids
    n, length = points0.shape[:2]
    device = points0.device
    w_pt0 = torch.zeros(n, length, 2, dtype=torch.float64, device=device)
    positive = torch.zeros(n, length, dtype=torch.bool, device=device)
    j_of_i = torch.zeros(n, length, dtype=torch.long, device=device)
    for b in range(n):
        valid = data["matches_valid"][b].bool()
        match0, match1 = data["matches0"][b][valid].double(), data["matches1"][b][valid].double()
        i_ids, inside0 = _nearest_cell(match0, cell0, hw0_c)
        warped = match1 + points0[b, i_ids] - match0
        j_ids, inside1 = _nearest_cell(warped, cell1, hw1_c)
        inside = inside0 & inside1
        order = torch.argsort((points0[b, i_ids] - match0).norm(dim=-1)[inside], stable=True)
        i_ids, j_ids, warped = i_ids[inside][order], j_ids[inside][order], warped[inside][order]
        keep = _first_of_each(i_ids)
        i_ids, j_ids, warped = i_ids[keep], j_ids[keep], warped[keep]
        keep = _first_of_each(j_ids)
        i_ids, j_ids, warped = i_ids[keep], j_ids[keep], warped[keep]
        w_pt0[b, i_ids], positive[b, i_ids], j_of_i[b, i_ids] = warped, True, j_ids
    return w_pt0, positive.clone(), positive, j_of_i


@torch.no_grad()
def coarse_ground_truth(data, depth_tolerance=defaults["depth_tolerance"]):
    """LoFTR's coarse ground truth, per sample from depth or from given matches.

    Reads image0/1 and hw0_c, hw1_c; for depth samples (``has_depth`` [N], all of them when absent) depth0/1
    [N, H, W], K0/K1 [N, 3, 3], T_0to1 [N, 4, 4] (``depth_correspondences``); for match samples
    (``has_matches`` [N], optional) matches0/1 [N, K, 2], matches_valid [N, K] (``match_correspondences``).
    Samples of neither kind get no ground truth. Writes conf_matrix_gt [N, L, S], spv_b_ids, spv_i_ids,
    spv_j_ids and spv_w_pt0_i [N, L, 2] (image0 grid points warped into image1) with spv_w_pt0_valid [N, L].
    """
    (h0, w0), (h1, w1) = data["image0"].shape[2:], data["image1"].shape[2:]
    (h0c, w0c), (h1c, w1c) = data["hw0_c"], data["hw1_c"]
    cell0, cell1 = (w0 / w0c, h0 / h0c), (w1 / w1c, h1 / h1c)
    n, device = data["image0"].shape[0], data["image0"].device
    grids = ((grid_points((h0c, w0c), cell0, device, torch.float64).expand(n, -1, -1), cell0, (h0c, w0c)),
             (grid_points((h1c, w1c), cell1, device, torch.float64).expand(n, -1, -1), cell1, (h1c, w1c)))
    w_pt0 = torch.zeros(n, h0c * w0c, 2, dtype=torch.float64, device=device)
    valid0 = torch.zeros(n, h0c * w0c, dtype=torch.bool, device=device)
    positive, j_of_i = valid0.clone(), torch.zeros(n, h0c * w0c, dtype=torch.long, device=device)
    has_depth = data["has_depth"].bool() if "has_depth" in data else torch.ones(n, dtype=torch.bool, device=device)
    has_matches = data["has_matches"].bool() if "has_matches" in data else torch.zeros_like(has_depth)
    for rows, correspondences in ((has_depth, lambda: depth_correspondences(data, grids, depth_tolerance)),
                                  (has_matches, lambda: match_correspondences(data, grids))):
        if rows.any():
            for target, value in zip((w_pt0, valid0, positive, j_of_i), correspondences()):
                target[rows] = value[rows]
    b_ids, i_ids = positive.nonzero(as_tuple=True)
    j_ids = j_of_i[b_ids, i_ids]
    conf_gt = torch.zeros(n, h0c * w0c, h1c * w1c, device=device)
    conf_gt[b_ids, i_ids, j_ids] = 1
    data.update(conf_matrix_gt=conf_gt, spv_b_ids=b_ids, spv_i_ids=i_ids, spv_j_ids=j_ids,
                spv_w_pt0_i=w_pt0.float(), spv_w_pt0_valid=valid0)


def coarse_loss(data, conf=None):
    """Coarse loss on the ground-truth positives (padding-weighted mean); 0 without positives.

    'nll': −log of the dual-softmax probability, computed in log space from ``log_conf_matrix``
    (no clamp: the clamped form dies when training from scratch); 'focal': LoFTR's sparse focal
    loss on the clamped ``conf_matrix``; 'ce': −log p on the clamped confidences.
    """
    conf = {**defaults, **(conf or {})}
    positive = data["conf_matrix_gt"] > 0
    if not positive.any():
        return data["conf_matrix"].sum() * 0
    if conf["coarse_loss"] == "nll":
        if "log_conf_matrix" not in data:
            raise ValueError("coarse_loss 'nll' needs coarse features with a gradient, and these have none (a frozen "
                             "coarse level?); set loss.correspondence.coarse_weight to 0 when the coarse level does "
                             "not train")
        return -data["log_conf_matrix"][positive].mean()
    p = data["conf_matrix"][positive].clamp(1e-6, 1 - 1e-6)
    if conf["coarse_loss"] == "focal":
        return (-conf["focal_alpha"] * (1 - p) ** conf["focal_gamma"] * p.log()).mean()
    if conf["coarse_loss"] == "ce":
        return -p.log().mean()
    raise ValueError(f"Unknown coarse_loss '{conf['coarse_loss']}'; expected 'nll', 'focal' or 'ce'.")


def fine_ground_truth(data):
    """expec_f_gt [M, 2]: the warped image0 grid point relative to each image1 window, in window units."""
    (h1c, w1c), h1f = data["hw1_c"], data["hw1_f"][0]
    h1, w1 = data["image1"].shape[2:]
    cell = torch.tensor([w1 / w1c, h1 / h1c], device=data["j_ids"].device)
    fine_scale = h1 / h1f
    j_ids = data["j_ids"]
    corner1 = torch.stack([j_ids % w1c, j_ids // w1c], 1) * cell
    warped = data["spv_w_pt0_i"][data["b_ids"], data["i_ids"]]
    return (warped - corner1) / fine_scale / (data["W"] // 2)


def fine_loss(data, conf=None):
    """LoFTR's l2_with_std on the coarse pairs whose fine ground truth lies inside the window.

    As in LoFTR, every coarse pair (predicted or padded) whose image0 point has a valid warp counts.
    """
    conf = {**defaults, **(conf or {})}
    expec_f = data["expec_f"]
    if len(expec_f) == 0:
        return expec_f.sum() * 0
    target = fine_ground_truth(data)
    supervised = data["spv_w_pt0_valid"][data["b_ids"], data["i_ids"]]
    inside = target.abs().max(-1).values < conf["fine_correct_threshold"]
    keep = supervised & inside
    if not keep.any():
        return expec_f.sum() * 0
    inverse_std = 1.0 / expec_f[:, 2].clamp(min=1e-10)
    weight = (inverse_std / inverse_std.mean()).detach()
    return (weight[keep] * ((target[keep] - expec_f[keep, :2]) ** 2).sum(-1)).mean()


def total_loss(data, conf=None):
    """coarse_weight · coarse + fine_weight · fine (LoFTR weights 1, 1); returns (loss, {name: value}).
    A zero coarse weight leaves the coarse term out (reported as 0)."""
    conf = {**defaults, **(conf or {})}
    fine = fine_loss(data, conf)
    coarse = coarse_loss(data, conf) if conf["coarse_weight"] else fine.new_zeros(())
    total = conf["coarse_weight"] * coarse + conf["fine_weight"] * fine
    return total, {"coarse_gt": coarse.detach(), "fine_gt": fine.detach()}
