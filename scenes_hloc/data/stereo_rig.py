"""A real posed collection from the photographs of a stereo rig's chessboard calibration.

The rig is calibrated from the photographs themselves (OpenCV: corners, each camera's intrinsics and
distortion, then the rig's rotation and translation with the intrinsics fixed); the images are undistorted to
pinhole cameras and written with a COLMAP model and a pairs file, so ``scenes-hloc evaluate`` scores matchers on
them like on any posed collection. Each left/right pair shares the rig's relative pose; the world frame of a pair
is the board's (the board moves between pairs, so only a pair's two images are consistent with each other).

The ``opencv_stereo`` collection: OpenCV's sample data (``samples/data`` of the OpenCV sources; Debian and Ubuntu
ship it in package ``opencv-doc`` under ``/usr/share/doc/opencv-doc/examples/data``; licence Apache-2.0 and
BSD-3-Clause), ``left01..14.jpg`` / ``right01..14.jpg`` without 10: 13 photographed pairs, 640x480, of a person
holding a 9x6-corner board in an office.
"""
import json
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from .. import logger
from ..geometry import epipolar_errors, fundamental_from_pose
from ..io import atomic_write
from ..io.colmap import write_posed_model
from ..io.pairs import write_pairs
from ..matching import read_image
from .prepare import record_libraries, warn_if_other_libraries, write_image

confs = {
    "opencv_stereo": {
        "left": "left[0-9][0-9].jpg",  # glob patterns; the nth left image pairs with the nth right image
        "right": "right[0-9][0-9].jpg",
        "board": [9, 6],  # inner corners per row and column
        "provenance": "OpenCV sample data samples/data/left01..14.jpg, right01..14.jpg (Debian package opencv-doc: "
                      "examples/data)",
        "licence": "Apache-2.0 AND BSD-3-Clause (OpenCV)",
    },
}
# a calibration worse than this (RMS reprojection error of the board corners, px) is refused: the poses would
# not be ground truth at the precision the benchmark measures
MAX_RMS_PX = 1.0


def board_points(board):
    """[N, 3] the board's inner corners in board units (z = 0), in OpenCV's corner order."""
    columns, rows = board
    grid = np.mgrid[0:columns, 0:rows].T.reshape(-1, 2)
    return np.concatenate([grid, np.zeros((len(grid), 1))], axis=1).astype(np.float32)


def find_corners(image, board):
    """[N, 2] float32 sub-pixel board corners of a grey uint8 image, or None where the board is not found whole."""
    found, corners = cv2.findChessboardCorners(image, tuple(board),
                                               flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    return cv2.cornerSubPix(image, corners, (11, 11), (-1, -1), criteria).reshape(-1, 2)


def calibrate_rig(corners0, corners1, board, size):
    """Calibrate a stereo rig from the board corners seen by both cameras.

    corners0, corners1: lists of [N, 2] corners, one per pair, of the left and right camera; size: (w, h).
    Returns {"K0", "dist0", "K1", "dist1", "R", "t" (right camera from left camera), "board_R", "board_t"
    (left camera from board, one per pair), "rms_px" (each camera's and the rig's)}.
    """
    objects = [board_points(board)] * len(corners0)
    rms0, K0, dist0, rvecs, tvecs = cv2.calibrateCamera(objects, corners0, size, None, None)
    rms1, K1, dist1, _, _ = cv2.calibrateCamera(objects, corners1, size, None, None)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-6)
    rms, K0, dist0, K1, dist1, R, t, _, _ = cv2.stereoCalibrate(
        objects, corners0, corners1, K0, dist0, K1, dist1, size, criteria=criteria, flags=cv2.CALIB_FIX_INTRINSIC)
    return {"K0": K0, "dist0": dist0, "K1": K1, "dist1": dist1, "R": R, "t": t.reshape(3),
            "board_R": [cv2.Rodrigues(r)[0] for r in rvecs], "board_t": [v.reshape(3) for v in tvecs],
            "rms_px": {"left": float(rms0), "right": float(rms1), "rig": float(rms)}}


def undistorted_camera(K, dist, size):
    """Pinhole intrinsics of the undistorted image (every pixel valid) and its remap tables."""
    K_new, _ = cv2.getOptimalNewCameraMatrix(K, dist, size, 0)
    maps = cv2.initUndistortRectifyMap(K, dist, None, K_new, size, cv2.CV_32FC1)
    return K_new, maps


