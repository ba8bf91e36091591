"""Synthetic nuPlan files with the real schema, written by the tests themselves.

A straight two-lane road on the Las Vegas Strip (UTM 11N, EPSG:32611), rotated by ``PHI``
about ``ORIGIN``; positions are given in road coordinates (s along the road, d to the left)
and mapped to UTM by ``to_utm``. The map is stored like nuPlan's: a GeoPackage in
EPSG:4326 (lon/lat) with a ``meta`` table naming the UTM projected system, geometry blobs
with the GP header in both byte orders, with and without envelopes, some with Z.

Map (road coordinates, metres)::

    roadblock 10: lanes 100 (d=0), 101 (d=3.5), s -150..50
    roadblock connector 20 (10 -> 11): connectors 200 (100 -> 102), 201 (101 -> 103), s 50..70
    roadblock 11: lanes 102 (d=0), 103 (d=3.5), s 70..300
    roadblock 12: lane 104 across the road at s=60, d -150..-10 (off the route)
    roadblock connector 21 (12 -> 11): connector 202 (104 -> 102)
    crosswalks 300 (s 56..60, d -3..7) and 301 (s 400..404, far away)

Log: 20 Hz lidar_pc frames, ``scene_frames`` per scene; ego on a gentle sine around lane
100 at 5 m/s; agents on known paths (see ``AGENTS``); static objects that must be dropped;
tags, traffic lights, scenes with roadblock ids and goals (scene 4 has none).
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely

ORIGIN = np.array([664_400.0, 3_997_600.0])  # UTM 11N, Las Vegas Strip
PHI = 0.6  # [rad] road direction in the global frame
UTM = "epsg:32611"
MAP_NAME = "us-nv-las-vegas-strip"
MAP_VERSION_DIR = "9.15.1915"
T0_US = 1_620_000_000_000_000
FRAME_US = 50_000  # 20 Hz
EGO_POSE_TS_OFFSET_US = 333  # ego_pose.timestamp != lidar_pc.timestamp, as in the devkit's test DB
EGO_SPEED, EGO_A, EGO_W, EGO_S0 = 5.0, 0.5, 0.4, -40.0
ROUTE = "10 20 11"

FWD = np.array([np.cos(PHI), np.sin(PHI)])
LEFT = np.array([-np.sin(PHI), np.cos(PHI)])


def to_utm(s, d) -> np.ndarray:
    """Road coordinates -> UTM metres; broadcasts, returns (..., 2)."""
    s, d = np.broadcast_arrays(np.asarray(s, np.float64), np.asarray(d, np.float64))
    return ORIGIN + s[..., None] * FWD + d[..., None] * LEFT


# --- ego and agents on known paths -----------------------------------------------------
def ego_state(t: np.ndarray) -> dict[str, np.ndarray]:
    """Ego rear axle at log time ``t`` [s]: global xy, heading, body-frame velocity and acceleration."""
    t = np.asarray(t, np.float64)
    s = EGO_S0 + EGO_SPEED * t
    d = EGO_A * np.sin(EGO_W * t)
    vs, vd = np.full_like(t, EGO_SPEED), EGO_A * EGO_W * np.cos(EGO_W * t)
    a_s, a_d = np.zeros_like(t), -EGO_A * EGO_W**2 * np.sin(EGO_W * t)
    h_road = np.arctan2(vd, vs)
    c, sn = np.cos(h_road), np.sin(h_road)
    return {
        "xy": to_utm(s, d),
        "heading": PHI + h_road,
        "vel_body": np.stack([np.hypot(vs, vd), np.zeros_like(t)], -1),
        "acc_body": np.stack([c * a_s + sn * a_d, -sn * a_s + c * a_d], -1),
    }


@dataclass(frozen=True)
class AgentPath:
    name: str
    category: str
    s0: float
    d0: float
    vs: float  # [m/s] along the road
    vd: float  # [m/s] across
    t_from: float  # [s] first observed
    t_to: float  # [s] last observed
    length: float
    width: float

    def xy(self, t):
        t = np.asarray(t, np.float64)
        return to_utm(self.s0 + self.vs * t, self.d0 + self.vd * t)

    @property
    def heading(self) -> float:
        return PHI + float(np.arctan2(self.vd, self.vs))

    @property
    def velocity(self) -> np.ndarray:
        return self.vs * FWD + self.vd * LEFT

    def observed(self, t):
        t = np.asarray(t, np.float64)
        return (t >= self.t_from - 1e-9) & (t <= self.t_to + 1e-9)


AGENTS = (
    AgentPath("A", "vehicle", -30.0, 3.5, 6.0, 0.0, 0.0, 1e9, 4.8, 2.0),  # next lane, whole log
    AgentPath("B", "vehicle", -10.0, 0.0, 4.0, 0.0, 6.0, 1e9, 4.5, 1.9),  # ahead, appears at 6 s
    AgentPath("P", "pedestrian", 58.0, -6.2, 0.0, 0.8, 4.0, 16.0, 0.6, 0.6),  # crossing, 4..16 s
    AgentPath("C", "bicycle", -20.0, -2.5, 3.0, 0.0, 0.0, 1e9, 1.8, 0.7),  # on the shoulder
    AgentPath("D", "vehicle", -60.0, 0.0, 5.5, 0.0, 0.0, 14.0, 4.2, 1.8),  # behind, leaves at 14 s
)
STATIC = (("traffic_cone", 0.0, -2.0), ("barrier", 20.0, -2.2), ("generic_object", 40.0, -2.0))


def parked_agents(n: int) -> tuple[AgentPath, ...]:
    """``n`` parked vehicles on the far side, far from the ego (for the 20-agent cap and benchmarks)."""
    return tuple(AgentPath(f"X{i}", "vehicle", 150.0 + 8.0 * i, 8.0, 0.0, 0.0, 0.0, 1e9, 4.5, 1.9) for i in range(n))


# --- tokens ------------------------------------------------------------------------------
def token(log_name: str, table: str, i: int) -> bytes:
    """A deterministic 8-byte token, unique per log, table and index."""
    return hashlib.blake2b(f"{log_name}/{table}/{i}".encode(), digest_size=8).digest()


# --- log database ------------------------------------------------------------------------
LOG_DDL = """
CREATE TABLE log (token BLOB NOT NULL, vehicle_name VARCHAR(64), date VARCHAR(64), timestamp INTEGER,
    logfile VARCHAR(64), location VARCHAR(64), map_version VARCHAR(64), PRIMARY KEY (token));
