"""nuPlan log databases (``<log_name>.db``, SQLite) read into numpy arrays, one query per table.

The 20 Hz master clock is ``lidar_pc`` (the ``MergedPointCloud`` lidar), ordered by its own
timestamp [us]; ego rear-axle poses come through ``lidar_pc.ego_pose_token`` (never by
``ego_pose.timestamp``, which differs); agents from ``lidar_box`` + ``track`` + ``category``
(vehicle, pedestrian, bicycle; static objects are dropped in SQL); traffic-light status per
lane connector from ``traffic_light_status``; scenario tags; route roadblock ids
(space-separated) and the mission goal from ``scene``; the map from ``log.map_version``.

Tokens are BLOBs (8 bytes in real data; the length is not assumed) and are handled as
lowercase hex strings (``lower(hex(token))`` in SQL, the devkit's ``.hex()``). The file is
opened read-only (``mode=ro``); a temporary table restricts the agent and light queries to
the frames a conversion needs.
"""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from gradcurriculum.scenario.contract import BICYCLE, GREEN, PEDESTRIAN, RED, UNKNOWN, VEHICLE, YELLOW

LIDAR_CHANNEL = "MergedPointCloud"
AGENT_CATEGORIES = {"vehicle": VEHICLE, "pedestrian": PEDESTRIAN, "bicycle": BICYCLE}
LIGHT_CODES = {"green": GREEN, "yellow": YELLOW, "red": RED}  # anything else: UNKNOWN

# The tables and columns this reader uses (a subset of the real schema).
REQUIRED_COLUMNS: dict[str, tuple[str, ...]] = {
    "log": ("token", "map_version"),
    "lidar": ("token", "channel"),
    "lidar_pc": ("token", "ego_pose_token", "lidar_token", "scene_token", "timestamp"),
    "ego_pose": ("token", "x", "y", "qw", "qx", "qy", "qz", "vx", "vy", "acceleration_x", "acceleration_y"),
    "lidar_box": ("lidar_pc_token", "track_token", "x", "y", "yaw", "vx", "vy", "length", "width"),
    "track": ("token", "category_token"),
    "category": ("token", "name"),
    "scene": ("token", "name", "goal_ego_pose_token", "roadblock_ids"),
    "scenario_tag": ("lidar_pc_token", "type"),
    "traffic_light_status": ("lidar_pc_token", "lane_connector_id", "status"),
}


class LogError(ValueError):
    """A file that is not a readable nuPlan log, or a scenario it cannot provide."""


def quaternion_yaw(qw, qx, qy, qz) -> np.ndarray:
    """Yaw [rad] as pyquaternion's ``yaw_pitch_roll[0]`` (what the devkit uses), after normalising."""
    q = np.stack(np.broadcast_arrays(*(np.asarray(v, np.float64) for v in (qw, qx, qy, qz))), -1)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.arctan2(2.0 * (w * z - x * y), 1.0 - 2.0 * (y**2 + z**2))


def _offsets(sorted_frames: np.ndarray, num_frames: int) -> np.ndarray:
    """(F+1,) start offsets of each frame's rows in a frame-sorted table."""
    return np.searchsorted(sorted_frames, np.arange(num_frames + 1), side="left")


