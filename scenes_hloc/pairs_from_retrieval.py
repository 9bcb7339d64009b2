"""Image pairs from global-descriptor similarity (hloc's pairs_from_retrieval).

Differences from hloc, on purpose: ``min_score`` is a parameter (hloc hard-codes 0; the paper's
fine-tuning pairs use a cosine of at least 0.24), asking for more neighbours than there are db
images returns them all (hloc crashes), and the file ends with a newline.
"""
import argparse
from pathlib import Path

import h5py
import numpy as np
import pycolmap

from . import logger
from .io.h5 import list_h5_names
from .io.pairs import write_pairs


def parse_names(prefix, names, names_all):
    """Names from a prefix (str or list, ``startswith``), or a list (file or iterable), or all."""
    if prefix is not None:
        prefix = (prefix,) if isinstance(prefix, str) else tuple(prefix)
        names = [n for n in names_all if n.startswith(prefix)]
        if not names:
            raise ValueError(f"Could not find any image with the prefix {prefix}.")
    elif names is not None:
        if isinstance(names, (str, Path)):
            names = [line.split()[0] for line in Path(names).read_text().splitlines() if line.strip()]
        else:
            names = list(names)
        if not names:
            raise ValueError("The image list is empty.")
    else:
        names = names_all
    return names


def get_descriptors(names, path, name2idx=None, key="global_descriptor"):
    """[N, D] float32 descriptors of ``names`` from one file or a list of files."""
    paths = [path] if isinstance(path, (str, Path)) else list(path)
    if name2idx is None:
        name2idx = {n: i for i, p in enumerate(paths) for n in list_h5_names(p)}
    files = [h5py.File(str(p), "r") for p in paths]
    try:
        descriptors = []
        for name in names:
            if name not in name2idx:
                raise KeyError(f"No global descriptor for image '{name}' in {[str(p) for p in paths]}.")
            group = files[name2idx[name]][name]
            if key not in group:
                raise KeyError(f"{paths[name2idx[name]]}: image '{name}' has no '{key}'.")
            descriptors.append(group[key][()].astype(np.float32).reshape(-1))
    finally:
        for hfile in files:
            hfile.close()
    sizes = {len(d) for d in descriptors}
    if len(sizes) > 1:
        raise ValueError(f"Global descriptors of different sizes {sorted(sizes)} in {[str(p) for p in paths]}.")
    return np.stack(descriptors) if descriptors else np.zeros((0, 0), np.float32)


def pairs_from_score_matrix(scores, invalid, num_select, min_score=None):
    """(i, j) index pairs: per row the ``num_select`` best valid entries (>= min_score), best first."""
    assert scores.shape == invalid.shape
    scores = np.where(invalid, -np.inf, scores)
    if min_score is not None:
        scores = np.where(scores < min_score, -np.inf, scores)
    num_select = min(num_select, scores.shape[1])
    if num_select == 0:
        return []
    top = np.argsort(-scores, axis=1, kind="stable")[:, :num_select]
    return [(i, int(j)) for i, row in enumerate(top) for j in row if np.isfinite(scores[i, j])]


def main(descriptors, output, num_matched, query_prefix=None, query_list=None, db_prefix=None, db_list=None,
         db_model=None, db_descriptors=None, min_score=0.0):
    """Write the pairs "query db" of every query with its ``num_matched`` most similar db images.

    db images: from ``db_model`` (a COLMAP model folder), else ``db_prefix`` / ``db_list``, else all
    images of ``db_descriptors`` (default ``descriptors``; may be a list of files). Self-pairs and
    similarities below ``min_score`` (cosine for normalised descriptors) are left out.
    """
    logger.info("Extracting image pairs from a retrieval database.")
    if db_descriptors is None:
        db_descriptors = descriptors
    db_paths = [db_descriptors] if isinstance(db_descriptors, (str, Path)) else list(db_descriptors)
    name2db = {n: i for i, p in enumerate(db_paths) for n in list_h5_names(p)}
    if db_model:
        db_names = [image.name for image in pycolmap.Reconstruction(db_model).images.values()]
    else:
        db_names = parse_names(db_prefix, db_list, sorted(name2db))
    if not db_names:
        raise ValueError("Could not find any database image.")
    query_names = parse_names(query_prefix, query_list, list_h5_names(descriptors))
    db_desc = get_descriptors(db_names, db_paths, name2db)
    query_desc = get_descriptors(query_names, descriptors)
    similarity = query_desc @ db_desc.T
    invalid = np.array(query_names)[:, None] == np.array(db_names)[None]
    pairs = pairs_from_score_matrix(similarity, invalid, num_matched, min_score=min_score)
    pairs = [(query_names[i], db_names[j]) for i, j in pairs]
    logger.info("Found %d pairs.", len(pairs))
    write_pairs(output, pairs)
    return Path(output)


def build_parser():
    parser = argparse.ArgumentParser(description="Pairs from global descriptors (hloc format).")
    parser.add_argument("--descriptors", type=Path, required=True)
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--num_matched", type=int, required=True)
    parser.add_argument("--query_prefix", nargs="+")
    parser.add_argument("--query_list", type=Path)
    parser.add_argument("--db_prefix", nargs="+")
    parser.add_argument("--db_list", type=Path)
    parser.add_argument("--db_model", type=Path)
    parser.add_argument("--db_descriptors", type=Path)
    parser.add_argument("--min_score", type=float, default=0.0)
    return parser


if __name__ == "__main__":
    main(**vars(build_parser().parse_args()))
