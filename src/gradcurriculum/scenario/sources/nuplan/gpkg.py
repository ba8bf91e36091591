"""GeoPackage vector layers read with sqlite3: geometry blobs (GP header + WKB) and reprojection.

A GeoPackage geometry blob is (OGC GeoPackage 1.x, requirement 19)::

    'GP' | version:u8 | flags:u8 | srs_id:i32 | envelope:f64[0|4|6|8] | WKB

``flags`` bit 0 is the header byte order (1 = little endian), bits 1-3 the envelope
code (0: none, 1: xy, 2: xyz, 3: xym, 4: xyzm), bit 4 "empty", bit 5 "extended". The WKB
carries its own byte order, so both orders and both header orders are handled. Layers are
reprojected from their stored SRS (EPSG:4326 lon/lat in nuPlan) to the map's
``meta.projectedCoordSystem`` (a UTM zone) with pyproj, all coordinates of a layer at once.
"""

from __future__ import annotations

import sqlite3
import struct
from pathlib import Path

import numpy as np
import shapely

_ENVELOPE_BYTES = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}


class GpkgError(ValueError):
    """A GeoPackage that is unreadable or does not hold the expected layers, columns or blobs."""


def parse_gpkg_header(blob: bytes) -> tuple[int, bool, int]:
    """(srs_id, empty, offset of the WKB) of one GeoPackage geometry blob; ValueError if malformed."""
    if blob is None or len(blob) < 8:
        raise ValueError(f"blob of {0 if blob is None else len(blob)} bytes is shorter than a GeoPackage header")
    if blob[:2] != b"GP":
        raise ValueError(f"bad magic {bytes(blob[:2])!r} (expected b'GP')")
    if blob[2] != 0:
        raise ValueError(f"unsupported GeoPackage binary version {blob[2]}")
    flags = blob[3]
    if flags & 0x20:
        raise ValueError("ExtendedGeoPackageBinary is not supported")
    code = (flags >> 1) & 0x7
    if code not in _ENVELOPE_BYTES:
        raise ValueError(f"invalid envelope code {code}")
    srs_id = struct.unpack("<i" if flags & 1 else ">i", bytes(blob[4:8]))[0]
    offset = 8 + _ENVELOPE_BYTES[code]
    if len(blob) < offset + 5:  # byte order + geometry type at least
        raise ValueError(f"blob of {len(blob)} bytes ends inside the header/envelope (WKB starts at {offset})")
    return srs_id, bool(flags & 0x10), offset


def parse_gpkg_geom(blob: bytes) -> tuple[int, bool, shapely.Geometry]:
    """One blob -> (srs_id, empty, shapely geometry). Raises ValueError on a corrupt blob."""
    srs_id, empty, offset = parse_gpkg_header(blob)
    try:
        geom = shapely.from_wkb(bytes(blob[offset:]))
    except shapely.errors.GEOSException as e:
        raise ValueError(f"corrupt WKB ({e})") from None
    return srs_id, empty, geom


def open_gpkg(path: str | Path) -> sqlite3.Connection:
    path = Path(path)
    if not path.is_file():
        raise GpkgError(f"{path}: GeoPackage file not found")
    try:
        conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        conn.execute("SELECT 1 FROM sqlite_master LIMIT 1").fetchall()
    except sqlite3.DatabaseError as e:
        raise GpkgError(f"{path}: not a readable GeoPackage / SQLite file ({e})") from None
    return conn


def table_columns(conn: sqlite3.Connection, table: str) -> list[str]:
    return [r[1] for r in conn.execute(f'PRAGMA table_info("{table}")').fetchall()]


def read_meta(conn: sqlite3.Connection, path: Path) -> dict[str, str]:
    """The ``meta`` key/value table (``projectedCoordSystem`` etc.)."""
    cols = table_columns(conn, "meta")
    if not cols:
        raise GpkgError(f"{path}: layer 'meta' is missing (needed for projectedCoordSystem)")
    if "key" not in cols or "value" not in cols:
        raise GpkgError(f"{path}: layer 'meta' has columns {cols}, expected 'key' and 'value'")
    return {str(k): str(v) for k, v in conn.execute('SELECT "key", "value" FROM meta').fetchall()}


