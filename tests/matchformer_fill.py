"""Deterministic weights for the parity tests (MatchFormer, ASpanFormer, LoFTR): fill rule B of
shared/reference/matchers.md (splitmix64), and what the parity tests share."""
import json
from pathlib import Path

import numpy as np
import torch

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
PARITY = SHARED / "parity"

MASK64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def splitmix_uniform(k, count):
    """r in [-1, 1) for flat indices n = 0..count-1 of sorted key number k (float64)."""
    with np.errstate(over="ignore"):
        z = (np.uint64(k) << np.uint64(32)) + np.arange(count, dtype=np.uint64)
        z = z + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return 2.0 * ((z >> np.uint64(11)).astype(np.float64) / 2.0 ** 53) - 1.0


def rule_b_base(k, shape):
    count = int(np.prod(shape)) if shape else 1
    r = splitmix_uniform(k, count)
    if len(shape) >= 2:
        return r * np.sqrt(3.0 / (count / shape[0]))
    return 0.02 * r


def manifest(name):
    return json.loads((PARITY / f"{name}.manifest.json").read_text())


def rule_b_state_dict(name):
    """{checkpoint key (with ``matcher.``): tensor} for manifest ``name``, in manifest order."""
    entries = manifest(name)
    rank = {key: k for k, key in enumerate(sorted(entry[0] for entry in entries))}
    state = {}
    for key, shape, dtype, fill_class in entries:
        if fill_class == "zero_int":
            state[key] = torch.zeros(shape, dtype=getattr(torch, dtype))
            continue
        base = rule_b_base(rank[key], shape)
        if fill_class == "sin":
            values = base
        elif fill_class == "norm_weight":
            values = 1.0 + 0.1 * base
        elif fill_class == "running_var":
            values = 1.0 + np.abs(base)
        elif fill_class == "keep_init":
            values = np.float64(initial_value(key))
        elif fill_class == "keep_constant":
            values = constant_value(key)
        else:
            raise ValueError(f"unknown fill class {fill_class} of {key}")
        state[key] = torch.from_numpy(np.asarray(values, dtype=np.float32).reshape(shape))
    return state


def rule_b_fill(state):
    """Rule B's values for every key of a state dict that has no manifest (LoFTR: the keys of our network, which
    equal kornia's): keys ranked in sorted order, integer buffers zero, running variances 1 + |r|, 1-D weights
    (BatchNorm and LayerNorm scales) 1 + 0.1 r."""
    rank = {key: k for k, key in enumerate(sorted(state))}
    filled = {}
    for key, value in state.items():
        if not value.is_floating_point():
            filled[key] = torch.zeros_like(value)
            continue
        base = rule_b_base(rank[key], list(value.shape))
        if key.endswith("running_var"):
            base = 1.0 + np.abs(base)
        elif value.dim() == 1 and key.endswith("weight"):
            base = 1.0 + 0.1 * base
        filled[key] = torch.from_numpy(np.asarray(base, dtype=np.float32).reshape(value.shape))
    return filled


INITIAL_VALUES = {"coarse_matching.temperature": 10.0, "attention.temp": 1.0}


def initial_value(key):
    """ASpanFormer's learnable scalars keep their initial values."""
    for suffix, value in INITIAL_VALUES.items():
        if key.endswith(suffix):
            return value
    raise ValueError(f"no initial value known for {key}")


def constant_value(key):
    """ASpanFormer's ``sample_offset``: the 8 x 8 grid (a - 3.5, b - 3.5) for row n = 8a + b."""
    if not key.endswith("sample_offset"):
        raise ValueError(f"no constant known for {key}")
    steps = np.arange(8) - 3.5
    return np.stack(np.meshgrid(steps, steps, indexing="ij"), -1).reshape(64, 2)


def checksum(state, name=None):
    """float64 sum of ``state``; with a manifest ``name``, only of the rule-derived tensors (as stored in
    fill_checksums.json: initial values and constants are left out)."""
    derived = {entry[0] for entry in manifest(name) if not entry[3].startswith("keep_")} if name else state
    return float(sum(v.double().sum() for k, v in state.items() if k in derived))


def expected_checksum(name):
    return json.loads((PARITY / "fill_checksums.json").read_text())[name]["B"]


def forced_pairs(ref, data):
    """The data dict of the stored forced coarse pairs (image0 cell i_ids <-> image1 cell j_ids) for the fine stage."""
    i_ids, j_ids = torch.from_numpy(ref["forced_i_ids"]), torch.from_numpy(ref["forced_j_ids"])
    width = int(ref["hw0_c"][1])
    scale = data["hw0_i"][0] / data["hw0_c"][0]
    forced = {key: data[key] for key in ("hw0_i", "hw1_i", "hw0_c", "hw1_c", "hw0_f", "hw1_f")}
    forced.update(
        b_ids=torch.zeros_like(i_ids), i_ids=i_ids, j_ids=j_ids,
        mkpts0_c=torch.stack([i_ids % width, i_ids // width], 1) * scale,
        mkpts1_c=torch.stack([j_ids % width, j_ids // width], 1) * scale,
        mconf=data["conf_matrix"][0, i_ids, j_ids])
    return forced


def assert_close(actual, reference, atol, what):
    """Max-abs comparison of an output with its stored reference, naming the output on failure."""
    actual = np.asarray(actual, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.float64)
    assert actual.shape == reference.shape, f"{what}: shape {actual.shape} vs {reference.shape}"
    error = np.abs(actual - reference).max() if actual.size else 0.0
    assert error <= atol, f"{what}: max |diff| {error:.3g} > {atol:.3g}"
