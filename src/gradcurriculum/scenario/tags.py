"""Rule-based scenario types ("tags") of contract windows, read only from the stored arrays.

nuPlan tags every scenario with a type (``stopping_at_traffic_light``, ``starting_left_turn``,
``following_lane_with_lead``, ...) and ``--mix`` chooses windows by type. A source's own label
says what it meant to make, not what the window shows, and recorded imports (nuScenes,
Argoverse, nuPlan) often have none. So every window is tagged here by documented rules on
the ego-frame contract arrays alone (``scenario/contract.py``: origin = ego rear axle at the
present, x forward, y left, headings relative to the present ego heading, 10 Hz): the same
rules tag every source, and each rule can be checked by hand on a constructed window.

``TAGS`` is an ordered registry, most specific first: name -> (predicate, one-line rule).
``tag_batch`` gives the multi-label flags (a window can be a lane change *and* near many
vehicles); ``primary_type`` the first true tag in that priority order, so every window gets
exactly one type; the last tag, ``on_lane_no_lead``, is true exactly when no other is.

Kinematics come from positions, as in ``realism.py`` and for the same reason (recorded
poses jitter by centimetres; the stored velocity channels are made differently by each
source): differences over ``DIFF_SPAN_STEPS`` = 5 frames (h = 0.5 s) of the 101-frame
window p[0..100] (frame 20 = the present):

- span speed s_i = |p[i+5] - p[i]| / 0.5 s, the mean speed over [i, i+5], i = 0 ... 95;
- speed now v0 = |p[25] - p[15]| / 1.0 s (central, 0.5 s each side of the present);
- stopped now: every span touching [present - 0.5 s, present + ``STATIONARY_HOLD_S`` = 2 s]
  has s_i < ``STOP_SPEED_MPS`` = 0.5 m/s;
- moving now: v0 >= ``MOVING_SPEED_MPS`` = 1 m/s; stops in the future: moving now and some
  future span i >= 21 has s_i < 0.5 m/s; the stop pose is the ego pose at the first such i;
- turn angle: the unwrapped heading change from the present to 8.0 s (sum of the wrapped
  one-step changes; left = positive); path: the arc length present -> 8.0 s;
- lateral acceleration a_lat,i = (v_i x a_i) / |v_i| with v_i = (p[i+5] - p[i-5]) / 1 s and
  a_i = (p[i+5] - 2 p[i] + p[i-5]) / 0.25 s^2, i = 5 ... 95; 0 where |v_i| < 0.5 m/s
  (a circle of radius R at speed v gives v^2 / R within 0.5 % at 5 m/s on 10 m).

Map and agent vocabulary:

- connector: a lane whose light is known (green, yellow or red). Lights sit on lane
  connectors (junction-internal lanes), nuPlan style; other lanes are "unknown".
- cross lane: a lane point whose heading is 60-120 deg either side of the present ego
  heading (a crossing street, or a junction's turning lane). It stands in for a junction
  where a source stores no lights (the nuScenes imports do not).
- in the ego's lane: a vehicle (``is_vehicle``) whose position, in the ego's own pose *at the
  same future step* (so a lead stays in lane through a curve), has |y| < ``LEAD_LATERAL_M``
  = 1.5 m and whose heading is within ``LEAD_HEADING_DEG`` = 20 deg of the ego's; a step
  where it is not observed does not count. The lead at a step is the nearest such vehicle at
  least 3 m ahead; "for most of the first 3 s" = in >= ``LEAD_MIN_FRACTION`` = 60 % of the
  future steps 0.1 ... 3.0 s (a cut-in that takes over still leads).
- distances to agents are from the ego rear axle to the agent's box centre, as stored.

Rules, in priority order (the constants below hold every number, with units):

1. ``stopping_at_traffic_light``: stops in the future, and a point of a red or yellow
   connector lies just ahead of the stop pose: in its frame x in [-2, 15] m, |y| <= 2 m,
   heading within 45 deg (the ego's own approach; 15 m leaves room for one queued car).
2. ``stationary_at_traffic_light``: stopped now, and a red connector point lies just ahead of
   the present pose (same box).
3. ``stopping_with_lead``: stops in the future, and at the stop step a vehicle in the ego's
   lane (in the stop pose) is 3-15 m ahead.
4. ``waiting_for_pedestrian_to_cross``: the ego is slow now (v0 <= 3 m/s; judged at the
   present) or stops in the future (judged at the stop step, pedestrian positions of that
   step), and a pedestrian then lies ahead (x in [0, 15] m, |y| <= 8 m in that pose) inside
   a crosswalk polygon or within 1.5 m of its edge (ray casting and point-to-segment
   distance on the 30-point exteriors).
5. ``starting_left_turn`` / 6. ``starting_right_turn``: turn angle > +45 / < -45 deg, path
   >= 5 m (a stopped car's heading is noise), and a junction near the turn: a connector or
   cross-lane point within 15 m of the ego's path from the present to the turn's onset (the
   first step whose heading change reaches 10 deg). A U-turn counts as a left turn. A bend
   tighter than ~17 m radius passes too (its own lane reads as a cross lane within 15 m of
   the onset); a 30 m bend does not (those points are 25 m from it).
7. ``starting_straight_traffic_light_intersection_traversal``: |turn angle| <= 30 deg, path
   >= 10 m, and the future path passes within 2 m of the middle point of a straight
   connector (its end heading within 30 deg of its start heading), heading within 30 deg of
   it: the ego drives half-way along a straight connector, not across one, and not just
   past the shared entry of a turning one.
8. ``changing_lane``: |turn angle| <= 15 deg, path >= 10 m, and the final lateral shift is
   2.5-5 m either side. The shift is y_f - x_f tan(theta_f / 2) (final position x_f, y_f,
   final heading theta_f): the lateral offset from the chord of a circular arc ending at
   that heading, so a road's bend (any arc: shift 0) is not read as a lane change, while a
   lane change on a straight road gives y_f and one of offset d on a bend gives d exactly.
   This refines the plain "y_f in 2.5-5 m with a final heading within 15 deg", which a
   gentle bend (800 m radius over 80 m: y_f = 4 m, theta_f = 6 deg) passes.
8a. ``cut_in``: a vehicle at least 2.5 m to the side (in the ego's pose) at the first future
   step is in the ego's lane 3-30 m ahead at some step within 5 s, while the ego keeps its own
   lane (|lateral shift| < 1.5 m): the other car changed lanes, not the ego. (Not a nuPlan type;
   it finds SUMO's scripted cut-ins, ``sim.sumo.events``.)
8b. ``lead_braking_hard``: a vehicle in the ego's lane 3-40 m ahead slows at more than 3 m/s^2
   (span speeds of its stored positions, 0.5 s apart) within the first 5 s.
9. ``high_lateral_acceleration``: max |a_lat| over the window > 2 m/s^2.
10. ``behind_long_vehicle``: the lead is >= 8 m long and 3-30 m ahead (rear axle to its
    centre: a 2 s gap at 10 m/s) for most of the first 3 s; moving or not.
11. ``following_lane_with_lead``: moving now, and a lead 3 m to max(40 m, 3 s x v0) ahead for
    most of the first 3 s (a 3 s time gap: above 13.3 m/s a lead beyond 40 m still leads;
    leads on fast urban streets are often 40-50 m ahead).
12. ``stationary_in_traffic``: stopped now, >= 3 vehicles within 10 m now.
13. ``near_multiple_vehicles``: >= 6 vehicles within 20 m now.
14. ``stationary``: every span speed of the window <= 0.5 m/s (the ego never moves).
15. ``high_magnitude_speed``: v0 > 11 m/s.
16. ``low_magnitude_speed``: 0.3 <= v0 <= 3 m/s.
17. ``on_lane_no_lead`` (the fallback): no other rule fires. (19 rules with 8a and 8b.)

The light one-hot is the state at the present, so rule 1 reads "stops at a light that is
red or yellow now". A store without lights or crosswalks (the nuScenes imports) can never
show rules 1, 2, 4 or 7 and finds junctions for rules 5-6 only by cross lanes: read its mix
with that in mind. The names are nuPlan's (its logs carry its own labels); the rules and
numbers here are ours.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from functools import cached_property
from typing import NamedTuple

import numpy as np
import pandas as pd

from gradcurriculum.scenario.contract import DT_S, FIELD_BY_NAME, GREEN, NUM_FUTURE, RED, UNKNOWN, YELLOW
from gradcurriculum.scenario.features import wrap_angle
from gradcurriculum.scenario.realism import DIFF_SPAN_STEPS, PRESENT, STANDSTILL_SPEED_MPS, ego_window_xy_heading

# Ego motion.
STOP_SPEED_MPS = STANDSTILL_SPEED_MPS  # [m/s] a 0.5 s span slower than this is "stopped"
MOVING_SPEED_MPS = 1.0  # [m/s] speed now at least this is "moving now"
STATIONARY_HOLD_S = 2.0  # [s] "stopped now" holds from the present through this much future
STATIONARY_MAX_SPEED_MPS = 0.5  # [m/s] "stationary": no span of the window is faster
HIGH_SPEED_MPS = 11.0  # [m/s] high_magnitude_speed: speed now above this
LOW_SPEED_MPS = (0.3, 3.0)  # [m/s] low_magnitude_speed: speed now within (inclusive)
HIGH_LAT_ACCEL_MPS2 = 2.0  # [m/s^2] high_lateral_acceleration: max |a_lat| above this

# Traffic lights: a connector point "just ahead" of a pose, in that pose's frame.
LIGHT_AHEAD_M = 15.0  # [m] at most this far ahead of the rear axle
LIGHT_BEHIND_M = 2.0  # [m] or this little behind it
LIGHT_LATERAL_M = 2.0  # [m] |y| at most (the ego's own lane)
LIGHT_HEADING_DEG = 45.0  # [deg] connector heading within this of the pose's

# Turns and junctions.
TURN_MIN_DEG = 45.0  # [deg] |heading change over the future| above this is a turn
TURN_MIN_PATH_M = 5.0  # [m] a turn needs at least this much future path
TURN_ONSET_DEG = 10.0  # [deg] the turn's onset: the first step whose heading change reaches this
JUNCTION_RADIUS_M = 15.0  # [m] a connector / cross lane this close to the path up to the onset
CROSS_LANE_DEG = (60.0, 120.0)  # [deg] |lane heading - present ego heading| of a cross lane
STRAIGHT_MAX_DEG = 30.0  # [deg] straight traversal: |heading change over the future| at most
PASS_RADIUS_M = 2.0  # [m] the path passes a connector point this close ...
PASS_HEADING_DEG = 30.0  # [deg] ... heading within this of the ego's there
TRAVERSAL_MIN_PATH_M = 10.0  # [m] future path of a straight traversal
PATH_STRIDE_STEPS = 2  # junction test: path points every 0.2 s (<= 3 m apart at 15 m/s) ...
JUNCTION_POINT_STRIDE = 5  # ... against every 5th lane point (10 per lane)

# Lane change.
LANE_CHANGE_SHIFT_M = (2.5, 5.0)  # [m] |final lateral shift| within (about one lane)
LANE_CHANGE_HEADING_DEG = 15.0  # [deg] |heading change over the future| at most
LANE_CHANGE_MIN_PATH_M = 10.0  # [m]

# Leads, agents.
LEAD_X_M = (3.0, 40.0)  # [m] a lead's x in the ego's pose at the same step ...
LEAD_MAX_HEADWAY_S = 3.0  # [s] ... or up to this time gap at the present speed, where longer (> 13.3 m/s)
LEAD_LATERAL_M = 1.5  # [m] |y| below this: in the ego's lane
LEAD_HEADING_DEG = 20.0  # [deg] heading within this of the ego's
LEAD_HORIZON_S = 3.0  # [s] "for most of the first 3 s"
LEAD_MIN_FRACTION = 0.6  # share of those steps
CUT_IN_HORIZON_S = 5.0  # [s] cut_in: the other vehicle takes the ego's lane within this much future
CUT_IN_FROM_LATERAL_M = 2.5  # [m] ... from at least this far to the side (in the ego's pose) at the first step
CUT_IN_X_M = (3.0, 30.0)  # [m] ... and leads within this range ahead once in the lane
CUT_IN_EGO_MAX_SHIFT_M = 1.5  # [m] ... while the ego itself keeps its lane (|lateral shift| below this)
HARD_BRAKE_MPS2 = 3.0  # [m/s^2] lead_braking_hard: the lead's deceleration (0.5 s spans) exceeds this
HARD_BRAKE_HORIZON_S = 5.0  # [s] ... within this much future, while it leads 3-40 m ahead
LONG_VEHICLE_M = 8.0  # [m] behind_long_vehicle: lead length at least
LONG_LEAD_MAX_M = 30.0  # [m] ... at most this far ahead (rear axle to its centre: a 2 s gap at 10 m/s)
STOP_LEAD_MAX_M = 15.0  # [m] stopping_with_lead: lead at most this far ahead at the stop
PED_SLOW_SPEED_MPS = 3.0  # [m/s] waiting_for_pedestrian_to_cross: speed now at most
PED_AHEAD_M = 15.0  # [m] pedestrian x within [0, this]
PED_LATERAL_M = 8.0  # [m] pedestrian |y| at most
CROSSWALK_NEAR_M = 1.5  # [m] a pedestrian inside a crosswalk polygon or this close to its edge is on or near it
TRAFFIC_RADIUS_M, TRAFFIC_MIN_VEHICLES = 10.0, 3  # stationary_in_traffic
MULTIPLE_RADIUS_M, MULTIPLE_MIN_VEHICLES = 20.0, 6  # near_multiple_vehicles

FIELDS_USED = ("ego_past", "ego_future", "neighbors_past", "neighbors_valid", "neighbors_future",
               "neighbors_future_valid", "lanes", "lanes_valid", "crosswalks", "crosswalks_valid")
_IS_VEHICLE, _IS_PEDESTRIAN = 8, 9  # neighbors_past channels
_LENGTH = 6


def _check(arrays: Mapping[str, np.ndarray]) -> int:
    """Batch size of the contract arrays; KeyError / ValueError naming the bad field."""
    b = None
    for name in FIELDS_USED:
        if name not in arrays:
            raise KeyError(f"scenario tags: field {name!r} missing (expected the contract fields {FIELDS_USED})")
        shape, want = np.shape(arrays[name]), FIELD_BY_NAME[name].shape
        if len(shape) != len(want) + 1 or shape[1:] != want:
            raise ValueError(f"scenario tags: field {name!r} has shape {shape}, expected (B, *{want}) "
                             "(a batch of scenarios along the first axis)")
        if b is not None and shape[0] != b:
            raise ValueError(f"scenario tags: field {name!r} has {shape[0]} scenarios, the others {b}")
        b = shape[0]
    return b


def _deg(x: float) -> float:
    return np.deg2rad(x)


def on_or_near_polygons(points: np.ndarray, polygons: np.ndarray, valid: np.ndarray, near_m: float) -> np.ndarray:
    """(B, N) bool: each point (B, N, 2) lies inside one of the polygons (B, K, M, 2) (exterior rings, their
    valid points (B, K, M) a prefix, closed or not) or within ``near_m`` of one's boundary. Ray casting for
    inside (the even-odd rule), point-to-segment distance for near."""
    n_valid = valid.sum(axis=2)  # (B, K)
    nxt = np.arange(1, polygons.shape[2] + 1)[None, None, :]  # (1, 1, M) index of each edge's end point ...
    nxt = np.where(nxt >= n_valid[..., None], 0, nxt)  # ... the last valid point closes the ring on point 0
    a = polygons  # (B, K, M, 2) edge starts
    b = np.take_along_axis(polygons, np.broadcast_to(nxt, valid.shape)[..., None], axis=2)  # (B, K, M, 2) ends
    edge_ok = valid  # an edge per valid start point
    p = points[:, :, None, None, :]  # (B, N, 1, 1, 2)
    a, b, edge_ok = a[:, None], b[:, None], edge_ok[:, None]  # (B, 1, K, M, ...)
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)  # (B, N, K, M)
    dist = np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)
    near = (edge_ok & (dist <= near_m)).any(axis=(2, 3))  # (B, N)
    py, px = p[..., 1], p[..., 0]
    y1, y2, x1, x2 = a[..., 1], b[..., 1], a[..., 0], b[..., 0]
    straddle = (y1 > py) != (y2 > py)
    x_cross = x1 + (py - y1) * (x2 - x1) / np.where(straddle, y2 - y1, 1.0)
    crossings = (edge_ok & straddle & (px < x_cross)).sum(axis=3)  # (B, N, K)
    return near | (crossings % 2 == 1).any(axis=2)


class Window:
    """The derived quantities of a batch of windows that the rules share, each computed once
    on first use. All (B,) unless noted; positions [m], speeds [m/s], angles [rad]."""

    def __init__(self, arrays: Mapping[str, np.ndarray]):
        self.b = _check(arrays)
        self.arrays = arrays
        self.xy, self.heading = ego_window_xy_heading(arrays)  # (B, 101, 2), (B, 101) float64

    # ---- ego motion
    @cached_property
    def span_speed(self) -> np.ndarray:
        """(B, 96) mean speed over frames [i, i + 5]."""
        k = DIFF_SPAN_STEPS
        return np.linalg.norm(self.xy[:, k:] - self.xy[:, :-k], axis=-1) / (k * DT_S)

    @cached_property
    def speed_now(self) -> np.ndarray:
        """v0: mean speed over [present - 0.5 s, present + 0.5 s]."""
        k = DIFF_SPAN_STEPS
        return np.linalg.norm(self.xy[:, PRESENT + k] - self.xy[:, PRESENT - k], axis=-1) / (2 * k * DT_S)

    @cached_property
    def moving_now(self) -> np.ndarray:
        return self.speed_now >= MOVING_SPEED_MPS

    @cached_property
    def stopped_now(self) -> np.ndarray:
        k, hold = DIFF_SPAN_STEPS, int(round(STATIONARY_HOLD_S / DT_S))
        spans = self.span_speed[:, PRESENT - k:PRESENT + hold - k + 1]  # spans inside [-0.5 s, +2 s]
        return (spans < STOP_SPEED_MPS).all(axis=1)

    @cached_property
    def stop_frame(self) -> np.ndarray:
        """(B,) int: the first future frame (21 ... 95) whose span is slower than STOP_SPEED_MPS; -1 if none."""
        slow = self.span_speed[:, PRESENT + 1:] < STOP_SPEED_MPS  # (B, 75) spans starting at frames 21 ... 95
        return np.where(slow.any(axis=1), slow.argmax(axis=1) + PRESENT + 1, -1)

    @cached_property
    def stops(self) -> np.ndarray:
        """Moving now and stops within the future."""
        return self.moving_now & (self.stop_frame >= 0)

    @cached_property
    def stop_pose(self) -> np.ndarray:
        """(B, 3) x, y, heading at the stop frame (the present pose where the ego does not stop)."""
        i = np.maximum(self.stop_frame, PRESENT)
        rows = np.arange(self.b)
        return np.concatenate([self.xy[rows, i], self.heading[rows, i][:, None]], axis=1)

    @cached_property
    def present_pose(self) -> np.ndarray:
        """(B, 3) x, y, heading at the present (0, 0, 0 in a well-formed store)."""
        return np.concatenate([self.xy[:, PRESENT], self.heading[:, PRESENT, None]], axis=1)

    @cached_property
    def turn_cum(self) -> np.ndarray:
        """(B, 81) unwrapped heading change from the present, frames 20 ... 100 (0 at the present)."""
        step = wrap_angle(np.diff(self.heading[:, PRESENT:], axis=1))  # (B, 80)
        return np.concatenate([np.zeros((self.b, 1)), np.cumsum(step, axis=1)], axis=1)

    @cached_property
    def turn(self) -> np.ndarray:
        return self.turn_cum[:, -1]

    @cached_property
    def path_m(self) -> np.ndarray:
        return np.linalg.norm(np.diff(self.xy[:, PRESENT:], axis=1), axis=-1).sum(axis=1)

    @cached_property
    def max_lat_accel(self) -> np.ndarray:
        k, h = DIFF_SPAN_STEPS, DIFF_SPAN_STEPS * DT_S
        v = (self.xy[:, 2 * k:] - self.xy[:, :-2 * k]) / (2 * h)  # (B, 91, 2) at frames 5 ... 95
        a = (self.xy[:, 2 * k:] - 2.0 * self.xy[:, k:-k] + self.xy[:, :-2 * k]) / h**2  # (B, 91, 2)
        speed = np.linalg.norm(v, axis=-1)
        cross = v[..., 0] * a[..., 1] - v[..., 1] * a[..., 0]
        lat = np.where(speed >= STANDSTILL_SPEED_MPS, np.abs(cross) / np.maximum(speed, 1e-9), 0.0)
        return lat.max(axis=1)

    @cached_property
    def lateral_shift(self) -> np.ndarray:
        """Final lateral offset from the chord of the circular arc that ends at the final heading [m]."""
        theta = wrap_angle(self.heading[:, -1])
        return self.xy[:, -1, 1] - self.xy[:, -1, 0] * np.tan(theta / 2.0)

    # ---- map
    @cached_property
    def lane_slots(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Lanes (B, 40, 50, 7) float32, point validity (B, 40, 50), light state per lane (B, 40) (UNKNOWN for
        padding; the one-hot is broadcast along a lane, so its first point tells)."""
        lanes = np.asarray(self.arrays["lanes"], dtype=np.float32)
        valid = np.asarray(self.arrays["lanes_valid"], dtype=bool)
        onehot = lanes[:, :, 0, 3:7]  # (B, 40, 4) green, yellow, red, unknown
        light = np.where(onehot.max(axis=-1) > 0.5, onehot.argmax(axis=-1), UNKNOWN)
        return lanes, valid, np.where(valid[:, :, 0], light, UNKNOWN)

    @cached_property
    def connector(self) -> np.ndarray:
        """(B, 40) lanes with a known light."""
        light = self.lane_slots[2]
        return (light == GREEN) | (light == YELLOW) | (light == RED)

    def light_ahead(self, pose: np.ndarray, states: tuple[int, ...]) -> np.ndarray:
        """A point of a lane whose light is one of ``states`` lies just ahead of ``pose`` (B, 3) (the LIGHT_* box)."""
        lanes, valid, light = self.lane_slots
        d = lanes[..., :2] - pose[:, None, None, :2].astype(np.float32)  # (B, 40, 50, 2)
        c, s = np.cos(pose[:, 2])[:, None, None], np.sin(pose[:, 2])[:, None, None]
        x, y = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]  # (B, 40, 50) in the pose's frame
        box = ((x >= -LIGHT_BEHIND_M) & (x <= LIGHT_AHEAD_M) & (np.abs(y) <= LIGHT_LATERAL_M)
               & (np.abs(wrap_angle(lanes[..., 2] - pose[:, 2, None, None])) <= _deg(LIGHT_HEADING_DEG)))
        return (box & valid & np.isin(light, states)[:, :, None]).any(axis=(1, 2))

    @cached_property
    def junction_near_turn(self) -> np.ndarray:
        lanes, valid, _ = self.lane_slots
        pts = lanes[:, :, ::JUNCTION_POINT_STRIDE]  # (B, 40, 10, 7): a 15 m radius needs no finer points
        rel = np.abs(wrap_angle(pts[..., 2]))  # lane heading relative to the present ego heading
        cross = (rel >= _deg(CROSS_LANE_DEG[0])) & (rel <= _deg(CROSS_LANE_DEG[1]))
        marks = (cross | self.connector[:, :, None]) & valid[:, :, ::JUNCTION_POINT_STRIDE]  # (B, 40, 10)
        p = marks.shape[1] * marks.shape[2]  # P = 400 points (explicit: B may be 0)
        marks, pts = marks.reshape(self.b, p), pts[..., :2].reshape(self.b, p, 2)  # (B, P), (B, P, 2)
        turned = np.abs(self.turn_cum) >= _deg(TURN_ONSET_DEG)  # (B, 81) frames 20 ... 100
        onset = np.where(turned.any(axis=1), turned.argmax(axis=1), turned.shape[1] - 1) + PRESENT  # (B,) frame
        path = self.xy[:, PRESENT::PATH_STRIDE_STEPS].astype(np.float32)  # (B, Q, 2) Q = 41
        before = np.arange(PRESENT, self.xy.shape[1], PATH_STRIDE_STEPS)[None, :] <= onset[:, None]  # (B, Q)
        d2 = ((path[:, :, None, 0] - pts[:, None, :, 0]) ** 2
              + (path[:, :, None, 1] - pts[:, None, :, 1]) ** 2)  # (B, Q, P), x and y apart to keep it 3-d
        return ((d2 <= JUNCTION_RADIUS_M**2) & before[:, :, None] & marks[:, None, :]).any(axis=(1, 2))

    @cached_property
    def passes_straight_connector(self) -> np.ndarray:
        lanes, valid, _ = self.lane_slots
        n = valid.sum(axis=2)  # (B, 40) points per lane (all 50 for a real lane)
        last, mid = np.maximum(n - 1, 0)[..., None, None], (np.maximum(n - 1, 0) // 2)[..., None, None]
        h_last = np.take_along_axis(lanes[..., 2], last[..., 0], axis=2)[..., 0]  # (B, 40)
        straight = np.abs(wrap_angle(h_last - lanes[:, :, 0, 2])) <= _deg(STRAIGHT_MAX_DEG)
        mid_pt = np.take_along_axis(lanes, mid, axis=2)[:, :, 0]  # (B, 40, 7) each lane's middle point
        use = self.connector & straight & (n > 0)  # (B, 40)
        path = self.xy[:, PRESENT:].astype(np.float32)  # (B, 81, 2) every step: the test point is a single one
        d2 = ((path[:, :, None, 0] - mid_pt[:, None, :, 0]) ** 2
              + (path[:, :, None, 1] - mid_pt[:, None, :, 1]) ** 2)  # (B, 81, 40)
        ego_h = self.heading[:, PRESENT:, None]  # (B, 81, 1)
        along = np.abs(wrap_angle(mid_pt[:, None, :, 2] - ego_h)) <= _deg(PASS_HEADING_DEG)  # (B, 81, 40)
        return ((d2 <= PASS_RADIUS_M**2) & along & use[:, None]).any(axis=(1, 2))

    # ---- agents
    @cached_property
    def agents_now(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Present positions (B, 20, 2), vehicle mask (B, 20), pedestrian mask (B, 20); valid slots only."""
        nb = np.asarray(self.arrays["neighbors_past"], dtype=np.float64)[:, :, PRESENT]  # (B, 20, 11)
        valid = np.asarray(self.arrays["neighbors_valid"], dtype=bool)
        return nb[..., :2], valid & (nb[..., _IS_VEHICLE] > 0.5), valid & (nb[..., _IS_PEDESTRIAN] > 0.5)

    def vehicles_within(self, radius_m: float) -> np.ndarray:
        xy, vehicle, _ = self.agents_now
        return (vehicle & (np.linalg.norm(xy, axis=-1) <= radius_m)).sum(axis=1)

    @cached_property
    def in_lane(self) -> tuple[np.ndarray, np.ndarray]:
        """(B, 20, 80) vehicle in the ego's lane at each future step (any x), and its x [m] there,
        both in the ego's pose at the same step."""
        nb = np.asarray(self.arrays["neighbors_future"], dtype=np.float64)  # (B, 20, 80, 3)
        ego = self.xy[:, None, PRESENT + 1:]  # (B, 1, 80, 2)
        ego_h = self.heading[:, None, PRESENT + 1:]  # (B, 1, 80)
        d = nb[..., :2] - ego
        c, s = np.cos(ego_h), np.sin(ego_h)
        x, y = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]  # (B, 20, 80)
        same_way = np.abs(wrap_angle(nb[..., 2] - ego_h)) <= _deg(LEAD_HEADING_DEG)
        valid = np.asarray(self.arrays["neighbors_future_valid"], dtype=bool)
        vehicle = self.agents_now[1][:, :, None]
        return valid & vehicle & same_way & (np.abs(y) < LEAD_LATERAL_M), x

    @cached_property
    def lead(self) -> tuple[np.ndarray, np.ndarray]:
        """The lead at each of the first LEAD_HORIZON_S of future steps: the nearest vehicle in the ego's lane at
        least LEAD_X_M[0] ahead: its x (B, n) [m] (inf where none) and length (B, n) [m]."""
        lane, x = self.in_lane
        n = int(round(LEAD_HORIZON_S / DT_S))
        x = np.where(lane[:, :, :n] & (x[:, :, :n] >= LEAD_X_M[0]), x[:, :, :n], np.inf)  # (B, 20, n)
        slot = x.argmin(axis=1)[:, None]  # (B, 1, n)
        length = np.asarray(self.arrays["neighbors_past"], dtype=np.float64)[:, :, PRESENT, _LENGTH]  # (B, 20)
        lead_len = np.take_along_axis(np.broadcast_to(length[:, :, None], x.shape), slot, axis=1)[:, 0]
        return np.take_along_axis(x, slot, axis=1)[:, 0], lead_len

    def lead_for_most(self, x_max_m: float | np.ndarray, min_length_m: float = 0.0) -> np.ndarray:
        """The lead (at most x_max_m (scalar or (B,)) ahead, at least min_length_m long) exists in at least
        LEAD_MIN_FRACTION of the first LEAD_HORIZON_S of future steps (not necessarily the same vehicle: a cut-in
        still leads)."""
        x, length = self.lead
        ok = (x <= np.reshape(x_max_m, (-1, 1))) & (length >= min_length_m)  # (B, n)
        return ok.mean(axis=1) >= LEAD_MIN_FRACTION if ok.shape[1] else np.zeros(self.b, dtype=bool)

    @cached_property
    def lead_at_stop(self) -> np.ndarray:
        lane, x = self.in_lane
        j = np.clip(self.stop_frame - PRESENT - 1, 0, NUM_FUTURE - 1)[:, None, None]  # future step of the stop
        at_lane, at_x = np.take_along_axis(lane, j, axis=2)[..., 0], np.take_along_axis(x, j, axis=2)[..., 0]
        return (at_lane & (at_x >= LEAD_X_M[0]) & (at_x <= STOP_LEAD_MAX_M)).any(axis=1)

    @cached_property
    def lateral_in_ego_pose(self) -> np.ndarray:
        """(B, 20, 80) each neighbour's y [m] in the ego's own pose at the same future step."""
        nb = np.asarray(self.arrays["neighbors_future"], dtype=np.float64)  # (B, 20, 80, 3)
        d = nb[..., :2] - self.xy[:, None, PRESENT + 1:]  # (B, 20, 80, 2)
        h = self.heading[:, None, PRESENT + 1:]  # (B, 1, 80)
        return -np.sin(h) * d[..., 0] + np.cos(h) * d[..., 1]

    @cached_property
    def cut_in(self) -> np.ndarray:
        """A vehicle beside the ego at the first future step moves into its lane ahead within CUT_IN_HORIZON_S,
        while the ego keeps its own lane."""
        lane, x = self.in_lane  # (B, 20, 80)
        n = int(round(CUT_IN_HORIZON_S / DT_S))
        valid = np.asarray(self.arrays["neighbors_future_valid"], dtype=bool)
        beside = valid[:, :, 0] & (np.abs(self.lateral_in_ego_pose[:, :, 0]) >= CUT_IN_FROM_LATERAL_M)  # (B, 20)
        leads = (lane[:, :, :n] & (x[:, :, :n] >= CUT_IN_X_M[0]) & (x[:, :, :n] <= CUT_IN_X_M[1])).any(axis=2)
        keeps_lane = np.abs(self.lateral_shift) < CUT_IN_EGO_MAX_SHIFT_M
        return (beside & leads).any(axis=1) & keeps_lane

    @cached_property
    def lead_braking_hard(self) -> np.ndarray:
        """A vehicle leading the ego (in its lane, 3-40 m ahead) slows at more than HARD_BRAKE_MPS2 over a 0.5 s
        span within HARD_BRAKE_HORIZON_S; speeds from its stored positions (0.5 s spans)."""
        lane, x = self.in_lane  # (B, 20, 80)
        n = int(round(HARD_BRAKE_HORIZON_S / DT_S))
        k = DIFF_SPAN_STEPS
        nb = np.asarray(self.arrays["neighbors_future"], dtype=np.float64)[..., :2]  # (B, 20, 80, 2)
        valid = np.asarray(self.arrays["neighbors_future_valid"], dtype=bool)
        speed = np.linalg.norm(nb[:, :, k:n] - nb[:, :, :n - k], axis=-1) / (k * DT_S)  # (B, 20, n - k) span speeds
        ok = valid[:, :, k:n] & valid[:, :, :n - k]
        decel = (speed[:, :, :-k] - speed[:, :, k:]) / (k * DT_S)  # (B, 20, n - 2k) [m/s^2], > 0 when slowing
        ok = ok[:, :, :-k] & ok[:, :, k:]
        leading = lane[:, :, :n - 2 * k] & (x[:, :, :n - 2 * k] >= LEAD_X_M[0]) & (x[:, :, :n - 2 * k] <= LEAD_X_M[1])
        return (ok & leading & (decel > HARD_BRAKE_MPS2)).any(axis=(1, 2))

    @cached_property
    def pedestrian_at_crosswalk_ahead(self) -> np.ndarray:
        """Where the ego is slow (now if v0 <= PED_SLOW_SPEED_MPS, else at its stop if it stops), a pedestrian
        ahead of that pose (PED_* box, positions at that step) on a crosswalk or within CROSSWALK_NEAR_M of one."""
        slow_now = self.speed_now <= PED_SLOW_SPEED_MPS
        pose = np.where(slow_now[:, None], self.present_pose, self.stop_pose)  # (B, 3)
        at = slow_now | self.stops  # windows with a slow pose
        _, _, ped = self.agents_now
        now_xy = np.asarray(self.arrays["neighbors_past"], dtype=np.float64)[:, :, PRESENT, :2]  # (B, 20, 2)
        j = np.clip(self.stop_frame - PRESENT - 1, 0, NUM_FUTURE - 1)[:, None, None]  # future step of the stop
        fut = np.asarray(self.arrays["neighbors_future"], dtype=np.float64)[..., :2]  # (B, 20, 80, 2)
        stop_xy = np.take_along_axis(fut, j[..., None], axis=2)[:, :, 0]  # (B, 20, 2)
        stop_valid = np.take_along_axis(np.asarray(self.arrays["neighbors_future_valid"], dtype=bool), j, axis=2)
        xy = np.where(slow_now[:, None, None], now_xy, stop_xy)
        ped = ped & (slow_now[:, None] | stop_valid[..., 0])
        d = xy - pose[:, None, :2]
        c, s = np.cos(pose[:, 2])[:, None], np.sin(pose[:, 2])[:, None]
        x, y = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]  # (B, 20) in the slow pose's frame
        ahead = at[:, None] & ped & (x >= 0.0) & (x <= PED_AHEAD_M) & (np.abs(y) <= PED_LATERAL_M)
        rows = np.flatnonzero(ahead.any(axis=1))  # the polygon test only where it can matter (it is the costly part)
        near = np.zeros_like(ahead)
        if len(rows):
            near[rows] = on_or_near_polygons(
                xy[rows], np.asarray(self.arrays["crosswalks"], dtype=np.float64)[rows, ..., :2],
                np.asarray(self.arrays["crosswalks_valid"], dtype=bool)[rows], CROSSWALK_NEAR_M)
        return (ahead & near).any(axis=1)


