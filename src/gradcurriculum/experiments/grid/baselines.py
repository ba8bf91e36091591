"""The reference planners (constant velocity, constant acceleration, ridge: ``planner.baselines``) on the
grid's store, open and closed loop, computed once per store. They are not methods: they never enter
results.parquet or the paired statistics; the report draws them as reference rows and lines."""

from __future__ import annotations

import json
import time
import traceback
from pathlib import Path

import pandas as pd

from gradcurriculum.experiments.grid.closed_loop import _can_resimulate, closed_loop_scores, driven
from gradcurriculum.experiments.grid.config import METRICS, GridConfig
from gradcurriculum.experiments.grid.launch import parallelism
from gradcurriculum.experiments.grid.results import write_table
from gradcurriculum.experiments.grid.runs import closed_loop_log_dir
from gradcurriculum.io import write_json_atomic, write_text_atomic

BASELINES_DIR = "baselines"
BASELINE_SPLIT, BASELINE_TRAIN_SPLIT = "val", "train"
# Results metric -> key of evaluate_baselines' metrics (the open-loop METRICS; baselines have no loss).
BASELINE_METRICS = {name: key.removeprefix("val_") for name, key in METRICS.items() if name != "val_loss"}


def _closed_loop_settings(cfg: GridConfig, store) -> dict | None:
    """What the baselines' closed loop runs with; None when the grid drives no closed loop on this store."""
    if not cfg.closed_loop or not _can_resimulate(store):
        return None
    return {"split": BASELINE_SPLIT, "limit": int(cfg.closed_loop_limit),
            "horizon_s": float(cfg.closed_loop_horizon_s), "replan_every": int(cfg.closed_loop_replan_every),
            "agents": list(cfg.closed_loop_agents)}


def _read_baselines(path: Path, content_hash: str) -> dict | None:
    """The recorded baselines of this very store (same content hash), or None."""
    if not path.exists():
        return None
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return doc if isinstance(doc, dict) and doc.get("content_hash") == content_hash else None


def _ridge_of(folder: Path, doc: dict | None, store):
    """The saved ridge when ``doc`` is this store's record, else one fitted on the training split and
    saved; None when the training split is too small (a stale file is then removed)."""
    from gradcurriculum.planner.baselines import RidgeFitError, RidgeModel, fit_ridge_on_split

    path = folder / "ridge.npz"
    if doc is not None and path.exists():
        try:
            return RidgeModel.load(path)
        except ValueError:
            pass  # unreadable: fit again
    try:
        ridge = fit_ridge_on_split(store, BASELINE_TRAIN_SPLIT)
    except RidgeFitError:
        path.unlink(missing_ok=True)
        return None
    ridge.save(path)
    return ridge


