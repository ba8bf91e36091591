"""The closed loop: restart windows at their present, plan, track, advance the agents, at 10 Hz.

A world (``ClosedLoopWorld``; the SUMO one is ``sumo_loop.SumoWorld``) holds B windows restarted at their
present with their *log*: the expert ego and every agent to t = horizon + 8 s. ``run(planner)`` then, from
t = 0 (the present), every 0.1 s step:

1. builds the features from the simulated state with the one feature builder
   (``scenario.features.extract_features``; 21 history frames: the log's for t <= 0, the simulated states
   after; the future part of the scene is padding, never planner input). At step 0 they are the stored
   window's features exactly;
2. lets the planner plan (B, 80, 3) for all active windows at once (every ``replan_every`` steps; 1 = every
   step, nuPlan's default and ours);
3. turns the latest plan into acceleration and steering with the tracker (``controller.track``) and
   advances the ego 0.1 s on the kinematic bicycle;
4. advances the agents: *non-reactive*, they replay the log; *reactive*, the simulator drives them and
   they react to the ego.

A window ends at ``horizon_s`` or where the logged expert leaves the simulation, whichever is first
(``ClosedLoopRollout.t``). What a world must provide is listed on ``ClosedLoopWorld``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gradcurriculum.closedloop import controller
from gradcurriculum.closedloop.planners import PlanContext, Planner
from gradcurriculum.scenario.batch import ScenarioBatch
from gradcurriculum.scenario.contract import DT_S, NUM_FUTURE, NUM_PAST
from gradcurriculum.scenario.features import wrap_angle

DT = DT_S  # [s] loop step: one recorded frame
PRESENT = NUM_PAST - 1  # buffer index of t = 0
AGENT_MODES = ("nonreactive", "reactive")


@dataclass
class ClosedLoopRollout:
    """One window's closed-loop run in the global frame of its map; F = steps + 1 frames from t = 0."""

    scenario_id: str
    family: str  # the stored scenario_type
    agents: str  # nonreactive | reactive
    planner: str
    t: np.ndarray  # (F,) [s]
    ego: np.ndarray  # (F, 6) rear-axle x, y [m], yaw [rad], speed [m/s], acceleration [m/s^2], steering [rad]
    expert: np.ndarray  # (F, 4) the logged ego's rear axle: x, y, yaw, speed
    agent_xy: np.ndarray  # (N, F, 2) box centres
    agent_heading: np.ndarray  # (N, F)
    agent_velocity: np.ndarray  # (N, F, 2)
    agent_speed: np.ndarray  # (N, F) [m/s]
    agent_accel: np.ndarray  # (N, F) [m/s^2]
    agent_alive: np.ndarray  # (N, F) bool
    agent_size: np.ndarray  # (N, 2) length, width
    agent_kind: np.ndarray  # (N,) contract agent type
    plans: np.ndarray  # (F - 1, 80, 3) the plan being tracked at each step (global frame)
    open_loop_plan: np.ndarray  # (80, 3) the plan at t = 0, ego frame
    open_loop_expert: np.ndarray  # (80, 3) the logged expert future at t = 0, ego frame
    agent_ids: np.ndarray  # (N,) the simulator's ids
    tls_states: list = field(default_factory=list)  # (F,) one state string per road.tls_ids, per frame
    map_geometry: object | None = None  # what metrics and animation ask of a map (metrics.RolloutMap)
    ego_size: tuple | None = None  # (length, width, rear axle -> centre) [m] of the car the ego is


