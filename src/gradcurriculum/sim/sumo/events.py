"""Scripted long-tail events on top of SUMO's own drivers: hard braking and cut-ins (``ScriptedEvents``).

SUMO's drivers brake hard and cut in only when something forces them, so the long-tail types the
family simulator (since removed) scripted were rare in SUMO windows (``scenario.tags``): a lead braking at more than
3 m/s^2 in 0.08 % of them against 3.0 %, a cut-in in 1.7 % against 4.9 %. Both are scripted here
through libsumo, so one engine gives them:

- ``HardBraking``: once a second, every car, truck or bus faster than ``MIN_SPEED_MPS`` with a follower at
  most ``BRAKE_FOLLOWER_M`` behind starts a hard brake with probability ``BRAKE_PROB_PER_S``: its speed is
  commanded down at a deceleration drawn in ``BRAKE_MPS2`` for a duration drawn in ``BRAKE_S`` (at most to
  a stop), then SUMO's driver takes over again. Followers react with their own models, as they would to a
  driver who saw a cat.
- ``CutIns``: once a second, every car faster than ``CUT_IN_MIN_SPEED_MPS`` on a street of several
  lanes, with a moving follower in a neighbouring lane whose front is ``CUT_IN_GAP_M`` behind its
  rear, changes into that lane with probability ``CUT_IN_PROB_PER_S``: it is told to
  (``vehicle.changeLane``) with the lane-change mode that ignores the follower's brake gap but still
  avoids an immediate collision (``LC_MODE_CUT_IN``), for ``CUT_IN_HOLD_S``; the follower brakes with
  its own model. The lane change takes SUMO's ``--lanechange.duration`` (3 s), as a real one does. Only
  where nothing would stop the car within ``CUT_IN_CLEAR_S`` (a light not green, a slow leader, a slow
  car just ahead in the target lane): SUMO's continuous change slides a car that stops half-way sideways
  at zero speed.

Measured on 500 + 100 default windows (seed 0, 20 simulations; ``scenario.tags``, a window may carry
several tags; ``benchmarks/bench_tags.py``): a lead braking hard in 1.5 % of them (0.2 % with the earlier
0.01 per second and no follower condition), a cut-in in 2.8 % (1.0 % with 0.02 per second and gaps up to
15 m); binomial noise on 600 windows is about +-0.6 %. The family simulator's were 3.2 % and 5.3 %.
All seven realism goals still pass (README, "realism").

Every draw hashes (seed, step, vehicle id) instead of consuming a generator, so a run that
reaches the same state makes the same choices whatever else it asks SUMO: the closed loop
re-runs a window's simulation and must meet the stored log exactly at the present.
"""

from __future__ import annotations

import hashlib

import numpy as np

EVERY_STEPS = 10  # decide once a second (10 steps of 0.1 s)
BRAKE_PROB_PER_S = 0.04  # per moving vehicle with a follower and second
MIN_SPEED_MPS = 5.0  # [m/s] only vehicles at least this fast start one
BRAKE_MPS2 = (3.5, 6.0)  # [m/s^2] uniform deceleration of a hard brake
BRAKE_S = (1.0, 2.5)  # [s] uniform duration (a brake ends earlier at a stop)
BRAKING_CLASSES = ("passenger", "truck", "bus")  # vType prefixes (cyclists do not)
BRAKE_FOLLOWER_M = 40.0  # [m] only a vehicle with a follower at most this far behind (the tag's lead range)
STEP_S = 0.1  # [s] SUMO's step (simulate.STEP_S)
SPEED_MODE_DEFAULT = 31  # SUMO's: all checks on
SPEED_MODE_HARD_BRAKE = 31 & ~4  # bit 2 off: may brake harder than the vType's decel


