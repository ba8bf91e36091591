"""Influence functions with LiSSA (method.md 2.2, "rejected by the paper"), with its reproducibility diagnostic.

    influence(z_i) = g_i . H^-1 g_val          (positive = proponent, as TracIn)

``H`` is the Hessian of the mean training loss. LiSSA (Agarwal et al. 2017, as in Koh & Liang)
estimates ``H^-1 v`` by the recursion, with a fresh random training mini-batch per step,

    h_0 = v,   h_j = v + (1 - damping) h_{j-1} - (H_batch h_{j-1}) / scale,   estimate = h_J / scale

whose fixed point is ``(H + damping * scale * I)^-1 v`` (so ``damping`` regularises and
``scale`` must exceed the largest Hessian eigenvalue for convergence). Hessian-vector products
are exact, by forward-over-reverse ``jvp(grad)`` (default) or reverse-over-reverse ``grad(grad)``.
Paper settings: depth 1000, damping 0.1, scale 50,000, 3 repetitions.

The diagnostic: cosine similarity of every pair of repetitions and the share of energy
held by their mean, ``|mean_r h_r|^2 / mean_r |h_r|^2`` (1 when they agree, about 1/R when
orthogonal). The paper saw cosines of -0.15, -0.28 and -0.05 and a 23% share on its model.

``device`` / ``precision`` as in ``tracin``: the model, g_val, the recursion and every batch live
on ``device``; bf16/fp16 autocast covers each forward pass and loss (the engines' rules apply).
Under bf16/fp16 the recursion runs on the unit vector ``v / |v|`` and the estimate is scaled back
by |v| (``H^-1`` is linear): with the raw g_val fp16 overflows and LiSSA "diverges" at step 0
(measured on the tiny planner). ``fwd-rev`` HVPs cannot run under autocast (forward-mode AD of
autocast's backward mixes bf16 and fp32 matmul operands), so reduced precision needs ``rev-rev``.
"""

from __future__ import annotations

import contextlib
import copy
import itertools
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.func import grad, jvp
from tqdm.auto import tqdm

from gradcurriculum.scenario.store import ScenarioStore
from gradcurriculum.valuation.engines import Batch, Objective, Params, all_dots, check_precision, dot, mean_gradient
from gradcurriculum.valuation.scores import ScoreError, ScoreTable, make_table

DIRECTION = "higher = proponent (+g_i . H^-1 g_val > 0: upweighting the scenario lowers the validation loss)"
MIN_COSINE = 0.5  # repetitions whose pairwise cosine falls below this "disagree"


class LissaDivergedError(ArithmeticError):
    pass


@dataclass
class LissaConfig:
    depth: int = 1000  # recursion steps per repetition
    damping: float = 0.1
    scale: float = 50_000.0  # must exceed the largest Hessian eigenvalue
    repetitions: int = 3
    batch_size: int = 8  # training scenarios per recursion step
    seed: int = 0
    hvp: str = "fwd-rev"  # fwd-rev (jvp of grad) | rev-rev (grad of grad)

    def __post_init__(self):
        if self.depth < 1 or self.repetitions < 1 or self.batch_size < 1:
            raise ValueError("depth, repetitions and batch_size must be >= 1")
        if not self.scale > 0 or self.damping < 0:
            raise ValueError("scale must be > 0 and damping >= 0")
        if self.hvp not in HVPS:
            raise ValueError(f"unknown hvp mode {self.hvp!r}; known: {sorted(HVPS)}")


@dataclass
class LissaResult:
    ihvp: Params  # mean over repetitions
    estimates: list[Params]
    diagnostic: dict = field(default_factory=dict)


def hvp_fwd_rev(obj: Objective, batch: Batch, v: Params) -> Params:
    g = grad(lambda p: obj.losses(p, batch).mean())
    return jvp(g, (obj.params,), (v,))[1]


def hvp_rev_rev(obj: Objective, batch: Batch, v: Params) -> Params:
    g = grad(lambda p: obj.losses(p, batch).mean())
    return grad(lambda p: dot(g(p), v))(obj.params)


