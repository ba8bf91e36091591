"""One tiny SUMO store for the closed-loop tests, and the rollouts several tests read.

The store (8 + 8 windows: 4 simulations per split, 2 windows each, 20 s recordings on the user fixture
network) is made once per session. Tests pick the window they need (a lead ahead, a follower behind, a
red light) from its logs and features, and fail if the fixture has none.
"""

from __future__ import annotations

from pathlib import Path

import pytest

NET = Path(__file__).resolve().parents[1] / "data" / "sumo" / "user_city.net.xml"
HORIZON_S = 6.0  # [s] closed-loop horizon of the shared rollouts


@pytest.fixture(scope="session")
def sumo_store(tmp_path_factory):
    pytest.importorskip("libsumo")
    from gradcurriculum.sim.sumo import source as sumo

    mp = pytest.MonkeyPatch()
    mp.setattr(sumo, "RECORD_S", 20.0)  # presents in [2, 12] s of the recording: fast
    mp.setattr(sumo, "MIN_SIMS_PER_SPLIT", 4)  # 2 windows per simulation: the windows these tests were written on
    try:
        return sumo.synthesize_store(tmp_path_factory.mktemp("sumo") / "store", train=8, val=8, seed=0, net=NET,
                                     workers=1, progress=False)
    finally:
        mp.undo()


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
