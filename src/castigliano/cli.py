"""castigliano: ground reaction wrenches and SEA torques of compliant legged robots.

Examples:

  castigliano demo                 # exo2d in two double stances and a weight shift
  castigliano model exo2d          # summary of a model (built-in name or model file)
"""

from __future__ import annotations

import sys

import typer

from castigliano.errors import CastiglianoError

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__, rich_markup_mode=None)


@app.callback()
def _root() -> None:
    """castigliano command-line interface."""


@app.command()
def demo() -> None:
    """Static double stances and a slow weight shift of the built-in exo2d model."""
    from castigliano.demo import run_demo

    run_demo()


@app.command()
def model(name: str = typer.Argument("exo2d", help="built-in model name or path of a model file")) -> None:
    """Print a summary of a model: base, mass, contacts, compliant elements and their laws."""
    from castigliano.modelfile import load_model

    typer.echo(load_model(name).describe())


def main() -> None:
    try:
        app()
    except CastiglianoError as exc:  # clear one-line message, no traceback
        typer.secho(f"error: {exc}", err=True, fg="red")
        sys.exit(2)
