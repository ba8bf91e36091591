"""Metadata features against values computed by hand on constructed scenes."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from gradcurriculum.scenario.contract import NUM_FUTURE, empty_sample
from gradcurriculum.valuation.metadata import (
    FEATURES,
    features_from_arrays,
    interaction_features,
    paper_composite,
    release_composite,
    score_metadata,
    tiers,
)

T = np.arange(1, NUM_FUTURE + 1) * 0.1  # [s] future step times 0.1 ... 8.0


def ego_straight(s, speed=10.0):
    s["ego_future"][:, 0] = speed * T  # (80,) x [m]; y = heading = 0


def add_agent(s, slot, xy, heading, valid_steps=None, present=None):
    """Agent future xy (80, 2); present position defaults to xy extrapolated one step back."""
    xy = np.asarray(xy, np.float64)
    s["neighbors_valid"][slot] = True
    s["neighbors_future"][slot, :, :2] = xy
    s["neighbors_future"][slot, :, 2] = heading
    s["neighbors_future_valid"][slot] = True if valid_steps is None else np.arange(NUM_FUTURE) < valid_steps
    s["neighbors_past"][slot, -1, :2] = present if present is not None else 2 * xy[0] - xy[1]
    s["neighbors_past_valid"][slot, -1] = True


def stack(samples):
    return {k: np.stack([s[k] for s in samples]) for k in samples[0]}


@pytest.fixture(scope="module")
def scenes():
    # 0: a parked car 3 m left of the ego's lane at x = 50 m, facing across it; plus a decoy in an
    #    invalid slot sitting on the ego (must be ignored).
    a = empty_sample()
    ego_straight(a)
    add_agent(a, 0, np.tile([50.0, 3.0], (NUM_FUTURE, 1)), math.pi / 2, present=[50.0, 3.0])
    a["neighbors_future"][1, :, :2] = a["ego_future"][:, :2] + [0.0, 0.5]
    a["neighbors_future_valid"][1] = True  # slot not valid: neighbors_valid[1] stays False
    # 1: a car crossing the ego's path at x = 30 m, northbound at 5 m/s from y = -21 m.
    b = empty_sample()
    ego_straight(b)
    add_agent(b, 0, np.stack([np.full(NUM_FUTURE, 30.0), -21.0 + 5.0 * T], -1), math.pi / 2, present=[30.0, -21.0])
    # 2: an oncoming car on the ego's line from x = 100 m at 10 m/s, observed for the first 2 s only.
    c = empty_sample()
    ego_straight(c)
    add_agent(c, 0, np.stack([100.0 - 10.0 * T, np.zeros(NUM_FUTURE)], -1), math.pi, valid_steps=20,
              present=[100.0, 0.0])
    # 3: nobody around.
    d = empty_sample()
    ego_straight(d)
    return [a, b, c, d]


def test_parked_car(scenes):
    f = features_from_arrays(stack(scenes[:1]))
    assert f["d_min"][0] == pytest.approx(3.0)  # at x = 50 m
    # ttc = |r|^2 / (10 u) with u = 50 - x: minimal at u = 3 m: (9 + 9) / 30 = 0.6 s
    assert f["ttc_min"][0] == pytest.approx(0.6, rel=1e-5)
    assert f["n_conflict"][0] == 0  # its path (one point) stays 3 m > 2.5 m from the ego's path
    assert f["t_prox"][0] == pytest.approx(1.9)  # |50 - x| < sqrt(91) for x = 41 ... 59 m: 19 steps
    assert f["dtheta_max"][0] == pytest.approx(math.pi / 2)
    assert f["n_active"][0] == 0  # parked


def test_crossing_car(scenes):
    f = features_from_arrays(stack(scenes[1:2]))
    # d^2 = (10t - 30)^2 + (5t - 21)^2 = 125 t^2 - 810 t + 1341, minimal on the grid at t = 3.2 s: 2^2 + 5^2
    assert f["d_min"][0] == pytest.approx(math.sqrt(29), rel=1e-5)
    # closing speed (405 - 125 t) / |r|, ttc = |r|^2 / (405 - 125 t) while closing (t < 3.24 s)
    t = T[T < 3.24]
    assert f["ttc_min"][0] == pytest.approx(np.min((125 * t**2 - 810 * t + 1341) / (405 - 125 * t)), rel=1e-4)
    assert f["n_conflict"][0] == 1  # both paths pass through (30, 0)
    # within 10 m while d^2 < 100 (no step lies within 1 m^2 of the boundary)
    inside = (10 * T - 30) ** 2 + (5 * T - 21) ** 2 < 100
    assert f["t_prox"][0] == pytest.approx(0.1 * inside.sum())
    assert f["dtheta_max"][0] == pytest.approx(math.pi / 2)
    assert f["n_active"][0] == 1


def test_oncoming_car_partly_observed(scenes):
    f = features_from_arrays(stack(scenes[2:3]))
    assert f["d_min"][0] == pytest.approx(60.0)  # last valid step t = 2 s: 80 m vs 20 m
    assert f["ttc_min"][0] == pytest.approx(3.0, rel=1e-5)  # (100 - 20 t) / 20 at t = 2 s
    assert f["n_conflict"][0] == 1  # its path (x = 98 ... 80 m on y = 0) overlaps the ego's (up to 80 m)
    assert f["t_prox"][0] == 0 and f["dtheta_max"][0] == 0
    assert f["n_active"][0] == 1


def test_empty_scene_uses_caps(scenes):
    f = features_from_arrays(stack(scenes[3:]))
    assert (f["d_min"][0], f["ttc_min"][0]) == (100.0, 10.0)
    assert all(f[k][0] == 0 for k in ("n_conflict", "t_prox", "dtheta_max", "n_active"))


def reference_features(s: dict) -> dict[str, float]:
    """The six features of one scenario by plain loops over agents and steps, from the definitions."""
    ego = np.concatenate([s["ego_past"][-1:, :2], s["ego_future"][:, :2]]).astype(np.float64)  # (T + 1, 2)
    ego_th = s["ego_future"][:, 2].astype(np.float64)
    out = {"d_min": 100.0, "ttc_min": 10.0, "n_conflict": 0, "t_prox": 0.0, "dtheta_max": 0.0, "n_active": 0}
    for a in np.flatnonzero(s["neighbors_valid"]):
        pos = np.concatenate([s["neighbors_past"][a, -1:, :2], s["neighbors_future"][a, :, :2]]).astype(np.float64)
        ok = np.concatenate([s["neighbors_past_valid"][a, -1:], s["neighbors_future_valid"][a]])  # (T + 1,)
        for t in range(1, NUM_FUTURE + 1):
            if not ok[t]:
                continue
            r = pos[t] - ego[t]
            d = math.hypot(*r)
            out["d_min"] = min(out["d_min"], d)
            if ok[t - 1]:
                closing = -(r @ ((pos[t] - pos[t - 1]) - (ego[t] - ego[t - 1])) / 0.1) / max(d, 1e-6)
                if closing > 0.1:
                    out["ttc_min"] = min(out["ttc_min"], d / closing)
            if d < 10.0:
                out["t_prox"] += 0.1
                dth = (s["neighbors_future"][a, t - 1, 2] - ego_th[t - 1] + math.pi) % (2 * math.pi) - math.pi
                out["dtheta_max"] = max(out["dtheta_max"], abs(dth))
        agent_path = [pos[t] for t in range(2, NUM_FUTURE + 1, 2) if ok[t]]
        out["n_conflict"] += any(math.dist(p, e) < 2.5 for p in agent_path for e in ego[::2])
        out["n_active"] += bool(ok[0] and any(ok[t] and math.dist(pos[t], pos[0]) > 1.0
                                              for t in range(1, NUM_FUTURE + 1)))
    return out


def test_vectorised_features_equal_the_reference_loops(sumo_store):
    from gradcurriculum.planner.testing import random_sample
    from gradcurriculum.scenario.store import ScenarioStore

    # Random scenes (agents everywhere) and simulated ones (SUMO city traffic, the session's store).
    rng = np.random.default_rng(7)
    store = ScenarioStore(sumo_store)
    simulated = [store.sample(int(r)) for r in store.rows("train")[:24]]
    samples = [random_sample(rng) for _ in range(12)] + simulated
    f = features_from_arrays(stack(samples))
    for i, sample in enumerate(samples):
        ref = reference_features(sample)
        for k in FEATURES:
            assert f[k][i] == pytest.approx(ref[k], rel=1e-4, abs=1e-4), (i, k)
    assert sum(f["n_conflict"]) > 0 and sum(f["n_active"]) > 0  # the sample exercises every branch


def test_chunking_does_not_change_features(small_store):
    from gradcurriculum.scenario.store import ScenarioStore

    store = ScenarioStore(small_store[0])
    a = interaction_features(store, chunk_rows=3, progress=False)
    b = interaction_features(store, chunk_rows=1024, progress=False)
    threaded = interaction_features(store, chunk_rows=2, threads=2, progress=False)
    rows = np.array([5, 1, 9])  # a non-contiguous gather as well
    c = interaction_features(store, rows, progress=False)
    pd.testing.assert_frame_equal(a, b)
    pd.testing.assert_frame_equal(threaded, a)
    pd.testing.assert_frame_equal(c, a.loc[rows])


def test_composites_and_tiers():
    f = pd.DataFrame({"d_min": [1.0, 11.0, 6.0], "ttc_min": [1.0, 9.0, 5.0], "n_conflict": [2, 0, 1],
                      "t_prox": [4.0, 0.0, 2.0], "dtheta_max": [3.0, 0.0, 1.5], "n_active": [5, 1, 3]})
    np.testing.assert_allclose(paper_composite(f), [1.0, 0.0, 0.5])
    np.testing.assert_allclose(release_composite(f)[[0, 1]], [1.0, 0.0])
    # release: 1/max(d, .5) for d = 6 -> (1/6 - 1/11) / (1 - 1/11) of weight 0.20, etc.
    dn, tn = (1 / 6 - 1 / 11) / (1 - 1 / 11), (1 / 5 - 1 / 9) / (1 - 1 / 9)
    assert release_composite(f)[2] == pytest.approx(0.20 * dn + 0.25 * tn + 0.5 * (0.20 + 0.15 + 0.10 + 0.10))
    # a constant feature contributes 0 rather than dividing by zero
    g = f.assign(n_active=[2, 2, 2])
    np.testing.assert_allclose(paper_composite(g), [5 / 6, 0.0, 2.5 / 6])
    assert tiers(np.arange(1, 11)).tolist() == [0, 0, 1, 1, 1, 2, 2, 2, 3, 3]


def test_score_metadata_table(small_store):
    table = score_metadata(small_store[0], progress=False)
    assert len(table) == 12 and table.meta["split"] == "train" and table.meta["method"] == "metadata"
    assert set(FEATURES) <= set(table.frame.columns) and "tier" in table.frame
    assert table.frame["score_norm"].min() == 0 and table.frame["score_norm"].max() == 1
    rel = score_metadata(small_store[0], composite="release", progress=False)
    assert rel.meta["composite"] == "release"
