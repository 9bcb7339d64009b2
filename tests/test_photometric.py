"""Photometric augmentation: per-image draws that keep the geometry and the padding, and a training loop that
augments as a pure function of (seed, step, rank), so resume stays exact."""
import json

import pytest
import torch

from scenes_hloc.config import ConfigError
from scenes_hloc.data import photometric
from scenes_hloc.matching import read_image
from scenes_hloc.models.checkpoint import read_checkpoint
from scenes_hloc.training import trainer

from test_training import _config

ALWAYS = {**photometric.defaults, "probability": 1.0}


def _padded_batch(collection, copies=4):
    """``copies`` times one render [copies, 1, 240, 320], its right 40 columns padding (zero, mask False)."""
    name = sorted((collection / "images").iterdir())[0]
    image = torch.from_numpy(read_image(name, grayscale=True)).float()[None, None] / 255
    mask = torch.ones(copies, *image.shape[2:], dtype=torch.bool)
    mask[:, :, -40:] = False
    images = image.expand(copies, -1, -1, -1) * mask[:, None]
    return images.contiguous(), mask


def _correlation(a, b):
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / (a.norm() * b.norm()))


def test_draws_differ_per_image_keep_the_structure_and_the_padding(indoor_320):
    images, mask = _padded_batch(indoor_320)
    out = photometric.photometric(images, mask, ALWAYS, torch.Generator().manual_seed(3))
    again = photometric.photometric(images, mask, ALWAYS, torch.Generator().manual_seed(3))
    assert torch.equal(out, again)  # the generator alone decides
    assert out.min() >= 0 and out.max() <= 1
    assert not out[~mask[:, None]].any()  # padding stays zero
    for b in range(len(out)):
        assert not torch.allclose(out[b], images[b], atol=1e-3)
        for c in range(b):
            assert not torch.allclose(out[b], out[c], atol=1e-3), (b, c)  # each image its own draw
        # the geometry is kept: the augmented image's gradients (left of the padding) line up with the
        # original's, not with a 2 px shift of them
        grad, grad_out = (x[b, 0, :, 1:280] - x[b, 0, :, :279] for x in (images, out))
        aligned = _correlation(grad_out[:, 2:], grad[:, 2:])
        shifted = _correlation(grad_out[:, 2:], grad[:, :-2])
        assert aligned > 0.5 and aligned > shifted + 0.3, (b, aligned, shifted)
    off = photometric.photometric(images, mask, {**ALWAYS, "probability": 0.0}, torch.Generator().manual_seed(3))
    assert torch.equal(off, images)


def _augmented(indoor_320, output, steps, **augment):
    return _config(indoor_320, output, steps=steps, data={"augment": {"probability": 1.0, **augment}})


def test_augmented_training_resumes_exactly_and_changes_the_run(indoor_320, tmp_path):
    straight = trainer.main(_augmented(indoor_320, tmp_path / "straight", 4))
    interrupted = tmp_path / "interrupted"
    trainer.main(_augmented(indoor_320, interrupted, 2))
    resumed = trainer.main(_augmented(indoor_320, interrupted, 4), resume=True)
    plain = trainer.main(_config(indoor_320, tmp_path / "plain", steps=4))
    state_straight, state_resumed, state_plain = (read_checkpoint(p)[0] for p in (straight, resumed, plain))
    assert all(torch.equal(value, state_resumed[key]) for key, value in state_straight.items())
    assert any(not torch.equal(value, state_plain[key]) for key, value in state_straight.items())


def test_resume_accepts_an_option_added_since_at_its_default_only(indoor_320, tmp_path):
    output = tmp_path / "run"
    trainer.main(_config(indoor_320, output, steps=2))
    recorded = output / "config.json"
    conf = json.loads(recorded.read_text())
    del conf["data"]["augment"]  # a run started before the option existed
    recorded.write_text(json.dumps(conf))
    with pytest.raises(ConfigError, match=r"data\.augment: '<absent>' -> \{'probability': 1\.0"):
        trainer.main(_augmented(indoor_320, output, 4), resume=True)
    trainer.main(_config(indoor_320, output, steps=4), resume=True)
    assert json.loads(recorded.read_text())["optim"]["steps"] == 4


@pytest.mark.parametrize("key, value", [("probability", 1.5), ("noise", -0.1)])
def test_bad_augmentation_values_are_refused_with_their_key(key, value):
    conf = {"data": {"train": [{"collection": "unused"}], "augment": {key: value}}}
    with pytest.raises(ConfigError, match=rf"'data\.augment\.{key}' must be"):
        trainer.load_config(conf)
