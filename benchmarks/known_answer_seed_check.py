"""Does the best detecting TracIn variant hold across training seeds? (issue 16)

Trains one more demo-recipe uniform run on a corrupted store that ``known_answer_detection.py``
made (``--work W``: W/corrupt, or W/corrupt-KIND), then scores cosine on the prediction loss at the
first epoch's checkpoint, and dot / total, cosine / prediction and dot and cosine on the ego's
prediction NLL (``ego-prediction``) at the final one (eta = 1), and
prints AUC and precision at k in the expected direction (low = corrupted).

    python benchmarks/known_answer_seed_check.py --work W --seed 42
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from known_answer_detection import train_uniform


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="known_answer_detection.py's --work directory.")
    ap.add_argument("--store", default="corrupt", help="Corrupted store under --work (corrupt-KIND for other kinds).")
    ap.add_argument("--seed", type=int, default=42, help="Training seed of the extra run.")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from gradcurriculum.scenario.store import ScenarioStore
    from gradcurriculum.training.checkpoint import list_epoch_checkpoints
    from gradcurriculum.valuation.detect import corrupted_labels, detect
    from gradcurriculum.valuation.tracin import score_tracin

    path = args.work / args.store
    store, t0 = ScenarioStore(path), time.perf_counter()
    labels = corrupted_labels(store)
    final, metrics = train_uniform(path, args.work / f"run-{args.store}-seed{args.seed}", args.seed)
    print(f"trained {final} in {time.perf_counter() - t0:.0f} s: val planADE {metrics.get('val_plan_ade')}")
    first = list_epoch_checkpoints(final.parent)[0][1]
    train_ids = store.scenario_ids[store.rows("train")]
    for name, ckpt, variant, loss in [("cosine / prediction, first epoch", first, "cosine", "prediction"),
                                      ("dot / total, final", final, "dot", "total"),
                                      ("cosine / prediction, final", final, "cosine", "prediction"),
                                      ("dot / ego-prediction, final", final, "dot", "ego-prediction"),
                                      ("cosine / ego-prediction, final", final, "cosine", "ego-prediction")]:
        table = score_tracin(store, [ckpt], variant=variant, loss=loss, weighting="uniform", progress=False)
        d = detect(-table.series().reindex(train_ids).to_numpy(), labels)  # opponents (low) = corrupted
        print(f"seed {args.seed}  {name:34s} AUC {d.auc_high:.3f}  P@k {d.precision_high:.3f}", flush=True)


if __name__ == "__main__":
    main()
