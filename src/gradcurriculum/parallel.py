"""The package's one fan-out: an ordered parallel map over a local process pool or a Ray cluster.

    with task_map(backend="local", workers=4) as imap:
        for result in imap(convert, jobs):   # results in job order, streamed as they finish
            ...

Every bulk verb (data synth and the imports, the closed loop, score tracin/loss, the grid) goes
through here, so ``--backend ray --address A`` means the same everywhere:

- ``backend="local"``: ``workers`` processes (``workers <= 1``: in this process, no pool);
  ``start="fork"`` lets workers inherit what the parent built, ``"spawn"`` gives each a fresh
  interpreter (for work that owns its torch threads).
- ``backend="ray"``: one Ray task per job, on a local Ray instance when no ``address`` is given,
  or on the cluster at ``address`` (``auto``, ``ray://head:10001``); workers share the input and
  output filesystem. ``cpus_per_task`` / ``gpus_per_task`` are the task's Ray resources.

Both backends keep at most ``in_flight`` jobs per worker submitted but not yet consumed, so
memory stays bounded however slowly the caller consumes; ``shared`` is sent once (the Ray object
store, or each pool worker's initializer) and handed to every call as ``fn(item, shared)``;
``retries`` re-runs a job that raised, and a job that keeps failing raises ``TaskFailed`` naming
its index. ``torch_threads`` fixes each task's intra-op threads, so a deterministic ``fn`` gives
bit-identical results on either backend. Every worker starts with ``runtime.tune_malloc()``: a
fresh process (Ray's, a spawned pool's) otherwise maps and unmaps its tensors' memory on every call.
"""

from __future__ import annotations

import contextlib
import functools
import multiprocessing as mp
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from typing import Any

BACKENDS = ("local", "ray")
_NO_SHARED = object()
_WORKER_SHARED: Any = _NO_SHARED  # a pool worker's copy of ``shared``, set by its initializer
_DRAIN_TIMEOUT_S = 600.0  # the longest wait for one in-flight job after an early exit


class TaskFailed(RuntimeError):
    """A job that raised on every one of its attempts; ``index`` is its position in the items."""

    def __init__(self, index: int, attempts: int, cause: BaseException):
        super().__init__(f"task {index} failed after {attempts} attempt(s): {type(cause).__name__}: {cause}")
        self.index, self.attempts, self.cause = index, attempts, cause


def _call(fn: Callable, torch_threads: int | None, retries: int, item, shared=_NO_SHARED):
    """Run one job in the worker: threads fixed, retried in place on the local backend."""
    if torch_threads is not None:
        import torch

        torch.set_num_threads(torch_threads)
    if shared is _NO_SHARED:
        shared = _WORKER_SHARED
    for attempt in range(retries + 1):
        try:
            return fn(item) if shared is _NO_SHARED else fn(item, shared)
        except Exception:
            if attempt == retries:
                raise


def _call_in_ray_worker(fn: Callable, torch_threads: int | None, retries: int, item, shared=_NO_SHARED):
    """``_call`` as a Ray task: Ray's workers are fresh processes, tuned on their first task."""
    from gradcurriculum.runtime import tune_malloc

    tune_malloc()
    return _call(fn, torch_threads, retries, item, shared)


def _torch_threads() -> int:
    import torch

    return torch.get_num_threads()


def _init_worker(has_shared: bool, shared) -> None:
    """A pool worker's start: SIGTERM back to its default, malloc tuned, and the map's ``shared`` value.

    ``Pool.terminate`` stops workers with SIGTERM. A forked worker inherits the parent's Python
    handlers, and a handler that only records the signal (Lightning's trainer installs one) leaves an
    idle worker waiting on the task queue forever, and the parent joining it: the suite hung so."""
    import signal

    from gradcurriculum.runtime import tune_malloc

    global _WORKER_SHARED
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    tune_malloc()
    if has_shared:
        _WORKER_SHARED = shared


