"""The closed loop on SUMO-made windows: restart a window at its present, plan, track, advance the others.

    scenarios = sumo_scenarios_from_store("data/sumo", "val")      # via closedloop.scenarios_from_store
    rollouts = run_sumo_closed_loop(scenarios, planner, agents="reactive")

A SUMO store's schema records every simulation a window was cut from (``"sumo": {"simulations": [SimPlan]}``)
and the manifest says which one (``sumo_sim``), whose car is the ego (``sumo_vehicle``) and when its present is
(``sumo_time_s``). A SUMO run is deterministic (same net, demand, seed, light offsets and step count: same
state), so the loop re-runs it:

- the *log*: ``sim.sumo.simulate.simulate`` again with a longer ``record_s`` (present + horizon + 8 s + 0.2 s)
  and every frame's lights. Its first frames are the stored run's (the FCD tracks are causal); the step-0
  features are checked against the stored row (``ClosedLoopError`` if they differ: another SUMO version, an
  edited net). The log gives the expert (the ego's own future) and, *non-reactive*, every other agent.
- *non-reactive*: no SUMO runs during the loop, so all windows of a chunk are planned as one batch per step
  (``SumoWorld``, B windows of any simulations, one ``simulation.ClosedLoopWorld``). A ``log_cache``
  folder keeps the re-simulated logs, so the grid re-runs each simulation once for all its runs.
- *reactive*: SUMO drives everyone else and reacts to the ego. libsumo allows ONE simulation per process, so
  the windows of one simulation are run one after the other in one process (a ``task_map`` task per
  simulation, ``run_reactive``), in present order: the simulation is started with the stored run's exact
  inputs and stepped to the window's present; after a window has perturbed it, it is re-run from the start
  (``simulation.saveState`` / ``loadState`` restored the state, but libsumo 1.28 then segfaulted on the next
  ``moveToXY``, so re-running it is). Each 0.1 s step puts the ego where the tracker drove it
  (``vehicle.moveToXY(..., keepRoute=1)`` with its current lane as hint, at SUMO's front bumper and
  clockwise-from-north angle, and ``setSpeed``), steps SUMO and reads the others. The planner is then
  called per scenario (batch 1).
  At each present the live speeds of all vehicles are checked against the log (``ClosedLoopError`` if not).

The ego follows the kinematic bicycle of ``controller`` from the logged state at the present; features are
rebuilt each step by the one feature builder (``extract_features``) from the simulated ego, the agents and
the road map, exactly as ``sim.sumo.windows.window_scene`` builds a stored window (agents within
``AGENT_RADIUS_M`` of the ego box centre, lanes and crosswalks within ``MAP_RADIUS_M``, route lanes from the
ego's current route edge, lights of the present); the 80 future frames are padding, never planner input.
Live agent box centres follow their front bumper's track as in ``simulate._bodies_on_tracks`` (the track
before the present is the log's, rebuilt from its centres, so a corner at the present may be off by cm).
A vehicle that enters the reactive world but is not in the log (a departure delayed past the log) is not seen.

Rollouts are in global SUMO coordinates; ``SumoMap`` gives metrics and animation the map geometry (drivable
area from the lanes' widths, lane directions, lane speed limits, stop lines and their lights).
"""

from __future__ import annotations

import hashlib
import json
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import shapely

from gradcurriculum.closedloop import controller
from gradcurriculum.closedloop.controller import EgoState
from gradcurriculum.closedloop.planners import ClosedLoopError, Planner
from gradcurriculum.closedloop.simulation import AGENT_MODES, DT, PRESENT, ClosedLoopRollout, ClosedLoopWorld
from gradcurriculum.io import write_bytes_atomic
from gradcurriculum.parallel import task_map
from gradcurriculum.scenario.contract import FIELDS, MAP_RADIUS_M, NUM_FUTURE, NUM_PAST, PEDESTRIAN, RED, UNKNOWN
from gradcurriculum.scenario.features import WorldScene, extract_features, wrap_angle
from gradcurriculum.sim.sumo.events import ScriptedEvents
from gradcurriculum.sim.sumo.networks import file_sha256

AGENT_MARGIN_M = 100.0  # [m] agents ever this close to the ego's logged path box are tracked
MAP_MARGIN_M = 40.0  # [m] lanes this close to the ego's (executed or logged) path box enter the metrics map
EDGE_EXTENSION_M = 60.0  # [m] lanes that leave the network continue straight in the drivable area
STATE_CHECK_MPS = 1e-3  # [m/s] live vs logged speed at a present: larger means the restart is not exact
FEATURE_ATOL = 1e-3  # step-0 features vs the stored row
RED_LIGHT_TOL_M = 0.3  # [m] past the stop line before a red counts as run (metrics.DRIVABLE_TOL_M's size)
KEEP_ROUTE = 1  # moveToXY mapping: onto the ego's route (2, free mapping, segfaulted libsumo 1.28 on lane changes)


# ------------------------------------------------------------------------------------------------ scenarios
@dataclass
class SumoScenario:
    """One stored SUMO window the loop can restart."""

    scenario_id: str
    family: str  # the stored scenario_type
    row: int  # store row
    plan: dict  # the SimPlan fields of its simulation (no "group")
    vehicle: str  # the ego's SUMO id
    time_s: float  # [s] simulation time of the present
    warmup_s: float
    stored: dict | None = None  # the stored features of the row (for the step-0 check)

    @property
    def group(self) -> tuple[str, int]:
        return str(self.plan["split"]), int(self.plan["index"])


def _net_path(root: Path, sim: dict) -> str:
    """The simulation's network file: its recorded path, else the shipped network of that name; sha256-checked."""
    from gradcurriculum.sim.sumo.networks import catalogue, shipped_network

    want = str(sim.get("net_sha256", ""))
    cands = [Path(str(sim.get("net_path", "")))]
    if any(e["name"] == sim.get("net_name") for e in catalogue()):
        try:
            cands.append(shipped_network(str(sim["net_name"])))
        except (OSError, ValueError):
            pass
    for p in cands:
        if p.is_file() and file_sha256(p) == want:
            return str(p)
    raise ClosedLoopError(f"{root}: simulation {sim.get('split')}/{sim.get('index')} ran on network "
                          f"{sim.get('net_name')!r} ({sim.get('net_path')}, sha256 {want[:12]}...), which is not "
                          "here with that content; its windows cannot be re-simulated")


