"""Valuation speed: TracIn engines (loop, jvp, vmap) vs a plain forward+backward; metadata throughput.

    python benchmarks/bench_valuation.py            # cpu + paper presets
    python benchmarks/bench_valuation.py --quick    # fewer scenarios, for a smoke run

For each planner preset: a store of random, contract-valid scenarios (planner/testing.py),
g_val over the validation split, then the scores of the same training scenarios by each
engine, and the time of a plain forward+backward (batch-mean loss) over the same batches.
Everything runs in eval mode under ``forward_ad_safe()`` (oneDNN off), as scoring does. The
engines' scores are compared with the loop's (max relative error). Goals: jvp >= 5x the loop
(aim 8x); jvp <= 1.5x the forward+backward; metadata >= 10,000 scenarios/s. The column
``speedup_ceiling_loop_over_forward`` is the loop's time over one batched forward pass: no exact
engine can beat the loop by more, since each runs at least that forward pass. Metadata throughput is
``interaction_features`` on a store of SUMO windows (``sim.sumo.source.synthesize_store``, 4096
training windows, 512 with ``--quick``, seed 0, the shipped networks, 2 workers; simulating it is not
timed). Prints a table,
writes benchmarks/results/valuation.json (with the machine's load average: the 2 cores are
shared, so timings are noisy; each number is the best of ``--repeats``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from gradcurriculum.planner.losses import per_scenario_loss
from gradcurriculum.planner.model import build_model, forward_ad_safe
from gradcurriculum.planner.testing import random_sample
from gradcurriculum.scenario.batch import ScenarioBatch
from gradcurriculum.scenario.store import ScenarioStore, write_store
from gradcurriculum.sim.sumo.source import synthesize_store
from gradcurriculum.valuation.engines import get_engine, mean_gradient
from gradcurriculum.valuation.metadata import interaction_features
from gradcurriculum.valuation.tracin import batches, planner_objective

PAPER_SCENARIOS = 5148
RESULTS = Path(__file__).resolve().parent / "results" / "valuation.json"


def make_store(root: Path, n_train: int, n_val: int, seed: int = 0) -> ScenarioStore:
    rng = np.random.default_rng(seed)
    items = []
    for i in range(n_train + n_val):
        split = "train" if i < n_train else "val"
        token = f"{i:016x}"
        items.append((random_sample(rng), {"scenario_id": f"bench_{i:06d}", "source": "bench", "map_name": "bench",
                                           "scenario_type": "random", "split": split, "token": token, "group": token}))
    return ScenarioStore(write_store(root, items))


def best_of(fn, repeats: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def bench_preset(preset: str, store: ScenarioStore, n: int, batch_size: int, repeats: int, engines) -> dict:
    torch.manual_seed(0)
    model = build_model(preset).eval()
    rows = store.rows("train")[:n]
    bs = [b for b in batches(store, rows, batch_size, progress=False)]  # pre-gathered: time the maths only
    out = {"preset": preset, "parameters": sum(p.numel() for p in model.parameters()), "scenarios": n,
           "batch_size": batch_size}
    with forward_ad_safe():
        obj = planner_objective(model)
        g_val, _ = mean_gradient(obj, batches(store, store.rows("val"), batch_size, progress=False))
        warm = {k: v[:2] for k, v in bs[0].items()}
        for e in engines:  # warm-up every code path once
            get_engine(e)(obj, g_val, warm)

        def fwd_bwd():
            leaves = {k: v.clone().requires_grad_() for k, v in obj.params.items()}
            for b in bs:
                torch.autograd.grad(obj.losses(leaves, b).mean(), list(leaves.values()))

        def fwd():
            with torch.no_grad():
                for b in bs:
                    per_scenario_loss(model(ScenarioBatch(**b)), ScenarioBatch(**b))

        out["forward_s"], _ = best_of(fwd, repeats)
        out["forward_backward_s"], _ = best_of(fwd_bwd, repeats)
        scores = {}
        for e in engines:
            fn = get_engine(e)
            t, s = best_of(lambda fn=fn: np.concatenate([fn(obj, g_val, b).numpy() for b in bs]), repeats)
            out[f"{e}_s"] = t
            out[f"{e}_scn_per_s"] = n / t
            scores[e] = s
    ref = scores.get("loop")
    for e, s in scores.items():
        if ref is not None and e != "loop":
            out[f"{e}_max_rel_err_vs_loop"] = float(np.abs(s - ref).max() / np.abs(ref).max())
    if "loop" in scores:
        for e in engines:
            if e != "loop":
                out[f"{e}_speedup_vs_loop"] = out["loop_s"] / out[f"{e}_s"]
    out["jvp_over_forward_backward"] = out["jvp_s"] / out["forward_backward_s"]
    # Every exact engine runs at least the batched forward pass, so loop / forward caps the
    # speed-up over the loop that any of them can reach on this machine.
    if "loop_s" in out:
        out["speedup_ceiling_loop_over_forward"] = out["loop_s"] / out["forward_s"]
    out["jvp_minutes_for_5148"] = PAPER_SCENARIOS / out["jvp_scn_per_s"] / 60
    return out


def bench_metadata(root: Path, n: int, repeats: int) -> dict:
    """``interaction_features`` end to end on a store of ``n`` SUMO windows (the shipped networks, seed 0)."""
    store = ScenarioStore(synthesize_store(root, train=n, val=0, seed=0, workers=2, progress=False))
    out = {"scenarios": n, "source": "sumo",
           "mean_valid_agents": float(np.asarray(store.arrays["neighbors_valid"]).sum(1).mean())}
    interaction_features(store, progress=False)  # page cache and allocator warm-up
    for threads in (1, 2):
        t, _ = best_of(lambda w=threads: interaction_features(store, threads=w, progress=False), repeats)
        out[f"threads_{threads}_scn_per_s"] = n / t
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="8 scenarios per preset, one repeat")
    p.add_argument("--presets", default="cpu,paper")
    p.add_argument("--engines", default="loop,jvp,vmap")
    p.add_argument("--scenarios", type=int, default=32, help="training scenarios scored per preset")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--repeats", type=int, default=3, help="each time is the best of this many runs")
    p.add_argument("--threads", type=int, default=torch.get_num_threads())
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args()
    if args.quick:
        args.scenarios, args.repeats = 8, 1
    torch.set_num_threads(args.threads)
    engines = args.engines.split(",")
    result = {"machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                          "torch_threads": args.threads, "torch": torch.__version__,
                          "load_average_before": os.getloadavg()}, "presets": [], "quick": args.quick}
    with tempfile.TemporaryDirectory() as tmp:
        store = make_store(Path(tmp) / "store", args.scenarios, 8)
        for preset in args.presets.split(","):
            r = bench_preset(preset, store, args.scenarios, args.batch_size, args.repeats, engines)
            result["presets"].append(r)
            print(json.dumps(r), flush=True)
        result["metadata"] = bench_metadata(Path(tmp) / "meta", 512 if args.quick else 4096, args.repeats + 1)
    result["machine"]["load_average_after"] = os.getloadavg()

    cols = ["preset", "parameters", *[f"{e}_scn_per_s" for e in engines], "jvp_speedup_vs_loop",
            "vmap_speedup_vs_loop", "speedup_ceiling_loop_over_forward", "jvp_over_forward_backward",
            "jvp_max_rel_err_vs_loop", "jvp_minutes_for_5148"]
    print("\n" + " | ".join(cols))
    for r in result["presets"]:
        print(" | ".join(f"{r.get(c):.3g}" if isinstance(r.get(c), float) else str(r.get(c)) for c in cols))
    m = result["metadata"]
    print(f"\nmetadata: {m['threads_1_scn_per_s']:.0f} scenarios/s on 1 thread, {m['threads_2_scn_per_s']:.0f} on 2 "
          f"({m['scenarios']} SUMO windows, {m['mean_valid_agents']:.1f} valid agents each; goal >= 10,000/s); "
          f"load average {result['machine']['load_average_before']}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
