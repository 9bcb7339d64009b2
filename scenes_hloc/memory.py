"""How the process gets memory for large CPU tensors: freed blocks are kept for reuse, not handed back.

glibc's malloc serves a block above its mmap threshold (128 KiB, adapting up to 32 MiB) with a fresh mapping
and unmaps it when freed, and returns a freed heap top above its trim threshold to the kernel. A network
allocates tensors of tens to hundreds of MiB per layer, so every one of them is first touched page by page:
one page fault per 4 KiB. On a 640×480 pair that was a fifth to a third of ASpanFormer's forward and a third
to nearly a half of a MatchFormer training step (``benchmarks/``; the README's speed section has the figures).
Raising both thresholds keeps those blocks in the heap, where the next layer reuses them already mapped.

The price: the process keeps its peak heap (measured +11 % peak RSS on a 640×480 training step). Set
``SCENES_HLOC_MALLOC=system`` to keep the C library's own policy; glibc's ``MALLOC_MMAP_THRESHOLD_`` /
``MALLOC_TRIM_THRESHOLD_`` or ``GLIBC_TUNABLES`` in the environment are left to rule too.
"""
import ctypes
import os
import platform
import sys

from . import logger

RETAINED_BLOCK_LIMIT = 1 << 30  # blocks up to 1 GiB come from the heap and go back to it
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # mallopt parameters (malloc.h)
OPT_OUT = "SCENES_HLOC_MALLOC"
USER_SETTINGS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "GLIBC_TUNABLES")

_applied = None


def retain_freed_memory():
    """Make glibc keep freed blocks up to ``RETAINED_BLOCK_LIMIT`` for reuse (once per process).

    Returns whether the policy is in force: False off glibc (other C libraries keep their own), with
    ``SCENES_HLOC_MALLOC=system``, or when the environment already sets glibc's malloc thresholds.
    """
    global _applied
    if _applied is None:
        _applied = _apply()
    return _applied


def _apply():
    if os.environ.get(OPT_OUT, "").lower() == "system" or any(name in os.environ for name in USER_SETTINGS):
        return False
    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL(None)
    applied = bool(libc.mallopt(M_MMAP_THRESHOLD, RETAINED_BLOCK_LIMIT)
                   and libc.mallopt(M_TRIM_THRESHOLD, RETAINED_BLOCK_LIMIT))
    if not applied:
        logger.warning("glibc refused the malloc thresholds; large tensors keep costing page faults")
    return applied
