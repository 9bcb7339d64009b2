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
    # the photo stage really changed the base: the weights differ from the rooms-only base
    photo, _ = read_checkpoint(confs["scenes_photo"]["model"]["weights"])
    base, _ = read_checkpoint(confs["scenes_base"]["model"]["weights"])
    assert photo.keys() == base.keys()
    assert any(not torch.equal(photo[k], base[k]) for k in photo if photo[k].is_floating_point())
