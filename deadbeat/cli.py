"""The ``deadbeat`` command.

Each layer's commands live in a private module of ``deadbeat._cli`` and are
registered on one Typer application here.
"""

from __future__ import annotations

import importlib

import typer

from . import __version__
from ._cli.common import DeadbeatGroup

__all__ = ["app", "main"]

app = typer.Typer(
    name="deadbeat",
    help=(
        "Terminal vibration control of fast, light robots: derive or identify the model near "
        "the endpoint, synthesize deadbeat and saturation-aware controllers, analyze "
        "saturation and limit cycles, export C, and drive the rig."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    cls=DeadbeatGroup,
)


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"deadbeat {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", is_eager=True, callback=_print_version,
                                 help="Print the version and exit."),
) -> None:
    """Terminal vibration control of fast, light robots."""

# Command modules, in the order of the pipeline.
_COMMAND_MODULES = (
    "models",  # derive, library
    "identify",  # identify
    "synthesis",  # gains, sequence, sweep
    "analysis",  # saturate, robustness, limit-cycle
    "shaping",  # shaper
    "export",  # export-c
    "hardware",  # rig ...
    "report",  # demo, reproduce
)

for _name in _COMMAND_MODULES:
    importlib.import_module(f"deadbeat._cli.{_name}").register(app)


def main() -> None:
    """Entry point of the console script."""
    app()


if __name__ == "__main__":
    main()
