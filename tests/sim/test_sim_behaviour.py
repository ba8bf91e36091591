"""Each family shows the behaviour its name promises (yielding, gap acceptance, cut-ins, ...)."""

from __future__ import annotations

import numpy as np
import pytest
from simchecks import crosswalk_occupancy

from gradcurriculum.scenario.contract import PEDESTRIAN
from gradcurriculum.sim.roads import ZONE_YIELD


def _frac(xs) -> float:
    xs = list(xs)
    return sum(bool(x) for x in xs) / len(xs)


def _zone_rows(ro, rule):
    net = ro.spec.net
    return [k for k in range(len(net.zone_ra)) if net.zone_rule[k] == rule]


def test_ego_waits_for_pedestrians(rollouts, min_rate=0.5):
    scenes = rollouts["waiting_for_pedestrian_to_cross"]
    waited = []
    for ro in scenes:
        body, shared = crosswalk_occupancy(ro, 0)
        assert not shared.any(), "the ego drove onto the crosswalk while a pedestrian was on it"
        peds = np.flatnonzero(ro.kind == PEDESTRIAN)
        ped_on = np.zeros(ro.t.shape, dtype=bool)  # a pedestrian is on the crosswalk (on the road)
        for j in peds:
            r = ro.spec.net.routes[ro.route[j, 0]]
            ped_on |= ro.alive[j] & (ro.s[j] > r.stop_s if np.isfinite(r.stop_s) else ro.s[j] > 3.0) & \
                (ro.s[j] < r.length - 3.0)
        waited.append(((ro.speed[0] < 1.0) & ped_on & ~body).any())
    assert _frac(waited) >= min_rate  # about 3/4 of the scenes (12 per family here: noisy)


def test_unprotected_left_turn_accepts_only_safe_gaps(rollouts):
    scenes = rollouts["starting_unprotected_left_turn"]
    waited = []
    for ro in scenes:
        net = ro.spec.net
        ego_front = ro.s[0] + ro.front[0]
        slowed = False
        for k in _zone_rows(ro, ZONE_YIELD):
            if net.zone_ra[k] != ro.route[0, 0]:
                continue
            a0 = net.zone_a[k, 0]
            enter = np.flatnonzero((ego_front[:-1] <= a0) & (ego_front[1:] > a0))
            before = ego_front <= a0
            slowed |= bool(((ro.speed[0] < 1.0) & before & (a0 - ego_front < 8.0)).any())
            for t in enter + 1:  # when the ego enters, no oncoming vehicle is about to arrive
                for j in np.flatnonzero(ro.alive[:, t] & (ro.route[:, t] == net.zone_rb[k])):
                    if j == 0:
                        continue
                    b0, b1 = net.zone_b[k]
                    fj = ro.s[j, t] + ro.front[j]
                    rear_j = ro.s[j, t] - (ro.size[j, 0] - ro.front[j])
                    inside = (fj > b0) & (rear_j < b1)
                    t_arr = (b0 - fj) / max(ro.speed[j, t], 0.1)
                    assert not inside, "entered while the oncoming vehicle was in the conflict zone"
                    assert fj > b1 or t_arr > 1.0, f"accepted a {t_arr:.1f} s gap"
        waited.append(slowed)
    assert _frac(waited) >= 0.5  # most left turns wait for a gap first


def test_cut_in_happens_and_ego_brakes(rollouts):
    scenes = rollouts["cut_in"]
    ok = []
    for ro in scenes:
        c = ro.spec.tags["cutter"]
        in_lane = ro.route[c] == ro.route[0]
        ahead = ro.s[c] > ro.s[0]
        cut = (in_lane & ahead & ro.changing[c]).any()
        ok.append(cut and ro.accel[0].min() < -1.0)
    assert _frac(ok) >= 0.8


def test_changing_lane_in_traffic_ends_in_the_target_lane(rollouts):
    scenes = rollouts["changing_lane_in_traffic"]
    assert _frac(ro.route[0, -1] == ro.spec.tags["target_route"] for ro in scenes) >= 0.6
    for ro in scenes:  # a lane change takes seconds: sideways at most ~1.5 m/s, never a jump
        xy, h = ro.xy[0], ro.heading[0]
        step = np.diff(xy, axis=0)
        side = np.abs(-np.sin(h[:-1]) * step[:, 0] + np.cos(h[:-1]) * step[:, 1])
        assert side.max() < 0.2


def test_merge_into_dense_traffic(rollouts, min_merged=0.15):
    scenes = rollouts["merge_into_dense_traffic"]
    merged, waited = [], []
    for ro in scenes:
        r = ro.spec.net.routes[ro.route[0, -1]]
        merged.append(ro.s[0, -1] > r.starts[2])  # ramp lane, ramp connector, then the main lane
        waited.append((ro.speed[0] < 3.0).any())
    assert _frac(merged) >= min_merged  # gaps open (courtesy, zipper): about 1/3 merge within 8 s ...
    assert _frac(waited) >= 0.2  # ... often only after waiting for one (about 1/2)


def test_lead_hard_braking(rollouts):
    for ro in rollouts["lead_hard_braking"]:
        lead = ro.spec.tags["lead"]
        k = int(np.argmin(ro.accel[lead]))
        assert ro.accel[lead, k] <= -4.0
        assert ro.accel[0, k:k + 30].min() < -1.5  # the ego reacts within 3 s


def test_stationary_in_traffic_ego_waits(rollouts):
    for ro in rollouts["stationary_in_traffic"]:
        assert ro.speed[0, :21].max() < 1.0  # stationary over the whole history
        assert np.median(ro.speed[0]) < 1.0


def test_pickup_dropoff_is_low_speed(rollouts):
    stopped = []
    for ro in rollouts["on_pickup_dropoff"]:
        info = ro.spec.net.info
        assert ro.route[0, 0] in (info["bay_in"], info["bay_out"])
        assert ro.speed[0].max() < 9.0
        stopped.append(ro.speed[0].min() < 0.5)  # pulls up at the kerb, or waits to pull out
    assert _frac(stopped) >= 0.5


@pytest.mark.slow
def test_behaviour_rates_on_more_scenes(many_rollouts):
    """The same properties on 40 scenes per family (statistics less noisy)."""
    test_ego_waits_for_pedestrians(many_rollouts, min_rate=0.65)
    test_unprotected_left_turn_accepts_only_safe_gaps(many_rollouts)
    test_cut_in_happens_and_ego_brakes(many_rollouts)
    test_changing_lane_in_traffic_ends_in_the_target_lane(many_rollouts)
    test_merge_into_dense_traffic(many_rollouts, min_merged=0.25)
    test_lead_hard_braking(many_rollouts)
