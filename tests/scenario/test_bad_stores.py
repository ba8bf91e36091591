"""A corpus of malformed stores, generated from a good one: each is refused by the reader with a
StoreError naming the file and the key or column, and by ``data info`` with one ``error:`` line, exit 2."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from gradcurriculum.cli import app
from gradcurriculum.scenario.contract import MANIFEST_COLUMNS
from gradcurriculum.scenario.store import SCHEMA_KEYS, ScenarioStore, StoreError, write_store
from scenes import make_items

runner = CliRunner()


def _schema(root: Path, edit) -> None:
    path = root / "schema.json"
    schema = json.loads(path.read_text())
    edit(schema)
    path.write_text(json.dumps(schema))


def _manifest(root: Path, edit) -> None:
    path = root / "manifest.parquet"
    m = pd.read_parquet(path)
    m = edit(m)
    m.to_parquet(path, index=False)


def _drop_key(key):
    return lambda root: _schema(root, lambda s: s.pop(key))


def _drop_column(col):
    return lambda root: _manifest(root, lambda m: m.drop(columns=[col]))


def _set_column(col, values):
    def edit(m):
        m[col] = values(m)
        return m
    return lambda root: _manifest(root, edit)


def _truncate(name, keep=0.5):
    def go(root):
        p = root / name
        p.write_bytes(p.read_bytes()[: int(p.stat().st_size * keep)])
    return go


# (case, break the store, file named, fragments the message must hold)
CASES = [
    ("manifest missing", lambda r: (r / "manifest.parquet").unlink(), "manifest.parquet", ["missing"]),
    ("manifest not parquet", lambda r: (r / "manifest.parquet").write_bytes(b"junk" * 10), "manifest.parquet",
     ["cannot be read as a parquet manifest"]),
    ("manifest truncated", _truncate("manifest.parquet"), "manifest.parquet", ["cannot be read as a parquet manifest"]),
    ("schema not JSON", lambda r: (r / "schema.json").write_text("{not json"), "schema.json", ["not valid JSON"]),
    ("schema a list", lambda r: (r / "schema.json").write_text("[1, 2]"), "schema.json", ["expected a JSON object"]),
    *[(f"schema lacks {k}", _drop_key(k), "schema.json", [f"missing key(s) '{k}'"]) for k in SCHEMA_KEYS],
    ("num_scenarios a string", lambda r: _schema(r, lambda s: s.update(num_scenarios="6")), "schema.json",
     ["'num_scenarios'", "non-negative integer"]),
    ("fields spec altered", lambda r: _schema(r, lambda s: s["fields"]["lanes"].update(shape=[40, 50, 3])),
     "schema.json", ["fields.lanes"]),
    ("duplicate scenario ids",
     _set_column("scenario_id", lambda m: [m["scenario_id"][0]] * 2 + list(m["scenario_id"][2:])),
     "manifest.parquet", ["column 'scenario_id' repeats", "rows [0, 1]"]),
    *[(f"column {c} missing", _drop_column(c), "manifest.parquet", [f"missing required column(s) '{c}'"])
      for c in MANIFEST_COLUMNS if c != "group"],
    ("scenario_type not strings", _set_column("scenario_type", lambda m: range(len(m))), "manifest.parquet",
     ["column 'scenario_type' is int64", "expected strings"]),
    ("group not strings", _set_column("group", lambda m: [1.5] * len(m)), "manifest.parquet",
     ["column 'group' is float64"]),
    ("fewer rows than num_scenarios", lambda r: _manifest(r, lambda m: m.iloc[:-1]), "manifest.parquet",
     ["5 rows", "num_scenarios=6"]),
    ("unknown split", _set_column("split", lambda m: ["validation"] + list(m["split"][1:])), "manifest.parquet",
     ["column 'split' holds 'validation'", "train, val, test"]),
    ("field file truncated", _truncate("lanes.npy"), "lanes.npy", ["cannot be read as a .npy field"]),
]


@pytest.fixture
def good(tmp_path):
    return write_store(tmp_path / "store", make_items(4, seed=1) + make_items(2, seed=2, split="val"))


@pytest.mark.parametrize(("case", "corrupt", "file", "fragments"), CASES, ids=[c[0] for c in CASES])
def test_bad_store_is_one_clear_error(good, case, corrupt, file, fragments):
    ScenarioStore(good)  # the store was good before
    corrupt(good)
    with pytest.raises(StoreError) as info:
        ScenarioStore(good)
    msg = str(info.value)
    assert str(good / file) in msg or (file == "schema.json" and str(good) in msg), msg
    for frag in fragments:
        assert frag in msg, msg
    r = runner.invoke(app, ["data", "info", str(good)])
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert lines == [f"error: {msg}"], r.output
    assert "Traceback" not in r.output


def test_old_store_without_group_is_read_and_flagged(good):
    _drop_column("group")(good)
    store = ScenarioStore(good)
    assert store.group_missing and store.manifest["group"].tolist() == store.manifest["scenario_id"].tolist()
    r = runner.invoke(app, ["data", "info", str(good)])
    assert r.exit_code == 0, r.output
    assert "group column missing (written by an older version): each scenario is its own group" in r.output


def test_extra_columns_are_kept_and_reported(good):
    _set_column("weather", lambda m: ["rain"] * len(m))(good)
    _set_column("speed_limit_mps", lambda m: [13.9] * len(m))(good)
    store = ScenarioStore(good)
    assert store.extra_columns == ["weather", "speed_limit_mps"]
    r = runner.invoke(app, ["data", "info", str(good)])
    assert r.exit_code == 0 and "extra manifest columns: weather, speed_limit_mps" in r.output
    info = json.loads(runner.invoke(app, ["data", "info", str(good), "--json"]).output)
    assert info["extra_columns"] == ["weather", "speed_limit_mps"] and info["notes"] == []
