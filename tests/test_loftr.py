"""LoFTR on the shared heads: parity with kornia.feature.LoFTR built with the same weights, both checkpoint
layouts (official Lightning file with ``matcher.``, kornia's plain state dict), and the hloc wrapper."""
import copy

import pytest
import torch
import torch.nn.functional as F
from kornia.feature import LoFTR as KorniaLoFTR
from kornia.feature.loftr.loftr import default_cfg

from matchformer_fill import rule_b_fill
from scenes_hloc.models import get_conf, load_model
from scenes_hloc.models.checkpoint import CheckpointError
from scenes_hloc.models.loftr import build_network

# a temperature sharper than the released 0.1 and no threshold, so that random weights still make matches
TEMPERATURE = 0.01
# confidences to 1e-4 absolute at the released temperature 0.1 (as for ASpanFormer, matchers.md 9.5); the
# logits here are 0.1 / TEMPERATURE times larger, and so are their float32 rounding differences
CONF_TOLERANCE = 1e-4 * 0.1 / TEMPERATURE


def textured_pair(shape0=(240, 320), shape1=(240, 320)):
    """Two overlapping crops (shifted by whole coarse cells) of one smooth random texture."""
    generator = torch.Generator().manual_seed(0)
    texture = F.avg_pool2d(torch.rand(1, 1, 320, 400, generator=generator), 5, 1, 2)
    texture = (texture - texture.min()) / (texture.max() - texture.min())
    return (texture[:, :, 10:10 + shape0[0], 10:10 + shape0[1]].contiguous(),
            texture[:, :, 34:34 + shape1[0], 42:42 + shape1[1]].contiguous())


def kornia_model(state, original_encoding):
    config = copy.deepcopy(default_cfg)
    config["coarse"]["temp_bug_fix"] = not original_encoding
    config["match_coarse"].update(thr=0.0, dsmax_temperature=TEMPERATURE)
    model = KorniaLoFTR(pretrained=None, config=config)
    model.load_state_dict(state)
    return model.eval()


def run_kornia(model, image0, image1):
    captured = {}
    hooks = [model.loftr_coarse.register_forward_hook(lambda m, i, o: captured.__setitem__("coarse", o)),
             model.coarse_matching.register_forward_hook(lambda m, i, o: captured.__setitem__("data", i[2]))]
    with torch.inference_mode():
        out = model({"image0": image0, "image1": image1})
    for hook in hooks:
        hook.remove()
    return out, captured


@pytest.fixture(scope="module", params=["outdoor", "indoor_new"])
def weights(request, tmp_path_factory):
    """(variant, official-layout checkpoint path, state dict)."""
    network, _ = build_network(request.param)
    state = rule_b_fill(network.state_dict())
    path = tmp_path_factory.mktemp(request.param) / "loftr.ckpt"
    torch.save({"state_dict": {f"matcher.{k}": v for k, v in state.items()}, "epoch": 0}, path)
    return request.param, path, state


@pytest.mark.parametrize("shape1", [(240, 320), (256, 288)], ids=["same-size", "other-size"])
def test_network_equals_kornia(weights, shape1):
    variant, path, state = weights
    ours, _ = build_network(variant, path, match_threshold=0.0, coarse={"dsmax_temperature": TEMPERATURE})
    ours.eval()
    theirs = kornia_model(state, original_encoding=variant != "indoor_new")
    image0, image1 = textured_pair(shape1=shape1)
    with torch.inference_mode():
        data = ours({"image0": image0, "image1": image1})
    reference, captured = run_kornia(theirs, image0, image1)

    for ours_features, their_features in zip((data["feat_c0"], data["feat_c1"]), captured["coarse"]):
        scale = their_features.abs().max()
        assert (ours_features - their_features).abs().max() <= 1e-4 * scale
    torch.testing.assert_close(data["conf_matrix"], captured["data"]["conf_matrix"], rtol=0, atol=CONF_TOLERANCE)
    assert len(data["mkpts0_f"]) == len(reference["keypoints0"]) >= 10
    assert (data["mkpts0_c"] - reference["keypoints0"]).abs().max() <= 1e-3  # coarse (image0 is not refined)
    assert (data["mkpts1_f"] - reference["keypoints1"]).abs().max() <= 1e-3
    torch.testing.assert_close(data["mconf"], reference["confidence"], rtol=0, atol=CONF_TOLERANCE)


def test_kornia_plain_state_dict_loads(weights, tmp_path):
    variant, _, state = weights
    theirs = kornia_model(state, original_encoding=variant != "indoor_new")
    path = tmp_path / "kornia.pth"
    torch.save(theirs.state_dict(), path)
    network, _ = build_network(variant, path)
    for key, value in network.state_dict().items():
        assert torch.equal(value, state[key]), key


def test_wrong_file_is_named(tmp_path):
    path = tmp_path / "other.ckpt"
    torch.save({"state_dict": {"matcher.backbone.conv1.weight": torch.zeros(3)}}, path)
    with pytest.raises(CheckpointError, match="does not match loftr outdoor"):
        build_network("outdoor", path)
    with pytest.raises(ValueError, match="outdoor_ds.ckpt"):
        load_model(get_conf("loftr_outdoor")["model"], "cpu")


def test_wrapper_swaps_and_rescales(weights):
    """The hloc contract: keypoints0 refined, in the original pixels of images that are not multiples of 8."""
    variant, path, _ = weights
    matcher = load_model(get_conf(f"loftr_{variant}", weights=str(path), match_threshold=0.0)["model"], "cpu")
    matcher.net.coarse_matching.config["dsmax_temperature"] = TEMPERATURE
    image0, image1 = textured_pair(shape0=(243, 325), shape1=(243, 325))
    prediction = matcher({"image0": image1, "image1": image0})
    with torch.inference_mode():
        fitted = [F.interpolate(image, size=(240, 320), mode="area") for image in (image0, image1)]
        data = matcher.net({"image0": fitted[0], "image1": fitted[1]})
    scale = torch.tensor([325 / 320, 243 / 240])
    refined = (data["mkpts1_f"] + 0.5) * scale - 0.5
    coarse = (data["mkpts0_c"] + 0.5) * scale - 0.5
    keep = ((refined >= -0.5) & (refined <= torch.tensor([324.5, 242.5]))).all(1)
    assert len(prediction["keypoints0"]) == int(keep.sum()) > 0
    torch.testing.assert_close(prediction["keypoints0"], refined[keep])
    torch.testing.assert_close(prediction["keypoints1"], coarse[keep])
