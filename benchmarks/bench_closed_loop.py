"""Closed-loop simulation speed: scenario-steps per second (scenarios x 0.1-s steps / wall time).

    python benchmarks/bench_closed_loop.py [--scenarios 16] [--horizon 5] [--workers 1 2] [--store DIR]

A ``cpu``-preset GameFormer with random weights (speed does not depend on the weights) and
the two reference planners (expert log replay, constant velocity), non-reactive and reactive
agents, on ``--scenarios`` val windows of a SUMO store (``closedloop.scenarios_from_store``:
spread over the split's simulations). The store is ``--store`` (any SUMO-made store, e.g. from
``gradcurriculum data synth``), else a fresh one simulated here (``sim.sumo.source.synthesize_store``,
seed 0, no training split, ``--scenarios`` val windows on the shipped networks; its time is printed).
Before the timed runs, one non-reactive constant-velocity pass re-simulates every simulation's log
into a log cache (timed apart, ``log_s``), so the timed runs measure the loop itself: the planner,
tracker and features, and for reactive agents the live SUMO (started per simulation and stepped to
each window's present). Prints a table and writes benchmarks/results/closed_loop.json.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from gradcurriculum.closedloop import (
    ConstantVelocityPlanner,
    ExpertReplayPlanner,
    GameFormerPlanner,
    evaluate_scenarios,
    scenarios_from_store,
)
from gradcurriculum.planner.model import build_model
from gradcurriculum.sim.sumo.source import synthesize_store


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", type=int, default=16, help="val windows run (spread over the simulations)")
    ap.add_argument("--horizon", type=float, default=5.0, help="[s] closed-loop horizon per window")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--store", type=Path, default=None,
                    help="a SUMO store with a val split (default: simulate one with --scenarios val windows)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "closed_loop.json"))
    args = ap.parse_args()
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        store, data_s = args.store, None
        if store is None:
            t0 = time.perf_counter()
            store = synthesize_store(Path(tmp) / "store", train=0, val=args.scenarios, seed=0,
                                     workers=max(args.workers), progress=False)
            data_s = round(time.perf_counter() - t0, 1)
            print(f"simulated {args.scenarios} SUMO val windows in {data_s} s", flush=True)
        scen = scenarios_from_store(store, "val", limit=args.scenarios)
        cache = Path(tmp) / "logs"
        t0 = time.perf_counter()
        evaluate_scenarios(scen, ConstantVelocityPlanner(), "nonreactive", args.horizon, workers=max(args.workers),
                           progress=False, log_cache=cache)
        log_s = round(time.perf_counter() - t0, 1)
        sims = len({sc.group for sc in scen})
        print(f"{len(scen)} windows from {sims} simulations; logs re-simulated (+ one cv pass) in {log_s} s",
              flush=True)
        planners = [GameFormerPlanner(build_model("cpu", dropout=0.0)), ExpertReplayPlanner(),
                    ConstantVelocityPlanner()]
        rows = []
        for planner in planners:
            for agents in ("nonreactive", "reactive"):
                for workers in args.workers:
                    if planner.name != "gameformer" and workers != args.workers[0]:
                        continue
                    torch.set_num_threads(2 if workers == 1 else 1)
                    t0 = time.perf_counter()
                    res = evaluate_scenarios(scen, planner, agents, args.horizon, workers=workers, progress=False,
                                             log_cache=cache)
                    wall = time.perf_counter() - t0
                    steps = float(res.rows["horizon_s"].sum() / 0.1)
                    rows.append({"planner": planner.name, "agents": agents, "workers": workers,
                                 "scenarios": len(scen), "steps": int(round(steps)), "wall_s": round(wall, 2),
                                 "steps_per_s": round(steps / wall, 1), "cls": round(next(
                                     v for k, v in res.aggregate.items() if k in ("cls_nr", "cls_r")), 2)})
                    print(rows[-1], flush=True)
    print()
    print("| planner | agents | workers | scenario-steps/s | wall [s] | CLS |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['planner']} | {r['agents']} | {r['workers']} | {r['steps_per_s']} | {r['wall_s']} | {r['cls']} |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"benchmark": "closed_loop", "engine": "sumo", "horizon_s": args.horizon,
                               "store": None if args.store is None else str(args.store), "data_s": data_s,
                               "simulations": sims, "log_s": log_s, "torch_threads_single": 2,
                               "results": rows}, indent=2))
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
