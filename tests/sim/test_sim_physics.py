"""Physical plausibility of every family: limits, no collisions, red lights, lane keeping, smoothness."""

from __future__ import annotations

import numpy as np
import pytest
from simchecks import (
    box_corners,
    boxes_overlap,
    kinematic_violations,
    overlaps,
    point_polyline_distance,
    red_light_crossings,
)

from gradcurriculum.scenario.contract import RED, VEHICLE
from gradcurriculum.scenario.features import extract_features
from gradcurriculum.sim.families import FAMILIES
from gradcurriculum.sim.world import DT_REC

FAMILY_NAMES = sorted(FAMILIES)


def test_box_overlap_helper_knows_the_answer():
    c = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 2.5], [4.0, 3.5], [3.0, 2.0]])
    h = np.array([0.0, 0.0, 0.0, np.pi / 4, np.pi / 4])
    boxes = box_corners(c, h, np.full(5, 4.5), np.full(5, 2.0))
    assert boxes_overlap(boxes[0], boxes[1])  # 0.5 m overlap end to end
    assert not boxes_overlap(boxes[0], boxes[2])  # side by side, 0.5 m apart
    assert not boxes_overlap(boxes[0], boxes[3])  # rotated neighbour clear of the corner
    assert boxes_overlap(boxes[0], boxes[4])  # rotated, one corner inside


@pytest.mark.parametrize("family", FAMILY_NAMES)
def test_kinematic_limits(rollouts, family):
    for k, ro in enumerate(rollouts[family]):
        assert not kinematic_violations(ro), (family, k, kinematic_violations(ro))


@pytest.mark.parametrize("family", FAMILY_NAMES)
def test_no_collisions(rollouts, family):
    for k, ro in enumerate(rollouts[family]):
        hits = overlaps(ro)
        assert not hits, f"{family}[{k}]: boxes overlap (agent, agent, frame) {hits[:5]}"


@pytest.mark.parametrize("family", FAMILY_NAMES)
def test_nobody_runs_a_red_light(rollouts, family):
    for k, ro in enumerate(rollouts[family]):
        assert not red_light_crossings(ro), (family, k, red_light_crossings(ro))


def test_vehicles_do_stop_at_red(rollouts):
    """Someone arrives at a red light in most intersection scenes, and waits before the line."""
    waited = 0
    for family in ("stationary_in_traffic", "stopping_at_traffic_light_with_lead",
                   "starting_straight_traffic_light_intersection_traversal"):
        for ro in rollouts[family]:
            stop = ro.spec.net.route_stop_s[ro.route]  # (N, T)
            front = ro.s + ro.front[:, None]
            at_line = (ro.kind[:, None] == VEHICLE) & ro.alive & (ro.lights == RED) & \
                (stop - front < 3.0) & (stop - front > -0.3) & (ro.speed < 0.3)
            waited += at_line.any()
            assert np.all(front[at_line] <= stop[at_line] + 0.3)
    assert waited >= 0.8 * 3 * len(rollouts["stationary_in_traffic"])


@pytest.mark.parametrize("family", FAMILY_NAMES)
def test_ego_keeps_to_its_route(rollouts, family):
    """The ego's rear axle stays on a route-lane centreline, except while changing lanes by design."""
    for k, ro in enumerate(rollouts[family]):
        sc = ro.scene
        d = point_polyline_distance(sc.ego_pose[:, :2], sc.route_lanes)
        limit = np.where(ro.changing[0], ro.spec.net.lane_width / 2 + 0.3, 0.25)
        assert np.all(d <= limit), f"{family}[{k}]: {d.max():.2f} m off the route lanes"
        if family not in ("changing_lane_in_traffic",):
            assert not ro.changing[0].any()


@pytest.mark.parametrize("family", FAMILY_NAMES)
def test_ego_future_is_smooth(rollouts, family):
    for k, ro in enumerate(rollouts[family]):
        fut = extract_features(ro.scene)["ego_future"].astype(np.float64)
        xy = np.concatenate([np.zeros((1, 2)), fut[:, :2]])  # from the present (origin)
        step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        assert step.max() <= 25.0 * DT_REC + 1e-3, (family, k, "teleport", step.max())
        jerk2 = np.linalg.norm(np.diff(xy, 2, axis=0), axis=1)  # |a| dt^2
        assert jerk2.max() <= 8.0 * DT_REC ** 2 + 1e-3, (family, k, "acceleration", jerk2.max() / DT_REC ** 2)
        dh = np.abs(np.diff(np.concatenate([[0.0], np.unwrap(fut[:, 2])])))
        assert dh.max() <= 1.0 * DT_REC + 1e-3, (family, k, "yaw rate", dh.max() / DT_REC)


def test_measurement_noise_is_small_and_only_on_agents(rollouts):
    """The scene's agents carry tracker noise (cm-level); the ego is the clean expert trajectory."""
    ro = rollouts["following_lane_with_lead"][0]
    sc, spec = ro.scene, ro.spec
    gx, gy, rot = spec.pose
    c, s = np.cos(rot), np.sin(rot)
    ego_local = (sc.ego_pose[:, :2] - [gx, gy]) @ np.array([[c, -s], [s, c]])
    assert np.allclose(ego_local, ro.xy[0], atol=1e-6)
    lead = spec.tags["lead"]
    k = list(np.flatnonzero(ro.alive[1:].any(1)) + 1).index(lead)
    lead_local = (sc.agent_pose[k, :, :2] - [gx, gy]) @ np.array([[c, -s], [s, c]])
    err = np.linalg.norm(lead_local - ro.xy[lead], axis=-1)[sc.agent_valid[k]]
    assert 0.001 < err.mean() < 0.1


@pytest.mark.slow
def test_physics_on_many_scenes(many_rollouts):
    """Limits, collisions, red lights and lane keeping on 40 scenes per family (560 scenes)."""
    for family, scenes in many_rollouts.items():
        for k, ro in enumerate(scenes):
            assert not kinematic_violations(ro), (family, k, kinematic_violations(ro))
            assert not overlaps(ro), (family, k, overlaps(ro)[:5])
            assert not red_light_crossings(ro), (family, k)
            d = point_polyline_distance(ro.scene.ego_pose[:, :2], ro.scene.route_lanes)
            assert np.all(d <= np.where(ro.changing[0], ro.spec.net.lane_width / 2 + 0.3, 0.25)), (family, k)
