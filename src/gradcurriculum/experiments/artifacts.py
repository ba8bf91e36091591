"""What the report shows that needs the store or the planner, written once by the grid.

The report only renders (``experiments.report``): a grid directory copied to another machine is
reported without its store, its checkpoints or the simulator. Everything the report would have
had to recompute from them is written here, after the runs, by ``write_artifacts``:

    <grid>/artifacts/index.json                  one entry per artifact: status (written | skipped |
                                                 failed), why, and what it was made from
    <grid>/artifacts/quadrant_examples.npz       the four scenarios of the TracIn x metadata quadrants:
                                                 scenario_id, quadrant, scenario_type (str arrays) and
                                                 every store field stacked (4, ...) (allow_pickle=False)
    <grid>/artifacts/closed_loop/<name>.gif      the best and worst closed-loop scenario of the best and
                                                 worst method (by mean CLS-NR), re-driven once
    <grid>/artifacts/detection/                  known-answer stores (a ``corrupted`` manifest column):
                                                 how well each score file finds the corrupted scenarios
                                                 (``valuation.detect.score_detection``): detection.parquet
                                                 (one row per score file, both directions), .md, .csv,
                                                 and the ROC figure roc.{png,pdf}

Closed-loop rollouts are kept as GIFs, not as arrays: a rollout carries its road network
(lanes, crosswalks, signals), which has no flat-array form, and the GIF is what the report
shows. The quadrant samples are kept as data (the report draws them), so their styling can
change without the store.

Every file is written atomically (``gradcurriculum.io``) and ``index.json`` last, so an
interrupted step leaves the previous artifacts. A rerun of the grid redoes only what changed:
the closed-loop GIFs are re-driven only when their picks (method, seed, checkpoint), settings or
files changed. An artifact that cannot be made does not stop the grid: its entry says why, and
the report repeats it under the missing figure.
"""

from __future__ import annotations

import io
import json
import traceback
from pathlib import Path

import numpy as np
import pandas as pd

from gradcurriculum.io import write_bytes_atomic, write_json_atomic, write_table_atomic

ARTIFACTS_DIR = "artifacts"
INDEX = "index.json"
QUADRANT_FILE = "quadrant_examples.npz"
CLOSED_LOOP_DIR = "closed_loop"
DETECTION_DIR, DETECTION_FILE = "detection", "detection.parquet"
CORRUPTED_COLUMN = "corrupted"
CORRUPTION_KEYS = ("kind", "fraction", "seed", "sigma_m", "fields")  # of schema.json's corruption block, shown
QUADRANT_META = ("scenario_id", "quadrant", "scenario_type")  # str arrays beside the store fields
OLD_GRID = ("this grid has no artifacts/ (written before the grid wrote the report's artifacts); rerun "
            "`gradcurriculum experiment run` with the grid's settings: finished runs are skipped and only "
            "the artifacts are written")


def artifacts_dir(grid_dir: str | Path) -> Path:
    return Path(grid_dir) / ARTIFACTS_DIR


def _entry(status: str, why: str = "", **extra) -> dict:
    return {"status": status, "why": why, **extra}


# --- writing (the grid: needs the store, the checkpoints and the simulator) ------------------------


