"""Static training-loss score (method.md 2.3): each scenario's full training loss under a checkpoint.

This is the code release's "loss" signal (higher = harder); the self-paced curriculum that
uses losses under the *current* model lives in ``curriculum/``. Loss terms are extra columns.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from gradcurriculum.scenario.store import ScenarioStore
from gradcurriculum.valuation.checkpoints import LoadedCheckpoint, load_checkpoint
from gradcurriculum.valuation.scores import ScoreError, ScoreTable, make_table
from gradcurriculum.valuation.tracin import batches

DIRECTION = "higher = larger training loss under the checkpoint (harder)"


@torch.no_grad()
def per_scenario_losses(model: torch.nn.Module, store: ScenarioStore, rows: np.ndarray, batch_size: int = 32,
                        progress: bool = True) -> dict[str, np.ndarray]:
    """Every loss term (``LossTerms.as_dict()``) per scenario, eval mode; ``total`` is the training loss."""
    from gradcurriculum.planner.losses import per_scenario_loss
    from gradcurriculum.scenario.batch import ScenarioBatch

    was_training = model.training
    model.eval()
    parts: dict[str, list[np.ndarray]] = {}
    try:
        for b in batches(store, rows, batch_size, "loss", progress):
            sb = ScenarioBatch(**b)
            for k, v in per_scenario_loss(model(sb), sb).as_dict().items():
                parts.setdefault(k, []).append(v.double().cpu().numpy())
    finally:
        model.train(was_training)
    return {k: np.concatenate(v) for k, v in parts.items()}


def score_loss(store: ScenarioStore | str | Path, checkpoint: str | Path | LoadedCheckpoint, split: str = "train",
               batch_size: int = 32, constant: str = "error", progress: bool = True) -> ScoreTable:
    t0 = time.perf_counter()
    store = store if isinstance(store, ScenarioStore) else ScenarioStore(store)
    ck = checkpoint if isinstance(checkpoint, LoadedCheckpoint) else load_checkpoint(checkpoint, store)
    rows = store.rows(split)
    if len(rows) == 0:
        raise ScoreError(f"store {store.root} has no {split!r} scenarios")
    terms = per_scenario_losses(ck.model, store, rows, batch_size, progress)
    total = terms.pop("total")
    extra = {f"loss/{k}": v for k, v in terms.items()}
    meta = {"method": "loss", "direction": DIRECTION, "checkpoints": [ck.provenance(1.0)],
            "dataset": str(store.root), "dataset_hash": store.content_hash, "split": split,
            "wall_time_s": round(time.perf_counter() - t0, 3)}
    return make_table(store.scenario_ids[rows], total, meta, extra, constant)
