"""Known-answer detection (``score detect``): AUC and precision at k against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats
from typer.testing import CliRunner

from gradcurriculum.cli import app
from gradcurriculum.scenario.store import ScenarioStore, write_store
from gradcurriculum.valuation.detect import (
    auc,
    detect,
    expected_direction,
    precision_at_k,
    roc_curve,
    score_detection,
)
from gradcurriculum.valuation.scores import ScoreError, make_table, write_scores
from scenes import make_items

CORRUPT_ROWS = (2, 5)  # of the 8 training scenarios


def _store(root, corrupted=True):
    train = make_items(8, seed=1)
    val = make_items(2, seed=2, split="val")
    if corrupted:
        for i, (_, meta) in enumerate(train):
            meta["corrupted"] = i in CORRUPT_ROWS
        for _, meta in val:
            meta["corrupted"] = False
    return ScenarioStore(write_store(root, train + val))


@pytest.fixture(scope="module")
def cstore(tmp_path_factory):
    return _store(tmp_path_factory.mktemp("detect") / "store")


def _write(path, ids, scores, method="tracin", **meta):
    write_scores(make_table(ids, scores, {"method": method, "direction": "x", **meta}), path)
    return path


def test_auc_and_precision_hand_computed():
    s = np.array([0.1, 0.4, 0.35, 0.8])
    y = np.array([False, False, True, True])
    # pairs (corrupted > clean): 0.35>0.1, 0.8>0.1, 0.8>0.4 -> 3 of 4; top 2 = {0.8 T, 0.4 F}
    assert auc(s, y) == pytest.approx(0.75) and precision_at_k(s, y) == pytest.approx(0.5)
    d = detect(s, y)
    assert d.auc_low == pytest.approx(0.25) and d.precision_low == pytest.approx(0.5)  # bottom 2 = {0.1 F, 0.35 T}
    assert (d.n, d.k) == (4, 2)


def test_ties_count_one_half_and_share_the_kth_place():
    s = np.array([1.0, 2.0, 2.0, 3.0, 2.0])
    y = np.array([False, True, False, True, False])
    # corrupted {2, 3} vs clean {1, 2, 2}: 2 beats 1 (1) ties 2, 2 (0.5 + 0.5); 3 beats all (3) -> 5/6
    d = detect(s, y)
    assert d.auc_high == pytest.approx(5 / 6) and d.auc_low == pytest.approx(1 / 6)
    # high: 3 (T) is in; one place left among the three tied 2s, one of them corrupted -> (1 + 1/3) / 2
    assert d.precision_high == pytest.approx(2 / 3)
    # low: 1 (F) is in; one place among the tied 2s -> (0 + 1/3) / 2
    assert d.precision_low == pytest.approx(1 / 6)
    constant = detect(np.zeros(5), y)  # no information: AUC 0.5 and the base rate k/n
    assert constant.auc_high == 0.5 and constant.precision_high == pytest.approx(2 / 5)


def test_auc_is_mann_whitney_u_and_the_roc_area():
    rng = np.random.default_rng(0)
    s = rng.integers(0, 6, 60).astype(float)  # many ties
    y = rng.random(60) < 0.3
    u = stats.mannwhitneyu(s[y], s[~y]).statistic
    assert auc(s, y) == pytest.approx(u / (y.sum() * (~y).sum()))
    fpr, tpr = roc_curve(s, y)
    assert (fpr[0], tpr[0], fpr[-1], tpr[-1]) == (0.0, 0.0, 1.0, 1.0)
    assert np.trapezoid(tpr, fpr) == pytest.approx(auc(s, y))


def test_expected_directions():
    assert expected_direction({"method": "tracin"}) == "low"  # opponents
    assert expected_direction({"method": "tracin", "variant": "cosine"}) == "low"
    assert expected_direction({"method": "tracin", "variant": "self"}) == "high"
    assert expected_direction({"method": "loss"}) == "high"
    assert expected_direction({"method": "metadata"}) is None


def test_table_files_and_random_row(tmp_path, cstore):
    ids = cstore.scenario_ids[cstore.rows("train")]
    opp = np.arange(8.0)
    opp[list(CORRUPT_ROWS)] = [-2.0, -1.0]  # the two lowest: perfect in the low direction
    a = _write(tmp_path / "tracin.parquet", ids, opp)
    b = _write(tmp_path / "loss.parquet", ids[::-1], opp[::-1], method="loss")  # another row order: aligned by id
    res = score_detection(cstore.root, [a, b], tmp_path / "out")
    t = res["table"].set_index("score")
    assert t.loc["tracin", "expected"] == "low" and t.loc["tracin", "auc_expected"] == 1.0
    assert t.loc["tracin", "precision_low"] == 1.0 and t.loc["tracin", "auc_high"] == 0.0
    assert t.loc["loss", "expected"] == "high" and t.loc["loss", "auc_expected"] == 0.0
    assert t.loc["random", "auc_expected"] == 0.5 and t.loc["random", "precision_expected"] == pytest.approx(2 / 8)
    for name in ("detection.md", "detection.csv", "roc.png", "roc.pdf"):
        assert (tmp_path / "out" / name).is_file()
    assert "| tracin |" in (tmp_path / "out" / "detection.md").read_text()


def test_errors_name_the_column_and_the_ids(tmp_path, cstore):
    plain = _store(tmp_path / "plain", corrupted=False)
    ids = plain.scenario_ids[plain.rows("train")]
    path = _write(tmp_path / "s.parquet", ids, np.arange(8.0))
    with pytest.raises(ScoreError, match="column 'corrupted' is missing"):
        score_detection(plain, [path])
    short = _write(tmp_path / "short.parquet", cstore.scenario_ids[cstore.rows("train")][:6], np.arange(6.0))
    with pytest.raises(ScoreError, match="does not cover split 'train'.*2 missing"):
        score_detection(cstore, [short])


def test_cli(tmp_path, cstore):
    runner = CliRunner()
    ids = cstore.scenario_ids[cstore.rows("train")]
    good = _write(tmp_path / "meta.parquet", ids, np.arange(8.0), method="metadata")
    res = runner.invoke(app, ["score", "detect", str(good), "--data", str(cstore.root), "--out", str(tmp_path / "o")])
    assert res.exit_code == 0, res.output
    assert "| meta | metadata | none |" in res.output and (tmp_path / "o" / "roc.png").is_file()
    short = _write(tmp_path / "short.parquet", ids[:3], np.arange(3.0))
    res = runner.invoke(app, ["score", "detect", str(short), "--data", str(cstore.root)])
    assert res.exit_code == 2 and "does not cover" in res.output


def test_straight_through_speed_floor_same_plan_gradient_where_clamp_has_none():
    """A braking ego at standstill: the clamp passes no gradient to the controls, straight-through does."""
    import torch

    from gradcurriculum.planner.config import PlannerConfig
    from gradcurriculum.planner.planning_head import unicycle_rollout

    controls = torch.zeros(1, 10, 2)
    controls[..., 0] = -1.0  # braking [m/s^2]
    controls.requires_grad_()
    state = torch.tensor([[0.0, 0.0, 0.0, 0.0]])  # at rest: every speed would be < 0 before the floor
    plans = {}
    for floor in ("clamp", "straight_through"):
        plan, _ = unicycle_rollout(controls, state, speed_floor=floor)
        (g,) = torch.autograd.grad(plan[..., 0].sum(), controls)
        plans[floor] = (plan.detach(), g)
    assert torch.equal(plans["clamp"][0], plans["straight_through"][0])  # the forward is the paper's
    assert plans["clamp"][1].abs().sum() == 0 and plans["straight_through"][1][..., 0].gt(0).all()
    assert PlannerConfig().speed_floor == "clamp"
    with pytest.raises(ValueError, match="speed_floor"):
        PlannerConfig(speed_floor="soft")
