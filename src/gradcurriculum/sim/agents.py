"""Traffic participants: sizes, behaviour parameters and the vectorised behaviour models.

Every agent (the ego is agent 0) moves along a route of the road network by arc length
``s`` [m] (lane keeping on the centreline, arc-length parametrised), with a speed ``v``
[m/s] along it and a lateral offset that is non-zero only during lane changes (quintic
profile) and for cyclists (they keep right). The models, each a few array operations over
all agents (of a whole batch of scenarios) per step:

- **car following**: the ACC model (Kesting et al. 2010), i.e. IDM (Treiber et al. 2000)
  blended with the constant-acceleration heuristic so that cut-ins and merges in front
  are not answered with emergency braking, against every leader on a route sharing the
  lane; IDM against a standing obstacle at the nearest stop position (red or yellow
  light, a blocked conflict zone, a scripted stop), braking at most 1.2 x what stopping
  there needs.
- **gap acceptance** at conflict zones (crossing lanes, crosswalks): an agent without
  right of way enters only if the other agent arrives after it has cleared the zone plus
  a safety margin; nobody enters an occupied zone; vehicles yield to pedestrians about to
  cross, pedestrians wait for vehicles that could not stop comfortably.
- **merging** (on-ramps, bay exits, turns into one lane): a zipper; before the merge point
  both routes see each other as one lane, the merging vehicle enters only where the
  main-lane follower need not brake harder than 2 m/s^2, polite drivers let it in.
- **MOBIL** discretionary lane changes (Kesting et al. 2007) on multi-lane roads, plus
  wanted (scripted) lane changes for cut-ins and the ego, executed when safe.
- **kinematic limits**: acceleration in [-b_max, a_max], speed <= v_max, jerk limits,
  and a curvature speed limit (lateral acceleration and yaw rate) anticipated ahead.

Pedestrians walk along walkways across crosswalks; parked vehicles never move.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass

import numpy as np

from gradcurriculum.scenario.contract import BICYCLE, PEDESTRIAN, VEHICLE
from gradcurriculum.sim.roads import (
    ZONE_COURTESY,
    ZONE_FCFS,
    ZONE_MERGE,
    ZONE_PED_VEH,
    ZONE_VEH_PED,
    ZONE_YIELD,
    RoadNetwork,
)

# Kinematic limits per agent type (the tests check recorded motion against them).
V_MAX = {VEHICLE: 25.0, BICYCLE: 9.0, PEDESTRIAN: 2.5}  # [m/s]
A_MAX = {VEHICLE: 3.0, BICYCLE: 1.5, PEDESTRIAN: 1.5}  # [m/s^2]
B_MAX = {VEHICLE: 7.0, BICYCLE: 4.0, PEDESTRIAN: 3.0}  # [m/s^2]
YAW_RATE_MAX = 1.0  # [rad/s] vehicles and cyclists; the curvature limit keeps them well below

ZONE_MARGIN_M = 0.6  # [m] longitudinal clearance added to every conflict-zone occupancy
PED_WATCH_M = 2.5  # [m] a pedestrian this close to a crosswalk zone makes vehicles yield
LC_MIN_SPEED = 4.0  # [m/s] no lane changes below this speed

# name: (length range [m], width range [m]); trucks up to 10 m.
SIZES = {
    "car": ((4.2, 5.0), (1.75, 1.95)),
    "van": ((5.0, 6.0), (1.95, 2.15)),
    "truck": ((7.5, 10.0), (2.35, 2.55)),
    "bicycle": ((1.6, 1.9), (0.55, 0.7)),
    "pedestrian": ((0.5, 0.75), (0.5, 0.75)),
}
VEHICLE_MIX = (("car", 0.8), ("van", 0.14), ("truck", 0.06))


@dataclass
class AgentParams:
    """Per-agent model parameters (arrays of length N once stacked)."""

    kind: int
    length: float
    width: float
    front: float  # [m] reference point -> front bumper along the route
    rear: float  # [m] reference point -> rear bumper
    route: int
    s: float
    v: float
    v_des: float  # [m/s] desired speed at speed class 1 (vehicles scale it by the lane's class)
    headway: float = 1.5  # [s] IDM T
    gap_min: float = 2.0  # [m] IDM s0
    a_max: float = 1.5  # [m/s^2] IDM a
    b_comf: float = 2.0  # [m/s^2] IDM b
    b_max: float = 6.0  # [m/s^2] hardest braking
    jerk_up: float = 6.0  # [m/s^3] fastest increase of acceleration
    jerk_down: float = 30.0  # [m/s^3] fastest build-up of braking
    yield_b: float = 2.0  # gives way only if it can stop at this multiple of b_comf
    t_safe: float = 1.5  # [s] gap-acceptance margin
    politeness: float = 0.3  # MOBIL p
    mobil: bool = False
    d_bias: float = 0.0  # [m] constant lateral offset (left positive)
    parked: bool = False
    spawn_t: float = -np.inf  # [s] enters at the start of its route (s ~ 0) at this time, once the way is clear
    stop_s: float = np.inf  # [m] scripted stop position on the route
    stop_until: float = -np.inf  # [s] ... held until this time
    brake_t: float = np.inf  # [s] scripted hard braking starts
    brake_dur: float = 0.0  # [s]
    brake_decel: float = 0.0  # [m/s^2]
    lc_t: float = np.inf  # [s] scripted lane change wanted from this time
    lc_side: int = -1  # 0 left, 1 right
    lc_b_safe: float = 2.0  # [m/s^2] braking it may impose on the new follower
    lc_dur: float = 4.0  # [s] duration of its lane changes
    lc_patient: bool = True  # drops back to find a gap when a wanted lane change is unsafe
    watch_m: float = PED_WATCH_M  # [m] pedestrian watch distance for vehicles


class Cast:
    """Assembles the agents of one scenario (agent 0 is the ego) and checks initial clearance."""

    def __init__(self, net: RoadNetwork, rng: np.random.Generator, speed_limit: float, max_agents: int = 40):
        self.net = net
        self.rng = rng
        self.speed_limit = speed_limit  # [m/s]
        self.max_agents = max_agents  # including the ego
        self.agents: list[AgentParams] = []

    @property
    def full(self) -> bool:
        return len(self.agents) >= self.max_agents

    # ------------------------------------------------------------ placement
    def clear(self, route: int, s: float, length: float, gap: float = 2.0, v: float = 0.0) -> bool:
        """Is there room at ``s`` on ``route`` for an agent of ``length`` moving at ``v``?

        Room means ``gap`` [m] plus 0.8 s of the follower's speed between bumpers, to every
        placed agent on a route sharing the lane (so nobody starts on top of or tailgating
        someone).
        """
        shift, lo, hi = self.net.shift_list[route], self.net.lo_list[route], self.net.hi_list[route]
        for a in self.agents:
            r = a.route
            if lo[r] == np.inf or a.spawn_t > -np.inf:
                continue
            s_a = a.s - shift[r]
            if not lo[r] - 10.0 <= s_a <= hi[r] + 10.0:
                continue
            if s_a >= s:  # a is ahead: the new agent follows it
                if (s_a - a.rear) - (s + length / 2) < gap + 0.8 * v:
                    return False
            elif (s - length / 2) - (s_a + a.front) < gap + 0.8 * a.v:
                return False
        return True

    def on_connector(self, route: int, s: float, length: float) -> bool:
        """Within ``length`` of a connector (intersection, ramp or bay taper) on the route?"""
        return any(a - length < s < b + length for a, b in self.net.route_connectors[route])

    def in_zone(self, route: int, s: float, length: float) -> bool:
        """Within ``length`` + 3 m of a conflict zone (crosswalk, merge) on the route?"""
        return any(a - length - 3.0 < s < b + length + 3.0 for a, b in self.net.route_zone_spans[route])

    def sample_size(self, kind: str) -> tuple[float, float]:
        (l0, l1), (w0, w1) = SIZES[kind]
        u = self.rng.random(2)
        return l0 + (l1 - l0) * float(u[0]), w0 + (w1 - w0) * float(u[1])

    def sample_vehicle_kind(self, allow_truck: bool = True) -> str:
        u = self.rng.random() * (1.0 if allow_truck else 1.0 - VEHICLE_MIX[-1][1])
        for name, share in VEHICLE_MIX:
            if u < share:
                return name
            u -= share
        return VEHICLE_MIX[-2][0]

    # ------------------------------------------------------------ adding agents
    def add(self, params: AgentParams) -> int | None:
        if self.full:
            return None
        self.agents.append(params)
        return len(self.agents) - 1

    def vehicle(self, route: int, s: float, v: float | None = None, kind: str | None = None,
                check: bool = True, size: tuple[float, float] | None = None, **overrides) -> int | None:
        """A driver with sampled size and IDM parameters; None if the spot is not clear."""
        rng = self.rng
        kind = kind or self.sample_vehicle_kind()
        length, width = self.sample_size(kind) if size is None else size
        truck = kind == "truck"
        u = rng.random(8).tolist()
        v_des = self.speed_limit * (0.85 + 0.25 * u[0]) * (0.9 if truck else 1.0)
        v_start = min(v_des * (0.7 + 0.3 * u[1]) if v is None else v, self.curve_speed(route, s))
        if check and not self.clear(route, s, length, v=v_start):
            return None
        p = AgentParams(
            VEHICLE, length, width, length / 2, length / 2, route, s, v_start, v_des,
            headway=1.0 + 0.8 * u[2], gap_min=1.5 + 1.5 * u[3],
            a_max=(0.6 + 0.4 * u[4]) if truck else (1.0 + u[4]),
            b_comf=1.5 + u[5], b_max=4.5 if truck else 6.0,
            t_safe=1.2 + u[6], politeness=0.1 + 0.4 * u[7],
        )
        for k, val in overrides.items():
            setattr(p, k, val)
        return self.add(p)  # (v_start: nobody starts faster than the road ahead allows)

    def curve_speed(self, route: int, s: float) -> float:
        """[m/s] the route's curvature speed limit at s (already braking for bends ahead)."""
        net = self.net
        k = net.grid_offset[route] + min(max(int(s), 0), net.grid_size[route] - 1)
        return float(net.grid_vcurve[k])

    def parked(self, route: int, s: float, kind: str = "car", check: bool = True) -> int | None:
        length, width = self.sample_size(kind)
        if check and not self.clear(route, s, length, gap=0.8):
            return None
        return self.add(AgentParams(VEHICLE, length, width, length / 2, length / 2, route, s, 0.0, 0.0,
                                    parked=True))

    def cyclist(self, route: int, s: float, v: float | None = None, check: bool = True,
                **overrides) -> int | None:
        rng = self.rng
        length, width = self.sample_size("bicycle")
        v_des = rng.uniform(4.0, 7.0)
        if check and not self.clear(route, s, length, v=v_des if v is None else v):
            return None
        d_bias = -(self.net.lane_width / 2 - width / 2 - 0.35)  # keep right
        p = AgentParams(BICYCLE, length, width, length / 2, length / 2, route, s,
                        v_des if v is None else v, v_des, headway=1.0, gap_min=1.5, a_max=1.0,
                        b_comf=1.5, b_max=3.5, t_safe=2.0, d_bias=d_bias)
        for k, val in overrides.items():
            setattr(p, k, val)
        return self.add(p)

    def pedestrian(self, route: int, s: float, v: float | None = None, check: bool = True,
                   **overrides) -> int | None:
        rng = self.rng
        length, width = self.sample_size("pedestrian")
        if check and not self.clear(route, s, length, gap=0.3):
            return None
        v_des = rng.uniform(1.0, 1.6)
        p = AgentParams(PEDESTRIAN, length, width, length / 2, length / 2, route, s,
                        v_des if v is None else v, v_des, headway=0.5, gap_min=0.4, a_max=1.0,
                        b_comf=1.5, b_max=3.0, jerk_up=10.0, t_safe=1.5)
        for k, val in overrides.items():
            setattr(p, k, val)
        return self.add(p)

    def fill(self, route: int, s_from: float, s_to: float, mean_gap: float, v: float | None = None,
             trucks: bool = True, cyclists: float = 0.0, **overrides) -> list[int]:
        """Traffic along [s_from, s_to] of a route: exponential gaps (plus a speed-dependent minimum)."""
        rng, ids = self.rng, []
        s = s_from + rng.uniform(0.0, mean_gap)
        while s < s_to and not self.full:
            if rng.random() < cyclists:
                i = self.cyclist(route, s) if not self.on_connector(route, s, 2.0) else None
            elif not self.on_connector(route, s, 6.0) and not self.in_zone(route, s, 6.0):
                i = self.vehicle(route, s, v, kind=self.sample_vehicle_kind(trucks), **overrides)
            else:
                i = None
            if i is not None:
                ids.append(i)
                a = self.agents[i]
                vv = a.v
                s += a.length + vv * a.headway * rng.uniform(0.9, 1.6) + a.gap_min
            s += rng.exponential(mean_gap)
        return ids


