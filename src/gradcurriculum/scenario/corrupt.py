"""Known-answer corruptions: a copy of a store in which a known share of the *training* scenarios is corrupted.

    gradcurriculum data corrupt STORE --out DIR --fraction 0.1 --kind swap-future --seed 0

On real data nobody knows which scenarios help, so a valuation method is trusted only after it
finds what was planted. ``round(fraction x n_train)`` training scenarios are corrupted; every
other row (all of validation and test) is copied byte for byte, and a corrupted row changes only
the fields its kind names. Kinds (positions in the ego frame of the present step, x forward, y left):

``swap-future`` -- field ``ego_future`` (the contract has no ego-future mask: the future is always valid).
    Each corrupted scenario gets the ego future of another corrupted one: a derangement of the
    corrupted set. Candidates are the training scenarios whose future *moves* (some point farther
    than ``DIFFER_M`` = 1 m from the present position), so two stationary egos never swap. The chosen
    set is shuffled into one cycle, greedily: each scenario is followed by the first remaining one
    whose future differs from its own (max point distance > ``DIFFER_M``), and row i takes the future
    of the row after it. A scenario the cycle cannot place is exchanged for an unused candidate
    (dropped when none is left), and the cycle is built again.
``noisy-future`` -- field ``ego_future`` (x, y and heading).
    Gaussian noise of std ``sigma_m`` (default 2 m) on x and y, smoothed along time so the future
    stays a trajectory: white noise convolved with a Gaussian kernel of std ``NOISE_SMOOTH_S`` =
    0.5 s, rescaled so each point's noise has std exactly ``sigma_m``, and faded in with a
    smoothstep over the first ``NOISE_RAMP_S`` = 1 s, so the future still starts at the present pose
    (``sigma_m`` is the std from 1 s on). Headings follow the noisy path: each step's heading turns by
    the change of the path's direction of travel (central differences from the present pose), where
    both the original and the noisy path move faster than ``MIN_SPEED_MPS`` = 0.5 m/s; elsewhere the
    last such turn is kept (0 before any), so a stationary ego keeps its heading.
    Every training scenario qualifies.
``reverse-turn`` -- field ``ego_future`` (y and heading).
    The future's lateral offset and heading are negated (mirrored about the present heading): a
    left turn becomes a right turn, a lane change goes to the other side, the map and route stay.
    Only scenarios whose future turns or changes lane qualify: max |y| >= ``TURN_M`` = 2 m. If fewer
    qualify than asked, all that qualify are corrupted and the shortfall is reported (CLI and schema).
``stale-map`` -- fields ``lanes``, ``lanes_valid``, ``route_lanes``, ``route_lanes_valid``.
    The lanes (traffic lights included), the lane masks and the route lanes of another corrupted
    scenario, by the same greedy derangement as ``swap-future``. Candidates have at least one valid
    lane or route-lane point; two maps differ when the symmetric Hausdorff distance between their
    valid lane points, or between their valid route-lane points, exceeds ``MAP_DIFFER_M`` = 2 m
    (above the ~1 m point spacing, so the same straight road seen from two places does not count).
    Crosswalks are kept: the issue names the lane fields, and the agents (pedestrians included) stay.

A corruption that leaves its row's bytes unchanged does not count: such rows are dropped from the
corrupted set after building (the pairing rules above make this impossible for the swaps).

The copy gets a bool manifest column ``corrupted`` (training and valuation never read it; the
detection scores do) and a schema block ``corruption`` with the settings and counts (see
``corrupt_store``). Both survive ``data split``, ``merge``, ``filter`` and ``export-npz`` /
``import-npz``; ``corrupted_by_split`` is recounted on every derived store (so a later ``data split``
that moves corrupted rows into val shows it there: split first, then corrupt). The copy is published
atomically (``store.write_rows_of``), and its content hash differs from the source's (field bytes change).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy.spatial import cKDTree

from gradcurriculum.scenario.contract import DT_S, NUM_FUTURE
from gradcurriculum.scenario.store import (
    CORRUPTED_COLUMN,
    CORRUPTION_KEY,
    ScenarioStore,
    write_rows_of,
)

KIND_FIELDS = {  # the fields each kind changes; every other field is copied as is
    "swap-future": ("ego_future",),
    "noisy-future": ("ego_future",),
    "reverse-turn": ("ego_future",),
    "stale-map": ("lanes", "lanes_valid", "route_lanes", "route_lanes_valid"),
}
KINDS = tuple(KIND_FIELDS)
DIFFER_M = 1.0  # [m] a future moves / two futures differ when some point is farther apart than this
TURN_M = 2.0  # [m] reverse-turn needs a future lateral offset of at least this
MAP_DIFFER_M = 2.0  # [m] two maps differ when their lane (or route) points' Hausdorff distance exceeds this
DEFAULT_SIGMA_M = 2.0  # [m] noisy-future noise std
NOISE_SMOOTH_S = 0.5  # [s] std of the Gaussian kernel that smooths the noise along time
NOISE_RAMP_S = 1.0  # [s] the noise fades in over this, so the future starts at the present pose
MIN_SPEED_MPS = 0.5  # [m/s] below this a path's direction of travel is undefined (heading kept)
_CYCLE_TRIES = 20  # greedy cycle attempts before a scenario is exchanged


class CorruptError(ValueError):
    """Arguments or a store that cannot make the asked corruption."""


@dataclass
class Corruption:
    """What ``plan_corruption`` decided: the rows and their new field values."""

    kind: str
    rows: np.ndarray  # (k,) store rows corrupted, sorted
    values: dict[str, np.ndarray]  # field -> (k, *shape) new values, aligned with rows
    num_train: int
    num_requested: int
    num_qualified: int


def _xy_differ(a: np.ndarray, b: np.ndarray) -> bool:
    """Two futures (80, 3) differ: some step's positions are more than DIFFER_M apart."""
    return float(np.linalg.norm(a[:, :2] - b[:, :2], axis=-1).max()) > DIFFER_M


