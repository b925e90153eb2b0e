"""Keep freed memory in the process instead of handing it back to the kernel (glibc only).

A HeLiOS forward allocates and frees the same few-MB gathers (kernel-map columns, window blocks)
hundreds of times per scan. glibc serves blocks above its mmap threshold with fresh ``mmap`` pages
and returns the top of its heap past the trim threshold, so every scan faults the same memory in
again: measured 2,500-3,900 minor faults and 6-8 ms of kernel time per scan of HeLiOS-S on one
thread (docs/BENCHMARKS.md). ``keep_freed_memory()`` raises both thresholds with glibc's own
``mallopt`` (the knob PyTorch's CPU tuning guide sets through jemalloc or tcmalloc, which are not
installable with pip); descriptors do not change, only where their buffers come from.

The ``helios`` command calls it at start; library users call it once themselves. It is a no-op
(returning False) off glibc, and when ``HELIOS_MALLOC=system`` is set.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

# glibc's mallopt parameter numbers (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

# 32 MiB is glibc's largest mmap threshold on 64-bit (HEAP_MAX_SIZE / 2): blocks up to it come from
# the heap. 1 GiB of free heap top is kept before trimming.
MMAP_THRESHOLD_BYTES = 32 << 20
TRIM_THRESHOLD_BYTES = 1 << 30

_applied = False


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process to the constants above -> True
    where it took effect.

    Idempotent. False off Linux/glibc, when ``HELIOS_MALLOC=system``, or when glibc refuses a
    value. The process keeps up to ``TRIM_THRESHOLD_BYTES`` of freed heap it would have returned.
    """
    global _applied
    if _applied:
        return True
    if os.environ.get("HELIOS_MALLOC", "").strip().lower() == "system":
        return False
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others have no mallopt
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
    ok = mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1 and ok  # both fit mallopt's int
    _applied = ok
    return ok