def srs_of(conn: sqlite3.Connection, srs_id: int) -> str:
    """A CRS string pyproj understands for a ``gpkg_spatial_ref_sys`` id."""
    row = conn.execute(
        "SELECT organization, organization_coordsys_id, definition FROM gpkg_spatial_ref_sys WHERE srs_id = ?",
        (srs_id,),
    ).fetchone()
    if row is None:
        return f"EPSG:{srs_id}"
    org, code, definition = row
    if org and str(org).upper() == "EPSG" and code is not None:
        return f"EPSG:{int(code)}"
    return str(definition) if definition and str(definition).lower() != "undefined" else f"EPSG:{srs_id}"


def read_layer(
    conn: sqlite3.Connection, path: Path, layer: str, columns: list[str], optional: tuple[str, ...] = ()
) -> tuple[dict[str, np.ndarray], np.ndarray, int]:
    """Attributes and geometries of one vector layer.

    Returns ({column: values} with 'fid' always present, (n,) array of shapely geometries
    in the stored CRS, srs_id). Errors name the file, the layer, the column and the fid.
    """
    row = conn.execute(
        "SELECT column_name, srs_id FROM gpkg_geometry_columns WHERE table_name = ?", (layer,)
    ).fetchone()
    have = table_columns(conn, layer)
    if not have:
        raise GpkgError(f"{path}: layer {layer!r} is missing")
    if row is None:
        raise GpkgError(f"{path}: layer {layer!r} has no entry in gpkg_geometry_columns")
    geom_col, srs_id = row[0], int(row[1])
    pk = next((r[1] for r in conn.execute(f'PRAGMA table_info("{layer}")') if r[5] == 1), "fid")
    missing = [c for c in [geom_col, *columns] if c not in have and c != "fid"]
    if missing:
        raise GpkgError(f"{path}: layer {layer!r} lacks columns {missing} (has {have})")
    wanted = [c for c in columns if c != "fid"] + [c for c in optional if c in have]
    select = ", ".join([f'"{pk}"', f'"{geom_col}"', *[f'"{c}"' for c in wanted]])
    rows = conn.execute(f'SELECT {select} FROM "{layer}" ORDER BY "{pk}"').fetchall()
    fids = np.array([r[0] for r in rows], dtype=np.int64)
    attrs: dict[str, np.ndarray] = {"fid": fids}
    for j, c in enumerate(wanted):
        attrs[c] = np.array([r[2 + j] for r in rows], dtype=object)
    wkb = []
    for fid, r in zip(fids, rows, strict=True):
        try:
            blob_srs, empty, offset = parse_gpkg_header(r[1])
        except ValueError as e:
            raise GpkgError(f"{path}: layer {layer!r} fid {fid}: corrupt geometry blob ({e})") from None
        wkb.append(bytes(r[1][offset:]))
    try:
        geoms = shapely.from_wkb(np.array(wkb, dtype=object)) if wkb else np.zeros(0, dtype=object)
    except shapely.errors.GEOSException:
        for fid, w in zip(fids, wkb, strict=True):  # find the offender for the message
            try:
                shapely.from_wkb(w)
            except shapely.errors.GEOSException as e:
                raise GpkgError(f"{path}: layer {layer!r} fid {fid}: corrupt geometry blob (WKB: {e})") from None
        raise
    bad = np.flatnonzero(shapely.is_missing(geoms) | shapely.is_empty(geoms))
    if bad.size:
        raise GpkgError(f"{path}: layer {layer!r} fid {fids[bad[0]]}: empty or missing geometry")
    return attrs, shapely.force_2d(geoms), srs_id


def require_pyproj():
    """The pyproj module, or an ImportError that says how to install it."""
    try:
        import pyproj
    except ImportError:
        raise ImportError("reading nuPlan maps needs pyproj: pip install 'gradcurriculum[nuplan]'") from None
    return pyproj


def reproject(geoms: np.ndarray, src_crs: str, dst_crs: str) -> np.ndarray:
    """(n,) geometries from ``src_crs`` to ``dst_crs`` (all coordinates in one pyproj call)."""
    if len(geoms) == 0:
        return geoms
    tr = require_pyproj().Transformer.from_crs(src_crs, dst_crs, always_xy=True)

    def _apply(xy: np.ndarray) -> np.ndarray:
        x, y = tr.transform(xy[:, 0], xy[:, 1])
        return np.column_stack([x, y])

    return shapely.transform(geoms, _apply)
