"""The recipe end to end on the tiny planner: weights, seed pairing, determinism, checkpoints, errors."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from gradcurriculum.config import ConfigError, load_config, planner_config
from gradcurriculum.planner.losses import per_scenario_loss
from gradcurriculum.planner.model import build_model
from gradcurriculum.scenario.store import ScenarioStore, StoreError, write_store
from gradcurriculum.training import (
    CheckpointError,
    NonFiniteLossError,
    RunDirError,
    TableWeighting,
    UniformWeighting,
    load_planner,
    read_checkpoint,
    train,
)
from gradcurriculum.training.checkpoint import META_KEY, planner_state_dict
from gradcurriculum.training.data import epoch_order, torch_seed
from gradcurriculum.training.module import lr_factor
from gradcurriculum.training.recipe import build_module
from scenes import make_items


def final_state(run_dir, epoch):
    return planner_state_dict(read_checkpoint(run_dir / "checkpoints" / f"epoch={epoch:02d}.ckpt"))


def assert_same_state(a, b, atol=0.0):
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=atol, rtol=0, msg=k)


def history(result):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in result.history]


def table(store_dir, value_of_row):
    store = ScenarioStore(store_dir)
    rows = store.rows("train")
    return {store.scenario_ids[r]: value_of_row(i) for i, r in enumerate(rows)}


def plain_loop(cfg, store_dir, after_step=None):
    """The reference: a hand-written AdamW loop with the trainer's seeds, order, schedule, clipping and
    kernel, and the documented loss ``total + (plan_loss_weight - 1) x planning``; ``after_step(model)``
    is called after every optimizer step. Returns the trained model."""
    import lightning as L

    store = ScenarioStore(store_dir)
    rows = store.rows("train")
    L.seed_everything(cfg.seed, verbose=False)
    model = build_model(planner_config(cfg))
    fused = (cfg.fused_optimizer and cfg.precision == "32-true") or None  # the trainer's kernel choice
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=fused)
    for epoch in range(1, cfg.epochs + 1):
        for g in opt.param_groups:
            g["lr"] = cfg.lr * lr_factor(cfg, epoch - 1)
        torch.manual_seed(torch_seed(cfg.seed, epoch))
        model.train()
        order = rows[epoch_order(len(rows), cfg.seed, epoch)]
        for i in range(0, len(order), cfg.batch_size):
            batch = store.batch(order[i : i + cfg.batch_size])
            terms = per_scenario_loss(model(batch), batch)
            loss = (terms.total + (cfg.plan_loss_weight - 1.0) * terms.planning).mean()
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            if after_step is not None:
                after_step(model)
    return model


@pytest.mark.parametrize("plan_weight", [1.0, 3.0])
def test_all_ones_weights_equal_a_plain_unweighted_loop_step_for_step(make_cfg, store_dir, tmp_path, plan_weight):
    cfg = make_cfg(f"plan_loss_weight={plan_weight}")
    assert cfg.epochs == 2
    train(cfg, TableWeighting(table(store_dir, lambda i: 1.0)))
    model = plain_loop(cfg, store_dir)
    assert_same_state(final_state(tmp_path / "run", 2), model.state_dict(), atol=1e-6)


def test_ema_decay_checkpoints_hold_the_exponential_average_of_the_plain_loop(make_cfg, store_dir, tmp_path):
    decay = 0.8
    cfg = make_cfg(f"ema_decay={decay}")
    result = train(cfg)

    average = {}

    def update(model):  # the first update copies the weights; later ones move the average by (1 - decay)
        live = {k: v.detach().clone() for k, v in model.state_dict().items()}
        average.update(live if not average else {k: decay * average[k] + (1 - decay) * live[k] for k in live})

    model = plain_loop(cfg, store_dir, after_step=update)
    assert_same_state(final_state(tmp_path / "run", 2), average, atol=1e-6)
    # The live weights differ from the average (else the comparison above could not fail).
    live_ckpt = read_checkpoint(tmp_path / "run" / "checkpoints" / "epoch=02.ckpt")["current_model_state"]
    assert_same_state({k.removeprefix("model."): v for k, v in live_ckpt.items()}, model.state_dict(), atol=1e-6)
    assert max((average[k] - model.state_dict()[k]).abs().max() for k in average) > 1e-4
    # Validation measured the average: evaluating it again gives the recorded loss.
    avg_model = build_model(planner_config(cfg))
    avg_model.load_state_dict(average)
    avg_model.eval()
    store = ScenarioStore(store_dir)
    with torch.no_grad():
        val = store.batch(store.rows("val"))
        assert per_scenario_loss(avg_model(val), val).total.mean().item() == pytest.approx(
            result.final["val_loss"], rel=1e-5)
    # Only the newest checkpoint keeps the live weights (for a resume); older ones are the average alone.
    assert "current_model_state" not in read_checkpoint(tmp_path / "run" / "checkpoints" / "epoch=01.ckpt")


def test_zero_weight_scenario_does_not_influence_training(store_dir, tmp_path, make_cfg):
    # A second store, identical except that train scenario 0's futures are moved 30 m.
    items = make_items(12, seed=1) + make_items(4, seed=2, split="val")
    items[0][0]["ego_future"][:, 0] += 30.0
    items[0][0]["neighbors_future"][..., 0] += 30.0 * items[0][0]["neighbors_future_valid"]
    altered = write_store(tmp_path / "altered", items)
    zero_first = table(store_dir, lambda i: 0.0 if i == 0 else 1.0)
    base = dict(epochs=1)
    r1 = train(make_cfg(f"epochs={base['epochs']}", out=tmp_path / "a"), TableWeighting(zero_first))
    r2 = train(make_cfg("epochs=1", out=tmp_path / "b", store=altered), TableWeighting(zero_first))
    r3 = train(make_cfg("epochs=1", out=tmp_path / "c", store=altered), UniformWeighting())
    assert_same_state(final_state(r1.run_dir, 1), final_state(r2.run_dir, 1))
    assert r1.final["val_loss"] == r2.final["val_loss"]
    with pytest.raises(AssertionError):  # control: with weight 1 the altered scenario changes the model
        assert_same_state(final_state(r2.run_dir, 1), final_state(r3.run_dir, 1))
    assert r1.final["w_min"] == 0.0 and r1.final["n_eff"] == pytest.approx(11.0)


def test_auto_prediction_anchor_is_chosen_on_the_store_and_kept_in_the_checkpoint(make_cfg, store_dir, tmp_path):
    from gradcurriculum.planner.baselines import choose_prediction_anchor
    from gradcurriculum.planner.config import EXTRAPOLATION_ANCHORS

    cfg = make_cfg("epochs=1", "planner_overrides.prediction_anchor=auto", out=tmp_path / "auto")
    with pytest.raises(ValueError, match="prediction_anchor='auto' is chosen against a store"):
        build_model(planner_config(cfg))  # never silently some other anchor
    expected = choose_prediction_anchor(ScenarioStore(store_dir), "train")[0]
    assert expected in EXTRAPOLATION_ANCHORS
    train(cfg)
    meta = read_checkpoint(tmp_path / "auto" / "checkpoints" / "epoch=01.ckpt")[META_KEY]
    assert meta["planner_config"]["prediction_anchor"] == expected


def test_seed_pairing_of_initial_weights(make_cfg, store_dir):
    store = ScenarioStore(store_dir)
    cfg = make_cfg()
    a = build_module(cfg, store, UniformWeighting()).model.state_dict()
    b = build_module(cfg, store, TableWeighting(table(store_dir, lambda i: float(i)), "loss")).model.state_dict()
    c = build_module(dataclasses.replace(cfg, seed=8), store, UniformWeighting()).model.state_dict()
    assert_same_state(a, b)
    assert any(not torch.equal(a[k], c[k]) for k in a)


def test_deterministic_metrics_and_sampling_mechanism(make_cfg, tmp_path, store_dir):
    w = TableWeighting(table(store_dir, lambda i: 1.0 + i % 3), "sampling")
    r1 = train(make_cfg("weighting=sampling", out=tmp_path / "a"), w)
    r2 = train(make_cfg("weighting=sampling", out=tmp_path / "b"), w)
    assert history(r1) == history(r2) and len(r1.history) == 2
    assert r1.final["mechanism"] == "sampling" and r1.final["w_max"] == 3.0
    assert np.isfinite(r1.final["train_loss"]) and r1.final["n_eff"] < 12
    with pytest.raises(ConfigError, match="never mixed"):
        train(make_cfg(out=tmp_path / "c"), w)


@pytest.fixture(scope="module")
def finished_run(store_dir, tmp_path_factory):
    from scenes import tiny_overrides

    out = tmp_path_factory.mktemp("run") / "run"
    cfg = load_config("paper", tiny_overrides(store_dir, out, "epochs=3"))
    return cfg, train(cfg)


def test_run_dir_layout_checkpoints_and_lr(finished_run):
    cfg, result = finished_run
    run = result.run_dir
    assert {p.name for p in run.iterdir()} >= {"config.yaml", "metrics.jsonl", "checkpoints", "best.ckpt",
                                                "tensorboard", "DONE"}
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [1, 2, 3]
    assert [r["lr"] for r in lines] == pytest.approx([1e-3, 5e-4, 2.5e-4])
    for key in ("train_loss", "val_loss", "val_plan_ade", "val_plan_fde", "val_plan_ahe", "val_plan_fhe",
                "val_pred_ade_release", "val_pred_fde_release", "w_mean", "w_q50", "n_eff", "wall_s"):
        assert key in lines[0], key
    assert lines[-1]["train_loss"] < lines[0]["train_loss"]  # it learns
    for epoch, lr in [(1, 1e-3), (2, 5e-4), (3, 2.5e-4)]:
        ckpt = torch.load(run / "checkpoints" / f"epoch={epoch:02d}.ckpt", weights_only=True)
        meta = ckpt["gradcurriculum"]
        assert meta["epoch"] == epoch and meta["lr"] == pytest.approx(lr) and meta["preset"] == "tiny"
        # only the newest keeps the optimizer state a resume needs; the others are slimmed
        assert ("optimizer_states" in ckpt) == (epoch == 3), epoch
        assert planner_state_dict(ckpt).keys() == build_model("tiny").state_dict().keys()
    assert "optimizer_states" not in torch.load(run / "best.ckpt", weights_only=True)
    best = torch.load(run / "best.ckpt", weights_only=True)["gradcurriculum"]
    assert best["epoch"] == result.best_epoch == min(lines, key=lambda r: r["val_loss"])["epoch"]
    model, meta = load_planner(run / "best.ckpt", preset="tiny")
    assert not model.training and meta["planner_config"]["d_model"] == 32


def test_a_run_whose_newest_checkpoint_is_lost_starts_over(make_cfg, tmp_path, caplog):
    first = train(make_cfg(out=tmp_path / "run"))
    assert len(first.history) == 2
    (first.run_dir / "DONE").unlink()
    (first.run_dir / "checkpoints" / "epoch=02.ckpt").unlink()  # epoch 1 is left, weights only
    again = train(make_cfg(out=tmp_path / "run"))
    assert again.resumed_from is None and history(again) == history(first)
    assert "weights only" in caplog.text


def test_done_run_is_not_recomputed(finished_run):
    cfg, result = finished_run
    stamp = {p: p.stat().st_mtime_ns for p in result.run_dir.rglob("*") if p.is_file()}
    again = train(cfg)
    assert again.skipped and again.best_epoch == result.best_epoch and again.final == result.final
    assert stamp == {p: p.stat().st_mtime_ns for p in result.run_dir.rglob("*") if p.is_file()}
    with pytest.raises(RunDirError, match="epochs: 3 -> 4"):
        train(dataclasses.replace(cfg, epochs=4))


def test_resume_refuses_a_checkpoint_whose_preset_has_changed(finished_run):
    from gradcurriculum.planner.config import PRESETS
    from gradcurriculum.training.checkpoint import check_preset_matches

    cfg, result = finished_run
    meta = read_checkpoint(result.best_checkpoint)["gradcurriculum"]
    with pytest.raises(CheckpointError, match="d_model: 32 -> 48"):
        check_preset_matches(meta, "tiny", dataclasses.replace(PRESETS["tiny"], d_model=48), "x")
    check_preset_matches(meta, "tiny", PRESETS["tiny"], "x")  # unchanged: fine


def test_checkpoint_errors(finished_run, tmp_path):
    cfg, result = finished_run
    with pytest.raises(CheckpointError, match="preset 'tiny', expected 'cpu'"):
        load_planner(result.best_checkpoint, preset="cpu")
    data = result.best_checkpoint.read_bytes()
    (tmp_path / "cut.ckpt").write_bytes(data[: len(data) // 2])
    (tmp_path / "junk.ckpt").write_bytes(b"not a checkpoint")
    torch.save({"state_dict": {}}, tmp_path / "foreign.ckpt")
    for name in ("cut.ckpt", "junk.ckpt", "foreign.ckpt", "missing.ckpt"):
        with pytest.raises(CheckpointError, match=name):
            load_planner(tmp_path / name)


def test_run_dir_refusals_leave_existing_files_alone(finished_run, make_cfg, tmp_path, store_dir):
    cfg, result = finished_run
    (result.run_dir / "DONE").rename(result.run_dir / "DONE.bak")  # an unfinished run of preset tiny
    try:
        before = (result.run_dir / "config.yaml").read_text()
        with pytest.raises(RunDirError, match="preset: 'tiny' -> 'cpu'"):
            train(dataclasses.replace(cfg, preset="cpu"))
        assert (result.run_dir / "config.yaml").read_text() == before
    finally:
        (result.run_dir / "DONE.bak").rename(result.run_dir / "DONE")
    (tmp_path / "afile").write_text("x")
    with pytest.raises(RunDirError, match="cannot write"):
        train(make_cfg(out=tmp_path / "afile" / "run"))
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(RunDirError, match="not a gradcurriculum run"):
        train(make_cfg(out=other))
    assert sorted(p.name for p in other.iterdir()) == ["notes.txt"]


def test_unwritable_dir_when_not_root(make_cfg, tmp_path):
    import os

    if os.geteuid() == 0:
        pytest.skip("root ignores directory permissions")
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        with pytest.raises(RunDirError, match="cannot write"):
            train(make_cfg(out=locked / "run"))
    finally:
        locked.chmod(0o700)


def test_store_that_does_not_fit_the_preset(make_cfg, monkeypatch):
    from gradcurriculum.planner.config import PRESETS

    monkeypatch.setitem(PRESETS, "tiny_h40", dataclasses.replace(PRESETS["tiny"], horizon=40))
    with pytest.raises(StoreError, match="planner horizon 40 steps vs 80 steps in field ego_future"):
        train(make_cfg("preset=tiny_h40"))


def test_nonfinite_losses_are_skipped_then_fail(make_cfg, tmp_path, monkeypatch):
    import gradcurriculum.training.module as module

    calls = {"n": 0}

    def nan_first_two(output, batch):
        terms = per_scenario_loss(output, batch)
        if torch.is_grad_enabled():  # training steps only
            calls["n"] += 1
            if calls["n"] <= 2:
                return dataclasses.replace(terms, total=terms.total * float("nan"))
        return terms

    monkeypatch.setattr(module, "per_scenario_loss", nan_first_two)
    r = train(make_cfg("epochs=1", out=tmp_path / "a"))
    assert r.final["nonfinite_steps"] == 2 and np.isfinite(r.final["train_loss"])
    calls["n"] = 0
    with pytest.raises(NonFiniteLossError, match="max_nonfinite_steps=1"):
        train(make_cfg("epochs=1", "max_nonfinite_steps=1", out=tmp_path / "b"))


def test_bf16_mixed_on_cpu(make_cfg):
    r = train(make_cfg("epochs=1", "precision=bf16-mixed"))
    assert np.isfinite(r.final["train_loss"]) and np.isfinite(r.final["val_loss"])


def test_fp16_needs_cuda(make_cfg):
    if torch.cuda.is_available():
        pytest.skip("CUDA present")
    with pytest.raises(ConfigError, match="16-mixed"):
        train(make_cfg("precision=16-mixed"))
