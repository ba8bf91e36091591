"""nuPlan logs + maps -> ``WorldScene`` -> the one feature builder -> the store (and optional .npz).

A scenario is anchored on a tagged ``lidar_pc`` (its token is the scenario token). As in the
devkit's scenario mapping that GameFormer-Planner uses (``[15.0, -3.0]``, subsample 0.5), the
present frame (iteration 0) is the first frame at or after ``tag time + offset_s``
(``offset_s = -3.0``); the 101 steps are every second 20 Hz frame from 40 frames (2 s)
before to 160 frames (8 s) after it. Route roadblocks and goal come from the scene of the
tagged frame; agents, ego state and traffic lights from the frames themselves.

The import runs in two parallel passes over the logs: a cheap scan for candidate anchors
(no lidar_box), the selection (global, see ``selection``), then the conversion, where each
job reads only the frames its scenarios need and each worker loads a map once.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from gradcurriculum.io import temp_dir_beside
from gradcurriculum.parallel import task_map
from gradcurriculum.scenario.contract import MAP_RADIUS_M, NUM_FUTURE, NUM_PAST, UNKNOWN, validate_sample
from gradcurriculum.scenario.features import WorldScene, extract_features, wrap_angle
from gradcurriculum.scenario.sources._import import CONVERSION_ERRORS, conversion_error
from gradcurriculum.scenario.sources.gameformer_npz import sample_to_npz_arrays
from gradcurriculum.scenario.sources.nuplan.gpkg import GpkgError, require_pyproj
from gradcurriculum.scenario.sources.nuplan.logs import LogError, NuPlanLog, read_log
from gradcurriculum.scenario.sources.nuplan.maps import (
    DEFAULT_MAP_VERSION,
    MapError,
    NuPlanMap,
    load_map,
    map_gpkg_path,
)
from gradcurriculum.scenario.sources.nuplan.selection import (
    Candidate,
    find_candidates,
    parse_types,
    select_scenarios,
)
from gradcurriculum.scenario.splits import SplitError, SplitSpec
from gradcurriculum.scenario.store import StoreWriter

SOURCE = "nuplan"
FRAME_STEP = 2  # 20 Hz lidar_pc rows -> 10 Hz
STEPS = np.arange(NUM_PAST + NUM_FUTURE) - (NUM_PAST - 1)  # (101,) -20 ... 80
DEFAULT_OFFSET_S = -3.0
JOB_SIZE = 256  # scenarios per conversion job (a log with more is split)
_ERRORS = (LogError, MapError, GpkgError)
_LAST_RESORT = (*CONVERSION_ERRORS, sqlite3.Error)


class NuPlanImportError(ValueError):
    """The import cannot go on (a bad input without --skip-invalid, or nothing to convert)."""


def present_frame(log: NuPlanLog, tag_frame: int, offset_s: float = DEFAULT_OFFSET_S) -> int:
    """Iteration 0: the first frame at or after ``tag time + offset_s``."""
    start = int(log.frame_ts[tag_frame] + offset_s * 1e6)
    return int(np.searchsorted(log.frame_ts, start, side="left"))


def scenario_frames(log: NuPlanLog, tag_frame: int, offset_s: float = DEFAULT_OFFSET_S) -> np.ndarray:
    """(101,) frame indices of a scenario; LogError if the log lacks the history or the future."""
    p = present_frame(log, tag_frame, offset_s)
    frames = p + FRAME_STEP * STEPS
    n = len(log.frame_ts)
    if frames[0] < 0 or frames[-1] >= n:
        need = "history" if frames[0] < 0 else "future"
        raise LogError(
            f"{log.path}: scenario {log.frame_token[tag_frame]}: not enough {need}: the present frame "
            f"{log.frame_token[min(p, n - 1)]} (#{p}) needs frames #{frames[0]}..#{frames[-1]} "
            f"(2 s before, 8 s after at 20 Hz); the log has frames #0..#{n - 1} in table 'lidar_pc'"
        )
    return frames


def _body_to_global(v: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], axis=-1)


@dataclass
class SceneInfo:
    token: str
    tag_frame: int
    present_token: str
    route_ids: list[str]
    goal: np.ndarray  # (3,) global x, y, yaw; NaN if the scene has none
    lane_elements: np.ndarray  # (L,) indices into the map's centerlines, in WorldScene.lanes order


def build_world_scene(
    log: NuPlanLog, nmap: NuPlanMap, tag_frame: int, offset_s: float = DEFAULT_OFFSET_S,
    radius_m: float = MAP_RADIUS_M,
) -> tuple[WorldScene, SceneInfo]:
    """One scenario as a global-frame WorldScene (float64, 101 steps at 10 Hz, present = 20)."""
    frames = scenario_frames(log, tag_frame, offset_s)
    token = str(log.frame_token[tag_frame])
    bad = frames[~log.ego_ok[frames]]
    if bad.size:
        raise LogError(f"{log.path}: scenario {token}: lidar_pc {log.frame_token[bad[0]]} has no row in table "
                       "'ego_pose' (lidar_pc.ego_pose_token) or a non-finite pose")
    yaw = log.ego_yaw[frames]
    ego_pose = np.concatenate([log.ego_xy[frames], yaw[:, None]], axis=1)
    ego_vel = _body_to_global(log.ego_vel_body[frames], yaw)
    ego_acc = _body_to_global(log.ego_acc_body[frames], yaw)

    # Agents: every box of the 101 frames, grouped by track.
    if log.agent_offsets is None:
        raise LogError(f"{log.path}: agents were not loaded (read_log(agents=True))")
    starts, ends = log.agent_offsets[frames], log.agent_offsets[frames + 1]
    rows = np.concatenate([np.arange(a, b) for a, b in zip(starts, ends, strict=True)]).astype(np.int64)
    step = np.repeat(np.arange(len(frames)), ends - starts)
    tracks, agent = np.unique(log.agent_track[rows], return_inverse=True)
    n, t = len(tracks), len(frames)
    agent_pose = np.zeros((n, t, 3))
    agent_vel = np.zeros((n, t, 2))
    agent_valid = np.zeros((n, t), dtype=bool)
    agent_pose[agent, step, :2] = log.agent_xy[rows]
    agent_pose[agent, step, 2] = log.agent_yaw[rows]
    agent_vel[agent, step] = log.agent_vel[rows]
    agent_valid[agent, step] = True
    agent_size = np.zeros((n, 2))
    agent_type = np.zeros(n, dtype=np.int64)
    # Size and type from the present frame where observed, else from the agent's first row.
    pref = np.lexsort((np.abs(step - (NUM_PAST - 1)), agent))
    first = pref[np.searchsorted(agent[pref], np.arange(n))]
    agent_size[:] = log.agent_size[rows[first]]
    agent_type[:] = log.agent_type[rows[first]]

    # Map elements around the present ego rear axle.
    xy = ego_pose[NUM_PAST - 1, :2]
    lane_idx = nmap.lanes_near(xy, radius_m)
    lights_now = log.lights_at(int(frames[NUM_PAST - 1]))
    lane_lights = np.array(
        [lights_now.get(int(nmap.element_id[i]), UNKNOWN) if nmap.is_connector[i] else UNKNOWN for i in lane_idx],
        dtype=np.int64,
    )
    scene_i = int(log.frame_scene[tag_frame])
    route_ids = log.scene_roadblocks[scene_i] if scene_i >= 0 else []
    route_idx = nmap.route_lane_indices(route_ids, xy, radius_m)
    cw_idx = nmap.crosswalks_near(xy, radius_m)
    scene = WorldScene(
        ego_pose=ego_pose, ego_velocity=ego_vel, ego_acceleration=ego_acc,
        agent_pose=agent_pose, agent_velocity=agent_vel, agent_size=agent_size, agent_type=agent_type,
        agent_valid=agent_valid,
        lanes=[nmap.centerlines[i] for i in lane_idx], lane_lights=lane_lights,
        crosswalks=[nmap.crosswalks[i] for i in cw_idx],
        route_lanes=[nmap.centerlines[i] for i in route_idx],
    )
    goal = log.scene_goal[scene_i] if scene_i >= 0 else np.full(3, np.nan)
    info = SceneInfo(token, tag_frame, str(log.frame_token[frames[NUM_PAST - 1]]), list(route_ids), goal, lane_idx)
    return scene, info


def scenario_meta(log: NuPlanLog, info: SceneInfo, scenario_type: str, ego_pose_now, split: str) -> dict:
    """Manifest row: the contract's columns plus log_name, present_token, timestamp and goal in the ego frame."""
    x, y, h = ego_pose_now
    c, s = np.cos(h), np.sin(h)
    gx, gy, gh = info.goal
    dx, dy = gx - x, gy - y
    return {
        "scenario_id": f"{log.map_name}_{info.token}",
        "source": SOURCE,
        "map_name": log.map_name,
        "scenario_type": scenario_type,
        "split": split,
        "token": info.token,
        "group": log.name,  # scenarios of one log share the drive
        "log_name": log.name,
        "present_token": info.present_token,
        "timestamp_us": int(log.frame_ts[info.tag_frame]),
        "goal_x": float(c * dx + s * dy),
        "goal_y": float(-s * dx + c * dy),
        "goal_heading": float(wrap_angle(gh - h)) if np.isfinite(gh) else float("nan"),
    }


