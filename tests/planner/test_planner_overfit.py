"""The tiny planner can fit 16 scenarios: the loss, the masks and the rollout train together."""

from __future__ import annotations

import pytest
import torch

from gradcurriculum.planner import batch_loss, build_model, per_scenario_metrics
from gradcurriculum.planner.testing import random_batch


def fit(steps: int) -> tuple[float, float]:
    """planADE [m] over the 16 training scenarios before and after ``steps`` Adam steps."""
    torch.manual_seed(0)
    batch = random_batch(16, seed=21)
    model = build_model("tiny", dropout=0.0)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)

    def plan_ade() -> float:
        with torch.no_grad():
            return per_scenario_metrics(model(batch), batch)["plan_ade"].mean().item()

    before = plan_ade()
    for _ in range(steps):
        loss = batch_loss(model(batch), batch)
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        optimizer.step()
    return before, plan_ade()


def test_tiny_model_overfits_16_scenarios():
    # 120 steps, not fewer: planADE does not fall monotonically (at 60 steps it can sit in a
    # transient bump whose height depends on floating-point rounding), by 100 it is well down.
    before, after = fit(120)
    assert after < 0.5 * before, (before, after)


@pytest.mark.slow
def test_tiny_model_overfits_16_scenarios_longer():
    # 800 steps: the plan head starts near the constant-velocity plan, so planADE starts lower
    # (15.7 m here) than from a random init and the same 5x reduction takes longer (1.9 m measured).
    before, after = fit(800)
    assert after < 0.2 * before, (before, after)
