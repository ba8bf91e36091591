"""One tiny SUMO store for the closed-loop tests, and the rollouts several tests read.

The store (8 + 8 windows: 4 simulations per split, 2 windows each, 20 s recordings on the user fixture
network) is made once per session. Tests pick the window they need (a lead ahead, a follower behind, a
red light) from its logs and features, and fail if the fixture has none.
"""

from __future__ import annotations

import pytest

from scenes import make_sumo_store

HORIZON_S = 6.0  # [s] closed-loop horizon of the shared rollouts


@pytest.fixture(scope="session")
def sumo_store(tmp_path_factory):
    """This folder's own store (it shadows tests/conftest.py's 40 + 10): 8 + 8 windows, 2 per simulation."""
    pytest.importorskip("libsumo")
    return make_sumo_store(tmp_path_factory.mktemp("sumo") / "store", train=8, val=8, seed=0)


@pytest.fixture(scope="session")
def scenarios(sumo_store):
    """The val windows, in store order (simulation by simulation)."""
    from gradcurriculum.closedloop import scenarios_from_store

    return scenarios_from_store(sumo_store, "val")


@pytest.fixture(scope="session")
def expert_rollouts(scenarios):
    """Expert log replay on every val window, non-reactive, ``HORIZON_S``."""
    from gradcurriculum.closedloop import ExpertReplayPlanner, run_closed_loop

    return run_closed_loop(scenarios, ExpertReplayPlanner(), "nonreactive", horizon_s=HORIZON_S)


@pytest.fixture(scope="session")
def cv_rollouts(scenarios):
    """Constant velocity on the first 4 val windows (2 simulations), non-reactive, ``HORIZON_S``."""
    from gradcurriculum.closedloop import ConstantVelocityPlanner, run_closed_loop

    return run_closed_loop(scenarios[:4], ConstantVelocityPlanner(), "nonreactive", horizon_s=HORIZON_S)
