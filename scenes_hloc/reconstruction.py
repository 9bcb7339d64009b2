"""Structure from motion with unknown poses from hloc features / matches (hloc's reconstruction.main)."""
import argparse
import multiprocessing
import shutil
from pathlib import Path

import pycolmap

from . import logger
from .triangulation import COLMAP_SEED, estimation_and_geometric_verification, import_features, import_matches

MODEL_FILES = ("images.bin", "cameras.bin", "points3D.bin", "frames.bin", "rigs.bin")


def create_empty_db(database_path):
    database_path = Path(database_path)
    if database_path.exists():
        logger.warning("The database %s already exists, deleting it.", database_path)
        database_path.unlink()
    with pycolmap.Database.open(database_path):
        pass


def import_images(image_dir, database_path, camera_mode, image_list=None, options=None):
    logger.info("Importing images into the database...")
    image_dir = Path(image_dir)
    if not image_dir.is_dir() or not any(image_dir.iterdir()):
        raise FileNotFoundError(f"No images found in {image_dir}.")
    pycolmap.import_images(database_path, image_dir, camera_mode, image_names=list(image_list or []),
                           options=options or {})


def get_image_ids(database_path):
    with pycolmap.Database.open(database_path) as db:
        return {image.name: image.image_id for image in db.read_all_images()}


def run_reconstruction(sfm_dir, database_path, image_dir, options=None):
    """Incremental mapping; the model with most registered images is moved into ``sfm_dir``."""
    models_path = Path(sfm_dir) / "models"
    models_path.mkdir(exist_ok=True, parents=True)
    logger.info("Running 3D reconstruction...")
    options = {"num_threads": min(multiprocessing.cpu_count(), 16), "random_seed": COLMAP_SEED, **(options or {})}
    reconstructions = pycolmap.incremental_mapping(database_path, image_dir, models_path, options=options)
    if not reconstructions:
        logger.error("Could not reconstruct any model!")
        return None
    logger.info("Reconstructed %d model(s).", len(reconstructions))
    largest_index = max(reconstructions, key=lambda i: reconstructions[i].num_reg_images())
    logger.info("Largest model is #%d with %d images.", largest_index,
                reconstructions[largest_index].num_reg_images())
    for filename in MODEL_FILES:
        if (Path(sfm_dir) / filename).exists():
            (Path(sfm_dir) / filename).unlink()
        shutil.move(str(models_path / str(largest_index) / filename), str(sfm_dir))
    return reconstructions[largest_index]


def main(sfm_dir, image_dir, pairs, features, matches, camera_mode=pycolmap.CameraMode.AUTO, verbose=False,
         skip_geometric_verification=False, min_match_score=None, image_list=None, image_options=None,
         mapper_options=None):
    """Reconstruct the images of ``image_dir`` (or ``image_list``) from the matches of ``pairs``.

    Returns the pycolmap.Reconstruction with most registered images (also written into ``sfm_dir``),
    or None when nothing could be reconstructed. image_options: pycolmap.ImageReaderOptions keys
    (camera_model, camera_params, ...); mapper_options: pycolmap.IncrementalPipelineOptions keys.
    ``verbose`` is accepted for hloc's signature; COLMAP logs through glog (``pycolmap.logging``).
    """
    for path in (Path(features), Path(pairs), Path(matches)):
        if not path.exists():
            raise FileNotFoundError(f"Reconstruction input {path} does not exist.")
    sfm_dir = Path(sfm_dir)
    sfm_dir.mkdir(parents=True, exist_ok=True)
    database = sfm_dir / "database.db"
    create_empty_db(database)
    import_images(image_dir, database, camera_mode, image_list, image_options)
    image_ids = get_image_ids(database)
    import_features(image_ids, database, features)
    import_matches(image_ids, database, pairs, matches, min_match_score, skip_geometric_verification)
    if not skip_geometric_verification:
        estimation_and_geometric_verification(database, pairs)
    reconstruction = run_reconstruction(sfm_dir, database, image_dir, mapper_options)
    if reconstruction is not None:
        logger.info("Reconstruction statistics:\n%s\n\tnum_input_images = %d", reconstruction.summary(),
                    len(image_ids))
    return reconstruction


def build_parser():
    parser = argparse.ArgumentParser(description="Structure from motion from hloc matches (unknown poses).")
    parser.add_argument("--sfm_dir", type=Path, required=True)
    parser.add_argument("--image_dir", type=Path, required=True)
    parser.add_argument("--pairs", type=Path, required=True)
    parser.add_argument("--features", type=Path, required=True)
    parser.add_argument("--matches", type=Path, required=True)
    parser.add_argument("--camera_mode", default="AUTO", choices=list(pycolmap.CameraMode.__members__))
    parser.add_argument("--skip_geometric_verification", action="store_true")
    parser.add_argument("--min_match_score", type=float)
    return parser


if __name__ == "__main__":
    args = build_parser().parse_args()
    main(args.sfm_dir, args.image_dir, args.pairs, args.features, args.matches,
         pycolmap.CameraMode.__members__[args.camera_mode], skip_geometric_verification=args.skip_geometric_verification,
         min_match_score=args.min_match_score)
