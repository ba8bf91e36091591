"""GPU check: the CUDA paths against the CPU, with their speeds, in well under 5 minutes of GPU time.

    python benchmarks/gpu_check.py                   # on a machine with CUDA
    python benchmarks/gpu_check.py --device cpu      # dry run here: CPU against CPU (checks the script)

1. The ``paper`` planner's training step (forward, per-scenario loss, backward, AdamW) on one random
   batch: the loss and the gradient norm on CUDA (fp32, then bf16 and fp16 autocast) against the
   CPU's fp32, and steps/s on each.
2. ``score tracin --limit 256`` with every engine (jvp, vmap, loop) on a small SUMO store (320 + 64
   windows from ``sim.sumo.source.synthesize_store`` on the shipped networks, seed 0, ``--workers``
   processes, up to 8: 20 simulations, 83 s with 2 on a shared 2-core machine) and a ``tiny`` checkpoint
   trained for one epoch on the CPU: Spearman of the CUDA scores (fp32, bf16) against the CPU's, and
   scenarios/s on each.
3. A short non-reactive closed loop of the checkpoint (4 val windows, 4 s): the per-scenario metrics on
   CUDA against the CPU's. A constant-velocity pass first re-simulates the windows' SUMO logs into a
   cache, so both timed runs read the same logs and time the loop alone.

Prints one table and writes benchmarks/results/gpu_check.json. Exit 1 when a comparison fails.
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
from scipy.stats import spearmanr

from gradcurriculum.devices import autocast, resolve_device

RESULTS = Path(__file__).resolve().parent / "results" / "gpu_check.json"
ENGINES = ("jvp", "vmap", "loop")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def train_step(device: torch.device, precision: str, batch_size: int, iters: int) -> dict:
    """Loss and gradient norm of the paper planner's first step, and the median seconds per step."""
    from gradcurriculum.planner import build_model
    from gradcurriculum.planner.losses import per_scenario_loss
    from gradcurriculum.planner.testing import random_batch

    torch.manual_seed(0)
    model = build_model("paper", dropout=0.0).to(device).train()
    batch = random_batch(batch_size, seed=0).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    first, times = None, []
    for i in range(iters + 1):
        _sync(device)
        t0 = time.perf_counter()
        with autocast(device, precision):
            loss = per_scenario_loss(model(batch), batch).total.float().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        grad = torch.sqrt(sum(p.grad.double().square().sum() for p in model.parameters() if p.grad is not None))
        if first is None:
            first = {"loss": float(loss.detach()), "grad_norm": float(grad)}
        opt.step()
        _sync(device)
        if i:  # the first step includes kernel selection
            times.append(time.perf_counter() - t0)
    return {**first, "s_per_step": float(np.median(times)), "scenarios_per_s": batch_size / float(np.median(times))}


def make_store(root: Path, workers: int) -> Path:
    """The SUMO store the checks read: 320 + 64 windows, seed 0, the shipped networks."""
    from gradcurriculum.sim.sumo.source import synthesize_store

    return Path(synthesize_store(root / "store", 320, 64, seed=0, workers=workers, progress=False))


def make_checkpoint(root: Path, workers: int) -> tuple[Path, Path]:
    from gradcurriculum.config import load_config
    from gradcurriculum.training import train

    data = make_store(root, workers)
    cfg = load_config("paper", [f"data={data}", f"out={root / 'run'}", "preset=tiny", "epochs=1", "batch_size=16",
                                "accumulate=1", "lr=1e-3", "accelerator=cpu", "progress_bar=false"])
    return Path(data), train(cfg).run_dir / "best.ckpt"


def tracin(data: Path, ckpt: Path, engine: str, device: torch.device, precision: str, limit: int) -> dict:
    from gradcurriculum.valuation.tracin import score_tracin

    _sync(device)
    t0 = time.perf_counter()
    table = score_tracin(data, [ckpt], engine=engine, limit=limit, device=device, precision=precision,
                         progress=False, constant="uniform")
    _sync(device)
    wall = time.perf_counter() - t0
    return {"scores": table.frame["score"].to_numpy(), "scenarios_per_s": limit / wall}


