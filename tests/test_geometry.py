import math

import numpy as np
import pytest
import torch

from scenes import two_view_scene
from scenes_hloc.geometry import (epipolar_line_distance, essential_from_pose, estimate_relative_pose,
                                  fundamental_from_pose, pose_auc, pose_error, relative_pose, rotation_error,
                                  symmetric_epipolar_distance, translation_error, warp_points_with_depth)


def _scene_tensors(seed=0):
    points, ((K0, R0, t0), (K1, R1, t1)), kpts0, kpts1 = two_view_scene(seed)
    T = [torch.from_numpy(x) for x in (K0, R0, t0, K1, R1, t1, kpts0, kpts1)]
    return points, T


def test_fundamental_from_pose_satisfies_epipolar_constraint():
    _, (K0, R0, t0, K1, R1, t1, kpts0, kpts1) = _scene_tensors()
    R, t = relative_pose(R0, t0, R1, t1)
    F = fundamental_from_pose(K0, K1, R, t)
    x0 = torch.cat([kpts0, torch.ones(len(kpts0), 1, dtype=kpts0.dtype)], 1)
    x1 = torch.cat([kpts1, torch.ones(len(kpts1), 1, dtype=kpts1.dtype)], 1)
    residual = (x1 @ F * x0).sum(1) / F.norm()
    assert residual.abs().max() < 1e-10
    # same F as the closed form K1^-T [t]x R K0^-1
    tx = torch.tensor([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]], dtype=t.dtype)
    expected = torch.linalg.inv(K1).T @ tx @ R @ torch.linalg.inv(K0)
    assert torch.allclose(F, expected, atol=1e-12)
    assert epipolar_line_distance(kpts0, kpts1, F).max() < 1e-8
    E = essential_from_pose(R, t)
    assert symmetric_epipolar_distance(kpts0, kpts1, K0, K1, E).max() < 1e-16


def test_line_distance_measures_perpendicular_pixels_and_is_differentiable():
    _, (K0, R0, t0, K1, R1, t1, kpts0, kpts1) = _scene_tensors(1)
    R, t = relative_pose(R0, t0, R1, t1)
    F = fundamental_from_pose(K0, K1, R, t)
    line = (torch.cat([kpts0[:1], torch.ones(1, 1, dtype=kpts0.dtype)], 1) @ F.T)[0]
    normal = line[:2] / line[:2].norm()
    moved = (kpts1[:1] + 3.0 * normal).requires_grad_(True)
    distance = epipolar_line_distance(kpts0[:1], moved, F)
    assert distance.item() == pytest.approx(3.0, abs=1e-9)
    distance.sum().backward()
    assert torch.allclose(moved.grad[0].abs(), normal.abs(), atol=1e-9)


def test_symmetric_distance_is_sum_of_squared_normalised_line_distances():
    _, (K0, R0, t0, K1, R1, t1, kpts0, kpts1) = _scene_tensors(2)
    R, t = relative_pose(R0, t0, R1, t1)
    E = essential_from_pose(R, t)
    noisy1 = kpts1 + torch.randn_like(kpts1)
    n0 = (kpts0 - K0[:2, 2]) / K0.diagonal()[:2]
    n1 = (noisy1 - K1[:2, 2]) / K1.diagonal()[:2]
    expected = epipolar_line_distance(n0, n1, E) ** 2 + epipolar_line_distance(n1, n0, E.T) ** 2
    assert torch.allclose(symmetric_epipolar_distance(kpts0, noisy1, K0, K1, E), expected, rtol=1e-6)


def test_pose_error_of_ground_truth_is_zero_and_angles_are_right():
    _, (K0, R0, t0, K1, R1, t1, _, _) = _scene_tensors(3)
    R, t = relative_pose(R0, t0, R1, t1)
    err_R, err_t = pose_error(R, t, R, -2.5 * t)  # scale and sign of t are not observable
    assert err_R.item() < 1e-5 and err_t.item() < 1e-5
    angle = math.radians(7.0)
    Rz = torch.tensor([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0], [0, 0, 1.0]],
                      dtype=torch.float64)
    assert rotation_error(R, R @ Rz).item() == pytest.approx(7.0, abs=1e-6)
    t1 = torch.tensor([1.0, 0, 0], dtype=torch.float64)
    t2 = torch.tensor([-math.cos(math.radians(30)), math.sin(math.radians(30)), 0], dtype=torch.float64)
    assert translation_error(t1, t2).item() == pytest.approx(30.0, abs=1e-6)


def test_auc_matches_hand_computed_value():
    # errors 1, 2, 3, inf: recall steps 1/4 per pair; area to 5 deg = (0.125 + 0.375 + 0.625 + 0.75 * 2) / 5
    aucs = pose_auc([3.0, math.inf, 1.0, 2.0], (5, 10))
    assert aucs[5] == pytest.approx(2.625 / 5)
    assert aucs[10] == pytest.approx((2.625 - 1.5 + 0.75 * 7) / 10)
    assert pose_auc([0.0] * 3, (5,))[5] == pytest.approx(1.0)
    assert pose_auc([math.inf] * 3, (5,))[5] == 0.0


