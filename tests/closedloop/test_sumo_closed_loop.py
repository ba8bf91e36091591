"""The SUMO closed loop itself: restarting a stored window, its log, step-0 features, log replay, the ego's
car, reactive SUMO agents, and the map's stop lines. (Scores, the API and the CLI: ``test_closed_loop.py``.)

The store and the shared rollouts come from ``conftest.py``.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("libsumo")

from gradcurriculum.closedloop import (  # noqa: E402
    run_closed_loop,
    scenarios_from_store,
    sumo_loop,
)
from gradcurriculum.closedloop.metrics import boxes_overlap, ego_box  # noqa: E402
from gradcurriculum.scenario.contract import EGO_LENGTH, FIELDS  # noqa: E402
from gradcurriculum.scenario.store import ScenarioStore  # noqa: E402

INPUTS = [f.name for f in FIELDS if "future" not in f.name]  # what a planner reads


class StopPlanner:
    """Plans to stand still where the ego is (every plan point at the ego's current pose)."""

    name = "stop"

    def plan(self, batch, context=None):
        return np.zeros((batch.ego_past.shape[0], 80, 3))


class FirstBatchRecorder(StopPlanner):
    """Stands still and keeps the features each window's first planner call saw, by scenario id."""

    name = "recorder"

    def __init__(self):
        self.seen: dict[str, dict[str, np.ndarray]] = {}

    def plan(self, batch, context=None):
        assert context is not None
        for j, sid in enumerate(context.scenario_ids):
            if sid not in self.seen:
                assert context.time_s == 0.0, "the first call of a window is at its present"
                self.seen[sid] = {name: t[j].detach().cpu().numpy() for name, t in batch.items() if name != "index"}
        return super().plan(batch, context)


# ------------------------------------------------------------------------------------------------ the log
def test_longer_log_starts_with_the_stored_run(scenarios):
    sc = scenarios[0]
    _, short = sumo_loop.simulate_log(sc.plan, sc.warmup_s, 20.0)
    _, long = sumo_loop.simulate_log(sc.plan, sc.warmup_s, 30.0)
    assert len(long.t) == len(short.t) + 100
    both = np.flatnonzero(np.isin(long.ids, short.ids))
    s_of = {v: i for i, v in enumerate(short.ids)}
    s_idx = np.array([s_of[v] for v in long.ids[both]])
    T = len(short.t)
    np.testing.assert_array_equal(long.valid[both, :T], short.valid[s_idx])
    np.testing.assert_array_equal(long.xy[both, :T], short.xy[s_idx])
    np.testing.assert_array_equal(long.speed[both, :T], short.speed[s_idx])
    assert not long.valid[~np.isin(long.ids, short.ids), :T].any()  # agents only in the long log come later


def test_a_cached_log_is_the_simulated_one_and_is_not_simulated_again(scenarios, tmp_path, monkeypatch):
    from gradcurriculum.sim.sumo import simulate as sim_module

    sc = scenarios[0]
    _, made = sumo_loop.simulate_log(sc.plan, sc.warmup_s, 20.0, cache=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 1

    def refuse(*args, **kwargs):
        raise AssertionError("the cached log was simulated again")

    monkeypatch.setattr(sim_module, "simulate", refuse)
    _, read = sumo_loop.simulate_log(sc.plan, sc.warmup_s, 20.0, cache=tmp_path)
    for name in ("t", "ids", "vtype", "kind", "size", "xy", "heading", "speed", "valid", "lane"):
        assert np.array_equal(getattr(read, name), getattr(made, name)), name
    assert read.lane.dtype == object and isinstance(read.lane[0, 0], str)
    assert read.routes == made.routes and read.tls_ids == made.tls_ids and read.tls_states == made.tls_states
    with pytest.raises(AssertionError, match="simulated again"):  # another length is another log
        sumo_loop.simulate_log(sc.plan, sc.warmup_s, 21.0, cache=tmp_path)


def test_a_limit_spreads_the_windows_over_the_simulations(sumo_store, scenarios):
    # The val split holds 4 simulations x 2 windows, in simulation order: its first 4 rows span 2 of them.
    firsts = scenarios[:4]
    assert len({sc.group for sc in firsts}) == 2
    spread = scenarios_from_store(sumo_store, "val", limit=4)
    assert len({sc.group for sc in spread}) == 4
    rows = [sc.row for sc in spread]
    assert rows == sorted(rows) and set(rows) <= {sc.row for sc in scenarios}
    assert sumo_loop._spread(np.arange(6), np.array([7, 7, 7, 3, 3, 9]), 4).tolist() == [0, 1, 3, 5]


# ------------------------------------------------------------------------------------------------ the loop
@pytest.mark.parametrize("agents", ["nonreactive", "reactive"])
def test_step0_features_are_the_stored_features(sumo_store, scenarios, agents):
    """What the planner sees at a window's present is the stored row, in both agent modes."""
    store = ScenarioStore(sumo_store)
    scs = scenarios if agents == "nonreactive" else [sc for sc in scenarios if sc.group == scenarios[0].group]
    assert len(scs) >= 2
    rec = FirstBatchRecorder()
    run_closed_loop(scs, rec, agents, horizon_s=0.1)
    assert set(rec.seen) == {sc.scenario_id for sc in scs}
    for sc in scs:
        stored = store.sample(sc.row)
        for name in INPUTS:
            got, want = rec.seen[sc.scenario_id][name], stored[name]
            if want.dtype == bool:
                np.testing.assert_array_equal(got, want, err_msg=f"{agents} {sc.scenario_id} {name}")
            else:
                np.testing.assert_allclose(got, want, atol=1e-4, err_msg=f"{agents} {sc.scenario_id} {name}")


def test_expert_replay_follows_the_log_and_agents_replay_it(scenarios, expert_rollouts):
    ros = expert_rollouts
    assert len(ros) == len(scenarios)
    for sc, ro in zip(scenarios, ros):
        assert ro.scenario_id == sc.scenario_id
        err = np.hypot(*(ro.ego[:, :2] - ro.expert[:, :2]).T)
        assert err.max() < 2.0, ro.scenario_id  # tracked to within a lane's half width
        np.testing.assert_allclose(ro.ego[0, :2], ro.expert[0, :2], atol=1e-6)  # restarted where the log is
    # Non-reactive agents are the log exactly (an independent re-simulation of that window's run).
    sc, ro = scenarios[0], ros[0]
    _, rec = sumo_loop.simulate_log(sc.plan, sc.warmup_s, 20.0)  # the stored run (a longer log starts with it)
    p = int(round(sc.time_s / 0.1)) - int(round(rec.t[0] / 0.1))
    idx = np.array([int(np.flatnonzero(rec.ids == v)[0]) for v in ro.agent_ids])
    F = len(ro.t)
    assert p + F <= len(rec.t)
    np.testing.assert_array_equal(ro.agent_xy, rec.xy[idx, p:p + F])
    np.testing.assert_array_equal(ro.agent_alive, rec.valid[idx, p:p + F])
    e = int(np.flatnonzero(rec.ids == sc.vehicle)[0])
    np.testing.assert_allclose(ro.expert[:, 3], rec.speed[e, p:p + F])  # the expert is the log's ego


def test_constant_velocity_goes_straight_at_constant_speed(cv_rollouts):
    ros = cv_rollouts
    assert len(ros) >= 4
    for ro in ros:
        horizon = ro.t[-1]
        yaw = np.unwrap(ro.ego[:, 2])
        assert np.ptp(yaw[10:]) < 0.02, ro.scenario_id  # after the steering (rate-limited) has unwound
        assert np.ptp(ro.ego[:, 3]) < 0.3 + 0.1 * abs(ro.ego[0, 4]) * horizon, ro.scenario_id
        d = ro.ego[-1, :2] - ro.ego[10, :2]
        expected = ro.ego[10, 3] * (ro.t[-1] - ro.t[10])
        assert abs(np.hypot(*d) - expected) < 0.5 + 0.1 * expected
    assert max(ro.ego[0, 3] for ro in ros) > 5.0, "some window moves"


def test_a_sumo_rollout_drives_its_own_car(expert_rollouts):
    from gradcurriculum.sim.sumo.windows import REAR_AXLE_FRACTION

    for ro in expert_rollouts:
        length, width, rear = ro.ego_size
        # The ego box is the SUMO car the window was cut from (demand.py's car sizes), not nuPlan's 5.18 m ego.
        assert length in (4.2, 4.7, 5.2) and width == 1.85 and length != EGO_LENGTH
        assert np.isclose(rear / length, REAR_AXLE_FRACTION)


def _follower(ro, max_gap_m=40.0):
    """The nearest agent behind the ego in its lane at t = 0 that is moving: (index, gap [m]) or None."""
    x, y, yaw = ro.ego[0, :3]
    rel = ro.agent_xy[:, 0] - np.array([x, y])
    lon = rel @ np.array([np.cos(yaw), np.sin(yaw)])
    lat = rel @ np.array([-np.sin(yaw), np.cos(yaw)])
    same_dir = np.cos(ro.agent_heading[:, 0] - yaw) > 0.9
    ok = ro.agent_alive[:, 0] & (lon < -3.0) & (lon > -max_gap_m) & (np.abs(lat) < 1.5) & same_dir \
        & (ro.agent_speed[:, 0] > 1.0)
    cand = np.flatnonzero(ok)
    return (int(cand[np.argmax(lon[cand])]), float(-lon[cand].max())) if cand.size else None


def test_reactive_follower_brakes_for_a_stopped_ego_and_a_replayed_one_does_not(scenarios, expert_rollouts):
    # Agents at t = 0 are the log's whatever the planner: pick the window with the closest moving follower.
    picks = [(k, f) for k, f in ((k, _follower(ro)) for k, ro in enumerate(expert_rollouts)) if f is not None]
    assert picks, "no window with a follower in the fixture store"
    k, (j, _gap) = min(picks, key=lambda p: p[1][1])  # the closest follower: it must react within the horizon
    horizon = float(expert_rollouts[k].t[-1])
    stop = StopPlanner()
    a = run_closed_loop([scenarios[k]], stop, "nonreactive", horizon_s=horizon)[0]
    b = run_closed_loop([scenarios[k]], stop, "reactive", horizon_s=horizon)[0]
    # Non-reactive agents replay the log whatever the ego does: the same as under the expert.
    np.testing.assert_array_equal(a.agent_ids, expert_rollouts[k].agent_ids)
    np.testing.assert_array_equal(a.agent_xy, expert_rollouts[k].agent_xy)
    np.testing.assert_array_equal(a.agent_speed, expert_rollouts[k].agent_speed)
    j_re = int(np.flatnonzero(b.agent_ids == a.agent_ids[j])[0])
    x, y, yaw = a.ego[-1, :3]
    fwd = np.array([np.cos(yaw), np.sin(yaw)])
    # The ego brakes to a stop (actuator-limited) in both; the reactive follower stays behind it.
    assert a.ego[-1, 3] < 0.1 and b.ego[-1, 3] < 0.1
    np.testing.assert_allclose(a.ego, b.ego)  # the same ego: only the agents differ
    side = np.array([-np.sin(yaw), np.cos(yaw)])
    rel = b.agent_xy[j_re] - np.array([x, y])  # (F, 2) reactive follower relative to the stopped ego
    in_lane = np.abs(rel @ side) < 1.0
    assert (rel @ fwd)[in_lane].max() < -1.0, "while in the ego's lane the reactive follower stays behind it"
    length, width, rear = b.ego_size
    ce, he = ego_box(b.ego, rear)
    hit = boxes_overlap(ce, he, length, width, b.agent_xy[j_re], b.agent_heading[j_re], *b.agent_size[j_re])
    assert not (hit & b.agent_alive[j_re]).any(), "the reactive follower never hits the ego"
    assert np.abs(b.agent_xy[j_re] - a.agent_xy[j]).max() > 1.0, "its path differs from the log"
    assert (b.agent_speed[j_re] - a.agent_speed[j]).min() < -1.0, "it brakes where the log's car did not"


# ------------------------------------------------------------------------------------------------ the map
def _approach(road, lane: int, stop_past_line_m: float, length: float = 4.5, rear_to_centre: float = 1.2):
    """A rollout-like ego, alone on the map, that drives the last 20 m of ``lane`` at 3 m/s and ends with its
    front bumper ``stop_past_line_m`` past the lane's end (the stop line), every light red; the expert is
    the same path."""
    xy = road.lane_xy[lane]
    d = (xy[-1] - xy[-2]) / np.hypot(*(xy[-1] - xy[-2]))
    front = xy[-1][None] + np.linspace(-20.0, stop_past_line_m, 60)[:, None] * d  # (F, 2)
    rear = front - (rear_to_centre + length / 2) * d
    F = len(front)
    ego = np.zeros((F, 6))
    ego[:, :2], ego[:, 2], ego[:, 3] = rear, np.arctan2(d[1], d[0]), 3.0
    states = [tuple("r" * 64 for _ in road.tls_ids)] * F
    none = np.zeros((0, F))
    return SimpleNamespace(
        scenario_id="approach", family="stopping_at_traffic_light", agents="nonreactive", planner="hand-made",
        t=0.1 * np.arange(F), ego=ego, expert=ego[:, :4].copy(), agent_xy=np.zeros((0, F, 2)), agent_heading=none,
        agent_velocity=np.zeros((0, F, 2)), agent_speed=none, agent_accel=none, agent_alive=none.astype(bool),
        agent_size=np.zeros((0, 2)), agent_kind=np.zeros(0, np.int64),
        agent_ids=np.zeros(0, str), plans=np.zeros((F - 1, 80, 3)), open_loop_plan=np.zeros((80, 3)),
        open_loop_expert=np.zeros((80, 3)), tls_states=states, ego_size=(length, 1.8, rear_to_centre),
        map_geometry=sumo_loop.SumoMap(road, np.arange(road.num_lanes)))


@pytest.fixture(scope="module")
def stop_line(scenarios):
    """(road, a normal lane that ends where a signalised connector starts: its end is a stop line)."""
    from gradcurriculum.sim.sumo import load_network

    road = load_network(scenarios[0].plan["net_path"])
    conn = next(i for i in range(road.num_lanes) if road.lane_internal[i] and road.lane_tls[i] >= 0)
    lane = next(i for i in range(road.num_lanes) if not road.lane_internal[i]
                and np.hypot(*(road.lane_xy[i][-1] - road.lane_xy[conn][0])) < 0.5)
    return road, lane


@pytest.mark.parametrize("past_m, runs", [(-1.0, 0), (0.1, 0), (2.0, 1)])
def test_a_red_light_is_run_only_when_the_front_passes_the_line(stop_line, past_m, runs):
    road, lane = stop_line
    ro = _approach(road, lane, past_m)
    # A car stopped 1 m before the line, or 0.1 m past it (SUMO's own stop, tracked), runs no red.
    assert ro.map_geometry.red_light_runs(ro) == runs


def test_running_a_red_light_costs_the_red_light_compliance_only(stop_line):
    from gradcurriculum.closedloop.metrics import scenario_metrics

    road, lane = stop_line
    stops, runs = (scenario_metrics(_approach(road, lane, past)) for past in (-1.0, 2.0))
    assert stops["red_light_runs"] == 0 and stops["red_light_compliance"] == 1.0
    assert runs["red_light_runs"] == 1 and runs["red_light_compliance"] == 0.0 and runs["score"] == 0.0
    for m in (stops, runs):  # alone, on the lanes, on the expert's path at a steady 3 m/s: nothing else to lose
        assert m["collisions"] == 0 and m["drivable_area_compliance"] == 1.0 and m["score_nuplan"] > 0.95
    assert stops["score"] == stops["score_nuplan"]
