"""Typed run configurations (OmegaConf structured dataclasses) and their presets.

A training configuration is built in three layers, each overriding the one before:

    TrainConfig defaults  <-  a schedule preset (``paper`` | ``release``) or a YAML file
                          <-  ``key=value`` overrides from the command line

OmegaConf checks every override against the dataclass: an unknown key or a value of the
wrong type is a ``ConfigError`` that names the key, never a silently ignored string.

    >>> cfg = load_config("paper", ["data=data/synth", "preset=cpu", "seed=42", "epochs=3"])
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

MECHANISMS = ("loss", "sampling")
LR_SCHEDULES = ("step", "multistep", "constant", "cosine")
PRECISIONS = ("32-true", "bf16-mixed", "16-mixed")


class ConfigError(ValueError):
    """A configuration key, value or file that cannot be used; the message names the key."""


@dataclass
class TrainConfig:
    # --- what to train on, which network, where to write
    data: str = MISSING  # scenario store directory (train and val splits)
    preset: str = "cpu"  # planner preset (gradcurriculum.planner.config.PRESETS)
    planner_overrides: dict[str, Any] = field(default_factory=dict)  # e.g. planner_overrides.dropout=0.0
    seed: int = 3407  # pairs runs: the same seed = the same initial weights and data order
    out: str = MISSING  # run directory (config.yaml, metrics.jsonl, checkpoints/, best.ckpt, DONE)
    train_split: str = "train"
    val_split: str = "val"
    # --- optimisation (the schedule preset sets these)
    schedule: str = "paper"  # name of the preset these values came from (informational)
    epochs: int = 20
    batch_size: int = 8  # physical batch per device
    accumulate: int = 4  # gradient accumulation: effective batch = batch_size x accumulate x devices
    lr: float = 1e-4  # AdamW learning rate at epoch 1
    weight_decay: float = 1e-4  # AdamW (decoupled) weight decay
    lr_schedule: str = "step"  # step: x lr_gamma every lr_step_epochs | multistep: x lr_gamma at lr_milestones
    #   | cosine: per optimizer step, linear warm-up then cosine decay to min_lr_ratio x lr
    lr_step_epochs: int = 5
    lr_milestones: list[int] = field(default_factory=lambda: [10, 12, 14, 16, 18])  # epochs completed
    lr_gamma: float = 0.5
    warmup_steps: int = 0  # cosine: optimizer steps of linear warm-up from 0 to lr
    min_lr_ratio: float = 0.0  # cosine: the final lr as a fraction of lr
    plan_loss_weight: float = 1.0  # multiplies the planning terms of the training loss (paper: 1)
    fused_optimizer: bool = True  # AdamW's fused kernel (32-true only): the same update, its step 4-7x faster on a CPU
    grad_clip: float = 5.0  # gradient-norm clip (0 = off)
    ema_decay: float = 0.0  # 0 = off (paper); else validation, checkpoints and scoring use an exponential
    #   moving average of the weights, updated after every optimizer step with this decay (Lightning's
    #   WeightAveraging): a horizon of about 1 / (1 - decay) steps that smooths the last steps' noise
    # --- per-scenario weights
    weighting: str = "loss"  # loss: w_i multiplies scenario i's loss | sampling: draw scenarios ~ w
    # --- numerics and hardware
    precision: str = "32-true"  # 32-true | bf16-mixed (CPU or GPU) | 16-mixed (CUDA only)
    deterministic: bool = True  # torch deterministic algorithms (exact resume equivalence on CPU)
    max_nonfinite_steps: int = 10  # NaN/inf losses skipped before the run fails
    accelerator: str = "auto"  # auto | cpu | gpu
    devices: str = "1"  # Lightning devices: "1", "2", "auto", "0,1"
    strategy: str = "auto"  # auto | ddp | ddp_spawn
    num_nodes: int = 1
    num_workers: int = 0  # DataLoader worker processes (0 = load in the training process)
    # --- tests and quick looks
    limit_train_batches: float = 1.0  # a fraction (<= 1.0) or a number of batches (> 1)
    limit_val_batches: float = 1.0
    progress_bar: bool = True
    log_every_n_steps: int = 10


# Schedule presets: the values that differ from the dataclass defaults.
SCHEDULES: dict[str, dict] = {
    # method.md section 4: AdamW 1e-4 / 1e-4, x0.5 every 5 epochs, 20 epochs, 8 x 4 accumulation.
    "paper": dict(epochs=20, batch_size=8, accumulate=4, lr=1e-4, weight_decay=1e-4,
                  lr_schedule="step", lr_step_epochs=5, lr_gamma=0.5),
    # gameformer.md section 5: wd 0.01, x0.5 at epochs 10, 12, 14, 16, 18, batch 32.
    "release": dict(epochs=20, batch_size=32, accumulate=1, lr=1e-4, weight_decay=0.01,
                    lr_schedule="multistep", lr_milestones=[10, 12, 14, 16, 18], lr_gamma=0.5),
}

# Fields that do not change what a run computes, so a run may resume with other values.
RUNTIME_ONLY_FIELDS = ("num_workers", "progress_bar", "log_every_n_steps", "out", "data")


def _structured() -> DictConfig:
    return OmegaConf.structured(TrainConfig)


def _merge(base: DictConfig, other, where: str) -> DictConfig:
    try:
        return OmegaConf.merge(base, other)
    except OmegaConfBaseException as e:
        key = getattr(e, "full_key", None) or getattr(e, "key", None)
        raise ConfigError(f"{where}: {'key ' + repr(key) + ': ' if key else ''}{_first_line(e)}") from None


def _first_line(e: Exception) -> str:
    return str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__


def parse_overrides(overrides: list[str]) -> DictConfig:
    """``["epochs=3", "lr_milestones=[2,4]"]`` -> a DictConfig (values parsed as YAML scalars/lists)."""
    bad = [o for o in overrides if "=" not in o or not o.split("=", 1)[0].strip()]
    if bad:
        raise ConfigError(f"override {bad[0]!r} is not of the form key=value")
    try:
        return OmegaConf.from_dotlist(list(overrides))
    except OmegaConfBaseException as e:
        raise ConfigError(f"overrides {overrides}: {_first_line(e)}") from None


def load_config(source: str | Path | None = "paper", overrides: list[str] | None = None) -> TrainConfig:
    """A validated ``TrainConfig`` from a schedule preset name or a YAML file, plus overrides.

    Raises ``ConfigError`` naming the offending key for unknown keys, wrong types, bad
    choices and missing required values (``data``, ``out``).
    """
    cfg = _structured()
    if source is not None:
        src = str(source)
        if src in SCHEDULES:
            cfg = _merge(cfg, {**SCHEDULES[src], "schedule": src}, f"schedule {src!r}")
        elif src.endswith((".yaml", ".yml")) or Path(src).is_file():
            path = Path(src)
            if not path.is_file():
                raise ConfigError(f"config file {path} does not exist")
            try:
                loaded = OmegaConf.load(path)
            except Exception as e:  # YAML syntax errors come in several types
                raise ConfigError(f"{path}: not a valid YAML config ({_first_line(e)})") from None
            sched = loaded.get("schedule") if isinstance(loaded, DictConfig) else None
            if sched in SCHEDULES:  # a YAML file may start from a schedule preset
                cfg = _merge(cfg, {**SCHEDULES[sched], "schedule": sched}, f"schedule {sched!r}")
            cfg = _merge(cfg, loaded, str(path))
        else:
            raise ConfigError(f"unknown schedule {src!r} (known: {sorted(SCHEDULES)}) and no such YAML file")
    if overrides:
        cfg = _merge(cfg, parse_overrides(overrides), "override")
    missing = sorted(OmegaConf.missing_keys(cfg))
    if missing:
        raise ConfigError(f"missing required key(s) {missing}: pass e.g. {missing[0]}=...")
    train_cfg: TrainConfig = OmegaConf.to_object(cfg)  # type: ignore[assignment]
    validate_config(train_cfg)
    return train_cfg


def validate_config(cfg: TrainConfig) -> None:
    """Value checks that types alone cannot express; each error names its key."""
    from gradcurriculum.planner.config import PRESETS

    checks = [
        ("preset", cfg.preset in PRESETS, f"unknown planner preset {cfg.preset!r}; known: {sorted(PRESETS)}"),
        ("weighting", cfg.weighting in MECHANISMS, f"must be one of {MECHANISMS}, got {cfg.weighting!r}"),
        ("lr_schedule", cfg.lr_schedule in LR_SCHEDULES, f"must be one of {LR_SCHEDULES}, got {cfg.lr_schedule!r}"),
        ("precision", cfg.precision in PRECISIONS, f"must be one of {PRECISIONS}, got {cfg.precision!r}"),
        ("epochs", cfg.epochs >= 1, f"must be >= 1, got {cfg.epochs}"),
        ("batch_size", cfg.batch_size >= 1, f"must be >= 1, got {cfg.batch_size}"),
        ("accumulate", cfg.accumulate >= 1, f"must be >= 1, got {cfg.accumulate}"),
        ("lr", cfg.lr > 0, f"must be > 0, got {cfg.lr}"),
        ("weight_decay", cfg.weight_decay >= 0, f"must be >= 0, got {cfg.weight_decay}"),
        ("lr_step_epochs", cfg.lr_step_epochs >= 1, f"must be >= 1, got {cfg.lr_step_epochs}"),
        ("warmup_steps", cfg.warmup_steps >= 0, f"must be >= 0, got {cfg.warmup_steps}"),
        ("min_lr_ratio", 0 <= cfg.min_lr_ratio <= 1, f"must be in [0, 1], got {cfg.min_lr_ratio}"),
        ("plan_loss_weight", cfg.plan_loss_weight > 0, f"must be > 0, got {cfg.plan_loss_weight}"),
        ("grad_clip", cfg.grad_clip >= 0, f"must be >= 0, got {cfg.grad_clip}"),
        ("ema_decay", 0 <= cfg.ema_decay < 1, f"must be in [0, 1), got {cfg.ema_decay}"),
        ("num_workers", cfg.num_workers >= 0, f"must be >= 0, got {cfg.num_workers}"),
        ("max_nonfinite_steps", cfg.max_nonfinite_steps >= 0, f"must be >= 0, got {cfg.max_nonfinite_steps}"),
    ]
    for key, ok, msg in checks:
        if not ok:
            raise ConfigError(f"key {key!r}: {msg}")
    planner_config(cfg)  # unknown or ill-typed planner_overrides fail here, naming the key


def planner_config(cfg: TrainConfig):
    """The planner preset of ``cfg`` with ``planner_overrides`` applied (type-checked by OmegaConf)."""
    from gradcurriculum.planner.config import get_preset

    try:
        base = OmegaConf.structured(get_preset(cfg.preset))
    except KeyError as e:
        raise ConfigError(f"key 'preset': {e.args[0]}") from None
    merged = _merge(base, dict(cfg.planner_overrides), "planner_overrides")
    try:
        return OmegaConf.to_object(merged)
    except (ValueError, OmegaConfBaseException) as e:
        raise ConfigError(f"planner_overrides: {_first_line(e)}") from None


def config_to_yaml(cfg: TrainConfig) -> str:
    return OmegaConf.to_yaml(OmegaConf.structured(cfg))


def config_to_dict(cfg: TrainConfig) -> dict:
    return dataclasses.asdict(cfg)


def config_from_yaml(text: str, where: str = "config") -> TrainConfig:
    """The inverse of ``config_to_yaml`` (with type checks)."""
    try:
        loaded = OmegaConf.create(text)
    except Exception as e:
        raise ConfigError(f"{where}: not a valid YAML config ({_first_line(e)})") from None
    cfg = _merge(_structured(), loaded, where)
    return OmegaConf.to_object(cfg)  # type: ignore[return-value]
