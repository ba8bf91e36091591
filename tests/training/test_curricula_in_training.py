"""Curricula that need more than per-epoch weights: hard selection (a subset) and online SPL (losses)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import torch

from gradcurriculum.curriculum.weightings import SelectionWeighting, SelfPacedWeighting
from gradcurriculum.planner.losses import per_scenario_loss
from gradcurriculum.scenario.store import ScenarioStore
from gradcurriculum.training import train
from gradcurriculum.training.recipe import build_module
from scenes import record_trained_rows


def test_selection_trains_on_exactly_the_top_k(make_cfg, store_dir, monkeypatch):
    store = ScenarioStore(store_dir)
    train_rows = store.rows("train")
    scores = pd.Series(np.linspace(0, 1, len(train_rows)), index=store.scenario_ids[train_rows])
    seen = record_trained_rows(monkeypatch)
    train(make_cfg("epochs=2"), SelectionWeighting(scores, fraction=0.25, which="top"))
    top3 = set(train_rows[-3:].tolist())  # the highest scores are the last rows
    assert len(seen) == 2 * 3 and set(seen) == top3


def test_spl_weights_come_from_the_current_model_losses(make_cfg, store_dir, tmp_path, monkeypatch):
    cfg = make_cfg("epochs=1")
    store = ScenarioStore(store_dir)
    rows = store.rows("train")
    # The initial model of this seed, built independently, gives the losses SPL must see at epoch 1.
    module = build_module(cfg, store, SelfPacedWeighting())
    module.model.eval()
    with torch.no_grad():
        batch = store.batch(rows)
        expected = per_scenario_loss(module.model(batch), batch).total.double().numpy()

    captured = {}
    original = SelfPacedWeighting.weights

    def spy(self, ids, epoch, losses=None):
        w = original(self, ids, epoch, losses)
        captured.update(ids=ids, losses=losses, w=w)
        return w

    monkeypatch.setattr(SelfPacedWeighting, "weights", spy)
    seen = record_trained_rows(monkeypatch)
    train(cfg, SelfPacedWeighting(start_fraction=0.5, full_epoch=4))
    np.testing.assert_allclose(captured["losses"], expected, rtol=1e-5)
    easiest = rows[np.argsort(expected)[:6]]
    assert set(rows[captured["w"] > 0].tolist()) == set(easiest.tolist())
    assert sorted(seen) == sorted(rows.tolist()), "SPL under loss weighting still visits every scenario"
    line = json.loads((tmp_path / "run" / "metrics.jsonl").read_text().splitlines()[0])
    assert abs(line["n_eff_frac"] - 0.5) < 1e-9 and line["w_min"] == 0.0
