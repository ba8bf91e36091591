"""Boundaries of the training layer: corrupt checkpoints, the one store-fits-planner check, CLI ranges
and the progress switch."""

from __future__ import annotations

import datetime
import re

import pytest
import torch
from typer.testing import CliRunner

from gradcurriculum.cli import app
from gradcurriculum.scenario.store import ScenarioStore, StoreError
from gradcurriculum.training.checkpoint import CheckpointError, has_training_state

runner = CliRunner()


def test_has_training_state_reads_only_checkpoints_and_names_bad_files(tmp_path):
    torch.save({"state_dict": {}, "optimizer_states": [{}]}, tmp_path / "full.ckpt")
    torch.save({"state_dict": {"w": torch.zeros(2)}}, tmp_path / "slim.ckpt")
    assert has_training_state(tmp_path / "full.ckpt") is True
    assert has_training_state(tmp_path / "slim.ckpt") is False
    data = (tmp_path / "full.ckpt").read_bytes()
    (tmp_path / "cut.ckpt").write_bytes(data[: len(data) // 2])
    (tmp_path / "junk.ckpt").write_bytes(b"not a checkpoint at all")
    torch.save([1, 2, 3], tmp_path / "list.ckpt")
    torch.save({"when": datetime.date(2024, 1, 1)}, tmp_path / "code.ckpt")  # a global weights_only refuses
    for name, why in (("cut.ckpt", "not a torch zip archive"), ("junk.ckpt", "not a torch zip archive"),
                      ("list.ckpt", "not a gradcurriculum checkpoint"), ("missing.ckpt", "does not exist"),
                      ("code.ckpt", "it pickles datetime.date, which weights_only loading refuses")):
        with pytest.raises(CheckpointError, match=f"{re.escape(str(tmp_path / name))}.*{why}|{why}.*{name}") as e:
            has_training_state(tmp_path / name)
        assert "\n" not in str(e.value) and "\x1b" not in str(e.value), "one plain line"


def test_one_store_fits_planner_check_for_training_and_scoring(store_dir):
    """valuation.checkpoints calls training.evaluate.check_store_for_planner: same error, same text."""
    from gradcurriculum.planner.model import build_model
    from gradcurriculum.training.evaluate import SchemaMismatchError, check_store_for_planner
    from gradcurriculum.valuation.checkpoints import SchemaMismatchError as ValuationMismatch
    from gradcurriculum.valuation.checkpoints import check_fits_store

    store = ScenarioStore(store_dir)
    model = build_model("tiny", horizon=40)
    with pytest.raises(SchemaMismatchError) as trained:
        check_store_for_planner(store, model.config)
    with pytest.raises(StoreError) as scored:
        check_fits_store(model, {}, store, "best.ckpt")
    assert ValuationMismatch is SchemaMismatchError and isinstance(scored.value, SchemaMismatchError)
    expected = "planner horizon 40 steps vs 80 steps in field ego_future"
    assert str(trained.value).endswith(expected) and str(scored.value).endswith(expected)
    assert "best.ckpt" in str(scored.value) and str(store.root) in str(scored.value)
    check_fits_store(build_model("tiny"), {}, store, "best.ckpt")  # fits: no error


@pytest.mark.parametrize("args, option", [
    (["train", "--epochs", "0"], "--epochs"),
    (["evaluate", "--ckpt", "x.ckpt", "--data", "d", "--batch-size", "0"], "--batch-size"),
    (["evaluate", "--ckpt", "x.ckpt", "--data", "d", "--split", "validation"], "--split"),
])
def test_out_of_range_options_are_refused_by_the_cli(args, option):
    r = runner.invoke(app, args)
    assert r.exit_code == 2 and f"Invalid value for '{option}'" in r.output, r.output


def test_progress_switch_reaches_the_library(monkeypatch, store_dir, tmp_path):
    import gradcurriculum.training as training
    from gradcurriculum.training.recipe import RunResult

    seen = []

    def fake_train(cfg, weighting=None):
        seen.append(cfg.progress_bar)
        return RunResult(tmp_path / "run", 1, 0.5, {})

    monkeypatch.setattr(training, "train", fake_train)
    base = ["train", "--data", str(store_dir), "--preset", "tiny", "--out", str(tmp_path / "run")]
    for extra in (["--no-progress"], ["--progress", "progress_bar=false"], ["progress_bar=false"], []):
        r = runner.invoke(app, [*base, *extra])
        assert r.exit_code == 0, r.output
    assert seen == [False, True, False, True], "the flag wins over progress_bar=; absent, the config decides"

    calls = []

    def fake_evaluate(ckpt, data, **kwargs):
        calls.append(kwargs["progress"])
        return {"num_scenarios": 0}

    monkeypatch.setattr(training, "evaluate", fake_evaluate)
    base = ["evaluate", "--ckpt", "x.ckpt", "--data", str(store_dir), "--no-baselines"]
    for extra in (["--json"], ["--json", "--progress"], ["--no-progress", "--json"]):
        assert runner.invoke(app, [*base, *extra]).exit_code == 0
    assert calls == [False, True, False], "off with --json unless asked for"


def test_evaluate_model_progress_bar(store_dir, capsys):
    from gradcurriculum.planner.model import build_model
    from gradcurriculum.training.evaluate import evaluate_model

    store = ScenarioStore(store_dir)
    quiet = evaluate_model(build_model("tiny"), store, "val", batch_size=2)
    assert "evaluate (val)" not in capsys.readouterr().err
    loud = evaluate_model(build_model("tiny"), store, "val", batch_size=2, progress=True)
    assert "evaluate (val)" in capsys.readouterr().err
    assert quiet.keys() == loud.keys()
    with pytest.raises(ValueError, match="batch_size must be >= 1, got 0"):
        evaluate_model(build_model("tiny"), store, "val", batch_size=0)


def test_scoring_and_closed_loop_import_no_lightning_and_training_still_exports_everything():
    """Each Ray or pool worker that scores imports valuation and training.checkpoint; Lightning is
    about 1.7 s of its start, so only training itself may load it (training/__init__ is lazy)."""
    import subprocess
    import sys

    import gradcurriculum.training as training

    probe = ("import sys; import gradcurriculum.valuation.sharded, gradcurriculum.valuation.influence, "
             "gradcurriculum.closedloop.evaluate, gradcurriculum.training.checkpoint; "
             "print('lightning' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout == "False\n"
    import inspect

    import gradcurriculum.training.evaluate  # noqa: F401  (a submodule sharing the function's name)

    for name in training.__all__:
        assert not inspect.ismodule(getattr(training, name)), name  # `evaluate` is the function, not its module
    with pytest.raises(AttributeError, match="no attribute 'trian'"):
        training.trian  # noqa: B018
