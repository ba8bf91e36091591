"""The ``Scorer`` seam: something that maps a dataset store to a score table, and their registry.

    scorer = make_scorer("tracin", checkpoints=["best.ckpt"], engine="jvp")
    table = scorer(store)                 # ScoreTable keyed by scenario_id
    write_scores(table, "scores/tracin.parquet")

A new valuation registers a factory with ``@register_scorer("name")``; tests parametrised over
``SCORERS`` then cover it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from gradcurriculum.scenario.store import ScenarioStore
from gradcurriculum.valuation.scores import ScoreTable


@runtime_checkable
class Scorer(Protocol):
    name: str

    def __call__(self, store: ScenarioStore) -> ScoreTable: ...


SCORERS: dict[str, Callable[..., Scorer]] = {}


def register_scorer(name: str):
    def deco(factory):
        if name in SCORERS:
            raise KeyError(f"scorer {name!r} already registered")
        SCORERS[name] = factory
        return factory

    return deco


def make_scorer(name: str, **options) -> Scorer:
    if name not in SCORERS:
        raise KeyError(f"unknown scorer {name!r}; known: {sorted(SCORERS)}")
    return SCORERS[name](**options)


@dataclass
class _Bound:
    """A scorer as a function plus its options."""

    name: str
    fn: Callable[..., ScoreTable]
    options: dict = field(default_factory=dict)

    def __call__(self, store: ScenarioStore) -> ScoreTable:
        return self.fn(store, **self.options)


@register_scorer("tracin")
def tracin_scorer(**options) -> Scorer:
    from gradcurriculum.valuation.tracin import score_tracin

    return _Bound("tracin", score_tracin, options)


@register_scorer("metadata")
def metadata_scorer(**options) -> Scorer:
    from gradcurriculum.valuation.metadata import score_metadata

    return _Bound("metadata", score_metadata, options)


@register_scorer("loss")
def loss_scorer(**options) -> Scorer:
    from gradcurriculum.valuation.loss import score_loss

    return _Bound("loss", score_loss, options)


@register_scorer("influence")
def influence_scorer(**options) -> Scorer:
    from gradcurriculum.valuation.influence import score_influence

    return _Bound("influence", score_influence, options)
