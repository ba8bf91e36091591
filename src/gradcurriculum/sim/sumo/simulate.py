"""Run one SUMO simulation through libsumo and return its trajectories as dense arrays.

    rec = simulate(net_path, demand, warmup_s=20, record_s=50)
    rec.xy[i, k]          # box centre of agent i at recorded frame k, global SUMO metres

SUMO steps at ``STEP_S`` = 0.1 s, the contract's 10 Hz, so no resampling is needed. Positions
come from SUMO's floating-car-data output, written natively as parquet (fast, columnar),
rather than from per-step TraCI calls, which measured slower here (3.3 s against 2.4 s for
60 s of a 560-agent city). Traffic-light states are polled only at the frames a window can
have as its present (every ``tls_every`` frames), since the features use the present light.

libsumo runs one simulation per process: ``simulate`` starts and closes it, so a worker can
run many simulations one after the other, and the parent of a process pool never starts one.
The same net, demand and ``sumo_seed`` give the same arrays on the same SUMO version.

SUMO's conventions, converted here: its position is the front bumper and its angle is in
degrees clockwise from north; the ``Recording`` holds the box centre (front - length/2 along
the heading) and the heading in radians counter-clockwise from east.
"""

from __future__ import annotations

import io
import json
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from gradcurriculum.scenario.contract import BICYCLE, DT_S, PEDESTRIAN, VEHICLE
from gradcurriculum.sim.sumo.demand import (
    CAR_LENGTHS_M,
    PEDESTRIAN_SIZE_M,
    VEHICLE_CLASSES,
    DemandSpec,
    write_demand,
)
from gradcurriculum.sim.sumo.events import ScriptedEvents

STEP_S = DT_S  # [s] SUMO step = recording step
TRACK_LEAD_STEPS = 50  # FCD starts 5 s before the recording: the tracks bodies follow (_bodies_on_tracks)
LANE_CHANGE_S = 3.0  # [s] a lane change takes this long (SUMO's default is instantaneous)
# Collisions are not checked (``none``): the metrics check the ego's, and "warn" changed no trajectory (same
# store bytes) but cost time: grid6x6 simulated in 4.9 s against 6.2 s (means of 3 runs, 2026-12-23).
SUMO_OPTIONS = ("--ignore-route-errors", "--time-to-teleport", "-1", "--no-step-log", "--no-warnings",
                "--lanechange.duration", str(LANE_CHANGE_S), "--collision.action", "none")


def vtype_sizes() -> dict[str, tuple[int, float, float]]:
    """vType id -> (contract agent type, length [m], width [m]), as ``demand.vtypes_xml`` defines them."""
    out = {f"passenger{k}": (VEHICLE, ln, VEHICLE_CLASSES["passenger"][1]) for k, ln in enumerate(CAR_LENGTHS_M)}
    for vclass in ("truck", "bus"):
        out[vclass] = (VEHICLE, *VEHICLE_CLASSES[vclass][:2])
    out["bicycle"] = (BICYCLE, *VEHICLE_CLASSES["bicycle"][:2])
    out["ped"] = (PEDESTRIAN, *PEDESTRIAN_SIZE_M)
    return out


@dataclass
class Recording:
    """N agents (vehicles and persons seen while recording) x T frames at 10 Hz.

    ``valid[i, k]`` says agent i existed at frame k; other entries hold zeros. ``lane`` is the
    SUMO lane id of vehicles ('' for persons and where not valid). ``tls_states[k]`` is the
    state string of every traffic light (order of ``tls_ids``) at polled frames k only.
    """

    t: np.ndarray  # (T,) simulation time [s]
    ids: np.ndarray  # (N,) SUMO ids
    vtype: np.ndarray  # (N,) SUMO vType ids
    kind: np.ndarray  # (N,) int contract type VEHICLE / PEDESTRIAN / BICYCLE
    size: np.ndarray  # (N, 2) length, width [m]
    xy: np.ndarray  # (N, T, 2) box centre [m]
    heading: np.ndarray  # (N, T) [rad], counter-clockwise from +x
    speed: np.ndarray  # (N, T) [m/s] along the heading
    valid: np.ndarray  # (N, T) bool
    lane: np.ndarray  # (N, T) object: SUMO lane id
    routes: dict[str, tuple[str, ...]]  # vehicle id -> its route's edges
    tls_ids: tuple[str, ...]
    tls_states: dict[int, tuple[str, ...]]  # frame -> one state string per tls_ids entry


_ARRAYS = ("t", "ids", "vtype", "kind", "size", "xy", "heading", "speed", "valid", "lane")
_OBJECT = ("vtype", "lane")  # object arrays of str, stored as fixed-width unicode (``ids`` is unicode already)


