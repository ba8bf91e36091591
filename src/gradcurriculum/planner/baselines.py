"""Reference planners every planner metric is read against: did the network learn anything?

Each baseline maps scenarios (the contract's fields as numpy arrays) to an ego plan
(B, 80, 3) x, y [m], yaw [rad] in the present ego frame, and predicts every neighbour by
per-neighbour constant velocity. It is scored by the very metric code the planner is scored
by (``planner.metrics.per_scenario_metrics`` on a one-mode ``PlannerOutput``), so the numbers
compare one to one.

- ``constant_velocity``: the present body-frame velocity vector, held for 8 s (a straight line).
- ``constant_acceleration``: present speed, longitudinal acceleration and yaw rate held (unicycle, no reversing).
- ``route_following``: the learning recipe's plan anchor alone (``plan_anchor=route``): 0.75 x the
  present acceleration, steering onto the route (``planning_head.route_curvature``), i.e. what an
  untrained planner of the recipe plans; the bar for what its network learned on top.
- ``ridge``: closed-form ridge regression of the residual over constant velocity from crude
  features (ego past, route-lane points, neighbours' present states, lane lights); lambda
  chosen by k-fold cross-validation of planADE on the training split only.

All are deterministic; only ``ridge`` is fitted, and only on the rows it is given.
"""

from __future__ import annotations

import dataclasses
import zipfile
from collections.abc import Callable, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gradcurriculum.scenario.contract import DT_S, NUM_FUTURE, NUM_PAST, NUM_PREDICTED
from gradcurriculum.scenario.features import (
    ACCEL_WINDOW,
    MAX_ACCEL_MPS2,
    constant_acceleration_path,
    ego_present_state,
    present_yaw_rate,
    wrap_angle,
)

Arrays = Mapping[str, np.ndarray]  # contract field name -> (B, ...) array

STEPS_S = DT_S * np.arange(1, NUM_FUTURE + 1)  # (T,) [s] time of each future step
MIN_MOVING_SPEED_MPS = 0.1  # below this the constant-velocity heading is the present heading


# --- planners that need no fitting -----------------------------------------------------------


def constant_velocity_plan(arrays: Arrays) -> np.ndarray:
    """(B, T, 3): the present body-frame velocity (vx, vy) extrapolated in a straight line."""
    now = np.asarray(arrays["ego_past"][:, NUM_PAST - 1], dtype=np.float64)  # (B, 7) present row
    vx, vy = now[:, 3], now[:, 4]  # [m/s], the body frame is the ego frame at the present step
    moving = np.hypot(vx, vy) > MIN_MOVING_SPEED_MPS
    yaw = np.where(moving, np.arctan2(vy, np.maximum(vx, 1e-6)), 0.0)  # (B,)
    out = np.empty((len(now), NUM_FUTURE, 3))
    out[..., 0] = vx[:, None] * STEPS_S
    out[..., 1] = vy[:, None] * STEPS_S
    out[..., 2] = yaw[:, None]
    return out