def baseline_closed_loop(cfg: GridConfig, ridge=None, workers: int | None = None) -> dict[str, dict[str, float]]:
    """{baseline: cls_nr, cls_r, collision_rate_nr, ...} on the grid's closed-loop scenarios and settings.

    The scenarios are split in one chunk per worker (a scenario's result depends on neither); ``workers``
    defaults to the grid's parallelism.
    """
    from gradcurriculum.closedloop import baseline_planners, evaluate_scenarios, scenarios_from_store

    scenarios = scenarios_from_store(cfg.data, BASELINE_SPLIT, cfg.closed_loop_limit or None)
    workers = max(1, min(workers or parallelism(cfg), len(scenarios)))
    chunk = -(-len(scenarios) // workers)  # ceil(n / workers) scenarios per chunk
    out: dict[str, dict[str, float]] = {}
    for name, planner in baseline_planners(ridge).items():
        out[name] = {}
        for agents, suffix in driven(cfg.closed_loop_agents):
            agg = evaluate_scenarios(scenarios, planner, agents, cfg.closed_loop_horizon_s, workers=workers,
                                     progress=False, replan_every=cfg.closed_loop_replan_every,
                                     batch_size=chunk, log_cache=closed_loop_log_dir(cfg.out)).aggregate
            out[name] |= closed_loop_scores(agg, suffix)
    return out


def baselines_table(doc: dict) -> pd.DataFrame:
    """The tidy table of a baselines record: one row per baseline x metric, the grid's metric names."""
    rows = []
    for name, metrics in doc.get("metrics", {}).items():
        rows += [{"baseline": name, "metric": metric, "value": float(metrics[key])}
                 for metric, key in BASELINE_METRICS.items() if key in metrics]
        rows += [{"baseline": name, "metric": metric, "value": float(value)}
                 for metric, value in doc.get("closed_loop_metrics", {}).get(name, {}).items()]
    return pd.DataFrame(rows, columns=["baseline", "metric", "value"])


def grid_baselines(cfg: GridConfig, workers: int | None = None) -> pd.DataFrame:
    """The reference planners of ``planner.baselines`` on the grid's store, computed once per store.

    Writes ``<out>/baselines/metrics.json`` (validation metrics, the ridge's lambda, the store's
    content hash, closed-loop scores and their settings), ``<out>/baselines/ridge.npz`` and the
    tidy ``<out>/baselines.parquet``. A record of the same store is reused; the closed loop
    (SUMO stores, ``closed_loop=True``) is rerun only when its settings changed, on ``workers`` processes
    (``baseline_closed_loop``).
    """
    from gradcurriculum.scenario.store import ScenarioStore
    from gradcurriculum.training.evaluate import evaluate_baselines

    store = ScenarioStore(cfg.data)
    folder = Path(cfg.out) / BASELINES_DIR
    doc = _read_baselines(folder / "metrics.json", store.content_hash)
    closed = _closed_loop_settings(cfg, store)
    open_loop_needed = doc is None
    closed_loop_needed = closed is not None and (doc is None or doc.get("closed_loop") != closed)
    if open_loop_needed or closed_loop_needed:
        t0 = time.time()
        ridge = _ridge_of(folder, doc, store)
        if open_loop_needed:
            # without a ridge (too few training scenarios) evaluate_baselines records why in info["skipped"]
            metrics, info = evaluate_baselines(store, BASELINE_SPLIT, BASELINE_TRAIN_SPLIT, ridge=ridge)
            doc = {"store": str(store.root), "content_hash": store.content_hash, "split": BASELINE_SPLIT,
                   "train_split": BASELINE_TRAIN_SPLIT, "metrics": metrics, "info": info,
                   "closed_loop": None, "closed_loop_metrics": {}, "wall_s": {}}
            doc["wall_s"]["open_loop"] = time.time() - t0
        if closed_loop_needed:
            t1 = time.time()
            doc["closed_loop_metrics"] = baseline_closed_loop(cfg, ridge, workers)
            doc["closed_loop"] = closed
            doc.setdefault("wall_s", {})["closed_loop"] = time.time() - t1
        write_json_atomic(folder / "metrics.json", doc)
    table = baselines_table(doc)
    write_table(table, Path(cfg.out) / "baselines.parquet")
    return table


def baselines_or_failure(cfg: GridConfig, workers: int | None = None) -> tuple[pd.DataFrame, str | None]:
    """``grid_baselines``, or (an empty table, the error) recorded in ``<out>/baselines/FAILED``: like a
    failed run, failed baselines do not stop the grid, and no stale ``baselines.parquet`` is left behind."""
    folder = Path(cfg.out) / BASELINES_DIR
    try:
        table = grid_baselines(cfg, workers)
    except Exception as e:  # noqa: BLE001 - reported, the grid goes on
        message = f"{type(e).__name__}: {e}"
        (Path(cfg.out) / "baselines.parquet").unlink(missing_ok=True)
        write_text_atomic(folder / "FAILED", message + "\n\n" + traceback.format_exc())
        return pd.DataFrame(columns=["baseline", "metric", "value"]), message
    (folder / "FAILED").unlink(missing_ok=True)
    return table, None

