"""Scenarios the closed loop can restart: the simulator spec a stored scenario was cut from.

A synthetic store's schema records how it was made (``"synthetic": {seed, train, val,
mix}``), so scenario i of a split is rebuilt exactly as the source built it:
``FAMILIES[family_plan(...)[i]].build(scenario_rng(seed, split, i))`` (the source's
determinism contract). The rebuilt scenario's token and family are checked against the
manifest, so a store that was filtered or edited after generation is refused rather than
silently evaluated on other scenarios.

A SUMO store (source "sumo") records its simulations in the schema's ``sumo`` section, so its
windows are re-simulated by SUMO (``closedloop.sumo_loop``; ``scenarios_from_store`` then
returns ``SumoScenario`` objects). Stores imported from real data cannot be re-simulated:
``resimulation_engine`` says which engine a store needs, or why it has none.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from gradcurriculum.closedloop.planners import ClosedLoopError
from gradcurriculum.sim import source as synthetic
from gradcurriculum.sim.families import FAMILIES
from gradcurriculum.sim.world import ScenarioSpec


@dataclass
class ClosedLoopScenario:
    """One restartable scenario: ``build()`` returns a fresh spec (its generator is consumed)."""

    scenario_id: str
    family: str
    build: Callable[[], ScenarioSpec]
    row: int = -1  # store row, -1 when not from a store


@dataclass
class _StoredSpec:
    seed: int
    split: str
    index: int
    family: str

    def __call__(self) -> ScenarioSpec:
        return FAMILIES[self.family].build(synthetic.scenario_rng(self.seed, self.split, self.index))


def resimulation_engine(store) -> tuple[str | None, str]:
    """("synthetic" | "sumo", "") for a store whose scenarios can be re-simulated, else (None, the reason).

    ``store`` is a ``ScenarioStore``. Synthetic: every row from the embedded simulator and the schema's
    ``synthetic`` section; SUMO: every row of source "sumo" and the schema's ``sumo`` section.
    """
    sources = sorted(set(store.manifest["source"].astype(str))) if len(store.manifest) else []
    if sources == [synthetic.SOURCE] and isinstance(store.schema.get("synthetic"), dict):
        return "synthetic", ""
    if sources == ["sumo"] and isinstance(store.schema.get("sumo"), dict):
        return "sumo", ""
    what = ", ".join(sources) or "unknown"
    return None, (f"store of source {what!r}, made by neither the embedded simulator nor SUMO: its scenarios "
                  "cannot be re-simulated")


def can_resimulate(store) -> bool:
    """Whether the closed loop can restart the store's scenarios (synthetic or SUMO)."""
    return resimulation_engine(store)[0] is not None


def scenarios_from_store(data_dir: str | Path, split: str = "val", limit: int | None = None) -> list:
    """The scenarios of one split of a synthetic store (``ClosedLoopScenario``) or of a SUMO store
    (``sumo_loop.SumoScenario``), in store order: the first ``limit`` (SUMO: ``limit`` spread over the
    split's simulations, ``sumo_loop.sumo_scenarios_from_store``)."""
    from gradcurriculum.scenario.store import ScenarioStore

    store = ScenarioStore(data_dir)
    engine, why = resimulation_engine(store)
    if engine is None:
        raise ClosedLoopError(
            f"{store.root}: {why}. Use open-loop evaluation instead: "
            f"gradcurriculum evaluate --ckpt FILE --data {store.root}")
    if engine == "sumo":
        from gradcurriculum.closedloop.sumo_loop import sumo_scenarios_from_store

        return sumo_scenarios_from_store(store, split, limit)
    made = store.schema["synthetic"]
    rows = store.rows(split)
    if len(rows) == 0:
        raise ClosedLoopError(f"{store.root}: no scenarios in split {split!r}")
    num = int(made.get(split, len(rows)))
    if num != len(rows):
        raise ClosedLoopError(f"{store.root}: schema says {num} {split} scenarios were generated, the store "
                              f"holds {len(rows)}; it cannot be matched to the simulator's scenarios")
    mix = made.get("mix")
    families = synthetic.family_plan(num, int(made["seed"]), split, mix)
    man = store.manifest.iloc[rows]
    out = []
    take = len(rows) if limit is None else min(int(limit), len(rows))
    for i in range(take):
        row = man.iloc[i]
        token = synthetic.scenario_token(int(made["seed"]), split, i)
        if str(row["token"]) != token or str(row["scenario_type"]) != families[i]:
            raise ClosedLoopError(
                f"{store.root}: scenario {row['scenario_id']} (row {int(rows[i])}) is not scenario {i} of the "
                f"generated {split} split (token or family differ); was the store filtered or edited?")
        out.append(ClosedLoopScenario(str(row["scenario_id"]), families[i],
                                      _StoredSpec(int(made["seed"]), split, i, families[i]), int(rows[i])))
    return out


def scenarios_from_specs(builders: dict[str, Callable[[], ScenarioSpec]]) -> list[ClosedLoopScenario]:
    """Hand-made scenarios (tests, demos): name -> a function that builds a fresh spec."""
    out = []
    for name, build in builders.items():
        out.append(ClosedLoopScenario(name, build().family, build))
    return out