@dataclass
class NuPlanLog:
    """One log's tables as arrays; frames are the 20 Hz ``lidar_pc`` rows in timestamp order."""

    path: Path
    name: str
    map_name: str
    frame_token: np.ndarray  # (F,) str hex
    frame_ts: np.ndarray  # (F,) int64 [us], lidar_pc.timestamp
    frame_scene: np.ndarray  # (F,) int index into the scene arrays, -1 if none
    ego_xy: np.ndarray  # (F, 2) rear axle [m], global (UTM)
    ego_yaw: np.ndarray  # (F,) [rad]
    ego_vel_body: np.ndarray  # (F, 2) [m/s] ego_pose.vx, vy (ego frame)
    ego_acc_body: np.ndarray  # (F, 2) [m/s^2] ego_pose.acceleration_x, _y (ego frame)
    ego_ok: np.ndarray  # (F,) bool: lidar_pc.ego_pose_token found in ego_pose
    scene_token: np.ndarray  # (S,) str, in scene.name order
    scene_name: np.ndarray  # (S,) str
    scene_roadblocks: list[list[str]]  # route roadblock / roadblock-connector ids per scene
    scene_goal: np.ndarray  # (S, 3) x, y, yaw of the goal pose; NaN where there is none
    tag_frame: np.ndarray  # (K,) frame index of each scenario tag
    tag_type: np.ndarray  # (K,) str
    # Agents (only frames that were loaded), sorted by frame.
    agent_frame: np.ndarray | None = None  # (B,)
    agent_track: np.ndarray | None = None  # (B,) int, index into agent_track_token
    agent_track_token: np.ndarray | None = None  # (N,) str
    agent_type: np.ndarray | None = None  # (B,) int VEHICLE / PEDESTRIAN / BICYCLE
    agent_xy: np.ndarray | None = None  # (B, 2)
    agent_yaw: np.ndarray | None = None  # (B,)
    agent_vel: np.ndarray | None = None  # (B, 2) global
    agent_size: np.ndarray | None = None  # (B, 2) length, width
    agent_offsets: np.ndarray | None = None  # (F+1,)
    # Traffic lights, sorted by frame.
    light_frame: np.ndarray | None = None
    light_connector: np.ndarray | None = None  # lane_connectors.fid
    light_status: np.ndarray | None = None  # GREEN / YELLOW / RED / UNKNOWN
    light_offsets: np.ndarray | None = None

    def frame_of(self, token: str) -> int:
        idx = np.flatnonzero(self.frame_token == token)
        if idx.size == 0:
            raise LogError(f"{self.path}: lidar_pc token {token} not found (MergedPointCloud frames)")
        return int(idx[0])

    def agents_at(self, frame: int) -> slice:
        return slice(int(self.agent_offsets[frame]), int(self.agent_offsets[frame + 1]))

    def lights_at(self, frame: int) -> dict[int, int]:
        """{lane_connector fid: light state} at one frame."""
        s = slice(int(self.light_offsets[frame]), int(self.light_offsets[frame + 1]))
        return dict(zip(self.light_connector[s].tolist(), self.light_status[s].tolist(), strict=True))


def open_log(path: str | Path) -> sqlite3.Connection:
    """Open read-only and check the schema; LogError names the file and missing tables/columns."""
    path = Path(path)
    if not path.is_file():
        raise LogError(f"{path}: log database not found")
    conn = None
    try:
        conn = sqlite3.connect(f"file:{path.resolve()}?mode=ro", uri=True)
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        missing_tables = sorted(t for t in REQUIRED_COLUMNS if t not in tables)
        if missing_tables:
            raise LogError(f"{path}: not a nuPlan log: missing tables {missing_tables}")
        for table, cols in REQUIRED_COLUMNS.items():
            have = {r[1] for r in conn.execute(f'PRAGMA table_info("{table}")')}
            missing = [c for c in cols if c not in have]
            if missing:
                raise LogError(f"{path}: not a nuPlan log: table {table!r} lacks columns {missing}")
    except (LogError, sqlite3.Error) as e:
        if conn is not None:
            conn.close()
        if isinstance(e, LogError):
            raise
        raise LogError(f"{path}: not a nuPlan log (not a readable SQLite database: {e})") from None
    return conn


def _query(conn: sqlite3.Connection, path: Path, table: str, sql: str, params=()) -> list[tuple]:
    try:
        return conn.execute(sql, params).fetchall()
    except sqlite3.Error as e:
        raise LogError(f"{path}: reading table {table!r} failed ({e})") from None


def _numbers(values, path: Path, table: str, column: str, dtype=np.float64) -> np.ndarray:
    """One column of query rows as an array (None -> NaN for floats); LogError naming table and column.

    SQLite keeps whatever type a row was written with, so a text or blob cell in a numeric
    column reaches here as a str or bytes.
    """
    values = list(values)
    try:
        if dtype is np.float64:
            return np.array([np.nan if v is None else v for v in values], dtype=np.float64).reshape(-1)
        return np.array(values, dtype=dtype).reshape(-1)
    except (TypeError, ValueError, OverflowError):
        pass
    for i, v in enumerate(values):
        try:
            dtype(np.nan if v is None and dtype is np.float64 else v)
        except (TypeError, ValueError, OverflowError):
            shown = repr(v) if len(repr(v)) <= 40 else repr(v)[:37] + "..."
            raise LogError(f"{path}: table {table!r} column {column!r}: row {i} holds {shown}, expected "
                           f"{'a number' if dtype is np.float64 else 'an integer'}") from None
    raise LogError(f"{path}: table {table!r} column {column!r}: not {dtype.__name__} values")  # pragma: no cover


