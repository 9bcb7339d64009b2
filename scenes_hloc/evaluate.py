"""Relative-pose benchmark of a posed collection (the paper's evaluation protocol).

Per pair: essential-matrix RANSAC on the matches (0.5 px), pose error = max(rotation angle,
translation-direction angle), matching precision = share of matches whose squared symmetric
epipolar distance in normalised coordinates is below ``epi_threshold`` (5e-4 indoor, 1e-4
outdoor). A pair with too few matches or a failed estimate has an infinite pose error: it is
counted in every statistic, never dropped. Precision is averaged over all pairs, a pair without matches
counting as 0 (the official protocol: LoFTR's ``epidist_prec``, the SCENES test script);
``precision_matched`` averages over the pairs that have matches only.

Without ground truth, ``agreement`` scores a matcher against reference fundamental matrices (a teacher's, from
``training.bootstrap``): per pair, the matches within ``threshold`` px of both epipolar lines are its inliers.
"""
import json
import math
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from . import logger
from .config import check_number
from .geometry import (epipolar_errors, essential_from_pose, estimate_relative_pose, pose_auc, pose_error,
                       relative_pose, symmetric_epipolar_distance)
from .io import atomic_write
from .io.colmap import posed_images, read_model, undistort_keypoints
from .io.h5 import find_pair, open_h5, read_matched_keypoints
from .io.pairs import parse_pairs
from .matching import match_image_pair, read_image
from .models import get_conf, load_model

THRESHOLDS = (5, 10, 20)
SUMMARY_KEYS = ("n_pairs", "auc@5", "auc@10", "auc@20", "precision", "rot<5", "rot<10", "rot<20",
                "trans<5", "trans<10", "trans<20", "median_rot", "median_trans", "precision_matched")


def ground_truth(info0, info1):
    """Relative pose (R [3, 3], t [3]) and essential matrix of image1 w.r.t. image0, float64 numpy."""
    R0, t0, R1, t1 = (torch.from_numpy(np.asarray(x, np.float64)) for x in (info0["R"], info0["t"], info1["R"], info1["t"]))
    R, t = relative_pose(R0, t0, R1, t1)
    return R.numpy(), t.numpy(), essential_from_pose(R, t).numpy()


def evaluate_matches(kpts0, kpts1, info0, info1, epi_threshold=5e-4, ransac_threshold=0.5):
    """Metrics of one pair's matches [M, 2] (hloc pixels of the original images).

    ``info0`` / ``info1`` are entries of ``posed_images``. Returns n_matches, err_R, err_t (degrees,
    inf on failure), precision (None without matches).
    """
    kpts0 = undistort_keypoints(info0["camera"], kpts0)
    kpts1 = undistort_keypoints(info1["camera"], kpts1)
    R_gt, t_gt, E_gt = ground_truth(info0, info1)
    row = {"n_matches": int(len(kpts0)), "err_R": math.inf, "err_t": math.inf, "precision": None}
    if len(kpts0):
        distances = symmetric_epipolar_distance(
            torch.from_numpy(kpts0), torch.from_numpy(kpts1),
            torch.from_numpy(info0["K"]), torch.from_numpy(info1["K"]), torch.from_numpy(E_gt))
        row["precision"] = float((distances < epi_threshold).double().mean())
    estimate = estimate_relative_pose(kpts0, kpts1, info0["K"], info1["K"], threshold=ransac_threshold)
    if estimate is not None:
        err_R, err_t = pose_error(torch.from_numpy(R_gt), torch.from_numpy(t_gt),
                                  torch.from_numpy(estimate[0]), torch.from_numpy(estimate[1]))
        row["err_R"], row["err_t"] = float(err_R), float(err_t)
    return row


