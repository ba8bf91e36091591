"""The training-recipe options of the network (off in ``paper``) against what their docstrings promise."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from gradcurriculum.config import load_config
from gradcurriculum.experiments.grid import GRID_PRESETS, LEARNING_RECIPE
from gradcurriculum.planner import build_model
from gradcurriculum.planner.config import PRESETS, PlannerConfig, get_preset
from gradcurriculum.planner.decoders import ACCEL_HOLD_S
from gradcurriculum.planner.encoders import HistoryEncoder, PolylineEncoder
from gradcurriculum.planner.planning_head import PlanningHead
from gradcurriculum.scenario.contract import DT_S, NEIGHBOR_PAST_CHANNELS, NUM_PAST
from gradcurriculum.training.module import cosine_factor


def test_paper_preset_and_grid_leave_every_recipe_option_off():
    defaults = PlannerConfig()
    paper = PRESETS["paper"]
    for name in ("input_normalization", "prediction_anchor", "plan_anchor", "curvature_output_scale",
                 "accel_output_scale"):
        assert getattr(paper, name) == getattr(defaults, name)
    assert (paper.input_normalization, paper.prediction_anchor) == (False, "position")
    assert paper.curvature_output_scale == 1.0 and paper.dropout == 0.1
    recipe_keys = {o.split("=")[0] for o in LEARNING_RECIPE}
    assert not recipe_keys & {o.split("=")[0] for o in GRID_PRESETS["paper"]["train"]}
    cfg = load_config("paper", ["data=d", "out=o"])
    assert (cfg.lr_schedule, cfg.plan_loss_weight, cfg.grad_clip, cfg.warmup_steps) == ("step", 1.0, 5.0, 0)


def test_learning_recipe_parses_for_the_cpu_presets():
    for preset in ("demo", "cpu"):
        cfg = load_config("paper", [*GRID_PRESETS[preset]["train"], "data=d", "out=o"])
        assert cfg.lr_schedule == "cosine" and cfg.plan_loss_weight == 3.0
        assert cfg.planner_overrides["prediction_anchor"] == "auto"
        assert cfg.planner_overrides["plan_anchor"] == "route"


def test_input_normalization_divides_each_channel_by_its_documented_scale():
    torch.manual_seed(0)
    norm = HistoryEncoder(NEIGHBOR_PAST_CHANNELS, 8, 1, normalize=True)
    raw = HistoryEncoder(NEIGHBOR_PAST_CHANNELS, 8, 1, normalize=False)
    raw.load_state_dict(norm.state_dict())
    history = torch.randn(3, NUM_PAST, len(NEIGHBOR_PAST_CHANNELS)) * 30
    # x, y / 20 m; vx, vy / 10 m/s; length, width / 5 m; heading, yaw rate and the one-hot unscaled
    divisors = torch.tensor([20.0, 20.0, 1.0, 10.0, 10.0, 1.0, 5.0, 5.0, 1.0, 1.0, 1.0])
    torch.testing.assert_close(norm(history), raw(history / divisors))

    cfg = dataclasses.replace(get_preset("tiny"), dropout=0.0)
    poly_norm = PolylineEncoder(("x", "y", "heading"), 20, dataclasses.replace(cfg, input_normalization=True))
    poly_raw = PolylineEncoder(("x", "y", "heading"), 20, cfg)
    poly_raw.load_state_dict(poly_norm.state_dict())
    points, valid = torch.randn(2, 3, 20, 3) * 40, torch.rand(2, 3, 20) > 0.3
    out_norm, valid_norm = poly_norm(points, valid)
    out_raw, _ = poly_raw(points / torch.tensor([20.0, 20.0, 1.0]), valid)
    torch.testing.assert_close(out_norm, out_raw)


def test_constant_velocity_anchor_starts_every_mode_at_position_plus_velocity_times_t(batch):
    torch.manual_seed(0)
    model = build_model("tiny", prediction_anchor="constant_velocity").eval()
    for head in [model.decoder.level0.head, *(lv.head for lv in model.decoder.levels)]:
        torch.nn.init.zeros_(head.trajectory[-1].weight)  # the head's own offset is then exactly zero
    with torch.no_grad():
        out = model(batch)
    A = model.config.num_agents
    t = DT_S * torch.arange(1, model.config.horizon + 1)
    now = batch.neighbors_past[:, : A - 1, -1]  # (B, n, 11)
    expected = now[:, :, None, :2] + now[:, :, None, 3:5] * t[:, None]  # (B, n, T, 2)
    valid = batch.neighbors_valid[:, : A - 1]
    for trajectories in out.trajectories:  # (B, A, M, T, 4)
        for m in range(model.config.modes):
            torch.testing.assert_close(trajectories[:, 1:, m, :, :2][valid], expected[valid], rtol=1e-5, atol=1e-4)
        ego_now = batch.ego_past[:, -1]
        ego_expected = ego_now[:, None, 3:5] * t[:, None]  # the ego sits at the origin
        torch.testing.assert_close(trajectories[:, 0, 0, :, :2], ego_expected, rtol=1e-5, atol=1e-4)


def test_position_anchor_is_the_paper_present_position(batch):
    torch.manual_seed(0)
    model = build_model("tiny").eval()
    for head in [model.decoder.level0.head, *(lv.head for lv in model.decoder.levels)]:
        torch.nn.init.zeros_(head.trajectory[-1].weight)
        torch.nn.init.zeros_(head.trajectory[-1].bias)
    with torch.no_grad():
        out = model(batch)
    valid = batch.neighbors_valid[:, : model.config.num_predicted]
    here = batch.neighbors_past[:, : model.config.num_predicted, -1, :2]  # (B, n, 2)
    got = out.trajectories[0][:, 1:, 0, -1, :2]  # the last step equals the present position
    torch.testing.assert_close(got[valid], here[valid])


def test_curvature_output_scale_is_the_unit_of_one_output():
    torch.manual_seed(0)
    base = dataclasses.replace(get_preset("tiny"), dropout=0.0)
    scaled = PlanningHead(dataclasses.replace(base, curvature_output_scale=0.01, accel_output_scale=0.5)).eval()
    raw = PlanningHead(base).eval()
    raw.load_state_dict(scaled.state_dict())
    with torch.no_grad():  # the same network with its last layer's rows multiplied by the units
        last = raw.controls[-1]
        unit = torch.tensor([0.5, 0.01]).repeat(base.horizon)  # rows alternate acceleration, curvature
        last.weight.mul_(unit[:, None])
        last.bias.mul_(unit)
    content, route = torch.randn(2, base.modes, base.d_model), torch.randn(2, 10, 50, 3)
    route_valid = torch.ones(2, 10, 50, dtype=torch.bool)
    state = torch.tensor([[0.0, 0.0, 0.0, 8.0], [0.0, 0.0, 0.0, 3.0]])
    plan_s, controls_s = scaled(content, route, route_valid, state)
    plan_r, controls_r = raw(content, route, route_valid, state)
    torch.testing.assert_close(controls_s, controls_r)
    torch.testing.assert_close(plan_s, plan_r)


def test_cosine_schedule_warms_up_linearly_then_decays_to_its_floor():
    cfg = load_config("paper", ["data=d", "out=o", "lr_schedule=cosine", "warmup_steps=4", "min_lr_ratio=0.1"])
    total = 14
    assert [cosine_factor(cfg, s, total) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert cosine_factor(cfg, 4, total) == pytest.approx(1.0)
    assert cosine_factor(cfg, 9, total) == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 0.5)))
    assert cosine_factor(cfg, 14, total) == pytest.approx(0.1)
    assert cosine_factor(cfg, 40, total) == pytest.approx(0.1)  # past the end it stays at the floor


def test_bad_recipe_values_are_refused_with_their_key():
    from gradcurriculum.config import ConfigError

    with pytest.raises(ConfigError, match="plan_loss_weight"):
        load_config("paper", ["data=d", "out=o", "plan_loss_weight=0"])
    with pytest.raises(ConfigError, match="prediction_anchor"):
        load_config("paper", ["data=d", "out=o", "planner_overrides.prediction_anchor=lane"])


def test_prediction_output_scale_is_the_unit_of_the_mean_offsets():
    from gradcurriculum.planner.decoders import GaussianHead

    torch.manual_seed(0)
    base = dataclasses.replace(get_preset("tiny"), dropout=0.0)
    scaled, raw = GaussianHead(dataclasses.replace(base, prediction_output_scale=0.1)), GaussianHead(base)
    raw.load_state_dict(scaled.state_dict())
    with torch.no_grad():  # rows alternate mu_x, mu_y, log sigma_x, log sigma_y per step
        unit = torch.tensor([0.1, 0.1, 1.0, 1.0]).repeat(base.horizon)
        raw.trajectory[-1].weight.mul_(unit[:, None])
        raw.trajectory[-1].bias.mul_(unit)
    content, anchor = torch.randn(2, 3, base.modes, base.d_model), torch.randn(2, 3, base.horizon, 2)
    torch.testing.assert_close(scaled(content, anchor)[0], raw(content, anchor)[0])


def test_plan_anchor_starts_the_plan_at_a_share_of_the_present_acceleration(batch):
    import numpy as np

    from gradcurriculum.planner.planning_head import MAX_ACCEL_MPS2

    # Ego pasts with known motion: straight along x, braking at 1.5 m/s^2, 5 m/s now.
    ego = batch.ego_past.clone()
    t = DT_S * torch.arange(NUM_PAST) - DT_S * (NUM_PAST - 1)  # (Tp,) [s], 0 now
    ego[..., 2], ego[..., 4] = 0.0, 0.0  # heading, vy
    ego[..., 3] = 5.0 - 1.5 * t  # vx [m/s]
    batch = dataclasses.replace(batch, ego_past=ego)
    plans = {}
    for gain in (0.75, 1.0):
        torch.manual_seed(0)
        model = build_model("tiny", plan_anchor="acceleration", plan_anchor_gain=gain, dropout=0.0).eval()
        torch.nn.init.zeros_(model.planning_head.controls[-1].weight)  # the MLP's own offsets are then zero
        with torch.no_grad():
            out = model(batch)
        expected = torch.tensor([-1.5 * gain, 0.0]).expand(len(ego), model.config.horizon, 2)  # no curvature
        torch.testing.assert_close(out.controls, expected, rtol=1e-5, atol=1e-5)
        plans[gain] = out.plan
    # Rolled out (semi-implicit Euler: the speed after each step's acceleration), gain 0.75: the car
    # brakes at 1.125 m/s^2, stops after 4.4 s and stays.
    speed = np.maximum(5.0 - 1.125 * DT_S * np.arange(1, 81), 0.0)
    np.testing.assert_allclose(plans[0.75][0, :, 0].numpy(), np.cumsum(speed * DT_S), atol=1e-4)
    np.testing.assert_allclose(plans[0.75][0, :, 1:].numpy(), 0.0, atol=1e-6)
    assert plans[0.75][0, -1, 0] == pytest.approx(25.0 / 2.25, abs=0.3)  # v0^2 / 2a = 11.1 m
    assert plans[1.0][0, -1, 0] == pytest.approx(25.0 / 3.0, abs=0.3)
    # The default (the paper's) leaves the controls absolute: the same zeroed MLP plans constant speed.
    plain = build_model("tiny", dropout=0.0).eval()
    torch.nn.init.zeros_(plain.planning_head.controls[-1].weight)
    with torch.no_grad():
        assert plain(batch).controls.abs().max() == 0.0
    assert (PRESETS["paper"].plan_anchor, MAX_ACCEL_MPS2) == ("zero", 5.0)


def test_plan_anchor_stays_within_the_control_limits():
    from gradcurriculum.planner.planning_head import anchor_controls

    # (B, 6) x, y, heading, speed, acceleration (beyond the 5 m/s^2 limit), yaw rate
    state = torch.tensor([[0.0, 0.0, 0.0, 10.0, 9.0, 0.1], [0.0, 0.0, 0.0, 0.0, -7.0, 1.0]])
    torch.testing.assert_close(anchor_controls(state, 0.75)[:, 0], torch.tensor([[3.75, 0.0], [-3.75, 0.0]]))
    # Curvature = yaw rate / speed, the speed at least 1 m/s, within the 0.5 1/m limit, times its gain.
    torch.testing.assert_close(anchor_controls(state, 0.75, 0.5)[:, 0], torch.tensor([[3.75, 0.005], [-3.75, 0.25]]))
    with pytest.raises(ValueError, match="plan_anchor"):
        build_model("tiny", plan_anchor="ridge")
    with pytest.raises(ValueError, match="plan_anchor_gain"):
        build_model("tiny", plan_anchor_gain=1.5)
    with pytest.raises(ValueError, match="plan_anchor_curvature_gain"):
        build_model("tiny", plan_anchor_curvature_gain=-0.1)


@pytest.mark.parametrize(("anchor", "hold_s", "other_hold_s"),
                         [("constant_acceleration", None, ACCEL_HOLD_S), ("held_acceleration", ACCEL_HOLD_S, None)])
def test_acceleration_anchors_start_every_mode_where_their_baseline_predicts(batch, anchor, hold_s, other_hold_s):
    """An untrained head (zeroed output layer) on each acceleration anchor predicts every neighbour
    where the matching per-neighbour baseline does (its hold, ``decoders.ACCEL_HOLD_S`` for the held
    one), and not where the other anchor's baseline does."""
    import numpy as np

    from gradcurriculum.planner.baselines import neighbor_constant_acceleration
    from gradcurriculum.scenario.features import ACCEL_WINDOW

    batch.neighbors_past[:, :, -1 - ACCEL_WINDOW, 3:5] *= 0.7  # every neighbour speeds up: the hold matters
    torch.manual_seed(0)
    model = build_model("tiny", prediction_anchor=anchor).eval()
    for head in [model.decoder.level0.head, *(lv.head for lv in model.decoder.levels)]:
        torch.nn.init.zeros_(head.trajectory[-1].weight)
    with torch.no_grad():
        out = model(batch)
    n = model.config.num_predicted
    arrays = {"neighbors_past": batch.neighbors_past.numpy(),
              "neighbors_past_valid": batch.neighbors_past_valid.numpy()}
    expected = torch.from_numpy(neighbor_constant_acceleration(arrays, n, hold_s=hold_s)).float()  # (B, n, T, 2)
    other = torch.from_numpy(neighbor_constant_acceleration(arrays, n, hold_s=other_hold_s)).float()
    valid = batch.neighbors_valid[:, :n]
    assert not np.allclose(expected[valid].numpy(), other[valid].numpy(), atol=1e-2)
    for trajectories in out.trajectories:
        for m in range(model.config.modes):
            torch.testing.assert_close(trajectories[:, 1:, m, :, :2][valid], expected[valid], rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_held_acceleration_path_by_hand(backend):
    """hold 1 s: speeding up at 2 m/s^2 from 10 m/s, then 12 m/s; braking at 2 m/s^2 from 10 m/s,
    then 8 m/s; braking at 4 m/s^2 from 2 m/s halts at 0.5 s and stays (no reversing); a standing
    agent stays. Along-track accelerations come from the velocity 0.5 s earlier (ACCEL_WINDOW)."""
    import numpy as np

    from gradcurriculum.scenario.features import ACCEL_WINDOW, constant_acceleration_path

    window_s = ACCEL_WINDOW * DT_S
    position = np.array([[0.0, 0.0], [5.0, 5.0], [0.0, 0.0], [1.0, 2.0]])
    velocity = np.array([[10.0, 0.0], [0.0, 10.0], [0.0, -2.0], [0.0, 0.0]])  # east, north, south, standing
    accel = np.array([2.0, -2.0, -4.0, 0.0])  # along track [m/s^2]
    before = velocity - accel[:, None] * window_s * np.array([[1, 0], [0, 1], [0, -1], [1, 0]])
    times = np.array([0.5, 1.0, 3.0])
    expected_dist = np.array([[5.25, 11.0, 35.0],  # 10 t + t^2 up to 1 s, then 11 + 12 (t - 1)
                              [4.75, 9.0, 25.0],  # 10 t - t^2 up to 1 s, then 9 + 8 (t - 1)
                              [0.5, 0.5, 0.5],  # halts after 2 * 0.5 - 2 * 0.25 = 0.5 m
                              [0.0, 0.0, 0.0]])
    direction = np.array([[1, 0], [0, 1], [0, -1], [0, 0]], dtype=float)
    expected = position[:, None] + direction[:, None] * expected_dist[..., None]  # (4, 3, 2)
    args = (position, velocity, before, times)
    if backend == "torch":
        args = tuple(torch.from_numpy(a) for a in args)
    got = constant_acceleration_path(*args, hold_s=1.0)
    np.testing.assert_allclose(np.asarray(got), expected, atol=1e-9)
    # up to its hold the path is the plain constant-acceleration one
    plain = constant_acceleration_path(*args)
    np.testing.assert_allclose(np.asarray(plain)[:2, :2], expected[:2, :2], atol=1e-9)
    assert abs(float(plain[0, 2, 0]) - (10 * 3 + 9)) < 1e-9  # held forever: 10 t + t^2 at 3 s
