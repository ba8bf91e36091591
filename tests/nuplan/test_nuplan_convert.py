"""nuPlan -> features against the fixture's known paths; the import, the CLI and bad input."""

from dataclasses import replace

import numpy as np
import nuplan_fixtures as fx
import pytest
from typer.testing import CliRunner

from gradcurriculum.cli import app
from gradcurriculum.scenario.contract import GREEN, RED, UNKNOWN
from gradcurriculum.scenario.features import EgoFrame, extract_features, select_and_resample
from gradcurriculum.scenario.sources.gameformer_npz import read_npz
from gradcurriculum.scenario.sources.nuplan import (
    LogError,
    NuPlanImportError,
    build_world_scene,
    import_nuplan,
    load_map,
    read_log,
    scenario_frames,
)
from gradcurriculum.scenario.store import ScenarioStore

pytest.importorskip("pyproj")
CM = 0.01
runner = CliRunner()


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuplan")
    db = fx.write_log_db(root / "logs" / "2021.05.12.22.00.38_veh-35_01008_01518.db")
    maps = fx.write_maps_root(root / "maps")
    return {"root": root, "db": db, "maps": maps, "log": read_log(db), "map": load_map(maps, fx.MAP_NAME)}


def scenario(world, tag_frame):
    scene, info = build_world_scene(world["log"], world["map"], tag_frame)
    return scene, info, extract_features(scene)


def road_to_ego(s, d, t_present):
    """Road coordinates -> the ego frame of the present, computed in road coordinates (independent of UTM)."""
    e = fx.ego_state(np.array([t_present]))
    s0, d0 = fx.EGO_S0 + fx.EGO_SPEED * t_present, fx.EGO_A * np.sin(fx.EGO_W * t_present)
    h = float(e["heading"][0]) - fx.PHI
    ds, dd = np.asarray(s) - s0, np.asarray(d) - d0
    return np.stack([np.cos(h) * ds + np.sin(h) * dd, -np.sin(h) * ds + np.cos(h) * dd], -1), h


def test_present_is_three_seconds_before_the_tag_and_steps_are_10hz(world):
    frames = scenario_frames(world["log"], 200)
    assert frames[20] == 200 - 60  # devkit mapping [15.0, -3.0]
    assert np.array_equal(np.diff(frames), np.full(100, 2))  # every second 20 Hz row
    assert frames[0] == 140 - 40 and frames[-1] == 140 + 160


def test_ego_features_match_the_known_path_to_the_centimetre(world):
    scene, info, s = scenario(world, 200)
    tp = fx.frame_time(140)
    t = tp + 0.1 * (np.arange(101) - 20)
    exp_xy, h0 = road_to_ego(fx.EGO_S0 + fx.EGO_SPEED * t, fx.EGO_A * np.sin(fx.EGO_W * t), tp)
    ego = fx.ego_state(t)
    exp_h = np.angle(np.exp(1j * (ego["heading"] - fx.PHI - h0)))
    assert np.abs(s["ego_past"][:, :2] - exp_xy[:21]).max() < CM
    assert np.abs(s["ego_future"][:, :2] - exp_xy[21:]).max() < CM
    assert np.abs(s["ego_future"][:, 2] - exp_h[21:]).max() < 1e-4
    assert np.abs(s["ego_past"][-1, :3]).max() < 1e-6
    # Velocities and accelerations stay in each frame's body frame (as stored in ego_pose).
    assert np.abs(s["ego_past"][:, 3:5] - ego["vel_body"][:21]).max() < 1e-4
    assert np.abs(s["ego_past"][:, 5:7] - ego["acc_body"][:21]).max() < 1e-4
    assert info.token == world["log"].frame_token[200] and info.present_token == world["log"].frame_token[140]


