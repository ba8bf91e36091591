"""nuPlan conversion throughput on a large generated log (real schema, 20 Hz, tens of thousands of frames).

    python benchmarks/bench_nuplan.py                      # 30,000 frames (25 min of log), workers 1 and 2
    python benchmarks/bench_nuplan.py --frames 8000 --workers 1

Prints a table (scenarios/s in total and per worker, plus a per-stage breakdown) and writes
benchmarks/results/nuplan.json. The log and map are the test fixtures (tests/nuplan/nuplan_fixtures.py)
scaled up: ``--parked`` extra vehicles on every frame, a GameFormer-type tag every ``--tag-every`` frames.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests" / "nuplan"))

import nuplan_fixtures as fx  # noqa: E402

from gradcurriculum.scenario.features import extract_features  # noqa: E402
from gradcurriculum.scenario.sources.nuplan import (  # noqa: E402
    build_world_scene,
    find_candidates,
    import_nuplan,
    load_map,
    read_log,
)
from gradcurriculum.scenario.sources.nuplan.convert import FRAME_STEP, STEPS, present_frame  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30_000, help="20 Hz frames in the log (80 per scene)")
    ap.add_argument("--parked", type=int, default=25, help="extra vehicles on every frame (5 movers + 3 statics)")
    ap.add_argument("--tag-every", type=int, default=20, help="a scenario tag every N frames")
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "nuplan.json")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="bench_nuplan_"))
    spec = replace(fx.LogSpec(name="bench"), n_scenes=max(args.frames // 80, 6), scene_frames=80, tags=(),
                   n_parked=args.parked, tag_every=args.tag_every, no_goal_scenes=())
    t = time.perf_counter()
    db = fx.write_log_db(tmp / "logs" / "bench.db", spec)
    maps = fx.write_maps_root(tmp / "maps")
    t_fixture = time.perf_counter() - t
    size_mb = db.stat().st_size / 2**20

    # Stage breakdown, single process.
    t = time.perf_counter()
    index = read_log(db, agents=False)
    t_scan = time.perf_counter() - t
    cands = find_candidates(index)
    t = time.perf_counter()
    full = read_log(db, agents=True)
    t_read_full = time.perf_counter() - t
    frames = [present_frame(index, c.frame) + FRAME_STEP * STEPS for c in cands[:256]]
    t = time.perf_counter()
    import numpy as np

    read_log(db, agents=True, frames=np.unique(np.concatenate(frames)))
    t_read_256 = time.perf_counter() - t
    t = time.perf_counter()
    nmap = load_map(maps, index.map_name)
    t_map = time.perf_counter() - t
    n_feat = min(200, len(cands))
    t = time.perf_counter()
    for c in cands[:n_feat]:
        extract_features(build_world_scene(full, nmap, c.frame)[0])
    t_per_scenario = (time.perf_counter() - t) / n_feat

    rows = []
    for w in [int(x) for x in args.workers.split(",")]:
        out = tmp / f"store_w{w}"
        t = time.perf_counter()
        rep = import_nuplan(db, maps, out, workers=w, progress=False)
        dt = time.perf_counter() - t
        rows.append({"workers": w, "scenarios": rep.written, "seconds": dt, "scenarios_per_s": rep.written / dt,
                     "scenarios_per_s_per_worker": rep.written / dt / w})

    n_boxes = int(full.agent_offsets[-1])
    print(f"log: {len(index.frame_token)} frames (20 Hz, {len(index.frame_token) / 20 / 60:.1f} min), "
          f"{n_boxes} agent boxes, {len(index.tag_frame)} tags, {size_mb:.0f} MiB; "
          f"fixture written in {t_fixture:.1f} s")
    print(f"stages: scan {t_scan:.2f} s | full read {t_read_full:.2f} s | read for 256 scenarios {t_read_256:.2f} s | "
          f"map load {t_map * 1e3:.0f} ms | build+features {t_per_scenario * 1e3:.2f} ms/scenario")
    print(f"\n{'workers':>8}{'scenarios':>11}{'seconds':>10}{'scn/s':>10}{'scn/s/worker':>14}")
    for r in rows:
        print(f"{r['workers']:>8}{r['scenarios']:>11}{r['seconds']:>10.2f}{r['scenarios_per_s']:>10.1f}"
              f"{r['scenarios_per_s_per_worker']:>14.1f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "benchmark": "nuplan_import",
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "log": {"frames": len(index.frame_token), "agent_boxes": n_boxes, "tags": len(index.tag_frame),
                "candidates": len(cands), "db_mib": size_mb},
        "stages_s": {"scan": t_scan, "read_full": t_read_full, "read_for_256_scenarios": t_read_256,
                     "map_load": t_map, "build_and_features_per_scenario": t_per_scenario},
        "runs": rows,
    }
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    shutil.rmtree(tmp, ignore_errors=True)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
