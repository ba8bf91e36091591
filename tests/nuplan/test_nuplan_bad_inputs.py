"""nuPlan: malformed .db / .gpkg through the CLI, the store and --npz-out published together, group and split."""

import os
import shutil
import sqlite3
from dataclasses import replace

import nuplan_fixtures as fx
import pytest
from typer.testing import CliRunner

from gradcurriculum.cli import app
from gradcurriculum.scenario.sources.nuplan import NuPlanImportError, import_nuplan
from gradcurriculum.scenario.sources.nuplan import convert as nuplan_convert
from gradcurriculum.scenario.splits import SplitSpec
from gradcurriculum.scenario.store import ScenarioStore

pytest.importorskip("pyproj")
runner = CliRunner()
GOOD = "2021.05.12.22.00.38_veh-35_01008_01518"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuplan_bad")
    return {"db": fx.write_log_db(root / "logs" / f"{GOOD}.db"), "db2": fx.write_log_db(
        root / "logs2" / "b.db", replace(fx.LogSpec(name="b"))), "maps": fx.write_maps_root(root / "maps")}


def _sql(db, *statements):
    conn = sqlite3.connect(db)
    for s in statements:
        conn.execute(s)
    conn.commit()
    conn.close()


DB_CASES = {
    "truncated": (lambda p: p.write_bytes(p.read_bytes()[:3000]), "not a nuPlan log"),
    "text in ego_pose.x": (lambda p: _sql(p, "UPDATE ego_pose SET x = 'far' WHERE rowid = 3"),
                           "table 'ego_pose' column 'x'"),
    "blob in lidar_pc.timestamp": (lambda p: _sql(p, "UPDATE lidar_pc SET timestamp = x'00ff' WHERE rowid = 2"),
                                   "table 'lidar_pc' column 'timestamp'"),
    "text in lidar_box.vx": (lambda p: _sql(p, "UPDATE lidar_box SET vx = 'fast'"), "table 'lidar_box' column 'vx'"),
    "text in traffic light connector": (lambda p: _sql(p, "UPDATE traffic_light_status SET lane_connector_id = 'c'"),
                                        "table 'traffic_light_status' column 'lane_connector_id'"),
    "missing column": (lambda p: _sql(p, "ALTER TABLE ego_pose DROP COLUMN vx"), "table 'ego_pose' lacks columns"),
    "missing table": (lambda p: _sql(p, "DROP TABLE scenario_tag"), "missing tables ['scenario_tag']"),
}


def _one_error(r, out, *needles):
    assert r.exit_code == 2, r.output
    assert isinstance(r.exception, SystemExit), r.exception
    errors = [line for line in r.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in r.output, r.output
    for n in needles:
        assert n in errors[0], (n, errors[0])
    assert not out.exists() and not list(out.parent.glob(f".{out.name}*"))
    return errors[0]


def _cli(dbs, maps, out, *extra):
    args = ["data", "import-nuplan", "--maps", str(maps), "--out", str(out), "--workers", "1", "--no-progress"]
    for db in dbs:
        args += ["--db", str(db)]
    return runner.invoke(app, [*args, *extra])


@pytest.mark.parametrize("case", list(DB_CASES))
def test_bad_log_db(world, tmp_path, case):
    spoil, needle = DB_CASES[case]
    bad = tmp_path / "zz_bad.db"
    shutil.copy(world["db"], bad)
    spoil(bad)
    out = tmp_path / "store"
    _one_error(_cli([world["db"], bad], world["maps"], out), out, "zz_bad.db", needle)
    r = _cli([world["db"], bad], world["maps"], out, "--skip-invalid")
    assert r.exit_code == 0, r.output
    assert "skipped: " in r.output and "zz_bad.db" in r.output
    assert set(ScenarioStore(out).manifest["log_name"]) == {GOOD}


GPKG_CASES = {
    "truncated": (lambda p: p.write_bytes(p.read_bytes()[:4096]), "map.gpkg"),
    "text fid": (lambda p: _sql(p, "UPDATE lane_connectors SET exit_lane_fid = 'up'"),
                 "layer 'lane_connectors' fid"),
}


@pytest.mark.parametrize("case", list(GPKG_CASES))
def test_bad_map_gpkg(world, tmp_path, case):
    spoil, needle = GPKG_CASES[case]
    maps = tmp_path / "maps"
    shutil.copytree(world["maps"], maps)
    spoil(next(maps.rglob("map.gpkg")))
    out = tmp_path / "store"
    line = _one_error(_cli([world["db"]], maps, out), out, "map.gpkg", needle)
    assert "exit_lane_fid" in line or case == "truncated"


def test_store_and_npz_are_published_together(world, tmp_path, monkeypatch):
    """A failure while publishing the .npz leaves neither (the old store, with --overwrite, stays as it was)."""
    out, npz = tmp_path / "store", tmp_path / "npz"
    import_nuplan(world["db"], world["maps"], out, npz_out=npz, per_type=1, limit=1, progress=False)
    old_hash = ScenarioStore(out).content_hash
    old_npz = sorted(p.name for p in npz.iterdir())

    real_replace = os.replace

    def fail_on_npz(src, dst):
        if os.fspath(dst) == os.fspath(npz) and os.path.basename(src).startswith(".npz.tmp-"):
            raise OSError("disk full")
        return real_replace(src, dst)

    monkeypatch.setattr(nuplan_convert.os, "replace", fail_on_npz)
    with pytest.raises(OSError, match="disk full"):
        import_nuplan(world["db"], world["maps"], out, npz_out=npz, overwrite=True, progress=False)
    assert ScenarioStore(out).content_hash == old_hash  # not the new 4-scenario store
    assert sorted(p.name for p in npz.iterdir()) == old_npz
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["npz", "store"]  # no temporaries left

    # a failure during conversion: neither the store nor the npz directory appears
    def broken(*a, **k):
        raise NuPlanImportError("boom")

    monkeypatch.setattr(nuplan_convert, "sample_to_npz_arrays", broken)
    with pytest.raises(NuPlanImportError, match="boom"):
        import_nuplan(world["db"], world["maps"], tmp_path / "s2", npz_out=tmp_path / "n2", progress=False)
    assert not (tmp_path / "s2").exists() and not (tmp_path / "n2").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["npz", "store"]

    with pytest.raises(NuPlanImportError, match="separate directories"):
        import_nuplan(world["db"], world["maps"], tmp_path / "s3", npz_out=tmp_path / "s3" / "npz", progress=False)


def test_group_is_the_log_and_split_on_import_keeps_logs_whole(world, tmp_path):
    out, npz = tmp_path / "store", tmp_path / "npz"
    import_nuplan([world["db"], world["db2"]], world["maps"], out, npz_out=npz, progress=False,
                  split_spec=SplitSpec(0.5, "log", seed=0))
    m = ScenarioStore(out).manifest
    assert sorted(set(m["group"])) == sorted(["b", GOOD]) and (m["group"] == m["log_name"]).all()
    assert (m.groupby("group")["split"].nunique() == 1).all() and set(m["split"]) == {"train", "val"}
    for split in ("train", "val"):  # the .npz files follow the split, one subdirectory each
        want = sorted(f"{r.map_name}_{r.token}.npz" for r in m[m["split"] == split].itertuples())
        assert sorted(p.name for p in (npz / split).iterdir()) == want
