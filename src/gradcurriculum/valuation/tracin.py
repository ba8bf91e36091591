"""TracIn / TracInCP scores of training scenarios (method.md 2.2, DESIGN.md "TracIn without a backward pass").

    score(z_i) = sum over checkpoints t of  w_t * grad l(z_i; theta_t) . g_val(theta_t)
    g_val(theta) = mean over the validation scenarios v of grad l(v; theta)

``l`` is the planner's full training loss of one scenario (``per_scenario_loss(...).total``,
``loss="total"``, the default), or one part of it (``LOSSES``: ``planning`` = plan trajectory +
final step, ``prediction`` = every level's NLL + CE, ``ego-prediction`` = the ego's own slots of
every level's NLL), or the scoring-only ``planning-l2``; the same objective for g_i and g_val; it is
computed in eval mode (dropout off) under ``forward_ad_safe()``, so scores are deterministic.
``w_t`` is the learning rate stored in checkpoint t (``weighting="lr"``, the default; 1 when
a checkpoint records none) or 1 (``weighting="uniform"``). Positive = proponent: a gradient
step on z_i lowers the validation loss. ``g_val`` is one reverse pass per validation batch;
the per-scenario dot products come from one of the engines of ``engines.py`` (``jvp`` default).

Variants (``VARIANTS``; label suffix ``-cosine`` / ``-self``, and ``-planning`` / ``-prediction``):

- ``dot`` (the paper, default): ``sum_t w_t g_i . g_val``, as above.
- ``cosine``: ``sum_t w_t (g_i . g_val) / (|g_i| |g_val|)`` (RelatIF-style normalisation: a
  scenario with a large gradient no longer wins by its norm alone); 0 where either norm is 0.
  Higher = proponent.
- ``self``: ``sum_t w_t |g_i|^2``, self-influence, the classic mislabel detector. It never looks
  at g_val (nor at the validation split, which is not read): higher = more self-influential,
  i.e. more suspicious, not more useful to the validation set.

``cosine`` and ``self`` need every |g_i|, which one jvp pass cannot give, so they run on the
``vmap`` (per-example gradients, a batch at a time) or ``loop`` engine; ``engine="auto"`` (the
default) picks jvp for ``dot`` and vmap for the others, and an explicit ``jvp`` is refused for them.
Their tables also carry ``grad_norm`` (|g_i|, per checkpoint ``grad_norm_ckpt{k}`` when several).

``params="head"`` differentiates the planning head's parameters only (``planning_head.*``):
a cheap approximation (only the planning loss reaches them), labelled ``tracin-head``.

Devices: ``device`` (``devices.resolve_device``: auto | cpu | cuda[:i]) is where the model and
every batch live; checkpoints load to the CPU (weights_only) and are then moved. ``precision``
bf16/fp16 runs the forward pass and the loss under autocast (``engines`` docstring: jvp and
loop only). Both are recorded in the metadata.

Sharding: ``shard=(i, n)`` scores the i-th of n contiguous blocks of the training rows;
``merge_shards`` joins the n shard tables back into one. ``shard_align=batch_size`` cuts the
blocks at batch boundaries, so every batch holds the same scenarios as in the unsharded run and
the merged scores equal it bit for bit (a batch's numbers depend on what else is in it: matmul
blocking, measured 4-7e-8 relative for jvp/vmap). ``g_vals`` hands in one precomputed g_val per
checkpoint (``validation_gradient``), so the shards of one job never recompute it
(``valuation.sharded`` computes it once in the driver).
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from gradcurriculum.devices import resolve_device
from gradcurriculum.planner.losses import ego_prediction_nll, per_scenario_loss
from gradcurriculum.scenario.batch import ScenarioBatch
from gradcurriculum.scenario.store import ScenarioStore
from gradcurriculum.valuation.checkpoints import LoadedCheckpoint, load_checkpoint
from gradcurriculum.valuation.engines import (
    NORM_ENGINES,
    Batch,
    Objective,
    Params,
    all_dots,
    all_dots_and_norms,
    check_precision,
    get_engine,
    mean_gradient,
    module_objective,
)
from gradcurriculum.valuation.scores import ScoreError, ScoreTable, make_table, min_max

# Parameter subsets a user may pick -> planner.model.SCOPES names.
PARAM_SUBSETS = {"all": "all", "head": "planning_head"}
DIRECTION = "higher = proponent (+g_i . g_val > 0: a gradient step on the scenario lowers the validation loss)"
DIRECTIONS = {
    "dot": DIRECTION,
    "cosine": "higher = proponent (cosine of g_i and g_val > 0: a gradient step on the scenario lowers the "
              "validation loss; the gradient norms are divided out)",
    "self": "higher = more self-influential (|g_i|^2; never looks at g_val): more suspicious, e.g. mislabelled",
}
VARIANTS = tuple(DIRECTIONS)
WEIGHTINGS = ("lr", "uniform")


def _planning_l2(out, batch: ScenarioBatch) -> torch.Tensor:
    """(B,) half the mean squared plan error [m^2, rad^2] over the 80 steps and x, y, yaw (yaw wrapped).

    A scoring objective, not a training loss: SmoothL1's slope is capped at 1 beyond 1 m, so a
    scenario whose future is 25 m off pulls no harder than one 2 m off; the L2 gradient grows with
    the error, as the prediction NLL's does (issue 16's diagnosis).
    """
    from gradcurriculum.planner.planning_head import wrap_angle

    diff = out.plan - batch.ego_future.to(out.plan.dtype)  # (B, T, 3)
    diff = torch.cat([diff[..., :2], wrap_angle(diff[..., 2:])], dim=-1)
    return 0.5 * diff.square().mean((1, 2))


# The objective whose gradient is taken, as a function of (planner output, batch) -> (B,).
LOSSES = {
    "total": lambda out, b: per_scenario_loss(out, b).total,
    "planning": lambda out, b: per_scenario_loss(out, b).planning,  # plan trajectory + final step (SmoothL1)
    "prediction": lambda out, b: torch.stack(per_scenario_loss(out, b).prediction).sum(0),  # every level's NLL + CE
    "planning-l2": _planning_l2,  # scoring only: the plan's squared error (see _planning_l2)
    "ego-prediction": ego_prediction_nll,  # scoring only: the ego's own NLL slots (see planner.losses)
}
PREDICTION_ONLY = ("prediction", "ego-prediction")  # no gradient reaches the planning head


def planner_objective(model: torch.nn.Module, params: str = "all", loss: str = "total",
                      precision: str = "fp32") -> Objective:
    """The planner's per-scenario training loss (or one part of it, ``LOSSES``) as a function of one
    parameter subset, its forward pass under ``precision`` autocast."""
    from gradcurriculum.planner.model import scope_parameters

    check_choices(params=params, loss=loss)
    names = list(scope_parameters(model, PARAM_SUBSETS[params]))
    term = LOSSES[loss]
    return module_objective(
        model, lambda out, b: term(out, ScenarioBatch(**b)), names,
        forward=lambda b: (ScenarioBatch(**b),), precision=precision,
    )


def check_choices(params: str = "all", loss: str = "total", variant: str = "dot") -> None:
    """Known parameter subset, loss term and variant, and no combination whose scores are all 0."""
    if params not in PARAM_SUBSETS:
        raise KeyError(f"unknown parameter subset {params!r}; known: {sorted(PARAM_SUBSETS)}")
    if loss not in LOSSES:
        raise KeyError(f"unknown TracIn loss {loss!r}; known: {list(LOSSES)}")
    if variant not in VARIANTS:
        raise KeyError(f"unknown TracIn variant {variant!r}; known: {list(VARIANTS)}")
    if params == "head" and loss in PREDICTION_ONLY:
        raise ValueError(f"TracIn params='head' with loss={loss!r}: the prediction terms do not depend on the "
                         "planning head's parameters, so every gradient would be 0; use params='all'")


def resolve_engine(engine: str, variant: str = "dot") -> str:
    """``auto`` -> jvp for ``dot``, vmap for ``cosine``/``self``; jvp is refused for those two."""
    if engine == "auto":
        return "jvp" if variant == "dot" else "vmap"
    get_engine(engine)
    if variant != "dot" and engine not in NORM_ENGINES:
        raise ValueError(f"TracIn variant {variant!r} needs every scenario's gradient norm, which the {engine!r} "
                         f"engine cannot give (one directional derivative per pass); use engine "
                         f"{' or '.join(sorted(NORM_ENGINES))}, or auto (= vmap)")
    return engine


def method_label(variant: str = "dot", loss: str = "total", params: str = "all") -> str:
    """``tracin`` for the paper's defaults, else suffixed: ``tracin-cosine-planning``, ``tracin-self-head``."""
    parts = ["tracin"] + [x for x, default in ((variant, "dot"), (loss, "total"), (params, "all")) if x != default]
    return "-".join(parts)


