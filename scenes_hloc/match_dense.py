"""Dense matching into hloc's features.h5 / matches.h5, as ``hloc.match_dense`` does.

Same confs shape and ``main`` semantics as hloc's (see the fact sheet, section 4): raw matches per
pair are quantised into per-image keypoints (one per ``cell_size`` cell, positioned at the sub-bin
of size ``max_error`` with the highest accumulated score), fixed reference images keep their
keypoints, with ``max_kps`` every new image keeps its best keypoints and all matches are
re-assigned to them, and pairs already in the matches file are skipped.

Two deliberate differences, both about robustness, none about results:
- a pair counts as done only when it has ``matches0`` (hloc also skips pairs whose raw matches
  were written by a run that crashed before quantisation); raw matches left by such a run are
  re-used instead of being recomputed;
- ``matches0`` has the length of name0's keypoints (hloc: largest matched index + 1; readers
  accept both).

Default usage:

    features, matches = main(confs["scenes_aachen"], pairs, images, export_dir=outputs)
    # localisation: queries unquantised, db images fixed, appended to the same files
    main(confs["scenes_aachen"], loc_pairs, images, features=features, matches=matches, max_kps=None)
"""
import argparse
import copy
import os
import pprint
import time
from collections import Counter
from itertools import chain
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import KDTree
from tqdm import tqdm

from . import logger
from .config import number_argument
from .io import exclusive
from .io.h5 import (add_matches, find_pair, list_h5_names, open_h5, read_dense_matches, write_dense_matches,
                    write_features, write_h5)
from .io.pairs import parse_pairs, unique_unordered
from .matching import preprocess, read_image
from . import models
from .models import MODEL_MODULES, default_device, get_conf, load_model

MODEL_NAME = "scenes"  # the hloc matcher module (hloc.matchers.scenes, see hloc_plugin)
FLUSH_SECONDS = 60  # raw matches reach the disk at least this often, so a crash loses little work

# the matchers match_dense offers, under their registry names (scenes_hloc.models.confs): every conf of a
# detector-free architecture (the package's own, every released variant, and its ``scenes_`` fine-tune
# conf) and sift (no weights needed: runs on a fresh machine); peers stay sparse matchers
MATCHERS = [name for name, conf in models.confs.items()
            if conf["model"]["name"] in models.ARCHITECTURES or conf["model"]["name"] == "sift"]


def _conf(matcher, resize_max, max_error, cell_size, suffix=""):
    return {
        "output": f"matches-{matcher}{suffix}",
        "model": {"name": MODEL_NAME, "conf": matcher, "weights": None,
                  "match_threshold": None, "max_num_matches": None},  # None: the registry conf's
        "preprocessing": {"grayscale": True, "resize_max": resize_max, "dfactor": 8},
        "max_error": max_error,  # max distance (px) of a match to the keypoint it is assigned to
        "cell_size": cell_size,  # at most one keypoint per cell of this size (px)
    }


confs = {}
for _matcher in MATCHERS:
    # best quality but loads of points (hloc's 'loftr')
    confs[_matcher] = _conf(_matcher, 1024, 1, 1)
    # the paper's Aachen runs: long side 640, at most one match per 8x8 cell (hloc's 'loftr_aachen')
    confs[f"{_matcher}_aachen"] = _conf(_matcher, 640, 2, 8, "_aachen")


class DenseMatcher(torch.nn.Module):
    """A registry matcher behind hloc's dense-matcher interface (conf keys as hloc's LoFTR wrapper).

    conf: ``conf`` (registry conf name; absent: ``name`` is a registry model name and the dict is its
    model conf), ``weights`` (None: the registry's), ``match_threshold`` (None: the registry's),
    ``max_num_matches`` (keep the most confident ones), plus any model option of the registry conf.
    """

    default_conf = {"name": MODEL_NAME, "conf": None, "weights": None, "match_threshold": None,
                    "max_num_matches": None}

    def __init__(self, conf, device=None):
        super().__init__()
        self.conf = conf = {**self.default_conf, **conf}
        self.model = load_model(resolve_model_conf(conf), device)

    def forward(self, data):
        prediction = self.model({"image0": data["image0"], "image1": data["image1"]})
        top_k = self.conf["max_num_matches"]
        if top_k is not None and len(prediction["scores"]) > top_k:
            keep = torch.topk(prediction["scores"], top_k).indices
            prediction = {k: prediction[k][keep] for k in ("keypoints0", "keypoints1", "scores")}
        return prediction