class ClosedLoopWorld:
    """B windows restarted at their present; ``run(planner)`` drives them to the horizon.

    A world sets ``scenarios`` (each with ``scenario_id`` and store ``row``), ``b`` (= B), ``mode`` (an
    ``AGENT_MODES`` value), ``n_steps`` ((B,) steps each window runs), ``ego`` (the ``controller.EgoState``
    at t = 0) and implements, for buffer frame f = PRESENT + i of step i:

    - ``_agents_at(i)``: per window, (xy, heading, velocity, speed, accel, alive) of its N agents;
    - ``_write_ego(f)`` / ``_write_agents(f, agents)``: put the simulated state into the feature buffers;
    - ``features(i, which)``: the stacked contract features of windows ``which``;
    - ``_expert_future(i, which)``: (len(which), 80, 3) the logged ego future in the current ego frame;
    - ``_rollout(b, ego_rec, agents, plans, ol_plan, ol_expert, planner)``: window b's ``ClosedLoopRollout``.
    """

    scenarios: list
    b: int
    mode: str
    n_steps: np.ndarray
    ego: controller.EgoState

    # ------------------------------------------------------------ the loop
    def run(self, planner: Planner, replan_every: int = 1) -> list[ClosedLoopRollout]:
        if replan_every < 1:
            raise ValueError(f"replan_every must be >= 1, got {replan_every}")
        B, n_max = self.b, int(self.n_steps.max())
        ego_rec = np.zeros((B, n_max + 1, 6))
        ag_rec = [dict(xy=[], heading=[], vel=[], speed=[], accel=[], alive=[]) for _ in range(B)]
        plans_local = np.zeros((B, NUM_FUTURE, 3))
        plan_time = np.zeros(B)
        plan_rec = np.zeros((B, max(n_max, 1), NUM_FUTURE, 3))
        ol_plan = np.zeros((B, NUM_FUTURE, 3))
        ol_expert = np.zeros((B, NUM_FUTURE, 3))
        ids = [sc.scenario_id for sc in self.scenarios]
        for i in range(n_max + 1):
            f = PRESENT + i
            agents = self._agents_at(i)
            if i > 0:
                self._write_ego(f)
                self._write_agents(f, agents)
            st = self.ego
            ego_rec[:, i] = np.stack([st.x, st.y, st.yaw, st.v, st.a, st.delta], -1)
            for b in range(B):
                for key, val in zip(("xy", "heading", "vel", "speed", "accel", "alive"), agents[b]):
                    ag_rec[b][key].append(np.array(val))
            if i == n_max:
                break
            active = [b for b in range(B) if i < self.n_steps[b]]
            if i % replan_every == 0 and active:
                feats = self.features(i, active)
                batch = ScenarioBatch.from_numpy(feats, np.array([self.scenarios[b].row for b in active]))
                expert = self._expert_future(i, active)
                ctx = PlanContext(i * DT, np.stack([st.x, st.y, st.yaw], -1)[active], expert, [ids[b] for b in active])
                plan = np.asarray(planner.plan(batch, ctx), dtype=np.float64)[:, :NUM_FUTURE]
                if plan.shape != (len(active), NUM_FUTURE, 3) or not np.isfinite(plan).all():
                    raise ValueError(f"planner {getattr(planner, 'name', planner)!r} returned {plan.shape} "
                                     f"(finite: {np.isfinite(plan).all()}), expected ({len(active)}, 80, 3)")
                if i == 0:
                    ol_plan[active], ol_expert[active] = plan, expert
                c, s = np.cos(st.yaw[active]), np.sin(st.yaw[active])
                loc = np.empty_like(plan)
                loc[..., 0] = st.x[active, None] + c[:, None] * plan[..., 0] - s[:, None] * plan[..., 1]
                loc[..., 1] = st.y[active, None] + s[:, None] * plan[..., 0] + c[:, None] * plan[..., 1]
                loc[..., 2] = wrap_angle(st.yaw[active, None] + plan[..., 2])
                plans_local[active] = loc
                plan_time[active] = i * DT
            plan_rec[:, i] = plans_local
            a_cmd, d_cmd = controller.track(st, plans_local, i * DT - plan_time)
            new = controller.step(st, a_cmd, d_cmd)
            done = np.array([i >= self.n_steps[b] for b in range(B)])
            if done.any():  # finished scenarios stay where they are
                for name in ("x", "y", "yaw", "v", "a", "delta"):
                    getattr(new, name)[done] = getattr(st, name)[done]
            self.ego = new
        return [self._rollout(b, ego_rec[b], ag_rec[b], plan_rec[b], ol_plan[b], ol_expert[b], planner)
                for b in range(B)]


def run_closed_loop(scenarios: list, planner: Planner, agents: str = "nonreactive", horizon_s: float = 15.0,
                    replan_every: int = 1, log_cache: str | Path | None = None) -> list[ClosedLoopRollout]:
    """Closed-loop rollouts of SUMO windows (``sumo_loop.SumoScenario``, from ``scenarios_from_store``) in this
    process, in order; ``log_cache``: a folder of re-simulated logs (``sumo_loop.simulate_log``)."""
    from gradcurriculum.closedloop.sumo_loop import run_sumo_closed_loop

    return run_sumo_closed_loop(scenarios, planner, agents, horizon_s, replan_every, log_cache)