def constant_acceleration_plan(arrays: Arrays) -> np.ndarray:
    """(B, T, 3): present speed, longitudinal acceleration and yaw rate held until the car stops.

    Distance along the path is exact: s(t) = v0 t + a t^2 / 2 while moving; a braking car
    (a < 0) stops at t = v0 / |a| and stays there (no reversing). The heading turns at the
    held yaw rate while moving and freezes once stopped. Each step moves by its chord: on a
    circle (constant speed and yaw rate) and on a straight line (any acceleration) the points
    are exact; otherwise the error is second order in the step.
    """
    ego_past = np.asarray(arrays["ego_past"], dtype=np.float64)
    now = ego_past[:, NUM_PAST - 1]  # (B, 7)
    speed0 = np.hypot(now[:, 3], now[:, 4])  # (B,) [m/s]
    accel = np.clip(now[:, 5], -MAX_ACCEL_MPS2, MAX_ACCEL_MPS2)  # (B,) longitudinal [m/s^2]
    omega = present_yaw_rate(ego_past[..., 2])  # (B,) [rad/s]
    stop_s = np.full(len(now), np.inf)  # (B,) [s] when the speed reaches 0
    braking = accel < 0
    stop_s[braking] = speed0[braking] / -accel[braking]
    times = np.concatenate([[0.0], STEPS_S])  # (T + 1,) [s], the present first
    moving_s = np.minimum(times[None, :], stop_s[:, None])  # (B, T + 1) [s] time spent moving
    dist = speed0[:, None] * moving_s + 0.5 * accel[:, None] * moving_s**2  # (B, T + 1) [m] along the path
    yaw = omega[:, None] * moving_s  # (B, T + 1) [rad], heading 0 now
    turn = np.diff(yaw, axis=-1)  # (B, T) [rad] per step
    chord = np.diff(dist, axis=-1) * np.sinc(turn / (2 * np.pi))  # (B, T) [m]: arc * sin(turn/2) / (turn/2)
    mid = yaw[:, :-1] + 0.5 * turn  # (B, T) chord direction
    out = np.empty((len(now), NUM_FUTURE, 3))
    out[..., 0] = np.cumsum(chord * np.cos(mid), axis=-1)
    out[..., 1] = np.cumsum(chord * np.sin(mid), axis=-1)
    out[..., 2] = wrap_angle(yaw[:, 1:])
    return out


def route_following_plan(arrays: Arrays) -> np.ndarray:
    """(B, T, 3): the recipe's plan anchor (``PlannerConfig`` defaults: plan_anchor_gain of the present
    acceleration, steering onto the route with time constant plan_anchor_route_tau_s), rolled out by
    the planning head's own unicycle; the same functions the network's anchor runs."""
    from gradcurriculum.planner.config import PlannerConfig
    from gradcurriculum.planner.planning_head import anchor_controls, route_curvature, unicycle_rollout

    cfg = PlannerConfig()
    state = ego_present_state(torch.from_numpy(np.asarray(arrays["ego_past"], dtype=np.float64)))  # (B, 6)
    accel = anchor_controls(state, cfg.plan_anchor_gain)[:, 0, 0]  # (B,)
    route = torch.from_numpy(np.asarray(arrays["route_lanes"], dtype=np.float64))  # (B, R, P, 3)
    valid = torch.from_numpy(np.asarray(arrays["route_lanes_valid"], dtype=bool))  # (B, R, P)
    curvature = route_curvature(state, accel, route, valid, cfg.plan_anchor_route_tau_s, NUM_FUTURE)  # (B, T)
    plan, _ = unicycle_rollout(torch.stack([accel[:, None].expand_as(curvature), curvature], dim=-1), state)
    return plan.numpy()


def neighbor_constant_velocity(arrays: Arrays, num_predicted: int = NUM_PREDICTED) -> np.ndarray:
    """(B, n, T, 2) [m]: each of the first ``num_predicted`` neighbours at its present position + v t.

    Positions and velocities of neighbours are stored in the present ego frame, so this is a
    straight line per neighbour; empty slots give zeros (the metrics mask them).
    """
    now = np.asarray(arrays["neighbors_past"][:, :num_predicted, NUM_PAST - 1], dtype=np.float64)  # (B, n, 11)
    xy, v = now[..., 0:2], now[..., 3:5]  # (B, n, 2) each
    return xy[:, :, None, :] + v[:, :, None, :] * STEPS_S[None, None, :, None]  # (B, n, T, 2)


