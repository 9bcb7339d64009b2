"""evaluate, bootstrap and the pair dataset on a rendered collection."""
import json
import math

import cv2
import numpy as np
import pytest
import torch

from scenes_hloc.cli import main as cli
from scenes_hloc.data.depth import depth_path, grid_correspondences, ground_truth_matches, read_depth
from scenes_hloc.data.pairs_dataset import PairDataset, perturb_pose
from scenes_hloc.geometry import epipolar_errors, epipolar_line_distance
from scenes_hloc.io.colmap import posed_images, read_model
from scenes_hloc.io.h5 import write_raw_matches
from scenes_hloc.io.pairs import parse_pairs
from scenes_hloc.io.supervision import read_inliers, read_supervision
from scenes_hloc.training import bootstrap


def test_ground_truth_correspondences_score_near_perfect(indoor_320, tmp_path):
    pairs = parse_pairs(indoor_320 / "pairs-test.txt")
    images = posed_images(read_model(indoor_320 / "sparse"))
    write_raw_matches(tmp_path / "f.h5", tmp_path / "m.h5", ground_truth_matches(indoor_320, pairs, images, stride=4))
    cli(["evaluate", "--images", str(indoor_320 / "images"), "--model", str(indoor_320 / "sparse"),
         "--pairs", str(indoor_320 / "pairs-test.txt"), "--features", str(tmp_path / "f.h5"),
         "--matches", str(tmp_path / "m.h5"), "--out", str(tmp_path / "gt.json")])
    results = json.loads((tmp_path / "gt.json").read_text())
    assert results["n_pairs"] == len(pairs) >= 10
    assert results["auc@20"] > 95 and results["precision"] > 99


def test_sift_conf_runs_end_to_end_from_the_cli(indoor_320, tmp_path, capsys):
    cli(["evaluate", "--images", str(indoor_320 / "images"), "--model", str(indoor_320 / "sparse"),
         "--pairs", str(indoor_320 / "pairs-test.txt"), "--conf", "sift", "--out", str(tmp_path / "sift.json")])
    results = json.loads((tmp_path / "sift.json").read_text())
    assert "AUC@5" in capsys.readouterr().out
    assert results["auc@20"] > 30 and results["precision"] > 50
    assert all(row["n_matches"] > 0 for row in results["pairs"])


def test_bootstrap_estimates_consistent_fundamentals_and_resumes(indoor_320, tmp_path):
    pairs_file = indoor_320 / "pairs-train.txt"
    output = tmp_path / "supervision.h5"
    conf = {"min_matches": 30, "min_inliers": 20, "ransac_threshold": 1.0}
    bootstrap.main(conf, "sift", indoor_320 / "images", pairs_file, output)
    supervision = read_supervision(output)
    everything = read_supervision(output, accepted_only=False)
    assert len(everything) == len(parse_pairs(pairs_file))
    assert len(supervision) >= len(everything) // 2
    images = posed_images(read_model(indoor_320 / "sparse"))
    for (name0, name1), F in supervision.items():
        kpts0, kpts1 = grid_correspondences(read_depth(depth_path(indoor_320, name0)),
                                            read_depth(depth_path(indoor_320, name1)), images[name0], images[name1])
        distance = epipolar_line_distance(torch.from_numpy(kpts0), torch.from_numpy(kpts1), torch.from_numpy(F))
        assert distance.median() < 3.0, (name0, name1)
    inliers = read_inliers(output)  # stored with each accepted F: within the RANSAC threshold of it
    assert set(inliers) == set(supervision)
    for pair, (kpts0, kpts1) in inliers.items():
        assert len(kpts0) >= conf["min_inliers"]
        assert epipolar_errors(kpts0, kpts1, supervision[pair]).max() < 2 * conf["ransac_threshold"]
    modified = output.stat().st_mtime_ns
    bootstrap.main(conf, "sift", indoor_320 / "images", pairs_file, output)  # everything done: nothing to redo
    assert output.stat().st_mtime_ns == modified
    strict = tmp_path / "strict.h5"
    bootstrap.main({**conf, "min_inliers": 10 ** 6}, "sift", indoor_320 / "images", pairs_file, strict)
    assert read_supervision(strict) == {}
    assert len(read_supervision(strict, accepted_only=False)) == len(everything)


