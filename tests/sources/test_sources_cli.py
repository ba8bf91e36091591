"""`gradcurriculum data import-scenarionet` / `import-av2` through typer's CliRunner."""

from sourcedata import av2_frames, sn_scenario, write_av2_dir, write_pickle
from typer.testing import CliRunner

from gradcurriculum.cli import app
from gradcurriculum.scenario.store import ScenarioStore

runner = CliRunner()


def test_import_scenarionet_with_stride_workers_and_skip_invalid(tmp_path):
    src = tmp_path / "sn"
    write_pickle(src / "a.pkl", sn_scenario(sid="a", duration_s=14.0))
    write_pickle(src / "b.pkl", sn_scenario(sid="b", duration_s=14.0, rate_hz=2.0))
    out = tmp_path / "store"
    r = runner.invoke(app, ["data", "import-scenarionet", str(src), "--out", str(out), "--stride", "2",
                            "--workers", "2"])
    assert r.exit_code == 0, r.output
    assert "imported 6 scenarios from 2 inputs" in r.output
    m = ScenarioStore(out).manifest
    assert m["scenario_id"].tolist() == [f"{s}_t{t}.0s" for s in "ab" for t in (0, 2, 4)]
    assert m["source_rate_hz"].tolist() == [10.0] * 3 + [2.0] * 3

    bad = sn_scenario(sid="c")
    bad["metadata"]["sdc_id"] = "ghost"
    write_pickle(src / "c.pkl", bad)
    r = runner.invoke(app, ["data", "import-scenarionet", str(src), "--out", str(out), "--overwrite"])
    assert r.exit_code == 2 and "c.pkl" in r.output and "metadata.sdc_id" in r.output
    assert len(ScenarioStore(out)) == 6  # the old store is untouched
    r = runner.invoke(app, ["data", "import-scenarionet", str(src), "--out", str(out), "--overwrite",
                            "--skip-invalid", "--workers", "1"])
    assert r.exit_code == 0, r.output
    assert "skipped: " in r.output and "c.pkl" in r.output and "imported 2 scenarios" in r.output
    r = runner.invoke(app, ["data", "import-scenarionet", str(src), "--out", str(out)])
    assert r.exit_code == 2 and "--overwrite" in r.output


def test_import_av2_and_its_errors(tmp_path):
    root = tmp_path / "av2"
    write_av2_dir(root, sid="s1")
    write_av2_dir(root, sid="s2")
    out = tmp_path / "store"
    r = runner.invoke(app, ["data", "import-av2", str(root), "--out", str(out), "--workers", "2"])
    assert r.exit_code == 0, r.output
    assert ScenarioStore(out).manifest["scenario_id"].tolist() == ["s1", "s2"]
    write_av2_dir(root, sid="s3", df=av2_frames("s3").drop(columns=["heading"]))
    r = runner.invoke(app, ["data", "import-av2", str(root), "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "scenario_s3.parquet" in r.output and "heading" in r.output
    assert not (tmp_path / "x").exists()
    r = runner.invoke(app, ["data", "import-av2", str(root), "--out", str(tmp_path / "x"), "--skip-invalid"])
    assert r.exit_code == 0 and "skipped: " in r.output and "imported 2 scenarios" in r.output
    r = runner.invoke(app, ["data", "import-av2", str(tmp_path / "nowhere"), "--out", str(tmp_path / "y")])
    assert r.exit_code == 2 and "not a directory" in r.output
