"""Process-level performance settings for CPU training."""

from __future__ import annotations

import ctypes
import ctypes.util

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
_done = False


def tune_allocator() -> bool:
    """Keep freed activation buffers in glibc's heap instead of returning them to the OS.

    A 16 × 256 × 300 float32 activation is ~5 MB, above glibc's default mmap threshold, so
    every forward pass would otherwise mmap fresh pages and fault them in again, costing a
    large share of an update's time in page faults. Returns False where this is not glibc.
    """
    global _done
    if _done:
        return True
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        ok = libc.mallopt(M_MMAP_THRESHOLD, 32 * 1024 * 1024) == 1
        ok = libc.mallopt(M_TRIM_THRESHOLD, 1 << 30) == 1 and ok
    except (OSError, AttributeError):
        return False
    _done = ok
    return ok
