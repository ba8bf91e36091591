"""Store read throughput: random batches of 32 scenarios from a memory-mapped store.

    python benchmarks/bench_store.py --num 6434 --batches 400

Writes a store of hand-made scenes (tests/scenes.py) to a temporary directory, then times
``ScenarioStore.batch`` (gather + torch wrap) and a DataLoader over ``ScenarioDataset``.
Goal on a 2-core machine: >= 5,000 scenarios/s. Prints a table, writes benchmarks/results/store.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from gradcurriculum.scenario.store import ScenarioDataset, ScenarioStore, StoreWriter  # noqa: E402
from scenes import make_items  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num", type=int, default=6434, help="scenarios in the store")
    p.add_argument("--batches", type=int, default=400, help="random batches to read")
    p.add_argument("--batch-size", type=int, default=32)
    args = p.parse_args()
    torch.set_num_threads(2)
    base = make_items(64, seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "store"
        with StoreWriter(root) as w:
            for i in range(args.num):
                sample, meta = base[i % len(base)]
                w.add(sample, {**meta, "scenario_id": f"s{i:07d}", "token": f"{i:016x}"})
        store = ScenarioStore(root)
        size_mb = sum(f.stat().st_size for f in root.iterdir()) / 1e6
        rng = np.random.default_rng(0)
        rows = [rng.choice(len(store), args.batch_size, replace=False) for _ in range(args.batches)]
        store.batch(rows[0])  # warm the page cache
        t0 = time.perf_counter()
        for r in rows:
            store.batch(r)
        gather_s = time.perf_counter() - t0

        ds = ScenarioDataset(store, split=None)
        loader = torch.utils.data.DataLoader(ds, batch_size=args.batch_size, shuffle=True,
                                             collate_fn=ScenarioDataset.collate)
        t0 = time.perf_counter()
        n = 0
        for b in loader:
            n += len(b)
        loader_s = time.perf_counter() - t0

    results = {
        "store_scenarios": args.num,
        "store_size_mb": round(size_mb, 1),
        "batch_size": args.batch_size,
        "random_batch_gather_scenarios_per_s": round(args.batches * args.batch_size / gather_s),
        "dataloader_epoch_scenarios_per_s": round(n / loader_s),
    }
    print(f"{'measure':<40}{'value':>12}")
    for k, v in results.items():
        print(f"{k:<40}{v:>12}")
    out = Path(__file__).parent / "results" / "store.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
