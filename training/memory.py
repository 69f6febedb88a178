"""A heap that keeps what it frees, so that a training step does not fault its memory in anew.

A step allocates and frees the same tensors every time, several of them megabytes large. glibc's
malloc serves an allocation above its mmap threshold with fresh pages from the kernel and gives them
back when it is freed, and it returns free memory at the top of the heap above its trim threshold;
so every step faults in tens of megabytes of zeroed pages again (the toy step: about 12,000 page
faults, 5% of its time in the kernel; docs/benchmarks.md, "The training step"). Raising both
thresholds keeps the freed blocks in the heap for the next step. The numbers are unchanged.
"""
from __future__ import annotations

import ctypes
import ctypes.util

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3    # mallopt's parameters (glibc's malloc.h)
MMAP_THRESHOLD = 32 << 20                      # glibc's largest (HEAP_MAX_SIZE / 2 on 64-bit)
TRIM_THRESHOLD = 1 << 30                       # far above a toy step's peak, so nothing is trimmed


def keep_freed_memory() -> bool:
    """Raise glibc malloc's mmap and trim thresholds for this process (and the workers it forks).
    Returns whether both were set: False where the C library is not glibc (macOS, musl), a no-op."""
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
