"""Dataset-level evaluation: loss and open-loop metrics of a planner over one split.

Aggregation is by sums, so it is exact over batches and over DDP ranks: the loss and the
planning metrics are means over scenarios; prediction metrics are means over the counted
neighbours (``planner.metrics.METRIC_COUNTS``), i.e. a scenario with 8 valid neighbours
weighs 8 times one with 1, and scenarios without any contribute nothing.

Devices: the checkpoint is loaded on the CPU (``weights_only``), then the network and each batch
are moved to ``device`` (``devices.resolve_device``: auto | cpu | cuda[:i]); the sums are kept in
float64 on the CPU.
"""

from __future__ import annotations

from pathlib import Path

import torch

from gradcurriculum.devices import resolve_device
from gradcurriculum.planner.losses import per_scenario_loss
from gradcurriculum.planner.metrics import METRIC_COUNTS, per_scenario_metrics
from gradcurriculum.scenario.batch import ScenarioBatch
from gradcurriculum.scenario.contract import NUM_PREDICTED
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


class SchemaMismatchError(StoreError):
    """A planner cannot consume a store's data (horizon, neighbour slots)."""


def check_store_for_planner(store: ScenarioStore, config, where: str = "data") -> None:
    """The store's schema must give the planner what its preset decodes (horizon, neighbours).

    The project's one store-fits-planner check (training, evaluation, closed loop and scoring call
    it); ``SchemaMismatchError`` (a ``StoreError``) names the store, the field and both sizes.
    """
    fields = store.schema.get("fields", {})
    horizon = fields.get("ego_future", {}).get("shape", [None])[0]
    neighbors = fields.get("neighbors_future", {}).get("shape", [None])[0]
    if horizon != config.horizon:
        raise SchemaMismatchError(
            f"{where} {store.root}: planner horizon {config.horizon} steps vs {horizon} steps in field ego_future"
        )
    if neighbors is None or neighbors < config.num_predicted:
        raise SchemaMismatchError(
            f"{where} {store.root}: field neighbors_future has {neighbors} neighbour slots, the planner predicts "
            f"{config.num_predicted}"
        )


@torch.no_grad()
def evaluate_model(model, store: ScenarioStore, split: str = "val", batch_size: int = 32,
                   device: str | torch.device = "cpu", progress: bool = False) -> dict[str, float]:
    """Dataset-level metrics of ``model`` (put in eval mode) over one split of ``store``."""
    from tqdm import tqdm

    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    dataset = ScenarioDataset(store, split)
    device = resolve_device(device)
    model = model.to(device).eval()
    sums = MetricSums()
    rows = dataset.rows
    for i in tqdm(range(0, len(rows), batch_size), desc=f"evaluate ({split})", unit="batch", disable=not progress):
        batch = store.batch(rows[i : i + batch_size]).to(device)
        output = model(batch)
        terms = per_scenario_loss(output, batch)
        sums.update(terms.total, terms.planning, per_scenario_metrics(output, batch))
    return sums.result()


def evaluate(ckpt: str | Path, data_dir: str | Path, split: str = "val", batch_size: int = 32,
             preset: str | None = None, device: str | torch.device = "cpu", baselines: bool = True,
             progress: bool = False) -> dict:
    """Load a checkpoint and evaluate it on one split of a store, beside the reference planners.

    Returns ``{"loss", "loss_planning", "plan_ade", "plan_fde", "plan_ahe", "plan_fhe",
    "pred_ade_release", ..., "num_scenarios", "split", "checkpoint", "epoch", "preset"}`` and,
    with ``baselines``, ``"baselines"`` ({baseline: metrics}, see ``evaluate_baselines``; the
    ridge fitted on the store's ``train`` split) and ``"baselines_info"``.
    ``device`` (auto | cpu | cuda[:i]): where the network runs, recorded as ``"device"``; the
    checkpoint is loaded on the CPU first. Raises ``CheckpointError`` (corrupt / other preset),
    ``StoreError`` (bad store/split) or ``devices.DeviceError`` (a device this machine lacks).
    """
    device = resolve_device(device)  # before loading anything: a missing CUDA fails fast
    model, meta = load_planner(ckpt, preset=preset)  # on the CPU (weights_only), moved by evaluate_model
    store = ScenarioStore(data_dir)
    check_store_for_planner(store, model.config)
    result = evaluate_model(model, store, split, batch_size, device, progress)
    out = {**result, "split": split, "checkpoint": str(ckpt), "epoch": meta.get("epoch"), "preset": meta.get("preset"),
           "device": str(device)}
    if baselines:
        out["baselines"], out["baselines_info"] = evaluate_baselines(
            store, split, num_predicted=model.config.num_predicted)
    return out