HVPS: dict[str, Callable[[Objective, Batch, Params], Params]] = {"fwd-rev": hvp_fwd_rev, "rev-rev": hvp_rev_rev}


def _flat(p: Params) -> np.ndarray:
    return torch.cat([t.detach().double().flatten() for t in p.values()]).cpu().numpy()


def lissa_diagnostic(estimates: list[Params] | list[np.ndarray], min_cosine: float = MIN_COSINE) -> dict:
    """Pairwise cosines of the repetitions, the energy share of their mean, and whether they agree."""
    vecs = [e if isinstance(e, np.ndarray) else _flat(e) for e in estimates]
    norms = [float(np.linalg.norm(v)) for v in vecs]
    cos = {f"{i},{j}": float(vecs[i] @ vecs[j] / max(norms[i] * norms[j], 1e-300))
           for i, j in itertools.combinations(range(len(vecs)), 2)}
    mean = np.mean(vecs, axis=0)
    share = float(mean @ mean / max(np.mean([n * n for n in norms]), 1e-300))
    agree = None if not cos else bool(min(cos.values()) >= min_cosine)
    return {"pairwise_cosine": cos, "min_cosine": min(cos.values()) if cos else None, "energy_share": share,
            "norms": norms, "agree": agree, "min_cosine_threshold": min_cosine}


def training_sampler(store: ScenarioStore, train_rows: np.ndarray, batch_size: int, device
                     ) -> Callable[[np.random.Generator], Batch]:
    """LiSSA's mini-batch draw: ``batch_size`` training rows without replacement, on ``device``."""

    def sample(rng: np.random.Generator) -> Batch:
        picked = np.sort(rng.choice(train_rows, size=min(batch_size, len(train_rows)), replace=False))
        return dict(store.batch(picked).to(device).items())

    return sample


def lissa_repetition(obj: Objective, v: Params, sample_batch: Callable[[np.random.Generator], Batch],
                     cfg: LissaConfig, r: int, bar=None) -> Params:
    """Repetition ``r`` of LiSSA (its draws from ``default_rng([seed, r])``): an estimate of H^-1 v."""
    hvp = HVPS[cfg.hvp]
    v_scale = 1.0
    if obj.precision != "fp32":  # unit vector: fp16 HVPs of the raw g_val overflow (module docstring)
        v_scale = float(dot(v, v)) ** 0.5 or 1.0
        v = {k: t / v_scale for k, t in v.items()}
    rng = np.random.default_rng([cfg.seed, r])
    h = dict(v)
    for j in range(cfg.depth):
        hv = hvp(obj, sample_batch(rng), h)
        h = {k: v[k] + (1 - cfg.damping) * h[k] - hv[k] / cfg.scale for k in h}
        if bar is not None:
            bar.update()
        if j % 50 == 0 or j == cfg.depth - 1:
            if not all(torch.isfinite(t).all() for t in h.values()):
                raise LissaDivergedError(
                    f"LiSSA diverged at step {j} of repetition {r}: increase scale ({cfg.scale}) above the "
                    "largest Hessian eigenvalue, or increase damping")
    return {k: t / cfg.scale * v_scale for k, t in h.items()}  # * 1.0 in fp32: unchanged


def lissa(obj: Objective, v: Params, sample_batch: Callable[[np.random.Generator], Batch], cfg: LissaConfig,
          progress: bool = True, estimates: list[Params] | None = None) -> LissaResult:
    """LiSSA estimate of (H + damping * scale * I)^-1 v, ``cfg.repetitions`` independent times
    (here, one after the other; ``estimates`` given: the repetitions computed elsewhere, combined here)."""
    if estimates is None:
        estimates = []
        bar = tqdm(total=cfg.depth * cfg.repetitions, desc="lissa", disable=not progress, leave=False)
        for r in range(cfg.repetitions):
            estimates.append(lissa_repetition(obj, v, sample_batch, cfg, r, bar))
        bar.close()
    mean = {k: sum(e[k] for e in estimates) / len(estimates) for k in v}
    diag = lissa_diagnostic(estimates)
    if diag["agree"] is False:
        warnings.warn(
            f"LiSSA repetitions disagree: pairwise cosines {diag['pairwise_cosine']}, the mean holds "
            f"{100 * diag['energy_share']:.0f}% of the energy; influence scores are not reproducible", stacklevel=2)
    return LissaResult(mean, estimates, diag)


