"""Sharded scoring (``score tracin|loss --shards N --backend local|ray``): one task per block of rows.

    run = score_tracin_sharded("data/synth", ["runs/x/best.ckpt"], "scores/tracin.parquet", shards=8,
                               backend="ray", address="auto", workers=8)
    run.table       # the merged ScoreTable, also written to scores/tracin.parquet
    run.computed    # the shards this call computed (the others were already on disk)

A run, step by step:

1. The rows to score (``split``, ``limit``) are cut into N contiguous blocks at batch boundaries
   (``tracin.shard_rows(align=batch_size)``): every batch holds the scenarios it holds in the
   unsharded run, so at the same torch threads the merged scores equal the unsharded ones bit for bit.
2. Shard i's table goes to ``<out>.shards/shard-i-of-N.parquet`` (an atomic write, by the task).
   A shard file already there is reused when its job key (kind, checkpoint sha256s, store content
   hash, scoring options, N, device) and its ids match this run, and refused with an error naming
   the file when they do not; so re-running a crashed job computes only the missing shards.
3. The driver loads the checkpoints (to the CPU) and, for TracIn, computes g_val once per
   checkpoint (``tracin.validation_gradient``); both reach every task once through
   ``task_map(shared=...)`` (Ray's object store, or each pool worker's initializer), so no shard
   recomputes g_val, and workers read only the store (on a filesystem they share) and never the
   checkpoint files (nor import ``training`` and Lightning). The loss score needs no g_val.
4. One ``parallel.task_map`` task per missing shard, ``threads`` torch threads each (so the local
   pool and Ray agree bit for bit), and one GPU each when the Ray cluster has GPUs (and the device
   is not ``cpu``). Each task resolves ``device`` on its own machine. A shard that raises is
   retried ``retries`` times; one that keeps failing raises ``ShardFailed`` naming the shard, its
   store rows and its first scenario ids. On Ray, Ray starts before the driver's g_val pass and
   each worker imports the scoring modules meanwhile (``_import_scoring``), so on a cluster the
   workers' start-up overlaps it.
5. The shard tables are merged in order (``tracin.merge_shards``: score_norm recomputed over all
   rows) and written to ``out``.

The shard files stay after the merge (they are what a re-run resumes from); delete ``<out>.shards``
to start over. Timing fields aside, the output does not depend on the backend or on ``workers``.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm.auto import tqdm

from gradcurriculum.parallel import TaskFailed, ray_session, task_map
from gradcurriculum.valuation.scores import ScoreError, ScoreTable, file_sha256, read_scores, write_scores

if TYPE_CHECKING:  # torch-free import, so the CLI can catch ShardFailed without loading torch
    from gradcurriculum.scenario.store import ScenarioStore

KINDS = ("tracin", "loss")


class ShardFailed(RuntimeError):
    """A shard that raised on every attempt; the message names it, its rows and first scenario ids."""

    def __init__(self, message: str, shard: int):
        super().__init__(message)
        self.shard = shard


@dataclass(frozen=True)
class ShardJob:
    """One task: shard ``index`` of ``n``, written to ``path``."""

    index: int
    n: int
    path: str


@dataclass
class ShardedRun:
    table: ScoreTable  # the merged table (also written to ``out``)
    shard_dir: Path
    computed: list[int] = field(default_factory=list)  # shards computed by this call
    reused: list[int] = field(default_factory=list)  # shards found on disk with a matching job key


def shard_dir_of(out: str | Path) -> Path:
    """``scores/tracin.parquet`` -> ``scores/tracin.parquet.shards``."""
    out = Path(out)
    return out.with_name(out.name + ".shards")


def shard_path(shard_dir: Path, i: int, n: int) -> Path:
    return shard_dir / f"shard-{i}-of-{n}.parquet"


def _first(ids, k: int = 3) -> list[str]:
    return [str(x) for x in ids[:k]]


def _normalised(obj):
    """``obj`` as it reads back from a score file's JSON metadata (tuples -> lists, keys sorted)."""
    return json.loads(json.dumps(obj, sort_keys=True, default=str))


