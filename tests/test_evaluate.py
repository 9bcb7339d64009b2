import json
import math

import cv2
import h5py
import numpy as np
import pytest

from scenes import two_view_scene
from scenes_hloc import evaluate
from scenes_hloc.io.colmap import write_posed_model
from scenes_hloc.io.h5 import matches_from_indices, write_features, write_h5, write_matches
from scenes_hloc.io.pairs import parse_pairs, write_pairs
from scenes_hloc.io.supervision import read_supervision
from scenes_hloc.pipelines.adapt import pose_supervision


def _posed_collection(tmp_path, num_pairs=6, noise=0.0, seed=0):
    """A model of 2 * num_pairs images and hloc files holding projected (optionally noisy) matches."""
    names, K, R, t, pairs = [], [], [], [], []
    rng = np.random.default_rng(seed)
    with write_h5(tmp_path / "feats.h5") as features, write_h5(tmp_path / "matches.h5") as matches:
        for i in range(num_pairs):
            _, cameras, kpts0, kpts1 = two_view_scene(seed + i)
            pair = (f"seq/{2 * i:03d}.png", f"seq/{2 * i + 1:03d}.png")
            for name, (K_, R_, t_), kpts in zip(pair, cameras, (kpts0, kpts1)):
                names.append(name), K.append(K_), R.append(R_), t.append(t_)
                write_features(features, name, kpts + rng.normal(0, noise, kpts.shape), image_size=(640, 480))
            indices = np.stack([np.arange(len(kpts0))] * 2, 1)
            write_matches(matches, *pair, *matches_from_indices(indices, np.ones(len(indices)), len(kpts0)))
            pairs.append(pair)
    write_posed_model(tmp_path / "sparse", names, K, R, t, [(640, 480)] * len(names))
    write_pairs(tmp_path / "pairs.txt", pairs)
    return tmp_path / "sparse", tmp_path / "pairs.txt", tmp_path / "feats.h5", tmp_path / "matches.h5"


def test_exact_matches_give_perfect_scores_and_json(tmp_path):
    model, pairs, features, matches = _posed_collection(tmp_path)
    results = evaluate.main(tmp_path, model, pairs, features=features, matches=matches, output=tmp_path / "r.json")
    assert results["n_pairs"] == 6
    assert results["auc@5"] > 99 and results["auc@20"] > 99.5
    assert results["precision"] == 100.0 and results["rot<5"] == 100.0 and results["trans<5"] == 100.0
    saved = json.loads((tmp_path / "r.json").read_text())
    assert set(evaluate.SUMMARY_KEYS) <= set(saved)
    assert set(saved["pairs"][0]) == {"pair", "n_matches", "err_R", "err_t", "precision"}
    assert saved["pairs"][0]["pair"] == "seq/000.png seq/001.png"
    assert "AUC@5" in evaluate.format_table(results)


def test_noise_lowers_precision_at_the_tight_threshold(tmp_path):
    model, pairs, features, matches = _posed_collection(tmp_path, noise=2.0)
    loose = evaluate.main(tmp_path, model, pairs, features=features, matches=matches, epi_threshold=5e-4)
    tight = evaluate.main(tmp_path, model, pairs, features=features, matches=matches, epi_threshold=1e-5)
    assert tight["precision"] < loose["precision"]
    assert 0 < loose["median_rot"] < 5


def test_empty_matches_count_as_failures(tmp_path):
    model, pairs, features, matches = _posed_collection(tmp_path, num_pairs=4)
    with write_h5(matches) as hfile:
        write_matches(hfile, "seq/000.png", "seq/001.png", np.full(10, -1, np.int32), np.zeros(10))
    results = evaluate.main(tmp_path, model, pairs, features=features, matches=matches)
    failed = results["pairs"][0]
    assert failed["n_matches"] == 0 and failed["err_R"] is None and failed["precision"] is None
    assert results["n_pairs"] == 4
    assert results["auc@20"] == pytest.approx(75.0, abs=0.5)
    assert results["rot<20"] == 75.0
    # the official protocol: a pair without matches has precision 0; the other figure is kept apart
    assert results["precision"] == pytest.approx(75.0)
    assert results["precision_matched"] == 100.0


def test_bad_inputs_fail_before_any_work(tmp_path):
    model, pairs, features, matches = _posed_collection(tmp_path, num_pairs=2)
    bad_pairs = tmp_path / "bad.txt"
    write_pairs(bad_pairs, [("seq/000.png", "seq/001.png"), ("seq/000.png", "elsewhere.png")])
    with pytest.raises(KeyError, match="absent from the COLMAP model.*elsewhere.png"):
        evaluate.main(tmp_path, model, bad_pairs, features=features, matches=matches)
    unmatched = tmp_path / "unmatched.txt"
    write_pairs(unmatched, [("seq/000.png", "seq/003.png")])
    with pytest.raises(KeyError, match=r"Could not find pair \(seq/000.png, seq/003.png\)"):
        evaluate.main(tmp_path, model, unmatched, features=features, matches=matches)
    with pytest.raises(FileNotFoundError, match=r"Images missing from .*seq/000.png"):
        evaluate.main(tmp_path / "no_images", model, pairs, conf="sift")
    (tmp_path / "corrupt.h5").write_bytes(b"\x89HDF\r\n" + b"\0" * 64)
    with pytest.raises(OSError, match="not a readable HDF5 file"):
        evaluate.main(tmp_path, model, pairs, features=tmp_path / "corrupt.h5", matches=matches)
    with pytest.raises(ValueError, match="either features and matches"):
        evaluate.main(tmp_path, model, pairs, features=features)
    with pytest.raises(KeyError, match="Unknown matcher conf 'nope'"):
        evaluate.main(tmp_path, model, pairs, conf="nope")