def read_log(path: str | Path, agents: bool = True, frames=None) -> NuPlanLog:
    """Load one log. ``agents=False`` skips lidar_box and traffic lights (enough to find scenarios).

    ``frames``: indices of the frames whose agents and lights are needed (default: all), or a
    callable ``frames(log) -> indices`` evaluated once the frame table is read.
    """
    path = Path(path)
    conn = open_log(path)
    try:
        log_rows = _query(conn, path, "log", "SELECT map_version FROM log")
        if not log_rows or not log_rows[0][0]:
            raise LogError(f"{path}: table 'log' has no row with a map_version")
        map_name = str(log_rows[0][0]).removesuffix(".gpkg")

        n_lidar = _query(conn, path, "lidar", "SELECT COUNT(*) FROM lidar WHERE channel = ?", (LIDAR_CHANNEL,))
        if n_lidar[0][0] == 0:
            raise LogError(f"{path}: table 'lidar' has no {LIDAR_CHANNEL!r} channel")
        rows = _query(conn, path, "lidar_pc", f"""
            SELECT lower(hex(lp.token)), lp.timestamp, lower(hex(lp.scene_token)),
                   ep.x, ep.y, ep.qw, ep.qx, ep.qy, ep.qz, ep.vx, ep.vy, ep.acceleration_x, ep.acceleration_y,
                   ep.token IS NOT NULL
            FROM lidar_pc AS lp
            JOIN lidar AS ld ON ld.token = lp.lidar_token
            LEFT JOIN ego_pose AS ep ON ep.token = lp.ego_pose_token
            WHERE ld.channel = '{LIDAR_CHANNEL}'
            ORDER BY lp.timestamp ASC""")
        if not rows:
            raise LogError(f"{path}: table 'lidar_pc' has no {LIDAR_CHANNEL} frames")
        frame_token = np.array([r[0] for r in rows], dtype=object)
        frame_ts = _numbers((r[1] for r in rows), path, "lidar_pc", "timestamp", np.int64)
        ego = np.stack([_numbers((r[3 + j] for r in rows), path, "ego_pose", c)
                        for j, c in enumerate(REQUIRED_COLUMNS["ego_pose"][1:])], axis=1)
        ego_ok = np.array([bool(r[13]) for r in rows]) & np.isfinite(ego).all(1)
        ego = np.nan_to_num(ego)
        ego_ok &= np.linalg.norm(ego[:, 2:6], axis=1) > 0
        quat = ego[:, 2:6].copy()
        quat[~ego_ok] = (1.0, 0.0, 0.0, 0.0)
        ego_yaw = quaternion_yaw(*quat.T)

        scene_rows = _query(conn, path, "scene", """
            SELECT lower(hex(s.token)), s.name, s.roadblock_ids, ep.x, ep.y, ep.qw, ep.qx, ep.qy, ep.qz
            FROM scene AS s LEFT JOIN ego_pose AS ep ON ep.token = s.goal_ego_pose_token
            ORDER BY s.name ASC""")
        scene_token = np.array([r[0] for r in scene_rows], dtype=object)
        goal = np.full((len(scene_rows), 3), np.nan)
        if scene_rows:
            g = np.stack([_numbers((r[3 + j] for r in scene_rows), path, "ego_pose", f"{c} (scene.goal_ego_pose_token)")
                          for j, c in enumerate(("x", "y", "qw", "qx", "qy", "qz"))], axis=1)
            has = np.isfinite(g).all(1) & (np.linalg.norm(g[:, 2:6], axis=1) > 0)
            goal[has] = np.concatenate([g[has, :2], quaternion_yaw(*g[has, 2:6].T)[:, None]], axis=1)
        scene_index = pd.Index(scene_token)
        frame_scene = scene_index.get_indexer([r[2] for r in rows]).astype(np.int64)

        tag_rows = _query(conn, path, "scenario_tag", "SELECT lower(hex(lidar_pc_token)), type FROM scenario_tag")
        frame_index = pd.Index(frame_token)
        tag_frame = frame_index.get_indexer([r[0] for r in tag_rows]).astype(np.int64)
        tag_type = np.array([str(r[1]) for r in tag_rows], dtype=object)
        keep = (tag_frame >= 0) & np.array([r[1] is not None for r in tag_rows], dtype=bool)
        log = NuPlanLog(
            path=path, name=path.stem, map_name=map_name,
            frame_token=frame_token, frame_ts=frame_ts, frame_scene=frame_scene,
            ego_xy=ego[:, 0:2], ego_yaw=ego_yaw, ego_vel_body=ego[:, 6:8], ego_acc_body=ego[:, 8:10], ego_ok=ego_ok,
            scene_token=scene_token,
            scene_name=np.array([str(r[1]) for r in scene_rows], dtype=object),
            scene_roadblocks=[str(r[2] or "").split() for r in scene_rows],
            scene_goal=goal, tag_frame=tag_frame[keep], tag_type=tag_type[keep],
        )
        if agents:
            if callable(frames):
                frames = frames(log)
            _read_agents_and_lights(conn, path, log, frame_index, frames)
    finally:
        conn.close()
    return log


