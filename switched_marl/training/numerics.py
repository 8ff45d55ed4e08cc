"""torch numerics of a training run: intra-op threads, denormal flushing, a kept heap.

Why each: ``docs/performance.md`` (denormals, page faults).
"""

from __future__ import annotations

import contextlib
import ctypes
import sys
from collections.abc import Iterator

import torch

__all__ = ["denormals_flushed", "keep_heap", "training_numerics"]


def denormals_flushed() -> bool:
    """Whether torch's CPU arithmetic on this thread flushes denormal floats to zero."""
    # with flushing on, the float32 product below (2^-139, a denormal) comes out as 0
    return float(torch.tensor([2.0**-140], dtype=torch.float32).mul(2.0)) == 0.0


#: glibc's ``mallopt`` parameters (``malloc.h``) and the values :func:`keep_heap` sets: the
#: largest mmap threshold glibc accepts on 64-bit systems, and a trim threshold well above
#: a training process's churn.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_THRESHOLD = 32 * 1024 * 1024
_TRIM_THRESHOLD = 256 * 1024 * 1024
_heap_kept = False


def keep_heap() -> bool:
    """Keep freed memory in this process's heap (glibc ``mallopt``); True where applied.

    Sets glibc's mmap threshold to 32 MiB and its trim threshold to 256 MiB for the rest of
    the process, so a training step's tensors do not fault in fresh pages; no result
    changes (docs/performance.md). Elsewhere (no glibc) it does nothing and returns False.
    """
    global _heap_kept
    if _heap_kept:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD) == 1
    ok = mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD) == 1 and ok
    _heap_kept = ok
    return ok


@contextlib.contextmanager
def training_numerics(threads: int | None = 1, flush_denormal: bool = True) -> Iterator[None]:
    """torch's intra-op threads and denormal flushing for a training run; both restored.
    Also keeps freed memory in the heap (:func:`keep_heap`, process-wide, not undone).

    ``threads``: intra-op threads (None leaves torch's setting). ``flush_denormal``: turn
    on flush-to-zero for the run (``torch.set_flush_denormal``, on this thread: the
    training loop's, which with one intra-op thread is every op's); False leaves the
    thread's setting as it is.

    Why: decaying Adam moments of dead ReLU units get stuck at denormal values, whose
    arithmetic is slow on x86; flushing them changes no result measured
    (docs/performance.md).
    """
    old_threads = torch.get_num_threads()
    old_flush = denormals_flushed()
    keep_heap()
    if threads is not None:
        torch.set_num_threads(threads)
    if flush_denormal:
        torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_num_threads(old_threads)
        torch.set_flush_denormal(old_flush)
