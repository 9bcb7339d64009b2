"""A posed collection from an image sequence that ships with its camera poses.

Each image comes with a 4x4 world-to-camera matrix in a text file (the i-th image by name with the i-th pose file
by name) and the sequence with one pinhole camera. The images are written as PNG with a COLMAP model and a pairs
file, so ``scenes-hloc evaluate`` scores matchers on them like on any posed collection. Pairs: each image with the
first later image whose viewing direction has turned by at least ``pair_rotation_deg`` (a trajectory's
neighbours share little baseline, so a rotation floor keeps the translation direction measurable). The poses are
checked against the images themselves: the SIFT matches of every pair that a fundamental matrix fitted to them
keeps (pairs with at least 8 of them) must lie within a pixel of their epipolar lines under the poses (median), or
the collection is refused as no ground truth.

The ``visp_castle`` collection: ViSP's ``mbt-depth/Castle-simu`` sequence (Debian and Ubuntu ship it in package
``visp-images-data`` under ``/usr/share/visp-images-data/ViSP-images``; licence GPL-2, Inria), 40 **rendered**
640x480 grey images of a textureless castle model and a textured cube, with their poses, made for ViSP's
model-based tracker. A rendered collection, not photographs: it stands for a domain that none of the package's
models was trained on.
"""
import json
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from .. import logger
from ..geometry import epipolar_errors, fundamental_from_pose, relative_pose, rotation_error
from ..io import atomic_write
from ..io.colmap import write_posed_model
from ..io.pairs import write_pairs
from ..matching import read_image
from .prepare import record_libraries, warn_if_other_libraries, write_image

confs = {
    "visp_castle": {
        "images": "Images/Image_*.pgm",  # glob patterns under the source folder, paired in name order
        "poses": "CameraPose/Camera_*.txt",
        "camera": [700.0, 700.0, 320.0, 240.0],  # fx, fy, cx, cy: Config/chateau.xml's px, py, u0, v0
        "pair_rotation_deg": 10.0,
        "provenance": "ViSP images data mbt-depth/Castle-simu/Images, CameraPose, Config/chateau.xml (Debian package "
                      "visp-images-data: ViSP-images)",
        "licence": "GPL-2.0 (ViSP, Inria)",
        "rendered": True,
    },
}
# a pair whose SIFT inliers lie farther than this from their epipolar lines (median, px) refuses the collection:
# its poses would not be ground truth at the precision the benchmark measures
MAX_EPIPOLAR_ERROR_PX = 1.0


def read_pose(path):
    """(R [3, 3], t [3]) world-to-camera of a 4x4 matrix in a text file, checked to be a rigid transform."""
    try:
        T = np.loadtxt(path, dtype=np.float64)
    except ValueError as error:
        raise ValueError(f"{path}: expected a 4x4 matrix of numbers ({error}).") from None
    if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise ValueError(f"{path}: expected a 4x4 world-to-camera matrix with last row 0 0 0 1, got shape {T.shape}.")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise ValueError(f"{path}: the upper-left 3x3 block is not a rotation.")
    return R, T[:3, 3]


def rotation_pairs(rotations, min_deg):
    """Index pairs (i, j): each i with the first j > i whose rotation from i is at least ``min_deg``."""
    R = torch.as_tensor(np.asarray(rotations))
    angles = rotation_error(R[:, None], R[None])  # [N, N] degrees
    pairs = []
    for i in range(len(R)):
        later = torch.nonzero(angles[i, i + 1:] >= min_deg)
        if len(later):
            pairs.append((i, i + 1 + int(later[0])))
    return pairs


def sift_epipolar_error(image0, image1, F):
    """Median distance (px) under F of the SIFT matches of two grey images (ratio test 0.8) that a fundamental
    matrix fitted to them by RANSAC (1 px) keeps, and their number; (nan, count) when fewer than 8 remain. The
    RANSAC fit knows nothing of F: it only drops the wrong matches that a textureless scene gives SIFT."""
    sift = cv2.SIFT_create()
    (kpts0, desc0), (kpts1, desc1) = (sift.detectAndCompute(image, None) for image in (image0, image1))
    if desc0 is None or desc1 is None or len(kpts0) < 2 or len(kpts1) < 2:
        return float("nan"), 0
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(desc0, desc1, k=2)
    good = [m for m, n in (pair for pair in knn if len(pair) == 2) if m.distance < 0.8 * n.distance]
    if len(good) < 8:
        return float("nan"), len(good)
    points0 = np.float64([kpts0[m.queryIdx].pt for m in good])
    points1 = np.float64([kpts1[m.trainIdx].pt for m in good])
    _, inliers = cv2.findFundamentalMat(points0, points1, cv2.FM_RANSAC, 1.0, 0.999)
    inliers = np.zeros(len(good), bool) if inliers is None else inliers.ravel() > 0
    if inliers.sum() < 8:
        return float("nan"), int(inliers.sum())
    return float(np.median(epipolar_errors(points0[inliers], points1[inliers], F))), int(inliers.sum())


