"""Image sequences: frame pairs a few frames apart with a teacher's F, the last frames held out."""
import json
import shutil

import numpy as np
import pytest
import torch

from scenes_hloc.config import ConfigError
from scenes_hloc.data import image_sequence
from scenes_hloc.data.prepare import library_versions, recorded_libraries
from scenes_hloc.data.depth import relative_transform
from scenes_hloc.geometry import epipolar_errors, fundamental_from_pose
from scenes_hloc.io.colmap import posed_images, read_model
from scenes_hloc.io.pairs import parse_pairs
from scenes_hloc.io.supervision import read_inliers, read_supervision

# SIFT is a fast teacher; the renders are small, so fewer matches than the paper's 100 make a pair
SETTINGS = {"images": "frames/*.png", "gaps": [1, 2], "val_share": 0.25,
            "teacher": {"conf": "sift", "long_side": 320}, "bootstrap": {"min_matches": 30}}


@pytest.fixture(scope="module")
def sequence(indoor_320, tmp_path_factory):
    """(source folder, collection): the 24 renders of a room's trajectory as an unposed sequence."""
    source = tmp_path_factory.mktemp("sequence_source")
    shutil.copytree(indoor_320 / "images", source / "frames")
    output = tmp_path_factory.mktemp("sequence") / "collection"
    return source, image_sequence.main("visp_cube", source, output, SETTINGS)


def test_pairs_are_frames_gaps_apart_and_validation_is_the_last_block(sequence):
    _, collection = sequence
    names = sorted(p.name for p in (collection / "images").iterdir())
    assert len(names) == 24
    train, val = parse_pairs(collection / "pairs-train.txt"), parse_pairs(collection / "pairs-val.txt")
    index = {name: i for i, name in enumerate(names)}
    assert sorted(index[b] - index[a] for a, b in train) == sorted([1] * 17 + [2] * 16)
    assert sorted(index[b] - index[a] for a, b in val) == sorted([1] * 5 + [2] * 4)
    assert max(index[n] for pair in train for n in pair) == 17 and min(index[n] for pair in val for n in pair) == 18
    record = json.loads((collection / "collection.json").read_text())
    assert record["licence"] == image_sequence.confs["visp_cube"]["licence"]
    assert recorded_libraries(collection) == library_versions()
    assert record["counts"]["train"]["pairs"] == 33 and record["counts"]["val"]["pairs"] == 9


def test_teacher_fundamentals_agree_with_the_true_poses(sequence, indoor_320):
    """The teacher's inliers lie on the epipolar lines of the renders' true poses: the supervision is the scene's
    geometry, with each F in the pair's order."""
    _, collection = sequence
    images = posed_images(read_model(indoor_320 / "sparse"))
    for subset, at_least in (("train", 20), ("val", 5)):
        supervision = read_supervision(collection / f"supervision-{subset}.h5")
        inliers = read_inliers(collection / f"supervision-{subset}.h5")
        assert len(supervision) >= at_least and len(inliers) == len(supervision)
        for (name0, name1), (points0, points1) in inliers.items():
            T = relative_transform(images[name0], images[name1])
            F = fundamental_from_pose(*(torch.from_numpy(x) for x in (images[name0]["K"], images[name1]["K"],
                                                                       T[:3, :3], T[:3, 3]))).numpy()
            assert np.median(epipolar_errors(points0, points1, F)) < 1.0, (name0, name1)
            # and the teacher's F keeps them within its RANSAC threshold
            assert np.median(epipolar_errors(points0, points1, supervision[(name0, name1)])) < 1.0


def test_finished_collection_is_reused_and_other_settings_are_refused(sequence):
    source, collection = sequence
    record = collection / "collection.json"
    before = record.stat().st_mtime_ns
    assert image_sequence.main("visp_cube", source, collection, SETTINGS) == collection
    assert record.stat().st_mtime_ns == before
    with pytest.raises(ConfigError, match="gaps"):
        image_sequence.main("visp_cube", source, collection, {**SETTINGS, "gaps": [1, 3]})


def test_an_interrupted_folder_resumes_its_settings_only(sequence, tmp_path):
    source, collection = sequence
    interrupted = tmp_path / "interrupted"
    shutil.copytree(collection, interrupted)
    (interrupted / "collection.json").unlink()  # as if killed during the teacher's validation pairs
    with pytest.raises(ConfigError, match="frame_step"):
        image_sequence.main("visp_cube", source, interrupted, {**SETTINGS, "frame_step": 2})
    assert image_sequence.main("visp_cube", source, interrupted, SETTINGS) == interrupted
    resumed = json.loads((interrupted / "collection.json").read_text())
    assert resumed["counts"] == json.loads((collection / "collection.json").read_text())["counts"]


def test_bad_sequences_are_refused_naming_what_was_expected(sequence, tmp_path):
    source, _ = sequence
    with pytest.raises(ValueError, match="more than 4 training frames"):
        image_sequence.main("visp_cube", source, tmp_path / "short", {**SETTINGS, "gaps": [1, 4], "frame_step": 5})
    with pytest.raises(FileNotFoundError, match="does not exist"):
        image_sequence.main("visp_cube", tmp_path / "missing", tmp_path / "out", SETTINGS)
    with pytest.raises(ValueError, match="Unknown image sequence 'cube'"):
        image_sequence.main("cube", source, tmp_path / "out", SETTINGS)
    with pytest.raises(ConfigError, match="frames_step"):
        image_sequence.main("visp_cube", source, tmp_path / "out", {"frames_step": 2})
