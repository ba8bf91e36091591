"""``evaluate_closed_loop``: a planner over one split of a SUMO store, fanned out by the task map.

Windows run as ``parallel.task_map`` jobs (``workers`` local processes, forked where available, or Ray
tasks at ``address``), consumed in order, with a progress bar over windows: non-reactive, chunks of at most
``batch_size`` windows of any simulations (one planner call per step for the whole chunk); reactive, one
task per SUMO simulation (libsumo allows one simulation per process; see ``sumo_loop.evaluate_sumo``). The
job (planner, options) is sent once as the map's ``shared`` value. A window's result does not depend on its
chunk companions, the worker count or the backend (the planner runs in eval mode), so results are
deterministic.

``device``: the planner is loaded on the CPU and each worker moves a GameFormer network to the device
(``on_device``) with the loop's CPU batches; plans come back to the CPU. A CUDA device on the local pool
uses spawned workers (CUDA does not survive a fork); on Ray each task then asks for one GPU and uses the
one Ray gives it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
import torch
from tqdm import tqdm

from gradcurriculum.closedloop.metrics import aggregate
from gradcurriculum.closedloop.planners import (
    UNFITTED_REFERENCES,
    ClosedLoopError,
    GameFormerPlanner,
    Planner,
    resolve_planner,
)
from gradcurriculum.closedloop.scenarios import scenarios_from_store
from gradcurriculum.closedloop.simulation import AGENT_MODES
from gradcurriculum.devices import resolve_device

BATCH_SIZE = 16


@dataclass
class ClosedLoopResult:
    rows: pd.DataFrame  # one row per scenario (metrics.py's columns)
    aggregate: dict  # cls_nr | cls_r (0-100), collision_rate, progress, ...
    meta: dict = field(default_factory=dict)


class OnDevice:
    """A GameFormer planner whose network runs on ``device``: the simulator's CPU batches are moved there."""

    def __init__(self, planner: GameFormerPlanner, device: torch.device):
        self.inner, self.device, self.name = planner, device, planner.name
        planner.model.to(device)  # in place: the worker's own copy (the caller's one when workers <= 1)

    def plan(self, batch, context=None):
        return self.inner.plan(batch.to(self.device), context)


def on_device(planner: Planner, device: str | torch.device) -> Planner:
    """``planner`` driven on ``device``: a GameFormer network is moved there; reference planners
    (numpy) and the CPU are left as they are."""
    device = torch.device(device)
    if device.type == "cpu" or not isinstance(planner, GameFormerPlanner):
        return planner
    return OnDevice(planner, device)


def placement(backend: str, device: torch.device) -> tuple[str, float, str]:
    """(device each worker uses, GPUs per Ray task, local start method) for ``device`` on ``backend``."""
    if device.type != "cuda":
        return str(device), 0, "fork"
    if backend == "ray":
        return "cuda", 1, "fork"  # Ray makes the task's own GPU the only visible one, cuda:0
    return str(device), 0, "spawn"