def recording_bytes(rec: Recording) -> bytes:
    """A ``Recording`` as .npz bytes, without pickles (str arrays as unicode; routes, lights as JSON)."""
    arrays = {k: np.asarray(getattr(rec, k), dtype=str) if k in _OBJECT else getattr(rec, k) for k in _ARRAYS}
    extra = {"routes": {v: list(r) for v, r in rec.routes.items()}, "tls_ids": list(rec.tls_ids),
             "tls_states": {str(k): list(v) for k, v in rec.tls_states.items()}}
    buf = io.BytesIO()
    np.savez(buf, **arrays, extra=np.array(json.dumps(extra)))
    return buf.getvalue()


def load_recording(path: str | Path) -> Recording:
    """The ``Recording`` that ``recording_bytes`` wrote to ``path`` (loaded with ``allow_pickle=False``)."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k].astype(object) if k in _OBJECT else z[k] for k in _ARRAYS}
        extra = json.loads(str(z["extra"]))
    return Recording(**arrays, routes={v: tuple(r) for v, r in extra["routes"].items()},
                    tls_ids=tuple(extra["tls_ids"]),
                    tls_states={int(k): tuple(v) for k, v in extra["tls_states"].items()})


def import_libsumo():
    """The libsumo module, imported without its start-up notice. libsumo prints a warning whenever the
    installed pyarrow's version differs from the libarrow it was built with; its wheel bundles its own
    libarrow under mangled names and SUMO writes plain parquet files, which any pyarrow reads (as every
    run here does), so the notice, printed once per worker process, says nothing to act on."""
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        import libsumo
    return libsumo


def sumo_version() -> str:
    libsumo = import_libsumo()
    return libsumo.__version__ if hasattr(libsumo, "__version__") else libsumo.getVersion()[1]


def simulate(net_path: str | Path, road, demand: DemandSpec, warmup_s: float, record_s: float,
             tls_every: int = 10, sumo_seed: int = 0) -> Recording:
    """Simulate ``warmup_s + record_s`` seconds on the network and record the last ``record_s``."""
    libsumo = import_libsumo()

    n_warm, n_rec = int(round(warmup_s / STEP_S)), int(round(record_s / STEP_S))
    with tempfile.TemporaryDirectory(prefix="gradcurriculum_sumo_") as tmp:
        routes_file = write_demand(demand, road, Path(tmp) / "demand.rou.xml")
        fcd = Path(tmp) / "fcd.parquet"
        end = (n_warm + n_rec) * STEP_S
        libsumo.start(["sumo", "-n", str(net_path), "-r", str(routes_file), "--step-length", f"{STEP_S}",
                       "--seed", str(int(sumo_seed)), "--end", f"{end + STEP_S:.1f}",
                       "--fcd-output", str(fcd), "--fcd-output.attributes", "x,y,angle,speed,lane,type",
                       "--device.fcd.begin", f"{max(0, n_warm - TRACK_LEAD_STEPS) * STEP_S:.1f}", *SUMO_OPTIONS])
        routes: dict[str, tuple[str, ...]] = {}
        tls_ids = tuple(libsumo.trafficlight.getIDList())
        _desynchronise_lights(libsumo, tls_ids, np.random.default_rng(sumo_seed))
        tls_states: dict[int, tuple[str, ...]] = {}
        events = ScriptedEvents(sumo_seed)
        try:
            for k in range(n_warm + n_rec):
                libsumo.simulationStep()
                events.after_step(libsumo, k)
                for v in libsumo.simulation.getDepartedIDList():
                    routes[v] = tuple(libsumo.vehicle.getRoute(v))
                # SUMO stamps the state after step k (0-based) with time k * STEP_S in its FCD output
                # (measured: getTime() is then (k + 1) * STEP_S), so this is FCD frame k - n_warm.
                frame = k - n_warm
                if 0 <= frame < n_rec and frame % tls_every == 0:
                    tls_states[frame] = tuple(libsumo.trafficlight.getRedYellowGreenState(t) for t in tls_ids)
        finally:
            libsumo.close()  # also flushes the FCD file
        table = pq.read_table(fcd)
    return _to_recording(table, n_warm, n_rec, routes, tls_ids, tls_states)


def _desynchronise_lights(libsumo, tls_ids, rng: np.random.Generator) -> None:
    """Start every light at a random point of its cycle. netgenerate starts all programs in phase,
    which sends one wave of stops and starts through the whole city; real signals are offset."""
    for tls in tls_ids:
        logic = libsumo.trafficlight.getAllProgramLogics(tls)[0]
        durations = np.array([ph.duration for ph in logic.phases])
        t = rng.uniform(0.0, durations.sum())
        phase = int(np.searchsorted(np.cumsum(durations), t, side="right"))
        phase = min(phase, len(durations) - 1)
        libsumo.trafficlight.setPhase(tls, phase)
        libsumo.trafficlight.setPhaseDuration(tls, float(np.cumsum(durations)[phase] - t))


def _bodies_on_tracks(front, heading, agent, frame, length, is_vehicle):
    """Box centres and headings of vehicles from their front bumpers' tracks.

    SUMO moves a vehicle's front along lane shapes, which are polylines, and reports the heading of
    the segment the front is on, so at every corner the heading jumps and a centre taken as
    front - length/2 along it jumps sideways (seen as 1 rad/s yaw-rate spikes and 3 m/s^2
    lateral-acceleration spikes on straight drives). A real body follows its front: here the
    centre is the point of the front's own track length/2 behind it, and the heading the
    direction from the track point a full length behind to the front (a chord of the body).
    Where the track is shorter than that (just inserted), it is extended straight back along
    SUMO's first heading. Pedestrians keep SUMO's position and heading.
    """
    centre = front.copy()
    out_h = heading.copy()
    order = np.lexsort((frame, agent))  # rows by agent, then time
    bounds = np.flatnonzero(np.diff(agent[order])) + 1
    for rows in np.split(order, bounds):
        a = agent[rows[0]]
        if not is_vehicle[a]:
            continue
        p = front[rows]  # (F, 2) this vehicle's front over time
        d0 = np.array([np.cos(heading[rows[0]]), np.sin(heading[rows[0]])])
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=-1))])  # (F,) [m]

        def on_track(back_m, p=p, arc=arc, d0=d0):
            q = arc - back_m  # (F,) arc position of the point back_m behind the front
            pt = np.stack([np.interp(q, arc, p[:, 0]), np.interp(q, arc, p[:, 1])], axis=-1)
            before = q < 0.0  # behind the first recorded point: straight back along the first heading
            pt[before] = p[0] + q[before, None] * d0
            return pt

        centre[rows] = on_track(length[a] / 2.0)
        chord = p - on_track(length[a])
        out_h[rows] = np.arctan2(chord[:, 1], chord[:, 0])
    return centre, out_h


def _to_recording(table, n_warm: int, n_rec: int, routes, tls_ids, tls_states) -> Recording:
    """Long FCD rows (one per agent and step) -> dense (N, T) arrays."""
    frame = np.rint(table["timestep_time"].to_numpy() / STEP_S).astype(np.int64) - n_warm
    keep = (frame >= -TRACK_LEAD_STEPS) & (frame < n_rec)
    ids_col = table["vehicle_id"].to_numpy(zero_copy_only=False)[keep]
    frame = frame[keep]
    ids, agent = np.unique(ids_col.astype(str), return_inverse=True)  # sorted ids: a stable agent order
    n, t = len(ids), n_rec
    col = {name: table[name].to_numpy(zero_copy_only=False)[keep] for name in
           ("vehicle_x", "vehicle_y", "vehicle_angle", "vehicle_speed")}
    vtype_col = table["vehicle_type"].to_numpy(zero_copy_only=False)[keep].astype(str)
    lane_col = pc.fill_null(table["vehicle_lane"], "").to_numpy(zero_copy_only=False)[keep]
    vtype = np.empty(n, dtype=object)
    vtype[agent] = vtype_col
    sizes = vtype_sizes()
    unknown = sorted(set(vtype) - set(sizes))
    if unknown:
        raise ValueError(f"SUMO output has vTypes {unknown}, expected those of demand.vtypes_xml: {sorted(sizes)}")
    kind = np.array([sizes[v][0] for v in vtype], dtype=np.int64)
    size = np.array([sizes[v][1:] for v in vtype], dtype=np.float64).reshape(n, 2)

    heading_row = np.radians(90.0 - col["vehicle_angle"].astype(np.float64))  # clockwise-from-north deg -> rad
    front = np.stack([col["vehicle_x"], col["vehicle_y"]], axis=-1).astype(np.float64)  # (rows, 2)
    centre, heading_row = _bodies_on_tracks(front, heading_row, agent, frame, size[:, 0], kind != PEDESTRIAN)
    keep = frame >= 0  # the frames before the recording served only to lay the tracks
    agent, frame, centre, heading_row = agent[keep], frame[keep], centre[keep], heading_row[keep]
    col = {k: v[keep] for k, v in col.items()}
    lane_col = lane_col[keep]
    xy = np.zeros((n, t, 2))
    heading = np.zeros((n, t))
    speed = np.zeros((n, t))
    valid = np.zeros((n, t), dtype=bool)
    lane = np.full((n, t), "", dtype=object)
    xy[agent, frame] = centre
    heading[agent, frame] = np.arctan2(np.sin(heading_row), np.cos(heading_row))
    speed[agent, frame] = col["vehicle_speed"]
    valid[agent, frame] = True
    lane[agent, frame] = lane_col
    return Recording(t=(n_warm + np.arange(t)) * STEP_S, ids=ids, vtype=vtype, kind=kind, size=size, xy=xy,
                     heading=heading, speed=speed, valid=valid, lane=lane,
                     routes={v: routes[v] for v in ids if v in routes}, tls_ids=tls_ids, tls_states=tls_states)