def test_neighbours_sorted_by_distance_padded_and_masked(world):
    _, _, s = scenario(world, 200)
    tp = fx.frame_time(140)
    e_xy = fx.ego_state(np.array([tp]))["xy"][0]
    agents = [a for a in fx.AGENTS if a.observed(tp)]
    agents.sort(key=lambda a: np.hypot(*(a.xy(tp) - e_xy)))
    k = len(agents)
    assert k == 5 and s["neighbors_valid"].tolist() == [True] * k + [False] * (20 - k)
    assert not s["neighbors_past"][k:].any() and not s["neighbors_future"][k:].any()
    t = tp + 0.1 * (np.arange(101) - 20)
    for i, a in enumerate(agents):
        road = (a.s0 + a.vs * t, a.d0 + a.vd * t)
        exp_xy, h0 = road_to_ego(*road, tp)
        obs = a.observed(t)
        past, fut = s["neighbors_past"][i], s["neighbors_future"][i]
        assert np.array_equal(s["neighbors_past_valid"][i], obs[:21]), a.name
        assert np.array_equal(s["neighbors_future_valid"][i], obs[21:]), a.name
        assert np.abs(past[obs[:21], :2] - exp_xy[:21][obs[:21]]).max() < CM, a.name
        assert np.abs(fut[obs[21:], :2] - exp_xy[21:][obs[21:]]).max() < CM, a.name
        assert not fut[~obs[21:]].any()  # absent future steps are exactly zero
        if not obs[:21].all():  # frames before the first observation copy the nearest observed state
            first = int(np.argmax(obs[:21]))
            assert np.array_equal(past[:first], np.repeat(past[first : first + 1], first, 0))
        assert np.allclose(past[-1, 6:8], (a.length, a.width))
        onehot = {"vehicle": [1, 0, 0], "pedestrian": [0, 1, 0], "bicycle": [0, 0, 1]}[a.category]
        assert past[-1, 8:].tolist() == onehot, a.name
        vel = np.array([a.vs, a.vd])  # road frame velocity -> ego frame
        exp_v = np.array([np.cos(h0) * vel[0] + np.sin(h0) * vel[1], -np.sin(h0) * vel[0] + np.cos(h0) * vel[1]])
        assert np.abs(past[-1, 3:5] - exp_v).max() < 1e-3
    assert [a.name for a in agents][:3] == ["C", "D", "A"]  # nearest first (by construction of the fixture)


def test_twenty_agent_cap_keeps_the_nearest(tmp_path, world):
    db = fx.write_log_db(tmp_path / "crowd.db", replace(fx.LogSpec(name="crowd"), n_parked=22))
    log = read_log(db)
    scene, _ = build_world_scene(log, world["map"], 200)
    s = extract_features(scene)
    assert s["neighbors_valid"].all()
    d = np.hypot(s["neighbors_past"][:, -1, 0], s["neighbors_past"][:, -1, 1])
    assert (np.diff(d) >= -1e-4).all()
    p = scene.present
    all_d = np.sort(np.hypot(*(scene.agent_pose[:, p, :2] - scene.ego_pose[p, :2]).T))
    assert np.allclose(np.sort(d), all_d[:20], atol=1e-3)


def _lane_ids(world, scene, info, kind="lanes"):
    frame = EgoFrame(*scene.ego_pose[scene.present])
    if kind == "lanes":
        _, order = select_and_resample(scene.lanes, frame, 40, 50, 60.0)
        idx = info.lane_elements[order]
    else:
        return None
    m = world["map"]
    return [(bool(m.is_connector[i]), int(m.element_id[i])) for i in idx]


@pytest.mark.parametrize("tag,expect_202", [(300, RED), (440, GREEN)])
def test_lane_geometry_and_traffic_light_channels(world, tag, expect_202):
    scene, info, s = scenario(world, tag)
    ids = _lane_ids(world, scene, info)
    lights = {200: GREEN, 201: RED, 202: expect_202}
    tp = fx.frame_time(tag - 60)
    el = fx.map_elements()
    n = len(ids)
    assert s["lanes_valid"][:n].all() and not s["lanes_valid"][n:].any() and not s["lanes"][n:].any()
    assert (True, 202) in ids
    for row, (is_conn, fid) in enumerate(ids):
        want = lights.get(fid, UNKNOWN) if is_conn else UNKNOWN
        assert s["lanes"][row, :, 3:].tolist() == [[float(c == want) for c in range(4)]] * 50, fid
        line = el["connectors"][fid][3] if is_conn else el["lanes"][fid][1]
        frame = EgoFrame(*scene.ego_pose[scene.present])
        # Start and end points are preserved by the resampling; the fixture line is in UTM.
        assert np.abs(s["lanes"][row, 0, :2] - frame.points(line[0])).max() < CM
        assert np.abs(s["lanes"][row, -1, :2] - frame.points(line[-1])).max() < CM
        # Independent of the UTM transform: lane 100 runs along d = 0.
        if (is_conn, fid) == (False, 100):
            exp, _ = road_to_ego(np.array([-150.0, 50.0]), np.array([0.0, 0.0]), tp)
            assert np.abs(s["lanes"][row, [0, -1], :2] - exp).max() < CM