def batches(store: ScenarioStore, rows: np.ndarray, batch_size: int, desc: str | None = None,
            progress: bool = True, device: torch.device | str | None = None) -> Iterator[Batch]:
    """Store rows as tensor dicts of at most ``batch_size`` scenarios on ``device`` (None: the CPU),
    with a progress bar."""
    it = range(0, len(rows), batch_size)
    bar = tqdm(total=len(rows), desc=desc, unit="scn", disable=not progress or desc is None, leave=False)
    for i in it:
        b = store.batch(rows[i : i + batch_size])
        if device is not None:
            b = b.to(device)
        yield dict(b.items())
        bar.update(len(b))
    bar.close()


def validation_rows(store: ScenarioStore, val_filter: str | None = None, split: str = "val") -> np.ndarray:
    """Rows of the validation split, optionally filtered by a pandas query on the manifest.

    ``val_filter="scenario_type == 'cut_in'"`` gives targeted valuation (which training
    scenarios help the cut-in validation scenarios). An empty selection is an error.
    """
    rows = store.rows(split)
    if len(rows) == 0:
        raise ScoreError(f"store {store.root} has no {split!r} scenarios to compute g_val over")
    if val_filter:
        manifest = store.manifest.iloc[rows].reset_index(drop=True)
        try:
            keep = manifest.eval(val_filter)
        except Exception as e:  # pandas raises many types for a bad expression
            raise ScoreError(f"validation filter {val_filter!r} is not a valid pandas query on the manifest "
                             f"(columns {list(manifest.columns)}): {type(e).__name__}: {e}") from None
        keep = np.asarray(keep)
        if keep.dtype != np.bool_ or keep.shape != (len(rows),):
            raise ScoreError(f"validation filter {val_filter!r} must give one True/False per scenario")
        rows = rows[keep]
        if len(rows) == 0:
            raise ScoreError(f"validation filter {val_filter!r} selects none of the {len(keep)} {split!r} scenarios")
    return rows


