"""The synthetic road networks, each a pure function of a few discrete geometry parameters.

Built in a local frame (origin near the interesting part of the map, x east, y north,
right-hand traffic) and cached per process, so most scenarios reuse a compiled network;
a scenario then places it in a UTM-like global frame with a random rotation and offset.

| map name           | what                                                                 |
|--------------------|----------------------------------------------------------------------|
| synth-straight     | multi-lane two-way road (optional mid-block crosswalk)               |
| synth-curved       | the same with a circular bend (radius 90-400 m)                      |
| synth-four-way     | signalised four-way intersection, crosswalks on every leg            |
| synth-t-junction   | T junction: unsignalised (the stem yields) or signalised              |
| synth-merge        | two-lane road with an on-ramp merging into the right lane (yield)    |
| synth-pickup       | road with a curbside pickup/drop-off bay, parked cars and sidewalks   |
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from gradcurriculum.sim.geometry import arc, hermite, left_normal, rectangle, straight, unit
from gradcurriculum.sim.roads import CONNECTOR, WALKWAY, NetworkBuilder, RoadNetwork

SEGMENT_M = 50.0  # [m] nominal length of one lane segment (nuPlan lanes are tens of metres)
CROSSWALK_W = 3.0  # [m] crosswalk width
SIDEWALK_M = 3.0  # [m] walkway length on the sidewalk before and after a crossing
STOP_SETBACK_M = 2.5  # [m] stop lines sit this far before the junction mouth (room for turning vehicles)

# The geometry catalogue: networks are built for these discrete values only, so that a process
# compiles at most ~120 networks (a few ms each) and reuses them; a scenario adds a continuous
# random rotation and UTM-like offset.
LANE_WIDTHS = (3.0, 3.25, 3.5, 3.8)  # [m]
ROAD_LANES = ((1, 1), (2, 1), (2, 2), (3, 2))  # (forward, backward) lanes of plain roads
ROAD_SHAPES = ((0.0, 0.0), (150.0, 0.6), (250.0, -0.6), (400.0, 0.5))  # (bend radius [m], bend [rad])
CROSSWALK_AT = 215.0  # [m] along the road, for roads with a mid-block crosswalk
JUNCTION_SKEWS = ((0.0, 0.0, 0.0, 0.0), (0.0, 5.0, -4.0, 3.0))  # [deg] per leg of a four-way
T_SKEW = 6.0  # [deg] of the T junction's stem
RAMP_ANGLES = (8.0, 14.0)  # [deg]
BAY_LENGTHS = (45.0, 65.0)  # [m]


def reference(p0, h0: float, pieces) -> tuple[np.ndarray, np.ndarray]:
    """Reference line from ('straight', length) and ('arc', radius, angle) pieces.

    Returns (P, 2) points about 1 m apart and their analytic headings (P,) [rad].
    """
    pts, hs = [np.asarray(p0, float)[None]], [np.array([h0])]
    p, h = np.asarray(p0, float), h0
    for piece in pieces:
        if piece[0] == "straight":
            xy = straight(p, h, piece[1])
            hh = np.full(len(xy), h)
        else:
            _, radius, angle = piece
            xy = arc(p, h, radius, angle)
            hh = h + np.linspace(0.0, angle, len(xy))
        pts.append(xy[1:])
        hs.append(hh[1:])
        p, h = xy[-1], float(hh[-1])
    return np.concatenate(pts), np.concatenate(hs)


def corridor(b: NetworkBuilder, ref: np.ndarray, ref_h: np.ndarray, n_fwd: int, n_back: int,
             breaks_m=None, speed_class: float = 1.0):
    """Two-way road along a reference line, cut into lane segments.

    Forward lanes run along the reference on its right (offsets -(j + 0.5) w, j = 0 next to
    the centre line), backward lanes on its left. Returns (fwd, back): per lane index j the
    chain of lane ids in driving order, and the reference arc length of each break.
    """
    w = b.lane_width
    u = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(ref, axis=0).T))])
    if breaks_m is None:
        n_seg = max(int(round(u[-1] / SEGMENT_M)), 1)
        breaks_m = np.linspace(0.0, u[-1], n_seg + 1)[1:-1]
    idx = np.unique(np.concatenate([[0], np.searchsorted(u, breaks_m), [len(u) - 1]]))
    normal = np.stack([-np.sin(ref_h), np.cos(ref_h)], axis=-1)
    fwd = [[] for _ in range(n_fwd)]
    back = [[] for _ in range(n_back)]
    for i0, i1 in zip(idx[:-1], idx[1:]):
        seg, nrm = ref[i0:i1 + 1], normal[i0:i1 + 1]
        rb = b.roadblock()
        for j in range(n_fwd):
            fwd[j].append(b.lane(seg - (j + 0.5) * w * nrm, roadblock=rb, speed_class=speed_class))
        rb = b.roadblock()
        for j in range(n_back):
            back[j].append(b.lane((seg + (j + 0.5) * w * nrm)[::-1], roadblock=rb, speed_class=speed_class))
    back = [chain[::-1] for chain in back]  # driving order
    for chains in (fwd, back):
        for j, chain in enumerate(chains):
            for a, c in zip(chain, chain[1:]):
                b.connect(a, c)
            if j + 1 < len(chains):  # lane j is left of lane j + 1 (j = 0 next to the centre line)
                for left, right in zip(chain, chains[j + 1]):
                    b.neighbours(left, right)
    return fwd, back, u[idx]


def crossing(b: NetworkBuilder, centre, heading: float, half_span: float, signal: int = -1) -> list[int]:
    """A crosswalk across a road (heading = walking direction); returns its two walkway routes."""
    c = np.asarray(centre, float)
    b.crosswalks.append(rectangle(c, heading, 2 * half_span + 1.0, CROSSWALK_W))
    walks = []
    along = half_span + SIDEWALK_M
    for side, direction in ((0.7, heading), (-0.7, heading + np.pi)):
        p0 = c + side * left_normal(heading) - along * unit(direction)
        xy = straight(p0, direction, 2 * along)
        lane = b.lane(xy, kind=WALKWAY, signal=signal, stop_s=SIDEWALK_M - 0.6)
        walks.append(b.route([lane]))
    return walks


@lru_cache(maxsize=128)
def straight_road(lane_width: float, n_fwd: int, n_back: int, radius: float = 0.0, bend: float = 0.0,
                  crosswalk_at: float = 0.0) -> RoadNetwork:
    """Two-way road of ~420 m; a bend of ``radius`` [m] and ``bend`` [rad] in the middle if radius > 0.

    Info: ``fwd`` / ``back`` route ids per lane (j = 0 next to the centre line), ``walkways``.
    """
    name = "synth-curved" if radius > 0 else "synth-straight"
    b = NetworkBuilder(name, lane_width)
    if radius > 0:
        arc_len = abs(bend) * radius
        pieces = [("straight", 210 - arc_len / 2), ("arc", radius, bend), ("straight", 210 - arc_len / 2)]
    else:
        pieces = [("straight", 420.0)]
    ref, ref_h = reference((-210.0, 0.0), 0.0, pieces)
    fwd, back, _ = corridor(b, ref, ref_h, n_fwd, n_back)
    b.info["fwd"] = [b.route(c) for c in fwd]
    b.info["back"] = [b.route(c) for c in back]
    b.info["walkways"] = []
    if crosswalk_at > 0:
        u = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(ref, axis=0).T))])
        k = int(np.searchsorted(u, crosswalk_at))
        # The crosswalk sits on the reference line; walkers go from the forward side to the back side.
        centre = ref[k] - (n_fwd - n_back) * lane_width / 2 * left_normal(ref_h[k])
        half = (n_fwd + n_back) * lane_width / 2
        b.info["walkways"] = crossing(b, centre, ref_h[k] + np.pi / 2, half)
        b.info["crosswalk_u"] = crosswalk_at
    return b.build()


def _junction(name: str, lane_width: float, legs: dict[int, int], leg_len: float, skew: tuple[float, ...],
              signalised: bool, minor: tuple[int, ...] = (), crosswalk_legs: tuple[int, ...] = ()):
    """Intersection with legs k (angle k * 90 deg + skew) of legs[k] lanes each way."""
    b = NetworkBuilder(name, lane_width)
    w = lane_width
    n_max = max(legs.values())
    r_box = n_max * w + 4.0  # [m] from the centre to the crosswalk
    r_stop = r_box + CROSSWALK_W + 1.0  # [m] stop line
    theta = {k: k * np.pi / 2 + np.deg2rad(skew[k]) for k in legs}
    incoming, outgoing = {}, {}
    for k, n in legs.items():
        e = unit(theta[k])
        ref, ref_h = reference(e * (r_stop + leg_len), theta[k] + np.pi, [("straight", leg_len)])
        # The reference runs inward; forward (incoming) lanes lie on its right.
        fwd, back, _ = corridor(b, ref, ref_h, n, n)
        incoming[k], outgoing[k] = fwd, back
    b.info["incoming"], b.info["outgoing"] = incoming, outgoing
    routes = {}
    conn_rb = {}
    for k, n in legs.items():
        for m, n_m in legs.items():
            if m == k:
                continue
            turn = {1: "right", 2: "straight", 3: "left"}[(m - k) % 4]
            for j in range(n):
                if (turn == "left" and j != 0) or (turn == "right" and j != n - 1):
                    continue
                jm = {"left": 0, "right": n_m - 1, "straight": min(j, n_m - 1)}[turn]
                a, c = incoming[k][j][-1], outgoing[m][jm][0]
                la, lc = b.lanes[a], b.lanes[c]
                h0 = float(np.arctan2(*(la.xy[-1] - la.xy[-2])[::-1]))
                h1 = float(np.arctan2(*(lc.xy[1] - lc.xy[0])[::-1]))
                xy = hermite(la.xy[-1], h0, lc.xy[0], h1)
                rank = {"straight": 2, "right": 1, "left": 0}[turn] - (5 if k in minor else 0)
                rb = conn_rb.setdefault((k, m), b.roadblock())
                conn = b.lane(xy, kind=CONNECTOR, roadblock=rb, rank=rank,
                              signal=(k % 2) if signalised else -1, stop_s=-STOP_SETBACK_M)
                b.connect(a, conn)
                b.connect(conn, c)
                routes[(k, j, turn)] = b.route(incoming[k][j] + [conn] + outgoing[m][jm])
    b.info["routes"] = routes  # (leg, lane, turn) -> route id
    b.info["walkways"] = {}
    for k in crosswalk_legs:
        e, n = unit(theta[k]), legs[k]
        centre = e * (r_box + CROSSWALK_W / 2)
        # Walkers on leg k cross while the parallel (other) signal group is green.
        sig = (1 - k % 2) if signalised else -1
        b.info["walkways"][k] = crossing(b, centre, theta[k] + np.pi / 2, n * w + 0.5, signal=sig)
    b.info["r_stop"] = r_stop
    return b


@lru_cache(maxsize=128)
def four_way(lane_width: float, n_lanes: int, skew: tuple[float, ...]) -> RoadNetwork:
    """Signalised four-way intersection; legs 0 (east), 1 (north), 2 (west), 3 (south).

    Signal group 0 controls legs 0 and 2, group 1 legs 1 and 3; left turns are permissive.
    """
    b = _junction("synth-four-way", lane_width, {k: n_lanes for k in range(4)}, 150.0, skew, True,
                  crosswalk_legs=(0, 1, 2, 3))
    return b.build()


@lru_cache(maxsize=128)
def t_junction(lane_width: float, n_major: int, skew: float, signalised: bool = False) -> RoadNetwork:
    """T junction: major road legs 0 (east) and 2 (west), stem leg 3 (south), crosswalk on the stem.

    Unsignalised, the stem yields; signalised, group 0 serves the major road and group 1 the stem.
    """
    b = _junction("synth-t-junction", lane_width, {0: n_major, 2: n_major, 3: 1}, 150.0,
                  (0.0, 0.0, 0.0, skew), signalised, minor=(3,), crosswalk_legs=(3,))
    return b.build()


@lru_cache(maxsize=128)
def merge(lane_width: float, ramp_angle_deg: float) -> RoadNetwork:
    """Two lanes each way along x; an on-ramp from the south-west joins the right lane at x = 0."""
    b = NetworkBuilder("synth-merge", lane_width)
    w = lane_width
    ref, ref_h = reference((-200.0, 0.0), 0.0, [("straight", 400.0)])
    fwd, back, u_breaks = corridor(b, ref, ref_h, 2, 2, breaks_m=np.arange(50.0, 400.0, 50.0))
    b.info["fwd"] = [b.route(c) for c in fwd]
    b.info["back"] = [b.route(c) for c in back]
    k_merge = int(np.argmin(np.abs(u_breaks - 200.0)))  # lane segment that starts at x = 0
    target = fwd[1][k_merge]
    m_pt = b.lanes[target].xy[0]
    alpha = np.deg2rad(ramp_angle_deg)
    r1 = m_pt + np.array([-45.0, -1.6 * w])
    r0 = r1 - 110.0 * unit(alpha)
    ramp = b.lane(straight(r0, alpha, 110.0), speed_class=0.8)
    conn = b.lane(hermite(r1, alpha, m_pt, 0.0), kind=CONNECTOR, rank=-3, speed_class=0.55)
    b.connect(ramp, conn)
    b.connect(conn, target)
    b.info["ramp"] = b.route([ramp, conn] + fwd[1][k_merge:])
    return b.build()


@lru_cache(maxsize=128)
def pickup(lane_width: float, n_fwd: int, bay_len: float) -> RoadNetwork:
    """Road along x with a curbside bay (x in [0, bay_len]) right of the right lane, and sidewalks."""
    b = NetworkBuilder("synth-pickup", lane_width)
    w = lane_width
    taper = 15.0
    ref, ref_h = reference((-200.0, 0.0), 0.0, [("straight", 400.0)])
    breaks = np.array([100.0, 200.0 - taper, 200.0 + bay_len + taper, 300.0 + bay_len / 2])
    fwd, back, u_breaks = corridor(b, ref, ref_h, n_fwd, 1, breaks_m=breaks)
    right = fwd[-1]
    k_in = int(np.argmin(np.abs(u_breaks - (200.0 - taper))))  # lane index starting at the taper
    y_bay = -(n_fwd + 0.5) * w
    bay = b.lane(straight((0.0, y_bay), 0.0, bay_len), speed_class=0.3)
    src = b.lanes[right[k_in - 1]].xy[-1]
    entry = b.lane(hermite(src, 0.0, (0.0, y_bay), 0.0), kind=CONNECTOR, speed_class=0.4)
    dst = b.lanes[right[k_in + 1]].xy[0]
    exit_ = b.lane(hermite((bay_len, y_bay), 0.0, dst, 0.0), kind=CONNECTOR, rank=-3, speed_class=0.4)
    b.connect(right[k_in - 1], entry)
    b.connect(entry, bay)
    b.connect(bay, exit_)
    b.connect(exit_, right[k_in + 1])
    b.info["fwd"] = [b.route(c) for c in fwd]
    b.info["back"] = [b.route(c) for c in back]
    b.info["bay_in"] = b.route(right[:k_in] + [entry, bay])
    b.info["bay_out"] = b.route([bay, exit_] + right[k_in + 1:])
    y_walk = y_bay - w / 2 - 2.0
    # Where people stand waiting at the kerb (off the walking lines, so walkers pass them).
    b.info["kerb"] = b.route([b.lane(straight((-120.0, y_walk + 1.0), 0.0, 240.0 + bay_len), kind=WALKWAY)])
    b.info["sidewalk"] = [
        b.route([b.lane(straight((-120.0, y_walk), 0.0, 240.0 + bay_len), kind=WALKWAY)]),
        b.route([b.lane(straight((120.0 + bay_len, y_walk - 1.2), np.pi, 240.0 + bay_len), kind=WALKWAY)]),
    ]
    b.info["bay_len"] = bay_len
    return b.build()


def catalogue() -> list[tuple]:
    """Every (builder, args) the scenario families draw from (for tests and cache warm-up)."""
    out = []
    for w in LANE_WIDTHS:
        for n_fwd, n_back in ROAD_LANES:
            out += [(straight_road, (w, n_fwd, n_back, r, b, 0.0)) for r, b in ROAD_SHAPES]
            if n_fwd < 3:
                out.append((straight_road, (w, n_fwd, n_back, 0.0, 0.0, CROSSWALK_AT)))
        out += [(four_way, (w, n, sk)) for n in (1, 2) for sk in JUNCTION_SKEWS]
        out += [(t_junction, (w, n, T_SKEW, sig)) for n in (1, 2) for sig in (False, True)]
        out += [(merge, (w, a)) for a in RAMP_ANGLES]
        out += [(pickup, (w, n, bl)) for n in (1, 2) for bl in BAY_LENGTHS]
    return out
