"""nuPlan vector maps: ``<root>/nuplan-maps-v1.0.json`` + ``<root>/<location>/<version>/map.gpkg``.

What the feature builder needs, in the log's UTM frame (``meta.projectedCoordSystem``):

- lane and lane-connector centrelines (``baseline_paths``), with their roadblock ids;
- the lane graph: a connector leaves its ``exit_lane_fid`` (upstream) and enters its
  ``entry_lane_fid`` (downstream); roadblocks (``lane_groups_polygons``) and roadblock
  connectors (``lane_group_connectors``, ``from_lane_group_fid`` -> ``to_lane_group_fid``);
- crosswalk polygons;
- STRtree spatial indexes for radius queries.

Each map is loaded once per process (``load_map`` caches it, failures included).
"""

from __future__ import annotations

import json
import sqlite3
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely
from shapely import STRtree

from gradcurriculum.scenario.sources.nuplan.gpkg import GpkgError, open_gpkg, read_layer, read_meta, reproject, srs_of

DEFAULT_MAP_VERSION = "nuplan-maps-v1.0"


class MapError(ValueError):
    """A map that is missing from the maps root, or unreadable."""


def _fid(v, what: str = "fid") -> int | None:
    """A ``*_fid`` attribute (int, float NaN, str or None) -> int or None; ValueError naming ``what``."""
    if v is None:
        return None
    try:
        if isinstance(v, float):
            return None if np.isnan(v) else int(v)
        s = v.decode("latin1").strip() if isinstance(v, bytes) else str(v).strip()
        return int(float(s)) if s and s.lower() not in ("nan", "none", "null") else None
    except (ValueError, OverflowError):
        raise ValueError(f"{what} holds {str(v)[:40]!r}, expected an integer fid") from None


@dataclass
class NuPlanMap:
    """Vector map layers of one nuPlan location, in metres (UTM)."""

    name: str
    path: Path
    crs: str
    centerlines: list[np.ndarray]  # (P_i, 2) float64, lanes then lane connectors
    element_id: np.ndarray  # (E,) int: lanes_polygons.fid or lane_connectors.fid
    is_connector: np.ndarray  # (E,) bool
    element_roadblock: np.ndarray  # (E,) int: lane_group_fid or lane_group_connector_fid
    connector_exit_lane: dict[int, int]  # connector fid -> upstream lane fid (exit_lane_fid)
    connector_entry_lane: dict[int, int]  # connector fid -> downstream lane fid (entry_lane_fid)
    roadblock_ids: np.ndarray  # (R,) str: lane_groups_polygons.fid then lane_group_connectors.fid
    roadblock_is_connector: np.ndarray  # (R,) bool
    roadblock_geoms: np.ndarray  # (R,) polygons
    roadblock_connector_from: dict[int, int]
    roadblock_connector_to: dict[int, int]
    crosswalks: list[np.ndarray]  # (P_i, 2) polygon exteriors (closed)
    crosswalk_id: np.ndarray
    _lane_tree: STRtree = field(repr=False, default=None)
    _roadblock_tree: STRtree = field(repr=False, default=None)
    _crosswalk_tree: STRtree = field(repr=False, default=None)
    _interior: dict[tuple[bool, int], list[int]] = field(repr=False, default_factory=dict)
    _index_of: dict[tuple[bool, int], int] = field(repr=False, default_factory=dict)

    def __post_init__(self) -> None:
        self._lane_tree = STRtree([shapely.LineString(c) for c in self.centerlines])
        self._roadblock_tree = STRtree(self.roadblock_geoms)
        self._crosswalk_tree = STRtree([shapely.Polygon(c) for c in self.crosswalks])
        interior = defaultdict(list)
        for i, (conn, rb) in enumerate(zip(self.is_connector, self.element_roadblock, strict=True)):
            interior[(bool(conn), int(rb))].append(i)
        self._interior = dict(interior)
        self._index_of = {(bool(c), int(e)): i for i, (c, e) in enumerate(zip(self.is_connector, self.element_id,
                                                                             strict=True))}

    # --- lane graph -------------------------------------------------------------------
    def outgoing_connectors(self, lane_fid: int) -> list[int]:
        """Connectors that leave ``lane_fid`` (their exit_lane_fid is the lane)."""
        return sorted(c for c, lane in self.connector_exit_lane.items() if lane == lane_fid)

    def incoming_connectors(self, lane_fid: int) -> list[int]:
        """Connectors that enter ``lane_fid`` (their entry_lane_fid is the lane)."""
        return sorted(c for c, lane in self.connector_entry_lane.items() if lane == lane_fid)

    def successor_lanes(self, lane_fid: int) -> list[int]:
        return sorted({self.connector_entry_lane[c] for c in self.outgoing_connectors(lane_fid)})

    def centerline(self, fid: int, connector: bool) -> np.ndarray:
        return self.centerlines[self._index_of[(connector, fid)]]

    # --- radius queries ---------------------------------------------------------------
    def lanes_near(self, xy, radius_m: float) -> np.ndarray:
        """Indices (into ``centerlines``) of lanes and connectors within ``radius_m`` [m] of ``xy``."""
        return np.sort(self._lane_tree.query(shapely.Point(xy), predicate="dwithin", distance=radius_m))

    def crosswalks_near(self, xy, radius_m: float) -> np.ndarray:
        return np.sort(self._crosswalk_tree.query(shapely.Point(xy), predicate="dwithin", distance=radius_m))

    def roadblocks_near(self, xy, radius_m: float) -> set[str]:
        idx = self._roadblock_tree.query(shapely.Point(xy), predicate="dwithin", distance=radius_m)
        return {str(self.roadblock_ids[i]) for i in idx}

    def route_lane_indices(self, route_ids: list[str], xy, radius_m: float) -> list[int]:
        """Centreline indices of the lanes inside the route's roadblocks, as the devkit builds them.

        The route is pruned to its connected part within the radius (the devkit's
        ``prune_route_by_connectivity``); each id is looked up as a roadblock first, then as a
        roadblock connector.
        """
        near = self.roadblocks_near(xy, radius_m)
        pruned: list[str] = []
        started = False
        for rid in route_ids:
            if rid in near:
                pruned.append(rid)
                started = True
            elif started:
                break
        out: list[int] = []
        for rid in pruned:
            try:
                key = int(rid)
            except ValueError:
                continue
            members = self._interior.get((False, key)) or self._interior.get((True, key)) or []
            out.extend(members)
        return out