_PARAM_NAMES = tuple(AgentParams.__dataclass_fields__)
_GET_PARAMS = operator.attrgetter(*_PARAM_NAMES)


def stack(agents: list[AgentParams]) -> dict[str, np.ndarray]:
    """List of AgentParams -> dict of (N,) arrays."""
    columns = zip(*map(_GET_PARAMS, agents))
    return {name: np.array(col) for name, col in zip(_PARAM_NAMES, columns)}


# ---------------------------------------------------------------- behaviour models
def idm_interaction(v, v_l, gap, headway, gap_min, sq):
    """IDM braking term (s*/s)^2 against one obstacle; ``sq`` = 2 sqrt(a b) per agent."""
    s_star = gap_min + np.maximum(0.0, v * headway + v * (v - v_l) / sq)
    return (s_star / np.maximum(gap, 0.05)) ** 2


def idm_free(v, v0, a_max, b_comf):
    """IDM free-road term 1 - (v/v0)^4; above v0 it slows down at most at b_comf."""
    x = v / v0
    x2 = x * x
    return np.maximum(1.0 - x2 * x2, -b_comf / a_max)


ACC_COOLNESS = 0.99  # c of the ACC model


def acc_follow(a_idm, v, v_l, a_l, gap, a_max, b_comf):
    """ACC model (Kesting et al. 2010): IDM blended with the constant-acceleration heuristic.

    When a leader appears close ahead but is not slower (a cut-in, a merge), plain IDM
    brakes far too hard; CAH estimates the deceleration actually needed assuming the
    leader keeps its acceleration ``a_l``, and ACC only brakes about as much as that.
    """
    a_t = np.minimum(a_l, a_max)
    gap = np.maximum(gap, 0.1)
    closing = v_l * (v - v_l) <= -2.0 * gap * a_t
    den = np.maximum(v_l * v_l - 2.0 * gap * a_t, 1e-6)
    dv = np.maximum(v - v_l, 0.0)
    a_cah = np.where(closing, v * v * a_t / den, a_t - dv * dv / (2.0 * gap))
    blend = (1.0 - ACC_COOLNESS) * a_idm + ACC_COOLNESS * (a_cah + b_comf * np.tanh((a_idm - a_cah) / b_comf))
    return np.where(a_idm >= a_cah, a_idm, blend)