def resolve_model_conf(conf):
    """The registry model conf a match_dense ``model`` dict stands for (raises naming what is missing)."""
    options = {k: v for k, v in conf.items() if k not in DenseMatcher.default_conf}
    if conf.get("conf") is None:
        if conf.get("name") not in MODEL_MODULES:
            raise KeyError(f"match_dense model {conf} names neither a registry conf ('conf') nor a registry model "
                           f"('name' in {sorted(MODEL_MODULES)}).")
        options["name"] = conf["name"]
        model_conf = get_conf({"model": options})["model"]
    else:
        model_conf = get_conf(conf["conf"])["model"]
        model_conf.update(options)
    for key in ("weights", "match_threshold"):
        if conf.get(key) is not None:
            model_conf[key] = conf[key]
    weights = model_conf.get("weights")
    if isinstance(weights, (str, Path)) and not Path(weights).is_file():
        raise FileNotFoundError(
            f"Weights {weights} of matcher '{conf.get('conf') or conf.get('name')}' do not exist. Pass the checkpoint "
            "as the conf's model.weights (e.g. confs['scenes_aachen']['model']['weights'] = '/path/model.pt'); "
            "nothing is downloaded automatically.")
    return model_conf


class ImagePairDataset(torch.utils.data.Dataset):
    """Preprocessed image pairs; ``flip`` pairs are returned swapped (the model refines its image0)."""

    def __init__(self, image_dir, preprocessing, pairs, flip):
        self.image_dir, self.pairs, self.flip = Path(image_dir), pairs, flip
        self.preprocessing = {"grayscale": True, "resize_max": 1024, "dfactor": 8, **preprocessing}

    def __len__(self):
        return len(self.pairs)

    def _load(self, name):
        image = read_image(self.image_dir / name, self.preprocessing["grayscale"])
        return preprocess(image, self.preprocessing)

    def __getitem__(self, index):
        name0, name1 = self.pairs[index]
        (image0, scale0), (image1, scale1) = self._load(name0), self._load(name1)
        if self.flip[index]:
            return image1, image0, scale1, scale0, index
        return image0, image1, scale0, scale1, index


@torch.no_grad()
def match_pairs(conf, pairs, image_dir, match_path, fixed, device=None, num_workers=None):
    """Raw dense matches of ``pairs`` into ``match_path`` (keypoints0/1, scores; original pixels).

    A pair whose name0 is ``fixed`` is matched swapped, so that the new image is the refined one.
    """
    device = default_device(device)
    model = DenseMatcher(conf["model"], device).eval()
    flip = [name0 in fixed for name0, _ in pairs]
    dataset = ImagePairDataset(image_dir, conf["preprocessing"], pairs, flip)
    if num_workers is None:
        num_workers = min(16, os.cpu_count() or 1)
    loader = torch.utils.data.DataLoader(dataset, batch_size=None, shuffle=False, num_workers=num_workers,
                                         prefetch_factor=4 if num_workers else None,
                                         pin_memory=device.type == "cuda", persistent_workers=False)
    results, last_flush = {}, time.monotonic()
    try:
        for image0, image1, scale0, scale1, index in tqdm(loader, desc="dense matching", unit="pair", smoothing=0.1):
            pred = model({"image0": image0[None].to(device, non_blocking=True),
                          "image1": image1[None].to(device, non_blocking=True)})
            kpts0, kpts1 = pred["keypoints0"].float().cpu().numpy(), pred["keypoints1"].float().cpu().numpy()
            kpts0 = ((kpts0 + 0.5) * np.asarray(scale0) - 0.5).astype(np.float32)
            kpts1 = ((kpts1 + 0.5) * np.asarray(scale1) - 0.5).astype(np.float32)
            if flip[index]:
                kpts0, kpts1 = kpts1, kpts0
            results[pairs[index]] = (kpts0, kpts1, pred["scores"].float().cpu().numpy().astype(np.float32))
            if time.monotonic() - last_flush > FLUSH_SECONDS:
                _write_raw(match_path, results)
                last_flush = time.monotonic()
    finally:  # a pair that fails (an undecodable image) keeps the finished ones: a rerun does only the rest
        _write_raw(match_path, results)


