"""How the process gets memory for large CPU tensors: optionally, freed blocks are kept for reuse.

glibc's malloc serves a block above its mmap threshold (128 KiB, adapting up to 32 MiB) with a fresh mapping
and unmaps it when freed, and returns a freed heap top above its trim threshold to the kernel. A network
allocates tensors of tens to hundreds of MiB per layer, so every one of them is first touched page by page:
one page fault per 4 KiB. On a 640×480 pair that was a fifth to a third of ASpanFormer's forward and a third
to nearly a half of a MatchFormer training step (the README's speed section has the figures). Raising both
thresholds keeps those blocks in the heap, where the next layer reuses them already mapped.

Opt-in (``SCENES_HLOC_MALLOC=retain``), not the default: a kept block is reused only by a request it can hold,
and torch's aligned allocations of the *same* size do not fit the block freed before them; with small tensors
that outlive each large one between them, the heap then grows without bound (``tests/test_memory.py``).
"""
import ctypes
import os
import platform
import sys

from . import logger

RETAINED_BLOCK_LIMIT = 1 << 30  # blocks up to 1 GiB come from the heap and go back to it
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # mallopt parameters (malloc.h)
POLICY_VARIABLE = "SCENES_HLOC_MALLOC"
POLICIES = ("system", "retain")

_applied = None


def apply_configured_policy():
    """The retained heap (``retain_freed_memory``) when ``SCENES_HLOC_MALLOC=retain``, the C library's own
    policy when it is unset or ``system``; ``load_model`` and the trainer call this. Returns whether the
    retained heap is in force; any other value is a ValueError (a typo must not silently keep the default)."""
    policy = os.environ.get(POLICY_VARIABLE, "system").lower()
    if policy not in POLICIES:
        raise ValueError(f"{POLICY_VARIABLE}='{os.environ[POLICY_VARIABLE]}': expected one of {', '.join(POLICIES)}")
    return policy == "retain" and retain_freed_memory()


def retain_freed_memory():
    """Make glibc keep freed blocks up to ``RETAINED_BLOCK_LIMIT`` for reuse (once per process).

    Returns whether the policy is in force: False off glibc (other C libraries keep their own).
    """
    global _applied
    if _applied is None:
        _applied = _apply()
    return _applied


def is_glibc():
    """Whether this process allocates through glibc's malloc, the one whose thresholds are set here."""
    return sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"


def _apply():
    if not is_glibc():
        logger.warning("%s=retain needs glibc's malloc; keeping this C library's policy", POLICY_VARIABLE)
        return False
    libc = ctypes.CDLL(None)
    applied = bool(libc.mallopt(M_MMAP_THRESHOLD, RETAINED_BLOCK_LIMIT)
                   and libc.mallopt(M_TRIM_THRESHOLD, RETAINED_BLOCK_LIMIT))
    if not applied:
        logger.warning("glibc refused the malloc thresholds; large tensors keep costing page faults")
    return applied
