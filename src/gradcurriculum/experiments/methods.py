"""The registry of training methods a grid can run: each names its score and its curriculum.

A method is data, not code: which score table it reads (``None`` for the baseline and for
online SPL), how the curriculum turns the score into weights, and in which direction.
``build_weighting`` makes the ``training.weighting.Weighting`` for one run.
"""

from __future__ import annotations

from dataclasses import dataclass

import pandas as pd

from gradcurriculum.curriculum.schedule import Schedule
from gradcurriculum.curriculum.weightings import ScheduledWeighting, SelectionWeighting, SelfPacedWeighting
from gradcurriculum.training.weighting import UniformWeighting

SCORES = ("tracin", "metadata", "loss", "hybrid")


@dataclass(frozen=True)
class Method:
    name: str
    kind: str  # uniform | schedule | selection | spl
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
           doc="Eq. 3 on TracIn: proponents (g_i . g_val > 0) up, the paper's prose and Proposition 1"),
    Method("tracin_opponents", "schedule", "tracin", "low",
           doc="Eq. 3 on TracIn: opponents up, the direction the code release actually trains"),
    Method("loss_spl", "spl", doc="true self-paced learning: easy (low current loss) first, threshold growing"),
    Method("hybrid", "schedule", "hybrid", "high", doc="Eq. 3 on the mean percentile rank of TracIn and metadata"),
    Method("tracin_top20", "selection", "tracin", fraction=0.2, which="top",
           doc="hard selection: train only on the top 20% by TracIn (the paper's negative result)"),
    # Controls and variants, not in the default grid.
    Method("loss_static", "schedule", "loss", "high",
           doc="Eq. 3 on the reference model's training loss: hard scenarios up (the code release's 'SPL')"),
    Method("tracin_bottom20", "selection", "tracin", fraction=0.2, which="bottom", doc="control: bottom 20% by TracIn"),
    Method("random20", "selection", None, fraction=0.2, which="random", doc="control: a random 20%"),
):
    register(_m)

DEFAULT_METHODS = ("uniform", "metadata", "tracin_proponents", "tracin_opponents", "loss_spl", "hybrid", "tracin_top20")


def get_method(name: str) -> Method:
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; methods: {', '.join(METHODS)}")
    return METHODS[name]


def build_weighting(method: Method, scores: dict[str, pd.Series], schedule: Schedule, mechanism: str = "loss",
                    seed: int = 0, spl_start_fraction: float = 0.5):
    """The Weighting of one run. ``scores`` maps score names to normalised scores keyed by scenario_id."""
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
        return SelectionWeighting(s, method.fraction, method.which, seed=seed, name=method.score or "random")
    if method.kind == "spl":
        return SelfPacedWeighting(spl_start_fraction, full_epoch=schedule.e_ramp, mechanism=mechanism)
    raise ValueError(f"method {method.name!r}: unknown kind {method.kind!r}")
