"""One feature builder for every source: a scenario in a global frame -> the ego-frame contract.

The simulator and every reader (ScenarioNet, Argoverse 2, nuPlan) produce a ``WorldScene``
(global metric coordinates, float64, 10 Hz) and call ``extract_features`` on it, so the
feature rules of ``reference/gameformer.md`` section 1 live in one place and training and
evaluation data cannot drift apart. All geometry is done in float64; only the final
ego-frame arrays are cast to float32 (the release's float32-UTM quantisation is avoided).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gradcurriculum.scenario.contract import (
    CROSSWALK_POINTS,
    DT_S,
    LANE_POINTS,
    MAP_RADIUS_M,
    NUM_CROSSWALKS,
    NUM_FUTURE,
    NUM_LANES,
    NUM_NEIGHBORS,
    NUM_PAST,
    NUM_ROUTE_LANES,
    ROUTE_LANE_POINTS,
    UNKNOWN,
    empty_sample,
)


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap angles [rad] to [-pi, pi) (numpy arrays or torch tensors)."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


MAX_YAW_RATE_RPS = 1.0  # [rad/s] clip of the measured yaw rate
YAW_RATE_WINDOW = 5  # past frames the present yaw rate is averaged over (0.5 s)


MAX_ACCEL_MPS2 = 5.0  # [m/s^2] clip of a measured acceleration (noisy on recorded data)
ACCEL_WINDOW = 5  # past frames an agent's present acceleration is measured over (0.5 s)


def along_track_acceleration(velocity, velocity_before):
    """(...,) [m/s^2] the change of velocity (..., 2) [m/s] over the last ``ACCEL_WINDOW`` frames, projected
    on the present direction of motion, clipped to +-``MAX_ACCEL_MPS2``; numpy arrays or torch tensors.
    A mean over 0.5 s, steadier than one frame's acceleration (0 for an agent standing still)."""
    speed = ((velocity**2).sum(-1)) ** 0.5  # (...,)
    direction = velocity / speed.clip(min=1e-6)[..., None]  # (..., 2) unit, or 0 when standing
    accel = ((velocity - velocity_before) * direction).sum(-1) / (ACCEL_WINDOW * DT_S)
    return accel.clip(-MAX_ACCEL_MPS2, MAX_ACCEL_MPS2)


def constant_acceleration_path(position, velocity, velocity_before, times, hold_s: float | None = None):
    """(..., T, 2) [m] an agent moving on along its present velocity's direction at its present
    along-track acceleration, stopping at 0 m/s (no reversing); numpy arrays or torch tensors.

    position, velocity (..., 2) [m], [m/s] now; velocity_before (..., 2) [m/s] ``ACCEL_WINDOW`` frames
    earlier; times (T,) [s] after the present. The acceleration is ``along_track_acceleration``. An
    agent standing still stays (its direction is unknown). ``hold_s``: the acceleration lasts at most
    this long [s], and the agent then keeps the speed it reached (None: for the whole horizon).
    """
    speed = ((velocity**2).sum(-1)) ** 0.5  # (...,)
    direction = velocity / speed.clip(min=1e-6)[..., None]  # (..., 2) unit, or 0 when standing
    accel = along_track_acceleration(velocity, velocity_before)  # (...,)
    stop_s = speed / (-accel).clip(min=1e-9)  # (...,) when a braking agent halts; huge when accelerating
    if hold_s is None:
        moving_s = times.clip(max=stop_s[..., None])  # (..., T) time spent moving by each step
        dist = speed[..., None] * moving_s + 0.5 * accel[..., None] * moving_s**2  # (..., T) [m] along the path
    else:
        accel_end_s = stop_s.clip(max=hold_s)  # (...,) when the acceleration ends (a halt, or hold_s)
        accel_s = times.clip(max=accel_end_s[..., None])  # (..., T) time spent accelerating by each step
        speed_after = speed + accel * accel_end_s  # (...,) [m/s] then held; 0 after a halt (clipped: rounding)
        dist = (speed[..., None] * accel_s + 0.5 * accel[..., None] * accel_s**2
                + speed_after.clip(min=0)[..., None] * (times - accel_s))  # (..., T) [m] along the path
    return position[..., None, :] + direction[..., None, :] * dist[..., None]


