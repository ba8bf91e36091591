"""Curricula as ``training.weighting.Weighting`` objects: scores (and epochs) -> per-scenario weights.

- ``ScheduledWeighting``: Eq. 3 on a normalised score table (TracIn, metadata, hybrid, static
  loss); ``upweight="high"`` favours high normalised scores, ``"low"`` low ones (for TracIn:
  ``high`` = proponents, the paper's prose; ``low`` = opponents, the code release).
- ``SelectionWeighting``: hard selection, training only on a fraction k of the scenarios
  (top, bottom or random by a score): the paper's negative result and its controls.
  ``SubsetWeighting``: training only on a given set of scenario ids (the oracle control, which
  drops the scenarios a known-answer store marks corrupted). Both work under either mechanism:
  the trainer restricts the split to ``train_subset`` (``training.data.EpochWeights``), so
  ``loss`` visits each kept scenario once per epoch and ``sampling`` draws as many scenarios
  as were kept, uniformly with replacement among them (weight 1 each): the same number of
  steps per epoch either way, and never a scenario outside the subset.
- ``SelfPacedWeighting``: true self-paced learning (Kumar et al. 2010), easy first. At the
  start of each epoch the trainer hands it every training scenario's loss under the
  current model; scenarios whose loss is below the q(e)-quantile are in (hard SPL, weight 1,
  others 0), or weigh ``1 - l / lambda`` (linear SPL, renormalised to mean 1 over the split).
  The admitted fraction grows linearly, q(e) = q0 + (1 - q0) * (e - 1) / (e_full - 1), from
  q0 at epoch 1 to everything at ``e_full`` (defaults 0.5 and 8, the schedule's e_ramp).

All weights are aligned with the ``scenario_ids`` asked for; a score table that does not
cover them is an error naming the missing ids.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from gradcurriculum.config import MECHANISMS
from gradcurriculum.curriculum.schedule import Schedule


def _lookup(scores: pd.Series, scenario_ids: np.ndarray, what: str) -> np.ndarray:
    ids = pd.Index(np.asarray(scenario_ids).astype(str))
    missing = ids.difference(scores.index)
    if len(missing):
        raise KeyError(f"{what}: {len(missing)} scenario ids have no score, e.g. {list(missing[:3])}")
    return scores.reindex(ids).to_numpy(np.float64)


def _check_mechanism(mechanism: str) -> str:
    if mechanism not in MECHANISMS:
        raise ValueError(f"mechanism must be one of {MECHANISMS}, got {mechanism!r}")
    return mechanism


class ScheduledWeighting:
    """Eq. 3 weights from normalised scores in [0, 1] keyed by scenario_id."""

    def __init__(self, scores: pd.Series, schedule: Schedule | None = None, upweight: str = "high",
                 mechanism: str = "loss", name: str = "scores"):
        if upweight not in ("high", "low"):
            raise ValueError(f"upweight must be 'high' or 'low', got {upweight!r}")
        s = scores.astype(np.float64)
        s.index = s.index.astype(str)
        if s.isna().any() or s.min() < 0 or s.max() > 1:
            raise ValueError(f"{name}: normalised scores must lie in [0, 1] without NaN")
        self.scores = s if upweight == "high" else 1.0 - s
        self.schedule = schedule or Schedule()
        self.upweight, self.mechanism, self.name = upweight, _check_mechanism(mechanism), name

    def weights(self, scenario_ids: np.ndarray, epoch: int) -> np.ndarray:
        return self.schedule.weights(_lookup(self.scores, scenario_ids, self.name), epoch)

    def __repr__(self) -> str:
        return f"ScheduledWeighting({self.name}, upweight={self.upweight!r}, {self.schedule}, {self.mechanism!r})"


class SelectionWeighting:
    """Train only on ``round(fraction * n)`` scenarios of the split: the top, bottom or a random k."""

    def __init__(self, scores: pd.Series | None, fraction: float = 0.2, which: str = "top", seed: int = 0,
                 name: str = "scores", mechanism: str = "loss"):
        if not 0 < fraction <= 1:
            raise ValueError(f"selection fraction must be in (0, 1], got {fraction}")
        if which not in ("top", "bottom", "random"):
            raise ValueError(f"selection must be 'top', 'bottom' or 'random', got {which!r}")
        if which != "random" and scores is None:
            raise ValueError(f"{which}-k selection needs a score table")
        self.scores = None if scores is None else scores.set_axis(scores.index.astype(str)).astype(np.float64)
        self.fraction, self.which, self.seed, self.name = fraction, which, seed, name
        self.mechanism = _check_mechanism(mechanism)

    def train_subset(self, scenario_ids: np.ndarray) -> np.ndarray:
        """(n,) bool: which scenarios of the split are trained on (the same every epoch)."""
        n = len(scenario_ids)
        k = max(1, int(round(self.fraction * n)))
        if self.which == "random":
            order = np.random.default_rng(self.seed).permutation(n)
        else:
            s = _lookup(self.scores, scenario_ids, self.name)
            order = np.argsort(-s if self.which == "top" else s, kind="stable")
        keep = np.zeros(n, dtype=bool)
        keep[order[:k]] = True
        return keep

    def weights(self, scenario_ids: np.ndarray, epoch: int) -> np.ndarray:
        """Weight 1: the trainer asks only about the scenarios ``train_subset`` kept."""
        return np.ones(len(scenario_ids), dtype=np.float64)

    def __repr__(self) -> str:
        return f"SelectionWeighting({self.name}, {self.which}-{self.fraction:g}, {self.mechanism!r})"


class SubsetWeighting:
    """Train only on the scenarios of ``keep_ids`` (ids of the split outside it are dropped)."""

    def __init__(self, keep_ids, mechanism: str = "loss", name: str = "subset"):
        self.keep_ids = frozenset(np.asarray(list(keep_ids)).astype(str).tolist())
        if not self.keep_ids:
            raise ValueError(f"{name}: the subset to train on is empty")
        self.name, self.mechanism = name, _check_mechanism(mechanism)

    def train_subset(self, scenario_ids: np.ndarray) -> np.ndarray:
        """(n,) bool: which scenarios of the split are trained on (the same every epoch)."""
        return np.isin(np.asarray(scenario_ids).astype(str), list(self.keep_ids))

    def weights(self, scenario_ids: np.ndarray, epoch: int) -> np.ndarray:
        """Weight 1: the trainer asks only about the scenarios ``train_subset`` kept."""
        return np.ones(len(scenario_ids), dtype=np.float64)

    def __repr__(self) -> str:
        return f"SubsetWeighting({self.name}, {len(self.keep_ids)} ids, {self.mechanism!r})"


class SelfPacedWeighting:
    """Online self-paced learning: easy (low current loss) scenarios first, threshold growing per epoch."""

    requires_losses = True

    def __init__(self, start_fraction: float = 0.5, full_epoch: int = 8, mode: str = "hard",
                 mechanism: str = "loss"):
        if not 0 < start_fraction <= 1:
            raise ValueError(f"SPL start_fraction must be in (0, 1], got {start_fraction}")
        if full_epoch < 1:
            raise ValueError(f"SPL full_epoch must be >= 1, got {full_epoch}")
        if mode not in ("hard", "linear"):
            raise ValueError(f"SPL mode must be 'hard' or 'linear', got {mode!r}")
        self.start_fraction, self.full_epoch, self.mode = start_fraction, full_epoch, mode
        self.mechanism = _check_mechanism(mechanism)

    def admitted_fraction(self, epoch: int) -> float:
        if self.full_epoch == 1:
            return 1.0
        ramp = np.clip((epoch - 1) / (self.full_epoch - 1), 0.0, 1.0)
        return float(self.start_fraction + (1.0 - self.start_fraction) * ramp)

    def weights(self, scenario_ids: np.ndarray, epoch: int, losses: np.ndarray | None = None) -> np.ndarray:
        if losses is None:
            raise ValueError("self-paced learning needs the current per-scenario losses (the trainer passes them)")
        losses = np.asarray(losses, dtype=np.float64)
        if losses.shape != (len(scenario_ids),) or not np.isfinite(losses).all():
            raise ValueError(f"SPL losses must be finite with shape ({len(scenario_ids)},), got {losses.shape}")
        q = self.admitted_fraction(epoch)
        if q >= 1.0:
            return np.ones(len(losses))
        k = max(1, int(round(q * len(losses))))
        order = np.argsort(losses, kind="stable")
        if self.mode == "hard":
            w = np.zeros(len(losses))
            w[order[:k]] = 1.0
            return w
        lam = losses[order[min(k, len(losses) - 1)]]  # the first loss left out: w = 0 from there on
        w = np.clip(1.0 - losses / lam, 0.0, None) if lam > 0 else np.ones(len(losses))
        return w * (len(w) / w.sum()) if w.sum() > 0 else np.ones(len(losses))

    def __repr__(self) -> str:
        return f"SelfPacedWeighting({self.mode}, q0={self.start_fraction}, full at epoch {self.full_epoch})"
