"""Known-answer detection: how well a score file finds the corrupted training scenarios of a store.

A store made by ``gradcurriculum data corrupt`` has a bool manifest column ``corrupted``
(``CORRUPTED_COLUMN``) on its training split. For each score file this reports, in both
directions (``high``: a high score flags a corrupted scenario; ``low``: a low one):

- the ROC AUC, the Mann-Whitney U of the corrupted scores against the clean ones over
  ``n_corrupted x n_clean``: the chance that a random corrupted scenario is ranked above a
  random clean one, ties counted one half (scores are ranked with average ranks). The two
  directions sum to exactly 1;
- the precision at k, k = the number of corrupted scenarios: the share of corrupted ones among
  the k most flagged. Ties at the k-th place are broken at random *in expectation*: every
  scenario above the tied group counts, and the remaining places take the tied group's
  corrupted share (so a constant score gets k/n, the base rate, not an artefact of row order);
- ``p_value``: the two-sided Mann-Whitney test of "corrupted and clean scores come from one
  distribution" (scipy, tie-corrected; the same for both directions).

Expected direction (``expected_direction``): TracIn and influence ``dot``/``cosine`` scores are
``+g_i . g_val`` (positive = proponent), so a corrupted scenario should be an opponent: ``low``;
self-influence ``|g_i|^2`` and the training loss: ``high``; metadata never sees the future
labels, so none is expected (and it should sit near 0.5).

The reference row ``random`` is analytic, not a seeded draw: a score independent of the
labels has expected AUC 0.5 and expected precision at k equal to k/n.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from gradcurriculum import palette
from gradcurriculum.scenario.store import CORRUPTED_COLUMN
from gradcurriculum.valuation.scores import ScoreError, ScoreTable

DIRECTIONS = ("high", "low")
RANDOM_ROW = "random"


@dataclass
class Detection:
    """One score's detection of ``k`` corrupted among ``n`` scenarios, both directions."""

    auc_high: float
    precision_high: float
    precision_low: float
    p_value: float
    n: int
    k: int

    @property
    def auc_low(self) -> float:
        return 1.0 - self.auc_high


def corrupted_labels(store, split: str = "train") -> np.ndarray:
    """The ``corrupted`` column on ``split`` rows, in store order; errors name the manifest and column."""
    where = f"{store.root / 'manifest.parquet'}: column {CORRUPTED_COLUMN!r}"
    if CORRUPTED_COLUMN not in store.manifest.columns:
        raise ScoreError(f"{where} is missing; detection needs a store with planted corruptions "
                         "(make one with `gradcurriculum data corrupt`)")
    col = store.manifest[CORRUPTED_COLUMN].iloc[store.rows(split)]
    if not pd.api.types.is_bool_dtype(col) or col.isna().any():
        raise ScoreError(f"{where} is {col.dtype}" + (" with missing values" if col.isna().any() else "")
                         + "; expected bool (True = corrupted)")
    labels = col.to_numpy(dtype=bool)
    k = int(labels.sum())
    if k == 0 or k == len(labels):
        raise ScoreError(f"{where} marks {k} of the {len(labels)} {split!r} scenarios as corrupted; "
                         "detection needs at least one corrupted and one clean scenario")
    return labels


def auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """ROC AUC of ``scores`` for ``labels`` (True = positive), high = positive, ties one half."""
    scores, labels = np.asarray(scores, np.float64), np.asarray(labels, bool)
    k, n = int(labels.sum()), len(labels)
    ranks = stats.rankdata(scores, method="average")  # 1..n, tied scores share their mean rank
    u = ranks[labels].sum() - k * (k + 1) / 2  # Mann-Whitney U of the positives
    return float(u / (k * (n - k)))


def precision_at_k(scores: np.ndarray, labels: np.ndarray, k: int | None = None) -> float:
    """Expected share of positives among the ``k`` highest scores (default k = number of positives),
    with ties at the k-th place broken uniformly at random (see the module docstring)."""
    scores, labels = np.asarray(scores, np.float64), np.asarray(labels, bool)
    k = int(labels.sum()) if k is None else int(k)
    if not 0 < k <= len(scores):
        raise ValueError(f"k={k}: need 0 < k <= {len(scores)}")
    threshold = np.sort(scores)[::-1][k - 1]  # the k-th highest score
    above, tied = scores > threshold, scores == threshold
    places = k - int(above.sum())  # filled from the tied group
    hits = labels[above].sum() + places * labels[tied].sum() / tied.sum()
    return float(hits / k)


def detect(scores: np.ndarray, labels: np.ndarray) -> Detection:
    """AUC and precision at k in both directions, and the Mann-Whitney p-value."""
    scores, labels = np.asarray(scores, np.float64), np.asarray(labels, bool)
    if scores.shape != labels.shape:
        raise ValueError(f"{scores.shape} scores for {labels.shape} labels")
    p = float(stats.mannwhitneyu(scores[labels], scores[~labels], alternative="two-sided").pvalue)
    return Detection(auc(scores, labels), precision_at_k(scores, labels), precision_at_k(-scores, labels), p,
                     len(labels), int(labels.sum()))


def expected_direction(meta: dict) -> str | None:
    """``low`` (opponents), ``high`` or None (no expectation), from a score file's provenance."""
    method = str(meta.get("method", ""))
    variant = str(meta.get("variant", "dot"))
    if method.startswith(("tracin", "influence")):
        return "high" if variant == "self" or method.endswith("-self") else "low"
    if method == "loss":
        return "high"
    return None


