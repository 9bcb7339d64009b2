"""ASpanFormer loading (Lightning files, accepted/refused differences), the registry and the any-size wrapper."""
import sys
import types

import numpy as np
import pytest
import torch

from matchformer_fill import PARITY, rule_b_state_dict
from scenes_hloc.models import get_conf, load_model
from scenes_hloc.models.aspanformer import Matcher, fit_to_network, size_problem
from scenes_hloc.models.checkpoint import CheckpointError, save_checkpoint

pytestmark = pytest.mark.skipif(not PARITY.is_dir(), reason=f"parity data folder {PARITY} not found (needs shared/ beside the repo)")


def lightning_metadata():
    """Callback state keyed by a Lightning class and a Lightning dict subclass, as in PL 1.x checkpoints."""
    modules = {name: types.ModuleType(name) for name in (
        "pytorch_lightning", "pytorch_lightning.callbacks", "pytorch_lightning.callbacks.model_checkpoint",
        "pytorch_lightning.utilities", "pytorch_lightning.utilities.parsing")}
    checkpoint_class = type("ModelCheckpoint", (), {"__module__": "pytorch_lightning.callbacks.model_checkpoint"})
    attribute_dict = type("AttributeDict", (dict,), {"__module__": "pytorch_lightning.utilities.parsing"})
    modules["pytorch_lightning.callbacks.model_checkpoint"].ModelCheckpoint = checkpoint_class
    modules["pytorch_lightning.utilities.parsing"].AttributeDict = attribute_dict
    hyper_parameters = attribute_dict()
    hyper_parameters["lr"] = 1e-3
    return modules, {"epoch": 29, "global_step": 1000, "pytorch-lightning_version": "1.3.5",
                     "callbacks": {checkpoint_class: {"best_model_score": torch.tensor(0.5)}},
                     "hyper_parameters": hyper_parameters}


@pytest.fixture(scope="module")
def indoor_file(tmp_path_factory):
    """The official container: Lightning metadata, state_dict with ``matcher.``, no BatchNorm counters,
    and ``sample_offset`` copies that differ from the constants (the official loader drops them)."""
    state = {k: v for k, v in rule_b_state_dict("aspanformer_indoor").items() if "num_batches_tracked" not in k}
    for key in [k for k in state if "sample_offset" in k]:
        state[key] = torch.zeros_like(state[key])
    modules, metadata = lightning_metadata()
    path = tmp_path_factory.mktemp("weights") / "indoor.ckpt"
    saved = {name: sys.modules.get(name) for name in modules}
    sys.modules.update(modules)
    try:
        torch.save({"state_dict": state, **metadata}, path)
    finally:
        for name, module in saved.items():
            if module is None:
                sys.modules.pop(name)
            else:
                sys.modules[name] = module
    return path


@pytest.fixture(scope="module")
def reference():
    return dict(np.load(PARITY / "aspanformer_indoor.ruleB.npz"))


def test_no_weights_says_where_to_get_them():
    with pytest.raises(ValueError) as error:
        load_model(get_conf("aspanformer_outdoor")["model"], "cpu")
    message = str(error.value)
    assert "weights_aspanformer.tar" in message and "outdoor.ckpt" in message and "Google-Drive" in message
    assert "model.weights" in message and "--weights" in message


def test_official_container_loads_and_keeps_constants(indoor_file):
    matcher = load_model(get_conf("aspanformer_indoor", weights=str(indoor_file))["model"], "cpu")
    offsets = matcher.net.loftr_coarse.layers[0].attention.sample_offset
    assert offsets[0].tolist() == [-3.5, -3.5] and offsets[1].tolist() == [-3.5, -2.5]
    assert matcher.net.coarse_matching.temperature.item() == 10.0


