"""The video collection: COLMAP's SfM of a rendered trajectory recovers the renderer's relative poses."""
import json

import numpy as np
import pytest

from scenes_hloc.data import video_sfm
from scenes_hloc.io.colmap import posed_images, read_model
from scenes_hloc.io.pairs import parse_pairs

FRAMES = {"frames": "0000[01][0-9].png", "frame_step": 1, "provenance": "test render", "licence": "test"}


def relative(a, b):
    R = b["R"] @ a["R"].T
    return R, b["t"] - R @ a["t"]


def angle_deg(R):
    return np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def test_sfm_collection_has_the_renderers_relative_poses(indoor_320, tmp_path):
    frames = sorted(p.name for p in (indoor_320 / "images").glob("0000[01][0-9].png"))
    output = video_sfm.main(indoor_320 / "images", tmp_path / "video", FRAMES, rotation_range=[0.0, 90.0],
                            min_shared_points=20)
    summary = json.loads((output / "collection.json").read_text())
    assert summary["registered"] == len(frames) and summary["frames"] == frames, summary
    truth, built = posed_images(read_model(indoor_320 / "sparse")), posed_images(read_model(output / "sparse"))
    assert all(built[name]["camera"].model.name == "PINHOLE" for name in built)
    pairs = parse_pairs(output / "pairs.txt")
    assert pairs and all(name in frames for pair in pairs for name in pair)
    for name0, name1 in pairs:
        R_true, t_true = relative(truth[name0], truth[name1])
        R_built, t_built = relative(built[name0], built[name1])
        assert angle_deg(R_built @ R_true.T) < 1.0, (name0, name1)
        cosine = t_built @ t_true / np.linalg.norm(t_built) / np.linalg.norm(t_true)
        assert np.degrees(np.arccos(min(cosine, 1.0))) < 5.0, (name0, name1)
    # undistorted to a pinhole camera near the renderer's
    assert abs(built[frames[0]]["K"][0, 0] - truth[frames[0]]["K"][0, 0]) < 0.05 * truth[frames[0]]["K"][0, 0]
    assert video_sfm.main(indoor_320 / "images", output, FRAMES) == output  # a finished collection is reused


def test_too_few_frames_and_occupied_folders_are_refused(indoor_320, tmp_path):
    with pytest.raises(ValueError, match=r"at least 8 after keeping every 5\), found 4"):
        video_sfm.main(indoor_320 / "images", tmp_path / "video", {**FRAMES, "frame_step": 5})
    assert not (tmp_path / "video").exists()
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match=r"busy exists and is no finished collection"):
        video_sfm.main(indoor_320 / "images", tmp_path / "busy", FRAMES)
    with pytest.raises(ValueError, match=r"unknown options \['rotation'\]"):
        video_sfm.main(indoor_320 / "images", tmp_path / "video", FRAMES, rotation=[1, 2])
