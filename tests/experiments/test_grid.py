"""The experiment grid end to end on the tiny preset: runs, scores, idempotence, failures, status."""

from __future__ import annotations

import json
import time

import numpy as np
import pandas as pd
import pytest
import torch
from typer.testing import CliRunner

from gradcurriculum.cli import app
from gradcurriculum.config import ConfigError
from gradcurriculum.experiments.grid import GridError, grid_status, load_grid_config, run_dir_of, run_grid
from gradcurriculum.scenario.store import write_store
from scenes import make_items

METHODS = ["uniform", "metadata", "tracin_proponents", "tracin_opponents", "loss_spl", "hybrid", "tracin_top20"]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return write_store(tmp_path_factory.mktemp("grid") / "store",
                       make_items(20, seed=1) + make_items(6, seed=2, split="val"))


def grid_cfg(store, out, *extra):
    return load_grid_config("tiny", [f"data={store}", f"out={out}", "seeds=[1,2]", "max_parallel=2",
                                     "progress=false", "train.epochs=2", *extra])


@pytest.fixture(scope="module")
def finished(store, tmp_path_factory):
    out = tmp_path_factory.mktemp("grid") / "g"
    cfg = grid_cfg(store, out, f"methods=[{','.join(METHODS)}]")
    return cfg, run_grid(cfg)


def test_every_run_done_and_tidy_results(finished):
    cfg, result = finished
    assert not result.failed, [o.error for o in result.failed]
    r = pd.read_parquet(result.out / "results.parquet")
    assert set(r.columns) >= {"method", "seed", "metric", "value", "best_epoch", "wall_time_s"}
    assert set(r["metric"]) == {"plan_ade", "plan_fde", "plan_ahe", "plan_fhe", "pred_ade", "pred_fde",
                                "pred_ade_top", "pred_fde_top", "val_loss"}
    assert len(r) == len(METHODS) * 2 * 9
    curves = pd.read_parquet(result.out / "curves.parquet")
    assert set(curves["epoch"]) == {1, 2}
    for name in ("tracin", "metadata", "hybrid", "loss"):  # loss: for the correlation table (SPL is online)
        assert (result.out / "scores" / f"{name}.parquet").exists()


