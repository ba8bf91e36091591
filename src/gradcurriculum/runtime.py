"""Process-wide settings that every gradcurriculum process and pool or Ray worker starts with.

``tune_malloc()`` fixes glibc's malloc thresholds. By default glibc serves every block over
128 KiB with its own ``mmap`` and gives freed heap back to the kernel as soon as 128 KiB sit free
at its top; it raises both limits only as it sees large blocks freed, and in a fresh process that
adaptation often fails to settle. The planner's per-batch tensors are a few MiB, so a fresh worker
then maps, zero-fills and unmaps them on every batch: measured on ``score tracin``'s shards (644
rows each, 1 thread, 2 at a time), a spawned worker took 14 s with 0.5-0.9 M page faults and 2.5 s
of system time, a worker forked from a warmed-up driver 9 s with 70 k faults, and a spawned worker
with these settings 10 s with 50 k faults. Ray's workers are fresh processes too.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import sys

MMAP_THRESHOLD_BYTES = 32 * 2**20  # blocks above this get their own mmap (glibc's adaptive maximum)
TRIM_THRESHOLD_BYTES = 256 * 2**20  # free heap kept at the top before it is returned to the kernel
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt parameter numbers (glibc's malloc.h)


@functools.cache
def tune_malloc() -> bool:
    """Fix glibc's mmap and trim thresholds for this process (once); False where there is no glibc."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others: no mallopt, nothing to tune
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(mallopt(_M_TRIM_THRESHOLD,
                                                                                  TRIM_THRESHOLD_BYTES))
