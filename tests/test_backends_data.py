"""The data verbs and the closed loop give the same output on ``--backend ray`` as on ``--backend local``.

Each test runs one verb twice, on the local pool and on the module's local Ray instance (the
``local_ray`` fixture), at the same workers and one torch thread per task, and compares what
was written: every file of the two stores byte for byte, or the closed loop's per-scenario
table (ids and every metric column; it has no timing fields). A spy on the module's
``task_map`` checks that each run really went to the backend it was asked for, so a backend
option that was silently dropped fails here instead of comparing local with local.
"""

from __future__ import annotations

import functools
import importlib
import json
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from gradcurriculum.cli import app
from scenes import SUMO_NET

runner = CliRunner()


@pytest.fixture
def backends_used(monkeypatch):
    """Record the backend of every ``task_map`` a module opens (in this, the driver, process)."""
    seen: list[str] = []

    def spy(module: str) -> None:
        mod = importlib.import_module(module)
        real = mod.task_map

        @functools.wraps(real)
        def recording(backend="local", *args, **kwargs):
            seen.append(backend)
            return real(backend, *args, **kwargs)

        monkeypatch.setattr(mod, "task_map", recording)

    return spy, seen


def store_files(root: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(root.iterdir())}


def assert_same_store(a: Path, b: Path) -> None:
    fa, fb = store_files(a), store_files(b)
    assert sorted(fa) == sorted(fb)
    assert {"manifest.parquet", "schema.json", "ego_past.npy"} <= set(fa)
    differ = [name for name in fa if fa[name] != fb[name]]
    assert not differ, f"files differ between backends: {differ}"


def synth(out: Path, backend: str, *extra: str) -> None:
    r = runner.invoke(app, ["data", "synth", "--out", str(out), "--workers", "2", "--backend", backend,
                            "--no-progress", *extra])
    assert r.exit_code == 0, r.output


def test_synth_is_byte_identical_on_ray(local_ray, tmp_path, backends_used):
    spy, seen = backends_used
    spy("gradcurriculum.sim.sumo.source")
    # On the small test network at the default recording length (a Ray worker imports the module afresh,
    # so RECORD_S cannot be patched here): 30 train windows at most 3 per simulation, 10 or more
    # simulations in flight on both backends.
    args = ("--train", "30", "--val", "10", "--seed", "1", "--net", str(SUMO_NET))
    synth(tmp_path / "local", "local", *args)
    local_maps = list(seen)
    synth(tmp_path / "ray", "ray", *args)
    assert local_maps and set(local_maps) == {"local"}, "every task map of the local run on the local pool"
    assert set(seen[len(local_maps):]) == {"ray"}, "every task map of the Ray run on Ray"
    assert_same_store(tmp_path / "local", tmp_path / "ray")
    schema = json.loads((tmp_path / "ray" / "schema.json").read_text())
    assert schema["sumo"]["train"] == 30 and schema["num_scenarios"] == 40
    assert len({s["group"] for s in schema["sumo"]["simulations"] if s["split"] == "train"}) >= 10

    # The SUMO closed loop (one task per simulation, live SUMO in the worker when reactive) on both backends.
    from gradcurriculum.closedloop import ConstantVelocityPlanner, evaluate_scenarios, scenarios_from_store

    seen.clear()
    spy("gradcurriculum.closedloop.sumo_loop")
    scen = scenarios_from_store(tmp_path / "ray", "val", limit=4)
    assert len({sc.group for sc in scen}) > 1, "several simulations: several tasks"
    res = {b: evaluate_scenarios(scen, ConstantVelocityPlanner(), "reactive", 2.0, workers=2, progress=False,
                                 backend=b) for b in ("local", "ray")}
    assert res["local"].rows["scenario_id"].tolist() == [sc.scenario_id for sc in scen]
    pd.testing.assert_frame_equal(res["local"].rows, res["ray"].rows)
    assert res["local"].meta == res["ray"].meta and res["ray"].meta["engine"] == "sumo"
    assert seen == ["local", "ray"]


