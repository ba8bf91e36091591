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
    for name in ("tracin", "metadata", "hybrid"):
        assert (result.out / "scores" / f"{name}.parquet").exists()
    assert not (result.out / "scores" / "loss.parquet").exists(), "loss_spl is online, it needs no score file"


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


def test_rerun_is_idempotent_and_fast(finished):
    cfg, result = finished
    ckpt = run_dir_of(result.out, "hybrid", 2) / "best.ckpt"
    before = ckpt.stat().st_mtime_ns
    t0 = time.time()
    again = run_grid(cfg)
    assert {o.status for o in again.outcomes} == {"skipped"}
    assert ckpt.stat().st_mtime_ns == before
    assert time.time() - t0 < 30
    pd.testing.assert_frame_equal(again.results, result.results)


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
