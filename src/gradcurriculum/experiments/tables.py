"""Result tables as Markdown and LaTeX (booktabs), best values in bold, captions that state conventions.

Every table is a function of the tidy results table (and score tables), so it regenerates
without retraining. All metrics are lower-is-better.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from gradcurriculum.experiments.stats import Comparison, compare_methods, compare_paired, summarise
from gradcurriculum.io import write_text_atomic

METRIC_LABELS = {
    "plan_ade": "planADE [m]", "plan_fde": "planFDE [m]", "plan_ahe": "planAHE [rad]", "plan_fhe": "planFHE [rad]",
    "pred_ade": "predADE [m]", "pred_fde": "predFDE [m]",
    "cls_nr": "CLS-NR", "cls_r": "CLS-R", "collision_rate_nr": "collisions NR", "collision_rate_r": "collisions R",
    "progress_nr": "progress NR", "progress_r": "progress R",
}
HIGHER_IS_BETTER = {"cls_nr", "cls_r", "progress_nr", "progress_r"}  # closed-loop scores; all else: lower
STD_NOTE = "std is the population std (ddof = 0) over seeds, as in the paper"
BASELINE_PREFIX = "baseline: "
REFERENCE_SEPARATOR = "reference planners (not methods)"


def baseline_label(name: str) -> str:
    """Row and legend label of a reference planner: ``constant_velocity`` -> ``baseline: constant velocity``."""
    return BASELINE_PREFIX + name.replace("_", " ")


def baseline_note(names: list[str], docs: dict[str, str] | None = None) -> str:
    """The caption sentence that says what the baseline rows are."""
    if docs is None:
        from gradcurriculum.planner.baselines import BASELINES

        docs = {n: spec.doc for n, spec in BASELINES.items()}
    what = "; ".join(f"{n.replace('_', ' ')} = {docs[n]}" if n in docs else n.replace("_", " ") for n in names)
    return ("Rows 'baseline: ...' are reference planners, not methods: one deterministic evaluation on the same "
            "validation scenarios, so no std and no CV; never bold; not in the paired statistics. "
            f"Baselines: {what}.")


@dataclass
class Table:
    name: str  # file stem
    caption: str
    frame: pd.DataFrame  # cells as strings, index = row labels
    bold: pd.DataFrame | None = None  # same shape, True where the cell is the best of its column
    reference_rows: int = 0  # the last rows are reference planners (baselines), set apart from the methods

    @property
    def first_reference(self) -> str | None:
        """The label of the first reference row, or None."""
        return str(self.frame.index[-self.reference_rows]) if self.reference_rows else None

    def _cells(self, fmt: str) -> pd.DataFrame:
        cells = self.frame.copy()
        if self.bold is not None:
            for col in cells.columns:
                mark = self.bold[col].fillna(False).astype(bool)
                wrap = (lambda s: f"**{s}**") if fmt == "md" else (lambda s: f"\\textbf{{{s}}}")
                cells.loc[mark, col] = cells.loc[mark, col].map(wrap)
        return cells

    def to_markdown(self) -> str:
        cells = self._cells("md")
        if self.reference_rows:  # a labelled empty row between the methods and the reference planners
            k = len(cells) - self.reference_rows
            gap = pd.DataFrame([[""] * cells.shape[1]], index=[f"*{REFERENCE_SEPARATOR}*"], columns=cells.columns)
            cells = pd.concat([cells.iloc[:k], gap, cells.iloc[k:]])
        return f"**{self.caption}**\n\n" + cells.to_markdown() + "\n"

    def to_latex(self) -> str:
        cells = self._cells("tex")
        cells = cells.map(lambda s: s.replace("±", r"$\pm$").replace("_", r"\_") if "textbf" not in s
                          else s.replace("±", r"$\pm$"))
        cells.index = [str(i).replace("_", r"\_") for i in cells.index]
        cells.columns = [str(c).replace("_", r"\_") for c in cells.columns]
        body = cells.style.to_latex(hrules=True, caption=self.caption.replace("_", r"\_"),
                                    label=f"tab:{self.name}", position_float="centering")
        if self.reference_rows:  # a rule between the methods and the reference planners
            first = cells.index[-self.reference_rows]
            lines = body.split("\n")
            at = next(i for i, line in enumerate(lines) if line.startswith(f"{first} &"))
            body = "\n".join([*lines[:at], "\\midrule", *lines[at:]])
        return body

    def write(self, out_dir: str | Path) -> list[Path]:
        out_dir = Path(out_dir)
        return [write_text_atomic(out_dir / f"{self.name}.md", self.to_markdown()),
                write_text_atomic(out_dir / f"{self.name}.tex", self.to_latex())]


def _best_mask(values: pd.DataFrame, higher: set[str] = frozenset()) -> pd.DataFrame:
    """True at the best value of each column: the minimum, or the maximum for columns in ``higher``."""
    best = pd.Series({c: (values[c].max() if c in higher else values[c].min()) for c in values.columns})
    return values.eq(best, axis=1) & values.notna()


def metrics_table(results: pd.DataFrame, metrics: list[str] | None = None, name: str = "metrics",
                  baselines: pd.DataFrame | None = None, baseline_docs: dict[str, str] | None = None) -> Table:
    """Mean ± std per method and metric, with the CV of planning ADE.

    ``baselines`` (columns baseline, metric, value: a grid's ``baselines.parquet``) adds one
    reference row per baseline below the methods: its single value, never bold, no CV.
    """
    metrics = metrics or [m for m in METRIC_LABELS if m in set(results["metric"])]
    means, cells = {}, {}
    for metric in metrics:
        for s in summarise(results, metric):
            means.setdefault(METRIC_LABELS.get(metric, metric), {})[s.method] = s.mean
            cells.setdefault(METRIC_LABELS.get(metric, metric), {})[s.method] = f"{s.mean:.3f} ± {s.std:.3f}"
            if metric == "plan_ade":
                cells.setdefault("CV (planADE)", {})[s.method] = f"{s.cv:.3f}"
                means.setdefault("CV (planADE)", {})[s.method] = np.nan
    frame, values = pd.DataFrame(cells), pd.DataFrame(means)
    n = results.groupby("method")["seed"].nunique()
    higher = {METRIC_LABELS.get(m, m) for m in metrics if m in HIGHER_IS_BETTER}
    direction = ("lower is better" if not higher else
                 f"higher is better for {', '.join(sorted(higher))}, lower for the rest")
    caption = (f"Mean ± std over seeds (n = {n.min()}" + (f"-{n.max()}" if n.max() != n.min() else "")
               + f"); {STD_NOTE}; CV = std / mean; {direction}; best in bold.")
    bold = _best_mask(values, higher)
    references = _reference_rows(baselines, metrics, frame.columns)
    if references.empty:
        return Table(name, caption, frame, bold)
    frame = pd.concat([frame, references])
    bold = bold.reindex(index=frame.index, columns=frame.columns, fill_value=False)
    names = [b for b in pd.unique(baselines["baseline"]) if baseline_label(b) in references.index]
    return Table(name, f"{caption} {baseline_note(names, baseline_docs)}", frame, bold, len(references))


def _reference_rows(baselines: pd.DataFrame | None, metrics: list[str], columns) -> pd.DataFrame:
    """One row of cells per baseline with any of ``metrics`` (its value, '' where it has none)."""
    if baselines is None or baselines.empty:
        return pd.DataFrame(columns=columns)
    rows = {}
    for name, group in baselines[baselines["metric"].isin(metrics)].groupby("baseline", sort=False):
        value = dict(zip(group["metric"], group["value"]))
        rows[baseline_label(name)] = {METRIC_LABELS.get(m, m): f"{value[m]:.3f}" for m in metrics if m in value}
    return pd.DataFrame.from_dict(rows, orient="index").reindex(columns=columns).astype(object).fillna("")


def per_seed_table(results: pd.DataFrame, metric: str = "plan_ade") -> Table:
    rows = results[results["metric"] == metric].pivot(index="method", columns="seed", values="value")
    rows = rows.reindex(pd.unique(results["method"]))
    frame = rows.map(lambda v: "" if pd.isna(v) else f"{v:.3f}")
    frame.columns = [f"seed {c}" for c in frame.columns]
    bold = _best_mask(rows)
    bold.columns = frame.columns
    return Table(f"per_seed_{metric}", f"{METRIC_LABELS.get(metric, metric)} per seed; best per seed in bold.",
                 frame, bold)


def comparisons_table(results: pd.DataFrame, metric: str = "plan_ade", vs: str | None = None) -> Table:
    """Paired tests of every pair of methods (each minus those listed after it), or of each against ``vs``."""
    _, comparisons, warns = compare_methods(results, metric, vs=vs)
    frame = pd.DataFrame([{
        "a - b": f"{c.a} - {c.b}", "n": str(c.n), "mean diff": f"{c.mean_diff:+.3f}",
        "95% CI": f"[{c.ci_low:+.3f}, {c.ci_high:+.3f}]", "t": f"{c.t:.2f}", "p (t)": f"{c.p:.3g}",
        "d_z": "undef." if np.isnan(c.d_z) else f"{c.d_z:+.2f}", "p (perm.)": f"{c.p_permutation:.3g}",
        "p (Wilcoxon)": "-" if c.p_wilcoxon is None else f"{c.p_wilcoxon:.3g}", "p (Holm)": f"{c.p_holm:.3g}",
    } for c in comparisons]).set_index("a - b") if comparisons else pd.DataFrame()
    which = (f"each method against {vs}" if vs is not None else
             "all pairs of methods, each row the earlier-listed method minus the later")
    caption = (f"Paired comparisons on {METRIC_LABELS.get(metric, metric)} by seed ({which}): paired t-test with "
               "95% t CI of "
               "the mean difference; d_z = mean(diff) / sd(diff) with ddof = 1; exact sign-flip permutation and "
               "exact Wilcoxon signed-rank p; Holm correction across the rows of this table."
               + (" Warning: " + "; ".join(warns) + "." if warns else ""))
    return Table(f"comparisons_{metric}", caption, frame)


def correlation_table(pairs: pd.DataFrame) -> Table:
    """Spearman rho (p) between score tables, from ``valuation.analysis.correlation_table``'s pairs (a, b, rho, p)."""
    names = list(dict.fromkeys([*pairs["a"], *pairs["b"]]))
    frame = pd.DataFrame("", index=names, columns=names)
    for n in names:
        frame.loc[n, n] = "1"
    for r in pairs.itertuples():
        frame.loc[r.a, r.b] = frame.loc[r.b, r.a] = f"{r.rho:+.3f} (p={r.p:.2g})"
    n = int(pairs["n"].iloc[0]) if "n" in pairs and len(pairs) else 0
    return Table("score_correlations", f"Spearman rank correlation between scores over the {n} training scenarios "
                 "(p-values in parentheses; exact permutation p for small n).", frame)


def _diff_cell(c: Comparison) -> str:
    return f"{c.mean_diff:+.3f} [{c.ci_low:+.3f}, {c.ci_high:+.3f}]"


def position_table(results: pd.DataFrame, metric: str = "plan_ade", low: str = "uniform",
                   high: str = "oracle") -> Table:
    """Where each method falls between ``low`` (uniform) and ``high`` (the oracle) on ``metric``.

    Per method: the mean paired difference to each end with its 95% t CI, and the share of the
    oracle's gain it reaches, (mean_low - mean_m) / (mean_low - mean_high) (a ratio of means: no CI).
    """
    by = {s.method: s for s in summarise(results, metric)}
    for end in (low, high):
        if end not in by:
            raise ValueError(f"position table: method {end!r} has no {metric!r} rows; methods: {sorted(by)}")
    gain = by[low].mean - by[high].mean
    label = METRIC_LABELS.get(metric, metric)
    rows = {}
    for m, s in by.items():
        if m in (low, high):
            continue
        to_low = compare_paired(s.values, by[low].values, m, low, metric)
        to_high = compare_paired(s.values, by[high].values, m, high, metric)
        rows[m] = {"n": str(to_low.n), f"mean {label}": f"{s.mean:.3f}", f"- {low} [95% CI]": _diff_cell(to_low),
                   f"- {high} [95% CI]": _diff_cell(to_high),
                   "share of oracle gain": f"{(by[low].mean - s.mean) / gain:+.2f}" if gain else "undef."}
    caption = (f"Where each curriculum falls between {low} and the {high} on {label}: mean paired difference by "
               f"seed to each, with the 95% t CI; share of oracle gain = ({low} - method) / ({low} - {high}) of the "
               f"means (0 = no better than {low}, 1 = as good as the {high}; undefined when they tie). "
               f"{high} - {low} = {gain * -1:+.3f}; lower is better.")
    return Table(f"known_answer_position_{metric}", caption, pd.DataFrame.from_dict(rows, orient="index"))


def oracle_test_table(results: pd.DataFrame, metric: str = "plan_ade", low: str = "uniform",
                      high: str = "oracle") -> Table:
    """The one comparison stated in advance: ``high`` - ``low`` with its exact sign-flip permutation p, uncorrected."""
    by = {s.method: s.values for s in summarise(results, metric)}
    c = compare_paired(by[high], by[low], high, low, metric)
    frame = pd.DataFrame([{"n": str(c.n), "mean diff": f"{c.mean_diff:+.3f}",
                           "95% CI": f"[{c.ci_low:+.3f}, {c.ci_high:+.3f}]",
                           "p (exact perm.)": f"{c.p_permutation:.3g}", "floor": f"{2.0 / 2 ** c.n:.3g}"}],
                         index=[f"{high} - {low}"])
    caption = (f"The pre-stated comparison of the known-answer grid on {METRIC_LABELS.get(metric, metric)}: {high} "
               f"- {low} by seed, two-sided exact sign-flip permutation p over all 2^n sign patterns, not corrected "
               f"for multiplicity (it is the only test stated in advance); the floor 2 / 2^n is the smallest p "
               f"reachable at this n; 95% t CI of the mean difference.")
    return Table(f"known_answer_oracle_{metric}", caption, frame)


DETECTION_COLUMNS = {  # valuation.detect.detection_table column -> header (numbers shown to 3 decimals)
    "expected": "expected", "auc_expected": "AUC (expected)", "precision_expected": "P@k (expected)",
    "auc_high": "AUC high", "precision_high": "P@k high", "auc_low": "AUC low", "precision_low": "P@k low",
    "p_value": "p (MWU)", "n": "n", "k": "k",
}


def detection_table(detection: pd.DataFrame, corruption: dict | None = None, num_corrupted: int | None = None,
                    num_train: int | None = None) -> Table:
    """A grid's known-answer detection table (``valuation.detect.detection_table``'s rows, as the grid wrote
    them): one row per score file and the analytic random reference row."""
    def cell(v):
        if v is None or (isinstance(v, float) and np.isnan(v)):
            return ""
        return f"{v:.3g}" if isinstance(v, float) and abs(v) < 1e-3 else f"{v:.3f}" if isinstance(v, float) else str(v)

    rows = {}
    for r in detection.to_dict("records"):
        what = " ".join(str(r[c]) for c in ("method", "variant", "loss") if isinstance(r.get(c), str))
        rows[str(r.get("score", len(rows)))] = {"method": what} | {
            head: cell(r[c]) for c, head in DETECTION_COLUMNS.items() if c in r}
    count = f"{num_corrupted} of {num_train} training scenarios corrupted" if num_corrupted is not None else ""
    what = ", ".join(f"{k} = {v}" for k, v in (corruption or {}).items())
    caption = ("Known answer: how well each score file finds the corrupted training scenarios, computed by the grid "
               "against the store's corrupted column" + (f" ({'; '.join(x for x in (count, what) if x)})"
                                                         if count or what else "")
               + ". ROC AUC (the chance a corrupted scenario is flagged above a clean one) and precision at k "
               "(k = the number corrupted), in both directions (high: a high score flags corruption; low: a low "
               "one); 'expected' is the direction the score should flag in (TracIn dot/cosine: low, opponents; "
               "self-influence and loss: high; metadata: none, the better one shown); p: two-sided Mann-Whitney "
               "test; 'random' is the analytic chance row.")
    return Table("known_answer_detection", caption, pd.DataFrame.from_dict(rows, orient="index"))