def sumo_scenarios_from_store(store, split: str = "val", limit: int | None = None) -> list[SumoScenario]:
    """The windows of one split of a SUMO store (a ``ScenarioStore``), in store order; with ``limit``, that
    many spread over the split's simulations: the first window of every simulation, then the second, ...
    (the first ``limit`` in store order would all come from one or two simulations, one network)."""
    from gradcurriculum.sim.sumo.simulate import sumo_version

    made = store.schema.get("sumo")
    if not isinstance(made, dict) or not isinstance(made.get("simulations"), list):
        raise ClosedLoopError(f"{store.root}: schema.json has no 'sumo' section with 'simulations'; "
                              "the store cannot be re-simulated")
    have = sumo_version()
    if str(made.get("sumo_version")) != have:
        raise ClosedLoopError(f"{store.root}: made with SUMO {made.get('sumo_version')}, this is SUMO {have}; "
                              "a SUMO run is reproducible only on its own version")
    for col in ("sumo_sim", "sumo_vehicle", "sumo_time_s"):
        if col not in store.manifest.columns:
            raise ClosedLoopError(f"{store.root}: manifest has no {col!r} column (expected for source 'sumo')")
    sims = {(str(s["split"]), int(s["index"])): s for s in made["simulations"]}
    rows = store.rows(split)
    if len(rows) == 0:
        raise ClosedLoopError(f"{store.root}: no scenarios in split {split!r}")
    take = rows if limit is None else _spread(rows, store.manifest["sumo_sim"].to_numpy()[rows], int(limit))
    paths: dict = {}
    out = []
    man = store.manifest
    for r in take:
        m = man.iloc[int(r)]
        key = (str(m["split"]), int(m["sumo_sim"]))
        if key not in sims:
            raise ClosedLoopError(f"{store.root}: row {int(r)} ({m['scenario_id']}) comes from simulation "
                                  f"{key[0]}/{key[1]}, which schema.json's sumo.simulations does not list")
        sim = {k: v for k, v in sims[key].items() if k != "group"}
        if key not in paths:
            paths[key] = _net_path(store.root, sim)
        sim["net_path"] = paths[key]
        out.append(SumoScenario(str(m["scenario_id"]), str(m["scenario_type"]), int(r), sim, str(m["sumo_vehicle"]),
                                float(m["sumo_time_s"]), float(made["warmup_s"]), store.sample(int(r))))
    return out


def _spread(rows: np.ndarray, sim: np.ndarray, limit: int) -> np.ndarray:
    """The first ``limit`` of ``rows`` ordered by (rank within their simulation, first appearance of the
    simulation), back in store order."""
    _, first, inverse = np.unique(sim, return_index=True, return_inverse=True)
    rank = pd.Series(inverse).groupby(inverse).cumcount().to_numpy()  # (R,) 0, 1, ... within each simulation
    order = np.lexsort((first[inverse], rank))
    return np.sort(rows[order[:limit]])


