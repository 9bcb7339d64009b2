"""hloc's features.h5 / matches.h5 layouts (see hloc's utils/io.py and match_dense.py).

features.h5: one group per image name ("db/1.jpg" -> group "db" / group "1.jpg") with
``keypoints`` [K, 2] float32 (hloc pixel convention, original resolution) and optionally
``score`` [K] (dense matchers), ``scores``, ``descriptors`` [D, K], ``image_size`` [w, h] int64.

matches.h5: one group per pair key (``names_to_pair``; the old flat key is still read) with
``matches0`` [L] int32 (-1 = unmatched), ``matching_scores0`` [L] float16, and for dense
matchers the raw ``keypoints0`` / ``keypoints1`` [M, 2] float32 and ``scores`` [M] float32.
"""
import contextlib
from pathlib import Path

import h5py
import numpy as np

from . import atomic_write


def names_to_pair(name0, name1, separator="/"):
    """hloc's pair key: "/" inside names becomes "-", the two names are joined by ``separator``."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0, name1):
    """hloc's former flat pair key, still accepted by its readers."""
    return names_to_pair(name0, name1, separator="_")


def pair_keys(name0, name1):
    """Every key a pair may be stored under, in the order hloc tries them, with whether it is reversed."""
    return ((names_to_pair(name0, name1), False), (names_to_pair(name1, name0), True),
            (names_to_pair_old(name0, name1), False), (names_to_pair_old(name1, name0), True))


def find_pair(hfile, name0, name1):
    """The key under which (name0, name1) is stored, tried as hloc does; returns (key, reversed)."""
    for key, reverse in pair_keys(name0, name1):
        if key in hfile:
            return key, reverse
    raise KeyError(f"Could not find pair ({name0}, {name1}) in {hfile.filename}: neither orientation is stored "
                   "under the nested or the old flat pair key.")


