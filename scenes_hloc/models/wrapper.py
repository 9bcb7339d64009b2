"""What the hloc-contract wrappers of the detector-free networks share: conf checks and precision modes."""
import contextlib

import torch

PRECISIONS = ("fp32", "bf16")  # exact (the official math) / fast (bfloat16 autocast)


def check_conf(conf, family, variants, missing_weights_message):
    """Raise a clear error for an unknown precision or variant, or missing weights."""
    if conf["precision"] not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got '{conf['precision']}'")
    if conf["variant"] not in variants:
        raise KeyError(f"Unknown {family} variant '{conf['variant']}'; available: {', '.join(variants)}")
    if not conf["weights"]:
        raise ValueError(missing_weights_message(conf["variant"]))


def precision_context(precision, device):
    """bf16 autocast in fast mode, nothing in exact mode."""
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()