def neighbor_constant_acceleration(arrays: Arrays, num_predicted: int = NUM_PREDICTED,
                                   hold_s: float | None = None) -> np.ndarray:
    """(B, n, T, 2) [m]: each neighbour on along its present velocity at its present along-track
    acceleration (measured over the last 0.5 s; 0 where that frame is unobserved), stopping at 0 m/s;
    ``hold_s``: that acceleration for at most this long [s], then the speed reached."""
    past = np.asarray(arrays["neighbors_past"][:, :num_predicted], dtype=np.float64)  # (B, n, Tp, 11)
    before = -1 - ACCEL_WINDOW
    observed = np.asarray(arrays["neighbors_past_valid"][:, :num_predicted, before], dtype=bool)  # (B, n)
    v_now = past[:, :, -1, 3:5]
    v_before = np.where(observed[..., None], past[:, :, before, 3:5], v_now)  # (B, n, 2)
    return constant_acceleration_path(past[:, :, -1, 0:2], v_now, v_before, STEPS_S, hold_s)  # (B, n, T, 2)


def neighbor_held_acceleration(arrays: Arrays, num_predicted: int = NUM_PREDICTED) -> np.ndarray:
    """(B, n, T, 2) [m]: ``neighbor_constant_acceleration`` held for at most ``decoders.ACCEL_HOLD_S``
    (the ``held_acceleration`` prediction anchor)."""
    from gradcurriculum.planner.decoders import ACCEL_HOLD_S

    return neighbor_constant_acceleration(arrays, num_predicted, hold_s=ACCEL_HOLD_S)


# Each extrapolation a prediction anchor can start from (planner.config.EXTRAPOLATION_ANCHORS), in numpy.
NEIGHBOR_EXTRAPOLATIONS: dict[str, Callable[[Arrays, int], np.ndarray]] = {
    "constant_velocity": neighbor_constant_velocity,
    "constant_acceleration": neighbor_constant_acceleration,
    "held_acceleration": neighbor_held_acceleration,
}
NEIGHBOR_FIELDS = ("neighbors_past", "neighbors_past_valid", "neighbors_future", "neighbors_future_valid")
ANCHOR_CHOICE_ROWS = 2048  # training scenarios that decide prediction_anchor=auto (the first ones, store order)


def neighbor_ade(arrays: Arrays, predicted: np.ndarray) -> tuple[float, int]:
    """(sum of position errors [m], number of valid (neighbour, step) pairs) of ``predicted`` (B, n, T, 2)
    against the first n neighbours' observed futures."""
    n = predicted.shape[1]
    truth = np.asarray(arrays["neighbors_future"][:, :n, :, :2], dtype=np.float64)  # (B, n, T, 2)
    valid = np.asarray(arrays["neighbors_future_valid"][:, :n], dtype=bool)  # (B, n, T)
    err = np.linalg.norm(predicted - truth, axis=-1)  # (B, n, T)
    return float(err[valid].sum()), int(valid.sum())


def choose_prediction_anchor(store, split: str = "train", limit: int = ANCHOR_CHOICE_ROWS,
                             chunk: int = 1024) -> tuple[str, dict[str, float]]:
    """(name, {name: ADE [m]}): the extrapolation with the lowest ADE over the valid future steps of the
    predicted neighbours of the first ``limit`` scenarios of ``split`` (what ``prediction_anchor=auto``
    becomes). Ties go to the simpler one (``NEIGHBOR_EXTRAPOLATIONS``' order). The removed family simulator's
    vehicles braked and accelerated smoothly, so constant acceleration won there; SUMO's pull away from lights
    and its pedestrians' accelerations are noisy, so the held one wins there (the closing notes of the
    urban-traffic issue). Raises ``ValueError`` naming the store when the split has no valid neighbour future."""
    rows = store.rows(split)[:limit]
    sums = dict.fromkeys(NEIGHBOR_EXTRAPOLATIONS, 0.0)
    count = 0
    for i in range(0, len(rows), chunk):
        arrays = store.gather(rows[i : i + chunk], NEIGHBOR_FIELDS)
        for name, extrapolate in NEIGHBOR_EXTRAPOLATIONS.items():
            total, n = neighbor_ade(arrays, extrapolate(arrays, NUM_PREDICTED))
            sums[name] += total
        count += n
    if count == 0:
        raise ValueError(f"prediction_anchor=auto: split {split!r} of {store.root} has no valid future step of "
                         f"any of its first {NUM_PREDICTED} neighbours to choose an anchor on")
    ades = {name: total / count for name, total in sums.items()}
    return min(ades, key=ades.get), ades  # the first of equal ones


