"""Scenarios the closed loop can restart: the simulator spec a stored scenario was cut from.

A synthetic store's schema records how it was made (``"synthetic": {seed, train, val,
mix}``), so scenario i of a split is rebuilt exactly as the source built it:
``FAMILIES[family_plan(...)[i]].build(scenario_rng(seed, split, i))`` (the source's
determinism contract). The rebuilt scenario's token and family are checked against the
manifest, so a store that was filtered or edited after generation is refused rather than
silently evaluated on other scenarios. Stores imported from real data cannot be re-simulated.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from gradcurriculum.closedloop.planners import ClosedLoopError
from gradcurriculum.scenario.sources import synthetic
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


def scenarios_from_store(data_dir: str | Path, split: str = "val", limit: int | None = None
                         ) -> list[ClosedLoopScenario]:
    """The scenarios of one split of a synthetic store, in store order (the first ``limit``)."""
    from gradcurriculum.scenario.store import ScenarioStore

    store = ScenarioStore(data_dir)
    made = store.schema.get("synthetic")
    sources = sorted(set(store.manifest["source"].astype(str))) if len(store.manifest) else []
    if not isinstance(made, dict) or sources != [synthetic.SOURCE]:
        what = ", ".join(sources) or "unknown"
        raise ClosedLoopError(
            f"{store.root}: store of source {what!r}, not made by the embedded simulator; its scenarios "
            f"cannot be re-simulated. Use open-loop evaluation instead: "
            f"gradcurriculum evaluate --ckpt FILE --data {store.root}")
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

