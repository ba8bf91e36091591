"""Recipe sweep: train configurations x seeds with the demo's recipe plus overrides; final validation metrics.

    python benchmarks/recipe_sweep.py --data demo/data --out /tmp/sweep \\
        --config anchor=planner_overrides.plan_anchor=acceleration \\
        --config anchor_b8=planner_overrides.plan_anchor=acceleration,batch_size=8,warmup_steps=50 \\
        --seeds 3407 42 2024

Each run is ``gradcurriculum train`` with ``GRID_PRESETS['demo']['train']`` and the configuration's
comma-separated ``key=value`` overrides, 1 torch thread, ``--parallel`` runs at a time (the demo grid's
placement on 2 cores). Runs are resumed or reused (``DONE``), so a sweep can be extended. Prints one line
per run (final planADE, predADE top, the planADE curve per epoch) and a summary per configuration: mean,
population std and coefficient of variation over the seeds. The causes tables of the planner-learning
issue's closing notes were measured with it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np


def train(data: str, out: Path, name: str, overrides: list[str], seed: int) -> tuple[str, int, list[dict], float]:
    from gradcurriculum.experiments.grid import GRID_PRESETS

    run = out / name / f"seed={seed}"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    started = time.time()
    subprocess.run(["gradcurriculum", "train", f"data={data}", f"out={run}", f"seed={seed}",
                    *GRID_PRESETS["demo"]["train"], *overrides, "progress_bar=false", "accelerator=cpu"],
                   env=env, check=True, capture_output=True)
    rows = [json.loads(line) for line in open(run / "metrics.jsonl")]
    return name, seed, rows, time.time() - started


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="scenario store with train and val splits")
    p.add_argument("--out", required=True, type=Path, help="directory of the runs (NAME/seed=S)")
    p.add_argument("--config", action="append", default=[], metavar="NAME=K=V,K=V",
                   help="a configuration: its name, then comma-separated overrides "
                        "(repeatable; NAME= alone: the recipe)")
    p.add_argument("--seeds", nargs="+", type=int, default=[3407, 42, 2024])
    p.add_argument("--parallel", type=int, default=2, help="runs at a time")
    args = p.parse_args()
    configs = {}
    for c in args.config or ["recipe="]:
        name, _, rest = c.partition("=")
        configs[name] = [o for o in rest.split(",") if o]
    jobs = [(name, seed) for name in configs for seed in args.seeds]
    finals: dict[str, list[tuple[float, float]]] = {}
    with ThreadPoolExecutor(args.parallel) as pool:
        runs = pool.map(lambda job: train(args.data, args.out, job[0], configs[job[0]], job[1]), jobs)
        for name, seed, rows, wall in runs:
            last = rows[-1]
            finals.setdefault(name, []).append((last["val_plan_ade"], last["val_pred_ade_top"]))
            curve = [round(r["val_plan_ade"], 2) for r in rows]
            print(f"{name:24s} seed={seed:5d} planADE {last['val_plan_ade']:.3f} predADE top "
                  f"{last['val_pred_ade_top']:.3f} curve {curve} {wall:.0f} s", flush=True)
    for name, values in finals.items():
        a = np.array(values)  # (seeds, 2)
        cv = 100 * a[:, 0].std() / a[:, 0].mean()
        print(f"SUMMARY {name:24s} planADE {a[:, 0].mean():.3f} ± {a[:, 0].std():.3f} (CV {cv:.1f} %) "
              f"predADE top {a[:, 1].mean():.3f} ± {a[:, 1].std():.3f}")


if __name__ == "__main__":
    main()
