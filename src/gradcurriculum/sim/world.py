"""The simulation loop: a scenario spec -> a noise-free rollout -> a global-frame ``WorldScene``.

Time runs from ``T_START`` = -4 s to ``T_END`` = +8 s around the present (t = 0): 2 s of
warm-up that is not recorded, then the recorded 2 s history and 8 s future. The dynamics
step at ``DT_SIM`` = 0.2 s (decisions and accelerations are piecewise constant over a
step, as a 5 Hz driver model); the recording is exact constant-acceleration kinematics
evaluated at 10 Hz, so positions, speeds and accelerations are consistent at 0.1 s.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gradcurriculum.scenario.contract import DT_S, GREEN, NUM_FUTURE, NUM_PAST, PEDESTRIAN, RED, UNKNOWN, YELLOW
from gradcurriculum.scenario.features import WorldScene
from gradcurriculum.sim.agents import (
    A_MAX,
    LC_MIN_SPEED,
    V_MAX,
    Cast,
    ZoneEntries,
    ZoneRules,
    acc_follow,
    idm_free,
    idm_interaction,
    stack,
)
from gradcurriculum.sim.expert import EGO_REAR_TO_CENTER, ego_state
from gradcurriculum.sim.roads import RoadNetwork, SignalPlan

DT_SIM = 0.2  # [s] dynamics step
DT_REC = DT_S  # [s] recording step
T_START, T_REC, T_END = -4.0, -2.0, 8.0  # [s] simulation start, first recorded frame, last frame
N_STEPS = int(round((T_END - T_START) / DT_SIM))  # 60 dynamics steps
REC_FROM = int(round((T_REC - T_START) / DT_SIM))  # first recorded dynamics state
NUM_T = NUM_PAST + NUM_FUTURE  # 101 recorded frames
OBS_RANGE_M = 90.0  # [m] agents farther than this from the ego are not observed
MOBIL_EVERY = 5  # dynamics steps between discretionary lane-change decisions
MOBIL_THRESHOLD = 0.25  # [m/s^2] advantage a discretionary lane change must bring
NOISE = {"pos": (0.03, 0.05), "heading": (0.004, 0.015), "vel": (0.05, 0.05)}  # sigma (vehicle, pedestrian)


@dataclass
class ScenarioSpec:
    """Everything a family builder decides; the simulation is a function of it."""

    family: str
    net: RoadNetwork
    cast: Cast  # agent 0 is the ego
    signals: SignalPlan | None = None
    signal_offset: float = 0.0  # [s] plan time at t = 0
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)  # map frame -> global: x, y [m], rotation [rad]
    tags: dict = field(default_factory=dict)  # family-specific facts the tests check


@dataclass
class Rollout:
    """Noise-free recorded motion in the local map frame (agent 0 = ego), plus the scene."""

    spec: ScenarioSpec
    t: np.ndarray  # (T,) [s], 0 at the present
    xy: np.ndarray  # (N, T, 2) reference point (ego: rear axle; others: box centre)
    heading: np.ndarray  # (N, T) [rad]
    speed: np.ndarray  # (N, T) [m/s] along the route
    accel: np.ndarray  # (N, T) [m/s^2] along the route
    alive: np.ndarray  # (N, T) bool
    route: np.ndarray  # (N, T) route id
    s: np.ndarray  # (N, T) arc length on route [m]
    lateral: np.ndarray  # (N, T) lateral offset from the route centreline [m]
    lights: np.ndarray  # (N, T) light state of the signal on each agent's route (GREEN if none)
    changing: np.ndarray  # (N, T) bool: in a lane change
    kind: np.ndarray  # (N,) contract agent type
    size: np.ndarray  # (N, 2) length, width [m]
    front: np.ndarray  # (N,) [m] reference point -> front bumper
    parked: np.ndarray  # (N,) bool
    scene: WorldScene | None = None
    velocity: np.ndarray | None = None  # (N, T, 2) local-frame velocity of the reference point [m/s]
    observed: np.ndarray | None = None  # (K,) the rollout agent behind each of the scene's K agents

    def box_centres(self) -> np.ndarray:
        """(N, T, 2) bounding-box centres (the ego's is ahead of its rear axle)."""
        c = self.xy.copy()
        c[0] += EGO_REAR_TO_CENTER * np.stack([np.cos(self.heading[0]), np.sin(self.heading[0])], -1)
        return c


def _quintic(tau):
    """Lane-change profile 1 -> 0 over tau in [0, 1], and its first and second derivatives."""
    t2, t3 = tau * tau, tau * tau * tau
    p = 1.0 - 10.0 * t3 + 15.0 * t3 * tau - 6.0 * t3 * t2
    dp = -30.0 * t2 + 60.0 * t3 - 30.0 * t2 * t2
    ddp = -60.0 * tau + 180.0 * t2 - 120.0 * t3
    return p, dp, ddp


class Batch:
    """The agents of several scenarios in flat arrays, and one dynamics step for all of them.

    Simulating a block of scenarios together amortises numpy's per-call overhead (a step
    is the same few dozen array operations for 1 or 64 scenarios). Scenarios never
    interact: car-following pairs, conflict zones and lane-change candidates only ever
    pair agents of the same scenario, and every operation is elementwise or a per-agent
    min/max, so a scenario's result does not depend on its batch companions.

    Routes get global ids (``route_base`` per distinct network); the route-pair tables of
    all networks are flattened one after another (``pair_index``).
    """

    def __init__(self, specs: list[ScenarioSpec], t_end: float = T_END, free_ego: bool = False):
        self.specs = specs
        self.b = len(specs)
        # Simulated time may run past T_END (closed-loop evaluation restarts a scenario and runs it
        # longer); everything up to T_END is the same as with the default, see ``extend_zones``.
        self.n_steps = max(N_STEPS, int(round((t_end - T_START) / DT_SIM)))
        self._join_networks()
        self._join_agents()
        self._conflict_zones(free_ego=free_ego)
        self._signals()
        # Lane-change shadows: a changing vehicle also occupies its old lane for a while. Node ids:
        # agents are 0..M-1, shadow k is M + k; a node is live while its agent is (and the shadow lasts).
        self.sh_owner: list[int] = []
        self.sh_route: list[int] = []
        self.sh_off: list[float] = []
        self.sh_end: list[float] = []
        self.sh_live = np.zeros(0, dtype=bool)
        self.shadows: list[list[int]] = [[] for _ in range(self.b)]  # shadow ids per scenario
        self._pairs = [None] * self.b
        self._routes_changed(range(self.b))
        self.zones.refresh(self.route, ~self.gone, self.s, self.v)

    def _join_networks(self) -> None:
        """Global route ids over the distinct networks of the batch, and their joined tables."""
        nets, net_of, seen = [], [], {}
        for sp in self.specs:
            k = seen.setdefault(id(sp.net), len(nets))
            if k == len(nets):
                nets.append(sp.net)
            net_of.append(k)
        self.nets = nets
        self.net_of = np.array(net_of)
        n_routes = np.array([len(n.routes) for n in nets])
        self.route_base = np.concatenate([[0], np.cumsum(n_routes)[:-1]]).astype(np.int64)
        n_grid = np.array([len(n.grid_vclass) for n in nets])
        grid_base = np.concatenate([[0], np.cumsum(n_grid)[:-1]]).astype(np.int64)
        # Route-pair tables of every network, flattened one after another: the entry for global
        # routes (a, b) of one network is at pair_base[a] + pair_row[a] + pair_col[b].
        sizes = n_routes * n_routes
        tab_base = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        local = np.concatenate([np.arange(n) for n in n_routes])
        per_route = np.repeat(np.arange(len(nets)), n_routes)
        self.pair_base = tab_base[per_route]
        self.pair_row = local * n_routes[per_route]
        self.pair_col = local

        def flat(name):
            return np.concatenate([getattr(n, name).ravel() for n in nets])

        self.t_shift, self.t_lo, self.t_hi = flat("shift"), flat("lo"), flat("hi")
        self.t_vis, self.t_lo_core, self.t_hi_core = flat("vis"), flat("lo_core"), flat("hi_core")

        def cat(name):
            return np.concatenate([getattr(n, name) for n in nets])

        self.route_stop_s, self.route_signal = cat("route_stop_s"), cat("route_signal")
        self.route_length = cat("route_length")
        lane_base = np.concatenate([[0], np.cumsum([len(n.lanes) for n in nets])[:-1]])
        self.route_entry = np.concatenate([[r.lanes[0] + lb for r in n.routes] for n, lb in zip(nets, lane_base)])
        self.grid_offset = np.concatenate([n.grid_offset + gb for n, gb in zip(nets, grid_base)])
        self.grid_size = cat("grid_size")
        self.grid_vclass, self.grid_vcurve, self.grid_lc_shift = cat("grid_vclass"), cat("grid_vcurve"), \
            cat("grid_lc_shift")
        self.grid_lc_route = np.concatenate([np.where(n.grid_lc_route >= 0, n.grid_lc_route + rb, -1)
                                             for n, rb in zip(nets, self.route_base)])
        s_base = np.concatenate([[0.0], np.cumsum([n.g_s[-1] + 2.0 for n in nets])[:-1]])
        self.route_s0 = np.concatenate([n.route_offset + sb for n, sb in zip(nets, s_base)])
        self.g_s = np.concatenate([n.g_s + sb for n, sb in zip(nets, s_base)])
        self.g_x, self.g_y, self.g_h, self.g_k = cat("g_x"), cat("g_y"), cat("g_h"), cat("g_k")
        self.g_ls = cat("g_ls")
        n_pts = np.concatenate([[len(r.s) for r in n.routes] for n in nets])
        self.route_np, self.route_p0 = n_pts, np.cumsum(n_pts) - n_pts  # points of each route in g_*

    def _join_agents(self) -> None:
        """Agents of all scenarios in flat arrays; scenario b owns [first[b], first[b] + count[b])."""
        specs = self.specs
        stacks = [stack(sp.cast.agents) for sp in specs]
        self.count = np.array([len(sp.cast.agents) for sp in specs])
        self.first = np.concatenate([[0], np.cumsum(self.count)[:-1]]).astype(np.int64)
        self.m = m = int(self.count.sum())
        p = {k: np.concatenate([st[k] for st in stacks]) for k in stacks[0]}
        self.sc = np.repeat(np.arange(self.b), self.count)
        p["route"] = p["route"].astype(np.int64) + self.route_base[self.net_of][self.sc]
        self.p = p
        self.kind = p["kind"].astype(np.int64)
        self.ped = self.kind == PEDESTRIAN
        self.route = p["route"].copy()
        self.s, self.v = p["s"].astype(float), p["v"].astype(float)
        self.acc = np.zeros(m)
        self.f_off, self.r_off = p["front"].astype(float), p["rear"].astype(float)
        self.sq = 2.0 * np.sqrt(p["a_max"] * p["b_comf"])
        self.v_floor = np.where(self.ped, p["v_des"], 0.1)
        self.v_max = np.array([V_MAX[k] for k in self.kind])
        self.a_lim = np.array([A_MAX[k] for k in self.kind])
        self.gap_min_s = np.where(self.ped, 0.2, 1.0)
        self.parked = p["parked"].astype(bool)
        self.mobil = p["mobil"].astype(bool)
        self.spawned = p["spawn_t"] <= T_START
        self.gone = np.zeros(m, dtype=bool)
        self.hold = np.zeros(m, dtype=bool)
        self.lc_t0 = np.full(m, -np.inf)
        self.lc_d0 = np.zeros(m)
        self.lc_T = np.ones(m)
        self.lc_next = np.full(m, -np.inf)
        self.lc_side = p["lc_side"].astype(np.int64).copy()
        self.lc_wait = np.zeros(m, dtype=bool)  # a wanted lane change is waiting for a gap
        self.lc_w = np.repeat([sp.net.lane_width for sp in specs], self.count)

    def _conflict_zones(self, duration: float = T_END - T_START, free_ego: bool = False) -> None:
        """Zone entries among every route each agent might take (its route and lane-change targets).

        ``duration`` [s]: simulated time the reach of every agent is computed for; ``free_ego``:
        the ego (agent 0 of each scenario) may be on any lane-change target of its route.
        """
        specs, p = self.specs, self.p
        reach = (np.minimum(1.2 * np.maximum(p["v"].astype(float), p["v_des"]) + 2.0, self.v_max)) * duration + 20.0
        parts = []
        for b, sp in enumerate(specs):
            lo, hi = self.first[b], self.first[b] + self.count[b]
            base = self.route_base[self.net_of[b]]
            local = p["route"][lo:hi] - base
            can_lc = self.mobil[lo:hi] | (self.lc_side[lo:hi] >= 0)
            if free_ego:
                can_lc = can_lc.copy()
                can_lc[0] = True
            sets = [sp.net.lc_family[r] if c else {int(r)} for r, c in zip(local, can_lc)]
            parts.append(ZoneEntries.build(sp.net, sets, self.s[lo:hi], reach[lo:hi]).shifted(int(lo), int(base)))
        ends = np.cumsum([len(x.i) for x in parts]).tolist()
        self.zones = ZoneRules(ZoneEntries.concat(parts), list(zip([0] + ends[:-1], ends)), p, self.v_floor,
                               self.f_off, self.r_off, DT_SIM)

    def _signals(self) -> None:
        """Light states at every dynamics step, rows (scenario, group 0 | 1 | none = always green)."""
        specs = self.specs
        times = T_START + DT_SIM * np.arange(self.n_steps + 1)
        self.lights = np.full((self.b, 3, self.n_steps + 1), GREEN, dtype=np.int64)
        for b, sp in enumerate(specs):
            if sp.signals is not None:
                self.lights[b, :2] = sp.signals.states(times, sp.signal_offset)
        self.lights = self.lights.reshape(self.b * 3, self.n_steps + 1)

    def extend_zones(self, free_ego: bool = False) -> None:
        """Rebuild the conflict-zone entries for the whole ``t_end`` (and refresh the near subset).

        Called once simulated time reaches T_END, so that a longer simulation is identical to the
        default one up to T_END (the default's entries are built for 12 s of reach).
        """
        self._conflict_zones(self.n_steps * DT_SIM, free_ego)
        self.zones.refresh(self.route, ~self.gone, self.s, self.v)

    # ------------------------------------------------------------ bookkeeping
    def _nodes(self, b: int):
        """Agents of scenario b plus its live lane-change shadows: (agent, node id, route, s offset)."""
        lo, n = self.first[b], self.count[b]
        self.shadows[b] = sh = [k for k in self.shadows[b] if self.sh_live[k]]
        agent = np.concatenate([np.arange(lo, lo + n), np.array([self.sh_owner[k] for k in sh], dtype=np.int64)])
        node = np.concatenate([np.arange(lo, lo + n), self.m + np.array(sh, dtype=np.int64)])
        route = np.concatenate([self.route[lo:lo + n], np.array([self.sh_route[k] for k in sh], dtype=np.int64)])
        off = np.concatenate([np.zeros(n), np.array([self.sh_off[k] for k in sh])])
        return agent, node, route, off

    def _routes_changed(self, scenarios, zones: bool = False) -> None:
        """Refresh per-route lookups and the car-following pairs (and zones) of the given scenarios."""
        self.stop_line = self.route_stop_s[self.route]
        sig = self.route_signal[self.route]
        self.light_row = self.sc * 3 + np.where(sig < 0, 2, sig)
        self.grid_off = self.grid_offset[self.route]
        self.grid_last = self.grid_size[self.route] - 1
        self.length = self.route_length[self.route]
        c = int(self.count.max()) + max(map(len, self.shadows))
        if not hasattr(self, "node_agent") or self.node_agent.shape[1] < c:
            c += 4  # room for a few lane-change shadows before the tables must grow
            self.node_agent = np.zeros((self.b, c), dtype=np.int64)
            self.node_id = np.zeros((self.b, c), dtype=np.int64)
            self.node_route = np.zeros((self.b, c), dtype=np.int64)
            self.node_off = np.zeros((self.b, c))
            self.node_valid = np.zeros((self.b, c), dtype=bool)
            scenarios = range(self.b)
        for b in scenarios:
            agent, node, route, off = self._nodes(b)
            tab = self.pair_index(route[:, None], route[None, :])  # (C, C) node pairs ...
            lo, hi = self.t_lo[tab], self.t_hi[tab]  # ... sharing lanes where lo < hi
            s = self.s[agent] + off
            # On one route the order of moving agents never changes without a lane change (which
            # rebuilds this): keep only pairs whose column agent is ahead. Keep both directions across
            # routes (merges) and for agents still waiting to enter (others may pass their entry).
            same = route[:, None] == route[None, :]
            waiting = ~self.spawned[agent]
            ordered = (s[None, :] >= s[:, None]) | waiting[:, None] | waiting[None, :]
            ok = (lo < hi) & (agent[:, None] != agent[None, :]) & (~same | ordered)
            ii, jj = np.nonzero(ok)
            self._pairs[b] = (agent[ii], node[ii], off[ii], agent[jj], node[jj], off[jj],
                              self.t_shift[tab[ii, jj]], lo[ii, jj], hi[ii, jj],
                              self.t_vis[tab[ii, jj]] - self.f_off[agent[jj]],
                              self.t_lo_core[tab[ii, jj]], self.t_hi_core[tab[ii, jj]])
            n = len(agent)
            self.node_agent[b, :n], self.node_id[b, :n] = agent, node
            self.node_route[b, :n], self.node_off[b, :n] = route, off
            self.node_route[b, n:] = route[0]  # padding: any route of this scenario's network
            self.node_valid[b, :n], self.node_valid[b, n:] = True, False
        self.pairs = tuple(np.concatenate(x) for x in zip(*self._pairs))
        if zones:
            self.zones.refresh(self.route, ~self.gone, self.s, self.v, scenarios)

    def pair_index(self, ra, rb):
        """Index into the flat route-pair tables of global routes ra, rb of one network."""
        return self.pair_base[ra] + self.pair_row[ra] + self.pair_col[rb]

    def node_alive(self, alive: np.ndarray) -> np.ndarray:
        """(M + shadows,) live agents, then live shadows of live agents."""
        owner = np.array(self.sh_owner, dtype=np.int64)
        return np.concatenate([alive, self.sh_live & alive[owner]])

    def alive(self) -> np.ndarray:
        return self.spawned & ~self.gone

    def _following(self, alive: np.ndarray, free: np.ndarray, need_gap: bool):
        """(N,) ACC acceleration against the most demanding leader sharing a lane (inf: no leader),
        and optionally the nearest leader gap."""
        pr, nr, pro, pc, nc, pco, psh, plo, phi, pvis, plo_core, phi_core = self.pairs
        live = self.node_alive(alive)  # leaders must be on the road; followers may be waiting to enter
        rows = self.node_alive(~self.gone)
        s_r = self.s[pr] + pro
        s_c = self.s[pc] + pco
        sij = s_c - psh  # column agent on the row agent's route
        ok = (sij >= plo) & (sij <= phi) & (sij > s_r) & live[nc] & rows[nr] & (s_c >= pvis)
        gap = sij - self.r_off[pc] - s_r - self.f_off[pr]
        gmin = None
        if need_gap:
            gmin = np.full(self.m, np.inf)
            np.minimum.at(gmin, pr, np.where(ok, gap, np.inf))
        # Before a merge or after a split the two are in different lanes: alongside is not ahead.
        shared = (s_r >= plo_core) & (s_r <= phi_core) & (sij >= plo_core) & (sij <= phi_core)
        k = np.flatnonzero(ok & ((gap > 0.0) | shared))  # the pairs where the column agent leads
        r, c, gap = pr[k], pc[k], gap[k]
        p = self.p
        v, v_l = self.v[r], self.v[c]
        a_max, b = p["a_max"][r], p["b_comf"][r]
        a_idm = a_max * (free[r] - idm_interaction(v, v_l, gap, p["headway"][r], p["gap_min"][r], self.sq[r]))
        lead = np.full(self.m, np.inf)
        np.minimum.at(lead, r, acc_follow(a_idm, v, v_l, self.acc[c], gap, a_max, b))
        return lead, gmin

    # ------------------------------------------------------------ one step
    def decide(self, k: int) -> None:
        """Accelerations (and lane changes) of every agent at t_k."""
        t = T_START + k * DT_SIM
        p = self.p
        alive = self.alive()
        pend = ~self.spawned & (p["spawn_t"] <= t + 1e-9)
        # Desired speed: lane speed class x own desired speed, capped by the curvature limit ahead;
        # a driver who wants to change lanes but finds no safe gap drops back to find one.
        s, v = self.s, self.v
        gi = self.grid_off + np.minimum(np.maximum(s, 0.0).astype(np.int64), self.grid_last)
        v0 = np.where(self.ped, p["v_des"], p["v_des"] * self.grid_vclass[gi])
        v0 = np.where(self.lc_wait, 0.7 * v0, v0)
        v0 = np.maximum(np.minimum(v0, self.grid_vcurve[gi]), 0.1)
        free = idm_free(v, v0, p["a_max"], p["b_comf"])
        a_lead, gmin = self._following(alive, free, pend.any())
        if gmin is not None:  # spawn agents whose time has come once their entry is clear, one per lane
            ready = np.flatnonzero(pend & (gmin > self.v * p["headway"] + p["gap_min"] + 1.0))
            _, first = np.unique(self.route_entry[self.route[ready]], return_index=True)
            self.spawned[ready[first]] = True
            alive = self.alive()
        s, v = self.s, self.v
        front, rear = s + self.f_off, s - self.r_off

        # Traffic lights: hold before the stop line on red, and on yellow when it can stop comfortably.
        light = self.lights[self.light_row, k]
        dist_sig = self.stop_line - front
        red, yellow = light == RED, light == YELLOW
        can_hard = v * v < 2.0 * p["b_max"] * (dist_sig + 0.5)
        can_soft = v * v < 2.0 * 3.0 * dist_sig
        hold_veh = (dist_sig > -0.3) & ((red & (self.hold | can_hard)) |
                                        (yellow & (self.hold | can_soft) & (dist_sig > 0)))
        hold_ped = (dist_sig > -0.2) & (light != GREEN)
        self.hold = np.where(self.ped, hold_ped, hold_veh)

        # Conflict zones, scripted stops: the nearest stop position ahead of the front bumper.
        if k % ZoneRules.REFRESH == 0:
            self.zones.refresh(self.route, ~self.gone, self.s, self.v)
        zone_stop = self.zones.stops(alive, front, rear, v, self.acc, free, self.hold)
        script = np.where(t < p["stop_until"], p["stop_s"], np.inf)
        gap_s = np.minimum(np.minimum(np.where(self.hold, dist_sig, np.inf), zone_stop - front), script - front)

        inter_s = idm_interaction(v, 0.0, gap_s, p["headway"], self.gap_min_s, self.sq)
        # IDM brakes far harder than needed for a stop position that appears close ahead (a yield
        # decision, a light turning): never brake harder than 1.2 x what stopping there requires.
        room = gap_s - 0.5 * self.gap_min_s
        b_need = np.where(room > 0.5 * self.gap_min_s, v * v / (2.0 * np.maximum(room, 1e-3)), np.inf)
        a_free = p["a_max"] * free
        a_stop = np.maximum(a_free - p["a_max"] * inter_s, np.minimum(-1.2 * b_need, a_free))
        acc = np.minimum(a_stop, a_lead)
        braking = (t >= p["brake_t"]) & (t < p["brake_t"] + p["brake_dur"])
        acc = np.where(braking, np.minimum(acc, -p["brake_decel"]), acc)
        acc = np.minimum(np.maximum(acc, -p["b_max"]), self.a_lim)
        acc = np.minimum(np.maximum(acc, self.acc - p["jerk_down"] * DT_SIM), self.acc + p["jerk_up"] * DT_SIM)
        acc = np.maximum(acc, -p["b_max"])
        acc = np.minimum(acc, (self.v_max - v) / DT_SIM)
        acc = np.where(self.parked | ~alive, 0.0, acc)
        self.acc = acc

        # Lane changes: wanted ones (scripts, the ego) when safe, checked every 0.4 s; MOBIL every 1 s.
        if (k % 2 == 0 and (self.lc_side >= 0).any()) or (k % MOBIL_EVERY == 0 and self.mobil.any()):
            self._lane_changes(t, k, alive, v0, gap_s, gi, a_lead < p["a_max"] * free - 0.3)

    def _lane_changes(self, t, k, alive, v0, gap_s, gi, held_back) -> None:
        p, acc = self.p, self.acc
        want = (self.lc_side >= 0) & (t >= p["lc_t"]) & (k % 2 == 0)
        forced = np.flatnonzero(want)
        # Discretionary changes are only worth evaluating for drivers their leader holds back.
        mobil = np.flatnonzero(self.mobil & held_back & ~want) if k % MOBIL_EVERY == 0 else forced[:0]
        ci = np.concatenate([forced, np.repeat(mobil, 2)])
        ok = alive[ci] & ~self.parked[ci] & (t >= self.lc_next[ci]) & (self.v[ci] >= LC_MIN_SPEED) & \
            ~self.hold[ci] & (gap_s[ci] > 30.0)
        side = np.concatenate([self.lc_side[forced], np.tile([0, 1], len(mobil))])
        is_forced = np.arange(ci.size) < len(forced)
        ci, side, is_forced = ci[ok], side[ok], is_forced[ok]
        if ci.size == 0:
            return
        tgt = self.grid_lc_route[gi[ci], side]
        s_t = self.s[ci] + self.grid_lc_shift[gi[ci], side]
        ahead = self.grid_off[ci] + np.minimum((self.s[ci] + self.v[ci] * p["lc_dur"][ci]).astype(np.int64),
                                               self.grid_last[ci])
        valid = (tgt >= 0) & (self.grid_lc_route[ahead, side] >= 0)
        if not valid.any():
            return
        ci, side, tgt, s_t, is_forced = ci[valid], side[valid], tgt[valid], s_t[valid], is_forced[valid]
        # Leader and follower on the target route among the scenario's agents and shadows (not its own).
        b = self.sc[ci]
        col, col_r = self.node_agent[b], self.node_route[b]  # (E, C)
        tab = self.pair_index(tgt[:, None], col_r)  # (E, C); padded columns map into the same network
        sij = self.s[col] + self.node_off[b] - self.t_shift[tab]
        inr = (sij >= self.t_lo[tab]) & (sij <= self.t_hi[tab]) & \
            self.node_valid[b] & self.node_alive(alive)[self.node_id[b]] & (col != ci[:, None])
        g_lead = np.where(inr & (sij > s_t[:, None]), sij - self.r_off[col], np.inf) - (s_t + self.f_off[ci])[:, None]
        g_fol = (s_t - self.r_off[ci])[:, None] - np.where(inr & (sij <= s_t[:, None]), sij + self.f_off[col], -np.inf)
        e = np.arange(len(ci))
        il, jf = g_lead.argmin(1), g_fol.argmin(1)
        gl, gf = g_lead[e, il], g_fol[e, jf]
        vl, f = self.v[col[e, il]], col[e, jf]
        vc, vf = self.v[ci], self.v[f]
        free_c = idm_free(vc, v0[ci], p["a_max"][ci], p["b_comf"][ci])
        a_stop = p["a_max"][ci] * (free_c - idm_interaction(vc, 0.0, gap_s[ci], p["headway"][ci], 1.0, self.sq[ci]))
        a_lead = p["a_max"][ci] * (free_c - idm_interaction(vc, vl, gl, p["headway"][ci], p["gap_min"][ci],
                                                               self.sq[ci]))
        a_new = np.minimum(acc_follow(a_lead, vc, vl, acc[col[e, il]], gl, p["a_max"][ci], p["b_comf"][ci]), a_stop)
        has_f = np.isfinite(gf)
        a_f = p["a_max"][f] * (idm_free(vf, v0[f], p["a_max"][f], p["b_comf"][f]) -
                               idm_interaction(vf, vc, gf, p["headway"][f], p["gap_min"][f], self.sq[f]))
        a_f_new = np.where(has_f, acc_follow(a_f, vf, vc, acc[ci], gf, p["a_max"][f], p["b_comf"][f]), 0.0)
        b_safe = np.where(is_forced, p["lc_b_safe"][ci], 2.0)
        min_gap = np.where(is_forced, 1.0, 3.0)
        safe = (gl > min_gap) & (gf > min_gap) & (a_f_new > -b_safe) & (a_new > -b_safe)
        gain = a_new - acc[ci] + p["politeness"][ci] * np.where(has_f, a_f_new - acc[f], 0.0) + 0.1 * side
        want = safe & (is_forced | (gain > MOBIL_THRESHOLD))
        self.lc_wait[ci[is_forced]] = ~safe[is_forced] & p["lc_patient"][ci[is_forced]].astype(bool)
        if not want.any():
            return
        done: set[int] = set()
        changed: set[int] = set()
        for q in np.flatnonzero(want)[np.argsort(-gain[want], kind="stable")]:
            i = int(ci[q])
            if i in done or int(b[q]) in changed:  # one change per scenario and step keeps gaps consistent
                continue
            done.add(i)
            changed.add(int(b[q]))
            dur = float(p["lc_dur"][i])
            self.shadows[b[q]].append(len(self.sh_owner))
            self.sh_owner.append(i)
            self.sh_route.append(int(self.route[i]))
            self.sh_off.append(float(self.s[i] - s_t[q]))
            self.sh_end.append(t + 0.6 * dur)
            self.sh_live = np.append(self.sh_live, True)
            self.route[i], self.s[i] = tgt[q], s_t[q]
            self.lc_t0[i], self.lc_T[i] = t, dur
            self.lc_d0[i] = self.lc_w[i] if side[q] == 1 else -self.lc_w[i]  # old lane: left if going right
            self.lc_next[i] = t + dur + 2.0
            if is_forced[q]:
                self.lc_side[i] = -1
                self.lc_wait[i] = False
        self._routes_changed(sorted(changed), zones=True)

    def expire_shadows(self, t: float) -> None:
        """A changing vehicle leaves its old lane once 60 % of the change is done (no rebuild needed)."""
        if len(self.sh_end):
            self.sh_live &= np.array(self.sh_end) > t

    def integrate(self) -> None:
        """Ballistic step to t_k + DT_SIM, never backwards."""
        alive, v, acc = self.alive(), self.v, self.acc
        v1 = v + acc * DT_SIM
        ds = np.where(v1 < 0.0, v * v / (2.0 * np.maximum(-acc, 1e-9)), 0.5 * (v + np.maximum(v1, 0.0)) * DT_SIM)
        self.s = self.s + np.where(alive, ds, 0.0)
        self.v = np.where(alive, np.maximum(v1, 0.0), self.v)
        self.gone |= alive & (self.s + self.f_off > self.length - 0.2)


def simulate(spec: ScenarioSpec) -> Rollout:
    """Simulate one scenario (see ``simulate_batch``)."""
    return simulate_batch([spec])[0]


def simulate_batch(specs: list[ScenarioSpec], t_end: float = T_END) -> list[Rollout]:
    """Run the traffic of several independent scenarios together and record 101 frames each.

    ``t_end`` > T_END [s] records more frames (closed-loop evaluation's log). The first 100 are
    the same as with the default; the default's last frame (t = T_END) holds the state before the
    decisions taken at that instant (lane changes, spawns), a longer run's frame after them. The
    scene is always the default's (101 frames, the same bytes).
    """
    bt = Batch(specs, t_end)
    n_steps = bt.n_steps
    names = ("route", "s", "v", "acc", "alive", "lc_t0", "lc_d0", "lc_T", "light")
    rec = {name: [] for name in names}
    head = None
    for k in range(n_steps + 1):
        t = T_START + k * DT_SIM
        bt.expire_shadows(t)
        if k == N_STEPS < n_steps:  # what the default simulation records last, for the scene
            head = {name: v[:] for name, v in rec.items()}
            _record(bt, k, head)
            bt.extend_zones()
        if k < n_steps:
            bt.decide(k)  # may switch routes (lane changes) at t before moving
        if k >= REC_FROM:
            _record(bt, k, rec)
        if k < n_steps:
            bt.integrate()
    out = _render(bt, {name: np.stack(v, axis=1) for name, v in rec.items()})  # (M, 51) each
    if head is not None:
        for ro, short in zip(out, _render(bt, {name: np.stack(v, axis=1) for name, v in head.items()})):
            ro.scene, ro.observed = short.scene, short.observed
    return out


def _record(bt: Batch, k: int, rec: dict[str, list]) -> None:
    """Append the recorded quantities of dynamics state k."""
    rec["route"].append(bt.route.copy())
    rec["s"].append(bt.s.copy())
    rec["v"].append(bt.v.copy())
    rec["acc"].append(bt.acc.copy())
    rec["alive"].append(bt.alive())
    rec["lc_t0"].append(bt.lc_t0.copy())
    rec["lc_d0"].append(bt.lc_d0.copy())
    rec["lc_T"].append(bt.lc_T.copy())
    rec["light"].append(bt.lights[bt.light_row, k])


def _render(bt: Batch, rec: dict[str, np.ndarray]) -> list[Rollout]:
    """Dynamics states every 0.2 s -> exact constant-acceleration kinematics every 0.1 s."""
    n_t = 2 * rec["s"].shape[1] - 1  # NUM_T unless the simulation ran past T_END
    kk = np.arange(n_t)
    q, tau = kk // 2, (kk % 2) * DT_REC  # (T,) dynamics state index, time since it
    v0, a0 = rec["v"][:, q], rec["acc"][:, q]  # (M, T)
    v1 = v0 + a0 * tau
    stopped = v1 < 0.0
    s = rec["s"][:, q] + np.where(stopped, v0 * v0 / (2.0 * np.maximum(-a0, 1e-9)), v0 * tau + 0.5 * a0 * tau * tau)
    speed = np.maximum(v1, 0.0)
    accel = np.where(stopped | ((v0 <= 0.0) & (a0 <= 0.0)), 0.0, a0)
    route = rec["route"][:, q]
    alive = rec["alive"][:, q] & ((tau == 0.0) | rec["alive"][:, np.minimum(q + 1, q[-1])])
    t = T_REC + DT_REC * kk  # (T,) [s]
    x, y, heading, h, kap, lateral, d_dot, d_ddot, changing = _frames(bt, route, s, speed, t, rec["lc_t0"][:, q],
                                                                      rec["lc_d0"][:, q], rec["lc_T"][:, q])
    xy = np.stack([x, y], axis=-1)
    size = np.stack([bt.p["length"], bt.p["width"]], -1)
    groups_now = bt.lights.reshape(bt.b, 3, -1)[:, :2, int(round((0.0 - T_START) / DT_SIM))]  # (B, 2) at t = 0
    out = []
    for b, spec in enumerate(bt.specs):
        a = slice(bt.first[b], bt.first[b] + bt.count[b])
        local_route = route[a] - bt.route_base[bt.net_of[b]]
        ro = Rollout(spec, t, xy[a], heading[a], speed[a], accel[a], alive[a], local_route, s[a], lateral[a],
                     rec["light"][a][:, q], changing[a], bt.kind[a], size[a], bt.f_off[a], bt.parked[a])
        ch, sh = np.cos(h[a]), np.sin(h[a])
        ro.velocity = np.stack([speed[a] * ch - d_dot[a] * sh, speed[a] * sh + d_dot[a] * ch], axis=-1)
        if n_t == NUM_T:  # (a longer rollout gets the scene of its first 101 frames, simulate_batch)
            ro.scene = _scene(spec, ro, h[a], kap[a], d_dot[a], d_ddot[a], groups_now[b])
        out.append(ro)
    return out


def _frames(bt: Batch, route, s, speed, t, lc_t0, lc_d0, lc_T):
    """Poses of agents at arc lengths ``s`` (M, T) on global routes ``route`` (M, T) at times ``t`` (T,).

    ``lc_*`` (M, T): the lane-change state in effect. Returns (M, T) arrays x, y, heading (local
    map frame, reference point), the route tangent h, its curvature, the lateral offset and its
    first and second time derivatives, and whether a lane change is under way.
    """
    # Route geometry at s: one binary search, then linear interpolation of x, y, heading, curvature.
    # (Weights from route-local arc lengths, so that the result does not depend on the batch.)
    s_route = np.clip(s, 0.0, bt.route_length[route])
    j = np.clip(np.searchsorted(bt.g_s, bt.route_s0[route] + s_route, side="right"), 1, len(bt.g_s) - 1)
    j -= (s_route < bt.g_ls[j - 1]) & (j > bt.route_p0[route] + 1)  # undo the offset's rounding: the
    j += (s_route >= bt.g_ls[j]) & (j < bt.route_p0[route] + bt.route_np[route] - 1)  # segment in local s
    ls0, ls1 = bt.g_ls[j - 1], bt.g_ls[j]
    w = np.clip((s_route - ls0) / np.where(ls1 > ls0, ls1 - ls0, 1.0), 0.0, 1.0)
    x, y, h, kap = ((1.0 - w) * g[j - 1] + w * g[j] for g in (bt.g_x, bt.g_y, bt.g_h, bt.g_k))
    # Lateral offsets: cyclists keep right; lane changes follow a quintic (only agents that change).
    lateral = np.broadcast_to(bt.p["d_bias"][:, None], s.shape).copy()
    d_dot, d_ddot = np.zeros_like(s), np.zeros_like(s)
    changing = np.zeros(s.shape, dtype=bool)
    lc = np.flatnonzero(np.isfinite(lc_t0).any(1))
    if lc.size:
        lc_t0, d0, dur = lc_t0[lc], lc_d0[lc], lc_T[lc]
        prof, dprof, ddprof = _quintic(np.clip((t[None, :] - lc_t0) / dur, 0.0, 1.0))
        changing[lc] = (t[None, :] > lc_t0) & (t[None, :] < lc_t0 + dur)
        lateral[lc] += d0 * prof
        d_dot[lc], d_ddot[lc] = d0 * dprof / dur, d0 * ddprof / (dur * dur)
    has_lat = np.flatnonzero((lateral != 0.0).any(1))
    if has_lat.size:
        lat, hh = lateral[has_lat], h[has_lat]
        x[has_lat] -= lat * np.sin(hh)
        y[has_lat] += lat * np.cos(hh)
    heading = h.copy()
    if lc.size:
        heading[lc] += np.arctan2(d_dot[lc], np.maximum(speed[lc], 1.0))
    return x, y, heading, h, kap, lateral, d_dot, d_ddot, changing


def _noise_weights() -> np.ndarray:
    """(T, K) linear interpolation from noise knots every NOISE_KNOT_S to the recorded frames."""
    t = T_REC + DT_REC * np.arange(NUM_T)
    knots = np.arange(T_REC, T_END + NOISE_KNOT_S / 2, NOISE_KNOT_S)
    w = np.zeros((NUM_T, len(knots)))
    for k in range(len(knots)):
        w[:, k] = np.interp(t, knots, np.eye(len(knots))[k])
    return w


NOISE_KNOT_S = 1.0  # [s] tracker noise is correlated in time: independent values every second, linear between
_NOISE_W = _noise_weights()


def _scene(spec: ScenarioSpec, ro: Rollout, h_path, kap, d_dot, d_ddot, groups_now: np.ndarray,
           rng: np.random.Generator | None = None) -> WorldScene:
    """The global-frame WorldScene (float64) with measurement noise on the other agents."""
    net = spec.net
    gx, gy, rot = spec.pose
    c, sn = np.cos(rot), np.sin(rot)
    rmat_t = np.array([[c, sn], [-sn, c]])  # transpose of the local -> global rotation
    origin = np.array([gx, gy])

    ego_pose, ego_vel, ego_acc = ego_state(ro.xy[0], ro.heading[0], h_path[0], ro.speed[0], ro.accel[0], kap[0],
                                           d_dot[0], d_ddot[0])
    ego_pose = np.concatenate([ego_pose[:, :2] @ rmat_t + origin, ego_pose[:, 2:] + rot], axis=-1)
    # Other agents observed while alive and within range of the ego.
    rel = ro.xy[1:] - ro.xy[:1]
    valid = ro.alive[1:] & (rel[..., 0] ** 2 + rel[..., 1] ** 2 < OBS_RANGE_M ** 2)
    keep = np.flatnonzero(valid.any(1))
    valid = valid[keep]
    idx = keep + 1
    ro.observed = idx
    h = ro.heading[idx]
    ch, sh = np.cos(h_path[idx]), np.sin(h_path[idx])
    vel = np.stack([ro.speed[idx] * ch - d_dot[idx] * sh, ro.speed[idx] * sh + d_dot[idx] * ch], axis=-1)
    # Correlated tracker noise: (K, 5 channels, knots) -> (K, T, 5): x, y, heading, vx, vy.
    rng = rng if rng is not None else spec.cast.rng
    ped = (ro.kind[idx] == PEDESTRIAN)[:, None]
    sigma = np.where(ped, np.array([NOISE["pos"][1]] * 2 + [NOISE["heading"][1]] + [NOISE["vel"][1]] * 2),
                     np.array([NOISE["pos"][0]] * 2 + [NOISE["heading"][0]] + [NOISE["vel"][0]] * 2))  # (K, 5)
    knots = rng.standard_normal((len(idx), 5, _NOISE_W.shape[1]))
    noise = np.matmul(knots, _NOISE_W.T).transpose(0, 2, 1) * sigma[:, None, :]  # (K, T, 5)
    xy = ro.xy[idx] + noise[..., :2]
    agent_pose = np.concatenate([xy @ rmat_t + origin, (h + noise[..., 2] + rot)[..., None]], axis=-1)
    agent_vel = (vel + noise[..., 3:]) @ rmat_t

    lane_pts = net.map_lane_points @ rmat_t + origin
    lanes_g = [lane_pts[a:b] for a, b in net.map_lane_slices]
    cw_pts = net.crosswalk_points @ rmat_t + origin
    lights = np.full(len(net.map_lane_ids), UNKNOWN, dtype=np.int64)
    if spec.signals is not None:
        has = net.map_lane_signal >= 0
        lights[has] = groups_now[net.map_lane_signal[has]]
    route_idx = sorted({k for r in set(ro.route[0].tolist()) for k in net.roadblock_lanes(r)})
    return WorldScene(
        ego_pose=ego_pose, ego_velocity=ego_vel @ rmat_t, ego_acceleration=ego_acc @ rmat_t,
        agent_pose=agent_pose, agent_velocity=agent_vel, agent_size=ro.size[idx],
        agent_type=ro.kind[idx], agent_valid=valid,
        lanes=lanes_g, lane_lights=lights,
        crosswalks=[cw_pts[a:b] for a, b in net.crosswalk_slices],
        route_lanes=[lanes_g[k] for k in route_idx],
    )
