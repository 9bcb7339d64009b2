"""Two-view geometry: epipolar matrices from poses, epipolar distances, pose errors and AUC,
relative pose estimation from matches, and depth-based correspondences.

Conventions: world-to-camera poses (x_cam = R x_world + t); pixel coordinates with the centre of
the top-left pixel at (0, 0) (hloc); F and E map image0 to image1, x1ᵀ F x0 = 0. Torch functions
are batched over leading dimensions (``*``) and differentiable; the RANSAC estimator and the AUC
are numpy, as they only serve evaluation.
"""
import cv2
import numpy as np
import torch
from kornia.geometry.conversions import vector_to_skew_symmetric_matrix
from kornia.geometry.epipolar import (fundamental_from_essential, left_to_right_epipolar_distance,
                                      relative_camera_motion, symmetrical_epipolar_distance)


def relative_pose(R0, t0, R1, t1):
    """Motion from camera0 to camera1, x1 = R x0 + t.

    R0, R1: [*, 3, 3] and t0, t1: [*, 3] world-to-camera poses. Returns R [*, 3, 3], t [*, 3].
    """
    R, t = relative_camera_motion(R0, t0[..., None], R1, t1[..., None])
    return R, t[..., 0]


def essential_from_pose(R, t):
    """E = [t]x R [*, 3, 3] for the relative pose R [*, 3, 3], t [*, 3]."""
    return vector_to_skew_symmetric_matrix(t) @ R


def fundamental_from_pose(K0, K1, R, t):
    """F = K1^-T [t]x R K0^-1 [*, 3, 3] for intrinsics K0, K1 [*, 3, 3] and relative pose R, t."""
    return fundamental_from_essential(essential_from_pose(R, t), K0, K1)


def epipolar_line_distance(kpts0, kpts1, F):
    """Distance [*, N] in image1 of kpts1 [*, N, 2] to the epipolar lines F·kpts0 (units of the points)."""
    return left_to_right_epipolar_distance(kpts0, kpts1, F)


def epipolar_errors(kpts0, kpts1, F):
    """Per match [M], the larger of its two point-to-epipolar-line distances (px) under F (x1ᵀ F x0 = 0)."""
    F = torch.as_tensor(F, dtype=torch.float64)
    kpts0, kpts1 = (torch.as_tensor(k, dtype=torch.float64).reshape(-1, 2) for k in (kpts0, kpts1))
    return torch.maximum(epipolar_line_distance(kpts0, kpts1, F), epipolar_line_distance(kpts1, kpts0, F.T)).numpy()


def normalize_keypoints(kpts, K):
    """Pixel keypoints [*, N, 2] to normalised camera coordinates with intrinsics K [*, 3, 3]."""
    focal = torch.stack([K[..., 0, 0], K[..., 1, 1]], -1)[..., None, :]
    centre = K[..., :2, 2][..., None, :]
    return (kpts - centre) / focal


def symmetric_epipolar_distance(kpts0, kpts1, K0, K1, E):
    """Squared symmetric epipolar distance [*, N] in normalised coordinates (the precision metric).

    kpts0, kpts1: [*, N, 2] pixels; K0, K1: [*, 3, 3]; E: [*, 3, 3] essential matrix (image0 -> image1).
    """
    return symmetrical_epipolar_distance(normalize_keypoints(kpts0, K0), normalize_keypoints(kpts1, K1), E)