def test_route_lanes_and_crosswalks(world):
    _, _, s = scenario(world, 200)  # present s = -5: roadblocks 10 and 20 in range, 11 not
    assert s["route_lanes_valid"].any(1).sum() == 4 and s["crosswalks_valid"].sum() == 0
    scene, info, s = scenario(world, 440)  # present s = 55: the whole route, crosswalk 300
    assert s["route_lanes_valid"].any(1).sum() == 6
    frame = EgoFrame(*scene.ego_pose[scene.present])
    el = fx.map_elements()
    starts = {fid: frame.points(line[0]) for fid, (_, line) in el["lanes"].items()}
    starts |= {fid: frame.points(c[3][0]) for fid, c in el["connectors"].items()}
    got = set()
    for row in range(6):
        fid = [f for f, p in starts.items() if np.abs(p - s["route_lanes"][row, 0, :2]).max() < CM]
        got |= set(fid)
    assert got == {100, 101, 102, 103, 200, 201}  # not 104 or 202 (off the route)
    assert s["crosswalks_valid"].any(1).tolist() == [True, False, False, False, False]
    cw = frame.points(fx.map_elements()["crosswalks"][300].exterior.coords)
    assert np.abs(s["crosswalks"][0, 0, :2] - cw[0]).max() < CM
    assert np.abs(s["crosswalks"][0, -1, :2] - cw[-1]).max() < CM


def test_not_enough_history_or_future_names_file_and_token(tmp_path, world):
    spec = replace(fx.LogSpec(name="short"), n_scenes=12, scene_frames=20,
                   tags=((50, "changing_lane"), (100, "changing_lane"), (190, "changing_lane")), no_goal_scenes=())
    db = fx.write_log_db(tmp_path / "short.db", spec)
    log = read_log(db)
    with pytest.raises(LogError, match=rf"short.db: scenario {log.frame_token[50]}: not enough history"):
        build_world_scene(log, world["map"], 50)
    with pytest.raises(LogError, match=rf"scenario {log.frame_token[190]}: not enough future.*'lidar_pc'"):
        build_world_scene(log, world["map"], 190)
    with pytest.raises(NuPlanImportError, match="not enough history"):
        import_nuplan(db, world["maps"], tmp_path / "s1", progress=False)
    assert not (tmp_path / "s1").exists()
    rep = import_nuplan(db, world["maps"], tmp_path / "s2", skip_invalid=True, progress=False)
    assert rep.written == 1 and len(rep.skipped) == 2


def test_import_writes_store_manifest_and_npz(world, tmp_path):
    rep = import_nuplan(world["db"].parent, world["maps"], tmp_path / "store", npz_out=tmp_path / "npz",
                        progress=False)
    assert (rep.logs, rep.candidates, rep.written, rep.skipped) == (1, 4, 4, [])
    store = ScenarioStore(tmp_path / "store")
    m = store.manifest
    assert list(m["scenario_type"]) == ["near_multiple_vehicles", "changing_lane", "following_lane_with_lead",
                                        "low_magnitude_speed"]
    assert (m["source"] == "nuplan").all() and (m["map_name"] == fx.MAP_NAME).all()
    log = world["log"]
    assert list(m["token"]) == [log.frame_token[f] for f in (200, 240, 300, 440)]
    assert list(m["present_token"]) == [log.frame_token[f - 60] for f in (200, 240, 300, 440)]
    assert list(m["scenario_id"]) == [f"{fx.MAP_NAME}_{t}" for t in m["token"]]
    assert np.isfinite(m["goal_x"]).all()
    _, _, direct = scenario(world, 240)
    for name, arr in direct.items():
        assert np.array_equal(store.arrays[name][1], arr), name
    files = sorted((tmp_path / "npz").glob("*.npz"))
    assert [p.stem for p in files] == sorted(m["scenario_id"])
    sample, meta = read_npz(tmp_path / "npz" / f"{m['scenario_id'][1]}.npz")
    assert meta["token"] == m["token"][1]
    assert np.array_equal(sample["lanes"], store.arrays["lanes"][1])


