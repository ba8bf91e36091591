"""Planners the closed loop can drive: a small Protocol, GameFormer and the reference planners.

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

from gradcurriculum.planner.baselines import (
    RidgeFitError,
    RidgeModel,
    constant_acceleration_plan,
    constant_velocity_plan,
    fit_ridge_on_split,
    route_following_plan,
)
from gradcurriculum.scenario.batch import ScenarioBatch
from gradcurriculum.scenario.contract import NUM_FUTURE, NUM_NEIGHBORS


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


def batch_arrays(batch: ScenarioBatch) -> dict[str, np.ndarray]:
    """The batch's fields as numpy arrays (what ``planner.baselines`` reads); no copy on the CPU."""
    return {name: t.detach().cpu().numpy() for name, t in batch.items() if name != "index"}


class ConstantVelocityPlanner:
    """Keeps the present velocity vector for 8 s (straight line, no braking): the naive anchor.

    The same function the open-loop baseline is scored with (``planner.baselines.constant_velocity_plan``).
    """

    name = "constant-velocity"

    def plan(self, batch: ScenarioBatch, context: PlanContext | None = None) -> np.ndarray:
        return constant_velocity_plan(batch_arrays(batch))


class ConstantAccelerationPlanner:
    """Holds the present speed, acceleration and yaw rate (``planner.baselines.constant_acceleration_plan``)."""

    name = "constant-acceleration"

    def plan(self, batch: ScenarioBatch, context: PlanContext | None = None) -> np.ndarray:
        return constant_acceleration_plan(batch_arrays(batch))


class RouteFollowingPlanner:
    """The recipe's plan anchor alone: steering onto the route (``planner.baselines.route_following_plan``)."""

    name = "route-following"

    def plan(self, batch: ScenarioBatch, context: PlanContext | None = None) -> np.ndarray:
        return route_following_plan(batch_arrays(batch))


class RidgePlanner:
    """A fitted ridge regression of the residual over constant velocity (``planner.baselines.RidgeModel``)."""

    name = "ridge"

    def __init__(self, model: RidgeModel):
        self.model = model

    @classmethod
    def load(cls, path: str | Path) -> RidgePlanner:
        """From a ``RidgeModel.save`` file (e.g. a grid's ``baselines/ridge.npz``)."""
        try:
            return cls(RidgeModel.load(path))
        except ValueError as e:
            raise ClosedLoopError(str(e)) from None

    @classmethod
    def fit_on_store(cls, data_dir: str | Path, split: str = "train") -> RidgePlanner:
        """Fitted on one split of a store (its training split: never the split it is then driven on)."""
        from gradcurriculum.scenario.store import ScenarioStore

        try:
            return cls(fit_ridge_on_split(ScenarioStore(data_dir), split))
        except RidgeFitError as e:
            raise ClosedLoopError(f"the ridge planner cannot be fitted: {e}") from None

    def plan(self, batch: ScenarioBatch, context: PlanContext | None = None) -> np.ndarray:
        return self.model.predict(batch_arrays(batch))


PLANNERS = {"gameformer": GameFormerPlanner, "expert": ExpertReplayPlanner,
            "constant-velocity": ConstantVelocityPlanner, "constant-acceleration": ConstantAccelerationPlanner,
            "route-following": RouteFollowingPlanner, "ridge": RidgePlanner}
UNFITTED_REFERENCES = ("expert", "constant-velocity", "constant-acceleration", "route-following")  # from nothing


def baseline_planners(ridge: RidgeModel | None = None) -> dict[str, Planner]:
    """The closed-loop planner of every ``planner.baselines`` baseline, by baseline name.

    ``ridge`` (a fitted ``RidgeModel``) adds the ridge; without it the ridge is left out.
    """
    out: dict[str, Planner] = {"constant_velocity": ConstantVelocityPlanner(),
                               "constant_acceleration": ConstantAccelerationPlanner(),
                               "route_following": RouteFollowingPlanner()}
    if ridge is not None:
        out["ridge"] = RidgePlanner(ridge)
    return out


def resolve_planner(ckpt_or_planner, planner: str | None = None, data: str | Path | None = None) -> Planner:
    """A Planner from a checkpoint path, a network, a Planner, or a reference planner's name.

    ``planner="ridge"`` takes a ``RidgeModel``, a ridge ``.npz`` path, or (neither given) fits
    on the ``train`` split of the store ``data``.
    """
    if planner in UNFITTED_REFERENCES:
        return PLANNERS[planner]()
    if planner == "ridge":
        return _ridge_planner(ckpt_or_planner, data)
    if planner not in (None, "gameformer"):
        raise ClosedLoopError(f"unknown planner {planner!r}; known: {', '.join(PLANNERS)}")
    if isinstance(ckpt_or_planner, (str, Path)):
        return GameFormerPlanner.from_checkpoint(ckpt_or_planner)
    if isinstance(ckpt_or_planner, torch.nn.Module):
        return GameFormerPlanner(ckpt_or_planner)
    if ckpt_or_planner is not None and hasattr(ckpt_or_planner, "plan"):
        return ckpt_or_planner
    raise ClosedLoopError(f"not a planner, network or checkpoint path: {ckpt_or_planner!r}")


def _ridge_planner(model_or_path, data: str | Path | None) -> RidgePlanner:
    if isinstance(model_or_path, RidgeModel):
        return RidgePlanner(model_or_path)
    if isinstance(model_or_path, (str, Path)):
        return RidgePlanner.load(model_or_path)
    if model_or_path is None and data is not None:
        return RidgePlanner.fit_on_store(data)
    raise ClosedLoopError("the ridge planner needs a fitted model: a RidgeModel, a ridge .npz file (--ckpt), "
                          "or a store to fit on (its train split)")
