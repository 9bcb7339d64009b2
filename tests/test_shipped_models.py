"""The models shipped in scenes_hloc/weights/: each one is a registry conf's, loads strictly, and the default is one."""
from pathlib import Path

import torch

from scenes_hloc.models import PACKAGED_WEIGHTS, confs, load_model
from scenes_hloc.models.checkpoint import read_checkpoint


def shipped_confs():
    return {name: conf for name, conf in confs.items()
            if conf["model"].get("weights") and str(conf["model"]["weights"]).startswith(str(PACKAGED_WEIGHTS))}


def test_every_shipped_file_belongs_to_a_conf_and_loads_strictly_into_it():
    by_file = {Path(c["model"]["weights"]).name: (name, c) for name, c in shipped_confs().items()}
    files = {p.name for p in PACKAGED_WEIGHTS.glob("*.pt")}
    assert files and files == set(by_file)
    for name, conf in by_file.values():  # each file once ('scenes' shares its file with the conf it copies)
        matcher = load_model(conf["model"], "cpu")  # strict: a missing or mis-shaped key raises
        assert matcher.checkpoint_header["arch"] == "matchformer", name


def test_the_default_is_a_shipped_general_model_distinct_from_the_demo_fine_tune():
    default = confs["scenes"]["model"]["weights"]
    assert default in {c["model"]["weights"] for c in shipped_confs().values()}
    assert default != confs["scenes_synth_drone"]["model"]["weights"]
    # each pre-training stage really changed the model it started from (photo from the rooms-only base, real and
    # more_photos from photo); frozen BatchNorm statistics stay the start's
    for stage, start in (("scenes_photo", "scenes_base"), ("scenes_real", "scenes_photo"),
                         ("scenes_more_photos", "scenes_photo")):
        trained, _ = read_checkpoint(confs[stage]["model"]["weights"])
        initial, _ = read_checkpoint(confs[start]["model"]["weights"])
        assert trained.keys() == initial.keys()
        assert any(not torch.equal(trained[k], initial[k]) for k in trained if trained[k].is_floating_point()), stage
    photo, _ = read_checkpoint(confs["scenes_photo"]["model"]["weights"])
    for stage in ("scenes_real", "scenes_more_photos"):
        trained, _ = read_checkpoint(confs[stage]["model"]["weights"])
        statistics = [k for k in trained if k.endswith(("running_mean", "running_var"))]
        assert statistics and all(torch.equal(trained[k], photo[k]) for k in statistics), stage
