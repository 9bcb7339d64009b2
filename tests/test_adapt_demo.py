"""``scenes-hloc demo``: a rendered place, ``adapt`` on its images, the before/after table, shrunk to seconds.

``adapt`` itself is tested in test_adapt.py; here it is replaced by a stand-in that returns the base for every
row, so that the test covers what the demo adds around it."""
import json
import shutil
from pathlib import Path

import pytest

from scenes_hloc import models
from scenes_hloc.config import ConfigError
from scenes_hloc.pipelines import adapt, adapt_demo

pytestmark = pytest.mark.skipif(not Path(models.confs["scenes"]["model"]["weights"]).exists(),
                                reason="needs the shipped default model")

# 16 + 2 x 8 renders of 160x128, matched at 320
SMALL = {"image_size": [160, 128], "focal": 125.0, "images": 16, "eval_images": 8, "eval_pairs": 4,
         "match_long_side": 320}


@pytest.fixture
def stand_in_adapt(monkeypatch):
    """adapt.main as the demo sees it: the base as every row; records what it was called with."""
    calls = []

    def fake(conf, images, output):
        calls.append({"images": sorted(p.name for p in Path(images).iterdir()),
                      "resize_max": models.confs["scenes"]["preprocessing"]["resize_max"]})
        base = models.confs[conf["base"]["conf"]]["model"]["weights"]
        control = Path(output) / "runs" / "bn_only" / "model.pt"
        control.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(base, control)
        return {"conf": conf["base"]["conf"], "weights": base, "base_weights": base, "selected": "base",
                "best_step": 0}
    monkeypatch.setattr(adapt, "main", fake)
    return calls


def test_demo_adapts_scores_reconstructs_and_reads_back(tmp_path, stand_in_adapt):
    conf_before = json.dumps(models.confs["scenes"], sort_keys=True)
    summary = adapt_demo.main(tmp_path, SMALL)
    # the registry's run size is back as it was
    assert json.dumps(models.confs["scenes"], sort_keys=True) == conf_before
    # adapt saw the user's folder alone, with the matcher at the demo's run size
    assert stand_in_adapt[0]["resize_max"] == 320 and len(stand_in_adapt[0]["images"]) == 16
    assert list(summary["rows"]) == list(adapt_demo.ROWS)
    for row, values in summary["rows"].items():
        assert values["n_pairs"] == 4 and 0 <= values["auc@10"] <= 100
        assert values["auc@10"] == summary["rows"]["base"]["auc@10"]  # the stand-in's rows are all the base
        assert values["sfm"]["images"] > 0
    gains = summary["gains"]
    assert set(gains) == {"base", "bn_only"}
    assert gains["bn_only"]["auc@10"] == pytest.approx(summary["rows"]["adapted"]["auc@10"]
                                                      - summary["rows"]["bn_only"]["auc@10"])
    # the user's folder holds the images alone; the scored pairs are another trajectory's
    photos = sorted(p.name for p in (tmp_path / "photos").iterdir())
    assert len(photos) == 16 and not (tmp_path / "photos" / "sparse").exists()
    scored = {name for line in (tmp_path / "pairs-test.txt").read_text().split("\n") if line for name in line.split()}
    assert scored and not scored & set(photos)
    for row in adapt_demo.ROWS:
        assert (tmp_path / f"matches_{row}.png").stat().st_size > 1000
    assert "| adapted |" in (tmp_path / "results-test.md").read_text()
    assert json.loads((tmp_path / "results-test.json").read_text())["selected"] == summary["selected"]

    # the validation trajectory is scored from the same adaptation folder (adapt resumes it)
    val = adapt_demo.main(tmp_path, {**SMALL, "split": "val", "report": False})
    assert "sfm" not in val["rows"]["base"] and val["selected"] == summary["selected"]
    val_names = {name for line in (tmp_path / "pairs-val.txt").read_text().split("\n") if line for name in line.split()}
    assert not val_names & (scored | set(photos))
    # another setting into the same folder is refused, naming it
    with pytest.raises(ConfigError, match="eval_pairs"):
        adapt_demo.main(tmp_path, {**SMALL, "eval_pairs": 5})
    # a folder recorded before an adapt option existed reads back (the option at its default, now recorded), another
    # value is refused
    record = tmp_path / "demo-config.json"
    older = json.loads(record.read_text())
    del older["adapt"]["train"]["positive_min_conf"]
    record.write_text(json.dumps(older))
    assert adapt_demo.main(tmp_path, {**SMALL, "split": "val", "report": False})["rows"] == val["rows"]
    with pytest.raises(ConfigError, match=r"adapt\.train\.positive_min_conf: 0\.0 -> 0\.1"):
        adapt_demo.main(tmp_path, {**SMALL, "adapt": {"train": {"positive_min_conf": 0.1}}})


def test_run_size_restores_the_registry_after_an_error():
    before = json.dumps(models.confs["scenes"], sort_keys=True)
    with pytest.raises(RuntimeError):
        with adapt_demo.run_size("scenes", 320):
            assert models.confs["scenes"]["preprocessing"]["resize_max"] == 320
            raise RuntimeError("stop")
    assert json.dumps(models.confs["scenes"], sort_keys=True) == before
