"""What every command shares: model arguments, vectors, output and error handling.

The contract (``DESIGN.md``): a readable summary by default, one JSON object
with ``--json``; errors to stderr as one sentence, exit 2 for bad input and 1
for a failure.
"""

from __future__ import annotations

import functools
import inspect
import json
import math
import re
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
    "at_most",
    "MAX_LIST_VALUES",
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


#: Most numbers one comma-separated option may give (a state vector has at most
#: MAX_MODEL_STATES; a sweep's list of values is far shorter).
MAX_LIST_VALUES = 10_000

#: A number as a command line may write it: decimal, optional sign and exponent.
#: Not Python's float syntax: no underscores (1_000), no inf or nan, no blanks.
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?\Z")


def _option_flags(fn: Callable[..., Any]) -> dict[str, str]:
    """Each parameter of a command to the flag a user types for it (``limit`` -> ``--limit``)."""
    flags = {}
    for name, param in inspect.signature(fn).parameters.items():
        decls = getattr(param.default, "param_decls", None) or ()
        long = [d for d in decls if d.startswith("--")]
        flags[name] = long[0] if long else (decls[0] if decls else name)
    return flags


def _check_finite_options(kwargs: Mapping[str, Any], flags: Mapping[str, str]) -> None:
    """Every float option given must be finite (typer reads 'inf' and 'nan' as floats)."""
    for name, value in kwargs.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise BadInput(f"{flags.get(name, name)} must be a finite number, got {value}")


def at_most(value: int | float | None, name: str, high: int | float, why: str) -> Any:
    """``value`` if it is at most ``high`` (or None, an option not given); else BadInput.

    The upper bound of an option that sizes the work (steps, draws, samples):
    ``why`` names the documented maximum. Lower bounds stay with each option's
    own message.

    Examples
    --------
    >>> from deadbeat._cli.common import at_most
    >>> at_most(5, "--steps", 10, "MAX_STEPS")
    5
    >>> at_most(1_000_000_000, "--steps", 1_000_000, "MAX_STEPS")
    Traceback (most recent call last):
    ...
    deadbeat._cli.common.BadInput: --steps must be at most 1000000 (MAX_STEPS), got 1000000000
    """
    if value is None or value <= high:
        return value
    shown = f"{value:g}" if isinstance(value, float) else str(value)
    limit = f"{high:g}" if isinstance(high, float) else str(high)
    raise BadInput(f"{name} must be at most {limit} ({why}), got {shown}")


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
    """Map errors to the contract: one sentence on stderr, exit 2 (bad input) or 1 (failure).

    Before the command runs, every float option must be finite: typer reads
    ``inf`` and ``nan`` as floats, and no option of deadbeat means either.
    """

    flags = _option_flags(fn)

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            _check_finite_options(kwargs, flags)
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
    """Comma-separated numbers to a vector; ``n`` checks the length.

    Every field must be one decimal number (``-30``, ``0.5``, ``1e3``): an
    empty field (``-30,,-10``), an underscore (``1_000``), ``inf`` or ``nan``
    is refused with the field's position, as is a list longer than
    :data:`MAX_LIST_VALUES`.

    Examples
    --------
    >>> from deadbeat._cli.common import parse_vector
    >>> parse_vector("-30, -10,0,0", "--x0").tolist()
    [-30.0, -10.0, 0.0, 0.0]
    >>> parse_vector("-30,,-10,0,0", "--x0")
    Traceback (most recent call last):
    ...
    deadbeat._cli.common.BadInput: --x0 must be comma-separated numbers: field 2 of ... is empty
    """
    if text is None:
        return None
    shown = text if len(text) <= 80 else f"{text[:60]}...({len(text)} characters)"
    parts = text.split(",")
    if len(parts) > MAX_LIST_VALUES:
        raise BadInput(f"{name} gives {len(parts)} numbers; at most {MAX_LIST_VALUES} are read")
    for i, part in enumerate(parts):
        p = part.strip()
        if not p:
            raise BadInput(f"{name} must be comma-separated numbers: field {i + 1} of "
                           f"'{shown}' is empty")
        if not _NUMBER.match(p):
            raise BadInput(f"{name} must be comma-separated numbers: field {i + 1} of "
                           f"'{shown}' is '{p[:40]}' (write decimals such as -30, 0.5 or 1e3)")
    values = np.array([float(p) for p in parts])
    if not np.all(np.isfinite(values)):
        raise BadInput(f"{name} must be finite numbers, got '{shown}'")
    if n is not None and values.size != n:
        raise BadInput(f"{name} must have {n} numbers (one per state), got {values.size}: "
                       f"'{shown}'")
    return values


def resolve_model(spec: str, dt: float | None = None) -> DiscreteModel:
    """A model argument (JSON, TOML or built-in name) to a discrete model."""
    return load_model(spec, dt=dt)
