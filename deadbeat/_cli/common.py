"""What every command shares: model arguments, vectors, output and error handling.

The contract (``DESIGN.md``): a readable summary by default, one JSON object
with ``--json``; errors to stderr as one sentence, exit 2 for bad input and 1
for a failure.
"""

from __future__ import annotations

import functools
import json
import math
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from ..errors import DeadbeatError
from ..models import DiscreteModel, load_model

__all__ = [
    "console",
    "err_console",
    "jsonable",
    "matrix_table",
    "emit",
    "cli_errors",
    "parse_vector",
    "resolve_model",
    "BadInput",
    "choice",
    "JSON_OPTION",
    "DT_OPTION",
    "FORCE_OPTION",
]

console = Console()
err_console = Console(stderr=True)

JSON_OPTION = typer.Option(False, "--json", help="Print one JSON object instead of a summary.")
DT_OPTION = typer.Option(
    None, "--dt", help="Sample time for an energy model (.toml), in its time unit (s unless the "
    "file normalizes time, as flexible-arm does); default: the file's own."
)
FORCE_OPTION = typer.Option(False, "--force", help="Overwrite existing output files.")


class BadInput(DeadbeatError, ValueError):
    """A command-line argument is wrong (exit 2)."""


def jsonable(value: Any) -> Any:
    """numpy arrays to lists of rows, complex numbers to ``[re, im]``, dataclasses stay out."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        if np.iscomplexobj(value):
            return jsonable([complex(v) for v in value.ravel()]) if value.ndim == 1 else [
                jsonable(row) for row in value
            ]
        return jsonable(value.tolist())
    if isinstance(value, (complex, np.complexfloating)):
        return [jsonable(float(value.real)), jsonable(float(value.imag))]
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


def matrix_table(title: str, M: np.ndarray, rows, cols) -> Table:
    """A titled table of ``M`` with named rows and columns, 6 significant digits."""
    table = Table(title=title, title_justify="left", box=None, pad_edge=False)
    table.add_column("")
    for c in cols:
        table.add_column(c, justify="right")
    for name, row in zip(rows, M, strict=True):
        table.add_row(name, *(f"{v:.6g}" for v in row))
    return table


def emit(data: Mapping[str, Any], human: Callable[[Console], None] | None, as_json: bool) -> None:
    """Print ``data`` as one JSON object, or call ``human(console)`` for the summary."""
    if as_json or human is None:
        sys.stdout.write(json.dumps(jsonable(data)) + "\n")
    else:
        human(console)


F = TypeVar("F", bound=Callable[..., Any])


def cli_errors(fn: F) -> F:
    """Map errors to the contract: one sentence on stderr, exit 2 (bad input) or 1 (failure)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except typer.Exit:
            raise
        except (ValueError, FileExistsError, FileNotFoundError) as exc:
            err_console.print(f"error: {exc}", markup=False, highlight=False, soft_wrap=True)
            raise typer.Exit(2) from None
        except (RuntimeError, OSError) as exc:
            err_console.print(f"failed: {exc}", markup=False, highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None

    return wrapper  # type: ignore[return-value]


def choice(value: str | None, name: str, choices) -> str | None:
    """``value`` if it is one of ``choices`` (or None, an option not given); else BadInput."""
    if value is not None and value not in choices:
        raise BadInput(f"{name} must be one of {', '.join(choices)}, got '{value}'")
    return value


def parse_vector(text: str | None, name: str, n: int | None = None) -> np.ndarray | None:
    """Comma-separated numbers to a vector; ``n`` checks the length."""
    if text is None:
        return None
    parts = [p.strip() for p in text.split(",") if p.strip()]
    try:
        values = np.array([float(p) for p in parts])
    except ValueError:
        raise BadInput(f"{name} must be comma-separated numbers, got '{text}'") from None
    if not np.all(np.isfinite(values)):
        raise BadInput(f"{name} must be finite numbers, got '{text}'")
    if n is not None and values.size != n:
        raise BadInput(f"{name} must have {n} numbers (one per state), got {values.size}: '{text}'")
    return values


def resolve_model(spec: str, dt: float | None = None) -> DiscreteModel:
    """A model argument (JSON, TOML or built-in name) to a discrete model."""
    return load_model(spec, dt=dt)
