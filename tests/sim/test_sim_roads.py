"""Road networks: geometry, lane graph, routes, signals, conflict zones, pair tables."""

from __future__ import annotations

import numpy as np
import pytest

from gradcurriculum.scenario.contract import GREEN, RED, YELLOW
from gradcurriculum.sim import maps
from gradcurriculum.sim.families import _offset_for
from gradcurriculum.sim.roads import (
    CONNECTOR,
    WALKWAY,
    ZONE_COURTESY,
    ZONE_MERGE,
    ZONE_PED_VEH,
    ZONE_VEH_PED,
    ZONE_YIELD,
    SignalPlan,
)

CATALOGUE = maps.catalogue()


def test_catalogue_is_small_and_varied():
    names = {f(*a).name for f, a in CATALOGUE}
    assert names == {"synth-straight", "synth-curved", "synth-four-way", "synth-t-junction", "synth-merge",
                     "synth-pickup"}
    assert len(CATALOGUE) <= 150  # every process compiles at most this many networks
    widths = {net.lane_width for net in (f(*a) for f, a in CATALOGUE)}
    assert min(widths) == pytest.approx(3.0) and max(widths) == pytest.approx(3.8)


@pytest.mark.parametrize("builder,args", CATALOGUE[::7], ids=lambda x: getattr(x, "__name__", str(x)))
def test_lane_graph_and_routes_are_continuous(builder, args):
    net = builder(*args)
    for lane in net.lanes:
        for nxt in lane.successors:  # successors start where the lane ends
            assert np.allclose(lane.xy[-1], net.lanes[nxt].xy[0], atol=1e-6)
            assert lane.id in net.lanes[nxt].predecessors
        step = np.hypot(*np.diff(lane.xy, axis=0).T)
        assert step.max() < 1.6 and step.min() > 0.2  # ~1 m spacing
    for r in net.routes:
        assert np.all(np.diff(r.s) > 0)
        # Heading is continuous along a route (no kinks at lane joints): at most 0.2 rad per metre.
        dh = np.abs(np.diff(r.heading)) / np.diff(r.s)
        assert dh.max() < 0.2, f"{net.name} route {r.id} kinks by {dh.max():.2f} rad/m"
        starts = np.concatenate([[0.0], np.cumsum([net.lanes[i].length for i in r.lanes[:-1]])])
        assert np.allclose(starts, r.starts)


def test_four_way_signals_and_right_of_way():
    net = maps.four_way(3.5, 2, maps.JUNCTION_SKEWS[0])
    conns = [ln for ln in net.lanes if ln.kind == CONNECTOR]
    assert len(conns) == 16  # per leg: left, 2 x straight, right
    assert {ln.signal for ln in conns} == {0, 1}
    walks = [ln for ln in net.lanes if ln.kind == WALKWAY]
    assert len(walks) == 8 and all(w.signal in (0, 1) for w in walks)
    assert len(net.crosswalks) == 4
    # Permissive left turns give way to oncoming traffic of the same phase.
    assert (net.zone_rule == ZONE_YIELD).sum() > 0
    for k in np.flatnonzero(net.zone_rule == ZONE_YIELD):
        la = next(net.lanes[i] for i in net.routes[net.zone_ra[k]].lanes if net.lanes[i].kind == CONNECTOR)
        lb = next(net.lanes[i] for i in net.routes[net.zone_rb[k]].lanes if net.lanes[i].kind == CONNECTOR)
        assert la.rank < lb.rank and la.signal == lb.signal
    assert (net.zone_rule == ZONE_VEH_PED).sum() == (net.zone_rule == ZONE_PED_VEH).sum() > 0


def test_merge_and_pickup_have_yield_merges():
    for net in (maps.merge(3.25, 8.0), maps.pickup(3.25, 1, 45.0)):
        assert (net.zone_rule == ZONE_MERGE).sum() >= 1
        assert (net.zone_rule == ZONE_COURTESY).sum() >= 1
        assert np.isfinite(net.vis).sum() >= 1  # the merging vehicle is seen once it commits


def test_pair_tables_map_shared_lanes():
    net = maps.four_way(3.25, 1, maps.JUNCTION_SKEWS[1])
    for a in net.routes:
        for b in net.routes:
            shared = set(a.lanes) & set(b.lanes)
            if a.id == b.id or not shared or a.walkway:
                continue
            lane = sorted(shared)[0]
            sa = a.starts[a.lanes.index(lane)]
            sb = b.starts[b.lanes.index(lane)]
            assert sb - net.shift[a.id, b.id] == pytest.approx(sa)
            assert net.lo[a.id, b.id] <= sa + 1e-9 <= net.hi[a.id, b.id]
    # Unrelated routes (different approaches and exits) never map onto each other.
    r = net.info["routes"]
    assert not np.isfinite(net.lo[r[(0, 0, "straight")], r[(1, 0, "straight")]])


def test_signal_plan_cycles_and_never_greens_both_groups():
    plan = SignalPlan(green0=20.0, green1=25.0, yellow=3.5, all_red=1.5)
    t = np.arange(0.0, 2 * plan.cycle, 0.1)
    s = plan.states(t, offset=7.0)
    assert set(np.unique(s)) == {GREEN, YELLOW, RED}
    assert not np.any((s[0] == GREEN) & (s[1] == GREEN))
    assert not np.any((s[0] != RED) & (s[1] != RED))  # yellow or green never overlap across groups
    assert np.isclose((s[0] == GREEN).mean(), 20.0 / plan.cycle, atol=0.01)
    # Phase order per group: green -> yellow -> red, never green -> red directly.
    for g in (0, 1):
        changes = [(a, b) for a, b in zip(s[g][:-1], s[g][1:]) if a != b]
        assert set(changes) <= {(GREEN, YELLOW), (YELLOW, RED), (RED, GREEN)}


@pytest.mark.parametrize("event,state", [("green", GREEN), ("yellow", YELLOW), ("red", RED)])
@pytest.mark.parametrize("group", [0, 1])
def test_offset_for_places_the_event(group, event, state):
    plan = SignalPlan(green0=21.0, green1=19.0, yellow=3.0, all_red=2.0)
    off = _offset_for(plan, group, event, 2.5)
    s = plan.states(np.array([2.4, 2.6]), off)[group]
    assert s[1] == state and s[0] != state
