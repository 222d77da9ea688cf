"""training.heap: freed memory is kept for reuse (fewer page faults), in a child process each.

The setting is process-wide and permanent, so each case runs in its own interpreter and the test process
keeps glibc's defaults.
"""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

from training.heap import retain_freed_memory

_CHILD = """
import resource, sys
import numpy as np
from training.heap import retain_freed_memory
applied = retain_freed_memory() if sys.argv[1] == "retain" else None
def faults(): return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
a = np.empty(64 << 20, np.uint8); a.fill(1); del a
f0 = faults()
for _ in range(3):
    a = np.empty(64 << 20, np.uint8); a.fill(1); del a
print(applied, faults() - f0)
"""

glibc_only = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="a glibc malloc setting"
)


def _faults_of_three_64_mib_buffers(mode: str) -> tuple[str, int]:
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, mode], check=True, capture_output=True, text=True, timeout=60
    ).stdout.split()
    return out[0], int(out[1])


@glibc_only
def test_a_freed_large_buffer_is_reused_without_new_page_faults() -> None:
    applied, retained = _faults_of_three_64_mib_buffers("retain")
    assert applied == "True"
    _, default = _faults_of_three_64_mib_buffers("default")
    # glibc by default returns a 64 MiB block to the kernel on free, so each new one faults in its pages again
    # (at least one fault per 2 MiB huge page, 32 per buffer); kept, the same pages serve all three.
    assert default >= 3 * 32
    assert retained * 10 <= default


def test_other_c_libraries_are_left_alone(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(platform, "libc_ver", lambda: ("", ""))
    assert retain_freed_memory() is False
