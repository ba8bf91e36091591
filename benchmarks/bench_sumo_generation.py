"""SUMO store generation as a whole process: ``gradcurriculum data synth`` end to end.

    python benchmarks/bench_sumo_generation.py [--train 5148 --val 1286] [--workers 1 2] [--repeat 3]

Each run is a fresh ``gradcurriculum data synth --train N --val M --workers W`` in a
subprocess, timed from the fork to its exit, so Python and torch start-up, reading the networks,
every simulation, the windows' features and tags, and writing the store all count. Issue 15's goal:
>= 300 windows/s with 2 workers on ``--train 5148 --val 1286``. The machine is shared and single runs
vary by +-20 %, so each configuration runs ``--repeat`` times and the median is the figure quoted
(the best is shown beside). Every run's store content hash is printed: equal hashes across runs and
worker counts are the determinism check. ``--sumo-only`` then times SUMO alone (``simulate``: libsumo's
steps, the scripted events, the FCD output read back) for the simulations the store lists, on as many
forked processes as the largest worker count: the part of the budget no featurisation change can save.
Writes benchmarks/results/sumo_generation.json (atomically).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from gradcurriculum.io import write_json_atomic

GOAL_WINDOWS_PER_S = 300.0


def run(train: int, val: int, workers: int, seed: int, out: Path) -> dict:
    cmd = [sys.executable, "-m", "gradcurriculum.cli", "data", "synth", "--out", str(out),
           "--train", str(train), "--val", str(val), "--seed", str(seed), "--workers", str(workers),
           "--overwrite", "--no-progress"]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stdout}\n{done.stderr}")
    schema = json.loads((out / "schema.json").read_text())
    n = train + val
    return {"workers": workers, "windows": n, "wall_s": wall, "windows_per_s": n / wall,
            "content_hash": schema.get("content_hash"),
            "simulations": len(schema["sumo"]["simulations"]), "sumo_version": schema["sumo"]["sumo_version"]}


def _simulate(sim: dict) -> float:
    """[s] one stored simulation re-run by ``simulate`` alone (its recording is dropped)."""
    from gradcurriculum.sim.sumo import source as sumo
    from gradcurriculum.sim.sumo.demand import DemandSpec
    from gradcurriculum.sim.sumo.networks import load_network
    from gradcurriculum.sim.sumo.simulate import simulate

    t0 = time.perf_counter()
    simulate(sim["net_path"], load_network(sim["net_path"]), DemandSpec(**sim["demand"]), sumo.WARMUP_S,
             sumo.RECORD_S, tls_every=10, sumo_seed=int(sim["sumo_seed"]))
    return time.perf_counter() - t0


def sumo_only(store: Path, workers: int) -> dict:
    """Wall and summed seconds of SUMO alone for every simulation of ``store`` on ``workers`` processes."""
    import multiprocessing as mp

    sims = json.loads((store / "schema.json").read_text())["sumo"]["simulations"]
    t0 = time.perf_counter()
    with mp.get_context("fork").Pool(workers) as pool:
        each = pool.map(_simulate, sims, chunksize=1)
    return {"workers": workers, "simulations": len(sims), "wall_s": time.perf_counter() - t0,
            "summed_s": sum(each), "min_s": min(each), "max_s": max(each)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", type=int, default=5148)
    ap.add_argument("--val", type=int, default=1286)
    ap.add_argument("--workers", type=int, nargs="+", default=[2])
    ap.add_argument("--repeat", type=int, default=3, help="runs per worker count (median and best reported)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "sumo_generation.json")
    ap.add_argument("--sumo-only", action="store_true", help="also time SUMO alone for the store's simulations")
    args = ap.parse_args(argv)

    load = os.getloadavg()
    tmp = Path(tempfile.mkdtemp(prefix="bench_sumo_"))
    rows = []
    try:
        for w in args.workers:
            runs = [run(args.train, args.val, w, args.seed, tmp / f"w{w}_{r}") for r in range(args.repeat)]
            rates = [r["windows_per_s"] for r in runs]
            rows.append({"workers": w, "runs": runs, "median_per_s": statistics.median(rates),
                         "best_per_s": max(rates)})
        alone = sumo_only(tmp / f"w{args.workers[-1]}_0", max(args.workers)) if args.sumo_only else None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    print(f"data synth --train {args.train} --val {args.val} (whole process), {os.cpu_count()} CPUs "
          f"({platform.processor() or platform.machine()}), load average before {load[0]:.2f}")
    print(f"{'workers':>7} | {'median win/s':>12} | {'best win/s':>10} | {'wall s per run':>28} | simulations")
    for row in rows:
        walls = ", ".join(f"{r['wall_s']:.1f}" for r in row["runs"])
        print(f"{row['workers']:>7} | {row['median_per_s']:>12.0f} | {row['best_per_s']:>10.0f} | {walls:>28} | "
              f"{row['runs'][0]['simulations']}")
    hashes = {r["content_hash"] for row in rows for r in row["runs"]}
    print(f"content hashes: {len(hashes)} distinct over {sum(len(r['runs']) for r in rows)} runs "
          f"({'deterministic' if len(hashes) == 1 else 'NOT deterministic'}): {sorted(hashes)[0][:16]}...")
    if alone is not None:
        budget = (args.train + args.val) / GOAL_WINDOWS_PER_S
        print(f"SUMO alone: {alone['wall_s']:.1f} s wall on {alone['workers']} processes for {alone['simulations']} "
              f"simulations ({alone['summed_s']:.1f} s summed, {alone['min_s']:.1f}-{alone['max_s']:.1f} s each); "
              f"the goal allows {budget:.1f} s for the whole command")
    two = next((r for r in rows if r["workers"] == 2), None)
    if two is not None:
        verdict = "meets" if two["median_per_s"] >= GOAL_WINDOWS_PER_S else "misses"
        print(f"2 workers {verdict} the goal of {GOAL_WINDOWS_PER_S:.0f} windows/s (median)")
    write_json_atomic(args.out, {
        "benchmark": "sumo_generation", "goal_windows_per_s": GOAL_WINDOWS_PER_S, "train": args.train,
        "val": args.val, "seed": args.seed, "cpu_count": os.cpu_count(), "load_average_before": list(load),
        "python": sys.version.split()[0], "platform": platform.platform(), "results": rows, "sumo_only": alone,
        "deterministic": len(hashes) == 1})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
