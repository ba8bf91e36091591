"""GeoPackage blobs, reprojection to UTM, the lane graph, spatial queries and map errors."""

import sqlite3
import struct

import numpy as np
import nuplan_fixtures as fx
import pytest
import shapely

from gradcurriculum.scenario.sources.nuplan import maps as maps_mod
from gradcurriculum.scenario.sources.nuplan.gpkg import GpkgError, parse_gpkg_geom, parse_gpkg_header
from gradcurriculum.scenario.sources.nuplan.maps import MapError, load_map, map_gpkg_path, read_map

pytest.importorskip("pyproj")


@pytest.fixture(scope="module")
def maps_root(tmp_path_factory):
    return fx.write_maps_root(tmp_path_factory.mktemp("maps"))


@pytest.fixture(scope="module")
def nmap(maps_root):
    return read_map(map_gpkg_path(maps_root, fx.MAP_NAME), fx.MAP_NAME)


@pytest.mark.parametrize("little_endian", [True, False])
@pytest.mark.parametrize("envelope", [0, 1, 2])
@pytest.mark.parametrize("z", [False, True])
def test_blob_parsing_both_byte_orders_and_envelopes(little_endian, envelope, z):
    geom = shapely.LineString([(-115.17, 36.11), (-115.16, 36.12), (-115.15, 36.115)])
    blob = fx.gpkg_blob(geom, 4326, little_endian, envelope, z)
    srs_id, empty, offset = parse_gpkg_header(blob)
    assert (srs_id, empty, offset) == (4326, False, 8 + {0: 0, 1: 32, 2: 48}[envelope])
    _, _, back = parse_gpkg_geom(blob)
    assert back.has_z == z
    assert np.array_equal(shapely.get_coordinates(back), shapely.get_coordinates(geom))


def test_blob_header_rejects_malformed_input():
    good = fx.gpkg_blob(shapely.Point(1, 2), 4326, True, 0)
    with pytest.raises(ValueError, match="magic"):
        parse_gpkg_header(b"XX" + good[2:])
    with pytest.raises(ValueError, match="Extended"):
        parse_gpkg_header(good[:3] + bytes([good[3] | 0x20]) + good[4:])
    with pytest.raises(ValueError, match="envelope code 6"):
        parse_gpkg_header(good[:3] + bytes([(good[3] & 0xF1) | (6 << 1)]) + good[4:])
    with pytest.raises(ValueError, match="shorter"):
        parse_gpkg_header(good[:5])
    with pytest.raises(ValueError, match="corrupt WKB"):
        parse_gpkg_geom(good[:-4])
    empty = b"GP" + bytes([0, 0x11]) + struct.pack("<i", 4326) + shapely.to_wkb(shapely.Point(np.nan, np.nan))
    assert parse_gpkg_header(empty)[1] is True


def test_layers_are_reprojected_to_utm_at_centimetre_accuracy(nmap):
    assert nmap.crs == fx.UTM
    el = fx.map_elements()
    for fid, (_, line) in el["lanes"].items():
        got = nmap.centerline(fid, connector=False)
        assert np.abs(got - line).max() < 0.01, fid  # lon/lat round trip through pyproj
    for fid, (*_, line) in el["connectors"].items():
        assert np.abs(nmap.centerline(fid, connector=True) - line).max() < 0.01, fid
    cw = nmap.crosswalks[list(nmap.crosswalk_id).index(300)]
    assert np.abs(cw - shapely.get_coordinates(el["crosswalks"][300].exterior)).max() < 0.01
    # Without reprojection the coordinates would be degrees.
    assert 600_000 < nmap.centerlines[0][0, 0] < 700_000


def test_lane_graph_direction(nmap):
    # exit_lane_fid is upstream (the lane a connector leaves), entry_lane_fid downstream.
    assert nmap.outgoing_connectors(100) == [200]
    assert nmap.incoming_connectors(102) == [200, 202]
    assert nmap.successor_lanes(100) == [102]
    assert nmap.successor_lanes(104) == [102]
    assert nmap.connector_exit_lane[202] == 104 and nmap.connector_entry_lane[202] == 102
    # Geometric check: a connector starts where its upstream lane ends.
    for c in (200, 201, 202):
        start = nmap.centerline(c, connector=True)[0]
        upstream_end = nmap.centerline(nmap.connector_exit_lane[c], connector=False)[-1]
        downstream_start = nmap.centerline(nmap.connector_entry_lane[c], connector=False)[0]
        assert np.hypot(*(start - upstream_end)) < 0.01
        assert np.hypot(*(nmap.centerline(c, connector=True)[-1] - downstream_start)) < 0.01
    assert nmap.roadblock_connector_from == {20: 10, 21: 12}
    assert nmap.roadblock_connector_to == {20: 11, 21: 11}