def main(source, output, conf="opencv_stereo"):
    """Build the posed collection ``conf`` (a name of ``confs`` or a dict like one) from the folder ``source``.

    Writes ``output/images/*.png`` (undistorted), ``output/sparse`` (COLMAP model), ``output/pairs.txt`` and
    ``output/collection.json`` (provenance, licence, calibration and its accuracy); returns ``output``.
    An existing complete collection is returned as it is.
    """
    conf = confs[conf] if isinstance(conf, str) else conf
    source, output = Path(source), Path(output)
    if (output / "collection.json").exists():
        warn_if_other_libraries(output)
        return output
    lefts, rights = sorted(source.glob(conf["left"])), sorted(source.glob(conf["right"]))
    if not lefts or len(lefts) != len(rights):
        raise ValueError(f"{source}: expected as many images matching '{conf['left']}' as '{conf['right']}' "
                         f"(at least one), found {len(lefts)} and {len(rights)}.")
    images, corners = [], []
    for left, right in tqdm(list(zip(lefts, rights)), desc="board corners", unit="pair"):
        pair = [read_image(path) for path in (left, right)]
        for path, image in zip((left, right), pair):
            first = images[0][0] if images else pair[0]
            if image.shape != first.shape:
                raise ValueError(f"{path}: size {image.shape[::-1]}, expected {first.shape[::-1]} like "
                                 f"{lefts[0].name} (one rig, one image size).")
        found = [find_corners(image, conf["board"]) for image in pair]
        for path, points in zip((left, right), found):
            if points is None:
                raise ValueError(f"{path}: no {conf['board'][0]}x{conf['board'][1]}-corner board found; every "
                                 f"image of the rig must show it whole.")
        images.append(pair)
        corners.append(found)
    size = images[0][0].shape[::-1]
    rig = calibrate_rig([c[0] for c in corners], [c[1] for c in corners], conf["board"], size)
    if rig["rms_px"]["rig"] > MAX_RMS_PX:
        raise ValueError(f"{source}: the rig's calibration reprojects the board corners with RMS "
                         f"{rig['rms_px']['rig']:.2f} px (more than {MAX_RMS_PX} px): its poses are no ground truth.")
    K0, maps0 = undistorted_camera(rig["K0"], rig["dist0"], size)
    K1, maps1 = undistorted_camera(rig["K1"], rig["dist1"], size)

    # the corners' distances (px) to their epipolar lines under the written cameras and rig pose
    F = fundamental_from_pose(*(torch.as_tensor(np.asarray(a, dtype=np.float64)) for a in (K0, K1, rig["R"], rig["t"])))
    names, Ks, Rs, ts, errors = [], [], [], [], []
    (output / "images").mkdir(parents=True, exist_ok=True)
    for (left, right), pair, found, board_R, board_t in zip(zip(lefts, rights), images, corners,
                                                           rig["board_R"], rig["board_t"]):
        for path, image, maps in ((left, pair[0], maps0), (right, pair[1], maps1)):
            write_image(output / "images" / f"{path.stem}.png", cv2.remap(image, *maps, cv2.INTER_LINEAR))
        names += [f"{left.stem}.png", f"{right.stem}.png"]
        Ks += [K0, K1]
        Rs += [board_R, rig["R"] @ board_R]
        ts += [board_t, rig["R"] @ board_t + rig["t"]]
        undistorted = [cv2.undistortPoints(points.reshape(-1, 1, 2), rig[f"K{i}"], rig[f"dist{i}"],
                                           P=K).reshape(-1, 2) for i, (points, K) in enumerate(zip(found, (K0, K1)))]
        errors.append(epipolar_errors(*undistorted, F))
    write_posed_model(output / "sparse", names, Ks, Rs, ts, [size] * len(names))
    write_pairs(output / "pairs.txt", [(names[i], names[i + 1]) for i in range(0, len(names), 2)])
    errors = np.concatenate(errors)
    summary = {"provenance": conf["provenance"], "licence": conf["licence"], "source": [p.name for p in lefts + rights],
               "pairs": len(lefts), "image_size": list(size), "board": conf["board"], "rms_px": rig["rms_px"],
               "baseline_direction": (rig["t"] / np.linalg.norm(rig["t"])).round(4).tolist(),
               "rotation_deg": float(np.degrees(np.linalg.norm(cv2.Rodrigues(rig["R"])[0]))),
               "corner_epipolar_error_px": {"median": float(np.median(errors)), "max": float(errors.max())}}
    record_libraries(output)
    with atomic_write(output / "collection.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2))
    logger.info("Stereo collection %s: %d pairs, rig RMS %.3f px, board corners %.3f px (median) from their "
                "epipolar lines.", output, len(lefts), rig["rms_px"]["rig"],
                summary["corner_epipolar_error_px"]["median"])
    return output
