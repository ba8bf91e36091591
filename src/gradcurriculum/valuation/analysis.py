"""How score files relate: Spearman correlations with p-values, a heatmap, a TracIn-vs-metadata scatter.

p-values (``p_method`` says which): for n <= EXACT_MAX_N an exact permutation test over all
n! pairings (scipy.stats.permutation_test); for n < ASYMPTOTIC_MIN_N a Monte-Carlo
permutation test with PERMUTATIONS resamples (seeded); above that scipy's t-approximation.
Figures are colour-blind safe (ColorBrewer RdBu for the diverging heatmap, Okabe-Ito tiers)
and written as PNG and PDF; every file is replaced atomically, so re-running keeps working.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from gradcurriculum import palette
from gradcurriculum.valuation.scores import ScoreError, ScoreTable, coverage_error

EXACT_MAX_N = 8
ASYMPTOTIC_MIN_N = 50
PERMUTATIONS = 9999
OKABE_ITO = palette.TIERS  # blue, green, orange, vermillion: tiers low..top (the project's one palette)


def spearman(x: np.ndarray, y: np.ndarray, seed: int = 0) -> tuple[float, float, str]:
    """(rho, two-sided p, p_method)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    n = len(x)
    if n < 3:
        raise ScoreError(f"Spearman correlation needs >= 3 scenarios, got {n}")
    rho = float(stats.spearmanr(x, y).statistic)
    if math.isnan(rho):
        return rho, float("nan"), "undefined (constant input)"
    if n >= ASYMPTOTIC_MIN_N:
        return rho, float(stats.spearmanr(x, y).pvalue), "t-approximation"

    ry = stats.rankdata(y)
    ry = (ry - ry.mean()) / np.linalg.norm(ry - ry.mean())

    def statistic(a, axis=-1):  # permute x only: the pairing is what is tested; vectorised over resamples
        ra = stats.rankdata(a, axis=axis)
        ra = ra - ra.mean(axis=axis, keepdims=True)
        return (ra * ry).sum(axis=axis) / np.linalg.norm(ra, axis=axis)

    exact = n <= EXACT_MAX_N
    res = stats.permutation_test((x,), statistic, permutation_type="pairings",
                                 n_resamples=np.inf if exact else PERMUTATIONS, alternative="two-sided",
                                 vectorized=True, random_state=seed)
    return rho, float(res.pvalue), "exact permutation" if exact else f"permutation ({PERMUTATIONS} resamples)"


def aligned(tables: dict[str, ScoreTable]) -> pd.DataFrame:
    """The ``score`` of every table as one column, rows = the first table's ids (all tables must cover them)."""
    names = list(tables)
    ids = tables[names[0]].ids
    for n in names[1:]:
        msg = coverage_error(tables[n].ids, ids, f"score table {n!r}", f"the ids of {names[0]!r}")
        if msg:
            raise ScoreError(msg)
    return pd.DataFrame({n: tables[n].series().reindex(ids).to_numpy() for n in names}, index=ids)


def correlation_table(tables: dict[str, ScoreTable]) -> pd.DataFrame:
    """One row per pair: a, b, rho, p, p_method, n."""
    if len(tables) < 2:
        raise ScoreError("correlations need at least two score tables")
    df = aligned(tables)
    rows = []
    for a, b in itertools.combinations(df.columns, 2):
        rho, p, how = spearman(df[a].to_numpy(), df[b].to_numpy())
        rows.append({"a": a, "b": b, "rho": rho, "p": p, "p_method": how, "n": len(df)})
    return pd.DataFrame(rows)


def rho_matrix(pairs: pd.DataFrame, names: Sequence[str]) -> pd.DataFrame:
    m = pd.DataFrame(np.eye(len(names)), index=list(names), columns=list(names))
    for r in pairs.itertuples():
        m.loc[r.a, r.b] = m.loc[r.b, r.a] = r.rho
    return m


def _save(fig, stem: Path) -> list[Path]:
    """PNG and PDF, each rendered to a temporary file beside its target and renamed into place."""
    from gradcurriculum.io import save_figure_atomic

    return [save_figure_atomic(fig, stem.with_suffix(".png"), dpi=150, bbox_inches="tight"),
            save_figure_atomic(fig, stem.with_suffix(".pdf"), bbox_inches="tight")]


def heatmap(matrix: pd.DataFrame, stem: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = len(matrix)
    fig, ax = plt.subplots(figsize=(1.2 * k + 2, 1.0 * k + 1.5))
    im = ax.imshow(matrix.to_numpy(), cmap="RdBu_r", vmin=-1, vmax=1)
    ax.set_xticks(range(k), matrix.columns, rotation=30, ha="right")
    ax.set_yticks(range(k), matrix.index)
    for i in range(k):
        for j in range(k):
            v = matrix.iat[i, j]
            ax.text(j, i, f"{v:.2f}", ha="center", va="center", color="white" if abs(v) > 0.6 else "black")
    fig.colorbar(im, ax=ax, label="Spearman rho")
    ax.set_title("Score rank correlations")
    out = _save(fig, stem)
    plt.close(fig)
    return out


def scatter_by_tier(x: np.ndarray, y: np.ndarray, tier: np.ndarray, xlabel: str, ylabel: str, stem: Path,
                    tier_names: Sequence[str] = ("low", "medium", "high", "top")) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    markers = ("o", "s", "^", "D")  # shape as well as colour
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    for t in range(len(tier_names)):
        sel = tier == t
        if sel.any():
            ax.scatter(x[sel], y[sel], s=10, alpha=0.7, color=OKABE_ITO[t % 4], marker=markers[t % 4],
                       label=f"{tier_names[t]} (n={int(sel.sum())})")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.legend(title="metadata tier", fontsize=8)
    out = _save(fig, stem)
    plt.close(fig)
    return out


def correlate(tables: dict[str, ScoreTable], out_dir: str | Path) -> dict:
    """Write correlations.{csv,md}, heatmap.{png,pdf} and, given a TracIn and a metadata table, scatter.{png,pdf}."""
    from gradcurriculum.io import write_text_atomic

    out_dir = Path(out_dir)
    pairs = correlation_table(tables)  # before anything is written: bad input leaves no directory behind
    out_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out_dir / "correlations.csv", pairs.to_csv(index=False))
    md = ["| a | b | Spearman rho | p | p method | n |", "|---|---|---:|---:|---|---:|"]
    md += [f"| {r.a} | {r.b} | {r.rho:.3f} | {r.p:.3g} | {r.p_method} | {r.n} |" for r in pairs.itertuples()]
    write_text_atomic(out_dir / "correlations.md", "\n".join(md) + "\n")
    files = [out_dir / "correlations.csv", out_dir / "correlations.md"]
    files += heatmap(rho_matrix(pairs, list(tables)), out_dir / "heatmap")
    tracin = next((n for n, t in tables.items() if t.method.startswith("tracin")), None)
    meta = next((n for n, t in tables.items() if t.method == "metadata" and "tier" in t.frame), None)
    if tracin and meta:
        ids = tables[meta].ids
        x = tables[meta].series("score").to_numpy()
        y = tables[tracin].series("score").reindex(ids).to_numpy()
        tier = tables[meta].series("tier").to_numpy()
        files += scatter_by_tier(x, y, tier, f"{meta} (interaction difficulty)", f"{tracin} (raw, + = proponent)",
                                 out_dir / "scatter_tracin_metadata")
    return {"pairs": pairs, "files": [str(f) for f in files]}