def _read_agents_and_lights(conn, path: Path, log: NuPlanLog, frame_index: pd.Index, frames) -> None:
    """lidar_box (moving classes only) and traffic_light_status, optionally only for some frames.

    Raw BLOB tokens are matched in pandas (no per-row hex or joins in SQL): this is the
    hot loop of the import, about one Python tuple per box.
    """
    join = ""
    if frames is not None:
        conn.execute("CREATE TEMP TABLE IF NOT EXISTS gc_want (token BLOB PRIMARY KEY)")
        conn.execute("DELETE FROM gc_want")
        conn.executemany("INSERT OR IGNORE INTO gc_want VALUES (?)",
                         ((bytes.fromhex(t),) for t in log.frame_token[np.unique(frames)]))
        join = "JOIN temp.gc_want AS w ON w.token = {col}"
    frame_bytes = pd.Index([bytes.fromhex(t) for t in frame_index])
    cats = ", ".join(f"'{c}'" for c in AGENT_CATEGORIES)
    moving = f"SELECT t.token FROM track AS t JOIN category AS c ON c.token = t.category_token WHERE c.name IN ({cats})"
    track_cat = dict(_query(conn, path, "track", f"""
        SELECT t.token, c.name FROM track AS t JOIN category AS c ON c.token = t.category_token
        WHERE c.name IN ({cats})"""))
    rows = _query(conn, path, "lidar_box", f"""
        SELECT lb.lidar_pc_token, lb.track_token, lb.x, lb.y, lb.yaw, lb.vx, lb.vy, lb.length, lb.width
        FROM lidar_box AS lb {join.format(col="lb.lidar_pc_token")}
        WHERE lb.track_token IN ({moving})""")
    cols = list(zip(*rows)) if rows else [()] * 9
    frame = frame_bytes.get_indexer(pd.Index(cols[0], dtype=object)).astype(np.int64)
    track, uniques = pd.factorize(pd.Index(cols[1], dtype=object))
    track_type = np.array([AGENT_CATEGORIES[track_cat[u]] for u in uniques], dtype=np.int64)
    try:
        vals = np.array(cols[2:], dtype=np.float64).T.reshape(-1, 7)  # None -> NaN
    except (TypeError, ValueError):  # a text or blob cell: name its column
        vals = np.stack([_numbers(c, path, "lidar_box", name) for c, name in
                         zip(cols[2:], ("x", "y", "yaw", "vx", "vy", "length", "width"), strict=True)], axis=1)
    ok = (frame >= 0) & np.isfinite(vals[:, :3]).all(1)
    vals[:, 3:] = np.nan_to_num(vals[:, 3:])
    order = np.flatnonzero(ok)[np.argsort(frame[ok], kind="stable")]
    frame, track, vals = frame[order], track[order].astype(np.int64), vals[order]
    log.agent_frame, log.agent_track, log.agent_type = frame, track, track_type[track]
    log.agent_track_token = np.array([bytes(u).hex() for u in uniques], dtype=object)
    log.agent_xy, log.agent_yaw, log.agent_vel, log.agent_size = vals[:, 0:2], vals[:, 2], vals[:, 3:5], vals[:, 5:7]
    log.agent_offsets = _offsets(frame, len(log.frame_token))

    rows = _query(conn, path, "traffic_light_status", f"""
        SELECT tl.lidar_pc_token, tl.lane_connector_id, tl.status
        FROM traffic_light_status AS tl {join.format(col="tl.lidar_pc_token")}""")
    cols = list(zip(*rows)) if rows else [()] * 3
    lf = frame_bytes.get_indexer(pd.Index(cols[0], dtype=object)).astype(np.int64)
    conn_id = _numbers((-1 if v is None else v for v in cols[1]), path, "traffic_light_status", "lane_connector_id",
                       np.int64)
    status = np.array([LIGHT_CODES.get(str(v).strip().lower(), UNKNOWN) for v in cols[2]], dtype=np.int64)
    order = np.flatnonzero(lf >= 0)[np.argsort(lf[lf >= 0], kind="stable")]
    log.light_frame, log.light_connector, log.light_status = lf[order], conn_id[order], status[order]
    log.light_offsets = _offsets(log.light_frame, len(log.frame_token))