def _write_raw(match_path, results):
    if not results:
        return
    with write_h5(match_path) as hfile:
        for (name0, name1), (kpts0, kpts1, scores) in results.items():
            write_dense_matches(hfile, name0, name1, kpts0, kpts1, scores)
    results.clear()


def to_cpts(kpts, ps):
    """hloc's cell / bin key of each point: round2(round((p + 0.5) / ps) * ps - 0.5); ps 0 keeps points."""
    if ps > 0.0:
        kpts = np.round(np.round((kpts + 0.5) / ps) * ps - 0.5, 2)
    return [tuple(cpt) for cpt in kpts]


class Cells:
    """Keypoints of a new image as they accumulate: cell key -> id, per cell a Counter of bin scores."""

    def __init__(self):
        self.ids, self.bins = {}, []

    def assign(self, kpts, scores, cell_size, max_error):
        """Keypoint id of every point (hloc's assign_keypoints with update=True)."""
        cpts = to_cpts(kpts, max(cell_size, max_error))
        bpts = to_cpts(kpts, int(max_error))
        ids = np.empty(len(kpts), dtype=np.int64)
        for i, (cpt, bpt) in enumerate(zip(cpts, bpts)):
            kid = self.ids.setdefault(cpt, len(self.ids))
            if kid == len(self.bins):
                self.bins.append(Counter())
            self.bins[kid][bpt] += scores[i]
            ids[i] = kid
        return ids

    def finalize(self, max_kps=None):
        """(keypoints [K, 2] float32, scores [K]): per cell its best bin, in cell order or top-max_kps."""
        best = [counter.most_common(1)[0] for counter in self.bins]
        kpts = np.array([position for position, _ in best], dtype=np.float32).reshape(-1, 2)
        scores = np.array([score for _, score in best], dtype=np.float32)
        if max_kps:
            top_k = np.argsort(scores)[::-1][:min(max_kps, len(scores))]
            kpts, scores = kpts[top_k], scores[top_k]
        return kpts, scores


def nearest_ids(kpts, ref_kpts, max_error):
    """Index of the nearest reference keypoint of every point, -1 beyond ``max_error`` px."""
    if len(kpts) == 0 or len(ref_kpts) == 0:
        return -np.ones(len(kpts), dtype=np.int64)
    dist, ids = KDTree(np.asarray(ref_kpts)).query(kpts)
    ids = ids.astype(np.int64)
    ids[dist > max_error] = -1
    return ids


def one_to_one(ids0, ids1, scores):
    """Valid matches [L, 2] and scores, keeping per keypoint (either side) only its best-scoring match."""
    valid = (ids0 != -1) & (ids1 != -1)
    matches, scores = np.stack([ids0[valid], ids1[valid]], -1), scores[valid]
    order = np.argsort(-scores, kind="stable")
    best0 = order[np.unique(matches[order, 0], return_index=True)[1]]
    best1 = order[np.unique(matches[order, 1], return_index=True)[1]]
    keep = np.intersect1d(best0, best1)
    return matches[keep], scores[keep]


