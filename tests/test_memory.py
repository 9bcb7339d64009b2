"""The retained heap (``SCENES_HLOC_MALLOC=retain``): a freed large block is reused without page faults, and
why it is not the default."""
import os
import subprocess
import sys

import pytest

from scenes_hloc import memory

# run in a fresh process (the policy is process-wide); prints whether it is in force, then a measurement
SCRIPT = """
import ctypes, resource, sys, torch
from scenes_hloc.memory import apply_configured_policy
applied = apply_configured_policy()
faults = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_minflt
if sys.argv[1] == "reuse":  # minor page faults of a 32 MiB tensor allocated after a 64 MiB one was freed
    torch.empty(16 << 20).fill_(1.0)
    before = faults()
    torch.empty(8 << 20).fill_(1.0)
    print(applied, faults() - before)
else:  # heap MiB after 40 rounds of a 64 MiB tensor freed while a small one outlives it
    class MallInfo2(ctypes.Structure):
        _fields_ = [(name, ctypes.c_size_t) for name in "arena ordblks smblks hblks hblkhd usmblks fsmblks "
                    "uordblks fordblks keepcost".split()]
    libc = ctypes.CDLL(None)
    libc.mallinfo2.restype = MallInfo2
    kept = []
    for _ in range(40):
        torch.empty(16 << 20).fill_(1.0)
        kept.append(torch.ones(3))
    print(applied, libc.mallinfo2().arena >> 20)
"""
PAGES = (32 << 20) // 4096

pytestmark = pytest.mark.skipif(not memory.is_glibc(), reason="the retained heap is glibc's malloc thresholds")


def run(measure, policy=None):
    environment = {k: v for k, v in os.environ.items() if k != "SCENES_HLOC_MALLOC"}
    if policy is not None:
        environment["SCENES_HLOC_MALLOC"] = policy
    result = subprocess.run([sys.executable, "-c", SCRIPT, measure], capture_output=True, text=True, check=True,
                            env=environment)
    applied, value = result.stdout.split()
    return applied, int(value)


def test_the_retained_heap_reuses_a_freed_block_without_page_faults():
    applied, faults = run("reuse")
    assert applied == "False" and faults > PAGES // 2  # the default: a fresh mapping, faulted in
    applied, faults = run("reuse", "retain")
    assert applied == "True" and faults < PAGES // 20


def test_why_it_is_opt_in_the_heap_grows_when_same_size_blocks_cannot_reuse_their_predecessors():
    assert run("growth")[1] < 1024  # the default: freed blocks are unmapped
    applied, heap_mib = run("growth", "retain")
    assert applied == "True" and heap_mib > 2048  # 40 x 64 MiB kept and not reused


def test_loading_a_matcher_applies_the_configured_policy_once(monkeypatch):
    from scenes_hloc.models import load_model

    calls = []
    monkeypatch.setattr(memory, "_applied", None)
    monkeypatch.setattr(memory, "_apply", lambda: calls.append(1) or True)
    load_model({"name": "sift"})
    assert calls == []  # not asked for
    monkeypatch.setenv("SCENES_HLOC_MALLOC", "retain")
    load_model({"name": "sift"})
    load_model({"name": "sift"})
    assert calls == [1]


def test_an_unknown_policy_is_refused_naming_the_variable_and_the_choices(monkeypatch):
    monkeypatch.setenv("SCENES_HLOC_MALLOC", "retian")
    with pytest.raises(ValueError, match=r"SCENES_HLOC_MALLOC='retian': expected one of system, retain"):
        memory.apply_configured_policy()
    monkeypatch.setenv("SCENES_HLOC_MALLOC", "system")
    assert memory.apply_configured_policy() is False
