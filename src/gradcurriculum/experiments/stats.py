"""Statistics over a tidy results table (columns ``method``, ``seed``, ``metric``, ``value``).

Conventions (DESIGN.md): the per-method std is the population std (ddof = 0) as in the
paper; Cohen's d_z = mean(diff) / sd(diff) with the sample std (ddof = 1). Pairs of methods
are compared on the seeds both have (seeds pair runs: same initial weights and data order).
Distributions come from scipy.stats and the multiple-comparison correction from statsmodels.
With few seeds, exact tests have a floor: the sign-flip permutation test cannot go below
2 / 2^n (0.25 at n = 3) and the exact Wilcoxon test below 2 / 2^n either; the output says so.
"""

from __future__ import annotations

import itertools
import math
import warnings
from dataclasses import asdict, dataclass, field

import numpy as np
import pandas as pd
from scipy import stats
from statsmodels.stats.multitest import multipletests

ALPHA = 0.05
MIN_SEEDS_ADVISED = 5
REQUIRED_COLUMNS = ("method", "seed", "metric", "value")


@dataclass
class MethodSummary:
    method: str
    metric: str
    n: int
    mean: float
    std: float  # population std, ddof = 0
    cv: float  # std / mean
    values: dict[int, float]  # seed -> value


@dataclass
class Comparison:
    a: str
    b: str
    metric: str
    n: int
    mean_diff: float  # mean of (a - b) over paired seeds
    ci_low: float  # 95% t interval of the mean difference
    ci_high: float
    t: float
    df: int
    p: float  # two-sided paired t-test (or Welch's unpaired test)
    d_z: float  # mean(diff) / sd(diff, ddof = 1); NaN when undefined
    p_permutation: float  # exact sign-flip permutation p over all 2^n sign patterns
    p_wilcoxon: float | None  # exact Wilcoxon signed-rank p; None where undefined
    p_wilcoxon_min: float | None  # the smallest p the exact Wilcoxon test can reach at this n
    p_holm: float = math.nan  # Holm-corrected p across the comparisons of one table
    test: str = "paired t"
    notes: list[str] = field(default_factory=list)


