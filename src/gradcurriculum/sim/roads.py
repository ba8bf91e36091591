"""Road networks: lanes with a successor graph, connectors, signals, crosswalks, routes.

A ``RoadNetwork`` is built once per geometry (``sim/maps.py`` caches them) in a local
map frame [m]; a scenario places it in the global frame with a rigid transform. What the
simulator needs at run time is compiled here into flat arrays, so that one step of the
traffic simulation is a handful of numpy operations over all agents:

- **routes**: sequences of lanes (vehicle routes through the lane graph, or pedestrian
  walkways). Agents move along a route by arc length ``s`` [m]; all routes are
  concatenated into one polyline (``route_offset``, ``g_*``), so positions of every agent
  at every frame are one vectorised interpolation.
- **pair tables** ``shift, lo, hi`` (R, R): where two routes share lanes, an agent at ``s_b``
  on route b sits at ``s_b - shift[a, b]`` on route a; valid while that lies in
  ``[lo[a, b], hi[a, b]]`` (``lo_core, hi_core``: where the lanes really are shared; the
  range extends a little past a split and before a yield merge). ``vis``: how far a
  merging vehicle must be before the main lane sees it. This gives car following across
  routes that share a lane.
- **conflict zones** (``zone_*``): intervals on two routes whose centrelines come closer
  than the agents' widths allow (crossings, merges, crosswalks), with a right-of-way rule.
- **grid tables** sampled every metre along each route: speed class, anticipated
  curvature speed limit, and the lane-change targets.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gradcurriculum.scenario.contract import GREEN, RED, YELLOW
from gradcurriculum.sim.geometry import arclength, curvature, point_headings

LANE, CONNECTOR, WALKWAY = 0, 1, 2  # lane kinds

# Conflict-zone rules, from the point of view of the first route's agent.
ZONE_FCFS = 0  # first come, first served: the later arrival yields
ZONE_YIELD = 1  # this agent yields to the other (lower right-of-way rank)
ZONE_PRIORITY = 2  # the other yields; this agent only waits while the zone is occupied
ZONE_VEH_PED = 3  # this vehicle yields to a pedestrian about to cross or crossing
ZONE_PED_VEH = 4  # this pedestrian waits for vehicles that could not stop comfortably
ZONE_COURTESY = 5  # the other merges in front of this agent (car following); polite drivers let it in
ZONE_MERGE = 6  # this agent merges into the other's lane: only where that one need not brake hard

D_VEH_VEH_M = 2.6  # [m] centreline distance below which two vehicle lanes conflict (<= 0.85 w)
D_VEH_PED_M = 2.6  # [m] lane to walkway (a turning ego's front overhang swings ~0.9 m off its path)
D_PED_PED_M = 1.0  # [m] walkway to walkway
DIVERGE_EXT_M = 12.0  # [m] keep following a leader this far past the point where routes part
MERGE_EXT_M = 40.0  # [m] before a yield merge, vehicles of both routes see each other as on one lane
GRID_M = 1.0  # [m] spacing of the per-route lookup tables

A_LAT_COMFORT = 2.0  # [m/s^2] lateral acceleration the curvature speed limit allows
YAW_RATE_COMFORT = 0.55  # [rad/s] yaw rate the curvature speed limit allows
B_ANTICIPATE = 1.2  # [m/s^2] deceleration used to anticipate lower limits ahead
V_REF = 15.0  # [m/s] reference speed used to anticipate speed-class drops


@dataclass
class Lane:
    id: int
    xy: np.ndarray  # (P, 2) centreline, local map frame [m]
    kind: int  # LANE | CONNECTOR | WALKWAY
    roadblock: int  # parallel same-direction lanes share it; connectors per (from, to) roadblock pair
    speed_class: float = 1.0  # fraction of the scenario speed limit
    signal: int = -1  # signal group of a connector or signalised walkway; -1: none
    stop_s: float = 0.0  # [m] stop line on the lane for its signal (connectors: < 0, before their start)
    rank: int = 2  # right of way between lanes of the same control: lower yields to higher
    left: int = -1  # same-direction neighbour lanes (for lane changes), -1: none
    right: int = -1
    successors: list[int] = field(default_factory=list)
    predecessors: list[int] = field(default_factory=list)
    s: np.ndarray | None = None  # (P,) arc length [m]

    @property
    def length(self) -> float:
        return float(self.s[-1])


@dataclass
class Route:
    id: int
    lanes: tuple[int, ...]
    starts: np.ndarray  # (k,) [m] arc length at which each lane begins along the route
    xy: np.ndarray  # (P, 2)
    s: np.ndarray  # (P,) [m]
    heading: np.ndarray  # (P,) unwrapped [rad]
    curvature: np.ndarray  # (P,) [1/m]
    walkway: bool
    stop_s: float  # [m] first signalised stop position along the route (inf: none)
    signal: int  # its signal group (-1: none)

    @property
    def length(self) -> float:
        return float(self.s[-1])


@dataclass(frozen=True)
class SignalPlan:
    """Two-group fixed-time plan: group 0 green, yellow, all-red, then group 1 likewise [s]."""

    green0: float = 20.0
    green1: float = 20.0
    yellow: float = 3.5
    all_red: float = 1.5

    @property
    def cycle(self) -> float:
        return self.green0 + self.green1 + 2 * (self.yellow + self.all_red)

    def state(self, group: int, t: float, offset: float) -> int:
        """Light state of one group at one time [s] (scalar version of ``states``)."""
        tt = (t + offset) % self.cycle
        if group == 1:
            tt -= self.green0 + self.yellow + self.all_red
        green = self.green0 if group == 0 else self.green1
        return GREEN if 0.0 <= tt < green else YELLOW if green <= tt < green + self.yellow else RED

    def states(self, t: np.ndarray, offset: float) -> np.ndarray:
        """(T,) times [s] -> (2, T) light states (contract GREEN / YELLOW / RED) per group."""
        tt = (np.asarray(t, float) + offset) % self.cycle
        start1 = self.green0 + self.yellow + self.all_red
        out = np.full((2, len(tt)), RED, dtype=np.int64)
        for g, (t0, green) in enumerate(((0.0, self.green0), (start1, self.green1))):
            rel = tt - t0
            out[g, (rel >= 0) & (rel < green)] = GREEN
            out[g, (rel >= green) & (rel < green + self.yellow)] = YELLOW
        return out


class RoadNetwork:
    """A compiled road network; see the module docstring for the tables it holds."""

    def __init__(self, name: str, lanes: list[Lane], routes: list[tuple[int, ...]],
                 crosswalks: list[np.ndarray], lane_width: float, info: dict):
        self.name = name
        self.lanes = lanes
        self.crosswalks = crosswalks  # closed polygon exteriors (local frame)
        self.lane_width = lane_width  # [m]; the signal timing belongs to the scenario (ScenarioSpec)
        self._roadblock_cache: dict[int, list[int]] = {}
        self.info = info  # builder-specific handles (route ids by role) for the scenario families
        for lane in lanes:
            lane.s = arclength(lane.xy)
        self.routes = [self._compile_route(i, r) for i, r in enumerate(routes)]
        self.route_of_lane = {}
        for r in self.routes:
            if not r.walkway:
                for lane_id in r.lanes:
                    self.route_of_lane.setdefault(lane_id, r.id)
        self._concatenate()
        self._pair_tables()
        self._zones()
        self._grids()
        # Plain-Python views for the scenario builders' placement checks.
        self.shift_list, self.lo_list, self.hi_list = self.shift.tolist(), self.lo.tolist(), self.hi.tolist()
        self.route_connectors = [
            [(st, st + lanes[lane].length) for lane, st in zip(r.lanes, r.starts.tolist())
             if lanes[lane].kind == CONNECTOR] for r in self.routes]
        self.route_zone_spans = [self.zone_a[self.zone_ra == r.id].tolist() for r in self.routes]
        # Map polylines for the features: drivable lanes and connectors, not walkways.
        self.map_lane_ids = np.array([ln.id for ln in lanes if ln.kind != WALKWAY])
        self.map_lane_signal = np.array([lanes[i].signal for i in self.map_lane_ids])
        self.map_lane_points = np.concatenate([lanes[i].xy for i in self.map_lane_ids])
        ends = np.cumsum([len(lanes[i].xy) for i in self.map_lane_ids]).tolist()
        self.map_lane_slices = list(zip([0] + ends[:-1], ends))
        self.crosswalk_points = np.concatenate(crosswalks) if crosswalks else np.zeros((0, 2))
        ends = np.cumsum([len(c) for c in crosswalks]).tolist()
        self.crosswalk_slices = list(zip([0] + ends[:-1], ends))

    # ----------------------------------------------------------------- compilation
    def _compile_route(self, rid: int, lane_ids: tuple[int, ...]) -> Route:
        lanes = [self.lanes[i] for i in lane_ids]
        xy = np.concatenate([lanes[0].xy] + [ln.xy[1:] for ln in lanes[1:]])
        s = arclength(xy)
        heading = point_headings(xy)
        kappa = curvature(s, heading)
        if len(kappa) > 5:  # smooth the joints between lane pieces over ~5 m
            c = np.cumsum(np.concatenate([[kappa[0]] * 3, kappa, [kappa[-1]] * 2]))
            kappa = (c[5:] - c[:-5]) / 5.0
        starts = np.concatenate([[0.0], np.cumsum([ln.length for ln in lanes[:-1]])])
        stop_s, signal = np.inf, -1
        for ln, st in zip(lanes, starts):
            if ln.signal >= 0:
                stop_s, signal = float(st + ln.stop_s), ln.signal
                break
        return Route(rid, tuple(lane_ids), starts, xy, s, heading, kappa, lanes[0].kind == WALKWAY,
                     stop_s, signal)

    def _concatenate(self) -> None:
        """All routes on one global arc-length axis, with a 1 m unused gap between routes."""
        offs, xs, ys, hs, ks, ss = [], [], [], [], [], []
        off = 0.0
        for r in self.routes:
            offs.append(off)
            ss.append(r.s + off)
            xs.append(r.xy[:, 0])
            ys.append(r.xy[:, 1])
            hs.append(r.heading)
            ks.append(r.curvature)
            off += r.length + 1.0
        self.route_offset = np.array(offs)
        self.route_length = np.array([r.length for r in self.routes])
        self.g_s, self.g_x, self.g_y = np.concatenate(ss), np.concatenate(xs), np.concatenate(ys)
        self.g_ls = np.concatenate([r.s for r in self.routes])  # the same points' route-local arc length
        self.g_h, self.g_k = np.concatenate(hs), np.concatenate(ks)
        self.route_stop_s = np.array([r.stop_s for r in self.routes])
        self.route_signal = np.array([r.signal for r in self.routes])
        self.route_walkway = np.array([r.walkway for r in self.routes])

    def _pair_tables(self) -> None:
        n = len(self.routes)
        self.shift = np.zeros((n, n))
        self.lo = np.full((n, n), np.inf)
        self.hi = np.full((n, n), -np.inf)
        for a in self.routes:
            for b in self.routes:
                if a.id == b.id:
                    self.lo[a.id, b.id], self.hi[a.id, b.id] = -np.inf, np.inf
                    continue
                pos_b = {lane: k for k, lane in enumerate(b.lanes)}
                common = [k for k, lane in enumerate(a.lanes) if lane in pos_b]
                if not common:
                    continue
                k0 = common[0]
                k1 = k0  # the contiguous shared block that starts at k0
                while k1 + 1 < len(a.lanes) and a.lanes[k1 + 1] in pos_b and \
                        pos_b[a.lanes[k1 + 1]] == pos_b[a.lanes[k1]] + 1:
                    k1 += 1
                self.shift[a.id, b.id] = b.starts[pos_b[a.lanes[k0]]] - a.starts[k0]
                self.lo[a.id, b.id] = a.starts[k0]
                hi = a.starts[k1] + self.lanes[a.lanes[k1]].length
                self.hi[a.id, b.id] = hi
        self.lo_core, self.hi_core = self.lo.copy(), self.hi.copy()  # where the lanes really are shared
        for a in self.routes:  # keep following a leader a little past the point where two routes part
            for b in self.routes:
                if a.id != b.id and np.isfinite(self.hi[a.id, b.id]) and self.hi[a.id, b.id] < a.length - 0.5:
                    b_end = self.hi[a.id, b.id] + self.shift[a.id, b.id]
                    if b_end < b.length - 0.5:
                        self.hi[a.id, b.id] += DIVERGE_EXT_M

    def _lane_zones(self) -> dict[tuple[int, int], tuple[float, float, float, float]]:
        """Conflict intervals between pairs of lanes (local arc lengths), keyed both ways."""
        lanes = self.lanes
        lo = np.array([ln.xy.min(0) for ln in lanes])  # (L, 2) bounding boxes
        hi = np.array([ln.xy.max(0) for ln in lanes])
        kind = np.array([ln.kind for ln in lanes])
        cand = np.flatnonzero(kind != LANE)
        near = np.all((lo[cand, None] <= hi[None] + D_VEH_VEH_M) & (lo[None] <= hi[cand, None] + D_VEH_VEH_M), -1)
        n_pts = np.array([len(ln.xy) for ln in lanes])
        first = np.cumsum(n_pts) - n_pts
        pts = np.concatenate([ln.xy for ln in lanes])
        d_vv = min(D_VEH_VEH_M, 0.85 * self.lane_width)
        out = {}
        for ka, row in enumerate(near):
            a = lanes[cand[ka]]
            walk_a = a.kind == WALKWAY
            bs, dmax = [], []
            for ib in np.flatnonzero(row):
                b = lanes[ib]
                if b.id == a.id or (b.kind != LANE and b.id < a.id):
                    continue  # each pair once
                walk_b = b.kind == WALKWAY
                if not walk_a and not walk_b:
                    if a.roadblock == b.roadblock or b.id in a.successors or a.id in b.successors:
                        continue
                    if set(a.predecessors) & set(b.predecessors):  # diverging: car following handles it
                        continue
                    dmax.append(d_vv)
                else:
                    dmax.append(D_PED_PED_M if walk_a and walk_b else D_VEH_PED_M)
                bs.append(ib)
            if not bs:
                continue
            bs = np.array(bs)
            cols = np.concatenate([np.arange(first[b], first[b] + n_pts[b]) for b in bs])  # (Q,)
            col_lane = np.repeat(np.arange(len(bs)), n_pts[bs])
            q = pts[cols]
            box = np.all((q >= lo[a.id] - D_VEH_VEH_M) & (q <= hi[a.id] + D_VEH_VEH_M), axis=1)
            if not box.any():
                continue
            cols, col_lane, q = cols[box], col_lane[box], q[box]
            d = q[None, :, :] - a.xy[:, None, :]  # (Pa, Q', 2)
            close = (d[..., 0] ** 2 + d[..., 1] ** 2) < (np.array(dmax) ** 2)[col_lane][None, :]
            hit = close.any(0)
            if not hit.any():
                continue
            s_b = np.concatenate([lanes[b].s for b in bs])[box]
            for k in np.unique(col_lane[hit]):
                in_k = col_lane == k
                ia = np.flatnonzero(close[:, in_k].any(1))
                sb = s_b[in_k & hit]
                out[(a.id, int(bs[k]))] = (a.s[ia[0]], a.s[ia[-1]], sb.min(), sb.max())
                out[(int(bs[k]), a.id)] = (sb.min(), sb.max(), a.s[ia[0]], a.s[ia[-1]])
        return out

    def _zone_rule(self, a: Lane, b: Lane) -> int:
        if a.kind == WALKWAY and b.kind == WALKWAY:
            return ZONE_FCFS
        if b.kind == WALKWAY:
            return ZONE_VEH_PED
        if a.kind == WALKWAY:
            return ZONE_PED_VEH
        if a.signal != b.signal or a.rank == b.rank:
            return ZONE_FCFS
        if a.rank < b.rank:
            return ZONE_YIELD
        return ZONE_COURTESY if set(a.successors) & set(b.successors) else ZONE_PRIORITY

    def _zones(self) -> None:
        """Route-level conflict zones as flat arrays (one row per ordered route pair and zone), sorted by ra."""
        on_routes: dict[int, list[tuple[int, int]]] = {}  # lane -> [(route, index in route)]
        for r in self.routes:
            for k, lane in enumerate(r.lanes):
                on_routes.setdefault(lane, []).append((r.id, k))
        lane_sets = [set(r.lanes) for r in self.routes]
        rows = []
        for (la, lb), z in self._lane_zones().items():
            rule = self._zone_rule(self.lanes[la], self.lanes[lb])
            for ra, ka in on_routes.get(la, ()):
                for rb, kb in on_routes.get(lb, ()):
                    if ra == rb or (la in lane_sets[rb] and lb in lane_sets[ra]):
                        continue
                    sa, sb = self.routes[ra].starts[ka], self.routes[rb].starts[kb]
                    rows.append((ra, rb, sa + z[0], sa + z[1], sb + z[2], sb + z[3], rule))
        # Yield merges (lanes that join one successor, one of them giving way) are handled as a
        # zipper: before the merge point both routes map onto each other (car following), the
        # merging vehicle becomes visible to the main lane once it commits (enters the zone).
        self.vis = np.full(self.shift.shape, -np.inf)  # column agent's front must pass this to be seen
        for k, (ra, rb, a0, a1, b0, b1, rule) in enumerate(rows):
            la = self.routes[ra].lanes[int(np.searchsorted(self.routes[ra].starts, a1 - 1e-6, side="right")) - 1]
            lb = self.routes[rb].lanes[int(np.searchsorted(self.routes[rb].starts, b1 - 1e-6, side="right")) - 1]
            if rule not in (ZONE_YIELD, ZONE_COURTESY) or not set(self.lanes[la].successors) & \
                    set(self.lanes[lb].successors) or not np.isfinite(self.lo[ra, rb]):
                continue
            self.lo[ra, rb] = min(self.lo[ra, rb], a1 - MERGE_EXT_M)
            if rule == ZONE_YIELD:
                rows[k] = (ra, rb, a0, a1, b0, b1, ZONE_MERGE)
            else:
                self.vis[ra, rb] = b0
        z = np.array(sorted(rows), dtype=np.float64).reshape(-1, 7)
        self.zone_ra, self.zone_rb = z[:, 0].astype(np.int64), z[:, 1].astype(np.int64)
        self.zone_a = z[:, 2:4]  # (Z, 2) [in, out] on route a
        self.zone_b = z[:, 4:6]  # (Z, 2) [in, out] on route b
        self.zone_rule = z[:, 6].astype(np.int64)
        self.zone_count = np.bincount(self.zone_ra, minlength=len(self.routes))  # rows are sorted by ra
        self.zone_start = np.cumsum(self.zone_count) - self.zone_count

    def _grids(self) -> None:
        """Per-route tables every GRID_M: speed class, curvature speed limit, lane-change targets."""
        offs, vclass, vcurve, lc_route, lc_shift = [], [], [], [], []
        off = 0
        w = self.lane_width
        # No lane changes onto or off a lane near a yield merge (a solid line from 40 m before the
        # merge zone to 15 m after it), so nobody swerves into a vehicle that is merging.
        merge = np.isin(self.zone_rule, (ZONE_MERGE, ZONE_COURTESY))
        no_change: dict[int, list[tuple[float, float]]] = {}
        for ra, (a0, a1) in zip(self.zone_ra[merge], self.zone_a[merge]):
            no_change.setdefault(int(ra), []).append((a0 - 40.0, a1 + 15.0))
        for r in self.routes:
            n = int(np.floor(r.length / GRID_M)) + 1
            sg = np.arange(n) * GRID_M
            k = np.clip(np.searchsorted(r.starts, sg, side="right") - 1, 0, len(r.lanes) - 1)
            cls = np.array([self.lanes[lane].speed_class for lane in r.lanes])[k]
            kap = np.abs(np.interp(sg, r.s, r.curvature))
            vc = np.minimum(np.sqrt(A_LAT_COMFORT / np.maximum(kap, 1e-6)), YAW_RATE_COMFORT / np.maximum(kap, 1e-6))
            if r.walkway:
                cls, vc = np.ones(n), np.full(n, np.inf)
            vclass.append(_anticipate(cls * V_REF, sg) / V_REF)
            vcurve.append(_anticipate(np.minimum(vc, 60.0), sg))
            # Lane changes: to the route of the neighbour lane, where both are plain lanes; parallel
            # lanes of one roadblock map onto each other by the fraction of the lane length.
            tgt = np.full((n, 2), -1, dtype=np.int64)
            shf = np.zeros((n, 2))
            if not r.walkway:
                lanes = [self.lanes[i] for i in r.lanes]
                frac = (sg - r.starts[k]) / np.array([ln.length for ln in lanes])[k]
                for side, attr in enumerate(("left", "right")):
                    nb_route, nb_start, nb_len = np.full(len(lanes), -1), np.zeros(len(lanes)), np.zeros(len(lanes))
                    for kk, lane in enumerate(lanes):
                        nb = getattr(lane, attr)
                        if lane.kind == LANE and nb >= 0:
                            rb = self.routes[self.route_of_lane[nb]]
                            nb_route[kk], nb_start[kk] = rb.id, rb.starts[rb.lanes.index(nb)]
                            nb_len[kk] = self.lanes[nb].length
                    if (nb_route >= 0).any():
                        tgt[:, side] = nb_route[k]
                        shf[:, side] = np.where(nb_route[k] >= 0, nb_start[k] + frac * nb_len[k] - sg, 0.0)
                for side in (0, 1):
                    for lo, hi in no_change.get(r.id, ()):
                        tgt[(sg > lo) & (sg < hi), side] = -1
                    for rt in set(tgt[:, side][tgt[:, side] >= 0].tolist()):
                        s_t = sg + shf[:, side]
                        for lo, hi in no_change.get(rt, ()):
                            tgt[(tgt[:, side] == rt) & (s_t > lo) & (s_t < hi), side] = -1
            lc_route.append(tgt)
            lc_shift.append(shf)
            offs.append(off)
            off += n
        self.grid_offset = np.array(offs)
        self.grid_size = np.array([len(v) for v in vclass])
        self.grid_vclass = np.concatenate(vclass)
        self.grid_vcurve = np.concatenate(vcurve)
        self.grid_lc_route = np.concatenate(lc_route)  # (G, 2) left, right target route (-1 none)
        self.grid_lc_shift = np.concatenate(lc_shift)  # (G, 2) s_target - s [m]
        self.lc_offset = w  # [m] lateral distance between neighbour lanes
        # Routes reachable by (repeated) lane changes, for the conflict-zone bookkeeping.
        direct = {r.id: set() for r in self.routes}
        for r, tg in zip(self.routes, lc_route):
            direct[r.id] |= set(tg[tg >= 0].tolist())
        self.lc_family = {}
        for r in self.routes:
            seen, todo = {r.id}, [r.id]
            while todo:
                for nb in direct[todo.pop()]:
                    if nb not in seen:
                        seen.add(nb)
                        todo.append(nb)
            self.lc_family[r.id] = seen

    # ----------------------------------------------------------------- queries
    def roadblock_lanes(self, route: int) -> list[int]:
        """Map-lane indices (into ``map_lane_ids``) of every lane in the route's roadblocks."""
        if route not in self._roadblock_cache:
            blocks = {self.lanes[i].roadblock for i in self.routes[route].lanes}
            self._roadblock_cache[route] = [k for k, lane_id in enumerate(self.map_lane_ids)
                                            if self.lanes[lane_id].roadblock in blocks]
        return self._roadblock_cache[route]


