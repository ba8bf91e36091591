"""An animation of one closed-loop rollout: map, agents, the ego's plan and executed path.

Each frame (every ``every``-th 0.1 s step) shows, in the local map frame around the ego:
lane centrelines (grey) and crosswalks, the stop lines of signalised lanes coloured by their
light, agents as boxes (vehicles blue, cyclists green, pedestrians purple), the logged
expert's path (dashed black), the ego's executed path so far (orange), the plan being
tracked (red), and the ego box (orange). An agent overlapping the ego is drawn red with a
"collision" label. Written as a GIF with matplotlib's PillowWriter when pillow is
installed, otherwise as numbered PNG frames in a directory next to ``out_path``. Either is written
whole or not at all (a temporary file or directory beside the target, renamed into place; see
``gradcurriculum.io``), so an interrupted run never leaves half a GIF under the final name. Colours
come from ``gradcurriculum.palette``.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from gradcurriculum import palette
from gradcurriculum.closedloop.metrics import box_corners, boxes_overlap, ego_box, ego_size, rollout_map
from gradcurriculum.closedloop.simulation import ClosedLoopRollout
from gradcurriculum.io import atomic_path, publish_dir, temp_dir_beside
from gradcurriculum.scenario.contract import GREEN, RED, YELLOW

KIND_COLOURS = dict(enumerate(palette.AGENT_KINDS))
LIGHT_COLOURS = {s: palette.LIGHTS[s] for s in (GREEN, YELLOW, RED)}


def animate_rollout(rollout: ClosedLoopRollout, out_path: str | Path, every: int = 2, view_m: float = 45.0,
                    fps: int = 5) -> Path:
    """Write the animation; returns the GIF path (or the PNG frame directory)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Polygon

    ro = rollout
    geo = rollout_map(ro)  # the lanes around the rollout (metrics.RolloutMap)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    length, width, rear = ego_size(ro)
    ce, he = ego_box(ro.ego, rear)
    over = boxes_overlap(ce[None], he[None], length, width, ro.agent_xy, ro.agent_heading,
                         ro.agent_size[:, None, 0], ro.agent_size[:, None, 1]) & ro.agent_alive  # (N, F)
    fig, ax = plt.subplots(figsize=(6, 6), dpi=80)
    frames = list(range(0, len(ro.t), every))

    # The map and the expert's path do not move: drawn once, as one collection per line width (a GIF
    # frame then redraws a few dozen artists instead of every lane).
    lines = geo.centrelines()
    for connector, lw in ((False, 1.2), (True, 0.8)):
        ax.add_collection(LineCollection([xy for xy, c in lines if c == connector], colors=palette.LANE,
                                         linewidths=lw, zorder=1))
    for cw in geo.crosswalks:
        ax.fill(cw[:, 0], cw[:, 1], color=palette.CROSSWALK, zorder=0)
    ax.plot(ro.expert[:, 0], ro.expert[:, 1], "--", color=palette.EXPERT, lw=0.8, zorder=2, label="expert (log)")
    executed, = ax.plot([], [], color=palette.EGO, lw=2.0, zorder=4, label="executed")
    plan, = ax.plot([], [], color=palette.EGO_FUTURE, lw=1.2, zorder=5, label="plan")
    ax.legend(loc="lower left", fontsize=7)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    moving: list = []  # this frame's agents, lights and labels, removed before the next one

    def draw(f: int) -> None:
        for artist in moving:
            artist.remove()
        moving.clear()
        cx, cy = ro.ego[f, 0], ro.ego[f, 1]
        for xy, state in geo.light_marks(ro, f):
            moving.extend(ax.plot(*xy, marker="s", ms=5, color=LIGHT_COLOURS.get(int(state), palette.GREY), zorder=3))
        executed.set_data(ro.ego[: f + 1, 0], ro.ego[: f + 1, 1])
        plan.set_data(*(ro.plans[f, :, :2].T if f < len(ro.plans) else ([], [])))
        for j in np.flatnonzero(ro.agent_alive[:, f]):
            xy = ro.agent_xy[j, f]
            if abs(xy[0] - cx) > view_m * 1.5 or abs(xy[1] - cy) > view_m * 1.5:
                continue
            hit = over[j, f]
            c = palette.COLLISION if hit else KIND_COLOURS.get(int(ro.agent_kind[j]), palette.GREY)
            poly = box_corners(xy, ro.agent_heading[j, f], *ro.agent_size[j])
            moving.append(ax.add_patch(Polygon(poly, closed=True, fc=c, ec="k", lw=0.5, alpha=0.9 if hit else 0.7,
                                               zorder=9 if hit else 6)))  # a colliding agent is drawn over the ego
            if hit:
                moving.append(ax.annotate("collision", xy + 2.5, color=palette.COLLISION, fontsize=8, zorder=10))
        ego_poly = box_corners(ce[f], he[f], length, width)
        moving.append(ax.add_patch(Polygon(ego_poly, closed=True, fc=palette.EGO, ec="k", lw=0.8, zorder=8)))
        ax.set_xlim(cx - view_m, cx + view_m)
        ax.set_ylim(cy - view_m, cy + view_m)
        ax.set_title(f"{ro.family} ({ro.agents}, {ro.planner})  t = {ro.t[f]:.1f} s  v = {ro.ego[f, 3]:.1f} m/s",
                     fontsize=8)

    try:
        import PIL  # noqa: F401
        from matplotlib.animation import PillowWriter
    except ImportError:
        PillowWriter = None
    try:
        if PillowWriter is not None:
            path = out_path if out_path.suffix == ".gif" else out_path.with_suffix(".gif")
            writer = PillowWriter(fps=fps)
            with atomic_path(path) as tmp, writer.saving(fig, tmp, dpi=fig.dpi):
                for f in frames:  # one render per frame (FuncAnimation renders each frame twice)
                    draw(f)
                    writer.grab_frame()
        else:
            path = out_path.with_suffix("")
            tmp_dir = temp_dir_beside(path, overwrite=True)  # a derived output: replaced whole
            try:
                for n, f in enumerate(frames):
                    draw(f)
                    fig.savefig(tmp_dir / f"frame_{n:04d}.png")
                publish_dir(tmp_dir, path)
            except BaseException:
                shutil.rmtree(tmp_dir, ignore_errors=True)
                raise
    finally:
        plt.close(fig)
    return path