def test_infinite_medians_are_reported_as_null():
    summary = evaluate.summarize([{"err_R": math.inf, "err_t": math.inf, "precision": None}])
    assert summary["auc@5"] == 0 and summary["precision"] == 0 and math.isinf(summary["median_rot"])


def test_pairs_that_would_skew_the_statistics_are_refused(tmp_path):
    model, pairs, features, matches = _posed_collection(tmp_path, num_pairs=2)
    selfish = tmp_path / "self.txt"
    write_pairs(selfish, [("seq/000.png", "seq/001.png"), ("seq/002.png", "seq/002.png")])
    with pytest.raises(ValueError, match=r"self\.txt: 1 pairs match an image with itself, e.g. 'seq/002.png seq/002"):
        evaluate.main(tmp_path, model, selfish, features=features, matches=matches)
    twice = tmp_path / "twice.txt"
    write_pairs(twice, [("seq/000.png", "seq/001.png"), ("seq/001.png", "seq/000.png")])
    with pytest.raises(ValueError, match=r"twice\.txt: 1 pairs are listed more than once"):
        evaluate.main(tmp_path, model, twice, features=features, matches=matches)
    with pytest.raises(ValueError, match="ransac_threshold"):
        evaluate.main(tmp_path, model, pairs, features=features, matches=matches, ransac_threshold=0)


def test_keypoints_outside_the_camera_and_resized_images_are_named(tmp_path):
    model, pairs, features, matches = _posed_collection(tmp_path, num_pairs=1)
    with h5py.File(features, "r+") as hfile:
        hfile["seq/001.png/keypoints"][0] = [np.nan, 10.0]
    with pytest.raises(ValueError, match=r"feats\.h5: 1 matched keypoints of seq/001\.png are not finite"):
        evaluate.main(tmp_path, model, pairs, features=features, matches=matches)
    for name in ("seq/000.png", "seq/001.png"):  # half-resolution copies of the 640x480 images
        (tmp_path / name).parent.mkdir(exist_ok=True)
        cv2.imwrite(str(tmp_path / name), np.zeros((240, 320), np.uint8))
    with pytest.raises(ValueError, match=r"000\.png is 320x240 px but its camera in .* is 640x480"):
        evaluate.main(tmp_path, model, pairs, conf="sift")


def test_fit_uncertainty_weighs_precision_against_count():
    """Under a horizontal-stereo F (epipolar lines y1 = y0) a match's error is its vertical offset: 100 matches
    at 0.5 px and 400 at 1 px fit F equally well (0.05 px), a pair without inliers counts as one inlier at the
    threshold, and the guard's comparison runs each key its own way."""
    F = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

    def row(count, offset, threshold=2.0):
        kpts0 = np.stack([np.linspace(10, 600, count), np.linspace(10, 400, count)], 1)
        return evaluate.agreement_row(kpts0, kpts0 + [3.0, offset], F, threshold, min_inliers=20)

    precise, loose = row(100, 0.5), row(400, 1.0)
    assert (precise["inliers"], loose["inliers"]) == (100, 400) and precise["median_error_px"] == pytest.approx(0.5)
    assert precise["fit_uncertainty_px"] == pytest.approx(0.05) and loose["fit_uncertainty_px"] == pytest.approx(0.05)
    assert row(400, 0.5)["fit_uncertainty_px"] == pytest.approx(0.025)
    outliers = row(50, 5.0)
    assert outliers["inliers"] == 0 and outliers["fit_uncertainty_px"] == pytest.approx(2.0)
    empty = evaluate.agreement_row(np.zeros((0, 2)), np.zeros((0, 2)), F, 2.0, 20)
    assert empty["median_error_px"] is None and empty["fit_uncertainty_px"] == pytest.approx(2.0)
    summary = evaluate.summarize_agreement([precise, row(400, 0.5)])
    assert summary["fit_uncertainty_px"] == pytest.approx(0.0375) and summary["inliers"] == 250
    assert evaluate.better("fit_uncertainty_px", 0.02, 0.05) and not evaluate.better("fit_uncertainty_px", 0.05, 0.02)
    assert evaluate.better("inliers", 300, 200) and not evaluate.better("inliers", 200, 200)
    assert evaluate.better("median_error_px", 0.5, None) and not evaluate.better("median_error_px", None, 0.5)


def test_agreement_scores_one_matching_per_pair_and_names_missing_images(tmp_path, indoor_320):
    pairs = parse_pairs(indoor_320 / "pairs-test.txt")[:2]
    write_pairs(tmp_path / "pairs.txt", pairs)
    truth = read_supervision(pose_supervision(indoor_320 / "sparse", tmp_path / "pairs.txt", tmp_path / "gt.h5"))
    images = indoor_320 / "images"
    matches = evaluate.match_pairs(images, pairs, "sift")
    assert sorted(matches) == sorted(pairs)
    results = evaluate.agreement(images, truth, "sift", threshold=2.0, output=tmp_path / "agreement.json")
    for row, pair in zip(results["pairs"], sorted(pairs)):  # the same matches, scored against the true F
        assert row == {"pair": " ".join(pair), **evaluate.agreement_row(*matches[pair], truth[pair], 2.0, 20)}
    assert results["agreement"] == 100.0 and results["median_error_px"] < 1.0
    assert json.loads((tmp_path / "agreement.json").read_text())["n_pairs"] == 2
    with pytest.raises(FileNotFoundError, match="missing.png"):
        evaluate.match_pairs(images, [(pairs[0][0], "missing.png")], "sift")
