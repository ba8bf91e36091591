"""ScenarioNet reader: resampling, windows, type mapping, map, lights, route, bad input, real nuScenes scenes."""

import copy
from collections import Counter

import numpy as np
import pandas as pd
import pytest
from sourcedata import SN_DIR, sn_ego_x, sn_scenario, to_ego, wrap, write_pickle

from gradcurriculum.scenario.contract import LANE_CHANNELS, validate_sample
from gradcurriculum.scenario.sources._resample import Resampler
from gradcurriculum.scenario.sources._safe_pickle import safe_load
from gradcurriculum.scenario.sources.scenarionet import (
    ScenarioNetError,
    find_scenario_files,
    import_scenarionet_dir,
    read_scenarionet,
    scenario_windows,
)
from gradcurriculum.scenario.store import ScenarioStore

RED = LANE_CHANNELS.index("light_red")
UNKNOWN = LANE_CHANNELS.index("light_unknown")


def _one(tmp_path, sc, **kw):
    path = write_pickle(tmp_path / f"{sc['id']}.pkl", sc)
    return read_scenarionet(path, **kw)


def test_synthetic_scenario_converts_to_the_contract(tmp_path):
    (sample, meta), = _one(tmp_path, sn_scenario())
    validate_sample(sample)
    assert meta["source_scenario_id"] == "synth-0" and meta["window_start_s"] == 0.0
    assert meta["map_name"] == "test-city" and meta["scenario_type"] == "unknown"
    assert len(meta["token"]) == 16 and int(meta["token"], 16) >= 0
    # Ego present row ~ (0, 0, 0, v, 0, a, 0): v = 6 + 0.5 * 2 s, a = 0.5.
    np.testing.assert_allclose(sample["ego_past"][-1], [0, 0, 0, 7.0, 0, 0.5, 0], atol=1e-5)
    t = 2.0 + 0.1 * np.arange(1, 81)
    np.testing.assert_allclose(sample["ego_future"][:, 0], sn_ego_x(t) - sn_ego_x(2.0), atol=1e-4)
    np.testing.assert_allclose(sample["ego_future"][:, 1:], 0.0, atol=1e-6)


