"""runtime.tune_malloc: a tuned process serves a 16 MiB block from its heap instead of a fresh mmap,
and every pool or Ray worker of ``task_map`` starts tuned (the fix for fresh workers' page faults)."""

from __future__ import annotations

import ctypes
import subprocess
import sys
from pathlib import Path

import pytest

from gradcurriculum.parallel import task_map
from gradcurriculum.runtime import MMAP_THRESHOLD_BYTES

BLOCK = 16 * 2**20  # above glibc's default 128 KiB mmap threshold, below the tuned one
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux") or not hasattr(ctypes.CDLL(None), "mallopt"),
                                reason="glibc's mallopt is Linux/glibc only; elsewhere tune_malloc does nothing")


def _heap_range() -> tuple[int, int]:
    """This process's brk heap ([heap] in /proc/self/maps): first and one-past-last address."""
    with open("/proc/self/maps") as f:
        for line in f:
            if line.rstrip().endswith("[heap]"):
                lo, hi = (int(x, 16) for x in line.split()[0].split("-"))
                return lo, hi
    return 0, 0


def _block_from_heap(_item=None) -> bool:
    """Whether a fresh BLOCK-byte malloc lies in the brk heap (True) or in a mapping of its own (False)."""
    libc = ctypes.CDLL(None)
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, (ctypes.c_size_t,)
    libc.free.argtypes = (ctypes.c_void_p,)
    ptr = libc.malloc(BLOCK)
    lo, hi = _heap_range()
    libc.free(ptr)
    return lo <= ptr < hi


_PROBE = ("import sys; sys.path.insert(0, {tests!r}); from test_runtime import _block_from_heap; "
          "{tune} print(_block_from_heap())")


@pytest.mark.parametrize("tune", [False, True])
def test_a_tuned_process_serves_a_large_block_from_its_heap(tune):
    assert BLOCK < MMAP_THRESHOLD_BYTES
    code = _PROBE.format(tests=str(Path(__file__).parent),
                         tune="from gradcurriculum.runtime import tune_malloc; assert tune_malloc();" if tune else "")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == str(tune), "glibc's default maps a 16 MiB block on its own; tuned, it comes from the heap"


def test_spawned_pool_workers_start_tuned():
    # (spawned, as fresh as Ray's; a forked worker would inherit this process's malloc state)
    with task_map("local", 2, start="spawn") as imap:
        assert list(imap(_block_from_heap, range(2))) == [True, True]


def test_ray_workers_start_tuned(local_ray):
    # Ray's workers cannot import this test module: send the probe by value
    local_ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    with task_map("ray", 2) as imap:
        assert list(imap(_block_from_heap, range(2))) == [True, True]
