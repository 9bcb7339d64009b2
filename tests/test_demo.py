"""The demo pipeline end to end, shrunk to seconds (the shipped base model is required)."""
import json

import pytest

from scenes_hloc.models import PACKAGED_WEIGHTS
from scenes_hloc.pipelines import demo

pytestmark = pytest.mark.skipif(not (PACKAGED_WEIGHTS / "scenes_base.pt").exists(),
                                reason="the shipped base model scenes_hloc/weights/scenes_base.pt is not built yet")


def test_demo_runs_every_step_and_writes_its_outputs(tmp_path, monkeypatch):
    small = {**demo.conf, "image_size": [160, 128], "focal": 125.0, "num_images": 24, "test_pairs": 6,
             "steps": 2, "bootstrap": {"min_matches": 10, "min_inliers": 8, "ransac_threshold": 1.0},
             # twice the render size, as in the full demo
             "matcher": {**demo.conf["matcher"], "min_long_side": 320}}
    monkeypatch.setattr(demo, "conf", small)
    results = demo.main(tmp_path, ablation="no-argmax")
    assert list(results)[:5] == list(demo.ROWS) and "scenes_pose_no-argmax" in results
    saved = json.loads((tmp_path / "results.json").read_text())
    for row in demo.ROWS:
        assert saved[row]["n_pairs"] == 6 and 0 <= saved[row]["auc@20"] <= 100
    markdown = (tmp_path / "results.md").read_text()
    assert "| scenes_pose |" in markdown and "| +x |" in markdown
    for row in ("base", "scenes_pose", "scenes_bootstrap"):
        assert (tmp_path / f"matches_{row}.png").stat().st_size > 1000
    sfm = json.loads((tmp_path / "sfm.json").read_text())
    assert sfm["images"] > 0
