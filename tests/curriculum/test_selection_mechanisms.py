"""Hard selection and the oracle subset under both mechanisms (issue 16, item 9): with ``sampling`` a
run draws only from the kept subset, uniformly with replacement, as many scenarios as were kept."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from gradcurriculum.curriculum.weightings import SelectionWeighting, SubsetWeighting
from gradcurriculum.scenario.store import ScenarioStore, write_store
from gradcurriculum.training.data import EpochSampler, EpochWeights
from gradcurriculum.training.weighting import Weighting
from scenes import make_items, record_trained_rows, tiny_overrides

IDS = np.array([f"s{i}" for i in range(10)])
SCORES = pd.Series(np.linspace(0, 1, 10), index=IDS)


@pytest.fixture(scope="module")
def store_dir(tmp_path_factory):
    items = make_items(12, seed=1) + make_items(4, seed=2, split="val")
    return write_store(tmp_path_factory.mktemp("sel") / "store", items)




def test_selection_and_subset_take_either_mechanism():
    for mechanism in ("loss", "sampling"):
        sel = SelectionWeighting(SCORES, 0.2, "top", mechanism=mechanism)
        sub = SubsetWeighting(["s1", "s4"], mechanism=mechanism)
        assert isinstance(sel, Weighting) and isinstance(sub, Weighting)
        assert sel.mechanism == sub.mechanism == mechanism
    assert SelectionWeighting(SCORES).mechanism == "loss"
    with pytest.raises(ValueError, match="mechanism"):
        SelectionWeighting(SCORES, mechanism="both")
    with pytest.raises(ValueError, match="mechanism"):
        SubsetWeighting(["s1"], mechanism="both")
    with pytest.raises(ValueError, match="empty"):
        SubsetWeighting([])


def test_subset_keeps_exactly_the_given_ids_in_split_order():
    keep = SubsetWeighting(["s7", "s2", "not-in-split"]).train_subset(IDS)
    assert IDS[keep].tolist() == ["s2", "s7"]


def test_sampling_sampler_draws_only_from_the_selection(store_dir):
    """Many epochs of the sampling sampler: every draw is a kept scenario, k draws an epoch, and over the
    epochs every kept scenario is drawn (uniform among them, with replacement)."""
    store = ScenarioStore(store_dir)
    rows = store.rows("train")
    scores = pd.Series(np.arange(len(rows), dtype=float), index=store.scenario_ids[rows])
    ew = EpochWeights(SelectionWeighting(scores, 0.25, "top", mechanism="sampling"), store, rows)
    top3 = rows[-3:]  # the highest scores are the last rows
    assert ew.rows.tolist() == top3.tolist()
    sampler = EpochSampler(len(ew.rows), seed=5, mechanism="sampling", weights=ew, current_epoch=lambda: 1)
    draws = [ew.rows[sampler.order(e)] for e in range(1, 41)]
    assert all(len(d) == 3 for d in draws)
    flat = np.concatenate(draws)
    assert set(flat.tolist()) == set(top3.tolist())
    assert any(len(set(d.tolist())) < 3 for d in draws), "with replacement: some epoch repeats a scenario"


@pytest.mark.parametrize("mechanism", ["loss", "sampling"])
def test_a_selection_run_trains_only_on_the_selected_scenarios(store_dir, tmp_path, monkeypatch, mechanism):
    from gradcurriculum.config import load_config
    from gradcurriculum.training import train

    store = ScenarioStore(store_dir)
    rows = store.rows("train")
    scores = pd.Series(np.linspace(0, 1, len(rows)), index=store.scenario_ids[rows])
    seen = record_trained_rows(monkeypatch)
    cfg = load_config("paper", tiny_overrides(store_dir, tmp_path / "run", "epochs=2", f"weighting={mechanism}"))
    result = train(cfg, SelectionWeighting(scores, fraction=0.25, which="top", mechanism=mechanism))
    top3 = set(rows[-3:].tolist())
    assert (result.run_dir / "DONE").exists()
    assert len(seen) == 2 * 3, "k scenarios per epoch under either mechanism"
    assert set(seen) <= top3
    if mechanism == "loss":
        assert set(seen) == top3, "loss visits every kept scenario once per epoch"
