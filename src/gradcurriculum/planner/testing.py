"""Random but valid ``ScenarioBatch``es for tests and benchmarks (no dataset needed).

Shapes and masks follow the data contract exactly: padded slots and unobserved future steps
are all zeros with their masks False, frames before a neighbour's first observation copy
its first observed state, and map elements are whole (optionally one partial polyline per
scenario, to exercise the segment-padding rule). The motion is simple (constant-velocity
agents, a gently curving ego), not realistic traffic.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from gradcurriculum.scenario.batch import ScenarioBatch
from gradcurriculum.scenario.contract import (
    CROSSWALK_POINTS,
    DT_S,
    LANE_POINTS,
    NUM_CROSSWALKS,
    NUM_FUTURE,
    NUM_LANES,
    NUM_NEIGHBORS,
    NUM_PAST,
    NUM_ROUTE_LANES,
    ROUTE_LANE_POINTS,
    empty_sample,
    validate_sample,
)
from gradcurriculum.scenario.features import wrap_angle


def _polyline(rng: np.random.Generator, points: int) -> np.ndarray:
    """(points, 3) x, y, heading of a gently curving polyline within ~60 m of the ego."""
    start = rng.uniform(-50, 50, size=2)
    heading0 = rng.uniform(-math.pi, math.pi)
    curvature = rng.uniform(-0.02, 0.02)
    step = rng.uniform(0.5, 1.5)  # [m] between points
    s = np.arange(points) * step
    heading = heading0 + curvature * s
    xy = start + np.cumsum(np.stack([np.cos(heading), np.sin(heading)], -1) * step, axis=0)
    return np.concatenate([xy, wrap_angle(heading)[:, None]], axis=-1)


def random_sample(rng: np.random.Generator, partial_polylines: bool = True) -> dict[str, np.ndarray]:
    """One scenario as the contract's dict of arrays."""
    s = empty_sample()
    # Ego: constant speed with small curvature, past on a straight line, future a unicycle.
    v = rng.uniform(0.0, 15.0)
    t_past = (np.arange(NUM_PAST) - (NUM_PAST - 1)) * DT_S  # (21,) [s], present = 0
    s["ego_past"][:, 0] = v * t_past
    s["ego_past"][:, 1] = rng.normal(0, 0.05, NUM_PAST) * (t_past < 0)
    s["ego_past"][:, 3] = v
    s["ego_past"][:, 5] = rng.normal(0, 0.3)
    kappa = rng.uniform(-0.05, 0.05)
    speed = np.clip(v + np.cumsum(np.full(NUM_FUTURE, rng.uniform(-1, 1)) * DT_S), 0, None)  # (80,)
    yaw = np.cumsum(kappa * speed * DT_S)
    s["ego_future"][:, 0] = np.cumsum(speed * np.cos(yaw) * DT_S)
    s["ego_future"][:, 1] = np.cumsum(speed * np.sin(yaw) * DT_S)
    s["ego_future"][:, 2] = wrap_angle(yaw)

    # Neighbours: the first n slots, constant velocity, some observed late or leaving early.
    n = rng.integers(0, NUM_NEIGHBORS + 1)
    for i in range(n):
        pos = rng.uniform(-40, 40, size=2)
        heading = rng.uniform(-math.pi, math.pi)
        speed_i = rng.uniform(0, 12)
        vel = speed_i * np.array([math.cos(heading), math.sin(heading)])
        past = s["neighbors_past"][i]
        past[:, :2] = pos + vel * t_past[:, None]
        past[:, 2] = heading
        past[:, 3:5] = vel
        past[:, 6:8] = (rng.uniform(3.5, 5.5), rng.uniform(1.6, 2.2))
        past[:, 8 + rng.integers(0, 3)] = 1.0
        first_seen = rng.integers(0, NUM_PAST) if rng.random() < 0.3 else 0
        past[:first_seen] = past[first_seen]  # the contract: copies of the first observed state
        s["neighbors_past_valid"][i, first_seen:] = True
        s["neighbors_valid"][i] = True
        last_seen = rng.integers(1, NUM_FUTURE + 1) if rng.random() < 0.3 else NUM_FUTURE
        t_future = np.arange(1, last_seen + 1) * DT_S
        s["neighbors_future"][i, :last_seen, :2] = pos + vel * t_future[:, None]
        s["neighbors_future"][i, :last_seen, 2] = heading
        s["neighbors_future_valid"][i, :last_seen] = True

    # Map: whole elements first, padding after; optionally one element cut short.
    for field, count, points in (("lanes", NUM_LANES, LANE_POINTS), ("crosswalks", NUM_CROSSWALKS, CROSSWALK_POINTS),
                                 ("route_lanes", NUM_ROUTE_LANES, ROUTE_LANE_POINTS)):
        k = rng.integers(0, count + 1)
        for e in range(k):
            s[field][e, :, :3] = _polyline(rng, points)
            s[f"{field}_valid"][e] = True
        if field == "lanes" and k:
            light = rng.integers(0, 4, size=k)
            s["lanes"][np.arange(k), :, 3 + light] = 1.0  # broadcast along each lane
        if partial_polylines and k:
            cut = rng.integers(1, points)
            s[field][k - 1, cut:] = 0.0
            s[f"{field}_valid"][k - 1, cut:] = False
    return s


def random_batch(batch_size: int, seed: int = 0, partial_polylines: bool = True) -> ScenarioBatch:
    """``batch_size`` random valid scenarios, reproducible from ``seed``."""
    rng = np.random.default_rng(seed)
    samples = [random_sample(rng, partial_polylines) for _ in range(batch_size)]
    for i, sample in enumerate(samples):
        validate_sample(sample, where=f"random scenario {i}")
    arrays = {k: np.stack([smp[k] for smp in samples]) for k in samples[0]}
    return ScenarioBatch.from_numpy(arrays, np.arange(batch_size))


def cast_batch(batch: ScenarioBatch, dtype: torch.dtype) -> ScenarioBatch:
    """The same batch with its float fields in ``dtype`` (masks and index untouched)."""
    return ScenarioBatch(**{k: v.to(dtype) if v.is_floating_point() else v for k, v in batch.items()})
