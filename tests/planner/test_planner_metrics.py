"""Metrics on hand-made cases with known answers, and their aggregation."""

from __future__ import annotations

import math

import pytest
import torch

from gradcurriculum.planner import PlannerOutput, aggregate_metrics, per_scenario_metrics
from gradcurriculum.planner.testing import random_batch


def hand_case():
    """Neighbour 1 observed at all 80 steps, neighbour 2 at the first 40, the rest absent.

    Mode 0 is 1 m off every ground-truth point, mode 1 is 3 m off; mode 1 has the top score.
    The plan is offset by (3, 4) m (5 m) and 0.1 rad, except at the last step (-0.2 rad
    across the -pi / pi seam).
    """
    batch = random_batch(1, seed=0, partial_polylines=False)
    batch.neighbors_valid[:] = False
    batch.neighbors_valid[0, :2] = True
    batch.neighbors_future_valid[:] = False
    batch.neighbors_future_valid[0, 0] = True
    batch.neighbors_future_valid[0, 1, :40] = True
    batch.neighbors_future[0, 1, 40:] = 0.0
    batch.neighbors_future[0, 2:] = 0.0
    batch.ego_future[0, -1, 2] = math.pi - 0.1

    A, M, T = 11, 6, 80
    gt = torch.cat([batch.ego_future[:, None, :, :2], batch.neighbors_future[:, :10, :, :2]], 1)  # (1, A, T, 2)
    traj = torch.zeros(1, A, M, T, 4)
    traj[..., :2] = gt[:, :, None] + 50.0  # every other mode far away
    traj[:, :, 0, :, :2] = gt + torch.tensor([1.0, 0.0])
    traj[:, :, 1, :, :2] = gt + torch.tensor([0.0, 3.0])
    scores = torch.zeros(1, A, M)
    scores[..., 1] = 1.0

    plan = batch.ego_future.clone()
    plan[..., 0] += 3.0
    plan[..., 1] += 4.0
    plan[..., 2] += 0.1
    plan[0, -1, 2] = -math.pi + 0.1  # 0.2 rad from pi - 0.1, not 2 pi - 0.2
    out = PlannerOutput(trajectories=(traj,), scores=(scores,), plan=plan, controls=torch.zeros(1, T, 2))
    return out, batch


def test_metrics_by_hand():
    out, batch = hand_case()
    m = per_scenario_metrics(out, batch)
    close = lambda k, v: torch.testing.assert_close(m[k], torch.tensor([v]), rtol=1e-5, atol=1e-5)  # noqa: E731
    close("plan_ade", 5.0)
    close("plan_fde", 5.0)
    close("plan_ahe", (79 * 0.1 + 0.2) / 80)
    close("plan_fhe", 0.2)
    assert m["pred_count"].tolist() == [2] and m["pred_fde_count"].tolist() == [1]
    close("pred_ade_oracle", 1.0)  # both neighbours, valid steps only
    close("pred_fde_oracle", 1.0)  # only neighbour 1 is observed at step 80
    close("pred_ade_release", (1.0 + 0.5) / 2)  # neighbour 2's 40 absent steps count as zero error
    close("pred_fde_release", (1.0 + 0.0) / 2)
    close("pred_ade_top", 3.0)
    close("pred_fde_top", 3.0)


def test_aggregation_weights_by_counts():
    out, batch = hand_case()
    one = per_scenario_metrics(out, batch)
    other = {k: v.clone() for k, v in one.items()}
    other["pred_ade_oracle"] = torch.tensor([4.0])
    other["pred_count"] = torch.tensor([6])
    other["plan_ade"] = torch.tensor([1.0])
    empty = {k: torch.zeros_like(v) for k, v in one.items()}  # a scenario without neighbours
    agg = aggregate_metrics([one, other, empty])
    assert agg["pred_ade_oracle"] == pytest.approx((2 * 1.0 + 6 * 4.0) / 8)
    assert agg["plan_ade"] == pytest.approx((5.0 + 1.0 + 0.0) / 3)
    assert agg["pred_count"] == 8
    assert math.isnan(aggregate_metrics(empty)["pred_fde_top"])


def test_metrics_of_a_model_are_finite_and_shaped(tiny, batch):
    with torch.no_grad():
        m = per_scenario_metrics(tiny(batch), batch)
    for k, v in m.items():
        assert v.shape == (4,) and torch.isfinite(v.double()).all(), k
