"""The reference planners (``planner.baselines``) against hand-computed values on constructed scenes."""

from __future__ import annotations

import numpy as np
import pytest

from gradcurriculum.closedloop import ConstantAccelerationPlanner, ConstantVelocityPlanner, RidgePlanner
from gradcurriculum.planner.baselines import (
    LAMBDAS,
    RidgeModel,
    baseline_output,
    choose_prediction_anchor,
    constant_acceleration_plan,
    constant_velocity_plan,
    fit_ridge,
    fit_ridge_on_split,
    neighbor_constant_acceleration,
    neighbor_constant_velocity,
    prediction_function,
)
from gradcurriculum.planner.metrics import per_scenario_metrics
from gradcurriculum.planner.testing import random_batch
from gradcurriculum.scenario.batch import ScenarioBatch
from gradcurriculum.scenario.contract import NUM_PAST, empty_sample
from gradcurriculum.scenario.store import ScenarioStore, write_store
from scenes import make_items

T_S = 0.1 * np.arange(1, 81)  # [s] the 80 future steps, written out here rather than taken from the code


def ego_scene(vx=10.0, vy=0.0, accel=0.0, yaw_rate=0.0, n=1) -> dict[str, np.ndarray]:
    """``n`` copies of an empty scene whose ego has the given present velocity (body frame), longitudinal
    acceleration and a past heading that turned at ``yaw_rate`` [rad/s] (heading 0 now)."""
    s = empty_sample()
    past_t = 0.1 * (np.arange(NUM_PAST) - (NUM_PAST - 1))  # [s], 0 now
    s["ego_past"][:, 2] = yaw_rate * past_t
    s["ego_past"][-1, 3:6] = (vx, vy, accel)
    return {k: np.repeat(v[None], n, axis=0) for k, v in s.items()}


# --- constant velocity -------------------------------------------------------------------------


def test_constant_velocity_is_the_present_velocity_times_t():
    plan = constant_velocity_plan(ego_scene(10.0, 0.0))[0]
    np.testing.assert_allclose(plan[:, 0], 10.0 * T_S, atol=1e-9)
    np.testing.assert_allclose(plan[:, 1:], 0.0, atol=1e-12)
    assert plan[-1, 0] == pytest.approx(80.0)
    plan = constant_velocity_plan(ego_scene(3.0, 4.0))[0]  # 5 m/s along atan2(4, 3)
    np.testing.assert_allclose(plan[:, :2], np.stack([3.0 * T_S, 4.0 * T_S], -1), atol=1e-6)
    np.testing.assert_allclose(plan[:, 2], np.arctan2(4.0, 3.0), atol=1e-7)
    assert constant_velocity_plan(ego_scene(0.05, 0.05))[0, :, 2].tolist() == [0.0] * 80, "standing: heading kept"


def test_closed_loop_planners_plan_what_the_baselines_plan():
    batch = random_batch(6, seed=3)
    arrays = {k: v.numpy() for k, v in batch.items() if k != "index"}
    np.testing.assert_array_equal(ConstantVelocityPlanner().plan(batch), constant_velocity_plan(arrays))
    np.testing.assert_array_equal(ConstantAccelerationPlanner().plan(batch), constant_acceleration_plan(arrays))
    vx = arrays["ego_past"][:, -1, 3].astype(np.float64)  # random_batch: present velocity (v, 0)
    np.testing.assert_allclose(ConstantVelocityPlanner().plan(batch)[..., 0], vx[:, None] * T_S, rtol=1e-12)


# --- constant acceleration ---------------------------------------------------------------------


def test_constant_acceleration_brakes_to_a_stop_and_stays():
    plan = constant_acceleration_plan(ego_scene(5.0, accel=-2.0))[0]  # stops at 2.5 s after 5*2.5 - 2.5^2 m
    assert plan[9, 0] == pytest.approx(5.0 * 1.0 - 1.0)  # t = 1 s: v0 t - t^2
    assert plan[24, 0] == pytest.approx(6.25)  # t = 2.5 s
    np.testing.assert_allclose(plan[24:, 0], 6.25, atol=1e-9)  # and stays: no reversing
    assert np.all(np.diff(plan[:, 0]) >= 0)
    np.testing.assert_allclose(plan[:, 1:], 0.0, atol=1e-12)