def closed_loop(data: Path, ckpt: Path | None, device: torch.device, log_cache: Path,
                planner: str | None = None) -> np.ndarray:
    from gradcurriculum.closedloop import evaluate_closed_loop

    res = evaluate_closed_loop(ckpt, data, limit=4, horizon_s=4.0, progress=False, device=device, planner=planner,
                               log_cache=log_cache)
    return res.rows.select_dtypes("number").to_numpy(dtype=np.float64)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda", help="The device checked against the CPU (cpu: a dry run).")
    p.add_argument("--limit", type=int, default=256, help="Training scenarios TracIn scores.")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--iters", type=int, default=5)
    p.add_argument("--workers", type=int, default=min(8, os.cpu_count() or 1),
                   help="Processes that simulate the SUMO store (default: up to 8).")
    args = p.parse_args()
    device, cpu = resolve_device(args.device), torch.device("cpu")
    rows, ok = [], True

    ref = train_step(cpu, "fp32", args.batch_size, max(2, args.iters // 2))
    rows.append({"check": "paper train step", "mode": "cpu fp32", "speed": f"{ref['scenarios_per_s']:.1f} scen/s",
                 "agreement": "reference"})
    for precision in ("fp32", "bf16", "fp16"):
        if device.type == "cpu" and precision == "fp16":
            continue  # fp16 autocast is a GPU path
        r = train_step(device, precision, args.batch_size, args.iters)
        rel = abs(r["loss"] - ref["loss"]) / abs(ref["loss"])
        rel_g = abs(r["grad_norm"] - ref["grad_norm"]) / ref["grad_norm"]
        tol = 1e-3 if precision == "fp32" else 5e-2
        ok &= rel <= tol and rel_g <= 10 * tol
        rows.append({"check": "paper train step", "mode": f"{device} {precision}",
                     "speed": f"{r['scenarios_per_s']:.1f} scen/s",
                     "agreement": f"loss rel {rel:.1e}, |grad| rel {rel_g:.1e} (tol {tol:g})"})

    with tempfile.TemporaryDirectory() as tmp:
        data, ckpt = make_checkpoint(Path(tmp), args.workers)
        for engine in ENGINES:
            base = tracin(data, ckpt, engine, cpu, "fp32", args.limit)
            rows.append({"check": f"tracin {engine}", "mode": "cpu fp32",
                         "speed": f"{base['scenarios_per_s']:.1f} scen/s", "agreement": "reference"})
            for precision in ("fp32", "bf16"):
                try:
                    r = tracin(data, ckpt, engine, device, precision, args.limit)
                except ValueError as e:  # an engine that refuses a precision says so
                    rows.append({"check": f"tracin {engine}", "mode": f"{device} {precision}", "speed": "-",
                                 "agreement": f"refused: {e}"})
                    continue
                rho = float(spearmanr(base["scores"], r["scores"]).statistic)
                need = 0.999 if precision == "fp32" else 0.99
                ok &= rho >= need
                rows.append({"check": f"tracin {engine}", "mode": f"{device} {precision}",
                             "speed": f"{r['scenarios_per_s']:.1f} scen/s",
                             "agreement": f"Spearman {rho:.4f} (need >= {need})"})
        logs = Path(tmp) / "logs"
        closed_loop(data, None, cpu, logs, planner="constant-velocity")  # re-simulates the SUMO logs once
        t0 = time.perf_counter()
        a = closed_loop(data, ckpt, cpu, logs)
        t_cpu = time.perf_counter() - t0
        t0 = time.perf_counter()
        b = closed_loop(data, ckpt, device, logs)
        t_dev = time.perf_counter() - t0
        with np.errstate(invalid="ignore"):  # NaN metrics (a scenario without a lead) are NaN on both sides
            diff = float(np.nanmax(np.abs(a - b))) if a.size else 0.0
        same_nans = a.shape == b.shape and bool((np.isnan(a) == np.isnan(b)).all())
        ok &= same_nans and diff <= 1e-2
        rows.append({"check": "closed loop (4 scenarios, 4 s)", "mode": f"cpu {t_cpu:.1f} s, {device} {t_dev:.1f} s",
                     "speed": "-", "agreement": f"max |metric diff| {diff:.1e}"})

    width = {k: max(len(k), *(len(str(r[k])) for r in rows)) for k in rows[0]}
    print(" | ".join(k.ljust(width[k]) for k in width))
    for r in rows:
        print(" | ".join(str(r[k]).ljust(width[k]) for k in width))
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu"
    print(f"device: {name}; torch {torch.__version__}; {'PASS' if ok else 'FAIL'}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"device": name, "torch": torch.__version__, "ok": ok, "rows": rows}, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
