"""The ego's motion model and the tracker that turns a planned trajectory into controls.

**Motion model**: a kinematic bicycle about the rear axle (nuPlan's ego model), integrated
with ``SUBSTEPS`` explicit steps per 0.1 s control period:

    x' = v cos(psi),  y' = v sin(psi),  psi' = v tan(delta) / WHEELBASE,  v' = a

with actuator limits: acceleration ``a`` in [-A_BRAKE, A_ACCEL] [m/s^2], speed >= 0 (no
reversing), steering angle |delta| <= MAX_STEER [rad] and steering rate
|delta'| <= MAX_STEER_RATE [rad/s] (the wheel moves towards its command at most that fast).

**Tracker** (once per 0.1 s, on the planned path p_1 .. p_80 extended 5 m backwards from
p_1 along its heading, so a plan that does not start at the ego still has a path to
project on):

- lateral: an LQR on the path-error dynamics in arc length s, d e_y/ds = e_psi,
  d e_psi/ds = kappa - kappa_ref, with cost int (e_y^2 / L_Y^2 + e_psi^2 / L_PSI^2 + u^2) ds.
  For this double integrator the Riccati solution is closed form:
  u = -k1 e_y - k2 e_psi, k1 = 1 / L_Y^2, k2 = sqrt(1 / L_PSI^2 + 2 sqrt(k1)); the command
  is delta = atan(WHEELBASE (kappa_ref + u)), kappa_ref the plan's mean curvature over a
  preview of max(2 m, 0.5 s x v).
- longitudinal: reach the plan's arc position at T_LON ahead with constant acceleration,
  a = 2 (ds_plan(T_LON) - v T_LON) / T_LON^2 (a proportional speed loop with gain 2 / T_LON
  plus position feedback, so a lag behind the plan is made up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gradcurriculum.scenario.contract import DT_S
from gradcurriculum.scenario.features import wrap_angle

WHEELBASE = 3.089  # [m] nuPlan's ego (Chrysler Pacifica)
A_ACCEL, A_BRAKE = 4.0, 8.0  # [m/s^2] actuator limits
MAX_STEER, MAX_STEER_RATE = 0.7, 1.0  # [rad], [rad/s]
SUBSTEPS = 5  # integration steps per control period
DT = DT_S  # [s] control period: one recorded frame
T_LON = 1.0  # [s] longitudinal look-ahead
L_Y, L_PSI = 5.0, 1.0  # LQR weights: lateral error [m] and heading error [rad] scales
K1 = 1.0 / L_Y ** 2
K2 = float(np.sqrt(1.0 / L_PSI ** 2 + 2.0 * np.sqrt(K1)))
KAPPA_MAX = 0.3  # [1/m] reference curvature is clipped to this
BACK_EXT_M = 5.0  # [m] the planned path is extended backwards from its first point


@dataclass
class EgoState:
    """B egos: rear-axle pose (x, y [m], yaw [rad]), speed [m/s], acceleration [m/s^2], steering [rad]."""

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    v: np.ndarray
    a: np.ndarray
    delta: np.ndarray

    @property
    def curvature(self) -> np.ndarray:
        return np.tan(self.delta) / WHEELBASE

    def copy(self) -> EgoState:
        return EgoState(*(np.array(getattr(self, f)) for f in ("x", "y", "yaw", "v", "a", "delta")))


def _path(plans: np.ndarray):
    """(B, 80, 3) plans -> the extended path (B, P, 3) and its arc length (B, P); index 1 is p_1."""
    p1 = plans[:, :1]
    back = p1.copy()
    back[..., 0] -= BACK_EXT_M * np.cos(p1[..., 2])
    back[..., 1] -= BACK_EXT_M * np.sin(p1[..., 2])
    path = np.concatenate([back, plans], axis=1)  # (B, 81, 3)
    seg = np.hypot(*np.diff(path[..., :2], axis=1).transpose(2, 0, 1))  # (B, 80)
    arc = np.concatenate([np.zeros((len(plans), 1)), np.cumsum(seg, axis=1)], axis=1)
    return path, arc


def _project(path, arc, x, y):
    """Nearest point on each path polyline: arc position, signed lateral error, segment index."""
    a, b = path[:, :-1, :2], path[:, 1:, :2]  # (B, S, 2)
    d = b - a
    len2 = np.maximum((d ** 2).sum(-1), 1e-12)
    rel = np.stack([x, y], -1)[:, None, :] - a
    u = np.clip((rel * d).sum(-1) / len2, 0.0, 1.0)  # (B, S)
    foot = a + u[..., None] * d
    dist2 = ((np.stack([x, y], -1)[:, None, :] - foot) ** 2).sum(-1)
    k = dist2.argmin(1)  # (B,)
    i = np.arange(len(x))
    seg_len = np.sqrt(len2[i, k])
    s = arc[i, k] + u[i, k] * np.where(len2[i, k] > 1e-12, seg_len, 0.0)
    cross = d[i, k, 0] * rel[i, k, 1] - d[i, k, 1] * rel[i, k, 0]
    # Distance to the foot of the (clipped) projection, signed by the side (left positive).
    e_y = np.sign(cross) * np.sqrt(dist2[i, k])
    return s, e_y, k


def _interp_rows(xp: np.ndarray, fp: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Row-wise np.interp: xp, fp (B, P) increasing xp, x (B,)."""
    k = np.clip((xp < x[:, None]).sum(1), 1, xp.shape[1] - 1)
    i = np.arange(len(x))
    x0, x1 = xp[i, k - 1], xp[i, k]
    w = np.clip((x - x0) / np.maximum(x1 - x0, 1e-9), 0.0, 1.0)
    return fp[i, k - 1] * (1 - w) + fp[i, k] * w


