"""Closed-loop evaluation in SUMO (nuPlan-style, non-reactive and reactive agents).

    from gradcurriculum.closedloop import evaluate_closed_loop
    res = evaluate_closed_loop("runs/x/best.ckpt", "data/sumo", agents="reactive", limit=64, workers=2)
    res.aggregate["cls_r"], res.rows  # score 0-100, one row per scenario

- ``scenarios``: which stores can be re-simulated (SUMO stores) and their windows;
- ``simulation``: the 10 Hz loop (features -> planner -> tracker -> agents) and its rollout;
- ``sumo_loop``: SUMO windows restarted at their present: the log, the SUMO world, live SUMO agents;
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
from gradcurriculum.closedloop.scenarios import scenarios_from_store
from gradcurriculum.closedloop.simulation import ClosedLoopRollout, ClosedLoopWorld, run_closed_loop
from gradcurriculum.closedloop.sumo_loop import SumoScenario

__all__ = ["ClosedLoopError", "ClosedLoopResult", "ClosedLoopRollout", "ClosedLoopWorld",
           "ConstantAccelerationPlanner", "ConstantVelocityPlanner", "ExpertReplayPlanner", "GameFormerPlanner",
           "PlanContext", "Planner", "RidgePlanner", "SumoScenario", "animate_rollout", "baseline_planners",
           "evaluate_closed_loop", "evaluate_scenarios", "run_closed_loop", "scenarios_from_store"]


def animate_rollout(rollout, out_path, **kwargs):
    """See ``closedloop.animation.animate_rollout`` (imports matplotlib only when called)."""
    from gradcurriculum.closedloop.animation import animate_rollout as _animate

    return _animate(rollout, out_path, **kwargs)
