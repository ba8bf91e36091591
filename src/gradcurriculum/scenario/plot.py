"""Draw one scenario in the paper's style: map, route, ego past/future, agents past/future."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gradcurriculum import palette
from gradcurriculum.scenario.contract import AGENT_TYPES

EGO_PAST, EGO_FUTURE = palette.EGO, palette.EGO_FUTURE
AGENT_PAST, AGENT_FUTURE = palette.AGENT_PAST, palette.AGENT_FUTURE
LIGHT_COLOURS = palette.LIGHTS  # green, yellow, red, unknown


def _box(x: float, y: float, heading: float, length: float, width: float) -> np.ndarray:
    """(5, 2) closed outline of an oriented box centred at (x, y)."""
    c, s = np.cos(heading), np.sin(heading)
    corners = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1], [1, 1]]) * [length / 2, width / 2]
    return corners @ np.array([[c, s], [-s, c]]) + [x, y]


def draw_scenario(ax, sample: dict[str, np.ndarray], title: str | None = None, extent_m: float = 60.0):
    """Draw one contract sample (ego frame) on a matplotlib axis."""
    for lane, valid in zip(sample["lanes"], sample["lanes_valid"], strict=True):
        if valid.any():
            light = int(np.argmax(lane[0, 3:7]))
            ax.plot(lane[valid, 0], lane[valid, 1], color=LIGHT_COLOURS[light], lw=1.0, zorder=1)
    for cw, valid in zip(sample["crosswalks"], sample["crosswalks_valid"], strict=True):
        if valid.any():
            ax.fill(cw[valid, 0], cw[valid, 1], facecolor="none", edgecolor=palette.CROSSWALK_EDGE, hatch="///",
                    lw=0.6, zorder=1)
    for route, valid in zip(sample["route_lanes"], sample["route_lanes_valid"], strict=True):
        if valid.any():
            ax.plot(route[valid, 0], route[valid, 1], color=palette.ROUTE, lw=5, alpha=0.6, zorder=0,
                    solid_capstyle="round")
    nb, nb_valid = sample["neighbors_past"], sample["neighbors_valid"]
    for i in np.flatnonzero(nb_valid):
        ax.plot(nb[i, :, 0], nb[i, :, 1], color=AGENT_PAST, lw=1.5, zorder=2)
        fut = sample["neighbors_future"][i][sample["neighbors_future_valid"][i]]
        ax.plot(fut[:, 0], fut[:, 1], color=AGENT_FUTURE, lw=1.2, ls="--", zorder=2)
        x, y, h, *_, length, width = nb[i, -1, :8]
        kind = int(np.argmax(nb[i, -1, 8:11]))
        outline = _box(x, y, h, max(length, 0.5), max(width, 0.5))
        ax.fill(outline[:, 0], outline[:, 1], color=AGENT_PAST, alpha=0.8 if AGENT_TYPES[kind] == "vehicle" else 0.5,
                zorder=3)
    ego = sample["ego_past"]
    ax.plot(ego[:, 0], ego[:, 1], color=EGO_PAST, lw=2.5, zorder=4, label="ego past")
    ax.plot(sample["ego_future"][:, 0], sample["ego_future"][:, 1], color=EGO_FUTURE, lw=2.5, zorder=4,
            label="ego future")
    outline = _box(ego[-1, 0] + 1.4, ego[-1, 1], 0.0, 4.6, 2.0)  # rear axle ~1.4 m behind the centre
    ax.fill(outline[:, 0], outline[:, 1], color=EGO_PAST, zorder=5)
    ax.set_xlim(-extent_m / 2, extent_m)
    ax.set_ylim(-extent_m * 0.75, extent_m * 0.75)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m] (ego forward)")
    ax.set_ylabel("y [m] (ego left)")
    if title:
        ax.set_title(title, fontsize=9)
    return ax


def save_scenario_figure(sample: dict[str, np.ndarray], out: str | Path, title: str | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6))
    draw_scenario(ax, sample, title)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out