def map_gpkg_path(maps_root: str | Path, map_name: str, map_version: str = DEFAULT_MAP_VERSION) -> Path:
    """``<root>/<location>/<version>/map.gpkg`` as named by ``<root>/<map_version>.json``."""
    root = Path(maps_root)
    meta_path = root / f"{map_version}.json"
    if not meta_path.is_file():
        raise MapError(f"{meta_path}: maps metadata not found (is {root} a nuPlan maps root?)")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise MapError(f"{meta_path}: not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise MapError(f"{meta_path}: expected a JSON object of map name -> {{'version': ...}}, got "
                       f"{type(meta).__name__}")
    name = map_name.removesuffix(".gpkg")
    if name not in meta:
        raise MapError(f"map {name!r} is not in {meta_path} (it has {sorted(meta)})")
    version = meta[name].get("version") if isinstance(meta[name], dict) else None
    if not version:
        raise MapError(f"{meta_path}: entry {name!r} has no 'version'")
    path = root / name / str(version) / "map.gpkg"
    if not path.is_file():
        raise MapError(f"map {name!r}: {path} not found")
    return path


def read_map(path: str | Path, name: str | None = None) -> NuPlanMap:
    """Read and reproject the layers of one ``map.gpkg``. Raises GpkgError naming file, layer, fid."""
    path = Path(path)
    try:
        return _read_map(path, name)
    except GpkgError:
        raise
    except sqlite3.Error as e:
        raise GpkgError(f"{path}: not a readable GeoPackage ({e})") from None
    except (ValueError, TypeError, KeyError, IndexError, OverflowError) as e:  # a malformed attribute
        raise GpkgError(f"{path}: {e}") from None


