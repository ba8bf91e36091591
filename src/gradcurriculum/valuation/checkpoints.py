"""Planner checkpoints for scoring: load (weights_only), check against the store, record provenance."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

from torch import nn

from gradcurriculum.scenario.store import ScenarioStore
from gradcurriculum.valuation.scores import file_sha256


class SchemaMismatchError(ValueError):
    """A checkpoint's planner cannot consume the store's data (horizon, agent counts)."""


@dataclass
class LoadedCheckpoint:
    path: Path
    model: nn.Module  # in eval mode (dropout off)
    lr: float | None  # the learning rate recorded for that epoch, if any
    sha256: str
    meta: dict

    def provenance(self, weight: float) -> dict:
        return {"path": str(self.path), "sha256": self.sha256, "lr": self.lr, "weight": weight,
                "epoch": self.meta.get("epoch"), "preset": self.meta.get("preset")}


def load_checkpoint(path: str | Path, store: ScenarioStore | None = None) -> LoadedCheckpoint:
    """Load a trainer checkpoint (``training.load_planner``, weights_only) and check it fits ``store``."""
    from gradcurriculum.training.checkpoint import load_planner

    path = Path(path)
    model, meta = load_planner(path)
    if store is not None:
        check_fits_store(model, meta, store, str(path))
    lr = meta.get("lr")
    return LoadedCheckpoint(path, model.eval(), None if lr is None else float(lr), file_sha256(path), meta)


def check_fits_store(model: nn.Module, meta: dict, store: ScenarioStore, where: str) -> None:
    """The planner's horizon and decoded agents must match the store's field shapes."""
    config = getattr(model, "config", None)
    fields = store.schema.get("fields", {})
    future = fields.get("ego_future", {}).get("shape", [None])[0]
    neighbors = fields.get("neighbors_future", {}).get("shape", [None])[0]
    if config is not None:
        problems = []
        if future is not None and config.horizon != future:
            problems.append(f"planner horizon {config.horizon} steps vs {future} future steps in the store")
        if neighbors is not None and config.num_predicted > neighbors:
            problems.append(f"planner predicts {config.num_predicted} neighbours, the store holds {neighbors}")
        if problems:
            raise SchemaMismatchError(f"{where} does not match the data schema of {store.root}: " + "; ".join(problems))
    data_hash = meta.get("data_hash")
    if data_hash and data_hash != store.content_hash:
        warnings.warn(f"{where} was trained on dataset {str(data_hash)[:12]}..., scoring store {store.root} "
                      f"({store.content_hash[:12]}...)", stacklevel=3)