# --- the ridge regression ------------------------------------------------------------------------

ROUTE_LANES_USED, ROUTE_POINT_STRIDE = 3, 5  # the first 3 route lanes, every 5th of their 50 points
LAMBDAS = tuple(10.0 ** np.arange(-3.0, 4.5, 0.5))  # candidate ridge strengths (x number of training rows)
CV_FOLDS = 5


def ridge_features(arrays: Arrays) -> np.ndarray:
    """(B, F) float64 crude features; every padded entry is zero and its mask is a feature too.

    ego past (21 x 7) | route lanes 0-2, every 5th point (3 x 10 x 3) + validity | the 20 neighbours'
    present states (20 x 11) + validity | the light one-hot of each of the 40 lanes (40 x 4) |
    present speed, speed^2, acceleration, yaw rate (4).
    """
    ego_past = np.asarray(arrays["ego_past"], dtype=np.float64)  # (B, Tp, 7)
    B = len(ego_past)
    route = np.asarray(arrays["route_lanes"][:, :ROUTE_LANES_USED, ::ROUTE_POINT_STRIDE], dtype=np.float64)
    route_valid = np.asarray(arrays["route_lanes_valid"][:, :ROUTE_LANES_USED, ::ROUTE_POINT_STRIDE])  # (B, 3, 10)
    route = np.where(route_valid[..., None], route, 0.0)  # (B, 3, 10, 3)
    nb_valid = np.asarray(arrays["neighbors_valid"])  # (B, N)
    nb_now = np.where(nb_valid[..., None], np.asarray(arrays["neighbors_past"][:, :, NUM_PAST - 1], np.float64), 0.0)
    lanes = np.asarray(arrays["lanes"], dtype=np.float64)  # (B, 40, 50, 7)
    lanes_valid = np.asarray(arrays["lanes_valid"])  # (B, 40, 50)
    lights = lanes[:, :, 0, 3:7] * lanes_valid[:, :, :1]  # (B, 40, 4) one-hot of the whole lane (first point)
    now = ego_past[:, -1]
    speed = np.hypot(now[:, 3], now[:, 4])
    scalars = np.stack([speed, speed**2, now[:, 5], present_yaw_rate(ego_past[..., 2])], axis=-1)  # (B, 4)
    parts = [ego_past.reshape(B, -1), route.reshape(B, -1), route_valid.reshape(B, -1), nb_now.reshape(B, -1),
             nb_valid.reshape(B, -1), lights.reshape(B, -1), scalars]
    return np.concatenate([p.astype(np.float64) for p in parts], axis=1)


def _residual_target(arrays: Arrays) -> np.ndarray:
    """(B, T * 3): ego future minus the constant-velocity plan (yaw difference wrapped)."""
    diff = np.asarray(arrays["ego_future"], dtype=np.float64) - constant_velocity_plan(arrays)  # (B, T, 3)
    diff[..., 2] = wrap_angle(diff[..., 2])
    return diff.reshape(len(diff), -1)


def _plan_ade(pred_residual: np.ndarray, true_residual: np.ndarray) -> float:
    """Mean L2 over steps of the (x, y) part: planADE of residual predictions [m]."""
    d = (pred_residual - true_residual).reshape(len(true_residual), NUM_FUTURE, 3)[..., :2]
    return float(np.linalg.norm(d, axis=-1).mean())


RIDGE_FILE_FIELDS = ("mean", "scale", "weights", "intercept", "lam", "num_train", "cv_lambdas", "cv_plan_ade")


