"""Route lanes derived from where the ego actually drives (for sources without a route).

ScenarioNet and Argoverse 2 record no mission route, so the route is read off the ego's
own present + future path (which the planner then learns to follow, as nuPlan's route
tells it to):

1. every path point is matched to the nearest lane centreline within ``MAX_OFFSET_M`` (2 m)
   whose local direction is within ``MAX_HEADING_DIFF_RAD`` (45 deg) of the ego heading
   (so opposite-direction and crossing lanes never match);
2. the matched lanes, ordered by the first path point matched to each, are the route;
   a lane matched by fewer than ``MIN_POINTS`` (3, i.e. 0.3 s at 10 Hz) points is dropped
   unless it is the only one (a fork's shared start is briefly nearest to both branches);
3. with a lane graph (Argoverse 2), consecutive route lanes must be connected by successor
   links (up to ``MAX_HOPS`` hops, the lanes in between are inserted) or be left/right
   neighbours (a lane change); a matched lane that connects to nothing is dropped (the
   longest connected chain over all start lanes is kept).

A route is the lanes the ego drives on, not nuPlan's whole roadblocks (no adjacent lanes),
and it ends where the ego's 8 s future ends (no guess of what comes after).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from gradcurriculum.scenario.features import wrap_angle

MAX_OFFSET_M = 2.0  # [m] path point to centreline distance for a match
MAX_HEADING_DIFF_RAD = np.pi / 4  # [rad] ego heading vs. centreline direction
MIN_POINTS = 3
MAX_HOPS = 3


def _segments(lanes: list[np.ndarray]):
    """Flatten polylines into segments: (K, 2) starts, (K, 2) vectors, (K,) lane index."""
    starts, vecs, owner = [], [], []
    for i, p in enumerate(lanes):
        if len(p) < 2:
            continue
        starts.append(p[:-1])
        vecs.append(np.diff(p, axis=0))
        owner.append(np.full(len(p) - 1, i))
    if not starts:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    return np.concatenate(starts), np.concatenate(vecs), np.concatenate(owner)


def match_path_to_lanes(path_pose: np.ndarray, lanes: list[np.ndarray]) -> list[int]:
    """Indices into ``lanes`` that the (P, 3) x, y, heading path follows, in path order."""
    a, v, owner = _segments(lanes)
    if not len(owner) or not len(path_pose):
        return []
    # Only segments near the path's bounding box (cheap pre-filter).
    lo, hi = path_pose[:, :2].min(0) - 10.0, path_pose[:, :2].max(0) + 10.0
    near = np.all((np.minimum(a, a + v) <= hi) & (np.maximum(a, a + v) >= lo), axis=1)
    a, v, owner = a[near], v[near], owner[near]
    if not len(owner):
        return []
    seg_len2 = np.maximum((v**2).sum(1), 1e-12)  # (K,)
    rel = path_pose[:, None, :2] - a[None]  # (P, K, 2)
    t = np.clip((rel * v[None]).sum(-1) / seg_len2, 0.0, 1.0)  # (P, K)
    dist = np.linalg.norm(rel - t[..., None] * v[None], axis=-1)  # (P, K)
    seg_heading = np.arctan2(v[:, 1], v[:, 0])  # (K,)
    aligned = np.abs(wrap_angle(seg_heading[None] - path_pose[:, None, 2])) <= MAX_HEADING_DIFF_RAD
    dist = np.where(aligned & (dist <= MAX_OFFSET_M), dist, np.inf)
    best = dist.argmin(1)  # (P,)
    hit = np.isfinite(dist[np.arange(len(best)), best])
    matched = owner[best[hit]]  # lane per matched path point, in path order
    if not matched.size:
        return []
    lanes_in_order, first = np.unique(matched, return_index=True)
    counts = np.array([(matched == i).sum() for i in lanes_in_order])
    order = np.argsort(first, kind="stable")
    route = [int(lanes_in_order[i]) for i in order if counts[i] >= MIN_POINTS]
    return route or [int(lanes_in_order[order[np.argmax(counts[order])]])]


def _path_between(a, b, successors: dict, max_hops: int) -> list | None:
    """Lanes strictly between a and b along successor links (BFS), or None."""
    queue, seen = deque([(a, [])]), {a}
    while queue:
        lane, via = queue.popleft()
        if len(via) > max_hops:
            continue
        for nxt in successors.get(lane, ()):
            if nxt == b:
                return via
            if nxt not in seen:
                seen.add(nxt)
                queue.append((nxt, [*via, nxt]))
    return None


def _chain(route: list, successors: dict, neighbours: dict, max_hops: int) -> list:
    out = [route[0]]
    for lane in route[1:]:
        prev = out[-1]
        if lane in neighbours.get(prev, ()) or prev in neighbours.get(lane, ()):
            out.append(lane)
            continue
        between = _path_between(prev, lane, successors, max_hops)
        if between is not None:
            out.extend(x for x in between if x not in out)
            out.append(lane)
    return list(dict.fromkeys(out))


def connect_along_graph(route: list, successors: dict, neighbours: dict, max_hops: int = MAX_HOPS) -> list:
    """The longest chain of route lanes linked by successors (gaps filled) or neighbours, in order.

    Every start is tried, so a spurious first match does not cut the route off.
    """
    best: list = []
    for i in range(len(route)):
        chain = _chain(route[i:], successors, neighbours, max_hops)
        if len(chain) > len(best):
            best = chain
    return best
