"""Dataset-level evaluation: loss and open-loop metrics of a planner over one split.

Aggregation is by sums, so it is exact over batches and over DDP ranks: the loss and the
planning metrics are means over scenarios; prediction metrics are means over the counted
neighbours (``planner.metrics.METRIC_COUNTS``), i.e. a scenario with 8 valid neighbours
weighs 8 times one with 1, and scenarios without any contribute nothing.
"""

from __future__ import annotations

from pathlib import Path

import torch

from gradcurriculum.planner.losses import per_scenario_loss
from gradcurriculum.planner.metrics import METRIC_COUNTS, per_scenario_metrics
from gradcurriculum.scenario.store import ScenarioDataset, ScenarioStore, StoreError
from gradcurriculum.training.checkpoint import load_planner


class MetricSums:
    """Running sums of the loss and every metric with its weight (float64)."""

    def __init__(self):
        self.keys = ["num_scenarios", "loss", "loss_planning"]
        for name in METRIC_COUNTS:
            self.keys += [name, f"{name}#weight"]
        self.values = torch.zeros(len(self.keys), dtype=torch.float64)
        self._pos = {k: i for i, k in enumerate(self.keys)}

    def update(self, loss_total: torch.Tensor, loss_planning: torch.Tensor, metrics: dict[str, torch.Tensor]) -> None:
        """loss_* (B,), metrics: ``per_scenario_metrics`` output ((B,) each)."""
        add = {"num_scenarios": float(loss_total.shape[0]),
               "loss": loss_total.detach().double().sum(), "loss_planning": loss_planning.detach().double().sum()}
        for name, count_key in METRIC_COUNTS.items():
            v = metrics[name].detach().double()
            w = torch.ones_like(v) if count_key is None else metrics[count_key].detach().double()
            add[name], add[f"{name}#weight"] = (v * w).sum(), w.sum()
        for k, v in add.items():
            self.values[self._pos[k]] += torch.as_tensor(v, dtype=torch.float64).cpu()

    def result(self) -> dict[str, float]:
        v = {k: float(self.values[i]) for k, i in self._pos.items()}
        n = v["num_scenarios"]
        out = {"num_scenarios": int(n), "loss": v["loss"] / n if n else float("nan"),
               "loss_planning": v["loss_planning"] / n if n else float("nan")}
        for name in METRIC_COUNTS:
            w = v[f"{name}#weight"]
            out[name] = v[name] / w if w > 0 else float("nan")
        return out


def check_store_for_planner(store: ScenarioStore, config, where: str = "data") -> None:
    """The store's schema must give the planner what its preset decodes (horizon, neighbours)."""
    fields = store.schema.get("fields", {})
    horizon = fields.get("ego_future", {}).get("shape", [None])[0]
    neighbors = fields.get("neighbors_future", {}).get("shape", [None])[0]
    if horizon != config.horizon:
        raise StoreError(
            f"{where} {store.root}: ego_future has {horizon} steps, the planner preset plans {config.horizon}"
        )
    if neighbors is None or neighbors < config.num_predicted:
        raise StoreError(
            f"{where} {store.root}: {neighbors} neighbour slots, the planner preset predicts {config.num_predicted}"
        )


@torch.no_grad()
def evaluate_model(model, store: ScenarioStore, split: str = "val", batch_size: int = 32,
                   device: str | torch.device = "cpu") -> dict[str, float]:
    """Dataset-level metrics of ``model`` (put in eval mode) over one split of ``store``."""
    dataset = ScenarioDataset(store, split)
    model = model.to(device).eval()
    sums = MetricSums()
    rows = dataset.rows
    for i in range(0, len(rows), batch_size):
        batch = store.batch(rows[i : i + batch_size]).to(device)
        output = model(batch)
        terms = per_scenario_loss(output, batch)
        sums.update(terms.total, terms.planning, per_scenario_metrics(output, batch))
    return sums.result()


def evaluate(ckpt: str | Path, data_dir: str | Path, split: str = "val", batch_size: int = 32,
             preset: str | None = None, device: str = "cpu") -> dict:
    """Load a checkpoint and evaluate it on one split of a store.

    Returns ``{"loss", "loss_planning", "plan_ade", "plan_fde", "plan_ahe", "plan_fhe",
    "pred_ade_release", ..., "num_scenarios", "split", "checkpoint", "epoch", "preset"}``.
    Raises ``CheckpointError`` (corrupt / other preset) or ``StoreError`` (bad store/split).
    """
    model, meta = load_planner(ckpt, preset=preset)
    store = ScenarioStore(data_dir)
    check_store_for_planner(store, model.config)
    result = evaluate_model(model, store, split, batch_size, device)
    return {**result, "split": split, "checkpoint": str(ckpt), "epoch": meta.get("epoch"), "preset": meta.get("preset")}