def test_import_scenarionet_is_byte_identical_on_ray(local_ray, tmp_path, backends_used):
    import sys

    sys.path.insert(0, str(Path(__file__).parent / "sources"))
    from sourcedata import sn_scenario, write_pickle

    spy, seen = backends_used
    spy("gradcurriculum.scenario.sources._import")
    src = tmp_path / "sn"
    for sid, rate in (("a", 10.0), ("b", 2.0), ("c", 10.0)):
        write_pickle(src / f"{sid}.pkl", sn_scenario(sid=sid, duration_s=14.0, rate_hz=rate))
    for backend in ("local", "ray"):
        r = runner.invoke(app, ["data", "import-scenarionet", str(src), "--out", str(tmp_path / backend),
                                "--stride", "2", "--workers", "2", "--backend", backend, "--no-progress"])
        assert r.exit_code == 0, r.output
        assert "imported 9 scenarios from 3 inputs" in r.output  # 3 windows of 10 s at 2 s stride in 14 s each
    assert seen == ["local", "ray"]
    assert_same_store(tmp_path / "local", tmp_path / "ray")


@pytest.fixture(scope="module")
def loop_store(sumo_store):
    return sumo_store  # the session's SUMO store (10 val windows), read only


def test_closed_loop_table_is_identical_on_ray(local_ray, loop_store, tmp_path, backends_used):
    """A reference planner and a (random) GameFormer on six windows: non-reactive three chunks of two
    scenarios on two workers, reactive one task per simulation."""
    from gradcurriculum.closedloop import (
        ConstantVelocityPlanner,
        GameFormerPlanner,
        evaluate_scenarios,
        scenarios_from_store,
    )
    from gradcurriculum.planner.model import build_model

    spy, seen = backends_used
    spy("gradcurriculum.closedloop.sumo_loop")
    scen = scenarios_from_store(loop_store, "val", limit=6)
    planners = (ConstantVelocityPlanner(), GameFormerPlanner(build_model("tiny", dropout=0.0)))
    runs = [(planner, agents) for planner in planners for agents in ("nonreactive", "reactive")]
    for planner, agents in runs:
        res = {b: evaluate_scenarios(scen, planner, agents, 2.0, workers=2, progress=False, batch_size=2,
                                     backend=b) for b in ("local", "ray")}
        local, ray = res["local"].rows, res["ray"].rows
        assert local["scenario_id"].tolist() == [sc.scenario_id for sc in scen]
        pd.testing.assert_frame_equal(local, ray)
        assert res["local"].aggregate == res["ray"].aggregate and res["local"].meta == res["ray"].meta
    assert seen == ["local", "ray"] * len(runs)


def test_closed_loop_cli_backend_option(local_ray, loop_store, tmp_path, backends_used):
    spy, seen = backends_used
    spy("gradcurriculum.closedloop.sumo_loop")
    outs = {}
    for backend in ("local", "ray"):
        rows = tmp_path / f"{backend}.parquet"
        r = runner.invoke(app, ["evaluate-closed-loop", "--data", str(loop_store), "--planner", "constant-velocity",
                                "--horizon", "2", "--workers", "2", "--backend", backend, "--device", "cpu",
                                "--rows", str(rows), "--json"])
        assert r.exit_code == 0, r.output
        outs[backend] = json.loads(r.output)
        assert outs[backend]["device"] == "cpu"
    assert seen == ["local", "ray"]
    rows = {b: pd.read_parquet(tmp_path / f"{b}.parquet") for b in ("local", "ray")}
    pd.testing.assert_frame_equal(rows["local"], rows["ray"])
    assert outs["local"] == outs["ray"]
    r = runner.invoke(app, ["evaluate-closed-loop", "--data", str(loop_store), "--planner", "expert",
                            "--backend", "dask"])
    assert r.exit_code == 2 and "'dask' is not one of local, ray" in r.output
