"""One run of the grid: what a worker needs (``RunSpec``), what it reports (``RunOutcome``), and
``execute_run``, which trains it (or skips it when DONE, or resumes it) and never raises."""

from __future__ import annotations

import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from gradcurriculum.experiments.grid.closed_loop import closed_loop_metrics
from gradcurriculum.experiments.grid.config import GridConfig, GridError
from gradcurriculum.experiments.methods import build_weighting, get_method
from gradcurriculum.io import write_text_atomic


@dataclass
class RunSpec:
    """Everything a worker needs for one run (plain data, so it pickles to any process or node)."""

    method: str
    seed: int
    run_dir: str
    train_overrides: list[str]
    score_files: dict[str, str]  # score name -> parquet path
    data: str
    e_warm: int
    e_ramp: int
    w_max: float
    mechanism: str
    spl_start_fraction: float
    threads: int
    # (limit, horizon [s], replan every N steps, agent modes)
    closed_loop: tuple[int, float, int, tuple[str, ...]] | None = None
    closed_loop_logs: str | None = None  # folder of re-simulated SUMO logs, shared by the grid's runs


@dataclass
class RunOutcome:
    method: str
    seed: int
    status: str  # done | skipped | failed
    wall_s: float
    error: str | None = None


def run_dir_of(out: str | Path, method: str, seed: int) -> Path:
    return Path(out) / method / f"seed={seed}"


def execute_run(spec: RunSpec) -> RunOutcome:
    """Train one run (or skip it if DONE, or resume it); never raises: failures are outcomes."""
    import torch

    from gradcurriculum.config import load_config
    from gradcurriculum.curriculum.schedule import Schedule
    from gradcurriculum.scenario.store import ScenarioStore
    from gradcurriculum.training import train

    t0 = time.time()
    run_dir = Path(spec.run_dir)
    failed = run_dir / "FAILED"
    try:
        torch.set_num_threads(spec.threads)
        store = ScenarioStore(spec.data)
        if (run_dir / "DONE").exists():
            closed_loop_metrics(spec, run_dir, store)
            return RunOutcome(spec.method, spec.seed, "skipped", 0.0)
        scores = {name: read_score_norm(path, store) for name, path in spec.score_files.items()}
        weighting = build_weighting(get_method(spec.method), scores, Schedule(spec.e_warm, spec.e_ramp, spec.w_max),
                                    spec.mechanism, seed=spec.seed, spl_start_fraction=spec.spl_start_fraction,
                                    manifest=store.manifest)
        cfg = load_config("paper", [*spec.train_overrides, f"data={spec.data}", f"out={run_dir}",
                                    f"seed={spec.seed}", f"weighting={spec.mechanism}", "progress_bar=false"])
        failed.unlink(missing_ok=True)
        train(cfg, weighting)
        closed_loop_metrics(spec, run_dir, store)
        return RunOutcome(spec.method, spec.seed, "done", time.time() - t0)
    except Exception as e:  # noqa: BLE001 - a failed run is reported, the grid goes on
        message = f"{type(e).__name__}: {e}"
        try:
            write_text_atomic(failed, message + "\n\n" + traceback.format_exc())
        except OSError:
            pass
        return RunOutcome(spec.method, spec.seed, "failed", time.time() - t0, message)



def _spec(cfg: GridConfig, method: str, seed: int, score_files: dict[str, str], run_dir: Path | None = None) -> RunSpec:
    closed_loop = (cfg.closed_loop_limit, cfg.closed_loop_horizon_s, cfg.closed_loop_replan_every,
                   tuple(cfg.closed_loop_agents)) if cfg.closed_loop else None
    return RunSpec(method, seed, str(run_dir or run_dir_of(cfg.out, method, seed)), list(cfg.train), score_files,
                   str(cfg.data), cfg.e_warm, cfg.e_ramp, cfg.w_max, cfg.mechanism, cfg.spl_start_fraction,
                   cfg.threads_per_run, closed_loop, str(closed_loop_log_dir(cfg.out)))


def closed_loop_log_dir(out: str | Path) -> Path:
    """Where a grid keeps the re-simulated logs of its SUMO closed-loop windows (``sumo_loop.simulate_log``)."""
    return Path(out) / "closed_loop_logs"


def read_score_norm(path: str | Path, store) -> pd.Series:
    """``score_norm`` of a score file, by scenario_id in store order, checked before a curriculum sees it.

    Read through ``load_scores`` (format, NaN scores, coverage of the training split); ``score_norm``
    must be present, finite and in [0, 1]. Any problem is a ``GridError`` naming the file.
    """
    import numpy as np

    from gradcurriculum.valuation.scores import load_scores

    try:
        table = load_scores(path, store)
    except ValueError as e:  # ScoreError and its subclasses: their messages name the file
        raise GridError(str(e) if str(path) in str(e) else f"score file {path}: {e}") from None
    if "score_norm" not in table.frame.columns:
        raise GridError(f"score file {path}: column 'score_norm' is missing (columns: {list(table.frame.columns)})")
    norm = table.series("score_norm").astype(np.float64)
    bad = ~(np.isfinite(norm.to_numpy()) & (norm.to_numpy() >= 0) & (norm.to_numpy() <= 1))
    if bad.any():
        raise GridError(f"score file {path}: column 'score_norm' must be finite and in [0, 1]; {int(bad.sum())} "
                        f"value(s) are not, e.g. {norm[bad].head(3).to_dict()}")
    return norm