CUT_IN_PROB_PER_S = 0.5  # per eligible car and second (eligible is rare: a close follower in the next lane)
CUT_IN_MIN_SPEED_MPS = 5.0  # [m/s] the cutting car moves at least this fast, its new follower at least 2 m/s
CUT_IN_CLEAR_S = 4.0  # [s] nothing may stop the cutting car this soon: no red or yellow light, no slow leader
CUT_IN_LEADER_GAP_M = 15.0  # [m] ... a leader in the target lane at least this far ahead, or moving
CUT_IN_GAP_M = (2.0, 25.0)  # [m] the new follower's front this far behind the cutting car's rear
CUT_IN_HOLD_S = 4.0  # [s] the request (and its lane-change mode) holds this long, then SUMO's driver decides
LC_MODE_DEFAULT = 1621  # SUMO's default lane-change mode
LC_MODE_CUT_IN = 1621 - (0b10 << 8) + (0b01 << 8)  # bits 8-9 = 01: TraCI changes avoid collisions only
CUT_IN_CLASSES = ("passenger",)


def _uniforms(seed: int, step: int, vehicle: str, event: str = "") -> tuple[float, float, float]:
    """Three independent U(0, 1) draws for (seed, step, vehicle[, event])."""
    key = f"{int(seed)}/{int(step)}/{vehicle}" + (f"/{event}" if event else "")
    digest = hashlib.blake2b(key.encode(), digest_size=12).digest()
    a, b, c = (int.from_bytes(digest[i:i + 4], "little") / 2**32 for i in (0, 4, 8))
    return a, b, c


class HardBraking:
    """Call ``after_step(libsumo, k)`` after every ``simulationStep`` (k = steps taken - 1)."""

    def __init__(self, seed: int, prob_per_s: float | None = None):
        self.seed = int(seed)
        self.prob = float(BRAKE_PROB_PER_S if prob_per_s is None else prob_per_s)
        self.exclude: set[str] = set()  # e.g. the planner-driven ego of a closed-loop run
        self.active: dict[str, tuple[int, float, float, int]] = {}  # vehicle -> (start step, speed, decel, end)

    def after_step(self, libsumo, k: int) -> None:
        if self.active:
            alive = set(libsumo.vehicle.getIDList())
            for vid, (k0, v0, decel, until) in list(self.active.items()):
                if vid not in alive or vid in self.exclude:
                    del self.active[vid]
                elif k >= until:
                    libsumo.vehicle.setSpeed(vid, -1.0)  # hand back to the car-following model
                    libsumo.vehicle.setSpeedMode(vid, SPEED_MODE_DEFAULT)
                    del self.active[vid]
                else:
                    libsumo.vehicle.setSpeed(vid, max(v0 - decel * (k - k0 + 1) * STEP_S, 0.0))
        if self.prob <= 0.0 or k % EVERY_STEPS:
            return
        for vid in libsumo.vehicle.getIDList():
            if vid in self.exclude or vid in self.active:
                continue
            u, du, dd = _uniforms(self.seed, k, vid)
            if u >= self.prob:
                continue
            if not libsumo.vehicle.getTypeID(vid).startswith(BRAKING_CLASSES):
                continue
            speed = libsumo.vehicle.getSpeed(vid)
            if speed < MIN_SPEED_MPS:
                continue
            follower, gap = libsumo.vehicle.getFollower(vid, BRAKE_FOLLOWER_M)
            if not follower or not 0.0 <= gap <= BRAKE_FOLLOWER_M:
                continue  # nobody behind sees it: no scenario would show it
            decel = BRAKE_MPS2[0] + du * (BRAKE_MPS2[1] - BRAKE_MPS2[0])
            duration = min(BRAKE_S[0] + dd * (BRAKE_S[1] - BRAKE_S[0]), speed / decel)
            # SUMO caps a commanded slow-down at the vType's comfortable deceleration (2.5 m/s^2 for cars);
            # this speed mode lifts that cap and keeps every safety check (safe gap, right of way, lights).
            libsumo.vehicle.setSpeedMode(vid, SPEED_MODE_HARD_BRAKE)
            self.active[vid] = (k, speed, decel, k + int(np.ceil(duration / STEP_S)))
            libsumo.vehicle.setSpeed(vid, max(speed - decel * STEP_S, 0.0))