def _hausdorff(a: cKDTree | None, b: cKDTree | None) -> float:
    if a is None or b is None:
        return 0.0 if a is None and b is None else np.inf
    return max(float(b.query(a.data)[0].max()), float(a.query(b.data)[0].max()))


def _pair_cycle(chosen: np.ndarray, spares: np.ndarray, differs: Callable[[int, int], bool],
                rng: np.random.Generator) -> list[int]:
    """Order ``chosen`` into a cycle in which every row differs from the next (module docstring)."""
    chosen, spares = [int(r) for r in chosen], [int(r) for r in spares]
    while len(chosen) >= 2:
        stuck: list[int] = []
        for _ in range(_CYCLE_TRIES):
            order = [chosen[i] for i in rng.permutation(len(chosen))]
            cycle = [order.pop()]
            while order:
                j = next((j for j, r in enumerate(order) if differs(cycle[-1], r)), None)
                if j is None:
                    break
                cycle.append(order.pop(j))
            if not order and differs(cycle[-1], cycle[0]):
                return cycle
            stuck = order or [cycle[-1]]
        drop = stuck[int(rng.integers(len(stuck)))]
        chosen.remove(drop)
        if spares:
            chosen.append(spares.pop(0))
    return []


def _smooth_noise(rng: np.random.Generator, k: int, sigma_m: float) -> np.ndarray:
    """(k, NUM_FUTURE, 2) smooth noise, std ``sigma_m`` per point after the fade-in (module docstring)."""
    width = NOISE_SMOOTH_S / DT_S  # [steps] kernel std
    half = int(np.ceil(4 * width))
    kernel = np.exp(-0.5 * (np.arange(-half, half + 1) / width) ** 2)
    kernel /= np.sqrt((kernel**2).sum())  # unit-variance white noise stays unit variance
    white = rng.standard_normal((k, 2, NUM_FUTURE + 2 * half))
    smooth = sliding_window_view(white, 2 * half + 1, axis=-1) @ kernel  # (k, 2, NUM_FUTURE)
    u = np.clip(np.arange(1, NUM_FUTURE + 1) * DT_S / NOISE_RAMP_S, 0.0, 1.0)
    ramp = u * u * (3 - 2 * u)  # smoothstep: 0 at the present, 1 from NOISE_RAMP_S on
    return sigma_m * smooth.transpose(0, 2, 1) * ramp[None, :, None]


