"""``gradcurriculum data ...``: create, import, export and inspect scenario stores."""

from __future__ import annotations

from pathlib import Path

import typer

from gradcurriculum.cli._common import echo_json, fail

app = typer.Typer(help="Create, import, export and inspect scenario stores.", no_args_is_help=True)


@app.command("synth")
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
        fail(str(e))
    typer.echo(f"wrote {train} train + {val} val scenarios to {path}")


@app.command("info")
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
        fail(str(e))
    if as_json:
        echo_json(info)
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


@app.command("import-npz")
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
        fail(str(e))
    for msg in report.skipped:
        typer.secho(f"skipped: {msg}", fg=typer.colors.YELLOW, err=True)
    typer.echo(f"imported {report.written} scenarios to {out}; skipped {len(report.skipped)}")


@app.command("export-npz")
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
        fail(str(e))
    typer.echo(f"exported {n} scenarios to {out}")


@app.command("show")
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
        fail(str(e.args[0]) if isinstance(e, KeyError) else str(e))
    meta = store.manifest.iloc[row]
    save_scenario_figure(store.sample(row), out, f"{meta['scenario_id']} ({meta['scenario_type']}, {meta['split']})")
    typer.echo(f"wrote {out}")


@app.command("import-scenarionet")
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
        fail(str(e))
    _report_source_import(report, out)


@app.command("import-av2")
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
        fail(str(e))
    _report_source_import(report, out)


def _report_source_import(report, out: Path) -> None:
    for msg in report.skipped:
        typer.secho(f"skipped: {msg}", fg=typer.colors.YELLOW, err=True)
    skipped = len(report.skipped)
    typer.echo(f"imported {report.written} scenarios from {report.files} inputs to {out}; skipped {skipped}")


@app.command("import-nuplan")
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
        fail(str(e))
    for msg in report.skipped:
        typer.secho(f"skipped: {msg}", fg=typer.colors.YELLOW, err=True)
    typer.echo(
        f"imported {report.written} scenarios from {report.logs} log(s) to {out} ({report.candidates} candidates, "
        f"{report.selected} selected); skipped {len(report.skipped)}"
    )
    for t, n in sorted(report.by_type.items()):
        typer.echo(f"  {t:<58}{n:>8}")
