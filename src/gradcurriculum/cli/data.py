"""``gradcurriculum data ...``: create, import, split, merge, filter, export and inspect scenario stores."""

from __future__ import annotations

from pathlib import Path

import typer

from gradcurriculum.cli._common import ADDRESS, BACKEND, echo_json, fail
from gradcurriculum.scenario.contract import SPLITS
from gradcurriculum.scenario.splits import SPLIT_BY, SplitError
from gradcurriculum.sim import DEFAULT_ENGINE, ENGINES

app = typer.Typer(help="Create, import, split, merge, filter, export and inspect stores.", no_args_is_help=True)


# Option checks done by the CLI itself (a usage error, exit 2, before any work starts).
def _split_choice(value: str | None) -> str | None:
    if value is not None and value not in SPLITS:
        raise typer.BadParameter(f"{value!r} is not one of {', '.join(SPLITS)}")
    return value


def _by_choice(value: str) -> str:
    if value not in SPLIT_BY:
        raise typer.BadParameter(f"{value!r} is not one of {', '.join(SPLIT_BY)}")
    return value


def _open_unit(value: float | None) -> float | None:
    if value is not None and not 0.0 < value < 1.0:
        raise typer.BadParameter(f"{value} is not in the open interval (0, 1)")
    return value


WORKERS = typer.Option(2, "--workers", min=1, help="Worker processes.")
OVERWRITE = typer.Option(False, "--overwrite", help="Replace an existing store (only once the new one is complete).")
PROGRESS = typer.Option(True, "--progress/--no-progress", help="Show a progress bar.")
VAL_FRACTION = typer.Option(
    None, "--val-fraction", callback=_open_unit,
    help="Split by group into train and val, val holding at least this share of the scenarios (0 < F < 1).",
)
BY = typer.Option(
    "group", "--by", callback=_by_choice,
    help="What --val-fraction groups by: group (= log = scene: the manifest's group column), map, none.",
)
SPLIT_SEED = typer.Option(0, "--split-seed", help="Seed of the group shuffle of --val-fraction.")
SOURCE_SPLIT = typer.Option(
    None, "--split", callback=_split_choice, help="Split written to every row (train | val | test; default train)."
)


def _split_spec(val_fraction: float | None, by: str, seed: int, split: str | None, split_flag: str = "--split"):
    """The SplitSpec of ``--val-fraction`` (None without it); refuses it together with ``--split``."""
    from gradcurriculum.scenario.splits import SplitSpec

    if val_fraction is None:
        return None
    if split is not None:
        fail(f"--val-fraction and {split_flag} are exclusive: --val-fraction assigns train and val itself")
    return SplitSpec(val_fraction, by, seed)


def _engine_choice(value: str) -> str:
    if value not in ENGINES:
        removed = " (the family simulator 'synthetic' was removed: SUMO gives its cut-ins and hard brakes)"
        raise typer.BadParameter(f"{value!r} is not one of {', '.join(ENGINES)}"
                                 + (removed if value == "synthetic" else ""))
    return value


@app.command("synth")
def data_synth(
    out: Path = typer.Option(..., "--out", help="Store directory to create."),
    train: int = typer.Option(5148, min=0, help="Number of training scenarios (nuPlan-mini size by default)."),
    val: int = typer.Option(1286, min=0, help="Number of validation scenarios."),
    seed: int = typer.Option(0, help="Seed; the same seed gives byte-identical stores."),
    engine: str = typer.Option(
        DEFAULT_ENGINE, "--engine", callback=_engine_choice,
        help="sumo: urban street networks simulated by Eclipse SUMO (libsumo), the only engine.",
    ),
    net: Path = typer.Option(
        None, "--net", help="Simulate on this SUMO .net.xml(.gz), e.g. a city converted from OpenStreetMap "
                            "with netconvert (default: the shipped generated networks)."
    ),
    mix: str = typer.Option(
        None, help="Scenario-type shares, e.g. 'cut_in=0.3,following_lane_with_lead=0.7', met by choosing windows "
                   "by their tag (default: SUMO's own mix; types: gradcurriculum.scenario.tags.TAGS)."
    ),
    windows_per_sim: int = typer.Option(
        None, "--windows-per-sim", min=1,
        help="Most windows one simulation gives (default 2000, and at most a tenth of the split). Fewer "
             "means more simulations: more networks and demands per split, slower generation."
    ),
    workers: int = WORKERS,
    backend: str = BACKEND,
    address: str = ADDRESS,
    overwrite: bool = OVERWRITE,
    progress: bool = PROGRESS,
) -> None:
    """Simulate city traffic in SUMO, cut it into scenario windows and write them to a store."""
    try:
        from gradcurriculum.sim.sumo import source as sumo

        shares = sumo.parse_mix(mix) if mix else None
        path = sumo.synthesize_store(out, train, val, seed, net, shares, workers, overwrite, progress=progress,
                                     backend=backend, address=address,
                                     windows_per_sim=windows_per_sim or sumo.WINDOWS_PER_SIM)
    except ImportError as e:
        fail(f"{e}; the SUMO engine needs libsumo: pip install libsumo==1.28.0 (a dependency of gradcurriculum)"
             if "Ray" not in str(e) else str(e))
    except (ValueError, FileExistsError, FileNotFoundError, KeyError) as e:
        fail(str(e))
    typer.echo(f"wrote {train} train + {val} val scenarios to {path}")


