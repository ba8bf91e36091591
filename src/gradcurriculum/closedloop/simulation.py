"""The closed loop: restart scenarios at their present, plan, track, advance the agents, at 10 Hz.

For a batch of scenarios (``ClosedLoopScenario``) the world is rebuilt from the simulator
spec each was cut from and simulated past the stored 8 s (``sim.world.simulate_batch`` with
a later ``t_end``; identical to the stored scenario up to it), giving the *log*: the
expert ego and every agent to t = horizon + 8 s. Then, from t = 0 (the present), every
0.1 s step:

1. the features are built from the simulated state with the one feature builder
   (``scenario.features.extract_features`` of a ``WorldScene`` whose 21 history frames are
   the logged, noisy observations for t <= 0 and the simulated, noise-free states after;
   the future part of the scene is padding, never planner input). At step 0 they are the
   stored scenario's features exactly;
2. the planner plans (B, 80, 3) for all active scenarios at once (every ``replan_every``
   steps; 1 = every step, nuPlan's default and ours);
3. the tracker (``controller.track``) turns the latest plan into acceleration and steering
   and the kinematic bicycle advances the ego 0.1 s;
4. the agents advance: *non-reactive*, they replay the log (they ignore the ego);
   *reactive*, they are the simulator's own models (IDM/ACC car following, gap acceptance,
   yielding at conflict zones, lights) run on in ``sim.world.Batch`` with the simulated
   ego put in place of the expert every dynamics step (0.2 s, the models' rate; poses
   between are the models' exact constant-acceleration kinematics), so they follow, yield
   to and brake for the ego. The ego is placed on whichever lane of its route's
   lane-change family its rear axle is nearest (so an ego that cuts into a lane is a
   leader there); an ego off every such lane is invisible to them.

A scenario ends at ``horizon_s`` or where the logged expert leaves the end of the map,
whichever is first (``ClosedLoopRollout.t``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gradcurriculum.closedloop import controller
from gradcurriculum.closedloop.controller import EgoState
from gradcurriculum.closedloop.planners import PlanContext, Planner
from gradcurriculum.closedloop.scenarios import ClosedLoopScenario
from gradcurriculum.scenario.batch import ScenarioBatch
from gradcurriculum.scenario.contract import DT_S, FIELDS, NUM_FUTURE, NUM_PAST, UNKNOWN
from gradcurriculum.scenario.features import WorldScene, extract_features, wrap_angle
from gradcurriculum.sim.roads import RoadNetwork
from gradcurriculum.sim.world import (
    DT_SIM,
    N_STEPS,
    OBS_RANGE_M,
    T_START,
    Batch,
    ScenarioSpec,
    _frames,
    simulate_batch,
)

DT = DT_S  # [s] loop step: one recorded frame
PRESENT = NUM_PAST - 1  # buffer index of t = 0
AGENT_MODES = ("nonreactive", "reactive")


@dataclass
class ClosedLoopRollout:
    """One scenario's closed-loop run in the local map frame; F = steps + 1 frames from t = 0."""

    scenario_id: str
    family: str
    agents: str  # nonreactive | reactive
    planner: str
    spec: ScenarioSpec
    t: np.ndarray  # (F,) [s]
    ego: np.ndarray  # (F, 6) rear-axle x, y [m], yaw [rad], speed [m/s], acceleration [m/s^2], steering [rad]
    expert: np.ndarray  # (F, 4) the logged expert: x, y, yaw, speed
    agent_xy: np.ndarray  # (N, F, 2) box centres
    agent_heading: np.ndarray  # (N, F)
    agent_velocity: np.ndarray  # (N, F, 2)
    agent_speed: np.ndarray  # (N, F) along their routes [m/s]
    agent_accel: np.ndarray  # (N, F) [m/s^2]
    agent_alive: np.ndarray  # (N, F) bool
    agent_size: np.ndarray  # (N, 2) length, width
    agent_kind: np.ndarray  # (N,) contract agent type
    agent_parked: np.ndarray  # (N,) bool
    plans: np.ndarray  # (F - 1, 80, 3) the plan being tracked at each step (local frame)
    open_loop_plan: np.ndarray  # (80, 3) the plan at t = 0, ego frame
    open_loop_expert: np.ndarray  # (80, 3) the logged expert future at t = 0, ego frame
    lights: dict = field(default_factory=dict)  # signal group -> (F,) light state
    routes: list = field(default_factory=list)  # the ego route's lane-change family (local route ids)

    @property
    def net(self) -> RoadNetwork:
        return self.spec.net


