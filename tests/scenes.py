"""Test scenes: analytic two-view point sets, and shrunk configs of the synthetic renderer."""
from pathlib import Path

import cv2
import numpy as np

from scenes_hloc.config import resolve_bases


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


CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def small_config(name, scale=4, num_images=16, **overrides):
    """A domain config shrunk by ``scale`` (160x120 by default) and to ``num_images``.

    Longer steps keep the pairs' overlaps spanning the range with so few images; the overlap grid
    shrinks with the images, to keep the 640x480 default's number of samples.
    """
    conf = resolve_bases(CONFIGS / f"{name}.yaml")
    width, height = conf["image_size"]
    conf.update(image_size=[width // scale, height // scale], focal=conf["focal"] / scale, num_images=num_images,
                test_fraction=0.5, overlap_grid_step=max(1, 8 // scale))
    conf["motion"]["step"] *= 4
    for section, values in overrides.items():
        conf[section].update(values)
    return conf


def shifted_pair_batch(image0, image1, shift):
    """A trainer batch of one pair [1, C, H, W] whose image0 point x is image1's x - ``shift`` (2 px values): the F of a
    pure translation along the shift's direction, epipolar supervision only."""
    import torch
    from kornia.geometry.epipolar import cross_product_matrix
    direction = torch.tensor([*(np.asarray(shift) / np.linalg.norm(shift)), 0.0])[None]
    identity_pose = torch.eye(3)[None]
    mask = torch.ones(1, *image0.shape[2:], dtype=torch.bool)
    return {"image0": image0, "image1": image1, "mask0": mask, "mask1": mask.clone(), "epipolar": torch.ones(1),
            "F": cross_product_matrix(direction), "has_depth": torch.zeros(1), "has_matches": torch.zeros(1),
            "K0": identity_pose, "K1": identity_pose, "R_supervision": identity_pose,
            "t_supervision": direction, "bootstrapped": torch.zeros(1),
            "F_directions": torch.zeros(1, 0, 3)}
