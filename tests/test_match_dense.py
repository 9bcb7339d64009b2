"""match_dense: hloc's quantisation on hand-made raw matches, file naming, resume, and a real run."""
import copy

import h5py
import numpy as np
import pytest

from scenes_hloc import match_dense
from scenes_hloc.io.h5 import list_h5_names, names_to_pair, read_keypoints, read_matches, write_h5
from scenes_hloc.io.pairs import write_pairs

CONF = {"max_error": 2, "cell_size": 8}


def write_raw(path, raw):
    with write_h5(path) as hfile:
        for (name0, name1), (kpts0, kpts1, scores) in raw.items():
            group = hfile.create_group(names_to_pair(name0, name1))
            group.create_dataset("keypoints0", data=np.asarray(kpts0, np.float32))
            group.create_dataset("keypoints1", data=np.asarray(kpts1, np.float32))
            group.create_dataset("scores", data=np.asarray(scores, np.float32))


def test_cell_and_bin_keys_follow_hloc():
    kpts = np.array([[10.2, 3.49], [0.0, 0.0], [-0.5, 7.6]], np.float32)
    assert match_dense.to_cpts(kpts, 8) == [(7.5, -0.5), (-0.5, -0.5), (-0.5, 7.5)]
    assert match_dense.to_cpts(kpts, 2) == [(9.5, 3.5), (-0.5, -0.5), (-0.5, 7.5)]
    assert match_dense.to_cpts(kpts, 0) == [tuple(k) for k in kpts]


def test_aggregation_cells_bins_scores_and_one_to_one(tmp_path):
    # a: three matches in one 8x8 cell of image a (two in the same 2x2 bin), one elsewhere
    raw = {("a", "b"): ([[10.2, 10.1], [10.4, 10.3], [11.0, 11.0], [40.0, 40.0]],
                        [[5.0, 5.0], [20.0, 20.0], [30.0, 30.0], [50.0, 50.0]],
                        [0.3, 0.3, 0.5, 0.9])}
    write_raw(tmp_path / "m.h5", raw)
    new_kpts, matches = match_dense.aggregate(CONF, list(raw), tmp_path / "m.h5", {}, {"a", "b"}, {}, None)
    kpts_a, scores_a = new_kpts["a"]
    # cell of (10.2, 10.1): bins (9.5, 9.5) with 0.6 and (11.5, 11.5) with 0.5 -> the first wins
    np.testing.assert_allclose(kpts_a, [[9.5, 9.5], [39.5, 39.5]])
    np.testing.assert_allclose(scores_a, [0.6, 0.9], rtol=1e-6)
    assert len(new_kpts["b"][0]) == 4
    pair_matches, pair_scores = matches[("a", "b")]
    # three matches share keypoint 0 of a: only the best (0.5) survives
    assert sorted(map(tuple, pair_matches.tolist())) == [(0, 2), (1, 3)]
    np.testing.assert_allclose(sorted(pair_scores), [0.5, 0.9])


def test_fixed_reference_and_localisation_keep_query_points(tmp_path):
    raw = {("q", "db"): ([[10.26, 10.11], [10.3, 10.2], [70.0, 70.0]],
                         [[5.2, 5.0], [30.0, 30.0], [99.0, 99.0]], [0.5, 0.6, 0.7])}
    write_raw(tmp_path / "m.h5", raw)
    fixed = {"db": np.array([[5.0, 5.0], [31.0, 30.5]], np.float32)}
    new_kpts, matches = match_dense.aggregate(CONF, list(raw), tmp_path / "m.h5", fixed, {"q"}, {}, None)
    # max_kps None and the partner fixed: every raw query point is its own keypoint, unquantised
    np.testing.assert_allclose(new_kpts["q"][0], raw[("q", "db")][0], atol=1e-6)
    # the third match is farther than max_error from any db keypoint
    assert sorted(map(tuple, matches[("q", "db")][0].tolist())) == [(0, 0), (1, 1)]
    # with max_kps the query is quantised like any new image
    new_kpts, _ = match_dense.aggregate(CONF, list(raw), tmp_path / "m.h5", fixed, {"q"}, {}, 8192)
    assert len(new_kpts["q"][0]) == 2


def test_max_kps_keeps_the_best_and_reassigns(tmp_path):
    raw = {("a", "b"): ([[4.0, 4.0], [20.0, 4.0], [36.0, 4.0]], [[4.0, 4.0], [20.0, 4.0], [36.0, 4.0]],
                        [0.2, 0.9, 0.5])}
    write_raw(tmp_path / "m.h5", raw)
    new_kpts, matches = match_dense.aggregate(CONF, list(raw), tmp_path / "m.h5", {}, {"a", "b"}, {}, 2)
    np.testing.assert_allclose(new_kpts["a"][1], [0.9, 0.5], rtol=1e-6)
    np.testing.assert_allclose(new_kpts["a"][0], [[19.5, 3.5], [35.5, 3.5]])
    assert sorted(map(tuple, matches[("a", "b")][0].tolist())) == [(0, 0), (1, 1)]