@dataclass(frozen=True)
class ConvertOptions:
    maps_root: str
    map_version: str = DEFAULT_MAP_VERSION
    offset_s: float = DEFAULT_OFFSET_S
    radius_m: float = MAP_RADIUS_M
    split: str = "train"


def convert_log_scenarios(
    log_path: str | Path, items: list[tuple[int, str]], opts: ConvertOptions
) -> tuple[list[tuple[dict, dict]], list[str]]:
    """Convert (tag frame, scenario type) anchors of one log. Returns (samples with meta, errors).

    A log-level problem (unreadable log, missing or corrupt map) is one error for the whole job.
    """
    def needed(log: NuPlanLog) -> np.ndarray:
        out = []
        for f, _ in items:
            p = present_frame(log, f, opts.offset_s)
            out.append(np.clip(p + FRAME_STEP * STEPS, 0, len(log.frame_ts) - 1))
        return np.unique(np.concatenate(out)) if out else np.zeros(0, dtype=np.int64)

    try:
        log = read_log(log_path, agents=True, frames=needed)
        nmap = load_map(opts.maps_root, log.map_name, opts.map_version)
    except _ERRORS as e:
        return [], [f"{e} [none of the log's {len(items)} scenario(s) converted]"]
    except _LAST_RESORT as e:  # a malformed value no reader check names
        return [], [f"{conversion_error(log_path, e)} [none of the log's {len(items)} scenario(s) converted]"]
    results, errors = [], []
    for f, scenario_type in items:
        try:
            scene, info = build_world_scene(log, nmap, f, opts.offset_s, opts.radius_m)
            sample = extract_features(scene, opts.radius_m)
            where = f"{log_path}: scenario {info.token}"
            try:
                validate_sample(sample, where=where)
            except ValueError as e:
                raise LogError(str(e)) from None
            results.append((sample, scenario_meta(log, info, scenario_type, scene.ego_pose[scene.present], opts.split)))
        except _ERRORS as e:
            errors.append(str(e))
        except _LAST_RESORT as e:
            errors.append(f"{conversion_error(log_path, e)} (scenario at lidar_pc #{f})")
    return results, errors


