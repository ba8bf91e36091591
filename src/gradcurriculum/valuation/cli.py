"""``gradcurriculum score ...``: each verb parses its options and calls one library function.

Out-of-range numbers (batch sizes, counts, limits, threads) and unknown splits are refused by the
option parser itself (usage error, exit code 2); library errors become one ``error: ...`` line
(``gradcurriculum.cli._common.fail``), exit code 2, and so does ``--device cuda`` without CUDA.
Every long verb (tracin, meta, loss, influence) takes ``--progress/--no-progress``; the verbs that
run the planner (tracin, loss, influence) take ``--device`` and ``--precision``.

``tracin`` and ``loss`` run sharded (``valuation.sharded``) with ``--shards N``, or with
``--backend ray`` / ``--workers W > 1`` (then N = W): one task per shard, shard files under
``<out>.shards/``, a re-run resumes; a shard that keeps failing exits 1 after naming it.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from gradcurriculum.devices import DEVICE_HELP

app = typer.Typer(help="Value training scenarios: TracIn, metadata, loss, hybrid, influence; merge; correlate.",
                  no_args_is_help=True, pretty_exceptions_enable=False)

DATA = typer.Option(..., "--data", help="Scenario store directory.")
OUT = typer.Option(..., "--out", help="Score file to write (.parquet; a .csv copy with --csv).")
CONSTANT = typer.Option("error", "--constant", help="Constant scores: 'error' (default) or 'uniform' (score_norm 0.5).")
PROGRESS = typer.Option(True, "--progress/--no-progress", help="Progress bars (on stderr).")
BATCH_HELP = "Scenarios per pass."
LIMIT = typer.Option(None, min=1, help="Score only the first N training scenarios.")
CSV = typer.Option(False, "--csv", help="Also write a CSV next to the parquet file.")
DEVICE = typer.Option("auto", "--device", help=f"Where the planner runs: {DEVICE_HELP} Checkpoints load to the "
                      "CPU, then move.")
PRECISION = typer.Option("fp32", "--precision", help="fp32 | bf16 | fp16: autocast of the planner's forward pass and "
                         "loss (jvp and loop engines; the agreement with fp32 is measured in "
                         "benchmarks/bench_tracin_backends.py).")
SHARDS = typer.Option(None, "--shards", min=1, help="Split the rows into N contiguous shards, one task each, written "
                      "to <out>.shards/ and merged into --out; a re-run computes only the missing shards "
                      "(default with --backend ray or --workers > 1: N = workers).")
BACKEND = typer.Option("local", "--backend", help="Sharded runs: local (process pool) | ray (one Ray task per shard, "
                       "a GPU each when the cluster has GPUs).")
ADDRESS = typer.Option(None, "--address", help="Ray cluster address (auto, ray://head:10001); default: a local Ray.")
WORKERS = typer.Option(1, "--workers", min=1, help="Shards computed at once (processes or Ray tasks).")
RETRIES = typer.Option(1, "--retries", min=0, help="Re-runs of a shard that raised, before the command fails.")
TASK_THREADS = typer.Option(1, "--threads-per-task", min=1, help="Torch threads (and Ray CPUs) per shard task; the "
                            "same value gives the same bits on either backend.")


def _fail(message: str) -> None:
    from gradcurriculum.cli._common import fail  # lazily: gradcurriculum.cli imports this module

    fail(message)


def _known_split(value: str) -> str:
    from gradcurriculum.scenario.contract import SPLITS

    if value not in SPLITS:
        raise typer.BadParameter(f"{value!r} is not one of {', '.join(SPLITS)}")
    return value


def _positive(value: float) -> float:
    if not value > 0:
        raise typer.BadParameter(f"{value!r} is not > 0")
    return value


def _errors():
    from gradcurriculum.scenario.store import StoreError
    from gradcurriculum.training.checkpoint import CheckpointError
    from gradcurriculum.valuation.checkpoints import SchemaMismatchError
    from gradcurriculum.valuation.scores import ScoreError

    return ScoreError, StoreError, CheckpointError, SchemaMismatchError, KeyError, ValueError, FileNotFoundError


def _write(table, out: Path, csv: bool, written: bool = False) -> None:
    from gradcurriculum.valuation.scores import export_csv, write_scores

    if not written:
        write_scores(table, out)
    if csv:
        export_csv(table, out.with_suffix(".csv"))
    t = table.meta.get("wall_time_s")
    typer.echo(f"wrote {len(table)} {table.method} scores to {out}" + (f" ({t:.1f} s)" if t is not None else ""))


def _run(fn, *args, **kwargs):
    from gradcurriculum.valuation.sharded import ShardFailed

    try:
        return fn(*args, **kwargs)
    except ShardFailed as e:  # the computation failed, not the input: exit 1, as a failed grid run
        typer.secho(f"error: {e}", fg=typer.colors.RED, err=True)
        raise typer.Exit(code=1) from None
    except _errors() as e:
        _fail(str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e))


def _check_device(device: str, precision: str) -> None:
    """``--device`` / ``--precision`` checked before anything loads (one line, exit 2)."""
    from gradcurriculum.cli._common import resolve_device_or_fail  # lazily, as _fail
    from gradcurriculum.devices import PRECISIONS

    resolve_device_or_fail(device)
    if precision not in PRECISIONS:
        _fail(f"--precision {precision!r}: expected one of {', '.join(PRECISIONS)}")


def _backend(backend: str) -> str:
    from gradcurriculum.parallel import BACKENDS

    if backend not in BACKENDS:
        _fail(f"--backend {backend!r}: expected one of {', '.join(BACKENDS)}")
    return backend


def _shard_count(shards: int | None, backend: str, workers: int, shard: str | None = None) -> int | None:
    """The number of shards of a sharded run, or None for an unsharded one."""
    _backend(backend)
    if shards is None and (backend == "ray" or workers > 1):
        shards = workers
    if shards is not None and shard:
        _fail(f"--shard {shard} scores one shard by hand; --shards {shards} (or --backend ray / --workers) runs them "
              "all: use one or the other")
    return shards


def _report_shards(run) -> None:
    n = len(run.computed) + len(run.reused)
    reused = f", {len(run.reused)} reused from {run.shard_dir}" if run.reused else ""
    typer.echo(f"computed {len(run.computed)} of {n} shard(s){reused}", err=True)


@app.command("tracin")
def tracin(
    data: Path = DATA,
    ckpt: list[Path] = typer.Option(..., "--ckpt", help="Checkpoint(s); several = TracInCP, weighted by stored lr."),
    out: Path = OUT,
    variant: str = typer.Option(
        "dot", help="dot (the paper: g_i . g_val) | cosine (g_i . g_val / (|g_i| |g_val|), higher = proponent) | "
                    "self (|g_i|^2, self-influence: higher = more suspicious; never looks at g_val)."),
    loss: str = typer.Option(
        "total", help="Objective differentiated for g_i and g_val: total (training loss) | planning "
                      "(plan trajectory + final, SmoothL1) | prediction (every level's NLL + CE) | planning-l2 "
                      "(scoring only: the plan's squared error, whose gradient grows with the error) | "
                      "ego-prediction (scoring only: the ego's own NLL slots; finds wrong ego futures best)."),
    engine: str = typer.Option(
        "auto", help="auto (jvp for dot, vmap for cosine/self) | jvp (batched forward-mode; dot only) | "
                     "vmap (per-example gradients) | loop (reference)."),
    params: str = typer.Option("all", help="all | head (planning head only: a cheap approximation)."),
    val_filter: str = typer.Option(
        None, "--val-filter", help="pandas query on the manifest, e.g. \"scenario_type == 'cut_in'\"."),
    limit: int = LIMIT,
    shard: str = typer.Option(None, help="i/n: score the i-th of n blocks (merge them with `score merge`)."),
    weighting: str = typer.Option("lr", help="Checkpoint weights: lr (stored learning rate, else 1) | uniform."),
    batch_size: int = typer.Option(16, min=1, help=BATCH_HELP),
    device: str = DEVICE,
    precision: str = PRECISION,
    shards: int = SHARDS,
    backend: str = BACKEND,
    address: str = ADDRESS,
    workers: int = WORKERS,
    retries: int = RETRIES,
    threads_per_task: int = TASK_THREADS,
    constant: str = CONSTANT,
    progress: bool = PROGRESS,
    csv: bool = CSV,
) -> None:
    """TracIn(CP) scores: +g_i . g_val (positive = proponent), its cosine, or self-influence |g_i|^2."""
    from gradcurriculum.valuation.sharded import score_tracin_sharded
    from gradcurriculum.valuation.tracin import parse_shard, score_tracin

    _check_device(device, precision)
    shard_t = _run(parse_shard, shard)
    n = _shard_count(shards, backend, workers, shard)
    options = dict(engine=engine, params=params, val_filter=val_filter, limit=limit, weighting=weighting,
                   batch_size=batch_size, constant=constant, progress=progress, variant=variant, loss=loss,
                   device=device, precision=precision)
    if n is None:
        table = _run(score_tracin, data, ckpt, shard=shard_t, **options)
    else:
        run = _run(score_tracin_sharded, data, ckpt, out, n, backend=backend, workers=workers, address=address,
                   retries=retries, threads=threads_per_task, **options)
        _report_shards(run)
        table = run.table
    if engine == "auto" and table.meta.get("engine", "jvp") != "jvp":
        typer.echo(f"variant {variant}: per-scenario gradient norms on the {table.meta['engine']} engine", err=True)
    _write(table, out, csv, written=n is not None)


@app.command("merge")
def merge(
    shards: list[Path] = typer.Argument(..., help="Shard score files of one job."),
    out: Path = OUT,
    constant: str = CONSTANT,
    csv: bool = CSV,
) -> None:
    """Merge the shard files of one sharded scoring job into one score file."""
    from gradcurriculum.valuation.scores import read_scores
    from gradcurriculum.valuation.tracin import merge_shards

    tables = [_run(read_scores, p) for p in shards]
    _write(_run(merge_shards, tables, constant), out, csv)


@app.command("meta")
def meta(
    data: Path = DATA,
    out: Path = OUT,
    composite: str = typer.Option("paper", help="paper (mean of normalised features) | release (fixed weights)."),
    split: str = typer.Option("train", "--split", callback=_known_split, help="Split to score: train | val | test."),
    threads: int = typer.Option(1, "--threads", min=1, help="Worker processes computing chunks of scenarios "
                                "concurrently."),
    constant: str = CONSTANT,
    progress: bool = PROGRESS,
    csv: bool = CSV,
) -> None:
    """Metadata interaction difficulty: six features, a composite and tiers."""
    from gradcurriculum.valuation.metadata import score_metadata

    _write(_run(score_metadata, data, composite=composite, split=split, constant=constant, threads=threads,
                progress=progress), out, csv)


@app.command("loss")
def loss(
    data: Path = DATA,
    ckpt: Path = typer.Option(..., "--ckpt", help="Checkpoint."),
    out: Path = OUT,
    batch_size: int = typer.Option(32, min=1, help=BATCH_HELP),
    device: str = DEVICE,
    precision: str = PRECISION,
    shards: int = SHARDS,
    backend: str = BACKEND,
    address: str = ADDRESS,
    workers: int = WORKERS,
    retries: int = RETRIES,
    threads_per_task: int = TASK_THREADS,
    constant: str = CONSTANT,
    progress: bool = PROGRESS,
    csv: bool = CSV,
) -> None:
    """Per-scenario training loss under a checkpoint (higher = harder)."""
    from gradcurriculum.valuation.loss import score_loss
    from gradcurriculum.valuation.sharded import score_loss_sharded

    _check_device(device, precision)
    n = _shard_count(shards, backend, workers)
    options = dict(batch_size=batch_size, constant=constant, progress=progress, device=device, precision=precision)
    if n is None:
        _write(_run(score_loss, data, ckpt, **options), out, csv)
        return
    run = _run(score_loss_sharded, data, ckpt, out, n, backend=backend, workers=workers, address=address,
               retries=retries, threads=threads_per_task, **options)
    _report_shards(run)
    _write(run.table, out, csv, written=True)


@app.command("hybrid")
def hybrid(
    files: list[Path] = typer.Argument(..., help="Two or more score files."),
    out: Path = OUT,
    invert: list[int] = typer.Option(None, help="Position (0-based) of an input to rank reversed; repeatable."),
    constant: str = CONSTANT,
    csv: bool = CSV,
) -> None:
    """Mean of the inputs' percentile ranks."""
    from gradcurriculum.valuation.hybrid import hybrid as make_hybrid
    from gradcurriculum.valuation.scores import read_scores

    invert = invert or []
    for i in invert:
        if not 0 <= i < len(files):
            _fail(f"--invert {i}: no input at that position; positions are 0 to {len(files) - 1} "
                  f"for the {len(files)} score files given")
    tables = [_run(read_scores, p) for p in files]
    flags = [i in invert for i in range(len(tables))]
    _write(_run(make_hybrid, tables, names=[p.stem for p in files], invert=flags, constant=constant), out, csv)


