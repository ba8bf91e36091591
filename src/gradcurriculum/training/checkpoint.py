"""Checkpoint files: what they hold, how to find the newest, how to load a planner back.

The newest epoch checkpoint of a run is Lightning's full training state (model, optimizer, LR
scheduler, loops), the one a killed run resumes from; once the next epoch's is written it is
slimmed to weights only (``TRAINING_STATE`` dropped: with Adam two thirds of the file, 80 of
120 MB for the paper planner), as is ``best.ckpt``: TracInCP, evaluation and scoring read
only the weights and the metadata. Every checkpoint has a ``"gradcurriculum"`` entry of
plain types::

    {"format": "gradcurriculum-checkpoint", "version": 1, "epoch": 3, "lr": 1e-4,
     "preset": "cpu", "planner_config": {...}, "train_config": {...}, "data_hash": "...",
     "mechanism": "loss", "val_loss": 1.23, "metrics": {...}, ...}

Everything in it is tensors and plain Python types, so ``torch.load(path,
weights_only=True)`` reads it (untrusted checkpoints never run code). ``lr`` is the learning
rate used during that epoch, for multi-checkpoint TracIn (sum over t of eta_t g_i . g_val).
Files are written to a temporary name and renamed, so a killed run never leaves half a
checkpoint under the final name.
"""

from __future__ import annotations

import dataclasses
import os
import re
import zipfile
from pathlib import Path
from typing import Any

import torch

from gradcurriculum.planner.config import PlannerConfig
from gradcurriculum.planner.model import GameFormer, build_model

CKPT_FORMAT, CKPT_VERSION = "gradcurriculum-checkpoint", 1
META_KEY = "gradcurriculum"
_EPOCH_RE = re.compile(r"^epoch=(\d+)\.ckpt$")


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt, of another format, or of another planner preset."""


def epoch_checkpoint_name(epoch: int) -> str:
    return f"epoch={epoch:02d}.ckpt"


def list_epoch_checkpoints(ckpt_dir: str | Path) -> list[tuple[int, Path]]:
    """(epoch, path) of ``epoch=EE.ckpt`` files in ``ckpt_dir``, oldest first."""
    ckpt_dir = Path(ckpt_dir)
    if not ckpt_dir.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in ckpt_dir.iterdir() if (m := _EPOCH_RE.match(p.name))]
    return sorted(found)


def _load(path: Path, mmap: bool = False):
    """``torch.load(weights_only=True)`` (untrusted files never run code); ``CheckpointError`` naming the
    file when it is missing or unreadable."""
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        return torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except Exception as e:  # truncated zip, pickle of disallowed globals, not a torch file, ...
        text = re.sub(r"\x1b\[[0-9;]*m", "", str(e))  # torch's messages run over lines, with colour codes
        forbidden = re.search(r"Unsupported global: GLOBAL (\S+)", text)
        if not zipfile.is_zipfile(path):
            why = "not a torch zip archive (truncated, or another kind of file)"
        elif forbidden:
            why = f"it pickles {forbidden.group(1)}, which weights_only loading refuses"
        else:
            why = f"{type(e).__name__}: {(text.strip().splitlines() or [''])[0][:200]}"
        raise CheckpointError(f"{path}: corrupt or not a checkpoint ({why})") from None


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The checkpoint dict, loaded with ``weights_only=True``; ``CheckpointError`` if unusable."""
    path = Path(path)
    ckpt = _load(path)
    meta = ckpt.get(META_KEY) if isinstance(ckpt, dict) else None
    if not isinstance(meta, dict) or meta.get("format") != CKPT_FORMAT:
        raise CheckpointError(f"{path}: not a gradcurriculum checkpoint (no {META_KEY!r} entry)")
    if meta.get("version") != CKPT_VERSION:
        raise CheckpointError(f"{path}: checkpoint version {meta.get('version')!r}, this build reads {CKPT_VERSION}")
    if "state_dict" not in ckpt:
        raise CheckpointError(f"{path}: checkpoint has no state_dict")
    return ckpt