def to_global(spec: ScenarioSpec):
    gx, gy, rot = spec.pose
    c, s = np.cos(rot), np.sin(rot)
    return np.array([[c, s], [-s, c]]), np.array([gx, gy]), rot


def project_on_routes(net: RoadNetwork, routes, x: float, y: float):
    """Nearest route (of ``routes``, local ids) to a point: (route, s [m], signed lateral [m], tangent [rad])."""
    best = None
    for r in routes:
        ro = net.routes[r]
        d = ro.xy - np.array([x, y])
        k = int(np.argmin((d ** 2).sum(1)))
        k0 = max(k - 1, 0) if k == len(ro.xy) - 1 or k > 0 and (d[k - 1] ** 2).sum() < (d[k + 1] ** 2).sum() else k
        a, b = ro.xy[k0], ro.xy[min(k0 + 1, len(ro.xy) - 1)]
        seg = b - a
        L = float(np.hypot(*seg))
        u = float(np.clip(np.dot(np.array([x, y]) - a, seg) / max(L * L, 1e-12), 0.0, 1.0))
        foot = a + u * seg
        rel = np.array([x, y]) - foot
        lat = float(np.sign(seg[0] * rel[1] - seg[1] * rel[0]) * np.hypot(*rel))
        cand = (abs(lat), int(r), float(ro.s[k0] + u * L), lat, float(np.arctan2(seg[1], seg[0])))
        if best is None or cand[0] < best[0]:
            best = cand
    return best[1], best[2], best[3], best[4]