def test_agent_types_sizes_and_dropped_objects(tmp_path):
    (sample, _), = _one(tmp_path, sn_scenario())
    nb = sample["neighbors_past"][sample["neighbors_valid"]]  # (k, 21, 11)
    assert len(nb) == 4  # car, ped, bike, far car; the cone is dropped
    assert nb[:, -1, 8:].sum(0).tolist() == [2, 1, 1]  # vehicle, pedestrian, bicycle
    car = nb[np.argmin(np.abs(nb[:, -1, 1] - 3.5))]
    ego_x = sn_ego_x(2.0)
    np.testing.assert_allclose(car[-1, :2], [30.0 + 10.0 - ego_x, 3.5], atol=1e-4)
    np.testing.assert_allclose(car[-1, 3:5], [5.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(car[-1, 6:8], [4.6, 1.9], atol=1e-6)
    ped = nb[nb[:, -1, 9] == 1][0]
    np.testing.assert_allclose(ped[-1, 2], np.pi / 2, atol=1e-6)
    # the pedestrian appears at 1.0 s: the 10 history frames before are unobserved
    k = int(np.flatnonzero(sample["neighbors_past"][:, -1, 9] == 1)[0])
    assert sample["neighbors_past_valid"][k].tolist() == [False] * 10 + [True] * 11


def test_lanes_lights_crosswalks_and_route(tmp_path):
    (sample, _), = _one(tmp_path, sn_scenario())
    lanes = sample["lanes"][sample["lanes_valid"].any(1)]
    assert len(lanes) == 3  # ego lane, left lane, oncoming; the bike lane and road line are not lanes
    ego_lane = lanes[np.all(np.abs(lanes[:, :, 1]) < 1e-4, axis=1)]
    assert len(ego_lane) == 1 and ego_lane[0, 0, RED] == 1 and ego_lane[0, :, 3:].sum() == 50
    others = lanes[~np.all(np.abs(lanes[:, :, 1]) < 1e-4, axis=1)]
    assert (others[:, :, UNKNOWN] == 1).all()
    cw = sample["crosswalks"][sample["crosswalks_valid"].any(1)]
    assert len(cw) == 1
    np.testing.assert_allclose(cw[0, 0, :2], cw[0, -1, :2], atol=1e-6)  # closed polygon
    ego_x = sn_ego_x(2.0)
    assert cw[0, :, 0].min() == pytest.approx(40.0 - ego_x, abs=1e-4)
    assert cw[0, :, 0].max() == pytest.approx(44.0 - ego_x, abs=1e-4)
    route = sample["route_lanes"][sample["route_lanes_valid"].any(1)]
    assert len(route) == 1  # only the lane driven on: not the parallel or oncoming lane
    np.testing.assert_allclose(route[0, :, 1], 0.0, atol=1e-4)


@pytest.mark.parametrize("state, channel", [("LANE_STATE_GO", 3), ("LANE_STATE_ARROW_CAUTION", 4),
                                            ("TRAFFIC_LIGHT_RED", 5), ("LANE_STATE_UNKNOWN", 6), (None, 6)])
def test_light_state_mapping(tmp_path, state, channel):
    sc = sn_scenario()
    sc["dynamic_map_states"]["tl0"]["state"]["object_state"] = [state] * sc["length"]
    (sample, _), = _one(tmp_path, sc)
    lanes = sample["lanes"][sample["lanes_valid"].any(1)]
    ego_lane = lanes[np.all(np.abs(lanes[:, :, 1]) < 1e-4, axis=1)][0]
    assert ego_lane[0, 3:].argmax() + 3 == channel


def test_resampling_from_2hz_interpolates_linearly(tmp_path):
    sc = sn_scenario(rate_hz=2.0)
    (scene, start), = scenario_windows(sc, "synthetic")
    grid = np.arange(101) * 0.1
    ts = sc["metadata"]["ts"]
    np.testing.assert_allclose(scene.ego_pose[:, 0], np.interp(grid, ts, sn_ego_x(ts)), atol=1e-9)
    np.testing.assert_allclose(scene.ego_velocity[:, 0], np.interp(grid, ts, 6.0 + 0.5 * ts), atol=1e-9)
    ped = int(np.flatnonzero(scene.agent_type == 1)[0])
    assert int(np.argmax(scene.agent_valid[ped])) == 10  # first observed at 1.0 s, never before
    (_, meta), = _one(tmp_path, sc)
    assert meta["source_rate_hz"] == 2.0


def test_resampling_from_20hz_lands_on_every_other_sample(tmp_path):
    sc = sn_scenario(rate_hz=20.0)
    (scene, _), = scenario_windows(sc, "synthetic")
    ts = sc["metadata"]["ts"][: 2 * 101 : 2]
    np.testing.assert_allclose(scene.ego_pose[:, 0], sn_ego_x(ts), atol=1e-9)
    (_, meta), = _one(tmp_path, sc)
    assert meta["source_rate_hz"] == 20.0


def test_angles_interpolate_along_the_shorter_arc():
    rs = Resampler(np.array([0.0, 1.0]), np.array([0.0, 0.5, 1.0]))
    got = rs.angles(np.array([3.0, -3.0]))
    np.testing.assert_allclose(wrap(got - np.array([3.0, np.pi, -3.0])), 0.0, atol=1e-12)


@pytest.mark.parametrize("stride, count", [(None, 1), (1.0, 11), (2.5, 5), (3.0, 4)])
def test_stride_window_count(tmp_path, stride, count):
    items = _one(tmp_path, sn_scenario(duration_s=20.0), stride_s=stride)
    assert len(items) == count
    starts = [m["window_start_s"] for _, m in items]
    assert starts == pytest.approx([i * (stride or 0) for i in range(count)])
    assert len({m["scenario_id"] for _, m in items}) == len({m["token"] for _, m in items}) == count
    for sample, m in items:  # each window's present is 2 s after its start
        x0 = sn_ego_x(m["window_start_s"] + 2.0)
        np.testing.assert_allclose(sample["ego_future"][-1, 0], sn_ego_x(m["window_start_s"] + 10.0) - x0, atol=1e-3)


def test_windows_where_the_ego_is_unobserved_are_left_out(tmp_path):
    sc = sn_scenario(duration_s=20.0)
    sc["tracks"]["ego"]["state"]["valid"][50] = 0.0  # t = 5.0 s
    assert [m["window_start_s"] for _, m in _one(tmp_path, sc, stride_s=1.0)] == [6.0, 7.0, 8.0, 9.0, 10.0]
    assert [m["window_start_s"] for _, m in _one(tmp_path, sc)] == [5.1]


def test_box_centre_is_moved_to_the_rear_axle(tmp_path):
    sc = sn_scenario(dataset="waymo")
    (scene, _), = scenario_windows(sc, "synthetic")
    np.testing.assert_allclose(scene.ego_pose[:, 0], sn_ego_x(np.arange(101) * 0.1) - 1.4, atol=1e-9)
    (sample, _), = _one(tmp_path, sc)
    car = sample["neighbors_past"][np.argmin(np.abs(sample["neighbors_past"][:, -1, 1] - 3.5))]
    assert car[-1, 0] == pytest.approx(40.0 - (sn_ego_x(2.0) - 1.4), abs=1e-4)


def _break(path, value):
    def f(sc):
        *keys, last = path
        d = sc
        for k in keys:
            d = d[k]
        if value is KeyError:
            del d[last]
        else:
            d[last] = value(d[last]) if callable(value) else value
        return sc
    return f


@pytest.mark.parametrize("mutate, field", [
    (_break(["metadata", "sdc_id"], KeyError), "metadata.sdc_id"),
    (_break(["metadata", "sdc_id"], "nobody"), "metadata.sdc_id"),
    (_break(["tracks", "ego", "state", "position"], lambda a: a[:-3]), "tracks['ego'].state.position"),
    (_break(["tracks", "car", "state", "heading"], "north"), "tracks['car'].state.heading"),
    (_break(["tracks"], [1, 2]), "'tracks'"),
    (_break(["map_features", "ego_lane", "polyline"], np.zeros(5)), "map_features['ego_lane'].polyline"),
    (_break(["dynamic_map_states", "tl0", "state", "object_state"], ["LANE_STATE_GO"]), "object_state"),
    (lambda sc: sn_scenario(duration_s=5.0), "metadata.ts"),
    (_break(["metadata", "ts"], KeyError), None),  # falls back on sample_rate x length: fine
])
def test_bad_input_names_file_and_field(tmp_path, mutate, field):
    sc = mutate(copy.deepcopy(sn_scenario()))
    if field is None:
        assert len(_one(tmp_path, sc)) == 1
        return
    with pytest.raises(ScenarioNetError) as e:
        _one(tmp_path, sc)
    assert "synth-0.pkl" in str(e.value) and field in str(e.value)


def test_not_a_dict_is_refused(tmp_path):
    path = write_pickle(tmp_path / "list.pkl", [1, 2, 3])
    with pytest.raises(ScenarioNetError, match="list.pkl: not a scenario description"):
        read_scenarionet(path)


def test_finds_files_with_and_without_summary_and_mapping(tmp_path):
    flat = tmp_path / "flat"
    for i in range(3):
        write_pickle(flat / f"s{i}.pkl", sn_scenario(sid=f"s{i}"))
    assert [p.name for p in find_scenario_files(flat)] == ["s0.pkl", "s1.pkl", "s2.pkl"]
    write_pickle(flat / "dataset_summary.pkl", {"s2.pkl": {"n": np.float64(1.0)}, "s0.pkl": {}})
    assert [p.name for p in find_scenario_files(flat)] == ["s0.pkl", "s2.pkl"]
    db = tmp_path / "db"
    write_pickle(db / "part_a" / "a.pkl", sn_scenario(sid="a"))
    write_pickle(db / "part_b" / "b.pkl", sn_scenario(sid="b"))
    write_pickle(db / "dataset_mapping.pkl", {"a.pkl": "part_a", "b.pkl": "part_b"})
    write_pickle(db / "dataset_summary.pkl", {"a.pkl": {}, "b.pkl": {}})
    assert find_scenario_files(db) == [db / "part_a" / "a.pkl", db / "part_b" / "b.pkl"]
    report = import_scenarionet_dir(db, tmp_path / "store", progress=False)
    assert report.written == 2
    assert sorted(ScenarioStore(tmp_path / "store").manifest["source_scenario_id"]) == ["a", "b"]


def test_bad_file_stops_the_import_and_skip_invalid_reports_it(tmp_path):
    src = tmp_path / "src"
    write_pickle(src / "good.pkl", sn_scenario(sid="good"))
    bad = sn_scenario(sid="bad")
    del bad["tracks"]["ego"]["state"]["valid"]
    write_pickle(src / "bad.pkl", bad)
    with pytest.raises(ScenarioNetError, match=r"bad.pkl: missing field \"tracks\['ego'\].state.valid\""):
        import_scenarionet_dir(src, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()
    report = import_scenarionet_dir(src, tmp_path / "out", skip_invalid=True, stride_s=2.0, progress=False)
    assert report.written == 2 and report.files == 1
    assert len(report.skipped) == 1 and "bad.pkl" in report.skipped[0] and "state.valid" in report.skipped[0]
    m = ScenarioStore(tmp_path / "out").manifest
    assert m["scenario_id"].tolist() == ["good_t0.0s", "good_t2.0s"]
    assert m["window_start_s"].tolist() == [0.0, 2.0] and (m["source"] == "scenarionet").all()


# --- real nuScenes scenes (ScenarioNet format) ------------------------------------------

KEPT = {"VEHICLE": 0, "PEDESTRIAN": 1, "CYCLIST": 2}


@pytest.fixture(scope="module")
def real_scenes():
    if not SN_DIR.is_dir():
        pytest.skip(f"real data not available: {SN_DIR} is absent")
    return {name: (safe_load(SN_DIR / f"{name}.pkl"), read_scenarionet(SN_DIR / f"{name}.pkl", stride_s=2.0))
            for name in ("scene-0757", "scene-0796")}


@pytest.mark.realdata
@pytest.mark.parametrize("name", ["scene-0757", "scene-0796"])
def test_real_scene_converts_and_matches_the_source(real_scenes, name):
    src, items = real_scenes[name]
    assert len(items) == int((src["length"] - 101) // 20) + 1
    ego = src["tracks"][src["metadata"]["sdc_id"]]["state"]
    for sample, meta in items:
        validate_sample(sample, meta["scenario_id"])
        assert meta["map_name"] == src["metadata"]["map"]
        p = int(round(meta["window_start_s"] * 10)) + 20  # source index of the present (source is 10 Hz)
        o, h = ego["position"][p, :2], ego["heading"][p]
        # Ego future: the source track transformed by hand (nuScenes ego_pose is the rear axle: no shift).
        np.testing.assert_allclose(sample["ego_future"][:, :2], to_ego(ego["position"][p + 1:p + 81, :2], o, h),
                                   atol=2e-4)
        np.testing.assert_allclose(sample["ego_future"][:, 2], wrap(ego["heading"][p + 1:p + 81] - h), atol=1e-5)
        # Present row ~ (0, 0, 0, v, 0, a, 0), v = the source velocity in the body frame.
        row = sample["ego_past"][-1]
        np.testing.assert_allclose(row[:3], 0.0, atol=1e-6)
        np.testing.assert_allclose(row[3:5], to_ego(ego["velocity"][p], (0, 0), h), atol=1e-4)
        assert abs(row[4]) < 0.1 * abs(row[3]) + 0.2 and abs(row[5]) < 5.0
        # Agents at the present: the nearest 20 of the kept types, counted from the source by hand.
        present = [(np.hypot(*(t["state"]["position"][p, :2] - o)), KEPT[t["type"]])
                   for k, t in src["tracks"].items()
                   if k != src["metadata"]["sdc_id"] and t["type"] in KEPT and t["state"]["valid"][p] > 0]
        nearest = sorted(present)[:20]
        assert sample["neighbors_valid"].sum() == len(nearest)
        got = Counter(sample["neighbors_past"][sample["neighbors_valid"], -1, 8:].argmax(-1).tolist())
        assert got == Counter(t for _, t in nearest)
        d_nb = np.hypot(*sample["neighbors_past"][sample["neighbors_valid"], -1, :2].T)
        np.testing.assert_allclose(d_nb, [d for d, _ in nearest], atol=1e-3)
        # nuScenes has lanes but no crosswalks in these files; no traffic lights.
        assert sample["lanes_valid"].any(1).sum() > 10 and not sample["crosswalks_valid"].any()
        assert (sample["lanes"][sample["lanes_valid"]][:, UNKNOWN] == 1).all()
        # Route lanes lie along the ego future (points within 45 m: farther lanes fall outside the 60 m map).
        route = sample["route_lanes"][sample["route_lanes_valid"]][:, :2]
        fut = sample["ego_future"][:, :2]
        fut = fut[np.hypot(*fut.T) < 45.0]
        assert len(route) and np.linalg.norm(fut[:, None] - route[None], axis=-1).min(1).mean() < 1.5


@pytest.mark.realdata
def test_real_database_imports_to_a_store(real_scenes, tmp_path):
    report = import_scenarionet_dir(SN_DIR, tmp_path / "store", workers=2, progress=False)
    assert report.written == 2 and not report.skipped
    m = ScenarioStore(tmp_path / "store").manifest
    assert m["scenario_id"].tolist() == ["scene-0757_t0.0s", "scene-0796_t0.0s"]
    assert m["map_name"].tolist() == ["boston-seaport", "singapore-queenstown"]
    assert isinstance(m, pd.DataFrame) and {"source_scenario_id", "window_start_s"} <= set(m.columns)
