"""Training losses, one value per scenario.

Everything is normalised inside each scenario by fixed slot counts (A agents x T steps for
the regression, A agents for the mode scores, T x 3 for the plan), never by batch-level
counts, so a scenario's loss is the same in any batch, alone included, and
``per_scenario.mean()`` is the release's batch loss (with padded entries adding exact zeros
instead of the release's leftover log-sigma terms). TracIn and per-scenario curriculum
weights rely on this.

Units: positions [m], headings [rad]; the prediction NLL is in nats per (agent, step) slot.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from gradcurriculum.planner.model import PlannerOutput
from gradcurriculum.planner.planning_head import wrap_angle
from gradcurriculum.scenario.batch import ScenarioBatch

LOG_SIGMA_MIN, LOG_SIGMA_MAX = -2.0, 2.0
LABEL_SMOOTHING = 0.2


@dataclass
class LossTerms:
    """Per-scenario loss components, each (B,)."""

    total: torch.Tensor  # sum of every level's prediction loss + the planning loss
    prediction_nll: tuple[torch.Tensor, ...]  # per level: Gaussian NLL of the best mode
    prediction_ce: tuple[torch.Tensor, ...]  # per level: mode-score cross-entropy
    plan_trajectory: torch.Tensor  # SmoothL1 over all steps of (x, y, wrapped yaw)
    plan_final: torch.Tensor  # SmoothL1 of the final step

    @property
    def prediction(self) -> tuple[torch.Tensor, ...]:
        return tuple(n + c for n, c in zip(self.prediction_nll, self.prediction_ce, strict=True))

    @property
    def planning(self) -> torch.Tensor:
        return self.plan_trajectory + self.plan_final

    def as_dict(self) -> dict[str, torch.Tensor]:
        """Flat names for logging: ``total``, ``level_0/nll``, ``level_0/ce``, ..., ``plan/final``."""
        out = {"total": self.total, "planning": self.planning,
               "plan/trajectory": self.plan_trajectory, "plan/final": self.plan_final}
        for k, (nll, ce) in enumerate(zip(self.prediction_nll, self.prediction_ce, strict=True)):
            out[f"level_{k}/nll"], out[f"level_{k}/ce"] = nll, ce
        return out


@dataclass
class PredictionTargets:
    """Ground truth of the A decoded agents (ego first), with explicit validity."""

    xy: torch.Tensor  # (B, A, T, 2) [m], zero where invalid
    step_valid: torch.Tensor  # (B, A, T) bool
    agent_valid: torch.Tensor  # (B, A) bool: present now and observed at >= 1 future step


def prediction_targets(batch: ScenarioBatch, num_predicted: int, dtype: torch.dtype) -> PredictionTargets:
    """The ego future (always valid) and the first ``num_predicted`` neighbours' futures."""
    B, T = batch.ego_future.shape[:2]
    n = num_predicted
    neighbor_valid = batch.neighbors_valid[:, :n, None] & batch.neighbors_future_valid[:, :n]  # (B, n, T)
    ego_valid = torch.ones(B, 1, T, dtype=torch.bool, device=neighbor_valid.device)
    step_valid = torch.cat([ego_valid, neighbor_valid], dim=1)  # (B, A, T)
    xy = torch.cat([batch.ego_future[:, None, :, :2], batch.neighbors_future[:, :n, :, :2]], dim=1)
    xy = torch.where(step_valid[..., None], xy.to(dtype), 0.0)  # (B, A, T, 2); invalid content cannot leak in
    return PredictionTargets(xy, step_valid, step_valid.any(dim=-1))


def best_mode(trajectories: torch.Tensor, targets: PredictionTargets) -> torch.Tensor:
    """Index (B, A) of the mode with the smallest ADE over each agent's valid steps (no gradient)."""
    error = torch.linalg.vector_norm(trajectories.detach()[..., :2] - targets.xy[:, :, None], dim=-1)  # (B, A, M, T)
    valid = targets.step_valid[:, :, None, :]  # (B, A, 1, T)
    ade = (error * valid).sum(-1) / valid.sum(-1).clamp(min=1)  # (B, A, M)
    return ade.argmin(dim=-1)


def best_mode_nll(trajectories: torch.Tensor, targets: PredictionTargets) -> tuple[torch.Tensor, torch.Tensor]:
    """(Gaussian NLL (B, A, T) of each agent's best mode at every step, invalid steps included;
    that mode (B, A)): trajectories (B, A, M, T, 4) as x, y, log sigma_x, log sigma_y."""
    B, A, M, T, _ = trajectories.shape
    mode = best_mode(trajectories, targets)  # (B, A)
    chosen = trajectories.gather(2, mode[:, :, None, None, None].expand(B, A, 1, T, 4)).squeeze(2)  # (B, A, T, 4)
    log_sigma = chosen[..., 2:].clamp(LOG_SIGMA_MIN, LOG_SIGMA_MAX)  # (B, A, T, 2)
    z = (targets.xy - chosen[..., :2]) * torch.exp(-log_sigma)  # (B, A, T, 2) standardised residual
    return log_sigma.sum(-1) + 0.5 * z.square().sum(-1), mode  # (B, A, T), (B, A)