# Only a resume reads these. With ema_decay > 0, Lightning's WeightAveraging keeps the live weights in
# current_model_state and the average's step count in averaging_state; state_dict holds the average.
TRAINING_STATE = ("optimizer_states", "lr_schedulers", "loops", "callbacks", "current_model_state",
                  "averaging_state")


def is_resumable(ckpt: dict[str, Any]) -> bool:
    """Whether the checkpoint carries the training state a resume needs (not slimmed)."""
    return "optimizer_states" in ckpt


def has_training_state(path: Path) -> bool:
    """``is_resumable`` of a checkpoint file, reading its keys only (memory-mapped, tensors untouched).

    Loaded with ``weights_only=True`` like every checkpoint; a missing, corrupt or non-dict file is a
    ``CheckpointError`` naming it.
    """
    path = Path(path)
    ckpt = _load(path, mmap=True)
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: not a gradcurriculum checkpoint (a {type(ckpt).__name__}, not a dict)")
    return is_resumable(ckpt)


def write_weights_only(src: Path, dst: Path) -> None:
    """``dst`` = checkpoint ``src`` without ``TRAINING_STATE``, written atomically (``dst`` may be ``src``)."""
    ckpt = read_checkpoint(src)
    for key in TRAINING_STATE:
        ckpt.pop(key, None)
    tmp = dst.with_name(f".{dst.name}.tmp")
    torch.save(ckpt, tmp)
    atomic_replace(tmp, dst)


def planner_state_dict(ckpt: dict[str, Any]) -> dict[str, torch.Tensor]:
    """The planner's own parameters (the LightningModule keeps it as ``self.model``)."""
    return {k.removeprefix("model."): v for k, v in ckpt["state_dict"].items() if k.startswith("model.")}


def load_planner(ckpt_path: str | Path, preset: str | None = None,
                 map_location: str | torch.device = "cpu") -> tuple[GameFormer, dict[str, Any]]:
    """The planner of a checkpoint in eval mode, and the checkpoint's metadata.

    ``preset``: when given, a checkpoint of another planner preset is a ``CheckpointError``.
    """
    ckpt = read_checkpoint(ckpt_path)
    meta = ckpt[META_KEY]
    if preset is not None and meta.get("preset") != preset:
        raise CheckpointError(
            f"{ckpt_path}: checkpoint of planner preset {meta.get('preset')!r}, expected {preset!r}"
        )
    try:
        config = PlannerConfig(**meta["planner_config"])
    except (TypeError, ValueError, KeyError) as e:
        raise CheckpointError(f"{ckpt_path}: planner_config unusable by this build ({e})") from None
    model = build_model(config)
    try:
        model.load_state_dict(planner_state_dict(ckpt), strict=True)
    except RuntimeError as e:
        raise CheckpointError(
            f"{ckpt_path}: weights do not fit planner preset {meta.get('preset')!r} ({str(e).splitlines()[0]})"
        ) from None
    return model.to(map_location).eval(), meta


def check_preset_matches(meta: dict[str, Any], preset: str, config: PlannerConfig, where: str) -> None:
    """The checkpoint's network must be this run's: same preset name and same hyper-parameters."""
    if meta.get("preset") != preset:
        raise CheckpointError(f"{where}: checkpoint of planner preset {meta.get('preset')!r}, this run uses {preset!r}")
    old, new = meta.get("planner_config") or {}, dataclasses.asdict(config)
    diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    if diff:
        changes = ", ".join(f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in diff)
        raise CheckpointError(
            f"{where}: planner preset {preset!r} (or planner_overrides) differs from the checkpoint's ({changes})"
        )


def atomic_replace(tmp: Path, final: Path) -> None:
    """Rename a completed file into place (fsynced first, so a crash leaves old or new)."""
    with open(tmp, "rb+") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, final)
