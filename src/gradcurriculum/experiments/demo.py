"""The one-command demo: embedded data -> the demo grid -> the report, resumable at every stage.

    gradcurriculum demo --out demo

    demo/data/      the embedded store (reused if it is already there with the same settings): SUMO city
                    traffic by default, the family simulator's with ``--engine synthetic``
    demo/runs/      the grid (DONE runs are skipped, others resume)
    demo/report/    report.md, report.html, tables/, figures/
"""

from __future__ import annotations

import json
from pathlib import Path

from gradcurriculum.experiments.grid import GridResult, load_grid_config, run_grid
from gradcurriculum.experiments.report import build_report
from gradcurriculum.sim import DEFAULT_ENGINE, ENGINES

# Sized for a 2-core CPU: the whole grid (7 methods x 3 seeds, the tiny planner with the learning
# recipe, 6 epochs) while the curricula still see the long-tailed, nuPlan-like default mix. More
# scenarios at the same epochs cost the same per pass and did not learn faster (measured: 3,000
# scenarios x 1.3 epochs gave 4.24 m against 4.05 m for 800 x 5).
DEMO_TRAIN, DEMO_VAL, DEMO_SEED = 800, 200, 0
# On SUMO, at most 40 windows per simulation: the 800 training windows come from 20 simulations (each
# shipped network twice). Measured (the demo recipe, 3 seeds): planADE 3.83 m from 4 simulations, 3.52 from
# 10, 3.43 from 20 (0.56 x constant velocity, below ridge's 4.39); README, "windows per simulation".
DEMO_SUMO_WINDOWS_PER_SIM = 40
# On SUMO the demo's closed loop drives the non-reactive mode only: a reactive SUMO window re-runs its
# simulation and costs about 3x (16 windows: 43 s against 14.5 s per run), which put the SUMO demo at
# 18 min 55 s. `run_demo(..., overrides=['closed_loop_agents=[nonreactive,reactive]'])` drives both.
DEMO_SUMO_OVERRIDES = ["closed_loop_agents=[nonreactive]"]


def ensure_demo_data(root: Path, workers: int, progress: bool = True, engine: str = DEFAULT_ENGINE) -> Path:
    """The demo's store under ``root/data``, made by ``engine`` unless it is already there."""
    if engine not in ENGINES:
        raise ValueError(f"demo engine must be one of {ENGINES}, got {engine!r}")
    data = root / "data"
    schema = data / "schema.json"
    if schema.exists():
        made = json.loads(schema.read_text())
        counts = made.get("counts", {}).get("split", {})
        same_sims = engine != "sumo" or made.get("sumo", {}).get("windows_per_sim") == DEMO_SUMO_WINDOWS_PER_SIM
        if counts == {"train": DEMO_TRAIN, "val": DEMO_VAL} and engine in made and same_sims:
            return data
        made_with = f", windows per simulation {made['sumo'].get('windows_per_sim')}" if "sumo" in made else ""
        raise FileExistsError(f"{data} holds another dataset ({counts}{made_with}, not the {engine} demo store); "
                              "remove it or use another --out")
    if engine == "sumo":
        from gradcurriculum.sim.sumo.source import synthesize_store as sumo_store

        return sumo_store(data, DEMO_TRAIN, DEMO_VAL, DEMO_SEED, workers=workers, progress=progress,
                          windows_per_sim=DEMO_SUMO_WINDOWS_PER_SIM)
    from gradcurriculum.sim.source import synthesize_store

    return synthesize_store(data, DEMO_TRAIN, DEMO_VAL, DEMO_SEED, None, workers, progress=progress)


def run_demo(out: str | Path = "demo", workers: int = 2, overrides: list[str] | None = None,
             progress: bool = True, engine: str = DEFAULT_ENGINE) -> tuple[GridResult, Path | None]:
    """Data, grid and report; the report path is None when no run finished (nothing to report).

    Failed runs do not stop the demo: they are in ``GridResult.failed`` (the CLI exits 1 on them).
    """
    root = Path(out)
    data = ensure_demo_data(root, workers, progress, engine)
    engine_overrides = DEMO_SUMO_OVERRIDES if engine == "sumo" else []
    cfg = load_grid_config("demo", [f"data={data}", f"out={root / 'runs'}", f"max_parallel={workers}",
                                    f"progress={str(progress).lower()}", *engine_overrides, *(overrides or [])])
    result = run_grid(cfg)
    if result.results.empty:
        return result, None
    report = build_report(root / "runs", root / "report")
    return result, report.out / "report.html"