def aggregate(conf, pairs, match_path, fixed_kpts, new_images, seeds, max_kps):
    """Quantise the raw matches of ``pairs`` into keypoints (hloc's aggregate_matches + assign_matches).

    fixed_kpts: {name: keypoints} of fixed images; new_images: names that get keypoints; seeds:
    {name: (keypoints, scores)} of new images whose old keypoints seed their cells (overwrite).
    Returns ({name: (keypoints, scores)} of the new images, {pair: (matches [L, 2], scores [L])}).
    """
    cells = {}
    for name, (kpts, scores) in seeds.items():
        cells[name] = Cells()
        cells[name].assign(kpts, scores, conf["cell_size"], conf["max_error"])
    pairs_per_image = Counter(chain(*pairs))
    # smallest first, as hloc (cells of an image are freed after its last pair)
    pairs = [p for _, p in sorted(zip([min(pairs_per_image[a], pairs_per_image[b]) for a, b in pairs], pairs))]
    new_kpts, pair_matches = {}, {}
    with open_h5(match_path) as hfile:
        for name0, name1 in tqdm(pairs, desc="assigning keypoints", unit="pair", smoothing=0.1):
            (kpts0, kpts1), scores = read_dense_matches(hfile, name0, name1)
            ids = []
            for name, kpts, side in ((name0, kpts0, 0), (name1, kpts1, 1)):
                if name not in new_images:
                    ids.append(nearest_ids(kpts, fixed_kpts[name], conf["max_error"]))
                    continue
                # localisation: a new name0 matched to a fixed name1 keeps its raw (sub-pixel) points
                query = side == 0 and name1 not in new_images and max_kps is None
                cell_size, max_error = (0.0, 0.0) if query else (conf["cell_size"], conf["max_error"])
                ids.append(cells.setdefault(name, Cells()).assign(kpts, scores, cell_size, max_error))
            pair_matches[(name0, name1)] = one_to_one(ids[0], ids[1], scores)
            for name in {name0, name1} & new_images:
                pairs_per_image[name] -= 1
                if pairs_per_image[name] == 0:
                    new_kpts[name] = cells.pop(name).finalize(max_kps)
        if max_kps is not None:
            keypoints = {**fixed_kpts, **{name: kpts for name, (kpts, _) in new_kpts.items()}}
            for name0, name1 in tqdm(pairs, desc="re-assigning matches", unit="pair", smoothing=0.1):
                (kpts0, kpts1), scores = read_dense_matches(hfile, name0, name1)
                pair_matches[(name0, name1)] = one_to_one(nearest_ids(kpts0, keypoints[name0], conf["max_error"]),
                                                          nearest_ids(kpts1, keypoints[name1], conf["max_error"]),
                                                          scores)
    return new_kpts, pair_matches


MATCH_DATASETS = ("matches0", "matching_scores0")  # a pair quantised into hloc's matches
RAW_DATASETS = ("keypoints0", "keypoints1", "scores")  # a pair's raw dense matches


def _stored_pairs(match_path, pairs, datasets):
    """Pairs of ``pairs`` stored in ``match_path`` (either orientation, new or old key) with all ``datasets``."""
    if not Path(match_path).exists():
        return set()
    stored = set()
    with open_h5(match_path) as hfile:
        for name0, name1 in pairs:
            try:
                key, _ = find_pair(hfile, name0, name1)
            except KeyError:
                continue
            if all(d in hfile[key] for d in datasets):
                stored.add((name0, name1))
    return stored


def _load_keypoints(path, names):
    """{name: (keypoints, scores or None)} of ``names`` from features file ``path``."""
    loaded = {}
    with open_h5(path) as hfile:
        for name in names:
            group = hfile[name]
            if "keypoints" not in group:
                raise KeyError(f"{path}: image '{name}' has no 'keypoints'.")
            scores = group["scores"][()] if "scores" in group else None
            loaded[name] = (group["keypoints"][()].astype(np.float32).reshape(-1, 2), scores)
    return loaded


def match_and_assign(conf, pairs_path, image_dir, match_path, feature_path, feature_paths_refs=(), max_kps=8192,
                     overwrite=False, device=None, num_workers=None):
    pairs = parse_pairs(pairs_path)
    if not pairs:
        raise ValueError(f"Pairs file {pairs_path} lists no pairs: nothing to match.")
    absent = sorted(n for n in set(chain(*pairs)) if not (Path(image_dir) / n).is_file())
    if absent:  # checked before any work, not found at the last pair
        raise FileNotFoundError(f"{len(absent)} images of {pairs_path} are missing from {image_dir}: {absent[:5]}")
    # which images are new, and so which keypoints the matches index, is decided from the files as they are:
    # a second writer of the same files waits for this one, then adds to its results
    with exclusive([match_path, feature_path]):
        _match_and_assign(conf, pairs_path, image_dir, match_path, feature_path, feature_paths_refs, max_kps,
                          overwrite, device, num_workers)


