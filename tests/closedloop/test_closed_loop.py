"""Closed-loop evaluation on SUMO windows: the scores, the reference planners, the API, the CLI, the animation
and their boundaries. (The loop's mechanics: ``test_sumo_closed_loop.py``; the store: ``conftest.py``.)"""

from __future__ import annotations

import copy
import json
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
    GameFormerPlanner,
    animate_rollout,
    evaluate_closed_loop,
    run_closed_loop,
    scenarios_from_store,
)
from gradcurriculum.closedloop.metrics import boxes_overlap, ego_box, scenario_metrics  # noqa: E402
from gradcurriculum.scenario.store import ScenarioStore  # noqa: E402


def _cli(*args):
    from typer.testing import CliRunner

    from gradcurriculum.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


def _lights(ro, state: str):
    """The rollout with every signal of every frame set to ``state`` (one SUMO light character)."""
    out = copy.copy(ro)
    out.tls_states = [tuple(state * len(s) for s in frame) for frame in ro.tls_states]
    return out


def _lead(ro):
    """The agent ahead in the ego's lane at t = 0 that the ego would reach by the horizon at its present speed
    (the logged lead ends nearer than the ego's constant-speed travel): its index, or None."""
    x, y, yaw = ro.ego[0, :3]
    fwd, side = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
    lon0, lat0 = (ro.agent_xy[:, 0] - [x, y]) @ fwd, (ro.agent_xy[:, 0] - [x, y]) @ side
    lon_end = (ro.agent_xy[:, -1] - [x, y]) @ fwd
    same_dir = np.cos(ro.agent_heading[:, 0] - yaw) > 0.9
    travel = ro.ego[0, 3] * ro.t[-1]
    ok = ro.agent_alive[:, 0] & ro.agent_alive[:, -1] & same_dir & (lon0 > 3.0) & (np.abs(lat0) < 1.5) \
        & (lon_end < travel - 3.0)
    cand = np.flatnonzero(ok)
    return int(cand[np.argmin(lon0[cand])]) if cand.size else None


def _overlaps(ro, j):
    length, width, rear = ro.ego_size
    ce, he = ego_box(ro.ego, rear)
    return boxes_overlap(ce, he, length, width, ro.agent_xy[j], ro.agent_heading[j], *ro.agent_size[j]) \
        & ro.agent_alive[j]


# ------------------------------------------------------------------------------------------------ scores
def test_expert_replay_scores_near_the_maximum(expert_rollouts):
    rows = pd.DataFrame([scenario_metrics(r) for r in expert_rollouts])
    assert (rows["horizon_s"] == expert_rollouts[0].t[-1]).all() and rows["horizon_s"].iloc[0] >= 5.0
    assert (rows["ego_path_error_m"] < 2.0).all(), rows[["family", "ego_path_error_m"]]
    assert rows["collisions"].sum() == 0
    for k in ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
              "making_progress", "red_light_compliance", "ttc_within_bound"):
        assert rows[k].min() == 1.0, k
    assert rows["progress"].min() > 0.99
    # What it loses is the log's own driving (SUMO's drivers exceed limits and brake hard at times).
    assert 100 * rows["score"].mean() > 90.0


def test_driving_into_the_lead_is_an_at_fault_collision(scenarios, expert_rollouts):
    picks = [(k, j) for k, j in ((k, _lead(ro)) for k, ro in enumerate(expert_rollouts)) if j is not None]
    assert picks, "no window with a slower lead in the ego's lane in the fixture store"
    k, j = picks[0]
    ex = expert_rollouts[k]
    cv = run_closed_loop([scenarios[k]], ConstantVelocityPlanner(), "nonreactive", horizon_s=float(ex.t[-1]))[0]
    np.testing.assert_array_equal(cv.agent_ids, ex.agent_ids)
    hit = _overlaps(cv, j)
    assert hit.any(), "constant velocity drives into the lead"
    f = int(np.argmax(hit))
    yaw = cv.ego[f, 2]
    assert (cv.agent_xy[j, f] - cv.ego[f, :2]) @ [np.cos(yaw), np.sin(yaw)] > 0, "the lead is ahead when hit"
    m = scenario_metrics(cv)
    assert m["no_at_fault_collisions"] == 0.0 and m["at_fault_collisions"] >= 1 and m["score"] == 0.0
    assert {"active_front", "stopped_track"} & set(m["collision_types"].split(","))  # the ego's front hits
    assert m["ttc_within_bound"] == 0.0 and m["drivable_area_compliance"] == 1.0
    assert not _overlaps(ex, j).any()
    e = scenario_metrics(ex)
    assert e["collisions"] == 0 and e["no_at_fault_collisions"] == 1.0 and e["score"] > 0.95