def summarize(rows):
    """The paper's table entries (percentages and median degrees) from per-pair rows, as ``evaluate_matches``
    gives them or as ``main``'s JSON holds them (a failed pose as null)."""
    err_R, err_t = (np.array([math.inf if r[key] is None else r[key] for r in rows], dtype=np.float64)
                    for key in ("err_R", "err_t"))
    aucs = pose_auc(np.maximum(err_R, err_t), THRESHOLDS)
    matched = [r["precision"] for r in rows if r["precision"] is not None]
    summary = {"n_pairs": len(rows)}
    summary.update({f"auc@{t}": 100 * aucs[t] for t in THRESHOLDS})
    summary["precision"] = 100 * float(np.mean([r["precision"] or 0.0 for r in rows])) if rows else 0.0
    summary.update({f"rot<{t}": 100 * float(np.mean(err_R < t)) if rows else 0.0 for t in THRESHOLDS})
    summary.update({f"trans<{t}": 100 * float(np.mean(err_t < t)) if rows else 0.0 for t in THRESHOLDS})
    summary["median_rot"] = float(np.median(err_R)) if rows else math.inf
    summary["median_trans"] = float(np.median(err_t)) if rows else math.inf
    summary["precision_matched"] = 100 * float(np.mean(matched)) if matched else 0.0
    return summary


def format_table(results, title=None):
    """The summary as two text tables laid out like the paper's (main and supplementary)."""
    s = results
    lines = [title] if title else []
    lines += [f"pairs: {s['n_pairs']}",
              "| AUC@5 | AUC@10 | AUC@20 | P (%) |", "|---|---|---|---|",
              f"| {s['auc@5']:.1f} | {s['auc@10']:.1f} | {s['auc@20']:.1f} | {s['precision']:.1f} |", "",
              "| R<5 | R<10 | R<20 | t<5 | t<10 | t<20 | med R | med t |", "|---|---|---|---|---|---|---|---|",
              "| " + " | ".join(f"{s[k]:.1f}" for k in SUMMARY_KEYS[5:11])
              + f" | {_fmt_median(s['median_rot'])} | {_fmt_median(s['median_trans'])} |"]
    return "\n".join(lines)


def _fmt_median(value):
    return "inf" if value is None or not math.isfinite(value) else f"{value:.2f}"


def _finite_or_none(value):
    return value if value is None or math.isfinite(value) else None


def check_inputs(pairs, images, model_path, image_dir=None, features=None, matches=None, pairs_path="pairs"):
    """Fail before any work if a pair is a self-pair or listed twice (either orientation), or names an image
    absent from the model, the image folder or the h5 files."""
    selves = [f"{a} {b}" for a, b in pairs if a == b]
    if selves:
        raise ValueError(f"{pairs_path}: {len(selves)} pairs match an image with itself, e.g. '{selves[0]}'; "
                         "a pose benchmark needs two views.")
    seen, repeated = set(), []
    for pair in pairs:
        key = frozenset(pair)
        if key in seen:
            repeated.append(" ".join(pair))
        seen.add(key)
    if repeated:
        raise ValueError(f"{pairs_path}: {len(repeated)} pairs are listed more than once (either orientation), "
                         f"e.g. '{repeated[0]}'; each would count again in every statistic.")
    names = sorted({name for pair in pairs for name in pair})
    missing = [n for n in names if n not in images]
    if missing:
        raise KeyError(f"Pairs name images absent from the COLMAP model {model_path}: {missing[:5]}"
                       + (f" and {len(missing) - 5} more" if len(missing) > 5 else ""))
    if image_dir is not None:
        absent = [n for n in names if not (Path(image_dir) / n).exists()]
        if absent:
            raise FileNotFoundError(f"Images missing from {image_dir}: {absent[:5]}"
                                    + (f" and {len(absent) - 5} more" if len(absent) > 5 else ""))
    if features is not None:
        with open_h5(features) as hfile:
            absent = [n for n in names if n not in hfile or "keypoints" not in hfile[n]]
        if absent:
            raise KeyError(f"Features file {features} has no keypoints for {absent[:5]}"
                           + (f" and {len(absent) - 5} more" if len(absent) > 5 else ""))
    if matches is not None:
        with open_h5(matches) as hfile:
            for name0, name1 in pairs:
                find_pair(hfile, name0, name1)