def _match_and_assign(conf, pairs_path, image_dir, match_path, feature_path, feature_paths_refs, max_kps,
                      overwrite, device, num_workers):
    for path in feature_paths_refs:
        if not Path(path).exists():
            raise FileNotFoundError(f"Reference feature file {path} does not exist.")
    pairs = unique_unordered(parse_pairs(pairs_path))
    if not overwrite:
        done = _stored_pairs(match_path, pairs, MATCH_DATASETS)
        pairs = [p for p in pairs if p not in done]
    images = set(chain(*pairs))

    name_to_ref = {name: Path(path) for path in feature_paths_refs for name in list_h5_names(path)}
    existing = set(list_h5_names(feature_path)) if Path(feature_path).exists() else set()
    fixed_from_refs = images & set(name_to_ref)
    new_images = images - fixed_from_refs - (set() if overwrite else existing)
    fixed = (images & existing) - new_images | fixed_from_refs
    if not pairs and not new_images:
        logger.info("All pairs exist. Skipping dense matching.")
        return

    todo = pairs if overwrite else [p for p in pairs if p not in _stored_pairs(match_path, pairs, RAW_DATASETS)]
    if len(todo) < len(pairs):
        logger.info("Re-using the raw matches of %d pairs from an interrupted run.", len(pairs) - len(todo))
    if todo:
        # the model refines name0: flip pairs whose name0 already has keypoints (any in the file, as hloc)
        match_pairs(conf, todo, image_dir, match_path, fixed_from_refs | existing, device, num_workers)

    fixed_kpts = {}
    for path in set(name_to_ref[name] for name in fixed_from_refs):
        names = [name for name in fixed_from_refs if name_to_ref[name] == path]
        fixed_kpts.update({name: kpts for name, (kpts, _) in _load_keypoints(path, names).items()})
    loaded = _load_keypoints(feature_path, images & existing) if images & existing else {}
    fixed_kpts.update({name: kpts for name, (kpts, _) in loaded.items() if name in fixed})
    # hloc seeds re-quantised images with their old keypoints (scores 1.0 where none are stored)
    seeds = {name: (kpts, np.ones(len(kpts), np.float32) if scores is None else scores)
             for name, (kpts, scores) in loaded.items() if name in new_images}

    logger.info("Assigning matches of %d pairs, new keypoints for %d images.", len(pairs), len(new_images))
    new_kpts, pair_matches = aggregate(conf, pairs, match_path, fixed_kpts, new_images, seeds, max_kps)
    if new_kpts:
        logger.info("Found %.1f keypoints/image (avg.), total %d.",
                    np.mean([len(k) for k, _ in new_kpts.values()]), sum(len(k) for k, _ in new_kpts.values()))
    # features first: a crash before the matches are written leaves pairs that are redone, not broken ones
    with write_h5(feature_path) as hfile:
        for name, (kpts, scores) in new_kpts.items():
            write_features(hfile, name, kpts, score=scores)
    num_keypoints = {name: len(kpts) for name, kpts in fixed_kpts.items()}
    num_keypoints.update({name: len(kpts) for name, (kpts, _) in new_kpts.items()})
    with write_h5(match_path) as hfile:
        for (name0, name1), (matches, scores) in pair_matches.items():
            # raw matches of an interrupted run may be stored in the other orientation: add_matches follows it
            add_matches(hfile, name0, name1, matches, scores, num_keypoints)