def evaluate_scenarios(scenarios: list, planner: Planner, agents: str = "nonreactive", horizon_s: float = 15.0,
                       workers: int = 1, progress: bool = True, replan_every: int = 1, batch_size: int = BATCH_SIZE,
                       *, backend: str = "local", address: str | None = None, device: str | torch.device = "cpu",
                       log_cache: str | Path | None = None) -> ClosedLoopResult:
    """Closed-loop metrics of ``planner`` on SUMO windows (``sumo_loop.SumoScenario``, ``scenarios_from_store``).

    ``backend`` / ``address`` / ``workers``: ``parallel.task_map`` (a chunk of at most ``batch_size``
    windows, or reactive one SUMO simulation, per job); ``device``: where a GameFormer planner runs
    (``devices.resolve_device``); ``log_cache``: a folder for the re-simulated logs (``sumo_loop.simulate_log``).
    """
    if agents not in AGENT_MODES:
        raise ClosedLoopError(f"agents must be one of {AGENT_MODES}, got {agents!r}")
    from gradcurriculum.closedloop.sumo_loop import SumoScenario, evaluate_sumo

    bad = [type(sc).__name__ for sc in scenarios if not isinstance(sc, SumoScenario)]
    if bad:
        raise ClosedLoopError(f"the closed loop restarts SUMO windows (closedloop.scenarios_from_store), got {bad[0]}")
    name = getattr(planner, "name", type(planner).__name__)
    worker_device, gpus, start = placement(backend, resolve_device(device))
    # One torch thread per task unless the loop runs here alone, so every backend computes the same bits.
    threads = torch.get_num_threads() if backend == "local" and workers <= 1 else 1
    meta = {"agents": agents, "horizon_s": horizon_s, "replan_every": replan_every, "planner": name,
            "device": worker_device, "engine": "sumo"}
    with tqdm(total=len(scenarios), disable=not progress, desc=f"closed loop ({agents}, {name}, SUMO)",
              unit="scenario") as bar:
        rows = evaluate_sumo(scenarios, planner, agents, horizon_s, workers, replan_every, batch_size, bar,
                             backend=backend, address=address, device=worker_device, threads=threads,
                             gpus_per_task=gpus, start=start, log_cache=log_cache)
    df = pd.DataFrame(rows)
    return ClosedLoopResult(df, aggregate(df, agents), meta)


def evaluate_closed_loop(ckpt_or_planner, data_dir: str | Path, split: str = "val", agents: str = "nonreactive",
                         horizon_s: float = 15.0, limit: int | None = None, workers: int = 1, progress: bool = True,
                         planner: str | None = None, replan_every: int = 1, *, backend: str = "local",
                         address: str | None = None, device: str | torch.device = "cpu",
                         log_cache: str | Path | None = None) -> ClosedLoopResult:
    """Closed-loop evaluation of a checkpoint (path), a GameFormer network or a ``Planner`` on a store.

    ``planner="expert"`` / ``"constant-velocity"`` / ``"constant-acceleration"`` / ``"route-following"`` evaluate a
    reference planner instead (the checkpoint argument must then be None: it would be recorded
    but not used); ``planner="ridge"``
    the ridge baseline, from a ``RidgeModel`` or a ridge ``.npz`` path in the checkpoint
    argument, or fitted on the store's ``train`` split when that is None. Raises
    ``ClosedLoopError`` for a store that cannot be re-simulated (not a SUMO store: imported from real
    data) or a
    planner whose features do not match the simulator's, ``CheckpointError`` / ``StoreError``
    for unreadable inputs, ``devices.DeviceError`` for a device this machine lacks. ``backend`` /
    ``address`` / ``workers`` / ``device`` / ``log_cache``: ``evaluate_scenarios``; a checkpoint is loaded on
    the CPU.
    """
    resolve_device(device)  # a missing CUDA fails before anything is loaded
    if planner in UNFITTED_REFERENCES and ckpt_or_planner is not None:
        raise ClosedLoopError(f"planner {planner!r} is built from nothing and would ignore the checkpoint "
                              f"{ckpt_or_planner!r}; pass None")
    pl = resolve_planner(ckpt_or_planner, planner, data=data_dir)
    scenarios = scenarios_from_store(data_dir, split, limit)
    if isinstance(pl, GameFormerPlanner):
        from gradcurriculum.scenario.store import ScenarioStore
        from gradcurriculum.training.evaluate import check_store_for_planner

        try:
            check_store_for_planner(ScenarioStore(data_dir), pl.model.config, where="data")
        except ValueError as e:
            raise ClosedLoopError(f"{pl.where}: features do not match the simulator's: {e}") from None
    result = evaluate_scenarios(scenarios, pl, agents, horizon_s, workers, progress, replan_every,
                                backend=backend, address=address, device=device, log_cache=log_cache)
    result.meta.update(data=str(data_dir), split=split,
                       checkpoint=str(ckpt_or_planner) if isinstance(ckpt_or_planner, (str, Path)) else None)
    return result
