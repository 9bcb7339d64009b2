"""Bootstrapped supervision: fundamental matrices estimated from a base matcher's own matches.

For every pair of an unposed collection, the base matcher's matches go through OpenCV's F
RANSAC; a pair is accepted as supervision with at least ``min_matches`` matches and
``min_inliers`` inliers (paper: 100 and 20). The supervision h5 (format: ``io.supervision``) stores the
accepted pairs' inliers, and rejected pairs too, so a resumed run skips them. Under torchrun each rank
matches its share of the pairs into its own shard file; rank 0 merges the shards.
"""
import contextlib
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from .. import logger
from ..config import check_number
from ..io import exclusive
from ..io.h5 import names_to_pair
from ..io.supervision import merge_supervision, stored_pair_keys, write_supervision
from ..io.pairs import parse_pairs, unique_unordered
from ..matching import match_image_pair, read_image
from ..models import get_conf, load_model
from . import distributed

confs = {
    "paper": {"ransac_threshold": 0.5, "ransac_confidence": 0.99999, "min_matches": 100, "min_inliers": 20,
              "flush_every": 100},
}


def teacher_matcher(teacher):
    """The registry conf of a teacher ({"conf", "weights", "long_side"}) matching at its long side."""
    matcher = get_conf(teacher["conf"], weights=teacher["weights"])
    matcher["preprocessing"]["resize_max"] = teacher["long_side"]
    if "min_long_side" in matcher["model"]:  # the learned models upsample small images to their run size
        matcher["model"]["min_long_side"] = teacher["long_side"]
    return matcher


def estimate_fundamental(kpts0, kpts1, threshold=0.5, confidence=0.99999):
    """(F [3, 3] or None, inlier mask [M] bool) from matches [M, 2] with OpenCV's RANSAC."""
    none = np.zeros(len(kpts0), bool)
    if len(kpts0) < 8:
        return None, none
    try:
        F, mask = cv2.findFundamentalMat(np.asarray(kpts0, np.float64), np.asarray(kpts1, np.float64),
                                         cv2.FM_RANSAC, threshold, confidence)
    except cv2.error:  # degenerate matches: no estimate, the pair is rejected
        return None, none
    if F is None or F.shape != (3, 3):
        return None, none
    return F, mask.ravel() > 0


def main(conf, matcher_conf, image_dir, pairs, output, weights=None, device=None):
    """Write (or complete) the supervision file ``output`` for ``pairs``; returns its path.

    conf: a name of ``confs`` or a dict of its keys; matcher_conf: a matcher conf name or dict.
    """
    conf = {**confs["paper"], **(confs[conf] if isinstance(conf, str) else conf)}
    check_number(conf["ransac_threshold"], "ransac_threshold", "bootstrap conf", above=0)
    check_number(conf["ransac_confidence"], "ransac_confidence", "bootstrap conf", above=0, maximum=1)
    for key in ("min_matches", "min_inliers"):
        check_number(conf[key], key, "bootstrap conf", integer=True, minimum=0)
    check_number(conf["flush_every"], "flush_every", "bootstrap conf", integer=True, minimum=1)
    output = Path(output)
    rank, world_size, device = distributed.setup(device)
    # one writer per supervision file: rank 0 holds the lock, the other ranks wait at its barriers
    with exclusive([output]) if distributed.is_main() else contextlib.nullcontext():
        return _bootstrap(conf, matcher_conf, image_dir, pairs, output, weights, rank, world_size, device)


def _bootstrap(conf, matcher_conf, image_dir, pairs, output, weights, rank, world_size, device):
    if distributed.is_main():  # shards left by a crashed run, whatever its world size
        merge_supervision(output, sorted(output.parent.glob(f"{output.name}.rank*")))
    distributed.barrier()
    shard = output.with_name(f"{output.name}.rank{rank}")
    done = stored_pair_keys(output)
    todo = [p for p in unique_unordered(parse_pairs(pairs)) if names_to_pair(*p) not in done][rank::world_size]
    matcher_conf = get_conf(matcher_conf, weights=weights)
    model = load_model(matcher_conf["model"], device) if todo else None
    grayscale = matcher_conf["preprocessing"].get("grayscale", True)

    results, accepted = {}, 0
    for name0, name1 in tqdm(todo, desc=f"bootstrap rank {rank}", unit="pair", disable=not todo):
        kpts0, kpts1, _ = match_image_pair(model, read_image(Path(image_dir) / name0, grayscale),
                                           read_image(Path(image_dir) / name1, grayscale),
                                           matcher_conf["preprocessing"])
        F, inliers = estimate_fundamental(kpts0, kpts1, conf["ransac_threshold"], conf["ransac_confidence"])
        num_inliers = int(inliers.sum())
        ok = F is not None and len(kpts0) >= conf["min_matches"] and num_inliers >= conf["min_inliers"]
        accepted += ok
        # the inliers give the accepted F's uncertainty and recovered pose (loss.band, loss.segment)
        results[(name0, name1)] = (F, len(kpts0), num_inliers, ok, (kpts0[inliers], kpts1[inliers]) if ok else None)
        if len(results) >= conf["flush_every"]:
            write_supervision(shard, results)
    if results:
        write_supervision(shard, results)
    distributed.barrier()
    if distributed.is_main():
        merge_supervision(output, sorted(output.parent.glob(f"{output.name}.rank*")))
        logger.info("Bootstrap: %d new pairs on rank 0 (%d accepted); supervision in %s", len(todo), accepted, output)
    distributed.barrier()
    return output
