"""Page faults and system time of TracIn shards per worker kind (forked, spawned, Ray).

    python benchmarks/bench_worker_faults.py --data D --ckpt C                 # fork, spawn, ray

The driver loads the store and checkpoint and computes g_val on 256 validation scenarios; then two
shards of the first ``--rows`` training scenarios run at once through ``parallel.task_map`` with 1
torch thread each, in workers forked from the driver, spawned, or on a local Ray. Each task reports
its wall and CPU time, system time and minor page faults (``resource.getrusage``, inside the task).
Every worker starts with ``runtime.tune_malloc()``; before it, spawned and Ray workers took 0.5-0.9 M
faults and 1.6-2.6 s of system time per shard against 70 k for forked ones (``runtime.py``), which is
what made Ray's ``score tracin`` 1.41x the local pool's. Prints one line per mode.
"""

from __future__ import annotations

import argparse
import resource
import time


def shard(block: tuple[int, int], shared: dict) -> dict:
    """One shard of TracIn in the worker, measured from inside."""
    from gradcurriculum.valuation.tracin import score_tracin

    before, start = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    score_tracin(shared["store"], shared["checkpoints"], g_vals=shared["g_vals"], shard=block, shard_align=16,
                 limit=shared["rows"], progress=False, device="cpu")
    after = resource.getrusage(resource.RUSAGE_SELF)
    return {"wall_s": time.perf_counter() - start, "cpu_s": after.ru_utime - before.ru_utime,
            "sys_s": after.ru_stime - before.ru_stime, "minor_faults": after.ru_minflt - before.ru_minflt}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="a scenario store with train and val splits")
    p.add_argument("--ckpt", required=True, help="a planner checkpoint trained on it")
    p.add_argument("--rows", type=int, default=1288, help="training scenarios scored, in 2 shards")
    p.add_argument("--modes", default="fork,spawn,ray", help="comma-separated: fork, spawn, ray")
    args = p.parse_args()

    from gradcurriculum.parallel import task_map
    from gradcurriculum.scenario.store import ScenarioStore
    from gradcurriculum.valuation.checkpoints import load_checkpoint
    from gradcurriculum.valuation.tracin import validation_gradient, validation_rows

    store = ScenarioStore(args.data)
    ck = load_checkpoint(args.ckpt, store)
    g = validation_gradient(ck.model, store, validation_rows(store, None)[:256], "all", "total", 16, False, "fp32")
    shared = {"store": str(store.root), "checkpoints": [ck], "g_vals": [{k: v.cpu() for k, v in g.items()}],
              "rows": args.rows}
    for mode in args.modes.split(","):
        kwargs = {"backend": "ray"} if mode == "ray" else {"backend": "local", "start": mode}
        with task_map(workers=2, shared=shared, torch_threads=1, **kwargs) as imap:
            results = list(imap(shard, [(0, 2), (1, 2)]))
        cells = "  ".join(f"wall {r['wall_s']:5.1f} s cpu {r['cpu_s']:5.1f} s sys {r['sys_s']:4.2f} s "
                          f"faults {r['minor_faults'] / 1e3:6.0f} k" for r in results)
        print(f"{mode:<6} {cells}", flush=True)


if __name__ == "__main__":
    main()
