"""The process keeps freed memory for reuse: a large tensor allocated again is not faulted in page by page."""
import os
import platform
import subprocess
import sys

import pytest

# a fresh process per case (the policy is process-wide): minor page faults of allocating and filling a
# 64 MiB tensor after one of the same size was freed
FAULTS_SCRIPT = """
import resource, sys, torch
from scenes_hloc.memory import retain_freed_memory
applied = retain_freed_memory() if sys.argv[1] == "retain" else None
torch.empty(16 << 20).fill_(1.0)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
torch.empty(16 << 20).fill_(1.0)
print(applied, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""
PAGES = (64 << 20) // 4096

needs_glibc = pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
                                 reason="the policy is glibc's malloc thresholds")


def faults(mode, **env):
    environment = {k: v for k, v in os.environ.items() if not k.startswith(("MALLOC_", "GLIBC_TUNABLES"))}
    environment.pop("SCENES_HLOC_MALLOC", None)
    result = subprocess.run([sys.executable, "-c", FAULTS_SCRIPT, mode], capture_output=True, text=True, check=True,
                            env={**environment, **env})
    applied, count = result.stdout.split()
    return applied, int(count)


@needs_glibc
def test_a_freed_large_block_is_reused_without_page_faults():
    assert faults("default")[1] > PAGES // 2  # the C library's own policy: a fresh mapping, faulted in
    applied, count = faults("retain")
    assert applied == "True" and count < PAGES // 20


@needs_glibc
@pytest.mark.parametrize("env", [{"SCENES_HLOC_MALLOC": "system"}, {"MALLOC_TRIM_THRESHOLD_": "131072"}])
def test_the_opt_out_and_the_users_own_malloc_settings_keep_the_system_policy(env):
    applied, count = faults("retain", **env)
    assert applied == "False" and count > PAGES // 2


def test_loading_a_matcher_applies_the_policy(monkeypatch):
    from scenes_hloc import memory
    from scenes_hloc.models import load_model

    calls = []
    monkeypatch.setattr(memory, "_applied", None)
    monkeypatch.setattr(memory, "_apply", lambda: calls.append(1) or True)
    load_model({"name": "sift"})
    load_model({"name": "sift"})
    assert calls == [1]  # once per process
