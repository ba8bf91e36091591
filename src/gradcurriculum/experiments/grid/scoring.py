"""The scores the grid's curricula read: the reference checkpoint (the uniform run of the first seed, or
one given), then each score file under ``<out>/scores/``, computed once and reused when valid."""

from __future__ import annotations

from pathlib import Path

from gradcurriculum.experiments.grid.config import GridConfig, GridError, GridRunError
from gradcurriculum.experiments.grid.runs import RunOutcome, _spec, execute_run, read_score_norm, run_dir_of
from gradcurriculum.experiments.methods import get_method


def needed_scores(methods: list[str]) -> set[str]:
    need = {get_method(m).score for m in methods} - {None}
    if need & set(HYBRIDS):
        need |= {"tracin", "metadata"}
    return need


# The grid's hybrid scores: name -> whether TracIn is inverted (metadata never is). hybrid ranks
# proponents high (the Proposition 1 reading), hybrid_opp opponents (Eq. 1 + Algorithm 1 read literally).
HYBRIDS = {"hybrid": False, "hybrid_opp": True}


def scores_to_compute(methods: list[str]) -> set[str]:
    """What the methods need, plus the reference model's loss whenever TracIn is computed anyway
    (one cheap forward pass; the paper correlates TracIn with it)."""
    need = needed_scores(methods)
    return need | {"loss"} if "tracin" in need else need


def needs_reference_run(cfg: GridConfig, need: set[str]) -> bool:
    """Whether the grid trains its own reference model (scores other than metadata, no checkpoint given)."""
    return bool(need - {"metadata"}) and not cfg.reference_ckpt


def reference_checkpoint(cfg: GridConfig, need: set[str]) -> tuple[Path | None, list[RunOutcome]]:
    """The checkpoint scores come from: given, or the uniform run of the first seed (trained first)."""
    if not need - {"metadata"}:
        return None, []
    if cfg.reference_ckpt:
        return Path(cfg.reference_ckpt), []
    ref_dir = run_dir_of(cfg.out, "uniform", cfg.seeds[0]) if "uniform" in cfg.methods else \
        Path(cfg.out) / "reference" / f"seed={cfg.seeds[0]}"
    outcome = execute_run(_spec(cfg, "uniform", cfg.seeds[0], {}, ref_dir))
    if outcome.status == "failed":
        raise GridRunError(f"the reference run {ref_dir} failed ({outcome.error}); no scores, no curricula; "
                           f"details in {ref_dir / 'FAILED'}")
    return ref_dir / "best.ckpt", [outcome]


def tracin_checkpoint_files(cfg: GridConfig, ckpt: Path) -> list[Path]:
    """The reference run's checkpoints TracIn reads (``tracin_checkpoints``): final = its last epoch
    checkpoint, best = ``ckpt`` (best.ckpt, or ``reference_ckpt`` as given), all = every epoch checkpoint.

    final and all look in ``checkpoints/`` beside ``ckpt``; a ``GridError`` when there is none."""
    from gradcurriculum.training import list_epoch_checkpoints

    if cfg.tracin_checkpoints == "best":
        return [ckpt]
    folder = ckpt.parent / "checkpoints"
    epochs = [p for _, p in list_epoch_checkpoints(folder)]
    if not epochs:
        raise GridError(f"key 'tracin_checkpoints': {cfg.tracin_checkpoints!r} needs the reference run's epoch "
                        f"checkpoints (epoch=EE.ckpt) in {folder}, and there are none; "
                        "tracin_checkpoints=best scores the given checkpoint itself")
    return {"final": epochs[-1:], "first": epochs[:1]}.get(cfg.tracin_checkpoints, epochs)


def compute_scores(cfg: GridConfig, need: set[str], ckpt: Path | None) -> dict[str, str]:
    """Score files under ``<out>/scores/``, each computed once (an existing file is checked and reused)."""
    from gradcurriculum.scenario.store import ScenarioStore
    from gradcurriculum.valuation.hybrid import hybrid
    from gradcurriculum.valuation.loss import score_loss
    from gradcurriculum.valuation.metadata import score_metadata
    from gradcurriculum.valuation.scores import load_scores, write_scores
    from gradcurriculum.valuation.sharded import score_loss_sharded, score_tracin_sharded
    from gradcurriculum.valuation.tracin import score_tracin

    store = ScenarioStore(cfg.data)
    score_dir = Path(cfg.out) / "scores"
    files = {name: score_dir / f"{name}.parquet" for name in sorted(need)}

    def reuse(name) -> bool:
        if not files[name].exists():
            return False
        read_score_norm(files[name], store)  # raises if unusable or not covering this store's training split
        return True

    if "metadata" in need and not reuse("metadata"):
        write_scores(score_metadata(store, progress=cfg.progress), files["metadata"])
    ckpts = tracin_checkpoint_files(cfg, ckpt) if need - {"metadata"} else []
    if "tracin" in need and not reuse("tracin"):
        # final / best: one checkpoint, eta = 1 (final is the paper's setting); all: TracInCP, eta_t = lr_t
        options = dict(engine=cfg.tracin_engine, params=cfg.tracin_params, progress=cfg.progress,
                       weighting="lr" if cfg.tracin_checkpoints == "all" else "uniform",
                       variant=cfg.tracin_variant, loss=cfg.tracin_loss)
        if cfg.score_shards:
            table = score_tracin_sharded(store, ckpts, files["tracin"], _shards(cfg, store, 16), **_fan_out(cfg),
                                         batch_size=16, **options).table
        else:
            table = score_tracin(store, ckpts, **options)
        table.meta["tracin_checkpoints"] = cfg.tracin_checkpoints
        write_scores(table, files["tracin"])
    if "loss" in need and not reuse("loss"):
        loss_ckpt = ckpt if cfg.tracin_checkpoints == "all" else ckpts[0]
        if cfg.score_shards:
            table = score_loss_sharded(store, loss_ckpt, files["loss"], _shards(cfg, store, 32), **_fan_out(cfg),
                                       batch_size=32, progress=cfg.progress).table
        else:
            table = score_loss(store, loss_ckpt, progress=cfg.progress)
        table.meta["tracin_checkpoints"] = cfg.tracin_checkpoints
        write_scores(table, files["loss"])
    for name, invert_tracin in HYBRIDS.items():
        if name in need and not reuse(name):
            tables = [load_scores(files["tracin"], store), load_scores(files["metadata"], store)]
            table = hybrid(tables, names=["tracin", "metadata"], invert=[invert_tracin, False])
            if invert_tracin:
                table.meta["direction"] = ("higher = higher mean percentile rank of the inverted TracIn "
                                           "(opponents high) and metadata (harder high)")
            table.meta["tracin_checkpoints"] = cfg.tracin_checkpoints
            write_scores(table, files[name])
    return {k: str(v) for k, v in files.items()}



def _fan_out(cfg: GridConfig) -> dict:
    """How ``score_shards`` shards run: on the grid's backend, ``threads_per_run`` torch threads each
    (the sharded scores equal the one-pass ones; ``valuation.sharded``)."""
    from gradcurriculum.experiments.grid.launch import parallelism

    workers = cfg.score_shards if cfg.backend == "ray" else min(parallelism(cfg), cfg.score_shards)
    return {"backend": cfg.backend, "address": cfg.address, "workers": workers, "threads": cfg.threads_per_run}


def _shards(cfg: GridConfig, store, batch_size: int) -> int:
    """``score_shards``, at most one shard per batch of the training split (shards are cut at batches)."""
    batches = -(-len(store.rows("train")) // batch_size)  # ceil
    return max(1, min(cfg.score_shards, batches))
