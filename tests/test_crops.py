"""Training windows (``data.crops``): the geometry follows each window, anchored windows show the same part of the
scene, and the trainer cuts them per (seed, step, rank)."""
import json
import math

import pytest
import torch

from scenes_hloc.config import ConfigError
from scenes_hloc.data import crops
from scenes_hloc.geometry import epipolar_line_distance, fundamental_from_pose
from scenes_hloc.pipelines import adapt
from scenes_hloc.training import trainer

from test_training import _config, _log

WIDTH, HEIGHT, MATCHES = 320, 240, 64


def _two_view_batch():
    """Two items of 320x240 views of one random scene: item 0 with its true matches as a teacher's (valid), item 1
    with none and the right 120 / bottom 40 pixels of both images padding. Images and depth hold x + 1000 y, so
    a window's offset can be read off its first pixel."""
    generator = torch.Generator().manual_seed(0)
    K = torch.tensor([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]], dtype=torch.float64)
    angle = math.radians(8)
    R = torch.tensor([[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]],
                     dtype=torch.float64)
    t = torch.tensor([-0.4, 0.05, 0.02], dtype=torch.float64)
    points = torch.rand(MATCHES, 3, generator=generator, dtype=torch.float64) * torch.tensor([2.0, 1.5, 2]) \
        - torch.tensor([1.0, 0.75, -3])
    image0 = (K @ points.T).T
    image1 = (K @ (R @ points.T + t[:, None])).T
    kpts0, kpts1 = image0[:, :2] / image0[:, 2:], image1[:, :2] / image1[:, 2:]
    F = fundamental_from_pose(K, K, R, t)
    F = F / F.norm()
    ys, xs = torch.meshgrid(torch.arange(HEIGHT), torch.arange(WIDTH), indexing="ij")
    pattern = (xs + 1000 * ys).double()
    masks = torch.ones(2, HEIGHT, WIDTH, dtype=torch.bool)
    masks[1, :, 200:] = masks[1, 200:, :] = False
    valid = torch.zeros(2, MATCHES, dtype=torch.bool)
    valid[0] = True
    return {"image0": pattern.expand(2, 1, -1, -1).clone(), "image1": pattern.expand(2, 1, -1, -1).clone(),
            "mask0": masks.clone(), "mask1": masks.clone(),
            "depth0": pattern.expand(2, -1, -1).clone(), "depth1": pattern.expand(2, -1, -1).clone(),
            "F": F.expand(2, 3, 3).clone(), "F_directions": F.expand(2, 7, 3, 3).clone(),
            "K0": K.expand(2, 3, 3).clone(), "K1": K.expand(2, 3, 3).clone(),
            "matches0": kpts0.expand(2, -1, -1).clone(), "matches1": kpts1.expand(2, -1, -1).clone(),
            "matches_valid": valid}


def _offset(window):
    """(x, y) of a window's first pixel in its image (the pattern's value)."""
    value = int(window[..., 0, 0])
    return value % 1000, value // 1000


def test_windows_carry_the_geometry_and_anchored_ones_share_the_scene():
    batch = _two_view_batch()
    out = crops.crop_batch(batch, (128, 96), torch.Generator().manual_seed(5))
    assert out["image0"].shape == (2, 1, 96, 128) and out["depth1"].shape == (2, 96, 128)
    for b in range(2):
        for side in (0, 1):
            ox, oy = _offset(out[f"image{side}"][b])
            # the window is a slice of its image, the depth cut with it, the principal point moved by its offset
            assert torch.equal(out[f"image{side}"][b, 0], batch[f"image{side}"][b, 0, oy:oy + 96, ox:ox + 128])
            assert _offset(out[f"depth{side}"][b]) == (ox, oy)
            assert out[f"K{side}"][b, :2, 2].tolist() == [160 - ox, 120 - oy]
            assert torch.allclose(out[f"matches{side}"][b], batch[f"matches{side}"][b] - torch.tensor([ox, oy]))
    # the matches kept lie in both windows, and F of the windows holds for them (sub-micropixel)
    kept = out["matches_valid"][0]
    assert 0 < kept.sum() < MATCHES  # the anchor at least; a window of a sixth of the image does not hold them all
    for side, size in ((0, 128), (1, 96)):
        inside = out["matches0"][0, kept][:, side], out["matches1"][0, kept][:, side]
        assert all(float(x.min()) > -0.5 and float(x.max()) < size - 0.5 for x in inside)
    errors = epipolar_line_distance(out["matches0"][0], out["matches1"][0], out["F"][0])
    assert float(errors.abs().max()) < 1e-6 and abs(float(out["F"][0].norm()) - 1) < 1e-12
    assert torch.allclose(out["F_directions"][0], out["F"][0].expand(7, 3, 3))  # directions follow F's scale
    # without matches: one relative place in both images, inside the valid region (200 x 200 of the padded item)
    assert _offset(out["image0"][1]) == _offset(out["image1"][1])
    ox, oy = _offset(out["image0"][1])
    assert ox <= 200 - 128 and oy <= 200 - 96 and bool(out["mask0"][1].all())
    assert not out["matches_valid"][1].any()


def test_the_generator_alone_decides_and_too_large_windows_are_refused():
    batch = _two_view_batch()
    first, again, other = (crops.crop_batch(batch, (64, 64), torch.Generator().manual_seed(seed))
                           for seed in (1, 1, 2))
    assert all(torch.equal(first[k], again[k]) for k in crops.IMAGE_KEYS)
    assert any(not torch.equal(first[k], other[k]) for k in ("image0", "image1"))
    with pytest.raises(ValueError, match=r"windows of 352x96 do not fit inputs of 320x240"):
        crops.crop_batch(batch, (352, 96), torch.Generator())


def test_a_run_on_windows_trains_on_them_and_refuses_windows_larger_than_its_inputs(indoor_320, tmp_path):
    output = tmp_path / "windows"
    trainer.main(_config(indoor_320, output, steps=2, data={"crop": [96, 64]}))
    records = [r for r in _log(output) if r["kind"] == "train"]
    assert [r["step"] for r in records] == [1, 2] and all(math.isfinite(r["loss"]) for r in records)
    assert json.loads((output / "config.json").read_text())["data"]["crop"] == [96, 64]
    with pytest.raises(ConfigError, match=r"'data\.crop' \[192, 64\] is larger than the inputs \(160x128\)"):
        trainer.load_config(_config(indoor_320, tmp_path / "large", data={"crop": [192, 64]}))
    with pytest.raises(ConfigError, match=r"'data\.crop' must be null or \[width, height\], got 96"):
        trainer.load_config(_config(indoor_320, tmp_path / "square", data={"crop": 96}))
    with pytest.raises(ConfigError, match=r"'train\.crop' must be .*got 32"):
        adapt.check(adapt.config_io.merge(adapt.confs["default"], {"train": {"crop": 32}}, "test"))
    with pytest.raises(ConfigError, match=r"data input size 100x64 does not fit"):
        trainer.main(_config(indoor_320, tmp_path / "odd", data={"crop": [100, 64]}))
