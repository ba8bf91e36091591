"""``gradcurriculum experiment run|status``, ``stats``, ``report`` and ``demo``."""

from __future__ import annotations

from pathlib import Path

import typer

from gradcurriculum.cli._common import fail

EXIT_RUNS_FAILED = 1  # the verb ran, but some runs (or the baselines) failed; 2 stays "bad input"
PROGRESS = typer.Option(None, "--progress/--no-progress",
                        help="Progress bars on stderr (default: the grid's progress key, on).")


def _fail_runs(message: str):
    """Print ``error: message`` on stderr and exit 1: the work ran, but not all of it succeeded."""
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code=EXIT_RUNS_FAILED)

experiment_app = typer.Typer(help="Run and inspect grids of methods x seeds.", no_args_is_help=True)
app = typer.Typer()  # top-level verbs (stats, report, demo), merged into the main app


@experiment_app.command("run", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def experiment_run(
    ctx: typer.Context,
    data: Path = typer.Option(..., "--data", help="Scenario store with train and val splits."),
    out: Path = typer.Option(..., "--out", help="Grid directory (runs/<grid>)."),
    preset: str = typer.Option("demo", help="Grid preset: tiny (tests), demo (2-core CPU), cpu (hours), paper (GPUs), "
                                "known-answer (a `data corrupt` store, 6 seeds, with the oracle)."),
    methods: str = typer.Option(None, help="Comma-separated methods (default: the paper's set, both TracIn signs)."),
    seeds: str = typer.Option(None, help="Comma-separated seeds (default: the preset's, mostly 3407,42,2024)."),
    backend: str = typer.Option("local", help="local (process pool) or ray."),
    address: str = typer.Option(None, help="Ray cluster address (default: start a local Ray instance)."),
    progress: bool = PROGRESS,
) -> None:
    """Train every method x seed (idempotent: DONE runs are skipped, others resume) and write results.parquet.

    Extra key=value arguments override grid fields (max_parallel=2, e_warm=2, tracin_engine=loop, ...);
    with the prefix train. they override training fields of every run (train.epochs=5, train.lr=3e-4).
    Exits 1 when any run (or the baselines) failed, naming each with its error; 2 on bad input.
    """
    from gradcurriculum.config import ConfigError
    from gradcurriculum.experiments.grid import GridError, GridRunError, load_grid_config, run_grid

    overrides = [f"data={data}", f"out={out}", f"backend={backend}", *ctx.args]
    if methods:
        overrides.append(f"methods=[{methods}]")
    if seeds:
        overrides.append(f"seeds=[{seeds}]")
    if address:
        overrides.append(f"address={address}")
    if progress is not None:
        overrides.append(f"progress={str(progress).lower()}")  # last: the flag wins over a progress= key
    try:
        result = run_grid(load_grid_config(preset, overrides))
    except GridRunError as e:
        _fail_runs(str(e))
    except (ConfigError, GridError) as e:
        fail(str(e))
    _print_grid_result(result)
    _exit_on_failures(result)


def _exit_on_failures(result) -> None:
    """Exit 1 with a one-line summary when any run or the baselines failed (each was printed above)."""
    problems = [f"{len(result.failed)} of {len(result.outcomes)} runs failed"] if result.failed else []
    if result.baselines_error:
        problems.append("the baselines failed")
    if problems:
        _fail_runs(" and ".join(problems) + f" (tracebacks in their FAILED files under {result.out})")


def _print_grid_result(result) -> None:
    from gradcurriculum.experiments.grid import BASELINES_DIR, run_dir_of

    counts = {}
    for o in result.outcomes:
        counts[o.status] = counts.get(o.status, 0) + 1
    typer.echo(f"grid {result.out}: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
               + f" in {result.wall_s:.0f} s")
    for o in result.failed:
        typer.secho(f"failed: method={o.method} seed={o.seed}: {o.error} "
                    f"({run_dir_of(result.out, o.method, o.seed) / 'FAILED'})", fg=typer.colors.RED, err=True)
    if len(result.results):
        table = result.results.pivot_table(index="method", columns="metric", values="value", aggfunc="mean")
        typer.echo("\nmean over seeds (best-validation-loss epoch):\n" + table.round(3).to_string())
    if len(result.baselines):
        table = result.baselines.pivot_table(index="baseline", columns="metric", values="value", aggfunc="first")
        typer.echo("\nreference planners (baselines, not methods):\n" + table.round(3).to_string())
    if result.baselines_error:
        typer.secho(f"failed: baselines: {result.baselines_error} ({result.out / BASELINES_DIR / 'FAILED'})",
                    fg=typer.colors.RED, err=True)


@experiment_app.command("status")
def experiment_status(out: Path = typer.Argument(..., help="Grid directory.")) -> None:
    """Which runs are done, failed, partial (will resume) or pending."""
    from gradcurriculum.experiments.grid import GridError, grid_status

    try:
        status = grid_status(out)
    except GridError as e:
        fail(str(e))
    typer.echo(status.to_string(index=False))
    typer.echo("\n" + ", ".join(f"{n} {s}" for s, n in status["state"].value_counts().items()))


@app.command("stats")
def stats(
    file: Path = typer.Argument(..., help="Tidy results table (.parquet or .csv): method, seed, metric, value."),
    metric: str = typer.Option("plan_ade", "--metric", help="Metric to compare."),
    vs: str = typer.Option(None, "--vs", help="Compare every method against this one (default: all pairs)."),
    unpaired: bool = typer.Option(False, help="Welch's unpaired test, for runs whose seeds do not pair."),
    json_out: Path = typer.Option(None, "--json", help="Also write the statistics as JSON to this file."),
) -> None:
    """Per-method summaries and pairwise tests (paired t with CI, d_z, exact permutation, Wilcoxon, Holm)."""
    import pandas as pd

    from gradcurriculum.experiments.stats import stats_json
    from gradcurriculum.experiments.tables import comparisons_table, metrics_table
    from gradcurriculum.io import write_json_atomic

    try:
        df = pd.read_parquet(file) if file.suffix == ".parquet" else pd.read_csv(file)
        out = stats_json(df, metric, vs, paired=not unpaired)
    except (OSError, ValueError) as e:
        fail(f"{file}: {e}")
    typer.echo(metrics_table(df[df["metric"] == metric], [metric]).to_markdown())
    if out["comparisons"] and not unpaired:
        typer.echo(comparisons_table(df, metric, vs).to_markdown())
    elif out["comparisons"]:
        for c in out["comparisons"]:
            typer.echo(f"{c['a']} - {c['b']}: diff {c['mean_diff']:+.4f}, t = {c['t']:.3f}, p = {c['p']:.3g}")
    for w in out["warnings"]:
        typer.secho(f"warning: {w}", fg=typer.colors.YELLOW, err=True)
    if json_out:
        try:
            write_json_atomic(json_out, out)  # whole or absent: a failed write leaves the previous file
        except OSError as e:
            fail(f"--json {json_out}: cannot write ({e.strerror or e})")


@app.command("report")
def report(
    runs_dir: Path = typer.Argument(..., help="Grid directory (with results.parquet)."),
    out: Path = typer.Option(None, "--out", help="Report directory (default: RUNS_DIR/report)."),
    metrics: str = typer.Option(None, "--metrics", help="Comma-separated metrics, one all-pairs comparison table "
                                "each (default: the grid's report_metrics key, plan_ade)."),
) -> None:
    """Write report.md and a self-contained report.html with every table and figure.

    Reads the grid directory only (never the store or a checkpoint): figures whose artifacts the
    grid did not write are listed with the reason.
    """
    from gradcurriculum.experiments.grid import GridError
    from gradcurriculum.experiments.report import build_report

    chosen = [m.strip() for m in metrics.split(",") if m.strip()] if metrics else None
    if metrics is not None and not chosen:
        fail(f"--metrics: expected comma-separated metric names, got {metrics!r}")
    try:
        rep = build_report(runs_dir, out or runs_dir / "report", metrics=chosen)
    except GridError as e:
        fail(str(e))
    typer.echo(f"wrote {rep.out / 'report.html'} ({len(rep.tables)} tables, {len(rep.figures)} figures)")
    for w in rep.warnings:
        typer.secho(f"warning: missing: {w}", fg=typer.colors.YELLOW, err=True)


@app.command("demo")
def demo(
    out: Path = typer.Option(Path("demo"), "--out", help="Directory for the data, the runs and the report."),
    workers: int = typer.Option(2, min=1, help="Processes for data generation and concurrent runs."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bars on stderr."),
) -> None:
    """The main job: simulate the embedded dataset, run the demo grid, write the report (resumes if interrupted).

    Exits 1 when any run (or the baselines) failed, naming each with its error; 2 on bad input.
    """
    from gradcurriculum.config import ConfigError
    from gradcurriculum.experiments.demo import run_demo
    from gradcurriculum.experiments.grid import GridError, GridRunError
    from gradcurriculum.scenario.store import StoreError

    try:
        result, report_path = run_demo(out, workers, progress=progress)
    except GridRunError as e:
        _fail_runs(str(e))
    except (ConfigError, GridError, StoreError, FileExistsError, ValueError, ImportError) as e:
        fail(str(e))
    _print_grid_result(result)
    typer.echo(f"\nreport: {report_path}" if report_path else "\nno report: no run finished")
    _exit_on_failures(result)