def main(conf, pairs, image_dir, export_dir=None, matches=None, features=None, features_ref=None, max_kps=8192,
         overwrite=False, *, device=None, num_workers=None):
    """hloc's ``match_dense.main``; returns (features_path, matches_path).

    features: None or a str (prefix; file export_dir / f"{features}{conf['output']}.h5") or a Path
    (used as is; then ``matches`` must be a Path too). features_ref: None, a Path or a list of Paths
    of feature files whose images keep their keypoints. max_kps: keypoints kept per new image
    (None: all, and a new name0 matched to a fixed name1 is not quantised: localisation).
    device / num_workers: torch device and DataLoader workers (hloc: cuda if available, 16).
    """
    logger.info("Extracting semi-dense features with configuration:\n%s", pprint.pformat(conf))
    pairs, image_dir = Path(pairs), Path(image_dir)
    if features is None:
        features = "feats_"
    if isinstance(features, Path):
        features_q = features
        if matches is None:
            raise ValueError("Either provide both features and matches as Path or both as names.")
    else:
        if export_dir is None:
            raise ValueError(f"Provide an export_dir if features and matches are not file paths: {features}, {matches}.")
        features_q = Path(export_dir, f"{features}{conf['output']}.h5")
        if matches is None:
            matches = Path(export_dir, f"{conf['output']}_{pairs.stem}.h5")
    matches = Path(matches)
    if features_ref is None:
        features_ref = []
    elif isinstance(features_ref, (list, tuple)):
        features_ref = [Path(p) for p in features_ref]
    elif isinstance(features_ref, (str, Path)):
        features_ref = [Path(features_ref)]
    else:
        raise TypeError(f"features_ref must be None, a Path or a list of Paths, got {type(features_ref).__name__}.")
    match_and_assign(conf, pairs, image_dir, matches, features_q, features_ref, max_kps, overwrite, device,
                     num_workers)
    return features_q, matches


def add_arguments(parser, required=None):
    """The command-line options of ``main`` (for this module's CLI and ``scenes-hloc match``); the required ones
    go to the argument group ``required`` when one is given."""
    required = required or parser
    required.add_argument("--pairs", type=Path, required=True, metavar="FILE", help="hloc pairs file")
    required.add_argument("--image_dir", type=Path, required=True, metavar="DIR", help="image folder")
    group = parser.add_argument_group("outputs")
    group.add_argument("--export_dir", type=Path, metavar="DIR", help="folder of the features and matches files")
    group.add_argument("--matches", type=Path, metavar="M.h5", help="matches file (a path: with --features as a path)")
    group.add_argument("--features", type=str, metavar="F", help="prefix (with --export_dir) or path (with --matches)")
    group.add_argument("--overwrite", action="store_true", help="match pairs already in the files again")
    group = parser.add_argument_group("matcher")
    group.add_argument("--conf", default="scenes_aachen", choices=sorted(confs), metavar="CONF",
                       help="match_dense conf: a matcher conf, or one with the suffix _aachen (default scenes_aachen; "
                            "names: scenes-hloc matchers)")
    group.add_argument("--weights", type=Path, metavar="CKPT", help="checkpoint of the conf's matcher")
    group.add_argument("--max_kps", type=number_argument(integer=True, minimum=0), default=8192, metavar="N",
                       help="keypoints kept per image (default 8192; 0: keep all, for localisation)")
    group.add_argument("--num_workers", type=number_argument(integer=True, minimum=0), metavar="N",
                       help="DataLoader workers (default min(16, cores))")
    group.add_argument("--device", metavar="DEVICE", help="torch device (default: cuda if available, else cpu)")
    return parser


def build_parser():
    return add_arguments(argparse.ArgumentParser(description="Dense matching into hloc features / matches files."))


def run_from_args(args):
    conf = copy.deepcopy(confs[args.conf])
    if args.weights is not None:
        conf["model"]["weights"] = str(args.weights)
    features = args.features
    if features is not None and args.matches is not None:
        features = Path(features)
    return main(conf, args.pairs, args.image_dir, args.export_dir, args.matches, features,
                max_kps=args.max_kps or None, overwrite=args.overwrite, device=args.device,
                num_workers=args.num_workers)


if __name__ == "__main__":
    run_from_args(build_parser().parse_args())
