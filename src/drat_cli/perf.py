"""Process-level performance settings for CPU training."""

from __future__ import annotations

import ctypes
import ctypes.util
import os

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


XLA_THREAD_FLAGS = ("--xla_cpu_multi_thread_eigen=", "intra_op_parallelism_threads=")


def set_threads(n: int) -> None:
    """Cap torch's CPU threads and XLA's (the mjx backend's) at `n` (`run.threads`), so a
    run on a shared machine takes the cores it was given and no more."""
    import torch

    torch.set_num_threads(int(n))
    cap_xla_threads(int(n))


def cap_xla_threads(n: int) -> None:
    """Ask XLA's CPU client for `n` threads through XLA_FLAGS (replacing earlier values).

    XLA reads the flags once, when jax starts its CPU client, so this must run before the
    first jax computation of the process; one thread also turns Eigen's thread pool off.
    XLA has no exact knob for this: treat it as a cap on the intra-op parallelism only.
    """
    kept = [
        flag
        for flag in os.environ.get("XLA_FLAGS", "").split()
        if not flag.startswith(XLA_THREAD_FLAGS)
    ]
    eigen = "true" if n > 1 else "false"
    kept += [f"{XLA_THREAD_FLAGS[0]}{eigen}", f"{XLA_THREAD_FLAGS[1]}{n}"]
    os.environ["XLA_FLAGS"] = " ".join(kept)
