"""Plane-curve helpers for the road builder: straights, arcs, Hermite connectors, offsets.

Everything is float64 in a local map frame [m]; headings [rad] counter-clockwise from +x.
Polylines are (P, 2) arrays sampled at about ``STEP_M`` spacing.
"""

from __future__ import annotations

import numpy as np

STEP_M = 1.0  # [m] nominal spacing of centreline points


def wrap(a):
    """Wrap angles [rad] to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def unit(h: float) -> np.ndarray:
    return np.array([np.cos(h), np.sin(h)])


def left_normal(h: float) -> np.ndarray:
    return np.array([-np.sin(h), np.cos(h)])


def arclength(xy: np.ndarray) -> np.ndarray:
    """(P, 2) -> (P,) cumulative arc length [m], starting at 0."""
    d = xy[1:] - xy[:-1]
    out = np.empty(len(xy))
    out[0] = 0.0
    np.cumsum(np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]), out=out[1:])
    return out


def _central(a: np.ndarray) -> np.ndarray:
    """Central differences a[i+1] - a[i-1] inside, one-sided (doubled) at the ends."""
    d = np.empty_like(a)
    d[1:-1] = a[2:] - a[:-2]
    d[0] = 2.0 * (a[1] - a[0])
    d[-1] = 2.0 * (a[-1] - a[-2])
    return d


def point_headings(xy: np.ndarray) -> np.ndarray:
    """(P, 2) -> (P,) unwrapped tangent heading [rad] (central differences inside)."""
    d = _central(xy)
    h = np.arctan2(d[:, 1], d[:, 0])
    jump = np.diff(h)
    if np.any(np.abs(jump) > np.pi):
        h = np.unwrap(h)
    return h


def curvature(s: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Signed curvature [1/m] d(heading)/ds of an unwrapped heading profile."""
    if len(s) < 3:
        return np.zeros_like(s)
    return _central(heading) / np.maximum(_central(s), 1e-9)


def resample(xy: np.ndarray, step: float = STEP_M) -> np.ndarray:
    """Resample a polyline to uniform arc-length spacing (end points kept)."""
    s = arclength(xy)
    n = max(int(np.ceil(s[-1] / step)), 1) + 1
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])], axis=-1)


def straight(p0, heading: float, length: float, step: float = STEP_M) -> np.ndarray:
    n = max(int(np.ceil(length / step)), 1) + 1
    t = np.linspace(0.0, length, n)[:, None]
    return np.asarray(p0, float)[None, :] + t * unit(heading)[None, :]


def arc(p0, heading: float, radius: float, angle: float, step: float = STEP_M) -> np.ndarray:
    """Circular arc from p0 with initial heading; angle > 0 turns left (counter-clockwise)."""
    length = abs(angle) * radius
    n = max(int(np.ceil(length / step)), 1) + 1
    sign = np.sign(angle) if angle != 0 else 1.0
    centre = np.asarray(p0, float) + sign * radius * left_normal(heading)
    phi0 = heading - sign * np.pi / 2  # angle of p0 seen from the centre
    phi = phi0 + np.linspace(0.0, angle, n)
    return centre[None, :] + radius * np.stack([np.cos(phi), np.sin(phi)], axis=-1)


def hermite(p0, h0: float, p1, h1: float, step: float = STEP_M) -> np.ndarray:
    """Cubic Hermite curve between two poses, resampled to uniform spacing.

    The tangent length grows with the turn angle so that a 90 degree turn is close to a
    circular arc (tangent ~ 1.17 chord) and a straight connection is a straight line.
    """
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    chord = float(np.hypot(*(p1 - p0)))
    turn = abs(float(wrap(h1 - h0)))
    k = chord * (1.0 + 0.17 * min(turn / (np.pi / 2), 1.5))
    m0, m1 = k * unit(h0), k * unit(h1)
    t = np.linspace(0.0, 1.0, max(int(4 * chord / step), 8))[:, None]
    t2, t3 = t * t, t * t * t
    xy = (2 * t3 - 3 * t2 + 1) * p0 + (t3 - 2 * t2 + t) * m0 + (-2 * t3 + 3 * t2) * p1 + (t3 - t2) * m1
    return resample(xy, step)


def rectangle(centre, heading: float, length: float, width: float) -> np.ndarray:
    """Closed (5, 2) exterior of an oriented rectangle (counter-clockwise)."""
    u, n = unit(heading) * length / 2, left_normal(heading) * width / 2
    c = np.asarray(centre, float)
    return np.stack([c - u - n, c + u - n, c + u + n, c - u + n, c - u - n])
