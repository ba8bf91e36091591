"""Per-scenario weights: the seam between a curriculum and the trainer.

A ``Weighting`` maps scenario ids and an epoch (counted from 1) to one non-negative weight
per id, and names how the trainer applies them:

- ``mechanism = "loss"``: each scenario's loss in a mini-batch is multiplied by its weight and
  the batch loss is ``(1/|B|) sum_i w_i l_i`` (Algorithm 1 of the paper). Every scenario is
  seen once per epoch in the seeded shuffle order, whatever the weights.
- ``mechanism = "sampling"``: each epoch draws as many scenarios as the split holds, with
  replacement, with probability proportional to the weights (the code release); the loss is
  unweighted.

The trainer never mixes the two. Curricula (``gradcurriculum.curriculum``) implement the
Protocol; this module holds only the uniform baseline and a fixed table (handy in tests).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol, runtime_checkable

import numpy as np

from gradcurriculum.config import MECHANISMS
from gradcurriculum.curriculum.schedule import effective_sample_size


@runtime_checkable
class Weighting(Protocol):
    mechanism: str  # "loss" | "sampling"

    def weights(self, scenario_ids: np.ndarray, epoch: int) -> np.ndarray:
        """float64 (len(scenario_ids),) non-negative weights for ``epoch`` (1-based)."""
        ...


class UniformWeighting:
    """Every scenario weight 1: the baseline."""

    def __init__(self, mechanism: str = "loss"):
        if mechanism not in MECHANISMS:
            raise ValueError(f"mechanism must be one of {MECHANISMS}, got {mechanism!r}")
        self.mechanism = mechanism

    def weights(self, scenario_ids: np.ndarray, epoch: int) -> np.ndarray:
        return np.ones(len(scenario_ids), dtype=np.float64)

    def __repr__(self) -> str:
        return f"UniformWeighting(mechanism={self.mechanism!r})"


class TableWeighting:
    """Fixed weights from a ``{scenario_id: weight}`` table, the same every epoch.

    Ids missing from the table are an error naming them (scores must cover the data exactly).
    """

    def __init__(self, table: Mapping[str, float], mechanism: str = "loss"):
        if mechanism not in MECHANISMS:
            raise ValueError(f"mechanism must be one of {MECHANISMS}, got {mechanism!r}")
        self.table = {str(k): float(v) for k, v in table.items()}
        self.mechanism = mechanism

    def weights(self, scenario_ids: np.ndarray, epoch: int) -> np.ndarray:
        missing = [s for s in scenario_ids if str(s) not in self.table]
        if missing:
            raise KeyError(f"{len(missing)} scenario ids have no weight, e.g. {missing[:3]}")
        return np.array([self.table[str(s)] for s in scenario_ids], dtype=np.float64)


def check_weights(w: np.ndarray, n: int, where: str = "weighting") -> np.ndarray:
    """Validate a weight vector: length n, finite, non-negative, not all zero."""
    w = np.asarray(w, dtype=np.float64)
    if w.shape != (n,):
        raise ValueError(f"{where}: returned weights of shape {w.shape}, expected ({n},)")
    if not np.isfinite(w).all():
        raise ValueError(f"{where}: weights contain NaN or inf")
    if (w < 0).any():
        raise ValueError(f"{where}: weights must be >= 0 (min {w.min()})")
    if w.sum() <= 0:
        raise ValueError(f"{where}: all weights are zero")
    return w


def weight_summary(w: np.ndarray) -> dict[str, float]:
    """min / mean / max / quantiles of the weights and the effective sample size.

    ``n_eff = (sum w)^2 / sum w^2`` (= n for uniform weights); ``n_eff_frac = n_eff / n``.
    """
    w = np.asarray(w, dtype=np.float64)
    q = np.quantile(w, [0.05, 0.25, 0.5, 0.75, 0.95])
    n_eff = effective_sample_size(w)
    return {
        "w_min": float(w.min()), "w_mean": float(w.mean()), "w_max": float(w.max()),
        "w_q05": float(q[0]), "w_q25": float(q[1]), "w_q50": float(q[2]), "w_q75": float(q[3]),
        "w_q95": float(q[4]), "n_eff": n_eff, "n_eff_frac": n_eff / len(w),
    }