@app.command("influence")
def influence(
    data: Path = DATA,
    ckpt: Path = typer.Option(..., "--ckpt", help="Checkpoint."),
    out: Path = OUT,
    depth: int = typer.Option(1000, min=1, help="LiSSA recursion steps per repetition."),
    damping: float = typer.Option(0.1, min=0.0, help="LiSSA damping (>= 0)."),
    scale: float = typer.Option(50_000.0, callback=_positive, help="LiSSA scale (> largest Hessian eigenvalue)."),
    repetitions: int = typer.Option(3, min=1, help="Independent LiSSA repetitions (the diagnostic compares them)."),
    lissa_batch: int = typer.Option(8, min=1, help="Training scenarios per recursion step."),
    seed: int = typer.Option(0, help="Seed of the recursion's mini-batch draws."),
    hvp: str = typer.Option("fwd-rev", help="fwd-rev (jvp of grad) | rev-rev (grad of grad)."),
    engine: str = typer.Option("jvp", help="jvp | vmap | loop for g_i . H^-1 g_val."),
    params: str = typer.Option("all", help="all | head."),
    val_filter: str = typer.Option(None, "--val-filter", help="pandas query on the manifest."),
    limit: int = LIMIT,
    batch_size: int = typer.Option(16, min=1, help="Scenarios per scoring pass."),
    device: str = DEVICE,
    precision: str = typer.Option("fp32", "--precision", help="fp32 | bf16 | fp16 autocast (needs --hvp rev-rev)."),
    backend: str = typer.Option("local", "--backend", help="local (process pool) | ray: LiSSA's repetitions, one "
                                "task each, then the dot pass in --workers blocks (with --workers > 1 or ray); "
                                "the scores do not depend on it."),
    address: str = ADDRESS,
    workers: int = typer.Option(1, "--workers", min=1, help="Tasks at once: LiSSA repetitions, then dot-pass blocks."),
    threads: int = TASK_THREADS,
    constant: str = CONSTANT,
    progress: bool = PROGRESS,
    csv: bool = CSV,
) -> None:
    """Influence functions g_i . H^-1 g_val by LiSSA, with the repetition-agreement diagnostic."""
    from gradcurriculum.valuation.influence import LissaConfig, score_influence

    _check_device(device, precision)
    cfg = _run(LissaConfig, depth=depth, damping=damping, scale=scale, repetitions=repetitions,
               batch_size=lissa_batch, seed=seed, hvp=hvp)
    table = _run(score_influence, data, ckpt, cfg, engine=engine, params=params, val_filter=val_filter,
                 limit=limit, batch_size=batch_size, constant=constant, progress=progress, device=device,
                 precision=precision, backend=_backend(backend), workers=workers, address=address, threads=threads)
    d = table.meta["lissa_diagnostic"]
    cos = ", ".join(f"({k}) {v:+.3f}" for k, v in d["pairwise_cosine"].items()) or "n/a (one repetition)"
    typer.echo(f"LiSSA pairwise cosines: {cos}; mean holds {100 * d['energy_share']:.1f}% of the energy")
    if d["agree"] is False:
        typer.secho("warning: LiSSA repetitions disagree; these influence scores are not reproducible",
                    fg=typer.colors.YELLOW, err=True)
    _write(table, out, csv)