def time_to_cover(d, v, a, v_max):
    """[s] to travel d >= 0 [m] from speed v accelerating at a, at most at v_max (a lower bound)."""
    d = np.maximum(d, 0.0)
    return np.maximum((np.sqrt(v * v + 2.0 * a * d) - v) / a, d / v_max)


def _expand(starts: np.ndarray, counts: np.ndarray):
    """Flatten ranges [starts[k], starts[k] + counts[k]): (range index, position) of every element."""
    owner = np.repeat(np.arange(len(counts)), counts)
    pos = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts) + np.repeat(starts, counts)
    return owner, pos


@dataclass
class ZoneEntries:
    """Directed agent pairs that meet in a conflict zone (from the network's route zones)."""

    i: np.ndarray  # (K,) agent that decides
    j: np.ndarray  # (K,) the other agent
    ra: np.ndarray  # (K,) i's route for which the entry holds
    rb: np.ndarray  # (K,) j's route
    zi: np.ndarray  # (K, 2) [in, out] on ra
    zj: np.ndarray  # (K, 2) [in, out] on rb
    rule: np.ndarray  # (K,) ZONE_*

    @classmethod
    def build(cls, net: RoadNetwork, route_sets: list[set[int]], s0: np.ndarray, reach: np.ndarray):
        """Entries for agents whose possible routes (current + lane-change targets) meet in a zone.

        ``reach`` (N,) [m] how far each agent can travel in the simulated time; zones behind
        an agent or beyond its reach are dropped.
        """
        ma = np.array([a for a, rs in enumerate(route_sets) for _ in rs], dtype=np.int64)  # membership
        mr = np.array([r for rs in route_sets for r in rs], dtype=np.int64)
        order = np.argsort(mr, kind="stable")
        ma, mr = ma[order], mr[order]
        n_routes = len(net.routes)
        r_count = np.bincount(mr, minlength=n_routes)
        r_start = np.cumsum(r_count) - r_count
        # (agent, zone) for every zone on a route the agent may take ...
        k1, z1 = _expand(net.zone_start[mr], net.zone_count[mr])
        a1 = ma[k1]
        # ... times every agent that may take the zone's other route.
        rb = net.zone_rb[z1]
        k2, pos = _expand(r_start[rb], r_count[rb])
        ii, zz, jj = a1[k2], z1[k2], ma[pos]
        zi, zj = net.zone_a[zz], net.zone_b[zz]
        rel = (ii != jj) & (zi[:, 1] > s0[ii] - 25.0) & (zi[:, 0] < s0[ii] + reach[ii]) & \
              (zj[:, 1] > s0[jj] - 25.0) & (zj[:, 0] < s0[jj] + reach[jj])
        return cls(ii[rel], jj[rel], net.zone_ra[zz][rel], net.zone_rb[zz][rel], zi[rel], zj[rel],
                   net.zone_rule[zz][rel])

    def shifted(self, agent_base: int, route_base: int) -> ZoneEntries:
        """The same entries with agent and route ids offset (for a batch of scenarios)."""
        return ZoneEntries(self.i + agent_base, self.j + agent_base, self.ra + route_base, self.rb + route_base,
                           self.zi, self.zj, self.rule)

    @classmethod
    def concat(cls, parts: list[ZoneEntries]) -> ZoneEntries:
        return cls(*(np.concatenate([getattr(p, f) for p in parts])
                     for f in ("i", "j", "ra", "rb", "zi", "zj", "rule")))


