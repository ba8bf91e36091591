"""Result tables as Markdown and LaTeX (booktabs), best values in bold, captions that state conventions.

Every table is a function of the tidy results table (and score tables), so it regenerates
without retraining. All metrics are lower-is-better.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from gradcurriculum.experiments.stats import compare_methods, summarise
from gradcurriculum.io import write_text_atomic

METRIC_LABELS = {
    "plan_ade": "planADE [m]", "plan_fde": "planFDE [m]", "plan_ahe": "planAHE [rad]", "plan_fhe": "planFHE [rad]",
    "pred_ade": "predADE [m]", "pred_fde": "predFDE [m]",
    "cls_nr": "CLS-NR", "cls_r": "CLS-R", "collision_rate_nr": "collisions NR", "collision_rate_r": "collisions R",
    "progress_nr": "progress NR", "progress_r": "progress R",
}
HIGHER_IS_BETTER = {"cls_nr", "cls_r", "progress_nr", "progress_r"}  # closed-loop scores; all else: lower
STD_NOTE = "std is the population std (ddof = 0) over seeds, as in the paper"


@dataclass
class Table:
    name: str  # file stem
    caption: str
    frame: pd.DataFrame  # cells as strings, index = row labels
    bold: pd.DataFrame | None = None  # same shape, True where the cell is the best of its column

    def _cells(self, fmt: str) -> pd.DataFrame:
        cells = self.frame.copy()
        if self.bold is not None:
            for col in cells.columns:
                mark = self.bold[col].fillna(False).astype(bool)
                wrap = (lambda s: f"**{s}**") if fmt == "md" else (lambda s: f"\\textbf{{{s}}}")
                cells.loc[mark, col] = cells.loc[mark, col].map(wrap)
        return cells

    def to_markdown(self) -> str:
        return f"**{self.caption}**\n\n" + self._cells("md").to_markdown() + "\n"

    def to_latex(self) -> str:
        cells = self._cells("tex")
        cells = cells.map(lambda s: s.replace("±", r"$\pm$").replace("_", r"\_") if "textbf" not in s
                          else s.replace("±", r"$\pm$"))
        cells.index = [str(i).replace("_", r"\_") for i in cells.index]
        cells.columns = [str(c).replace("_", r"\_") for c in cells.columns]
        body = cells.style.to_latex(hrules=True, caption=self.caption.replace("_", r"\_"),
                                    label=f"tab:{self.name}", position_float="centering")
        return body

    def write(self, out_dir: str | Path) -> list[Path]:
        out_dir = Path(out_dir)
        return [write_text_atomic(out_dir / f"{self.name}.md", self.to_markdown()),
                write_text_atomic(out_dir / f"{self.name}.tex", self.to_latex())]


def _best_mask(values: pd.DataFrame, higher: set[str] = frozenset()) -> pd.DataFrame:
    """True at the best value of each column: the minimum, or the maximum for columns in ``higher``."""
    best = pd.Series({c: (values[c].max() if c in higher else values[c].min()) for c in values.columns})
    return values.eq(best, axis=1) & values.notna()


def metrics_table(results: pd.DataFrame, metrics: list[str] | None = None, name: str = "metrics") -> Table:
    """Mean ± std per method and metric, with the CV of planning ADE."""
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
    return Table(name, caption, frame, _best_mask(values, higher))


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
    _, comparisons, warns = compare_methods(results, metric, vs=vs)
    frame = pd.DataFrame([{
        "a - b": f"{c.a} - {c.b}", "n": str(c.n), "mean diff": f"{c.mean_diff:+.3f}",
        "95% CI": f"[{c.ci_low:+.3f}, {c.ci_high:+.3f}]", "t": f"{c.t:.2f}", "p (t)": f"{c.p:.3g}",
        "d_z": "undef." if np.isnan(c.d_z) else f"{c.d_z:+.2f}", "p (perm.)": f"{c.p_permutation:.3g}",
        "p (Wilcoxon)": "-" if c.p_wilcoxon is None else f"{c.p_wilcoxon:.3g}", "p (Holm)": f"{c.p_holm:.3g}",
    } for c in comparisons]).set_index("a - b") if comparisons else pd.DataFrame()
    caption = (f"Paired comparisons on {METRIC_LABELS.get(metric, metric)} by seed: paired t-test with 95% t CI of "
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
