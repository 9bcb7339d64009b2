"""Triangulate a COLMAP model with known poses from hloc features / matches (hloc's triangulation.main).

Every two-view geometry written here carries a configuration (CALIBRATED after the pose-based
check, UNCALIBRATED when verification is skipped): pycolmap >= 4.2.1 ignores UNDEFINED ones,
which silently gives models without points.
"""
import argparse
import copy
from pathlib import Path

import numpy as np
import pycolmap
import torch
from tqdm import tqdm

from . import logger
from .geometry import epipolar_line_distance
from .io.h5 import open_h5, read_matches
from .io.pairs import parse_pairs, unique_unordered

CALIBRATED = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
UNCALIBRATED = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
# the seed of every COLMAP RANSAC and mapper run here (verification, mapping, triangulation, localisation): COLMAP's
# default (-1) draws a new one per run, and the same matches then reconstruct differently (seen: 6 of 6 held-out
# images registered in one run, 3 in the next)
COLMAP_SEED = 0
VERIFY_OPTIONS = {"ransac": {"max_num_trials": 20000, "min_inlier_ratio": 0.1, "random_seed": COLMAP_SEED}}  # hloc's


def create_db_from_model(reconstruction, database_path):
    """A new database holding the model's cameras, rigs, frames and images with their ids; {name: id}."""
    database_path = Path(database_path)
    if database_path.exists():
        logger.warning("The database %s already exists, deleting it.", database_path)
        database_path.unlink()
    with pycolmap.Database.open(database_path) as db:
        for camera in reconstruction.cameras.values():
            camera = copy.copy(camera)
            camera.has_prior_focal_length = True
            db.write_camera(camera, use_camera_id=True)
        for rig in reconstruction.rigs.values():
            db.write_rig(rig, use_rig_id=True)
        for frame in reconstruction.frames.values():
            db.write_frame(frame, use_frame_id=True)
        for image in reconstruction.images.values():
            db.write_image(image, use_image_id=True)
    return {image.name: image_id for image_id, image in reconstruction.images.items()}


def import_features(image_ids, database_path, features_path):
    """Keypoints of every database image, +0.5 into COLMAP's pixel convention."""
    logger.info("Importing features into the database...")
    with open_h5(features_path) as hfile, pycolmap.Database.open(database_path) as db:
        for name, image_id in tqdm(image_ids.items(), desc="features", unit="image"):
            if name not in hfile or "keypoints" not in hfile[name]:
                raise KeyError(f"{features_path}: no keypoints for image '{name}' of the database; every image "
                               "of the model needs keypoints (dense matching only creates them for paired images).")
            keypoints = np.asarray(hfile[name]["keypoints"][()], dtype=np.float32).reshape(-1, 2) + 0.5
            db.write_keypoints(image_id, keypoints)


def import_matches(image_ids, database_path, pairs_path, matches_path, min_match_score=None,
                   skip_geometric_verification=False):
    """Matches of every pair (unordered, once); with skip_geometric_verification also as inliers."""
    logger.info("Importing matches into the database...")
    pairs = unique_unordered(parse_pairs(pairs_path))
    with pycolmap.Database.open(database_path) as db:
        for name0, name1 in tqdm(pairs, desc="matches", unit="pair"):
            for name in (name0, name1):
                if name not in image_ids:
                    raise KeyError(f"{pairs_path}: image '{name}' of pair ({name0}, {name1}) is not in the database.")
            matches, scores = read_matches(matches_path, name0, name1)
            if min_match_score:
                matches = matches[scores > min_match_score]
            matches = matches.astype(np.uint32)
            id0, id1 = image_ids[name0], image_ids[name1]
            db.write_matches(id0, id1, matches)
            if skip_geometric_verification:
                db.write_two_view_geometry(id0, id1, pycolmap.TwoViewGeometry(config=UNCALIBRATED,
                                                                              inlier_matches=matches))
    return pairs


def estimation_and_geometric_verification(database_path, pairs_path):
    """COLMAP's RANSAC verification (sets configurations itself)."""
    logger.info("Performing geometric verification of the matches...")
    pycolmap.verify_matches(database_path, pairs_path, options=VERIFY_OPTIONS)


