"""The synthetic source: determinism, the data contract, the manifest rows."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from gradcurriculum.scenario.contract import FIELDS, MANIFEST_COLUMNS, validate_sample
from gradcurriculum.scenario.features import WorldScene, extract_features
from gradcurriculum.sim.families import FAMILIES
from gradcurriculum.sim.source import (
    BLOCK,
    family_plan,
    generate,
    generate_scene,
    scenario_rng,
    scenario_token,
    synthesize_store,
)


def _collect(**kw):
    return list(generate(progress=False, **kw))


def _same(a, b) -> bool:
    return all(sa[f.name].tobytes() == sb[f.name].tobytes() for (sa, _), (sb, _) in zip(a, b) for f in FIELDS) \
        and [m for _, m in a] == [m for _, m in b] and len(a) == len(b)


@pytest.fixture(scope="module")
def train40():
    return _collect(num=40, seed=11, split="train")


def test_same_seed_same_bytes(train40):
    assert _same(train40, _collect(num=40, seed=11, split="train"))


def test_one_and_two_workers_identical():
    n = 2 * BLOCK + 5  # three blocks, the last one partial
    one = _collect(num=n, seed=3, split="val", workers=1)
    two = _collect(num=n, seed=3, split="val", workers=2)
    assert _same(one, two)


def test_a_scenario_does_not_depend_on_its_block(train40):
    """Scenario i of generate() is exactly generate_scene(family_i, scenario_rng(seed, split, i))."""
    families = family_plan(40, 11, "train")
    for i in (0, 17, 39):
        alone = extract_features(generate_scene(families[i], scenario_rng(11, "train", i)))
        assert all(alone[f.name].tobytes() == train40[i][0][f.name].tobytes() for f in FIELDS)
        assert train40[i][1]["scenario_type"] == families[i]


def test_seeds_and_splits_differ(train40):
    val = _collect(num=40, seed=11, split="val")
    other = _collect(num=40, seed=12, split="train")
    for alt in (val, other):
        assert not any(np.array_equal(a["ego_future"], b["ego_future"]) for (a, _), (b, _) in zip(train40, alt))
    ids = [m["scenario_id"] for _, m in train40 + val + other]
    assert len(set(ids)) == len(ids)


def test_manifest_rows(train40):
    for _, meta in train40:
        assert set(meta) == set(MANIFEST_COLUMNS)
        assert meta["source"] == "synthetic" and meta["split"] == "train"
        assert re.fullmatch(r"[0-9a-f]{16}", meta["token"])
        assert meta["scenario_id"] == f"{meta['map_name']}_{meta['token']}"
        assert meta["map_name"].startswith("synth-") and meta["scenario_type"] in FAMILIES
    assert train40[5][1]["token"] == scenario_token(11, "train", 5)


def test_contract_and_ego_present_row(train40):
    for sample, meta in train40:
        validate_sample(sample, where=meta["scenario_id"])
        x, y, h, vx, vy, ax, ay = sample["ego_past"][-1]
        assert x == 0.0 and y == 0.0 and h == 0.0
        assert 0.0 <= vx < 25.0 and abs(vy) < 0.5  # velocity along the heading (lane changes: small vy)
        assert abs(ax) <= 7.0 and abs(ay) < 3.5  # longitudinal / lateral (curves) acceleration
        # Masks are explicit and consistent with the arrays.
        nv, fv = sample["neighbors_valid"], sample["neighbors_future_valid"]
        assert not fv[~nv].any() and not sample["neighbors_past"][~nv].any()
        assert np.all(sample["neighbors_future"][~fv] == 0.0)
        assert sample["lanes_valid"].any() and sample["route_lanes_valid"].any()
        assert np.all(sample["lanes"][~sample["lanes_valid"]] == 0.0)
        # Light one-hot: exactly one state on every valid lane point.
        lights = sample["lanes"][..., 3:][sample["lanes_valid"]]
        assert np.all(lights.sum(-1) == 1.0)


def test_scenes_vary(train40):
    nb = [s["neighbors_valid"].sum() for s, _ in train40]
    assert max(nb) >= 10 and np.median(nb) >= 4
    speeds = [s["ego_past"][-1, 3] for s, _ in train40]
    assert min(speeds) < 1.0 and max(speeds) > 10.0  # stationary and cruising egos
    assert len({m["map_name"] for _, m in train40}) >= 3


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_generate_scene_global_frame(family):
    scene = generate_scene(family, np.random.default_rng(1))
    assert isinstance(scene, WorldScene)
    assert scene.ego_pose.dtype == np.float64 and scene.ego_pose.shape == (101, 3)
    x, y = scene.ego_pose[20, :2]
    assert 2.9e5 < x < 7.1e5 and 2.9e6 < y < 5.1e6  # UTM-like offsets: float32 would lose decimetres
    assert scene.agent_valid.shape == scene.agent_pose.shape[:2] and scene.agent_pose.shape[1] == 101
    assert 1 <= len(scene.agent_size) <= 39
    assert scene.lane_lights is not None and len(scene.lane_lights) == len(scene.lanes)


def test_generate_rejects_bad_arguments():
    with pytest.raises(ValueError, match="split"):
        next(generate(1, 0, "dev", progress=False))
    with pytest.raises(ValueError, match="seed"):
        next(generate(1, -1, "train", progress=False))
    with pytest.raises(ValueError, match="num"):
        next(generate(-2, 0, "train", progress=False))
    with pytest.raises(ValueError, match="unknown scenario famil"):
        next(generate(1, 0, "train", mix={"nope": 1.0}, progress=False))
    with pytest.raises(ValueError, match="unknown scenario family"):
        generate_scene("nope", np.random.default_rng(0))


def test_synthesize_store_round_trip(tmp_path):
    from gradcurriculum.scenario.store import ScenarioStore

    mix = {"cut_in": 0.5, "following_lane_with_lead": 0.5}
    path = synthesize_store(tmp_path / "synth", 10, 4, seed=2, mix=mix, workers=1, progress=False)
    store = ScenarioStore(path)
    assert len(store) == 14
    expect = _collect(num=10, seed=2, split="train", mix=mix) + _collect(num=4, seed=2, split="val", mix=mix)
    for row, (sample, meta) in enumerate(expect):
        got = store.sample(row)
        assert all(np.array_equal(got[f.name], sample[f.name]) for f in FIELDS)
        assert store.manifest.iloc[row]["scenario_id"] == meta["scenario_id"]
    schema = json.loads((path / "schema.json").read_text())
    assert schema["synthetic"] == {"source": "synthetic", "seed": 2, "train": 10, "val": 4, "mix": mix}
    with pytest.raises(FileExistsError):
        synthesize_store(path, 2, 0, progress=False)
    again = synthesize_store(path, 2, 1, seed=3, overwrite=True, progress=False)
    assert len(ScenarioStore(again)) == 3


def test_cli_data_synth(tmp_path):
    from typer.testing import CliRunner

    from gradcurriculum.cli import app

    out = tmp_path / "cli"
    res = CliRunner().invoke(app, ["data", "synth", "--engine", "synthetic", "--out", str(out), "--train", "6",
                                   "--val", "2", "--workers", "1", "--mix", "lead_hard_braking=1"])
    assert res.exit_code == 0, res.output
    schema = json.loads((out / "schema.json").read_text())
    assert schema["counts"]["split"] == {"train": 6, "val": 2}
    bad = CliRunner().invoke(app, ["data", "synth", "--engine", "synthetic", "--out", str(tmp_path / "bad"),
                                   "--train", "1", "--val", "0", "--mix", "flying_car=1"])
    assert bad.exit_code != 0 and "flying_car" in bad.output
