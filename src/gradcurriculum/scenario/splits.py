"""Assign train / val splits to a store's manifest by group, so no recorded time leaks across.

Scenarios that share recorded time share a ``group`` (the manifest column; see
``contract.MANIFEST_COLUMNS``): nuPlan's log, ScenarioNet's source scenario, Argoverse 2's
scenario id, the SUMO simulation. Overlapping windows of one log see the same agents
and the same seconds of driving, so a window in train and its neighbour in val would let
validation (and TracIn's val gradients) measure memorisation, not generalisation. A split
by group therefore puts every window of one group on the same side.

The rule (``assign_splits``): shuffle the distinct groups with ``seed``, then move groups
into val in that order until val holds at least ``val_fraction`` of the scenarios; the
rest is train. At least one group goes to each side, so a store needs two groups.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

# "log" and "scene" are synonyms of "group": the group column *is* the log (nuPlan) or the
# source scene (ScenarioNet, AV2). "map" groups by map_name; "none" splits per scenario.
SPLIT_BY = ("group", "log", "scene", "map", "none")
_COLUMN_OF = {"group": "group", "log": "group", "scene": "group", "map": "map_name", "none": "scenario_id"}


class SplitError(ValueError):
    """A split that cannot be made: a bad spec, or too few groups."""


@dataclass(frozen=True)
class SplitSpec:
    """How to split: the share of scenarios for val, what to group by, and the shuffle seed."""

    val_fraction: float
    by: str = "group"
    seed: int = 0

    def __post_init__(self):
        if not 0.0 < float(self.val_fraction) < 1.0:
            raise SplitError(f"split: val_fraction must lie in (0, 1), got {self.val_fraction}")
        if self.by not in SPLIT_BY:
            raise SplitError(f"split: by must be one of {', '.join(SPLIT_BY)}, got {self.by!r}")

    @property
    def column(self) -> str:
        """The manifest column whose values are the groups."""
        return _COLUMN_OF[self.by]


def assign_splits(manifest: pd.DataFrame, spec: SplitSpec) -> np.ndarray:
    """One split string ("train" or "val") per manifest row, in row order (see the module rule)."""
    column = spec.column
    if column not in manifest.columns:
        raise SplitError(f"split --by {spec.by}: the manifest has no {column!r} column")
    keys = manifest[column].astype(str).to_numpy()
    groups, inverse, sizes = np.unique(keys, return_inverse=True, return_counts=True)
    if len(groups) < 2:
        raise SplitError(
            f"split --by {spec.by}: the store has {len(groups)} {column} value(s) over {len(keys)} scenarios; "
            "a split needs at least 2 (one on each side); try --by none"
        )
    order = np.random.default_rng(spec.seed).permutation(len(groups))
    target = spec.val_fraction * len(keys)
    to_val = np.zeros(len(groups), dtype=bool)
    taken = 0
    for g in order[:-1]:  # the last group in the order always stays in train
        if taken >= target:
            break
        to_val[g] = True
        taken += sizes[g]
    return np.where(to_val[inverse], "val", "train").astype(object)
