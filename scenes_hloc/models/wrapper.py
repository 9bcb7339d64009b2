"""What the hloc-contract wrappers of the detector-free networks share: conf checks and precision modes."""
import contextlib
import functools

import torch

from .. import logger

PRECISIONS = ("fp32", "bf16")  # exact (the official math) / fast (bfloat16 autocast)


def check_conf(conf, family, variants, missing_weights_message):
    """Raise a clear error for an unknown precision or variant, or missing weights."""
    if conf["precision"] not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got '{conf['precision']}'")
    if conf["variant"] not in variants:
        raise KeyError(f"Unknown {family} variant '{conf['variant']}'; available: {', '.join(variants)}")
    if not conf["weights"]:
        raise ValueError(missing_weights_message(conf["variant"]))


@functools.lru_cache(maxsize=None)
def bf16_is_native(device_type):
    """Whether bfloat16 runs natively on this device type: CUDA with bf16 support, or a CPU with AVX-512.

    Elsewhere (an AVX2 CPU) PyTorch emulates bf16 matmuls about 100x slower than fp32, and oneDNN has no
    bf16 convolution at all (autocast fails at the first large one); there the fast mode runs in fp32.
    """
    if device_type == "cuda":
        native = torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    else:
        native = device_type == "cpu" and torch.backends.cpu.get_cpu_capability().startswith("AVX512")
    if not native:
        logger.warning("bf16 is not native on this %s (CPU capability %s): the bf16 modes run in fp32",
                       device_type, torch.backends.cpu.get_cpu_capability())
    return native


def autocast(precision, device):
    """bf16 autocast for 'bf16' where bf16 is native (``bf16_is_native``), nothing otherwise (exact fp32)."""
    device = torch.device(device)
    enabled = precision == "bf16" and bf16_is_native(device.type)
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=enabled)


def precision_context(precision, device):
    """bf16 autocast in fast mode (where native), nothing in exact mode."""
    if precision == "bf16":
        return autocast(precision, device)
    return contextlib.nullcontext()
