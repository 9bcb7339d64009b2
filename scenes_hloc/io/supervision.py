"""The bootstrap supervision file: fundamental matrices per pair, estimated from a matcher's own matches.

One group per pair key (``h5.names_to_pair``) with ``F`` [3, 3] float64 (x1ᵀ F x0 = 0 in original-image
pixels, hloc convention), the RANSAC inliers ``inliers0``, ``inliers1`` [M, 2] float32 (original pixels; absent
when F came from a pose, or in files of earlier versions) and attributes ``name0``, ``name1``,
``num_matches``, ``num_inliers``, ``accepted``. Rejected pairs are stored too (F all zeros), so a resumed run
skips them.
"""
from pathlib import Path

import h5py
import numpy as np

from .h5 import names_to_pair, open_h5, write_h5


def read_supervision(path, accepted_only=True):
    """{(name0, name1): F [3, 3]} from a supervision file (pair names from the group attributes)."""
    supervision = {}
    with open_h5(path) as hfile:
        for key0 in hfile:
            for key1 in hfile[key0]:
                group = hfile[key0][key1]
                if accepted_only and not group.attrs["accepted"]:
                    continue
                supervision[(group.attrs["name0"], group.attrs["name1"])] = group["F"][()]
    return supervision


def read_inliers(path):
    """{(name0, name1): (inliers0 [M, 2], inliers1 [M, 2])} of the accepted pairs that store their inliers."""
    inliers = {}
    with open_h5(path) as hfile:
        for key0 in hfile:
            for key1 in hfile[key0]:
                group = hfile[key0][key1]
                if group.attrs["accepted"] and "inliers0" in group:
                    inliers[(group.attrs["name0"], group.attrs["name1"])] = (group["inliers0"][()],
                                                                            group["inliers1"][()])
    return inliers


def stored_pair_keys(path):
    """The pair keys a supervision file holds (accepted or not); empty when it does not exist."""
    if not Path(path).exists():
        return set()
    with h5py.File(path, "r") as hfile:
        return {f"{k0}/{k1}" for k0 in hfile for k1 in hfile[k0]}


def write_supervision(path, results):
    """Add (or replace) pairs in a supervision h5: results {(name0, name1): (F or None, num_matches, num_inliers,
    accepted, inliers (inliers0 [M, 2], inliers1 [M, 2]) or None)}, emptied once written."""
    with write_h5(path) as hfile:
        for (name0, name1), (F, num_matches, num_inliers, accepted, inliers) in results.items():
            key = names_to_pair(name0, name1)
            if key in hfile:
                del hfile[key]
            group = hfile.create_group(key)
            group.create_dataset("F", data=np.zeros((3, 3)) if F is None else F.astype(np.float64))
            if inliers is not None:
                for side, points in zip("01", inliers):
                    group.create_dataset(f"inliers{side}", data=np.asarray(points, np.float32).reshape(-1, 2))
            group.attrs.update({"name0": name0, "name1": name1, "num_matches": num_matches,
                                "num_inliers": num_inliers, "accepted": accepted})
    results.clear()


def merge_supervision(output, shards):
    """Copy the pairs of the shard files into ``output`` (replacing the same pairs there), then delete them."""
    if not shards:
        return
    with write_h5(output) as merged:
        for shard in shards:
            with h5py.File(shard, "r") as part:
                for key0 in part:
                    for key1 in part[key0]:
                        key = f"{key0}/{key1}"
                        if key in merged:
                            del merged[key]
                        part.copy(part[key], merged.require_group(key0), name=key1)
    for shard in shards:
        shard.unlink(missing_ok=True)