def check_image_size(image, info, name, image_dir, model_path):
    """The image must have its COLMAP camera's size: intrinsics of another resolution would fail every pair."""
    width, height = info["size"]
    if image.shape[:2] != (height, width):
        raise ValueError(f"{Path(image_dir) / name} is {image.shape[1]}x{image.shape[0]} px but its camera in "
                         f"{model_path} is {width}x{height}: the intrinsics would not fit (a resized copy?).")


KEYPOINT_MARGIN = 2.0  # px beyond the image border that sub-pixel refinement (or noise) may reach


def check_keypoints(kpts, info, name, features):
    """Matched keypoints must be finite and inside their image (hloc pixels: -0.5 ... size - 0.5), give or take
    ``KEYPOINT_MARGIN``: farther out, they come from another resolution or a coordinate convention bug."""
    width, height = info["size"]
    low, high = -0.5 - KEYPOINT_MARGIN, np.array([width, height]) - 0.5 + KEYPOINT_MARGIN
    inside = np.isfinite(kpts).all(1) & (kpts >= low).all(1) & (kpts <= high).all(1)
    if not inside.all():
        bad = kpts[~inside][0].tolist()
        raise ValueError(f"{features}: {int((~inside).sum())} matched keypoints of {name} are not finite or lie outside "
                         f"its {width}x{height} camera, e.g. {bad}.")


def main(image_dir, model, pairs, features=None, matches=None, conf=None, weights=None, output=None,
         epi_threshold=5e-4, ransac_threshold=0.5, device=None):
    """Evaluate matches from hloc files (``features`` + ``matches``) or from a matcher ``conf``.

    Returns {summary keys..., "pairs": [per-pair rows]}; also writes it as JSON to ``output``.
    """
    if (conf is None) == (features is None or matches is None):
        raise ValueError("Give either features and matches h5 files, or a matcher conf.")
    if conf is not None:
        conf = get_conf(conf, weights=weights)
    reconstruction = read_model(model)
    images = posed_images(reconstruction, model)
    pair_list = parse_pairs(pairs)
    if not pair_list:
        raise ValueError(f"Pairs file {pairs} lists no pairs.")
    check_number(epi_threshold, "epi_threshold", "evaluate", above=0)
    check_number(ransac_threshold, "ransac_threshold", "evaluate", above=0)
    check_inputs(pair_list, images, model, image_dir if conf is not None else None, features, matches, pairs)
    if conf is not None:
        matcher = load_model(conf["model"], device)
        grayscale = conf["preprocessing"].get("grayscale", True)

    rows = []
    for name0, name1 in tqdm(pair_list, desc="evaluate", unit="pair"):
        if conf is not None:
            image0, image1 = (read_image(Path(image_dir) / name, grayscale) for name in (name0, name1))
            for name, image in ((name0, image0), (name1, image1)):
                check_image_size(image, images[name], name, image_dir, model)
            kpts0, kpts1, _ = match_image_pair(matcher, image0, image1, conf["preprocessing"])
        else:
            kpts0, kpts1, _ = read_matched_keypoints(features, matches, name0, name1)
            for name, kpts in ((name0, kpts0), (name1, kpts1)):
                check_keypoints(kpts, images[name], name, features)
        row = evaluate_matches(kpts0, kpts1, images[name0], images[name1], epi_threshold, ransac_threshold)
        rows.append({"pair": f"{name0} {name1}", **row})

    results = summarize(rows)
    results = {k: _finite_or_none(v) if isinstance(v, float) else v for k, v in results.items()}
    results["pairs"] = [{k: _finite_or_none(v) if isinstance(v, float) else v for k, v in r.items()} for r in rows]
    if output is not None:
        with atomic_write(output) as tmp:
            tmp.write_text(json.dumps(results, indent=1))
        logger.info("Wrote %s", output)
    return results


AGREEMENT_KEYS = ("n_pairs", "agreement", "inliers", "inlier_ratio", "matches", "median_error_px",
                  "fit_uncertainty_px")
AGREEMENT_SCORES = tuple(key for key in AGREEMENT_KEYS if key != "n_pairs")  # what a checkpoint can be kept by
LOWER_IS_BETTER = {"median_error_px", "fit_uncertainty_px", "median_rot", "median_trans"}


