"""Small analytic two-view scenes for tests: random 3D points seen by two pinhole cameras."""
import cv2
import numpy as np


def random_pose(rng, max_angle=15.0, baseline=1.0):
    """World-to-camera (R, t) of a camera near the origin looking down +z."""
    R = cv2.Rodrigues(np.deg2rad(max_angle) * rng.uniform(-1, 1, 3) / np.sqrt(3))[0]
    centre = rng.uniform(-baseline, baseline, 3) * [1, 1, 0.3]
    return R, -R @ centre


def intrinsics(focal=500.0, width=640, height=480):
    return np.array([[focal, 0, (width - 1) / 2], [0, focal * 1.02, (height - 1) / 2 + 3], [0, 0, 1.0]])


def project(points, K, R, t):
    cam = points @ R.T + t
    uv = cam @ K.T
    return uv[:, :2] / uv[:, 2:], cam[:, 2]


def two_view_scene(seed=0, num_points=400, width=640, height=480):
    """(points3D, [(K, R, t)] * 2, kpts0, kpts1) with every point visible in both images."""
    rng = np.random.default_rng(seed)
    points = np.concatenate([rng.uniform(-3, 3, (num_points * 3, 2)), rng.uniform(6, 12, (num_points * 3, 1))], 1)
    cameras = [(intrinsics(width=width, height=height), *random_pose(rng)) for _ in range(2)]
    visible = np.ones(len(points), bool)
    for K, R, t in cameras:
        uv, z = project(points, K, R, t)
        visible &= (z > 0) & (uv[:, 0] > 0) & (uv[:, 0] < width - 1) & (uv[:, 1] > 0) & (uv[:, 1] < height - 1)
    points = points[visible][:num_points]
    kpts = [project(points, K, R, t)[0] for K, R, t in cameras]
    return points, cameras, kpts[0], kpts[1]