@dataclass
class RidgeModel:
    """A fitted ridge: standardisation, weights and the lambda cross-validation picked."""

    mean: np.ndarray  # (F,) feature means over the training rows
    scale: np.ndarray  # (F,) feature std (1 where constant)
    weights: np.ndarray  # (F, T * 3)
    intercept: np.ndarray  # (T * 3,) mean residual
    lam: float  # chosen ridge strength per training row
    cv_plan_ade: dict[float, float] = dataclasses.field(default_factory=dict)  # lambda -> CV planADE [m]
    num_train: int = 0

    def predict(self, arrays: Arrays) -> np.ndarray:
        """(B, T, 3): constant velocity + the predicted residual."""
        z = (ridge_features(arrays) - self.mean) / self.scale  # (B, F)
        residual = (_mm(z, self.weights) + self.intercept).reshape(-1, NUM_FUTURE, 3)  # (B, T, 3)
        plan = constant_velocity_plan(arrays) + residual
        plan[..., 2] = wrap_angle(plan[..., 2])
        return plan

    def save(self, path: str | Path) -> Path:
        import io

        from gradcurriculum.io import write_bytes_atomic

        buf = io.BytesIO()
        lams = np.array(sorted(self.cv_plan_ade), dtype=np.float64)
        np.savez(buf, mean=self.mean, scale=self.scale, weights=self.weights, intercept=self.intercept,
                 lam=np.float64(self.lam), num_train=np.int64(self.num_train), cv_lambdas=lams,
                 cv_plan_ade=np.array([self.cv_plan_ade[v] for v in lams], dtype=np.float64))
        return write_bytes_atomic(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | Path) -> RidgeModel:
        """A model ``save`` wrote; ``ValueError`` naming the file and field for anything else."""
        try:
            z = np.load(path, allow_pickle=False)
        except (OSError, EOFError, ValueError, zipfile.BadZipFile) as e:
            raise ValueError(f"{path}: unreadable ridge baseline file ({e})") from None
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise ValueError(f"{path}: not a ridge baseline file (a single array, not an .npz archive)")
        with z:
            missing = sorted(set(RIDGE_FILE_FIELDS) - set(z.files))
            if missing:
                raise ValueError(f"{path}: not a ridge baseline file (missing {', '.join(missing)})")
            model = cls(z["mean"], z["scale"], z["weights"], z["intercept"], float(z["lam"]),
                        dict(zip(z["cv_lambdas"].tolist(), z["cv_plan_ade"].tolist())), int(z["num_train"]))
        expected = (len(model.mean), NUM_FUTURE * 3)
        if model.weights.shape != expected:
            raise ValueError(f"{path}: field 'weights' has shape {model.weights.shape}, expected {expected}")
        return model


@contextmanager
def _one_torch_thread():
    """The fit's linear algebra on one thread. On a busy 2-core machine two threads wait on each other
    for time slices: the 800-scenario fit took 1.1-82 s on two threads, 1.7-1.9 s on one."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` in float64 through torch, which keeps to ``torch.set_num_threads``: numpy's OpenBLAS
    runs its own threads, and on a busy 2-core machine they spin (an eigh of 671 x 671 took 5.5 s
    instead of 0.13 s)."""
    a, b = (torch.from_numpy(np.ascontiguousarray(m, np.float64)) for m in (a, b))
    return (a @ b).numpy()


