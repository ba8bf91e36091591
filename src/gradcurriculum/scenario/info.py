"""What a store holds: counts by split and type, validity statistics, extra columns, content hash."""

from __future__ import annotations

import numpy as np

from gradcurriculum.scenario.store import ScenarioStore, content_hash


def store_info(store: ScenarioStore, verify: bool = False) -> dict:
    """A JSON-ready summary. ``verify`` recomputes the content hash from the bytes on disk."""
    m = store.manifest
    a = store.arrays
    nb_valid = np.asarray(a["neighbors_valid"])
    info = {
        "path": str(store.root),
        "format_version": store.schema["format_version"],
        "num_scenarios": len(store),
        "by_split": m["split"].value_counts().sort_index().to_dict(),
        "by_type": m.groupby(["split", "scenario_type"]).size().unstack(0, fill_value=0).to_dict(),
        "by_source": m["source"].value_counts().to_dict(),
        "by_map": m["map_name"].value_counts().to_dict(),
        "num_groups": int(m["group"].nunique()),
        "validity": {
            "neighbors_per_scenario_mean": float(nb_valid.sum(1).mean()) if len(store) else 0.0,
            "neighbors_future_steps_valid": _share(a["neighbors_future_valid"], nb_valid[..., None]),
            "neighbors_past_frames_valid": _share(a["neighbors_past_valid"], nb_valid[..., None]),
            "lanes_per_scenario_mean": _mean_elements(a["lanes_valid"]),
            "crosswalks_per_scenario_mean": _mean_elements(a["crosswalks_valid"]),
            "route_lanes_per_scenario_mean": _mean_elements(a["route_lanes_valid"]),
            "scenarios_without_route": int((~np.asarray(a["route_lanes_valid"]).any(axis=(1, 2))).sum()),
        },
        "extra_columns": store.extra_columns,
        "notes": (["group column missing (written by an older version): each scenario is its own group"]
                  if store.group_missing else []),
        "content_hash": store.content_hash,
    }
    if verify:  # with the algorithm the store was hashed with (v1 stores: ids and fields only)
        recomputed = content_hash(store.root, m, version=store.schema.get("content_hash_version", 1))
        info["content_hash_verified"] = recomputed == store.content_hash
    return info


def _share(mask, within) -> float:
    within = np.broadcast_to(within, mask.shape)
    total = within.sum()
    return float((np.asarray(mask) & within).sum() / total) if total else 0.0


def _mean_elements(point_mask) -> float:
    return float(np.asarray(point_mask).any(-1).sum(-1).mean()) if len(point_mask) else 0.0
