"""Known-answer detection: can each score find training scenarios whose ego futures were swapped?

    python benchmarks/known_answer_detection.py                      # demo store, 10 % swap-future, 1 thread
    python benchmarks/known_answer_detection.py --work /tmp/ka       # keep (and reuse) store, run and scores
    python benchmarks/known_answer_detection.py --quick              # fewer scores, no hypothesis measurements

1. The demo's store: SUMO city traffic cut as ``gradcurriculum demo`` cuts it
   (``sim.sumo.source.synthesize_store(train=800, val=200, seed=0,
   windows_per_sim=DEMO_SUMO_WINDOWS_PER_SIM)``), and a copy whose training ego futures are swapped
   among 10 % of the training scenarios (``gradcurriculum.scenario.corrupt``, kind ``swap-future``).
2. One uniform run with the demo grid preset's training recipe (``GRID_PRESETS['demo']``).
3. Scores under the *final* checkpoint with eta = 1 (the paper's reading): training loss,
   metadata, and TracIn ``dot`` / ``cosine`` / ``self`` on the ``total`` / ``planning`` /
   ``prediction`` / ``ego-prediction`` loss (``valuation.tracin.score_tracin``), then ``valuation.detect``
   (ROC AUC, precision at k, both directions; the random row is the analytic 0.5 and k/n).
4. The measurements behind the chance-level gradient scores (issue 16, item 2), clean vs
   corrupted scenarios (``hypotheses``):
   (a) common direction: cosine of g_i with the mean training gradient, and the AUC of the
       *centred* TracIn (g_i - g_mean) . (g_val - g_mean);
   (b) SmoothL1: share of plan residuals (x, y, yaw per step) at or beyond beta = 1, where
       the loss gradient is a constant +-1 whatever the error;
   (c) clamps: share of control steps whose raw acceleration / curvature lie beyond the
       clip limits, and of steps whose speed is floored at 0 (no gradient through either);
   (d) |g_prediction| / |g_planning| per scenario and for g_val.
   The candidate fix, ``PlannerConfig.speed_floor="straight_through"`` (off by default), is scored
   on the same checkpoint (its forward is the paper's, so no retraining): ``*-straight-through`` rows.
   Per-example gradients of the planning and prediction losses come from ``vmap(grad)``.

Prints the detection table and the measurements; writes benchmarks/results/known_answer_detection_sumo.json
and the detection table + ROC figure to benchmarks/results/known_answer_detection_sumo/ (another ``--kind``:
``known_answer_detection_KIND_sumo``; the suffix names the data's engine, as when there were two).
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

RESULTS = Path(__file__).resolve().parent / "results"
VARIANTS = ("dot", "cosine", "self")
LOSSES = ("total", "planning", "prediction", "ego-prediction")


# --- 1. data ---------------------------------------------------------------------------------


def make_store(root: Path, train: int, val: int, seed: int) -> Path:
    """The clean store: SUMO windows cut as ``gradcurriculum demo`` cuts them; reused if ``root`` exists."""
    if (root / "schema.json").is_file():
        return root
    from gradcurriculum.experiments.demo import DEMO_SUMO_WINDOWS_PER_SIM
    from gradcurriculum.sim.sumo.source import synthesize_store

    synthesize_store(root, train, val, seed, workers=2, progress=False, windows_per_sim=DEMO_SUMO_WINDOWS_PER_SIM)
    return root


def corrupt(src: Path, out: Path, fraction: float, seed: int, kind: str = "swap-future") -> tuple[Path, dict]:
    """``data corrupt --kind KIND`` (``gradcurriculum.scenario.corrupt``); reused if ``out`` exists."""
    from gradcurriculum.scenario.corrupt import corrupt_store
    from gradcurriculum.scenario.store import CORRUPTION_KEY

    if (out / "schema.json").is_file():
        return out, json.loads((out / "schema.json").read_text())[CORRUPTION_KEY]
    return corrupt_store(src, out, kind=kind, fraction=fraction, seed=seed)


# --- 2. training -------------------------------------------------------------------------------


def train_uniform(store: Path, run_dir: Path, seed: int) -> tuple[Path, dict]:
    """One uniform run with the demo recipe; returns (final checkpoint, last metrics row)."""
    from gradcurriculum.config import load_config
    from gradcurriculum.experiments.grid import GRID_PRESETS
    from gradcurriculum.training import train
    from gradcurriculum.training.checkpoint import list_epoch_checkpoints

    cfg = load_config("paper", [*GRID_PRESETS["demo"]["train"], f"data={store}", f"out={run_dir}", f"seed={seed}",
                                "progress_bar=false", "accelerator=cpu"])
    result = train(cfg)
    return list_epoch_checkpoints(run_dir / "checkpoints")[-1][1], result.final


# --- 3. scores ---------------------------------------------------------------------------------


def all_scores(store, ckpt: Path, out_dir: Path, batch_size: int, quick: bool = False,
               first_ckpt: Path | None = None) -> tuple[list[Path], dict]:
    """Every score file (reused when ``out_dir`` has it); the last three re-score TracIn with the
    planner's ``speed_floor=straight_through`` (the same plans; the gradient passes the floor).

    ``quick``: loss, metadata, TracIn dot / cosine / self on the total and the ego-prediction loss,
    cosine on the prediction loss, and dot / total and cosine / prediction at the *first* epoch's
    checkpoint (``first_ckpt``)."""
    from gradcurriculum.valuation.checkpoints import load_checkpoint
    from gradcurriculum.valuation.loss import score_loss
    from gradcurriculum.valuation.metadata import score_metadata
    from gradcurriculum.valuation.tracin import score_tracin

    jobs = [("loss", lambda: score_loss(store, ckpt, progress=False)),
            ("metadata", lambda: score_metadata(store, progress=False))]
    jobs += [(f"tracin-{v}-{lo}", lambda v=v, lo=lo: score_tracin(
        store, [ckpt], variant=v, loss=lo, weighting="uniform", batch_size=batch_size, progress=False))
        for lo in LOSSES for v in VARIANTS
        if not quick or lo in ("total", "ego-prediction") or (v, lo) == ("cosine", "prediction")]
    if quick:
        jobs += [(f"tracin-{v}-{lo}-first-epoch", lambda v=v, lo=lo: score_tracin(
            store, [first_ckpt], variant=v, loss=lo, weighting="uniform", batch_size=batch_size, progress=False))
            for v, lo in (("dot", "total"), ("cosine", "prediction"))]
        return _run_jobs(jobs, out_dir)
    st = load_checkpoint(ckpt, store)
    st.model.planning_head.speed_floor = "straight_through"  # forward unchanged, so the trained weights fit
    jobs += [(f"tracin-{v}-{lo}-straight-through", lambda v=v, lo=lo: score_tracin(
        store, [st], variant=v, loss=lo, weighting="uniform", batch_size=batch_size, progress=False))
        for v, lo in (("dot", "total"), ("dot", "planning"), ("self", "planning"))]
    return _run_jobs(jobs, out_dir)


def _run_jobs(jobs, out_dir: Path) -> tuple[list[Path], dict]:
    from gradcurriculum.valuation.scores import write_scores

    paths, times = [], {}
    for name, job in jobs:
        t0 = time.perf_counter()
        path = out_dir / f"{name}.parquet"
        cached = path.is_file()
        paths.append(path if cached else write_scores(job(), path))
        times[name] = "cached" if cached else round(time.perf_counter() - t0, 1)
        print(f"  {name}: {times[name]}" + ("" if cached else " s"), flush=True)
    return paths, times


# --- 4. hypotheses -----------------------------------------------------------------------------


def flat(g: dict) -> torch.Tensor:
    return torch.cat([v.flatten() for v in g.values()]).double()


def per_example_gradients(model, store, rows: np.ndarray, batch_size: int):
    """Yield (planning, prediction) per-example gradients, each (B, P) float64, batch by batch."""
    from torch.func import grad, vmap

    from gradcurriculum.valuation.engines import explicit_lstms
    from gradcurriculum.valuation.tracin import batches, planner_objective

    objs = [planner_objective(model, "all", lo) for lo in ("planning", "prediction")]

    for b in batches(store, rows, batch_size):
        out = []
        for obj in objs:
            def one(p, example, obj=obj):
                return obj.losses(p, {k: v.unsqueeze(0) for k, v in example.items()}).squeeze(0)

            with explicit_lstms(model):
                g = vmap(grad(one), in_dims=(None, 0))(obj.params, b)  # each (B, *shape)
            out.append(torch.cat([v.flatten(1) for v in g.values()], 1).double())  # (B, P)
        yield out


def plan_internals(model, store, rows: np.ndarray, batch_size: int) -> dict[str, np.ndarray]:
    """Per scenario: share of plan residuals >= beta, of saturated controls, of speed-floored steps."""
    from gradcurriculum.planner.planning_head import MAX_ACCEL_MPS2, MAX_CURVATURE_PER_M, wrap_angle
    from gradcurriculum.scenario.contract import DT_S

    head = model.planning_head
    seen = {}
    h1 = head.register_forward_pre_hook(lambda m, args: seen.__setitem__("state", args[3]))
    h2 = head.controls.register_forward_hook(lambda m, args, out: seen.__setitem__("raw", out))
    parts: dict[str, list] = {}
    try:
        with torch.no_grad():
            for r in range(0, len(rows), batch_size):
                b = store.batch(rows[r : r + batch_size])
                plan = model(b).plan  # (B, T, 3)
                raw = seen["raw"].view(len(b), -1, 2) * head.output_scale  # (B, T, 2) physical units, unclipped
                diff = plan - b.ego_future.to(plan.dtype)
                diff = torch.cat([diff[..., :2], wrap_angle(diff[..., 2:])], -1).abs()  # (B, T, 3)
                accel = raw[..., 0].clamp(-MAX_ACCEL_MPS2, MAX_ACCEL_MPS2)
                speed = seen["state"][:, 3:4] + torch.cumsum(accel * DT_S, -1)  # before the floor at 0
                for key, v in {
                    "residual_ge_beta": (diff >= 1.0).double().mean((1, 2)),
                    "residual_xy_m": diff[..., :2].norm(dim=-1).mean(-1),
                    "accel_saturated": (raw[..., 0].abs() > MAX_ACCEL_MPS2).double().mean(-1),
                    "curvature_saturated": (raw[..., 1].abs() > MAX_CURVATURE_PER_M).double().mean(-1),
                    "speed_floored": (speed < 0).double().mean(-1),
                }.items():
                    parts.setdefault(key, []).append(v.numpy())
    finally:
        h1.remove()
        h2.remove()
    return {k: np.concatenate(v) for k, v in parts.items()}


def hypotheses(ckpt: Path, store, labels: np.ndarray, batch_size: int) -> dict:
    from gradcurriculum.planner.model import forward_ad_safe
    from gradcurriculum.valuation.checkpoints import load_checkpoint
    from gradcurriculum.valuation.detect import auc
    from gradcurriculum.valuation.engines import mean_gradient
    from gradcurriculum.valuation.tracin import batches, planner_objective

    model = load_checkpoint(ckpt, store).model.eval()
    train, val = store.rows("train"), store.rows("val")
    with forward_ad_safe():
        means = {}
        for lo in ("planning", "prediction"):
            obj = planner_objective(model, "all", lo)
            means[f"val/{lo}"] = flat(mean_gradient(obj, batches(store, val, batch_size))[0])
            means[f"train/{lo}"] = flat(mean_gradient(obj, batches(store, train, batch_size))[0])
        for split in ("val", "train"):
            means[f"{split}/total"] = means[f"{split}/planning"] + means[f"{split}/prediction"]
        stats: dict[str, list] = {}
        for g_plan, g_pred in per_example_gradients(model, store, train, batch_size):
            for lo, g in (("planning", g_plan), ("prediction", g_pred), ("total", g_plan + g_pred)):
                gv, gm = means[f"val/{lo}"], means[f"train/{lo}"]
                norm = g.norm(dim=1)
                for key, v in {
                    f"{lo}/norm": norm,
                    f"{lo}/dot_val": g @ gv,
                    f"{lo}/cos_mean": (g @ gm) / (norm * gm.norm()).clamp(min=1e-300),
                    f"{lo}/centred_dot": (g - gm) @ (gv - gm),
                    f"{lo}/centred_cos": ((g - gm) @ (gv - gm)) / ((g - gm).norm(dim=1) * (gv - gm).norm()),
                }.items():
                    stats.setdefault(key, []).append(v.numpy())
    s = {k: np.concatenate(v) for k, v in stats.items()}
    s.update(plan_internals(model, store, train, batch_size))
    s["planning/zero_gradient"] = (s["planning/norm"] == 0).astype(float)  # no planning gradient at all
    with np.errstate(divide="ignore", invalid="ignore"):
        s["pred_over_plan_norm"] = np.where(s["planning/norm"] > 0, s["prediction/norm"] / s["planning/norm"], np.inf)

    def split_means(v):  # means, and medians (robust where a ratio is inf)
        return {"clean": float(np.mean(v[~labels])), "corrupted": float(np.mean(v[labels])),
                "clean_median": float(np.median(v[~labels])), "corrupted_median": float(np.median(v[labels])),
                "auc_high": auc(v, labels)}

    out = {k: split_means(v) for k, v in sorted(s.items())}
    out["global"] = {
        **{f"cos(g_train_mean, g_val)/{lo}": float(means[f"train/{lo}"] @ means[f"val/{lo}"]
                                                    / (means[f"train/{lo}"].norm() * means[f"val/{lo}"].norm()))
           for lo in ("total", "planning", "prediction")},
        "|g_val prediction| / |g_val planning|": float(means["val/prediction"].norm() / means["val/planning"].norm()),
    }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=None, help="Directory for store, run and scores (kept, reused).")
    ap.add_argument("--train", type=int, default=800)
    ap.add_argument("--val", type=int, default=200)
    ap.add_argument("--fraction", type=float, default=0.1, help="Share of training scenarios corrupted.")
    ap.add_argument("--seed", type=int, default=0, help="Data and corruption seed.")
    ap.add_argument("--run-seed", type=int, default=3407, help="Training seed.")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch-size", type=int, default=16, help="Scenarios per scoring pass.")
    ap.add_argument("--kind", default="swap-future", help="Corruption kind (data corrupt --kind).")
    ap.add_argument("--quick", action="store_true",
                    help="Fewer scores (see all_scores) and no hypothesis measurements: for the other kinds.")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    work = args.work or Path(tempfile.mkdtemp(prefix="known-answer-"))

    from gradcurriculum.scenario.store import ScenarioStore
    from gradcurriculum.valuation.detect import corrupted_labels, score_detection

    t0 = time.perf_counter()
    clean = make_store(work / "clean", args.train, args.val, args.seed)
    path, corruption = corrupt(clean, work / f"corrupt-{args.kind}", args.fraction, args.seed, args.kind)
    store = ScenarioStore(path)
    labels = corrupted_labels(store)
    t_data = time.perf_counter() - t0
    print(f"store {path}: {int(labels.sum())} of {len(labels)} training scenarios corrupted ({args.kind}) "
          f"{t_data:.0f} s", flush=True)

    t0 = time.perf_counter()
    ckpt, final = train_uniform(path, work / f"run-{args.kind}", args.run_seed)
    t_train = time.perf_counter() - t0
    print(f"trained {ckpt} in {t_train:.0f} s: val planADE {final.get('val_plan_ade')}", flush=True)

    t0 = time.perf_counter()
    from gradcurriculum.training.checkpoint import list_epoch_checkpoints

    first = list_epoch_checkpoints(ckpt.parent)[0][1]
    paths, times = all_scores(store, ckpt, work / f"scores-{args.kind}", args.batch_size, args.quick, first)
    name = "known_answer_detection" + ("" if args.kind == "swap-future" else f"_{args.kind}") + "_sumo"
    det = score_detection(store, paths, RESULTS / name)
    t_scores = time.perf_counter() - t0
    print(det["markdown"], flush=True)

    t0 = time.perf_counter()
    hyp = {"global": {}} if args.quick else hypotheses(ckpt, store, labels, args.batch_size)
    t_hyp = time.perf_counter() - t0
    print("hypotheses (means over clean / corrupted training scenarios; AUC of the value itself, high = corrupted):")
    for key, v in hyp.items():
        if key != "global":
            print(f"  {key:28s} mean clean {v['clean']:+.4g} corrupted {v['corrupted']:+.4g} | median clean "
                  f"{v['clean_median']:+.4g} corrupted {v['corrupted_median']:+.4g} | AUC {v['auc_high']:.3f}")
    for key, v in hyp["global"].items():
        print(f"  {key:40s} {v:+.4f}")

    result = {
        "command": "python benchmarks/known_answer_detection.py "
                   f"--train {args.train} --val {args.val} --fraction {args.fraction} --seed {args.seed} "
                   f"--run-seed {args.run_seed} --threads {args.threads} --kind {args.kind}"
                   + (" --quick" if args.quick else ""),
        "machine": {"platform": platform.platform(), "threads": args.threads, "torch": torch.__version__},
        "store": {"corruption": corruption, "n_train": len(labels), "n_corrupted": int(labels.sum())},
        "run": {"recipe": "GRID_PRESETS['demo']", "seed": args.run_seed, "checkpoint": ckpt.name,
                "checkpoint_reading": "final, eta = 1 (weighting='uniform')", "final_metrics": final},
        "detection": det["table"].to_dict(orient="records"),
        "hypotheses": hyp,
        "wall_s": {"data": round(t_data, 1), "train": round(t_train, 1), "scores": round(t_scores, 1),
                   "per_score": times, "hypotheses": round(t_hyp, 1)},
    }
    from gradcurriculum.io import write_json_atomic

    write_json_atomic(RESULTS / f"{name}.json", json.loads(json.dumps(result, default=str)))
    print(f"wrote {RESULTS / f'{name}.json'}")


if __name__ == "__main__":
    main()
