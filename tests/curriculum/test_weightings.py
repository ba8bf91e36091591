import numpy as np
import pandas as pd
import pytest

from gradcurriculum.curriculum.schedule import Schedule
from gradcurriculum.curriculum.weightings import ScheduledWeighting, SelectionWeighting, SelfPacedWeighting
from gradcurriculum.training.weighting import Weighting

IDS = np.array([f"s{i}" for i in range(10)])
SCORES = pd.Series(np.linspace(0, 1, 10), index=IDS)


def test_scheduled_weighting_is_a_weighting_and_follows_ids():
    w = ScheduledWeighting(SCORES)
    assert isinstance(w, Weighting)
    shuffled = IDS[::-1]
    np.testing.assert_allclose(w.weights(shuffled, 20), 1 + 2 * SCORES[shuffled].to_numpy())
    np.testing.assert_array_equal(w.weights(IDS, 3), np.ones(10))


def test_upweight_low_reverses_direction():
    hi, lo = ScheduledWeighting(SCORES), ScheduledWeighting(SCORES, upweight="low")
    assert hi.weights(IDS, 20)[-1] == pytest.approx(3.0) and lo.weights(IDS, 20)[-1] == pytest.approx(1.0)
    assert lo.weights(IDS, 20)[0] == pytest.approx(3.0)
    np.testing.assert_allclose(hi.weights(IDS, 20) + lo.weights(IDS, 20), 1 + 1 + 2)


def test_missing_ids_and_bad_scores():
    with pytest.raises(KeyError, match="1 scenario ids have no score.*'zz'"):
        ScheduledWeighting(SCORES).weights(np.array(["s1", "zz"]), 5)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        ScheduledWeighting(SCORES * 2)
    with pytest.raises(ValueError, match="mechanism"):
        ScheduledWeighting(SCORES, mechanism="magic")


@pytest.mark.parametrize("n,fraction,k", [(10, 0.2, 2), (1000, 0.2, 200), (7, 0.5, 4), (3, 0.01, 1)])
def test_selection_keeps_exactly_k(n, fraction, k):
    ids = np.array([f"x{i}" for i in range(n)])
    scores = pd.Series(np.random.default_rng(0).random(n), index=ids)
    for which in ("top", "bottom", "random"):
        keep = SelectionWeighting(scores, fraction, which).train_subset(ids)
        assert keep.sum() == k, which


def test_selection_top_bottom_random():
    top = SelectionWeighting(SCORES, 0.2, "top").train_subset(IDS)
    bottom = SelectionWeighting(SCORES, 0.2, "bottom").train_subset(IDS)
    assert IDS[top].tolist() == ["s8", "s9"] and IDS[bottom].tolist() == ["s0", "s1"]
    r1 = SelectionWeighting(None, 0.5, "random", seed=1).train_subset(IDS)
    r2 = SelectionWeighting(None, 0.5, "random", seed=2).train_subset(IDS)
    assert r1.sum() == r2.sum() == 5 and not np.array_equal(r1, r2)


def test_spl_admits_easy_first_and_grows():
    spl = SelfPacedWeighting(start_fraction=0.3, full_epoch=5)
    losses = np.array([5.0, 0.1, 3.0, 0.2, 9.0, 0.3, 4.0, 0.4, 8.0, 0.5])
    w1 = spl.weights(IDS, 1, losses)
    assert IDS[w1 > 0].tolist() == ["s1", "s3", "s5"]  # the 3 lowest losses
    counts = [int((spl.weights(IDS, e, losses) > 0).sum()) for e in range(1, 7)]
    assert counts == sorted(counts) and counts[0] == 3 and counts[-2:] == [10, 10]
    with pytest.raises(ValueError, match="needs the current per-scenario losses"):
        spl.weights(IDS, 1)


def test_spl_linear_mode_downweights_harder_and_keeps_mean_one():
    spl = SelfPacedWeighting(start_fraction=0.5, full_epoch=4, mode="linear")
    losses = np.arange(1.0, 11.0)
    w = spl.weights(IDS, 1, losses)
    assert w.mean() == pytest.approx(1.0)
    assert np.all(np.diff(w) <= 0) and w[-1] == 0 and w[0] > w[4] > 0


def test_schedule_object_is_used():
    w = ScheduledWeighting(SCORES, Schedule(e_warm=0, e_ramp=1, w_max=5))
    assert w.weights(IDS, 1)[-1] == pytest.approx(5.0)
