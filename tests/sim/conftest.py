"""Shared rollouts for the simulator tests: every family simulated once per session."""

from __future__ import annotations

import numpy as np
import pytest

from gradcurriculum.sim.families import FAMILIES
from gradcurriculum.sim.world import simulate_batch

SCENES_PER_FAMILY = 12  # fast tier; tests marked slow use more


def rollouts_for(n: int, base_seed: int) -> dict[str, list]:
    out = {}
    for k, name in enumerate(sorted(FAMILIES)):
        specs = [FAMILIES[name].build(np.random.default_rng([base_seed, k, s])) for s in range(n)]
        out[name] = simulate_batch(specs)
    return out


@pytest.fixture(scope="session")
def rollouts() -> dict[str, list]:
    """family -> SCENES_PER_FAMILY noise-free rollouts (168 scenes)."""
    return rollouts_for(SCENES_PER_FAMILY, 2024)


@pytest.fixture(scope="session")
def many_rollouts() -> dict[str, list]:
    """family -> 40 rollouts, for the statistical behaviour checks (slow tier)."""
    return rollouts_for(40, 77)
