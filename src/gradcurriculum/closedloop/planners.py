"""Planners the closed loop can drive: a small Protocol and three implementations.

A planner maps a ``ScenarioBatch`` of B scenarios (the contract's features, built by
``scenario.features.extract_features`` from the simulated state) to B trajectories
(B, 80, 3): x, y [m], yaw [rad] of the ego rear axle at t + 0.1 ... t + 8.0 s in the ego
frame of the present. ``context`` carries what only reference planners may look at (the
logged expert future); a learned planner must ignore it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from gradcurriculum.scenario.batch import ScenarioBatch
from gradcurriculum.scenario.contract import DT_S, NUM_FUTURE, NUM_NEIGHBORS, NUM_PAST


@dataclass
class PlanContext:
    """What the loop knows besides the features (for reference planners only)."""

    time_s: float  # [s] since the scenario's present
    ego_pose: np.ndarray  # (B, 3) ego rear-axle pose in the local map frame
    expert_future: np.ndarray  # (B, 80, 3) the logged expert's next 8 s in the current ego frame
    scenario_ids: list[str]


@runtime_checkable
class Planner(Protocol):
    name: str

    def plan(self, batch: ScenarioBatch, context: PlanContext | None = None) -> np.ndarray:
        """(B, 80, 3) ego-frame trajectories, float64."""


class ClosedLoopError(ValueError):
    """A planner or a store that the closed loop cannot run (names what and why)."""


class GameFormerPlanner:
    """A GameFormer network (e.g. from a checkpoint) as a closed-loop planner."""

    name = "gameformer"

    def __init__(self, model: torch.nn.Module, where: str = "planner"):
        config = getattr(model, "config", None)
        if config is not None:
            if config.horizon < NUM_FUTURE:
                raise ClosedLoopError(
                    f"{where}: plans {config.horizon} steps; the simulator's features and tracker need "
                    f"{NUM_FUTURE} (8 s at 10 Hz)")
            if config.num_predicted > NUM_NEIGHBORS:
                raise ClosedLoopError(
                    f"{where}: predicts {config.num_predicted} neighbours; the simulator's features hold "
                    f"{NUM_NEIGHBORS}")
        self.model = model.eval()
        self.where = where

    @classmethod
    def from_checkpoint(cls, ckpt: str | Path) -> GameFormerPlanner:
        from gradcurriculum.training.checkpoint import load_planner

        model, _meta = load_planner(ckpt)
        return cls(model, where=str(ckpt))

    @torch.no_grad()
    def plan(self, batch: ScenarioBatch, context: PlanContext | None = None) -> np.ndarray:
        try:
            out = self.model(batch)
        except RuntimeError as e:
            raise ClosedLoopError(
                f"{self.where}: the network does not accept the simulator's features "
                f"({str(e).splitlines()[0]})") from None
        plan = out.plan.double().cpu().numpy()
        if plan.shape[1:] != (NUM_FUTURE, 3) and plan.shape[1] > NUM_FUTURE:
            plan = plan[:, :NUM_FUTURE]
        return plan


class ExpertReplayPlanner:
    """Plans the logged expert's next 8 s (nuPlan's log-future planner): the anchor near the maximum."""

    name = "expert"

    def plan(self, batch: ScenarioBatch, context: PlanContext | None = None) -> np.ndarray:
        if context is None:
            raise ClosedLoopError("the expert replay planner needs the loop's PlanContext")
        return np.array(context.expert_future, dtype=np.float64)


class ConstantVelocityPlanner:
    """Keeps the present velocity vector for 8 s (straight line, no braking): the naive anchor."""

    name = "constant-velocity"

    def plan(self, batch: ScenarioBatch, context: PlanContext | None = None) -> np.ndarray:
        now = batch.ego_past[:, NUM_PAST - 1].double().cpu().numpy()  # (B, 7) present row
        vx, vy = now[:, 3], now[:, 4]  # body frame [m/s]
        t = DT_S * np.arange(1, NUM_FUTURE + 1)
        yaw = np.arctan2(vy, np.maximum(vx, 1e-6)) * (np.hypot(vx, vy) > 0.1)
        out = np.zeros((len(now), NUM_FUTURE, 3))
        out[..., 0] = vx[:, None] * t
        out[..., 1] = vy[:, None] * t
        out[..., 2] = yaw[:, None]
        return out


PLANNERS = {"gameformer": GameFormerPlanner, "expert": ExpertReplayPlanner,
            "constant-velocity": ConstantVelocityPlanner}


def resolve_planner(ckpt_or_planner, planner: str | None = None) -> Planner:
    """A Planner from a checkpoint path, a network, a Planner, or a reference planner's name."""
    if planner in ("expert", "constant-velocity"):
        return PLANNERS[planner]()
    if planner not in (None, "gameformer"):
        raise ClosedLoopError(f"unknown planner {planner!r}; known: {', '.join(PLANNERS)}")
    if isinstance(ckpt_or_planner, (str, Path)):
        return GameFormerPlanner.from_checkpoint(ckpt_or_planner)
    if isinstance(ckpt_or_planner, torch.nn.Module):
        return GameFormerPlanner(ckpt_or_planner)
    if ckpt_or_planner is not None and hasattr(ckpt_or_planner, "plan"):
        return ckpt_or_planner
    raise ClosedLoopError(f"not a planner, network or checkpoint path: {ckpt_or_planner!r}")
