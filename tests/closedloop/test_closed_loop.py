"""Closed-loop evaluation: the loop, the reference planners, the metrics, the API and the CLI."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from gradcurriculum.closedloop import (
    ClosedLoopError,
    ClosedLoopWorld,
    ConstantVelocityPlanner,
    ExpertReplayPlanner,
    GameFormerPlanner,
    animate_rollout,
    evaluate_closed_loop,
    evaluate_scenarios,
    run_closed_loop,
    scenarios_from_specs,
    scenarios_from_store,
)
from gradcurriculum.closedloop.metrics import scenario_metrics
from gradcurriculum.scenario.contract import FIELDS
from gradcurriculum.scenario.store import ScenarioStore
from gradcurriculum.sim import maps
from gradcurriculum.sim.agents import Cast
from gradcurriculum.sim.expert import EGO_FRONT, expert
from gradcurriculum.sim.families import _ego_before_stop, _offset_for
from gradcurriculum.sim.roads import SignalPlan
from gradcurriculum.sim.world import ScenarioSpec

INPUTS = [f.name for f in FIELDS if "future" not in f.name]  # what a planner reads


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    from gradcurriculum.sim.source import synthesize_store

    return synthesize_store(tmp_path_factory.mktemp("cl") / "store", train=2, val=14, seed=11, progress=False)


@pytest.fixture(scope="module")
def expert_rows(store):
    scen = scenarios_from_store(store, "val")
    return scen, run_closed_loop(scen, ExpertReplayPlanner(), "nonreactive")


# ---------------------------------------------------------------- hand-made scenarios
def red_light_spec() -> ScenarioSpec:
    """Alone on a straight approach to a four-way whose light stays red for the whole horizon."""
    rng = np.random.default_rng(0)
    net = maps.four_way(3.5, 1, maps.JUNCTION_SKEWS[0])
    r = net.info["routes"][(0, 0, "straight")]
    plan = SignalPlan(20.0, 20.0, 3.5, 1.5)
    offset = _offset_for(plan, net.routes[r].signal, "red", -4.5)  # red from t = -4.5 s for 26.5 s
    cast = Cast(net, rng, 13.4)
    cast.add(expert(r, _ego_before_stop(net, r, 40.0, 10.0), 10.0, 13.4, rng))
    return ScenarioSpec("red_light", net, cast, plan, offset, (0.0, 0.0, 0.0))


def slow_lead_spec() -> ScenarioSpec:
    """A slow lead (4 m/s) 30 m ahead of the ego (12 m/s) in its lane."""
    rng = np.random.default_rng(1)
    net = maps.straight_road(3.5, 2, 1)
    r = net.info["fwd"][1]
    cast = Cast(net, rng, 13.4)
    cast.add(expert(r, 60.0, 12.0, 13.4, rng))
    cast.vehicle(r, 60.0 + EGO_FRONT + 30.0 + 2.3, v=4.0, v_des=4.0, kind="car", size=(4.6, 1.8), check=False)
    return ScenarioSpec("slow_lead", net, cast, pose=(0.0, 0.0, 0.0))


def cut_in_spec() -> ScenarioSpec:
    """Ego in the right lane; a car in the left lane a little behind, a bit faster."""
    rng = np.random.default_rng(2)
    net = maps.straight_road(3.5, 2, 1)
    cast = Cast(net, rng, 13.4)
    cast.add(expert(net.info["fwd"][1], 90.0, 10.0, 13.4, rng, v_des=10.0))
    cast.vehicle(net.info["fwd"][0], 62.0, v=11.0, v_des=11.0, kind="car", size=(4.6, 1.8), check=False)
    return ScenarioSpec("cut_in_test", net, cast, pose=(0.0, 0.0, 0.0))


class LaneChangeLeft:
    """Keeps its speed and moves one lane left over 2.5 s (the lanes run along +x)."""

    name = "lane-change-left"

    def __init__(self, width: float = 3.5, duration: float = 2.5):
        self.width, self.duration, self.start = width, duration, None

    def plan(self, batch, context):
        if self.start is None:
            self.start = context.ego_pose.copy()
        out = np.zeros((len(context.ego_pose), 80, 3))
        for b, (x, y, yaw) in enumerate(context.ego_pose):
            t = context.time_s + 0.1 * np.arange(1, 81)
            u = np.clip(t / self.duration, 0.0, 1.0)
            prof = 10 * u ** 3 - 15 * u ** 4 + 6 * u ** 5
            gx = self.start[b, 0] + 10.0 * t
            gy = self.start[b, 1] + self.width * prof
            gh = np.arctan2(np.gradient(gy, t), 10.0)
            c, s = np.cos(yaw), np.sin(yaw)
            out[b, :, 0] = c * (gx - x) + s * (gy - y)
            out[b, :, 1] = -s * (gx - x) + c * (gy - y)
            out[b, :, 2] = gh - yaw
        return out


def _one(spec_fn, planner, agents="nonreactive", horizon=10.0):
    scen = scenarios_from_specs({spec_fn.__name__: spec_fn})
    ro = run_closed_loop(scen, planner, agents, horizon)[0]
    return ro, scenario_metrics(ro)


# ---------------------------------------------------------------- the loop
def test_step0_features_are_the_stored_features(store):
    st = ScenarioStore(store)
    scen = scenarios_from_store(store, "val")
    rows = np.array([s.row for s in scen])
    for agents in ("nonreactive", "reactive"):
        feats = ClosedLoopWorld(scen, agents, 1.0).features(0, list(range(len(scen))))
        for name in INPUTS:
            np.testing.assert_array_equal(feats[name], st.arrays[name][rows], err_msg=f"{agents} {name}")


def test_expert_replay_reproduces_the_log_and_scores_near_the_maximum(expert_rows):
    _, rollouts = expert_rows
    rows = pd.DataFrame([scenario_metrics(r) for r in rollouts])
    assert (rows["ego_path_error_m"] < 0.6).all(), rows[["family", "ego_path_error_m"]]
    assert rows["at_fault_collisions"].sum() == 0
    assert rows["drivable_area_compliance"].min() == 1.0
    assert 100 * rows["score"].mean() > 97.0
    assert (rows["horizon_s"] > 10.0).all()


def test_red_light_runner_is_penalised_by_red_light_compliance_only():
    _, cv = _one(red_light_spec, ConstantVelocityPlanner())
    _, ex = _one(red_light_spec, ExpertReplayPlanner())
    assert cv["red_light_runs"] == 1 and cv["red_light_compliance"] == 0.0 and cv["score"] == 0.0
    assert cv["collisions"] == 0 and cv["drivable_area_compliance"] == 1.0 and cv["score_nuplan"] > 0.9
    assert ex["red_light_compliance"] == 1.0 and ex["score"] > 0.95


def test_driving_into_the_lead_is_an_at_fault_collision():
    _, cv = _one(slow_lead_spec, ConstantVelocityPlanner())
    _, ex = _one(slow_lead_spec, ExpertReplayPlanner())
    assert cv["no_at_fault_collisions"] == 0.0 and cv["collision_types"] == "active_front" and cv["score"] == 0.0
    assert cv["ttc_within_bound"] == 0.0 and cv["red_light_compliance"] == 1.0
    assert cv["drivable_area_compliance"] == 1.0
    assert ex["collisions"] == 0 and ex["score"] > 0.95


def test_reactive_agents_brake_for_a_cut_in_nonreactive_ones_do_not():
    ro_r, m_r = _one(cut_in_spec, LaneChangeLeft(), "reactive", 8.0)
    ro_n, m_n = _one(cut_in_spec, LaneChangeLeft(), "nonreactive", 8.0)
    assert ro_r.ego[-1, 1] - ro_r.ego[0, 1] == pytest.approx(3.5, abs=0.3)  # the ego did change lanes
    assert ro_r.agent_accel[0].min() < -1.0  # the follower in the target lane brakes ...
    assert ro_n.agent_accel[0].min() > -0.2  # ... unless it only replays its log
    assert m_r["collisions"] == 0
    assert ro_n.agent_speed[0, -1] == pytest.approx(11.0, abs=0.1) and m_n["at_fault_collisions"] == 0


def test_results_are_deterministic_and_independent_of_workers(store):
    scen = scenarios_from_store(store, "val", limit=6)
    a = evaluate_scenarios(scen, ConstantVelocityPlanner(), "reactive", 4.0, workers=1, progress=False, batch_size=3)
    b = evaluate_scenarios(scen, ConstantVelocityPlanner(), "reactive", 4.0, workers=2, progress=False, batch_size=2)
    pd.testing.assert_frame_equal(a.rows, b.rows)
    assert a.aggregate == b.aggregate


def test_gameformer_checkpoint_planner_runs_and_the_api_reports(store):
    from gradcurriculum.planner.model import build_model

    model = build_model("tiny", dropout=0.0)
    res = evaluate_closed_loop(model, store, limit=3, horizon_s=2.0, progress=False)
    assert set(res.aggregate) >= {"cls_nr", "collision_rate", "progress"}
    assert 0.0 <= res.aggregate["cls_nr"] <= 100.0 and len(res.rows) == 3
    assert np.isfinite(res.rows[["score", "ol_plan_ade"]].to_numpy()).all()
    res = evaluate_closed_loop(None, store, planner="expert", agents="reactive", limit=2, horizon_s=2.0,
                               progress=False)
    assert res.aggregate["cls_r"] > 95.0


def test_bad_inputs_are_named(store, small_store):
    path, _ = small_store
    with pytest.raises(ClosedLoopError, match="cannot be re-simulated.*open-loop"):
        evaluate_closed_loop(None, path, planner="expert", progress=False)
    from gradcurriculum.planner.model import build_model

    with pytest.raises(ClosedLoopError, match="plans 40 steps"):
        GameFormerPlanner(build_model("tiny", horizon=40))


def test_cli_and_animation(store, tmp_path):
    import json

    from typer.testing import CliRunner

    from gradcurriculum.cli import app

    out = CliRunner().invoke(app, ["evaluate-closed-loop", "--data", str(store), "--planner", "constant-velocity",
                                   "--limit", "2", "--horizon", "2", "--json"])
    assert out.exit_code == 0, out.output
    assert "cls_nr" in json.loads(out.output)
    out = CliRunner().invoke(app, ["evaluate-closed-loop", "--data", str(store)])
    assert out.exit_code == 2 and "--ckpt" in out.output
    ro, _ = _one(slow_lead_spec, ConstantVelocityPlanner(), horizon=10.0)
    path = animate_rollout(ro, tmp_path / "crash.gif", every=10)
    assert path.exists() and path.stat().st_size > 1000


def test_animation_has_one_frame_per_drawn_step_and_the_ego_in_each(tmp_path):
    """The GIF holds every ``every``-th step; each frame shows the ego box (its colour) and the agents move."""
    from matplotlib.colors import to_rgb
    from PIL import Image

    from gradcurriculum import palette

    ro, _ = _one(slow_lead_spec, ConstantVelocityPlanner(), horizon=4.0)
    gif = Image.open(animate_rollout(ro, tmp_path / "r.gif", every=5))
    assert gif.n_frames == len(range(0, len(ro.t), 5))
    ego = np.array(to_rgb(palette.EGO)) * 255
    frames = []
    for k in range(gif.n_frames):
        gif.seek(k)
        rgb = np.asarray(gif.convert("RGB"), dtype=float)
        frames.append(rgb)
        assert (np.abs(rgb - ego).max(axis=-1) < 30).sum() > 50, f"frame {k} has no ego box"
    assert all(np.abs(a - b).max() > 0 for a, b in zip(frames, frames[1:])), "consecutive frames are identical"


def test_baseline_planners_from_the_cli(store, tmp_path):
    """constant-acceleration by name; ridge from a saved model (--ckpt) or fitted on the store's train split."""
    import json

    from typer.testing import CliRunner

    from gradcurriculum.cli import app
    from gradcurriculum.planner.baselines import fit_ridge
    from gradcurriculum.planner.testing import random_batch

    base = ["evaluate-closed-loop", "--data", str(store), "--limit", "1", "--horizon", "1", "--json"]
    out = CliRunner().invoke(app, [*base, "--planner", "constant-acceleration"])
    assert out.exit_code == 0, out.output
    assert json.loads(out.output)["planner"] == "constant-acceleration"
    out = CliRunner().invoke(app, [*base, "--planner", "ridge"])  # this store has 2 training scenarios
    assert out.exit_code == 2 and "train" in out.output and "needs at least 10" in out.output
    batch = random_batch(12, seed=5)
    fit_ridge({k: v.numpy() for k, v in batch.items() if k != "index"}).save(tmp_path / "ridge.npz")
    out = CliRunner().invoke(app, [*base, "--planner", "ridge", "--ckpt", str(tmp_path / "ridge.npz")])
    assert out.exit_code == 0, out.output
    assert json.loads(out.output)["planner"] == "ridge"
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    out = CliRunner().invoke(app, [*base, "--planner", "ridge", "--ckpt", str(tmp_path / "bad.npz")])
    assert out.exit_code == 2 and "bad.npz: unreadable ridge baseline file" in out.output


