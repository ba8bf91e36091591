import numpy as np
import pandas as pd
import pytest

from gradcurriculum.experiments.tables import comparisons_table, correlation_table, metrics_table, per_seed_table

SEEDS = [3407, 42, 2024]


@pytest.fixture
def results():
    rng = np.random.default_rng(0)
    rows = []
    for m, base in [("uniform", 1.5), ("tracin", 1.3), ("metadata", 1.45)]:
        for s in SEEDS:
            for metric, scale in [("plan_ade", 1.0), ("plan_fde", 3.0)]:
                rows.append({"method": m, "seed": s, "metric": metric,
                             "value": base * scale + rng.normal(0, 0.02)})
    return pd.DataFrame(rows)


def test_metrics_table_bolds_the_lowest_mean(results):
    t = metrics_table(results)
    md = t.to_markdown()
    means = results[results.metric == "plan_ade"].groupby("method")["value"].mean()
    best = means.idxmin()
    assert best == "tracin"
    line = next(ln for ln in md.splitlines() if ln.startswith(f"| {best}"))
    assert line.count("**") == 4, "best planADE and planFDE are bold"
    assert "ddof = 0" in md and "CV (planADE)" in md
    std = results[(results.metric == "plan_ade") & (results.method == "uniform")]["value"].std(ddof=0)
    assert f"± {std:.3f}" in md


def test_latex_is_booktabs_with_caption(results):
    tex = metrics_table(results).to_latex()
    assert "\\toprule" in tex and "\\midrule" in tex and "\\bottomrule" in tex
    assert "\\textbf{" in tex and "\\caption{" in tex and "$\\pm$" in tex


def test_per_seed_and_comparisons(results, tmp_path):
    t = per_seed_table(results)
    assert list(t.frame.columns) == [f"seed {s}" for s in sorted(SEEDS)]
    c = comparisons_table(results, vs="uniform")
    assert list(c.frame.index) == ["tracin - uniform", "metadata - uniform"]
    assert "Warning" in c.caption and "ddof = 1" in c.caption
    paths = c.write(tmp_path)
    assert [p.suffix for p in paths] == [".md", ".tex"] and all(p.stat().st_size > 100 for p in paths)


def test_correlation_table():
    pairs = pd.DataFrame([{"a": "tracin", "b": "metadata", "rho": -0.014, "p": 0.31, "n": 5148},
                          {"a": "tracin", "b": "loss", "rho": 0.155, "p": 1e-9, "n": 5148}])
    t = correlation_table(pairs)
    md = t.to_markdown()
    assert "-0.014 (p=0.31)" in md and "5148 training scenarios" in t.caption
    assert t.frame.loc["metadata", "tracin"] == t.frame.loc["tracin", "metadata"]
    assert t.frame.loc["loss", "metadata"] == ""


@pytest.fixture
def baselines():
    # constant velocity far worse than every method; the ridge better than every method on planADE
    return pd.DataFrame([{"baseline": "constant_velocity", "metric": "plan_ade", "value": 5.569},
                         {"baseline": "constant_velocity", "metric": "plan_fde", "value": 15.956},
                         {"baseline": "ridge", "metric": "plan_ade", "value": 0.5},
                         {"baseline": "ridge", "metric": "cls_nr", "value": 40.0}])


def test_baselines_are_reference_rows_never_bold(results, baselines):
    t = metrics_table(results, baselines=baselines)
    assert list(t.frame.index[-2:]) == ["baseline: constant velocity", "baseline: ridge"]
    assert t.reference_rows == 2
    assert t.frame.loc["baseline: constant velocity", "planADE [m]"] == "5.569"
    assert t.frame.loc["baseline: ridge", "planFDE [m]"] == "" and t.frame.loc["baseline: ridge", "CV (planADE)"] == ""
    assert not t.bold.loc[["baseline: constant velocity", "baseline: ridge"]].to_numpy().any()
    assert t.bold.loc["tracin", "planADE [m]"], "the best method stays bold although the ridge is lower"
    md = t.to_markdown()
    lines = md.splitlines()
    sep = next(i for i, ln in enumerate(lines) if "reference planners (not methods)" in ln)
    assert lines[sep + 1].startswith("| baseline: constant velocity") and "**" not in lines[sep + 1]
    assert lines[sep - 1].startswith("| metadata"), "the separator comes after the last method"
    assert "reference planners, not methods" in t.caption and "constant velocity = present velocity held" in t.caption
    tex = t.to_latex()
    rule = tex.index("\\midrule", tex.index("metadata &"))  # the second rule: after the methods
    assert tex.count("\\midrule") == 2 and rule < tex.index("baseline: constant velocity")


