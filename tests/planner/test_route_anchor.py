"""plan_anchor=route: curvatures that turn the ego onto its route, by hand on constructed routes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gradcurriculum.planner import build_model
from gradcurriculum.planner.config import ROUTE_STEER_STEPS, PlannerConfig
from gradcurriculum.planner.planning_head import (
    MAX_ACCEL_MPS2,
    MAX_CURVATURE_PER_M,
    route_curvature,
    unicycle_rollout,
)
from gradcurriculum.scenario.contract import DT_S, NUM_FUTURE

T = NUM_FUTURE


def straight_route(heading: float = 0.0, n: int = 200, start_m: float = -20.0, step_m: float = 1.0):
    """(1, 1, n, 3) a straight route through the origin, heading ``heading``, and its (1, 1, n) validity."""
    s = start_m + step_m * torch.arange(n, dtype=torch.float32)
    pts = torch.stack([s * math.cos(heading), s * math.sin(heading), torch.full_like(s, heading)], dim=-1)
    return pts[None, None], torch.ones(1, 1, n, dtype=torch.bool)


def state(yaw=0.0, speed=10.0, accel=0.0, x=0.0, y=0.0):
    return torch.tensor([[x, y, yaw, speed, accel, 0.0]])  # (1, 6)


def test_on_its_route_the_ego_holds_a_straight_line():
    route, valid = straight_route()
    k = route_curvature(state(), torch.zeros(1), route, valid, tau_s=0.5, horizon=T)
    assert k.shape == (1, T) and k.abs().max() == 0.0


def test_the_anchor_aims_ahead_on_the_lane_and_comes_back_to_it():
    # A straight route along x, the ego at 10 m/s: the aim is the nearest route point moved 5 m
    # (10 m/s x 0.5 s) along the lane; curvature = heading error to the aim / (speed x tau).
    route, valid = straight_route()
    tau = 0.5
    turned = route_curvature(state(yaw=0.1), torch.zeros(1), route, valid, tau, T)  # heading 0.1 rad off
    assert turned[0, 0].item() == pytest.approx(-0.1 / (10.0 * tau), rel=1e-4)  # aim (5, 0) dead ahead of the lane
    ego = state(y=1.0)  # 1 m to the left of the lane, parallel to it
    k = route_curvature(ego, torch.zeros(1), route, valid, tau, T)
    # The nearest point is (0, 0), the aim (5, 0): 11 degrees to the right.
    assert k[0, 0].item() == pytest.approx(math.atan2(-1.0, 5.0) / (10.0 * tau), rel=1e-3)
    plan, _ = unicycle_rollout(torch.stack([torch.zeros(1, T), k], dim=-1), ego)
    assert plan[0, -1, 1].abs() < 0.05 and plan[0, -1, 2].abs() < 0.01, "back on the lane, heading along it"
    assert plan[0, :, 1].min() > -0.4, "overshooting the 1 m offset by less than 0.4 m (curvature held 0.5 s)"


def test_far_or_invalid_route_points_steer_nothing():
    route, valid = straight_route(heading=math.pi / 2)  # a route heading north through the origin ...
    far = route.clone()
    far[..., 0] += 6.0  # ... 6 m to the east, beyond the 5 m capture distance, all 80 steps
    slow = state(speed=0.0)  # standing: it stays at the origin
    assert route_curvature(slow, torch.zeros(1), far, valid, 0.5, T).abs().max() == 0.0
    assert route_curvature(slow, torch.zeros(1), route, torch.zeros_like(valid), 0.5, T).abs().max() == 0.0
    near = route_curvature(slow, torch.zeros(1), route, valid, 0.5, T)
    assert near[0, 0] == pytest.approx(MAX_CURVATURE_PER_M)  # error pi/2 at (at least) 1 m/s: the limit


def test_the_anchor_follows_a_circular_route():
    # A left turn of radius 20 m tangent to the x axis at the origin (centre (0, 20)); at 5 m/s the
    # 8 s plan covers 40 m, 2 rad of the circle. Holding the present heading would end 17 m off it.
    radius, n = 20.0, 400
    angle = torch.linspace(-0.5, 3.0, n)  # [rad] along the circle, 0 at the origin
    pts = torch.stack([radius * torch.sin(angle), radius - radius * torch.cos(angle), angle], dim=-1)
    route, valid = pts[None, None], torch.ones(1, 1, n, dtype=torch.bool)
    ego = state(speed=5.0)
    k = route_curvature(ego, torch.zeros(1), route, valid, tau_s=0.5, horizon=T)
    controls = torch.stack([torch.zeros(1, T), k], dim=-1)  # (1, T, 2)
    plan, _ = unicycle_rollout(controls, ego)
    off_circle = ((plan[0, :, 0] ** 2 + (plan[0, :, 1] - radius) ** 2).sqrt() - radius).abs()
    assert off_circle.max() < 0.5, "the rolled-out anchor stays on the 20 m circle"
    assert plan[0, -1, 2] == pytest.approx(2.0, abs=0.1)  # turned through 40 m / 20 m = 2 rad
    straight, _ = unicycle_rollout(torch.zeros(1, T, 2), ego)
    assert ((straight[0, -1, 0] ** 2 + (straight[0, -1, 1] - radius) ** 2).sqrt() - radius) > 15.0


def test_an_untrained_route_anchored_head_plans_the_anchor(batch):
    # With the MLP's own offsets zeroed the head's controls are exactly the anchor: the present
    # acceleration's share, and the route curvature computed from the same batch.
    torch.manual_seed(0)
    model = build_model("tiny", plan_anchor="route", plan_anchor_gain=0.75, dropout=0.0).eval()
    torch.nn.init.zeros_(model.planning_head.controls[-1].weight)
    with torch.no_grad():
        out = model(batch)
        scene = model.encoder(batch)
    accel = 0.75 * scene.ego_state[:, 4].clamp(-MAX_ACCEL_MPS2, MAX_ACCEL_MPS2)  # (B,)
    expected_k = route_curvature(scene.ego_state, accel, scene.route_lanes, scene.route_valid, 0.5, T)
    torch.testing.assert_close(out.controls[..., 1], expected_k)
    torch.testing.assert_close(out.controls[..., 0], accel[:, None].expand(-1, T))
    assert out.controls[..., 1].abs().max() > 0, "the test batch has routes to turn onto"
    plain = build_model("tiny", plan_anchor="acceleration", plan_anchor_gain=0.75, dropout=0.0).eval()
    plain.load_state_dict(model.state_dict())
    with torch.no_grad():
        assert plain(batch).controls[..., 1].abs().max() == 0.0  # the acceleration anchor holds no curvature


def test_route_anchor_options_are_checked():
    with pytest.raises(ValueError, match="plan_anchor_curvature_gain"):
        build_model("tiny", plan_anchor="route", plan_anchor_curvature_gain=0.5)
    period_s = ROUTE_STEER_STEPS * DT_S  # a time constant below the steering period overshoots each aim
    with pytest.raises(ValueError, match="plan_anchor_route_tau_s"):
        build_model("tiny", plan_anchor="route", plan_anchor_route_tau_s=period_s - 0.01)
    with pytest.raises(ValueError, match="tau_s"):
        route_curvature(torch.zeros(1, 6), torch.zeros(1), *straight_route(), tau_s=period_s - 0.01, horizon=T)
    assert PlannerConfig(plan_anchor="route", plan_anchor_route_tau_s=period_s).plan_anchor_route_tau_s == period_s


def test_the_route_following_baseline_is_what_an_untrained_recipe_planner_plans(batch):
    # The baseline (float64, numpy in and out) and the network's anchor (float32) run the same
    # functions, at PlannerConfig's defaults; the closed loop's planner plans the baseline.
    from gradcurriculum.closedloop.planners import RouteFollowingPlanner
    from gradcurriculum.planner.baselines import (
        neighbor_constant_acceleration,
        prediction_function,
        route_following_plan,
    )

    torch.manual_seed(0)
    model = build_model("tiny", plan_anchor="route", dropout=0.0).eval()
    torch.nn.init.zeros_(model.planning_head.controls[-1].weight)
    arrays = {k: v.numpy() for k, v in batch.items() if k != "index"}
    with torch.no_grad():
        network = model(batch).plan.numpy()
    baseline = route_following_plan(arrays)
    assert baseline.shape == (len(network), T, 3) and baseline.dtype == np.float64
    np.testing.assert_allclose(baseline[..., :2], network[..., :2], atol=2e-3)
    np.testing.assert_array_equal(RouteFollowingPlanner().plan(batch), baseline)
    assert prediction_function("route_following") is neighbor_constant_acceleration
