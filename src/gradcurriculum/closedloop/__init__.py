"""Closed-loop evaluation in the embedded simulator (nuPlan-style, non-reactive and reactive agents).

    from gradcurriculum.closedloop import evaluate_closed_loop
    res = evaluate_closed_loop("runs/x/best.ckpt", "data/synth", agents="reactive", limit=64, workers=2)
    res.aggregate["cls_r"], res.rows  # score 0-100, one row per scenario

- ``scenarios``: restart a stored synthetic scenario from its simulator spec;
- ``simulation``: the 10 Hz loop (features -> planner -> tracker -> agents);
- ``controller``: kinematic bicycle with actuator limits and an LQR path tracker;
- ``planners``: the ``Planner`` Protocol, GameFormer, expert log replay, and the baselines
  (constant velocity, constant acceleration, ridge; ``planner.baselines``);
- ``metrics``: nuPlan's closed-loop metrics and score (formulas in its docstring);
- ``evaluate``: the public entry point, in parallel processes;
- ``animation``: a GIF (or PNG frames) of one rollout.
"""

from gradcurriculum.closedloop.evaluate import ClosedLoopResult, evaluate_closed_loop, evaluate_scenarios
from gradcurriculum.closedloop.planners import (
    ClosedLoopError,
    ConstantAccelerationPlanner,
    ConstantVelocityPlanner,
    ExpertReplayPlanner,
    GameFormerPlanner,
    PlanContext,
    Planner,
    RidgePlanner,
    baseline_planners,
)
from gradcurriculum.closedloop.scenarios import ClosedLoopScenario, scenarios_from_specs, scenarios_from_store
from gradcurriculum.closedloop.simulation import ClosedLoopRollout, ClosedLoopWorld, run_closed_loop

__all__ = ["ClosedLoopError", "ClosedLoopResult", "ClosedLoopRollout", "ClosedLoopScenario", "ClosedLoopWorld",
           "ConstantAccelerationPlanner", "ConstantVelocityPlanner", "ExpertReplayPlanner", "GameFormerPlanner",
           "PlanContext", "Planner", "RidgePlanner", "animate_rollout", "baseline_planners", "evaluate_closed_loop",
           "evaluate_scenarios", "run_closed_loop", "scenarios_from_specs", "scenarios_from_store"]


def animate_rollout(rollout, out_path, **kwargs):
    """See ``closedloop.animation.animate_rollout`` (imports matplotlib only when called)."""
    from gradcurriculum.closedloop.animation import animate_rollout as _animate

    return _animate(rollout, out_path, **kwargs)