def shard_rows(rows: np.ndarray, shard: tuple[int, int] | None, align: int = 1) -> np.ndarray:
    """The i-th of n contiguous, near-equal blocks of ``rows`` (all rows if ``shard`` is None).

    ``align``: blocks are cut only at multiples of ``align`` rows (whole batches: the rows are
    split into ceil(len / align) chunks, and those into n near-equal runs), so a block can be
    empty when n exceeds the number of chunks.
    """
    if shard is None:
        return rows
    i, n = shard
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"shard {i}/{n}: need 0 <= i < n")
    if align < 1:
        raise ValueError(f"shard alignment must be >= 1 row, got {align}")
    chunks = np.array_split(np.arange(-(-len(rows) // align)), n)[i]  # this block's chunk indices
    if len(chunks) == 0:
        return rows[:0]
    return rows[chunks[0] * align : (chunks[-1] + 1) * align]


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """``"2/8"`` -> (2, 8)."""
    if not text:
        return None
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise ValueError(f"shard {text!r}: expected i/n, e.g. 0/4") from None
    shard_rows(np.zeros(0), (i, n))
    return i, n


def _device_of(model: torch.nn.Module) -> torch.device:
    return next(model.parameters()).device


def gradient_norm(g: Params) -> float:
    """|g| over all parameters, in float64."""
    return float(sum(v.double().square().sum() for v in g.values()) ** 0.5)


def validation_gradient(model: torch.nn.Module, store: ScenarioStore, val_rows: np.ndarray, params: str = "all",
                        loss: str = "total", batch_size: int = 16, progress: bool = True,
                        precision: str = "fp32") -> Params:
    """g_val under ``model`` (eval mode, on the model's device): the mean loss gradient of ``val_rows``."""
    from gradcurriculum.planner.model import forward_ad_safe

    check_choices(params, loss)
    was_training = model.training
    model.eval()
    try:
        with forward_ad_safe():
            obj = planner_objective(model, params, loss, precision)
            g_val, _ = mean_gradient(obj, batches(store, val_rows, batch_size, "g_val", progress, _device_of(model)))
    finally:
        model.train(was_training)
    return g_val


def tracin_at_checkpoint(model: torch.nn.Module, store: ScenarioStore, train_rows: np.ndarray,
                         val_rows: np.ndarray | None, engine: str = "auto", params: str = "all", batch_size: int = 16,
                         progress: bool = True, variant: str = "dot", loss: str = "total", *,
                         g_val: Params | None = None, precision: str = "fp32") -> tuple[np.ndarray, dict]:
    """The variant's raw score for ``train_rows`` under one model (unweighted), on the model's device.

    ``g_val``: this model's validation gradient if already computed (``validation_gradient``; any
    device), else it is computed here from ``val_rows``. Returns (scores (N,), info) with info
    ``g_val_norm`` (|g_val|; None for ``self``, which never uses g_val) and ``grad_norm``
    (|g_i| (N,); None for ``dot``).
    """
    from gradcurriculum.planner.model import forward_ad_safe

    check_choices(params, loss, variant)
    engine = resolve_engine(engine, variant)
    check_precision(engine, precision)
    device = _device_of(model)
    g_norm = None
    if variant != "self":
        if g_val is None:
            g_val = validation_gradient(model, store, val_rows, params, loss, batch_size, progress, precision)
        g_val = {k: v.to(device) for k, v in g_val.items()}
        g_norm = gradient_norm(g_val)
    else:
        g_val = None
    was_training = model.training
    model.eval()
    try:
        with forward_ad_safe():
            obj = planner_objective(model, params, loss, precision)
            train = batches(store, train_rows, batch_size, f"tracin-{variant}[{engine}]", progress, device)
            if variant == "dot":
                return all_dots(obj, g_val, train, engine), {"g_val_norm": g_norm, "grad_norm": None}
            dots, sq = all_dots_and_norms(obj, g_val, train, engine)
    finally:
        model.train(was_training)
    grad_norm = np.sqrt(sq)
    if variant == "self":
        return sq, {"g_val_norm": None, "grad_norm": grad_norm}
    denom = grad_norm * g_norm
    cosine = np.divide(dots, denom, out=np.zeros_like(dots), where=denom > 0)  # 0: no gradient, no influence
    return cosine, {"g_val_norm": g_norm, "grad_norm": grad_norm}


def score_tracin(
    store: ScenarioStore | str | Path,
    checkpoints: Sequence[str | Path | LoadedCheckpoint],
    engine: str = "auto",
    params: str = "all",
    val_filter: str | None = None,
    limit: int | None = None,
    shard: tuple[int, int] | None = None,
    weighting: str = "lr",
    batch_size: int = 16,
    split: str = "train",
    constant: str = "error",
    progress: bool = True,
    variant: str = "dot",
    loss: str = "total",
    device: str | torch.device = "auto",
    precision: str = "fp32",
    shard_align: int = 1,
    g_vals: Sequence[Params] | None = None,
) -> ScoreTable:
    """TracIn(CP) score table of the training scenarios of ``store`` (see the module docstring).

    ``engine="auto"``: jvp for ``variant="dot"``, vmap for ``cosine`` / ``self``. The metadata
    records the variant, the loss, the engine used, the device and precision, and every
    checkpoint (path, sha256, epoch, preset, lr, weight, |g_val|). A ``LoadedCheckpoint``'s model
    is moved to ``device`` in place. ``g_vals``: one precomputed g_val per checkpoint (then the
    validation split is not read for gradients, only counted).
    """
    t0 = time.perf_counter()
    store = store if isinstance(store, ScenarioStore) else ScenarioStore(store)
    if not checkpoints:
        raise ValueError("TracIn needs at least one checkpoint")
    if weighting not in WEIGHTINGS:
        raise ValueError(f"unknown checkpoint weighting {weighting!r}; known: {WEIGHTINGS}")
    check_choices(params, loss, variant)
    engine_requested, engine = engine, resolve_engine(engine, variant)
    check_precision(engine, precision)
    device = resolve_device(device)
    if g_vals is not None and (variant == "self" or len(g_vals) != len(checkpoints)):
        raise ValueError(f"g_vals: expected one per checkpoint ({len(checkpoints)}) and a variant that uses g_val, "
                         f"got {len(g_vals)} for variant {variant!r}")
    rows = store.rows(split)
    if limit is not None:
        rows = rows[:limit]
    rows = shard_rows(rows, shard, shard_align)
    if len(rows) == 0:
        raise ScoreError(f"no {split!r} scenarios to score in {store.root}" + (f" (shard {shard})" if shard else ""))
    if variant == "self" and val_filter:
        raise ValueError(f"TracIn variant 'self' never looks at the validation set; val_filter {val_filter!r} "
                         "would have no effect")
    val_rows = np.zeros(0, dtype=np.int64) if variant == "self" else validation_rows(store, val_filter)

    total = np.zeros(len(rows))
    extra, ckpt_meta = {}, []
    for k, ck in enumerate(checkpoints):
        ck = ck if isinstance(ck, LoadedCheckpoint) else load_checkpoint(ck, store)
        ck.model.to(device)
        weight = (ck.lr if ck.lr is not None else 1.0) if weighting == "lr" else 1.0
        s, info = tracin_at_checkpoint(ck.model, store, rows, val_rows, engine, params, batch_size, progress,
                                       variant, loss, g_val=None if g_vals is None else g_vals[k],
                                       precision=precision)
        total += weight * s
        if len(checkpoints) > 1:
            extra[f"tracin_ckpt{k}"] = s
        if info["grad_norm"] is not None:
            extra["grad_norm" if len(checkpoints) == 1 else f"grad_norm_ckpt{k}"] = info["grad_norm"]
        ckpt_meta.append({**ck.provenance(weight), "g_val_norm": info["g_val_norm"]})

    meta = {
        "method": method_label(variant, loss, params),
        "direction": DIRECTIONS[variant],
        "variant": variant,
        "loss": loss,
        "engine": engine,
        "engine_requested": engine_requested,
        "device": str(device),
        "precision": precision,
        "params": params,
        "params_note": None if params == "all" else
        "APPROXIMATION: gradients of the planning-head parameters only (only the planning loss reaches them)",
        "checkpoints": ckpt_meta,
        "checkpoint_weighting": weighting,
        "variant_note": None if variant != "self" else
        "self-influence |g_i|^2 never looks at g_val: it ranks suspicious scenarios, not useful ones",
        "dataset": str(store.root),
        "dataset_hash": store.content_hash,
        "split": split,
        "val_filter": val_filter,
        "num_val": None if variant == "self" else int(len(val_rows)),
        "limit": limit,
        "shard": None if shard is None else f"{shard[0]}/{shard[1]}",
        "batch_size": batch_size,
        "wall_time_s": round(time.perf_counter() - t0, 3),
    }
    if shard is not None:  # a shard's score_norm is only shard-local; merge_shards recomputes it
        constant = "uniform"
        meta["shard_rows"] = int(len(rows))
        meta["shard_align"] = shard_align
    return make_table(store.scenario_ids[rows], total, meta, extra, constant)


_SHARD_CONSISTENT = ("method", "variant", "loss", "engine", "params", "checkpoint_weighting", "dataset_hash", "split",
                     "val_filter", "limit", "precision", "shard_align")
_SHARD_ONLY = ("shard", "shard_rows", "shard_job", "wall_time_s")  # per-shard keys the merged table drops


def merge_shards(tables: Sequence[ScoreTable], constant: str = "error") -> ScoreTable:
    """Join the n shard tables of one scoring job (any order) into one table; checks completeness."""
    if not tables:
        raise ScoreError("no shard tables to merge")
    parsed = []
    for t in tables:
        shard = t.meta.get("shard")
        if not shard:
            raise ScoreError(f"a {t.method} table without shard metadata cannot be merged")
        i, n = parse_shard(shard)
        parsed.append((i, n, t))
    ns = {n for _, n, _ in parsed}
    if len(ns) != 1:
        raise ScoreError(f"shards of different splits: n in {sorted(ns)}")
    n = ns.pop()
    have = sorted(i for i, _, _ in parsed)
    if have != list(range(n)):
        missing = sorted(set(range(n)) - set(have))
        dup = sorted({i for i in have if have.count(i) > 1})
        raise ScoreError(f"cannot merge {len(tables)} shard(s) of {n}: missing {missing}, duplicated {dup}")
    ref = parsed[0][2].meta
    for key in _SHARD_CONSISTENT:
        values = {str(t.meta.get(key)) for _, _, t in parsed}
        if len(values) > 1:
            raise ScoreError(f"shards disagree on {key!r}: {sorted(values)}")
    shas = {str([c.get("sha256") for c in t.meta.get("checkpoints", [])]) for _, _, t in parsed}
    if len(shas) > 1:
        raise ScoreError("shards were scored with different checkpoints")
    parsed.sort(key=lambda x: x[0])
    import pandas as pd

    frame = pd.concat([t.frame for _, _, t in parsed], ignore_index=True)
    ids = frame["scenario_id"].astype(str)
    if ids.duplicated().any():
        raise ScoreError(f"shards overlap: {ids[ids.duplicated()].head(5).tolist()} appear twice")
    frame["score_norm"] = min_max(frame["score"].to_numpy(), constant)
    meta = {k: v for k, v in ref.items() if k not in _SHARD_ONLY}
    devices = sorted({str(t.meta.get("device")) for _, _, t in parsed})
    if "device" in ref:  # shards may have run on different machines
        meta["device"] = devices[0] if len(devices) == 1 else "mixed: " + ", ".join(devices)
    meta["merged_shards"] = n
    meta["normalisation"] = "min-max" if np.ptp(frame["score"].to_numpy()) > 0 else "uniform fallback (constant scores)"
    meta["wall_time_s"] = round(sum(float(t.meta.get("wall_time_s", 0)) for _, _, t in parsed), 3)
    return ScoreTable(frame, meta)
