"""Ordered parallel maps over a local process pool or a Ray cluster, for data conversion.

    with task_map(backend="local", workers=4) as imap:
        for result in imap(convert, jobs):   # results in job order, streamed as they finish
            ...

``backend="ray"`` sends each job to a Ray task (a local Ray instance when no ``address`` is
given, or the cluster at ``address``, e.g. ``ray://head:10001`` or ``auto``), so the same
conversion fans out over many machines that share the input and output filesystem.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable, Iterator
from multiprocessing import Pool

BACKENDS = ("local", "ray")


@contextlib.contextmanager
def task_map(backend: str = "local", workers: int = 1, address: str | None = None, chunksize: int = 1
             ) -> Iterator[Callable[[Callable, Iterable], Iterator]]:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "ray":
        yield from _ray_map(address, workers)
        return
    if workers <= 1:
        yield map
        return
    pool = Pool(workers)
    try:
        yield lambda fn, items: pool.imap(fn, items, chunksize=chunksize)
    finally:
        pool.terminate()


@contextlib.contextmanager
def ray_session(address: str | None = None, num_cpus: int | None = None):
    """Ray, initialised here unless the caller already did (then left running); yields the module."""
    try:
        import ray
    except ImportError:
        raise ImportError("backend 'ray' needs Ray: pip install 'gradcurriculum[ray]'") from None
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False, log_to_driver=False,
                 **({} if address else {"num_cpus": max(1, num_cpus or 1)}))
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def _ray_map(address: str | None, workers: int):
    with ray_session(address, workers) as ray:
        def imap(fn, items):
            task = ray.remote(num_cpus=1, max_retries=0)(fn)
            refs = [task.remote(item) for item in items]
            for ref in refs:  # in submission order; later tasks keep running meanwhile
                yield ray.get(ref)

        yield imap
