"""Log reader (tokens, clock, ego, agents, lights, scenes), candidate anchors, selection, bad logs."""

import sqlite3
from dataclasses import replace

import numpy as np
import nuplan_fixtures as fx
import pytest

from gradcurriculum.scenario.contract import GREEN, PEDESTRIAN, RED, UNKNOWN, VEHICLE
from gradcurriculum.scenario.sources.nuplan.logs import LogError, quaternion_yaw, read_log
from gradcurriculum.scenario.sources.nuplan.selection import (
    GAMEFORMER14,
    Candidate,
    find_candidates,
    parse_types,
    select_scenarios,
)


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    return fx.write_log_db(tmp_path_factory.mktemp("logs") / "log.db")


@pytest.fixture(scope="module")
def log(db):
    return read_log(db)


def test_tokens_are_hex_of_8_byte_blobs_and_frames_follow_the_lidar_pc_clock(db, log):
    spec = fx.LogSpec()
    assert len(log.frame_token) == spec.n_frames
    assert all(len(t) == 16 for t in log.frame_token[:5])
    assert log.frame_token[0] == fx.token(spec.name, "lidar_pc", 0).hex()
    # Rows were inserted permuted; frames are in lidar_pc.timestamp order at 20 Hz.
    assert np.array_equal(np.diff(log.frame_ts), np.full(spec.n_frames - 1, fx.FRAME_US))
    assert log.frame_ts[0] == fx.T0_US  # lidar_pc.timestamp, not ego_pose.timestamp (+333 us)
    assert log.map_name == fx.MAP_NAME and log.name == "log"


def test_ego_comes_through_ego_pose_token_with_devkit_yaw(log):
    t = fx.frame_time(np.arange(len(log.frame_ts)))
    ego = fx.ego_state(t)
    assert np.abs(log.ego_xy - ego["xy"]).max() < 1e-6
    assert np.abs(np.angle(np.exp(1j * (log.ego_yaw - ego["heading"])))).max() < 1e-9
    assert np.abs(log.ego_vel_body - ego["vel_body"]).max() < 1e-9
    assert log.ego_ok.all()


def test_quaternion_yaw_matches_pyquaternion_convention():
    h = np.linspace(-3.1, 3.1, 13)
    assert np.allclose(quaternion_yaw(np.cos(h / 2), 0, 0, np.sin(h / 2)), h)
    assert np.allclose(quaternion_yaw(2 * np.cos(h / 2), 0, 0, 2 * np.sin(h / 2)), h)  # normalised first
    w, x, y, z = 0.9, 0.1, 0.2, 0.3  # pyquaternion: atan2(2(wz - xy), 1 - 2(y^2 + z^2)) of the unit quaternion
    n = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    assert np.isclose(quaternion_yaw(0.9, 0.1, 0.2, 0.3), np.arctan2(2 * (w * z - x * y), 1 - 2 * (y * y + z * z)))


def test_agents_are_moving_classes_only_with_known_paths(log):
    names = {fx.token(fx.LogSpec().name, "track", i).hex(): a for i, a in enumerate(fx.AGENTS)}
    assert set(log.agent_track_token) == set(names)  # cones, barriers, generic objects dropped
    f = 200
    s = log.agents_at(f)
    t = fx.frame_time(f)
    for tr, kind, xy, yaw, size in zip(log.agent_track[s], log.agent_type[s], log.agent_xy[s], log.agent_yaw[s],
                                       log.agent_size[s], strict=True):
        a = names[log.agent_track_token[tr]]
        assert kind == {"vehicle": VEHICLE, "pedestrian": PEDESTRIAN, "bicycle": 2}[a.category]
        assert np.abs(xy - a.xy(t)).max() < 1e-6 and np.isclose(yaw, a.heading)
        assert np.allclose(size, (a.length, a.width))


def test_traffic_lights_per_lane_connector(log):
    assert log.lights_at(10) == {200: GREEN, 201: RED, 202: RED, 999: UNKNOWN}
    assert log.lights_at(400)[202] == GREEN  # 20 s > 15 s