def _convert_job(job):
    log_path, items, opts = job
    return convert_log_scenarios(log_path, items, opts), len(items)


def _scan_job(job):
    path, types, remove_invalid_goals = job
    try:
        log = read_log(path, agents=False)
        return find_candidates(log, types, remove_invalid_goals), None
    except LogError as e:
        return [], str(e)
    except _LAST_RESORT as e:
        return [], conversion_error(path, e)


def find_db_files(db: str | Path | list) -> list[Path]:
    """``.db`` files from directories (sorted ``*.db``) and/or files, in the given order, without repeats."""
    items = db if isinstance(db, list | tuple) else [db]
    out: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted(p.glob("*.db"))
            if not found:
                raise FileNotFoundError(f"{p}: no .db files found")
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise FileNotFoundError(f"{p}: no such file or directory")
    return list(dict.fromkeys(out))


@dataclass
class NuPlanImportReport:
    logs: int
    candidates: int
    selected: int
    written: int
    skipped: list[str] = field(default_factory=list)  # one message per skipped log or scenario
    by_type: dict[str, int] = field(default_factory=dict)


def import_nuplan(
    db: str | Path | list,
    maps_root: str | Path,
    out_dir: str | Path,
    types: str | tuple[str, ...] | None = "gameformer14",
    per_type: int | None = None,
    limit: int | None = None,
    min_spacing_s: float | None = None,
    shuffle: bool = False,
    seed: int = 0,
    remove_invalid_goals: bool = True,
    workers: int = 1,
    skip_invalid: bool = False,
    npz_out: str | Path | None = None,
    backend: str = "local",
    address: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
    map_version: str = DEFAULT_MAP_VERSION,
    offset_s: float = DEFAULT_OFFSET_S,
    split: str = "train",
    split_spec: SplitSpec | None = None,
) -> NuPlanImportReport:
    """Convert nuPlan logs into a store (and optionally GameFormer .npz files).

    Without ``skip_invalid`` the first bad log, map or scenario raises NuPlanImportError and
    nothing is published; with it, each one is reported in ``report.skipped``. The store and
    its ``npz_out`` are published together: both or neither. ``split_spec`` splits the store
    into train / val by group (the log) as it is written; the .npz files then go to one
    subdirectory per split, as ``data export-npz`` writes them.
    """
    require_pyproj()
    if npz_out is not None:
        _check_apart(Path(out_dir), Path(npz_out))
    files = find_db_files(db)
    type_list = parse_types(types)
    maps_root = Path(maps_root)
    skipped: list[str] = []

    def fail_or_skip(msg: str) -> None:
        if not skip_invalid:
            raise NuPlanImportError(msg)
        skipped.append(msg)

    with task_map(backend, workers, address) as imap:
        # Pass 1: candidate anchors per log (cheap), and the map of each log must exist.
        scans = imap(_scan_job, [(f, type_list, remove_invalid_goals) for f in files])
        candidates: list[Candidate] = []
        map_ok: dict[str, str | None] = {}
        for path, (cands, error) in tqdm(zip(files, scans, strict=True), total=len(files), desc="scan nuplan logs",
                                         disable=not progress):
            if error:
                fail_or_skip(error)
                continue
            if cands:
                name = cands[0].map_name
                if name not in map_ok:
                    try:
                        map_gpkg_path(maps_root, name, map_version)
                        map_ok[name] = None
                    except MapError as e:
                        map_ok[name] = str(e)
                if map_ok[name]:
                    fail_or_skip(f"{path}: log.map_version {name!r}: {map_ok[name]} "
                                 f"[{len(cands)} candidate(s) skipped]")
                    continue
            candidates.extend(cands)
        selected = select_scenarios(candidates, per_type, limit, min_spacing_s, shuffle, seed)
        if not selected:
            raise NuPlanImportError(
                f"no scenarios to convert: {len(files)} log(s), {len(candidates)} candidate anchor(s) of types "
                f"{'all tagged' if type_list is None else list(type_list)}"
                + (f"; skipped: {skipped}" if skipped else "")
            )

        # Pass 2: convert, one job per log (large logs split into chunks of JOB_SIZE).
        opts = ConvertOptions(str(maps_root), map_version, offset_s, MAP_RADIUS_M, split)
        by_log: dict[str, list[tuple[int, str]]] = {}
        for c in selected:
            by_log.setdefault(c.log_path, []).append((c.frame, c.scenario_type))
        jobs = [(p, items[i : i + JOB_SIZE], opts) for p, items in by_log.items()
                for i in range(0, len(items), JOB_SIZE)]
        # The store is published into a staging directory first, and from there together with the .npz.
        stage = temp_dir_beside(out_dir, overwrite)
        npz_tmp = None
        by_type: dict[str, int] = {}
        seen: set[str] = set()
        try:
            npz_tmp = temp_dir_beside(npz_out, overwrite) if npz_out is not None else None
            with StoreWriter(stage / "store", split=split_spec) as writer:
                results = imap(_convert_job, jobs)
                with tqdm(total=len(selected), desc="convert nuplan", unit="scn", disable=not progress) as bar:
                    for (samples, errors), n in results:
                        for msg in errors:
                            fail_or_skip(msg)
                        for sample, meta in samples:
                            if meta["scenario_id"] in seen:
                                fail_or_skip(f"log {meta['log_name']}: field 'scenario_id' = {meta['scenario_id']!r} "
                                             "is already in the store (the same log given twice?)")
                                continue
                            seen.add(meta["scenario_id"])
                            writer.add(sample, meta)
                            by_type[meta["scenario_type"]] = by_type.get(meta["scenario_type"], 0) + 1
                            if npz_tmp is not None:
                                np.savez(npz_tmp / f"{meta['map_name']}_{meta['token']}.npz",
                                         **sample_to_npz_arrays(sample, meta["map_name"], meta["token"]))
                        bar.update(n)
                if len(writer) == 0:
                    raise NuPlanImportError(f"every selected scenario was invalid; skipped: {skipped}")
            if npz_tmp is not None and split_spec is not None:
                _npz_into_split_dirs(npz_tmp, stage / "store")
            _publish_together([(stage / "store", Path(out_dir))] +
                              ([(npz_tmp, Path(npz_out))] if npz_tmp is not None else []))
        except SplitError as e:
            raise NuPlanImportError(f"{out_dir}: {e}; no store written") from None
        finally:
            for tmp in (stage, npz_tmp):
                if tmp is not None:
                    shutil.rmtree(tmp, ignore_errors=True)
    return NuPlanImportReport(
        logs=len(files), candidates=len(candidates), selected=len(selected),
        written=sum(by_type.values()), skipped=skipped, by_type=by_type,
    )