def test_main_files_names_resume_and_localisation(tmp_path, indoor_320):
    images = indoor_320 / "images"
    names = sorted(p.name for p in images.iterdir())[:4]
    pairs = write_pairs(tmp_path / "pairs-db.txt", [(names[0], names[1]), (names[1], names[2]), (names[1], names[0])])
    conf = copy.deepcopy(match_dense.confs["sift_aachen"])
    features, matches = match_dense.main(conf, pairs, images, export_dir=tmp_path, num_workers=1)
    assert features == tmp_path / "feats_matches-sift_aachen.h5"
    assert matches == tmp_path / "matches-sift_aachen_pairs-db.h5"
    assert sorted(list_h5_names(features)) == sorted(names[:3])
    with h5py.File(features, "r") as hfile:
        assert hfile[names[0]]["keypoints"].dtype == np.float32 and "score" in hfile[names[0]]
    with h5py.File(matches, "r") as hfile:
        group = hfile[names_to_pair(names[0], names[1])]
        assert set(group) == {"keypoints0", "keypoints1", "scores", "matches0", "matching_scores0"}
        assert group["matches0"].dtype == np.int32 and group["matching_scores0"].dtype == np.float16
        assert names_to_pair(names[1], names[0]) not in hfile  # the reversed duplicate is matched once
    indices, _ = read_matches(matches, names[0], names[1])
    assert len(indices) > 20
    kpts0, kpts1 = read_keypoints(features, names[0]), read_keypoints(features, names[1])
    assert indices[:, 0].max() < len(kpts0) and indices[:, 1].max() < len(kpts1)
    before = features.stat().st_mtime_ns, matches.stat().st_mtime_ns
    match_dense.main(conf, pairs, images, export_dir=tmp_path, num_workers=0)
    assert (features.stat().st_mtime_ns, matches.stat().st_mtime_ns) == before  # all pairs exist

    # localisation: names[3] against the fixed db images, appended to the same files, unquantised
    loc = write_pairs(tmp_path / "pairs-loc.txt", [(names[3], names[1]), (names[3], names[2])])
    db_kpts = read_keypoints(features, names[1])
    match_dense.main(conf, loc, images, features=features, matches=matches, max_kps=None, num_workers=0)
    np.testing.assert_array_equal(read_keypoints(features, names[1]), db_kpts)
    query_kpts = read_keypoints(features, names[3])
    with h5py.File(matches, "r") as hfile:
        raw = np.concatenate([hfile[names_to_pair(names[3], n)]["keypoints0"][()] for n in names[1:3]])
    assert len(query_kpts) == len(np.unique(raw, axis=0))
    indices, _ = read_matches(matches, names[1], names[3])  # either orientation
    assert len(indices) > 10 and indices[:, 0].max() < len(db_kpts)

    with pytest.raises(ValueError, match="both features and matches"):
        match_dense.main(conf, pairs, images, features=features)


def test_interrupted_run_reuses_raw_matches(tmp_path, indoor_320, monkeypatch):
    images = indoor_320 / "images"
    names = sorted(p.name for p in images.iterdir())[:2]
    pairs = write_pairs(tmp_path / "pairs.txt", [(names[0], names[1])])
    conf = copy.deepcopy(match_dense.confs["sift"])
    _, matches = match_dense.main(conf, pairs, images, export_dir=tmp_path, num_workers=0)
    with h5py.File(matches, "a") as hfile:  # as if the run had stopped before quantisation
        del hfile[names_to_pair(*names)]["matches0"]
    monkeypatch.setattr(match_dense, "match_pairs", lambda *a, **k: pytest.fail("raw matches were recomputed"))
    (tmp_path / "feats_matches-sift.h5").unlink()
    match_dense.main(conf, pairs, images, export_dir=tmp_path)
    assert len(read_matches(matches, *names)[0]) > 20


def test_confs_are_hloc_shaped_and_resolve_lazily():
    for name, conf in match_dense.confs.items():
        assert set(conf) == {"output", "model", "preprocessing", "max_error", "cell_size"}, name
        assert set(conf["preprocessing"]) == {"grayscale", "resize_max", "dfactor"}
        assert {"name", "weights", "match_threshold", "max_num_matches"} <= set(conf["model"])
    aachen = match_dense.confs["scenes_aachen"]
    assert (aachen["preprocessing"]["resize_max"], aachen["cell_size"], aachen["max_error"]) == (640, 8, 2)
    # the coarse threshold is the registry conf's (XFeat-LoFTR's 0.1, the others' 0.2) unless the conf sets one
    assert match_dense.resolve_model_conf(match_dense.confs["scenes"]["model"])["match_threshold"] == 0.1
    assert match_dense.resolve_model_conf({**match_dense.confs["scenes"]["model"], "match_threshold": 0.3}
                                          )["match_threshold"] == 0.3
    assert "match_threshold" not in match_dense.resolve_model_conf(match_dense.confs["scenes_base"]["model"])
    with pytest.raises(KeyError, match="no_such_conf"):
        match_dense.DenseMatcher({"name": "scenes", "conf": "no_such_conf"})
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        match_dense.resolve_model_conf({"name": "scenes", "conf": "matchformer_lite_sea",
                                        "weights": "/nonexistent/model.pt"})
    model = match_dense.DenseMatcher({"name": "sift", "max_num_matches": 5})
    import torch
    image = torch.rand(1, 1, 64, 64)
    assert len(model({"image0": image, "image1": image})["scores"]) <= 5
