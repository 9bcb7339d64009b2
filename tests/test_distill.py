"""Distillation: a teacher's matches (the inliers of a bootstrap supervision h5) as correspondence supervision."""
import numpy as np
import pytest
import torch

from scenes_hloc.config import ConfigError
from scenes_hloc.data.pairs_dataset import MAX_MATCHES, PairDataset
from scenes_hloc.geometry import warp_points_with_depth
from scenes_hloc.io.pairs import parse_pairs
from scenes_hloc.io.supervision import write_supervision
from scenes_hloc.losses import correspondence
from scenes_hloc.training import trainer

SIZE = [160, 128]  # the input size; the renders are 320x240, so both axes are rescaled (2, 1.875)


def _true_matches(collection, pairs, count, seed=0):
    """{pair: (F, (points0, points1))}: ``count`` random points of image0 and where depth and pose put them in
    image1 (visible in both), in original pixels; a teacher without errors."""
    full = PairDataset(collection / "images", pairs, "depth", model=collection / "sparse", depth_root=collection,
                       image_size=[320, 240])
    rng = np.random.default_rng(seed)
    stored = {}
    for index, pair in enumerate(pairs):
        item = full[index]
        points0 = rng.uniform([0, 0], [319, 239], (4 * count, 2))
        points1, valid = warp_points_with_depth(points0, item["depth0"], item["K0"], item["K1"], item["T_0to1"],
                                                item["depth1"], 0.05)
        keep = valid.numpy().nonzero()[0][:count]
        stored[pair] = (item["F"].numpy(), (points0[keep], points1.numpy()[keep]))
    return stored


def _write(path, stored):
    write_supervision(path, {pair: (F, len(m[0]), len(m[0]), True, m) for pair, (F, m) in stored.items()})
    return path


def test_matches_of_an_exact_teacher_give_depths_ground_truth(indoor_320, tmp_path):
    """With matches that are the true warp, the match-based positives are depth's cells, one-to-one, and their warped
    grid points are depth's within the local-translation error."""
    pairs = parse_pairs(indoor_320 / "pairs-train.txt")[:2]
    supervision = _write(tmp_path / "exact_teacher.h5", _true_matches(indoor_320, pairs, 1000))
    depth = PairDataset(indoor_320 / "images", pairs, "depth", model=indoor_320 / "sparse", depth_root=indoor_320,
                        image_size=SIZE)
    distill = PairDataset(indoor_320 / "images", pairs, "distill", bootstrap=supervision, image_size=SIZE)
    truth = {}
    for name, dataset in (("depth", depth), ("matches", distill)):
        batch = torch.utils.data.default_collate([dataset[0], dataset[1]])
        batch.update(hw0_c=(16, 20), hw1_c=(16, 20))
        correspondence.coarse_ground_truth(batch, 0.05)
        truth[name] = batch
    depth_positive = truth["depth"]["conf_matrix_gt"] > 0
    match_positive = truth["matches"]["conf_matrix_gt"] > 0
    rows = match_positive.any(-1)
    assert rows.sum() >= 150  # most covisible cells get a match
    assert (match_positive.sum(-1) <= 1).all() and (match_positive.sum(-2) <= 1).all()  # one-to-one
    shared = rows & depth_positive.any(-1)
    agreement = (match_positive & depth_positive)[shared].any(-1).float().mean()
    assert agreement > 0.9
    warped = {name: t["spv_w_pt0_i"][shared] for name, t in truth.items()}
    error = (warped["matches"] - warped["depth"]).norm(dim=-1)
    assert error.median() < 0.5 and (truth["matches"]["spv_w_pt0_valid"] == rows).all()


def test_distill_items_carry_the_teachers_matches_in_input_pixels(indoor_320, tmp_path):
    pairs = parse_pairs(indoor_320 / "pairs-train.txt")[:2]
    stored = _true_matches(indoor_320, pairs, MAX_MATCHES + 200)
    assert len(stored[pairs[0]][1][0]) > MAX_MATCHES
    dataset = PairDataset(indoor_320 / "images", pairs, "distill", bootstrap=_write(tmp_path / "t.h5", stored),
                          image_size=SIZE, seed=3)
    item = dataset[0]
    assert item["has_matches"] and not item["epipolar"] and not item["has_depth"]
    assert item["matches_valid"].sum() == MAX_MATCHES  # subsampled, the same draw every time
    assert torch.equal(item["matches0"], dataset[0]["matches0"])
    scale = np.array([2.0, 240 / 128])
    original = stored[pairs[0]][1][0]
    expected = (original + 0.5) / scale - 0.5  # hloc's pixel-centre rule
    distances = np.linalg.norm(expected[:, None] - item["matches0"].numpy()[None], axis=-1).min(0)
    assert distances.max() < 1e-3
    # pairs stored without inliers carry no matches to distil: the error names the file
    bare = tmp_path / "bare.h5"
    write_supervision(bare, {pair: (F, 0, 0, True, None) for pair, (F, _) in stored.items()})
    with pytest.raises(ValueError, match=r"distill.*bare\.h5 stores none.*2 pairs"):
        PairDataset(indoor_320 / "images", pairs, "distill", bootstrap=bare, image_size=SIZE)
    with pytest.raises(ValueError, match=r"Supervision 'distill' needs the supervision h5"):
        PairDataset(indoor_320 / "images", pairs, "distill", image_size=SIZE)


def test_distill_pairs_train_beside_depth_pairs(indoor_320, tmp_path):
    """A batch of one distilled and one depth pair: both give ground truth, the loss is finite and has gradients;
    the sparse matchers, trained with an epipolar loss only, refuse distillation."""
    pairs = parse_pairs(indoor_320 / "pairs-train.txt")[:4]
    supervision = _write(tmp_path / "t.h5", _true_matches(indoor_320, pairs, 600))
    spec = {"collection": str(indoor_320), "supervision": "distill", "bootstrap": str(supervision)}
    conf = trainer.load_config({"output": "unused", "model": {"train_pad_num_gt_min": 20}, "data": {
        "image_size": SIZE, "train": [spec, {"collection": str(indoor_320), "supervision": "depth"}]}})
    distilled, depth = trainer.build_datasets(conf)
    assert distilled.images is None  # no COLMAP model is read
    batch = torch.utils.data.default_collate([distilled[0], depth[1]])
    for key in trainer.FLOAT64_KEYS:
        batch[key] = batch[key].float()
    torch.manual_seed(0)
    network = trainer.build_network(conf)[0].train()
    loss, terms = trainer.training_loss(network, batch, conf["loss"], torch.autocast("cpu", enabled=False))
    assert torch.isfinite(loss) and terms["coarse_gt"] > 0 and "coarse_epipolar" not in terms
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in network.parameters())
    with pytest.raises(ConfigError, match=r"data\.train\[0\] is distill-supervised"):
        trainer.load_config({"output": "unused", "model": {"conf": "aliked+lightglue"},
                             "data": {"image_size": SIZE, "train": [spec]}})