def test_a_red_light_run_is_penalised_by_red_light_compliance(sumo_store):
    """A fast approach to the light (a stored 'stopping_at_traffic_light' window): constant velocity runs the
    red, the expert stops; the same run under green lights is no red-light run and costs nothing else."""
    store = ScenarioStore(sumo_store)
    train = scenarios_from_store(sumo_store, "train")
    fast = [sc for sc in train if sc.family == "stopping_at_traffic_light"
            and np.hypot(*store.sample(sc.row)["ego_past"][-1, 3:5]) > 5.0]
    assert fast, "no fast approach to a traffic light in the fixture store"
    horizon = 6.0
    cv = run_closed_loop(fast, ConstantVelocityPlanner(), "nonreactive", horizon_s=horizon)
    ex = run_closed_loop(fast, ExpertReplayPlanner(), "nonreactive", horizon_s=horizon)
    ran = [k for k, ro in enumerate(cv) if scenario_metrics(ro)["red_light_runs"] >= 1]
    assert ran, "constant velocity runs the red light"
    for k in ran:
        m = scenario_metrics(cv[k])
        assert m["red_light_compliance"] == 0.0 and m["score"] == 0.0
        green = scenario_metrics(_lights(cv[k], "G"))
        assert green["red_light_runs"] == 0 and green["red_light_compliance"] == 1.0
        assert green["score"] == green["score_nuplan"]
        same = [c for c in m if c not in ("red_light_runs", "red_light_compliance", "score")]
        assert {c: green[c] for c in same} == {c: m[c] for c in same}, "the lights enter the score only there"
        e = scenario_metrics(ex[k])
        assert e["red_light_runs"] == 0 and e["red_light_compliance"] == 1.0 and e["collisions"] == 0
        assert e["score"] > 0.95


# ------------------------------------------------------------------------------------------------ the API
def test_results_are_deterministic_and_independent_of_workers(sumo_store):
    kw = dict(planner="constant-velocity", agents="reactive", limit=2, horizon_s=2.0, progress=False)
    a = evaluate_closed_loop(None, sumo_store, workers=1, **kw)
    b = evaluate_closed_loop(None, sumo_store, workers=2, **kw)  # one task per simulation, in two processes
    assert len(a.rows) == 2 and a.rows["scenario_id"].nunique() == 2
    pd.testing.assert_frame_equal(a.rows, b.rows)
    assert a.aggregate == b.aggregate


def test_gameformer_checkpoint_planner_runs_and_the_api_reports(sumo_store):
    from gradcurriculum.planner.model import build_model

    model = build_model("tiny", dropout=0.0)
    res = evaluate_closed_loop(model, sumo_store, limit=3, horizon_s=1.0, progress=False)
    assert set(res.aggregate) >= {"cls_nr", "collision_rate", "progress"}
    assert 0.0 <= res.aggregate["cls_nr"] <= 100.0 and len(res.rows) == 3
    assert np.isfinite(res.rows[["score", "progress", "ol_plan_ade"]].to_numpy()).all()
    assert res.meta["engine"] == "sumo" and (res.rows["planner"] == "gameformer").all()
    res = evaluate_closed_loop(None, sumo_store, planner="expert", agents="reactive", limit=2, horizon_s=1.0,
                               progress=False)
    assert "cls_r" in res.aggregate and "cls_nr" not in res.aggregate
    assert res.aggregate["no_at_fault_collisions"] == 1.0 and res.aggregate["cls_r"] > 80.0
    assert (res.rows["agents"] == "reactive").all()


