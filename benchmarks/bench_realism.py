"""Realism benchmark: how close a store's traffic is to recorded traffic (issue 15, item 5).

    python benchmarks/bench_realism.py --store data/sumo [--store DIR2 ...] \
        [--scenarionet DIR] [--stride 0.5] [--json OUT]

For each store and for recorded scenes (a ScenarioNet directory, by default the two nuScenes
scenes of ../shared/realdata, imported into a temporary store with the project's own importer)
it computes the per-scenario statistics of ``gradcurriculum.scenario.realism`` from the stored
ego-frame features and prints one markdown table, p10 / median / p90 per statistic, then each
of issue 15's realism goals with PASS / FAIL per store (and for the recorded scenes, as a
reference: a goal the recorded data itself fails is not a goal about realism).

The recorded sample is small: say so when quoting it. Windows are cut every ``--stride``
seconds (default 0.5 s), so windows of one scene overlap by up to 9.5 s of their 10 s and are
far from independent; the number of source scenes is the real sample size. Pass a larger
ScenarioNet directory (any dataset ScenarioNet converts) to measure against more.
All rows of each store are used (every split). ``--json`` writes everything (summaries, goals,
sample sizes, the method's constants) atomically. Infinite quantiles (distances where no agent
is present, see realism.py) print as "inf" and are written as the string "inf".
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

from gradcurriculum.io import write_json_atomic
from gradcurriculum.scenario import realism
from gradcurriculum.scenario.realism import REALISM_GOALS, STATISTICS, check_goals, store_statistics, summarise
from gradcurriculum.scenario.sources.scenarionet import import_scenarionet_dir
from gradcurriculum.scenario.store import ScenarioStore

DEFAULT_SCENARIONET = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "nuscenes_mini_scenarionet"
DEFAULT_STRIDE_S = 0.5  # [s] a few dozen windows from the two shared scenes
QUANTILES = (0.1, 0.5, 0.9)
RECORDED = "recorded"


def fmt(x: float) -> str:
    """A quantile for the table: 2 decimals below 1, else 1 decimal; 'inf' / 'nan' as such."""
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf"
    return f"{x:.2f}" if abs(x) < 1 else f"{x:.1f}"


def jsonable(x):
    """Floats for JSON: inf -> "inf", NaN -> None (strict JSON has neither)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float):
        return None if math.isnan(x) else ("inf" if math.isinf(x) else x)
    return x


def measure(name: str, store: ScenarioStore) -> dict:
    """Statistics, summary and goal checks of one store."""
    df = store_statistics(store)
    summary = summarise(df, QUANTILES)
    m = store.manifest
    return {"name": name, "path": str(store.root), "num_scenarios": len(store),
            "num_groups": int(m["group"].nunique()), "by_split": m["split"].value_counts().sort_index().to_dict(),
            "by_source": m["source"].value_counts().to_dict(), "summary": summary,
            "goals": check_goals(summary)}


def measure_recorded(src: Path, stride_s: float | None, workers: int) -> dict:
    """Import the ScenarioNet directory into a temporary store and measure it."""
    with tempfile.TemporaryDirectory(prefix="bench_realism_") as tmp:
        report = import_scenarionet_dir(src, Path(tmp) / "recorded", stride_s=stride_s, workers=workers,
                                        progress=False)
        store = ScenarioStore(Path(tmp) / "recorded")
        result = measure(RECORDED, store)
        scenes = sorted(store.manifest["source_scenario_id"].astype(str).unique())
        del store  # release the memory maps before the directory goes
    return {**result, "path": str(src), "stride_s": stride_s, "num_scenes": len(scenes), "scenes": scenes,
            "num_windows": result["num_scenarios"], "files_skipped": len(report.skipped)}


def unique_names(paths: list[Path]) -> list[str]:
    """Directory names, with the parent added where two stores share one."""
    names = [p.name or str(p) for p in paths]
    return [f"{p.parent.name}/{p.name}" if names.count(n) > 1 else n for p, n in zip(paths, names)]