def write_artifacts(cfg, results: pd.DataFrame) -> dict:
    """Write every artifact of the grid ``cfg`` (a ``GridConfig``) and ``artifacts/index.json``; returns the index.

    Each artifact is independent: one that fails (the store too) is recorded as failed, with its
    error, and the others are still written. Never raises for an artifact's sake.
    """
    from gradcurriculum.scenario.store import ScenarioStore

    out = artifacts_dir(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        old = read_index(cfg.out) or {}
    except ValueError:
        old = {}  # unreadable: everything is rewritten
    store, index = None, {}
    for name, write in WRITERS.items():
        try:
            store = ScenarioStore(cfg.data) if store is None else store
            index[name] = write(cfg, results, store, old.get(name))
        except Exception as e:  # noqa: BLE001 - recorded; the report says why the figure is missing
            index[name] = _entry("failed", f"{type(e).__name__}: {e}", traceback=traceback.format_exc())
    write_json_atomic(out / INDEX, index)
    return index


def _score_tables(grid_dir: Path) -> dict:
    from gradcurriculum.valuation.scores import read_scores

    return {p.stem: read_scores(p) for p in sorted((Path(grid_dir) / "scores").glob("*.parquet"))}


def write_quadrant_examples(cfg, results: pd.DataFrame, store, previous: dict | None = None) -> dict:
    """The deepest scenario of each quadrant of the TracIn x metadata plane, with its arrays (cheap: rewritten)."""
    from gradcurriculum.experiments.figures import pick_quadrant_examples

    grid_dir = Path(cfg.out)
    scores = _score_tables(grid_dir)
    if not {"tracin", "metadata"} <= set(scores):
        return _entry("skipped", "the grid computed no TracIn and metadata scores (no method needs both)")
    picks = pick_quadrant_examples(scores["tracin"].series(), scores["metadata"].series())
    ids = list(picks.values())
    rows = store.row_of(ids)
    arrays = {name: np.stack([store.sample(r)[name] for r in rows]) for name in store.arrays}  # (K, ...) each
    arrays |= {"scenario_id": np.array(ids, dtype=str), "quadrant": np.array(list(picks), dtype=str),
               "scenario_type": store.manifest["scenario_type"].to_numpy()[rows].astype(str)}
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    write_bytes_atomic(artifacts_dir(grid_dir) / QUADRANT_FILE, buf.getvalue())
    return _entry("written", file=QUADRANT_FILE, picks=picks)


def _closed_loop_picks(results: pd.DataFrame) -> list[tuple[str, int, str]]:
    """[(method, seed, label)]: the best and the worst method by mean CLS-NR, each at its best seed."""
    cls = results[results["metric"] == "cls_nr"]
    means = cls.groupby("method")["value"].mean().sort_values()
    picks = [(means.index[-1], "best method")] + ([(means.index[0], "worst method")] if len(means) > 1 else [])
    out = []
    for method, label in picks:
        rows = cls[cls["method"] == method]
        out.append((str(method), int(rows.loc[rows["value"].idxmax(), "seed"]), label))
    return out


def write_closed_loop(cfg, results: pd.DataFrame, store, previous: dict | None = None) -> dict:
    """GIFs of the best and worst closed-loop scenario of the best and worst method (non-reactive agents).

    Each pick's best seed is re-driven on the grid's closed-loop scenarios; the rollouts are
    deterministic, so these are the scenarios behind the table's numbers. ``previous`` (the last
    index entry) is reused when the picks, their checkpoints and the settings are unchanged.
    """
    from gradcurriculum.closedloop.scenarios import resimulation_engine
    from gradcurriculum.experiments.grid import run_dir_of

    if not cfg.closed_loop:
        return _entry("skipped", "the grid's closed_loop key is off")
    engine, why = resimulation_engine(store)
    if engine is None:
        return _entry("skipped", f"the {why}")
    if "cls_nr" not in set(results["metric"]):
        return _entry("skipped", "no finished run has closed-loop scores")
    settings = {"limit": int(cfg.closed_loop_limit), "horizon_s": float(cfg.closed_loop_horizon_s),
                "replan_every": int(cfg.closed_loop_replan_every), "agents": "nonreactive"}
    picks = []
    for method, seed, label in _closed_loop_picks(results):
        ckpt = run_dir_of(cfg.out, method, seed) / "best.ckpt"
        stat = ckpt.stat()
        picks.append({"method": method, "seed": seed, "label": label,
                      "checkpoint": ckpt.relative_to(cfg.out).as_posix(),  # the grid may move
                      "checkpoint_stamp": [stat.st_size, stat.st_mtime_ns]})
    folder = artifacts_dir(cfg.out) / CLOSED_LOOP_DIR
    if (previous and previous.get("status") == "written" and previous.get("settings") == settings
            and previous.get("picks") == picks and all((folder / g["file"]).is_file() for g in previous["gifs"])):
        return previous

    from gradcurriculum.experiments.grid.launch import parallelism
    from gradcurriculum.parallel import task_map

    job = {"grid": str(cfg.out), "data": str(cfg.data), "folder": str(folder), "settings": settings}
    # One pick per job, as many at once as the grid runs (its runs are over, so their cores are free), each
    # with a run's threads, as its closed-loop scores were computed.
    with task_map("local", min(parallelism(cfg), len(picks)), shared=job, torch_threads=cfg.threads_per_run) as imap:
        gifs = [g for pick_gifs in imap(_draw_pick, picks) for g in pick_gifs]
    for stale in set(folder.glob("*.gif")) - {folder / g["file"] for g in gifs}:
        stale.unlink()  # GIFs of earlier picks
    return _entry("written", settings=settings, picks=picks, gifs=gifs)


def _draw_pick(pick: dict, job: dict) -> list[dict]:
    """Re-drive one pick's checkpoint on the grid's closed-loop scenarios; GIFs of its best and worst one."""
    from gradcurriculum.closedloop import animate_rollout
    from gradcurriculum.closedloop.metrics import scenario_metrics
    from gradcurriculum.closedloop.planners import resolve_planner
    from gradcurriculum.closedloop.scenarios import scenarios_from_store
    from gradcurriculum.closedloop.simulation import run_closed_loop
    from gradcurriculum.experiments.grid.runs import closed_loop_log_dir

    settings = job["settings"]
    scenarios = scenarios_from_store(job["data"], "val", settings["limit"] or None)
    rollouts = run_closed_loop(scenarios, resolve_planner(Path(job["grid"]) / pick["checkpoint"]), settings["agents"],
                               settings["horizon_s"], settings["replan_every"],
                               log_cache=closed_loop_log_dir(job["grid"]))  # the logs the runs were scored on
    scores = [scenario_metrics(r)["score"] for r in rollouts]
    gifs = []
    for i, which in ((int(np.argmax(scores)), "best"), (int(np.argmin(scores)), "worst")):
        name = f"closed_loop_{pick['method']}_{which}"
        path = animate_rollout(rollouts[i], Path(job["folder"]) / f"{name}.gif")  # atomic (closedloop.animation)
        gifs.append({"name": name, "file": path.name, "method": pick["method"], "seed": pick["seed"],
                     "label": pick["label"], "which": which, "scenario_id": scenarios[i].scenario_id,
                     "family": scenarios[i].family, "score": float(scores[i])})
    return gifs


def write_known_answer(cfg, results: pd.DataFrame, store, previous: dict | None = None) -> dict:
    """For a store with a ``corrupted`` column: its corruption settings and, through ``valuation.detect``,
    the detection table of each score file (and its ROC figure) against that column."""
    if CORRUPTED_COLUMN not in store.manifest.columns:
        return _entry("skipped", f"the store has no {CORRUPTED_COLUMN!r} column (not a known-answer store)")
    train = store.manifest["split"].to_numpy() == "train"
    corrupted = store.manifest[CORRUPTED_COLUMN].to_numpy().astype(bool)
    block = store.schema.get("corruption") or {}  # `data corrupt`'s record (scenario.corrupt)
    settings = {k: block[k] for k in CORRUPTION_KEYS if block.get(k) is not None}
    entry = _entry("written", corruption=settings, num_train=int(train.sum()),
                   num_corrupted=int((corrupted & train).sum()), store_hash=store.content_hash)
    paths = sorted((Path(cfg.out) / "scores").glob("*.parquet"))
    try:
        from gradcurriculum.valuation.detect import score_detection
    except ImportError:
        return entry | {"detection": None, "why": "gradcurriculum.valuation.detect is not available: no detection "
                        "table"}
    if not paths:
        return entry | {"detection": None, "why": "the grid computed no scores: no detection table"}
    folder = artifacts_dir(cfg.out) / DETECTION_DIR
    done = score_detection(store, paths, out_dir=folder)  # detection.{md,csv}, roc.{png,pdf}, each atomic
    write_table_atomic(done["table"], folder / DETECTION_FILE)
    return entry | {"detection": f"{DETECTION_DIR}/{DETECTION_FILE}",
                    "roc": f"{DETECTION_DIR}/roc.png" if (folder / "roc.png").is_file() else None}


WRITERS = {"quadrant_examples": write_quadrant_examples, "closed_loop": write_closed_loop,
           "known_answer": write_known_answer}  # index entry -> writer(cfg, results, store, previous entry)


# --- reading (the report: the grid directory's files only) -------------------------------------


def read_index(grid_dir: str | Path) -> dict | None:
    """``artifacts/index.json``, or None for a grid without one."""
    path = artifacts_dir(grid_dir) / INDEX
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not readable as JSON ({e})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected an object of artifact entries, got {type(doc).__name__}")
    return doc


def missing_reason(index: dict | None, name: str, grid_dir: str | Path) -> str | None:
    """Why artifact ``name`` cannot be shown, or None when it was written and its files are there."""
    if index is None:
        return OLD_GRID
    entry = index.get(name)
    if entry is None:
        return f"{artifacts_dir(grid_dir) / INDEX} has no entry {name!r}; rerun `gradcurriculum experiment run`"
    if entry.get("status") != "written":
        return f"{entry.get('status', 'not written')}: {entry.get('why', '')}".rstrip(": ")
    return None


def read_quadrant_examples(grid_dir: str | Path) -> tuple[list[dict], list[str]]:
    """(samples, titles) of the quadrant figure, from ``quadrant_examples.npz``."""
    path = artifacts_dir(grid_dir) / QUADRANT_FILE
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    missing = [k for k in QUADRANT_META if k not in arrays]
    if missing:
        raise ValueError(f"{path}: keys {missing} are missing; expected {list(QUADRANT_META)} and the store fields")
    fields = {k: v for k, v in arrays.items() if k not in QUADRANT_META}
    samples = [{k: v[i] for k, v in fields.items()} for i in range(len(arrays["scenario_id"]))]
    titles = [f"{q}: {sid} ({t})" for q, sid, t in zip(arrays["quadrant"], arrays["scenario_id"],
                                                       arrays["scenario_type"], strict=True)]
    return samples, titles
