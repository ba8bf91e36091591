"""The SUMO engine end to end: simulation, windows, lights, pedestrians, determinism, --net, --mix.

Small and fast: the user-supplied fixture network (tests/data/sumo/user_city.net.xml: one signalised
crossroads with a static 90 s program and zebra crossings, UTM-like coordinates) and short recordings.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from scenes import SUMO_NET

libsumo = pytest.importorskip("libsumo", reason="libsumo not installed (pip install libsumo==1.28.0)")

from shapely.geometry import Point, Polygon  # noqa: E402

from gradcurriculum.scenario.contract import GREEN, NUM_PAST, PEDESTRIAN, RED, UNKNOWN, YELLOW  # noqa: E402
from gradcurriculum.scenario.features import extract_features  # noqa: E402
from gradcurriculum.scenario.store import ScenarioStore  # noqa: E402
from gradcurriculum.sim.sumo import source as sumo  # noqa: E402
from gradcurriculum.sim.sumo.demand import DemandSpec  # noqa: E402
from gradcurriculum.sim.sumo.networks import load_network  # noqa: E402
from gradcurriculum.sim.sumo.simulate import _bodies_on_tracks, simulate  # noqa: E402
from gradcurriculum.sim.sumo.windows import window_candidates, window_scene  # noqa: E402

FIXTURE = SUMO_NET  # the tests' user-supplied network
PRESENT = NUM_PAST - 1
DEMAND = DemandSpec(vehicles_per_lane_km=12.0, pedestrians_per_km=40.0, duration_s=40.0, seed=5)


@pytest.fixture(scope="module")
def road():
    return load_network(FIXTURE)


@pytest.fixture(scope="module")
def rec(road):
    return simulate(FIXTURE, road, DEMAND, warmup_s=5.0, record_s=35.0, tls_every=10, sumo_seed=11)


@pytest.fixture
def short_runs(monkeypatch):
    """Short simulations, so a store of a few dozen windows takes seconds."""
    monkeypatch.setattr(sumo, "WARMUP_S", 5.0)
    monkeypatch.setattr(sumo, "RECORD_S", 25.0)


# ------------------------------------------------------------------ simulation and windows
def test_body_follows_the_front_round_a_corner():
    # A front bumper going east 20 m, then north 20 m, 1 m per frame; a 4 m body.
    east = np.stack([np.arange(21.0), np.zeros(21)], -1)
    north = np.stack([np.full(20, 20.0), np.arange(1.0, 21.0)], -1)
    front = np.concatenate([east, north])  # (41, 2)
    heading = np.where(np.arange(41) <= 20, 0.0, np.pi / 2)  # SUMO's segment heading jumps at the corner
    frames = np.arange(41)
    centre, h = _bodies_on_tracks(front, heading, np.zeros(41, int), frames, np.array([4.0]), np.array([True]))
    # On the straight parts the centre is 2 m behind the front along the path.
    np.testing.assert_allclose(centre[10], [8.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(centre[35], [20.0, 13.0], atol=1e-9)
    # Just after the corner the centre is still on the eastbound leg, not thrown sideways.
    np.testing.assert_allclose(centre[21], [19.0, 0.0], atol=1e-9)
    # The heading turns over the body's length instead of jumping by 90 degrees in one frame.
    assert np.abs(np.diff(h)).max() < np.pi / 4
    np.testing.assert_allclose(h[[5, 40]], [0.0, np.pi / 2], atol=1e-9)
    # Before the track starts the body extends straight back along the first heading.
    np.testing.assert_allclose(centre[0], [-2.0, 0.0], atol=1e-9)


def test_recording_is_consistent(rec, road):
    assert rec.xy.shape[:2] == rec.valid.shape == rec.speed.shape
    assert len(rec.t) == 350 and np.isclose(rec.t[1] - rec.t[0], 0.1)
    vehicles = rec.kind != PEDESTRIAN
    assert vehicles.any() and (~vehicles).any()
    # Speeds agree with the displacement of the box centres (the body follows its track).
    k = np.flatnonzero(vehicles & rec.valid[:, 100:111].all(1))
    step = np.linalg.norm(rec.xy[k, 101:111] - rec.xy[k, 100:110], axis=-1)  # (n, 10) [m per 0.1 s]
    np.testing.assert_allclose(step.sum(1), rec.speed[k, 101:111].sum(1) * 0.1, atol=0.05)
    # Lanes are SUMO lane ids of the network (internal ones included) where a vehicle is valid.
    # (the rest: the bus-only lane and internal lanes that cars may not use, which the RoadMap leaves out)
    on = rec.lane[vehicles][rec.valid[vehicles]]
    assert all(isinstance(lid, str) and lid for lid in on)
    assert np.mean([lid in road.lane_index for lid in on]) > 0.9


def test_windows_start_from_the_recorded_ego(rec, road):
    cand = window_candidates(rec, 10, road)
    assert len(cand) > 0 and (cand[:, 1] % 10 == 0).all()
    a, p = (int(x) for x in cand[len(cand) // 2])
    s = extract_features(window_scene(rec, road, a, p))
    # Ego frame: the present pose is the origin with heading 0; its speed is the recorded one.
    np.testing.assert_allclose(s["ego_past"][PRESENT, :3], 0.0, atol=1e-5)
    assert np.isclose(np.hypot(*s["ego_past"][PRESENT, 3:5]), rec.speed[a, p], atol=1e-4)
    # The future path is as long as the recorded speeds say.
    path = np.linalg.norm(np.diff(np.concatenate([[[0, 0]], s["ego_future"][:, :2]]), axis=0), axis=1).sum()
    assert np.isclose(path, rec.speed[a, p + 1:p + 81].sum() * 0.1, rtol=0.02, atol=0.1)
    assert s["lanes_valid"].any(1).sum() > 5 and s["route_lanes_valid"].any()


def _expected_state(program, start_s: float, t: float) -> str:
    """The state of a static program that was at ``start_s`` seconds into its cycle at time 0."""
    durations = np.array([float(d) for d, _ in program])
    pos = (start_s + t) % durations.sum()
    return program[int(np.searchsorted(np.cumsum(durations), pos, side="right"))][1]


def test_light_states_follow_the_signal_program(rec, road):
    # The program and the connections' signal links, read from the file itself.
    root = ET.parse(FIXTURE).getroot()
    tl = root.find("tlLogic")
    program = [(p.get("duration"), p.get("state")) for p in tl.findall("phase")]
    cycle = sum(float(d) for d, _ in program)
    assert rec.tls_ids == (tl.get("id"),)
    # simulate() starts each light at a uniform point of its cycle drawn from default_rng(sumo_seed), in order.
    start = np.random.default_rng(11).uniform(0.0, cycle)
    checked = 0
    for frame, states in rec.tls_states.items():
        t = float(rec.t[frame]) + 0.1  # frame k is the state after k + 1 steps of 0.1 s (SUMO's FCD stamps)
        durations = np.cumsum([float(d) for d, _ in program])
        margin = np.abs(((start + t) % cycle) - np.concatenate([[0], durations])).min()
        if margin < 0.15:  # too close to a phase switch to call
            continue
        assert states[0] == _expected_state(program, start, t), f"t = {t} s"
        checked += 1
    assert checked >= 25
    # The features' one-hot on the connectors: the state character of each connector's link.
    link_of_via = {c.get("via"): int(c.get("linkIndex")) for c in root.findall("connection")
                   if c.get("tl") == tl.get("id") and c.get("via")}
    char = {"G": GREEN, "g": GREEN, "y": YELLOW, "r": RED}
    for frame in sorted(rec.tls_states)[3:6]:
        state = rec.tls_states[frame][0]
        lanes = road.lanes_near(road.lane_xy[0][0], 1e4)
        got = road.light_states(rec.tls_states[frame], lanes)
        for lane, light in zip(lanes, got):
            lid = road.lane_ids[lane]
            first = lid if lid in link_of_via else None
            if first is None:
                continue
            assert light == char[state[link_of_via[first]]], lid
        assert (got[[road.lane_ids[i] not in link_of_via and road.lane_tls[i] < 0 for i in lanes]] == UNKNOWN).all()


def test_a_crossing_pedestrian_appears_in_the_features(rec, road):
    crossings = [Polygon(p) for p in road.crosswalk_xy]
    peds = np.flatnonzero(rec.kind == PEDESTRIAN)
    cand = window_candidates(rec, 10, road)
    found = 0
    for p in np.unique(cand[:, 1]):
        on = [i for i in peds if rec.valid[i, p] and any(c.contains(Point(rec.xy[i, p])) for c in crossings)]
        if not on:
            continue
        cars = cand[cand[:, 1] == p, 0]
        d = np.linalg.norm(rec.xy[cars, p][:, None] - rec.xy[on, p][None], axis=-1)  # (cars, peds) [m]
        if d.min() > 30:
            continue
        i, j = np.unravel_index(np.argmin(d), d.shape)
        ego, ped = int(cars[i]), int(on[j])
        s = extract_features(window_scene(rec, road, ego, int(p)))
        # The pedestrian's ego-frame position, computed here from the recording.
        origin = rec.xy[ego, p] - 0.282 * rec.size[ego, 0] * np.array([np.cos(rec.heading[ego, p]),
                                                                        np.sin(rec.heading[ego, p])])
        c, sn = np.cos(rec.heading[ego, p]), np.sin(rec.heading[ego, p])
        d = rec.xy[ped, p] - origin
        local = np.array([c * d[0] + sn * d[1], -sn * d[0] + c * d[1]])
        slots = np.flatnonzero(s["neighbors_valid"] & (s["neighbors_past"][:, PRESENT, 9] == 1.0))
        dist = np.linalg.norm(s["neighbors_past"][slots, PRESENT, :2] - local, axis=-1)
        assert dist.min() < 0.01  # the pedestrian is a neighbour, typed pedestrian, where it is
        slot = slots[np.argmin(dist)]
        walks = [Polygon(w[v][:, :2]) for w, v in zip(s["crosswalks"], s["crosswalks_valid"]) if v.sum() >= 3]
        assert any(w.buffer(0.05).contains(Point(s["neighbors_past"][slot, PRESENT, :2])) for w in walks)
        found += 1
        if found >= 3:
            break
    assert found >= 1


# ------------------------------------------------------------------ the source
def test_same_bytes_with_one_or_two_workers_and_schema(tmp_path, short_runs):
    a = sumo.synthesize_store(tmp_path / "a", train=24, val=8, seed=3, net=FIXTURE, workers=1, progress=False)
    b = sumo.synthesize_store(tmp_path / "b", train=24, val=8, seed=3, net=FIXTURE, workers=2, progress=False)
    sa, sb = ScenarioStore(a), ScenarioStore(b)
    assert sa.content_hash == sb.content_hash
    for name in ("ego_past", "lanes", "neighbors_future"):
        assert (tmp_path / "a" / f"{name}.npy").read_bytes() == (tmp_path / "b" / f"{name}.npy").read_bytes()
    m = sa.manifest
    assert (m["source"] == "sumo").all() and set(m["map_name"]) == {"user_city"}
    assert (m["split"] == "train").sum() == 24 and (m["split"] == "val").sum() == 8
    assert m["scenario_id"].is_unique
    # Each split spans >= 4 simulations (groups), never shared between splits.
    groups = m.groupby("split")["group"].nunique()
    assert groups["train"] >= 4 and groups["val"] >= 4
    assert not set(m.loc[m.split == "train", "group"]) & set(m.loc[m.split == "val", "group"])
    schema = json.loads((tmp_path / "a" / "schema.json").read_text())["sumo"]
    assert schema["sumo_version"].startswith("1.28") and schema["net"] == str(FIXTURE)
    used = {s["group"] for s in schema["simulations"]}
    assert used == set(m["group"]) and all(len(s["net_sha256"]) == 64 for s in schema["simulations"])
    # A different seed gives different windows.
    c = sumo.synthesize_store(tmp_path / "c", train=24, val=8, seed=4, net=FIXTURE, workers=1, progress=False)
    assert ScenarioStore(c).content_hash != sa.content_hash


def test_windows_per_sim_caps_each_simulation(tmp_path, short_runs):
    out = sumo.synthesize_store(tmp_path / "w", train=24, val=0, seed=3, net=FIXTURE, workers=1, progress=False,
                                windows_per_sim=2)
    m = ScenarioStore(out).manifest
    per_sim = m.groupby("group").size()
    # Below the default cap for 24 windows (a tenth: 3), so only the option can hold each simulation to 2.
    assert sumo.split_cap(24) == 3
    assert len(m) == 24 and per_sim.max() <= 2 and len(per_sim) >= 12  # 24 windows need >= 12 simulations of 2
    assert json.loads((out / "schema.json").read_text())["sumo"]["windows_per_sim"] == 2
    with pytest.raises(ValueError, match="windows_per_sim must be a positive integer"):
        next(sumo.generate(4, 0, "train", net=FIXTURE, progress=False, windows_per_sim=0))


def test_mix_is_met_by_choosing_windows_by_tag(tmp_path, short_runs):
    mix = {"stationary_at_traffic_light": 1.0, "on_lane_no_lead": 1.0}
    out = sumo.synthesize_store(tmp_path / "m", train=20, val=0, seed=1, net=FIXTURE, mix=mix, workers=1,
                                progress=False)
    st = ScenarioStore(out)
    types = st.manifest["scenario_type"].value_counts()
    assert set(types.index) <= set(mix) and len(st) == 20
    # The stored type is the tagger's own verdict on the stored features.
    from gradcurriculum.scenario.tags import primary_type, tag_batch

    again = primary_type(tag_batch(st.gather(np.arange(len(st)))))
    assert list(again) == list(st.manifest["scenario_type"])
    achieved = json.loads((out / "schema.json").read_text())["sumo"]["achieved_mix"]
    assert set(achieved) == set(types.index) and np.isclose(sum(achieved.values()), 1.0)


def test_bad_mix_and_net_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown SUMO scenario types.*cut_in_typo"):
        sumo.normalise_mix({"cut_in_typo": 1.0})
    with pytest.raises(FileNotFoundError, match="no such file"):
        sumo.sim_plan(0, "train", 0, net=tmp_path / "missing.net.xml")
    bad = tmp_path / "bad.net.xml"
    bad.write_text("<routes/>")
    with pytest.raises(ValueError, match="bad.net.xml"):
        sumo.synthesize_store(tmp_path / "s", train=2, val=0, net=bad, progress=False)
    assert not (tmp_path / "s").exists()  # nothing half-written


def test_cli_synth_sumo_with_user_net(tmp_path, short_runs):
    from typer.testing import CliRunner

    from gradcurriculum.cli import app

    runner = CliRunner()
    res = runner.invoke(app, ["data", "synth", "--engine", "sumo", "--net", str(FIXTURE), "--out",
                              str(tmp_path / "s"), "--train", "6", "--val", "2", "--workers", "1", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert len(ScenarioStore(tmp_path / "s")) == 8
    # The removed family simulator is refused by name, with what replaced it; nothing is written.
    res = runner.invoke(app, ["data", "synth", "--engine", "synthetic", "--train", "2", "--out", str(tmp_path / "u")])
    assert res.exit_code != 0 and "synthetic" in res.output and "removed" in res.output
    assert not (tmp_path / "u").exists()
    res = runner.invoke(app, ["data", "synth", "--mix", "cut_in", "--train", "2", "--out", str(tmp_path / "v")])
    assert res.exit_code != 0 and "not type=share" in res.output
    res = runner.invoke(app, ["data", "info", str(tmp_path / "s")])
    assert res.exit_code == 0 and "scenario_type" in res.output


def _hard_spans(rec, decel_mps2: float) -> int:
    """Vehicle 0.5 s spans (of speed) that slow at more than decel_mps2."""
    from gradcurriculum.scenario.contract import VEHICLE

    cars = (rec.kind == VEHICLE)[:, None] & rec.valid
    drop = (rec.speed[:, :-5] - rec.speed[:, 5:]) / 0.5  # (N, T - 5) [m/s^2]
    return int((drop > decel_mps2)[cars[:, :-5] & cars[:, 5:]].sum())


def test_scripted_hard_brakes(road, monkeypatch):
    from gradcurriculum.sim.sumo import events

    monkeypatch.setattr(events, "BRAKE_PROB_PER_S", 0.0)
    calm = simulate(FIXTURE, road, DEMAND, warmup_s=5.0, record_s=30.0, sumo_seed=3)
    monkeypatch.setattr(events, "BRAKE_PROB_PER_S", 0.2)
    braking = simulate(FIXTURE, road, DEMAND, warmup_s=5.0, record_s=30.0, sumo_seed=3)
    # SUMO's own drivers here never slow at 3.5 m/s^2 over half a second; the scripted brakes do.
    assert _hard_spans(calm, 3.4) == 0
    assert _hard_spans(braking, 3.4) >= 10
    # ... and never beyond the largest drawn deceleration (6 m/s^2) by more than a step's rounding.
    assert _hard_spans(braking, events.BRAKE_MPS2[1] + 0.3) == 0
    # The draws are a pure function of (seed, step, vehicle): a re-run makes the same choices.
    assert events._uniforms(3, 120, "v7") == events._uniforms(3, 120, "v7") != events._uniforms(3, 130, "v7")


def _same_edge_lane_changes(rec) -> int:
    """Frames where a car moves from one lane of a street to another lane of the same street."""
    n = 0
    for i in np.flatnonzero(np.char.startswith(rec.vtype.astype(str), "passenger")):
        lanes = [ln for ln in rec.lane[i][rec.valid[i]] if ln and not ln.startswith(":")]
        n += sum(a != b and a.rsplit("_", 1)[0] == b.rsplit("_", 1)[0] for a, b in zip(lanes, lanes[1:]))
    return n


def test_scripted_cut_ins(monkeypatch):
    from gradcurriculum.sim.sumo import events

    # A shipped network with two-lane streets (the fixture's are too short to cut in safely).
    plan = sumo.sim_plan(0, "train", 0)
    assert "_l2_" in plan.net_name
    net = load_network(plan.net_path)
    demand = DemandSpec(**plan.demand)
    monkeypatch.setattr(events, "BRAKE_PROB_PER_S", 0.0)
    monkeypatch.setattr(events, "CUT_IN_PROB_PER_S", 0.0)
    calm = simulate(plan.net_path, net, demand, warmup_s=10.0, record_s=30.0, sumo_seed=plan.sumo_seed)
    monkeypatch.setattr(events, "CUT_IN_PROB_PER_S", 1.0)
    cutting = simulate(plan.net_path, net, demand, warmup_s=10.0, record_s=30.0, sumo_seed=plan.sumo_seed)
    # SUMO's own drivers change lanes now and then; the scripted cut-ins add more.
    assert _same_edge_lane_changes(cutting) >= _same_edge_lane_changes(calm) + 5
    assert events._uniforms(3, 120, "v7", "cut_in") != events._uniforms(3, 120, "v7")  # draws of their own


def test_simulations_that_give_no_window_do_not_fill_a_round(monkeypatch):
    """A split whose first simulations gave nothing plans one more at a time, not all up to max_sims at once
    (the mean yield 0 of the old estimate planned every remaining simulation in one round)."""
    calls = []

    def fake(task):
        plan, _mix, _limit = task
        calls.append(plan.index)
        if plan.index < 2:  # the first two simulations give no admissible window
            return {f.name: np.zeros((0, *f.shape), f.dtype) for f in sumo.FIELDS}, []
        return ({f.name: np.zeros((1, *f.shape), f.dtype) for f in sumo.FIELDS},
                [{"scenario_type": "stationary", "scenario_id": f"w{plan.index}"}])

    monkeypatch.setattr(sumo, "simulate_windows", fake)
    monkeypatch.setattr(sumo, "expected_yield", lambda plan, cap: 0.0)  # as a yield-0 network would measure
    out = list(sumo.generate(1, seed=0, split="train", net=FIXTURE, workers=1, progress=False))
    assert [m["scenario_id"] for _, m in out] == ["w2"]
    assert calls == [0, 1, 2]  # one simulation per round until one gives a window