class Tag(NamedTuple):
    predicate: Callable[[Window], np.ndarray] | None  # (B,) bool; None only for the fallback
    rule: str


FALLBACK = "on_lane_no_lead"

TAGS: dict[str, Tag] = {
    "stopping_at_traffic_light": Tag(
        lambda w: w.stops & w.light_ahead(w.stop_pose, (RED, YELLOW)),
        "moving now, stops within the future, a red/yellow connector just ahead of the stop (x -2..15 m, |y| <= 2 m)"),
    "stationary_at_traffic_light": Tag(
        lambda w: w.stopped_now & w.light_ahead(w.present_pose, (RED,)),
        "stopped now and for the first 2 s, a red connector just ahead (x -2..15 m, |y| <= 2 m)"),
    "stopping_with_lead": Tag(
        lambda w: w.stops & w.lead_at_stop,
        "moving now, stops within the future, a vehicle in the ego's lane 3-15 m ahead at the stop"),
    "waiting_for_pedestrian_to_cross": Tag(
        lambda w: w.pedestrian_at_crosswalk_ahead,
        "slow now (<= 3 m/s) or stopping: a pedestrian ahead of that pose (x 0..15 m, |y| <= 8 m) on a crosswalk "
        "or within 1.5 m of one"),
    "starting_left_turn": Tag(
        lambda w: (w.turn > _deg(TURN_MIN_DEG)) & (w.path_m >= TURN_MIN_PATH_M) & w.junction_near_turn,
        "heading change over the future > +45 deg, path >= 5 m, a connector or cross lane within 15 m before the turn"),
    "starting_right_turn": Tag(
        lambda w: (w.turn < -_deg(TURN_MIN_DEG)) & (w.path_m >= TURN_MIN_PATH_M) & w.junction_near_turn,
        "heading change over the future < -45 deg, path >= 5 m, a connector or cross lane within 15 m before the turn"),
    "starting_straight_traffic_light_intersection_traversal": Tag(
        lambda w: ((np.abs(w.turn) <= _deg(STRAIGHT_MAX_DEG)) & (w.path_m >= TRAVERSAL_MIN_PATH_M)
                   & w.passes_straight_connector),
        "|heading change| <= 30 deg, path >= 10 m, the path passes within 2 m of the middle of a straight connector, "
        "heading along it"),
    "changing_lane": Tag(
        lambda w: ((np.abs(w.turn) <= _deg(LANE_CHANGE_HEADING_DEG)) & (w.path_m >= LANE_CHANGE_MIN_PATH_M)
                   & (np.abs(w.lateral_shift) >= LANE_CHANGE_SHIFT_M[0])
                   & (np.abs(w.lateral_shift) <= LANE_CHANGE_SHIFT_M[1])),
        "|heading change| <= 15 deg, path >= 10 m, final lateral shift off the arc's chord 2.5-5 m"),
    "cut_in": Tag(
        lambda w: w.cut_in,
        "a vehicle >= 2.5 m to the side at the first future step takes the ego's lane 3-30 m ahead within 5 s, "
        "while the ego keeps its lane (|lateral shift| < 1.5 m)"),
    "lead_braking_hard": Tag(
        lambda w: w.lead_braking_hard,
        "a vehicle leading in the ego's lane 3-40 m ahead slows at > 3 m/s^2 (0.5 s spans) within 5 s"),
    "high_lateral_acceleration": Tag(
        lambda w: w.max_lat_accel > HIGH_LAT_ACCEL_MPS2,
        "lateral acceleration (0.5 s differences of position) above 2 m/s^2 somewhere in the window"),
    "behind_long_vehicle": Tag(
        lambda w: w.lead_for_most(LONG_LEAD_MAX_M, LONG_VEHICLE_M),
        "the lead (nearest vehicle in the ego's lane) is >= 8 m long and 3-30 m ahead for most of the first 3 s"),
    "following_lane_with_lead": Tag(
        lambda w: w.moving_now & w.lead_for_most(np.maximum(LEAD_X_M[1], LEAD_MAX_HEADWAY_S * w.speed_now)),
        "moving now, a lead in the ego's lane (|y| < 1.5 m, heading within 20 deg) 3 m to max(40 m, 3 s x speed) "
        "ahead for most of the first 3 s"),
    "stationary_in_traffic": Tag(
        lambda w: w.stopped_now & (w.vehicles_within(TRAFFIC_RADIUS_M) >= TRAFFIC_MIN_VEHICLES),
        "stopped now and for the first 2 s, >= 3 vehicles within 10 m"),
    "near_multiple_vehicles": Tag(
        lambda w: w.vehicles_within(MULTIPLE_RADIUS_M) >= MULTIPLE_MIN_VEHICLES,
        ">= 6 vehicles within 20 m now"),
    "stationary": Tag(
        lambda w: w.span_speed.max(axis=1) <= STATIONARY_MAX_SPEED_MPS,
        "the ego never moves faster than 0.5 m/s in the window"),
    "high_magnitude_speed": Tag(lambda w: w.speed_now > HIGH_SPEED_MPS, "speed now > 11 m/s"),
    "low_magnitude_speed": Tag(
        lambda w: (w.speed_now >= LOW_SPEED_MPS[0]) & (w.speed_now <= LOW_SPEED_MPS[1]),
        "speed now 0.3-3 m/s"),
    FALLBACK: Tag(None, "no other rule fires"),
}
TAG_NAMES = np.array(list(TAGS))  # priority order
FALLBACK_INDEX = len(TAGS) - 1  # the fallback is the last entry


