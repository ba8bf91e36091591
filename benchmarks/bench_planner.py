"""Planner training throughput, and the batched model against the release's per-agent loops.

    python benchmarks/bench_planner.py            # paper + cpu presets, batch 8 and 32
    python benchmarks/bench_planner.py --quick    # fewer iterations

One training step = forward + per-scenario loss + backward + grad-norm clip (5) + AdamW step,
on random valid batches (``gradcurriculum.planner.testing.random_batch``), in training mode
(dropout on). Times are medians over the timed steps (minima are recorded too). The batched model and the loop
formulation (``planner.reference_loop.forward_loop``, same weights) are timed in alternation,
step by step, so a change in machine load hits both alike; the speed-up is the ratio of the
medians. The machine's load average is recorded because a shared 2-core machine is noisy.
Writes a table to stdout and JSON to benchmarks/results/planner.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch

from gradcurriculum.planner import batch_loss, build_model, parameter_counts
from gradcurriculum.planner.reference_loop import forward_loop
from gradcurriculum.planner.testing import random_batch

RESULTS = Path(__file__).resolve().parent / "results" / "planner.json"


def make_step(model, batch, forward, fused: bool = False, clip: float = 5.0):
    """One timed training step: forward, loss, backward, clip, AdamW (fused or torch's CPU default)."""
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.01, fused=fused or None)

    def step() -> float:
        start = time.perf_counter()
        loss = batch_loss(forward(batch), batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
        optimizer.step()
        return time.perf_counter() - start

    return step


def bench(preset: str, batch_size: int, iters: int, warmup: int, with_loop: bool) -> dict:
    torch.manual_seed(0)
    model = build_model(preset).train()
    batch = random_batch(batch_size, seed=batch_size)
    steps = {"batched": make_step(model, batch, model)}
    if with_loop:
        steps["loop"] = make_step(model, batch, lambda b: forward_loop(model, b))
    times: dict[str, list[float]] = {k: [] for k in steps}
    for i in range(warmup + iters):
        for name, step in steps.items():  # alternate, so load changes hit both formulations
            t = step()
            if i >= warmup:
                times[name].append(t)
    row = {"preset": preset, "batch_size": batch_size, "parameters": parameter_counts(model)["total"]}
    for name, ts in times.items():
        median = statistics.median(ts)
        row[f"{name}_s_per_step"] = median
        row[f"{name}_min_s_per_step"] = min(ts)  # the least disturbed step, on a shared machine
        row[f"{name}_scenarios_per_s"] = batch_size / median
        row[f"{name}_times_s"] = ts
    if with_loop:
        row["speedup_batched_over_loop"] = row["loop_s_per_step"] / row["batched_s_per_step"]
        row["speedup_of_min_times"] = row["loop_min_s_per_step"] / row["batched_min_s_per_step"]
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer iterations (a rough number in ~2 min)")
    parser.add_argument("--threads", nargs="+", type=int, default=[2], help="torch intra-op thread counts")
    parser.add_argument("--presets", nargs="+", default=["paper", "cpu"])
    parser.add_argument("--batch-sizes", nargs="+", type=int, default=[8, 32])
    parser.add_argument("--loop-presets", nargs="+", default=["paper"], help="presets also timed as loops")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()

    iters, warmup = (3, 1) if args.quick else (7, 2)
    load_before = os.getloadavg()
    rows = []
    print(f"{'threads':>7} {'preset':<7} {'batch':>5} {'params':>10} {'s/step':>8} {'scen/s':>8} "
          f"{'loop s/step':>12} {'speed-up':>9}")
    for threads in args.threads:
        torch.set_num_threads(threads)
        for preset in args.presets:
            for batch_size in args.batch_sizes:
                row = {"threads": threads, **bench(preset, batch_size, iters, warmup, preset in args.loop_presets)}
                rows.append(row)
                if "loop_s_per_step" in row:
                    loop = f"{row['loop_s_per_step']:12.3f} {row['speedup_batched_over_loop']:8.2f}x"
                else:
                    loop = f"{'-':>12} {'-':>9}"
                print(f"{threads:>7} {preset:<7} {batch_size:>5} {row['parameters']:>10,} "
                      f"{row['batched_s_per_step']:8.3f} {row['batched_scenarios_per_s']:8.1f} {loop}", flush=True)

    result = {
        "benchmark": "planner training step (forward + loss + backward + clip + AdamW)",
        "quick": args.quick, "iters": iters, "warmup": warmup,
        "torch": torch.__version__, "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
        "load_average_before": load_before, "load_average_after": os.getloadavg(),
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"load average before {load_before[0]:.2f}, after {result['load_average_after'][0]:.2f}; wrote {args.out}")


if __name__ == "__main__":
    main()