def score_influence(store: ScenarioStore | str | Path, checkpoint, cfg: LissaConfig | None = None,
                    engine: str = "jvp", params: str = "all", val_filter: str | None = None,
                    limit: int | None = None, batch_size: int = 16, split: str = "train", constant: str = "error",
                    progress: bool = True, device: str | torch.device = "auto",
                    precision: str = "fp32", *, backend: str = "local", workers: int = 1,
                    address: str | None = None, threads: int = 1) -> ScoreTable:
    """Influence score table of the training scenarios under one checkpoint (on ``device``).

    ``backend`` / ``workers`` / ``address`` (with ``workers > 1`` or ``backend="ray"``): LiSSA's
    repetitions (its cost: depth x repetitions Hessian-vector products, sequential within a
    repetition) run as ``parallel.task_map`` jobs, one per repetition, and then the dot pass
    ``g_i . H^-1 g_val`` over the training rows as ``workers`` jobs, each a block of whole batches;
    ``threads`` torch threads per job. g_val is computed once, here. The scores do not depend on the
    backend, and equal the one-process scores bit for bit at the same threads."""
    from gradcurriculum.devices import resolve_device
    from gradcurriculum.planner.model import forward_ad_safe
    from gradcurriculum.valuation.checkpoints import LoadedCheckpoint, load_checkpoint
    from gradcurriculum.valuation.tracin import batches, planner_objective, validation_rows

    t0 = time.perf_counter()
    cfg = cfg or LissaConfig()
    check_precision(engine, precision)
    if precision != "fp32" and cfg.hvp == "fwd-rev":
        raise ValueError(f"LiSSA hvp 'fwd-rev' cannot run under {precision} autocast (forward-mode AD of autocast's "
                         "backward mixes bf16 and fp32 matmul operands); use hvp 'rev-rev' (--hvp rev-rev) or "
                         "precision fp32")
    device = resolve_device(device)
    store = store if isinstance(store, ScenarioStore) else ScenarioStore(store)
    ck = checkpoint if isinstance(checkpoint, LoadedCheckpoint) else load_checkpoint(checkpoint, store)
    ck.model.to(device)
    all_train = store.rows(split)
    rows = all_train if limit is None else all_train[:limit]
    if len(rows) == 0:
        raise ScoreError(f"no {split!r} scenarios to score in {store.root}")
    val_rows = validation_rows(store, val_filter)
    model = ck.model.eval()
    with forward_ad_safe(), contextlib.ExitStack() as session:
        obj = planner_objective(model, params, precision=precision)
        g_val, _ = mean_gradient(obj, batches(store, val_rows, batch_size, "g_val", progress, device))

        sample = training_sampler(store, all_train, cfg.batch_size, device)
        estimates = None
        if backend == "ray":  # one Ray instance for both maps (repetitions, then dots), not two start-ups
            from gradcurriculum.parallel import ray_session

            session.enter_context(ray_session(address, workers * threads))
        if backend != "local" or workers > 1:  # the repetitions are independent: one task each
            from gradcurriculum.parallel import task_map

            job = {"model": copy.deepcopy(model).cpu(), "store": str(store.root), "params": params,
                   "precision": precision, "g_val": {k: t.cpu() for k, t in g_val.items()}, "cfg": cfg,
                   "device": str(device), "all_train": all_train}
            with task_map(backend, min(workers, cfg.repetitions), address, shared=job, torch_threads=threads,
                          **_placement(backend, device)) as imap:
                estimates = [{k: t.to(device) for k, t in e.items()}
                             for e in tqdm(imap(_repetition_task, range(cfg.repetitions)), total=cfg.repetitions,
                                           desc="lissa repetitions", disable=not progress, leave=False)]
        res = lissa(obj, g_val, sample, cfg, progress, estimates)
        if backend != "local" or workers > 1:  # the dot pass: one task per block of whole batches
            scores = _sharded_dots(model, store, rows, res.ihvp, workers, backend, address, threads, device,
                                   engine=engine, params=params, precision=precision, batch_size=batch_size,
                                   progress=progress)
        else:
            train = batches(store, rows, batch_size, f"influence[{engine}]", progress, device)
            scores = all_dots(obj, res.ihvp, train, engine)
    meta = {
        "method": "influence-lissa" if params == "all" else f"influence-lissa-{params}",
        "direction": DIRECTION, "engine": engine, "params": params, "device": str(device), "precision": precision,
        "lissa": asdict(cfg),
        "lissa_diagnostic": res.diagnostic, "checkpoints": [ck.provenance(1.0)],
        "dataset": str(store.root), "dataset_hash": store.content_hash, "split": split,
        "val_filter": val_filter, "num_val": int(len(val_rows)), "limit": limit,
        "wall_time_s": round(time.perf_counter() - t0, 3),
    }
    return make_table(store.scenario_ids[rows], scores, meta, None, constant)


