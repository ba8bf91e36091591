"""Time resampling of recorded tracks onto the contract's 10 Hz grid (float64 throughout)."""

from __future__ import annotations

import numpy as np

from gradcurriculum.scenario.contract import DT_S
from gradcurriculum.scenario.features import wrap_angle

_RATE_TOL_S = 1e-3  # [s] a source whose steps are all within this of DT_S is used as is


def is_10hz(ts: np.ndarray) -> bool:
    d = np.diff(ts)
    return bool(d.size) and bool(np.all(np.abs(d - DT_S) < _RATE_TOL_S))


def grid_10hz(ts: np.ndarray) -> np.ndarray:
    """(G,) times [s] from ts[0] every 0.1 s up to the last source time."""
    n = int(np.floor((ts[-1] - ts[0]) / DT_S + 1e-6)) + 1
    return ts[0] + np.arange(n) * DT_S


class Resampler:
    """Linear interpolation from source times ``ts`` (S,) onto ``grid`` (G,).

    A grid time is valid only where both bracketing source samples are valid (or it
    coincides with a valid source sample): nothing is extrapolated or bridged across a
    gap. Angles are interpolated along the shorter arc.
    """

    def __init__(self, ts: np.ndarray, grid: np.ndarray):
        ts = np.asarray(ts, np.float64)
        s = len(ts)
        self.i0 = np.clip(np.searchsorted(ts, grid + 1e-9, side="right") - 1, 0, s - 1)  # (G,)
        self.i1 = np.minimum(self.i0 + 1, s - 1)
        span = ts[self.i1] - ts[self.i0]
        frac = np.where(span > 0, (grid - ts[self.i0]) / np.where(span > 0, span, 1.0), 0.0)
        self.frac = np.clip(frac, 0.0, 1.0)
        self.inside = (grid >= ts[0] - 1e-9) & (grid <= ts[-1] + 1e-9)
        self.exact0 = self.frac < 1e-9
        self.exact1 = self.frac > 1.0 - 1e-9

    def values(self, v: np.ndarray) -> np.ndarray:
        """(S, ...) -> (G, ...) linear interpolation."""
        f = self.frac.reshape(-1, *([1] * (v.ndim - 1)))
        return v[self.i0] * (1.0 - f) + v[self.i1] * f

    def angles(self, a: np.ndarray) -> np.ndarray:
        """(S,) [rad] -> (G,) interpolated along the shorter arc, wrapped."""
        return wrap_angle(a[self.i0] + wrap_angle(a[self.i1] - a[self.i0]) * self.frac)

    def valid(self, ok: np.ndarray) -> np.ndarray:
        """(S,) bool -> (G,) bool."""
        both = ok[self.i0] & ok[self.i1]
        return self.inside & (both | (self.exact0 & ok[self.i0]) | (self.exact1 & ok[self.i1]))

    def hold(self, seq: list) -> list:
        """Zero-order hold of a (S,) sequence of labels (e.g. light states) onto the grid."""
        idx = np.where(self.exact1, self.i1, self.i0)
        return [seq[i] for i in idx]


def finite_difference(v: np.ndarray, dt: float = DT_S) -> np.ndarray:
    """(T, C) -> (T, C) time derivative: central inside, one-sided at the ends."""
    if len(v) < 2:
        return np.zeros_like(v)
    return np.gradient(v, dt, axis=0)


def robust_derivative(v: np.ndarray, dt: float = DT_S, median_steps: int = 5) -> np.ndarray:
    """(T, C) -> (T, C) derivative of ``v`` after a running median over ``median_steps`` steps.

    The median removes single-step spikes (e.g. the velocity glitches of nuScenes' CAN-bus
    poses in ScenarioNet) that a plain finite difference turns into +-20 m/s^2; a smooth
    or linear signal is unchanged away from the ends.
    """
    if len(v) < median_steps:
        return finite_difference(v, dt)
    h = median_steps // 2
    padded = np.pad(v, ((h, h), (0, 0)), mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(padded, median_steps, axis=0)  # (T, C, median_steps)
    return finite_difference(np.median(windows, axis=-1), dt)
