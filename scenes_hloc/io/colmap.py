"""COLMAP models through pycolmap, with hloc's pixel convention at the boundary.

Inside scenes_hloc, pixel coordinates and intrinsics use hloc's convention: the centre of the
top-left pixel is (0, 0). COLMAP puts it at (0.5, 0.5), so principal points get -0.5 when read
and +0.5 when written, and keypoints get +0.5 before any pycolmap camera call.
"""
from pathlib import Path

import numpy as np
import pycolmap

from . import atomic_write

PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


def read_model(path):
    """Read a COLMAP model folder (binary or text) into a pycolmap.Reconstruction."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"COLMAP model folder {path} does not exist.")
    found = {p.name for p in path.iterdir()}
    if not ({"cameras.bin", "images.bin"} <= found or {"cameras.txt", "images.txt"} <= found):
        raise FileNotFoundError(
            f"{path} is not a COLMAP model: expected cameras.bin + images.bin (or the .txt pair), found {sorted(found)}.")
    try:
        reconstruction = pycolmap.Reconstruction(path)
    except Exception as error:  # pycolmap's messages do not name the model
        raise ValueError(f"{path}: not a readable COLMAP model ({type(error).__name__}: {error}).") from error
    missing = sorted({image.camera_id for image in reconstruction.images.values()} - set(reconstruction.cameras))
    if missing:
        raise ValueError(f"{path}: images refer to camera ids {missing[:5]} that cameras.* does not define.")
    return reconstruction


def pinhole_intrinsics(camera):
    """3x3 intrinsics (hloc pixel convention) of the undistorted pinhole camera matching ``camera``."""
    fx, fy = camera.focal_length_x, camera.focal_length_y
    cx, cy = camera.principal_point_x - 0.5, camera.principal_point_y - 0.5
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)


def undistort_keypoints(camera, keypoints):
    """Map hloc-convention keypoints [N, 2] of ``camera`` to the pixels of its undistorted pinhole twin."""
    keypoints = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    if camera.model.name in PINHOLE_MODELS or len(keypoints) == 0:
        return keypoints.copy()
    normalized = camera.cam_from_img(keypoints + 0.5)
    K = pinhole_intrinsics(camera)
    return normalized @ K[:2, :2].T + K[:2, 2]


def posed_images(reconstruction, model_path="model"):
    """Per image name: {"K", "R", "t", "size", "camera"} with world-to-camera R [3, 3], t [3].

    K is the undistorted pinhole intrinsics in hloc's pixel convention; size is (w, h).
    Raises a ValueError naming the image when its intrinsics or pose are not finite.
    """
    images = {}
    for image in reconstruction.images.values():
        camera = reconstruction.cameras[image.camera_id]
        K = pinhole_intrinsics(camera)
        pose = image.cam_from_world()
        R, t = pose.rotation.matrix(), np.asarray(pose.translation, dtype=np.float64)
        if not (np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0):
            raise ValueError(f"{model_path}: image {image.name} has invalid intrinsics {camera.params.tolist()} "
                             f"(camera {camera.camera_id}, {camera.model.name}); expected finite, positive focal lengths.")
        if not (np.isfinite(R).all() and np.isfinite(t).all()):
            raise ValueError(f"{model_path}: image {image.name} has a non-finite pose.")
        images[image.name] = {"K": K, "R": R, "t": t, "size": (camera.width, camera.height), "camera": camera}
    return images


def write_posed_model(output_dir, names, K, R, t, sizes):
    """Write a binary COLMAP model (no 3D points) of posed PINHOLE images.

    names: list of N image names; K [N, 3, 3] intrinsics in hloc's pixel convention;
    R [N, 3, 3], t [N, 3] world-to-camera; sizes [N, 2] as (w, h). Images with identical
    intrinsics and size share one camera. Returns the pycolmap.Reconstruction.
    """
    K, R, t, sizes = (np.asarray(a, dtype=np.float64) for a in (K, R, t, sizes))
    reconstruction = pycolmap.Reconstruction()
    camera_ids = {}
    for image_id, name in enumerate(names, 1):
        fx, fy, cx, cy = K[image_id - 1][0, 0], K[image_id - 1][1, 1], K[image_id - 1][0, 2], K[image_id - 1][1, 2]
        w, h = (int(round(s)) for s in sizes[image_id - 1])
        key = (fx, fy, cx, cy, w, h)
        if key not in camera_ids:
            camera_ids[key] = len(camera_ids) + 1
            camera = pycolmap.Camera(model="PINHOLE", width=w, height=h,
                                     params=[fx, fy, cx + 0.5, cy + 0.5], camera_id=camera_ids[key])
            reconstruction.add_camera_with_trivial_rig(camera)
        image = pycolmap.Image(name=name, camera_id=camera_ids[key], image_id=image_id)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(R[image_id - 1]), t[image_id - 1])
        reconstruction.add_image_with_trivial_frame(image, pose)
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    for filename in ("cameras.bin", "images.bin", "points3D.bin", "frames.bin", "rigs.bin"):
        (output_dir / filename).unlink(missing_ok=True)
    staging = output_dir / ".staging"
    staging.mkdir(exist_ok=True)
    reconstruction.write(staging)
    for written in staging.iterdir():
        with atomic_write(output_dir / written.name) as tmp:
            written.replace(tmp)
    staging.rmdir()
    return reconstruction
