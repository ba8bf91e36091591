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


def _register_optional(module: str, name: str) -> None:
    """Sub-apps that live beside their library code (``<package>/cli.py``), added when importable."""
    import importlib

    try:
        sub = importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name != module:
            raise
        return
    app.add_typer(sub.app, name=name)


_register_optional("gradcurriculum.valuation.cli", "score")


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
# --- end training ---


# --- real data import (sources) ---
# --- end sources ---


def main() -> None:  # pragma: no cover - console entry point
    app(prog_name="gradcurriculum")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
