"""The memory policies (``SCENES_HLOC_MALLOC``), each measured in a fresh process by counting page faults:
huge pages by default, the retained heap opt-in, and why it is not the default."""
import os
import subprocess
import sys

import pytest

from scenes_hloc import memory

# run in a fresh process (a policy is process-wide and torch reads its switch once); prints the policy in
# force, then a measurement
SCRIPT = """
import ctypes, resource, sys
if sys.argv[1] == "late":  # torch allocates before the package is imported
    import torch
    torch.empty(4 << 20)
from scenes_hloc.memory import apply_configured_policy
import torch
IN_FORCE = apply_configured_policy()  # as load_model and the trainer do
faults = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_minflt
if sys.argv[1] in ("fresh", "late"):  # minor page faults of a fresh 32 MiB tensor
    before = faults()
    torch.empty(8 << 20).fill_(1.0)
    print(IN_FORCE, faults() - before)
elif sys.argv[1] == "reuse":  # minor page faults of a 32 MiB tensor allocated after a 64 MiB one was freed
    torch.empty(16 << 20).fill_(1.0)
    before = faults()
    torch.empty(8 << 20).fill_(1.0)
    print(IN_FORCE, faults() - before)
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
    print(IN_FORCE, libc.mallinfo2().arena >> 20)
"""
PAGES = (32 << 20) // 4096
HUGE_PAGES = memory.huge_pages_available()

pytestmark = pytest.mark.skipif(not memory.is_glibc(), reason="measured through glibc's malloc and Linux's /proc")


def run(measure, policy=None, **environment):
    environment = {**{k: v for k, v in os.environ.items() if k not in ("SCENES_HLOC_MALLOC", "THP_MEM_ALLOC_ENABLE")},
                   **environment}
    if policy is not None:
        environment["SCENES_HLOC_MALLOC"] = policy
    result = subprocess.run([sys.executable, "-c", SCRIPT, measure], capture_output=True, text=True, check=True,
                            env=environment)
    in_force, value = result.stdout.split()
    return in_force, int(value), result.stderr


@pytest.mark.skipif(not HUGE_PAGES, reason="the kernel has transparent huge pages off")
def test_by_default_large_tensors_get_huge_pages_and_the_heap_does_not_grow():
    in_force, faults, _ = run("fresh")
    assert in_force == "hugepages" and faults < PAGES // 8  # 4 KiB pages only where the mapping is not 2 MiB aligned
    assert run("growth")[1] < 1024  # freed blocks are unmapped


def test_the_system_policy_faults_in_every_page():
    in_force, faults, _ = run("fresh", "system")
    assert in_force == "system" and faults > PAGES // 2


@pytest.mark.skipif(not HUGE_PAGES, reason="the kernel has transparent huge pages off")
def test_huge_pages_need_the_package_imported_before_torch_allocates_and_say_so():
    in_force, faults, stderr = run("late")
    assert in_force == "system" and faults > PAGES // 2
    assert "THP_MEM_ALLOC_ENABLE" in stderr and "import scenes_hloc first" in stderr


def test_the_users_own_huge_page_switch_is_left_as_it_is():
    in_force, faults, stderr = run("fresh", THP_MEM_ALLOC_ENABLE="0")
    assert in_force == "system" and faults > PAGES // 2 and "WARNING" not in stderr


def test_the_retained_heap_reuses_a_freed_block_without_page_faults():
    assert run("reuse", "system")[1] > PAGES // 2  # a fresh mapping, faulted in
    in_force, faults, _ = run("reuse", "retain")
    assert in_force == "retain" and faults < PAGES // 20


def test_why_the_retained_heap_is_opt_in_it_grows_when_same_size_blocks_cannot_reuse_their_predecessors():
    assert run("growth", "system")[1] < 1024
    in_force, heap_mib, _ = run("growth", "retain")
    assert in_force == "retain" and heap_mib > 2048  # 40 x 64 MiB kept and not reused


def test_loading_a_matcher_applies_the_configured_policy_once(monkeypatch):
    from scenes_hloc.models import load_model

    calls = []
    monkeypatch.setenv("SCENES_HLOC_MALLOC", "retain")
    monkeypatch.setattr(memory, "retain_freed_memory", lambda: calls.append(1) or True)
    memory.apply_configured_policy.cache_clear()
    try:
        load_model({"name": "sift"})
        load_model({"name": "sift"})
        assert calls == [1] and memory.apply_configured_policy() == "retain"
    finally:
        memory.apply_configured_policy.cache_clear()  # this process's policy was never applied for real


def test_an_unknown_policy_is_refused_naming_the_variable_and_the_choices(monkeypatch):
    monkeypatch.setenv("SCENES_HLOC_MALLOC", "retian")
    with pytest.raises(ValueError, match=r"SCENES_HLOC_MALLOC='retian': expected one of hugepages, retain, system"):
        memory.configured_policy()
    monkeypatch.setenv("SCENES_HLOC_MALLOC", "")
    assert memory.configured_policy() == "hugepages"
