"""``gradcurriculum evaluate-closed-loop``."""

from __future__ import annotations

from pathlib import Path

import typer

from gradcurriculum.cli._common import echo_json, fail

app = typer.Typer()  # merged into the main app


@app.command("evaluate-closed-loop")
def evaluate_closed_loop_cmd(
    ckpt: Path = typer.Option(None, "--ckpt", help="Planner checkpoint (not needed for reference planners; "
                              "for --planner ridge an optional ridge .npz, e.g. a grid's baselines/ridge.npz)."),
    data: Path = typer.Option(..., "--data", help="A synthetic store (the scenarios are re-simulated)."),
    split: str = typer.Option("val", help="Split to evaluate."),
    agents: str = typer.Option("nonreactive", help="nonreactive (log replay) or reactive (IDM / yielding agents)."),
    horizon: float = typer.Option(15.0, "--horizon", help="Simulated seconds per scenario."),
    limit: int = typer.Option(None, "--limit", help="Only the first N scenarios of the split."),
    workers: int = typer.Option(1, "--workers", help="Processes."),
    planner: str = typer.Option("gameformer", "--planner", help="gameformer | expert | constant-velocity | "
                                "constant-acceleration | ridge (without --ckpt: fitted on the store's train split)."),
    replan_every: int = typer.Option(1, "--replan-every", help="Re-plan every N 0.1-s steps (1: every step)."),
    rows_out: Path = typer.Option(None, "--rows", help="Write the per-scenario rows here (.parquet or .csv)."),
    as_json: bool = typer.Option(False, "--json", help="Print the aggregate as JSON."),
) -> None:
    """Drive a planner in the embedded simulator (nuPlan-style closed loop) and score it."""
    from gradcurriculum.closedloop import ClosedLoopError, evaluate_closed_loop
    from gradcurriculum.scenario.store import StoreError
    from gradcurriculum.training.checkpoint import CheckpointError

    if planner == "gameformer" and ckpt is None:
        fail("--ckpt is required for --planner gameformer")
    try:
        res = evaluate_closed_loop(ckpt, data, split=split, agents=agents, horizon_s=horizon, limit=limit,
                                   workers=workers, progress=not as_json, planner=planner,
                                   replan_every=replan_every)
    except (ClosedLoopError, StoreError, CheckpointError, ValueError) as e:
        fail(str(e))
    if rows_out is not None:
        res.rows.to_parquet(rows_out) if rows_out.suffix == ".parquet" else res.rows.to_csv(rows_out, index=False)
    if as_json:
        echo_json({**res.aggregate, **res.meta})
    else:
        for k, v in res.aggregate.items():
            typer.echo(f"{k:32s} {v:.4f}" if isinstance(v, float) else f"{k:32s} {v}")
