"""The grid's closed-loop hook: a finished run's best checkpoint driven in the simulator, once per run
(``closed_loop.json``), on stores the closed loop can re-simulate (SUMO stores)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

from gradcurriculum.io import write_text_atomic

if TYPE_CHECKING:
    from gradcurriculum.experiments.grid.runs import RunSpec

CLOSED_LOOP_FILE = "closed_loop.json"
CLOSED_LOOP_AGENTS = (("nonreactive", "nr"), ("reactive", "r"))  # (agents mode, metric suffix)


def closed_loop_metrics(spec: RunSpec, run_dir: Path, store) -> dict | None:
    """Closed-loop scores of a finished run's best checkpoint, computed once (``closed_loop.json``)."""
    path = run_dir / CLOSED_LOOP_FILE
    if spec.closed_loop is None or path.exists() or not _can_resimulate(store):
        return None
    from gradcurriculum.closedloop.evaluate import evaluate_closed_loop

    limit, horizon_s, replan, modes = spec.closed_loop
    out = {}
    for agents, suffix in driven(modes):
        agg = evaluate_closed_loop(run_dir / "best.ckpt", spec.data, agents=agents, horizon_s=horizon_s,
                                   limit=limit or None, progress=False, replan_every=replan,
                                   log_cache=spec.closed_loop_logs).aggregate
        out |= closed_loop_scores(agg, suffix)
    write_text_atomic(path, json.dumps(out, indent=2) + "\n")
    return out


def driven(modes) -> list[tuple[str, str]]:
    """The (agents mode, metric suffix) pairs of ``modes``, in CLOSED_LOOP_AGENTS' order."""
    return [(agents, suffix) for agents, suffix in CLOSED_LOOP_AGENTS if agents in modes]


def closed_loop_scores(aggregate: dict, suffix: str) -> dict[str, float]:
    """The grid's closed-loop metrics (cls_<s>, collision_rate_<s>, progress_<s>) of one agents mode."""
    return {f"cls_{suffix}": float(aggregate[f"cls_{suffix}"]),
            f"collision_rate_{suffix}": float(aggregate["collision_rate"]),
            f"progress_{suffix}": float(aggregate["progress"])}



def _can_resimulate(store) -> bool:
    """Whether the closed loop can restart the store's scenarios (a SUMO store; ``closedloop.scenarios``)."""
    from gradcurriculum.closedloop.scenarios import can_resimulate

    return can_resimulate(store)
