"""Deterministic weights for parity tests: fill rule B of shared/reference/matchers.md (splitmix64)."""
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
        else:
            raise ValueError(f"fill class {fill_class} of {key} is not used by MatchFormer")
        state[key] = torch.from_numpy(values.astype(np.float32).reshape(shape))
    return state


def checksum(state):
    return float(sum(v.double().sum() for v in state.values()))


def expected_checksum(name):
    return json.loads((PARITY / "fill_checksums.json").read_text())[name]["B"]