@contextlib.contextmanager
def open_h5(path, mode="r"):
    """Open an hloc h5 file for reading; a missing or corrupt file raises an error naming it."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"h5 file {path} does not exist.")
    try:
        hfile = h5py.File(path, mode)
    except OSError as error:
        raise OSError(f"{path} is not a readable HDF5 file ({error}).") from error
    with hfile:
        yield hfile


@contextlib.contextmanager
def write_h5(path, append=True):
    """An h5py file to write into; it replaces ``path`` atomically when the block succeeds.

    With ``append`` the existing content of ``path`` is kept (copied to the temporary file first).
    """
    with atomic_write(path, copy_existing=append) as tmp:
        with h5py.File(tmp, "a") as hfile:
            yield hfile


def _dataset(hfile, group_key, dataset, what):
    if group_key not in hfile:
        raise KeyError(f"{hfile.filename}: no {what} '{group_key}'.")
    group = hfile[group_key]
    if not isinstance(group, h5py.Group) or dataset not in group:
        raise KeyError(f"{hfile.filename}: {what} '{group_key}' has no dataset '{dataset}'.")
    return group[dataset][()]


def list_h5_names(path):
    """Names of all groups holding a dataset (hloc's list_h5_names), sorted."""
    names = set()
    with open_h5(path) as hfile:
        hfile.visititems(lambda name, obj: names.add(name.rsplit("/", 1)[0]) if isinstance(obj, h5py.Dataset) else None)
    return sorted(names)


def write_features(hfile, name, keypoints, score=None, image_size=None, **datasets):
    """Write one image's group, replacing an existing one."""
    if name in hfile:
        del hfile[name]
    group = hfile.create_group(name)
    keypoints = np.asarray(keypoints, dtype=np.float32).reshape(-1, 2)
    group.create_dataset("keypoints", data=keypoints)
    if score is not None:
        group.create_dataset("score", data=np.asarray(score, dtype=np.float32).reshape(len(keypoints)))
    if image_size is not None:
        group.create_dataset("image_size", data=np.asarray(image_size, dtype=np.int64).reshape(2))
    for key, value in datasets.items():
        group.create_dataset(key, data=value)


def read_keypoints(path, name):
    """keypoints [K, 2] float32 of image ``name`` in features file ``path``."""
    with open_h5(path) as hfile:
        keypoints = np.asarray(_dataset(hfile, name, "keypoints", "image"))
    if keypoints.dtype.kind not in "fiu" or keypoints.ndim != 2 or keypoints.shape[1] != 2:
        raise ValueError(f"{path}: keypoints of image '{name}' are {keypoints.dtype} {keypoints.shape}, expected "
                         "numbers of shape [K, 2] (x, y).")
    return keypoints.astype(np.float32)


def delete_pair(hfile, name0, name1):
    """Remove every stored orientation of a pair (nested and old flat keys)."""
    for key, _ in pair_keys(name0, name1):
        if key in hfile:
            del hfile[key]


def write_dense_matches(hfile, name0, name1, keypoints0, keypoints1, scores):
    """A pair's raw dense matches (keypoints0 / keypoints1 [M, 2], scores [M], before quantisation) as a new
    group under the nested key, replacing any stored orientation."""
    delete_pair(hfile, name0, name1)
    group = hfile.create_group(names_to_pair(name0, name1))
    for key, value in (("keypoints0", keypoints0), ("keypoints1", keypoints1), ("scores", scores)):
        group.create_dataset(key, data=np.asarray(value, dtype=np.float32))


def read_dense_matches(hfile, name0, name1):
    """((keypoints0, keypoints1) [M, 2], scores [M]) of a pair's raw dense matches, in the asked orientation."""
    key, reverse = find_pair(hfile, name0, name1)
    kpts0, kpts1, scores = (_dataset(hfile, key, dataset, "pair").astype(np.float32)
                            for dataset in ("keypoints0", "keypoints1", "scores"))
    return (kpts1, kpts0) if reverse else (kpts0, kpts1), scores


def add_matches(hfile, name0, name1, indices, scores, num_keypoints):
    """Set matches0 / matching_scores0 of a pair already stored (its raw dense matches), in the stored
    orientation: indices [M, 2] into the keypoints of name0 / name1, num_keypoints {name: count}."""
    key, reverse = find_pair(hfile, name0, name1)
    if reverse:
        indices, name0 = np.asarray(indices)[:, ::-1], name1
    matches0, scores0 = matches_from_indices(indices, scores, num_keypoints[name0])
    group = hfile[key]
    for dataset, value in (("matches0", matches0), ("matching_scores0", scores0)):
        if dataset in group:
            del group[dataset]
        group.create_dataset(dataset, data=value)


def write_matches(hfile, name0, name1, matches0, matching_scores0, **dense):
    """Write a pair's group under the current nested key, replacing any stored orientation.

    ``dense`` may carry keypoints0 / keypoints1 / scores, the raw dense matches.
    """
    delete_pair(hfile, name0, name1)
    matches0 = np.asarray(matches0)
    if matches0.dtype.kind != "i":
        raise TypeError(f"matches0 of pair ({name0}, {name1}) must be a signed integer array, got {matches0.dtype}.")
    group = hfile.create_group(names_to_pair(name0, name1))
    group.create_dataset("matches0", data=matches0.astype(np.int32))
    group.create_dataset("matching_scores0", data=np.asarray(matching_scores0, dtype=np.float16))
    for key, value in dense.items():
        group.create_dataset(key, data=np.asarray(value, dtype=np.float32))


def matches_from_indices(indices, scores, num_keypoints0):
    """hloc's matches0 / matching_scores0 (length num_keypoints0) from index pairs [M, 2]."""
    matches0 = np.full(num_keypoints0, -1, dtype=np.int32)
    matching_scores0 = np.zeros(num_keypoints0, dtype=np.float16)
    indices = np.asarray(indices, dtype=np.int64).reshape(-1, 2)
    matches0[indices[:, 0]] = indices[:, 1]
    matching_scores0[indices[:, 0]] = scores
    return matches0, matching_scores0


def read_matches(path, name0, name1):
    """(indices [M, 2] into the keypoints of name0 / name1, scores [M]) as hloc's get_matches."""
    with open_h5(path) as hfile:
        key, reverse = find_pair(hfile, name0, name1)
        matches0 = _dataset(hfile, key, "matches0", "pair")
        scores0 = _dataset(hfile, key, "matching_scores0", "pair")
    if matches0.dtype.kind != "i":
        raise TypeError(f"{path}: matches0 of pair '{key}' is {matches0.dtype}, expected a signed integer array.")
    if scores0.shape != matches0.shape:
        raise ValueError(f"{path}: pair '{key}' has matches0 {matches0.shape} but matching_scores0 {scores0.shape}.")
    idx0 = np.where(matches0 != -1)[0]
    indices = np.stack([idx0, matches0[idx0]], -1).astype(np.int64)
    if reverse:
        indices = np.flip(indices, -1).copy()
    return indices, scores0[idx0].astype(np.float32)


def read_matched_keypoints(features_path, matches_path, name0, name1):
    """(kpts0 [M, 2], kpts1 [M, 2], scores [M]) of the matches of a pair, checked against the keypoints."""
    indices, scores = read_matches(matches_path, name0, name1)
    kpts0 = read_keypoints(features_path, name0)
    kpts1 = read_keypoints(features_path, name1)
    for side, kpts, name in ((0, kpts0, name0), (1, kpts1, name1)):
        if len(indices) and (indices[:, side].max() >= len(kpts) or indices[:, side].min() < 0):
            raise IndexError(f"{matches_path}: pair ({name0}, {name1}) indexes keypoint {indices[:, side].max()} "
                             f"of {name}, which has {len(kpts)} keypoints in {features_path}.")
    return kpts0[indices[:, 0]], kpts1[indices[:, 1]], scores


def write_raw_matches(features_path, matches_path, pair_matches):
    """Write per-pair point matches as hloc files, without quantisation.

    ``pair_matches``: {(name0, name1): (kpts0 [M, 2], kpts1 [M, 2], scores [M])}. Each image's
    keypoints are the concatenation of its points over all its pairs, so every match keeps its
    exact coordinates; ``matches0`` indexes into those.
    """
    keypoints, offsets = {}, {}
    for (name0, name1), (kpts0, kpts1, _) in pair_matches.items():
        for name, kpts in ((name0, kpts0), (name1, kpts1)):
            offsets[(name0, name1, name)] = sum(len(k) for k in keypoints.get(name, []))
            keypoints.setdefault(name, []).append(np.asarray(kpts, np.float32).reshape(-1, 2))
    keypoints = {name: np.concatenate(parts) for name, parts in keypoints.items()}
    with write_h5(features_path, append=False) as features:
        for name, kpts in keypoints.items():
            write_features(features, name, kpts)
    with write_h5(matches_path, append=False) as matches:
        for (name0, name1), (kpts0, _, scores) in pair_matches.items():
            index = np.arange(len(kpts0))
            indices = np.stack([index + offsets[(name0, name1, name0)], index + offsets[(name0, name1, name1)]], -1)
            write_matches(matches, name0, name1,
                          *matches_from_indices(indices, scores, len(keypoints[name0])))
