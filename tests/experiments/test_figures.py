import numpy as np
import pandas as pd
import pytest

from gradcurriculum.experiments import figures
from scenes import make_items

SEEDS = [3407, 42, 2024]


@pytest.fixture
def results():
    rng = np.random.default_rng(1)
    return pd.DataFrame([{"method": m, "seed": s, "metric": k, "value": b + rng.normal(0, 0.03)}
                         for m, b in [("uniform", 1.5), ("tracin", 1.3), ("metadata", 1.4)]
                         for s in SEEDS for k in ("plan_ade", "plan_fde")])


def _is_png_and_pdf(paths):
    png, pdf = paths
    return png.read_bytes()[:4] == b"\x89PNG" and pdf.read_bytes()[:4] == b"%PDF"


def test_bar_sorted_by_mean_and_saved(results, tmp_path):
    fig = figures.bar_with_seeds(results)
    labels = [t.get_text() for t in fig.axes[0].get_xticklabels()]
    assert labels == ["tracin", "metadata", "uniform"]
    heights = [p.get_height() for p in fig.axes[0].patches]
    assert heights == sorted(heights)
    assert _is_png_and_pdf(figures.save(fig, tmp_path / "bar"))


def test_dot_whisker_has_a_panel_per_metric(results, tmp_path):
    fig = figures.dot_whisker(results)
    assert [ax.get_title() for ax in fig.axes] == ["planADE [m]", "planFDE [m]"]
    assert _is_png_and_pdf(figures.save(fig, tmp_path / "dots"))


def test_curves_use_best_seed(results, tmp_path):
    curves = pd.DataFrame([{"method": m, "seed": s, "epoch": e, "metric": "plan_ade", "value": 3.0 / e + s * 1e-5}
                           for m in ("uniform", "tracin", "metadata") for s in SEEDS for e in range(1, 6)])
    fig = figures.validation_curves(curves, results)
    best = results[(results.metric == "plan_ade") & (results.method == "tracin")].sort_values("value").iloc[0]
    assert f"tracin (seed {best.seed})" in [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    figures.save(fig, tmp_path / "curves")


def test_schedule_figure_reports_n_eff(tmp_path):
    fig = figures.schedule_figure(np.linspace(0, 1, 1001))
    assert "n_eff = 0.92 n" in fig.axes[1].get_title() and "median 2.00" in fig.axes[1].get_title()
    figures.save(fig, tmp_path / "schedule")


def test_quadrant_picks_one_per_quadrant(tmp_path):
    ids = [f"s{i}" for i in range(100)]
    rng = np.random.default_rng(0)
    t, m = pd.Series(rng.random(100), index=ids), pd.Series(rng.random(100), index=ids)
    picks = figures.pick_quadrant_examples(t, m)
    assert len(picks) == 4
    assert all(("Prop. 1" in q) != ("Eq. 1" in q) for q in picks), "each quadrant names the reading that upweights it"
    hi_hard = picks[figures.PROPONENT + ", hard"]
    assert t[hi_hard] > t.median() and m[hi_hard] > m.median()
    lo_easy = picks[figures.OPPONENT + ", easy"]
    assert t[lo_easy] < t.median() and m[lo_easy] < m.median()
    samples = [s for s, _ in make_items(4)]
    fig = figures.quadrant_examples(samples, list(picks))
    assert len(fig.axes) == 4
    figures.save(fig, tmp_path / "quadrants")


BASELINES = pd.DataFrame([{"baseline": "constant_velocity", "metric": "plan_ade", "value": 5.5},
                          {"baseline": "ridge", "metric": "plan_ade", "value": 1.2},
                          {"baseline": "ridge", "metric": "plan_fde", "value": 1.1}])


def _dashed(ax) -> dict[str, tuple]:
    """{label: (xdata, ydata)} of the dashed baseline lines of one axes."""
    return {ln.get_label(): (tuple(ln.get_xdata()), tuple(ln.get_ydata())) for ln in ax.get_lines()
            if ln.get_linestyle() == "--" and ln.get_label().startswith("baseline: ")}


def test_bar_draws_each_baseline_as_a_labelled_dashed_line(results, tmp_path):
    fig = figures.bar_with_seeds(results, baselines=BASELINES)
    ax = fig.axes[0]
    lines = _dashed(ax)
    assert set(lines) == {"baseline: constant velocity", "baseline: ridge"}
    assert lines["baseline: constant velocity"][1] == (5.5, 5.5)
    assert ax.get_ylim()[1] >= 5.5, "the y range reaches the highest baseline"
    assert {t.get_text() for t in ax.get_legend().get_texts()} == set(lines)
    assert _is_png_and_pdf(figures.save(fig, tmp_path / "bar"))
    assert not _dashed(figures.bar_with_seeds(results).axes[0])


def test_dots_draw_a_vertical_baseline_line_only_where_the_baseline_has_the_metric(results, tmp_path):
    fig = figures.dot_whisker(results, baselines=BASELINES)
    ade, fde = (_dashed(ax) for ax in fig.axes[:2])
    assert ade["baseline: constant velocity"][0] == (5.5, 5.5) and ade["baseline: ridge"][0] == (1.2, 1.2)
    assert set(fde) == {"baseline: ridge"} and fde["baseline: ridge"][0] == (1.1, 1.1)
    assert _is_png_and_pdf(figures.save(fig, tmp_path / "dots"))


def test_curves_draw_the_baselines(results, tmp_path):
    curves = pd.DataFrame([{"method": m, "seed": s, "epoch": e, "metric": "plan_ade", "value": 3.0 / e}
                           for m in ("uniform", "tracin", "metadata") for s in SEEDS for e in range(1, 4)])
    fig = figures.validation_curves(curves, results, baselines=BASELINES)
    lines = _dashed(fig.axes[0])
    assert lines["baseline: ridge"][1] == (1.2, 1.2)
    assert "baseline: ridge" in [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    figures.save(fig, tmp_path / "curves")


def test_every_registered_baseline_gets_its_own_line_style():
    # Coinciding baselines (route following and constant acceleration can be 0.1 m apart) must stay
    # apart: one (colour, dashes) per planner.baselines entry, none repeated.
    from gradcurriculum.palette import BASELINE_STYLES
    from gradcurriculum.planner.baselines import BASELINES

    assert len(BASELINE_STYLES) >= len(BASELINES)
    assert len({(c, tuple(d[1])) for c, d in BASELINE_STYLES}) == len(BASELINE_STYLES)