def tag_batch(arrays: Mapping[str, np.ndarray]) -> np.ndarray:
    """(B, len(TAGS)) bool: which rules each window of a batch of contract arrays meets (``store.gather(rows)``,
    or slices of ``store.arrays``), columns in ``TAGS`` order; the fallback column is set exactly where no
    other is. Vectorised over the batch."""
    w = Window(arrays)
    flags = np.zeros((w.b, len(TAGS)), dtype=bool)
    for j, tag in enumerate(TAGS.values()):
        if tag.predicate is not None:
            flags[:, j] = tag.predicate(w)
    flags[:, FALLBACK_INDEX] = ~flags[:, :FALLBACK_INDEX].any(axis=1)
    return flags


def primary_type(flags: np.ndarray) -> np.ndarray:
    """(B,) str: the first true tag of each row in priority order, the fallback where none is."""
    flags = np.asarray(flags, dtype=bool)
    if flags.ndim != 2 or flags.shape[1] != len(TAGS):
        raise ValueError(f"primary_type: flags have shape {flags.shape}, expected (B, {len(TAGS)}) "
                         "(the columns of TAGS, from tag_batch)")
    idx = np.where(flags.any(axis=1), flags.argmax(axis=1), FALLBACK_INDEX)
    return TAG_NAMES[idx]


def store_tags(store, rows: np.ndarray | None = None, chunk_rows: int = 256) -> pd.DataFrame:
    """Tags of a ``ScenarioStore``'s rows (all, or ``rows``), in chunks so a store larger than RAM works
    (a chunk of 256 windows peaks at about 80 MB of intermediates): indexed by scenario_id, columns split,
    the manifest's scenario_type, primary_type, then one bool column per tag."""
    rows = np.arange(len(store)) if rows is None else np.asarray(rows, dtype=np.int64)
    parts = [tag_batch({name: store.arrays[name][rows[i:i + chunk_rows]] for name in FIELDS_USED})
             for i in range(0, len(rows), chunk_rows)]
    flags = np.concatenate(parts) if parts else np.zeros((0, len(TAGS)), dtype=bool)
    m = store.manifest
    df = pd.DataFrame({"split": m["split"].to_numpy()[rows].astype(str),
                       "scenario_type": m["scenario_type"].to_numpy()[rows].astype(str),
                       "primary_type": primary_type(flags)})
    for j, name in enumerate(TAGS):
        df[name] = flags[:, j]
    df.index = pd.Index(store.scenario_ids[rows], name="scenario_id")
    return df
