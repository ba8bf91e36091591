"""TracIn variants' speed: dot on jvp vs cosine / self, which need every |g_i| (vmap or loop).

    python benchmarks/bench_tracin_variants.py              # tiny + cpu presets, 1 thread
    python benchmarks/bench_tracin_variants.py --quick      # 16 scenarios, a smoke run

For each planner preset: a store of random, contract-valid scenarios (planner/testing.py), then
``tracin_at_checkpoint`` end to end (g_val pass included where the variant needs it, store
reads included: what a user of ``score tracin`` pays per checkpoint) for each (variant, engine)
of ``--runs``. Reports scenarios/s and, for each norm variant, the max relative error of vmap
against loop. Prints a table, writes benchmarks/results/tracin_variants.json with the machine's
load average (the cores are shared, so each time is the best of ``--repeats``).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from gradcurriculum.io import write_json_atomic
from gradcurriculum.planner.model import build_model
from gradcurriculum.planner.testing import random_sample
from gradcurriculum.scenario.store import ScenarioStore, write_store
from gradcurriculum.valuation.tracin import tracin_at_checkpoint

RESULTS = Path(__file__).resolve().parent / "results" / "tracin_variants.json"
RUNS = "dot:jvp,cosine:vmap,self:vmap,cosine:loop"


def make_store(root: Path, n_train: int, n_val: int, seed: int = 0) -> ScenarioStore:
    rng = np.random.default_rng(seed)
    items = []
    for i in range(n_train + n_val):
        token = f"{i:016x}"
        items.append((random_sample(rng), {"scenario_id": f"bench_{i:06d}", "source": "bench", "map_name": "bench",
                                           "scenario_type": "random", "split": "train" if i < n_train else "val",
                                           "token": token, "group": token}))
    return ScenarioStore(write_store(root, items))


def bench_preset(preset: str, store: ScenarioStore, n: int, batch_size: int, repeats: int,
                 runs: list[tuple[str, str]]) -> dict:
    torch.manual_seed(0)
    model = build_model(preset).eval()
    rows, val = store.rows("train")[:n], store.rows("val")
    out = {"preset": preset, "parameters": sum(p.numel() for p in model.parameters()), "scenarios": n,
           "num_val": int(len(val)), "batch_size": batch_size}
    scores = {}
    tracin_at_checkpoint(model, store, rows[:2], val[:2], "vmap", batch_size=2, progress=False, variant="cosine")
    for variant, engine in runs:
        best = float("inf")
        for _ in range(repeats):
            t = time.perf_counter()
            s, _ = tracin_at_checkpoint(model, store, rows, val, engine, batch_size=batch_size, progress=False,
                                        variant=variant)
            best = min(best, time.perf_counter() - t)
        key = f"{variant}_{engine}"
        out[f"{key}_s"], out[f"{key}_scn_per_s"] = best, n / best
        scores[(variant, engine)] = s
    for (variant, engine), s in scores.items():
        ref = scores.get((variant, "loop"))
        if engine != "loop" and ref is not None:
            out[f"{variant}_{engine}_max_rel_err_vs_loop"] = float(np.abs(s - ref).max() / np.abs(ref).max())
            out[f"{variant}_{engine}_max_abs_err_vs_loop"] = float(np.abs(s - ref).max())
            out[f"{variant}_max_abs_score"] = float(np.abs(ref).max())
    if "dot_jvp_s" in out:
        for variant, engine in runs:
            out[f"{variant}_{engine}_time_over_dot_jvp"] = out[f"{variant}_{engine}_s"] / out["dot_jvp_s"]
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="16 scenarios per preset, one repeat")
    p.add_argument("--presets", default="tiny,cpu")
    p.add_argument("--runs", default=RUNS, help="variant:engine pairs, comma-separated")
    p.add_argument("--scenarios", default="tiny=256,cpu=64",
                   help="training scenarios scored, per preset (preset=N, comma-separated; a bare N for all)")
    p.add_argument("--val", type=int, default=32, help="validation scenarios (g_val)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--repeats", type=int, default=1, help="each time is the best of this many runs")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args()
    if args.quick:
        args.scenarios, args.val, args.repeats = "16", 8, 1
    torch.set_num_threads(args.threads)
    presets = args.presets.split(",")
    counts = dict(kv.split("=") for kv in args.scenarios.split(",")) if "=" in args.scenarios else \
        dict.fromkeys(presets, args.scenarios)
    missing = [q for q in presets if q not in counts]
    if missing:
        p.error(f"--scenarios {args.scenarios!r} gives no count for preset(s) {missing}")
    counts = {k: int(v) for k, v in counts.items()}
    runs = [tuple(r.split(":")) for r in args.runs.split(",")]
    result = {"machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                          "torch_threads": args.threads, "torch": torch.__version__,
                          "load_average_before": os.getloadavg()},
              "command": " ".join(["python benchmarks/bench_tracin_variants.py", *sys.argv[1:]]),
              "presets": [], "quick": args.quick}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        store = make_store(Path(tmp) / "store", max(counts[q] for q in presets), args.val)
        for preset in presets:
            result["presets"].append(bench_preset(preset, store, counts[preset], args.batch_size, args.repeats, runs))
    result["machine"]["load_average_after"] = os.getloadavg()
    result["wall_s"] = round(time.perf_counter() - t0, 1)

    keys = [f"{v}_{e}" for v, e in runs]
    header = ["preset", "parameters", "scenarios", *(f"{k} scn/s (x dot)" for k in keys), "vmap vs loop rel err"]
    print(" | ".join(header))
    for r in result["presets"]:
        cells = [f"{r[k + '_scn_per_s']:.1f} ({r.get(k + '_time_over_dot_jvp', float('nan')):.2f})" for k in keys]
        errs = ", ".join(f"{k}: {v:.1e}" for k, v in r.items() if k.endswith("_max_rel_err_vs_loop"))
        print(f"{r['preset']} | {r['parameters']} | {r['scenarios']} | " + " | ".join(cells) + f" | {errs or '-'}")
    print(f"train scenarios {counts}, {args.val} val, batch {args.batch_size}, {args.threads} thread(s), "
          f"{result['wall_s']} s; load average {result['machine']['load_average_before']}")
    write_json_atomic(args.out, result)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