def test_pair_dataset_supervision_is_consistent_after_resizing(indoor_320, tmp_path):
    pairs = parse_pairs(indoor_320 / "pairs-train.txt")[:4]
    posed = PairDataset(indoor_320 / "images", pairs, "pose", model=indoor_320 / "sparse", image_size=[256, 160])
    depth = PairDataset(indoor_320 / "images", pairs, "depth", model=indoor_320 / "sparse", depth_root=indoor_320,
                        image_size=[256, 160])
    images = posed_images(read_model(indoor_320 / "sparse"))
    for index, (name0, name1) in enumerate(pairs):
        item, depth_item = posed[index], depth[index]
        assert item["image0"].shape == (1, 160, 256) and item["epipolar"] and not item["has_depth"]
        assert depth_item["has_depth"] and depth_item["depth0"].shape == (160, 256)
        kpts0, kpts1 = grid_correspondences(read_depth(depth_path(indoor_320, name0)),
                                            read_depth(depth_path(indoor_320, name1)), images[name0], images[name1])
        scale0, scale1 = item["scale0"].numpy(), item["scale1"].numpy()
        input0, input1 = (kpts0 + 0.5) / scale0 - 0.5, (kpts1 + 0.5) / scale1 - 0.5
        distance = epipolar_line_distance(torch.from_numpy(input0), torch.from_numpy(input1), item["F"])
        assert distance.max() < 1e-6
    padded = PairDataset(indoor_320 / "images", pairs, "pose", model=indoor_320 / "sparse", resize_max=256)[0]
    assert padded["image0"].shape == (1, 256, 256)
    assert padded["mask0"][:192].all() and not padded["mask0"][192:].any()
    noisy = PairDataset(indoor_320 / "images", pairs, "pose", model=indoor_320 / "sparse", image_size=[256, 160],
                        pose_noise_deg=2.0)[0]
    assert not torch.allclose(noisy["F"], posed[0]["F"])
    with pytest.raises(KeyError, match="absent from the COLMAP model"):
        PairDataset(indoor_320 / "images", [("000000.png", "nope.png")], "pose", model=indoor_320 / "sparse",
                    image_size=[256, 160])


def test_pose_noise_turns_rotation_and_translation_direction_by_the_given_angle():
    rng = np.random.default_rng(0)
    R = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0]
    t = np.array([0.4, -0.1, 2.0])
    for degrees in (1.0, 2.0):
        R_noisy, t_noisy = perturb_pose(R, t, degrees, rng)
        rotation = math.degrees(math.acos(np.clip((np.trace(R_noisy @ R.T) - 1) / 2, -1, 1)))
        direction = math.degrees(math.acos(np.clip(t @ t_noisy / np.linalg.norm(t) ** 2, -1, 1)))
        assert rotation == pytest.approx(degrees, abs=1e-6) and direction == pytest.approx(degrees, abs=1e-6)
        assert np.linalg.norm(t_noisy) == pytest.approx(np.linalg.norm(t))


def test_bootstrap_dataset_uses_accepted_pairs_in_either_orientation(indoor_320, tmp_path):
    pairs = parse_pairs(indoor_320 / "pairs-train.txt")[:6]
    from scenes_hloc.io.pairs import write_pairs
    write_pairs(tmp_path / "pairs.txt", pairs)
    bootstrap.main({"min_matches": 30}, "sift", indoor_320 / "images", tmp_path / "pairs.txt", tmp_path / "s.h5")
    accepted = read_supervision(tmp_path / "s.h5")
    reversed_pairs = [(b, a) for a, b in pairs]
    dataset = PairDataset(indoor_320 / "images", reversed_pairs, "bootstrap", bootstrap=tmp_path / "s.h5",
                          image_size=[320, 240])
    assert len(dataset) == len(accepted)
    name0, name1 = dataset.pairs[0]
    F = dataset[0]["F"].numpy()
    expected = accepted[(name1, name0)].T
    np.testing.assert_allclose(F, expected / np.linalg.norm(expected), atol=1e-9)


def test_bootstrap_shards_over_torchrun_ranks(indoor_320, tmp_path):
    import os
    import subprocess
    import sys
    output = tmp_path / "sharded.h5"
    subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29573",
                    "-m", "scenes_hloc.cli", "bootstrap", "--conf", "sift", "--images", str(indoor_320 / "images"),
                    "--pairs", str(indoor_320 / "pairs-train.txt"), "--output", str(output), "--min-matches", "30"],
                   check=True, env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=300)
    everything = read_supervision(output, accepted_only=False)
    assert len(everything) == len(parse_pairs(indoor_320 / "pairs-train.txt"))
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix != ".lock") == ["sharded.h5"]  # shards merged
