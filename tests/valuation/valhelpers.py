"""Helpers the valuation tests import: checkpoints in the trainer's format, tiny planners, duplicates."""

from __future__ import annotations

import dataclasses

import torch


def save_checkpoint(path, model, lr: float | None = 1e-4, preset: str = "tiny", epoch: int = 1, data_hash=None):
    """A checkpoint in the trainer's format (training/checkpoint.py), readable with weights_only=True."""
    from gradcurriculum.training.checkpoint import CKPT_FORMAT, CKPT_VERSION, META_KEY

    meta = {"format": CKPT_FORMAT, "version": CKPT_VERSION, "epoch": epoch, "preset": preset,
            "planner_config": dataclasses.asdict(model.config), "data_hash": data_hash}
    if lr is not None:
        meta["lr"] = lr
    torch.save({"state_dict": {f"model.{k}": v for k, v in model.state_dict().items()}, META_KEY: meta}, path)
    return path


def tiny_model(seed: int = 0, preset: str = "tiny"):
    from gradcurriculum.planner.model import build_model

    torch.manual_seed(seed)
    return build_model(preset).eval()


def duplicate_item(item, new_id: str, split: str = "val"):
    sample, meta = item
    return {k: v.copy() for k, v in sample.items()}, {**meta, "scenario_id": new_id, "split": split,
                                                     "scenario_type": "dup"}