# ------------------------------------------------------------------------------------------------ the map
class SumoMap:
    """Map geometry of the lanes near a rollout (global SUMO frame), as ``metrics`` and ``animation`` use it.

    drivable: union of the lanes (centreline buffered by half SUMO's lane width, round joins so junction
    corners are covered; lanes leaving the network continue ``EDGE_EXTENSION_M`` straight); points / tangent /
    half / limit: every centreline point, its unit direction, its lane's half width [m] and speed limit [m/s].
    """

    def __init__(self, road, lanes: np.ndarray):
        self.road = road
        self.lanes = np.asarray(lanes, dtype=np.int64)
        width = road.lane_width if road.lane_width is not None else np.full(road.num_lanes, 3.2)
        out_edges = set(road.fringe_out)
        in_edges = set(road.fringe_in)
        polys, lane_polys = [], []
        for i in self.lanes:
            xy = road.lane_xy[i]
            half = 0.5 * float(width[i])
            ext = xy
            if not road.lane_internal[i] and road.lane_edge[i] in out_edges:
                d = xy[-1] - xy[-2]
                ext = np.vstack([ext, xy[-1] + EDGE_EXTENSION_M * d / max(np.hypot(*d), 1e-9)])
            if not road.lane_internal[i] and road.lane_edge[i] in in_edges:
                d = xy[1] - xy[0]
                ext = np.vstack([xy[0] - EDGE_EXTENSION_M * d / max(np.hypot(*d), 1e-9), ext])
            polys.append(shapely.buffer(shapely.LineString(ext), half, cap_style="round"))
            lane_polys.append(shapely.buffer(shapely.LineString(xy), half, cap_style="flat"))
        # SUMO's junction outlines close the gaps between connectors (a turning car's corners sweep them).
        if polys:
            lo, hi = np.min([b.bounds[:2] for b in polys], 0), np.max([b.bounds[2:] for b in polys], 0)
            for outline in getattr(road, "junction_xy", ()):
                if (outline.min(0) <= hi).all() and (outline.max(0) >= lo).all():
                    polys.append(shapely.make_valid(shapely.Polygon(outline)))
        self.drivable = shapely.union_all(polys) if polys else shapely.Polygon()
        shapely.prepare(self.drivable)
        self.lane_polys = lane_polys
        self.tree = shapely.STRtree(lane_polys)
        xs = [road.lane_xy[i] for i in self.lanes]
        self.points = np.concatenate(xs) if xs else np.zeros((0, 2))  # (P, 2)
        tang = [np.gradient(x, axis=0) for x in xs]
        self.tangent = (np.concatenate([t / np.maximum(np.hypot(t[:, :1], t[:, 1:]), 1e-9) for t in tang])
                        if xs else np.zeros((0, 2)))
        self.point_lane = np.concatenate([np.full(len(x), i) for x, i in zip(xs, self.lanes)]) if xs else \
            np.zeros(0, np.int64)
        self.half = 0.5 * width[self.point_lane]  # (P,)
        self.limit = road.lane_speed[self.point_lane]  # (P,) [m/s]
        # Stop lines: the first point of a signalised connector that starts where a normal lane ends.
        ends = np.array([road.lane_xy[i][-1] for i in self.lanes if not road.lane_internal[i]]).reshape(-1, 2)
        self.stop_lanes = [int(i) for i in self.lanes if road.lane_internal[i] and road.lane_tls[i] >= 0 and len(ends)
                           and np.hypot(*(ends - road.lane_xy[i][0]).T).min() < 0.5]
        self.crosswalks = [road.crosswalk_xy[c] for c in range(len(road.crosswalk_xy))
                           if len(self.points) and _bbox_hit(road.crosswalk_xy[c], self.points)]

    @classmethod
    def around(cls, road, paths: list[np.ndarray], margin_m: float = MAP_MARGIN_M) -> SumoMap:
        pts = np.concatenate(paths)  # (K, 2)
        lo, hi = pts.min(0) - margin_m, pts.max(0) + margin_m
        bb = road.lane_bbox
        lanes = np.flatnonzero((bb[:, 0] <= hi[0]) & (bb[:, 2] >= lo[0]) & (bb[:, 1] <= hi[1]) & (bb[:, 3] >= lo[1]))
        return cls(road, lanes)

    # -- what metrics.py asks of a map
    def lanes_touched(self, corners: np.ndarray) -> int:
        poly = shapely.Polygon(corners)
        return int(sum(self.lane_polys[i].intersects(poly) for i in self.tree.query(poly)))

    def speed_limits(self, ro) -> np.ndarray:
        return self.limit

    def _lane_at(self, xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """(F,) the best-aligned lane whose centreline passes within its half width of each point (-1: none)."""
        d2 = ((xy[:, None] - self.points[None]) ** 2).sum(-1)  # (F, P)
        inside = d2 <= self.half[None] ** 2
        align = np.where(inside, np.stack([np.cos(heading), np.sin(heading)], -1) @ self.tangent.T, -np.inf)
        return np.where(inside.any(1), self.point_lane[align.argmax(1)], -1)

    def red_light_runs(self, ro) -> int:
        """Times the ego's front bumper passes a stop line (the start of a signalised connector it drives
        onto from a normal lane) by more than ``RED_LIGHT_TOL_M`` while that connector's light is red.

        SUMO stops a car with its front on the line, and a tracked ego creeps a few cm further. The
        connector is the one the front is on (``_lane_at``), but near a line the front is within half a lane
        width of both lanes' points, so the crossing itself is the front's signed distance past the
        connector's first point, along its first segment, going from <= the tolerance to more.
        """
        if not ro.tls_states or not len(self.points):
            return 0
        from gradcurriculum.closedloop.metrics import ego_size

        length, _, rear_to_centre = ego_size(ro)  # the SUMO car's own front, not nuPlan's ego's (0.3-0.7 m longer)
        yaw = ro.ego[:, 2]
        front = ro.ego[:, :2] + (rear_to_centre + length / 2) * np.stack([np.cos(yaw), np.sin(yaw)], -1)  # (F, 2)
        lane = self._lane_at(front, yaw)
        road, count, entered = self.road, 0, -1
        for f in range(1, len(lane)):
            a, b = lane[f - 1], lane[f]
            if b >= 0 and road.lane_internal[b] and road.lane_tls[b] >= 0 and a >= 0 and not road.lane_internal[a]:
                entered = b  # the front reached this connector from a normal lane (or is near its line)
            elif b != entered:
                entered = -1
            if entered < 0:
                continue
            xy = road.lane_xy[b]
            d0 = (xy[1] - xy[0]) / max(float(np.hypot(*(xy[1] - xy[0]))), 1e-9)
            past = (front[f - 1: f + 1] - xy[0]) @ d0  # (2,) [m] past the line at f - 1, f
            if past[0] <= RED_LIGHT_TOL_M < past[1] and road.light_states(ro.tls_states[f], np.array([b]))[0] == RED:
                count += 1
        return count

    # -- what animation.py asks of a map
    def centrelines(self):
        return [(self.road.lane_xy[i], bool(self.road.lane_internal[i])) for i in self.lanes]

    def light_marks(self, ro, f: int):
        if not ro.tls_states or not self.stop_lanes:
            return []
        states = self.road.light_states(ro.tls_states[f], np.array(self.stop_lanes))
        return [(self.road.lane_xy[i][0], int(s)) for i, s in zip(self.stop_lanes, states)]


def _bbox_hit(poly: np.ndarray, pts: np.ndarray) -> bool:
    lo, hi = pts.min(0), pts.max(0)
    return bool((poly.max(0) >= lo).all() and (poly.min(0) <= hi).all())


# ------------------------------------------------------------------------------------------------ the log
LOG_CACHE_VERSION = 1  # bump when what a re-simulated log holds changes


def simulate_log(plan: dict, warmup_s: float, record_s: float, cache: str | Path | None = None):
    """(road, Recording) of the stored simulation re-run for ``record_s`` seconds, lights at every frame.

    ``cache``: a folder of logs already re-simulated (``<key>.npz``, the key hashes the plan, its network's
    sha256, the seconds and the SUMO version): a log found there is loaded instead of re-run, one made
    here is written there (atomically, so runs that share the folder never read half a file). A grid
    drives every run's checkpoint on the same windows, so each simulation is re-run once per grid.
    """
    from gradcurriculum.sim.sumo.demand import DemandSpec
    from gradcurriculum.sim.sumo.networks import load_network
    from gradcurriculum.sim.sumo.simulate import load_recording, recording_bytes, simulate, sumo_version

    road = load_network(plan["net_path"])
    path = None
    if cache is not None:
        key = json.dumps({"v": LOG_CACHE_VERSION, "sumo": sumo_version(), "warmup_s": float(warmup_s),
                          "record_s": float(record_s), "plan": {k: v for k, v in plan.items() if k != "net_path"}},
                         sort_keys=True)
        path = Path(cache) / f"{hashlib.blake2b(key.encode(), digest_size=12).hexdigest()}.npz"
        if path.is_file():
            return road, load_recording(path)
    rec = simulate(plan["net_path"], road, DemandSpec(**plan["demand"]), warmup_s, record_s, tls_every=1,
                   sumo_seed=int(plan["sumo_seed"]))
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(path, recording_bytes(rec))
    return road, rec


def log_seconds(scenarios: list[SumoScenario], horizon_s: float) -> float:
    """[s] recorded seconds that cover every window's present + horizon + 8 s (+ 2 frames)."""
    last = max(sc.time_s for sc in scenarios) - scenarios[0].warmup_s
    return float(np.ceil((last + horizon_s + (NUM_FUTURE + 2) * DT) / DT) * DT)


def _frame_of(rec, time_s: float) -> int:
    k = int(round(time_s / DT)) - int(round(rec.t[0] / DT))
    if not 0 <= k < len(rec.t):
        raise ClosedLoopError(f"present {time_s:.1f} s is outside the re-simulated log [{rec.t[0]:.1f}, "
                              f"{rec.t[-1]:.1f}] s")
    return k


# ------------------------------------------------------------------------------------------------ the world
class SumoWorld(ClosedLoopWorld):
    """B SUMO windows restarted at their present; ``run(planner)`` (``ClosedLoopWorld.run``) drives them.

    Non-reactive: any B windows whose logs are given (several simulations at once). Reactive: B = 1 and
    ``live`` a ``LiveSumo`` already at the window's present.
    """

    def __init__(self, scenarios: list[SumoScenario], logs: dict, agents: str = "nonreactive",
                 horizon_s: float = 15.0, live: LiveSumo | None = None, check: bool = True):
        from gradcurriculum.sim.sumo.windows import REAR_AXLE_FRACTION, route_edges, window_scene

        if agents not in AGENT_MODES:
            raise ValueError(f"agents must be one of {AGENT_MODES}, got {agents!r}")
        if not 0.0 < horizon_s <= 60.0:
            raise ValueError(f"horizon_s must be in (0, 60], got {horizon_s}")
        if agents == "reactive" and (live is None or len(scenarios) != 1):
            raise ValueError("reactive SUMO worlds hold one scenario and a LiveSumo at its present")
        self.scenarios, self.mode, self.live = scenarios, agents, live
        self.b = len(scenarios)
        self.n_max = int(round(horizon_s / DT))
        n_buf = PRESENT + 1 + self.n_max + 1
        self.eps = []
        for sc in scenarios:
            road, rec = logs[sc.group]
            p = _frame_of(rec, sc.time_s)
            hit = np.flatnonzero(rec.ids == sc.vehicle)
            if not hit.size:
                raise ClosedLoopError(f"{sc.scenario_id}: vehicle {sc.vehicle!r} is not in the re-simulated log")
            e = int(hit[0])
            alive = rec.valid[e, p: p + self.n_max + 1]
            if len(alive) < self.n_max + 1 or p + self.n_max + NUM_FUTURE >= len(rec.t):
                raise ClosedLoopError(f"{sc.scenario_id}: the log is too short for a {horizon_s} s horizon")
            gone = np.flatnonzero(~alive)
            n_steps = self.n_max if gone.size == 0 else max(int(gone[0]) - 1, 0)
            scene0 = window_scene(rec, road, e, p)
            span = slice(p - PRESENT, p + self.n_max + NUM_FUTURE + 1)  # the loop's frames, f = 0 .. (buffer)
            h = rec.heading[e, span]
            length = float(rec.size[e, 0])
            rear = rec.xy[e, span] - REAR_AXLE_FRACTION * length * np.stack([np.cos(h), np.sin(h)], -1)
            ex = dict(xy=rear, heading=h, speed=rec.speed[e, span], valid=rec.valid[e, span])
            path = rec.xy[e, p - PRESENT: p + n_steps + 1][rec.valid[e, p - PRESENT: p + n_steps + 1]]
            lo, hi = path.min(0) - AGENT_MARGIN_M, path.max(0) + AGENT_MARGIN_M
            w = rec.xy[:, span]
            near = (rec.valid[:, span] & (w[..., 0] >= lo[0]) & (w[..., 0] <= hi[0]) & (w[..., 1] >= lo[1])
                    & (w[..., 1] <= hi[1])).any(1)
            near[e] = False
            idx = np.flatnonzero(near)  # ascending log index: window_scene's agent order
            buf = dict(ego_pose=np.zeros((n_buf, 3)), ego_vel=np.zeros((n_buf, 2)), ego_acc=np.zeros((n_buf, 2)),
                       pose=np.zeros((len(idx), n_buf, 3)), vel=np.zeros((len(idx), n_buf, 2)),
                       valid=np.zeros((len(idx), n_buf), bool))
            buf["ego_pose"][:NUM_PAST] = scene0.ego_pose[:NUM_PAST]
            buf["ego_vel"][:NUM_PAST] = scene0.ego_velocity[:NUM_PAST]
            buf["ego_acc"][:NUM_PAST] = scene0.ego_acceleration[:NUM_PAST]
            past = slice(p - PRESENT, p + 1)
            ah = rec.heading[idx, past]
            buf["pose"][:, :NUM_PAST] = np.concatenate([rec.xy[idx, past], ah[..., None]], -1)
            buf["vel"][:, :NUM_PAST] = rec.speed[idx, past, None] * np.stack([np.cos(ah), np.sin(ah)], -1)
            buf["valid"][:, :NUM_PAST] = rec.valid[idx, past]
            route = list(rec.routes.get(sc.vehicle, ()))
            edges0 = route_edges(rec, e, p)
            self.eps.append(dict(sc=sc, road=road, rec=rec, p=p, e=e, n_steps=n_steps, idx=idx, buf=buf, ex=ex,
                                 length=length, route=route, cur=route.index(edges0[0]) if edges0 else None,
                                 tls=[]))
        self.n_steps = np.array([ep["n_steps"] for ep in self.eps], dtype=np.int64)
        self._init_ego()
        if live is not None:
            live.attach(self.eps[0])
        if check:
            self.check_step0()

    def _init_ego(self) -> None:
        """The ego state at t = 0: the logged rear axle, speed, acceleration and path curvature as steering."""
        x, y, yaw, v, a, kap = ([] for _ in range(6))
        for ep in self.eps:
            ex = ep["ex"]
            x.append(ex["xy"][PRESENT, 0])
            y.append(ex["xy"][PRESENT, 1])
            yaw.append(ex["heading"][PRESENT])
            v.append(ex["speed"][PRESENT])
            a.append((ex["speed"][PRESENT + 1] - ex["speed"][PRESENT - 1]) / (2 * DT))
            ds = float(np.hypot(*(ex["xy"][PRESENT + 1] - ex["xy"][PRESENT - 1])))
            dh = float(wrap_angle(ex["heading"][PRESENT + 1] - ex["heading"][PRESENT - 1]))
            kap.append(dh / ds if ds > 0.2 else 0.0)
        delta = np.arctan(controller.WHEELBASE * np.array(kap))
        self.ego = EgoState(*(np.array(c, dtype=np.float64) for c in (x, y, yaw, v, a)), delta)

    def check_step0(self) -> None:
        """The step-0 features must be the stored row's: else the re-simulation is not the stored run."""
        feats = self.features(0, list(range(self.b)))
        for j, ep in enumerate(self.eps):
            st = ep["sc"].stored
            if st is None:
                continue
            for name in ("ego_past", "neighbors_past", "lanes", "crosswalks", "route_lanes"):
                if name in st and not np.allclose(feats[name][j], st[name], atol=FEATURE_ATOL):
                    err = float(np.abs(feats[name][j] - st[name]).max())
                    raise ClosedLoopError(f"{ep['sc'].scenario_id}: the re-simulated window's {name} differ from "
                                          f"the stored ones by {err:.3g} (SUMO not reproducible here?)")

    # ------------------------------------------------------------ state
    def _agents_at(self, i: int):
        if self.live is not None:
            return [self.live.agents_at(i, self.ego)]
        out = []
        for ep in self.eps:
            rec, f, idx = ep["rec"], ep["p"] + i, ep["idx"]
            h = rec.heading[idx, f]
            vel = rec.speed[idx, f, None] * np.stack([np.cos(h), np.sin(h)], -1)
            acc = (rec.speed[idx, f + 1] - rec.speed[idx, f - 1]) / (2.0 * DT)  # central difference
            out.append((rec.xy[idx, f], h, vel, rec.speed[idx, f], acc, rec.valid[idx, f]))
            ep["tls"].append(rec.tls_states[f])
        return out

    def _write_ego(self, f: int) -> None:
        st = self.ego
        for b, ep in enumerate(self.eps):
            d = ep["buf"]
            c, s = np.cos(st.yaw[b]), np.sin(st.yaw[b])
            a_lat = st.v[b] ** 2 * np.tan(st.delta[b]) / controller.WHEELBASE
            d["ego_pose"][f] = (st.x[b], st.y[b], st.yaw[b])
            d["ego_vel"][f] = (st.v[b] * c, st.v[b] * s)
            d["ego_acc"][f] = (st.a[b] * c - a_lat * s, st.a[b] * s + a_lat * c)

    def _write_agents(self, f: int, agents) -> None:
        for ep, (xy, heading, vel, _, _, alive) in zip(self.eps, agents):
            d = ep["buf"]
            d["pose"][:, f, :2] = xy
            d["pose"][:, f, 2] = heading
            d["vel"][:, f] = vel
            d["valid"][:, f] = alive

    # ------------------------------------------------------------ observations
    def _centre(self, b: int, f: int) -> np.ndarray:
        """The ego box centre (window_scene's agent-radius and map centre) at buffer frame f."""
        from gradcurriculum.sim.sumo.windows import REAR_AXLE_FRACTION

        ep = self.eps[b]
        if f == PRESENT:
            return ep["rec"].xy[ep["e"], ep["p"]]
        x, y, h = ep["buf"]["ego_pose"][f]
        return np.array([x, y]) + REAR_AXLE_FRACTION * ep["length"] * np.array([np.cos(h), np.sin(h)])

    def _route_lanes(self, b: int, centre: np.ndarray, advance: bool = True) -> np.ndarray:
        """Route lanes from the ego's current route edge (advanced to whichever of the next edges is nearest)."""
        ep = self.eps[b]
        road, route, cur = ep["road"], ep["route"], ep["cur"]
        if cur is None:
            return np.zeros(0, dtype=np.int64)
        from gradcurriculum.sim.sumo.windows import ROUTE_EDGES_AHEAD

        best, best_d = cur, np.inf
        for j in range(cur, min(cur + 3, len(route)) if advance else cur):
            lanes = list(road.edge_lanes.get(route[j], ()))
            if j + 1 < len(route):
                lanes += list(road.connection_lanes.get((route[j], route[j + 1]), ()))
            d = min((float(((road.lane_xy[k] - centre) ** 2).sum(1).min()) for k in lanes), default=np.inf)
            if d < best_d - 1e-9:
                best, best_d = j, d
        ep["cur"] = best
        return road.route_lanes(route[best: best + ROUTE_EDGES_AHEAD])

    def features(self, i: int, which: list[int]) -> dict[str, np.ndarray]:
        from gradcurriculum.sim.sumo.windows import AGENT_RADIUS_M

        f = PRESENT + i
        ext = np.concatenate([np.arange(f - PRESENT, f + 1), np.full(NUM_FUTURE, f)])  # future: padding
        samples = []
        for b in which:
            ep = self.eps[b]
            d, rec, road = ep["buf"], ep["rec"], ep["road"]
            centre = self._centre(b, f)
            dist = np.hypot(*(d["pose"][:, f, :2] - centre).T)
            now = np.flatnonzero(d["valid"][:, f] & (dist <= AGENT_RADIUS_M))
            valid = d["valid"][now][:, ext]
            valid[:, NUM_PAST:] = False
            lanes = road.lanes_near(centre, MAP_RADIUS_M)
            states = rec.tls_states.get(ep["p"]) if i == 0 else ep["tls"][i]
            lights = road.light_states(states, lanes) if states is not None else np.full(len(lanes), UNKNOWN)
            route = self._route_lanes(b, centre, advance=i > 0)  # step 0: window_scene's route
            scene = WorldScene(
                ego_pose=d["ego_pose"][ext], ego_velocity=d["ego_vel"][ext], ego_acceleration=d["ego_acc"][ext],
                agent_pose=d["pose"][now][:, ext], agent_velocity=d["vel"][now][:, ext],
                agent_size=rec.size[ep["idx"][now]], agent_type=rec.kind[ep["idx"][now]], agent_valid=valid,
                lanes=[road.lane_xy[k] for k in lanes], lane_lights=np.asarray(lights, dtype=np.int64),
                crosswalks=[road.crosswalk_xy[k] for k in road.crosswalks_near(centre, MAP_RADIUS_M)],
                route_lanes=[road.lane_xy[k] for k in route])
            samples.append(extract_features(scene))
        return {fs.name: np.stack([s[fs.name] for s in samples]) for fs in FIELDS}

    def _expert_future(self, i: int, which: list[int]) -> np.ndarray:
        """(len(which), 80, 3) the logged ego at t + 0.1 ... t + 8 s in the current ego frame."""
        out = np.zeros((len(which), NUM_FUTURE, 3))
        f = PRESENT + i
        st = self.ego
        for j, b in enumerate(which):
            ex = self.eps[b]["ex"]
            xy = ex["xy"][f + 1: f + 1 + NUM_FUTURE] - np.array([st.x[b], st.y[b]])
            c, s = np.cos(st.yaw[b]), np.sin(st.yaw[b])
            out[j, :, 0] = c * xy[:, 0] + s * xy[:, 1]
            out[j, :, 1] = -s * xy[:, 0] + c * xy[:, 1]
            out[j, :, 2] = wrap_angle(ex["heading"][f + 1: f + 1 + NUM_FUTURE] - st.yaw[b])
        return out

    def _rollout(self, b, ego_rec, ag, plans, ol_plan, ol_expert, planner) -> ClosedLoopRollout:
        from gradcurriculum.sim.sumo.windows import REAR_AXLE_FRACTION

        ep = self.eps[b]
        n, rec, ex = int(self.n_steps[b]), ep["rec"], ep["ex"]
        frames = slice(PRESENT, PRESENT + n + 1)
        expert = np.concatenate([ex["xy"][frames], ex["heading"][frames, None], ex["speed"][frames, None]], -1)
        stack = {k: np.stack(v[: n + 1], axis=1) for k, v in ag.items()}  # (N, F, ...)
        geo = SumoMap.around(ep["road"], [ego_rec[: n + 1, :2], expert[:, :2]])
        idx = ep["idx"]
        return ClosedLoopRollout(
            ep["sc"].scenario_id, ep["sc"].family, self.mode, getattr(planner, "name", type(planner).__name__),
            DT * np.arange(n + 1), ego_rec[: n + 1], expert, stack["xy"], stack["heading"], stack["vel"],
            stack["speed"], stack["accel"], stack["alive"], rec.size[idx], rec.kind[idx], plans[:n], ol_plan,
            ol_expert, rec.ids[idx], list(ep["tls"][: n + 1]),
            geo, ego_size=(float(rec.size[ep["e"], 0]), float(rec.size[ep["e"], 1]),
                           REAR_AXLE_FRACTION * float(rec.size[ep["e"], 0])))


# ------------------------------------------------------------------------------------------------ live SUMO
class LiveSumo:
    """The stored simulation running in this process (libsumo: one per process), restartable at presents."""

    def __init__(self, plan: dict, end_s: float, workdir: str | Path):
        from gradcurriculum.sim.sumo.demand import DemandSpec, write_demand
        from gradcurriculum.sim.sumo.networks import load_network
        from gradcurriculum.sim.sumo.simulate import (
            STEP_S,
            SUMO_OPTIONS,
            _desynchronise_lights,
            import_libsumo,
        )

        self.ls, self.plan, self.workdir = import_libsumo(), plan, Path(workdir)
        self.road = load_network(plan["net_path"])
        routes = write_demand(DemandSpec(**plan["demand"]), self.road, self.workdir / "demand.rou.xml")
        # The stored run's command line (simulate.simulate) without its FCD output (the live run reads the state;
        # FCD output segfaulted with moveToXY here). The present-state check
        # (goto_present) confirms this reproduces the log.
        self.cmd = ["sumo", "-n", str(plan["net_path"]), "-r", str(routes), "--step-length", f"{STEP_S}",
                    "--seed", str(int(plan["sumo_seed"])), "--end", f"{end_s + STEP_S:.1f}", *SUMO_OPTIONS]
        self._desync = _desynchronise_lights
        self.running = False
        self._start()

    def _start(self) -> None:
        if self.running:
            self.ls.close()
        self.ls.start(self.cmd)
        self.running = True
        tls = tuple(self.ls.trafficlight.getIDList())
        self._desync(self.ls, tls, np.random.default_rng(int(self.plan["sumo_seed"])))
        self.tls_ids = tls
        self.step = 0
        self.perturbed = False
        self.events = ScriptedEvents(int(self.plan["sumo_seed"]))  # the log's scripted events, replayed

    def close(self) -> None:
        if self.running:
            self.ls.close()
            self.running = False

    def _advance(self, n: int) -> None:
        while self.step < n:
            self.ls.simulationStep()
            self.events.after_step(self.ls, self.step)
            self.step += 1

    def _matches(self, rec, p: int) -> bool:
        veh = set(self.ls.vehicle.getIDList())
        sel = [i for i in np.flatnonzero(rec.valid[:, p]) if rec.ids[i] in veh]
        if len(sel) != sum(1 for i in np.flatnonzero(rec.valid[:, p]) if rec.kind[i] != PEDESTRIAN):
            return False  # a logged vehicle is missing (persons are checked by speed only where present)
        live = np.array([self.ls.vehicle.getSpeed(str(rec.ids[i])) for i in sel])
        return bool(np.all(np.abs(live - rec.speed[sel, p]) <= STATE_CHECK_MPS))

    def goto_present(self, rec, p: int, n_target: int) -> None:
        """The unperturbed state at SUMO step ``n_target`` (log frame p), checked against the log.

        Windows come in present order, so an unperturbed run only steps on; after a window perturbed it, the
        simulation is re-run from the start (``simulation.loadState`` of a state saved at the present
        restored it, but the next ``moveToXY`` then segfaulted libsumo 1.28 here, so it is not used).
        """
        if self.perturbed or self.step > n_target:
            self._start()
        self._advance(n_target)
        if not self._matches(rec, p):
            raise ClosedLoopError(f"re-running simulation {self.plan['split']}/{self.plan['index']} does not "
                                  "reproduce the log at the present (SUMO not deterministic here?)")
        self.perturbed = False

    def attach(self, ep: dict) -> None:
        """Take over episode ``ep`` (at its present): front tracks of its agents, the ego under our control."""
        from gradcurriculum.sim.sumo.windows import REAR_AXLE_FRACTION

        self.ep = ep
        self.perturbed = True
        rec, p, idx = ep["rec"], ep["p"], ep["idx"]
        self.ids = [str(v) for v in rec.ids[idx]]
        self.length = rec.size[idx, 0]
        self.is_ped = rec.kind[idx] == PEDESTRIAN
        self.front_of_ego = (REAR_AXLE_FRACTION + 0.5) * ep["length"]  # [m] rear axle -> SUMO's front bumper
        # Front tracks before the present from the log's centres (centre + length/2 along the heading).
        past = slice(max(p - 50, 0), p + 1)
        h = rec.heading[idx, past]
        fr = rec.xy[idx, past] + 0.5 * self.length[:, None, None] * np.stack([np.cos(h), np.sin(h)], -1)
        self.tracks = [list(fr[j][rec.valid[idx[j], past]]) for j in range(len(idx))]
        self.prev_speed = rec.speed[idx, p].copy()
        ego = ep["sc"].vehicle
        self.ego_id = ego
        self.events.exclude.add(ego)  # the planner drives it from now on
        self.ls.vehicle.setSpeedMode(ego, 0)
        self.ls.vehicle.setLaneChangeMode(ego, 0)
        ep["tls"].append(rec.tls_states[p])

    def _centre(self, j: int, front: np.ndarray, heading: float) -> tuple[np.ndarray, float]:
        """Box centre and heading from the front's track (``simulate._bodies_on_tracks`` for the newest point)."""
        tr = self.tracks[j]
        if not tr or np.hypot(*(tr[-1] - front)) > 1e-9:
            tr.append(front)
        pts = np.array(tr)  # (K, 2)
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
        d0 = pts[1] - pts[0] if len(pts) > 1 else np.array([np.cos(heading), np.sin(heading)])
        d0 = d0 / max(np.hypot(*d0), 1e-9)

        def back(m):
            q = arc[-1] - m
            if q < 0.0:
                return pts[0] + q * d0
            return np.array([np.interp(q, arc, pts[:, 0]), np.interp(q, arc, pts[:, 1])])

        ln = float(self.length[j])
        chord = front - back(ln)
        if len(tr) > 400:
            del tr[:200]
        return back(ln / 2.0), float(np.arctan2(chord[1], chord[0]))

    def agents_at(self, i: int, ego: EgoState):
        """(xy, heading, velocity, speed, accel, alive) of the episode's agents at step i; steps SUMO for i > 0."""
        ls, ep = self.ls, self.ep
        n = len(self.ids)
        if i == 0:
            rec, p, idx = ep["rec"], ep["p"], ep["idx"]
            h = rec.heading[idx, p]
            vel = rec.speed[idx, p, None] * np.stack([np.cos(h), np.sin(h)], -1)
            return rec.xy[idx, p], h, vel, rec.speed[idx, p], np.zeros(n), rec.valid[idx, p]
        if self.ego_id in set(ls.vehicle.getIDList()):
            yaw = float(ego.yaw[0])
            fx = float(ego.x[0]) + self.front_of_ego * np.cos(yaw)
            fy = float(ego.y[0]) + self.front_of_ego * np.sin(yaw)
            # The current lane as placement hint: a lane change by moveToXY during SUMO's continuous lane
            # change (--lanechange.duration) segfaulted libsumo 1.28 here.
            edge = ls.vehicle.getRoadID(self.ego_id)
            hint = (edge, ls.vehicle.getLaneIndex(self.ego_id)) if edge and not edge.startswith(":") else ("", -1)
            ls.vehicle.moveToXY(self.ego_id, hint[0], hint[1], fx, fy, 90.0 - np.degrees(yaw), KEEP_ROUTE)
            ls.vehicle.setSpeed(self.ego_id, max(float(ego.v[0]), 0.0))
        ls.simulationStep()
        self.events.after_step(ls, self.step)
        self.step += 1
        # Lights after the step, with the positions: the log's convention (simulate.simulate).
        ep["tls"].append(tuple(ls.trafficlight.getRedYellowGreenState(t) for t in self.tls_ids))
        veh, ped = set(ls.vehicle.getIDList()), set(ls.person.getIDList())
        xy, heading, speed = np.zeros((n, 2)), np.zeros(n), np.zeros(n)
        alive = np.zeros(n, dtype=bool)
        for j, vid in enumerate(self.ids):
            dom = ls.person if self.is_ped[j] else ls.vehicle
            if vid not in (ped if self.is_ped[j] else veh):
                continue
            pos = np.array(dom.getPosition(vid), dtype=np.float64)
            h = float(np.radians(90.0 - dom.getAngle(vid)))
            xy[j], heading[j] = (pos, h) if self.is_ped[j] else self._centre(j, pos, h)
            speed[j] = dom.getSpeed(vid)
            alive[j] = True
        heading = wrap_angle(heading)
        acc = np.where(alive, (speed - self.prev_speed) / DT, 0.0)
        self.prev_speed = speed
        vel = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
        return xy, heading, vel, speed, acc, alive


# ------------------------------------------------------------------------------------------------ entry points
def _groups(scenarios: list[SumoScenario]) -> dict:
    out: dict = {}
    for k, sc in enumerate(scenarios):
        out.setdefault(sc.group, []).append(k)
    return out


def record_seconds(scenarios: list[SumoScenario], horizon_s: float) -> dict:
    """{simulation group: [s] its log's length}, over all of its windows among ``scenarios`` (``log_seconds``)."""
    return {g: log_seconds([scenarios[k] for k in ks], horizon_s) for g, ks in _groups(scenarios).items()}


def _logs(scenarios: list[SumoScenario], record_s: dict, cache: str | Path | None) -> dict:
    """{group: (road, Recording)} of every simulation the windows come from."""
    first = {sc.group: sc for sc in reversed(scenarios)}
    return {g: simulate_log(sc.plan, sc.warmup_s, record_s[g], cache) for g, sc in first.items()}


def run_nonreactive(scenarios: list[SumoScenario], planner: Planner, horizon_s: float = 15.0,
                    replan_every: int = 1, batch_size: int = 16, record_s: dict | None = None,
                    log_cache: str | Path | None = None) -> list[ClosedLoopRollout]:
    """Non-reactive rollouts, in order: windows of any simulations, ``batch_size`` per planner call."""
    record_s = record_s or record_seconds(scenarios, horizon_s)
    logs = _logs(scenarios, record_s, log_cache)
    out = []
    for lo in range(0, len(scenarios), batch_size):
        out += SumoWorld(scenarios[lo: lo + batch_size], logs, "nonreactive", horizon_s).run(planner, replan_every)
    return out


def run_reactive(scenarios: list[SumoScenario], planner: Planner, horizon_s: float = 15.0, replan_every: int = 1,
                 log_cache: str | Path | None = None) -> list[ClosedLoopRollout]:
    """Reactive rollouts of windows of ONE simulation, in order (one log, one live SUMO, batch-1 planner calls)."""
    if len({sc.group for sc in scenarios}) != 1:
        raise ValueError("run_reactive takes the windows of one simulation")
    sc0 = scenarios[0]
    record_s = log_seconds(scenarios, horizon_s)
    logs = _logs(scenarios, {sc0.group: record_s}, log_cache)
    road, rec = logs[sc0.group]
    order = sorted(range(len(scenarios)), key=lambda k: scenarios[k].time_s)
    out: list = [None] * len(scenarios)
    with tempfile.TemporaryDirectory(prefix="gradcurriculum_sumo_loop_") as tmp:
        live = LiveSumo(sc0.plan, sc0.warmup_s + record_s, tmp)
        try:
            for k in order:
                sc = scenarios[k]
                p = _frame_of(rec, sc.time_s)
                # FCD time t holds the state after round(t / DT) + 1 steps (measured: libsumo 1.28).
                live.goto_present(rec, p, int(round(sc.time_s / DT)) + 1)
                out[k] = SumoWorld([sc], logs, "reactive", horizon_s, live=live).run(planner, replan_every)[0]
        finally:
            live.close()
    return out


def run_sumo_closed_loop(scenarios: list[SumoScenario], planner: Planner, agents: str = "nonreactive",
                         horizon_s: float = 15.0, replan_every: int = 1,
                         log_cache: str | Path | None = None) -> list[ClosedLoopRollout]:
    """Closed-loop rollouts of SUMO windows in this process, in the given order (reactive: simulation by
    simulation; non-reactive: all windows batched, whatever simulations they come from)."""
    if agents == "nonreactive":
        return run_nonreactive(scenarios, planner, horizon_s, replan_every, log_cache=log_cache)
    if agents != "reactive":
        raise ValueError(f"agents must be one of {AGENT_MODES}, got {agents!r}")
    out: list = [None] * len(scenarios)
    for ks in _groups(scenarios).values():
        rollouts = run_reactive([scenarios[k] for k in ks], planner, horizon_s, replan_every, log_cache)
        for k, ro in zip(ks, rollouts):
            out[k] = ro
    return out


def _task(scenarios: list[SumoScenario], job: dict) -> list[dict]:
    """Metric rows of some windows (a task map job; ``job`` is the map's shared value): non-reactive any
    windows, reactive the windows of one simulation."""
    from gradcurriculum.closedloop.evaluate import on_device
    from gradcurriculum.closedloop.metrics import scenario_metrics

    if job["threads"]:
        import torch

        torch.set_num_threads(job["threads"])
    planner = on_device(job["planner"], job["device"])
    if job["agents"] == "nonreactive":
        rollouts = run_nonreactive(scenarios, planner, job["horizon_s"], job["replan_every"], job["batch_size"],
                                   job["record_s"], job["log_cache"])
    else:
        rollouts = run_reactive(scenarios, planner, job["horizon_s"], job["replan_every"], job["log_cache"])
    return [scenario_metrics(r) for r in rollouts]


def evaluate_sumo(scenarios: list[SumoScenario], planner: Planner, agents: str, horizon_s: float, workers: int,
                  replan_every: int, batch_size: int, bar=None, *, backend: str = "local", address: str | None = None,
                  device: str = "cpu", threads: int | None = None, gpus_per_task: float = 0,
                  start: str = "fork", log_cache: str | Path | None = None) -> list[dict]:
    """Metric rows of the windows in the given order.

    Tasks: reactive, one per simulation (libsumo runs one simulation per process); non-reactive, chunks
    of at most ``batch_size`` windows, as many as ``workers`` (their logs are re-simulated, or read from
    ``log_cache``, by each task that needs them). ``backend`` / ``address`` / ``workers``:
    ``parallel.task_map`` (the planner and options are its ``shared`` value, sent once); ``device``: where
    each worker runs a GameFormer planner (``evaluate.on_device``); ``threads``: torch threads per task
    (default: 1 with several workers, else unchanged).
    """
    if agents == "nonreactive":
        size = min(batch_size, max(1, -(-len(scenarios) // max(1, int(workers)))))
        tasks = [list(range(lo, min(lo + size, len(scenarios)))) for lo in range(0, len(scenarios), size)]
    else:
        tasks = list(_groups(scenarios).values())
    if threads is None:
        threads = 1 if workers > 1 else 0
    job = dict(planner=planner, agents=agents, horizon_s=horizon_s, replan_every=replan_every,
               batch_size=batch_size, threads=threads, device=device,
               record_s=record_seconds(scenarios, horizon_s), log_cache=None if log_cache is None else str(log_cache))
    rows: list = [None] * len(scenarios)
    with task_map(backend, min(int(workers), max(1, len(tasks))), address, shared=job, gpus_per_task=gpus_per_task,
                  start=start) as imap:
        for ks, chunk in zip(tasks, imap(_task, [[scenarios[k] for k in ks] for ks in tasks])):
            for k, row in zip(ks, chunk):
                rows[k] = row
            if bar is not None:
                bar.update(len(ks))
    return rows
