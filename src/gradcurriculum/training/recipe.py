"""The training recipe: ``train(cfg, weighting) -> RunResult``, readable top to bottom.

    RUN_DIR/config.yaml              the resolved TrainConfig (a resume must match it)
    RUN_DIR/metrics.jsonl            one JSON line per epoch (see EpochRecorder)
    RUN_DIR/checkpoints/epoch=EE.ckpt  every epoch, all kept, each with its learning rate;
                                     the newest with the full training state, older ones weights only
    RUN_DIR/best.ckpt                lowest validation loss (weights only)
    RUN_DIR/tensorboard/             TensorBoard event files
    RUN_DIR/DONE                     written last (JSON summary); a run with DONE is never recomputed

A run directory without DONE resumes from its newest epoch checkpoint: the torch RNG is
reseeded per (seed, epoch, rank) and the data order is a function of (seed, epoch), so a
killed-and-resumed run ends with the same metrics as an uninterrupted one (CPU,
``deterministic=True``). Under DDP (``devices=2 strategy=ddp``) every process runs this
same function; only global rank 0 touches the run directory.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import lightning as L
import torch
from lightning.pytorch.loggers import TensorBoardLogger

from gradcurriculum.config import (
    RUNTIME_ONLY_FIELDS,
    ConfigError,
    TrainConfig,
    config_from_yaml,
    config_to_dict,
    config_to_yaml,
    planner_config,
    validate_config,
)
from gradcurriculum.io import write_json_atomic, write_text_atomic
from gradcurriculum.planner.baselines import choose_prediction_anchor
from gradcurriculum.planner.config import PlannerConfig
from gradcurriculum.scenario.store import ScenarioDataset, ScenarioStore
from gradcurriculum.training.checkpoint import (
    META_KEY,
    CheckpointError,
    check_preset_matches,
    is_resumable,
    list_epoch_checkpoints,
    read_checkpoint,
)
from gradcurriculum.training.data import EpochWeights
from gradcurriculum.training.evaluate import check_store_for_planner
from gradcurriculum.training.module import EpochRecorder, PlannerModule
from gradcurriculum.training.weighting import UniformWeighting, Weighting

log = logging.getLogger(__name__)
# Lightning's start-up banners (GPU/TPU available, tips, "100% of the batches") say nothing about
# this setup; warnings and errors still show.
logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)


class RunDirError(RuntimeError):
    """The run directory cannot be used (unwritable, another run's, not a run directory)."""


@dataclass
class RunResult:
    run_dir: Path
    best_epoch: int
    best_val_loss: float | None
    final: dict  # the last metrics.jsonl row
    history: list[dict] = field(default_factory=list)  # every metrics.jsonl row
    skipped: bool = False  # True: the run was DONE already, nothing was computed
    resumed_from: int | None = None  # epoch of the checkpoint this call resumed from

    @property
    def best_checkpoint(self) -> Path:
        return self.run_dir / "best.ckpt"


def train(cfg: TrainConfig, weighting: Weighting | None = None) -> RunResult:
    """Train (or resume, or skip if DONE) the run ``cfg.out`` and return its summary."""
    validate_config(cfg)
    weighting = weighting if weighting is not None else UniformWeighting(cfg.weighting)
    if weighting.mechanism != cfg.weighting:
        raise ConfigError(
            f"key 'weighting': the config says {cfg.weighting!r} but the {type(weighting).__name__} passed "
            f"uses mechanism {weighting.mechanism!r}; the two are never mixed"
        )
    _check_hardware(cfg)
    run_dir = Path(cfg.out)
    rank0 = _is_global_rank_zero_env()

    # 1. A finished run is reported, not recomputed.
    if (run_dir / "DONE").is_file():
        if (run_dir / "config.yaml").is_file():
            _check_same_config(run_dir, cfg)  # a DONE run of another config is not "this" run
        return _result_from_dir(run_dir, skipped=True)

    # 2. Data and network: the store must fit the planner preset.
    store = ScenarioStore(cfg.data)
    planner = store_planner_config(cfg, store)
    check_store_for_planner(store, planner)
    ScenarioDataset(store, cfg.train_split), ScenarioDataset(store, cfg.val_split)  # non-empty splits

    # 3. Run directory: fresh, or the same run resumed from its newest good checkpoint.
    resume = _prepare_run_dir(run_dir, cfg, store.content_hash, planner, write=rank0)

    # 4. Seed pairing: the same seed gives the same initial weights whatever the weighting.
    module = build_module(cfg, store, weighting, planner)

    # 5. Lightning does the loop, accumulation, AMP, clipping, DDP and logging.
    recorder = EpochRecorder(run_dir)
    trainer = L.Trainer(
        default_root_dir=run_dir,
        max_epochs=cfg.epochs,
        accelerator=cfg.accelerator,
        devices=_devices(cfg.devices),
        strategy=cfg.strategy,
        num_nodes=cfg.num_nodes,
        precision=cfg.precision,
        accumulate_grad_batches=cfg.accumulate,
        gradient_clip_val=cfg.grad_clip or None,
        gradient_clip_algorithm="norm",
        deterministic=cfg.deterministic,
        logger=TensorBoardLogger(str(run_dir), name="tensorboard", version=""),
        callbacks=[recorder, *_weight_averaging(cfg)],
        enable_checkpointing=False,  # EpochRecorder writes every epoch and best.ckpt itself
        enable_progress_bar=cfg.progress_bar,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        use_distributed_sampler=False,  # EpochSampler splits the seeded order across ranks itself
        limit_train_batches=_limit(cfg.limit_train_batches),
        limit_val_batches=_limit(cfg.limit_val_batches),
        log_every_n_steps=cfg.log_every_n_steps,
    )
    was_deterministic = torch.are_deterministic_algorithms_enabled()
    try:
        with warnings.catch_warnings():
            for pattern in _QUIET:
                warnings.filterwarnings("ignore", pattern)
            trainer.fit(module, ckpt_path=str(resume[1]) if resume else None, weights_only=True)
    finally:
        torch.use_deterministic_algorithms(was_deterministic)

    # 6. DONE marks the run finished; later calls only report it.
    if trainer.is_global_zero:
        result = _result_from_dir(run_dir, resumed_from=resume[0] if resume else None)
        write_json_atomic(run_dir / "DONE", {
            "best_epoch": result.best_epoch, "best_val_loss": result.best_val_loss, "final": result.final,
            "weighting": repr(weighting), "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        })
        return result
    return RunResult(run_dir, module.best_epoch, module.best_val_loss, recorder.rows[-1] if recorder.rows else {},
                     recorder.rows, resumed_from=resume[0] if resume else None)


def _weight_averaging(cfg: TrainConfig) -> list[L.Callback]:
    """Lightning's EMA of the weights when ``ema_decay`` > 0: validation, every epoch checkpoint and
    best.ckpt hold the average (the live weights travel in the checkpoint for a resume)."""
    if cfg.ema_decay == 0:
        return []
    from lightning.pytorch.callbacks import WeightAveraging
    from torch.optim.swa_utils import get_ema_multi_avg_fn

    return [WeightAveraging(multi_avg_fn=get_ema_multi_avg_fn(cfg.ema_decay))]


def build_module(cfg: TrainConfig, store: ScenarioStore, weighting: Weighting,
                 planner: PlannerConfig | None = None) -> PlannerModule:
    """The LightningModule with the planner initialised from ``cfg.seed`` alone (seed pairing)."""
    planner = planner or store_planner_config(cfg, store)
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    epoch_weights = EpochWeights(weighting, store, store.rows(cfg.train_split))
    return PlannerModule(cfg, planner, store, epoch_weights, store.content_hash)


def store_planner_config(cfg: TrainConfig, store: ScenarioStore) -> PlannerConfig:
    """``planner_config(cfg)`` with its store-dependent choices made on the training split:
    ``prediction_anchor=auto`` becomes the extrapolation that fits the split's neighbours best
    (``planner.baselines.choose_prediction_anchor``). A function of the store's content, so a resumed
    run makes the same choice, and the checkpoint's ``planner_config`` records it."""
    planner = planner_config(cfg)
    if planner.prediction_anchor != "auto":
        return planner
    choice, ades = choose_prediction_anchor(store, cfg.train_split)
    log.info("prediction_anchor=auto: %s (neighbour ADE on %s: %s)", choice, cfg.train_split,
             ", ".join(f"{k} {v:.3f} m" for k, v in ades.items()))
    return dataclasses.replace(planner, prediction_anchor=choice)


# --- helpers (in the order train() uses them)

# Lightning warnings that say nothing about this setup (small test stores, our own sampler).
_QUIET = (
    r".*number of training batches .* is smaller than the logging interval.*",
    r".*isinstance\(treespec, LeafSpec\)` is deprecated.*",
    r".*does not have many workers which may be a bottleneck.*",
)

def _check_hardware(cfg: TrainConfig) -> None:
    if cfg.precision == "16-mixed" and (cfg.accelerator == "cpu" or not torch.cuda.is_available()):
        raise ConfigError("key 'precision': 16-mixed needs a CUDA GPU; on CPU use 32-true or bf16-mixed")


def _is_global_rank_zero_env() -> bool:
    """Before Lightning starts: rank 0 unless a launcher (Lightning DDP, torchrun) set another rank."""
    rank = os.environ.get("RANK") or os.environ.get("GLOBAL_RANK")
    if rank is not None:
        return int(rank) == 0
    return int(os.environ.get("LOCAL_RANK", 0)) == 0 and int(os.environ.get("NODE_RANK", 0)) == 0


def _devices(devices: str):
    d = devices.strip()
    return int(d) if d.lstrip("-").isdigit() else d


def _limit(x: float):
    """Lightning reads an int as a number of batches and a float as a fraction."""
    return int(x) if x > 1 or (x == int(x) and x != 1.0) else float(x)


def _semantic(cfg_dict: dict) -> dict:
    return {k: v for k, v in cfg_dict.items() if k not in RUNTIME_ONLY_FIELDS}


def _prepare_run_dir(run_dir: Path, cfg: TrainConfig, data_hash: str, planner_config,
                     write: bool) -> tuple[int, Path] | None:
    """Create or validate the run directory; return (epoch, checkpoint) to resume from, or None.

    Refuses (``RunDirError``) a directory that is not writable, that holds another
    configuration or other data, or that has files but no run in it; nothing in it is
    overwritten before those checks pass.
    """
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        probe = run_dir / f".write-probe-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise RunDirError(f"cannot write the run directory {run_dir}: {e.strerror or e}") from None

    config_path = run_dir / "config.yaml"
    if config_path.is_file():
        _check_same_config(run_dir, cfg)
    elif any(p for p in run_dir.iterdir() if not p.name.startswith(".")):
        raise RunDirError(f"{run_dir} is not empty and is not a gradcurriculum run directory; use another --out")

    resume = None
    for epoch, path in reversed(list_epoch_checkpoints(run_dir / "checkpoints")):
        try:
            ckpt = read_checkpoint(path)
        except CheckpointError as e:  # writes are atomic, so only outside damage gets here
            log.warning("skipping unusable checkpoint: %s", e)
            continue
        if not is_resumable(ckpt):  # only outside damage to the newest leaves a slimmed one newest
            log.warning("%s holds weights only (older epochs are slimmed); the run starts over", path)
            break
        meta = ckpt[META_KEY]
        check_preset_matches(meta, cfg.preset, planner_config, str(path))
        if meta.get("data_hash") != data_hash:
            raise RunDirError(
                f"{path}: trained on other data (content hash differs from {cfg.data}); use another --out"
            )
        resume = (epoch, path)
        break

    if write:
        write_text_atomic(config_path, f"# gradcurriculum train config\n{config_to_yaml(cfg)}")
        _truncate_metrics(run_dir / "metrics.jsonl", resume[0] if resume else 0)
        for stale in (run_dir / "checkpoints").glob(".*.tmp") if (run_dir / "checkpoints").is_dir() else []:
            stale.unlink(missing_ok=True)
    return resume


def _check_same_config(run_dir: Path, cfg: TrainConfig) -> None:
    """``RunDirError`` naming every key where ``cfg`` differs from the run's config.yaml."""
    config_path = run_dir / "config.yaml"
    try:
        old = config_from_yaml(config_path.read_text(), str(config_path))
    except ConfigError as e:
        raise RunDirError(f"{run_dir} holds an unreadable run config ({e}); use another --out") from None
    old_d, new_d = _semantic(config_to_dict(old)), _semantic(config_to_dict(cfg))
    diff = sorted(k for k in new_d if old_d.get(k) != new_d[k])
    if diff:
        changes = ", ".join(f"{k}: {old_d.get(k)!r} -> {new_d[k]!r}" for k in diff)
        raise RunDirError(f"{run_dir} holds a run with another configuration ({changes}); use another --out")


def _truncate_metrics(path: Path, last_epoch: int) -> None:
    """Keep only the lines of epochs <= last_epoch (a resume recomputes the later ones)."""
    if not path.is_file():
        return
    kept = [r for r in _read_metrics(path) if r.get("epoch", 0) <= last_epoch]
    canonical = "".join(json.dumps(r) + "\n" for r in kept)
    if path.read_text() != canonical:  # later epochs, or a line cut by a kill mid-write
        write_text_atomic(path, canonical)


def _read_metrics(path: Path) -> list[dict]:
    rows = []
    if path.is_file():
        for line in path.read_text().splitlines():
            line = line.strip()
            if not line:
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:  # a line cut by a kill mid-write
                continue
    by_epoch = {r["epoch"]: r for r in rows if "epoch" in r}
    return [by_epoch[e] for e in sorted(by_epoch)]


def _result_from_dir(run_dir: Path, skipped: bool = False, resumed_from: int | None = None) -> RunResult:
    history = _read_metrics(run_dir / "metrics.jsonl")
    final = history[-1] if history else {}
    scored = [r for r in history if r.get("val_loss") is not None]
    best = min(scored, key=lambda r: r["val_loss"]) if scored else None
    return RunResult(run_dir, best["epoch"] if best else 0, best["val_loss"] if best else None, final, history,
                     skipped=skipped, resumed_from=resumed_from)
