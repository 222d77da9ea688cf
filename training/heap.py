"""Keep freed memory in the process during CPU training (glibc's malloc settings).

Why: a training step of the CVAE at batch 64 allocates and frees tensors of up to 128 MiB (the
full-resolution activations and their gradients: 64 grids x 8 channels x 65 536 voxels x 4 bytes). glibc
serves every allocation above its mmap threshold (which adapts, but never beyond 32 MiB) with fresh pages
from the kernel and returns them on free, so each step faults in and zero-fills a few GB again: on the 2-core
VM that is a third of the step in system time (``benchmarks/bench_cvae_train.py`` gives the before and after).
Turning malloc's own mmap use off and never trimming the heap makes freed blocks reusable by the next step.

The cost is that the process keeps its peak heap until it exits, which for CVAE training is the peak it needs
every step anyway. It changes no result: only where the bytes come from.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform

# mallopt parameters, from glibc's <malloc.h>.
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4


def retain_freed_memory() -> bool:
    """Makes glibc malloc keep freed memory for reuse instead of returning it to the kernel.

    Process-wide and for the rest of the process, so the training commands call it at start-up, not the
    library functions they call.

    Returns:
        True where it was applied; False where the C library is not glibc (macOS, musl): nothing changes.
    """
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    # A trim threshold of -1 reads as the largest size (never trim); 0 mmap'd chunks: all from the heap.
    # mallopt returns 1 on success.
    return bool(libc.mallopt(_M_MMAP_MAX, 0) == 1 and libc.mallopt(_M_TRIM_THRESHOLD, -1) == 1)
