"""Tiny synthetic ScenarioNet dicts and Argoverse 2 scenario directories with known geometry."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pandas as pd

from scenes import REALDATA

SN_DIR = REALDATA / "nuscenes_mini_scenarionet"
AV2_DIR = REALDATA / "argoverse2_motion_forecasting"


def to_ego(xy, origin, heading):
    """Global (..., 2) points -> the frame at ``origin`` with x along ``heading`` (written here, not imported)."""
    c, s = np.cos(heading), np.sin(heading)
    d = np.asarray(xy, np.float64) - np.asarray(origin, np.float64)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# --- ScenarioNet ------------------------------------------------------------------------

def sn_ego_x(t, v0=6.0, acc=0.5):
    """Ego x [m] at time t [s]: constant acceleration along +x, y = 0, heading 0."""
    return 10.0 + v0 * t + 0.5 * acc * t**2


def _track(kind, pos, heading, valid, size, velocity=None):
    n = len(pos)
    state = {
        "position": np.concatenate([pos, np.zeros((n, 1))], 1),
        "heading": np.asarray(heading, np.float64) * np.ones(n),
        "valid": valid.astype(np.float64),
        "length": np.full((n, 1), size[0]),
        "width": np.full((n, 1), size[1]),
        "height": np.full((n, 1), 1.5),
    }
    if velocity is not None:
        state["velocity"] = velocity
    return {"type": kind, "state": state, "metadata": {"type": kind, "track_length": n}}


def sn_scenario(rate_hz: float = 10.0, duration_s: float = 12.0, dataset: str = "nuscenes", sid: str = "synth-0",
                light: str | None = "LANE_STATE_STOP") -> dict:
    """Ego accelerating along +x on lane ``ego_lane``; agents of every kind; a light on the ego lane."""
    n = int(round(duration_s * rate_hz)) + 1
    ts = np.arange(n) / rate_hz
    ego_pos = np.stack([sn_ego_x(ts), np.zeros(n)], 1)
    ego_vel = np.stack([6.0 + 0.5 * ts, np.zeros(n)], 1)
    ones = np.ones(n, bool)
    late = ts >= 1.0  # appears after 1 s
    tracks = {
        "ego": _track("VEHICLE", ego_pos, 0.0, ones, (4.0, 1.8), ego_vel),
        "car": _track("VEHICLE", np.stack([30.0 + 5.0 * ts, np.full(n, 3.5)], 1), 0.0, ones, (4.6, 1.9),
                      np.tile([5.0, 0.0], (n, 1))),
        "ped": _track("PEDESTRIAN", np.stack([25.0 + 0 * ts, -6.0 + 1.0 * ts], 1), np.pi / 2, late, (0.6, 0.7),
                      np.tile([0.0, 1.0], (n, 1))),
        "bike": _track("CYCLIST", np.stack([5.0 + 4.0 * ts, np.full(n, 5.0)], 1), 0.0, ones, (1.7, 0.6)),
        "cone": _track("TRAFFIC_CONE", np.tile([20.0, -2.0], (n, 1)), 0.0, ones, (0.5, 0.5)),
        "far": _track("VEHICLE", np.tile([500.0, 500.0], (n, 1)), 0.0, ones, (4.0, 2.0)),
    }
    x = np.linspace(-50.0, 250.0, 61)
    map_features = {
        "ego_lane": {"type": "LANE_SURFACE_STREET", "polyline": np.stack([x, 0 * x, 0 * x], 1)},
        "left_lane": {"type": "LANE_SURFACE_STREET", "polyline": np.stack([x, 0 * x + 3.5], 1)},
        "oncoming": {"type": "LANE_SURFACE_STREET", "polyline": np.stack([x[::-1], 0 * x - 3.5], 1)},
        "bike_lane": {"type": "LANE_BIKE_LANE", "polyline": np.stack([x, 0 * x + 6.0], 1)},
        "line": {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": np.stack([x, 0 * x + 1.75], 1)},
        "cw": {"type": "CROSSWALK", "polygon": np.array([[40.0, -6.0], [44.0, -6.0], [44.0, 6.0], [40.0, 6.0]])},
    }
    dms = {}
    if light is not None:
        dms["tl0"] = {"type": "TRAFFIC_LIGHT", "lane": "ego_lane", "state": {"object_state": [light] * n},
                      "stop_point": np.array([60.0, 0.0, 0.0])}
    return {
        "id": sid, "version": "test", "length": n,
        "metadata": {"ts": ts, "sdc_id": "ego", "map": "test-city", "dataset": dataset, "scenario_id": sid,
                     "sample_rate": 1.0 / rate_hz},
        "tracks": tracks, "dynamic_map_states": dms, "map_features": map_features,
    }


def write_pickle(path: Path, obj, protocol: int = 4) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        pickle.dump(obj, fh, protocol=protocol)
    return path


# --- Argoverse 2 ------------------------------------------------------------------------

AV2_STEPS = 110
AV2_TYPES = ["vehicle", "bus", "pedestrian", "cyclist", "motorcyclist", "static", "background",
             "construction", "riderless_bicycle", "unknown"]


def av2_ego_xy(step):
    """AV (x, y) at a timestep: along the heading 0.5 rad from (100, 200), 5 m/s + 0.2 m/s^2."""
    t = np.asarray(step) * 0.1
    s = 5.0 * t + 0.1 * t**2
    return np.stack([100.0 + s * np.cos(0.5), 200.0 + s * np.sin(0.5)], -1)


def av2_frames(sid: str = "synth-av2") -> pd.DataFrame:
    rows = []
    steps = np.arange(AV2_STEPS)
    exy = av2_ego_xy(steps)
    for k in steps:
        v = 5.0 + 0.2 * k * 0.1
        rows.append(("AV", "vehicle", k, *exy[k], 0.5, v * np.cos(0.5), v * np.sin(0.5)))
    for j, kind in enumerate(AV2_TYPES):  # one track per type, 5 m apart, from step 3 on
        for k in steps[3:]:
            rows.append((f"t{j}", kind, k, 110.0 + 5 * j, 190.0 + 0.3 * k, 1.2, 0.1, 3.0))
    df = pd.DataFrame(rows, columns=["track_id", "object_type", "timestep", "position_x", "position_y", "heading",
                                     "velocity_x", "velocity_y"])
    df["observed"] = df["timestep"] < 50
    df["object_category"] = 0
    df["scenario_id"] = sid
    df["focal_track_id"] = "t0"
    df["city"] = "testville"
    df["num_timestamps"] = AV2_STEPS
    return df


def _pts(xy):
    return [{"x": float(x), "y": float(y), "z": 0.0} for x, y in xy]


def av2_map() -> dict:
    """A chain of three lanes along the AV's path (1 -> 2 -> 3), a parallel lane, a bike lane, a crossing."""
    h = 0.5
    fwd, left = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
    o = np.array([100.0, 200.0])

    def line(s0, s1, off=0.0, n=12):
        s = np.linspace(s0, s1, n)
        return o + s[:, None] * fwd + off * left

    lanes = {
        "1": ("VEHICLE", line(-30, 20), [2], 4),
        "2": ("VEHICLE", line(20, 45), [3], None),
        "3": ("VEHICLE", line(45, 120), [], None),
        "4": ("VEHICLE", line(-30, 120, 3.5), [], None),
        "5": ("BIKE", line(-30, 120, -2.5), [], None),
    }
    segs = {
        k: {"id": int(k), "lane_type": t, "centerline": _pts(c), "successors": succ, "predecessors": [],
            "left_neighbor_id": nb, "right_neighbor_id": None, "is_intersection": False,
            "left_lane_boundary": _pts(c), "right_lane_boundary": _pts(c),
            "left_lane_mark_type": "NONE", "right_lane_mark_type": "NONE"}
        for k, (t, c, succ, nb) in lanes.items()
    }
    e1 = [o + 30 * fwd - 6 * left, o + 30 * fwd + 6 * left]
    e2 = [o + 34 * fwd - 6 * left, o + 34 * fwd + 6 * left]
    return {"lane_segments": segs, "pedestrian_crossings": {"77": {"id": 77, "edge1": _pts(e1), "edge2": _pts(e2)}},
            "drivable_areas": {}}


def write_av2_dir(root: Path, sid: str = "synth-av2", df: pd.DataFrame | None = None, amap: dict | None = None) -> Path:
    d = root / sid
    d.mkdir(parents=True, exist_ok=True)
    (av2_frames(sid) if df is None else df).to_parquet(d / f"scenario_{sid}.parquet", index=False)
    (d / f"log_map_archive_{sid}.json").write_text(json.dumps(av2_map() if amap is None else amap))
    return d