def test_constant_acceleration_speeds_up_and_clips_the_measured_acceleration():
    assert constant_acceleration_plan(ego_scene(5.0, accel=1.0))[0, -1, 0] == pytest.approx(5 * 8 + 0.5 * 64)
    # 9 m/s^2 is beyond the 5 m/s^2 clip: x(8 s) = 5 * 8 + 0.5 * 5 * 8^2
    assert constant_acceleration_plan(ego_scene(5.0, accel=9.0))[0, -1, 0] == pytest.approx(200.0)


def test_constant_yaw_rate_drives_the_circle():
    v, w = 10.0, 0.5  # radius 20 m
    plan = constant_acceleration_plan(ego_scene(v, yaw_rate=w))[0]
    r = v / w
    np.testing.assert_allclose(plan[:, 0], r * np.sin(w * T_S), atol=1e-4)
    np.testing.assert_allclose(plan[:, 1], r * (1 - np.cos(w * T_S)), atol=1e-4)
    np.testing.assert_allclose(np.hypot(plan[:, 0], plan[:, 1] - r), r, atol=1e-4)  # on the circle
    heading = (w * T_S + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(plan[:, 2], heading, atol=1e-5)


def test_a_car_that_stops_while_turning_stops_turning():
    plan = constant_acceleration_plan(ego_scene(2.0, accel=-1.0, yaw_rate=0.2))[0]  # stops at 2 s
    np.testing.assert_allclose(plan[19:, 2], 0.2 * 2.0, atol=1e-5)
    np.testing.assert_allclose(plan[19:, :2], np.broadcast_to(plan[19, :2], (61, 2)), atol=1e-12)
    steps = np.hypot(*np.diff(plan[:20, :2], axis=0, prepend=0.0).T)  # chords, each a little under its arc
    assert 1.99 < steps.sum() <= 2.0  # path length v0^2 / (2 |a|) = 2 m


# --- neighbours and the metric code ---------------------------------------------------------------


def test_neighbour_constant_velocity_is_p_plus_v_t():
    arrays = ego_scene()
    arrays["neighbors_past"][0, 2, -1, :5] = (20.0, -3.0, 0.3, 4.0, 1.0)  # x, y, heading, vx, vy
    pred = neighbor_constant_velocity(arrays)
    assert pred.shape == (1, 10, 80, 2)
    np.testing.assert_allclose(pred[0, 2], np.stack([20 + 4 * T_S, -3 + 1 * T_S], -1), atol=1e-6)
    np.testing.assert_allclose(pred[0, 0], 0.0)  # an empty slot (masked by the metrics)


def test_neighbour_constant_acceleration_brakes_to_a_stop_along_its_velocity():
    arrays = ego_scene()
    arrays["neighbors_past_valid"][0, :3] = True
    # Slot 1: heading 3-4-5 diagonal, 10 m/s now and 11 m/s 0.5 s before: -2 m/s^2, stops after 5 s, 25 m on.
    arrays["neighbors_past"][0, 1, :, :5] = (4.0, 2.0, 0.0, 11 * 0.6, 11 * 0.8)
    arrays["neighbors_past"][0, 1, -1, :5] = (4.0, 2.0, 0.0, 10 * 0.6, 10 * 0.8)
    # Slot 2: speeding up from 4 to 5 m/s over the window: +2 m/s^2, s = 5 t + t^2.
    arrays["neighbors_past"][0, 2, :, :5] = (0.0, -3.0, 0.0, 4.0, 0.0)
    arrays["neighbors_past"][0, 2, -1, :5] = (0.0, -3.0, 0.0, 5.0, 0.0)
    pred = neighbor_constant_acceleration(arrays)
    assert pred.shape == (1, 10, 80, 2)
    s1 = np.where(T_S < 5.0, 10 * T_S - T_S**2, 25.0)  # (T,) [m] path length of slot 1
    np.testing.assert_allclose(pred[0, 1], np.stack([4 + 0.6 * s1, 2 + 0.8 * s1], -1), atol=1e-6)
    np.testing.assert_allclose(pred[0, 2], np.stack([5 * T_S + T_S**2, np.full(80, -3.0)], -1), atol=1e-6)
    # Without the frame 0.5 s before, it is constant velocity.
    arrays["neighbors_past_valid"][0, 1, -6] = False
    np.testing.assert_allclose(neighbor_constant_acceleration(arrays)[0, 1], neighbor_constant_velocity(arrays)[0, 1])
    assert prediction_function("constant_acceleration") is neighbor_constant_acceleration
    assert prediction_function("ridge") is prediction_function("constant_velocity") is neighbor_constant_velocity


def accelerating_neighbour(future_speed) -> dict[str, np.ndarray]:
    """A scene whose neighbour 0 drives along +x at 4 m/s until 0.5 s ago and 5 m/s now (+2 m/s^2
    measured), then at ``future_speed(t)`` [m/s] over the 80 future steps."""
    s = ego_scene()
    s = {k: v[0] for k, v in s.items()}
    s["neighbors_past_valid"][0] = True
    s["neighbors_past"][0, :, :5] = (10.0, 0.0, 0.0, 4.0, 0.0)
    s["neighbors_past"][0, -1, :5] = (10.0, 0.0, 0.0, 5.0, 0.0)
    x = 10.0 + np.cumsum(0.1 * future_speed(T_S))  # [m] rectangle rule, step by step
    s["neighbors_future"][0, :, 0] = x
    s["neighbors_future_valid"][0] = True
    return s


def anchor_store(path, futures: dict[str, int]):
    """A store of ``accelerating_neighbour`` scenes: {split: kind} with kind 'held' (speeds up for 1 s,
    then cruises), 'constant' (keeps accelerating) or 'cruise' (back to 4 m/s at once)."""
    speeds = {"held": lambda t: np.minimum(5 + 2 * t, 7.0), "constant": lambda t: 5 + 2 * t,
              "cruise": lambda t: np.full_like(t, 5.0)}
    items = []
    for split, (kind, n) in futures.items():
        for i in range(n):
            items.append((accelerating_neighbour(speeds[kind]), {
                "scenario_id": f"m_{split}{i:04d}", "source": "test", "map_name": "m", "scenario_type": kind,
                "split": split, "token": f"{split}{i}", "group": f"{split}{i}"}))
    return ScenarioStore(write_store(path, items))


@pytest.mark.parametrize("kind, expected", [("held", "held_acceleration"), ("constant", "constant_acceleration"),
                                            ("cruise", "constant_velocity")])
def test_auto_prediction_anchor_is_the_extrapolation_that_fits_the_training_split(tmp_path, kind, expected):
    # The validation split holds the other kind, many times over: only the training split decides.
    other = "cruise" if kind != "cruise" else "constant"
    store = anchor_store(tmp_path / "s", {"train": (kind, 3), "val": (other, 9)})
    choice, ades = choose_prediction_anchor(store, "train")
    assert choice == expected and min(ades, key=ades.get) == expected
    assert set(ades) == {"constant_velocity", "constant_acceleration", "held_acceleration"}
    assert choose_prediction_anchor(store, "val")[0] != expected


def test_auto_prediction_anchor_needs_a_valid_neighbour_future(tmp_path):
    s = {k: v[0] for k, v in ego_scene().items()}  # no neighbour at all
    store = ScenarioStore(write_store(tmp_path / "empty", [(s, {
        "scenario_id": "m_0", "source": "test", "map_name": "m", "scenario_type": "a", "split": "train",
        "token": "0", "group": "0"})]))
    with pytest.raises(ValueError, match="prediction_anchor=auto.*'train'.*empty.*no valid future step"):
        choose_prediction_anchor(store, "train")


def test_metric_code_on_a_baseline_output_gives_the_hand_computed_errors():
    arrays = ego_scene(10.0, 0.0)
    arrays["ego_future"][0] = np.stack([10 * T_S, 0.5 * T_S, np.full(80, 0.1)], -1)  # drifts left 0.5 m/s
    arrays["neighbors_past"][0, 0, :, :5] = (20.0, 3.0, 0.0, 5.0, 0.0)
    arrays["neighbors_valid"][0, 0] = True
    arrays["neighbors_past_valid"][0, 0] = True
    arrays["neighbors_future"][0, 0, :, :2] = np.stack([20 + 5 * T_S, 3 + 2.0 + 0 * T_S], -1)  # 2 m off the line
    arrays["neighbors_future_valid"][0, 0, :40] = True  # observed for the first 4 s only
    batch = ScenarioBatch.from_numpy(arrays, np.arange(1))
    m = per_scenario_metrics(baseline_output(arrays, constant_velocity_plan(arrays)), batch)
    assert m["plan_ade"].item() == pytest.approx(0.5 * T_S.mean(), rel=1e-6)  # 0.5 * 4.05 m
    assert m["plan_fde"].item() == pytest.approx(4.0, rel=1e-6)
    assert m["plan_ahe"].item() == pytest.approx(0.1, rel=1e-6)
    assert m["pred_ade_top"].item() == pytest.approx(2.0, rel=1e-6)
    assert m["pred_ade_oracle"].item() == pytest.approx(2.0, rel=1e-6)
    assert m["pred_ade_release"].item() == pytest.approx(2.0 * 40 / 80, rel=1e-6)  # absent steps count as 0
    assert m["pred_count"].item() == 1 and m["pred_fde_count"].item() == 0  # not observed at 8 s


# --- the ridge ---------------------------------------------------------------------------------------


def ridge_scenes(n: int, seed: int, noise_m: float = 0.0, signal: float = 0.5) -> tuple[dict, np.ndarray]:
    """Scenes whose ego future is constant velocity (vx, 0) plus a lateral drift ``signal * t * g`` that is
    linear in one feature (g = y of the first route point), plus iid noise; neighbours' present states are
    random distractors. Returns (arrays, g)."""
    rng = np.random.default_rng(seed)
    arrays = ego_scene(n=n)
    vx = rng.uniform(5.0, 15.0, n)
    arrays["ego_past"][:, -1, 3] = vx
    g = rng.normal(0.0, 1.0, n)
    arrays["route_lanes"][:, 0, 0, 1] = g
    arrays["route_lanes_valid"][:, 0, 0] = True
    arrays["neighbors_past"][:, :, -1, :5] = rng.normal(0.0, 10.0, (n, 20, 5))
    arrays["neighbors_valid"][:] = True
    future = arrays["ego_future"]
    future[..., 0] = vx[:, None] * T_S
    future[..., 1] = signal * T_S[None, :] * g[:, None] + rng.normal(0.0, noise_m, (n, 80)) * (noise_m > 0)
    return arrays, g


def test_ridge_recovers_a_planted_linear_residual():
    train, _ = ridge_scenes(600, seed=0)
    test, g = ridge_scenes(200, seed=1)
    model = fit_ridge(train)
    plan = model.predict(test)
    ridge_ade = np.hypot(*(plan[..., :2] - test["ego_future"][..., :2]).transpose(2, 0, 1)).mean()
    cv_ade = (0.5 * T_S[None, :] * np.abs(g[:, None])).mean()  # constant velocity misses the whole drift
    assert cv_ade > 1.0
    assert ridge_ade < 0.05 * cv_ade, (ridge_ade, cv_ade)
    assert model.lam in LAMBDAS and model.lam <= 0.1
    assert model.num_train == 600 and set(model.cv_plan_ade) == set(LAMBDAS)


def test_ridge_picks_a_large_lambda_for_a_pure_noise_target():
    arrays, _ = ridge_scenes(200, seed=2, noise_m=50.0, signal=0.0)
    model = fit_ridge(arrays)
    assert model.lam in LAMBDAS and model.lam >= 100.0, model.cv_plan_ade
    assert min(model.cv_plan_ade, key=model.cv_plan_ade.get) == model.lam


def test_ridge_save_load_roundtrip_and_bad_files(tmp_path):
    model = fit_ridge(ridge_scenes(60, seed=3)[0])
    back = RidgeModel.load(model.save(tmp_path / "ridge.npz"))
    test, _ = ridge_scenes(5, seed=4)
    np.testing.assert_array_equal(back.predict(test), model.predict(test))
    assert back.lam == model.lam and back.cv_plan_ade == model.cv_plan_ade and back.num_train == 60
    np.testing.assert_array_equal(RidgePlanner(back).plan(ScenarioBatch.from_numpy(test, np.arange(5))),
                                  model.predict(test))
    np.save(tmp_path / "one.npy", np.zeros(3))
    with pytest.raises(ValueError, match=r"one\.npy: not a ridge baseline file"):
        RidgeModel.load(tmp_path / "one.npy")
    np.savez(tmp_path / "other.npz", mean=np.zeros(3))
    with pytest.raises(ValueError, match=r"other\.npz: not a ridge baseline file \(missing cv_lambdas"):
        RidgeModel.load(tmp_path / "other.npz")


def _items_with(items, split, change):
    """Copies of ``items`` with ``change(sample)`` applied to every sample of ``split``."""
    out = []
    for sample, meta in items:
        sample = {k: v.copy() for k, v in sample.items()}
        if meta["split"] == split:
            change(sample)
        out.append((sample, meta))
    return out


def test_the_ridge_is_fitted_on_the_training_split_only(tmp_path):
    from gradcurriculum.training.evaluate import evaluate_baselines

    items = make_items(12, seed=1) + make_items(4, seed=2, split="val")

    def bend(sample):
        sample["ego_future"][:, 1] += np.linspace(0, 3, 80, dtype=np.float32)
        sample["neighbors_future"][..., 0] -= 1.0

    stores = {"a": items, "val changed": _items_with(items, "val", bend),
              "train changed": _items_with(items, "train", bend)}
    fits, infos = {}, {}
    for name, its in stores.items():
        store = ScenarioStore(write_store(tmp_path / name.replace(" ", "_"), its))
        fits[name] = fit_ridge_on_split(store, "train")
        infos[name] = evaluate_baselines(store)[1]["ridge"]
    for part in ("weights", "intercept", "mean", "scale"):
        np.testing.assert_array_equal(getattr(fits["a"], part), getattr(fits["val changed"], part))
    assert infos["a"]["cv_plan_ade"] == infos["val changed"]["cv_plan_ade"]
    assert not np.array_equal(fits["a"].intercept, fits["train changed"].intercept)
    assert infos["a"]["cv_plan_ade"] != infos["train changed"]["cv_plan_ade"]
    assert fits["a"].num_train == 12


def test_a_store_without_a_training_split_gets_the_unfitted_baselines(tmp_path):
    from gradcurriculum.training.evaluate import evaluate_baselines

    store = ScenarioStore(write_store(tmp_path / "val_only", make_items(4, seed=2, split="val")))
    results, info = evaluate_baselines(store)
    assert set(results) == {"constant_velocity", "constant_acceleration", "route_following"}
    assert "has 0 scenarios" in info["skipped"]["ridge"] and "train" in info["skipped"]["ridge"]
    # the straight_scene ego drives at constant velocity: the CV baseline is exact up to float32
    assert results["constant_velocity"]["plan_ade"] < 1e-3 and results["constant_velocity"]["num_scenarios"] == 4
