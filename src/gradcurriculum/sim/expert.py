"""The expert ego: a careful IDM driver that tracks its route and whose trajectory is the target.

The ego is agent 0 of the simulation, so it runs through the same vectorised models as
everyone else (``sim/agents.py``) with expert parameters: it follows its route's
centreline by arc length (rear axle on the path, heading = path tangent, as a kinematic
bicycle tracking the path would), keeps a longer headway, stops at red and yellow lights
it can stop for, yields to pedestrians it sees within ``watch_m`` of a crosswalk it is
about to cross and to right-of-way traffic with a larger gap margin, limits its jerk, and
changes lanes only when a scenario asks it to (and the gap is safe).

Its recorded state is the nuPlan ego state: rear-axle pose, global velocity and global
acceleration (longitudinal plus centripetal) per step.
"""

from __future__ import annotations

import numpy as np

from gradcurriculum.scenario.contract import EGO_FRONT, EGO_LENGTH, EGO_REAR_TO_CENTER, EGO_WIDTH, VEHICLE  # noqa: F401
from gradcurriculum.sim.agents import AgentParams


def expert(route: int, s: float, v: float, speed_limit: float, rng: np.random.Generator,
           **overrides) -> AgentParams:
    """The ego's parameters; ``s`` is the rear axle's arc length on ``route`` [m]."""
    p = AgentParams(
        VEHICLE, EGO_LENGTH, EGO_WIDTH,
        front=EGO_FRONT, rear=EGO_LENGTH / 2 - EGO_REAR_TO_CENTER,
        route=route, s=s, v=v, v_des=speed_limit * rng.uniform(0.92, 1.02),
        headway=rng.uniform(1.3, 1.7), gap_min=rng.uniform(2.0, 3.0), a_max=rng.uniform(1.2, 1.8),
        b_comf=rng.uniform(1.8, 2.3), b_max=7.0, jerk_up=3.0, jerk_down=15.0, yield_b=1.5, t_safe=2.0, politeness=0.5,
        mobil=False, lc_b_safe=2.5, lc_dur=rng.uniform(4.0, 5.5), watch_m=5.0,
    )
    for k, val in overrides.items():
        setattr(p, k, val)
    return p


def ego_state(xy: np.ndarray, heading: np.ndarray, path_heading: np.ndarray, speed: np.ndarray,
              accel: np.ndarray, curvature: np.ndarray, d_dot: np.ndarray, d_ddot: np.ndarray):
    """Rear-axle pose (T, 3), global velocity (T, 2) and acceleration (T, 2) of the ego.

    ``xy``/``heading``: rear-axle position and heading [rad]; ``path_heading`` the route's
    tangent there; ``speed``/``accel`` along the route [m/s], [m/s^2]; ``curvature`` of the
    route [1/m]; ``d_dot``/``d_ddot`` the lateral offset rate and acceleration of a lane
    change (0 otherwise).
    """
    c, s = np.cos(path_heading), np.sin(path_heading)
    pose = np.stack([xy[:, 0], xy[:, 1], heading], axis=-1)
    vel = np.stack([speed * c - d_dot * s, speed * s + d_dot * c], axis=-1)
    a_lat = speed * speed * curvature + d_ddot
    acc = np.stack([accel * c - a_lat * s, accel * s + a_lat * c], axis=-1)
    return pose, vel, acc
