"""Which scenarios to convert: candidate anchors and filters, as the nuPlan devkit defines them.

Candidates (devkit ``get_scenarios_from_db``): every ``lidar_pc`` of a *valid* scene is an
anchor; scenes are ordered by name and the first two and last two of each log are dropped.
One type per anchor: the largest (``MAX``) of its allowed tags; untagged anchors are
``unknown`` and only kept when ``unknown`` is asked for. ``remove_invalid_goals`` drops
scenes without a goal pose (GameFormer sets it).

Filters, in the devkit's order: a cap per type, a total limit (``unknown`` removed first),
a minimum spacing between anchors of one type in one log. Sampling is equispaced
(``list[::max(n // k, 1)][:k]``, the devkit without shuffling) or, with ``shuffle``,
``random.sample`` from a seeded generator.
"""

from __future__ import annotations

import random
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from gradcurriculum.scenario.sources.nuplan.logs import NuPlanLog

UNKNOWN_TYPE = "unknown"

# The 14 nuPlan-challenge scenario types GameFormer-Planner trains on (its get_filter_parameters).
GAMEFORMER14 = (
    "starting_left_turn",
    "starting_right_turn",
    "starting_straight_traffic_light_intersection_traversal",
    "stopping_with_lead",
    "high_lateral_acceleration",
    "high_magnitude_speed",
    "low_magnitude_speed",
    "traversing_pickup_dropoff",
    "waiting_for_pedestrian_to_cross",
    "behind_long_vehicle",
    "stationary_in_traffic",
    "near_multiple_vehicles",
    "changing_lane",
    "following_lane_with_lead",
)
TYPE_PRESETS = {"gameformer14": GAMEFORMER14}


def parse_types(spec: str | Iterable[str] | None) -> tuple[str, ...] | None:
    """``gameformer14`` | ``all`` (None: every tagged type) | comma-separated list."""
    if spec is None:
        return None
    if not isinstance(spec, str):
        return tuple(spec)
    s = spec.strip()
    if s.lower() == "all":
        return None
    if s.lower() in TYPE_PRESETS:
        return TYPE_PRESETS[s.lower()]
    types = tuple(t.strip() for t in s.split(",") if t.strip())
    if not types:
        raise ValueError(f"--types {spec!r}: expected gameformer14, all, or a comma-separated list of tags")
    return types


@dataclass(frozen=True)
class Candidate:
    log_path: str
    log_name: str
    map_name: str
    token: str  # the tagged lidar_pc (the scenario token)
    frame: int  # its frame index in the log
    scenario_type: str
    timestamp_us: int


def find_candidates(
    log: NuPlanLog, types: tuple[str, ...] | None = GAMEFORMER14, remove_invalid_goals: bool = True
) -> list[Candidate]:
    """Candidate anchors of one log, in timestamp order."""
    n_scenes = len(log.scene_token)
    valid_scene = np.zeros(n_scenes, dtype=bool)
    valid_scene[2 : max(n_scenes - 2, 2)] = True  # 1-based row_num >= 3 and row_num < cnt - 1
    if remove_invalid_goals:
        valid_scene &= np.isfinite(log.scene_goal).all(1)
    frame_ok = (log.frame_scene >= 0) & valid_scene[np.maximum(log.frame_scene, 0)]

    allowed = None if types is None else set(types)
    best: dict[int, str] = {}
    for f, t in zip(log.tag_frame.tolist(), log.tag_type.tolist(), strict=True):
        if (allowed is None and t != UNKNOWN_TYPE) or (allowed is not None and t in allowed):
            if f not in best or t > best[f]:
                best[f] = t
    want_unknown = allowed is not None and UNKNOWN_TYPE in allowed
    frames = np.flatnonzero(frame_ok)
    out = []
    for f in frames.tolist():
        t = best.get(f, UNKNOWN_TYPE if want_unknown else None)
        if t is not None:
            out.append(Candidate(str(log.path), log.name, log.map_name, str(log.frame_token[f]), f, t,
                                 int(log.frame_ts[f])))
    return out


def _sample(items: list, k: int, rng: random.Random | None) -> list:
    if k >= len(items):
        return list(items)
    if rng is not None:
        return rng.sample(items, k)
    step = max(len(items) // k, 1)
    return items[::step][:k]


def select_scenarios(
    candidates: list[Candidate],
    per_type: int | None = None,
    limit: int | None = None,
    min_spacing_s: float | None = None,
    shuffle: bool = False,
    seed: int = 0,
) -> list[Candidate]:
    """Apply the per-type cap, the total limit and the anchor spacing; result in (log, time) order."""
    rng = random.Random(seed) if shuffle else None
    by_type: dict[str, list[Candidate]] = {}
    for c in candidates:
        by_type.setdefault(c.scenario_type, []).append(c)
    if per_type is not None:
        if per_type < 1:
            raise ValueError(f"per_type must be >= 1, got {per_type}")
        by_type = {t: _sample(cs, per_type, rng) for t, cs in by_type.items()}
    if limit is not None:
        if limit < 1:
            raise ValueError(f"limit must be >= 1, got {limit}")
        total = sum(len(cs) for cs in by_type.values())
        if limit < total:
            unknown = by_type.get(UNKNOWN_TYPE, [])
            if total - limit < len(unknown):  # dropping some unknown anchors is enough
                by_type[UNKNOWN_TYPE] = _sample(unknown, len(unknown) - (total - limit), rng)
            else:
                by_type.pop(UNKNOWN_TYPE, None)
                flat = [c for cs in by_type.values() for c in cs]
                by_type = {}
                for c in _sample(flat, limit, rng):
                    by_type.setdefault(c.scenario_type, []).append(c)
    if min_spacing_s is not None and min_spacing_s > 0:
        spaced: dict[str, list[Candidate]] = {}
        for t, cs in by_type.items():
            keep, next_ok = [], {}
            for c in sorted(cs, key=lambda c: (c.log_path, c.timestamp_us)):
                if c.timestamp_us >= next_ok.get(c.log_path, -np.inf):
                    keep.append(c)
                    next_ok[c.log_path] = c.timestamp_us + min_spacing_s * 1e6
            spaced[t] = keep
        by_type = spaced
    return sorted((c for cs in by_type.values() for c in cs), key=lambda c: (c.log_path, c.timestamp_us))
