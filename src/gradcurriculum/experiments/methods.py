"""The registry of training methods a grid can run: each names its score and its curriculum.

A method is data, not code: which score table it reads (``None`` for the baseline and for
online SPL), how the curriculum turns the score into weights, and in which direction.
``build_weighting`` makes the ``training.weighting.Weighting`` for one run.

**Two sign readings of the paper** (method.md 2.2; raw TracIn here is ``+g_i . g_val``,
positive = proponent). Its Proposition 1 (and prose) upweights proponents: ``tracin_proponents``,
``hybrid``, ``tracin_top20``. Its Eq. 1 + Algorithm 1 read literally (the leading minus sign,
then the highest value upweighted), and the code release, upweight opponents:
``tracin_opponents``, ``hybrid_opponents``, ``tracin_bottom20``. Every method's doc names its reading.

The ``oracle`` control reads the planted answer: the store's bool ``corrupted`` manifest column
(``data corrupt``), which training and valuation never read otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import pandas as pd

from gradcurriculum.curriculum.schedule import Schedule
from gradcurriculum.curriculum.weightings import (
    ScheduledWeighting,
    SelectionWeighting,
    SelfPacedWeighting,
    SubsetWeighting,
)
from gradcurriculum.training.weighting import UniformWeighting

# hybrid: mean percentile rank of TracIn and metadata; hybrid_opp: of the inverted TracIn (opponents
# ranked high) and metadata. The grid computes both from the tracin and metadata files.
SCORES = ("tracin", "metadata", "loss", "hybrid", "hybrid_opp")
ORACLE_COLUMN = "corrupted"  # manifest bool column of known-answer stores: True = planted corruption


@dataclass(frozen=True)
class Method:
    name: str
    kind: str  # uniform | schedule | selection | spl | oracle
    score: str | None = None  # one of SCORES
    upweight: str = "high"  # schedule: which end of the normalised score is upweighted
    fraction: float = 0.2  # selection: k as a fraction of the training split
    which: str = "top"  # selection: top | bottom | random
    doc: str = ""


METHODS: dict[str, Method] = {}


def register(method: Method) -> Method:
    if method.name in METHODS:
        raise ValueError(f"method {method.name!r} is registered twice")
    if method.score is not None and method.score not in SCORES:
        raise ValueError(f"method {method.name!r}: unknown score {method.score!r}; scores: {SCORES}")
    METHODS[method.name] = method
    return method


for _m in (
    Method("uniform", "uniform", doc="every scenario weight 1: the baseline"),
    Method("metadata", "schedule", "metadata", "high", doc="Eq. 3 on interaction difficulty: harder scenarios up"),
    Method("tracin_proponents", "schedule", "tracin", "high",
           doc="Eq. 3 on TracIn, proponents (g_i . g_val > 0) up: the Proposition 1 reading (and the prose)"),
    Method("tracin_opponents", "schedule", "tracin", "low",
           doc="Eq. 3 on TracIn, opponents up: Eq. 1 + Algorithm 1 read literally, and the code release"),
    Method("loss_spl", "spl", doc="true self-paced learning: easy (low current loss) first, threshold growing"),
    Method("hybrid", "schedule", "hybrid", "high",
           doc="Eq. 3 on the mean percentile rank of TracIn and metadata, proponents and harder up: "
               "the Proposition 1 reading"),
    Method("tracin_top20", "selection", "tracin", fraction=0.2, which="top",
           doc="hard selection: only the top 20% by TracIn, the proponents (the paper's negative result, "
               "Proposition 1 reading)"),
    # Controls and variants, not in the default grid.
    Method("loss_static", "schedule", "loss", "high",
           doc="Eq. 3 on the reference model's training loss: hard scenarios up (the code release's 'SPL')"),
    Method("tracin_bottom20", "selection", "tracin", fraction=0.2, which="bottom",
           doc="hard selection: only the bottom 20% by TracIn, the opponents (the negative result under "
               "Eq. 1 + Algorithm 1 read literally, and the code release)"),
    Method("hybrid_opponents", "schedule", "hybrid_opp", "high",
           doc="Eq. 3 on the mean percentile rank of the inverted TracIn and metadata, opponents and harder up: "
               "Eq. 1 + Algorithm 1 read literally, and the code release"),
    Method("random20", "selection", None, fraction=0.2, which="random", doc="control: a random 20%"),
    Method("oracle", "oracle",
           doc=f"control that reads the planted answer: trains only on the scenarios the store's {ORACLE_COLUMN!r} "
               "column marks clean (known-answer stores from `data corrupt`), weight 1"),
):
    register(_m)

DEFAULT_METHODS = ("uniform", "metadata", "tracin_proponents", "tracin_opponents", "loss_spl", "hybrid", "tracin_top20")


def get_method(name: str) -> Method:
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; methods: {', '.join(METHODS)}")
    return METHODS[name]


def clean_ids(manifest: pd.DataFrame, where: str = "store") -> pd.Series:
    """Scenario ids whose ``corrupted`` flag is False: what the oracle trains on (the split picks later).

    ``ValueError`` naming ``where`` when the column is missing, not boolean, or has nulls.
    """
    if ORACLE_COLUMN not in manifest.columns:
        raise ValueError(f"{where}: the manifest has no {ORACLE_COLUMN!r} column (a bool column that "
                         "`gradcurriculum data corrupt` adds); the oracle and known-answer grids need it")
    col = manifest[ORACLE_COLUMN]
    if not pd.api.types.is_bool_dtype(col) or col.isna().any():
        raise ValueError(f"{where}: manifest column {ORACLE_COLUMN!r} must be bool without nulls, got {col.dtype}")
    return manifest.loc[~col.astype(bool), "scenario_id"].astype(str)


def build_weighting(method: Method, scores: dict[str, pd.Series], schedule: Schedule, mechanism: str = "loss",
                    seed: int = 0, spl_start_fraction: float = 0.5, manifest: pd.DataFrame | None = None):
    """The Weighting of one run. ``scores`` maps score names to normalised scores keyed by scenario_id;
    ``manifest`` is the store's (the oracle reads its ``corrupted`` column)."""
    def score(name):
        if name not in scores:
            raise ValueError(f"method {method.name!r} needs the {name!r} score, which was not computed")
        return scores[name]

    if method.kind == "uniform":
        return UniformWeighting(mechanism)
    if method.kind == "schedule":
        return ScheduledWeighting(score(method.score), schedule, method.upweight, mechanism, name=method.score)
    if method.kind == "selection":
        s = score(method.score) if method.score else None
        return SelectionWeighting(s, method.fraction, method.which, seed=seed, name=method.score or "random",
                                  mechanism=mechanism)
    if method.kind == "oracle":
        if manifest is None:
            raise ValueError(f"method {method.name!r} needs the store's manifest")
        return SubsetWeighting(clean_ids(manifest), mechanism, name="oracle (not corrupted)")
    if method.kind == "spl":
        return SelfPacedWeighting(spl_start_fraction, full_epoch=schedule.e_ramp, mechanism=mechanism)
    raise ValueError(f"method {method.name!r}: unknown kind {method.kind!r}")