@app.command("correlate")
def correlate(
    files: list[Path] = typer.Argument(..., help="Two or more score files (TracIn, metadata, loss, hybrid, ...)."),
    out: Path = typer.Option(..., "--out", help="Directory for correlations.{csv,md} and figures."),
) -> None:
    """Spearman correlations with p-values, heatmap, TracIn-vs-metadata scatter by tier."""
    from gradcurriculum.valuation.analysis import correlate as run_correlate
    from gradcurriculum.valuation.scores import read_scores

    if len(files) < 2:
        _fail("correlate needs at least two score files")
    names = [p.stem for p in files]
    if len(set(names)) != len(names):
        names = [f"{p.parent.name}/{p.stem}" for p in files]
    tables = {n: _run(read_scores, p) for n, p in zip(names, files, strict=True)}
    res = _run(run_correlate, tables, out)
    typer.echo(res["pairs"].to_string(index=False))
    typer.echo(json.dumps(res["files"], indent=2))


@app.command("detect")
def detect(
    scores: list[Path] = typer.Argument(..., help="Score files of the store's training split."),
    data: Path = typer.Option(..., "--data", help="Scenario store with a bool 'corrupted' manifest column "
                              "(`gradcurriculum data corrupt`)."),
    out: Path = typer.Option(None, "--out", help="Directory for detection.{md,csv} and roc.{png,pdf}."),
) -> None:
    """ROC AUC and precision at k of finding the corrupted training scenarios, both directions; random reference."""
    from gradcurriculum.valuation.detect import score_detection

    res = _run(score_detection, data, scores, out)
    typer.echo(res["markdown"], nl=False)
    if res["files"]:
        typer.echo(json.dumps(res["files"], indent=2))
