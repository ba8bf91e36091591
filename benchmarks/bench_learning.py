"""Learning curves: validation planADE and predADE against scenario-passes and wall time, per preset.

    python benchmarks/bench_learning.py --data demo/data                     # tiny (demo recipe) and cpu
    python benchmarks/bench_learning.py --data D --presets paper --epochs paper=1 --limit paper=10
    python benchmarks/bench_learning.py --data D --from-run cpu=G/uniform/seed=3407   # draw a finished run

Each preset trains with ``gradcurriculum.training.train`` and its grid preset's recipe
(``experiments.grid.GRID_PRESETS``: ``tiny`` -> the ``demo`` recipe, ``cpu`` -> ``cpu``, ``paper``
-> ``paper`` at fp32, since fp16 needs a GPU), so the curve is the product's own training,
one point per epoch. The baselines of the same validation split (constant velocity, constant
acceleration, ridge fitted on the training split; per-neighbour constant velocity and
constant acceleration for prediction) are drawn as dashed lines. Runs resume or are reused if their directory is DONE.
Prints a table and writes benchmarks/results/learning.json and learning.png.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

from gradcurriculum.palette import BASELINE_STYLES

RESULTS = Path(__file__).resolve().parent / "results"
GRID_OF = {"tiny": "demo", "cpu": "cpu", "paper": "paper"}
# The baselines whose neighbour predictions differ (planner.baselines.prediction_function).
PREDICTION_BASELINES = {"constant_velocity": "per-neighbour constant velocity",
                        "constant_acceleration": "per-neighbour constant acceleration"}


def parse_pairs(values: list[str]) -> dict[str, str]:
    """["paper=1", "cpu=2"] -> {"paper": "1", "cpu": "2"}."""
    out = {}
    for v in values:
        key, sep, value = v.partition("=")
        if not sep:
            raise SystemExit(f"expected PRESET=VALUE, got {v!r}")
        out[key] = value
    return out


def train_overrides(preset: str, epochs: str | None, limit: str | None) -> list[str]:
    from gradcurriculum.experiments.grid import GRID_PRESETS

    overrides = list(GRID_PRESETS[GRID_OF[preset]]["train"])
    if preset == "paper":
        overrides.append("precision=32-true")
    if epochs:
        overrides.append(f"epochs={epochs}")
    if limit:
        overrides.append(f"limit_train_batches={limit}")
    return overrides


def curve_of(run_dir: Path, num_train: int, batches_limit: int | None, batch_size: int) -> list[dict]:
    """One row per epoch: scenario-passes so far, training wall time so far, validation metrics."""
    from gradcurriculum.training.recipe import _read_metrics

    rows, passes, wall = [], 0, 0.0
    per_epoch = num_train if batches_limit is None else min(num_train, batches_limit * batch_size)
    for r in _read_metrics(run_dir / "metrics.jsonl"):
        passes += per_epoch
        wall += r.get("wall_s", 0.0)
        rows.append({"epoch": r["epoch"], "scenario_passes": passes, "wall_s": round(wall, 1),
                     "plan_ade": r.get("val_plan_ade"), "pred_ade_top": r.get("val_pred_ade_top"),
                     "pred_ade_release": r.get("val_pred_ade_release"), "val_loss": r.get("val_loss")})
    return rows


def figure(curves: dict[str, list[dict]], stores: dict[str, str], baselines: dict[str, dict], path: Path) -> None:
    """One row of (planADE, predADE) panels per store; that store's baselines as dashed lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    roots = list(dict.fromkeys(stores.values()))
    fig, axes = plt.subplots(len(roots), 2, figsize=(10, 3.8 * len(roots)), squeeze=False)
    for row, root in zip(axes, roots, strict=True):
        panels = ((row[0], "plan_ade", "planADE [m]"), (row[1], "pred_ade_top", "predADE, top mode [m]"))
        for ax, metric, label in panels:
            for preset, rows in curves.items():
                if stores[preset] == root:
                    ax.plot([r["scenario_passes"] for r in rows], [r[metric] for r in rows], marker="o", label=preset)
            for i, (name, m) in enumerate(baselines[root].items()):  # every baseline, the report's styles
                if metric == "plan_ade" or name in PREDICTION_BASELINES:
                    shown = name.replace("_", " ") if metric == "plan_ade" else PREDICTION_BASELINES[name]
                    colour, dashes = BASELINE_STYLES[i % len(BASELINE_STYLES)]
                    ax.axhline(m[metric], color=colour, ls=dashes, lw=1, label=f"baseline: {shown}")
            ax.set_xscale("log")
            ax.set_xlabel("training scenario-passes")
            ax.set_ylabel(f"validation {label}")
            ax.set_title(root, fontsize=8)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", help="scenario store (train + val) for the presets trained here")
    p.add_argument("--presets", default="tiny,cpu", help="comma-separated planner presets: tiny, cpu, paper")
    p.add_argument("--epochs", nargs="*", default=[], help="PRESET=N overrides of the epochs")
    p.add_argument("--limit", nargs="*", default=[], help="PRESET=N training batches per epoch (short runs)")
    p.add_argument("--from-run", nargs="*", default=[], help="PRESET=RUN_DIR: draw a finished run instead")
    p.add_argument("--runs", default=str(RESULTS / "learning_runs"), help="where the benchmark's runs go")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    args = p.parse_args()

    import torch

    from gradcurriculum.config import load_config
    from gradcurriculum.scenario.store import ScenarioStore
    from gradcurriculum.training import train
    from gradcurriculum.training.evaluate import evaluate_baselines

    torch.set_num_threads(args.threads)
    epochs, limits, given = parse_pairs(args.epochs), parse_pairs(args.limit), parse_pairs(args.from_run)
    curves, configs, stores = {}, {}, {}
    for preset in [s for s in args.presets.split(",") if s] + [k for k in given if k not in args.presets]:
        if preset in given:
            run_dir = Path(given[preset])
            from gradcurriculum.config import config_from_yaml

            cfg = config_from_yaml((run_dir / "config.yaml").read_text(), str(run_dir / "config.yaml"))
        else:
            if not args.data:
                raise SystemExit("--data is required for presets trained here")
            run_dir = Path(args.runs) / preset
            cfg = load_config("paper", [*train_overrides(preset, epochs.get(preset), limits.get(preset)),
                                        f"data={args.data}", f"out={run_dir}", "progress_bar=false"])
            t0 = time.time()
            train(cfg)
            print(f"{preset}: trained in {time.time() - t0:.0f} s -> {run_dir}", flush=True)
        limit = int(cfg.limit_train_batches) if cfg.limit_train_batches > 1 else None
        num_train = len(ScenarioStore(cfg.data).rows(cfg.train_split))
        curves[preset] = curve_of(run_dir, num_train, limit, cfg.batch_size)
        stores[preset] = str(cfg.data)
        configs[preset] = {"run_dir": str(run_dir), "data": str(cfg.data), "num_train": num_train,
                           "preset": cfg.preset, "epochs": cfg.epochs,
                           "batch_size": cfg.batch_size, "lr": cfg.lr, "lr_schedule": cfg.lr_schedule}

    baselines = {root: evaluate_baselines(ScenarioStore(root))[0] for root in dict.fromkeys(stores.values())}
    print(f"{'preset':<8} {'epoch':>5} {'passes':>8} {'wall [s]':>9} {'planADE':>8} {'predADE top':>11}")
    for preset, rows in curves.items():
        for r in rows:
            print(f"{preset:<8} {r['epoch']:>5} {r['scenario_passes']:>8} {r['wall_s']:>9.0f} "
                  f"{r['plan_ade']:>8.3f} {r['pred_ade_top']:>11.3f}")
    for root, table in baselines.items():
        for name, m in table.items():
            print(f"{root}: baseline {name:<22} planADE {m['plan_ade']:.3f}  predADE top {m['pred_ade_top']:.3f}")

    RESULTS.mkdir(parents=True, exist_ok=True)
    figure(curves, stores, baselines, RESULTS / "learning.png")
    keep = ("plan_ade", "plan_fde", "pred_ade_top", "pred_ade_release")
    out = {"curves": curves, "configs": configs,
           "baselines": {root: {k: {m: v[m] for m in keep} for k, v in t.items()} for root, t in baselines.items()},
           "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "threads": args.threads,
                       "load_avg": os.getloadavg()}}
    from gradcurriculum.io import write_json_atomic

    write_json_atomic(RESULTS / "learning.json", out)
    print(f"wrote {RESULTS / 'learning.json'} and {RESULTS / 'learning.png'}")


if __name__ == "__main__":
    main()
