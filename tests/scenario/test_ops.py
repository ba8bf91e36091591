"""`data split`, `data merge`, `data filter`: byte-identical fields, kept columns, clear errors, atomic output."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from gradcurriculum.cli import app
from gradcurriculum.scenario.contract import FIELDS
from gradcurriculum.scenario.ops import MERGED_FROM
from gradcurriculum.scenario.splits import SplitSpec, assign_splits
from gradcurriculum.scenario.store import ScenarioStore, write_store
from scenes import make_items

runner = CliRunner()


def invoke(*args, code=0):
    r = runner.invoke(app, ["data", *map(str, args)])
    assert r.exit_code == code, r.output + (repr(r.exception) if r.exception and code == 0 else "")
    return r


@pytest.fixture
def logs_store(tmp_path):
    """12 windows of 4 logs (3 each), all 'train', with an extra manifest column."""
    items = make_items(12, seed=1)
    for i, (_, meta) in enumerate(items):
        meta["group"] = f"log{i // 3}"
        meta["weather"] = ["dry", "rain"][i % 2]
    return write_store(tmp_path / "logs", items)


def _fields_equal(a: ScenarioStore, rows_a, b: ScenarioStore, rows_b) -> bool:
    return all(np.array_equal(a.arrays[f.name][rows_a], b.arrays[f.name][rows_b]) for f in FIELDS)


def test_split_by_group_keeps_bytes_and_columns_and_changes_hash(logs_store, tmp_path):
    r = invoke("split", logs_store, "--out", tmp_path / "split", "--val-fraction", 0.25, "--by", "log", "--seed", 3)
    src, out = ScenarioStore(logs_store), ScenarioStore(tmp_path / "split")
    assert "wrote 12 scenarios" in r.output
    assert out.manifest["split"].tolist() == list(assign_splits(src.manifest, SplitSpec(0.25, "group", 3)))
    assert out.manifest.groupby("group")["split"].nunique().max() == 1  # no log on both sides
    assert set(out.manifest["split"]) == {"train", "val"}
    assert _fields_equal(src, slice(None), out, slice(None))
    pd.testing.assert_frame_equal(src.manifest.drop(columns="split"), out.manifest.drop(columns="split"))
    assert out.content_hash != src.content_hash
    assert out.schema["derived"]["split"] == {"val_fraction": 0.25, "by": "log", "seed": 3}
    # in place, with --overwrite
    invoke("split", logs_store, "--out", logs_store, "--val-fraction", 0.5, "--overwrite")
    assert (ScenarioStore(logs_store).manifest["split"] == "val").sum() >= 6


def test_split_refusals(logs_store, tmp_path):
    r = invoke("split", logs_store, "--out", tmp_path / "x", "--val-fraction", 1.0, code=2)
    assert "--val-fraction" in r.output and "(0, 1)" in r.output
    r = invoke("split", logs_store, "--out", tmp_path / "x", "--val-fraction", 0.2, "--by", "city", code=2)
    assert "--by" in r.output and "'city'" in r.output
    r = invoke("split", logs_store, "--out", tmp_path / "x", "--val-fraction", 0.2, "--by", "map", code=2)
    assert r.output.startswith("error: ") and "1 map_name value(s)" in r.output and "logs" in r.output
    r = invoke("split", logs_store, "--out", logs_store, "--val-fraction", 0.2, code=2)
    assert "not empty" in r.output
    assert not (tmp_path / "x").exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_merge_records_sources_fills_missing_columns(logs_store, tmp_path):
    other_items = make_items(5, seed=7, split="val")
    other = write_store(tmp_path / "other", other_items)
    invoke("merge", logs_store, other, "--out", tmp_path / "merged")
    a, b, m = ScenarioStore(logs_store), ScenarioStore(other), ScenarioStore(tmp_path / "merged")
    assert len(m) == 17
    assert m.scenario_ids.tolist() == [*a.scenario_ids, *b.scenario_ids]
    assert m.manifest[MERGED_FROM].tolist() == [str(logs_store)] * 12 + [str(other)] * 5
    assert m.manifest["weather"].iloc[:12].tolist() == a.manifest["weather"].tolist()
    assert m.manifest["weather"].iloc[12:].isna().all()
    assert _fields_equal(a, slice(None), m, slice(0, 12)) and _fields_equal(b, slice(None), m, slice(12, 17))
    assert m.schema["derived"]["sources"][1]["content_hash"] == b.content_hash


def test_merge_refuses_duplicate_ids_and_bad_stores(logs_store, tmp_path):
    r = invoke("merge", logs_store, logs_store, "--out", tmp_path / "m", code=2)
    sid = ScenarioStore(logs_store).scenario_ids[0]
    assert f"scenario_id '{sid}' is in both {logs_store} and {logs_store}" in r.output
    r = invoke("merge", logs_store, tmp_path / "nowhere", "--out", tmp_path / "m", code=2)
    assert str(tmp_path / "nowhere") in r.output
    r = invoke("merge", logs_store, "--out", tmp_path / "m", code=2)
    assert "at least two stores" in r.output
    assert not (tmp_path / "m").exists()


def test_merge_of_stores_with_conflicting_column_types(tmp_path):
    a_items, b_items = make_items(2, seed=1), make_items(2, seed=2)
    for _, meta in a_items:
        meta["lap"] = 1
    for _, meta in b_items:
        meta["lap"] = "first"
    a, b = write_store(tmp_path / "a", a_items), write_store(tmp_path / "b", b_items)
    invoke("merge", a, b, "--out", tmp_path / "m")
    assert ScenarioStore(tmp_path / "m").manifest["lap"].tolist() == ["1", "1", "first", "first"]


def test_filter_types_split_limit_in_store_order(small_store, tmp_path):
    path, items = small_store
    invoke("filter", path, "--out", tmp_path / "f", "--types", "b", "--split", "train", "--limit", 4)
    f, src = ScenarioStore(tmp_path / "f"), ScenarioStore(path)
    expected = [i for i, (_, m) in enumerate(items) if m["scenario_type"] == "b" and m["split"] == "train"][:4]
    assert f.scenario_ids.tolist() == src.scenario_ids[expected].tolist()
    assert _fields_equal(src, expected, f, slice(None))
    r = invoke("filter", path, "--out", tmp_path / "g", "--types", "zebra", code=2)
    assert "zebra" in r.output and "scenario_type" in r.output
    r = invoke("filter", path, "--out", tmp_path / "g", "--split", "validation", code=2)
    assert "--split" in r.output and "'validation'" in r.output
    r = invoke("filter", path, "--out", tmp_path / "g", "--limit", 0, code=2)
    assert "--limit" in r.output
    r = invoke("filter", path, "--out", tmp_path / "g", "--split", "test", code=2)
    assert "no scenario matches" in r.output and not (tmp_path / "g").exists()


def test_out_of_range_options_are_refused_by_the_cli(tmp_path, small_store):
    out = str(tmp_path / "s")
    cases = [
        (["synth", "--out", out, "--train", "-1"], "--train"),
        (["synth", "--out", out, "--val", "-3"], "--val"),
        (["synth", "--out", out, "--workers", "0"], "--workers"),
        (["import-npz", str(tmp_path), "--out", out, "--workers", "0"], "--workers"),
        (["import-npz", str(tmp_path), "--out", out, "--val-fraction", "0"], "--val-fraction"),
        (["import-scenarionet", str(tmp_path), "--out", out, "--split", "dev"], "--split"),
        (["import-av2", str(tmp_path), "--out", out, "--val-fraction", "1.2"], "--val-fraction"),
        (["import-av2", str(tmp_path), "--out", out, "--by", "city"], "--by"),
        (["import-nuplan", "--db", str(tmp_path), "--maps", str(tmp_path), "--out", out, "--limit", "0"], "--limit"),
        (["import-nuplan", "--db", str(tmp_path), "--maps", str(tmp_path), "--out", out, "--split", "x"], "--split"),
    ]
    for args, option in cases:
        r = runner.invoke(app, ["data", *args])
        assert r.exit_code == 2 and option in r.output, (args, r.output)
        assert not (tmp_path / "s").exists()


def test_val_fraction_and_split_are_exclusive(tmp_path):
    r = invoke("import-scenarionet", tmp_path, "--out", tmp_path / "s", "--split", "val", "--val-fraction", 0.2,
               code=2)
    assert "error: --val-fraction and --split are exclusive" in r.output
    r = invoke("import-npz", tmp_path, "--out", tmp_path / "s", "--split-from-subdirs", "--val-fraction", 0.2, code=2)
    assert "--val-fraction and --split-from-subdirs are exclusive" in r.output


def test_show_is_atomic(small_store, tmp_path, monkeypatch):
    path, _ = small_store
    out = tmp_path / "fig.png"
    invoke("show", path, "--out", out)
    before = out.read_bytes()
    import gradcurriculum.scenario.plot as plot

    def half_then_fail(sample, target, title=None):
        with open(target, "wb") as fh:
            fh.write(b"\x89PNG half")
        raise RuntimeError("draw failed")

    monkeypatch.setattr(plot, "save_scenario_figure", half_then_fail)
    r = runner.invoke(app, ["data", "show", str(path), "--out", str(out)])
    assert r.exit_code != 0 and isinstance(r.exception, RuntimeError)
    assert out.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    r = invoke("show", path, "--out", tmp_path / "fig.xyz", code=2)
    assert "unknown image suffix '.xyz'" in r.output and not (tmp_path / "fig.xyz").exists()


def test_info_reports_groups(logs_store):
    info = json.loads(invoke("info", logs_store, "--json").output)
    assert info["num_groups"] == 4 and info["extra_columns"] == ["weather"]


def test_progress_switch_on_synth_and_imports(small_store, tmp_path, short_sumo):
    for flag, shown in (("--progress", True), ("--no-progress", False)):
        # Seed 3: the first simulation of each split gives its window (two short simulations in all).
        r = invoke("synth", "--out", tmp_path / flag, "--train", 1, "--val", 1, "--seed", 3, "--net", short_sumo,
                   "--workers", 1, flag)
        assert ("sumo train" in r.output) is shown, r.output
    invoke("export-npz", small_store[0], "--out", tmp_path / "npz")
    for flag, shown in (("--progress", True), ("--no-progress", False)):
        r = invoke("import-npz", tmp_path / "npz", "--out", tmp_path / f"npz{flag}", "--split-from-subdirs",
                   "--workers", 1, flag)
        assert ("import npz" in r.output) is shown, r.output


def test_import_with_val_fraction_splits_by_group(small_store, tmp_path):
    invoke("export-npz", small_store[0], "--out", tmp_path / "npz")
    invoke("import-npz", tmp_path / "npz" / "train", "--out", tmp_path / "s", "--val-fraction", 0.25,
           "--split-seed", 5, "--workers", 1, "--no-progress")
    store = ScenarioStore(tmp_path / "s")
    assert store.manifest["split"].tolist() == list(assign_splits(store.manifest, SplitSpec(0.25, seed=5)))
    assert (store.manifest["split"] == "val").sum() == 3  # one file per group: 25 % of 12


def test_import_nuplan_forwards_split_spec_and_progress(tmp_path, monkeypatch):
    """The verb's wiring only (tests/nuplan converts real-format logs): what reaches import_nuplan."""
    import types

    import gradcurriculum.scenario.sources.nuplan as nuplan

    seen = {}

    def fake(db, maps, out, **kwargs):
        seen.update(kwargs)
        return types.SimpleNamespace(skipped=[], written=0, logs=0, candidates=0, selected=0, by_type={})

    monkeypatch.setattr(nuplan, "import_nuplan", fake)
    base = ["import-nuplan", "--db", tmp_path, "--maps", tmp_path, "--out", tmp_path / "s"]
    invoke(*base, "--val-fraction", 0.2, "--by", "log", "--split-seed", 4, "--no-progress")
    assert seen["split_spec"] == SplitSpec(0.2, "log", 4) and seen["progress"] is False and seen["split"] == "train"
    invoke(*base, "--split", "val")
    assert seen["split_spec"] is None and seen["progress"] is True and seen["split"] == "val"