def roc_curve(scores: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(false-positive rates, true-positive rates) at every distinct threshold, high = positive.

    Tied scores move the curve diagonally in one step, so the trapezoid area equals ``auc``.
    """
    scores, labels = np.asarray(scores, np.float64), np.asarray(labels, bool)
    order = np.argsort(-scores, kind="stable")
    s, y = scores[order], labels[order]
    last = np.r_[np.flatnonzero(np.diff(s) != 0), len(s) - 1]  # last index of each tied group
    tp = np.cumsum(y)[last]
    fp = (last + 1) - tp
    return np.r_[0.0, fp / (~labels).sum()], np.r_[0.0, tp / labels.sum()]


def detection_table(tables: dict[str, ScoreTable], labels: np.ndarray) -> pd.DataFrame:
    """One row per score table (each in ``labels``' order), then the analytic ``random`` row."""
    rows = []
    for name, table in tables.items():
        d = detect(table.frame["score"].to_numpy(), labels)
        exp = expected_direction(table.meta)
        best = exp or ("high" if d.auc_high >= 0.5 else "low")
        rows.append({
            "score": name, "method": table.method, "variant": table.meta.get("variant"),
            "loss": table.meta.get("loss"), "expected": exp or "none",
            "auc_expected": d.auc_high if best == "high" else d.auc_low,
            "precision_expected": d.precision_high if best == "high" else d.precision_low,
            "auc_high": d.auc_high, "precision_high": d.precision_high,
            "auc_low": d.auc_low, "precision_low": d.precision_low,
            "p_value": d.p_value, "n": d.n, "k": d.k,
        })
    n, k = len(labels), int(labels.sum())
    rows.append({"score": RANDOM_ROW, "method": "random (analytic expectation)", "variant": None, "loss": None,
                 "expected": "none", "auc_expected": 0.5, "precision_expected": k / n, "auc_high": 0.5,
                 "precision_high": k / n, "auc_low": 0.5, "precision_low": k / n, "p_value": 1.0, "n": n, "k": k})
    return pd.DataFrame(rows)


def markdown(table: pd.DataFrame) -> str:
    """The table as markdown; the ``expected`` columns use the expected direction (or, with none, the better one)."""
    head = ("| score | method | expected | AUC (expected) | P@k (expected) | AUC high | P@k high | AUC low | P@k low "
            "| p (MWU) | n | k |")
    lines = [head, "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in table.itertuples():
        method = r.method + "".join(f" {v}" for v in (r.variant, r.loss) if isinstance(v, str))
        lines.append(f"| {r.score} | {method} | {r.expected} | {r.auc_expected:.3f} | {r.precision_expected:.3f} "
                     f"| {r.auc_high:.3f} | {r.precision_high:.3f} | {r.auc_low:.3f} | {r.precision_low:.3f} "
                     f"| {r.p_value:.3g} | {r.n} | {r.k} |")
    return "\n".join(lines) + "\n"


def roc_figure(tables: dict[str, ScoreTable], labels: np.ndarray, table: pd.DataFrame, stem: Path) -> list[Path]:
    """ROC curves, one per score in its expected direction (else the better one), with the chance diagonal."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gradcurriculum.valuation.analysis import _save

    fig, ax = plt.subplots(figsize=(5.5, 5.0))
    ax.plot([0, 1], [0, 1], color=palette.GREY, ls="--", lw=1, label="random (AUC 0.5)")
    styles = ("-", "--", "-.", ":")
    for i, (name, t) in enumerate(tables.items()):
        row = table.iloc[i]
        high = row["expected"] == "high" or (row["expected"] == "none" and row["auc_high"] >= 0.5)
        s = t.frame["score"].to_numpy()
        fpr, tpr = roc_curve(s if high else -s, labels)
        colour = palette.OKABE_ITO[i % len(palette.OKABE_ITO)]
        ax.plot(fpr, tpr, color=colour, ls=styles[(i // len(palette.OKABE_ITO)) % len(styles)], lw=1.5,
                label=f"{name} ({'high' if high else 'low'} = corrupted, AUC {row['auc_expected']:.2f})")
    ax.set_xlabel("false-positive rate (clean flagged)")
    ax.set_ylabel("true-positive rate (corrupted found)")
    ax.set_title(f"Finding {int(labels.sum())} corrupted of {len(labels)} training scenarios")
    ax.legend(fontsize=7, loc="lower right")
    ax.set_aspect("equal")
    out = _save(fig, stem)
    plt.close(fig)
    return out


def score_detection(store, paths: Sequence[str | Path], out_dir: str | Path | None = None,
                    names: Sequence[str] | None = None) -> dict:
    """Detection table of score files on ``store``'s training split; with ``out_dir``, write
    detection.{md,csv} and roc.{png,pdf} there (each atomically). Returns {"table", "markdown", "files"}."""
    from gradcurriculum.io import write_text_atomic
    from gradcurriculum.scenario.store import ScenarioStore
    from gradcurriculum.valuation.scores import load_scores

    store = store if isinstance(store, ScenarioStore) else ScenarioStore(store)
    if not paths:
        raise ScoreError("detection needs at least one score file")
    labels = corrupted_labels(store)
    names = list(names) if names is not None else [Path(p).stem for p in paths]
    if len(set(names)) != len(names):
        names = [f"{Path(p).parent.name}/{Path(p).stem}" for p in paths]
    tables = {n: load_scores(p, store, "train") for n, p in zip(names, paths, strict=True)}  # store order
    table = detection_table(tables, labels)
    md = markdown(table)
    files = []
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        files += [write_text_atomic(out_dir / "detection.md", md),
                  write_text_atomic(out_dir / "detection.csv", table.to_csv(index=False))]
        files += roc_figure(tables, labels, table, out_dir / "roc")
    return {"table": table, "markdown": md, "files": [str(f) for f in files]}
