"""Figures of the paper as functions of the results / curves / score tables (PNG and PDF).

Colours come from ``gradcurriculum.palette`` (Okabe-Ito, colour-blind safe). Each function takes tables, draws
on a new figure and returns it; ``save`` writes both formats. Nothing here trains.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from gradcurriculum.curriculum.schedule import Schedule, effective_sample_size  # noqa: E402
from gradcurriculum.experiments.tables import METRIC_LABELS, baseline_label  # noqa: E402
from gradcurriculum.io import save_figure_atomic  # noqa: E402
from gradcurriculum.palette import BASELINE_STYLES, BLACK, GREY, OKABE_ITO, TIERS  # noqa: E402
from gradcurriculum.palette import method_colours as _colours  # noqa: E402


def save(fig, out_stem: str | Path) -> list[Path]:
    """Write ``<stem>.png`` and ``<stem>.pdf``, each whole or not at all (``io.save_figure_atomic``)."""
    out_stem = Path(out_stem)
    try:
        return [save_figure_atomic(fig, out_stem.with_suffix(f".{ext}"), dpi=150, bbox_inches="tight")
                for ext in ("png", "pdf")]
    finally:
        plt.close(fig)


def _baseline_values(baselines: pd.DataFrame | None, metric: str) -> list[tuple[str, float]]:
    """[(baseline, value)] of one metric from a baselines table (columns baseline, metric, value)."""
    if baselines is None or baselines.empty:
        return []
    rows = baselines[baselines["metric"] == metric]
    return [(str(b), float(v)) for b, v in zip(rows["baseline"], rows["value"]) if np.isfinite(v)]


def _baseline_lines(ax, baselines: pd.DataFrame | None, metric: str, vertical: bool = False) -> list:
    """A dashed line per baseline at its value of ``metric`` (horizontal, or vertical), labelled."""
    draw = ax.axvline if vertical else ax.axhline
    names = list(pd.unique(baselines["baseline"])) if baselines is not None and not baselines.empty else []
    lines = []
    for name, v in _baseline_values(baselines, metric):
        colour, dashes = BASELINE_STYLES[names.index(name) % len(BASELINE_STYLES)]
        lines.append(draw(v, color=colour, ls=dashes, lw=1.3, zorder=2.5, label=baseline_label(name)))
    return lines  # above the bars (zorder 1), below the seed dots (3)


def _ordered_methods(results: pd.DataFrame, metric: str = "plan_ade") -> list[str]:
    means = results[results["metric"] == metric].groupby("method")["value"].mean()
    return list(means.sort_values().index)


def bar_with_seeds(results: pd.DataFrame, metric: str = "plan_ade", baselines: pd.DataFrame | None = None):
    """Mean bar per method, +-1 population sd whiskers, one marker per seed; baselines as dashed lines."""
    rows = results[results["metric"] == metric]
    methods = _ordered_methods(results, metric)
    colours = _colours(methods)
    fig, ax = plt.subplots(figsize=(1.2 + 0.9 * len(methods), 3.6))
    for i, m in enumerate(methods):
        v = rows[rows["method"] == m]["value"].to_numpy()
        ax.bar(i, v.mean(), yerr=v.std(ddof=0), color=colours[m], alpha=0.75, capsize=4, edgecolor=BLACK, lw=0.6)
        jitter = np.linspace(-0.18, 0.18, len(v)) if len(v) > 1 else np.zeros(1)
        ax.scatter(i + jitter, v, color=BLACK, s=14, zorder=3)
    ax.set_xticks(range(len(methods)), methods, rotation=30, ha="right")
    ax.set_ylabel(METRIC_LABELS.get(metric, metric))
    ax.set_title(f"{METRIC_LABELS.get(metric, metric)}: mean ± 1 sd (ddof = 0), dots = seeds", fontsize=9)
    if _baseline_lines(ax, baselines, metric):
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return fig


def dot_whisker(results: pd.DataFrame, metrics: list[str] | None = None, baselines: pd.DataFrame | None = None):
    """Methods x metrics: mean dot, +-1 sd whisker, per-seed markers; methods sorted by planning ADE.

    Baselines: a dashed vertical line in each panel whose metric they have.
    """
    metrics = metrics or [m for m in METRIC_LABELS if m in set(results["metric"])]
    methods = _ordered_methods(results)
    colours = _colours(methods)
    fig, axes = plt.subplots(1, len(metrics), figsize=(2.6 * len(metrics), 0.45 * len(methods) + 1.2), sharey=True,
                             squeeze=False)
    legend = {}
    for ax, metric in zip(axes[0], metrics, strict=True):
        legend |= {line.get_label(): line for line in _baseline_lines(ax, baselines, metric, vertical=True)}
        rows = results[results["metric"] == metric]
        for i, m in enumerate(methods):
            v = rows[rows["method"] == m]["value"].to_numpy()
            if not len(v):
                continue
            ax.errorbar(v.mean(), i, xerr=v.std(ddof=0), fmt="o", color=colours[m], capsize=3)
            ax.scatter(v, np.full(len(v), i + 0.18), marker="|", color=colours[m], s=40)
        ax.set_title(METRIC_LABELS.get(metric, metric), fontsize=9)
        ax.grid(axis="x", alpha=0.3)
    axes[0][0].set_yticks(range(len(methods)), methods)
    axes[0][0].invert_yaxis()
    if legend:
        fig.legend(list(legend.values()), list(legend), loc="upper center", bbox_to_anchor=(0.5, 0.0),
                   ncol=len(legend), fontsize=7, frameon=False)  # below the panels (save crops tight)
    return fig


def validation_curves(curves: pd.DataFrame, results: pd.DataFrame, metric: str = "plan_ade",
                      baselines: pd.DataFrame | None = None):
    """Validation ``metric`` per epoch for the best seed (lowest final value) of each method.

    ``curves``: columns method, seed, epoch, metric, value (one row per run x epoch x metric);
    ``baselines`` (columns baseline, metric, value): a dashed horizontal line each.
    """
    rows = curves[curves["metric"] == metric]
    final = results[results["metric"] == metric]
    methods = _ordered_methods(results, metric)
    colours = _colours(methods)
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for m in methods:
        fm = final[final["method"] == m]
        if fm.empty:
            continue
        best_seed = fm.loc[fm["value"].idxmin(), "seed"]
        c = rows[(rows["method"] == m) & (rows["seed"] == best_seed)].sort_values("epoch")
        ax.plot(c["epoch"], c["value"], marker=".", color=colours[m], label=f"{m} (seed {best_seed})")
    _baseline_lines(ax, baselines, metric)
    ax.set_xlabel("epoch")
    ax.set_ylabel(f"validation {METRIC_LABELS.get(metric, metric)}")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return fig


def schedule_figure(scores: np.ndarray, schedule: Schedule | None = None, epochs: int = 20):
    """Weight trajectories of the score tiers (20/50/80th percentiles) and the final weight histogram."""
    schedule = schedule or Schedule()
    scores = np.asarray(scores, dtype=np.float64)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.4))
    e = np.arange(1, epochs + 1)
    for q, colour in zip((0.2, 0.5, 0.8, 1.0), TIERS, strict=True):
        s = np.quantile(scores, q)
        ax1.plot(e, [schedule.weights(np.array([s]), k)[0] for k in e], color=colour,
                 label=f"score at {int(q * 100)}th pct ({s:.2f})")
    ax1.axvline(schedule.e_warm, ls=":", color=GREY)
    ax1.axvline(schedule.e_ramp, ls=":", color=GREY)
    ax1.set_xlabel("epoch")
    ax1.set_ylabel("weight")
    ax1.legend(fontsize=7)
    final = schedule.weights(scores, epochs)
    ax2.hist(final, bins=40, color=OKABE_ITO[0], alpha=0.8)
    ratio = effective_sample_size(final) / len(final)
    ax2.set_title(f"final weights: median {np.median(final):.2f}, n_eff = {ratio:.2f} n", fontsize=9)
    ax2.set_xlabel("weight")
    return fig


def quadrant_examples(samples: list[dict], titles: list[str]):
    """Four scenarios (one per quadrant of the TracIn x metadata plane) drawn on their maps."""
    from gradcurriculum.scenario.plot import draw_scenario

    fig, axes = plt.subplots(2, 2, figsize=(10, 10))
    for ax, sample, title in zip(axes.flat, samples, titles, strict=False):
        draw_scenario(ax, sample, title)
    for ax in list(axes.flat)[len(samples):]:
        ax.axis("off")
    fig.tight_layout()
    return fig


# Which reading of the paper upweights each TracIn side (README "TracIn sign"), so a quadrant title says it.
PROPONENT = "high TracIn (proponent; Prop. 1 reading upweights)"
OPPONENT = "low TracIn (opponent; Eq. 1 / Alg. 1 reading upweights)"


def pick_quadrant_examples(tracin: pd.Series, metadata: pd.Series) -> dict[str, str]:
    """The scenario deepest in each quadrant (by percentile ranks): {quadrant label: scenario_id}."""
    joined = pd.concat({"t": tracin.rank(pct=True), "m": metadata.rank(pct=True)}, axis=1).dropna()
    picks = {}
    for label, (st, sm) in {PROPONENT + ", hard": (1, 1), PROPONENT + ", easy": (1, -1),
                            OPPONENT + ", hard": (-1, 1), OPPONENT + ", easy": (-1, -1)}.items():
        depth = st * (joined["t"] - 0.5) + sm * (joined["m"] - 0.5)
        inside = joined[(st * (joined["t"] - 0.5) > 0) & (sm * (joined["m"] - 0.5) > 0)]
        if len(inside):
            picks[label] = str(depth.loc[inside.index].idxmax())
    return picks
