import numpy as np
import pytest

from gradcurriculum.curriculum.schedule import Schedule, effective_sample_size
from gradcurriculum.training.weighting import weight_summary


def test_phase_boundaries_paper_defaults():
    sch = Schedule()
    s = np.array([0.0, 0.5, 1.0])
    for e in (1, 2, 3):
        np.testing.assert_array_equal(sch.weights(s, e), [1, 1, 1])
    np.testing.assert_allclose(sch.weights(s, 4), [1, 1 + 2 * 0.2 * 0.5, 1 + 2 * 0.2])  # lambda = 1/5
    np.testing.assert_allclose(sch.weights(s, 8), [1, 2, 3])  # lambda = 1 at e_ramp
    np.testing.assert_allclose(sch.weights(s, 20), [1, 2, 3])


def test_n_eff_of_paper_setting_uniform_scores():
    # Scores uniform on [0, 1] after the ramp: w ~ U[1, 3]; n_eff / n = E[w]^2 / E[w^2] = 4 / (13/3) = 12/13.
    s = np.linspace(0, 1, 100_001)
    w = Schedule().weights(s, 20)
    assert effective_sample_size(w) / len(w) == pytest.approx(12 / 13, rel=1e-4)
    assert np.median(w) == pytest.approx(2.0)


def test_uniform_weights_n_eff_is_n_and_summary():
    assert effective_sample_size(np.ones(37)) == pytest.approx(37)
    summary = weight_summary(np.array([1.0, 1.0, 3.0, 3.0]))
    assert summary["n_eff"] == pytest.approx(64 / 20) and summary["w_q50"] == 2.0


def test_bad_schedule_and_scores():
    with pytest.raises(ValueError, match="e_warm < e_ramp"):
        Schedule(e_warm=5, e_ramp=5)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        Schedule().weights(np.array([1.2]), 10)