def _anticipate(v: np.ndarray, s: np.ndarray, b: float = B_ANTICIPATE) -> np.ndarray:
    """Speed limit that already brakes for lower limits ahead: min over s' >= s of sqrt(v'^2 + 2 b (s'-s))."""
    w = v * v + 2.0 * b * s
    return np.sqrt(np.maximum(np.minimum.accumulate(w[::-1])[::-1] - 2.0 * b * s, 0.0))


class NetworkBuilder:
    """Mutable lane graph; ``build()`` compiles it into a ``RoadNetwork``."""

    def __init__(self, name: str, lane_width: float):
        self.name = name
        self.lane_width = lane_width
        self.lanes: list[Lane] = []
        self.routes: list[tuple[int, ...]] = []
        self.crosswalks: list[np.ndarray] = []
        self._roadblocks = 0
        self.info: dict = {}

    def roadblock(self) -> int:
        self._roadblocks += 1
        return self._roadblocks - 1

    def lane(self, xy: np.ndarray, kind: int = LANE, roadblock: int | None = None, **attrs) -> int:
        rb = self.roadblock() if roadblock is None else roadblock
        self.lanes.append(Lane(len(self.lanes), np.asarray(xy, float), kind, rb, **attrs))
        return len(self.lanes) - 1

    def connect(self, a: int, b: int) -> None:
        self.lanes[a].successors.append(b)
        self.lanes[b].predecessors.append(a)

    def neighbours(self, left: int, right: int) -> None:
        self.lanes[left].right, self.lanes[right].left = right, left

    def route(self, lanes) -> int:
        lanes = tuple(lanes)
        for a, b in zip(lanes, lanes[1:]):
            if b not in self.lanes[a].successors:
                raise ValueError(f"{self.name}: lane {b} does not follow lane {a}")
        self.routes.append(lanes)
        return len(self.routes) - 1

    def build(self) -> RoadNetwork:
        return RoadNetwork(self.name, self.lanes, self.routes, self.crosswalks, self.lane_width, self.info)
