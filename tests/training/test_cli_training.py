"""The model / train / evaluate verbs through typer's CliRunner."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from gradcurriculum.cli import app
from gradcurriculum.planner.model import build_model, parameter_counts

runner = CliRunner()


def test_model_info():
    r = runner.invoke(app, ["model", "info", "--preset", "tiny", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["parameters"] == parameter_counts(build_model("tiny"))
    r = runner.invoke(app, ["model", "info", "--preset", "paper"])
    assert r.exit_code == 0 and "9,962,979" in r.output
    r = runner.invoke(app, ["model", "info", "--preset", "huge"])
    assert r.exit_code == 2 and "unknown planner preset" in r.output


def test_train_evaluate_and_errors(store_dir, tmp_path):
    out = tmp_path / "run"
    args = ["train", "--data", str(store_dir), "--preset", "tiny", "--seed", "3", "--out", str(out), "--epochs", "1",
            "batch_size=4", "accumulate=1", "progress_bar=false", "accelerator=cpu"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert (out / "DONE").is_file() and "best epoch 1" in r.output
    r = runner.invoke(app, args)
    assert r.exit_code == 0 and "DONE already" in r.output

    r = runner.invoke(app, ["evaluate", "--ckpt", str(out / "best.ckpt"), "--data", str(store_dir), "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output)
    assert res["num_scenarios"] == 4 and res["epoch"] == 1 and res["preset"] == "tiny"
    metrics = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])
    assert abs(res["loss"] - metrics["val_loss"]) < 1e-6 * abs(metrics["val_loss"])
    assert abs(res["plan_ade"] - metrics["val_plan_ade"]) < 1e-6
    r = runner.invoke(app, ["evaluate", "--ckpt", str(out / "best.ckpt"), "--data", str(store_dir), "--split", "train"])
    assert r.exit_code == 0 and "12 scenarios" in r.output
    check_baselines_beside_the_checkpoint(out / "best.ckpt", store_dir, res, tmp_path)

    bad = tmp_path / "bad.ckpt"
    bad.write_bytes((out / "best.ckpt").read_bytes()[:1000])
    r = runner.invoke(app, ["evaluate", "--ckpt", str(bad), "--data", str(store_dir)])
    assert r.exit_code == 2 and "corrupt" in r.output
    r = runner.invoke(app, ["evaluate", "--ckpt", str(out / "best.ckpt"), "--data", str(store_dir), "--preset", "cpu"])
    assert r.exit_code == 2 and "preset 'tiny', expected 'cpu'" in r.output
    r = runner.invoke(app, ["evaluate", "--ckpt", str(out / "best.ckpt"), "--data", str(tmp_path)])
    assert r.exit_code == 2 and "not a scenario store" in r.output

    r = runner.invoke(app, [*args[:-4], "batch_size=abc"])
    assert r.exit_code == 2 and "batch_size" in r.output
    r = runner.invoke(app, [*args[:-4], "nosuchkey=1"])
    assert r.exit_code == 2 and "nosuchkey" in r.output
    (tmp_path / "file").write_text("")
    r = runner.invoke(app, [*args[:7], "--out", str(tmp_path / "file" / "x"), "progress_bar=false"])
    assert r.exit_code == 2 and "cannot write" in r.output


def check_baselines_beside_the_checkpoint(ckpt, store_dir, res, tmp_path):
    """`evaluate` scores the baselines on the same split: JSON and an aligned table with each one's doc."""
    import numpy as np

    from gradcurriculum.scenario.store import ScenarioStore, write_store
    from scenes import make_items

    assert set(res["baselines"]) == {"constant_velocity", "constant_acceleration", "route_following", "ridge"}
    val = ScenarioStore(store_dir).gather(ScenarioStore(store_dir).rows("val"))
    t = 0.1 * np.arange(1, 81)
    v = val["ego_past"][:, -1, 3:5].astype(np.float64)  # (B, 2) present velocity
    cv_ade = np.hypot(v[:, None, 0] * t - val["ego_future"][..., 0], v[:, None, 1] * t - val["ego_future"][..., 1])
    assert res["baselines"]["constant_velocity"]["plan_ade"] == pytest.approx(cv_ade.mean(), abs=1e-5)
    assert res["baselines_info"]["ridge"]["num_train"] == 12
    r = runner.invoke(app, ["evaluate", "--ckpt", str(ckpt), "--data", str(store_dir)])
    assert r.exit_code == 0, r.output
    lines = r.output.splitlines()
    head = next(i for i, ln in enumerate(lines) if "planADE [m]" in ln)
    assert all(c in lines[head] for c in ("planFDE [m]", "predADE (release) [m]", "predADE top [m]"))
    rows = {ln.split()[0]: ln for ln in lines[head + 1 : head + 6]}
    assert list(rows) == ["checkpoint", "constant_velocity", "constant_acceleration", "route_following", "ridge"]
    assert f"{res['plan_ade']:.3f}" in rows["checkpoint"]
    assert f"{res['baselines']['constant_velocity']['plan_ade']:.3f}" in rows["constant_velocity"]
    assert "present velocity held for 8 s" in rows["constant_velocity"] and "lambda by 5-fold CV" in rows["ridge"]
    assert len({ln.index(f"{m['plan_ade']:.3f}") + len(f"{m['plan_ade']:.3f}")
                for ln, m in zip(rows.values(), [res, *res["baselines"].values()])}) == 1, "right-aligned column"

    val_only = write_store(tmp_path / "val_only", make_items(4, seed=2, split="val"))
    r = runner.invoke(app, ["evaluate", "--ckpt", str(ckpt), "--data", str(val_only)])
    assert r.exit_code == 0, r.output
    assert "ridge" in r.output and "skipped: split 'train'" in r.output and "has 0 scenarios" in r.output
    assert "constant_acceleration" in r.output
    r = runner.invoke(app, ["evaluate", "--ckpt", str(ckpt), "--data", str(val_only), "--no-baselines", "--json"])
    assert r.exit_code == 0 and "baselines" not in json.loads(r.output)