def _import_scoring() -> None:
    """A Ray worker's warm-up: the scoring modules (torch and the planner: about
    3 s on a 2-CPU machine) load while the driver computes g_val, not inside the first shard."""
    import gradcurriculum.valuation.loss
    import gradcurriculum.valuation.tracin  # noqa: F401


def _run_shard(job: ShardJob, shared: dict) -> int:
    """The task: score one shard and write its table atomically; returns its number of rows."""
    opts = dict(shared["options"])
    common = dict(shard=(job.index, job.n), shard_align=opts["batch_size"], device=shared["device"], progress=False)
    if shared["kind"] == "tracin":  # shared["checkpoints"]: LoadedCheckpoints, on the CPU
        from gradcurriculum.valuation.tracin import score_tracin

        table = score_tracin(shared["store"], shared["checkpoints"], g_vals=shared["g_vals"], **common, **opts)
    else:
        from gradcurriculum.valuation.loss import score_loss

        table = score_loss(shared["store"], shared["checkpoints"][0], **common, **opts)
    table.meta["shard_job"] = shared["key"]
    write_scores(table, job.path)
    return len(table)


def _check_shard(table: ScoreTable, path: Path, key: dict, ids: np.ndarray) -> None:
    """A shard file must come from this very job: same job key, checkpoints and ids."""
    have = table.meta.get("shard_job")
    if have != key:
        if not isinstance(have, dict):
            raise ScoreError(f"{path}: not a shard of a `--shards` run (no 'shard_job' metadata); "
                             f"delete {path.parent} or choose another --out")
        flat = lambda d: {**{k: v for k, v in d.items() if k != "options"},  # noqa: E731
                          **{f"options.{k}": v for k, v in (d.get("options") or {}).items()}}
        old, new = flat(have), flat(key)
        diff = [f"{k}: {old.get(k)!r} there, {new.get(k)!r} now" for k in sorted(set(old) | set(new))
                if old.get(k) != new.get(k)]
        raise ScoreError(f"{path}: shard of another scoring job ({'; '.join(diff)}); delete {path.parent} or "
                         "choose another --out, or re-run with that job's arguments")
    shas = [c.get("sha256") for c in table.meta.get("checkpoints", [])]
    if shas != key["checkpoints_sha256"]:
        raise ScoreError(f"{path}: scored with checkpoint sha256 {shas}, expected {key['checkpoints_sha256']} "
                         "(a checkpoint file changed during the run?)")
    if list(table.ids) != list(ids):
        raise ScoreError(f"{path}: holds {len(table)} scenario ids that are not this shard's {len(ids)} "
                         f"(first {_first(table.ids)}, expected {_first(ids)})")


