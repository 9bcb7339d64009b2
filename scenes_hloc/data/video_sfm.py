"""A real posed collection from a video of a static scene: frames -> COLMAP SfM -> undistorted images, model, pairs.

The poses are COLMAP's (pycolmap: SIFT features, sequential matching, incremental mapping with bundle
adjustment over every kept frame, one shared camera with radial distortion), the pseudo ground truth that
MegaDepth and the Image Matching Challenge use; the images are then undistorted to one PINHOLE camera. Being
SIFT's, the poses favour no learned matcher, but they are only as good as SIFT on the video: the collection
records the reconstruction's reprojection error and track length, and a reconstruction that leaves frames
out or is inaccurate is refused. Evaluation pairs are frames that share enough 3D points, with a relative
rotation in a range that makes the pair a matching problem rather than a near-duplicate.

Collections (``confs``), all from ViSP's dataset (Debian/Ubuntu package ``visp-images-data``, folder
``/usr/share/visp-images-data/ViSP-images``; Inria, licence GPL-2; read from the installed package, not shipped):
- ``visp_cube`` (``mbt/cube``): a hand-held camera around a textured cube on a plain office desk, 218 frames
  640x480, every 3rd kept (73);
- ``visp_mire`` (``mire-2``): a camera moving towards a four-dot target in front of posters, 501 frames
  384x288, every 10th kept.
"""
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from tqdm import tqdm

from .. import logger
from ..io import atomic_write
from ..io.pairs import write_pairs

VISP = {"provenance": "ViSP dataset (visp-images), Debian package visp-images-data: ViSP-images/",
        "licence": "GPL-2 (Inria); read from the installed package, not redistributed"}
confs = {
    "visp_cube": {**VISP, "frames": "mbt/cube/image[0-9][0-9][0-9][0-9].pgm", "frame_step": 3},
    "visp_mire": {**VISP, "frames": "mire-2/image.[0-9][0-9][0-9][0-9].pgm", "frame_step": 10},
}
defaults = {
    "rotation_range": [10.0, 40.0],  # degrees between the two cameras of an evaluation pair
    "min_shared_points": 50,  # 3D points both frames of an evaluation pair observe
    "max_pairs": 60,  # evaluation pairs, drawn evenly (seeded) from those that qualify
    "seed": 0,
    "max_reprojection_error_px": 1.5,  # a reconstruction less accurate than this is no ground truth
}


def rotation_deg(R):
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def keep_frames(source, conf, folder):
    """Every ``frame_step``-th frame of ``source`` matching ``conf['frames']``, written as PNG into ``folder``."""
    frames = sorted(Path(source).glob(conf["frames"]))[::conf["frame_step"]]
    if len(frames) < 8:
        raise ValueError(f"{source}: expected a video's frames matching '{conf['frames']}' (at least 8 after keeping "
                         f"every {conf['frame_step']}), found {len(frames)}.")
    folder.mkdir(parents=True)
    for path in tqdm(frames, desc="frames", unit="frame"):
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise ValueError(f"{path}: not a readable image.")
        cv2.imwrite(str(folder / f"{path.stem}.png"), image)
    return [path.name for path in frames]


def reconstruct(work, images):
    """COLMAP's SIFT SfM of the frames in ``images``: the largest reconstruction (pycolmap.Reconstruction)."""
    database = work / "database.db"
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap, pairing.loop_detection = 10, False
    level, pycolmap.logging.minloglevel = pycolmap.logging.minloglevel, 1  # no per-image INFO lines
    try:
        with tqdm(total=3, desc="SfM (features, sequential matching, mapping)", unit="step") as steps:
            pycolmap.extract_features(database, images, camera_mode=pycolmap.CameraMode.SINGLE,
                                      device=pycolmap.Device.cpu)
            steps.update()
            pycolmap.match_sequential(database, pairing_options=pairing, device=pycolmap.Device.cpu)
            steps.update()
            models = pycolmap.incremental_mapping(database, images, work / "sparse")
            steps.update()
    finally:
        pycolmap.logging.minloglevel = level
    if not models:
        raise ValueError(f"{images}: COLMAP reconstructed nothing from these frames (does the camera move?).")
    return max(models.values(), key=lambda model: model.num_reg_images())