def geometric_verification(image_ids, reference, database_path, features_path, pairs, matches_path, max_error=4.0):
    """hloc's pose-based check: inliers lie within ``max_error`` px (x noise) of both epipolar lines."""
    logger.info("Performing geometric verification of the matches...")
    keypoints, noise = {}, {}
    with open_h5(features_path) as hfile:
        for name in set(n for pair in pairs for n in pair):
            dataset = hfile[name]["keypoints"]
            noise[name] = float(dataset.attrs.get("uncertainty", 1.0))
            kpts = np.asarray(dataset[()], dtype=np.float64).reshape(-1, 2) + 0.5
            camera = reference.cameras[reference.images[image_ids[name]].camera_id]
            keypoints[name] = camera.cam_from_img(kpts) if len(kpts) else np.zeros((0, 2))
    inlier_ratios = []
    with pycolmap.Database.open(database_path) as db:
        for name0, name1 in tqdm(pairs, desc="verification", unit="pair"):
            id0, id1 = image_ids[name0], image_ids[name1]
            matches, _ = read_matches(matches_path, name0, name1)
            if len(matches) == 0:
                continue
            image0, image1 = reference.images[id0], reference.images[id1]
            camera0, camera1 = reference.cameras[image0.camera_id], reference.cameras[image1.camera_id]
            cam1_from_cam0 = image1.cam_from_world() * image0.cam_from_world().inverse()
            E = torch.from_numpy(pycolmap.essential_matrix_from_pose(cam1_from_cam0))
            points0, points1 = (torch.from_numpy(keypoints[name][idx]) for name, idx in (
                (name0, matches[:, 0]), (name1, matches[:, 1])))
            errors0 = epipolar_line_distance(points1, points0, E.T).numpy()  # normalised camera coordinates
            errors1 = epipolar_line_distance(points0, points1, E).numpy()
            valid = ((errors0 <= camera0.cam_from_img_threshold(noise[name0] * max_error))
                     & (errors1 <= camera1.cam_from_img_threshold(noise[name1] * max_error)))
            db.write_two_view_geometry(id0, id1, pycolmap.TwoViewGeometry(
                config=CALIBRATED, inlier_matches=matches[valid].astype(np.uint32)))
            inlier_ratios.append(valid.mean())
    if inlier_ratios:
        logger.info("mean/med/min/max valid matches %.2f/%.2f/%.2f/%.2f%%.", *(100 * f(inlier_ratios) for f in (
            np.mean, np.median, np.min, np.max)))


def run_triangulation(model_path, database_path, image_dir, reference_model, mapper_options=None):
    model_path = Path(model_path)
    model_path.mkdir(parents=True, exist_ok=True)
    logger.info("Running 3D triangulation...")
    return pycolmap.triangulate_points(reference_model, database_path, image_dir, model_path,
                                       options={"random_seed": COLMAP_SEED, **(mapper_options or {})})


def main(sfm_dir, reference_model, image_dir, pairs, features, matches, skip_geometric_verification=False,
         estimate_two_view_geometries=False, min_match_score=None, verbose=False, mapper_options=None):
    """Triangulate ``reference_model``'s posed images from the matches of ``pairs``; returns the model.

    Writes ``sfm_dir/database.db`` and the binary model files into ``sfm_dir``. ``verbose`` is
    accepted for hloc's signature; COLMAP logs through glog (``pycolmap.logging``).
    """
    sfm_dir, reference_model = Path(sfm_dir), Path(reference_model)
    for path in (reference_model, Path(features), Path(pairs), Path(matches)):
        if not path.exists():
            raise FileNotFoundError(f"Triangulation input {path} does not exist.")
    sfm_dir.mkdir(parents=True, exist_ok=True)
    database = sfm_dir / "database.db"
    reference = pycolmap.Reconstruction(reference_model)
    image_ids = create_db_from_model(reference, database)
    import_features(image_ids, database, features)
    pair_list = import_matches(image_ids, database, pairs, matches, min_match_score, skip_geometric_verification)
    if not skip_geometric_verification:
        if estimate_two_view_geometries:
            estimation_and_geometric_verification(database, pairs)
        else:
            geometric_verification(image_ids, reference, database, features, pair_list, matches)
    reconstruction = run_triangulation(sfm_dir, database, image_dir, reference, mapper_options)
    logger.info("Finished the triangulation with statistics:\n%s", reconstruction.summary())
    return reconstruction


def build_parser():
    parser = argparse.ArgumentParser(description="Triangulate a posed COLMAP model from hloc matches.")
    parser.add_argument("--sfm_dir", type=Path, required=True)
    parser.add_argument("--reference_sfm_model", type=Path, required=True)
    parser.add_argument("--image_dir", type=Path, required=True)
    parser.add_argument("--pairs", type=Path, required=True)
    parser.add_argument("--features", type=Path, required=True)
    parser.add_argument("--matches", type=Path, required=True)
    parser.add_argument("--skip_geometric_verification", action="store_true")
    parser.add_argument("--estimate_two_view_geometries", action="store_true")
    parser.add_argument("--min_match_score", type=float)
    return parser


if __name__ == "__main__":
    args = build_parser().parse_args()
    main(args.sfm_dir, args.reference_sfm_model, args.image_dir, args.pairs, args.features, args.matches,
         args.skip_geometric_verification, args.estimate_two_view_geometries, args.min_match_score)