class ClosedLoopWorld:
    """B scenarios restarted at their present; ``run(planner)`` drives them to the horizon."""

    def __init__(self, scenarios: list[ClosedLoopScenario], agents: str = "nonreactive", horizon_s: float = 15.0):
        if agents not in AGENT_MODES:
            raise ValueError(f"agents must be one of {AGENT_MODES}, got {agents!r}")
        if not 0.0 < horizon_s <= 60.0:
            raise ValueError(f"horizon_s must be in (0, 60], got {horizon_s}")
        self.scenarios = scenarios
        self.mode = agents
        self.specs = [sc.build() for sc in scenarios]
        self.n_max = int(round(horizon_s / DT))
        self.t_end = horizon_s + NUM_FUTURE * DT + 2 * DT_SIM
        with np.errstate(invalid="ignore", divide="ignore"):
            self.logs = simulate_batch(self.specs, t_end=self.t_end)
        self.b = len(self.specs)
        self.n_steps = np.zeros(self.b, dtype=np.int64)
        for b, lg in enumerate(self.logs):
            alive = lg.alive[0, PRESENT:PRESENT + self.n_max + 1]
            gone = np.flatnonzero(~alive)
            self.n_steps[b] = self.n_max if gone.size == 0 else max(int(gone[0]) - 1, 0)
        self._init_buffers()
        self.candidates = [sorted(sp.net.lc_family[int(lg.route[0, PRESENT])]) for sp, lg in zip(self.specs, self.logs)]
        self.bt = None
        if agents == "reactive":
            self._init_reactive()

    # ------------------------------------------------------------ state
    def _init_buffers(self) -> None:
        n_buf = PRESENT + 1 + self.n_max + 1
        self.buf = []
        for lg in self.logs:
            sc0 = lg.scene
            n = len(lg.kind) - 1
            d = dict(ego_pose=np.zeros((n_buf, 3)), ego_vel=np.zeros((n_buf, 2)), ego_acc=np.zeros((n_buf, 2)),
                     pose=np.zeros((n, n_buf, 3)), vel=np.zeros((n, n_buf, 2)), valid=np.zeros((n, n_buf), bool))
            d["ego_pose"][:NUM_PAST] = sc0.ego_pose[:NUM_PAST]
            d["ego_vel"][:NUM_PAST] = sc0.ego_velocity[:NUM_PAST]
            d["ego_acc"][:NUM_PAST] = sc0.ego_acceleration[:NUM_PAST]
            obs = lg.observed - 1  # scene agents -> rollout agents (without the ego)
            d["pose"][obs, :NUM_PAST] = sc0.agent_pose[:, :NUM_PAST]
            d["vel"][obs, :NUM_PAST] = sc0.agent_velocity[:, :NUM_PAST]
            d["valid"][obs, :NUM_PAST] = sc0.agent_valid[:, :NUM_PAST]
            self.buf.append(d)
        # Local-frame ego state at t = 0 (the logged expert's), with the path curvature as steering.
        ex = np.array([lg.xy[0, PRESENT] for lg in self.logs])
        yaw = np.array([lg.heading[0, PRESENT] for lg in self.logs])
        v = np.array([lg.speed[0, PRESENT] for lg in self.logs])
        a = np.array([lg.accel[0, PRESENT] for lg in self.logs])
        kap = []
        for lg in self.logs:
            ds = float(np.hypot(*(lg.xy[0, PRESENT + 1] - lg.xy[0, PRESENT - 1])))
            dh = float(wrap_angle(lg.heading[0, PRESENT + 1] - lg.heading[0, PRESENT - 1]))
            kap.append(dh / ds if ds > 0.2 else 0.0)
        delta = np.arctan(controller.WHEELBASE * np.array(kap))
        self.ego = EgoState(ex[:, 0].copy(), ex[:, 1].copy(), yaw.copy(), v.copy(), a.copy(), delta)

    def _init_reactive(self) -> None:
        bt = Batch(self.specs, self.t_end, free_ego=True)
        for k in range(PRESENT):  # the warm-up and history, exactly as the log
            bt.expire_shadows(T_START + k * DT_SIM)
            bt.decide(k)
            bt.integrate()
        e = bt.first
        bt.lc_side[e] = -1  # from now on the planner drives the ego
        bt.mobil[e] = False
        self.bt = bt
        self._cache = None

    def _reactive_frame(self, i: int):
        """Agents (all of the batch, flat) at step i; runs the models' dynamics step on even i."""
        bt = self.bt
        if i % 2 == 1:
            return self._cache
        k = PRESENT + i // 2
        t = T_START + k * DT_SIM
        with np.errstate(invalid="ignore", divide="ignore"):
            bt.expire_shadows(t)
            if k == N_STEPS:
                bt.extend_zones(free_ego=True)
            if i > 0:
                self._place_ego()
            bt.decide(k)
        out = []
        for tau in (0.0, DT):
            v0, a0 = bt.v, bt.acc
            v1 = v0 + a0 * tau
            stopped = v1 < 0.0
            s = bt.s + np.where(stopped, v0 * v0 / (2.0 * np.maximum(-a0, 1e-9)), v0 * tau + 0.5 * a0 * tau * tau)
            speed = np.maximum(v1, 0.0)
            x, y, heading, h, _, _, d_dot, _, _ = _frames(
                bt, bt.route[:, None], s[:, None], speed[:, None], np.array([t + tau]),
                bt.lc_t0[:, None], bt.lc_d0[:, None], bt.lc_T[:, None])
            ch, sh = np.cos(h[:, 0]), np.sin(h[:, 0])
            vel = np.stack([speed * ch - d_dot[:, 0] * sh, speed * sh + d_dot[:, 0] * ch], -1)
            acc = np.where(stopped | ((v0 <= 0.0) & (a0 <= 0.0)), 0.0, a0)
            out.append((np.stack([x[:, 0], y[:, 0]], -1), heading[:, 0], vel, speed, acc, bt.alive()))
        bt.integrate()
        self._cache = out[1]
        return out[0]

    def _place_ego(self) -> None:
        """Put the simulated ego into the agents' world (route, arc length, speed, acceleration)."""
        bt, st = self.bt, self.ego
        for b, sp in enumerate(self.specs):
            e = bt.first[b]
            net = sp.net
            r, s, lat, tangent = project_on_routes(net, self.candidates[b], st.x[b], st.y[b])
            away = abs(lat) > 0.5 * net.lane_width + 0.5 * 2.297
            bt.route[e] = r + bt.route_base[bt.net_of[b]]
            bt.s[e] = -1.0e4 if away else s
            bt.v[e] = max(float(st.v[b] * np.cos(st.yaw[b] - tangent)), 0.0)
            bt.acc[e] = st.a[b]
        bt._routes_changed(range(self.b), zones=True)

    def _agents_at(self, i: int):
        """Per scenario: local (xy, heading, velocity, speed, accel, alive) of its N agents at step i."""
        if self.bt is None:
            f = PRESENT + i
            return [(lg.xy[1:, f], lg.heading[1:, f], lg.velocity[1:, f], lg.speed[1:, f], lg.accel[1:, f],
                     lg.alive[1:, f]) for lg in self.logs]
        flat = self._reactive_frame(i)
        bt = self.bt
        return [tuple(a[bt.first[b] + 1: bt.first[b] + bt.count[b]] for a in flat) for b in range(self.b)]

    # ------------------------------------------------------------ observations
    def _lights(self, b: int, t: float) -> np.ndarray:
        sp = self.specs[b]
        net = sp.net
        lights = np.full(len(net.map_lane_ids), UNKNOWN, dtype=np.int64)
        if sp.signals is not None:
            groups = sp.signals.states(np.array([t]), sp.signal_offset)[:, 0]
            has = net.map_lane_signal >= 0
            lights[has] = groups[net.map_lane_signal[has]]
        return lights

    def _frame_time(self, i: int) -> float:
        """The time of step i computed as the simulator computes it (the same bits at the present)."""
        return T_START + DT_SIM * (PRESENT + i // 2) + (DT if i % 2 else 0.0)

    def features(self, i: int, which: list[int]) -> dict[str, np.ndarray]:
        """Stacked contract features of scenarios ``which`` at step i."""
        f = PRESENT + i
        win = slice(f - PRESENT, f + 1)
        pad = NUM_FUTURE
        samples = []
        for b in which:
            d, sc0 = self.buf[b], self.logs[b].scene
            lg = self.logs[b]
            now = np.flatnonzero(d["valid"][:, f])
            ext = np.concatenate([np.arange(win.start, win.stop), np.full(pad, f)])  # future: the present, padding
            valid = d["valid"][now][:, ext]
            valid[:, NUM_PAST:] = False
            scene = WorldScene(
                ego_pose=d["ego_pose"][ext], ego_velocity=d["ego_vel"][ext], ego_acceleration=d["ego_acc"][ext],
                agent_pose=d["pose"][now][:, ext], agent_velocity=d["vel"][now][:, ext],
                agent_size=lg.size[1:][now], agent_type=lg.kind[1:][now], agent_valid=valid,
                lanes=sc0.lanes, lane_lights=self._lights(b, self._frame_time(i)), crosswalks=sc0.crosswalks,
                route_lanes=sc0.route_lanes)
            samples.append(extract_features(scene))
        return {fs.name: np.stack([s[fs.name] for s in samples]) for fs in FIELDS}

    def _write_ego(self, f: int) -> None:
        st = self.ego
        for b, sp in enumerate(self.specs):
            rmat_t, origin, rot = to_global(sp)
            d = self.buf[b]
            d["ego_pose"][f, :2] = np.array([st.x[b], st.y[b]]) @ rmat_t + origin
            d["ego_pose"][f, 2] = st.yaw[b] + rot
            c, s = np.cos(st.yaw[b]), np.sin(st.yaw[b])
            kap = np.tan(st.delta[b]) / controller.WHEELBASE
            a_lat = st.v[b] ** 2 * kap
            d["ego_vel"][f] = np.array([st.v[b] * c, st.v[b] * s]) @ rmat_t
            d["ego_acc"][f] = np.array([st.a[b] * c - a_lat * s, st.a[b] * s + a_lat * c]) @ rmat_t

    def _write_agents(self, f: int, agents) -> None:
        for b, sp in enumerate(self.specs):
            rmat_t, origin, rot = to_global(sp)
            xy, heading, vel, _, _, alive = agents[b]
            d = self.buf[b]
            d["pose"][:, f, :2] = xy @ rmat_t + origin
            d["pose"][:, f, 2] = heading + rot
            d["vel"][:, f] = vel @ rmat_t
            near = ((xy - np.array([self.ego.x[b], self.ego.y[b]])) ** 2).sum(-1) < OBS_RANGE_M ** 2
            d["valid"][:, f] = alive & near

    def _expert_future(self, i: int, which: list[int]) -> np.ndarray:
        """(len(which), 80, 3) the log's expert at t + 0.1 ... t + 8 s in the current ego frame."""
        out = np.zeros((len(which), NUM_FUTURE, 3))
        f = PRESENT + i
        for j, b in enumerate(which):
            lg, st = self.logs[b], self.ego
            xy = lg.xy[0, f + 1: f + 1 + NUM_FUTURE] - np.array([st.x[b], st.y[b]])
            c, s = np.cos(st.yaw[b]), np.sin(st.yaw[b])
            out[j, :, 0] = c * xy[:, 0] + s * xy[:, 1]
            out[j, :, 1] = -s * xy[:, 0] + c * xy[:, 1]
            out[j, :, 2] = wrap_angle(lg.heading[0, f + 1: f + 1 + NUM_FUTURE] - st.yaw[b])
        return out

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

    def _rollout(self, b, ego_rec, ag, plans, ol_plan, ol_expert, planner) -> ClosedLoopRollout:
        n = int(self.n_steps[b])
        lg, sp, sc = self.logs[b], self.specs[b], self.scenarios[b]
        frames = slice(PRESENT, PRESENT + n + 1)
        expert = np.concatenate([lg.xy[0, frames], lg.heading[0, frames, None], lg.speed[0, frames, None]], -1)
        stack = {k: np.stack(v[: n + 1], axis=1) for k, v in ag.items()}  # (N, F, ...)
        t = DT * np.arange(n + 1)
        lights = {}
        if sp.signals is not None:
            st = sp.signals.states(t, sp.signal_offset)
            lights = {0: st[0], 1: st[1]}
        return ClosedLoopRollout(
            sc.scenario_id, sc.family, self.mode, getattr(planner, "name", type(planner).__name__), sp, t,
            ego_rec[: n + 1], expert, stack["xy"], stack["heading"], stack["vel"], stack["speed"], stack["accel"],
            stack["alive"], lg.size[1:], lg.kind[1:], lg.parked[1:], plans[:n], ol_plan, ol_expert, lights,
            self.candidates[b])


def run_closed_loop(scenarios: list[ClosedLoopScenario], planner: Planner, agents: str = "nonreactive",
                    horizon_s: float = 15.0, replan_every: int = 1,
                    log_cache: str | Path | None = None) -> list[ClosedLoopRollout]:
    """Closed-loop rollouts of ``scenarios`` (simulated together, planned as one batch per step).

    SUMO windows (``sumo_loop.SumoScenario``, from a SUMO store) go to ``sumo_loop.run_sumo_closed_loop``,
    with ``log_cache`` (a folder of re-simulated logs, ``sumo_loop.simulate_log``).
    """
    from gradcurriculum.closedloop.sumo_loop import SumoScenario, run_sumo_closed_loop

    if scenarios and all(isinstance(sc, SumoScenario) for sc in scenarios):
        return run_sumo_closed_loop(scenarios, planner, agents, horizon_s, replan_every, log_cache)
    return ClosedLoopWorld(scenarios, agents, horizon_s).run(planner, replan_every)