# ---------------------------------------------------------------- boundaries
@pytest.mark.parametrize("planner", ["expert", "constant-velocity", "constant-acceleration"])
def test_reference_planners_refuse_a_checkpoint_they_would_ignore(store, tmp_path, planner):
    from typer.testing import CliRunner

    from gradcurriculum.cli import app

    ckpt = tmp_path / "some.ckpt"
    ckpt.write_bytes(b"whatever")
    out = CliRunner().invoke(app, ["evaluate-closed-loop", "--data", str(store), "--planner", planner,
                                   "--ckpt", str(ckpt), "--limit", "1", "--horizon", "1", "--json"])
    assert out.exit_code == 2, out.output
    assert f"--ckpt {ckpt} is not used by --planner {planner}" in out.output
    with pytest.raises(ClosedLoopError, match=f"planner '{planner}' is built from nothing"):
        evaluate_closed_loop(ckpt, store, planner=planner, limit=1, horizon_s=1.0, progress=False)


@pytest.mark.parametrize("args, option", [
    (["--horizon", "0"], "--horizon"), (["--horizon", "-2"], "--horizon"), (["--limit", "0"], "--limit"),
    (["--workers", "0"], "--workers"), (["--replan-every", "0"], "--replan-every"), (["--split", "tset"], "--split"),
])
def test_out_of_range_options_are_refused_by_the_cli(store, args, option):
    from typer.testing import CliRunner

    from gradcurriculum.cli import app

    out = CliRunner().invoke(app, ["evaluate-closed-loop", "--data", str(store), "--planner", "expert",
                                   "--limit", "1", "--horizon", "1", *args])
    assert out.exit_code == 2 and f"Invalid value for '{option}'" in out.output, out.output