@dataclass
class _RidgePath:
    """A ridge fit for every lambda at once: with Z = U diag(s) V^T (thin SVD of the standardised
    training features), the weights are w(lam) = V diag(s / (s^2 + lam n)) U^T (Y - intercept), the same
    as (Z^T Z + lam n I)^-1 Z^T (Y - intercept) at the cost of one SVD for every lambda."""

    mean: np.ndarray  # (F,)
    scale: np.ndarray  # (F,)
    intercept: np.ndarray  # (K,)
    v: np.ndarray  # (F, r) right singular vectors
    s: np.ndarray  # (r,) singular values
    uty: np.ndarray  # (r, K) U^T (Y - intercept)
    n: int  # training rows

    @classmethod
    def fit(cls, X: np.ndarray, Y: np.ndarray) -> _RidgePath:
        """From features X (n, F) and targets Y (n, K); constant features get scale 1 (and weight 0)."""
        mean, scale = X.mean(0), X.std(0)
        scale = np.where(scale > 1e-9, scale, 1.0)
        intercept = Y.mean(0)
        u, s, vh = torch.linalg.svd(torch.from_numpy((X - mean) / scale), full_matrices=False)
        return cls(mean, scale, intercept, vh.numpy().T, s.numpy(), _mm(u.numpy().T, Y - intercept), len(X))

    def shrink(self, lam: float) -> np.ndarray:
        """(r,) s / (s^2 + lam * n): the penalty is lam * n * |w|^2 (lam per training row)."""
        return self.s / (self.s**2 + lam * self.n)

    def weights(self, lam: float) -> np.ndarray:
        """(F, K) the ridge weights on standardised features."""
        return _mm(self.v * self.shrink(lam), self.uty)

    def predictions(self, X: np.ndarray, lams: np.ndarray) -> list[np.ndarray]:
        """[(m, K) predictions of the rows X (m, F)] per lambda, without forming each (F, K) weight matrix."""
        zv = _mm((X - self.mean) / self.scale, self.v)  # (m, r)
        return [_mm(zv * self.shrink(lam), self.uty) + self.intercept for lam in lams]


class RidgeFitError(ValueError):
    """Too few training scenarios to fit (and cross-validate) the ridge."""


MIN_RIDGE_TRAIN = 2 * CV_FOLDS  # scenarios


def fit_ridge(arrays: Arrays, lambdas: tuple[float, ...] = LAMBDAS, folds: int = CV_FOLDS,
              seed: int = 0) -> RidgeModel:
    """Fit on exactly the scenarios of ``arrays``; lambda by ``folds``-fold CV of planADE on them.

    Lambdas are per training row (the penalty is lam * n_train * |w|^2 on standardised
    features), so the same grid suits 800 and 100k scenarios.
    """
    return fit_ridge_xy(ridge_features(arrays), _residual_target(arrays), lambdas, folds, seed)


def fit_ridge_on_split(store, split: str = "train", chunk: int = 1024, **kwargs) -> RidgeModel:
    """The ridge fitted on one split of a ``ScenarioStore`` (no other row is read).

    Features are built ``chunk`` scenarios at a time, so only the (n, F) feature matrix is held,
    never the whole split's map arrays. Raises ``RidgeFitError`` naming the store and split when
    it has fewer than ``MIN_RIDGE_TRAIN`` scenarios.
    """
    rows = store.rows(split)
    if len(rows) < MIN_RIDGE_TRAIN:
        raise RidgeFitError(f"split {split!r} of {store.root} has {len(rows)} scenarios; the ridge is fitted "
                            f"on the training split only and needs at least {MIN_RIDGE_TRAIN}")
    xs, ys = [], []
    for i in range(0, len(rows), chunk):
        arrays = store.gather(rows[i : i + chunk])
        xs.append(ridge_features(arrays))
        ys.append(_residual_target(arrays))
    return fit_ridge_xy(np.concatenate(xs), np.concatenate(ys), **kwargs)


def fit_ridge_xy(X: np.ndarray, Y: np.ndarray, lambdas: tuple[float, ...] = LAMBDAS, folds: int = CV_FOLDS,
                 seed: int = 0) -> RidgeModel:
    """The ridge from features X (n, F) and residual targets Y (n, T * 3); see ``fit_ridge``."""
    n = len(X)
    if n < 2 * folds:
        raise RidgeFitError(f"the ridge baseline needs at least {2 * folds} training scenarios, got {n}")
    with _one_torch_thread():
        return _fit_cv(X, Y, np.asarray(lambdas, dtype=np.float64), folds, seed)


