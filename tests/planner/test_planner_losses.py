"""Per-scenario losses: batch independence, masking, the yaw wrap, the written-out formulas."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from gradcurriculum.planner import PlannerOutput, build_model, per_scenario_loss, planning_loss
from gradcurriculum.planner.losses import (
    LABEL_SMOOTHING,
    ego_prediction_nll,
    prediction_loss,
    prediction_targets,
    smooth_l1,
)
from gradcurriculum.planner.testing import cast_batch, random_batch


def test_per_scenario_loss_equals_the_loss_of_a_batch_of_one():
    torch.manual_seed(0)
    model = build_model("tiny").eval().double()
    batch = cast_batch(random_batch(6, seed=4), torch.float64)
    with torch.no_grad():
        terms = per_scenario_loss(model(batch), batch)
        for i in range(batch.batch_size):
            one = batch.select([i])
            alone = per_scenario_loss(model(one), one)
            for name, value in terms.as_dict().items():
                torch.testing.assert_close(value[i : i + 1], alone.as_dict()[name], rtol=0, atol=1e-6)


def test_per_scenario_loss_is_batch_independent_in_float32(tiny):
    batch = random_batch(5, seed=6)
    with torch.no_grad():
        total = per_scenario_loss(tiny(batch), batch).total
        alone = torch.cat([per_scenario_loss(tiny(batch.select([i])), batch.select([i])).total for i in range(5)])
    torch.testing.assert_close(total, alone, rtol=1e-5, atol=1e-6)


def test_loss_terms_are_per_scenario_and_sum_to_the_total(tiny, batch):
    with torch.no_grad():
        terms = per_scenario_loss(tiny(batch), batch)
    assert terms.total.shape == (4,)
    assert len(terms.prediction_nll) == tiny.config.levels + 1
    torch.testing.assert_close(terms.total, sum(terms.prediction) + terms.planning)


def test_yaw_difference_is_wrapped():
    T = 80
    gt = torch.zeros(1, T, 3)
    plan = torch.zeros(1, T, 3)
    gt[..., 2] = math.pi - 0.01
    plan[..., 2] = -math.pi + 0.01
    trajectory, final = planning_loss(plan, gt)
    expected = 0.5 * 0.02**2 / 3  # SmoothL1 of a 0.02 rad error, averaged over (x, y, yaw)
    torch.testing.assert_close(trajectory, torch.tensor([expected]), rtol=1e-3, atol=0)
    torch.testing.assert_close(final, torch.tensor([expected]), rtol=1e-3, atol=0)


def test_smooth_l1_matches_torch():
    d = torch.linspace(-3, 3, 101)
    torch.testing.assert_close(smooth_l1(d), F.smooth_l1_loss(d, torch.zeros_like(d), reduction="none"))


def hand_case():
    """One scenario: the ego and neighbour 1 (40 valid steps) decoded with 2 modes, 1 level."""
    batch = random_batch(1, seed=0, partial_polylines=False)
    batch.neighbors_valid[:] = False
    batch.neighbors_valid[0, 0] = True
    batch.neighbors_future_valid[:] = False
    batch.neighbors_future_valid[0, 0, :40] = True
    batch.neighbors_future[0, 0, :40, :2] = 1.0
    batch.neighbors_future[0, 0, 40:] = 0.0
    batch.ego_future[..., :2] = 2.0
    return batch


def test_prediction_loss_by_hand():
    batch = hand_case()
    A, M, T = 3, 2, 80  # ego + 2 predicted neighbours (the second absent)
    traj = torch.zeros(1, A, M, T, 4)
    traj[0, 0, 0, :, :2] = 2.0 + 0.5  # ego, mode 0: 0.5 m off in x and y -> best
    traj[0, 0, 1, :, :2] = 9.0
    traj[0, 1, 1, :, :2] = 1.0  # neighbour, mode 1: exact -> best
    traj[0, 1, 1, :, 2:] = 1.0  # log sigma 1
    traj[0, 2] = 123.0  # absent agent: anything
    traj[0, 1, 0, 50:, :2] = 1.0  # exact only where the neighbour is absent: must not win
    scores = torch.tensor([[[2.0, 0.0], [0.0, 1.0], [5.0, -5.0]]])
    targets = prediction_targets(batch, A - 1, torch.float32)
    nll, ce = prediction_loss(traj, scores, targets)
    ego_nll = T * 0.5 * (0.5**2 + 0.5**2)  # log sigma 0
    neighbour_nll = 40 * (1.0 + 1.0)  # zero residual, log sigma 1 in x and y
    torch.testing.assert_close(nll, torch.tensor([(ego_nll + neighbour_nll) / (A * T)]))
    expected_ce = F.cross_entropy(scores[0, :2], torch.tensor([0, 1]), label_smoothing=LABEL_SMOOTHING,
                                  reduction="sum") / A
    torch.testing.assert_close(ce, expected_ce[None])


def test_log_sigma_is_clamped():
    batch = hand_case()
    traj = torch.zeros(1, 3, 1, 80, 4)
    traj[0, 0, 0, :, :2] = 2.0  # ego exact, neighbour 1 m off in x and y
    traj[..., 2:] = -50.0  # log sigma; -100 per step unclamped
    nll, _ = prediction_loss(traj, torch.zeros(1, 3, 1), prediction_targets(batch, 2, torch.float32))
    ego = 80 * -4.0
    neighbour = 40 * (-4.0 + 0.5 * 2 * math.exp(4))  # sigma = e^-2 in x and y
    torch.testing.assert_close(nll, torch.tensor([(ego + neighbour) / (3 * 80)]))


def test_gradients_reach_every_parameter(batch):
    torch.manual_seed(0)
    model = build_model("tiny")
    per_scenario_loss(model(batch), batch).total.mean().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing


def test_loss_accepts_a_hand_built_output():
    batch = random_batch(2, seed=9)
    out = PlannerOutput(
        trajectories=(torch.zeros(2, 11, 6, 80, 4),), scores=(torch.zeros(2, 11, 6),),
        plan=batch.ego_future.clone(), controls=torch.zeros(2, 80, 2),
    )
    terms = per_scenario_loss(out, batch)
    assert torch.equal(terms.planning, torch.zeros(2))


def test_ego_prediction_nll_by_hand_is_the_egos_share_of_every_level():
    """The hand case's two levels: the ego's slots only ((0.5 m off, log sigma 0) and (exact, log
    sigma 0.5)), each / (A x T) as in the training loss; the neighbour's exact-but-uncertain slots
    and the absent agent's garbage leave it unchanged."""
    batch = hand_case()
    A, M, T = 3, 2, 80
    levels = []
    for ego_xy, ego_log_sigma in ((2.5, 0.0), (2.0, 0.5)):
        traj = torch.zeros(1, A, M, T, 4)
        traj[0, 0, 0, :, :2], traj[0, 0, 0, :, 2:] = ego_xy, ego_log_sigma  # best ego mode
        traj[0, 0, 1, :, :2] = 9.0
        traj[0, 1, :, :, :2], traj[0, 1, :, :, 2:] = 1.0, 1.0  # neighbour: exact, log sigma 1
        traj[0, 2] = 123.0  # absent agent
        levels.append(traj)
    out = PlannerOutput(trajectories=tuple(levels), scores=(torch.zeros(1, A, M),) * 2,
                        plan=batch.ego_future.clone(), controls=torch.zeros(1, T, 2))
    level_0 = T * 0.5 * (0.5**2 + 0.5**2)
    level_1 = T * (0.5 + 0.5)  # zero residual, log sigma 0.5 in x and y
    torch.testing.assert_close(ego_prediction_nll(out, batch), torch.tensor([(level_0 + level_1) / (A * T)]))
    # ... and it is the whole prediction NLL once the neighbour is gone
    batch.neighbors_valid[:] = False
    total = sum(per_scenario_loss(out, batch).prediction_nll)
    torch.testing.assert_close(ego_prediction_nll(out, batch), total)