def _travel_direction(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(k, T, 2) future positions -> direction of travel [rad] and speed [m/s], each (k, T)."""
    path = np.concatenate([np.zeros_like(xy[:, :1]), xy], axis=1)  # the present pose is the origin
    vel = np.gradient(path, DT_S, axis=1)[:, 1:]  # central differences, (k, T, 2)
    return np.arctan2(vel[..., 1], vel[..., 0]), np.linalg.norm(vel, axis=-1)


def noisy_futures(futures: np.ndarray, rng: np.random.Generator, sigma_m: float) -> np.ndarray:
    """(k, 80, 3) ego futures with smooth noise on x, y and headings that follow the noisy path."""
    futures = np.asarray(futures, np.float64)
    noisy = futures.copy()
    noisy[..., :2] += _smooth_noise(rng, len(futures), sigma_m)
    dir_old, speed_old = _travel_direction(futures[..., :2])
    dir_new, speed_new = _travel_direction(noisy[..., :2])
    turn = np.angle(np.exp(1j * (dir_new - dir_old)))  # wrapped to (-pi, pi]
    defined = (speed_old >= MIN_SPEED_MPS) & (speed_new >= MIN_SPEED_MPS)
    t = np.arange(NUM_FUTURE)
    last = np.maximum.accumulate(np.where(defined, t, -1), axis=1)  # last defined step, -1 if none yet
    carried = np.where(last >= 0, np.take_along_axis(turn, np.maximum(last, 0), axis=1), 0.0)
    noisy[..., 2] += carried
    return noisy.astype(np.float32)


def plan_corruption(store: ScenarioStore, kind: str, fraction: float, seed: int,
                    sigma_m: float | None = None) -> Corruption:
    """Choose the training rows to corrupt and compute their new values (module docstring)."""
    if kind not in KIND_FIELDS:
        raise CorruptError(f"--kind {kind!r} is not a corruption kind; expected one of {', '.join(KINDS)}")
    if not isinstance(fraction, (int, float)) or not 0.0 < fraction <= 1.0:
        raise CorruptError(f"--fraction {fraction!r} is not in (0, 1] (the share of training scenarios to corrupt)")
    if sigma_m is not None and kind != "noisy-future":
        raise CorruptError(f"--sigma applies to --kind noisy-future only, not {kind!r}")
    sigma_m = DEFAULT_SIGMA_M if kind == "noisy-future" and sigma_m is None else sigma_m
    if sigma_m is not None and not (np.isfinite(sigma_m) and sigma_m > 0):
        raise CorruptError(f"--sigma {sigma_m!r} [m] is not a positive number")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise CorruptError(f"--seed {seed!r} is not a non-negative integer")
    if CORRUPTED_COLUMN in store.manifest.columns:
        raise CorruptError(f"{store.root / 'manifest.parquet'}: already has a {CORRUPTED_COLUMN!r} column; "
                           "corrupt the clean source store instead")
    train = store.rows("train")
    if len(train) == 0:
        raise CorruptError(f"{store.root / 'manifest.parquet'}: column 'split' has no 'train' rows; "
                           "corrupt needs training scenarios (only they are corrupted)")
    requested = int(np.floor(fraction * len(train) + 0.5))
    if requested < (2 if kind in ("swap-future", "stale-map") else 1):
        raise CorruptError(f"fraction {fraction} of {len(train)} training scenarios is {requested} "
                           f"scenario(s), too few for {kind!r} (a swap needs 2); raise --fraction")
    rng = np.random.default_rng(seed)

    if kind in ("swap-future", "noisy-future", "reverse-turn"):
        futures = np.asarray(store.arrays["ego_future"][train])  # (n_train, 80, 3)
        if kind == "swap-future":
            eligible = np.linalg.norm(futures[..., :2], axis=-1).max(1) > DIFFER_M
        elif kind == "reverse-turn":
            eligible = np.abs(futures[..., 1]).max(1) >= TURN_M
        else:
            eligible = np.ones(len(train), bool)
    else:
        lanes_valid = np.asarray(store.arrays["lanes_valid"][train]).any(axis=(1, 2))
        eligible = lanes_valid | np.asarray(store.arrays["route_lanes_valid"][train]).any(axis=(1, 2))
    pool = train[eligible]
    picked = rng.permutation(pool)
    chosen, spares = picked[:requested], picked[requested:]

    fields = KIND_FIELDS[kind]
    if kind in ("swap-future", "stale-map"):
        differs = _future_differs(store) if kind == "swap-future" else _map_differs(store)
        cycle = _pair_cycle(chosen, spares, differs, rng)
        rows = np.array(cycle, np.int64)
        donors = np.roll(rows, -1)  # row i takes the fields of the row after it in the cycle
        values = {f: np.asarray(store.arrays[f][donors]) for f in fields}
    else:
        rows = np.asarray(chosen, np.int64)
        old = np.asarray(store.arrays["ego_future"][rows])
        if kind == "noisy-future":
            new = noisy_futures(old, rng, sigma_m)
        else:
            new = old.copy()
            new[..., 1:] *= -1  # y and heading mirrored about the present heading
        values = {"ego_future": new}
    # A corruption that leaves its row's bytes unchanged does not count.
    changed = np.zeros(len(rows), bool)
    for f in fields:
        old = np.asarray(store.arrays[f][rows]).reshape(len(rows), -1)
        changed |= (old != values[f].reshape(len(rows), -1)).any(1)
    order = np.argsort(rows[changed])
    rows = rows[changed][order]
    values = {f: v[changed][order] for f, v in values.items()}
    if len(rows) == 0:
        raise CorruptError(f"{store.root}: no training scenario can be corrupted by {kind!r} "
                           f"({len(pool)} of {len(train)} qualify); nothing written")
    return Corruption(kind, rows, values, len(train), requested, len(pool))


def _future_differs(store: ScenarioStore) -> Callable[[int, int], bool]:
    fut = store.arrays["ego_future"]
    return lambda a, b: _xy_differ(np.asarray(fut[a]), np.asarray(fut[b]))


def _map_differs(store: ScenarioStore) -> Callable[[int, int], bool]:
    """Lane or route-lane point sets more than MAP_DIFFER_M apart (Hausdorff); trees cached per row."""
    trees: dict[tuple[str, int], cKDTree | None] = {}

    def tree(name: str, row: int) -> cKDTree | None:
        if (name, row) not in trees:
            pts = np.asarray(store.arrays[name][row])[..., :2][np.asarray(store.arrays[f"{name}_valid"][row])]
            trees[name, row] = cKDTree(pts) if len(pts) else None
        return trees[name, row]

    return lambda a, b: any(_hausdorff(tree(n, a), tree(n, b)) > MAP_DIFFER_M for n in ("lanes", "route_lanes"))


def corrupt_store(src: str | Path, out: str | Path, kind: str, fraction: float, seed: int,
                  sigma_m: float | None = None, overwrite: bool = False) -> tuple[Path, dict]:
    """Write the corrupted copy of ``src`` to ``out``; returns (path, the schema's ``corruption`` block).

    The block: kind, fraction, seed, sigma_m (noisy-future, else None), fields (changed), num_train,
    num_requested (round(fraction x num_train)), num_qualified (training scenarios the kind can
    corrupt), num_corrupted, shortfall (num_corrupted < num_requested), the thresholds, the source's
    path and content hash, and corrupted_by_split. The source's other schema keys (e.g. ``sumo``,
    which closed-loop evaluation of the untouched val split needs) are kept; ``derived`` names the op.
    """
    store = ScenarioStore(src)
    plan = plan_corruption(store, kind, fraction, seed, sigma_m)
    source = {"path": str(store.root), "content_hash": store.content_hash, "num_scenarios": len(store)}
    block = {
        "kind": kind, "fraction": float(fraction), "seed": int(seed),
        "sigma_m": None if kind != "noisy-future" else float(sigma_m or DEFAULT_SIGMA_M),
        "fields": list(KIND_FIELDS[kind]),
        "num_train": plan.num_train, "num_requested": plan.num_requested,
        "num_qualified": plan.num_qualified, "num_corrupted": len(plan.rows),
        "shortfall": len(plan.rows) < plan.num_requested,
        "thresholds": {"differ_m": DIFFER_M, "turn_m": TURN_M, "map_differ_m": MAP_DIFFER_M,
                       "noise_smooth_s": NOISE_SMOOTH_S, "noise_ramp_s": NOISE_RAMP_S},
        "source": source,
    }
    manifest = store.manifest.copy()
    manifest[CORRUPTED_COLUMN] = np.isin(np.arange(len(store)), plan.rows)
    kept = {k: v for k, v in store.schema.items() if k not in _WRITTEN_KEYS}
    extra = {**kept, "derived": {"op": "corrupt", "sources": [source]}, CORRUPTION_KEY: block}
    path = write_rows_of(out, [(store, store.rows())], manifest, overwrite, extra_schema=extra,
                         replace={f: (plan.rows, v) for f, v in plan.values.items()})
    return path, ScenarioStore(path).schema[CORRUPTION_KEY]


# Schema keys every store write sets itself (store._finish_store); the rest of a source's schema is carried.
_WRITTEN_KEYS = ("format", "format_version", "num_scenarios", "fields", "counts", "content_hash",
                 "content_hash_version", "derived", CORRUPTION_KEY)


def carried_corruption(stores: Sequence[ScenarioStore]) -> dict:
    """``{"corruption": block}`` for a store derived from ``stores`` (split, merge, filter), ``{}`` if none
    was corrupted. Inputs with different settings give ``{"kind": "mixed", "parts": [...]}``; the
    write recounts ``corrupted_by_split`` either way."""
    blocks = [{k: v for k, v in s.schema[CORRUPTION_KEY].items() if k != "corrupted_by_split"}
              for s in stores if isinstance(s.schema.get(CORRUPTION_KEY), dict)]
    if not blocks:
        return {}
    if all(b == blocks[0] for b in blocks):
        return {CORRUPTION_KEY: blocks[0]}
    return {CORRUPTION_KEY: {"kind": "mixed", "parts": blocks}}