def test_tables_without_baselines_are_unchanged(results, baselines):
    plain = metrics_table(results)
    assert plain.reference_rows == 0 and "baseline" not in plain.to_markdown()
    assert metrics_table(results, baselines=baselines.iloc[:0]).to_markdown() == plain.to_markdown()
    only_closed = metrics_table(results, baselines=baselines[baselines.metric == "cls_nr"])
    assert only_closed.reference_rows == 0, "a baseline without any of the table's metrics gets no row"


def _paired(results, metric, a, b):
    rows = results[results.metric == metric]
    x, y = (rows[rows.method == m].set_index("seed")["value"] for m in (a, b))
    return x.loc[sorted(x.index)].to_numpy(), y.loc[sorted(x.index)].to_numpy()


def test_all_pairs_table_against_scipy(results):
    """Every pair (the paper's Table V, TracIn vs metadata, among them), t and p as scipy's ttest_rel,
    Holm by hand, each row the earlier-listed method minus the later."""
    from scipy import stats

    extra = results[results.method == "uniform"].assign(method="loss_spl", value=lambda d: d["value"] * 0.97)
    four = pd.concat([results, extra])
    t = comparisons_table(four, "plan_ade")
    methods = list(pd.unique(four["method"]))
    pairs = [(methods[i], methods[j]) for i in range(4) for j in range(i + 1, 4)]
    assert list(t.frame.index) == [f"{a} - {b}" for a, b in pairs] and "tracin - metadata" in t.frame.index
    p_values = []
    for a, b in pairs:
        x, y = _paired(four, "plan_ade", a, b)
        ref = stats.ttest_rel(x, y)
        ci = ref.confidence_interval(0.95)
        row = t.frame.loc[f"{a} - {b}"]
        assert row["t"] == f"{ref.statistic:.2f}" and row["p (t)"] == f"{ref.pvalue:.3g}"
        assert row["mean diff"] == f"{(x - y).mean():+.3f}" and row["95% CI"] == f"[{ci.low:+.3f}, {ci.high:+.3f}]"
        assert row["d_z"] == f"{(x - y).mean() / (x - y).std(ddof=1):+.2f}"
        p_values.append(ref.pvalue)
    order = np.argsort(p_values)  # Holm step-down: (m - rank) * p, running maximum, capped at 1
    holm = np.minimum(1, np.maximum.accumulate([(len(order) - r) * p_values[i] for r, i in enumerate(order)]))
    for r, i in enumerate(order):
        assert t.frame.loc[f"{pairs[i][0]} - {pairs[i][1]}", "p (Holm)"] == f"{holm[r]:.3g}"
    assert "all pairs of methods" in t.caption


def test_exact_permutation_p_by_hand():
    """n = 3 paired differences (0.3, 0.1, -0.05), observed |sum| 0.35. The 8 sign patterns give
    |sum| = 0.45, 0.35, 0.25, 0.15, each twice (a pattern and its mirror): 4 of 8 reach 0.35, p = 0.5."""
    rows = [{"method": m, "seed": s, "metric": "plan_ade", "value": v}
            for s, (a, b) in enumerate([(1.3, 1.0), (1.1, 1.0), (0.95, 1.0)]) for m, v in (("a", a), ("b", b))]
    t = comparisons_table(pd.DataFrame(rows), "plan_ade")
    assert t.frame.loc["a - b", "p (perm.)"] == "0.5"
    assert t.frame.loc["a - b", "mean diff"] == f"{0.35 / 3:+.3f}"