def evaluation_pairs(model, rotation_range, min_shared_points, max_pairs, seed):
    """[(name0, name1)] of registered frames sharing ``min_shared_points`` 3D points, rotated within the range."""
    images = sorted(model.images.values(), key=lambda image: image.name)
    points = [{p.point3D_id for p in image.points2D if p.has_point3D()} for image in images]
    rotations = [image.cam_from_world().rotation.matrix() for image in images]
    candidates = []
    for i in range(len(images)):
        for j in range(i + 1, len(images)):
            angle = rotation_deg(rotations[j] @ rotations[i].T)
            if rotation_range[0] <= angle <= rotation_range[1] and len(points[i] & points[j]) >= min_shared_points:
                candidates.append((images[i].name, images[j].name))
    if len(candidates) > max_pairs:
        chosen = np.random.default_rng(seed).choice(len(candidates), max_pairs, replace=False)
        candidates = [candidates[k] for k in sorted(chosen)]
    return candidates


def main(source, output, conf="visp_cube", **options):
    """Build the posed collection ``conf`` (a name of ``confs`` or a dict like one) from the folder ``source``.

    Writes ``output/images`` (undistorted PNGs), ``output/sparse`` (PINHOLE COLMAP model), ``output/pairs.txt`` and
    ``output/collection.json`` (provenance, licence, reconstruction accuracy), all at once (built beside ``output``
    and renamed); an existing collection is returned as it is. ``options`` override ``defaults``.
    """
    name = conf if isinstance(conf, str) else None
    conf = confs[conf] if isinstance(conf, str) else conf
    unknown = set(options) - set(defaults)
    if unknown:
        raise ValueError(f"video_sfm: unknown options {sorted(unknown)}; expected some of {sorted(defaults)}.")
    options = {**defaults, **options}
    output = Path(output)
    if (output / "collection.json").exists():
        return output
    if output.exists() and any(output.iterdir()):
        raise ValueError(f"{output} exists and is no finished collection (no collection.json); give a new folder.")
    work = output.with_name(output.name + ".building")
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    try:
        sources = keep_frames(source, conf, work / "frames")
        model = reconstruct(work, work / "frames")
        registered, error = model.num_reg_images(), model.compute_mean_reprojection_error()
        if registered < len(sources) or error > options["max_reprojection_error_px"]:
            raise ValueError(f"{source}: COLMAP registered {registered} of {len(sources)} frames with a mean "
                             f"reprojection error of {error:.2f} px; a ground truth needs all frames within "
                             f"{options['max_reprojection_error_px']} px.")
        camera = next(iter(model.cameras.values()))
        (work / "sparse" / "largest").mkdir()
        model.write(work / "sparse" / "largest")
        pycolmap.undistort_images(work / "undistorted", work / "sparse" / "largest", work / "frames")
        collection = work / "collection"
        collection.mkdir()
        (work / "undistorted" / "images").rename(collection / "images")
        (work / "undistorted" / "sparse").rename(collection / "sparse")
        pairs = evaluation_pairs(model, options["rotation_range"], options["min_shared_points"], options["max_pairs"],
                                 options["seed"])
        if not pairs:
            raise ValueError(f"{source}: no two frames share {options['min_shared_points']} points at a rotation "
                             f"within {options['rotation_range']} degrees.")
        write_pairs(collection / "pairs.txt", pairs)
        summary = {"name": name, "provenance": conf["provenance"], "licence": conf["licence"], "frames": sources,
                   "options": options, "pairs": len(pairs), "registered": registered,
                   "points": model.num_points3D(), "mean_track_length": model.compute_mean_track_length(),
                   "mean_reprojection_error_px": error, "camera": {"model": camera.model.name,
                                                                  "params": camera.params.tolist()}}
        with atomic_write(collection / "collection.json") as tmp:
            tmp.write_text(json.dumps(summary, indent=2))
        if output.exists():
            output.rmdir()
        collection.rename(output)
    finally:  # what a failed build leaves behind, and the build folder of a finished one
        shutil.rmtree(work, ignore_errors=True)
    logger.info("Video collection %s: %d frames registered, reprojection error %.2f px, %d evaluation pairs.",
                output, registered, error, len(pairs))
    return output