def test_ransac_recovers_pose_from_exact_and_noisy_matches():
    _, (K0, R0, t0, K1, R1, t1, kpts0, kpts1) = _scene_tensors(4)
    R, t = relative_pose(R0, t0, R1, t1)
    rng = np.random.default_rng(0)
    noisy1 = kpts1.numpy() + rng.normal(0, 0.3, kpts1.shape)
    outliers = rng.uniform(0, 480, (80, 2))
    k0 = np.concatenate([kpts0.numpy(), outliers])
    k1 = np.concatenate([noisy1, rng.uniform(0, 480, (80, 2))])
    R_est, t_est, inliers = estimate_relative_pose(k0, k1, K0.numpy(), K1.numpy())
    err_R, err_t = pose_error(R, t, torch.from_numpy(R_est), torch.from_numpy(t_est))
    assert err_R < 0.5 and err_t < 2.0
    assert inliers[:len(kpts0)].mean() > 0.9 and inliers[len(kpts0):].mean() < 0.2
    assert estimate_relative_pose(k0[:4], k1[:4], K0.numpy(), K1.numpy()) is None


def test_warp_points_with_depth_of_a_plane():
    K = torch.tensor([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]], dtype=torch.float64)
    depth0 = torch.full((120, 160), 4.0, dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    T[0, 3] = 0.4  # camera1 sits 0.4 to the left: points move right by f * 0.4 / 4 = 20 px
    grid = torch.stack(torch.meshgrid(torch.arange(0, 160, 8.0), torch.arange(0, 120, 8.0), indexing="xy"), -1)
    kpts0 = grid.reshape(-1, 2).double()
    kpts1, valid = warp_points_with_depth(kpts0, depth0, K, K, T, depth1=depth0)
    assert torch.allclose(kpts1 - kpts0, torch.tensor([20.0, 0], dtype=torch.float64))
    assert torch.equal(valid, kpts1[:, 0] < 159.5)
    occluder = depth0.clone()
    occluder[:, 80:] = 1.0
    _, valid_occluded = warp_points_with_depth(kpts0, depth0, K, K, T, depth1=occluder)
    assert not valid_occluded[kpts1[:, 0] > 80.5].any()
    _, valid_no_depth = warp_points_with_depth(kpts0, torch.zeros_like(depth0), K, K, T)
    assert not valid_no_depth.any()


def test_ransac_on_degenerate_matches_is_a_counted_failure_not_a_crash(monkeypatch):
    import cv2

    def degenerate(*args, **kwargs):  # what OpenCV's polynomial solver raises on some degenerate samples
        raise cv2.error("(-215:Assertion failed) std::abs(coeffs[n].re) + std::abs(coeffs[n].im) > DBL_EPSILON")

    monkeypatch.setattr(cv2, "findEssentialMat", degenerate)
    _, (K0, R0, t0, K1, R1, t1, kpts0, kpts1) = _scene_tensors(5)
    assert estimate_relative_pose(kpts0.numpy(), kpts1.numpy(), K0.numpy(), K1.numpy()) is None


def test_fundamental_uncertainty_matches_the_spread_of_refits():
    """The first-order spread of F from one fit's inlier residuals against the spread of the line distances of
    300 least-squares refits under fresh pixel noise (the normalised eight-point algorithm: what the
    uncertainty is derived for)."""
    import cv2
    from scenes_hloc.geometry import fundamental_uncertainty
    _, ((K0, R0, t0), (K1, R1, t1)), kpts0, kpts1 = two_view_scene(1, num_points=200)
    probes0 = np.array([[50.0, 60.0], [320.0, 240.0], [600.0, 400.0]])
    R, t = (x.numpy() for x in relative_pose(*(torch.from_numpy(x) for x in (R0, t0, R1, t1))))
    probes1 = np.array([[300.0, 100.0], [100.0, 300.0], [500.0, 50.0]])
    rng = np.random.default_rng(0)

    def distances(F):
        lines = np.c_[probes0, np.ones(3)] @ F.T
        return (lines * np.c_[probes1, np.ones(3)]).sum(1) / np.hypot(lines[:, 0], lines[:, 1])

    fits, predicted = [], []
    for trial in range(300):
        noisy0, noisy1 = (k + rng.normal(0, 0.7, k.shape) for k in (kpts0, kpts1))
        F = cv2.findFundamentalMat(noisy0, noisy1, cv2.FM_8POINT)[0]
        fits.append(distances(F))
        if trial < 20:
            directions = fundamental_uncertainty(F, noisy0, noisy1)
            assert directions.shape == (7, 3, 3)
            step = 1e-4
            for D in directions:  # F stays rank 2 to first order
                rate = (np.linalg.det(F + step * D) - np.linalg.det(F - step * D)) / (2 * step)
                assert abs(rate) < 1e-6 * np.linalg.norm(D) * np.linalg.norm(F) ** 2
            derivatives = [(distances(F + step * D) - distances(F - step * D)) / (2 * step) for D in directions]
            predicted.append(np.sqrt(np.sum(np.square(derivatives), 0)))
    measured = np.std(fits, 0)
    assert measured.min() > 0.05  # pixels: the noise does move the lines
    np.testing.assert_allclose(np.mean(predicted, 0), measured, rtol=0.25)
    with pytest.raises(ValueError, match="more than 7 matches"):
        fundamental_uncertainty(F, kpts0[:7], kpts1[:7])