def _read_map(path: Path, name: str | None) -> NuPlanMap:
    conn = open_gpkg(path)
    try:
        crs = read_meta(conn, path).get("projectedCoordSystem")
        if not crs:
            raise GpkgError(f"{path}: layer 'meta' has no 'projectedCoordSystem' row")

        def layer(name_, cols, optional=()):
            attrs, geoms, srs_id = read_layer(conn, path, name_, cols, optional)
            try:
                return attrs, reproject(geoms, srs_of(conn, srs_id), crs)
            except Exception as e:  # pyproj CRSError and friends
                if isinstance(e, ImportError):
                    raise
                raise GpkgError(f"{path}: layer {name_!r}: cannot reproject srs {srs_id} to {crs!r} ({e})") from None

        lanes, _ = layer("lanes_polygons", ["fid", "lane_group_fid"])
        conns, conn_geoms = layer("lane_connectors", ["fid", "exit_lane_fid", "entry_lane_fid",
                                                      "lane_group_connector_fid"])
        base, base_geoms = layer("baseline_paths", ["fid", "lane_fid", "lane_connector_fid"])
        rbs, rb_geoms = layer("lane_groups_polygons", ["fid"])
        rbcs, rbc_geoms = layer("lane_group_connectors", ["fid", "from_lane_group_fid", "to_lane_group_fid"])
        cws, cw_geoms = layer("crosswalks", ["fid"])
    finally:
        conn.close()

    lane_path: dict[int, np.ndarray] = {}
    conn_path: dict[int, np.ndarray] = {}
    for lf, cf, g, bfid in zip(base["lane_fid"], base["lane_connector_fid"], base_geoms, base["fid"], strict=True):
        if g.geom_type != "LineString":
            raise GpkgError(f"{path}: layer 'baseline_paths' fid {bfid}: {g.geom_type}, expected LineString")
        xy = shapely.get_coordinates(g)
        if (lf := _fid(lf, f"layer 'baseline_paths' fid {bfid} column 'lane_fid'")) is not None:
            lane_path[lf] = xy
        elif (cf := _fid(cf, f"layer 'baseline_paths' fid {bfid} column 'lane_connector_fid'")) is not None:
            conn_path[cf] = xy

    centerlines, ids, is_conn, rb_of = [], [], [], []
    for fid, group in zip(lanes["fid"], lanes["lane_group_fid"], strict=True):
        fid = int(fid)
        if fid not in lane_path:
            raise GpkgError(f"{path}: layer 'baseline_paths' has no path with lane_fid {fid} (lanes_polygons)")
        centerlines.append(lane_path[fid])
        ids.append(fid)
        is_conn.append(False)
        group = _fid(group, f"layer 'lanes_polygons' fid {fid} column 'lane_group_fid'")
        rb_of.append(group if group is not None else -1)
    exit_lane, entry_lane = {}, {}
    for fid, ex, en, group, g in zip(conns["fid"], conns["exit_lane_fid"], conns["entry_lane_fid"],
                                     conns["lane_group_connector_fid"], conn_geoms, strict=True):
        fid = int(fid)
        xy = conn_path.get(fid)
        if xy is None:  # fall back to the connector's own line geometry
            xy = shapely.get_coordinates(g)
        centerlines.append(xy)
        ids.append(fid)
        is_conn.append(True)
        layer_fid = f"layer 'lane_connectors' fid {fid} column"
        group = _fid(group, f"{layer_fid} 'lane_group_connector_fid'")
        rb_of.append(group if group is not None else -1)
        if (ex := _fid(ex, f"{layer_fid} 'exit_lane_fid'")) is not None:
            exit_lane[fid] = ex
        if (en := _fid(en, f"{layer_fid} 'entry_lane_fid'")) is not None:
            entry_lane[fid] = en
    short = [i for i, c in enumerate(centerlines) if len(c) < 2]
    if short:
        i = short[0]
        raise GpkgError(f"{path}: layer 'baseline_paths': centreline of {'lane connector' if is_conn[i] else 'lane'} "
                        f"{ids[i]} has {len(centerlines[i])} point(s)")

    crosswalks = [shapely.get_coordinates(shapely.get_exterior_ring(g)) for g in cw_geoms]
    for fid, g in zip(cws["fid"], cw_geoms, strict=True):
        if g.geom_type != "Polygon":
            raise GpkgError(f"{path}: layer 'crosswalks' fid {fid}: {g.geom_type}, expected Polygon")
    return NuPlanMap(
        name=name or path.parent.parent.name,
        path=path,
        crs=crs,
        centerlines=centerlines,
        element_id=np.array(ids, dtype=np.int64),
        is_connector=np.array(is_conn, dtype=bool),
        element_roadblock=np.array(rb_of, dtype=np.int64),
        connector_exit_lane=exit_lane,
        connector_entry_lane=entry_lane,
        roadblock_ids=np.array([str(int(f)) for f in rbs["fid"]] + [str(int(f)) for f in rbcs["fid"]], dtype=object),
        roadblock_is_connector=np.array([False] * len(rbs["fid"]) + [True] * len(rbcs["fid"])),
        roadblock_geoms=np.concatenate([rb_geoms, rbc_geoms]).astype(object),
        roadblock_connector_from=dict(zip(rbcs["fid"].tolist(), map(_fid, rbcs["from_lane_group_fid"]), strict=True)),
        roadblock_connector_to=dict(zip(rbcs["fid"].tolist(), map(_fid, rbcs["to_lane_group_fid"]), strict=True)),
        crosswalks=crosswalks,
        crosswalk_id=np.array(cws["fid"], dtype=np.int64),
    )


_CACHE: dict[tuple[str, str, str], NuPlanMap | Exception] = {}


def load_map(maps_root: str | Path, map_name: str, map_version: str = DEFAULT_MAP_VERSION) -> NuPlanMap:
    """The map of ``map_name`` (a ``log.map_version`` value), loaded once per process and cached."""
    key = (str(Path(maps_root).resolve()), map_version, map_name.removesuffix(".gpkg"))
    hit = _CACHE.get(key)
    if hit is None:
        try:
            hit = read_map(map_gpkg_path(maps_root, map_name, map_version), key[2])
        except (MapError, GpkgError) as e:
            hit = e
        _CACHE[key] = hit
    if isinstance(hit, Exception):
        raise hit
    return hit


def clear_map_cache() -> None:
    _CACHE.clear()
