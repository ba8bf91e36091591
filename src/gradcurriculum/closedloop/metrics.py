"""Closed-loop metrics of one rollout, after nuPlan's definitions, and the closed-loop score.

Notation: frames f = 0 .. F-1 at dt = 0.1 s from the present; the ego box is the SUMO car the window
was cut from (``ego_size``; nuPlan's 5.176 m x 2.297 m ego, centre 1.461 m ahead of the rear axle, for
a rollout without one); agent boxes are their sizes at their centres; "overlap" is an exact
oriented-box intersection test. The map is the rollout's ``map_geometry`` (``sumo_loop.SumoMap``).

Multipliers (a scenario's score is their product times the weighted average):

- ``no_at_fault_collisions`` in {0, 1}: each agent's first frame of overlap with the ego is
  one collision, classified as nuPlan does: ego speed < 0.05 m/s -> stopped-ego (not at
  fault); else agent speed < 0.05 m/s -> stopped-track (at fault); else the agent box
  crosses the ego's front bumper -> active-front (at fault); else it crosses the rear
  bumper -> active-rear (not at fault); else active-lateral, at fault iff the ego box
  overlaps two or more lanes or a corner is outside the drivable area. 0 with any at-fault
  collision with a vehicle, cyclist or pedestrian (nuPlan's 0.5 for static objects only
  does not arise: the SUMO world has no static objects). ``collisions`` counts collisions of any kind.
- ``drivable_area_compliance`` in {0, 1}: 1 iff max over frames and ego corners of the
  distance outside the drivable area (the union of every lane and connector, each its
  centreline buffered by half its width, and SUMO's junction outlines; lanes that leave
  the network continue 60 m straight) is <= 0.3 m.
- ``driving_direction_compliance`` in {0, 0.5, 1}: per frame the ego's displacement is
  projected on the direction of the lane it is in (of the lanes within half a lane width
  of the rear axle, the one best aligned with the ego; none: 0). With W = max over 1-s
  windows of the summed negative progress [m]: 1 if W <= 2, 0.5 if W <= 6, else 0.
- ``making_progress`` in {0, 1}: 1 iff ``progress`` >= 0.2.
- ``red_light_compliance`` in {0, 1} (not in nuPlan's score, see ``score``): 0 iff the
  ego's front bumper passes a stop line by more than 0.3 m while its light is red
  (``SumoMap.red_light_runs``).

Weighted average (weights 5, 5, 4, 2):

- ``progress`` in [0, 1]: with the expert's path P (its rear axle over the horizon,
  extended 100 m straight beyond its end), ego progress p_e = arc length of the ego's final
  rear-axle position projected on P, expert progress p_x = length of P:
  min(1, max(0, p_e / p_x)) if p_x > 2 m else 1.
- ``ttc_within_bound`` in {0, 1}: at every frame where the ego moves (>= 0.005 m/s), ego
  and agents are projected at constant velocity (ego along its heading) for tau = 0.1 ..
  1.0 s; TTC = the first tau at which the ego box overlaps an agent that is alive, not
  already overlapping and ahead of the ego's rear axle. 0 iff some TTC < 0.95 s.
- ``speed_limit_compliance`` in [0, 1]: with the speed limit of the lane the ego is in
  (SUMO's lane speed), 1 - sum_f max(0, v_f - limit_f) dt / (2.23 m/s x
  duration), clipped at 0.
- ``comfortable`` in {0, 1}: after a Savitzky-Golay filter (window 15 frames, order 2;
  derivatives from the same filter): longitudinal acceleration in [-4.05, 2.40] m/s^2,
  |lateral acceleration| <= 4.89 m/s^2, |yaw rate| <= 0.95 rad/s, |yaw acceleration| <=
  1.93 rad/s^2, |longitudinal jerk| <= 4.13 m/s^3, |jerk| (of the acceleration vector) <=
  8.37 m/s^3.

Scores: ``score_nuplan`` = no_at_fault_collisions x drivable_area_compliance x
driving_direction_compliance x making_progress x (5 progress + 5 ttc + 4 speed + 2 comfort)
/ 16, nuPlan's CLS combination; ``score`` = score_nuplan x red_light_compliance (our one
addition: nuPlan has no traffic-light metric, so a red-light run without a crash would
cost nothing). The closed-loop score of a set of scenarios is 100 x mean(score).

Open-loop columns on the same scenarios (the plan at t = 0 against the logged expert):
``ol_plan_ade``, ``ol_plan_fde`` [m], ``ol_plan_ahe``, ``ol_plan_fhe`` [rad].
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import shapely
from scipy.signal import savgol_filter

from gradcurriculum.closedloop.controller import WHEELBASE
from gradcurriculum.closedloop.simulation import ClosedLoopRollout
from gradcurriculum.scenario.contract import DT_S, EGO_LENGTH, EGO_REAR_TO_CENTER, EGO_WIDTH, PEDESTRIAN
from gradcurriculum.scenario.features import wrap_angle

STOPPED_MPS = 0.05
DRIVABLE_TOL_M = 0.3
TTC_BOUND_S, TTC_HORIZON_S = 0.95, 1.0
OVERSPEED_MPS = 2.23
COMFORT = {"lon_acc_min": -4.05, "lon_acc_max": 2.40, "lat_acc": 4.89, "yaw_rate": 0.95, "yaw_acc": 1.93,
           "lon_jerk": 4.13, "jerk": 8.37}
WEIGHTS = {"progress": 5.0, "ttc_within_bound": 5.0, "speed_limit_compliance": 4.0, "comfortable": 2.0}
MULTIPLIERS = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
               "making_progress")


# ---------------------------------------------------------------- geometry
def box_corners(c, h, length, width):
    """(..., 2) centres, (...) headings, lengths, widths -> (..., 4, 2) corners (fl, fr, rr, rl)."""
    ux = np.stack([np.cos(h), np.sin(h)], -1)
    uy = np.stack([-np.sin(h), np.cos(h)], -1)
    lx, wy = (0.5 * np.asarray(length))[..., None], (0.5 * np.asarray(width))[..., None]
    return np.stack([c + lx * ux + wy * uy, c + lx * ux - wy * uy, c - lx * ux - wy * uy, c - lx * ux + wy * uy], -2)


def boxes_overlap(ca, ha, la, wa, cb, hb, lb, wb) -> np.ndarray:
    """Separating-axis test of oriented boxes, broadcasting over leading dimensions."""
    pa, pb = box_corners(ca, ha, la, wa), box_corners(cb, hb, lb, wb)  # (..., 4, 2)
    out = np.ones(np.broadcast_shapes(pa.shape, pb.shape)[:-2], dtype=bool)
    for h in (ha, hb):
        for ang in (h, np.asarray(h) + np.pi / 2):
            ax = np.stack([np.cos(ang), np.sin(ang)], -1)[..., None, :]  # (..., 1, 2)
            qa, qb = (pa * ax).sum(-1), (pb * ax).sum(-1)  # (..., 4)
            out &= (qa.max(-1) >= qb.min(-1)) & (qb.max(-1) >= qa.min(-1))
    return out


def ego_size(ro) -> tuple[float, float, float]:
    """(length, width, rear axle -> box centre) [m] of a rollout's ego: nuPlan's ego, unless the rollout
    drives a car of its own size (a SUMO window's ego is the SUMO car it was cut from)."""
    return getattr(ro, "ego_size", None) or (EGO_LENGTH, EGO_WIDTH, EGO_REAR_TO_CENTER)


def ego_box(ego: np.ndarray, rear_to_centre: float = EGO_REAR_TO_CENTER):
    """(F, 6) ego states -> box centres (F, 2) and headings (F,)."""
    yaw = ego[:, 2]
    c = ego[:, :2] + rear_to_centre * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    return c, yaw


class RolloutMap(Protocol):
    """The map geometry the metrics and the animation read (``closedloop.sumo_loop.SumoMap``); a rollout's comes
    from ``rollout_map``."""

    drivable: object  # shapely geometry: the drivable area
    points: np.ndarray  # (P, 2) lane centreline points
    tangent: np.ndarray  # (P, 2) their unit directions
    half: float | np.ndarray  # [m] half lane width, scalar or (P,)
    crosswalks: list

    def lanes_touched(self, corners: np.ndarray) -> int: ...
    def speed_limits(self, ro) -> np.ndarray: ...  # (P,) [m/s]
    def red_light_runs(self, ro) -> int: ...
    def centrelines(self) -> list: ...  # [(xy (K, 2), is_connector)]
    def light_marks(self, ro, f: int) -> list: ...  # [(xy (2,), light state)]


def rollout_map(ro) -> RolloutMap:
    """The rollout's map (``map_geometry``: a ``sumo_loop.SumoMap`` of the lanes around its paths)."""
    if getattr(ro, "map_geometry", None) is None:
        raise ValueError(f"rollout {getattr(ro, 'scenario_id', '?')!r} carries no map geometry (map_geometry)")
    return ro.map_geometry


# ---------------------------------------------------------------- the metrics
def _collisions(ro: ClosedLoopRollout, geo: RolloutMap, outside: np.ndarray):
    length, width, rear = ego_size(ro)
    ce, he = ego_box(ro.ego, rear)  # (F, 2), (F,)
    over = boxes_overlap(ce[None], he[None], length, width, ro.agent_xy, ro.agent_heading,
                         ro.agent_size[:, None, 0], ro.agent_size[:, None, 1]) & ro.agent_alive  # (N, F)
    events = []
    for j in np.flatnonzero(over.any(1)):
        f = int(np.argmax(over[j]))
        corners = box_corners(ce[f], he[f], length, width)
        agent = shapely.Polygon(box_corners(ro.agent_xy[j, f], ro.agent_heading[j, f], *ro.agent_size[j]))
        if ro.ego[f, 3] < STOPPED_MPS:
            kind, fault = "stopped_ego", False
        elif ro.agent_speed[j, f] < STOPPED_MPS:
            kind, fault = "stopped_track", True
        elif shapely.LineString(corners[:2]).intersects(agent):
            kind, fault = "active_front", True
        elif shapely.LineString(corners[2:]).intersects(agent):
            kind, fault = "active_rear", False
        else:
            kind = "active_lateral"
            fault = bool(outside[f] > DRIVABLE_TOL_M or geo.lanes_touched(corners) >= 2)
        events.append({"agent": int(j), "frame": f, "t": float(ro.t[f]), "type": kind, "at_fault": fault,
                       "agent_kind": int(ro.agent_kind[j])})
    return events, over


def _ttc_ok(ro: ClosedLoopRollout, over: np.ndarray) -> tuple[bool, float]:
    length, width, rear = ego_size(ro)
    ce, he = ego_box(ro.ego, rear)
    taus = np.arange(1, int(round(TTC_HORIZON_S / DT_S)) + 1) * DT_S  # (K,)
    ego_dir = np.stack([np.cos(he), np.sin(he)], -1)  # (F, 2)
    moving = ro.ego[:, 3] >= 0.005
    rel = ro.agent_xy - ro.ego[None, :, :2]  # (N, F, 2)
    ahead = (rel * ego_dir[None]).sum(-1) > 0.0
    consider = ro.agent_alive & ~over & ahead & moving[None]  # (N, F)
    if not consider.any():
        return True, float("inf")
    jj, ff = np.nonzero(consider)
    ce_t = ce[ff, None] + (ro.ego[ff, 3, None, None] * taus[None, :, None]) * ego_dir[ff, None]  # (E, K, 2)
    ca_t = ro.agent_xy[jj, ff, None] + ro.agent_velocity[jj, ff, None] * taus[None, :, None]
    hit = boxes_overlap(ce_t, he[ff, None], length, width, ca_t, ro.agent_heading[jj, ff, None],
                        ro.agent_size[jj, 0, None], ro.agent_size[jj, 1, None])  # (E, K)
    ttc = np.where(hit.any(1), taus[hit.argmax(1)], np.inf)
    min_ttc = float(ttc.min())
    return bool(min_ttc >= TTC_BOUND_S), min_ttc


def _lanes_along(ro: ClosedLoopRollout, geo: RolloutMap):
    """Per frame: best-aligned lane point within half a lane width (-1: none)."""
    d2 = ((ro.ego[:, None, :2] - geo.points[None]) ** 2).sum(-1)  # (F, P)
    inside = d2 <= np.asarray(geo.half) ** 2  # scalar or (P,)
    ego_dir = np.stack([np.cos(ro.ego[:, 2]), np.sin(ro.ego[:, 2])], -1)
    align = np.where(inside, ego_dir @ geo.tangent.T, -np.inf)  # (F, P)
    best = align.argmax(1)
    return np.where(inside.any(1), best, -1)


def _comfort(ro: ClosedLoopRollout) -> tuple[bool, dict]:
    n = len(ro.t)
    if n < 5:
        return True, {}
    win = min(15, n if n % 2 else n - 1)
    kap = np.tan(ro.ego[:, 5]) / WHEELBASE
    v = ro.ego[:, 3]
    lon = savgol_filter(ro.ego[:, 4], win, 2)
    lat = savgol_filter(v * v * kap, win, 2)
    yaw_rate = savgol_filter(v * kap, win, 2)
    yaw_acc = savgol_filter(v * kap, win, 2, deriv=1, delta=DT_S)
    lon_jerk = savgol_filter(ro.ego[:, 4], win, 2, deriv=1, delta=DT_S)
    lat_jerk = savgol_filter(v * v * kap, win, 2, deriv=1, delta=DT_S)
    jerk = np.hypot(lon_jerk, lat_jerk)
    q = {"lon_acc_min": float(lon.min()), "lon_acc_max": float(lon.max()), "lat_acc": float(np.abs(lat).max()),
         "yaw_rate": float(np.abs(yaw_rate).max()), "yaw_acc": float(np.abs(yaw_acc).max()),
         "lon_jerk": float(np.abs(lon_jerk).max()), "jerk": float(jerk.max())}
    ok = q["lon_acc_min"] >= COMFORT["lon_acc_min"] and all(
        q[k] <= COMFORT[k] for k in COMFORT if k != "lon_acc_min")
    return bool(ok), q


def scenario_metrics(ro: ClosedLoopRollout) -> dict:
    """One row of metrics (see the module docstring) for one rollout."""
    geo = rollout_map(ro)
    dt = 0.1
    length, width, rear = ego_size(ro)
    ce, he = ego_box(ro.ego, rear)
    corners = box_corners(ce, he, length, width)  # (F, 4, 2)
    outside = shapely.distance(geo.drivable, shapely.points(corners.reshape(-1, 2))).reshape(-1, 4).max(1)  # (F,)
    events, over = _collisions(ro, geo, outside)
    at_fault = [e for e in events if e["at_fault"]]
    # Driving direction and speed limit from the lane the ego is in.
    lane_pt = _lanes_along(ro, geo)
    disp = np.diff(ro.ego[:, :2], axis=0)  # (F-1, 2)
    tang = np.where(lane_pt[:-1, None] >= 0, geo.tangent[np.maximum(lane_pt[:-1], 0)], 0.0)
    prog = (disp * tang).sum(-1)
    neg = np.minimum(prog, 0.0)
    w = 10
    wrong = float(-min(np.convolve(neg, np.ones(w), "valid").min() if len(neg) >= w else neg.sum(), 0.0))
    ddc = 1.0 if wrong <= 2.0 else 0.5 if wrong <= 6.0 else 0.0
    limit = np.where(lane_pt >= 0, geo.speed_limits(ro)[np.maximum(lane_pt, 0)], np.inf)
    over_speed = np.maximum(ro.ego[:, 3] - limit, 0.0)
    duration = max(float(ro.t[-1]), dt)
    speed_ok = float(max(0.0, 1.0 - over_speed[1:].sum() * dt / (OVERSPEED_MPS * duration)))
    # Progress along the expert's path.
    path = ro.expert[:, :2]
    ext = path[-1] + 100.0 * np.array([np.cos(ro.expert[-1, 2]), np.sin(ro.expert[-1, 2])])
    poly = shapely.LineString(np.vstack([path, ext]) if len(path) > 1 else np.vstack([path, path + 1e-3, ext]))
    p_x = float(np.hypot(*np.diff(path, axis=0).T).sum()) if len(path) > 1 else 0.0
    p_e = float(poly.project(shapely.Point(ro.ego[-1, :2])))
    progress = min(1.0, max(0.0, p_e / p_x)) if p_x > 2.0 else 1.0
    ttc_ok, min_ttc = _ttc_ok(ro, over)
    comfortable, comfort_q = _comfort(ro)
    red = geo.red_light_runs(ro)
    vru = {PEDESTRIAN, 2}
    row = {
        "scenario_id": ro.scenario_id, "family": ro.family, "agents": ro.agents, "planner": ro.planner,
        "horizon_s": float(ro.t[-1]),
        "no_at_fault_collisions": 0.0 if at_fault else 1.0,
        "drivable_area_compliance": 1.0 if outside.max() <= DRIVABLE_TOL_M else 0.0,
        "driving_direction_compliance": ddc,
        "making_progress": 1.0 if progress >= 0.2 else 0.0,
        "red_light_compliance": 0.0 if red else 1.0,
        "progress": progress,
        "ttc_within_bound": 1.0 if ttc_ok else 0.0,
        "speed_limit_compliance": speed_ok,
        "comfortable": 1.0 if comfortable else 0.0,
        "collisions": len(events), "at_fault_collisions": len(at_fault),
        "at_fault_vru_collisions": sum(e["agent_kind"] in vru for e in at_fault),
        "collision_types": ",".join(sorted({e["type"] for e in events})),
        "max_outside_m": float(outside.max()), "wrong_way_m": wrong, "red_light_runs": red,
        "min_ttc_s": min_ttc, "ego_progress_m": p_e, "expert_progress_m": p_x,
        "max_overspeed_mps": float(over_speed.max()),
        **{f"comfort_{k}": v for k, v in comfort_q.items()},
    }
    weighted = sum(WEIGHTS[k] * row[k] for k in WEIGHTS) / sum(WEIGHTS.values())
    mult = float(np.prod([row[k] for k in MULTIPLIERS]))
    row["score_nuplan"] = mult * weighted
    row["score"] = row["score_nuplan"] * row["red_light_compliance"]
    row.update(open_loop_metrics(ro.open_loop_plan, ro.open_loop_expert))
    row["ego_path_error_m"] = float(np.hypot(*(ro.ego[:, :2] - ro.expert[:, :2]).T).max())
    return row


def open_loop_metrics(plan: np.ndarray, expert: np.ndarray) -> dict:
    d = np.hypot(*(plan[:, :2] - expert[:, :2]).T)
    he = np.abs(wrap_angle(plan[:, 2] - expert[:, 2]))
    return {"ol_plan_ade": float(d.mean()), "ol_plan_fde": float(d[-1]), "ol_plan_ahe": float(he.mean()),
            "ol_plan_fhe": float(he[-1])}


def aggregate(rows, agents: str) -> dict:
    """Closed-loop score (0-100) and rates over scenario rows (a DataFrame)."""
    n = len(rows)
    key = "cls_nr" if agents == "nonreactive" else "cls_r"
    if n == 0:
        return {key: float("nan"), "num_scenarios": 0}
    out = {
        key: 100.0 * float(rows["score"].mean()),
        f"{key}_nuplan": 100.0 * float(rows["score_nuplan"].mean()),
        "collision_rate": float((rows["collisions"] > 0).mean()),
        "at_fault_collision_rate": float((rows["at_fault_collisions"] > 0).mean()),
        "progress": float(rows["progress"].mean()),
        "num_scenarios": int(n),
    }
    for k in MULTIPLIERS + ("red_light_compliance",) + tuple(WEIGHTS):
        out[k] = float(rows[k].mean())
    for k in ("ol_plan_ade", "ol_plan_fde", "ol_plan_ahe", "ol_plan_fhe"):
        out[k] = float(rows[k].mean())
    return out