CREATE TABLE ego_pose (token BLOB NOT NULL, timestamp INTEGER, x FLOAT, y FLOAT, z FLOAT, qw FLOAT, qx FLOAT,
    qy FLOAT, qz FLOAT, vx FLOAT, vy FLOAT, vz FLOAT, acceleration_x FLOAT, acceleration_y FLOAT,
    acceleration_z FLOAT, angular_rate_x FLOAT, angular_rate_y FLOAT, angular_rate_z FLOAT, epsg INTEGER,
    log_token BLOB NOT NULL, PRIMARY KEY (token), FOREIGN KEY(log_token) REFERENCES log (token));
CREATE TABLE lidar (token BLOB NOT NULL, log_token BLOB NOT NULL, channel VARCHAR(64), model VARCHAR(64),
    translation BLOB, rotation BLOB, PRIMARY KEY (token), FOREIGN KEY(log_token) REFERENCES log (token));
CREATE TABLE camera (token BLOB NOT NULL, log_token BLOB NOT NULL, channel VARCHAR(64), model VARCHAR(64),
    translation BLOB, rotation BLOB, intrinsic BLOB, distortion BLOB, width FLOAT, height FLOAT,
    PRIMARY KEY (token), FOREIGN KEY(log_token) REFERENCES log (token));