class CutIns:
    """Call ``after_step(libsumo, k)`` after every ``simulationStep`` (k = steps taken - 1)."""

    def __init__(self, seed: int, prob_per_s: float | None = None):
        self.seed = int(seed)
        self.prob = float(CUT_IN_PROB_PER_S if prob_per_s is None else prob_per_s)
        self.exclude: set[str] = set()
        self.active: dict[str, int] = {}  # vehicle -> the step its request ends

    def after_step(self, libsumo, k: int) -> None:
        if self.active:
            alive = set(libsumo.vehicle.getIDList())
            for vid, until in list(self.active.items()):
                if vid not in alive or vid in self.exclude:
                    del self.active[vid]
                elif k >= until:
                    libsumo.vehicle.setLaneChangeMode(vid, LC_MODE_DEFAULT)
                    del self.active[vid]
        if self.prob <= 0.0 or k % EVERY_STEPS:
            return
        for vid in libsumo.vehicle.getIDList():
            if vid in self.exclude or vid in self.active:
                continue
            u, side_u, _ = _uniforms(self.seed, k, vid, "cut_in")
            if u >= self.prob or not libsumo.vehicle.getTypeID(vid).startswith(CUT_IN_CLASSES):
                continue
            edge, speed = libsumo.vehicle.getRoadID(vid), libsumo.vehicle.getSpeed(vid)
            if edge.startswith(":") or speed < CUT_IN_MIN_SPEED_MPS or self._stops_soon(libsumo, vid, speed):
                continue
            lane, lanes = libsumo.vehicle.getLaneIndex(vid), libsumo.edge.getLaneNumber(edge)
            sides = [(1, libsumo.vehicle.getLeftFollowers, libsumo.vehicle.getLeftLeaders),
                     (-1, libsumo.vehicle.getRightFollowers, libsumo.vehicle.getRightLeaders)]
            for step_, followers, leaders in sides if side_u < 0.5 else sides[::-1]:
                target = lane + step_
                if not 0 <= target < lanes:
                    continue
                allowed = libsumo.lane.getAllowed(f"{edge}_{target}")  # () means every class
                if allowed and "passenger" not in allowed:  # a sidewalk or a bus lane
                    continue
                near = [(f, gap) for f, gap in followers(vid) if CUT_IN_GAP_M[0] <= gap <= CUT_IN_GAP_M[1]
                        and libsumo.vehicle.getSpeed(f) >= 2.0]
                blocked = any(gap < CUT_IN_LEADER_GAP_M and libsumo.vehicle.getSpeed(ld) < 0.5 * speed
                              for ld, gap in leaders(vid))
                if near and not blocked:
                    libsumo.vehicle.setLaneChangeMode(vid, LC_MODE_CUT_IN)
                    libsumo.vehicle.changeLane(vid, target, CUT_IN_HOLD_S)
                    self.active[vid] = k + int(round(CUT_IN_HOLD_S / STEP_S))
                    break


    @staticmethod
    def _stops_soon(libsumo, vid: str, speed: float) -> bool:
        """A light that is not green within CUT_IN_CLEAR_S of driving, or a slow leader that close: the car
        could stop in the middle of its lane change (SUMO's continuous change then slides it sideways)."""
        reach = speed * CUT_IN_CLEAR_S
        for _tls, _link, dist, state in libsumo.vehicle.getNextTLS(vid):
            if dist <= reach and state not in "Gg":
                return True
        leader = libsumo.vehicle.getLeader(vid, reach)
        return bool(leader and leader[0] and libsumo.vehicle.getSpeed(leader[0]) < 0.5 * speed)


class ScriptedEvents:
    """Every scripted event of a SUMO run (``HardBraking``, ``CutIns``), the same draws wherever it runs:
    ``after_step(libsumo, k)`` after every ``simulationStep``; ``exclude`` names vehicles left alone
    (the planner-driven ego of a closed-loop run)."""

    def __init__(self, seed: int):
        self.parts = (HardBraking(seed), CutIns(seed))
        self.exclude: set[str] = set()
        for part in self.parts:
            part.exclude = self.exclude

    def after_step(self, libsumo, k: int) -> None:
        for part in self.parts:
            part.after_step(libsumo, k)
