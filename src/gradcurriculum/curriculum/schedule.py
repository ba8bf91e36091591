"""The three-phase curriculum schedule of the paper (Eq. 3): scores in [0, 1] -> weights per epoch.

    lambda(e) = (e - e_warm) / (e_ramp - e_warm)
    w(z, e) = 1                                   e <= e_warm          (warm-up: uniform)
            = 1 + (w_max - 1) * lambda(e) * s(z)   e_warm < e <= e_ramp (linear ramp)
            = 1 + (w_max - 1) * s(z)               e > e_ramp           (full weights)

Epochs are counted from 1. Every scenario stays in training; only its weight changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Schedule:
    e_warm: int = 3  # last epoch of uniform weights
    e_ramp: int = 8  # epoch at which the full weights are reached
    w_max: float = 3.0  # weight of the top-scored scenario after the ramp

    def __post_init__(self):
        if not 0 <= self.e_warm < self.e_ramp:
            raise ValueError(f"schedule needs 0 <= e_warm < e_ramp, got e_warm={self.e_warm}, e_ramp={self.e_ramp}")
        if self.w_max < 1:
            raise ValueError(f"schedule needs w_max >= 1, got {self.w_max}")

    def ramp(self, epoch: int) -> float:
        """lambda(e) clipped to [0, 1]."""
        return float(np.clip((epoch - self.e_warm) / (self.e_ramp - self.e_warm), 0.0, 1.0))

    def weights(self, scores: np.ndarray, epoch: int) -> np.ndarray:
        """(N,) normalised scores in [0, 1] -> (N,) weights at ``epoch`` (from 1)."""
        s = np.asarray(scores, dtype=np.float64)
        if s.size and (np.nanmin(s) < 0 or np.nanmax(s) > 1 or np.isnan(s).any()):
            raise ValueError("schedule scores must be normalised to [0, 1] without NaN")
        return 1.0 + (self.w_max - 1.0) * self.ramp(epoch) * s


def effective_sample_size(weights: np.ndarray) -> float:
    """n_eff = (sum w)^2 / sum w^2 (Kish); equals n for uniform weights."""
    w = np.asarray(weights, dtype=np.float64)
    return float(w.sum() ** 2 / np.square(w).sum())