def ego_present_state(ego_past):
    """(B, 6) x, y [m], heading [rad], speed (the body-frame vx) [m/s], along-track acceleration over
    the last 0.5 s [m/s^2] and yaw rate [rad/s], from ego_past (B, Tp, 7) (torch): what the planning
    head rolls out from and its anchors start at."""
    import torch

    now = ego_past[:, -1]  # (B, 7)
    accel = along_track_acceleration(now[:, 3:5], ego_past[:, -1 - ACCEL_WINDOW, 3:5])  # (B,)
    return torch.cat([now[:, :4], accel[:, None], present_yaw_rate(ego_past[..., 2])[:, None]], dim=-1)


def present_yaw_rate(headings):
    """(...,) [rad/s] mean yaw rate over the last ``YAW_RATE_WINDOW`` frames of headings (..., Tp) [rad],
    clipped to +-``MAX_YAW_RATE_RPS``; numpy arrays or torch tensors."""
    rate = wrap_angle(headings[..., -1] - headings[..., -1 - YAW_RATE_WINDOW]) / (YAW_RATE_WINDOW * DT_S)
    return rate.clip(-MAX_YAW_RATE_RPS, MAX_YAW_RATE_RPS)


@dataclass
class WorldScene:
    """One scenario in a global frame: T = NUM_PAST + NUM_FUTURE = 101 steps at 10 Hz.

    Step ``NUM_PAST - 1`` (= 20) is the present. Positions [m], headings [rad],
    velocities [m/s] and accelerations [m/s^2] in the global frame, all float64.
    Map elements are lists of variable-length polylines (P_i, 2) in the same frame.
    """

    ego_pose: np.ndarray  # (T, 3) rear-axle x, y, heading
    ego_velocity: np.ndarray  # (T, 2) global vx, vy
    ego_acceleration: np.ndarray  # (T, 2) global ax, ay
    agent_pose: np.ndarray  # (N, T, 3) x, y, heading (any value where not valid)
    agent_velocity: np.ndarray  # (N, T, 2) global vx, vy
    agent_size: np.ndarray  # (N, 2) length, width [m]
    agent_type: np.ndarray  # (N,) int: contract.VEHICLE / PEDESTRIAN / BICYCLE (others dropped)
    agent_valid: np.ndarray  # (N, T) bool: observed at that step
    lanes: list[np.ndarray] = field(default_factory=list)  # lane + connector centrelines
    lane_lights: np.ndarray | None = None  # (L,) int light state per lane at the present; None = unknown
    crosswalks: list[np.ndarray] = field(default_factory=list)  # polygon exteriors
    route_lanes: list[np.ndarray] = field(default_factory=list)  # centrelines of route lanes

    @property
    def present(self) -> int:
        return NUM_PAST - 1


class EgoFrame:
    """Rigid transform from the global frame into the ego frame of one pose (float64)."""

    def __init__(self, x: float, y: float, heading: float):
        self.origin = np.array([x, y], dtype=np.float64)
        self.heading = float(heading)
        c, s = np.cos(heading), np.sin(heading)
        self.rot = np.array([[c, s], [-s, c]])  # global -> local rotation (row vectors: p @ rot.T)

    def points(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) global positions -> (..., 2) ego-frame positions."""
        return (np.asarray(xy, np.float64) - self.origin) @ self.rot.T

    def vectors(self, v: np.ndarray) -> np.ndarray:
        """(..., 2) global vectors (velocities) -> ego-frame vectors (rotation only)."""
        return np.asarray(v, np.float64) @ self.rot.T

    def headings(self, h: np.ndarray) -> np.ndarray:
        return wrap_angle(np.asarray(h, np.float64) - self.heading)


def rotate_into_body(v: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """(T, 2) global vectors -> each frame's own body frame given (T,) headings."""
    c, s = np.cos(heading), np.sin(heading)
    return np.stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1]], axis=-1)


