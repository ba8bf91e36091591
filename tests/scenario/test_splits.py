"""Splits by group: the rule, no group on both sides, seeds, and the StoreWriter hook."""

import numpy as np
import pandas as pd
import pytest

from gradcurriculum.scenario.splits import SPLIT_BY, SplitError, SplitSpec, assign_splits
from gradcurriculum.scenario.store import ScenarioStore, StoreWriter
from scenes import make_items


def manifest(groups, maps=None):
    n = len(groups)
    return pd.DataFrame({"scenario_id": [f"s{i}" for i in range(n)], "group": groups,
                         "map_name": maps if maps is not None else ["m"] * n})


@pytest.mark.parametrize("val_fraction", [0.0, 1.0, -0.1, 1.5])
def test_spec_refuses_fractions_outside_the_open_interval(val_fraction):
    with pytest.raises(SplitError, match="val_fraction must lie in"):
        SplitSpec(val_fraction)


def test_spec_refuses_unknown_by():
    with pytest.raises(SplitError, match="by must be one of"):
        SplitSpec(0.2, by="city")
    assert {SplitSpec(0.2, by=b).column for b in ("group", "log", "scene")} == {"group"}


@pytest.mark.parametrize("seed", range(5))
def test_groups_never_straddle_and_val_reaches_the_fraction(seed):
    rng = np.random.default_rng(seed)
    sizes = rng.integers(1, 7, 15)
    groups = np.repeat([f"log{i}" for i in range(15)], sizes)
    m = manifest(groups)
    split = assign_splits(m, SplitSpec(0.3, seed=seed))
    per_group = pd.Series(split).groupby(groups).nunique()
    assert (per_group == 1).all()  # every window of a log on one side
    n_val = int((split == "val").sum())
    assert n_val >= 0.3 * len(m)
    # groups are added until the fraction is reached, so val overshoots by less than its largest group
    largest_val_group = max(sizes[int(g[3:])] for g in set(groups[split == "val"]))
    assert n_val - largest_val_group < 0.3 * len(m)
    assert set(split) == {"train", "val"}


def test_same_seed_same_split_other_seed_differs():
    m = manifest([f"g{i // 2}" for i in range(40)])
    a = assign_splits(m, SplitSpec(0.25, seed=1))
    assert np.array_equal(a, assign_splits(m, SplitSpec(0.25, seed=1)))
    assert any(not np.array_equal(a, assign_splits(m, SplitSpec(0.25, seed=s))) for s in range(2, 6))


def test_one_group_is_refused_and_both_sides_get_a_group():
    with pytest.raises(SplitError, match="has 1 group value"):
        assign_splits(manifest(["only"] * 5), SplitSpec(0.5))
    split = assign_splits(manifest(["big"] * 9 + ["small"]), SplitSpec(0.99))
    assert set(split) == {"train", "val"}


def test_by_map_and_by_none():
    m = manifest(["g"] * 10, maps=["a"] * 5 + ["b"] * 5)
    by_map = assign_splits(m, SplitSpec(0.4, by="map"))
    assert set(by_map[:5]) != set(by_map[5:]) and len(set(by_map[:5])) == 1
    by_none = assign_splits(m, SplitSpec(0.3, by="none"))
    assert (by_none == "val").sum() == 3
    assert set(SPLIT_BY) == {"group", "log", "scene", "map", "none"}


def test_store_writer_reassigns_split_before_counts_and_hash(tmp_path):
    items = make_items(10, seed=1)  # every row says "train"
    for i, (_, meta) in enumerate(items):
        meta["group"] = f"log{i // 2}"
    with StoreWriter(tmp_path / "s", split=SplitSpec(0.3, seed=4)) as w:
        for s, m in items:
            w.add(s, m)
    store = ScenarioStore(tmp_path / "s")
    expected = assign_splits(store.manifest, SplitSpec(0.3, seed=4))
    assert store.manifest["split"].tolist() == list(expected)
    assert "val" in set(expected)
    assert store.schema["counts"]["split"] == pd.Series(expected).value_counts().to_dict()


def test_failed_split_at_close_leaves_nothing(tmp_path):
    items = make_items(3, seed=1)
    for _, meta in items:
        meta["group"] = "one-log"
    with pytest.raises(SplitError):
        with StoreWriter(tmp_path / "s", split=SplitSpec(0.5)) as w:
            for s, m in items:
                w.add(s, m)
    assert list(tmp_path.iterdir()) == []  # neither the store nor its temporary directory
