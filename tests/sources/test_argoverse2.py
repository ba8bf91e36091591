"""Argoverse 2 reader: window at step 29, type mapping, sizes, crosswalks, route over the lane graph, bad input."""

import numpy as np
import pytest
from sourcedata import AV2_DIR, av2_ego_xy, av2_frames, av2_map, to_ego, wrap, write_av2_dir

from gradcurriculum.scenario.contract import validate_sample
from gradcurriculum.scenario.sources.argoverse2 import (
    DEFAULT_SIZE_M,
    Av2Error,
    find_scenario_dirs,
    import_av2_dir,
    read_av2,
)
from gradcurriculum.scenario.store import ScenarioStore


def test_present_is_step_29_and_future_is_steps_30_to_109(tmp_path):
    sample, meta = read_av2(write_av2_dir(tmp_path))
    validate_sample(sample)
    assert meta["scenario_id"] == meta["source_scenario_id"] == "synth-av2"
    assert meta["map_name"] == "testville" and meta["window_start_s"] == 0.9 and len(meta["token"]) == 16
    o = av2_ego_xy(29)
    np.testing.assert_allclose(sample["ego_future"][:, :2], to_ego(av2_ego_xy(np.arange(30, 110)), o, 0.5), atol=1e-4)
    np.testing.assert_allclose(sample["ego_future"][:, 2], 0.0, atol=1e-6)
    np.testing.assert_allclose(sample["ego_past"][:, :2], to_ego(av2_ego_xy(np.arange(9, 30)), o, 0.5), atol=1e-4)
    v = 5.0 + 0.2 * 2.9
    np.testing.assert_allclose(sample["ego_past"][-1], [0, 0, 0, v, 0, 0.2, 0], atol=1e-5)


def test_object_types_are_mapped_and_sized(tmp_path):
    sample, _ = read_av2(write_av2_dir(tmp_path))
    nb = sample["neighbors_past"][sample["neighbors_valid"]]  # (k, 21, 11)
    assert len(nb) == 5  # vehicle, bus, pedestrian, cyclist, motorcyclist; the rest dropped
    # track j is at x = 110 + 5 j: identify each kept slot by its position at the present
    o = av2_ego_xy(29)
    kinds = ["vehicle", "bus", "pedestrian", "cyclist", "motorcyclist"]
    for j, kind in enumerate(kinds):
        xy = to_ego([110.0 + 5 * j, 190.0 + 0.3 * 29], o, 0.5)
        slot = nb[np.argmin(np.linalg.norm(nb[:, -1, :2] - xy, axis=1))]
        np.testing.assert_allclose(slot[-1, :2], xy, atol=1e-4)
        np.testing.assert_allclose(slot[-1, 2], wrap(1.2 - 0.5), atol=1e-6)
        np.testing.assert_allclose(slot[-1, 3:5], to_ego([0.1, 3.0], (0, 0), 0.5), atol=1e-5)
        np.testing.assert_allclose(slot[-1, 6:8], DEFAULT_SIZE_M[kind], atol=1e-6)
        assert slot[-1, 8:].argmax() == {"vehicle": 0, "bus": 0, "pedestrian": 1}.get(kind, 2)
    # tracks start at step 3, so all 21 history frames (9-29) are observed, and all 80 future steps
    assert sample["neighbors_past_valid"][sample["neighbors_valid"]].all()
    assert sample["neighbors_future_valid"][sample["neighbors_valid"]].all()


