"""The models shipped in scenes_hloc/weights/: each one is a registry conf's, loads strictly, and the default is one."""
from pathlib import Path

import torch

from scenes_hloc.models import PACKAGED_WEIGHTS, confs, load_model
from scenes_hloc.models import aliked_loftr, xfeat_loftr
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
        assert matcher.checkpoint_header["arch"] == conf["model"]["name"], name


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


def test_the_shipped_xfeat_loftr_is_xfeats_release_with_identity_transformer_layers():
    """scenes_xfeat is XFeat-LoFTR lt4 at its start: it must match exactly as XFeat's dense matching (its
    transformer layers' output gains at zero) on XFeat's own backbone and refinement."""
    state, header = read_checkpoint(confs["scenes_xfeat"]["model"]["weights"])
    assert (header["arch"], header["variant"], header["meta"]["steps"]) == ("xfeat_loftr", "lt4", 0)
    gains = [k for k in state if k.startswith("loftr_coarse.") and k.endswith("norm2.weight")]
    assert len(gains) == 8 and all(not state[k].any() for k in gains)
    released = xfeat_loftr.released_file()
    if released is not None:  # the peers extra: the file it was made from
        expected = xfeat_loftr.from_released(torch.load(released, map_location="cpu", weights_only=True))
        assert expected and all(torch.equal(state[k], v) for k, v in expected.items())


def test_the_shipped_aliked_loftr_is_alikeds_release_with_identity_transformer_layers():
    """scenes_aliked is ALIKED-LoFTR lt4 at its start: every transformer layer's output gain at zero, on ALIKED-n16's
    released network, so it needs no extra to match."""
    state, header = read_checkpoint(confs["scenes_aliked"]["model"]["weights"])
    assert (header["arch"], header["variant"], header["meta"]["steps"]) == ("aliked_loftr", "lt4", 0)
    gains = [k for k in state if k.startswith("loftr_coarse.") and k.endswith("norm2.weight")]
    assert len(gains) == 8 and all(not state[k].any() for k in gains)
    released = aliked_loftr.released_file()
    if released is not None:  # the peers extra: the file it was made from
        expected = torch.load(released, map_location="cpu", weights_only=True)
        assert expected and all(torch.equal(state["backbone.aliked." + k], v) for k, v in expected.items())
