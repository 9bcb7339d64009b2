"""MatchFormer loading errors, the package checkpoint format, the registry and the any-size wrapper."""
import numpy as np
import pytest
import torch

from matchformer_fill import PARITY, rule_b_state_dict
from scenes_hloc.models import get_conf, load_model
from scenes_hloc.models.checkpoint import CheckpointError, save_checkpoint
from scenes_hloc.models.matchformer import Matcher, MatchFormer, network_config

pytestmark = pytest.mark.skipif(not PARITY.is_dir(), reason=f"parity data folder {PARITY} not found (needs shared/ beside the repo)")


@pytest.fixture(scope="module")
def lite_la_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("weights") / "indoor-lite-LA.ckpt"
    torch.save(rule_b_state_dict("matchformer_lite_la"), path)
    return path


@pytest.fixture(scope="module")
def reference():
    return dict(np.load(PARITY / "matchformer_lite_la.ruleB.npz"))


def test_no_weights_says_where_to_get_them():
    with pytest.raises(ValueError) as error:
        load_model(get_conf("matchformer_large_sea")["model"], "cpu")
    message = str(error.value)
    assert "indoor-large-SEA.ckpt" in message and "Google-Drive" in message
    assert "model.weights" in message and "--weights" in message


def test_wrong_variant_lists_keys_and_names_the_fitting_one(lite_la_file):
    with pytest.raises(CheckpointError) as error:
        Matcher({"variant": "large_sea", "weights": str(lite_la_file)})
    message = str(error.value)
    assert "large_sea" in message and "missing keys" in message and "unexpected keys" in message
    assert "block.0.attn.proj.weight" in message  # an SEA-only key, missing from an LA file
    assert "fits matchformer lite_la" in message


def test_misshaped_and_extra_keys_are_reported(tmp_path):
    state = rule_b_state_dict("matchformer_lite_la")
    state["matcher.fine_preprocess.down_proj.weight"] = torch.zeros(128, 256)
    state["matcher.extra.weight"] = torch.zeros(1)
    path = tmp_path / "broken.ckpt"
    torch.save(state, path)
    with pytest.raises(CheckpointError) as error:
        Matcher({"variant": "lite_la", "weights": str(path)})
    message = str(error.value)
    assert "mis-shaped keys (1" in message and "fine_preprocess.down_proj.weight (128, 256) vs (128, 192)" in message
    assert "unexpected keys (1): extra.weight" in message


def test_package_checkpoint_round_trip(tmp_path, lite_la_file, reference):
    official = Matcher({"variant": "lite_la", "weights": str(lite_la_file), "match_threshold": 2e-6})
    path = tmp_path / "finetuned.pt"
    save_checkpoint(path, official.net, "matchformer", "lite_la", config=official.net.config, meta={"note": "test"})
    reloaded = load_model(get_conf("matchformer_lite_la", weights=str(path), match_threshold=2e-6)["model"], "cpu")
    assert reloaded.checkpoint_header["meta"] == {"note": "test"}
    for key, value in official.net.state_dict().items():
        assert torch.equal(value, reloaded.net.state_dict()[key]), key
    with pytest.raises(CheckpointError, match="lite_la, but matchformer large_la was requested"):
        Matcher({"variant": "large_la", "weights": str(path)})


def test_wrapper_swaps_sides_for_equal_sizes(lite_la_file, reference):
    """keypoints0 is the refined side: the network sees the pair in the opposite order."""
    matcher = Matcher({"variant": "lite_la", "weights": str(lite_la_file), "match_threshold": 2e-6})
    image0, image1 = torch.from_numpy(reference["image0"]), torch.from_numpy(reference["image1"])
    out = matcher({"image0": image1, "image1": image0})
    np.testing.assert_allclose(out["keypoints0"].numpy(), reference["mkpts1_f"], atol=1e-3)
    np.testing.assert_allclose(out["keypoints1"].numpy(), reference["mkpts0_f"], atol=1e-3)
    np.testing.assert_allclose(out["scores"].numpy(), reference["mconf"], rtol=1e-3)


def test_wrapper_any_sizes_give_points_inside_each_image(lite_la_file, reference):
    matcher = Matcher({"variant": "lite_la", "weights": str(lite_la_file), "match_threshold": 1e-6})
    camera = torch.from_numpy(reference["image0"])
    image0 = camera[..., :181, :250]                         # not multiples of 8
    image1 = torch.rand(1, 3, 140, 203, generator=torch.Generator().manual_seed(0))  # RGB, smaller
    out = matcher({"image0": image0, "image1": image1})
    assert len(out["scores"]) > 0
    for key, (height, width) in (("keypoints0", (181, 250)), ("keypoints1", (140, 203))):
        points = out[key]
        assert points.shape == (len(out["scores"]), 2)
        assert (points >= -0.5).all() and (points[:, 0] <= width - 0.5).all() and (points[:, 1] <= height - 0.5).all()