class ZoneRules:
    """Gap acceptance and occupancy at conflict zones, evaluated on the entries that matter now.

    Every ``REFRESH`` steps (and whenever routes change) the entries whose two agents are
    on the entry's routes and close enough to their zones to matter within that time are
    gathered with their per-agent parameters; each step then evaluates only those.
    """

    REFRESH = 10  # dynamics steps between refreshes of the near subset
    HORIZON_S = 10.0  # [s] the other agent matters if it can reach the zone within this

    def __init__(self, e: ZoneEntries, ranges: list[tuple[int, int]], p: dict[str, np.ndarray],
                 v_floor: np.ndarray, f_off, r_off, dt: float):
        self.e, self.ranges, self.p, self.v_floor, self.f_off, self.r_off = e, ranges, p, v_floor, f_off, r_off
        self.look = self.REFRESH * dt  # [s] how far ahead a refresh must see
        self.k = np.zeros(0, dtype=np.int64)
        self.sub: dict[str, np.ndarray] = {}

    def _near(self, k: np.ndarray, route, present, s, v) -> np.ndarray:
        """The entries among k that can matter before the next refresh."""
        e, p = self.e, self.p
        i, j = e.i[k], e.j[k]
        v_i, v_j = np.maximum(v[i], p["v_des"][i]), np.maximum(v[j], p["v_des"][j])
        di = e.zi[k, 0] - (s[i] + self.f_off[i])
        dj = e.zj[k, 0] - (s[j] + self.f_off[j])
        near = (route[i] == e.ra[k]) & (route[j] == e.rb[k]) & present[i] & present[j] & \
            (di < 25.0 + v_i * (8.0 + self.look)) & (s[i] - self.r_off[i] < e.zi[k, 1] + 1.0) & \
            (dj < 10.0 + (v_j + 2.0) * (self.HORIZON_S + self.look)) & (s[j] - self.r_off[j] < e.zj[k, 1] + 1.0)
        return k[near]

    def refresh(self, route, present, s, v, scenarios=None) -> None:
        """Re-select the near entries, of all scenarios or only of those given (after route changes)."""
        if scenarios is None:
            self.k = self._near(np.arange(len(self.e.i)), route, present, s, v)
        else:
            idx = np.concatenate([np.arange(*self.ranges[b]) for b in scenarios])
            if idx.size == 0:
                return
            inside = np.zeros(len(self.e.i), dtype=bool)
            inside[idx] = True
            old, new = self.k[inside[self.k]], self._near(idx, route, present, s, v)
            if np.array_equal(old, new):
                return
            self.k = np.sort(np.concatenate([self.k[~inside[self.k]], new]))
        e, p, k = self.e, self.p, self.k
        i, j, rule = e.i[k], e.j[k], e.rule[k]
        self.sub = dict(
            i=i, j=j, zi0=e.zi[k, 0] - ZONE_MARGIN_M, zi1=e.zi[k, 1] + ZONE_MARGIN_M,
            zj0=e.zj[k, 0] - ZONE_MARGIN_M, zj1=e.zj[k, 1] + ZONE_MARGIN_M,
            yld=rule == ZONE_YIELD, fcfs=rule == ZONE_FCFS, vp=rule == ZONE_VEH_PED, pv=rule == ZONE_PED_VEH,
            i_after_j=i > j, vf_i=self.v_floor[i], vf_j=self.v_floor[j], a_go=0.6 * p["a_max"][i],
            vmax_i=np.maximum(p["v_des"][i], 1.0), t_safe=p["t_safe"][i], watch=p["watch_m"][i],
            b4_i=2.0 * p["yield_b"][i] * p["b_comf"][i], b3_j=3.2 * p["b_comf"][j],
            polite=(rule == ZONE_COURTESY) & (p["politeness"][i] > 0.2),  # three drivers in four
            merge=rule == ZONE_MERGE, occupancy=(rule != ZONE_MERGE) & (rule != ZONE_COURTESY),
            amax_j=p["a_max"][j], bcomf_j=p["b_comf"][j], headway_j=p["headway"][j],
            gapmin_j=p["gap_min"][j], sq_j=2.0 * np.sqrt(p["a_max"][j] * p["b_comf"][j]),
        )

    def stops(self, alive, front, rear, v, acc, free, held) -> np.ndarray:
        """(N,) [m] the nearest zone entry each agent must keep its front bumper behind (inf: none).

        ``acc``: last accelerations, ``free``: IDM free-road terms (for the merge gap check).
        """
        stop = np.full(len(front), np.inf)
        z = self.sub
        i, j = z["i"], z["j"]
        if len(i) == 0:
            return stop
        fi, fj, vi, vj = front[i], front[j], v[i], v[j]
        before_i, before_j = fi <= z["zi0"] + 0.2, fj <= z["zj0"]  # (a stopped agent may creep 0.2 m)
        occ_j = ~before_j & (rear[j] < z["zj1"]) & z["occupancy"]
        dist_i, dist_j = z["zi0"] - fi, z["zj0"] - fj
        t_arr_i = dist_i / np.maximum(vi, z["vf_i"])
        t_arr_j = dist_j / np.maximum(vj, z["vf_j"])
        t_clr = time_to_cover(z["zi1"] - rear[i], vi, z["a_go"], z["vmax_i"])
        conflict = before_j & (t_arr_j < t_clr + z["t_safe"])
        later = (t_arr_i > t_arr_j) | ((t_arr_i == t_arr_j) & z["i_after_j"])
        can_yield = vi * vi < z["b4_i"] * (dist_i + 0.5)  # could stop at yield_b x its comfortable braking
        j_cannot_stop = vj * vj > z["b3_j"] * (dist_j - 1.0)
        ped_near = before_j & (dist_j < z["watch"]) & ~held[j]
        waiting = before_j & (dist_j < 4.0) & (vj < 2.0)  # someone waiting to merge in
        # Merging: measured to the merge point, is j far enough behind (and would it brake gently)
        # or far enough ahead? zi1 / zj1 are the merge point on each route.
        m = z["merge"]
        unsafe_merge = np.zeros(len(i), dtype=bool)
        if m.any():
            gap_behind = (z["zj1"][m] - fj[m]) - (z["zi1"][m] - rear[i][m])  # j's front behind i's rear
            gap_ahead = (z["zi1"][m] - fi[m]) - (z["zj1"][m] - rear[j][m])  # i's front behind j's rear
            a_idm = z["amax_j"][m] * (free[j][m] - idm_interaction(vj[m], vi[m], gap_behind, z["headway_j"][m],
                                                                   z["gapmin_j"][m], z["sq_j"][m]))
            a_j = acc_follow(a_idm, vj[m], vi[m], acc[i][m], gap_behind, z["amax_j"][m], z["bcomf_j"][m])
            ok = ((gap_behind > 2.0) & (a_j > -2.0)) | (gap_ahead > 1.0) | (z["zj1"][m] - rear[j][m] < 0.0)
            unsafe_merge[m] = ~ok
        block = alive[i] & alive[j] & before_i & (
            occ_j
            | (can_yield & conflict & (z["yld"] | (z["fcfs"] & later)))
            | (can_yield & z["vp"] & ped_near)
            | (z["pv"] & conflict & (j_cannot_stop | (t_arr_j < 2.0)))
            | (can_yield & unsafe_merge)
        )
        # A polite driver holds back well before the merge so that the waiting vehicle fits in front.
        courteous = alive[i] & alive[j] & z["polite"] & waiting & (dist_i > 8.0) & \
            (vi * vi < z["b4_i"] * (dist_i - 9.5))
        if courteous.any():
            np.minimum.at(stop, i[courteous], z["zi0"][courteous] - 10.0)
        if block.any():
            np.minimum.at(stop, i[block], z["zi0"][block])
        return stop
