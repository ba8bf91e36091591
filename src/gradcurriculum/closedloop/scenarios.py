"""Which stores the closed loop can restart, and their windows.

A SUMO store (source "sumo") records every simulation its windows were cut from in the schema's ``sumo``
section (network, demand, seeds, SUMO version), so its windows are re-simulated by SUMO
(``closedloop.sumo_loop``; ``scenarios_from_store`` returns ``sumo_loop.SumoScenario`` objects). Stores
imported from real data (nuPlan, ScenarioNet, Argoverse 2, GameFormer npz) cannot be re-simulated:
``resimulation_engine`` says why, and the grid's report says so instead of a closed-loop score.
"""

from __future__ import annotations

from pathlib import Path

from gradcurriculum.closedloop.planners import ClosedLoopError


def resimulation_engine(store) -> tuple[str | None, str]:
    """("sumo", "") for a ``ScenarioStore`` whose windows can be re-simulated, else (None, the reason):
    every row must be of source "sumo" and the schema must have its ``sumo`` section."""
    sources = sorted(set(store.manifest["source"].astype(str))) if len(store.manifest) else []
    if sources == ["sumo"] and isinstance(store.schema.get("sumo"), dict):
        return "sumo", ""
    what = ", ".join(sources) or "unknown"
    return None, (f"store of source {what!r}, not made by the embedded SUMO source: its scenarios cannot be "
                  "re-simulated")


def can_resimulate(store) -> bool:
    """Whether the closed loop can restart the store's windows (a SUMO store)."""
    return resimulation_engine(store)[0] is not None


def scenarios_from_store(data_dir: str | Path, split: str = "val", limit: int | None = None) -> list:
    """The windows of one split of a SUMO store (``sumo_loop.SumoScenario``) in store order; with ``limit``,
    that many spread over the split's simulations (``sumo_loop.sumo_scenarios_from_store``)."""
    from gradcurriculum.closedloop.sumo_loop import sumo_scenarios_from_store
    from gradcurriculum.scenario.store import ScenarioStore

    store = ScenarioStore(data_dir)
    engine, why = resimulation_engine(store)
    if engine is None:
        raise ClosedLoopError(
            f"{store.root}: {why}. Use open-loop evaluation instead: "
            f"gradcurriculum evaluate --ckpt FILE --data {store.root}")
    return sumo_scenarios_from_store(store, split, limit)