def test_lanes_crosswalks_and_route_over_the_lane_graph(tmp_path):
    sample, _ = read_av2(write_av2_dir(tmp_path))
    assert sample["lanes_valid"].any(1).sum() == 4  # the BIKE lane is dropped
    assert (sample["lanes"][sample["lanes_valid"]][:, 6] == 1).all()  # no light states in AV2: unknown
    cw = sample["crosswalks"][sample["crosswalks_valid"].any(1)]
    assert len(cw) == 1
    o, fwd, left = np.array([100.0, 200.0]), np.array([np.cos(0.5), np.sin(0.5)]), np.array([-np.sin(0.5), np.cos(0.5)])
    corners = to_ego([o + 30 * fwd - 6 * left, o + 30 * fwd + 6 * left, o + 34 * fwd + 6 * left,
                      o + 34 * fwd - 6 * left], av2_ego_xy(29), 0.5)
    np.testing.assert_allclose(cw[0, 0, :2], corners[0], atol=1e-4)  # edge1 start
    np.testing.assert_allclose(cw[0, -1, :2], corners[0], atol=1e-4)  # closed
    for c in corners:  # every corner of edge1 -> reversed edge2 is on the resampled outline
        assert np.linalg.norm(cw[0, :, :2] - c, axis=1).min() < 1.0
    route = sample["route_lanes"][sample["route_lanes_valid"].any(1)]
    assert len(route) == 3  # lanes 1 -> 2 -> 3; not the parallel lane 4
    fut = sample["ego_future"][:, :2]
    assert np.linalg.norm(fut[:, None] - route.reshape(-1, 3)[None, :, :2], axis=-1).min(1).mean() < 0.5


def test_route_gap_is_filled_along_successors(tmp_path):
    amap = av2_map()
    amap["lane_segments"]["2"]["centerline"] = amap["lane_segments"]["2"]["centerline"][:2]  # too short to match
    amap["lane_segments"]["2"]["centerline"][1] = dict(amap["lane_segments"]["2"]["centerline"][0])
    amap["lane_segments"]["2"]["centerline"][1]["x"] += 0.01
    sample, _ = read_av2(write_av2_dir(tmp_path, amap=amap))
    assert sample["route_lanes_valid"].any(1).sum() == 3  # lane 2 re-inserted between 1 and 3


def _drop(col):
    return lambda df: df.drop(columns=[col])


@pytest.mark.parametrize("mutate, message", [
    (_drop("position_x"), "missing column(s) ['position_x']"),
    (_drop("city"), "missing column(s) ['city']"),
    (lambda df: df.assign(heading="north"), "column 'heading'"),
    (lambda df: df[df["track_id"] != "AV"], "no ego track 'AV'"),
    (lambda df: df[df["timestep"] < 50], "lacks steps 50-109"),  # a test-split scenario: no future
    (lambda df: df.assign(timestep=df["timestep"] + 5), "column 'timestep'"),
    (lambda df: df.assign(position_y=np.where(df["timestep"] == 7, np.nan, df["position_y"])), "'position_y'"),
    (lambda df: df.assign(scenario_id=np.where(df["timestep"] == 7, "other", df["scenario_id"])), "'scenario_id'"),
])
def test_bad_parquet_names_file_and_column(tmp_path, mutate, message):
    d = write_av2_dir(tmp_path, df=mutate(av2_frames()))
    with pytest.raises(Av2Error) as e:
        read_av2(d)
    assert "scenario_synth-av2.parquet" in str(e.value) and message in str(e.value)


def test_corrupt_parquet_and_missing_or_bad_map(tmp_path):
    d = write_av2_dir(tmp_path / "a")
    (d / "scenario_synth-av2.parquet").write_bytes(b"PAR1 this is not parquet")
    with pytest.raises(Av2Error, match="scenario_synth-av2.parquet: not a readable parquet file"):
        read_av2(d)
    d = write_av2_dir(tmp_path / "b")
    (d / "log_map_archive_synth-av2.json").unlink()
    with pytest.raises(Av2Error, match=r"synth-av2: log_map_archive_\*.json missing"):
        read_av2(d)
    d = write_av2_dir(tmp_path / "c")
    (d / "log_map_archive_synth-av2.json").write_text("{not json")
    with pytest.raises(Av2Error, match="log_map_archive_synth-av2.json: not a readable JSON map"):
        read_av2(d)
    amap = av2_map()
    del amap["pedestrian_crossings"]
    with pytest.raises(Av2Error, match="missing field 'pedestrian_crossings'"):
        read_av2(write_av2_dir(tmp_path / "d", amap=amap))
    amap = av2_map()
    amap["lane_segments"]["3"]["centerline"] = [{"x": 1.0}]
    with pytest.raises(Av2Error, match=r"lane_segments\['3'\].centerline"):
        read_av2(write_av2_dir(tmp_path / "e", amap=amap))


