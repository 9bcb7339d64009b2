"""Sub-pixel accuracy of matchers: distance of their matches from the depth-warped truth.

    python benchmarks/bench_refinement.py --collection outputs/pretrain_scenes_base/data/indoor-val [--pairs 40] \
        [--weights CONF=PATH ...]

For each pair, keypoints1 of every match are warped into image0 with depth and pose (unoccluded
ones only) and compared with keypoints0. Rows: the shipped base run at its render size, at twice and
at three times it (its conf's long side, min_long_side 960), and SIFT; ``--weights`` adds registry confs run with
the given weights (e.g. ``scenes_half=outputs/pretrain_scenes_half/model.pt``; as in bench_matchers.py). Prints a
table of pixel-error percentiles.
"""
import argparse
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench_matchers import parse_weights
from scenes_hloc.data.depth import depth_path, read_depth, relative_transform
from scenes_hloc.geometry import warp_points_with_depth
from scenes_hloc.io.colmap import posed_images, read_model
from scenes_hloc.io.pairs import parse_pairs
from scenes_hloc.matching import match_image_pair, read_image
from scenes_hloc.models import get_conf, load_model


def match_errors(conf, root, pairs, images):
    """Pixel distances [M] of all matches of ``pairs`` from the truth (image0 side)."""
    matcher = load_model(conf["model"])
    errors = []
    for name0, name1 in tqdm(pairs, desc=conf["model"]["name"], unit="pair"):
        kpts0, kpts1, _ = match_image_pair(matcher, read_image(root / "images" / name0),
                                           read_image(root / "images" / name1), conf["preprocessing"])
        warped, valid = warp_points_with_depth(kpts1, read_depth(depth_path(root, name1)), images[name1]["K"],
                                               images[name0]["K"], relative_transform(images[name1], images[name0]),
                                               depth1=read_depth(depth_path(root, name0)))
        errors.append(np.linalg.norm(warped.numpy() - kpts0, axis=1)[valid.numpy()])
    return np.concatenate(errors)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--collection", type=Path, required=True, help="posed collection with depth/ (synthetic)")
    parser.add_argument("--pairs", type=int, default=40, help="first N pairs of pairs-test.txt")
    parser.add_argument("--weights", nargs="*", default=[], metavar="CONF=PATH",
                        help="extra rows: a registry conf with a checkpoint")
    args = parser.parse_args()
    pairs = parse_pairs(args.collection / "pairs-test.txt")[:args.pairs]
    images = posed_images(read_model(args.collection / "sparse"))
    rows = {"scenes_base at render size": get_conf("scenes_base", min_long_side=0),
            "scenes_base at twice it": get_conf("scenes_base", min_long_side=640),
            "scenes_base (its conf, long side 960)": get_conf("scenes_base"),
            "sift": get_conf("sift")}
    for name, weights in parse_weights(args.weights).items():
        rows[f"{name} ({weights})"] = get_conf(name, weights=weights)
    print(f"| matcher ({len(pairs)} pairs) | matches | median px | 90 % px | < 0.5 px | < 1 px |")
    print("|---|---|---|---|---|---|")
    for row, conf in rows.items():
        e = match_errors(conf, args.collection, pairs, images)
        print(f"| {row} | {len(e)} | {np.median(e):.2f} | {np.percentile(e, 90):.2f} | "
              f"{100 * np.mean(e < 0.5):.1f} % | {100 * np.mean(e < 1):.1f} % |")


if __name__ == "__main__":
    main()
