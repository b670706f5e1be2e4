"""CPU runtime settings for CMG-Net's large, short-lived activation tensors.

glibc serves allocations above its mmap threshold (dynamic, at most 32 MB) with a fresh ``mmap``
and returns them with ``munmap``, so every forward pass page-faults its per-edge tensors in again.
Raising the mmap and trim thresholds keeps that memory in the heap for reuse (compare
``benchmarks/cmgnet_speed.py`` with and without ``CMGPIPE_NO_MALLOC_TUNING=1``). The cost is that the
process keeps its peak heap (about one batch of activations) until it exits.

This is a process-wide setting: the CLI calls ``tune_allocator()`` once per command; library code
never does, and a program that wants it calls it itself. ``CMGPIPE_NO_MALLOC_TUNING=1`` leaves the
allocator alone. No effect outside glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os

log = logging.getLogger(__name__)

M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3
MMAP_THRESHOLD = 1 << 30
TRIM_THRESHOLD = 1 << 31
TOP_PAD = 64 << 20


def tune_allocator() -> bool:
    """Raise glibc's mmap/trim thresholds once per process; returns whether the settings are active."""
    if os.environ.get("CMGPIPE_NO_MALLOC_TUNING"):
        return False
    if getattr(tune_allocator, "_done", None) is not None:
        return tune_allocator._done
    ok = False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
        ok = all(
            mallopt(p, v) == 1
            for p, v in (
                (M_MMAP_THRESHOLD, MMAP_THRESHOLD),
                (M_TRIM_THRESHOLD, TRIM_THRESHOLD),
                (M_TOP_PAD, TOP_PAD),
            )
        )
    except (OSError, AttributeError):
        ok = False
    log.debug("malloc tuning %s", "on" if ok else "unavailable")
    tune_allocator._done = ok
    return ok