def better(key, score, than):
    """Whether ``score`` beats ``than`` on the summary key ``key`` (errors and uncertainties: lower; an absent
    score, None, loses)."""
    if score is None or than is None:
        return than is None and score is not None
    return score < than if key in LOWER_IS_BETTER else score > than


def agreement_row(kpts0, kpts1, F, threshold, min_inliers):
    """One pair's matches [M, 2] against a reference F: inlier count and ratio (within ``threshold`` px of both
    epipolar lines), median error and ``fit_uncertainty_px``: the median error over the square root of the
    inlier count. An F fitted to the inliers is as uncertain as their error spread over the root of their number,
    so fewer, more precise matches and more, looser ones compare on one scale; it is bounded by ``threshold`` (a
    pair without inliers counts as one inlier at the threshold)."""
    errors = epipolar_errors(kpts0, kpts1, F)
    inliers = int((errors <= threshold).sum())
    median = float(np.median(errors)) if len(errors) else None
    spread = threshold if median is None else min(median, threshold)
    return {"matches": len(errors), "inliers": inliers, "inlier_ratio": inliers / len(errors) if len(errors) else 0.0,
            "agreed": inliers >= min_inliers, "median_error_px": median,
            "fit_uncertainty_px": spread / math.sqrt(max(inliers, 1))}


def summarize_agreement(rows):
    """Means over pairs; ``agreement`` is the share (%) of pairs with at least ``min_inliers`` inliers;
    ``median_error_px`` the median of the pairs' medians."""
    mean = (lambda key: float(np.mean([r[key] for r in rows])) if rows else 0.0)
    errors = [r["median_error_px"] for r in rows if r["median_error_px"] is not None]
    return {"n_pairs": len(rows), "agreement": 100 * mean("agreed"), "inliers": mean("inliers"),
            "inlier_ratio": 100 * mean("inlier_ratio"), "matches": mean("matches"),
            "median_error_px": float(np.median(errors)) if errors else None,
            "fit_uncertainty_px": mean("fit_uncertainty_px")}


def match_pairs(image_dir, pairs, conf, weights=None, device=None, desc="match"):
    """{(name0, name1): (kpts0 [M, 2], kpts1 [M, 2])} in original-image pixels: a matcher ``conf`` (registry name
    or dict, with ``weights``) on each pair of images in ``image_dir``."""
    absent = sorted({n for pair in pairs for n in pair if not (Path(image_dir) / n).exists()})
    if absent:
        raise FileNotFoundError(f"Images missing from {image_dir}: {absent[:5]}")
    conf = get_conf(conf, weights=weights)
    matcher = load_model(conf["model"], device)
    grayscale = conf["preprocessing"].get("grayscale", True)
    matches = {}
    for name0, name1 in tqdm(pairs, desc=desc, unit="pair"):
        image0, image1 = (read_image(Path(image_dir) / name, grayscale) for name in (name0, name1))
        matches[name0, name1] = match_image_pair(matcher, image0, image1, conf["preprocessing"])[:2]
    return matches


def agreement(image_dir, fundamentals, conf, weights=None, threshold=1.0, min_inliers=20, output=None, device=None):
    """How well a matcher's matches agree with reference F's: {AGREEMENT_KEYS..., "pairs": rows}.

    fundamentals: {(name0, name1): F [3, 3]} in original-image pixels (``io.supervision.read_supervision``);
    threshold: inlier distance (px) to both epipolar lines. Also written as JSON to ``output``.
    """
    if not fundamentals:
        raise ValueError("agreement needs at least one pair with a reference fundamental matrix.")
    check_number(threshold, "threshold", "agreement", above=0)
    matches = match_pairs(image_dir, sorted(fundamentals), conf, weights, device, desc="agreement")
    rows = [{"pair": f"{name0} {name1}", **agreement_row(*matches[name0, name1], F, threshold, min_inliers)}
            for (name0, name1), F in sorted(fundamentals.items())]
    results = {**summarize_agreement(rows), "pairs": rows}
    if output is not None:
        with atomic_write(output) as tmp:
            tmp.write_text(json.dumps(results, indent=1))
    return results
