import math

import cv2
import numpy as np
import pytest
import torch

from scenes import intrinsics, random_pose
from scenes_hloc.geometry import fundamental_from_pose, relative_pose
from scenes_hloc.losses.epipolar import (coarse_epipolar_loss, combine, epipolar_cell_mask,
                                         epipolar_pseudo_ground_truth, fine_epipolar_loss, grid_points)

H_C, W_C, CELL = 6, 8, 8.0


def _fundamental(seed=0):
    rng = np.random.default_rng(seed)
    K = intrinsics(focal=60.0, width=W_C * 8, height=H_C * 8)
    (R0, t0), (R1, t1) = random_pose(rng, 10, 0.5), random_pose(rng, 10, 0.5)
    R, t = relative_pose(*(torch.from_numpy(x) for x in (R0, t0, R1, t1)))
    return fundamental_from_pose(torch.from_numpy(K), torch.from_numpy(K), R, t)


def test_cell_mask_matches_brute_force_distances():
    F = torch.stack([_fundamental(s) for s in range(3)])
    mask = epipolar_cell_mask(F, (H_C, W_C), (H_C, W_C), (CELL, CELL), (CELL, CELL))
    Fn = F.numpy()
    for b in range(3):
        for i in range(H_C * W_C):
            x0 = np.array([(i % W_C) * CELL, (i // W_C) * CELL, 1.0])
            a, bb, c = Fn[b] @ x0
            for j in range(H_C * W_C):
                x1, y1 = (j % W_C) * CELL, (j // W_C) * CELL
                distance = abs(a * x1 + bb * y1 + c) / math.hypot(a, bb)
                assert mask[b, i, j].item() == (distance <= math.sqrt(2) * CELL / 2), (b, i, j, distance)
    assert mask.any(-1).float().mean() > 0.3  # the lines do cross the image


def test_pseudo_ground_truth_is_best_on_line_cell_with_deterministic_ties():
    F = _fundamental(1)[None]
    on_line = epipolar_cell_mask(F, (H_C, W_C), (H_C, W_C), (CELL, CELL), (CELL, CELL))
    conf = torch.rand(1, H_C * W_C, H_C * W_C, generator=torch.Generator().manual_seed(0))
    target, rows = epipolar_pseudo_ground_truth(conf, on_line)
    assert torch.equal(rows, on_line.any(-1))
    assert (target.sum(-1) == rows.long()).all()  # exactly one positive per valid row
    assert (target <= on_line).all()
    for i in torch.nonzero(rows[0])[:, 0]:
        j = torch.nonzero(target[0, i])[0, 0]
        assert conf[0, i, j] == conf[0, i][on_line[0, i]].max()
    tied, _ = epipolar_pseudo_ground_truth(torch.ones_like(conf), on_line)
    first_on_line = on_line.float().argmax(-1)
    assert torch.equal(tied.float().argmax(-1)[rows], first_on_line[rows])
    whole, _ = epipolar_pseudo_ground_truth(conf, on_line, argmax=False)
    assert torch.equal(whole, on_line)


def test_pseudo_ground_truth_recovers_the_true_cell_on_a_planar_scene():
    # fronto-parallel plane at depth 4, camera1 translated: the true match of every cell is known
    K = torch.tensor([[64.0, 0, 31.5], [0, 64.0, 23.5], [0, 0, 1]], dtype=torch.float64)
    R, t = torch.eye(3, dtype=torch.float64), torch.tensor([-0.5, -0.25, 0], dtype=torch.float64)
    F = fundamental_from_pose(K, K, R, t)[None]
    points0 = grid_points((H_C, W_C), (CELL, CELL), dtype=torch.float64)
    true1 = points0 + K[0, 0] * t[:2] / 4.0  # shift of (-8, -4) px
    true_cell = torch.round(true1[:, 1] / CELL) * W_C + torch.round(true1[:, 0] / CELL)
    inside = (true1[:, 0] >= 0) & (true1[:, 1] >= 0)
    conf = torch.rand(1, H_C * W_C, H_C * W_C, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * 0.1
    conf[0, torch.nonzero(inside)[:, 0], true_cell[inside].long()] = 0.9  # a model that is right, with clutter
    on_line = epipolar_cell_mask(F, (H_C, W_C), (H_C, W_C), (CELL, CELL), (CELL, CELL))
    target, rows = epipolar_pseudo_ground_truth(conf, on_line)
    chosen = target[0].float().argmax(-1)
    assert torch.equal(chosen[inside], true_cell[inside].long())
    assert rows[0][inside].all()


def test_coarse_losses_prefer_the_target_and_validate_names():
    F = _fundamental(2)[None]
    on_line = epipolar_cell_mask(F, (H_C, W_C), (H_C, W_C), (CELL, CELL), (CELL, CELL))
    conf = torch.full((1, H_C * W_C, H_C * W_C), 0.02)
    target, rows = epipolar_pseudo_ground_truth(conf, on_line)
    sharp = conf.masked_fill(target, 0.9)
    for kind in ("bce", "focal"):
        assert coarse_epipolar_loss(sharp, target, rows, {"coarse_loss": kind}) < \
            coarse_epipolar_loss(conf, target, rows, {"coarse_loss": kind})
    with pytest.raises(ValueError, match="Unknown coarse_loss 'nll'"):
        coarse_epipolar_loss(conf, target, rows, {"coarse_loss": "nll"})
    no_rows = torch.zeros_like(rows)
    assert coarse_epipolar_loss(conf.requires_grad_(), target, no_rows).item() == 0


@pytest.mark.parametrize("kind", ["bce", "focal"])
def test_coarse_loss_counts_only_the_supervised_rows(kind):
    """A mixed batch: sample 1 is depth-supervised, so its rows are off even where it has targets."""
    F = torch.stack([_fundamental(4), _fundamental(5)])
    on_line = epipolar_cell_mask(F, (H_C, W_C), (H_C, W_C), (CELL, CELL), (CELL, CELL))
    conf = torch.rand(2, H_C * W_C, H_C * W_C, generator=torch.Generator().manual_seed(0)) * 0.5
    target, rows = epipolar_pseudo_ground_truth(conf, on_line)
    rows[1] = False
    alone = coarse_epipolar_loss(conf[:1], target[:1], rows[:1], {"coarse_loss": kind})
    mixed = coarse_epipolar_loss(conf, target, rows, {"coarse_loss": kind})
    assert target[1].any() and mixed.item() == pytest.approx(alone.item(), rel=1e-6)


def test_rows_below_the_positive_floor_get_no_target_and_keep_only_off_line_negatives():
    """positive_min_conf: a row whose best on-line cell is below it gets no positive, its on-line cells are left
    out of the BCE (moving them changes nothing) and its off-line cells stay negatives (moving them does)."""
    F = _fundamental(3)[None].double()
    on_line = epipolar_cell_mask(F, (H_C, W_C), (H_C, W_C), (CELL, CELL), (CELL, CELL))
    conf = torch.rand(1, H_C * W_C, H_C * W_C, generator=torch.Generator().manual_seed(3), dtype=torch.float64) * 0.05
    confident = torch.nonzero(on_line[0].any(-1))[::2, 0]  # every other valid row gets a confident on-line cell
    for i in confident:
        conf[0, i, torch.nonzero(on_line[0, i])[0, 0]] = 0.6
    target, rows = epipolar_pseudo_ground_truth(conf, on_line, min_conf=0.1)
    labelled = target[0].any(-1)
    assert torch.equal(torch.nonzero(labelled)[:, 0], confident)
    assert torch.equal(epipolar_pseudo_ground_truth(conf, on_line)[0].any(-1), rows)  # 0: every valid row
    unlabelled = torch.nonzero(rows[0] & ~labelled)[0, 0]
    off_line = torch.nonzero(~on_line[0, unlabelled])[0, 0]
    on_line_cell = torch.nonzero(on_line[0, unlabelled])[0, 0]
    loss = coarse_epipolar_loss(conf, target, rows, {"coarse_loss": "bce"}, on_line)
    moved_on, moved_off = conf.clone(), conf.clone()
    moved_on[0, unlabelled, on_line_cell] = 0.9
    moved_off[0, unlabelled, off_line] = 0.9
    assert coarse_epipolar_loss(moved_on, target, rows, {"coarse_loss": "bce"}, on_line).item() == \
        pytest.approx(loss.item(), rel=1e-12)
    assert coarse_epipolar_loss(moved_off, target, rows, {"coarse_loss": "bce"}, on_line) > loss + 1e-3


@pytest.mark.parametrize("argmax", [True, False])
def test_bce_is_the_row_sum_of_entry_wise_cross_entropies(argmax):
    """The one-pass form against its definition: −[t·log p + (1 − t)·log(1 − p)] summed over each supervised
    row, averaged over the rows; values and gradients, with one target per row and with the whole line."""
    F = torch.stack([_fundamental(6), _fundamental(7)]).double()
    on_line = epipolar_cell_mask(F, (H_C, W_C), (H_C, W_C), (CELL, CELL), (CELL, CELL))
    conf = torch.rand(2, H_C * W_C, H_C * W_C, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    conf[0, :3] = torch.tensor([0.0, 1.0, 1e-9]).repeat_interleave(H_C * W_C // 3 + 1)[:H_C * W_C]  # clamped
    target, rows = epipolar_pseudo_ground_truth(conf, on_line, argmax)
    rows[1, :5] = False
    conf.requires_grad_()
    p = conf.clamp(1e-6, 1 - 1e-6)
    reference = -(target * p.log() + (~target) * (1 - p).log())[rows].sum(-1).mean()
    expected, = torch.autograd.grad(reference, conf)
    loss = coarse_epipolar_loss(conf, target, rows, {"coarse_loss": "bce"})
    gradient, = torch.autograd.grad(loss, conf)
    assert loss.item() == pytest.approx(reference.item(), rel=1e-12)
    assert torch.allclose(gradient, expected, rtol=1e-10, atol=1e-15)


def test_fine_loss_gradient_moves_matches_toward_the_line_and_the_truth():
    F = _fundamental(3)
    rng = np.random.default_rng(0)
    points0 = torch.from_numpy(rng.uniform(5, 40, (200, 2)))
    lines = (torch.cat([points0, torch.ones(200, 1, dtype=torch.float64)], 1) @ F.T)
    normals = lines[:, :2] / lines[:, :2].norm(dim=1, keepdim=True)
    # a true correspondence somewhere on each line, and a prediction displaced off it
    foot = -lines[:, 2:] * lines[:, :2] / lines[:, :2].norm(dim=1, keepdim=True) ** 2
    along = torch.stack([-normals[:, 1], normals[:, 0]], 1)
    truth = foot + along * torch.from_numpy(rng.uniform(-20, 20, (200, 1)))
    prediction = (truth + torch.from_numpy(rng.normal(0, 3, (200, 2)))).requires_grad_(True)
    loss = fine_epipolar_loss(points0, prediction, F[None], torch.zeros(200, dtype=torch.long))
    loss.backward()
    step = prediction - 0.5 * prediction.grad * 200
    before = fine_epipolar_loss(points0, prediction.detach(), F[None], torch.zeros(200, dtype=torch.long))
    after = fine_epipolar_loss(points0, step.detach(), F[None], torch.zeros(200, dtype=torch.long))
    assert after < before
    true_distance_gradient = (prediction.detach() - truth) / (prediction.detach() - truth).norm(dim=1, keepdim=True)
    assert ((prediction.grad * true_distance_gradient).sum(1) > 0).all()
    for kind in ("huber", "cauchy"):
        assert fine_epipolar_loss(points0, prediction.detach(), F[None], torch.zeros(200, dtype=torch.long),
                                  {"fine_loss": kind}) > 0


def test_combination_honours_the_ablation_extremes():
    coarse, fine = torch.tensor(2.0), torch.tensor(4.0)
    assert combine(coarse, fine, 0.0) is coarse and combine(coarse, fine, 1.0) is fine
    assert combine(coarse, fine, 0.25).item() == pytest.approx(2.5)


def test_fine_loss_within_reach_ignores_matches_refinement_cannot_fix():
    F = _fundamental(4)[None]
    points0 = torch.tensor([[10.0, 12.0], [30.0, 20.0]], dtype=torch.float64)
    lines = torch.cat([points0, torch.ones(2, 1, dtype=torch.float64)], 1) @ F[0].T
    normals = lines[:, :2] / lines[:, :2].norm(dim=1, keepdim=True)
    foot = -lines[:, 2:] * lines[:, :2] / lines[:, :2].norm(dim=1, keepdim=True) ** 2
    coarse = foot + normals * torch.tensor([[3.0], [40.0]], dtype=torch.float64)  # near / far from the line
    refined = foot + normals * torch.tensor([[1.0], [36.0]], dtype=torch.float64)
    batch = torch.zeros(2, dtype=torch.long)
    within = fine_epipolar_loss(points0, refined, F, batch, None, coarse, reach=8.0)
    everything = fine_epipolar_loss(points0, refined, F, batch, {"fine_within_reach": False}, coarse, reach=8.0)
    assert within.item() == pytest.approx(1.0, abs=1e-6)
    assert everything.item() == pytest.approx(18.5, abs=1e-6)


def _posed_pair(seed, width=64, height=48):
    """(K, R, t) in float64 tensors with a batch dimension: a random relative pose between two cameras;
    seed -1: camera 1 turned 75° and moved sideways and back, so that part of camera 0's near field lies
    behind it (both ends of a segment bounded by camera 1's plane occur)."""
    K = intrinsics(focal=50.0, width=width, height=height)
    if seed == -1:
        R = cv2.Rodrigues(np.array([0.0, math.radians(75), 0.0]))[0]
        t = torch.tensor([[-1.0, 0.1, 0.5]], dtype=torch.float64)
        return torch.from_numpy(K)[None], torch.from_numpy(R)[None], t
    rng = np.random.default_rng(seed)
    (R0, t0), (R1, t1) = random_pose(rng, 20, 1.0), random_pose(rng, 20, 1.0)
    R, t = relative_pose(*(torch.from_numpy(x)[None] for x in (R0, t0, R1, t1)))
    return torch.from_numpy(K)[None], R, t


def _brute_force_segment_distances(K, R, t, point0, points1, depth_range):
    """Distances [S] of points1 [S, 2] to the image1 curve of point0's ray over depths in range and in front of
    camera 1, as a polyline of 4000 log-spaced inverse depths (exact up to the ends: the curve is a straight
    segment, traversed monotonically)."""
    near, far = depth_range
    lo, hi = 1 / far if np.isfinite(far) else 1e-6, 1 / near if near > 0 else 1e6
    inverse = np.concatenate([[0.0] if not np.isfinite(far) else [], np.geomspace(lo, hi, 4000)])
    ray = np.linalg.inv(K) @ np.array([*point0, 1.0])
    homogeneous = (K @ R @ ray)[None] + inverse[:, None] * (K @ t)[None]
    valid = homogeneous[:, 2] > 1e-9
    curve = homogeneous[valid, :2] / homogeneous[valid, 2:]
    if len(curve) < 2:
        return np.full(len(points1), math.inf)
    a, b = curve[:-1][None], curve[1:][None]  # [1, P, 2]
    offset = points1[:, None] - a
    along = np.clip((offset * (b - a)).sum(-1) / np.maximum(((b - a) ** 2).sum(-1), 1e-18), 0, 1)
    return np.linalg.norm(offset - along[..., None] * (b - a), axis=-1).min(1)


@pytest.mark.parametrize("depth_range", [None, [2.0, 6.0]])
def test_segment_mask_is_the_positive_depth_part_of_the_line(depth_range):
    hw, cell = (6, 8), (8.0, 8.0)
    points = grid_points(hw, cell, dtype=torch.float64).numpy()
    tolerance = math.sqrt(2) * 4
    removed = 0
    for seed in (-1, 0, 1, 2, 3):
        K, R, t = _posed_pair(seed)
        F = fundamental_from_pose(K, K, R, t)
        conf = {"segment": True, "depth_range": depth_range}
        segment = epipolar_cell_mask(F, hw, hw, cell, cell, pose=(K, K, R, t), conf=conf)[0].numpy()
        line = epipolar_cell_mask(F, hw, hw, cell, cell)[0].numpy()
        assert (segment <= line).all()
        removed += (line & ~segment).sum()
        for i in range(len(points)):
            distances = _brute_force_segment_distances(K[0].numpy(), R[0].numpy(), t[0].numpy(), points[i], points,
                                                       depth_range or (0.0, math.inf))
            clear = np.abs(distances - tolerance) > 0.05  # not on the tolerance's edge
            assert (segment[i] == (distances <= tolerance))[clear].all(), (seed, i)
    assert removed > 0


def test_segment_keeps_the_cell_of_every_true_match_in_range():
    hw, cell = (6, 8), (8.0, 8.0)
    points = grid_points(hw, cell, dtype=torch.float64)
    rng = np.random.default_rng(0)
    kept = 0
    for seed in range(6):
        K, R, t = _posed_pair(seed)
        F = fundamental_from_pose(K, K, R, t)
        segment = epipolar_cell_mask(F, hw, hw, cell, cell, pose=(K, K, R, t),
                                     conf={"segment": True, "depth_range": [3.0, 8.0]})[0]
        for i in range(len(points)):
            depth = rng.uniform(3.0, 8.0)
            ray = torch.linalg.inv(K[0]) @ torch.tensor([*points[i], 1.0], dtype=torch.float64)
            camera1 = R[0] @ (depth * ray) + t[0]
            if camera1[2] <= 0:
                continue
            x1 = (K[0] @ camera1)[:2] / camera1[2]
            j = (points - x1).norm(dim=1).argmin()  # the nearest grid point is within θ·w/2 of the true match
            if (points - x1).norm(dim=1).min() < 4:
                assert segment[i, j], (seed, i)
                kept += 1
    assert kept > 20


def test_propagated_band_matches_the_spread_under_pose_noise():
    from scenes_hloc.data.pairs_dataset import perturb_pose
    from scenes_hloc.losses.epipolar import (band_directions, line_distance_std, pose_fundamental_directions,
                                             signed_line_distance)
    K, R, t = _posed_pair(3)
    points0 = torch.tensor([[10.0, 12.0], [40.0, 30.0]], dtype=torch.float64)
    points1 = torch.tensor([[20.0, 20.0], [50.0, 8.0], [5.0, 40.0]], dtype=torch.float64)
    degrees = 0.3
    F = fundamental_from_pose(K, K, R, t)
    F = F / F.norm()
    directions = pose_fundamental_directions(K, K, R, t, [math.radians(degrees)] * 2)
    predicted = line_distance_std(F, directions, points0, points1)[0]
    assert torch.allclose(line_distance_std(3 * F, 3 * directions, points0, points1)[0], predicted)
    rng = np.random.default_rng(0)
    samples = []
    for _ in range(3000):
        R_noisy, t_noisy = perturb_pose(R[0].numpy(), t[0].numpy(), degrees, rng)
        F_noisy = fundamental_from_pose(K, K, torch.from_numpy(R_noisy)[None], torch.from_numpy(t_noisy)[None])
        samples.append(signed_line_distance(F_noisy, points0, points1)[0][0])
    measured = torch.stack(samples).std(0)
    assert predicted.min() > 0.05  # pixels: the noise does move the lines
    assert torch.allclose(predicted, measured, rtol=0.1)
    conf = {"band": "propagated"}
    pose = (K, K, R, t)
    wide = band_directions(pose, torch.tensor([False]), torch.zeros(1, 7, 3, 3, dtype=torch.float64), [2.0, 2.0])
    band = epipolar_cell_mask(F, (6, 8), (6, 8), (8.0, 8.0), (8.0, 8.0), pose=pose, F_directions=wide, conf=conf)
    fixed = epipolar_cell_mask(F, (6, 8), (6, 8), (8.0, 8.0), (8.0, 8.0))
    assert (fixed <= band).all() and band.sum() > fixed.sum()
    # a bootstrapped sample keeps the dataset's directions (here none: the fixed band)
    bootstrapped = band_directions(pose, torch.tensor([True]), torch.zeros(1, 7, 3, 3, dtype=torch.float64),
                                   [2.0, 2.0])
    assert torch.equal(epipolar_cell_mask(F, (6, 8), (6, 8), (8.0, 8.0), (8.0, 8.0), F_directions=bootstrapped,
                                          conf=conf), fixed)
    with pytest.raises(ValueError, match="uncertainty of F"):
        epipolar_cell_mask(F, (6, 8), (6, 8), (8.0, 8.0), (8.0, 8.0), conf=conf)
    with pytest.raises(ValueError, match="relative pose behind F"):
        epipolar_cell_mask(F, (6, 8), (6, 8), (8.0, 8.0), (8.0, 8.0), conf={"segment": True})