def test_radius_queries_and_route_pruning(nmap):
    here = fx.to_utm(55.0, 0.0)
    near = {int(nmap.element_id[i]) for i in nmap.lanes_near(here, 60.0)}
    assert near == {100, 101, 102, 103, 104, 200, 201, 202}
    far = fx.to_utm(-120.0, 0.0)
    assert {int(nmap.element_id[i]) for i in nmap.lanes_near(far, 60.0)} == {100, 101}
    assert [int(nmap.crosswalk_id[i]) for i in nmap.crosswalks_near(here, 60.0)] == [300]
    assert nmap.roadblocks_near(far, 60.0) == {"10"}
    route = ["10", "20", "11"]
    ids = lambda idx: sorted(int(nmap.element_id[i]) for i in idx)  # noqa: E731
    assert ids(nmap.route_lane_indices(route, here, 60.0)) == [100, 101, 102, 103, 200, 201]
    assert ids(nmap.route_lane_indices(route, far, 60.0)) == [100, 101]
    # The route is cut where it leaves the radius (devkit prune_route_by_connectivity): 99 is not near.
    assert ids(nmap.route_lane_indices(["10", "20", "99", "11"], here, 60.0)) == [100, 101, 200, 201]
    # Ids are looked up as roadblocks, then as roadblock connectors.
    assert ids(nmap.route_lane_indices(["12", "21", "11"], here, 60.0)) == [102, 103, 104, 202]


def test_map_is_loaded_once_per_process(maps_root, monkeypatch):
    maps_mod.clear_map_cache()
    calls = []
    real = maps_mod.read_map
    monkeypatch.setattr(maps_mod, "read_map", lambda *a, **k: calls.append(a) or real(*a, **k))
    a = load_map(maps_root, fx.MAP_NAME)
    b = load_map(maps_root, fx.MAP_NAME + ".gpkg")
    assert a is b and len(calls) == 1
    maps_mod.clear_map_cache()


def test_missing_map_errors_name_the_map_and_the_path(maps_root, tmp_path):
    with pytest.raises(MapError, match="'sg-one-north' is not in .*nuplan-maps-v1.0.json"):
        map_gpkg_path(maps_root, "sg-one-north")
    with pytest.raises(MapError, match=r"'us-ma-boston': .*us-ma-boston/9.12.1817/map.gpkg not found"):
        map_gpkg_path(maps_root, "us-ma-boston")
    with pytest.raises(MapError, match="maps metadata not found"):
        map_gpkg_path(tmp_path, fx.MAP_NAME)


def test_corrupt_blob_names_file_layer_and_fid(tmp_path):
    path = fx.write_map_gpkg(tmp_path / "map.gpkg", corrupt=("lanes_polygons", 101))
    with pytest.raises(GpkgError, match=r"map.gpkg: layer 'lanes_polygons' fid 101: corrupt geometry blob"):
        read_map(path)
    path = fx.write_map_gpkg(tmp_path / "map2.gpkg")
    with sqlite3.connect(path) as conn:
        conn.execute("UPDATE crosswalks SET geom = X'4750' WHERE fid = 300")
    with pytest.raises(GpkgError, match=r"layer 'crosswalks' fid 300: corrupt geometry blob"):
        read_map(path)


def test_missing_layer_column_or_meta_is_named(tmp_path):
    path = fx.write_map_gpkg(tmp_path / "a.gpkg")
    with sqlite3.connect(path) as conn:
        conn.execute("DROP TABLE lane_group_connectors")
    with pytest.raises(GpkgError, match="layer 'lane_group_connectors' is missing"):
        read_map(path)
    path = fx.write_map_gpkg(tmp_path / "b.gpkg")
    with sqlite3.connect(path) as conn:
        conn.execute("ALTER TABLE lane_connectors DROP COLUMN exit_lane_fid")
    with pytest.raises(GpkgError, match=r"layer 'lane_connectors' lacks columns \['exit_lane_fid'\]"):
        read_map(path)
    path = fx.write_map_gpkg(tmp_path / "c.gpkg")
    with sqlite3.connect(path) as conn:
        conn.execute("DELETE FROM meta WHERE key = 'projectedCoordSystem'")
    with pytest.raises(GpkgError, match="no 'projectedCoordSystem'"):
        read_map(path)
    (tmp_path / "d.gpkg").write_bytes(b"not a geopackage at all" * 10)
    with pytest.raises(GpkgError, match="d.gpkg: not a readable GeoPackage"):
        read_map(tmp_path / "d.gpkg")