def test_network_rejects_unequal_sizes():
    with torch.device("meta"):
        net = MatchFormer(network_config("lite_la"))
    with pytest.raises(ValueError, match="equal image sizes"):
        net({"image0": torch.zeros(1, 1, 64, 64), "image1": torch.zeros(1, 1, 64, 72)})


def test_missing_weights_of_the_package_variant_points_at_its_checkpoints():
    with pytest.raises(ValueError, match="mini_la has no official checkpoint.*'scenes_base'"):
        Matcher({"variant": "mini_la"})


def test_min_long_side_upscales_and_maps_points_back(lite_la_file, reference):
    """min_long_side runs the network on the bilinearly upscaled pair; points come back in the given pixels."""
    small = [torch.nn.functional.interpolate(torch.from_numpy(reference[key]), scale_factor=0.5, mode="area")
             for key in ("image0", "image1")]
    height, width = small[0].shape[2:]
    conf = {"variant": "lite_la", "weights": str(lite_la_file), "match_threshold": 2e-6}
    upscaled = Matcher({**conf, "min_long_side": 2 * width})({"image0": small[0], "image1": small[1]})
    plain = Matcher(conf)({key: torch.nn.functional.interpolate(image, size=(2 * height, 2 * width), mode="bilinear")
                           for key, image in zip(("image0", "image1"), small)})
    assert len(upscaled["scores"]) > 10
    for key in ("keypoints0", "keypoints1"):
        np.testing.assert_allclose(upscaled[key].numpy(), (plain[key].numpy() + 0.5) / 2 - 0.5, atol=1e-4)
    np.testing.assert_allclose(upscaled["scores"].numpy(), plain["scores"].numpy(), rtol=1e-5)


def test_mini_la_half_starts_from_a_mini_la_checkpoint_and_refines_on_a_half_resolution_lattice(tmp_path):
    from scenes_hloc.models.matchformer import build_network
    torch.manual_seed(0)
    parent, _ = build_network("mini_la")
    save_checkpoint(tmp_path / "parent.pt", parent, "matchformer", "mini_la")
    child, _ = build_network("mini_la_half", tmp_path / "parent.pt")
    assert (parent.fine_stride, parent.fine_reach, child.fine_stride, child.fine_reach) == (4, 8, 2, 4)
    loaded = child.state_dict()
    assert all(torch.equal(loaded[k], v) for k, v in parent.state_dict().items())
    parent.eval(), child.eval()
    images = torch.rand(2, 1, 64, 96)
    with torch.no_grad():
        (coarse_parent, fine_parent), (coarse_child, fine_child) = parent.backbone(images), child.backbone(images)
    assert torch.equal(coarse_parent, coarse_child)
    assert fine_parent.shape == (2, 64, 16, 24) and fine_child.shape == (2, 64, 32, 48)
    # the added level is a residual that starts at zero: the parent's fine features, upsampled
    upsampled = torch.nn.functional.interpolate(fine_parent, size=(32, 48), mode="bilinear", align_corners=True)
    torch.testing.assert_close(fine_child, upsampled)
    # matching refuses the parent's weights: the added layers would run untrained
    with pytest.raises(CheckpointError, match="holds matchformer mini_la weights.*Pass a trained mini_la_half"):
        Matcher({"variant": "mini_la_half", "weights": str(tmp_path / "parent.pt")})
    # its own checkpoints load strictly: one that lacks the added layers is refused, naming them
    state = {k: v for k, v in child.state_dict().items() if not k.startswith("backbone.layer0")}
    torch.save({"format": "scenes_hloc", "format_version": 1, "arch": "matchformer", "variant": "mini_la_half",
                "model": state, "config": {}, "meta": {}}, tmp_path / "truncated.pt")
    with pytest.raises(CheckpointError, match=r"missing keys .*backbone\.layer0"):
        build_network("mini_la_half", tmp_path / "truncated.pt")
    with pytest.raises(CheckpointError, match="checkpoint of matchformer mini_la_half, but matchformer mini_la was requested"):
        save_checkpoint(tmp_path / "child.pt", child, "matchformer", "mini_la_half")
        build_network("mini_la", tmp_path / "child.pt")
    # a large (stride-2) backbone's finest level is 1/2 already
    config = network_config("large_la")
    config["backbone"]["fine_stem"] = 32
    with pytest.raises(ValueError, match="fine_stem adds a 1/2 level to a lite"), torch.device("meta"):
        MatchFormer(config)