def main(source, output, conf="visp_castle"):
    """Build the posed collection ``conf`` (a name of ``confs`` or a dict like one) from the folder ``source``.

    Writes ``output/images/*.png``, ``output/sparse`` (COLMAP model), ``output/pairs.txt`` and
    ``output/collection.json`` (provenance, licence, the poses' check against SIFT); returns ``output``.
    An existing complete collection is returned as it is.
    """
    conf = confs[conf] if isinstance(conf, str) else conf
    source, output = Path(source), Path(output)
    if (output / "collection.json").exists():
        warn_if_other_libraries(output)
        return output
    image_paths, pose_paths = sorted(source.glob(conf["images"])), sorted(source.glob(conf["poses"]))
    if len(image_paths) < 2 or len(image_paths) != len(pose_paths):
        raise ValueError(f"{source}: expected as many images matching '{conf['images']}' as poses matching "
                         f"'{conf['poses']}' (at least two), found {len(image_paths)} and {len(pose_paths)}.")
    poses = [read_pose(path) for path in pose_paths]
    images = []
    for path in image_paths:
        image = read_image(path)
        if images and image.shape != images[0].shape:
            raise ValueError(f"{path}: size {image.shape[::-1]}, expected {images[0].shape[::-1]} like "
                             f"{image_paths[0].name} (one camera, one image size).")
        images.append(image)
    index_pairs = rotation_pairs([R for R, _ in poses], conf["pair_rotation_deg"])
    if not index_pairs:
        raise ValueError(f"{source}: no two images whose viewing directions differ by "
                         f"{conf['pair_rotation_deg']} degrees or more: no pair to benchmark.")

    fx, fy, cx, cy = conf["camera"]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    checks = {}
    for i, j in tqdm(index_pairs, desc="poses against SIFT", unit="pair"):
        R, t = relative_pose(*(torch.as_tensor(a) for a in (*poses[i], *poses[j])))
        F = fundamental_from_pose(torch.as_tensor(K), torch.as_tensor(K), R, t).numpy()
        error, matches = sift_epipolar_error(images[i], images[j], F)
        checks[f"{image_paths[i].stem} {image_paths[j].stem}"] = {"median_px": error, "matches": matches}
        if error > MAX_EPIPOLAR_ERROR_PX:
            raise ValueError(f"{image_paths[i].name} / {image_paths[j].name}: SIFT's {matches} RANSAC inliers lie "
                             f"{error:.2f} px (median) from their epipolar lines under the poses "
                             f"{pose_paths[i].name} / {pose_paths[j].name} (more than {MAX_EPIPOLAR_ERROR_PX} px): "
                             f"these poses, or the camera {conf['camera']}, are no ground truth for these images.")

    names = [f"{path.stem}.png" for path in image_paths]
    (output / "images").mkdir(parents=True, exist_ok=True)
    for name, image in zip(names, images):
        write_image(output / "images" / name, image)
    size = images[0].shape[::-1]
    write_posed_model(output / "sparse", names, [K] * len(names), [R for R, _ in poses], [t for _, t in poses],
                      [size] * len(names))
    write_pairs(output / "pairs.txt", [(names[i], names[j]) for i, j in index_pairs])
    checked = [check["median_px"] for check in checks.values() if check["matches"] >= 8]
    summary = {"provenance": conf["provenance"], "licence": conf["licence"], "rendered": conf["rendered"],
               "images": len(names), "pairs": len(index_pairs), "image_size": list(size), "camera": conf["camera"],
               "pair_rotation_deg": conf["pair_rotation_deg"],
               "sift_epipolar_error_px": {"median_of_pairs": float(np.median(checked)) if checked else None,
                                          "worst_pair": float(max(checked)) if checked else None,
                                          "pairs_checked": len(checked), "pairs": checks}}
    record_libraries(output)
    with atomic_write(output / "collection.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2))
    logger.info("Posed sequence %s: %d images, %d pairs, SIFT inliers %.3f px (median over pairs) from their "
                "epipolar lines.", output, len(names), len(index_pairs), summary["sift_epipolar_error_px"]
                ["median_of_pairs"] or float("nan"))
    return output