def test_scenes_in_name_order_with_route_and_goal(log):
    spec = fx.LogSpec()
    assert list(log.scene_name) == [f"scene-{k:04d}" for k in range(spec.n_scenes)]  # inserted reversed
    assert log.scene_roadblocks[0] == ["10", "20", "11"]
    assert np.isnan(log.scene_goal[4]).all()
    last = 3 * spec.scene_frames - 1
    assert np.allclose(log.scene_goal[2, :2], fx.ego_state(fx.frame_time(last))["xy"])
    assert (log.frame_scene == np.arange(spec.n_frames) // spec.scene_frames).all()


def test_candidates_as_the_devkit_defines_them(log):
    got = [(c.frame, c.scenario_type) for c in find_candidates(log, GAMEFORMER14)]
    # Scenes 0, 1, 6, 7 dropped; scene 4 has no goal; frame 200's two tags -> MAX(type).
    assert got == [(200, "near_multiple_vehicles"), (240, "changing_lane"), (300, "following_lane_with_lead"),
                   (440, "low_magnitude_speed")]
    assert [c.frame for c in find_candidates(log, None)] == [200, 240, 300, 400, 440]  # 'all' tagged types
    kept_goal = find_candidates(log, GAMEFORMER14, remove_invalid_goals=False)
    assert (360, "high_magnitude_speed") in [(c.frame, c.scenario_type) for c in kept_goal]
    with_unknown = find_candidates(log, ("unknown", "changing_lane"))
    assert len(with_unknown) == 4 * 80 - 80  # every frame of the valid scenes with a goal
    assert {c.scenario_type for c in with_unknown} == {"unknown", "changing_lane"}
    assert find_candidates(log, ("following_lane_with_lead",))[0].frame == 200  # MAX among allowed tags


def test_parse_types():
    assert parse_types("gameformer14") == GAMEFORMER14 and len(GAMEFORMER14) == 14
    assert parse_types("all") is None
    assert parse_types(" changing_lane, stationary ") == ("changing_lane", "stationary")
    with pytest.raises(ValueError):
        parse_types(" , ")


def _cands(n, kind="a", log="L", step_us=1_000_000):
    return [Candidate(log, log, "m", f"{kind}{i}", i, kind, i * step_us) for i in range(n)]


def test_selection_per_type_is_equispaced_without_shuffle():
    sel = select_scenarios(_cands(10, "a") + _cands(3, "b"), per_type=4)
    assert [c.token for c in sel if c.scenario_type == "a"] == ["a0", "a2", "a4", "a6"]  # [::10 // 4][:4]
    assert [c.token for c in sel if c.scenario_type == "b"] == ["b0", "b1", "b2"]


def test_selection_limit_drops_unknown_first_then_equisamples():
    cands = _cands(6, "a") + _cands(10, "unknown")
    sel = select_scenarios(cands, limit=8)
    assert sum(c.scenario_type == "a" for c in sel) == 6 and len(sel) == 8
    sel = select_scenarios(cands, limit=3)
    assert [c.token for c in sel] == ["a0", "a2", "a4"]


def test_selection_spacing_and_seeded_shuffle():
    cands = _cands(20, "a", step_us=500_000) + _cands(20, "a", log="M", step_us=500_000)
    sel = select_scenarios(cands, min_spacing_s=2.0)
    assert [c.frame for c in sel if c.log_path == "L"] == [0, 4, 8, 12, 16]  # 2 s apart, per log
    assert len(sel) == 10
    r1 = select_scenarios(cands, per_type=5, shuffle=True, seed=3)
    r2 = select_scenarios(cands, per_type=5, shuffle=True, seed=3)
    r3 = select_scenarios(cands, per_type=5, shuffle=True, seed=4)
    assert r1 == r2 and len(r1) == 5 and r1 != r3


def test_not_a_sqlite_file_is_named(tmp_path):
    bad = tmp_path / "junk.db"
    bad.write_bytes(b"\x00garbage" * 100)
    with pytest.raises(LogError, match="junk.db: not a nuPlan log"):
        read_log(bad)


def test_missing_tables_and_columns_are_named(tmp_path):
    other = tmp_path / "other.db"
    with sqlite3.connect(other) as conn:
        conn.execute("CREATE TABLE log (token BLOB, map_version TEXT)")
        conn.execute("CREATE TABLE lidar_pc (token BLOB)")
    with pytest.raises(LogError, match=r"other.db: not a nuPlan log: missing tables \['category', 'ego_pose'"):
        read_log(other)
    path = fx.write_log_db(tmp_path / "nocol.db", replace(fx.LogSpec(), n_scenes=5))
    with sqlite3.connect(path) as conn:
        conn.execute("ALTER TABLE lidar_box DROP COLUMN yaw")
    with pytest.raises(LogError, match=r"nocol.db: not a nuPlan log: table 'lidar_box' lacks columns \['yaw'\]"):
        read_log(path)


def test_log_is_opened_read_only(db):
    before = db.stat().st_mtime_ns, db.read_bytes()
    read_log(db)
    assert (db.stat().st_mtime_ns, db.read_bytes()) == before