def test_bad_inputs_are_named(sumo_store, small_store, tmp_path):
    path, _ = small_store  # hand-made rows: nothing to re-simulate
    with pytest.raises(ClosedLoopError, match="cannot be re-simulated.*open-loop"):
        evaluate_closed_loop(None, path, planner="expert", progress=False)
    other = tmp_path / "other"  # a SUMO store's files, but rows of another source
    shutil.copytree(sumo_store, other)
    man = pd.read_parquet(other / "manifest.parquet")
    man["source"] = "scenarionet"
    man.to_parquet(other / "manifest.parquet")
    with pytest.raises(ClosedLoopError, match="cannot be re-simulated.*open-loop"):
        evaluate_closed_loop(None, other, planner="constant-velocity", progress=False)
    from gradcurriculum.planner.model import build_model

    with pytest.raises(ClosedLoopError, match="plans 40 steps"):
        GameFormerPlanner(build_model("tiny", horizon=40))


# ------------------------------------------------------------------------------------------------ the CLI
def test_cli_evaluates_and_requires_a_checkpoint_for_gameformer(sumo_store):
    out = _cli("evaluate-closed-loop", "--data", sumo_store, "--planner", "constant-velocity", "--limit", 2,
               "--horizon", 2, "--json")
    assert out.exit_code == 0, out.output
    res = json.loads(out.output)
    assert 0.0 <= res["cls_nr"] <= 100.0 and res["num_scenarios"] == 2 and res["planner"] == "constant-velocity"
    out = _cli("evaluate-closed-loop", "--data", sumo_store)
    assert out.exit_code == 2 and "--ckpt" in out.output


def test_baseline_planners_from_the_cli(sumo_store, tmp_path):
    """constant-acceleration by name; ridge from a saved model (--ckpt) or fitted on the store's train split."""
    from gradcurriculum.planner.baselines import fit_ridge
    from gradcurriculum.planner.testing import random_batch

    base = ["evaluate-closed-loop", "--data", sumo_store, "--limit", 1, "--horizon", 1, "--json"]
    out = _cli(*base, "--planner", "constant-acceleration")
    assert out.exit_code == 0, out.output
    assert json.loads(out.output)["planner"] == "constant-acceleration"
    out = _cli(*base, "--planner", "ridge")  # this store has 8 training windows
    assert out.exit_code == 2 and "train" in out.output and "needs at least 10" in out.output
    batch = random_batch(12, seed=5)
    fit_ridge({k: v.numpy() for k, v in batch.items() if k != "index"}).save(tmp_path / "ridge.npz")
    out = _cli(*base, "--planner", "ridge", "--ckpt", tmp_path / "ridge.npz")
    assert out.exit_code == 0, out.output
    assert json.loads(out.output)["planner"] == "ridge"
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    out = _cli(*base, "--planner", "ridge", "--ckpt", tmp_path / "bad.npz")
    assert out.exit_code == 2 and "bad.npz: unreadable ridge baseline file" in out.output


@pytest.mark.parametrize("planner", ["expert", "constant-velocity", "constant-acceleration"])
def test_reference_planners_refuse_a_checkpoint_they_would_ignore(sumo_store, tmp_path, planner):
    ckpt = tmp_path / "some.ckpt"
    ckpt.write_bytes(b"whatever")
    out = _cli("evaluate-closed-loop", "--data", sumo_store, "--planner", planner, "--ckpt", ckpt,
               "--limit", 1, "--horizon", 1, "--json")
    assert out.exit_code == 2, out.output
    assert f"--ckpt {ckpt} is not used by --planner {planner}" in out.output
    with pytest.raises(ClosedLoopError, match=f"planner '{planner}' is built from nothing"):
        evaluate_closed_loop(ckpt, sumo_store, planner=planner, limit=1, horizon_s=1.0, progress=False)


@pytest.mark.parametrize("args, option", [
    (["--horizon", "0"], "--horizon"), (["--horizon", "-2"], "--horizon"), (["--limit", "0"], "--limit"),
    (["--workers", "0"], "--workers"), (["--replan-every", "0"], "--replan-every"), (["--split", "tset"], "--split"),
])
def test_out_of_range_options_are_refused_by_the_cli(sumo_store, args, option):
    out = _cli("evaluate-closed-loop", "--data", sumo_store, "--planner", "expert", "--limit", 1, "--horizon", 1,
               *args)
    assert out.exit_code == 2 and f"Invalid value for '{option}'" in out.output, out.output