CREATE TABLE scene (token BLOB NOT NULL, log_token BLOB NOT NULL, name TEXT, goal_ego_pose_token BLOB,
    roadblock_ids TEXT, PRIMARY KEY (token), FOREIGN KEY(log_token) REFERENCES log (token),
    FOREIGN KEY(goal_ego_pose_token) REFERENCES ego_pose (token));
CREATE TABLE lidar_pc (token BLOB NOT NULL, next_token BLOB, prev_token BLOB, ego_pose_token BLOB NOT NULL,
    lidar_token BLOB NOT NULL, scene_token BLOB, filename VARCHAR(128), timestamp INTEGER, PRIMARY KEY (token),
    FOREIGN KEY(ego_pose_token) REFERENCES ego_pose (token), FOREIGN KEY(lidar_token) REFERENCES lidar (token),
    FOREIGN KEY(scene_token) REFERENCES scene (token));
CREATE TABLE image (token BLOB NOT NULL, next_token BLOB, prev_token BLOB, ego_pose_token BLOB NOT NULL,
    camera_token BLOB NOT NULL, filename_jpg VARCHAR(128), timestamp INTEGER, PRIMARY KEY (token));
CREATE TABLE category (token BLOB NOT NULL, name VARCHAR(64), description TEXT, PRIMARY KEY (token));
CREATE TABLE track (token BLOB NOT NULL, category_token BLOB NOT NULL, width FLOAT, length FLOAT, height FLOAT,
    PRIMARY KEY (token), FOREIGN KEY(category_token) REFERENCES category (token));
CREATE TABLE lidar_box (token BLOB NOT NULL, lidar_pc_token BLOB NOT NULL, track_token BLOB, next_token BLOB,
    prev_token BLOB, x FLOAT, y FLOAT, z FLOAT, width FLOAT, length FLOAT, height FLOAT, vx FLOAT, vy FLOAT,
    vz FLOAT, yaw FLOAT, confidence FLOAT, PRIMARY KEY (token),
    FOREIGN KEY(lidar_pc_token) REFERENCES lidar_pc (token), FOREIGN KEY(track_token) REFERENCES track (token));
CREATE TABLE scenario_tag (token BLOB NOT NULL, lidar_pc_token BLOB NOT NULL, type TEXT, agent_track_token BLOB,
    PRIMARY KEY (token), FOREIGN KEY(lidar_pc_token) REFERENCES lidar_pc (token));
CREATE TABLE traffic_light_status (token BLOB NOT NULL, lidar_pc_token BLOB NOT NULL, lane_connector_id INTEGER,
    status VARCHAR(8), PRIMARY KEY (token), FOREIGN KEY(lidar_pc_token) REFERENCES lidar_pc (token));
