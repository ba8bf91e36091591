"""The closed loop on a SUMO store: restart, step-0 features, log replay, reactive SUMO agents, dispatch.

One tiny store (8 + 8 windows of 20 s recordings on the user fixture network) is made once per module.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("libsumo")

from gradcurriculum.closedloop import (  # noqa: E402
    ClosedLoopError,
    ConstantVelocityPlanner,
    ExpertReplayPlanner,
    evaluate_closed_loop,
    run_closed_loop,
    scenarios_from_store,
    sumo_loop,  # noqa: E402
)
from gradcurriculum.closedloop.metrics import boxes_overlap, ego_box, scenario_metrics  # noqa: E402
from gradcurriculum.scenario.contract import EGO_LENGTH, EGO_WIDTH  # noqa: E402
from gradcurriculum.scenario.store import ScenarioStore  # noqa: E402

NET = Path(__file__).resolve().parents[1] / "data" / "sumo" / "user_city.net.xml"
HORIZON_S = 6.0


@pytest.fixture(scope="module")
def sumo_store(tmp_path_factory):
    from gradcurriculum.sim.sumo import source as sumo

    mp = pytest.MonkeyPatch()
    mp.setattr(sumo, "RECORD_S", 20.0)  # presents in [2, 12] s of the recording: fast
    mp.setattr(sumo, "MIN_SIMS_PER_SPLIT", 4)  # 2 windows per simulation: the windows these tests were written on
    try:
        return sumo.synthesize_store(tmp_path_factory.mktemp("sumo") / "store", train=8, val=8, seed=0, net=NET,
                                     workers=1, progress=False)
    finally:
        mp.undo()


@pytest.fixture(scope="module")
def scenarios(sumo_store):
    return scenarios_from_store(sumo_store, "val")


class StopPlanner:
    """Plans to stand still where the ego is (every plan point at the ego's current pose)."""

    name = "stop"

    def plan(self, batch, context=None):
        return np.zeros((batch.ego_past.shape[0], 80, 3))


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


def test_step0_features_are_the_stored_features(sumo_store, scenarios):
    store = ScenarioStore(sumo_store)
    by_group = {}
    for sc in scenarios:
        by_group.setdefault(sc.group, []).append(sc)
    for group in list(by_group)[:2]:
        scs = by_group[group]
        logs = {group: sumo_loop.simulate_log(scs[0].plan, scs[0].warmup_s, sumo_loop.log_seconds(scs, HORIZON_S))}
        world = sumo_loop.SumoWorld(scs, logs, horizon_s=HORIZON_S, check=False)
        feats = world.features(0, list(range(len(scs))))
        for j, sc in enumerate(scs):
            stored = store.sample(sc.row)
            for name in ("ego_past", "neighbors_past", "lanes", "route_lanes", "crosswalks"):
                np.testing.assert_allclose(feats[name][j], stored[name], atol=1e-4, err_msg=name)


def test_expert_replay_follows_the_log_and_agents_replay_it(scenarios):
    scs = scenarios[:4]
    ros = run_closed_loop(scs, ExpertReplayPlanner(), "nonreactive", horizon_s=HORIZON_S)
    sc = scs[0]
    _, rec = sumo_loop.simulate_log(sc.plan, sc.warmup_s, sumo_loop.log_seconds(scs[:2], HORIZON_S))
    for ro in ros:
        err = np.hypot(*(ro.ego[:, :2] - ro.expert[:, :2]).T)
        assert err.max() < 2.0, ro.scenario_id  # tracked to within a lane's half width
        assert np.isfinite(scenario_metrics(ro)["score"])
    # Non-reactive agents are the log exactly (an independent re-simulation of that window's run).
    ro = ros[0]
    p = int(round(sc.time_s / 0.1)) - int(round(rec.t[0] / 0.1))
    idx = np.array([int(np.flatnonzero(rec.ids == v)[0]) for v in ro.agent_ids])
    F = len(ro.t)
    np.testing.assert_array_equal(ro.agent_xy, rec.xy[idx, p:p + F])
    np.testing.assert_array_equal(ro.agent_alive, rec.valid[idx, p:p + F])


def test_constant_velocity_goes_straight_at_constant_speed(scenarios):
    ros = run_closed_loop(scenarios[:4], ConstantVelocityPlanner(), "nonreactive", horizon_s=HORIZON_S)
    for ro in ros:
        yaw = np.unwrap(ro.ego[:, 2])
        assert np.ptp(yaw[10:]) < 0.02, ro.scenario_id  # after the steering (rate-limited) has unwound
        assert np.ptp(ro.ego[:, 3]) < 0.3 + 0.1 * abs(ro.ego[0, 4]) * HORIZON_S, ro.scenario_id
        d = ro.ego[-1, :2] - ro.ego[10, :2]
        expected = ro.ego[10, 3] * (ro.t[-1] - ro.t[10])
        assert abs(np.hypot(*d) - expected) < 0.5 + 0.1 * expected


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


def test_reactive_follower_brakes_for_a_stopped_ego(scenarios):
    stop = StopPlanner()
    nr = run_closed_loop(scenarios, stop, "nonreactive", horizon_s=HORIZON_S)
    picks = [(k, f) for k, f in ((k, _follower(ro)) for k, ro in enumerate(nr)) if f is not None]
    assert picks, "no window with a follower in the fixture store"
    k, (j, _gap) = min(picks, key=lambda p: p[1][1])  # the closest follower: it must react within the horizon
    re = run_closed_loop([scenarios[k]], stop, "reactive", horizon_s=HORIZON_S)[0]
    a, b = nr[k], re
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
    ce, he = ego_box(b.ego)
    hit = boxes_overlap(ce, he, EGO_LENGTH, EGO_WIDTH, b.agent_xy[j_re], b.agent_heading[j_re], *b.agent_size[j_re])
    assert not (hit & b.agent_alive[j_re]).any(), "the reactive follower never hits the ego"
    assert np.abs(b.agent_xy[j_re] - a.agent_xy[j]).max() > 1.0, "its path differs from the log"
    assert (b.agent_speed[j_re] - a.agent_speed[j]).min() < -1.0, "it brakes where the log's car did not"


def test_evaluate_closed_loop_on_a_sumo_store_and_refusal_of_other_sources(sumo_store, tmp_path):
    res = evaluate_closed_loop(None, sumo_store, planner="constant-velocity", limit=3, horizon_s=2.0, progress=False)
    assert len(res.rows) == 3 and res.meta["engine"] == "sumo"
    assert np.isfinite(res.rows[["score", "progress", "ol_plan_ade"]].to_numpy()).all()
    assert 0.0 <= res.aggregate["cls_nr"] <= 100.0
    other = tmp_path / "other"
    shutil.copytree(sumo_store, other)
    man = pd.read_parquet(other / "manifest.parquet")
    man["source"] = "scenarionet"
    man.to_parquet(other / "manifest.parquet")
    with pytest.raises(ClosedLoopError, match="cannot be re-simulated.*open-loop"):
        evaluate_closed_loop(None, other, planner="constant-velocity", progress=False)


def test_sumo_rollout_uses_its_own_car_and_draws_a_gif(scenarios, tmp_path):
    from gradcurriculum.closedloop import animate_rollout
    from gradcurriculum.closedloop.metrics import ego_size
    from gradcurriculum.scenario.contract import EGO_LENGTH

    ro = run_closed_loop(scenarios[:1], ExpertReplayPlanner(), "nonreactive", horizon_s=2.0)[0]
    length, width, rear = ego_size(ro)
    # The ego box is the SUMO car the window was cut from (demand.py's car sizes), not nuPlan's 5.18 m ego.
    assert length in (4.2, 4.7, 5.2) and width == 1.85 and length != EGO_LENGTH
    assert np.isclose(rear / length, sumo_loop_rear_fraction())
    out = animate_rollout(ro, tmp_path / "r.gif")
    data = Path(out).read_bytes()
    assert data[:6] == b"GIF89a" and len(data) > 10_000


def sumo_loop_rear_fraction() -> float:
    from gradcurriculum.sim.sumo.windows import REAR_AXLE_FRACTION

    return REAR_AXLE_FRACTION


def test_a_limit_spreads_the_windows_over_the_simulations(sumo_store, scenarios):
    # The val split holds 4 simulations x 2 windows, in simulation order: its first 4 rows span 2 of them.
    firsts = scenarios[:4]
    assert len({sc.group for sc in firsts}) == 2
    spread = scenarios_from_store(sumo_store, "val", limit=4)
    assert len({sc.group for sc in spread}) == 4
    rows = [sc.row for sc in spread]
    assert rows == sorted(rows) and set(rows) <= {sc.row for sc in scenarios}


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


def _approach(road, lane: int, stop_past_line_m: float, length: float = 4.5, rear_to_centre: float = 1.2):
    """A rollout-like ego that drives the last 20 m of ``lane`` and stops with its front bumper
    ``stop_past_line_m`` past the lane's end (the stop line), every light red."""
    from types import SimpleNamespace

    xy = road.lane_xy[lane]
    d = (xy[-1] - xy[-2]) / np.hypot(*(xy[-1] - xy[-2]))
    front = xy[-1][None] + np.linspace(-20.0, stop_past_line_m, 60)[:, None] * d  # (F, 2)
    rear = front - (rear_to_centre + length / 2) * d
    ego = np.zeros((len(front), 6))
    ego[:, :2], ego[:, 2], ego[:, 3] = rear, np.arctan2(d[1], d[0]), 3.0
    states = [tuple("r" * 64 for _ in road.tls_ids)] * len(front)
    return SimpleNamespace(ego=ego, tls_states=states, ego_size=(length, 1.8, rear_to_centre))


@pytest.mark.parametrize("past_m, runs", [(-1.0, 0), (0.1, 0), (2.0, 1)])
def test_a_red_light_is_run_only_when_the_front_passes_the_line(past_m, runs):
    from gradcurriculum.sim.sumo import load_network

    road = load_network(NET)
    # A normal lane that ends where a signalised connector starts: its end is a stop line.
    conn = next(i for i in range(road.num_lanes) if road.lane_internal[i] and road.lane_tls[i] >= 0)
    lane = next(i for i in range(road.num_lanes) if not road.lane_internal[i]
                and np.hypot(*(road.lane_xy[i][-1] - road.lane_xy[conn][0])) < 0.5)
    geo = sumo_loop.SumoMap(road, np.arange(road.num_lanes))
    # A car stopped 1 m before the line, or 0.1 m past it (SUMO's own stop, tracked), runs no red.
    assert geo.red_light_runs(_approach(road, lane, past_m)) == runs