def _fit_cv(X: np.ndarray, Y: np.ndarray, lams: np.ndarray, folds: int, seed: int) -> RidgeModel:
    n = len(X)
    fold_of = np.random.default_rng(seed).permutation(n) % folds  # (n,) deterministic folds
    errors = np.zeros(len(lams))  # CV planADE [m] per lambda, folds weighted by their size
    for k in range(folds):
        tr, va = fold_of != k, fold_of == k
        path = _RidgePath.fit(X[tr], Y[tr])
        for j, pred in enumerate(path.predictions(X[va], lams)):
            errors[j] += _plan_ade(pred, Y[va]) * va.sum() / n
    best = int(np.argmin(errors))
    path = _RidgePath.fit(X, Y)
    return RidgeModel(path.mean, path.scale, path.weights(lams[best]), path.intercept, float(lams[best]),
                      {float(v): float(e) for v, e in zip(lams, errors)}, n)


# --- registry and evaluation --------------------------------------------------------------------


@dataclass(frozen=True)
class BaselineSpec:
    name: str
    doc: str  # one line, shown beside the numbers


BASELINES: dict[str, BaselineSpec] = {
    "constant_velocity": BaselineSpec("constant_velocity", "present velocity held for 8 s (straight line)"),
    "constant_acceleration": BaselineSpec(
        "constant_acceleration", "present speed, acceleration and yaw rate held (unicycle); neighbours: "
        "present along-track acceleration held, stopping at 0 m/s"),
    "route_following": BaselineSpec(
        "route_following", "the recipe's plan anchor alone: 0.75 x the present acceleration, steering onto "
        "the route lane ahead; neighbours: constant acceleration"),
    "ridge": BaselineSpec(
        "ridge", "ridge regression of the residual over constant velocity, lambda by 5-fold CV on train"),
}


def plan_function(name: str, ridge: RidgeModel | None = None) -> Callable[[Arrays], np.ndarray]:
    if name == "constant_velocity":
        return constant_velocity_plan
    if name == "constant_acceleration":
        return constant_acceleration_plan
    if name == "route_following":
        return route_following_plan
    if name == "ridge":
        if ridge is None:
            raise ValueError("the ridge baseline needs a fitted RidgeModel")
        return ridge.predict
    raise KeyError(f"unknown baseline {name!r}; known: {sorted(BASELINES)}")


def prediction_function(name: str) -> Callable[[Arrays, int], np.ndarray]:
    """How a baseline predicts the neighbours: constant acceleration for ``constant_acceleration`` and
    ``route_following`` (the recipe's prediction anchor), constant velocity for the others (the ridge
    regresses only the ego's plan)."""
    if name in ("constant_acceleration", "route_following"):
        return neighbor_constant_acceleration
    return neighbor_constant_velocity


def baseline_output(arrays: Arrays, plan: np.ndarray, num_predicted: int = NUM_PREDICTED,
                    neighbors: Callable[[Arrays, int], np.ndarray] = neighbor_constant_velocity):
    """A one-mode ``PlannerOutput`` (ego = the plan, neighbours = ``neighbors``) for the metric code."""
    from gradcurriculum.planner.model import PlannerOutput

    B = len(plan)
    ego = torch.from_numpy(plan[:, None, :, :2])  # (B, 1, T, 2)
    others = torch.from_numpy(neighbors(arrays, num_predicted))  # (B, n, T, 2)
    xy = torch.cat([ego, others], dim=1)  # (B, A, T, 2)
    traj = torch.cat([xy, torch.zeros_like(xy)], dim=-1)[:, :, None]  # (B, A, 1, T, 4): one mode, log sigma 0
    scores = torch.zeros(traj.shape[:3], dtype=traj.dtype)  # (B, A, 1)
    plan_t = torch.from_numpy(plan)
    return PlannerOutput((traj,), (scores,), plan_t, torch.zeros(B, NUM_FUTURE, 2, dtype=plan_t.dtype))
