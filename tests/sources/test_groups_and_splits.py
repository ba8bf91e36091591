"""The manifest's ``group`` column as every importer fills it, and split-on-import (``split_spec``)."""

import numpy as np
import pandas as pd
import pytest
from sourcedata import sn_scenario, write_av2_dir, write_pickle

from gradcurriculum.scenario.sources.argoverse2 import import_av2_dir
from gradcurriculum.scenario.sources.gameformer_npz import import_npz_dir, sample_to_npz_arrays
from gradcurriculum.scenario.sources.scenarionet import ScenarioNetError, import_scenarionet_dir
from gradcurriculum.scenario.splits import SplitSpec, assign_splits
from gradcurriculum.scenario.store import ScenarioStore
from scenes import make_items


def _sn_dir(tmp_path, ids=("a", "b", "c", "d")):
    src = tmp_path / "sn"
    for sid in ids:
        write_pickle(src / f"{sid}.pkl", {**sn_scenario(sid=sid, duration_s=14.0), "id": sid})
    return src


def test_scenarionet_windows_of_one_scenario_share_its_group(tmp_path):
    import_scenarionet_dir(_sn_dir(tmp_path, ("a", "b")), tmp_path / "s", stride_s=2.0, progress=False)
    m = ScenarioStore(tmp_path / "s").manifest
    assert len(m) == 6
    assert m["group"].tolist() == m["source_scenario_id"].tolist() == ["a"] * 3 + ["b"] * 3
    assert m["scenario_id"].nunique() == 6  # the windows differ, their group does not


def test_scenarionet_split_on_import_keeps_each_scenario_on_one_side(tmp_path):
    spec = SplitSpec(0.5, "group", seed=1)
    import_scenarionet_dir(_sn_dir(tmp_path), tmp_path / "s", stride_s=2.0, progress=False, split_spec=spec)
    m = ScenarioStore(tmp_path / "s").manifest
    assert set(m["split"]) == {"train", "val"}
    assert (m.groupby("group")["split"].nunique() == 1).all()  # no scenario on both sides (no leakage)
    assert (m["split"] == "val").sum() >= 0.5 * len(m)
    import_scenarionet_dir(_sn_dir(tmp_path), tmp_path / "s2", stride_s=2.0, progress=False, split_spec=spec)
    assert ScenarioStore(tmp_path / "s2").manifest["split"].tolist() == m["split"].tolist()  # seeded
    with pytest.raises(ScenarioNetError, match="group"):  # one group cannot be split; no store
        import_scenarionet_dir(_sn_dir(tmp_path / "one", ("a",)), tmp_path / "s3", stride_s=2.0, progress=False,
                               split_spec=spec)
    assert not (tmp_path / "s3").exists()


def test_av2_group_is_the_scenario_id_and_split_on_import(tmp_path):
    root = tmp_path / "av2"
    for sid in ("s1", "s2", "s3"):
        write_av2_dir(root, sid=sid)
    import_av2_dir(root, tmp_path / "s", progress=False)
    m = ScenarioStore(tmp_path / "s").manifest
    assert m["group"].tolist() == m["scenario_id"].tolist() == ["s1", "s2", "s3"]
    import_av2_dir(root, tmp_path / "split", progress=False, split_spec=SplitSpec(0.3, seed=0))
    assert sorted(ScenarioStore(tmp_path / "split").manifest["split"]) == ["train", "train", "val"]


def test_npz_group_is_the_file_stem_and_split_on_import(tmp_path):
    src = tmp_path / "npz"
    src.mkdir()
    for i, (sample, meta) in enumerate(make_items(4, seed=5)):
        np.savez(src / f"f{i}.npz", **sample_to_npz_arrays(sample, meta["map_name"], meta["token"]))
    import_npz_dir(src, tmp_path / "s", progress=False, split_spec=SplitSpec(0.5, seed=2))
    m = ScenarioStore(tmp_path / "s").manifest
    assert m["group"].tolist() == ["f0", "f1", "f2", "f3"]
    assert sorted(m["split"]) == ["train", "train", "val", "val"]


def test_sumo_group_is_the_simulation_and_a_group_split_never_shares_one(sumo_store):
    store = ScenarioStore(sumo_store)  # seed 0, one network: its windows come from several simulations
    m = store.manifest
    expected = [f"sumo_{net}_0_{split}_{sim}" for net, split, sim in zip(m["map_name"], m["split"], m["sumo_sim"])]
    assert m["group"].tolist() == expected
    listed = {(s["split"], int(s["index"])): s["group"] for s in store.schema["sumo"]["simulations"]}
    assert m["group"].tolist() == [listed[(sp, int(i))] for sp, i in zip(m["split"], m["sumo_sim"])]
    assert m["map_name"].nunique() == 1 and m["group"].nunique() >= 4  # the group is not the map
    assert (m.groupby("group")["split"].nunique() == 1).all()  # train and val simulate apart
    for seed in range(3):  # a re-split by group keeps every simulation on one side
        split = pd.Series(assign_splits(m, SplitSpec(0.3, "group", seed=seed)), index=m.index)
        assert set(split) == {"train", "val"}
        assert (split.groupby(m["group"]).nunique() == 1).all()


def test_stride_is_checked_once_at_the_import(tmp_path):
    with pytest.raises(ScenarioNetError, match="stride must be > 0 s, got 0"):
        import_scenarionet_dir(_sn_dir(tmp_path, ("a",)), tmp_path / "s", stride_s=0.0, progress=False)
    assert not (tmp_path / "s").exists()
