"""The ``gradcurriculum`` command line. Each verb parses its options and calls one library function;
the verbs live beside their topic: ``data`` (stores), ``training`` (model, train, evaluate),
``experiments`` (grids, stats, report, demo), ``closedloop`` and ``valuation.cli`` (score)."""

from __future__ import annotations

import sys

import typer

from gradcurriculum.cli import closedloop, data, experiments, training
from gradcurriculum.valuation.cli import app as score_app

app = typer.Typer(
    help="Value driving scenarios (TracIn, metadata, loss, hybrid), build curricula, train GameFormer, compare.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
app.add_typer(data.app, name="data")
app.add_typer(score_app, name="score")
app.add_typer(training.model_app, name="model")
app.add_typer(experiments.experiment_app, name="experiment")
for verbs in (training.app, experiments.app, closedloop.app):
    for command in verbs.registered_commands:  # top-level verbs (train, evaluate, stats, ...)
        app.registered_commands.append(command)


def main() -> None:  # pragma: no cover - console entry point
    from gradcurriculum.runtime import tune_malloc

    tune_malloc()  # fewer page faults per training step or scored batch (see runtime.py)
    app(prog_name="gradcurriculum")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