def test_import_stops_on_a_bad_scenario_and_skip_invalid_reports_it(tmp_path):
    root = tmp_path / "root"
    write_av2_dir(root / "train", sid="good-1")
    write_av2_dir(root / "train", sid="good-2")
    write_av2_dir(root / "val", sid="bad", df=av2_frames("bad").drop(columns=["velocity_y"]))
    assert [d.name for d in find_scenario_dirs(root)] == ["good-1", "good-2", "bad"]
    with pytest.raises(Av2Error, match="velocity_y"):
        import_av2_dir(root, tmp_path / "store", progress=False)
    assert not (tmp_path / "store").exists()
    report = import_av2_dir(root, tmp_path / "store", skip_invalid=True, workers=2, progress=False)
    assert report.written == 2 and len(report.skipped) == 1
    assert "scenario_bad.parquet" in report.skipped[0] and "velocity_y" in report.skipped[0]
    m = ScenarioStore(tmp_path / "store").manifest
    assert m["scenario_id"].tolist() == ["good-1", "good-2"] and (m["source"] == "argoverse2").all()


@pytest.mark.realdata
def test_real_av2_scenario_matches_the_parquet_by_hand():
    if not AV2_DIR.is_dir():
        pytest.skip(f"real data not available: {AV2_DIR} is absent")
    (d,) = find_scenario_dirs(AV2_DIR)
    sample, meta = read_av2(d)
    validate_sample(sample)
    import pandas as pd

    df = pd.read_parquet(next(d.glob("scenario_*.parquet")))
    av = df[df["track_id"] == "AV"].sort_values("timestep")
    xy, h = av[["position_x", "position_y"]].to_numpy(), av["heading"].to_numpy()
    o, h0 = xy[29], h[29]
    assert meta["map_name"] == "austin" and meta["scenario_id"] == df["scenario_id"].iloc[0]
    assert sample["ego_future"].shape == (80, 3)
    np.testing.assert_allclose(sample["ego_future"][:, :2], to_ego(xy[30:110], o, h0), atol=1e-4)
    np.testing.assert_allclose(sample["ego_future"][:, 2], wrap(h[30:110] - h0), atol=1e-5)
    np.testing.assert_allclose(sample["ego_past"][:, :2], to_ego(xy[9:30], o, h0), atol=1e-4)
    v = av[["velocity_x", "velocity_y"]].to_numpy()[29]
    np.testing.assert_allclose(sample["ego_past"][-1, 3:5], to_ego(v, (0, 0), h0), atol=1e-4)
    # Agents at step 29 of the kept types, nearest 20, counted by hand.
    kept = {"vehicle": 0, "bus": 0, "pedestrian": 1, "cyclist": 2, "motorcyclist": 2}
    now = df[(df["timestep"] == 29) & (df["track_id"] != "AV") & df["object_type"].isin(list(kept))]
    d_src = np.sort(np.hypot(now["position_x"] - o[0], now["position_y"] - o[1]).to_numpy())[:20]
    assert sample["neighbors_valid"].sum() == len(d_src) == 16
    np.testing.assert_allclose(np.sort(np.hypot(*sample["neighbors_past"][sample["neighbors_valid"], -1, :2].T)),
                               d_src, atol=1e-3)
    assert sample["crosswalks_valid"].any(1).sum() >= 1
    route = sample["route_lanes"][sample["route_lanes_valid"]][:, :2]
    fut = sample["ego_future"][:, :2]
    assert len(route) and np.linalg.norm(fut[:, None] - route[None], axis=-1).min(1).mean() < 1.5
