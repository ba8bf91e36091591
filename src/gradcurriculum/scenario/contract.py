"""The data contract: every per-scenario field, its shape, dtype and channels.

One scenario is what one GameFormer-Planner ``.npz`` file holds (see
``shared/reference/gameformer.md`` section 1), plus explicit boolean validity masks
that the ``.npz`` format only implies through zeros. Everything is in the ego frame of
the present step: origin at the ego rear axle, x forward, y left, headings relative to
the present ego heading [rad], positions [m], time step 0.1 s.

This module is the single source of truth for the shapes: the store, the readers, the
simulator and the planner all import them from here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DT_S = 0.1  # [s] sample period of every trajectory (10 Hz)
NUM_PAST = 21  # 20 past frames + the present, oldest first
NUM_FUTURE = 80  # 8 s of future, present excluded
NUM_NEIGHBORS = 20  # nearest agents kept, by distance at the present frame
NUM_PREDICTED = 10  # the planner predicts the first 10 (nearest) neighbours
NUM_LANES, LANE_POINTS = 40, 50
NUM_CROSSWALKS, CROSSWALK_POINTS = 5, 30
NUM_ROUTE_LANES, ROUTE_LANE_POINTS = 10, 50
MAP_RADIUS_M = 60.0  # [m] map elements within this distance of the ego are candidates
# nuPlan's ego (Chrysler Pacifica): length, width [m] and rear axle -> box centre [m]; the closed loop's ego box
# where a rollout does not carry its own car's size.
EGO_LENGTH, EGO_WIDTH, EGO_REAR_TO_CENTER = 5.176, 2.297, 1.461
EGO_FRONT = EGO_REAR_TO_CENTER + EGO_LENGTH / 2  # [m] rear axle -> front bumper

EGO_PAST_CHANNELS = ("x", "y", "heading", "vx", "vy", "ax", "ay")
NEIGHBOR_PAST_CHANNELS = (
    "x", "y", "heading", "vx", "vy", "yaw_rate", "length", "width",
    "is_vehicle", "is_pedestrian", "is_bicycle",
)
FUTURE_CHANNELS = ("x", "y", "heading")
LANE_CHANNELS = ("x", "y", "heading", "light_green", "light_yellow", "light_red", "light_unknown")
POLYLINE_CHANNELS = ("x", "y", "heading")

# Agent types, in the order of the neighbour one-hot.
AGENT_TYPES = ("vehicle", "pedestrian", "bicycle")
VEHICLE, PEDESTRIAN, BICYCLE = 0, 1, 2

# Traffic-light states, in the order of the lane one-hot. The release never sets yellow.
LIGHT_STATES = ("green", "yellow", "red", "unknown")
GREEN, YELLOW, RED, UNKNOWN = 0, 1, 2, 3


@dataclass(frozen=True)
class FieldSpec:
    name: str
    shape: tuple[int, ...]  # per scenario, without the leading scenario axis
    dtype: np.dtype
    channels: tuple[str, ...] | None = None
    npz_key: str | None = None  # name in a GameFormer-Planner .npz; None for our masks
    doc: str = ""


def _f(name, shape, channels=None, npz_key=None, doc=""):
    return FieldSpec(name, shape, np.dtype(np.float32), channels, npz_key, doc)


def _b(name, shape, doc=""):
    return FieldSpec(name, shape, np.dtype(np.bool_), None, None, doc)


FIELDS: tuple[FieldSpec, ...] = (
    _f("ego_past", (NUM_PAST, 7), EGO_PAST_CHANNELS, "ego_agent_past",
       "pose in the present ego frame; velocity and acceleration in each frame's own body frame"),
    _f("ego_future", (NUM_FUTURE, 3), FUTURE_CHANNELS, "ego_agent_future",
       "ego rear-axle pose at t = 0.1 ... 8.0 s; always valid"),
    _f("neighbors_past", (NUM_NEIGHBORS, NUM_PAST, 11), NEIGHBOR_PAST_CHANNELS, "neighbor_agents_past",
       "nearest agents first; frames before the first observation copy the nearest observed state"),
    _f("neighbors_future", (NUM_NEIGHBORS, NUM_FUTURE, 3), FUTURE_CHANNELS, "neighbor_agents_future",
       "same agents and order as neighbors_past; 0 where not observed"),
    _f("lanes", (NUM_LANES, LANE_POINTS, 7), LANE_CHANNELS, "lanes",
       "lane and lane-connector centrelines with the traffic-light one-hot broadcast along the lane"),
    _f("crosswalks", (NUM_CROSSWALKS, CROSSWALK_POINTS, 3), POLYLINE_CHANNELS, "crosswalks",
       "crosswalk polygon exteriors"),
    _f("route_lanes", (NUM_ROUTE_LANES, ROUTE_LANE_POINTS, 3), POLYLINE_CHANNELS, "route_lanes",
       "centrelines of the lanes of the ego's route"),
    _b("neighbors_valid", (NUM_NEIGHBORS,), "slot holds an agent present at the present frame"),
    _b("neighbors_past_valid", (NUM_NEIGHBORS, NUM_PAST),
       "agent observed at that past frame (all frames of a valid slot when the source cannot tell)"),
    _b("neighbors_future_valid", (NUM_NEIGHBORS, NUM_FUTURE), "agent observed at that future step"),
    _b("lanes_valid", (NUM_LANES, LANE_POINTS), "point belongs to a real lane"),
    _b("crosswalks_valid", (NUM_CROSSWALKS, CROSSWALK_POINTS), "point belongs to a real crosswalk"),
    _b("route_lanes_valid", (NUM_ROUTE_LANES, ROUTE_LANE_POINTS), "point belongs to a real route lane"),
)
FIELD_BY_NAME = {f.name: f for f in FIELDS}
TENSOR_FIELDS = tuple(f.name for f in FIELDS if f.dtype == np.float32)
MASK_FIELDS = tuple(f.name for f in FIELDS if f.dtype == np.bool_)
NPZ_KEYS = {f.npz_key: f.name for f in FIELDS if f.npz_key}

# The manifest: one row per scenario, in store row order.
MANIFEST_COLUMNS = {
    "scenario_id": "string",  # stable, unique; scores are keyed by it
    "source": "string",  # sumo | gameformer_npz | scenarionet | argoverse2 | nuplan
    "map_name": "string",  # map / city / SUMO network
    "scenario_type": "string",  # nuPlan scenario tag (SUMO: the first matching rule of scenario.tags)
    "split": "string",  # train | val | test
    "token": "string",  # the source's own id (16 hex for nuPlan-like data)
    # Scenarios that share recorded time (windows of one log or scene) share a group, so a split
    # by group never puts overlapping windows on both sides (leakage). nuPlan: the log name;
    # ScenarioNet: the source scenario; AV2: the scenario id; SUMO: the simulation;
    # GameFormer .npz: the file (the cache records no log).
    "group": "string",
}
SPLITS = ("train", "val", "test")


def empty_sample() -> dict[str, np.ndarray]:
    """All-padding arrays of one scenario (zeros, masks False)."""
    return {f.name: np.zeros(f.shape, f.dtype) for f in FIELDS}


def validate_sample(sample: dict[str, np.ndarray], where: str = "sample") -> None:
    """Check one scenario against the contract; raise ValueError naming field and expectation."""
    for spec in FIELDS:
        if spec.name not in sample:
            raise ValueError(f"{where}: missing field {spec.name!r} (expected {spec.dtype} {spec.shape})")
        a = sample[spec.name]
        if a.shape != spec.shape or a.dtype != spec.dtype:
            raise ValueError(
                f"{where}: field {spec.name!r} has {a.dtype} {a.shape}, expected {spec.dtype} {spec.shape}"
            )
        if spec.dtype == np.float32 and not np.isfinite(a).all():
            raise ValueError(f"{where}: field {spec.name!r} contains NaN or inf")