def markdown_table(results: list[dict]) -> str:
    head = "| statistic | " + " | ".join(f"{r['name']} p10 / median / p90" for r in results) + " |"
    lines = [head, "|---" * (len(results) + 1) + "|"]
    for stat, (label, _) in STATISTICS.items():
        cells = [" / ".join(fmt(r["summary"].loc[stat, realism.quantile_label(q)]) for q in QUANTILES)
                 for r in results]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def goals_table(results: list[dict]) -> str:
    lines = ["| goal | " + " | ".join(r["name"] for r in results) + " |", "|---" * (len(results) + 1) + "|"]
    for i, goal in enumerate(REALISM_GOALS):
        cells = []
        for r in results:
            row = r["goals"].iloc[i]
            cells.append(f"{'PASS' if row['passed'] else 'FAIL'} ({fmt(row['value'])})")
        lines.append(f"| {goal.describe()} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description="Realism statistics of scenario stores against recorded scenes (p10 / median / p90) "
                    "and issue 15's realism goals.",
        epilog="Statistics and their exact definitions: src/gradcurriculum/scenario/realism.py. "
               "Example: python benchmarks/bench_realism.py --store data/sumo --json realism.json")
    ap.add_argument("--store", type=Path, action="append", default=[],
                    help="a scenario store directory (repeat for several); all its rows are measured")
    ap.add_argument("--scenarionet", type=Path, default=None,
                    help=f"a ScenarioNet directory of recorded scenes (default: {DEFAULT_SCENARIONET}; "
                         "when the default is absent only the stores are shown)")
    ap.add_argument("--stride", type=float, default=DEFAULT_STRIDE_S,
                    help="seconds between the starts of the recorded windows (default %(default)s; "
                         "0 = one window per scene, the importer's default)")
    ap.add_argument("--workers", type=int, default=1, help="processes for the ScenarioNet import")
    ap.add_argument("--json", type=Path, default=None, help="write every number here (atomically)")
    args = ap.parse_args(argv)
    if args.stride < 0:
        ap.error(f"--stride must be >= 0 s, got {args.stride}")
    for p in args.store:
        if not p.is_dir():
            ap.error(f"--store {p}: not a directory")

    src = args.scenarionet or DEFAULT_SCENARIONET
    results = [measure(name, ScenarioStore(p)) for name, p in zip(unique_names(args.store), args.store)]
    recorded = None
    if src.is_dir():
        recorded = measure_recorded(src, args.stride or None, args.workers)
    elif args.scenarionet is not None:
        ap.error(f"--scenarionet {src}: not a directory")
    else:
        print(f"recorded scenes: {src} is absent; showing the stores only\n")
    if not results and recorded is None:
        ap.error("nothing to measure: pass --store DIR, or a --scenarionet directory that exists")
    shown = results + ([recorded] if recorded else [])

    for r in results:
        print(f"{r['name']}: {r['path']}, {r['num_scenarios']} scenarios "
              f"({', '.join(f'{n} {s}' for s, n in r['by_split'].items())}), {r['num_groups']} groups")
    if recorded:
        window = "one window per scene" if recorded["stride_s"] is None else \
            f"10 s windows every {recorded['stride_s']:g} s, overlapping"
        print(f"recorded: {recorded['path']}: {recorded['num_scenes']} source scenes "
              f"({', '.join(recorded['scenes'])}), {recorded['num_windows']} windows ({window}); "
              f"the sample size is the scene count, not the window count")
    print("\n" + markdown_table(shown) + "\n")
    print("counts are capped by the contract (20 neighbour slots, 40 lane slots); distances are centre to "
          "centre from the ego's rear axle; a distance with no agent counts as inf in the quantiles\n")
    print("realism goals (issue 15); the value is the goal's quantile; generation speed: bench_sumo_generation.py\n")
    print(goals_table(shown))

    if args.json:
        def entry(r):
            return {**{k: v for k, v in r.items() if k not in ("summary", "goals")},
                    "summary": r["summary"].to_dict(orient="index"),
                    "goals": r["goals"].to_dict(orient="records")}
        write_json_atomic(args.json, jsonable({
            "benchmark": "realism",
            "quantiles": list(QUANTILES),
            "method": {"diff_span_s": realism.DIFF_SPAN_STEPS * realism.DT_S,
                       "standstill_speed_mps": realism.STANDSTILL_SPEED_MPS,
                       "near_radius_m": realism.NEAR_RADIUS_M, "accel_percentile": realism.ACCEL_PERCENTILE,
                       "distances": "centre to centre; ego point = rear axle; no agent = inf in quantiles"},
            "goals": [{"statistic": g.statistic, "quantile": g.quantile, "comparison": g.comparison,
                       "threshold": g.threshold, "text": g.describe()} for g in REALISM_GOALS],
            "stores": [entry(r) for r in results],
            "recorded": entry(recorded) if recorded else None,
            "recorded_absent": None if recorded else str(src),
        }))
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
