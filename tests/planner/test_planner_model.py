"""Forward shapes for every preset, masking, the head split, the loop formulation, bf16."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from gradcurriculum.planner import PRESETS, batch_loss, build_model, per_scenario_loss
from gradcurriculum.planner.reference_loop import forward_loop
from gradcurriculum.planner.testing import cast_batch, random_batch


def outputs_of(out) -> list[torch.Tensor]:
    return [*out.trajectories, *out.scores, out.plan, out.controls]


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_output_shapes(preset):
    torch.manual_seed(0)
    model = build_model(preset).eval()
    cfg = model.config
    batch = random_batch(2, seed=3)
    with torch.no_grad():
        out = model(batch)
    A, M, T = cfg.num_agents, cfg.modes, cfg.horizon
    assert out.num_levels == cfg.levels + 1
    for trajectories, scores in zip(out.trajectories, out.scores, strict=True):
        assert trajectories.shape == (2, A, M, T, 4)
        assert scores.shape == (2, A, M)
    assert out.plan.shape == (2, T, 3)
    assert out.controls.shape == (2, T, 2)
    assert all(torch.isfinite(t).all() for t in outputs_of(out))
    assert out.plan[..., 2].abs().max() <= torch.pi


def test_forward_is_forward_head_of_forward_features(tiny, batch):
    with torch.no_grad():
        a = tiny(batch)
        b = tiny.forward_head(tiny.forward_features(batch))
    for x, y in zip(outputs_of(a), outputs_of(b), strict=True):
        assert torch.equal(x, y)


def test_predictions_start_at_each_agents_present_position(batch):
    model = build_model("tiny").eval()
    with torch.no_grad():
        for p in model.decoder.level0.head.trajectory[-1].parameters():
            p.zero_()  # the head now predicts zero displacement
        out = model(batch)
    present = torch.cat([batch.ego_past[:, None, -1, :2], batch.neighbors_past[:, :10, -1, :2]], 1)  # (B, A, 2)
    present = present * torch.cat([torch.ones_like(batch.neighbors_valid[:, :1]), batch.neighbors_valid[:, :10]], 1)[
        ..., None]
    assert torch.allclose(out.trajectories[0][..., :2], present[:, :, None, None, :].expand_as(
        out.trajectories[0][..., :2]))


def scramble_padding(batch, seed: int = 0):
    """Random content (and NaN) wherever a mask says invalid; valid content untouched."""
    g = torch.Generator().manual_seed(seed)

    def fill(x, valid):
        noise = 100 * torch.randn(x.shape, generator=g)
        noise[..., 0] = float("nan")
        while valid.dim() < x.dim():
            valid = valid[..., None]
        return torch.where(valid, x, noise)

    past_valid = batch.neighbors_valid[:, :, None] & batch.neighbors_past_valid
    future_valid = batch.neighbors_valid[:, :, None] & batch.neighbors_future_valid
    return dataclasses.replace(
        batch,
        neighbors_past=fill(batch.neighbors_past, past_valid),
        neighbors_future=fill(batch.neighbors_future, future_valid),
        lanes=fill(batch.lanes, batch.lanes_valid),
        crosswalks=fill(batch.crosswalks, batch.crosswalks_valid),
        route_lanes=fill(batch.route_lanes, batch.route_lanes_valid),
    )


def test_padding_content_changes_nothing(tiny):
    batch = random_batch(6, seed=5)
    assert (~batch.neighbors_valid).any() and (~batch.neighbors_past_valid[batch.neighbors_valid]).any()
    assert (~batch.neighbors_future_valid[batch.neighbors_valid]).any()
    scrambled = scramble_padding(batch)
    with torch.no_grad():
        a, b = tiny(batch), tiny(scrambled)
        la, lb = per_scenario_loss(a, batch), per_scenario_loss(b, scrambled)
    for x, y in zip(outputs_of(a), outputs_of(b), strict=True):
        assert torch.equal(x, y)
    for k, v in la.as_dict().items():
        assert torch.equal(v, lb.as_dict()[k]), k


def test_valid_content_does_change_outputs(tiny, batch):
    lanes = batch.lanes.clone()
    lanes[batch.lanes_valid] += 1.0
    with torch.no_grad():
        a, b = tiny(batch), tiny(dataclasses.replace(batch, lanes=lanes))
    assert not torch.allclose(a.plan, b.plan)


def test_a_neighbour_flagged_invalid_is_ignored(tiny):
    batch = random_batch(1, seed=11)
    batch.neighbors_valid[0, 12:] = False  # hide agents 12.. (not decoded) but keep their content
    hidden = dataclasses.replace(batch, neighbors_past=batch.neighbors_past.clone())
    hidden.neighbors_past[0, 12:] += 5.0
    with torch.no_grad():
        a, b = tiny(batch), tiny(hidden)
    assert torch.equal(a.plan, b.plan)


@pytest.mark.parametrize("preset", ["tiny", "cpu"])
def test_batched_model_equals_the_per_agent_loop(preset):
    torch.manual_seed(0)
    model = build_model(preset).eval().double()
    batch = cast_batch(random_batch(3, seed=2), torch.float64)
    with torch.no_grad():
        a, b = model(batch), forward_loop(model, batch)
    for x, y in zip(outputs_of(a), outputs_of(b), strict=True):
        torch.testing.assert_close(x, y, rtol=1e-9, atol=1e-9)


def test_bf16_autocast_forward_backward_is_finite(batch):
    torch.manual_seed(0)
    model = build_model("tiny")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(batch)
        loss = batch_loss(out, batch)
    assert loss.dtype == torch.float32 and torch.isfinite(loss)
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_training_mode_is_stochastic_and_eval_is_not(batch):
    torch.manual_seed(0)
    model = build_model("tiny")
    with torch.no_grad():
        assert not torch.equal(model(batch).plan, model(batch).plan)
        model.eval()
        assert torch.equal(model(batch).plan, model(batch).plan)