def polyline_headings(xy: np.ndarray) -> np.ndarray:
    """(..., P, 2) -> (..., P) direction to the next point, wrapped; last value repeated."""
    d = np.diff(xy, axis=-2)
    h = wrap_angle(np.arctan2(d[..., 1], d[..., 0]))
    return np.concatenate([h, h[..., -1:]], axis=-1)


def select_and_resample(
    polylines: list[np.ndarray], frame: EgoFrame, max_count: int, num_points: int, radius_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest ``max_count`` whole polylines within ``radius_m``, resampled over the point index.

    Returns (kept, P, 2) ego-frame points and the (kept,) indices into ``polylines``,
    nearest first. Resampling interpolates linearly over the point index (not arc
    length) with end points preserved, as the release does.
    """
    if not polylines:
        return np.zeros((0, num_points, 2)), np.zeros(0, dtype=np.int64)
    lengths = np.array([len(p) for p in polylines])
    flat = frame.points(np.concatenate(polylines, axis=0))  # (sum P_i, 2)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    dist = np.minimum.reduceat(np.hypot(flat[:, 0], flat[:, 1]), starts)  # (L,) min point distance
    order = np.argsort(dist, kind="stable")
    order = order[dist[order] <= radius_m][:max_count]
    # Fractional source index of each target point: (kept, num_points).
    src = np.linspace(0.0, 1.0, num_points)[None, :] * (lengths[order, None] - 1)
    i0 = np.floor(src).astype(np.int64)
    i1 = np.minimum(i0 + 1, lengths[order, None] - 1)
    frac = (src - i0)[..., None]
    base = starts[order, None]
    out = flat[base + i0] * (1.0 - frac) + flat[base + i1] * frac  # (kept, num_points, 2)
    return out, order


def _polyline_block(points: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """(k, P, 2) -> (count, P, 3) x, y, heading padded with zeros, and the (count, P) mask."""
    k, p = points.shape[:2]
    block = np.zeros((count, p, 3))
    valid = np.zeros((count, p), dtype=bool)
    if k:
        block[:k, :, :2] = points
        block[:k, :, 2] = polyline_headings(points)
        valid[:k] = True
    return block, valid


def fill_unobserved(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(N, T, C) per-agent states: copy each unobserved step from its nearest observed step."""
    n, t = valid.shape
    idx = np.arange(t)
    out = values.copy()
    for i in np.flatnonzero(valid.any(1) & ~valid.all(1)):  # only agents with gaps
        obs = idx[valid[i]]
        nearest = obs[np.abs(idx[:, None] - obs[None, :]).argmin(1)]
        out[i] = values[i, nearest]
    return out


def extract_features(scene: WorldScene, radius_m: float = MAP_RADIUS_M) -> dict[str, np.ndarray]:
    """The contract's fields of one scenario (float32 arrays and bool masks)."""
    p = scene.present
    sample = empty_sample()
    ex, ey, eh = scene.ego_pose[p]
    frame = EgoFrame(ex, ey, eh)

    # Ego: pose in the present frame, velocity/acceleration in each frame's body frame.
    past = slice(p - NUM_PAST + 1, p + 1)
    future = slice(p + 1, p + 1 + NUM_FUTURE)
    ego_h = scene.ego_pose[past, 2]
    ego_past = np.zeros((NUM_PAST, 7))
    ego_past[:, :2] = frame.points(scene.ego_pose[past, :2])
    ego_past[:, 2] = frame.headings(ego_h)
    ego_past[:, 3:5] = rotate_into_body(scene.ego_velocity[past], ego_h)
    ego_past[:, 5:7] = rotate_into_body(scene.ego_acceleration[past], ego_h)
    sample["ego_past"] = ego_past.astype(np.float32)
    ego_future = np.concatenate(
        [frame.points(scene.ego_pose[future, :2]), frame.headings(scene.ego_pose[future, 2])[:, None]], axis=-1
    )
    sample["ego_future"] = ego_future.astype(np.float32)

    # Neighbours: present now, of a kept type, nearest first.
    present_now = scene.agent_valid[:, p] & (scene.agent_type >= 0) & (scene.agent_type <= 2)
    cand = np.flatnonzero(present_now)
    if cand.size:
        d = np.hypot(scene.agent_pose[cand, p, 0] - ex, scene.agent_pose[cand, p, 1] - ey)
        keep = cand[np.argsort(d, kind="stable")[:NUM_NEIGHBORS]]
        k = keep.size
        valid_past = scene.agent_valid[keep, past]  # (k, Tp)
        states = np.concatenate(
            [scene.agent_pose[keep, past], scene.agent_velocity[keep, past]], axis=-1
        )  # (k, Tp, 5) global x, y, heading, vx, vy
        states = fill_unobserved(states, valid_past)
        # Yaw rate from consecutive headings (backward difference, first step forward).
        dh = wrap_angle(np.diff(states[:, :, 2], axis=1)) / DT_S  # (k, Tp-1)
        yaw_rate = np.concatenate([dh[:, :1], dh], axis=1)
        nb = np.zeros((k, NUM_PAST, 11))
        nb[:, :, :2] = frame.points(states[:, :, :2])
        nb[:, :, 2] = frame.headings(states[:, :, 2])
        nb[:, :, 3:5] = frame.vectors(states[:, :, 3:5])
        nb[:, :, 5] = yaw_rate
        nb[:, :, 6:8] = scene.agent_size[keep, None, :]
        nb[np.arange(k), :, 8 + scene.agent_type[keep]] = 1.0
        sample["neighbors_past"][:k] = nb
        sample["neighbors_valid"][:k] = True
        sample["neighbors_past_valid"][:k] = valid_past

        fut_valid = scene.agent_valid[keep, future]  # (k, Tf)
        fut = np.zeros((k, NUM_FUTURE, 3))
        fut[:, :, :2] = frame.points(scene.agent_pose[keep, future, :2])
        fut[:, :, 2] = frame.headings(scene.agent_pose[keep, future, 2])
        fut[~fut_valid] = 0.0
        sample["neighbors_future"][:k] = fut
        sample["neighbors_future_valid"][:k] = fut_valid

    # Map: nearest whole elements within the radius, resampled to fixed point counts.
    pts, order = select_and_resample(scene.lanes, frame, NUM_LANES, LANE_POINTS, radius_m)
    block, valid = _polyline_block(pts, NUM_LANES)
    lanes = np.zeros((NUM_LANES, LANE_POINTS, 7))
    lanes[:, :, :3] = block
    lights = np.full(len(order), UNKNOWN) if scene.lane_lights is None else scene.lane_lights[order]
    lanes[np.arange(len(order)), :, 3 + lights] = 1.0
    sample["lanes"], sample["lanes_valid"] = lanes.astype(np.float32), valid

    pts, _ = select_and_resample(scene.crosswalks, frame, NUM_CROSSWALKS, CROSSWALK_POINTS, radius_m)
    block, valid = _polyline_block(pts, NUM_CROSSWALKS)
    sample["crosswalks"], sample["crosswalks_valid"] = block.astype(np.float32), valid

    pts, _ = select_and_resample(scene.route_lanes, frame, NUM_ROUTE_LANES, ROUTE_LANE_POINTS, radius_m)
    block, valid = _polyline_block(pts, NUM_ROUTE_LANES)
    sample["route_lanes"], sample["route_lanes_valid"] = block.astype(np.float32), valid
    return sample
