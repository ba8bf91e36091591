"""Physical and traffic-rule checks on simulator rollouts, shared by the tests (noise-free motion)."""

from __future__ import annotations

import numpy as np

from gradcurriculum.scenario.contract import PEDESTRIAN, RED, VEHICLE
from gradcurriculum.sim.agents import A_MAX, B_MAX, V_MAX, YAW_RATE_MAX
from gradcurriculum.sim.world import DT_REC, Rollout


def box_corners(centre: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """(..., 2) centres, (...) headings and sizes -> (..., 4, 2) corners of oriented boxes."""
    u = np.stack([np.cos(heading), np.sin(heading)], -1) * (length / 2)[..., None]
    n = np.stack([-np.sin(heading), np.cos(heading)], -1) * (width / 2)[..., None]
    c = centre[..., None, :]
    return np.stack([c[..., 0, :] + s1 * u + s2 * n for s1, s2 in ((1, 1), (1, -1), (-1, -1), (-1, 1))], -2)


def boxes_overlap(a: np.ndarray, b: np.ndarray, tol: float = 0.0) -> np.ndarray:
    """Separating-axis test of (..., 4, 2) convex quads; True where they overlap by more than tol [m]."""
    sep = np.zeros(a.shape[:-2], dtype=bool)
    for poly in (a, b):
        for k in range(2):  # two edge directions per rectangle
            edge = poly[..., k + 1, :] - poly[..., k, :]
            axis = np.stack([-edge[..., 1], edge[..., 0]], -1)
            axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
            pa = np.einsum("...pc,...c->...p", a, axis)
            pb = np.einsum("...pc,...c->...p", b, axis)
            sep |= (pa.max(-1) < pb.min(-1) + tol) | (pb.max(-1) < pa.min(-1) + tol)
    return ~sep


def overlaps(ro: Rollout, tol: float = 0.05) -> list[tuple[int, int, int]]:
    """(agent i, agent j, frame) of every pair of present agents whose boxes overlap."""
    centre = ro.box_centres()
    corners = box_corners(centre, ro.heading, np.broadcast_to(ro.size[:, None, 0], ro.heading.shape),
                          np.broadcast_to(ro.size[:, None, 1], ro.heading.shape))  # (N, T, 4, 2)
    n = len(ro.kind)
    ii, jj = np.triu_indices(n, 1)
    both = ro.alive[ii] & ro.alive[jj]  # (P, T)
    reach = (ro.size[ii, 0] + ro.size[jj, 0])[:, None] / 2 + 0.5
    d = np.linalg.norm(centre[ii] - centre[jj], axis=-1)
    cand = both & (d < reach)
    p, t = np.nonzero(cand)
    if len(p) == 0:
        return []
    hit = boxes_overlap(corners[ii[p], t], corners[jj[p], t], tol)
    return [(int(ii[p[q]]), int(jj[p[q]]), int(t[q])) for q in np.flatnonzero(hit)]


def kinematic_violations(ro: Rollout) -> list[str]:
    """Speed, acceleration and yaw-rate limits of every agent type (recorded motion)."""
    out = []
    for kind in np.unique(ro.kind):
        m = ro.kind == kind
        a = ro.alive[m]
        if not a.any():
            continue
        v, acc = ro.speed[m][a], ro.accel[m][a]
        if v.max() > V_MAX[kind] + 1e-6:
            out.append(f"type {kind}: speed {v.max():.2f} > {V_MAX[kind]}")
        if acc.max() > A_MAX[kind] + 1e-6 or acc.min() < -B_MAX[kind] - 1e-6:
            out.append(f"type {kind}: acceleration in [{acc.min():.2f}, {acc.max():.2f}]")
        if kind != PEDESTRIAN:
            dh = np.diff(np.unwrap(ro.heading[m], axis=1), axis=1) / DT_REC
            both = ro.alive[m][:, 1:] & ro.alive[m][:, :-1]
            if both.any() and np.abs(dh[both]).max() > YAW_RATE_MAX:
                out.append(f"type {kind}: yaw rate {np.abs(dh[both]).max():.2f} > {YAW_RATE_MAX}")
    return out


def red_light_crossings(ro: Rollout) -> list[tuple[int, int]]:
    """(agent, frame) where a vehicle's front crosses its route's stop line while the light is red."""
    net = ro.spec.net
    out = []
    for i in np.flatnonzero(ro.kind == VEHICLE):
        route = ro.route[i]
        stop = net.route_stop_s[route]  # (T,)
        front = ro.s[i] + ro.front[i]
        ok = ro.alive[i, 1:] & ro.alive[i, :-1] & (route[1:] == route[:-1]) & np.isfinite(stop[1:])
        cross = ok & (front[:-1] <= stop[1:]) & (front[1:] > stop[1:])
        for k in np.flatnonzero(cross):
            if ro.lights[i, k + 1] == RED or ro.lights[i, k] == RED:
                out.append((int(i), int(k + 1)))
    return out


def point_polyline_distance(p: np.ndarray, polylines: list[np.ndarray]) -> np.ndarray:
    """(T, 2) points -> (T,) distance to the nearest segment of any polyline."""
    best = np.full(len(p), np.inf)
    for pl in polylines:
        a, b = pl[:-1], pl[1:]
        ab = b - a
        t = np.clip(np.einsum("tsc,sc->ts", p[:, None, :] - a[None], ab) / np.maximum((ab * ab).sum(-1), 1e-12),
                    0.0, 1.0)
        proj = a[None] + t[..., None] * ab[None]
        best = np.minimum(best, np.linalg.norm(p[:, None, :] - proj, axis=-1).min(1))
    return best


def crosswalk_occupancy(ro: Rollout, i: int) -> tuple[np.ndarray, np.ndarray]:
    """For agent i (a vehicle): (T,) whether its body is inside a crosswalk zone on its route, and
    whether a pedestrian is inside the same zone at the same time."""
    net = ro.spec.net
    body = np.zeros(ro.t.shape, dtype=bool)
    shared = np.zeros(ro.t.shape, dtype=bool)
    peds = np.flatnonzero(ro.kind == PEDESTRIAN)
    for k in range(len(net.zone_ra)):
        r_a, r_b = net.zone_ra[k], net.zone_rb[k]
        if not net.routes[r_b].walkway or net.routes[r_a].walkway:
            continue
        (a0, a1), (b0, b1) = net.zone_a[k], net.zone_b[k]
        on = (ro.route[i] == r_a) & ro.alive[i] & (ro.s[i] + ro.front[i] > a0) & \
            (ro.s[i] - (ro.size[i, 0] - ro.front[i]) < a1)
        body |= on
        for j in peds:
            pj = (ro.route[j] == r_b) & ro.alive[j] & (ro.s[j] + ro.size[j, 0] / 2 > b0) & \
                (ro.s[j] - ro.size[j, 0] / 2 < b1)
            shared |= on & pj
    return body, shared
