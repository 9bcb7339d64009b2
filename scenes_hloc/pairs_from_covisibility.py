"""Image pairs from co-visibility in a COLMAP model (hloc's pairs_from_covisibility)."""
import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from . import logger
from .io.pairs import write_pairs


def main(model, output, num_matched):
    """Per image of ``model``, the ``num_matched`` images sharing most 3D points with it, most first."""
    logger.info("Reading the COLMAP model...")
    reconstruction = pycolmap.Reconstruction(model)
    logger.info("Extracting image pairs from covisibility info...")
    pairs = []
    for image_id, image in tqdm(reconstruction.images.items(), desc="covisibility", unit="image"):
        covisible = defaultdict(int)
        for point2D in image.points2D:
            if point2D.has_point3D():
                for element in reconstruction.points3D[point2D.point3D_id].track.elements:
                    if element.image_id != image_id:
                        covisible[element.image_id] += 1
        if not covisible:
            logger.info("Image %d does not have any covisibility.", image_id)
            continue
        ids, counts = np.array(list(covisible)), np.array(list(covisible.values()))
        top = ids[np.argsort(-counts, kind="stable")[:num_matched]]
        pairs += [(image.name, reconstruction.images[int(j)].name) for j in top]
    logger.info("Found %d pairs.", len(pairs))
    write_pairs(output, pairs)
    return Path(output)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="Pairs from co-visibility in a COLMAP model.")
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--num_matched", type=int, required=True)
    args = parser.parse_args()
    main(args.model, args.output, args.num_matched)