def _check_apart(out_dir: Path, npz_out: Path) -> None:
    """The store and the .npz directory must not be one directory or inside each other."""
    a, b = out_dir.resolve(), npz_out.resolve()
    if a == b or a in b.parents or b in a.parents:
        raise NuPlanImportError(f"--npz-out {npz_out} and --out {out_dir} must be separate directories "
                                "(neither inside the other)")


def _npz_into_split_dirs(npz_dir: Path, store_dir: Path) -> None:
    """Move each .npz into the subdirectory of its scenario's split (as ``export_npz_dir`` lays them out)."""
    m = pd.read_parquet(store_dir / "manifest.parquet", columns=["map_name", "token", "split"])
    for map_name, token, split in zip(m["map_name"], m["token"], m["split"], strict=True):
        (npz_dir / str(split)).mkdir(exist_ok=True)
        name = f"{map_name}_{token}.npz"
        os.replace(npz_dir / name, npz_dir / str(split) / name)


def _publish_together(pairs: list[tuple[Path, Path]]) -> None:
    """Move each completed temporary directory to its target: all of them, or (on error) none.

    Existing targets are moved aside first and put back if any move fails; they are deleted
    only once every new directory is in place.
    """
    aside: list[tuple[Path, Path]] = []  # (old copy, target)
    placed: list[tuple[Path, Path]] = []  # (tmp, target)
    try:
        for tmp, target in pairs:
            if target.exists():
                old = target.with_name(f".{target.name}.old-{os.getpid()}")
                os.replace(target, old)
                aside.append((old, target))
            os.replace(tmp, target)
            placed.append((tmp, target))
    except BaseException:
        undo = [(target, tmp) for tmp, target in reversed(placed)]  # back to the temporary name (caller removes)
        undo += [(old, target) for old, target in reversed(aside)]
        for src, dst in undo:
            try:
                os.replace(src, dst)
            except OSError:  # keep undoing the others; the first error is the one raised
                pass
        raise
    for old, _ in aside:
        shutil.rmtree(old, ignore_errors=True)
