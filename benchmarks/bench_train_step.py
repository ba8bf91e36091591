"""Training-step throughput per preset: the paper's step against the CPU learning recipe's step.

    python benchmarks/bench_train_step.py                 # tiny, cpu, paper; batch 16; 1 torch thread
    python benchmarks/bench_train_step.py --presets tiny --threads 2 --iters 20
    python benchmarks/bench_train_step.py --presets tiny --compile   # + the recipe's step through torch.compile

before = what every preset trained with until the recipe: dropout 0.1, AdamW's for-loop kernel
(torch's CPU default), no anchors. after = the ``demo`` / ``cpu`` grid recipe's network and step
(``LEARNING_RECIPE``'s planner options: dropout 0, on a CPU the dropout masks' random draws are
about a fifth of a tiny-preset step; the plan and prediction anchors, the route anchor's 80-step
steering loop among them), AdamW's fused kernel.
Both take forward + per-scenario loss + backward + clip + AdamW on the same real-shaped random
batch, and are timed step by step in alternation, so a change in machine load hits both alike.
Medians are reported; the ratio of the medians is the speed-up. Prints a table and writes
benchmarks/results/train_step.json.

``--compile`` adds a third variant, *compiled*: the *after* network through ``torch.compile`` (inductor,
a C++ compiler needed), its first step's seconds (the compilation) reported beside its steady-state
rate. On the 2-core AMD EPYC of 2026-12-22 the tiny step compiled for minutes and then ran no faster
than eager, which is why no preset compiles (the closing note of the planner-learning issue).

The process first fixes glibc's malloc thresholds, as every ``gradcurriculum`` process and worker
does (``runtime.tune_malloc``); ``--no-tune-malloc`` measures glibc's defaults instead (it cannot be
undone inside a process, so compare two runs).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
from pathlib import Path

import torch

from bench_planner import make_step  # benchmarks/ is the script's directory
from gradcurriculum.planner import build_model
from gradcurriculum.planner.testing import random_batch

RESULTS = Path(__file__).resolve().parent / "results" / "train_step.json"
def recipe_planner_options() -> dict:
    """The planner options the demo / cpu grid presets train with (typed, as ``gradcurriculum train`` parses them)."""
    from gradcurriculum.config import load_config
    from gradcurriculum.experiments.grid import GRID_PRESETS

    options = dict(load_config("paper", [*GRID_PRESETS["demo"]["train"], "data=d", "out=o"]).planner_overrides)
    if options.get("prediction_anchor") == "auto":  # chosen per store; both choices cost the same
        options["prediction_anchor"] = "constant_acceleration"
    return options


VARIANTS = {"before": {"planner": {"dropout": 0.1}, "fused": False},
            "after": {"planner": recipe_planner_options(), "fused": True}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", default="tiny,cpu,paper")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--compile", action="store_true",
                   help="also time the recipe's step through torch.compile (minutes of compilation per preset)")
    p.add_argument("--no-tune-malloc", dest="tune_malloc", action="store_false",
                   help="keep glibc's default malloc thresholds (the package's processes fix them)")
    args = p.parse_args()
    if args.tune_malloc:
        from gradcurriculum.runtime import tune_malloc

        tune_malloc()
    torch.set_num_threads(args.threads)
    batch = random_batch(args.batch_size, seed=0)
    rows = []
    for preset in args.presets.split(","):
        iters = max(3, args.iters // 3) if preset == "paper" else args.iters
        steps = {}
        for k, v in VARIANTS.items():
            torch.manual_seed(0)
            model = build_model(preset, **v["planner"]).train()
            steps[k] = make_step(model, batch, model, fused=v["fused"], clip=1.0)
        compile_s = None
        if args.compile:
            torch.manual_seed(0)
            model = build_model(preset, **VARIANTS["after"]["planner"]).train()
            steps["compiled"] = make_step(model, batch, torch.compile(model), fused=True, clip=1.0)
            compile_s = steps["compiled"]()  # the first call compiles
        times = {k: [] for k in steps}
        for i in range(args.warmup + iters):
            for k, step in steps.items():
                t = step()
                if i >= args.warmup:
                    times[k].append(t)
        med = {k: statistics.median(v) for k, v in times.items()}
        row = {"preset": preset, "batch_size": args.batch_size, "iters": iters,
               **{f"{k}_scenarios_per_s": args.batch_size / med[k] for k in med},
               "speedup": med["before"] / med["after"]}
        line = (f"{preset:<6} before {row['before_scenarios_per_s']:6.1f} scen/s   after "
                f"{row['after_scenarios_per_s']:6.1f} scen/s   x{row['speedup']:.2f}")
        if compile_s is not None:
            row |= {"compile_s": compile_s, "compiled_over_after": med["after"] / med["compiled"]}
            line += (f"   compiled {row['compiled_scenarios_per_s']:6.1f} scen/s (x{row['compiled_over_after']:.2f} "
                     f"over after; compiling took {compile_s:.0f} s)")
        rows.append(row)
        print(line, flush=True)
    from gradcurriculum.io import write_json_atomic

    write_json_atomic(RESULTS, {"rows": rows, "variants": VARIANTS, "threads": args.threads,
                                "tune_malloc": args.tune_malloc,
                                "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                                            "processor": platform.processor(), "load_avg": os.getloadavg()}})
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
