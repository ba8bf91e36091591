"""Open-loop evaluation metrics, per scenario, with the counts needed to aggregate them.

Planning: planADE / planFDE [m] (mean L2 over the 80 steps / at step 80), planAHE / planFHE
[rad] (absolute wrapped heading error, mean / at step 80).

Prediction over the predicted neighbours (agents 1..A-1 of the last level), three ways:

- ``*_release``: the release's numbers, for comparability: the oracle best mode (min ADE),
  absent steps counted as zero error, ADE averaged over all 80 steps, FDE at step 80
  (zero if absent there). Optimistic.
- ``*_oracle``: the same oracle mode, ADE over the valid steps only, FDE only for neighbours
  observed at step 80.
- ``*_top``: the top-scored mode (what a planner would act on), masked like ``*_oracle``.

Prediction metrics are per-scenario means over that scenario's counted neighbours (0 where it
has none); aggregate with ``aggregate_metrics``, which weights them by their counts. The
release counts a neighbour that is observed at the first future step; we count one that is
present now and observed at any future step.
"""

from __future__ import annotations

import torch

from gradcurriculum.planner.losses import best_mode, prediction_targets
from gradcurriculum.planner.model import PlannerOutput
from gradcurriculum.planner.planning_head import wrap_angle
from gradcurriculum.scenario.batch import ScenarioBatch

# The count each metric is weighted by when aggregating; None = one per scenario.
METRIC_COUNTS: dict[str, str | None] = {
    "plan_ade": None, "plan_fde": None, "plan_ahe": None, "plan_fhe": None,
    "pred_ade_release": "pred_count", "pred_fde_release": "pred_count",
    "pred_ade_oracle": "pred_count", "pred_fde_oracle": "pred_fde_count",
    "pred_ade_top": "pred_count", "pred_fde_top": "pred_fde_count",
}
COUNT_KEYS = ("pred_count", "pred_fde_count")


def _masked_mean(values: torch.Tensor, mask: torch.Tensor, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean of ``values`` where ``mask`` over ``dim`` (0 where empty) and the count."""
    count = mask.sum(dim)
    return (values * mask).sum(dim) / count.clamp(min=1), count


@torch.no_grad()
def per_scenario_metrics(output: PlannerOutput, batch: ScenarioBatch) -> dict[str, torch.Tensor]:
    """Every metric of the module docstring, (B,) float each, plus the (B,) int64 counts."""
    gt = batch.ego_future.to(output.plan.dtype)  # (B, T, 3)
    plan_error = torch.linalg.vector_norm(output.plan[..., :2] - gt[..., :2], dim=-1)  # (B, T)
    heading_error = wrap_angle(output.plan[..., 2] - gt[..., 2]).abs()  # (B, T)
    metrics = {
        "plan_ade": plan_error.mean(-1), "plan_fde": plan_error[:, -1],
        "plan_ahe": heading_error.mean(-1), "plan_fhe": heading_error[:, -1],
    }

    trajectories, scores = output.trajectories[-1], output.scores[-1]  # (B, A, M, T, 4), (B, A, M)
    B, A, M, T, _ = trajectories.shape
    targets = prediction_targets(batch, A - 1, trajectories.dtype)
    modes = {"oracle": best_mode(trajectories, targets), "top": scores.argmax(-1)}  # (B, A) each
    step_valid = targets.step_valid[:, 1:]  # (B, n, T) neighbours only from here on
    agent_valid = targets.agent_valid[:, 1:]  # (B, n)
    final_valid = step_valid[..., -1] & agent_valid  # (B, n)
    for name, mode in modes.items():
        chosen = trajectories.gather(2, mode[:, :, None, None, None].expand(B, A, 1, T, 4))[:, 1:, 0]  # (B, n, T, 4)
        error = torch.linalg.vector_norm(chosen[..., :2] - targets.xy[:, 1:], dim=-1) * step_valid  # (B, n, T)
        ade, count = _masked_mean(error.sum(-1) / step_valid.sum(-1).clamp(min=1), agent_valid, 1)
        fde, fde_count = _masked_mean(error[..., -1], final_valid, 1)
        metrics[f"pred_ade_{name}"], metrics[f"pred_fde_{name}"] = ade, fde
        if name == "oracle":  # the release's view: absent steps are zero error, over all T steps
            metrics["pred_ade_release"], _ = _masked_mean(error.mean(-1), agent_valid, 1)
            metrics["pred_fde_release"], _ = _masked_mean(error[..., -1], agent_valid, 1)
    metrics["pred_count"], metrics["pred_fde_count"] = count, fde_count
    return metrics


def aggregate_metrics(metrics: dict[str, torch.Tensor] | list[dict[str, torch.Tensor]]) -> dict[str, float]:
    """Dataset-level values: plan metrics averaged over scenarios, prediction metrics over neighbours.

    Takes one dict of (S,) tensors (per-scenario metrics over S scenarios) or a list of batch
    dicts, which are concatenated first. A metric with a zero total count is NaN.
    """
    if isinstance(metrics, list):
        metrics = {k: torch.cat([m[k] for m in metrics]) for k in metrics[0]}
    out: dict[str, float] = {}
    for name, count_key in METRIC_COUNTS.items():
        values = metrics[name].double()
        if count_key is None:
            out[name] = values.mean().item()
        else:
            weight = metrics[count_key].double()
            total = weight.sum()
            out[name] = (values * weight).sum().item() / total.item() if total > 0 else float("nan")
    for key in COUNT_KEYS:
        out[key] = float(metrics[key].sum().item())
    return out
