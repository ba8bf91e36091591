"""Hybrid score (method.md 2.4): the mean of percentile ranks of two or more score tables.

    s_hybrid(z) = mean over tables k of rank_pct(s_k(z))

Percentile ranks (average rank of ties / n, in (0, 1]) make the tables' distributions
irrelevant. Each input's ``score`` is ranked as it is, so every input should point the same
way (e.g. TracIn "higher = proponent" with metadata "higher = harder"); ``invert`` flips one.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from gradcurriculum.valuation.scores import ScoreError, ScoreTable, coverage_error, make_table


def rank_pct(values: np.ndarray) -> np.ndarray:
    """Percentile rank in (0, 1]: average rank (ties share it) divided by n."""
    return pd.Series(np.asarray(values, np.float64)).rank(method="average", pct=True).to_numpy()


def hybrid(tables: Sequence[ScoreTable], names: Sequence[str] | None = None, weights: Sequence[float] | None = None,
           invert: Sequence[bool] | None = None, constant: str = "error") -> ScoreTable:
    """Weighted (default: equal) mean of the inputs' percentile ranks, keyed by ``scenario_id``."""
    if len(tables) < 2:
        raise ScoreError("a hybrid needs at least two score tables")
    names = list(names or [t.method for t in tables])
    if len(set(names)) != len(names):
        names = [f"{n}_{i}" for i, n in enumerate(names)]
    weights = np.asarray(weights if weights is not None else np.ones(len(tables)), np.float64)
    invert = list(invert or [False] * len(tables))
    if len(weights) != len(tables) or len(invert) != len(tables) or not weights.sum() > 0:
        raise ScoreError("need one positive weight and one invert flag per table")
    ids = tables[0].ids
    for name, t in zip(names[1:], tables[1:], strict=True):
        msg = coverage_error(t.ids, ids, f"score table {name!r}", f"the ids of {names[0]!r}")
        if msg:
            raise ScoreError(msg)
    extra = {}
    for name, t, inv in zip(names, tables, invert, strict=True):
        s = t.series().reindex(ids).to_numpy()
        extra[f"rank_pct/{name}"] = rank_pct(-s if inv else s)
    score = sum(w * extra[f"rank_pct/{n}"] for n, w in zip(names, weights, strict=True)) / weights.sum()
    meta = {
        "method": "hybrid", "direction": "higher = higher mean percentile rank of the inputs",
        "inputs": [{"name": n, "method": t.method, "direction": t.meta.get("direction"), "weight": float(w),
                    "inverted": bool(inv), "checkpoints": t.meta.get("checkpoints")}
                   for n, t, w, inv in zip(names, tables, weights, invert, strict=True)],
        "dataset_hash": tables[0].meta.get("dataset_hash"),
    }
    return make_table(ids, score, meta, extra, constant)