def test_seed_pairing_across_methods(finished):
    cfg, result = finished
    first = {m: torch.load(run_dir_of(result.out, m, 1) / "checkpoints" / "epoch=01.ckpt", weights_only=True)
             for m in ("uniform", "metadata")}
    # Different weights after one epoch, but the runs started from the same initial weights:
    # the first epoch is uniform for every Eq. 3 curriculum (e_warm = 1), so epoch 1 is identical.
    a, b = (first[m]["state_dict"] for m in ("uniform", "metadata"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    lines = [json.loads(x) for x in (run_dir_of(result.out, "metadata", 1) / "metrics.jsonl").read_text().split("\n")
             if x]
    assert lines[0]["w_max"] == 1.0 and lines[1]["w_max"] > 1.0, "weights ramp after e_warm"


def test_top20_trains_on_a_fifth(finished):
    _, result = finished
    line = json.loads((run_dir_of(result.out, "tracin_top20", 1) / "metrics.jsonl").read_text().splitlines()[0])
    assert line["n_eff"] == pytest.approx(4.0)  # 20% of 20 training scenarios, weight 1 each


def test_tracin_directions_are_mirrored(finished):
    _, result = finished
    w = {}
    for m in ("tracin_proponents", "tracin_opponents"):
        w[m] = json.loads((run_dir_of(result.out, m, 1) / "metrics.jsonl").read_text().splitlines()[-1])
    assert w["tracin_proponents"]["w_mean"] + w["tracin_opponents"]["w_mean"] == pytest.approx(4.0)


def test_rerun_is_idempotent_and_recomputes_nothing(finished):
    """Deterministic, not timed: every run reports skipped, and no file a run, a score or the
    baselines wrote is touched (mtimes in ns)."""
    cfg, result = finished
    kept = [result.out / "baselines" / "metrics.json", result.out / "baselines" / "ridge.npz",
            *sorted((result.out / "scores").glob("*.parquet"))]
    for m in cfg.methods:
        for s in cfg.seeds:
            run = run_dir_of(result.out, m, s)
            kept += [run / "best.ckpt", run / "metrics.jsonl", run / "DONE", *sorted(run.glob("checkpoints/*.ckpt"))]
    before = [p.stat().st_mtime_ns for p in kept]
    again = run_grid(cfg)
    assert sorted((o.method, o.seed, o.status) for o in again.outcomes) == \
        sorted((m, s, "skipped") for m in cfg.methods for s in cfg.seeds)
    assert all(o.wall_s == 0.0 for o in again.outcomes), "a skipped run does no work"
    assert [p.stat().st_mtime_ns for p in kept] == before, "runs, scores and baselines are reused, not recomputed"
    pd.testing.assert_frame_equal(again.results, result.results)
    pd.testing.assert_frame_equal(again.baselines, result.baselines)


def _hand_cv_plan_ade(store_dir) -> float:
    """planADE of constant velocity over the val split, from the store's arrays (x = vx t, y = vy t)."""
    from gradcurriculum.scenario.store import ScenarioStore

    s = ScenarioStore(store_dir)
    val = s.gather(s.rows("val"))
    t = 0.1 * np.arange(1, 81)
    v = val["ego_past"][:, -1, 3:5].astype(np.float64)
    return float(np.hypot(v[:, None, 0] * t - val["ego_future"][..., 0],
                          v[:, None, 1] * t - val["ego_future"][..., 1]).mean())


def test_baselines_are_written_once_per_store_and_are_not_methods(finished, store):
    from gradcurriculum.scenario.store import ScenarioStore

    _, result = finished
    b = pd.read_parquet(result.out / "baselines.parquet")
    assert list(b.columns) == ["baseline", "metric", "value"]
    assert set(b["baseline"]) == {"constant_velocity", "constant_acceleration", "route_following", "ridge"}
    assert set(b["metric"]) == {"plan_ade", "plan_fde", "plan_ahe", "plan_fhe", "pred_ade", "pred_fde",
                                "pred_ade_top", "pred_fde_top"}
    doc = json.loads((result.out / "baselines" / "metrics.json").read_text())
    assert doc["content_hash"] == ScenarioStore(store).content_hash
    assert doc["info"]["ridge"]["num_train"] == 20 and doc["closed_loop"] is None  # a hand-made store: no sim
    value = b.set_index(["baseline", "metric"])["value"]
    assert value["constant_velocity", "plan_ade"] == pytest.approx(_hand_cv_plan_ade(store), abs=1e-5)
    assert value["ridge", "pred_ade"] == pytest.approx(doc["metrics"]["ridge"]["pred_ade_release"])
    results = pd.read_parquet(result.out / "results.parquet")
    assert set(results["method"]) == set(METHODS), "baselines never enter the results (nor the statistics)"


def test_baselines_of_another_store_are_recomputed(store, tmp_path):
    from gradcurriculum.experiments.grid import grid_baselines

    cfg = grid_cfg(store, tmp_path / "g")
    first = grid_baselines(cfg)
    record, ridge = tmp_path / "g" / "baselines" / "metrics.json", tmp_path / "g" / "baselines" / "ridge.npz"
    stamps = record.stat().st_mtime_ns, ridge.stat().st_mtime_ns
    pd.testing.assert_frame_equal(grid_baselines(cfg), first)
    assert (record.stat().st_mtime_ns, ridge.stat().st_mtime_ns) == stamps, "same store: reused"
    doc = json.loads(record.read_text())
    doc["content_hash"], doc["metrics"]["constant_velocity"]["plan_ade"] = "another store", 123.0
    record.write_text(json.dumps(doc))
    again = grid_baselines(cfg)
    assert json.loads(record.read_text())["content_hash"] != "another store"
    assert ridge.stat().st_mtime_ns != stamps[1], "the ridge is refitted too"
    pd.testing.assert_frame_equal(again, first)


def test_status_cli(finished):
    _, result = finished
    r = CliRunner().invoke(app, ["experiment", "status", str(result.out)])
    assert r.exit_code == 0 and f"{len(METHODS) * 2} done" in r.output


def test_failing_run_does_not_stop_the_grid(store, tmp_path):
    out = tmp_path / "g"
    cfg = grid_cfg(store, out, "methods=[uniform,metadata]")
    bad = run_dir_of(out, "metadata", 2)
    bad.mkdir(parents=True)
    (bad / "config.yaml").write_text("someone: else\n")  # not this run's directory: the trainer refuses it
    result = run_grid(cfg)
    assert [(o.method, o.seed) for o in result.failed] == [("metadata", 2)]
    assert {(m, s) for m, s in result.results[["method", "seed"]].drop_duplicates().itertuples(index=False)} == \
        {("uniform", 1), ("uniform", 2), ("metadata", 1)}
    status = grid_status(out).set_index(["method", "seed"])
    assert status.loc[("metadata", 2), "state"] == "failed"
    assert (bad / "config.yaml").read_text() == "someone: else\n", "the foreign directory is left alone"


def test_grid_dir_with_another_config_is_refused(finished):
    cfg, _ = finished
    with pytest.raises(GridError, match="w_max: 3.0 there, 5.0 asked"):
        run_grid(load_grid_config("tiny", [f"data={cfg.data}", f"out={cfg.out}", "seeds=[1,2]", "train.epochs=2",
                                           "w_max=5.0"]))


def test_bad_grid_configs(store, tmp_path):
    with pytest.raises(GridError, match="unknown method 'nope'"):
        grid_cfg(store, tmp_path, "methods=[uniform,nope]")
    with pytest.raises(ConfigError, match="unknown grid preset"):
        load_grid_config("huge", [])
    with pytest.raises(ConfigError, match="backend"):
        grid_cfg(store, tmp_path, "backend=slurm")


@pytest.mark.slow
def test_ray_backend_local_instance(store, tmp_path):
    pytest.importorskip("ray")
    result = run_grid(grid_cfg(store, tmp_path / "g", "methods=[uniform,metadata]", "backend=ray"))
    assert not result.failed and len(result.results) == 2 * 2 * 9
    assert np.isfinite(result.results["value"]).all()


@pytest.fixture(scope="module")
def report(finished, tmp_path_factory):
    from gradcurriculum.experiments.report import build_report

    _, result = finished
    return build_report(result.out, tmp_path_factory.mktemp("report") / "report")


def test_report_tables_figures_and_files(report):
    names = {t.name for t in report.tables}
    assert names == {"metrics", "per_seed_plan_ade", "comparisons_plan_ade", "score_correlations"}
    figs = {name for name, _, _ in report.figures}
    assert figs == {"heatmap", "scatter_tracin_metadata", "plan_ade_bar", "metrics_dots", "val_curves", "schedule",
                    "quadrant_examples"}
    for name in figs:
        assert (report.out / "figures" / f"{name}.png").exists() and (report.out / "figures" / f"{name}.pdf").exists()
    for t in names:
        assert (report.out / "tables" / f"{t}.tex").read_text().count("\\toprule") == 1
    md = (report.out / "report.md").read_text()
    assert "## Run inventory" in md and f"{len(METHODS) * 2} done" in md and "torch" in md
    table = (report.out / "tables" / "metrics.md").read_text()
    for name in ("constant velocity", "constant acceleration", "ridge"):
        row = next(ln for ln in table.splitlines() if ln.startswith(f"| baseline: {name} "))
        assert "**" not in row and "±" not in row
        assert f"| baseline: {name} " in md
    assert "reference planners (not methods)" in table and "not in the paired statistics" in table
    assert "baseline" not in (report.out / "tables" / "per_seed_plan_ade.md").read_text()
    assert "baseline" not in (report.out / "tables" / "comparisons_plan_ade.md").read_text()
    assert '<tr class="reference">' in (report.out / "report.html").read_text()
    assert "Dashed grey lines: the reference planners" in md
    corr = (report.out / "tables" / "score_correlations.md").read_text()
    assert "tracin" in corr and "metadata" in corr and "loss" in corr


def test_failed_baselines_are_recorded_and_leave_no_stale_table(store, tmp_path):
    from gradcurriculum.experiments.grid import baselines_or_failure

    cfg = grid_cfg(store, tmp_path / "g")
    table, error = baselines_or_failure(cfg)
    assert error is None and len(table) and (tmp_path / "g" / "baselines.parquet").exists()
    no_val = write_store(tmp_path / "no_val", make_items(12, seed=1))
    table, error = baselines_or_failure(grid_cfg(no_val, tmp_path / "g"))
    assert table.empty and "no scenarios in split 'val'" in error
    assert "no scenarios in split 'val'" in (tmp_path / "g" / "baselines" / "FAILED").read_text()
    assert not (tmp_path / "g" / "baselines.parquet").exists(), "the other store's table is gone"


def test_report_of_an_old_grid_without_baselines(finished, tmp_path):
    import shutil

    from gradcurriculum.experiments.report import build_report

    _, result = finished
    old = tmp_path / "old"
    old.mkdir()
    for name in ("results.parquet", "curves.parquet", "grid.yaml"):
        shutil.copy(result.out / name, old / name)
    rep = build_report(old, tmp_path / "report")
    assert "metrics" in {t.name for t in rep.tables}
    assert {"plan_ade_bar", "metrics_dots", "val_curves"} <= {name for name, _, _ in rep.figures}
    md = (tmp_path / "report" / "report.md").read_text()
    assert "baseline" not in md and "reference planners" not in md


def test_report_html_in_a_real_browser(report):
    import re
    import shutil
    import subprocess

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("chromium is not installed (apt-get install chromium; .ci/run installs it)")
    page = report.out / "report.html"
    dom = subprocess.run(
        [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={report.out / '.chr'}",
         "--virtual-time-budget=10000", "--dump-dom", page.as_uri()],
        capture_output=True, text=True, timeout=120, check=True).stdout
    total = int(re.search(r'data-figures-total="(\d+)"', dom).group(1))
    loaded = int(re.search(r'data-figures-loaded="(\d+)"', dom).group(1))
    assert total == len(report.figures) and loaded == total, (loaded, total)
    for t in report.tables:
        assert f'id="table-{t.name}"' in dom
    assert dom.count("<table") >= len(report.tables) + 1  # + the run inventory


def test_stats_cli_json(finished, tmp_path):
    _, result = finished
    out = tmp_path / "stats.json"
    r = CliRunner().invoke(app, ["stats", str(result.out / "results.parquet"), "--metric", "plan_ade",
                                 "--vs", "uniform", "--json", str(out)])
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    assert {s["method"] for s in doc["summary"]} == set(METHODS)
    assert len(doc["comparisons"]) == len(METHODS) - 1 and all(c["b"] == "uniform" for c in doc["comparisons"])
    assert any("low power" in w for w in doc["warnings"])


def test_grid_killed_mid_way_resumes(store, tmp_path):
    """kill -9 the whole grid (driver and pool workers) once a run is DONE; a rerun finishes the rest."""
    import os
    import signal
    import subprocess
    import sys

    out = tmp_path / "g"
    cmd = [sys.executable, "-m", "gradcurriculum.cli", "experiment", "run", "--preset", "tiny", "--data", str(store),
           "--out", str(out), "--methods", "uniform,metadata", "--seeds", "1,2", "max_parallel=1", "progress=false",
           "train.epochs=3"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    try:
        while time.time() < deadline and proc.poll() is None:
            if (run_dir_of(out, "uniform", 1) / "DONE").exists() and \
                    any((out / "metadata").glob("seed=*/metrics.jsonl")):
                break
            time.sleep(0.2)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert (run_dir_of(out, "uniform", 1) / "DONE").exists(), "the grid did not get far enough before the deadline"
    assert not (out / "results.parquet").exists()
    done_before = (run_dir_of(out, "uniform", 1) / "best.ckpt").stat().st_mtime_ns
    result = run_grid(grid_cfg(store, out, "methods=[uniform,metadata]", "max_parallel=1", "train.epochs=3"))
    assert not result.failed and len(result.results) == 4 * 9
    assert (run_dir_of(out, "uniform", 1) / "best.ckpt").stat().st_mtime_ns == done_before
    for m, s in [("metadata", 1), ("metadata", 2), ("uniform", 2)]:
        epochs = [json.loads(x)["epoch"] for x in (run_dir_of(out, m, s) / "metrics.jsonl").read_text().splitlines()]
        assert epochs == [1, 2, 3], (m, s, epochs)


def test_closed_loop_scores_join_the_results_on_sumo_data(tmp_path, finished, sumo_store):
    from gradcurriculum.closedloop import evaluate_closed_loop
    from gradcurriculum.experiments.report import build_report

    data = sumo_store  # read only: the grid writes under its out
    cfg = load_grid_config("tiny", [f"data={data}", f"out={tmp_path / 'g'}", "methods=[uniform]", "seeds=[1]",
                                    "closed_loop=true", "closed_loop_limit=2", "closed_loop_horizon_s=2.0",
                                    "train.epochs=1", "progress=false"])
    result = run_grid(cfg)
    r = result.results.set_index("metric")["value"]
    assert {"cls_nr", "cls_r", "collision_rate_nr", "collision_rate_r", "progress_nr", "progress_r"} <= set(r.index)
    assert 0 <= r["cls_nr"] <= 100 and 0 <= r["collision_rate_r"] <= 1
    b = result.baselines.set_index(["baseline", "metric"])["value"]
    closed = ["cls_nr", "cls_r", "collision_rate_nr", "collision_rate_r", "progress_nr", "progress_r"]
    for name in ("constant_velocity", "constant_acceleration", "route_following", "ridge"):
        assert all(np.isfinite(b[name, m]) for m in closed), name
    cv = evaluate_closed_loop(None, data, planner="constant-velocity", agents="reactive", horizon_s=2.0, limit=2,
                              progress=False, replan_every=cfg.closed_loop_replan_every).aggregate
    assert b["constant_velocity", "cls_r"] == pytest.approx(cv["cls_r"]), "the grid's closed-loop settings"
    doc = json.loads((result.out / "baselines" / "metrics.json").read_text())
    assert doc["closed_loop"] == {"split": "val", "limit": 2, "horizon_s": 2.0, "replan_every": 2,
                                  "agents": ["nonreactive", "reactive"]}
    assert set(result.results["method"]) == {"uniform"}
    rep = build_report(result.out, tmp_path / "report")
    assert "closed_loop" in {t.name for t in rep.tables}
    closed_md = (tmp_path / "report" / "tables" / "closed_loop.md").read_text()
    assert "| baseline: constant acceleration " in closed_md and "| baseline: ridge " in closed_md
    gifs = [p for _, _, p in rep.figures if p.suffix == ".gif"]
    assert len(gifs) == 2 and all(p.read_bytes()[:6] in (b"GIF89a", b"GIF87a") for p in gifs)
    assert "data:image/gif;base64," in (tmp_path / "report" / "report.html").read_text()
    # A store of hand-made (not simulated) scenarios cannot be re-simulated: no closed-loop metrics there.
    assert "cls_nr" not in set(finished[1].results["metric"])
    # closed_loop_agents=[nonreactive] drives that mode only, for the runs and the baselines alike.
    nr_only = run_grid(load_grid_config("tiny", [f"data={data}", f"out={tmp_path / 'g_nr'}", "methods=[uniform]",
                                                 "seeds=[1]", "closed_loop=true", "closed_loop_limit=2",
                                                 "closed_loop_horizon_s=2.0", "closed_loop_agents=[nonreactive]",
                                                 "train.epochs=1", "progress=false"]))
    for frame in (nr_only.results, nr_only.baselines):
        metrics = set(frame["metric"])
        assert {"cls_nr", "collision_rate_nr", "progress_nr"} <= metrics and not metrics & {"cls_r", "progress_r"}
    report_nr = build_report(nr_only.out, tmp_path / "report_nr")
    assert "CLS-R" not in (report_nr.out / "tables" / "closed_loop.md").read_text()


def test_sharded_grid_scores_equal_the_one_pass_scores(finished, store, tmp_path):
    """score_shards=2 on the local backend: the grid's TracIn and loss files hold the same ids and scores."""
    from gradcurriculum.experiments.grid import compute_scores, reference_checkpoint

    cfg, result = finished
    ckpt, _ = reference_checkpoint(cfg, {"tracin"})  # the finished reference run: DONE, not retrained
    sharded = grid_cfg(store, tmp_path / "g", "methods=[uniform]", "score_shards=2")
    files = compute_scores(sharded, {"tracin", "loss"}, ckpt)
    for name in ("tracin", "loss"):
        one = pd.read_parquet(result.out / "scores" / f"{name}.parquet")
        two = pd.read_parquet(files[name])
        assert (tmp_path / "g" / "scores" / f"{name}.parquet.shards").is_dir()
        assert one["scenario_id"].tolist() == two["scenario_id"].tolist()
        np.testing.assert_array_equal(one["score"].to_numpy(), two["score"].to_numpy())
