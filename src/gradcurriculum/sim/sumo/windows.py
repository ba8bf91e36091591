"""Cut nuPlan-like windows out of a SUMO ``Recording``: one car as ego, 2 s past + 8 s future.

    for agent, present in window_candidates(rec, every=10):
        scene = window_scene(rec, road, agent, present)   # a WorldScene for extract_features

A window is (ego agent, present frame). The ego is any car (vType ``passenger*``; not trucks,
buses or bicycles, since the contract's ego is a car) that exists for all 101 frames
[present - 20, present + 80] and is on a lane at the present. Presents are multiples of
``every`` frames, the frames whose traffic-light states the simulation polled.

The scene is the global frame the feature builder expects:
- ego pose at the rear axle: SUMO's box centre moved back by ``REAR_AXLE_FRACTION`` of the
  car's length (nuPlan's ego: 1.461 m on 5.176 m);
- velocities = speed along the heading; the ego's acceleration is the central difference of
  its velocity (SUMO moves vehicles along their lane, so there is no side slip);
- agents: every other vehicle, cyclist and pedestrian present within ``AGENT_RADIUS_M`` at the
  present (the builder keeps the 20 nearest); their validity is the recording's;
- map: lanes and lane connectors within ``MAP_RADIUS_M`` (the builder's radius; prefiltered
  here because a city has thousands), each with its light state at the present; crosswalks
  from the network's crossings; route lanes from the ego's route, from its current edge on.
"""

from __future__ import annotations

import numpy as np

from gradcurriculum.scenario.contract import EGO_LENGTH, EGO_REAR_TO_CENTER, MAP_RADIUS_M, NUM_FUTURE, NUM_PAST, UNKNOWN
from gradcurriculum.scenario.features import WorldScene
from gradcurriculum.sim.sumo.simulate import STEP_S, Recording

REAR_AXLE_FRACTION = EGO_REAR_TO_CENTER / EGO_LENGTH  # box centre -> rear axle, as a share of the length
AGENT_RADIUS_M = 80.0  # [m] agents farther than this at the present cannot be among the 20 nearest that matter
ROUTE_EDGES_AHEAD = 4  # route edges kept from the ego's current edge on (a few hundred metres in a city)
WINDOW = NUM_PAST + NUM_FUTURE  # 101 frames


def is_ego_type(vtype: np.ndarray) -> np.ndarray:
    return np.char.startswith(vtype.astype(str), "passenger")


def routable(rec: Recording, road) -> np.ndarray:
    """(N,) bool: the agent's route is a connected path of vehicle edges in ``road``. SUMO keeps a
    trip it cannot route (destination unreachable) as a disconnected two-edge route, and such a
    vehicle stops for good at the end of its first edge: not an ego."""
    ok = np.zeros(len(rec.ids), dtype=bool)
    for i, vid in enumerate(rec.ids):
        route = rec.routes.get(str(vid))
        if route:
            try:
                road.route_lanes(route)
                ok[i] = True
            except (KeyError, ValueError):
                pass
    return ok


def window_candidates(rec: Recording, every: int = 10, road=None) -> np.ndarray:
    """(M, 2) int [agent, present] of every admissible window, in (present, agent) order; with
    ``road``, only egos with a connected route (``routable``)."""
    t = rec.valid.shape[1]
    presents = np.arange(NUM_PAST - 1, t - NUM_FUTURE, dtype=np.int64)
    presents = presents[presents % every == 0]
    if not len(presents):
        return np.zeros((0, 2), dtype=np.int64)
    # valid over [p - 20, p + 80] <=> no invalid frame in it: a running count of invalid frames.
    bad = np.concatenate([np.zeros((len(rec.ids), 1), np.int64), np.cumsum(~rec.valid, axis=1)], axis=1)  # (N, T+1)
    lo, hi = presents - (NUM_PAST - 1), presents + NUM_FUTURE + 1
    whole = (bad[:, hi] - bad[:, lo]) == 0  # (N, P)
    on_lane = rec.lane[:, presents] != ""  # (N, P)
    ok = whole & on_lane & is_ego_type(rec.vtype)[:, None]
    if road is not None:
        ok &= routable(rec, road)[:, None]
    p_idx, a_idx = np.nonzero(ok.T)  # present-major order
    return np.stack([a_idx, presents[p_idx]], axis=-1)


def _current_route_edge(rec: Recording, agent: int, present: int) -> str | None:
    """The last non-internal edge the ego has been on, at or before the present."""
    for k in range(present, present - NUM_PAST, -1):
        lane = rec.lane[agent, k]
        if lane and not lane.startswith(":"):
            return lane.rsplit("_", 1)[0]
    return None


def route_edges(rec: Recording, agent: int, present: int) -> list[str]:
    """The ego's route from its current edge, ``ROUTE_EDGES_AHEAD`` edges long ([] if unknown)."""
    route = rec.routes.get(str(rec.ids[agent]), ())
    edge = _current_route_edge(rec, agent, present)
    if edge is None or edge not in route:
        return []
    i = route.index(edge)
    return list(route[i:i + ROUTE_EDGES_AHEAD])


def window_scene(rec: Recording, road, agent: int, present: int) -> WorldScene:
    """The global-frame scene of window (agent, present); see the module docstring."""
    sl = slice(present - (NUM_PAST - 1), present + NUM_FUTURE + 1)  # 101 frames
    h = rec.heading[agent, sl]  # (101,)
    direction = np.stack([np.cos(h), np.sin(h)], axis=-1)  # (101, 2)
    rear = rec.xy[agent, sl] - REAR_AXLE_FRACTION * rec.size[agent, 0] * direction
    ego_vel = rec.speed[agent, sl, None] * direction  # (101, 2)
    ego_acc = np.gradient(ego_vel, STEP_S, axis=0)

    centre = rec.xy[agent, present]
    d = np.linalg.norm(rec.xy[:, present] - centre, axis=-1)
    others = np.flatnonzero(rec.valid[:, present] & (d <= AGENT_RADIUS_M))
    others = others[others != agent]
    a_h = rec.heading[others, sl]  # (n, 101)
    a_vel = rec.speed[others, sl, None] * np.stack([np.cos(a_h), np.sin(a_h)], axis=-1)  # (n, 101, 2)

    lanes = road.lanes_near(centre, MAP_RADIUS_M)
    states = rec.tls_states.get(present)
    lights = road.light_states(states, lanes) if states is not None else np.full(len(lanes), UNKNOWN)
    route = route_edges(rec, agent, present)
    route_lanes = road.route_lanes(route) if route else np.zeros(0, dtype=np.int64)
    return WorldScene(
        ego_pose=np.concatenate([rear, h[:, None]], axis=-1),
        ego_velocity=ego_vel,
        ego_acceleration=ego_acc,
        agent_pose=np.concatenate([rec.xy[others, sl], a_h[..., None]], axis=-1),
        agent_velocity=a_vel,
        agent_size=rec.size[others],
        agent_type=rec.kind[others],
        agent_valid=rec.valid[others, sl],
        lanes=[road.lane_xy[i] for i in lanes],
        lane_lights=np.asarray(lights, dtype=np.int64),
        crosswalks=[road.crosswalk_xy[i] for i in road.crosswalks_near(centre, MAP_RADIUS_M)],
        route_lanes=[road.lane_xy[i] for i in route_lanes],
    )
