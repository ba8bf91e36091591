"""The ego-frame feature builder: frames, channels, selection, resampling, validity."""

import numpy as np
import pytest

from gradcurriculum.scenario.contract import FIELDS, NUM_LANES, validate_sample
from gradcurriculum.scenario.features import EgoFrame, extract_features, select_and_resample, wrap_angle
from scenes import straight_scene


@pytest.fixture
def scene():
    return straight_scene(np.random.default_rng(0))


def test_sample_meets_contract(scene):
    s = extract_features(scene)
    validate_sample(s)
    assert set(s) == {f.name for f in FIELDS}


def test_ego_frame_origin_and_body_velocities(scene):
    s = extract_features(scene)
    np.testing.assert_allclose(s["ego_past"][-1], [0, 0, 0, 8.0, 0, 0, 0], atol=1e-5)
    # 2 s of history at 8 m/s straight ahead: the oldest frame is 16 m behind.
    np.testing.assert_allclose(s["ego_past"][0, :3], [-16.0, 0, 0], atol=1e-4)
    np.testing.assert_allclose(s["ego_future"][-1], [64.0, 0, 0], atol=1e-4)
    np.testing.assert_allclose(s["ego_future"][0], [0.8, 0, 0], atol=1e-5)


def test_float64_transform_keeps_centimetres_at_utm_offsets():
    # At x ~ 5e5 m float32 spacing is 3-6 cm; the transform must happen in float64.
    rng = np.random.default_rng(3)
    s = extract_features(straight_scene(rng, origin=(712_345.678, 5_321_987.654), heading=1.234, ego_speed=0.37))
    np.testing.assert_allclose(s["ego_future"][:, 0], 0.037 * np.arange(1, 81), atol=2e-6)
    np.testing.assert_allclose(s["ego_future"][:, 1], 0.0, atol=2e-6)


def test_neighbours_sorted_typed_and_masked(scene):
    s = extract_features(scene)
    nb, valid = s["neighbors_past"], s["neighbors_valid"]
    k = int(valid.sum())
    assert k == 6 and valid[:k].all() and not valid[k:].any()
    d = np.hypot(nb[:k, -1, 0], nb[:k, -1, 1])
    assert np.all(np.diff(d) >= 0), "neighbours must be sorted by present distance"
    assert np.all(nb[k:] == 0) and np.all(s["neighbors_future"][k:] == 0)
    assert np.all(nb[:k, :, 8:11].sum(-1) == 1), "type one-hot"
    lateral = np.sort(np.abs(nb[:k, -1, 1]))
    assert set(np.round(lateral, 3)) <= {3.5, 7.0}
    np.testing.assert_allclose(nb[:k, :, 6:8], np.tile([4.5, 1.9], (k, 21, 1)))


def test_late_appearing_agent_is_filled_and_marked(scene):
    # Agent 0 of the scene is observed from global step 15; the present is step 20.
    s = extract_features(scene)
    frame = EgoFrame(*scene.ego_pose[20])
    x0 = frame.points(scene.agent_pose[0, 20, :2])
    slot = int(np.argmin(np.hypot(*(s["neighbors_past"][:6, -1, :2] - x0).T)))
    pv = s["neighbors_past_valid"][slot]
    assert pv.sum() == 6 and pv[-6:].all()
    first = s["neighbors_past"][slot, 15]
    assert np.all(s["neighbors_past"][slot, :15, :5] == first[:5]), "frames before first observation copy it"


def test_departing_agent_future_mask_and_zeros(scene):
    s = extract_features(scene)
    counts = s["neighbors_future_valid"].sum(1)
    assert sorted(counts[:6].tolist()) == [40, 80, 80, 80, 80, 80]
    slot = int(np.argmin(counts[:6]))
    assert np.all(s["neighbors_future"][slot, 40:] == 0)
    assert np.all(s["neighbors_future"][slot, :40, 0] != 0)


def test_lanes_within_radius_nearest_first_with_lights(scene):
    s = extract_features(scene)
    elements = s["lanes_valid"].any(-1)
    assert elements.sum() == 4, "the lane 200 m to the side is outside the 60 m radius"
    np.testing.assert_allclose(s["lanes"][0, :, 1], 0.0, atol=1e-4)  # ego lane first
    assert s["lanes"][0, 0, 3:].tolist() == [0, 0, 1, 0], "ego lane is red"
    assert s["lanes"][1, 0, 3:].tolist() == [1, 0, 0, 0], "lane at -3.5 m is green"
    assert np.all(s["lanes"][~elements] == 0)
    assert s["crosswalks_valid"].any(-1).sum() == 2
    assert s["route_lanes_valid"].any(-1).sum() == 1


def test_resampling_preserves_end_points_and_interpolates_over_index():
    line = np.array([[0.0, 0.0], [1.0, 0.0], [11.0, 0.0]])  # uneven spacing
    pts, order = select_and_resample([line], EgoFrame(0, 0, 0), 5, 5, 60.0)
    assert order.tolist() == [0]
    # Over the point index: 5 targets at index 0, .5, 1, 1.5, 2 -> x = 0, .5, 1, 6, 11.
    np.testing.assert_allclose(pts[0, :, 0], [0, 0.5, 1, 6, 11])


def test_max_count_keeps_nearest():
    lines = [np.array([[d, -1.0], [d, 1.0]]) for d in range(50, 0, -1)]
    pts, order = select_and_resample(lines, EgoFrame(0, 0, 0), NUM_LANES, 10, 60.0)
    assert len(order) == NUM_LANES
    np.testing.assert_allclose(pts[:, 0, 0], np.arange(1, NUM_LANES + 1))


def test_wrap_angle_range():
    a = wrap_angle(np.array([np.pi, -np.pi, 3 * np.pi, 0.1 - 2 * np.pi]))
    assert np.all(a >= -np.pi) and np.all(a < np.pi)
    np.testing.assert_allclose(a, [-np.pi, -np.pi, -np.pi, 0.1])