def track(state: EgoState, plans: np.ndarray, age_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Acceleration and steering commands (B,) tracking ``plans`` (B, 80, 3) made ``age_s`` ago.

    Plans are in the same frame as the state (the plan's point k is meant for time
    plan time + 0.1 k).
    """
    path, arc = _path(plans)
    s, e_y, _ = _project(path, arc, state.x, state.y)
    # Path heading at the projection (unwrapped along the path so interpolation is safe).
    yaw_path = np.unwrap(path[..., 2], axis=1)
    h_here = _interp_rows(arc, yaw_path, s)
    e_psi = wrap_angle(state.yaw - h_here)
    preview = np.maximum(2.0, 0.5 * state.v)
    s_end = np.minimum(s + preview, arc[:, -1])
    h_ahead = _interp_rows(arc, yaw_path, s_end)
    span = s_end - s
    kappa_ref = np.where(span > 0.5, (h_ahead - h_here) / np.maximum(span, 0.5), 0.0)
    kappa_ref = np.clip(kappa_ref, -KAPPA_MAX, KAPPA_MAX)
    kappa_cmd = kappa_ref - K1 * e_y - K2 * e_psi
    delta_cmd = np.clip(np.arctan(WHEELBASE * kappa_cmd), -MAX_STEER, MAX_STEER)
    # Longitudinal: arc position the plan wants at age + T_LON (plan times 0.1 .. 8.0 s at path rows 1 ..).
    times = DT * np.arange(1, plans.shape[1] + 1)
    tau = np.minimum(age_s + T_LON, times[-1])
    s_goal = _interp_rows(np.broadcast_to(times, arc[:, 1:].shape), arc[:, 1:], tau)
    horizon = tau - age_s
    a_cmd = 2.0 * (s_goal - s - state.v * horizon) / np.maximum(horizon, DT) ** 2
    return np.clip(a_cmd, -A_BRAKE, A_ACCEL), delta_cmd


def step(state: EgoState, a_cmd: np.ndarray, delta_cmd: np.ndarray, dt: float = DT) -> EgoState:
    """Advance the bicycle by ``dt`` under the commands (actuator limits applied)."""
    x, y, yaw, v, delta = (np.array(a, dtype=np.float64) for a in (state.x, state.y, state.yaw, state.v, state.delta))
    a = np.clip(a_cmd, -A_BRAKE, A_ACCEL)
    h = dt / SUBSTEPS
    a_eff = np.zeros_like(v)
    for _ in range(SUBSTEPS):
        delta = delta + np.clip(delta_cmd - delta, -MAX_STEER_RATE * h, MAX_STEER_RATE * h)
        v1 = np.maximum(v + a * h, 0.0)
        v_mid = 0.5 * (v + v1)
        yaw_mid = yaw + 0.5 * v_mid * np.tan(delta) / WHEELBASE * h
        x = x + v_mid * np.cos(yaw_mid) * h
        y = y + v_mid * np.sin(yaw_mid) * h
        yaw = yaw + v_mid * np.tan(delta) / WHEELBASE * h
        a_eff += (v1 - v) / dt
        v = v1
    return EgoState(x, y, wrap_angle(yaw), v, a_eff, delta)