def test_two_workers_give_the_same_store(world, tmp_path):
    db2 = fx.write_log_db(tmp_path / "logs" / "b.db", replace(fx.LogSpec(name="b")))
    dbs = [world["db"], db2]
    import_nuplan(dbs, world["maps"], tmp_path / "w1", progress=False, workers=1)
    import_nuplan(dbs, world["maps"], tmp_path / "w2", progress=False, workers=2)
    a, b = ScenarioStore(tmp_path / "w1"), ScenarioStore(tmp_path / "w2")
    assert len(a) == 8 and a.content_hash == b.content_hash


def test_ray_backend_gives_the_same_store(world, tmp_path):
    pytest.importorskip("ray")
    db2 = fx.write_log_db(tmp_path / "logs" / "b.db", replace(fx.LogSpec(name="b")))
    dbs = [world["db"], db2]
    import_nuplan(dbs, world["maps"], tmp_path / "local", progress=False, workers=1)
    r = runner.invoke(app, ["data", "import-nuplan", "--db", str(world["db"]), "--db", str(db2), "--maps",
                            str(world["maps"]), "--out", str(tmp_path / "ray"), "--backend", "ray", "--workers", "2"])
    assert r.exit_code == 0, r.output
    assert ScenarioStore(tmp_path / "ray").content_hash == ScenarioStore(tmp_path / "local").content_hash


def test_cli_import_and_bad_inputs(world, tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "a.db").write_bytes(world["db"].read_bytes())
    ok = ["data", "import-nuplan", "--db", str(logs), "--maps", str(world["maps"]), "--workers", "1"]
    r = runner.invoke(app, [*ok, "--out", str(tmp_path / "s"), "--types", "changing_lane,low_magnitude_speed"])
    assert r.exit_code == 0, r.output
    assert "imported 2 scenarios from 1 log(s)" in r.output

    fx.write_log_db(logs / "boston.db", replace(fx.LogSpec(name="boston"), map_version="us-ma-boston"))
    (logs / "junk.db").write_bytes(b"not sqlite" * 50)
    r = runner.invoke(app, [*ok, "--out", str(tmp_path / "s2")])
    assert r.exit_code == 2 and "boston.db" in r.output and "error:" in r.output
    assert not (tmp_path / "s2").exists()
    r = runner.invoke(app, [*ok, "--out", str(tmp_path / "s3"), "--skip-invalid", "--per-type", "1", "--limit", "3"])
    assert r.exit_code == 0, r.output
    assert "skipped: " in r.output and "us-ma-boston" in r.output and "junk.db: not a nuPlan log" in r.output
    assert "imported 3 scenarios" in r.output and len(ScenarioStore(tmp_path / "s3")) == 3


def test_cli_reports_missing_map_and_corrupt_blob(world, tmp_path):
    bad_maps = fx.write_maps_root(tmp_path / "maps", corrupt=("baseline_paths", 1100))
    r = runner.invoke(app, ["data", "import-nuplan", "--db", str(world["db"]), "--maps", str(bad_maps),
                            "--out", str(tmp_path / "s"), "--workers", "1"])
    assert r.exit_code == 2
    assert "layer 'baseline_paths' fid 1100: corrupt geometry blob" in r.output
    r = runner.invoke(app, ["data", "import-nuplan", "--db", str(world["db"]), "--maps", str(tmp_path / "nowhere"),
                            "--out", str(tmp_path / "s")])
    assert r.exit_code == 2 and "maps metadata not found" in r.output
    r = runner.invoke(app, ["data", "import-nuplan", "--db", str(world["db"]), "--maps", str(world["maps"]),
                            "--out", str(tmp_path / "s"), "--types", "starting_u_turn"])
    assert r.exit_code == 2 and "no scenarios to convert" in r.output