def test_rows_file_is_whole_or_absent(store, tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from gradcurriculum.cli import app

    base = ["evaluate-closed-loop", "--data", str(store), "--planner", "expert", "--limit", "2", "--horizon", "1",
            "--json"]
    out = CliRunner().invoke(app, [*base, "--rows", str(tmp_path / "rows.parquet")])
    assert out.exit_code == 0, out.output
    rows = pd.read_parquet(tmp_path / "rows.parquet")
    assert len(rows) == 2 and set(rows["scenario_id"]) == set(ScenarioStore(store).scenario_ids[
        ScenarioStore(store).rows("val")[:2]])
    target = tmp_path / "rows.csv"
    target.write_text("old rows\n")

    def half_written(self, path, *args, **kwargs):
        Path(path).write_text("scenario_id,sco")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(pd.DataFrame, "to_csv", half_written)
    out = CliRunner().invoke(app, [*base, "--rows", str(target)])
    assert out.exit_code == 2 and f"--rows {target}: cannot write" in out.output, out.output
    assert target.read_text() == "old rows\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rows.csv", "rows.parquet"], "no temporary file left"


def test_gif_is_whole_or_absent(tmp_path, monkeypatch):
    from matplotlib.animation import PillowWriter

    ro, _ = _one(slow_lead_spec, ConstantVelocityPlanner(), horizon=3.0)
    gif = tmp_path / "run.gif"
    gif.write_bytes(b"GIF89a an older, complete animation")
    old = gif.read_bytes()

    def half_a_gif(self):
        Path(self.outfile).write_bytes(b"GIF89a half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(PillowWriter, "finish", half_a_gif)
    with pytest.raises(OSError):
        animate_rollout(ro, gif, every=10)
    assert gif.read_bytes() == old
    assert [p.name for p in tmp_path.iterdir()] == ["run.gif"], "no temporary file left"
    monkeypatch.undo()
    assert animate_rollout(ro, gif, every=10) == gif and gif.read_bytes()[:6] == b"GIF89a" and gif.read_bytes() != old


def test_progress_switch_reaches_the_library(store, monkeypatch):
    from typer.testing import CliRunner

    import gradcurriculum.closedloop as closedloop
    from gradcurriculum.cli import app
    from gradcurriculum.closedloop.evaluate import ClosedLoopResult

    seen = []

    def fake(ckpt, data, **kwargs):
        seen.append(kwargs["progress"])
        return ClosedLoopResult(pd.DataFrame(), {"cls_nr": 1.0}, {})

    monkeypatch.setattr(closedloop, "evaluate_closed_loop", fake)
    base = ["evaluate-closed-loop", "--data", str(store), "--planner", "expert"]
    for extra in (["--json"], ["--json", "--progress"], [], ["--no-progress"]):
        assert CliRunner().invoke(app, [*base, *extra]).exit_code == 0
    assert seen == [False, True, True, False], "on by default, off with --json unless asked for"