def _repetition_task(r: int, job: dict) -> Params:
    """One LiSSA repetition in a worker: the model, g_val and the store come from the map's shared job."""
    from gradcurriculum.devices import resolve_device
    from gradcurriculum.planner.model import forward_ad_safe
    from gradcurriculum.valuation.tracin import planner_objective

    cfg, device = job["cfg"], resolve_device(job["device"])
    store, all_train = ScenarioStore(job["store"]), job["all_train"]
    model = job["model"].to(device).eval()
    v = {k: t.to(device) for k, t in job["g_val"].items()}

    sample = training_sampler(store, all_train, cfg.batch_size, device)
    with forward_ad_safe():
        obj = planner_objective(model, job["params"], precision=job["precision"])
        return {k: t.cpu() for k, t in lissa_repetition(obj, v, sample, cfg, r).items()}


def _placement(backend: str, device: torch.device) -> dict:
    """task_map keywords for tasks that run the planner on ``device``: a GPU each on a Ray cluster,
    and spawned (not forked) local workers when CUDA is in use (CUDA cannot be forked)."""
    cuda = device.type == "cuda"
    return {"gpus_per_task": 1 if cuda and backend == "ray" else 0, "start": "spawn" if cuda else "fork"}


def _sharded_dots(model, store: ScenarioStore, rows: np.ndarray, ihvp: Params, workers: int, backend: str,
                  address: str | None, threads: int, device: torch.device, **options) -> np.ndarray:
    """``g_i . H^-1 g_val`` for ``rows`` as ``workers`` tasks, each a block of whole batches
    (``tracin.shard_rows``), so every batch holds the scenarios it holds in one pass and, at the same
    threads, the scores equal the one-pass scores bit for bit whatever the backend."""
    from gradcurriculum.parallel import task_map
    from gradcurriculum.valuation.tracin import shard_rows

    n = max(1, min(workers, -(-len(rows) // options["batch_size"])))  # no empty block
    blocks = [shard_rows(rows, (i, n), options["batch_size"]) for i in range(n)]
    job = {"model": copy.deepcopy(model).cpu(), "store": str(store.root), "ihvp": {k: t.cpu() for k, t in ihvp.items()},
           "device": str(device), **options}
    with task_map(backend, n, address, shared=job, torch_threads=threads, **_placement(backend, device)) as imap:
        parts = list(tqdm(imap(_dots_task, blocks), total=n, desc=f"influence[{options['engine']}] blocks",
                          disable=not options["progress"], leave=False))
    return np.concatenate(parts)


def _dots_task(rows: np.ndarray, job: dict) -> np.ndarray:
    """One block of the dot pass in a worker: ``g_i . H^-1 g_val`` for its rows."""
    from gradcurriculum.devices import resolve_device
    from gradcurriculum.planner.model import forward_ad_safe
    from gradcurriculum.valuation.tracin import batches, planner_objective

    device = resolve_device(job["device"])
    model = job["model"].to(device).eval()
    v = {k: t.to(device) for k, t in job["ihvp"].items()}
    with forward_ad_safe():
        obj = planner_objective(model, job["params"], precision=job["precision"])
        return all_dots(obj, v, batches(ScenarioStore(job["store"]), rows, job["batch_size"], device=device),
                        job["engine"])