"""
CATEGORIES = ("vehicle", "bicycle", "pedestrian", "traffic_cone", "barrier", "czone_sign", "generic_object")

# (frame, type): tags of the default log. Valid scenes (8 scenes of 80 frames) are 2..5, i.e.
# frames 160..479; scene 4 (frames 320..399) has no goal.
DEFAULT_TAGS = (
    (100, "following_lane_with_lead"),  # scene 1: dropped (first two scenes)
    (200, "following_lane_with_lead"),
    (200, "near_multiple_vehicles"),  # same frame: MAX(type) wins
    (240, "changing_lane"),
    (300, "following_lane_with_lead"),
    (360, "high_magnitude_speed"),  # scene 4: no goal
    (400, "stationary"),  # not a GameFormer type
    (440, "low_magnitude_speed"),
    (600, "changing_lane"),  # scene 7: dropped (last two scenes)
)


def light_rows(t: float) -> list[tuple[int, str]]:
    """(lane_connector_id, status) rows at log time ``t`` [s]."""
    return [(200, "green"), (201, "red"), (202, "red" if t < 15.0 else "green"), (999, "unknown")]


@dataclass
class LogSpec:
    name: str = "2021.05.12.22.00.38_veh-35_01008_01518"
    map_version: str = MAP_NAME
    n_scenes: int = 8
    scene_frames: int = 80
    tags: tuple = DEFAULT_TAGS
    n_parked: int = 0
    no_goal_scenes: tuple = (4,)
    tag_every: int | None = None  # benchmarks: tag every N frames with rotating GameFormer types

    @property
    def n_frames(self) -> int:
        return self.n_scenes * self.scene_frames


def frame_time(i) -> np.ndarray:
    """Log time [s] of frame ``i`` (frame 0 at t = 0)."""
    return np.asarray(i, np.float64) * FRAME_US * 1e-6


def write_log_db(path: str | Path, spec: LogSpec | None = None) -> Path:
    """A ``.db`` with the nuPlan schema following ``spec``; returns the path."""
    spec = spec or LogSpec()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)
    conn = sqlite3.connect(path)
    conn.executescript(LOG_DDL)
    tk = lambda table, i: token(spec.name, table, i)  # noqa: E731
    log_tok = tk("log", 0)
    conn.execute("INSERT INTO log VALUES (?,?,?,?,?,?,?)",
                 (log_tok, "veh-35", "2021-05-12", T0_US, spec.name, "las_vegas", spec.map_version))
    lidar_tok = tk("lidar", 0)
    conn.execute("INSERT INTO lidar VALUES (?,?,?,?,?,?)",
                 (lidar_tok, log_tok, "MergedPointCloud", "merged", None, None))
    cats = {c: tk("category", i) for i, c in enumerate(CATEGORIES)}
    conn.executemany("INSERT INTO category VALUES (?,?,?)", [(v, k, k) for k, v in cats.items()])

    n = spec.n_frames
    t = frame_time(np.arange(n))
    ts = T0_US + np.arange(n, dtype=np.int64) * FRAME_US
    ego = ego_state(t)
    half = ego["heading"] / 2.0
    ego_rows = [
        (tk("ego_pose", i), int(ts[i]) + EGO_POSE_TS_OFFSET_US, float(ego["xy"][i, 0]), float(ego["xy"][i, 1]), 0.0,
         float(np.cos(half[i])), 0.0, 0.0, float(np.sin(half[i])),
         float(ego["vel_body"][i, 0]), float(ego["vel_body"][i, 1]), 0.0,
         float(ego["acc_body"][i, 0]), float(ego["acc_body"][i, 1]), 0.0, 0.0, 0.0, 0.0, 32611, log_tok)
        for i in range(n)
    ]
    conn.executemany(f"INSERT INTO ego_pose VALUES ({','.join('?' * 20)})", ego_rows)

    # Scenes inserted in reverse name order (the reader must order by name).
    scene_rows = []
    for k in reversed(range(spec.n_scenes)):
        last = (k + 1) * spec.scene_frames - 1
        goal = None if k in spec.no_goal_scenes else tk("ego_pose", last)
        scene_rows.append((tk("scene", k), log_tok, f"scene-{k:04d}", goal, ROUTE))
    conn.executemany("INSERT INTO scene VALUES (?,?,?,?,?)", scene_rows)

    # lidar_pc rows in a permuted order (the reader must order by timestamp).
    perm = np.random.default_rng(0).permutation(n)
    lp_rows = [
        (tk("lidar_pc", i), tk("lidar_pc", i + 1) if i + 1 < n else None, tk("lidar_pc", i - 1) if i else None,
         tk("ego_pose", i), lidar_tok, tk("scene", i // spec.scene_frames),
         f"{spec.name}/MergedPointCloud/{i:016x}.pcd", int(ts[i]))
        for i in perm.tolist()
    ]
    conn.executemany("INSERT INTO lidar_pc VALUES (?,?,?,?,?,?,?,?)", lp_rows)

    # Agents and static objects.
    agents = AGENTS + parked_agents(spec.n_parked)
    tracks, boxes = [], []
    for a_i, a in enumerate(agents):
        tr = tk("track", a_i)
        tracks.append((tr, cats[a.category], a.width, a.length, 1.5))
        frames = np.flatnonzero(a.observed(t))
        xy = a.xy(t[frames])
        v = a.velocity
        for j, f in enumerate(frames.tolist()):
            boxes.append((tk("lidar_box", len(boxes)), tk("lidar_pc", f), tr, None, None, float(xy[j, 0]),
                          float(xy[j, 1]), 0.5, a.width, a.length, 1.5, float(v[0]), float(v[1]), 0.0, a.heading, 0.9))
    for s_i, (cat, s, d) in enumerate(STATIC):
        tr = tk("track", 10_000 + s_i)
        tracks.append((tr, cats[cat], 0.5, 0.5, 1.0))
        xy = to_utm(s, d)
        for f in range(n):
            boxes.append((tk("lidar_box", len(boxes)), tk("lidar_pc", f), tr, None, None, float(xy[0]), float(xy[1]),
                          0.3, 0.5, 0.5, 1.0, 0.0, 0.0, 0.0, PHI, 0.9))
    conn.executemany("INSERT INTO track VALUES (?,?,?,?,?)", tracks)
    conn.executemany(f"INSERT INTO lidar_box VALUES ({','.join('?' * 16)})", boxes)

    tags = list(spec.tags)
    if spec.tag_every:
        from gradcurriculum.scenario.sources.nuplan.selection import GAMEFORMER14

        tags = [(f, GAMEFORMER14[k % len(GAMEFORMER14)])
                for k, f in enumerate(range(spec.scene_frames * 2, n - spec.scene_frames * 2, spec.tag_every))]
    conn.executemany("INSERT INTO scenario_tag VALUES (?,?,?,?)",
                     [(tk("scenario_tag", i), tk("lidar_pc", f), ty, None) for i, (f, ty) in enumerate(tags)])
    lights = [(tk("traffic_light_status", len_i), tk("lidar_pc", f), c, st)
              for len_i, (f, c, st) in enumerate((f, c, st) for f in range(n) for c, st in light_rows(t[f]))]
    conn.executemany("INSERT INTO traffic_light_status VALUES (?,?,?,?)", lights)
    conn.commit()
    conn.close()
    return path


# --- map GeoPackage ----------------------------------------------------------------------
def _line(s0, s1, d0, d1, n) -> np.ndarray:
    return to_utm(np.linspace(s0, s1, n), np.linspace(d0, d1, n))


def _rect(s0, s1, d0, d1) -> shapely.Polygon:
    return shapely.Polygon(to_utm([s0, s1, s1, s0], [d0, d0, d1, d1]))


def map_elements() -> dict:
    """The fixture map in UTM: centrelines, polygons and graph attributes."""
    lanes = {  # fid: (lane_group_fid, centreline)
        100: (10, _line(-150, 50, 0, 0, 21)),
        101: (10, _line(-150, 50, 3.5, 3.5, 21)),
        102: (11, _line(70, 300, 0, 0, 24)),
        103: (11, _line(70, 300, 3.5, 3.5, 24)),
        104: (12, to_utm(np.full(15, 60.0), np.linspace(-150, -10, 15))),
    }
    connectors = {  # fid: (exit_lane_fid, entry_lane_fid, lane_group_connector_fid, centreline)
        200: (100, 102, 20, _line(50, 70, 0, 0, 5)),
        201: (101, 103, 20, _line(50, 70, 3.5, 3.5, 5)),
        202: (104, 102, 21, to_utm([60, 61, 63, 66, 70], [-10, -6, -3, -1, 0])),
    }
    roadblocks = {10: _rect(-150, 50, -1.75, 5.25), 11: _rect(70, 300, -1.75, 5.25), 12: _rect(58.25, 61.75, -150, -10)}
    roadblock_connectors = {  # fid: (from, to, polygon)
        20: (10, 11, _rect(50, 70, -1.75, 5.25)),
        21: (12, 11, shapely.Polygon(to_utm([58.25, 61.75, 70, 70], [-10, -10, -1.75, 1.75]))),
    }
    crosswalks = {300: _rect(56, 60, -3, 7), 301: _rect(400, 404, -3, 7)}
    return {"lanes": lanes, "connectors": connectors, "roadblocks": roadblocks,
            "roadblock_connectors": roadblock_connectors, "crosswalks": crosswalks}


def gpkg_blob(geom_lonlat: shapely.Geometry, srs_id: int, little_endian: bool, envelope: int, z: bool = False) -> bytes:
    """GeoPackage binary: 'GP', version 0, flags, srs_id, envelope (code 0, 1 or 2), WKB."""
    order = "<" if little_endian else ">"
    flags = (1 if little_endian else 0) | (envelope << 1)
    head = b"GP" + bytes([0, flags]) + struct.pack(order + "i", srs_id)
    xmin, ymin, xmax, ymax = shapely.bounds(geom_lonlat)
    if envelope == 1:
        head += struct.pack(order + "4d", xmin, xmax, ymin, ymax)
    elif envelope == 2:
        head += struct.pack(order + "6d", xmin, xmax, ymin, ymax, 0.0, 0.0)
    if z:
        geom_lonlat = shapely.force_3d(geom_lonlat, 0.0)
    wkb = shapely.to_wkb(geom_lonlat, byte_order=1 if little_endian else 0, output_dimension=3 if z else 2)
    return head + wkb


def _to_lonlat(geoms: list) -> list:
    from pyproj import Transformer

    tr = Transformer.from_crs(UTM, "EPSG:4326", always_xy=True)
    return list(shapely.transform(np.array(geoms, dtype=object),
                                  lambda xy: np.column_stack(tr.transform(xy[:, 0], xy[:, 1]))))


def write_map_gpkg(path: str | Path, corrupt: tuple[str, int] | None = None, projected: str = UTM) -> Path:
    """A ``map.gpkg`` in EPSG:4326 with the layers the reader uses (and their real companions).

    ``corrupt = (layer, fid)`` truncates that feature's WKB.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)
    el = map_elements()
    conn = sqlite3.connect(path)
    conn.executescript("""
        CREATE TABLE gpkg_spatial_ref_sys (srs_name TEXT NOT NULL, srs_id INTEGER PRIMARY KEY,
            organization TEXT NOT NULL, organization_coordsys_id INTEGER NOT NULL, definition TEXT NOT NULL,
            description TEXT);
        CREATE TABLE gpkg_contents (table_name TEXT NOT NULL PRIMARY KEY, data_type TEXT NOT NULL,
            identifier TEXT UNIQUE, description TEXT DEFAULT '', last_change DATETIME, min_x DOUBLE, min_y DOUBLE,
            max_x DOUBLE, max_y DOUBLE, srs_id INTEGER);
        CREATE TABLE gpkg_geometry_columns (table_name TEXT NOT NULL, column_name TEXT NOT NULL,
            geometry_type_name TEXT NOT NULL, srs_id INTEGER NOT NULL, z TINYINT NOT NULL, m TINYINT NOT NULL,
            CONSTRAINT pk_geom_cols PRIMARY KEY (table_name, column_name));
        CREATE TABLE meta (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, key TEXT, value TEXT);
    """)
    conn.executemany("INSERT INTO gpkg_spatial_ref_sys VALUES (?,?,?,?,?,?)", [
        ("Undefined cartesian SRS", -1, "NONE", -1, "undefined", None),
        ("Undefined geographic SRS", 0, "NONE", 0, "undefined", None),
        ("WGS 84 geodetic", 4326, "EPSG", 4326, 'GEOGCS["WGS 84",DATUM["WGS_1984"]]', "longitude/latitude"),
    ])
    conn.execute("INSERT INTO gpkg_contents (table_name, data_type, identifier) VALUES ('meta', 'attributes', 'meta')")
    conn.executemany("INSERT INTO meta (key, value) VALUES (?, ?)",
                     [("projectedCoordSystem", projected), ("geographicCoordSystem", "epsg:4326")])

    styles = [(True, 1, False), (False, 0, False), (True, 0, True), (False, 2, True), (True, 2, False)]
    counter = iter(range(10**6))

    def layer(name: str, gtype: str, columns: str, rows: list[tuple[int, shapely.Geometry, tuple]]):
        conn.execute(f"CREATE TABLE {name} (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, geom {gtype}, {columns})")
        conn.execute("INSERT INTO gpkg_contents (table_name, data_type, identifier, srs_id) VALUES (?, 'features', ?,"
                     " 4326)", (name, name))
        conn.execute("INSERT INTO gpkg_geometry_columns VALUES (?, 'geom', ?, 4326, 0, 0)", (name, gtype))
        lonlat = _to_lonlat([g for _, g, _ in rows])
        ncols = len(columns.split(","))
        for (fid, _, attrs), g in zip(rows, lonlat, strict=True):
            le, env, z = styles[next(counter) % len(styles)]
            blob = gpkg_blob(g, 4326, le, env, z)
            if corrupt == (name, fid):
                blob = blob[: len(blob) - 12]
            conn.execute(f"INSERT INTO {name} VALUES ({','.join('?' * (2 + ncols))})", (fid, blob, *attrs))

    lane_rows = []
    for fid, (group, line) in el["lanes"].items():
        poly = shapely.LineString(line).buffer(1.75, cap_style="flat")
        lane_rows.append((fid, poly, (group, fid, 0 if fid in (100, 102, 104) else 1, 13.4)))
    layer("lanes_polygons", "POLYGON", "lane_group_fid INTEGER, lane_fid INTEGER, lane_index INTEGER, "
          "speed_limit_mps REAL", lane_rows)
    layer("lane_connectors", "LINESTRING", "exit_lane_group_fid INTEGER, exit_lane_fid INTEGER, "
          "entry_lane_group_fid INTEGER, lane_group_connector_fid INTEGER, entry_lane_fid INTEGER, "
          "traffic_light_stop_line_fids TEXT, speed_limit_mps REAL",
          [(fid, shapely.LineString(line), (el["lanes"][ex][0], ex, el["lanes"][en][0], rbc, en, "", 13.4))
           for fid, (ex, en, rbc, line) in el["connectors"].items()])
    base_rows = [(1000 + fid, shapely.LineString(line), (fid, None, None)) for fid, (_, line) in el["lanes"].items()]
    base_rows += [(2000 + fid, shapely.LineString(line), (None, fid, None))
                  for fid, (_, _, _, line) in el["connectors"].items()]
    layer("baseline_paths", "LINESTRING", "lane_fid INTEGER, lane_connector_fid INTEGER, path_type_fid INTEGER",
          base_rows)
    layer("lane_groups_polygons", "POLYGON", "creator_id INTEGER",
          [(fid, poly, (1,)) for fid, poly in el["roadblocks"].items()])
    layer("lane_group_connectors", "POLYGON", "intersection_fid INTEGER, from_lane_group_fid INTEGER, "
          "to_lane_group_fid INTEGER", [(fid, poly, (None, a, b)) for fid, (a, b, poly) in
                                        el["roadblock_connectors"].items()])
    layer("crosswalks", "POLYGON", "is_marked INTEGER", [(fid, poly, (1,)) for fid, poly in el["crosswalks"].items()])
    conn.commit()
    conn.close()
    return path


def write_maps_root(root: str | Path, corrupt: tuple[str, int] | None = None) -> Path:
    """``<root>/nuplan-maps-v1.0.json`` and ``<root>/us-nv-las-vegas-strip/9.15.1915/map.gpkg``."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    (root / "nuplan-maps-v1.0.json").write_text(json.dumps({
        MAP_NAME: {"version": MAP_VERSION_DIR, "layers": {}},
        "us-ma-boston": {"version": "9.12.1817", "layers": {}},  # listed but not on disk
    }))
    write_map_gpkg(root / MAP_NAME / MAP_VERSION_DIR / "map.gpkg", corrupt=corrupt)
    return root