def test_other_differences_are_reported(tmp_path):
    state = rule_b_state_dict("aspanformer_indoor")
    del state["matcher.loftr_fine.layers.1.norm2.bias"]
    state["matcher.loftr_coarse.final_proj.weight"] = torch.zeros(1)
    state["matcher.fine_preprocess.down_proj.weight"] = torch.zeros(128, 192)
    path = tmp_path / "broken.ckpt"
    torch.save({"state_dict": state}, path)
    with pytest.raises(CheckpointError) as error:
        Matcher({"variant": "indoor", "weights": str(path)})
    message = str(error.value)
    assert "missing keys (1): loftr_fine.layers.1.norm2.bias" in message
    assert "unexpected keys (1): loftr_coarse.final_proj.weight" in message
    assert "fine_preprocess.down_proj.weight (128, 192) vs (128, 256)" in message


def test_package_checkpoint_round_trip(tmp_path, indoor_file):
    official = Matcher({"variant": "indoor", "weights": str(indoor_file)})
    path = tmp_path / "finetuned.pt"
    save_checkpoint(path, official.net, "aspanformer", "indoor", config=official.net.config, meta={"note": "test"})
    reloaded = load_model(get_conf("aspanformer_indoor", weights=str(path))["model"], "cpu")
    assert reloaded.checkpoint_header["meta"] == {"note": "test"}
    for key, value in official.net.state_dict().items():
        assert torch.equal(value, reloaded.net.state_dict()[key]), key
    with pytest.raises(CheckpointError, match="indoor, but aspanformer outdoor was requested"):
        Matcher({"variant": "outdoor", "weights": str(path)})


@pytest.mark.parametrize("size, level, expected", [
    ((480, 640), [15, 20], ((480, 640), None)),      # native indoor size: untouched
    ((200, 300), [36, 36], ((288, 288), (200, 288))),  # outdoor minimum 288 px: padded
    ((768, 1024), [15, 20], ((768, 1056), (768, 1024))),  # ds 6 does not divide 128 cells: padded to 132
])
def test_fit_to_network(size, level, expected):
    image, mask, _ = fit_to_network(torch.rand(1, 1, *size), level)
    assert tuple(image.shape[2:]) == expected[0] and size_problem(*expected[0], level) is None
    if expected[1] is None:
        assert mask is None
    else:
        assert mask.sum(1).max() * 8 == expected[1][0] // 32 * 32 and mask.sum(2).max() * 8 == expected[1][1] // 32 * 32


def test_wrapper_swaps_sides(indoor_file, reference):
    """keypoints0 is the refined side: the network sees the pair in the opposite order."""
    matcher = Matcher({"variant": "indoor", "weights": str(indoor_file)})
    image0, image1 = torch.from_numpy(reference["image0"]), torch.from_numpy(reference["image1"])
    out = matcher({"image0": image1, "image1": image0})
    keep = ((reference["mkpts1_f"] >= -0.5) & (reference["mkpts1_f"] <= [319.5, 255.5])).all(1)
    np.testing.assert_allclose(out["keypoints0"].numpy(), reference["mkpts1_f"][keep], atol=1e-3)
    np.testing.assert_allclose(out["keypoints1"].numpy(), reference["mkpts0_f"][keep], atol=1e-3)
    np.testing.assert_allclose(out["scores"].numpy(), reference["mconf"][keep], atol=1e-4)


def test_wrapper_any_sizes_fast_mode(tmp_path, reference):
    """Outdoor config, two sizes below its 288 px minimum and not multiples of 32, bfloat16."""
    path = tmp_path / "outdoor.ckpt"
    torch.save({"state_dict": rule_b_state_dict("aspanformer_outdoor")}, path)
    matcher = Matcher({"variant": "outdoor", "weights": str(path), "precision": "bf16", "match_threshold": 0.01})
    image = torch.from_numpy(reference["image0"])
    out = matcher({"image0": image[..., :250, :300].repeat(1, 3, 1, 1), "image1": image[..., 10:230, 5:270]})
    assert len(out["scores"]) > 0 and out["keypoints0"].dtype == torch.float32
    assert out["keypoints0"].shape == out["keypoints1"].shape == (len(out["scores"]), 2)
    assert (out["keypoints0"] <= torch.tensor([299.5, 249.5])).all() and (out["keypoints1"] <= torch.tensor([264.5, 219.5])).all()
    assert (out["keypoints0"] >= -0.5).all() and (out["keypoints1"] >= -0.5).all()