def rotation_error(R_gt, R):
    """Angle in degrees [*] of the rotation R_gtᵀ R."""
    cos = ((R_gt.transpose(-1, -2) @ R).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.rad2deg(torch.acos(cos.clamp(-1.0, 1.0)))


def translation_error(t_gt, t, min_gt_norm=1e-9):
    """Angle in degrees [*] between translation directions, sign ambiguity folded (min(e, 180 - e)).

    A ground-truth translation shorter than ``min_gt_norm`` has no direction; its error is 0.
    """
    gt_norm = t_gt.norm(dim=-1)
    cos = (t_gt * t).sum(-1) / (gt_norm * t.norm(dim=-1)).clamp(min=1e-12)
    error = torch.rad2deg(torch.acos(cos.clamp(-1.0, 1.0)))
    error = torch.minimum(error, 180 - error)
    return torch.where(gt_norm < min_gt_norm, torch.zeros_like(error), error)


def pose_error(R_gt, t_gt, R, t):
    """(rotation error, translation-direction error) in degrees [*]; the pose error is their max."""
    return rotation_error(R_gt, R), translation_error(t_gt, t)


def pose_auc(errors, thresholds=(5, 10, 20)):
    """Area under the cumulative error curve up to each threshold, normalised to [0, 1].

    errors: per-pair pose errors in degrees (infinite = failed pair, counted, never dropped).
    Integrates the recall curve with the trapezoid rule, as in SuperGlue / LoFTR evaluations.
    """
    errors = np.sort(np.asarray(errors, dtype=np.float64))
    if len(errors) == 0:
        return {t: 0.0 for t in thresholds}
    recall = (np.arange(len(errors)) + 1) / len(errors)
    errors = np.concatenate(([0.0], errors))
    recall = np.concatenate(([0.0], recall))
    aucs = {}
    for threshold in thresholds:
        last = np.searchsorted(errors, threshold)
        curve_recall = np.concatenate((recall[:last], [recall[last - 1]]))
        curve_errors = np.concatenate((errors[:last], [threshold]))
        aucs[threshold] = float(np.trapezoid(curve_recall, x=curve_errors) / threshold)
    return aucs


def estimate_relative_pose(kpts0, kpts1, K0, K1, threshold=0.5, confidence=0.99999):
    """Relative pose from matches with OpenCV's five-point essential-matrix RANSAC.

    kpts0, kpts1: [N, 2] undistorted pixel coordinates; K0, K1: [3, 3]. The pixel ``threshold``
    is divided by the mean focal length of both cameras, as RANSAC runs on normalised coordinates.
    Among the candidate essential matrices, the decomposition with most cheirality inliers wins.
    Returns (R [3, 3], t [3] unit norm, inlier mask [N]) or None with fewer than 5 matches or on failure
    (including OpenCV errors on degenerate input).
    """
    kpts0, kpts1 = np.asarray(kpts0, np.float64).reshape(-1, 2), np.asarray(kpts1, np.float64).reshape(-1, 2)
    if len(kpts0) < 5:
        return None
    K0, K1 = np.asarray(K0, np.float64), np.asarray(K1, np.float64)
    norm0 = (kpts0 - K0[[0, 1], [2, 2]]) / K0[[0, 1], [0, 1]]
    norm1 = (kpts1 - K1[[0, 1], [2, 2]]) / K1[[0, 1], [0, 1]]
    mean_focal = np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])
    try:
        E, mask = cv2.findEssentialMat(norm0, norm1, np.eye(3), threshold=threshold / mean_focal,
                                       prob=confidence, method=cv2.RANSAC)
    except cv2.error:  # degenerate samples (e.g. repeated points) trip OpenCV's polynomial solver
        return None
    if E is None or E.size == 0:
        return None
    best = None
    for candidate in np.split(E, len(E) // 3):
        count, R, t, pose_mask = cv2.recoverPose(candidate, norm0, norm1, np.eye(3), 1e9, mask=mask.copy())
        if best is None or count > best[0]:
            best = (count, R, t[:, 0], pose_mask.ravel() > 0)
    return best[1], best[2], best[3]


def hartley_normalization(points):
    """T [3, 3] moving points [N, 2] to their centroid and scaling their mean distance from it to √2."""
    centre = points.mean(0)
    scale = np.sqrt(2) / max(np.linalg.norm(points - centre, axis=1).mean(), 1e-12)
    return np.array([[scale, 0, -scale * centre[0]], [0, scale, -scale * centre[1]], [0, 0, 1.0]])


def fundamental_uncertainty(F, kpts0, kpts1):
    """First-order uncertainty of a fundamental matrix from the residuals of the matches it was fitted to.

    F: [3, 3] (x1ᵀ F x0 = 0); kpts0, kpts1: [M, 2] its inlier matches (M > 7), pixels. In Hartley-normalised
    coordinates the algebraic residuals e = A·f (f the unit vector of F) of the least-squares fit give
    σ² = Σe² / (M − 7) and the covariance σ²·(AᵀA)⁺ restricted to F's 7 degrees of freedom (orthogonal to
    f, which fixes the scale, and to the gradient of det F, which keeps the rank 2). Returns [7, 3, 3]: its
    principal perturbations scaled to one standard deviation each, in the scale of the given F, so that
    F + Σ_k ξ_k·D_k with ξ ~ N(0, I) is F's first-order distribution.
    """
    kpts0, kpts1 = np.asarray(kpts0, np.float64).reshape(-1, 2), np.asarray(kpts1, np.float64).reshape(-1, 2)
    if len(kpts0) <= 7:
        raise ValueError(f"The uncertainty of F needs more than 7 matches, got {len(kpts0)}.")
    T0, T1 = hartley_normalization(kpts0), hartley_normalization(kpts1)
    h0 = np.c_[kpts0, np.ones(len(kpts0))] @ T0.T
    h1 = np.c_[kpts1, np.ones(len(kpts1))] @ T1.T
    F_normalized = np.linalg.inv(T1).T @ np.asarray(F, np.float64) @ np.linalg.inv(T0)
    scale = np.linalg.norm(F_normalized)
    f = (F_normalized / scale).ravel()
    A = (h1[:, :, None] * h0[:, None, :]).reshape(-1, 9)  # row i · vec(F) = x1_iᵀ F x0_i
    variance = np.sum((A @ f) ** 2) / (len(A) - 7)
    rows = f.reshape(3, 3)
    cofactor = np.stack([np.cross(rows[(i + 1) % 3], rows[(i + 2) % 3]) for i in range(3)])  # ∂det F / ∂F
    constraints = np.linalg.qr(np.stack([f, cofactor.ravel()], 1))[0]  # [9, 2] orthonormal
    basis = np.linalg.svd(np.eye(9) - constraints @ constraints.T)[0][:, :7]  # [9, 7]: the free directions
    eigenvalues, eigenvectors = np.linalg.eigh(basis.T @ A.T @ A @ basis)
    directions = (basis @ eigenvectors) * np.sqrt(variance / np.maximum(eigenvalues, 1e-300))  # [9, 7]
    return np.stack([scale * T1.T @ d.reshape(3, 3) @ T0 for d in directions.T])


def warp_points_with_depth(kpts0, depth0, K0, K1, T_0to1, depth1=None, depth_tolerance=0.05):
    """Where pixels of image0 land in image1, given depth and relative pose.

    kpts0: [*, N, 2] pixels of image0; depth0, depth1: [*, H, W] camera z-depth (0 or non-finite
    = no surface), sampled at the nearest pixel; K0, K1: [*, 3, 3]; T_0to1: [*, 4, 4] (x1 = T x0).
    Returns kpts1 [*, N, 2] and valid [*, N]: known depth, in front of camera1, inside image1 (of
    depth1's size, if given) and — with depth1 — not occluded (relative depth error < tolerance).
    Accepts numpy arrays too; always returns torch tensors.
    """
    kpts0, depth0, K0, K1, T_0to1 = (torch.as_tensor(x, dtype=torch.float64) for x in (kpts0, depth0, K0, K1, T_0to1))
    z0 = _sample_nearest(depth0, kpts0)
    valid = torch.isfinite(z0) & (z0 > 0)
    z0 = torch.where(valid, z0, torch.ones_like(z0))
    homogeneous = torch.cat([kpts0, torch.ones_like(kpts0[..., :1])], -1)
    points0 = (homogeneous @ torch.linalg.inv(K0).transpose(-1, -2)) * z0[..., None]
    points1 = points0 @ T_0to1[..., :3, :3].transpose(-1, -2) + T_0to1[..., None, :3, 3]
    z1 = points1[..., 2]
    projected = points1 @ K1.transpose(-1, -2)
    kpts1 = projected[..., :2] / z1[..., None].clamp(min=1e-9)
    valid = valid & (z1 > 1e-9)
    if depth1 is not None:
        depth1 = torch.as_tensor(depth1, dtype=torch.float64)
        height, width = depth1.shape[-2:]
        inside = (kpts1[..., 0] > -0.5) & (kpts1[..., 0] < width - 0.5) & (kpts1[..., 1] > -0.5) & (kpts1[..., 1] < height - 0.5)
        observed = _sample_nearest(depth1, kpts1)
        visible = torch.isfinite(observed) & (observed > 0) & ((observed - z1).abs() < depth_tolerance * z1.abs())
        valid = valid & inside & visible
    return kpts1, valid


def _sample_nearest(depth, kpts):
    """depth [*, H, W] at the nearest pixel of kpts [*, N, 2]; NaN outside the image."""
    height, width = depth.shape[-2:]
    x, y = kpts[..., 0].round().long(), kpts[..., 1].round().long()
    inside = (x >= 0) & (x < width) & (y >= 0) & (y < height)
    flat = depth.reshape(*depth.shape[:-2], height * width)
    index = (y.clamp(0, height - 1) * width + x.clamp(0, width - 1))
    values = torch.gather(flat, -1, index)
    return torch.where(inside, values, torch.full_like(values, float("nan")))
