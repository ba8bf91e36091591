"""``gradcurriculum evaluate-closed-loop``."""

from __future__ import annotations

from pathlib import Path

import typer

from gradcurriculum.cli._common import ADDRESS, BACKEND, DEVICE, check_split, echo_json, fail, resolve_device_or_fail

app = typer.Typer()  # merged into the main app


def _positive(value: float) -> float:
    if value is not None and not value > 0:
        raise typer.BadParameter(f"must be > 0, got {value}")
    return value


@app.command("evaluate-closed-loop")
def evaluate_closed_loop_cmd(
    ckpt: Path = typer.Option(None, "--ckpt", help="Planner checkpoint (required for gameformer, refused for "
                              "expert and constant-*; for --planner ridge an optional ridge .npz, e.g. a grid's "
                              "baselines/ridge.npz)."),
    data: Path = typer.Option(..., "--data", help="A SUMO store (from data synth; its windows are re-simulated)."),
    split: str = typer.Option("val", "--split", callback=check_split, help="Split to evaluate (train, val, test)."),
    agents: str = typer.Option("nonreactive",
                               help="nonreactive (log replay) or reactive (SUMO's own drivers react to the ego)."),
    horizon: float = typer.Option(15.0, "--horizon", callback=_positive, help="Simulated seconds per scenario (> 0)."),
    limit: int = typer.Option(None, "--limit", min=1, help="Only the first N scenarios of the split."),
    workers: int = typer.Option(1, "--workers", min=1, help="Processes (local), or Ray tasks at once (ray)."),
    backend: str = BACKEND,
    address: str = ADDRESS,
    device: str = DEVICE,
    planner: str = typer.Option("gameformer", "--planner", help="gameformer | expert | constant-velocity | "
                                "constant-acceleration | route-following | ridge (without --ckpt: fitted on "
                                "the store's train split)."),
    replan_every: int = typer.Option(1, "--replan-every", min=1, help="Re-plan every N 0.1-s steps (1: every step)."),
    rows_out: Path = typer.Option(None, "--rows", help="Write the per-scenario rows here (.parquet or .csv)."),
    as_json: bool = typer.Option(False, "--json", help="Print the aggregate as JSON."),
    progress: bool = typer.Option(None, "--progress/--no-progress",
                                  help="Progress bar on stderr (default: on, off with --json)."),
) -> None:
    """Drive a planner in SUMO (nuPlan-style closed loop) on a SUMO store's windows and score it."""
    from gradcurriculum.closedloop import ClosedLoopError, evaluate_closed_loop
    from gradcurriculum.closedloop.planners import UNFITTED_REFERENCES
    from gradcurriculum.io import write_table_atomic
    from gradcurriculum.scenario.store import StoreError
    from gradcurriculum.training.checkpoint import CheckpointError

    where = resolve_device_or_fail(device)  # before any work: CUDA asked for and absent is a usage error
    if planner == "gameformer" and ckpt is None:
        fail("--ckpt is required for --planner gameformer")
    if planner in UNFITTED_REFERENCES and ckpt is not None:
        fail(f"--ckpt {ckpt} is not used by --planner {planner} (a reference planner built from nothing); "
             "drop --ckpt, or use --planner gameformer (a checkpoint) or ridge (a ridge .npz)")
    try:
        res = evaluate_closed_loop(ckpt, data, split=split, agents=agents, horizon_s=horizon, limit=limit,
                                   workers=workers, progress=(not as_json) if progress is None else progress,
                                   planner=planner, replan_every=replan_every, backend=backend, address=address,
                                   device=where)
    except (ClosedLoopError, StoreError, CheckpointError, ValueError, ImportError) as e:
        fail(str(e))
    if rows_out is not None:
        try:
            write_table_atomic(res.rows, rows_out)  # .parquet, else csv; whole or absent
        except OSError as e:
            fail(f"--rows {rows_out}: cannot write ({e})")
    if as_json:
        echo_json({**res.aggregate, **res.meta})
    else:
        for k, v in res.aggregate.items():
            typer.echo(f"{k:32s} {v:.4f}" if isinstance(v, float) else f"{k:32s} {v}")