def test_rows_file_is_whole_or_absent(sumo_store, tmp_path, monkeypatch):
    base = ["evaluate-closed-loop", "--data", sumo_store, "--planner", "expert", "--limit", 2, "--horizon", 1,
            "--json"]
    out = _cli(*base, "--rows", tmp_path / "rows.parquet")
    assert out.exit_code == 0, out.output
    rows = pd.read_parquet(tmp_path / "rows.parquet")
    # --limit 2: the first window of each of the split's first two simulations.
    man = ScenarioStore(sumo_store).manifest
    want = man[man["split"] == "val"].groupby("sumo_sim", sort=False).head(1)["scenario_id"].iloc[:2]
    assert len(rows) == 2 and set(rows["scenario_id"]) == set(want)
    target = tmp_path / "rows.csv"
    target.write_text("old rows\n")

    def half_written(self, path, *args, **kwargs):
        Path(path).write_text("scenario_id,sco")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(pd.DataFrame, "to_csv", half_written)
    out = _cli(*base, "--rows", target)
    assert out.exit_code == 2 and f"--rows {target}: cannot write" in out.output, out.output
    assert target.read_text() == "old rows\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rows.csv", "rows.parquet"], "no temporary file left"


def test_progress_switch_reaches_the_library(sumo_store, monkeypatch):
    import gradcurriculum.closedloop as closedloop
    from gradcurriculum.closedloop import ClosedLoopResult

    seen = []

    def fake(ckpt, data, **kwargs):
        seen.append(kwargs["progress"])
        return ClosedLoopResult(pd.DataFrame(), {"cls_nr": 1.0}, {})

    monkeypatch.setattr(closedloop, "evaluate_closed_loop", fake)
    base = ["evaluate-closed-loop", "--data", sumo_store, "--planner", "expert"]
    for extra in (["--json"], ["--json", "--progress"], [], ["--no-progress"]):
        assert _cli(*base, *extra).exit_code == 0
    assert seen == [False, True, True, False], "on by default, off with --json unless asked for"


# ------------------------------------------------------------------------------------------------ animation
def test_animation_has_one_frame_per_drawn_step_and_the_ego_in_each(cv_rollouts, tmp_path):
    """The GIF holds every ``every``-th step; each frame shows the ego box (its colour) and the agents move."""
    from matplotlib.colors import to_rgb
    from PIL import Image

    from gradcurriculum import palette

    ro = max(cv_rollouts, key=lambda r: r.ego[0, 3])  # the fastest window: the view moves
    every = 15
    path = animate_rollout(ro, tmp_path / "r.gif", every=every)
    assert Path(path).read_bytes()[:6] == b"GIF89a"
    gif = Image.open(path)
    assert gif.n_frames == len(range(0, len(ro.t), every))
    ego = np.array(to_rgb(palette.EGO)) * 255
    frames = []
    for k in range(gif.n_frames):
        gif.seek(k)
        rgb = np.asarray(gif.convert("RGB"), dtype=float)
        frames.append(rgb)
        assert (np.abs(rgb - ego).max(axis=-1) < 30).sum() > 50, f"frame {k} has no ego box"
    assert all(np.abs(a - b).max() > 0 for a, b in zip(frames, frames[1:])), "consecutive frames are identical"


def test_gif_is_whole_or_absent(cv_rollouts, tmp_path, monkeypatch):
    from matplotlib.animation import PillowWriter

    ro = cv_rollouts[0]
    gif = tmp_path / "run.gif"
    gif.write_bytes(b"GIF89a an older, complete animation")
    old = gif.read_bytes()

    def half_a_gif(self):
        Path(self.outfile).write_bytes(b"GIF89a half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(PillowWriter, "finish", half_a_gif)
    with pytest.raises(OSError):
        animate_rollout(ro, gif, every=60)
    assert gif.read_bytes() == old
    assert [p.name for p in tmp_path.iterdir()] == ["run.gif"], "no temporary file left"
    monkeypatch.undo()
    assert animate_rollout(ro, gif, every=60) == gif and gif.read_bytes()[:6] == b"GIF89a" and gif.read_bytes() != old
