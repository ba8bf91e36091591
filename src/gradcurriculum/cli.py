"""The ``gradcurriculum`` command line. Each verb parses its options and calls one function."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

app = typer.Typer(
    help="Value driving scenarios (TracIn, metadata, loss, hybrid), build curricula, train GameFormer, compare.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
data_app = typer.Typer(help="Create, import, export and inspect scenario stores.", no_args_is_help=True)
app.add_typer(data_app, name="data")


from gradcurriculum.valuation.cli import app as score_app  # noqa: E402 (verbs beside their library code)

app.add_typer(score_app, name="score")


def _fail(message: str) -> None:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code=2)


def _echo_json(obj) -> None:
    typer.echo(json.dumps(obj, indent=2, default=str))


@data_app.command("synth")
def data_synth(
    out: Path = typer.Option(..., "--out", help="Store directory to create."),
    train: int = typer.Option(5148, help="Number of training scenarios (nuPlan-mini size by default)."),
    val: int = typer.Option(1286, help="Number of validation scenarios."),
    seed: int = typer.Option(0, help="Seed; the same seed gives byte-identical stores."),
    mix: str = typer.Option(
        None, help="Scenario-family shares, e.g. 'cut_in=0.3,following_lane_with_lead=0.7' (default: nuPlan-like)."
    ),
    workers: int = typer.Option(2, help="Worker processes."),
    overwrite: bool = typer.Option(False, help="Replace an existing store (only once the new one is complete)."),
) -> None:
    """Simulate scenarios with the embedded traffic simulator and write them to a store."""
    from gradcurriculum.scenario.sources import synthetic

    try:
        mix_shares = synthetic.parse_mix(mix) if mix else None
        path = synthetic.synthesize_store(out, train, val, seed, mix_shares, workers, overwrite)
    except (ValueError, FileExistsError) as e:
        _fail(str(e))
    typer.echo(f"wrote {train} train + {val} val scenarios to {path}")


@data_app.command("info")
def data_info(
    store_dir: Path = typer.Argument(..., help="A store directory."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
    verify: bool = typer.Option(False, help="Recompute the content hash from the field files."),
) -> None:
    """Counts by split and scenario type, validity statistics and the content hash."""
    from gradcurriculum.scenario.info import store_info
    from gradcurriculum.scenario.store import ScenarioStore, StoreError

    try:
        info = store_info(ScenarioStore(store_dir), verify=verify)
    except StoreError as e:
        _fail(str(e))
    if as_json:
        _echo_json(info)
        return
    typer.echo(f"{info['path']}: {info['num_scenarios']} scenarios (format v{info['format_version']})")
    typer.echo("split counts: " + ", ".join(f"{k}={v}" for k, v in info["by_split"].items()))
    splits = list(info["by_type"])
    types = sorted({t for s in splits for t in info["by_type"][s]})
    typer.echo(f"\n{'scenario_type':<58}" + "".join(f"{s:>8}" for s in splits))
    for t in types:
        typer.echo(f"{t:<58}" + "".join(f"{info['by_type'][s].get(t, 0):>8}" for s in splits))
    typer.echo("\nvalidity:")
    for k, v in info["validity"].items():
        typer.echo(f"  {k:<32} {v:.3f}" if isinstance(v, float) else f"  {k:<32} {v}")
    typer.echo(f"\ncontent hash: {info['content_hash']}")
    if verify:
        typer.echo(f"verified: {info['content_hash_verified']}")


@data_app.command("import-npz")
def data_import_npz(
    src_dir: Path = typer.Argument(..., help="Directory of GameFormer-Planner .npz files."),
    out: Path = typer.Option(..., "--out", help="Store directory to create."),
    split_from_subdirs: bool = typer.Option(False, help="Subdirectories (train/, val/) name the split."),
    skip_invalid: bool = typer.Option(False, help="Skip bad files (each one is reported) instead of stopping."),
    workers: int = typer.Option(2, help="Worker processes."),
    overwrite: bool = typer.Option(False, help="Replace an existing store (only once the new one is complete)."),
) -> None:
    """Import a GameFormer-Planner .npz cache (lossless; masks derived from the release's zeros)."""
    from gradcurriculum.scenario.sources.gameformer_npz import NpzError, import_npz_dir

    try:
        report = import_npz_dir(src_dir, out, split_from_subdirs, skip_invalid, workers, overwrite)
    except (NpzError, FileNotFoundError, FileExistsError) as e:
        _fail(str(e))
    for msg in report.skipped:
        typer.secho(f"skipped: {msg}", fg=typer.colors.YELLOW, err=True)
    typer.echo(f"imported {report.written} scenarios to {out}; skipped {len(report.skipped)}")


@data_app.command("export-npz")
def data_export_npz(
    store_dir: Path = typer.Argument(..., help="A store directory."),
    out: Path = typer.Option(..., "--out", help="Directory to write {map_name}_{token}.npz files into."),
    overwrite: bool = typer.Option(False, help="Replace an existing directory (only once the export is complete)."),
) -> None:
    """Export a store as GameFormer-Planner .npz files (one subdirectory per split if several)."""
    from gradcurriculum.scenario.sources.gameformer_npz import export_npz_dir
    from gradcurriculum.scenario.store import StoreError

    try:
        n = export_npz_dir(store_dir, out, overwrite)
    except (StoreError, FileExistsError) as e:
        _fail(str(e))
    typer.echo(f"exported {n} scenarios to {out}")


@data_app.command("show")
def data_show(
    store_dir: Path = typer.Argument(..., help="A store directory."),
    scenario_id: str = typer.Option(None, "--id", help="scenario_id to draw (default: the first row)."),
    out: Path = typer.Option(..., "--out", help="Image file (.png or .pdf)."),
) -> None:
    """Draw one scenario: lanes (coloured by light), crosswalks, route, ego and agents past/future."""
    from gradcurriculum.scenario.plot import save_scenario_figure
    from gradcurriculum.scenario.store import ScenarioStore, StoreError

    try:
        store = ScenarioStore(store_dir)
        row = 0 if scenario_id is None else int(store.row_of([scenario_id])[0])
    except (StoreError, KeyError) as e:
        _fail(str(e.args[0]) if isinstance(e, KeyError) else str(e))
    meta = store.manifest.iloc[row]
    save_scenario_figure(store.sample(row), out, f"{meta['scenario_id']} ({meta['scenario_type']}, {meta['split']})")
    typer.echo(f"wrote {out}")


# --- model / train / evaluate (training) ---
model_app = typer.Typer(help="Inspect planner presets.", no_args_is_help=True)
app.add_typer(model_app, name="model")


@model_app.command("info")
def model_info(
    preset: str = typer.Option("paper", "--preset", help="Planner preset (paper, cpu, tiny, ...)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
) -> None:
    """Trainable parameters per component of a planner preset, and the total."""
    from gradcurriculum.planner.config import PRESETS
    from gradcurriculum.planner.model import build_model, parameter_counts

    if preset not in PRESETS:
        _fail(f"unknown planner preset {preset!r}; known: {sorted(PRESETS)}")
    counts = parameter_counts(build_model(preset))
    if as_json:
        _echo_json({"preset": preset, "parameters": counts})
        return
    typer.echo(f"planner preset {preset!r}")
    for name, n in counts.items():
        typer.echo(f"  {name:<16} {n:>12,}")


@app.command("train", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def train_cmd(
    ctx: typer.Context,
    data: Path = typer.Option(None, "--data", help="Scenario store with train and val splits."),
    preset: str = typer.Option(None, "--preset", help="Planner preset (paper, cpu, tiny)."),
    seed: int = typer.Option(None, "--seed", help="Seed: same seed = same initial weights and data order."),
    out: Path = typer.Option(None, "--out", help="Run directory (resumed if unfinished, skipped if DONE)."),
    epochs: int = typer.Option(None, "--epochs", help="Number of epochs (default: the schedule's)."),
    schedule: str = typer.Option("paper", "--schedule", help="Schedule preset (paper, release) or a YAML config."),
) -> None:
    """Train GameFormer; extra arguments are key=value config overrides (e.g. batch_size=4 devices=2)."""
    from gradcurriculum.config import ConfigError, load_config
    from gradcurriculum.scenario.store import StoreError
    from gradcurriculum.training import CheckpointError, NonFiniteLossError, RunDirError, train

    overrides = [f"{k}={v}" for k, v in
                 (("data", data), ("preset", preset), ("seed", seed), ("out", out), ("epochs", epochs))
                 if v is not None]
    try:
        cfg = load_config(schedule, [*overrides, *ctx.args])
        result = train(cfg)
    except (ConfigError, StoreError, CheckpointError, RunDirError, NonFiniteLossError) as e:
        _fail(str(e))
    if result.skipped:
        typer.echo(f"{result.run_dir} is DONE already; nothing recomputed")
    best = "n/a" if result.best_val_loss is None else f"{result.best_val_loss:.4f}"
    typer.echo(f"best epoch {result.best_epoch} (val loss {best}); checkpoint {result.best_checkpoint}")


@app.command("evaluate")
def evaluate_cmd(
    ckpt: Path = typer.Option(..., "--ckpt", help="A checkpoint (best.ckpt or checkpoints/epoch=EE.ckpt)."),
    data: Path = typer.Option(..., "--data", help="Scenario store."),
    split: str = typer.Option("val", "--split", help="Split to evaluate (train, val, test)."),
    preset: str = typer.Option(None, "--preset", help="Refuse a checkpoint of another planner preset."),
    batch_size: int = typer.Option(32, "--batch-size", help="Scenarios per forward pass."),
    baselines: bool = typer.Option(True, "--baselines/--no-baselines",
                                   help="Also score the reference planners (ridge fitted on the train split)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
) -> None:
    """Dataset-level loss and open-loop metrics (planning per scenario, prediction per valid neighbour),
    beside constant velocity, constant acceleration and a ridge regression."""
    from gradcurriculum.scenario.store import StoreError
    from gradcurriculum.training import CheckpointError, evaluate
    from gradcurriculum.training.evaluate import comparison_table

    try:
        result = evaluate(ckpt, data, split=split, batch_size=batch_size, preset=preset, baselines=baselines)
    except (CheckpointError, StoreError) as e:
        _fail(str(e))
    if as_json:
        _echo_json(result)
        return
    typer.echo(f"{ckpt} (preset {result['preset']}, epoch {result['epoch']}) on {split}: "
               f"{result['num_scenarios']} scenarios")
    for k, v in result.items():
        if isinstance(v, float):
            typer.echo(f"  {k:<18} {v:.4f}")
    if baselines:
        typer.echo("\nagainst the baselines (same split, same metric code):")
        typer.echo(comparison_table(result))
# --- end training ---


# --- real data import (sources) ---
@data_app.command("import-scenarionet")
def data_import_scenarionet(
    src_dir: Path = typer.Argument(..., help="ScenarioNet database folder (scenario pickles)."),
    out: Path = typer.Option(..., "--out", help="Store directory to create."),
    stride: float = typer.Option(None, help="Seconds between window starts (default: one window per scenario)."),
    split: str = typer.Option("train", help="Split written to the manifest."),
    skip_invalid: bool = typer.Option(False, help="Skip bad files (each one is reported) instead of stopping."),
    workers: int = typer.Option(2, help="Worker processes."),
    overwrite: bool = typer.Option(False, help="Replace an existing store (only once the new one is complete)."),
) -> None:
    """Import ScenarioNet / MetaDrive scenarios (restricted unpickler; 2 s + 8 s windows at 10 Hz)."""
    from gradcurriculum.scenario.sources.scenarionet import ScenarioNetError, import_scenarionet_dir

    try:
        report = import_scenarionet_dir(src_dir, out, stride, split, skip_invalid, workers, overwrite)
    except (ScenarioNetError, FileNotFoundError, FileExistsError) as e:
        _fail(str(e))
    _report_source_import(report, out)


@data_app.command("import-av2")
def data_import_av2(
    src_dir: Path = typer.Argument(..., help="Root holding Argoverse 2 motion-forecasting scenario directories."),
    out: Path = typer.Option(..., "--out", help="Store directory to create."),
    split: str = typer.Option("train", help="Split written to the manifest."),
    skip_invalid: bool = typer.Option(False, help="Skip bad scenarios (each one is reported) instead of stopping."),
    workers: int = typer.Option(2, help="Worker processes."),
    overwrite: bool = typer.Option(False, help="Replace an existing store (only once the new one is complete)."),
) -> None:
    """Import Argoverse 2 motion-forecasting scenarios (present at step 29: 2 s history + 8 s future)."""
    from gradcurriculum.scenario.sources.argoverse2 import Av2Error, import_av2_dir

    try:
        report = import_av2_dir(src_dir, out, split, skip_invalid, workers, overwrite)
    except (Av2Error, FileNotFoundError, FileExistsError) as e:
        _fail(str(e))
    _report_source_import(report, out)


def _report_source_import(report, out: Path) -> None:
    for msg in report.skipped:
        typer.secho(f"skipped: {msg}", fg=typer.colors.YELLOW, err=True)
    skipped = len(report.skipped)
    typer.echo(f"imported {report.written} scenarios from {report.files} inputs to {out}; skipped {skipped}")
# --- end sources ---


# --- nuplan import ---
@data_app.command("import-nuplan")
def data_import_nuplan(
    db: list[Path] = typer.Option(..., "--db", help="Directory of nuPlan .db logs, or .db files (repeatable)."),
    maps: Path = typer.Option(..., "--maps", help="nuPlan maps root (holds nuplan-maps-v1.0.json)."),
    out: Path = typer.Option(..., "--out", help="Store directory to create."),
    types: str = typer.Option(
        "gameformer14", "--types", help="gameformer14 | all (every tagged type) | comma-separated tags ('unknown' "
        "adds untagged anchors)."
    ),
    per_type: int = typer.Option(None, "--per-type", help="At most N per type (equispaced unless --shuffle)."),
    limit: int = typer.Option(None, "--limit", help="At most N scenarios in total ('unknown' dropped first)."),
    min_spacing: float = typer.Option(None, "--min-spacing", help="[s] Min. time between anchors (type, log)."),
    shuffle: bool = typer.Option(False, "--shuffle", help="Sample randomly (seeded) instead of equispaced."),
    seed: int = typer.Option(0, "--seed", help="Seed for --shuffle."),
    workers: int = typer.Option(2, "--workers", help="Worker processes (logs are converted in parallel)."),
    skip_invalid: bool = typer.Option(False, "--skip-invalid", help="Skip bad logs/maps/scenarios (each reported)."),
    npz_out: Path = typer.Option(None, "--npz-out", help="Also write GameFormer-Planner .npz files here."),
    map_version: str = typer.Option("nuplan-maps-v1.0", "--map-version", help="Maps metadata (<root>/<name>.json)."),
    split: str = typer.Option("train", "--split", help="Split recorded in the manifest."),
    keep_invalid_goals: bool = typer.Option(False, "--keep-invalid-goals", help="Keep scenes without a goal pose."),
    backend: str = typer.Option("local", "--backend", help="local (process pool) or ray (one task per log)."),
    address: str = typer.Option(None, "--address", help="Ray cluster address (default: a local Ray instance)."),
    overwrite: bool = typer.Option(False, help="Replace an existing store (only once the new one is complete)."),
) -> None:
    """Convert nuPlan logs (.db) + maps (.gpkg) into a store, GameFormer features (devkit scenario selection)."""
    from gradcurriculum.scenario.sources.nuplan import import_nuplan

    try:
        report = import_nuplan(
            db, maps, out, types=types, per_type=per_type, limit=limit, min_spacing_s=min_spacing, shuffle=shuffle,
            seed=seed, remove_invalid_goals=not keep_invalid_goals, workers=workers, skip_invalid=skip_invalid,
            npz_out=npz_out, overwrite=overwrite, map_version=map_version, split=split, backend=backend,
            address=address,
        )
    except (ValueError, FileNotFoundError, FileExistsError, ImportError) as e:
        _fail(str(e))
    for msg in report.skipped:
        typer.secho(f"skipped: {msg}", fg=typer.colors.YELLOW, err=True)
    typer.echo(
        f"imported {report.written} scenarios from {report.logs} log(s) to {out} ({report.candidates} candidates, "
        f"{report.selected} selected); skipped {len(report.skipped)}"
    )
    for t, n in sorted(report.by_type.items()):
        typer.echo(f"  {t:<58}{n:>8}")
# --- end nuplan ---


# --- experiments ---
experiment_app = typer.Typer(help="Run and inspect grids of methods x seeds.", no_args_is_help=True)
app.add_typer(experiment_app, name="experiment")


@experiment_app.command("run", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def experiment_run(
    ctx: typer.Context,
    data: Path = typer.Option(..., "--data", help="Scenario store with train and val splits."),
    out: Path = typer.Option(..., "--out", help="Grid directory (runs/<grid>)."),
    preset: str = typer.Option("demo", help="Grid preset: tiny (tests), demo (2-core CPU), cpu (hours), paper (GPUs)."),
    methods: str = typer.Option(None, help="Comma-separated methods (default: the paper's set, both TracIn signs)."),
    seeds: str = typer.Option(None, help="Comma-separated seeds (default 3407,42,2024)."),
    backend: str = typer.Option("local", help="local (process pool) or ray."),
    address: str = typer.Option(None, help="Ray cluster address (default: start a local Ray instance)."),
) -> None:
    """Train every method x seed (idempotent: DONE runs are skipped, others resume) and write results.parquet.

    Extra key=value arguments override grid fields (max_parallel=2, e_warm=2, tracin_engine=loop, ...);
    with the prefix train. they override training fields of every run (train.epochs=5, train.lr=3e-4).
    """
    from gradcurriculum.config import ConfigError
    from gradcurriculum.experiments.grid import GridError, load_grid_config, run_grid

    overrides = [f"data={data}", f"out={out}", f"backend={backend}", *ctx.args]
    if methods:
        overrides.append(f"methods=[{methods}]")
    if seeds:
        overrides.append(f"seeds=[{seeds}]")
    if address:
        overrides.append(f"address={address}")
    try:
        result = run_grid(load_grid_config(preset, overrides))
    except (ConfigError, GridError) as e:
        _fail(str(e))
    _print_grid_result(result)


def _print_grid_result(result) -> None:
    counts = {}
    for o in result.outcomes:
        counts[o.status] = counts.get(o.status, 0) + 1
    typer.echo(f"grid {result.out}: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
               + f" in {result.wall_s:.0f} s")
    for o in result.failed:
        typer.secho(f"failed: {o.method} seed={o.seed}: {o.error}", fg=typer.colors.RED, err=True)
    if len(result.results):
        table = result.results.pivot_table(index="method", columns="metric", values="value", aggfunc="mean")
        typer.echo("\nmean over seeds (best-validation-loss epoch):\n" + table.round(3).to_string())
    if len(result.baselines):
        table = result.baselines.pivot_table(index="baseline", columns="metric", values="value", aggfunc="first")
        typer.echo("\nreference planners (baselines, not methods):\n" + table.round(3).to_string())
    if result.baselines_error:
        typer.secho(f"baselines failed: {result.baselines_error}", fg=typer.colors.RED, err=True)


@experiment_app.command("status")
def experiment_status(out: Path = typer.Argument(..., help="Grid directory.")) -> None:
    """Which runs are done, failed, partial (will resume) or pending."""
    from gradcurriculum.experiments.grid import GridError, grid_status

    try:
        status = grid_status(out)
    except GridError as e:
        _fail(str(e))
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
        _fail(f"{file}: {e}")
    typer.echo(metrics_table(df[df["metric"] == metric], [metric]).to_markdown())
    if out["comparisons"] and not unpaired:
        typer.echo(comparisons_table(df, metric, vs).to_markdown())
    elif out["comparisons"]:
        for c in out["comparisons"]:
            typer.echo(f"{c['a']} - {c['b']}: diff {c['mean_diff']:+.4f}, t = {c['t']:.3f}, p = {c['p']:.3g}")
    for w in out["warnings"]:
        typer.secho(f"warning: {w}", fg=typer.colors.YELLOW, err=True)
    if json_out:
        write_json_atomic(json_out, out)


@app.command("report")
def report(
    runs_dir: Path = typer.Argument(..., help="Grid directory (with results.parquet)."),
    out: Path = typer.Option(None, "--out", help="Report directory (default: RUNS_DIR/report)."),
) -> None:
    """Write report.md and a self-contained report.html with every table and figure."""
    from gradcurriculum.experiments.grid import GridError
    from gradcurriculum.experiments.report import build_report

    try:
        rep = build_report(runs_dir, out or runs_dir / "report")
    except GridError as e:
        _fail(str(e))
    typer.echo(f"wrote {rep.out / 'report.html'} ({len(rep.tables)} tables, {len(rep.figures)} figures)")


@app.command("demo")
def demo(
    out: Path = typer.Option(Path("demo"), "--out", help="Directory for the data, the runs and the report."),
    workers: int = typer.Option(2, help="Processes for data generation and concurrent runs."),
) -> None:
    """The main job: simulate the embedded dataset, run the demo grid, write the report (resumes if interrupted)."""
    from gradcurriculum.experiments.demo import run_demo

    result, report_path = run_demo(out, workers)
    _print_grid_result(result)
    typer.echo(f"\nreport: {report_path}")
# --- end experiments ---


# --- closed loop ---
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
        _fail("--ckpt is required for --planner gameformer")
    try:
        res = evaluate_closed_loop(ckpt, data, split=split, agents=agents, horizon_s=horizon, limit=limit,
                                   workers=workers, progress=not as_json, planner=planner,
                                   replan_every=replan_every)
    except (ClosedLoopError, StoreError, CheckpointError, ValueError) as e:
        _fail(str(e))
    if rows_out is not None:
        res.rows.to_parquet(rows_out) if rows_out.suffix == ".parquet" else res.rows.to_csv(rows_out, index=False)
    if as_json:
        _echo_json({**res.aggregate, **res.meta})
    else:
        for k, v in res.aggregate.items():
            typer.echo(f"{k:32s} {v:.4f}" if isinstance(v, float) else f"{k:32s} {v}")
# --- end closed loop ---

def main() -> None:  # pragma: no cover - console entry point
    app(prog_name="gradcurriculum")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
