"""SUMO networks -> RoadMap: the shipped set, the XML reader checked against sumolib, lights, routes, queries.

The reader (``load_network``) parses the XML itself; sumolib, SUMO's own reader, is the independent reference
for lanes, permissions, signal links, crossings and connections. netgenerate (eclipse-sumo wheel) is needed only
for the generation tests, which skip without it.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import os
import shutil

import numpy as np
import pytest

from scenes import SUMO_NET

sumolib = pytest.importorskip("sumolib", reason="sumolib not installed (pip install sumolib==1.28.0)")
shapely = pytest.importorskip("shapely")

from shapely.geometry import LineString, Point, Polygon  # noqa: E402

from gradcurriculum.scenario.contract import GREEN, RED, UNKNOWN, YELLOW  # noqa: E402
from gradcurriculum.sim.sumo import networks as nw  # noqa: E402

FIXTURE = SUMO_NET  # the tests' user-supplied network
SPECIAL = ("crossing", "walkingarea")


@pytest.fixture(scope="module")
def shipped_name() -> str:
    """A shipped network with lights and crosswalks (the catalogue says which)."""
    return next(e["name"] for e in nw.catalogue() if e["tls"] > 0 and e["crossings"] > 0)


@pytest.fixture(scope="module")
def road(shipped_name):
    return nw.load_network(nw.shipped_network(shipped_name))


@pytest.fixture(scope="module")
def ref(shipped_name):
    return sumolib.net.readNet(str(nw.shipped_network(shipped_name)), withInternal=True)


def car_lanes(net) -> list[str]:
    """Lane ids that allow passenger cars, by sumolib (roads and internal lanes, no crossings/walking areas)."""
    return [
        ln.getID() for e in net.getEdges(withInternal=True) if e.getFunction() not in SPECIAL
        for ln in e.getLanes() if ln.allows("passenger")
    ]


# ------------------------------------------------------------------------------------------------ shipped set


def test_catalogue_sha256_matches_files():
    entries = nw.catalogue()
    assert 8 <= len(entries) <= 12
    assert {e["spec"]["kind"] for e in entries} == {"grid", "spider", "rand"}
    total = 0
    for e in entries:
        data = (nw.NETS_DIR / e["file"]).read_bytes()
        assert hashlib.sha256(data).hexdigest() == e["sha256"], e["name"]
        assert data[:2] == b"\x1f\x8b" and gzip.decompress(data)[:5] == b"<?xml"
        total += len(data)
    assert total < 1.5e6
    assert [p.name for p in nw.shipped_networks()] == [e["file"] for e in entries]


def test_tampered_network_is_refused(tmp_path, monkeypatch):
    entry = nw.catalogue()[0]
    shutil.copy(nw.CATALOGUE_PATH, tmp_path / "catalogue.json")
    raw = bytearray((nw.NETS_DIR / entry["file"]).read_bytes())
    raw[-20] ^= 0xFF
    (tmp_path / entry["file"]).write_bytes(bytes(raw))
    monkeypatch.setattr(nw, "NETS_DIR", tmp_path)
    monkeypatch.setattr(nw, "CATALOGUE_PATH", tmp_path / "catalogue.json")
    with pytest.raises(ValueError, match="sha256"):
        nw.shipped_network(entry["name"])
    with pytest.raises(KeyError, match="no shipped SUMO network"):
        nw.shipped_network("no_such_net")


def test_shipped_network_matches_sumolib(road, ref, shipped_name):
    expected = car_lanes(ref)
    assert road.lane_ids == expected  # same lanes, file order
    internal = [ref.getLane(lid).getEdge().getFunction() == "internal" for lid in expected]
    assert road.lane_internal.tolist() == internal
    assert road.lane_internal.any() and not road.lane_internal.all()
    for i in range(0, road.num_lanes, 37):
        ln = ref.getLane(road.lane_ids[i])
        assert road.lane_edge[i] == ln.getEdge().getID()
        assert road.lane_speed[i] == pytest.approx(ln.getSpeed())
        # Densified centreline: SUMO's shape points all kept, gaps <= the spacing.
        shape = np.array(ln.getShape())
        xy = road.lane_xy[i]
        assert np.abs(xy[:, None] - shape[None]).sum(-1).min(0).max() < 1e-9
        assert np.hypot(*np.diff(xy, axis=0).T).max() <= nw.LANE_POINT_SPACING_M + 1e-9
        assert LineString(xy).length == pytest.approx(LineString(shape).length)
    assert sorted(road.tls_ids) == sorted(t.getID() for t in ref.getTrafficLights())
    crossings = [e for e in ref.getEdges(withInternal=True) if e.getFunction() == "crossing"]
    assert len(road.crosswalk_xy) == len(crossings) > 0
    normal = list(ref.getEdges(withInternal=False))
    assert sorted(road.vehicle_edges) == sorted(e.getID() for e in normal if e.allows("passenger"))
    assert sorted(road.ped_edges) == sorted(e.getID() for e in normal if e.allows("pedestrian"))
    xmin, ymin, xmax, ymax = ref.getBoundary()
    assert road.bounds[0] <= xmin + 10 and road.bounds[2] >= xmax - 10
    assert road.area_km2 > 0.2
    # Read-only: the map is cached and shared.
    with pytest.raises(ValueError):
        road.lane_tls[0] = 3


def test_lane_links_and_light_states_against_sumolib(road, ref):
    tls = max(ref.getTrafficLights(), key=lambda t: len(t.getConnections()))
    t_idx = road.tls_ids.index(tls.getID())
    # Per link index: the via lane(s) of its car connections, and their continuations (split internal lanes).
    link_lanes: dict[int, set[str]] = {}
    for in_lane, _out_lane, link in tls.getConnections():
        if not in_lane.allows("passenger"):
            continue
        for conn in in_lane.getOutgoing():
            if conn.getTLLinkIndex() != link or not conn.getViaLaneID():
                continue
            via = conn.getViaLaneID()
            while via:
                link_lanes.setdefault(link, set()).add(via)
                nxt = [c.getViaLaneID() for c in ref.getLane(via).getOutgoing() if c.getViaLaneID()]
                via = nxt[0] if nxt else None
    assert len(link_lanes) >= 4
    assert any(len(v) > 1 for v in link_lanes.values())  # at least one split internal lane
    for link, lanes in link_lanes.items():
        for lid in lanes:
            i = road.lane_index[lid]
            assert (road.lane_tls[i], road.lane_link[i]) == (t_idx, link), lid
    # A hand-written state string: link k gets chars[k % 10]; known answers by hand.
    chars = "GgyYurRsoO"
    by_hand = {"G": GREEN, "g": GREEN, "y": YELLOW, "Y": YELLOW, "u": YELLOW,
               "r": RED, "R": RED, "s": RED, "o": UNKNOWN, "O": UNKNOWN}
    n_links = max(len(tls.getLinks()), max(link_lanes) + 1)
    states = [("G" * 64) for _ in road.tls_ids]  # other lights: long enough, all green
    states[t_idx] = "".join(chars[k % 10] for k in range(n_links))
    lanes = np.array([road.lane_index[lid] for lanes in link_lanes.values() for lid in sorted(lanes)])
    expect = [by_hand[chars[link % 10]] for link, ls in link_lanes.items() for _ in ls]
    plain = np.flatnonzero(~road.lane_internal)[:5]  # road lanes carry no light
    got = road.light_states(states, np.concatenate([lanes, plain]))
    assert got.tolist() == expect + [UNKNOWN] * 5
    with pytest.raises(ValueError, match="one per TLS"):
        road.light_states(states[:-1], lanes)


def test_crosswalk_polygon_contains_crossing_centre(road, ref):
    polys = [Polygon(c) for c in road.crosswalk_xy]
    assert all(np.allclose(c[0], c[-1]) for c in road.crosswalk_xy)  # closed exteriors
    for e in ref.getEdges(withInternal=True):
        if e.getFunction() != "crossing":
            continue
        ln = e.getLanes()[0]
        line = LineString(ln.getShape())
        centre = line.interpolate(0.5, normalized=True)
        hits = [p for p in polys if p.contains(centre)]
        assert hits, e.getID()
        # Its area: a strip of the crossing's length and width (straight crossings).
        assert max(p.area for p in hits) == pytest.approx(line.length * ln.getWidth(), rel=0.05)
    near = road.crosswalks_near(np.array(polys[0].centroid.coords[0]), 1.0)
    assert 0 in near


def test_route_lanes_two_consecutive_edges(road, ref):
    checked = 0
    for e1 in ref.getEdges(withInternal=False):
        if not e1.allows("passenger"):
            continue
        for e2, conns in e1.getOutgoing().items():
            car = [c for c in conns if c.getFromLane().allows("passenger")]
            if not car or not e2.allows("passenger"):
                continue
            internal = set()
            for c in car:
                via = c.getViaLaneID()
                while via:
                    internal.add(via)
                    nxt = [x.getViaLaneID() for x in ref.getLane(via).getOutgoing() if x.getViaLaneID()]
                    via = nxt[0] if nxt else None
            own1 = [ln.getID() for ln in e1.getLanes() if ln.allows("passenger")]
            own2 = [ln.getID() for ln in e2.getLanes() if ln.allows("passenger")]
            got = [road.lane_ids[i] for i in road.route_lanes([e1.getID(), e2.getID()])]
            assert got[: len(own1)] == own1 and got[-len(own2):] == own2
            assert set(got[len(own1): -len(own2)]) == internal and len(got) == len(own1) + len(internal) + len(own2)
            checked += 1
        if checked >= 25:
            break
    assert checked >= 25
    with pytest.raises(KeyError, match="not a vehicle edge"):
        road.route_lanes(["no_such_edge"])
    e1 = road.vehicle_edges[0]
    unreachable = next(e for e in road.vehicle_edges if (e1, e) not in road.connection_lanes and e != e1)
    with pytest.raises(ValueError, match="no connection"):
        road.route_lanes([e1, unreachable])


def test_lanes_near_matches_brute_force(road, ref):
    lines = np.empty(road.num_lanes, dtype=object)  # (L,) sumolib's shapes as shapely lines
    lines[:] = [LineString(ref.getLane(lid).getShape()) for lid in road.lane_ids]
    rng = np.random.default_rng(5)
    xmin, ymin, xmax, ymax = road.bounds
    for k in range(40):
        xy = np.array([rng.uniform(xmin, xmax), rng.uniform(ymin, ymax)])
        radius = 60.0 if k % 2 else 15.0
        dist = shapely.distance(lines, Point(xy))  # (L,)
        sure = dist < radius - 1e-6
        got = np.zeros(road.num_lanes, bool)
        got[road.lanes_near(xy, radius)] = True
        edge = np.abs(dist - radius) <= 1e-6
        assert np.array_equal(got[~edge], sure[~edge])
    assert road.lanes_near((xmin - 500.0, ymin - 500.0), 60.0).size == 0


# ------------------------------------------------------------------------------------------------ any network


def test_user_network_loads():
    road = nw.load_network(FIXTURE)
    ref = sumolib.net.readNet(str(FIXTURE), withInternal=True)
    assert road.lane_ids == car_lanes(ref)
    assert road.bounds[0] > 4e5 and road.bounds[1] > 5e6  # UTM-like coordinates kept
    sc = [ln.getID() for ln in ref.getEdge("SC").getLanes()]  # sidewalk, bus-only, two car lanes
    assert [lid for lid in sc if lid in road.lane_index] == sc[2:]
    assert not any(e.startswith("rail") for e in road.lane_edge)
    assert road.tls_ids == ["C"] and (road.lane_tls >= 0).any() and road.crosswalk_xy
    # Dead-end streets: inflows start there, outflows end there.
    assert {"WC", "EC", "SC"} <= set(road.fringe_in) and "CN" not in road.fringe_in
    assert {"CW", "CE", "CS"} <= set(road.fringe_out) and "NC" not in road.fringe_out


def test_gzipped_copy_and_cache(tmp_path):
    gz = tmp_path / "city.net.xml.gz"
    gz.write_bytes(gzip.compress(FIXTURE.read_bytes()))
    a = nw.load_network(gz)
    assert nw.load_network(str(gz)) is a  # loaded once per process
    assert a.lane_ids == nw.load_network(FIXTURE).lane_ids
    st = gz.stat()
    os.utime(gz, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert nw.load_network(gz) is not a  # a changed file is read again


def test_not_a_network_names_the_file(tmp_path):
    bad = tmp_path / "routes.xml"
    bad.write_text('<?xml version="1.0"?>\n<routes><vehicle id="v" depart="0"/></routes>\n')
    with pytest.raises(ValueError, match=r"routes\.xml.*not a SUMO network"):
        nw.load_network(bad)
    junk = tmp_path / "junk.net.xml.gz"
    junk.write_bytes(b"\x1f\x8b" + b"not gzip at all")
    with pytest.raises(ValueError, match=r"junk\.net\.xml\.gz"):
        nw.load_network(junk)
    broken = tmp_path / "broken.net.xml"
    broken.write_text("<net><edge id='a'>")
    with pytest.raises(ValueError, match=r"broken\.net\.xml"):
        nw.load_network(broken)
    with pytest.raises(FileNotFoundError, match="missing.net.xml"):
        nw.load_network(tmp_path / "missing.net.xml")


# ------------------------------------------------------------------------------------------------ specs


def test_draw_spec_is_deterministic_and_urban():
    a = [nw.draw_spec(np.random.default_rng([7, k])) for k in range(200)]
    b = [nw.draw_spec(np.random.default_rng([7, k])) for k in range(200)]
    assert a == b and [s.netgenerate_args() for s in a] == [s.netgenerate_args() for s in b]
    assert len({s.name for s in a}) == len(a)  # names identify specs
    assert {s.kind for s in a} == set(nw.KINDS)
    assert all(100 <= s.block_m <= 200 and 1 <= s.lanes <= 3 for s in a)
    assert all(29.9 <= s.speed_mps * 3.6 <= 60.1 for s in a)
    share_tls = np.mean([s.junction == "traffic_light" for s in a])
    # Unsignalised junctions only on 1-lane networks: P(tls) = 0.75 + 0.25 * P(lanes > 1) = 0.975.
    assert 0.93 < share_tls < 1.0 and any(s.junction != "traffic_light" for s in a)
    assert all(s.lanes == 1 for s in a if s.junction != "traffic_light")
    assert {nw.draw_spec(np.random.default_rng(1), kind="spider").kind} == {"spider"}
    with pytest.raises(ValueError, match="kind"):
        nw.draw_spec(np.random.default_rng(1), kind="maze")
    grid = nw.NetworkSpec("grid", 6, 2, 120.0, 13.89, seed=3)
    args = grid.netgenerate_args()
    assert args[:5] == ["--grid", "--grid.number", "6", "--grid.length", "120"]
    assert args[args.index("--default.lanenumber") + 1] == "2" and args[-2:] == ["--seed", "3"]
    assert grid.name == "grid6x6_l2_120m_50kmh_tls_s3"


def test_netgenerate_missing_gives_clear_error(monkeypatch, tmp_path):
    import sys

    monkeypatch.setitem(sys.modules, "sumo", None)  # import sumo -> ImportError
    monkeypatch.delenv("SUMO_HOME", raising=False)
    monkeypatch.setattr(nw.shutil, "which", lambda *_: None)
    with pytest.raises(FileNotFoundError, match="eclipse-sumo wheel, a development dependency"):
        nw.generate_network(nw.NetworkSpec("grid", 3, 1, 100.0, 13.89), tmp_path / "x.net.xml")


def test_generate_network_is_reproducible(tmp_path):
    try:
        nw.netgenerate_binary()
    except FileNotFoundError:
        pytest.skip("netgenerate (eclipse-sumo wheel) not installed")
    spec = nw.NetworkSpec("grid", 3, 1, 100.0, 13.89, seed=2)
    a = nw.generate_network(spec, tmp_path / "a.net.xml.gz").read_bytes()
    b = nw.generate_network(spec, tmp_path / "b.net.xml.gz").read_bytes()
    assert a == b
    road = nw.load_network(tmp_path / "a.net.xml.gz")
    ref = sumolib.net.readNet(str(tmp_path / "a.net.xml.gz"), withInternal=True)
    assert road.lane_ids == car_lanes(ref)
    # 3x3 junctions, 12 two-way streets of 1 car lane: 24 road lanes.
    assert int((~road.lane_internal).sum()) == 24 and len(road.tls_ids) == 9


def test_catalogue_records_sumo_version_and_spec():
    for e in nw.catalogue():
        spec = nw.spec_from_dict(e["spec"])
        assert spec.name == e["name"] and e["file"] == f"{e['name']}.net.xml.gz"
        assert spec.netgenerate_args() == e["netgenerate_args"]
        assert "1.28" in e["sumo_version"]
    assert json.loads(nw.CATALOGUE_PATH.read_text())["set_seed"] >= 0
