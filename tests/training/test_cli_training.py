"""The model / train / evaluate verbs through typer's CliRunner."""

from __future__ import annotations

import json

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
