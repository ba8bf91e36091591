"""The one-command demo: embedded data -> the demo grid -> the report, resumable at every stage.

    gradcurriculum demo --out demo

    demo/data/      the embedded store, SUMO city traffic (reused if it is already there with the same settings)
    demo/runs/      the grid (DONE runs are skipped, others resume)
    demo/report/    report.md, report.html, tables/, figures/
"""

from __future__ import annotations

import json
from pathlib import Path

from gradcurriculum.experiments.grid import GridResult, load_grid_config, run_grid
from gradcurriculum.experiments.report import build_report

# Sized for a 2-core CPU: the whole grid (7 methods x 3 seeds, the tiny planner with the learning
# recipe, 6 epochs) while the curricula still see the long-tailed, nuPlan-like default mix. More
# scenarios at the same epochs cost the same per pass and did not learn faster (measured: 3,000
# scenarios x 1.3 epochs gave 4.24 m against 4.05 m for 800 x 5).
DEMO_TRAIN, DEMO_VAL, DEMO_SEED = 800, 200, 0
# At most 40 windows per simulation: the 800 training windows come from 20 simulations (each
# shipped network twice). Measured (the demo recipe, 3 seeds): planADE 3.83 m from 4 simulations, 3.52 from
# 10, 3.43 from 20 (0.56 x constant velocity, below ridge's 4.39); README, "windows per simulation".
DEMO_SUMO_WINDOWS_PER_SIM = 40


def ensure_demo_data(root: Path, workers: int, progress: bool = True) -> Path:
    """The demo's SUMO store under ``root/data``, made unless it is already there."""
    from gradcurriculum.sim.sumo.source import synthesize_store

    data = root / "data"
    schema = data / "schema.json"
    if schema.exists():
        made = json.loads(schema.read_text())
        counts = made.get("counts", {}).get("split", {})
        per_sim = made.get("sumo", {}).get("windows_per_sim") if isinstance(made.get("sumo"), dict) else None
        if counts == {"train": DEMO_TRAIN, "val": DEMO_VAL} and per_sim == DEMO_SUMO_WINDOWS_PER_SIM:
            return data
        made_with = f", windows per simulation {per_sim}" if per_sim is not None else ", not made by SUMO"
        raise FileExistsError(f"{data} holds another dataset ({counts}{made_with}), not the demo store; "
                              "remove it or use another --out")
    return synthesize_store(data, DEMO_TRAIN, DEMO_VAL, DEMO_SEED, workers=workers, progress=progress,
                            windows_per_sim=DEMO_SUMO_WINDOWS_PER_SIM)


def run_demo(out: str | Path = "demo", workers: int = 2, overrides: list[str] | None = None,
             progress: bool = True) -> tuple[GridResult, Path | None]:
    """Data, grid and report; the report path is None when no run finished (nothing to report).

    Failed runs do not stop the demo: they are in ``GridResult.failed`` (the CLI exits 1 on them).
    """
    root = Path(out)
    data = ensure_demo_data(root, workers, progress)
    cfg = load_grid_config("demo", [f"data={data}", f"out={root / 'runs'}", f"max_parallel={workers}",
                                    f"progress={str(progress).lower()}", *(overrides or [])])
    result = run_grid(cfg)
    if result.results.empty:
        return result, None
    report = build_report(root / "runs", root / "report")
    return result, report.out / "report.html"