def prediction_loss(trajectories: torch.Tensor, scores: torch.Tensor,
                    targets: PredictionTargets) -> tuple[torch.Tensor, torch.Tensor]:
    """One level's (NLL, CE), each (B,): trajectories (B, A, M, T, 4), scores (B, A, M)."""
    B, A, M, T, _ = trajectories.shape
    nll, mode = best_mode_nll(trajectories, targets)  # (B, A, T), (B, A)
    nll = torch.where(targets.step_valid, nll, torch.zeros_like(nll)).sum((1, 2)) / (A * T)  # (B,)

    # Cross-entropy with label smoothing, written out (F.cross_entropy's definition):
    # (1 - eps) * -log p[best] + eps * mean over modes of -log p.
    log_p = scores.log_softmax(dim=-1)  # (B, A, M)
    ce = -(1 - LABEL_SMOOTHING) * log_p.gather(-1, mode[..., None]).squeeze(-1) - LABEL_SMOOTHING * log_p.mean(-1)
    ce = torch.where(targets.agent_valid, ce, torch.zeros_like(ce)).sum(1) / A  # (B,)
    return nll, ce


def smooth_l1(diff: torch.Tensor, beta: float = 1.0) -> torch.Tensor:
    """Elementwise SmoothL1 (Huber with slope 1) of a difference, as ``F.smooth_l1_loss``."""
    a = diff.abs()
    return torch.where(a < beta, 0.5 * a.square() / beta, a - 0.5 * beta)


def planning_loss(plan: torch.Tensor, ego_future: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(trajectory term, final-step term), each (B,): plan and ego_future (B, T, 3) x, y, yaw.

    The yaw difference is wrapped to [-pi, pi) first: a plan at -pi + 0.01 against ground
    truth at pi - 0.01 is 0.02 rad off, not 2 pi - 0.02 (the release's fmod bug).
    """
    diff = plan - ego_future.to(plan.dtype)  # (B, T, 3)
    diff = torch.cat([diff[..., :2], wrap_angle(diff[..., 2:])], dim=-1)
    per_step = smooth_l1(diff)  # (B, T, 3)
    return per_step.mean((1, 2)), per_step[:, -1].mean(-1)


def per_scenario_loss(output: PlannerOutput, batch: ScenarioBatch) -> LossTerms:
    """Every loss term per scenario, (B,) each; ``total`` is what training minimises (as a mean)."""
    # The loss is computed in at least float32 even under bf16 / fp16 autocast: squared
    # standardised residuals overflow fp16.
    dtype = torch.promote_types(output.plan.dtype, torch.float32)
    A = output.trajectories[0].shape[1]
    targets = prediction_targets(batch, A - 1, dtype)
    nlls, ces = [], []
    for trajectories, scores in zip(output.trajectories, output.scores, strict=True):
        nll, ce = prediction_loss(trajectories.to(dtype), scores.to(dtype), targets)
        nlls.append(nll)
        ces.append(ce)
    plan_trajectory, plan_final = planning_loss(output.plan.to(dtype), batch.ego_future)
    total = torch.stack(nlls).sum(0) + torch.stack(ces).sum(0) + plan_trajectory + plan_final
    return LossTerms(total, tuple(nlls), tuple(ces), plan_trajectory, plan_final)


def ego_prediction_nll(output: PlannerOutput, batch: ScenarioBatch) -> torch.Tensor:
    """(B,) the ego's own share of every level's prediction NLL, as it enters the training loss
    (its best mode's NLL over the T steps, / (A x T) as every slot's): ``prediction_nll`` without
    the neighbours' slots. A scoring objective for TracIn (``--loss ego-prediction``): it is the
    one term whose gradient grows with the error of the ego's recorded future (the NLL's is
    z / sigma, unbounded, where the plan's SmoothL1 is capped at 1), without the neighbours'
    terms, which a wrong ego future leaves unchanged (issue 16's diagnosis)."""
    dtype = torch.promote_types(output.plan.dtype, torch.float32)
    B, A, M, T, _ = output.trajectories[0].shape
    targets = prediction_targets(batch, A - 1, dtype)
    per_level = [best_mode_nll(trajectories.to(dtype), targets)[0][:, 0].sum(-1) / (A * T)  # (B,); ego always valid
                 for trajectories in output.trajectories]
    return torch.stack(per_level).sum(0)


def batch_loss(output: PlannerOutput, batch: ScenarioBatch) -> torch.Tensor:
    """The scalar training loss: the mean of the per-scenario totals."""
    return per_scenario_loss(output, batch).total.mean()
