"""Small hand-made scenes with known geometry, for tests that need no simulator; small SUMO stores for those
that do."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gradcurriculum.scenario.contract import GREEN, NUM_FUTURE, NUM_PAST, PEDESTRIAN, RED, VEHICLE
from gradcurriculum.scenario.features import WorldScene, extract_features

REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"
T = NUM_PAST + NUM_FUTURE

# A small street network shipped for the tests: SUMO stores on it are made in seconds.
SUMO_NET = Path(__file__).resolve().parent / "data" / "sumo" / "user_city.net.xml"
SUMO_RECORD_S = 20.0  # [s] recorded per simulation (default 60): presents in [2, 12] s, fast
SUMO_MIN_SIMS = 4  # simulations per split at least (default 10): fewer simulations for a few dozen windows


def straight_scene(
    rng: np.random.Generator,
    num_agents: int = 6,
    origin=(512_345.678, 4_321_987.654),
    heading: float = 0.7,
    ego_speed: float = 8.0,
) -> WorldScene:
    """Ego driving straight at constant speed along a road rotated by ``heading`` at a UTM-like origin.

    Agents drive parallel at known lateral offsets; agent 0 appears only from step 15 on,
    agent 1 leaves after step 60; the last agent is a pedestrian.
    """
    c, s = np.cos(heading), np.sin(heading)
    fwd, left = np.array([c, s]), np.array([-s, c])
    t = (np.arange(T) - (NUM_PAST - 1)) * 0.1  # [s], 0 at the present
    o = np.asarray(origin, np.float64)
    ego_xy = o + np.outer(ego_speed * t, fwd)
    ego_pose = np.concatenate([ego_xy, np.full((T, 1), heading)], 1)
    ego_vel = np.tile(ego_speed * fwd, (T, 1))
    n = num_agents
    lon0 = rng.uniform(-30, 50, n)
    lat = rng.choice([-3.5, 3.5, 7.0], n)
    speed = rng.uniform(2, 12, n)
    lon = lon0[:, None] + speed[:, None] * t[None, :]  # (n, T)
    xy = o + lon[..., None] * fwd + lat[:, None, None] * left
    pose = np.concatenate([xy, np.full((n, T, 1), heading)], -1)
    vel = speed[:, None, None] * fwd
    vel = np.broadcast_to(vel, (n, T, 2)).copy()
    valid = np.ones((n, T), bool)
    valid[0, :15] = False
    valid[1, 61:] = False
    types = np.full(n, VEHICLE)
    types[-1] = PEDESTRIAN
    # Map: 5 parallel lanes 200 m long, 2 crosswalk squares, route = ego lane.
    s_pts = np.linspace(-100, 100, 21)
    lanes = [o + np.outer(s_pts, fwd) + off * left for off in (-3.5, 0.0, 3.5, 7.0, 200.0)]
    cw = [o + (x0 * fwd) + np.array([[0, -8], [4, -8], [4, 8], [0, 8], [0, -8]]) @ np.stack([fwd, left])
          for x0 in (20.0, 45.0)]
    return WorldScene(
        ego_pose=ego_pose, ego_velocity=ego_vel, ego_acceleration=np.zeros((T, 2)),
        agent_pose=pose, agent_velocity=vel, agent_size=np.tile([4.5, 1.9], (n, 1)),
        agent_type=types, agent_valid=valid, lanes=lanes,
        lane_lights=np.array([GREEN, RED, 3, 3, 3]), crosswalks=cw, route_lanes=[lanes[1]],
    )


def make_items(n: int, seed: int = 0, split: str = "train"):
    """``n`` (sample, manifest row) pairs from ``straight_scene``."""
    rng = np.random.default_rng(seed)
    items = []
    for i in range(n):
        scene = straight_scene(rng, num_agents=int(rng.integers(2, 9)), heading=float(rng.uniform(-3, 3)))
        token = f"{seed:04x}{i:012x}"
        items.append((extract_features(scene), {
            "scenario_id": f"test-map_{token}", "source": "test", "map_name": "test-map",
            "scenario_type": ["a", "b"][i % 2], "split": split, "token": token, "group": token,
        }))
    return items


def tiny_overrides(store, out, *extra: str) -> list[str]:
    """Overrides that train the tiny planner on a small store in about a second per epoch."""
    return [f"data={store}", f"out={out}", "preset=tiny", "seed=7", "epochs=2", "batch_size=4", "accumulate=1",
            "lr=1e-3", "lr_step_epochs=1", "progress_bar=false", "accelerator=cpu", *extra]


def record_trained_rows(monkeypatch) -> list[int]:
    """Spy on the trainer: the store rows of every training batch it steps on, in order."""
    from gradcurriculum.training.module import PlannerModule

    seen: list[int] = []
    original = PlannerModule.training_step

    def spy(self, batch, batch_idx):
        seen.extend(batch.index.tolist())
        return original(self, batch, batch_idx)

    monkeypatch.setattr(PlannerModule, "training_step", spy)
    return seen


def make_sumo_store(out, train: int, val: int, seed: int = 0, net=SUMO_NET, workers: int = 1) -> Path:
    """A SUMO store at ``out`` made in-process with short recordings (``SUMO_RECORD_S``) and at least
    ``SUMO_MIN_SIMS`` simulations per split, on the tests' network unless ``net`` is given (None: the
    shipped networks). The closed loop re-simulates it like any SUMO store: the schema records every input."""
    from gradcurriculum.sim.sumo import source as sumo

    mp = pytest.MonkeyPatch()
    mp.setattr(sumo, "RECORD_S", SUMO_RECORD_S)
    mp.setattr(sumo, "MIN_SIMS_PER_SPLIT", SUMO_MIN_SIMS)
    try:
        return sumo.synthesize_store(out, train=train, val=val, seed=seed, net=net, workers=workers, progress=False)
    finally:
        mp.undo()