def _ordered(submit: Callable[[Any], Any], result: Callable[[Any], Any], items: Iterable, window: int,
             attempts: int, pending: deque | None = None) -> Iterator:
    """Results in item order with at most ``window`` jobs submitted and not yet consumed.

    ``pending`` (index, handle) is the caller's, so that it can see what is still in flight after an
    early exit (a failed job, a consumer that stops reading, Ctrl-C)."""
    pending = deque() if pending is None else pending
    todo = enumerate(items)
    for index, item in todo:
        pending.append((index, submit(item)))
        if len(pending) >= window:
            break
    while pending:
        index, handle = pending.popleft()
        try:
            out = result(handle)
        except Exception as e:
            raise TaskFailed(index, attempts, getattr(e, "cause", None) or e) from e
        for index_next, item in todo:  # top up by one
            pending.append((index_next, submit(item)))
            break
        yield out


@contextlib.contextmanager
def task_map(backend: str = "local", workers: int = 1, address: str | None = None, *, shared: Any = _NO_SHARED,
             cpus_per_task: float = 1, gpus_per_task: float = 0, retries: int = 0, torch_threads: int | None = None,
             start: str = "fork", in_flight: int = 2) -> Iterator[Callable[[Callable, Iterable], Iterator]]:
    """Yield ``imap(fn, items)``: ``fn(item)`` (or ``fn(item, shared)``) for each item, in order.

    ``fn`` must be importable (a module-level function or a ``functools.partial`` of one).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if retries < 0:
        raise ValueError(f"retries must be >= 0, got {retries}")
    workers = max(1, int(workers))
    window = max(1, in_flight) * workers
    if backend == "ray":
        import math

        with ray_session(address, math.ceil(workers * cpus_per_task)) as ray:
            shared_ref = _NO_SHARED if shared is _NO_SHARED else ray.put(shared)

            def imap(fn, items):
                remote = ray.remote(num_cpus=cpus_per_task, num_gpus=gpus_per_task, max_retries=retries,
                                    retry_exceptions=retries > 0)(_call_in_ray_worker)
                extra = () if shared_ref is _NO_SHARED else (shared_ref,)
                submit = functools.partial(_submit_ray, remote, fn, torch_threads, extra)
                yield from _ordered(submit, ray.get, items, window, retries + 1)

            yield imap
        return
    if workers <= 1:
        def serial(fn, items):
            extra = () if shared is _NO_SHARED else (shared,)
            before = _torch_threads() if torch_threads is not None else None
            try:
                yield from _ordered(lambda item: item, lambda item: _call(fn, torch_threads, retries, item, *extra),
                                    items, 1, retries + 1)
            finally:  # in this process: leave the caller's threads as they were
                if before is not None:
                    import torch

                    torch.set_num_threads(before)

        yield serial
        return
    if start not in mp.get_all_start_methods():
        start = "spawn"
    # (the sentinel would not survive pickling to a spawned worker, hence the flag)
    has_shared = shared is not _NO_SHARED
    pool = mp.get_context(start).Pool(workers, initializer=_init_worker,
                                      initargs=(has_shared, shared if has_shared else None))
    in_flight_jobs: list[deque] = []
    try:
        def pooled(fn, items):
            submit = lambda item: pool.apply_async(_call, (fn, torch_threads, retries, item))  # noqa: E731
            in_flight_jobs.append(deque())
            yield from _ordered(submit, lambda handle: handle.get(), items, window, retries + 1, in_flight_jobs[-1])

        yield pooled
    finally:
        # Let the jobs still in flight finish before terminating: a worker killed while it sends a
        # large result leaves the result queue's lock held, and Pool's handler thread then blocks on
        # it forever (a known multiprocessing flaw). At most ``window`` jobs per map are in flight.
        for pending in in_flight_jobs:
            for _, handle in pending:
                handle.wait(timeout=_DRAIN_TIMEOUT_S)
        if all(handle.ready() for pending in in_flight_jobs for _, handle in pending):
            pool.close()  # idle workers leave on their sentinel: no signal, so none can be missed
        else:
            # Terminating kills workers with SIGTERM, and Pool's handler thread may fork replacements
            # meanwhile; one forked while the parent catches SIGTERM and signalled before its
            # initializer ran ignores it, and join then hangs (seen once in the suite under load).
            with _sigterm_default_in_main_thread():
                pool.terminate()
        pool.join()


@contextlib.contextmanager
def _sigterm_default_in_main_thread():
    """SIGTERM at its default in this process for the block (signals can be set in the main thread only)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)


def _submit_ray(remote, fn, torch_threads, extra, item):
    # Retries are Ray's (retry_exceptions), so the task itself tries once.
    return remote.remote(fn, torch_threads, 0, item, *extra)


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
