"""Statistics against scipy called directly, closed-form cases and the conventions of DESIGN.md."""

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from gradcurriculum.experiments.stats import compare_methods, compare_paired, stats_json, summarise

SEEDS = [3407, 42, 2024, 7, 11]


def table(values: dict[str, list[float]], metric="plan_ade", seeds=SEEDS) -> pd.DataFrame:
    rows = [{"method": m, "seed": s, "metric": metric, "value": v}
            for m, vs in values.items() for s, v in zip(seeds, vs, strict=False)]
    return pd.DataFrame(rows)


def test_summary_uses_population_std_and_cv():
    v = [1.0, 2.0, 4.0]
    (s,) = summarise(table({"base": v}), "plan_ade")
    assert s.n == 3 and s.mean == pytest.approx(7 / 3)
    assert s.std == pytest.approx(np.std(v, ddof=0)) and s.std != pytest.approx(np.std(v, ddof=1))
    assert s.cv == pytest.approx(np.std(v) / np.mean(v))
    assert s.values == {3407: 1.0, 42: 2.0, 2024: 4.0}


def test_paired_t_matches_scipy_and_dz_uses_ddof1():
    a = [1.30, 1.21, 1.45, 1.38, 1.25]
    b = [1.40, 1.26, 1.52, 1.37, 1.33]
    c = compare_paired(dict(zip(SEEDS, a)), dict(zip(SEEDS, b)), "a", "b", "plan_ade")
    ref = stats.ttest_rel(a, b)
    diff = np.subtract(a, b)
    assert c.t == pytest.approx(ref.statistic) and c.p == pytest.approx(ref.pvalue) and c.df == 4
    assert c.d_z == pytest.approx(diff.mean() / diff.std(ddof=1))
    half = stats.t.ppf(0.975, 4) * diff.std(ddof=1) / math.sqrt(5)
    assert (c.ci_low, c.ci_high) == pytest.approx((diff.mean() - half, diff.mean() + half))
    assert c.p_wilcoxon == pytest.approx(stats.wilcoxon(diff, method="exact").pvalue)


def test_permutation_exact_enumeration_floor_at_n3():
    # Every diff negative: only the observed pattern and its mirror are as extreme -> 2/8.
    c = compare_paired({1: 1.0, 2: 2.0, 3: 3.0}, {1: 1.5, 2: 2.7, 3: 3.9}, "a", "b", "m")
    assert c.p_permutation == pytest.approx(0.25)
    assert c.p_wilcoxon_min == pytest.approx(0.25)
    assert any("cannot reach" in n for n in c.notes)


def test_permutation_matches_hand_enumeration_n5():
    diff = np.array([0.3, -0.1, 0.4, 0.2, 0.5])
    c = compare_paired(dict(zip(SEEDS, diff)), dict.fromkeys(SEEDS, 0.0), "a", "b", "m")
    signs = np.array(np.meshgrid(*[[-1, 1]] * 5)).reshape(5, -1).T
    means = (signs * diff).mean(1)
    expected = np.mean(np.abs(means) >= abs(diff.mean()) - 1e-12)
    assert c.p_permutation == pytest.approx(expected)


def test_identical_methods_flagged_p_one():
    v = [1.2, 1.3, 1.1]
    c = compare_paired(dict(zip(SEEDS, v)), dict(zip(SEEDS, v)), "a", "b", "m")
    assert c.p == 1.0 and math.isnan(c.d_z) and c.p_permutation == 1.0 and c.p_wilcoxon is None
    assert any("d_z undefined" in n for n in c.notes)


def test_constant_shift_infinite_t():
    v = [1.2, 1.3, 1.1]
    c = compare_paired(dict(zip(SEEDS, v)), {s: x + 0.5 for s, x in zip(SEEDS, v)}, "a", "b", "m")
    assert c.mean_diff == pytest.approx(-0.5) and c.t == -math.inf and c.p == 0.0


def test_shift_plus_noise_gives_expected_t():
    rng = np.random.default_rng(0)
    b = rng.normal(1.5, 0.1, 5)
    noise = np.array([0.01, -0.02, 0.015, -0.005, 0.0])
    a = b - 0.2 + noise
    c = compare_paired(dict(zip(SEEDS, a)), dict(zip(SEEDS, b)), "a", "b", "m")
    d = a - b
    assert c.t == pytest.approx(d.mean() / (d.std(ddof=1) / math.sqrt(5)))


def test_holm_ordering_and_values():
    df = table({"base": [1.5, 1.6, 1.4, 1.55, 1.45], "good": [1.2, 1.25, 1.15, 1.22, 1.18],
                "same": [1.51, 1.58, 1.42, 1.54, 1.46], "meh": [1.45, 1.62, 1.33, 1.5, 1.41]})
    _, comps, _ = compare_methods(df, "plan_ade", vs="base")
    raw = np.array([c.p for c in comps])
    order = np.argsort(raw)
    m = len(raw)
    expected = np.maximum.accumulate(np.minimum(1, raw[order] * (m - np.arange(m))))
    np.testing.assert_allclose(np.array([c.p_holm for c in comps])[order], expected)
    assert all(c.p_holm >= c.p for c in comps)


def test_warnings_for_few_seeds_and_unknown_vs():
    df = table({"a": [1, 2, 3], "b": [1.5, 2.5, 2.9]}, seeds=SEEDS[:3])
    out = stats_json(df, "plan_ade")
    assert any("low power" in w for w in out["warnings"]) and any("cannot" in w for w in out["warnings"])
    assert set(out["comparisons"][0]) >= {"a", "b", "n", "mean_diff", "ci_low", "ci_high", "t", "df", "p", "d_z",
                                          "p_permutation", "p_wilcoxon", "p_holm"}
    with pytest.raises(ValueError, match="--vs 'zzz'"):
        compare_methods(df, "plan_ade", vs="zzz")


def test_welch_matches_scipy():
    x, y = [1.0, 1.4, 1.2, 1.1], [1.5, 1.3, 1.7]
    df = pd.concat([table({"a": x}), table({"b": y}, seeds=[1, 2, 3])])
    _, (c,), _ = compare_methods(df, "plan_ade", paired=False)
    ref = stats.ttest_ind(x, y, equal_var=False)
    assert c.t == pytest.approx(ref.statistic) and c.p == pytest.approx(ref.pvalue) and c.test == "Welch t"


def test_bad_tables():
    with pytest.raises(ValueError, match="missing columns"):
        summarise(pd.DataFrame({"method": ["a"], "value": [1.0]}), "plan_ade")
    with pytest.raises(ValueError, match="no rows for metric 'plan_fde'"):
        summarise(table({"a": [1, 2]}), "plan_fde")