# Columns of the comparison table: label -> metric key.
COMPARISON_COLUMNS = {"planADE [m]": "plan_ade", "planFDE [m]": "plan_fde",
                      "predADE (release) [m]": "pred_ade_release", "predADE top [m]": "pred_ade_top"}


def comparison_table(result: dict) -> str:
    """``evaluate``'s result as aligned text: the checkpoint, then each baseline with its one-line doc.

    A baseline that could not be fitted gets a line saying why instead of numbers.
    """
    info = result.get("baselines_info", {})
    docs = info.get("doc", {})
    rows = [("checkpoint", result, "")]
    rows += [(name, metrics, docs.get(name, "")) for name, metrics in result.get("baselines", {}).items()]
    width = max(len(name) for name, _, _ in rows) + 2
    cols = [len(label) + 2 for label in COMPARISON_COLUMNS]  # right-aligned numbers under each label
    lines = [" " * width + "".join(f"{label:>{w}}" for label, w in zip(COMPARISON_COLUMNS, cols))]
    for name, metrics, doc in rows:
        values = [metrics.get(key, float("nan")) for key in COMPARISON_COLUMNS.values()]
        cells = "".join(f"{v:>{w}.3f}" for v, w in zip(values, cols))
        lines.append(f"{name:<{width}}{cells}" + (f"   {doc}" if doc else ""))
    for name, why in info.get("skipped", {}).items():
        lines.append(f"{name:<{width}}skipped: {why}")
    ridge = info.get("ridge")
    if ridge:
        lines.append(f"(ridge: lambda {ridge['lambda']:g} by cross-validation on {ridge['num_train']} "
                     f"{info.get('train_split', 'train')} scenarios" + (f"; {ridge['note']}" if "note" in ridge else "")
                     + ")")
    return "\n".join(lines)


# --- baselines ----------------------------------------------------------------------------------


def evaluate_baselines(store: ScenarioStore, split: str = "val", train_split: str = "train",
                       batch_size: int = 256, names: tuple[str, ...] | None = None,
                       ridge=None, num_predicted: int = NUM_PREDICTED) -> tuple[dict[str, dict[str, float]], dict]:
    """Metrics of every baseline (``planner.baselines``) on one split, fitted on ``train_split`` only.

    Returns ``({baseline: metrics}, info)``; ``info`` holds each baseline's one-line doc, the
    ridge's chosen lambda and its training count, and ``skipped`` ({name: why}) for a baseline
    that could not be fitted (a store without a training split gets the unfitted ones only).
    A fitted ``ridge`` (``RidgeModel``) may be passed in to skip the fit. Neighbours are
    predicted for the first ``num_predicted`` slots, as the planner being compared predicts.
    """
    from gradcurriculum.planner.baselines import (
        BASELINES,
        RidgeFitError,
        baseline_output,
        fit_ridge_on_split,
        plan_function,
        prediction_function,
    )

    names = tuple(names or BASELINES)
    rows = ScenarioDataset(store, split).rows
    info: dict = {"doc": {n: BASELINES[n].doc for n in names}, "skipped": {}, "split": split,
                  "train_split": train_split}
    if "ridge" in names and ridge is None:
        try:
            ridge = fit_ridge_on_split(store, train_split)
        except RidgeFitError as e:
            info["skipped"]["ridge"] = str(e)
    if ridge is not None and "ridge" in names:
        info["ridge"] = {"lambda": ridge.lam, "num_train": ridge.num_train, "cv_plan_ade": ridge.cv_plan_ade}
        if split == train_split:
            info["ridge"]["note"] = f"scored on its own training split {split!r}: optimistic"
    active = [n for n in names if n not in info["skipped"]]
    sums = {n: MetricSums() for n in active}
    for i in range(0, len(rows), batch_size):
        chunk = rows[i : i + batch_size]
        arrays = store.gather(chunk)
        batch = ScenarioBatch.from_numpy(arrays, chunk)
        nan = torch.full((len(chunk),), float("nan"), dtype=torch.float64)  # baselines have no loss
        for n in active:
            output = baseline_output(arrays, plan_function(n, ridge)(arrays), num_predicted, prediction_function(n))
            sums[n].update(nan, nan, per_scenario_metrics(output, batch))
    results = {}
    for n in active:
        r = sums[n].result()
        results[n] = {k: v for k, v in r.items() if k not in ("loss", "loss_planning")}
    return results, info
