"""What every verb module shares: one way to fail and one way to print JSON."""

from __future__ import annotations

import json
from typing import NoReturn

import typer


def fail(message: str) -> NoReturn:
    """Print ``error: message`` in red on stderr and exit with status 2 (bad input or usage)."""
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code=2)


def echo_json(obj) -> None:
    typer.echo(json.dumps(obj, indent=2, default=str))


def check_split(value: str | None) -> str | None:
    """Typer callback: ``--split`` must be one of the contract's splits (``scenario.contract.SPLITS``)."""
    from gradcurriculum.scenario.contract import SPLITS

    if value is not None and value not in SPLITS:
        raise typer.BadParameter(f"{value!r} is not one of {', '.join(SPLITS)}")
    return value
