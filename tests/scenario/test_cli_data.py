"""The `gradcurriculum data` verbs through Typer's CliRunner."""

import json

import numpy as np
from typer.testing import CliRunner

from gradcurriculum.cli import app
from gradcurriculum.scenario.store import ScenarioStore

runner = CliRunner()


def test_info_json_counts_and_hash(small_store):
    path, items = small_store
    result = runner.invoke(app, ["data", "info", str(path), "--json", "--verify"])
    assert result.exit_code == 0, result.output
    info = json.loads(result.output)
    assert info["by_split"] == {"train": 12, "val": 4}
    assert info["by_type"]["train"] == {"a": 6, "b": 6}
    assert info["content_hash_verified"] is True
    expected = np.mean([s["neighbors_valid"].sum() for s, _ in items])
    assert abs(info["validity"]["neighbors_per_scenario_mean"] - expected) < 1e-9


def test_info_detects_tampering(small_store):
    path, _ = small_store
    arr = np.load(path / "lanes.npy", mmap_mode="r+")
    arr[0, 0, 0, 0] += 1.0
    arr.flush()
    del arr
    info = json.loads(runner.invoke(app, ["data", "info", str(path), "--json", "--verify"]).output)
    assert info["content_hash_verified"] is False


def test_info_table_and_bad_store(small_store, tmp_path):
    result = runner.invoke(app, ["data", "info", str(small_store[0])])
    assert result.exit_code == 0 and "content hash" in result.output and "train=12" in result.output
    bad = runner.invoke(app, ["data", "info", str(tmp_path / "nowhere")])
    assert bad.exit_code == 2 and "schema.json is missing" in bad.output


def test_export_import_round_trip_via_cli(small_store, tmp_path):
    path, _ = small_store
    r = runner.invoke(app, ["data", "export-npz", str(path), "--out", str(tmp_path / "npz")])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["data", "import-npz", str(tmp_path / "npz"), "--out", str(tmp_path / "back"),
                            "--split-from-subdirs", "--workers", "1"])
    assert r.exit_code == 0, r.output
    assert "imported 16 scenarios" in r.output
    assert ScenarioStore(tmp_path / "back").manifest["split"].value_counts().to_dict() == {"train": 12, "val": 4}
    again = runner.invoke(app, ["data", "import-npz", str(tmp_path / "npz"), "--out", str(tmp_path / "back"),
                                "--split-from-subdirs"])
    assert again.exit_code == 2 and "not empty" in again.output


def test_import_bad_file_message_and_skip(small_store, tmp_path):
    path, _ = small_store
    runner.invoke(app, ["data", "export-npz", str(path), "--out", str(tmp_path / "npz")])
    victim = sorted((tmp_path / "npz" / "train").glob("*.npz"))[0]
    victim.write_bytes(b"junk")
    r = runner.invoke(app, ["data", "import-npz", str(tmp_path / "npz" / "train"), "--out", str(tmp_path / "s")])
    assert r.exit_code == 2 and victim.name in r.output and not (tmp_path / "s").exists()
    r = runner.invoke(app, ["data", "import-npz", str(tmp_path / "npz" / "train"), "--out", str(tmp_path / "s"),
                            "--skip-invalid"])
    assert r.exit_code == 0 and f"skipped: {victim}" in r.output and "skipped 1" in r.output


def test_show_writes_png(small_store, tmp_path):
    path, items = small_store
    sid = items[3][1]["scenario_id"]
    out = tmp_path / "fig.png"
    r = runner.invoke(app, ["data", "show", str(path), "--id", sid, "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    r = runner.invoke(app, ["data", "show", str(path), "--id", "missing-id", "--out", str(out)])
    assert r.exit_code == 2 and "missing-id" in r.output