def check_results_table(df: pd.DataFrame, where: str = "results") -> pd.DataFrame:
    missing = [c for c in REQUIRED_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(
            f"{where}: missing columns {missing}; expected {list(REQUIRED_COLUMNS)} (tidy: one row per run x metric)"
        )
    if df["value"].isna().any():
        bad = df[df["value"].isna()][["method", "seed", "metric"]].head(3).to_dict("records")
        raise ValueError(f"{where}: NaN values, e.g. {bad}")
    dup = df.duplicated(["method", "seed", "metric"])
    if dup.any():
        raise ValueError(f"{where}: duplicate (method, seed, metric) rows, e.g. {df[dup].iloc[0].to_dict()}")
    return df


def summarise(df: pd.DataFrame, metric: str) -> list[MethodSummary]:
    """Per method: n, mean, population std, CV and the per-seed values of one metric."""
    check_results_table(df)
    rows = df[df["metric"] == metric]
    if rows.empty:
        raise ValueError(f"no rows for metric {metric!r}; metrics present: {sorted(df['metric'].unique())}")
    out = []
    for method, g in rows.groupby("method", sort=False):
        v = g.sort_values("seed")["value"].to_numpy(float)
        mean, std = float(v.mean()), float(v.std(ddof=0))
        out.append(MethodSummary(str(method), metric, len(v), mean, std, std / mean if mean else math.nan,
                                 dict(zip(g.sort_values("seed")["seed"].astype(int), v.tolist(), strict=True))))
    return out


def _sign_flip_p(diff: np.ndarray) -> float:
    """Exact two-sided p of the mean difference over all 2^n sign patterns (scipy permutation_test)."""
    if np.all(diff == 0):
        return 1.0
    res = stats.permutation_test(
        (diff,), np.mean, permutation_type="samples", alternative="two-sided", n_resamples=np.inf
    )
    return float(res.pvalue)


def _wilcoxon(diff: np.ndarray) -> tuple[float | None, float | None]:
    nonzero = diff[diff != 0]
    n = len(nonzero)
    if n == 0:
        return None, None
    p_min = min(1.0, 2.0 / 2**n)  # all signs equal: the most extreme exact outcome
    try:
        p = float(stats.wilcoxon(nonzero, method="exact").pvalue)
    except ValueError:
        return None, p_min
    return p, p_min


def compare_paired(a_values: dict[int, float], b_values: dict[int, float], a: str, b: str, metric: str) -> Comparison:
    seeds = sorted(set(a_values) & set(b_values))
    notes = []
    if len(seeds) < 2:
        raise ValueError(f"{a} vs {b} on {metric}: {len(seeds)} paired seed(s); a paired test needs at least 2")
    if len(seeds) < len(set(a_values) | set(b_values)):
        notes.append(f"only the {len(seeds)} seeds both methods ran are compared")
    diff = np.array([a_values[s] - b_values[s] for s in seeds], float)
    n = len(diff)
    mean, sd = float(diff.mean()), float(diff.std(ddof=1))
    if sd == 0.0:  # identical or constantly shifted: t is 0/0 or +-inf, report it as such
        if mean == 0.0:
            t, p, d_z, lo, hi = 0.0, 1.0, math.nan, 0.0, 0.0
            notes.append("identical values on every seed: d_z undefined, p = 1")
        else:
            t, p, d_z, lo, hi = math.copysign(math.inf, mean), 0.0, math.copysign(math.inf, mean), mean, mean
            notes.append("constant difference on every seed: t and d_z are infinite")
    else:
        res = stats.ttest_rel([a_values[s] for s in seeds], [b_values[s] for s in seeds])
        ci = res.confidence_interval(0.95)
        t, p, d_z, lo, hi = float(res.statistic), float(res.pvalue), mean / sd, float(ci.low), float(ci.high)
    p_perm = _sign_flip_p(diff)
    p_w, p_w_min = _wilcoxon(diff)
    if 2.0 / 2**n > ALPHA:
        notes.append(f"n = {n}: the exact permutation test cannot reach p < {ALPHA} (floor {2.0 / 2**n:.3g})")
    return Comparison(a, b, metric, n, mean, lo, hi, t, n - 1, p, d_z, p_perm, p_w, p_w_min, notes=notes)


def compare_welch(a_values: dict[int, float], b_values: dict[int, float], a: str, b: str, metric: str) -> Comparison:
    """Welch's unpaired t-test, for runs whose seeds do not pair."""
    x, y = np.array(list(a_values.values()), float), np.array(list(b_values.values()), float)
    if len(x) < 2 or len(y) < 2:
        raise ValueError(f"{a} vs {b} on {metric}: Welch's test needs at least 2 runs per method")
    res = stats.ttest_ind(x, y, equal_var=False)
    ci = res.confidence_interval(0.95)
    pooled = math.sqrt((x.var(ddof=1) + y.var(ddof=1)) / 2)
    d = (x.mean() - y.mean()) / pooled if pooled else math.nan
    perm = stats.permutation_test((x, y), lambda u, v: np.mean(u) - np.mean(v), permutation_type="independent",
                                  alternative="two-sided", n_resamples=np.inf)
    return Comparison(a, b, metric, min(len(x), len(y)), float(x.mean() - y.mean()), float(ci.low), float(ci.high),
                      float(res.statistic), int(round(float(res.df))), float(res.pvalue), d, float(perm.pvalue),
                      None, None, test="Welch t", notes=["unpaired: d is Cohen's d with the pooled sample std"])


def holm(comparisons: list[Comparison]) -> list[Comparison]:
    """Set ``p_holm`` across one table's comparisons (statsmodels' Holm step-down)."""
    if comparisons:
        _, corrected, _, _ = multipletests([c.p for c in comparisons], alpha=ALPHA, method="holm")
        for c, p in zip(comparisons, corrected, strict=True):
            c.p_holm = float(p)
    return comparisons


def compare_methods(
    df: pd.DataFrame, metric: str, vs: str | None = None, paired: bool = True
) -> tuple[list[MethodSummary], list[Comparison], list[str]]:
    """Summaries, pairwise comparisons (all pairs, or each method against ``vs``) and warnings.

    Methods keep their order of first appearance in ``df``; Holm corrects across the returned comparisons.
    """
    summaries = summarise(df, metric)
    by_method = {s.method: s.values for s in summaries}
    if vs is not None and vs not in by_method:
        raise ValueError(f"--vs {vs!r} is not a method of the table; methods: {sorted(by_method)}")
    # All pairs: each method minus every method listed after it (list a baseline last and every row
    # against it reads "method - baseline", as with ``vs``).
    pairs = ([(m, vs) for m in by_method if m != vs] if vs is not None
             else list(itertools.combinations(by_method, 2)))
    compare = compare_paired if paired else compare_welch
    comparisons = holm([compare(by_method[a], by_method[b], a, b, metric) for a, b in pairs])
    warns = []
    n_min = min((s.n for s in summaries), default=0)
    if n_min < MIN_SEEDS_ADVISED:
        warns.append(f"n = {n_min} seeds per method: low power; n >= {MIN_SEEDS_ADVISED} is advised")
    if comparisons and 2.0 / 2 ** min(c.n for c in comparisons) > ALPHA:
        warns.append(f"at n = {min(c.n for c in comparisons)} the exact permutation and Wilcoxon tests cannot "
                     f"reach p < {ALPHA}")
    return summaries, comparisons, warns


def stats_json(df: pd.DataFrame, metric: str, vs: str | None = None, paired: bool = True) -> dict:
    summaries, comparisons, warns = compare_methods(df, metric, vs, paired)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return {
            "metric": metric,
            "summary": [{k: v for k, v in asdict(s).items() if k != "metric"} for s in summaries],
            "comparisons": [{k: v for k, v in asdict(c).items() if k != "metric"} for c in comparisons],
            "warnings": warns,
        }