@app.command("info")
def data_info(
    store_dir: Path = typer.Argument(..., help="A store directory."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
    verify: bool = typer.Option(False, help="Recompute the content hash from the field files."),
) -> None:
    """Counts by split and scenario type, groups, extra manifest columns, validity statistics and the content hash."""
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
    typer.echo(f"groups: {info['num_groups']}")
    typer.echo("extra manifest columns: " + (", ".join(info["extra_columns"]) or "none"))
    for note in info["notes"]:
        typer.echo(f"note: {note}")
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


@app.command("split")
def data_split(
    store_dir: Path = typer.Argument(..., help="A store directory."),
    out: Path = typer.Option(..., "--out", help="Store directory to create (may be STORE itself with --overwrite)."),
    val_fraction: float = typer.Option(
        ..., "--val-fraction", callback=_open_unit, help="Val holds at least this share of the scenarios (0 < F < 1)."
    ),
    by: str = typer.Option(
        "group", "--by", callback=_by_choice,
        help="group (= log = scene: the manifest's group column, so windows of one log stay on one side), map, none.",
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the group shuffle."),
    overwrite: bool = OVERWRITE,
) -> None:
    """Copy a store with a new train/val split by group (fields and other columns unchanged; a new content hash)."""
    from gradcurriculum.scenario.ops import split_store
    from gradcurriculum.scenario.splits import SplitSpec
    from gradcurriculum.scenario.store import StoreError

    try:
        path = split_store(store_dir, out, SplitSpec(val_fraction, by, seed), overwrite)
    except (StoreError, FileExistsError) as e:
        fail(str(e))
    _echo_counts(path)


@app.command("merge")
def data_merge(
    stores: list[Path] = typer.Argument(..., help="Two or more store directories (same fields, unique ids)."),
    out: Path = typer.Option(..., "--out", help="Store directory to create."),
    overwrite: bool = OVERWRITE,
) -> None:
    """Concatenate stores; the manifest column merged_from records each row's input store."""
    from gradcurriculum.scenario.ops import merge_stores
    from gradcurriculum.scenario.store import StoreError

    try:
        path = merge_stores(stores, out, overwrite)
    except (StoreError, FileExistsError) as e:
        fail(str(e))
    _echo_counts(path)


@app.command("filter")
def data_filter(
    store_dir: Path = typer.Argument(..., help="A store directory."),
    out: Path = typer.Option(..., "--out", help="Store directory to create."),
    types: str = typer.Option(None, "--types", help="Comma-separated scenario types to keep."),
    split: str = typer.Option(None, "--split", callback=_split_choice, help="Keep one split (train | val | test)."),
    limit: int = typer.Option(None, "--limit", min=1, help="At most the first N matching scenarios (store order)."),
    overwrite: bool = OVERWRITE,
) -> None:
    """Write a subset of a store (in store order)."""
    from gradcurriculum.scenario.ops import filter_store
    from gradcurriculum.scenario.store import StoreError

    wanted = [t.strip() for t in types.split(",") if t.strip()] if types else None
    try:
        path = filter_store(store_dir, out, wanted, split, limit, overwrite)
    except (StoreError, FileExistsError) as e:
        fail(str(e))
    _echo_counts(path)


@app.command("corrupt")
def data_corrupt(
    store_dir: Path = typer.Argument(..., help="A store directory with a train split (from data synth or imported)."),
    out: Path = typer.Option(..., "--out", help="Store directory to create."),
    fraction: float = typer.Option(..., "--fraction", help="Share of the training scenarios to corrupt (0 < F <= 1)."),
    kind: str = typer.Option(..., "--kind", help="swap-future | noisy-future | reverse-turn | stale-map "
                             "(fields and rules: gradcurriculum/scenario/corrupt.py)."),
    seed: int = typer.Option(..., "--seed", help="Seed of the choice of scenarios, partners and noise."),
    sigma: float = typer.Option(None, "--sigma", help="noisy-future: noise std [m] (default 2)."),
    overwrite: bool = OVERWRITE,
) -> None:
    """Copy a store with round(F x n_train) training scenarios corrupted (known-answer validation).

    Validation and test rows are copied byte for byte. The manifest gets a bool column
    `corrupted`, schema.json a `corruption` block (kind, fraction, seed, sigma, counts).
    """
    from gradcurriculum.scenario.corrupt import CorruptError, corrupt_store
    from gradcurriculum.scenario.store import StoreError

    try:
        path, block = corrupt_store(store_dir, out, kind, fraction, seed, sigma, overwrite)
    except (CorruptError, StoreError, FileExistsError) as e:
        fail(str(e))
    typer.echo(f"corrupted {block['num_corrupted']} of {block['num_train']} training scenarios ({kind}; "
               f"{block['num_qualified']} qualify, {block['num_requested']} asked)")
    if block["shortfall"]:
        typer.secho(f"note: only {block['num_corrupted']} could be corrupted, fewer than the "
                    f"{block['num_requested']} asked (recorded as shortfall in schema.json)",
                    fg=typer.colors.YELLOW, err=True)
    _echo_counts(path)


def _echo_counts(path: Path) -> None:
    from gradcurriculum.scenario.store import ScenarioStore

    store = ScenarioStore(path)
    counts = store.manifest["split"].value_counts().sort_index().to_dict()
    typer.echo(f"wrote {len(store)} scenarios to {path} (" + ", ".join(f"{k}={v}" for k, v in counts.items()) + ")")


@app.command("import-npz")
def data_import_npz(
    src_dir: Path = typer.Argument(..., help="Directory of GameFormer-Planner .npz files."),
    out: Path = typer.Option(..., "--out", help="Store directory to create."),
    split_from_subdirs: bool = typer.Option(False, help="Subdirectories (train/, val/) name the split."),
    val_fraction: float = VAL_FRACTION,
    by: str = BY,
    split_seed: int = SPLIT_SEED,
    skip_invalid: bool = typer.Option(False, help="Skip bad files (each one is reported) instead of stopping."),
    workers: int = WORKERS,
    backend: str = BACKEND,
    address: str = ADDRESS,
    overwrite: bool = OVERWRITE,
    progress: bool = PROGRESS,
) -> None:
    """Import a GameFormer-Planner .npz cache (lossless; masks derived from the release's zeros)."""
    from gradcurriculum.scenario.sources.gameformer_npz import NpzError, import_npz_dir

    spec = _split_spec(val_fraction, by, split_seed, "subdirs" if split_from_subdirs else None,
                       "--split-from-subdirs")
    try:
        report = import_npz_dir(src_dir, out, split_from_subdirs=split_from_subdirs, skip_invalid=skip_invalid,
                                workers=workers, overwrite=overwrite, progress=progress, split_spec=spec,
                                backend=backend, address=address)
    except (NpzError, SplitError, FileNotFoundError, FileExistsError, ImportError) as e:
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
    out: Path = typer.Option(..., "--out", help="Image file (.png, .pdf, .svg, ...; the suffix picks the format)."),
) -> None:
    """Draw one scenario: lanes (coloured by light), crosswalks, route, ego and agents past/future.

    The image is drawn into a temporary file beside ``--out`` and renamed into place, so a
    failed draw leaves no half image and keeps the previous one.
    """
    from matplotlib.backend_bases import FigureCanvasBase

    from gradcurriculum.io import atomic_path
    from gradcurriculum.scenario.plot import save_scenario_figure
    from gradcurriculum.scenario.store import ScenarioStore, StoreError

    formats = FigureCanvasBase.get_supported_filetypes()
    if out.suffix.lstrip(".").lower() not in formats:
        fail(f"{out}: unknown image suffix {out.suffix!r}; expected one of {', '.join(sorted(formats))}")
    try:
        store = ScenarioStore(store_dir)
        row = 0 if scenario_id is None else int(store.row_of([scenario_id])[0])
    except (StoreError, KeyError) as e:
        fail(str(e.args[0]) if isinstance(e, KeyError) else str(e))
    if len(store) == 0:
        fail(f"{store.root}: the store holds no scenario to draw")
    meta = store.manifest.iloc[row]
    with atomic_path(out) as tmp:
        title = f"{meta['scenario_id']} ({meta['scenario_type']}, {meta['split']})"
        save_scenario_figure(store.sample(row), tmp, title)
    typer.echo(f"wrote {out}")


@app.command("import-scenarionet")
def data_import_scenarionet(
    src_dir: Path = typer.Argument(..., help="ScenarioNet database folder (scenario pickles)."),
    out: Path = typer.Option(..., "--out", help="Store directory to create."),
    stride: float = typer.Option(None, help="Seconds between window starts (default: one window per scenario)."),
    split: str = SOURCE_SPLIT,
    val_fraction: float = VAL_FRACTION,
    by: str = BY,
    split_seed: int = SPLIT_SEED,
    skip_invalid: bool = typer.Option(False, help="Skip bad files (each one is reported) instead of stopping."),
    workers: int = WORKERS,
    backend: str = BACKEND,
    address: str = ADDRESS,
    overwrite: bool = OVERWRITE,
    progress: bool = PROGRESS,
) -> None:
    """Import ScenarioNet / MetaDrive scenarios (restricted unpickler; 2 s + 8 s windows at 10 Hz)."""
    from gradcurriculum.scenario.sources.scenarionet import ScenarioNetError, import_scenarionet_dir

    spec = _split_spec(val_fraction, by, split_seed, split)
    try:
        report = import_scenarionet_dir(
            src_dir, out, stride_s=stride, split=split or "train", skip_invalid=skip_invalid, workers=workers,
            overwrite=overwrite, progress=progress, split_spec=spec, backend=backend, address=address,
        )
    except (ScenarioNetError, SplitError, FileNotFoundError, FileExistsError, ImportError) as e:
        fail(str(e))
    _report_source_import(report, out)


@app.command("import-av2")
def data_import_av2(
    src_dir: Path = typer.Argument(..., help="Root holding Argoverse 2 motion-forecasting scenario directories."),
    out: Path = typer.Option(..., "--out", help="Store directory to create."),
    split: str = SOURCE_SPLIT,
    val_fraction: float = VAL_FRACTION,
    by: str = BY,
    split_seed: int = SPLIT_SEED,
    skip_invalid: bool = typer.Option(False, help="Skip bad scenarios (each one is reported) instead of stopping."),
    workers: int = WORKERS,
    backend: str = BACKEND,
    address: str = ADDRESS,
    overwrite: bool = OVERWRITE,
    progress: bool = PROGRESS,
) -> None:
    """Import Argoverse 2 motion-forecasting scenarios (present at step 29: 2 s history + 8 s future)."""
    from gradcurriculum.scenario.sources.argoverse2 import Av2Error, import_av2_dir

    spec = _split_spec(val_fraction, by, split_seed, split)
    try:
        report = import_av2_dir(src_dir, out, split=split or "train", skip_invalid=skip_invalid, workers=workers,
                                overwrite=overwrite, progress=progress, split_spec=spec, backend=backend,
                                address=address)
    except (Av2Error, SplitError, FileNotFoundError, FileExistsError, ImportError) as e:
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
    per_type: int = typer.Option(None, "--per-type", min=1, help="At most N per type (equispaced unless --shuffle)."),
    limit: int = typer.Option(None, "--limit", min=1, help="At most N scenarios in total ('unknown' dropped first)."),
    min_spacing: float = typer.Option(None, "--min-spacing", min=0.0,
                                     help="[s] Min. time between anchors (type, log)."),
    shuffle: bool = typer.Option(False, "--shuffle", help="Sample randomly (seeded) instead of equispaced."),
    seed: int = typer.Option(0, "--seed", help="Seed for --shuffle."),
    workers: int = typer.Option(2, "--workers", min=1, help="Worker processes (logs are converted in parallel)."),
    skip_invalid: bool = typer.Option(False, "--skip-invalid", help="Skip bad logs/maps/scenarios (each reported)."),
    npz_out: Path = typer.Option(None, "--npz-out", help="Also write GameFormer-Planner .npz files here."),
    map_version: str = typer.Option("nuplan-maps-v1.0", "--map-version", help="Maps metadata (<root>/<name>.json)."),
    split: str = SOURCE_SPLIT,
    val_fraction: float = VAL_FRACTION,
    by: str = typer.Option(
        "group", "--by", callback=_by_choice, help="What --val-fraction groups by: group (= log), map, none."
    ),
    split_seed: int = SPLIT_SEED,
    keep_invalid_goals: bool = typer.Option(False, "--keep-invalid-goals", help="Keep scenes without a goal pose."),
    backend: str = BACKEND,
    address: str = ADDRESS,
    overwrite: bool = OVERWRITE,
    progress: bool = PROGRESS,
) -> None:
    """Convert nuPlan logs (.db) + maps (.gpkg) into a store, GameFormer features (devkit scenario selection)."""
    from gradcurriculum.scenario.sources.nuplan import import_nuplan

    spec = _split_spec(val_fraction, by, split_seed, split)
    try:
        report = import_nuplan(
            db, maps, out, types=types, per_type=per_type, limit=limit, min_spacing_s=min_spacing, shuffle=shuffle,
            seed=seed, remove_invalid_goals=not keep_invalid_goals, workers=workers, skip_invalid=skip_invalid,
            npz_out=npz_out, overwrite=overwrite, map_version=map_version, split=split or "train", backend=backend,
            address=address, progress=progress, split_spec=spec,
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
