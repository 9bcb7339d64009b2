"""Photometric augmentation of training inputs: gamma, contrast, brightness, blur and noise.

Drawn per image, so the two images of a pair differ as two exposures of one scene do; the geometry, and with
it every supervision (depth, F, a teacher's matches), is unchanged. Unlike ``sensor.py`` (a renderer's camera
model, applied once to a linear render), this acts on the network's batched inputs at every step, on any
collection. Each effect is applied to an image with probability ``probability``; 0 turns augmentation off.
"""
import math

import kornia
import numpy as np
import torch

defaults = {
    "probability": 0.0,  # per image and effect; 0: no augmentation
    "gamma": 0.4,  # exponent in [1 / (1 + g), 1 + g], log-uniform
    "contrast": 0.3,  # factor in [1 - c, 1 + c] about the image's mean
    "brightness": 0.15,  # offset in [-b, b] (images in [0, 1])
    "blur_sigma": 1.2,  # Gaussian blur, sigma uniform in [0.3, blur_sigma] px (defocus, a softer lens)
    "noise": 0.03,  # Gaussian noise, standard deviation uniform in [0, noise]
}
PHOTOMETRIC_STREAM = 1  # keeps these draws apart from the batch sampler's, seeded by (seed, step, rank)


def photometric(images, masks, conf, generator):
    """Augmented copies of ``images`` [B, C, H, W] in [0, 1] (zero where ``masks`` [B, H, W] is False, the
    padding, which stays zero), each effect drawn per image with ``generator`` (a CPU torch.Generator, so that
    the draws are the same on any device)."""
    batch = images.shape[0]

    def draw():  # one number per image, [B, 1, 1, 1] to broadcast over its pixels
        return torch.rand(batch, generator=generator).to(images.device)[:, None, None, None]

    def chosen():
        return draw() < conf["probability"]

    valid = masks[:, None].to(images.dtype)
    exponent = ((2 * draw() - 1) * math.log1p(conf["gamma"])).exp()
    out = torch.where(chosen(), images.clamp_min(1e-6) ** exponent, images)
    mean = (out * valid).sum((1, 2, 3), keepdim=True) / (valid.sum((1, 2, 3), keepdim=True) * out.shape[1]).clamp_min(1)
    factor = 1 + (2 * draw() - 1) * conf["contrast"]
    out = torch.where(chosen(), mean + (out - mean) * factor, out)
    offset = (2 * draw() - 1) * conf["brightness"]
    out = torch.where(chosen(), out + offset, out)
    sigma = 0.3 + draw().flatten() * max(conf["blur_sigma"] - 0.3, 0.0)
    blurred = chosen().flatten()
    if conf["blur_sigma"] > 0 and bool(blurred.any()):
        radius = math.ceil(3 * conf["blur_sigma"])
        soft = kornia.filters.gaussian_blur2d(out[blurred], 2 * radius + 1, sigma[blurred, None].expand(-1, 2))
        out = out.clone()
        out[blurred] = soft
    noise_std = draw() * conf["noise"]
    noise = torch.randn(images.shape, generator=generator).to(images.device)
    out = torch.where(chosen(), out + noise * noise_std, out)
    return out.clamp(0, 1) * valid


def batch_generator(seed, step, rank, stream=PHOTOMETRIC_STREAM):
    """The generator of one training step's draws: a pure function of (seed, step, rank), as the batches are, so
    a resumed run augments exactly as an uninterrupted one; ``stream`` keeps the draws of one kind (augmentation,
    ``crops``' windows) apart from the others."""
    seeds = np.random.default_rng((seed, step, rank, stream))
    return torch.Generator().manual_seed(int(seeds.integers(2 ** 63)))