def run_sharded(kind: str, store: ScenarioStore, checkpoints: Sequence[str | Path], out: str | Path, shards: int,
                options: dict, rows: np.ndarray, *, backend: str = "local", workers: int = 1,
                address: str | None = None, retries: int = 1, threads: int = 1, device: str = "auto",
                constant: str = "error", progress: bool = True,
                prepare: Callable[[], tuple[list, list | None]]) -> ShardedRun:
    """Score ``rows`` of ``store`` in ``shards`` blocks (see the module docstring).

    ``options``: the keyword arguments of ``score_tracin`` / ``score_loss`` that define the job
    (``batch_size`` among them; the rows they select must be ``rows``). ``prepare()`` gives the
    loaded checkpoints (``LoadedCheckpoint``, CPU) and one g_val per checkpoint (or None); it is
    called only when some shard is missing. Callers use ``score_tracin_sharded`` / ``score_loss_sharded``.
    """
    from gradcurriculum.valuation.tracin import merge_shards, shard_rows

    if kind not in KINDS:
        raise ValueError(f"unknown sharded score {kind!r}; known: {KINDS}")
    if shards < 1 or workers < 1 or threads < 1 or retries < 0:
        raise ValueError(f"shards, workers and threads must be >= 1 and retries >= 0 (got {shards}, {workers}, "
                         f"{threads}, {retries})")
    batch_size = int(options["batch_size"])
    blocks = [shard_rows(rows, (i, shards), batch_size) for i in range(shards)]
    if any(len(b) == 0 for b in blocks):
        nb = -(-len(rows) // batch_size)
        raise ScoreError(f"--shards {shards}: the {len(rows)} rows make only {nb} batch(es) of {batch_size}, and "
                         f"shards are cut at batch boundaries; use --shards {max(1, nb)} or less, or a smaller "
                         "--batch-size")
    paths = [Path(p).resolve() for p in checkpoints]
    for p in paths:
        if not p.is_file():
            raise FileNotFoundError(f"checkpoint {p} does not exist")
    key = _normalised({"kind": kind, "dataset_hash": store.content_hash, "shards": shards, "device": device,
                       "checkpoints_sha256": [file_sha256(p) for p in paths], "options": options})
    sdir = shard_dir_of(out)
    reused, missing = [], []
    for i, block in enumerate(blocks):
        path = shard_path(sdir, i, shards)
        if path.exists():
            _check_shard(read_scores(path), path, key, store.scenario_ids[block])
            reused.append(i)
        else:
            missing.append(i)

    if missing:
        jobs = [ShardJob(i, shards, str(shard_path(sdir, i, shards))) for i in missing]
        workers = min(workers, len(jobs))
        sdir.mkdir(parents=True, exist_ok=True)
        bar = tqdm(total=len(jobs), desc=f"{kind} shards", unit="shard", disable=not progress, leave=False)
        with contextlib.ExitStack() as stack:
            gpus = 0
            if backend == "ray":  # Ray first: it boots while g_val is computed, and shows whether there are GPUs
                ray = stack.enter_context(ray_session(address, workers * threads))
                gpus = 1 if device != "cpu" and ray.cluster_resources().get("GPU", 0) >= 1 else 0
                warm = ray.remote(num_cpus=threads, num_gpus=gpus)(_import_scoring)
                warming = [warm.remote() for _ in range(workers)]  # workers import while g_val is computed
            loaded, g_vals = prepare()
            shared = {"kind": kind, "store": str(store.root.resolve()), "checkpoints": loaded, "options": options,
                      "device": device, "key": key, "g_vals": g_vals}
            if backend == "ray":  # wait, not get: a worker that cannot import fails its shard, which reports it
                ray.wait(warming, num_returns=len(warming))
            imap = stack.enter_context(task_map(backend, workers, address, shared=shared, cpus_per_task=threads,
                                                gpus_per_task=gpus, retries=retries, torch_threads=threads))
            try:
                for _ in imap(_run_shard, jobs):
                    bar.update()
            except TaskFailed as e:
                i = missing[e.index]
                block = blocks[i]
                raise ShardFailed(
                    f"shard {i} of {shards} (store rows {int(block[0])}..{int(block[-1])}, {len(block)} scenarios, "
                    f"first ids {_first(store.scenario_ids[block])}) failed after {e.attempts} attempt(s): "
                    f"{type(e.cause).__name__}: {e.cause}", i) from e
        bar.close()

    tables = []
    for i, block in enumerate(blocks):
        path = shard_path(sdir, i, shards)
        table = read_scores(path)
        _check_shard(table, path, key, store.scenario_ids[block])
        tables.append(table)
    merged = merge_shards(tables, constant)
    merged.meta["threads_per_task"] = threads
    write_scores(merged, out)
    return ShardedRun(merged, sdir, missing, reused)


def score_tracin_sharded(store: ScenarioStore | str | Path, checkpoints: Sequence[str | Path], out: str | Path,
                         shards: int, *, backend: str = "local", workers: int = 1, address: str | None = None,
                         retries: int = 1, threads: int = 1, device: str = "auto", precision: str = "fp32",
                         engine: str = "auto", params: str = "all", val_filter: str | None = None,
                         limit: int | None = None, weighting: str = "lr", batch_size: int = 16, split: str = "train",
                         variant: str = "dot", loss: str = "total", constant: str = "error",
                         progress: bool = True) -> ShardedRun:
    """``score_tracin`` over ``shards`` tasks, g_val once per checkpoint here; writes ``out`` (module docstring)."""
    from gradcurriculum.devices import resolve_device
    from gradcurriculum.scenario.store import ScenarioStore
    from gradcurriculum.valuation.checkpoints import load_checkpoint
    from gradcurriculum.valuation.engines import check_precision
    from gradcurriculum.valuation.tracin import (
        WEIGHTINGS,
        check_choices,
        resolve_engine,
        validation_gradient,
        validation_rows,
    )

    # Every option is checked here, before any task starts (a bad one would fail every shard).
    check_choices(params, loss, variant)
    check_precision(resolve_engine(engine, variant), precision)
    if weighting not in WEIGHTINGS:
        raise ValueError(f"unknown checkpoint weighting {weighting!r}; known: {WEIGHTINGS}")
    if not checkpoints:
        raise ValueError("TracIn needs at least one checkpoint")
    if variant == "self" and val_filter:
        raise ValueError(f"TracIn variant 'self' never looks at the validation set; val_filter {val_filter!r} "
                         "would have no effect")
    here = resolve_device(device)  # also: --device cuda without CUDA fails here, once
    store = store if isinstance(store, ScenarioStore) else ScenarioStore(store)
    rows = store.rows(split)[:limit]
    if len(rows) == 0:
        raise ScoreError(f"no {split!r} scenarios to score in {store.root}")
    val_rows = None if variant == "self" else validation_rows(store, val_filter)

    def prepare() -> tuple[list, list | None]:
        """The checkpoints and their g_vals, on the CPU (what travels to the tasks)."""
        loaded, g_vals = [], []
        for path in checkpoints:
            ck = load_checkpoint(path, store)
            if val_rows is not None:
                g = validation_gradient(ck.model.to(here), store, val_rows, params, loss, batch_size, progress,
                                        precision)
                g_vals.append({k: v.cpu() for k, v in g.items()})
                ck.model.to("cpu")
            loaded.append(ck)
        return loaded, (g_vals if val_rows is not None else None)

    options = dict(engine=engine, params=params, val_filter=val_filter, limit=limit, weighting=weighting,
                   batch_size=batch_size, split=split, variant=variant, loss=loss, precision=precision)
    return run_sharded("tracin", store, checkpoints, out, shards, options, rows, backend=backend, workers=workers,
                       address=address, retries=retries, threads=threads, device=device, constant=constant,
                       progress=progress, prepare=prepare)


def score_loss_sharded(store: ScenarioStore | str | Path, checkpoint: str | Path, out: str | Path, shards: int, *,
                       backend: str = "local", workers: int = 1, address: str | None = None, retries: int = 1,
                       threads: int = 1, device: str = "auto", precision: str = "fp32", batch_size: int = 32,
                       split: str = "train", constant: str = "error", progress: bool = True) -> ShardedRun:
    """``score_loss`` over ``shards`` tasks; writes ``out`` (module docstring)."""
    from gradcurriculum.devices import autocast, resolve_device
    from gradcurriculum.scenario.store import ScenarioStore
    from gradcurriculum.valuation.checkpoints import load_checkpoint

    autocast(resolve_device(device), precision)  # device and precision checked once, here
    store = store if isinstance(store, ScenarioStore) else ScenarioStore(store)
    rows = store.rows(split)
    if len(rows) == 0:
        raise ScoreError(f"store {store.root} has no {split!r} scenarios")
    options = dict(batch_size=batch_size, split=split, precision=precision)
    return run_sharded("loss", store, [checkpoint], out, shards, options, rows, backend=backend, workers=workers,
                       address=address, retries=retries, threads=threads, device=device, constant=constant,
                       progress=progress, prepare=lambda: ([load_checkpoint(checkpoint, store)], None))
