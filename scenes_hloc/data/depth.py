"""Depth maps of posed collections and the correspondences they imply."""
from pathlib import Path

import numpy as np

from ..geometry import warp_points_with_depth


def depth_path(root, image_name):
    """Depth file of an image: ``<root>/depth/<image name without extension>.npy``."""
    return Path(root) / "depth" / Path(image_name).with_suffix(".npy")


def read_depth(path):
    """float32 [H, W] camera z-depth (0 = no surface)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"Depth map {path} does not exist.")
    depth = np.load(path, allow_pickle=False)
    if depth.ndim != 2 or depth.dtype.kind != "f":
        raise ValueError(f"Depth map {path} must be a 2D float array, got {depth.dtype} {depth.shape}.")
    return depth


def relative_transform(info0, info1):
    """4x4 T_0to1 (x1 = T x0) from two world-to-camera poses (``posed_images`` entries)."""
    T0, T1 = np.eye(4), np.eye(4)
    T0[:3, :3], T0[:3, 3] = info0["R"], info0["t"]
    T1[:3, :3], T1[:3, 3] = info1["R"], info1["t"]
    return T1 @ np.linalg.inv(T0)


def grid_correspondences(depth0, depth1, info0, info1, stride=8, depth_tolerance=0.05):
    """Ground-truth matches (kpts0 [M, 2], kpts1 [M, 2]) of image0 pixels on a ``stride`` grid.

    Only pixels with depth that land unoccluded inside image1 are kept.
    """
    height, width = depth0.shape
    ys, xs = np.mgrid[stride // 2:height:stride, stride // 2:width:stride]
    kpts0 = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float64)
    kpts1, valid = warp_points_with_depth(kpts0, depth0, info0["K"], info1["K"], relative_transform(info0, info1),
                                          depth1=depth1, depth_tolerance=depth_tolerance)
    valid = valid.numpy()
    return kpts0[valid], kpts1.numpy()[valid]


def ground_truth_matches(root, pairs, images, stride=8):
    """{(name0, name1): (kpts0, kpts1, scores)} from the depth maps under ``root`` (see ``depth_path``).

    ``images``: ``posed_images`` of the collection's model. Suits ``io.h5.write_raw_matches``.
    """
    matches = {}
    for name0, name1 in pairs:
        kpts0, kpts1 = grid_correspondences(read_depth(depth_path(root, name0)), read_depth(depth_path(root, name1)),
                                            images[name0], images[name1], stride)
        matches[(name0, name1)] = (kpts0, kpts1, np.ones(len(kpts0)))
    return matches
