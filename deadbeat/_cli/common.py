"""What every command shares: model arguments, vectors, output, progress and error handling.

The contract (``DESIGN.md``): a readable summary by default, one JSON object
with ``--json``; errors to stderr as one sentence, exit 2 for bad input and 1
for a failure.

Numbers: tables print at least :data:`TABLE_DIGITS` significant digits and
never cut a number (a table wider than the terminal, or than ``COLUMNS`` when
piped, is printed stacked, one ``column: value`` line per cell); ``--json``
prints every float ``repr``-exact (it reads back to the same double).

Long work shows a rich progress bar on stderr when stderr is a terminal, and
nothing with ``--json`` or when piped (:func:`progress`).
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import json
import math
import re
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import typer
from rich.console import Console, ConsoleOptions, RenderResult
from rich.measure import Measurement
from rich.text import Text

from ..errors import DeadbeatError
from ..models import DiscreteModel, load_model

__all__ = [
    "console",
    "err_console",
    "jsonable",
    "matrix_table",
    "number_table",
    "NumberTable",
    "fmt_number",
    "TABLE_DIGITS",
    "progress",
    "Progress",
    "write_trajectory_csv",
    "trajectory_json",
    "CSV_OPTION",
    "TRAJECTORY_OPTION",
    "emit",
    "cli_errors",
    "DeadbeatGroup",
    "usage_error_sentence",
    "parse_vector",
    "resolve_model",
    "save_model",
    "BadInput",
    "choice",
    "at_most",
    "renamed_option",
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
CSV_OPTION = typer.Option(
    None, "--csv", help="Write the trajectory (step, time, every state, every command, the "
    "status) to this CSV file."
)
TRAJECTORY_OPTION = typer.Option(
    False, "--trajectory", help="With --json: include the trajectory (states, commands, "
    "statuses per step)."
)

#: Significant digits of every number in a table (a gain copied from a table is exact to
#: 1 part in 10^6; ``--json`` gives the full double).
TABLE_DIGITS = 6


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


def renamed_option(new_value: Any, old_value: Any, new: str, old: str) -> Any:
    """The value of a renamed option: the new flag's, or the old (hidden) flag's with a note.

    The old flag stays accepted, hidden from ``--help``; a command line that uses it
    gets one line on stderr naming the new flag (stdout, and so ``--json``, is untouched).

    Raises
    ------
    BadInput
        Both flags given.
    """
    if old_value is None:
        return new_value
    if new_value is not None:
        raise BadInput(f"give {new} only ({old} is its old name), not both")
    err_console.print(f"note: {old} is now {new} (the old name still works)", markup=False,
                      highlight=False, soft_wrap=True)
    return old_value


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


def fmt_number(value: Any, digits: int = TABLE_DIGITS) -> str:
    """A number for a table: ``digits`` significant digits (``-`` for None).

    Examples
    --------
    >>> from deadbeat._cli.common import fmt_number
    >>> fmt_number(-633.01234567), fmt_number(12760.4), fmt_number(None)
    ('-633.012', '12760.4', '-')
    """
    if value is None:
        return "-"
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (complex, np.complexfloating)):
        z = complex(value)
        return f"{z.real:.{digits}g}{z.imag:+.{digits}g}j" if z.imag else f"{z.real:.{digits}g}"
    return f"{float(value):.{digits}g}"


class NumberTable:
    """A table of numbers that never cuts a cell.

    When its natural width fits the console it prints as a plain aligned
    table; otherwise (a narrow terminal, or ``COLUMNS`` when piped) it prints
    stacked: the row's label, then one ``column: value`` line per cell. Rich
    tables shrink columns that do not fit and end them with an ellipsis, which
    turns ``-633.012`` into ``-633.0...``: this one never does.

    Parameters
    ----------
    header : sequence of str
        Column names; the first names the row labels (may be empty).
    rows : sequence of sequence of str
        Formatted cells, the first of each row its label.
    title : str, optional

    Examples
    --------
    >>> from rich.console import Console
    >>> from deadbeat._cli.common import NumberTable
    >>> t = NumberTable(["", "motor", "load"], [["u", "-104.7", "8942.01"]])
    >>> Console(width=80).print(t)
       motor    load
    u -104.7 8942.01
    >>> Console(width=15).print(t)
    u
      motor: -104.7
      load: 8942.01
    """

    def __init__(self, header: Sequence[str], rows: Sequence[Sequence[str]], *,
                 title: str | None = None) -> None:
        self.header = [str(h) for h in header]
        self.rows = [[str(c) for c in r] for r in rows]
        self.title = title
        for r in self.rows:
            if len(r) != len(self.header):
                raise ValueError(f"a table row has {len(r)} cells, the header {len(self.header)}")

    def natural_width(self) -> int:
        """Width of the plain layout: every column as wide as its widest cell, one space apart."""
        widths = [max([len(h)] + [len(r[j]) for r in self.rows])
                  for j, h in enumerate(self.header)]
        return sum(widths) + max(len(widths) - 1, 0)

    def _plain_lines(self) -> list[str]:
        widths = [max([len(h)] + [len(r[j]) for r in self.rows])
                  for j, h in enumerate(self.header)]

        def line(cells: Sequence[str]) -> str:
            first = cells[0].ljust(widths[0])
            rest = [c.rjust(w) for c, w in zip(cells[1:], widths[1:], strict=True)]
            return " ".join([first, *rest]).rstrip()

        return [line(self.header)] + [line(r) for r in self.rows]

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        if self.title:
            yield Text(self.title, style="bold")
        if self.natural_width() <= options.max_width:
            for text in self._plain_lines():
                yield Text(text, no_wrap=True, overflow="ignore")
            return
        for r in self.rows:
            yield Text(r[0] or "-", style="bold")
            for h, c in zip(self.header[1:], r[1:], strict=True):
                yield Text(f"  {h}: {c}")

    def __rich_measure__(self, console: Console, options: ConsoleOptions) -> Measurement:
        w = min(self.natural_width(), options.max_width)
        return Measurement(w, w)


def number_table(header: Sequence[str], rows: Sequence[Sequence[Any]], *,
                 title: str | None = None, digits: int = TABLE_DIGITS) -> NumberTable:
    """A :class:`NumberTable`; numbers are formatted by :func:`fmt_number`, strings kept."""
    return NumberTable(header, [[c if isinstance(c, str) else fmt_number(c, digits)
                                 for c in r] for r in rows], title=title)


def matrix_table(title: str, M: np.ndarray, rows, cols) -> NumberTable:
    """A titled table of ``M`` with named rows and columns, :data:`TABLE_DIGITS` digits."""
    return number_table([""] + [str(c) for c in cols],
                        [[str(name)] + list(map(float, row))
                         for name, row in zip(rows, M, strict=True)], title=title)


class Progress:
    """What :func:`progress` yields: ``advance()`` after each unit of work."""

    def __init__(self, bar: Any = None, task: Any = None, *, redraw: bool = False) -> None:
        self._bar, self._task, self._redraw = bar, task, redraw

    @property
    def shown(self) -> bool:
        """Whether a progress bar is on the terminal."""
        return self._bar is not None

    def advance(self, steps: float = 1, *, description: str | None = None) -> None:
        """Count ``steps`` more units done (and optionally say what runs now)."""
        if self._bar is not None:
            kw = {} if description is None else {"description": description}
            self._bar.update(self._task, advance=steps, refresh=self._redraw, **kw)

    def update(self, *, done: float | None = None, total: float | None = None,
               description: str | None = None) -> None:
        """Set the units done, the total or the description."""
        if self._bar is not None:
            kw: dict[str, Any] = {}
            if done is not None:
                kw["completed"] = done
            if total is not None:
                kw["total"] = total
            if description is not None:
                kw["description"] = description
            self._bar.update(self._task, refresh=self._redraw, **kw)

    def callback(self, done: int, total: int) -> None:
        """A ``progress(done, total)`` callback for the library's long functions."""
        self.update(done=done, total=total)


@contextlib.contextmanager
def progress(description: str, *, total: float | None = None,
             quiet: bool = False, auto_refresh: bool = True) -> Iterator[Progress]:
    """A rich progress bar on stderr for work that can take more than a couple of seconds.

    Shown only when stderr is a terminal and ``quiet`` is false (pass the
    command's ``--json``): piped or in ``--json`` nothing is printed. The bar
    is transient: it disappears when the work ends.

    Parameters
    ----------
    description : str
        What runs ("robustness study").
    total : float, optional
        Units of work; None shows a spinner and the elapsed time only.
    quiet : bool
        Never show anything.
    auto_refresh : bool
        Redraw from rich's own thread ten times a second (the default). False: redraw
        only when the work reports (``advance``, ``update``), for a real-time loop
        that reports in the slack after a sample, so that no redraw (about 1 ms of
        rendering) lands in the middle of one.

    Examples
    --------
    >>> from deadbeat._cli.common import progress
    >>> with progress("work", total=3, quiet=True) as bar:
    ...     for _ in range(3):
    ...         bar.advance()
    >>> bar.shown
    False
    """
    if quiet or not err_console.is_terminal:
        yield Progress()
        return
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        SpinnerColumn,
        TextColumn,
        TimeElapsedColumn,
    )
    from rich.progress import Progress as RichProgress

    columns = [SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
               MofNCompleteColumn(), TimeElapsedColumn()]
    with RichProgress(*columns, console=err_console, transient=True,
                      auto_refresh=auto_refresh) as bar:
        yield Progress(bar, bar.add_task(description, total=total), redraw=not auto_refresh)


def trajectory_json(states: np.ndarray, commands: np.ndarray, dt: float,
                    statuses: Sequence[str] | None = None) -> dict[str, Any]:
    """A trajectory for ``--json --trajectory``: ``time``, ``states``, ``commands``, ``statuses``.

    ``states`` has one row per step ``k = 0 .. K``, ``commands`` one per step
    ``k = 0 .. K-1`` (the command applied from ``x(k)``), ``time`` is ``k dt``.
    """
    X = np.asarray(states, dtype=float)
    out: dict[str, Any] = {"time": (np.arange(X.shape[0]) * float(dt)).tolist(),
                           "states": X, "commands": np.asarray(commands, dtype=float)}
    if statuses is not None:
        out["statuses"] = [str(v) for v in statuses]
    return out


def write_trajectory_csv(path: str | Path, runs: Sequence[Sequence[Any]], *, dt: float,
                         state_names: Sequence[str], input_names: Sequence[str],
                         force: bool = False, meta: Mapping[str, Any] | None = None) -> Path:
    """Write trajectories as CSV: ``[run,] step, time, <states>, <commands>[, status]``.

    Parameters
    ----------
    path : path-like
    runs : sequence of (states, commands) or (states, commands, statuses)
        ``states`` ``(K+1, n)``, ``commands`` ``(K, m)`` (the command applied
        from ``x(k)``; the last row has none and its cells are empty),
        ``statuses`` one string per command. Several runs get a ``run``
        column (0, 1, ...), named in the metadata as the log's ``run_column``.
    dt : float
        Sample time, s (``time = k dt``).
    state_names, input_names : sequence of str
        Column names (commands named like a state get a ``u_`` prefix).
    force : bool
        Replace an existing file.
    meta : mapping, optional
        Written first as ``# key: JSON`` lines (after ``dt``, ``states`` and
        ``inputs``), as in a test-run log; ``pandas.read_csv(path,
        comment="#")`` reads the table.

    Floats are written ``repr``-exact (they read back to the same doubles).

    Raises
    ------
    FileExistsError
        ``path`` exists and ``force`` is false.
    OutputPathError
        ``path`` cannot be written.

    Examples
    --------
    >>> import tempfile, os
    >>> from deadbeat._cli.common import write_trajectory_csv
    >>> path = os.path.join(tempfile.mkdtemp(), "run.csv")
    >>> _ = write_trajectory_csv(path, [([[1.0], [0.5]], [[-0.5]], ["ok"])], dt=0.01,
    ...                          state_names=["x"], input_names=["u"])
    >>> print(open(path).read().strip())
    # dt: 0.01
    # states: ["x"]
    # inputs: ["u"]
    step,time,x,u,status
    0,0.0,1.0,-0.5,ok
    1,0.01,0.5,,
    """
    from .._files import write_atomic

    names = [str(n) for n in state_names]
    inputs = [str(n) for n in input_names]
    if set(names) & set(inputs) or {"run", "step", "time", "status"} & set(names + inputs):
        inputs = [f"u_{n}" for n in inputs]
    several = len(runs) > 1
    has_status = any(len(r) > 2 and r[2] is not None for r in runs)
    header = {"dt": float(dt), "states": names, "inputs": inputs, **(meta or {})}
    if several:
        header["run_column"] = "run"
    lines = [f"# {key}: {json.dumps(jsonable(value))}" for key, value in header.items()]
    lines.append(",".join((["run"] if several else []) + ["step", "time", *names, *inputs]
                          + (["status"] if has_status else [])))
    for r, run in enumerate(runs):
        X = np.atleast_2d(np.asarray(run[0], dtype=float))
        U = np.asarray(run[1], dtype=float).reshape(-1, len(inputs)) if len(inputs) else \
            np.zeros((0, 0))
        statuses = run[2] if len(run) > 2 and run[2] is not None else None
        for k in range(X.shape[0]):
            cells = ([str(r)] if several else []) + [str(k), repr(float(k * dt))]
            cells += [repr(float(v)) for v in X[k]]
            cells += ([repr(float(v)) for v in U[k]] if k < U.shape[0] else [""] * len(inputs))
            if has_status:
                cells.append(str(statuses[k]) if statuses is not None and k < len(statuses)
                             else "")
            lines.append(",".join(cells))
    return write_atomic(path, "\n".join(lines) + "\n", force=force)


def emit(data: Mapping[str, Any], human: Callable[[Console], None] | None, as_json: bool) -> None:
    """Print ``data`` as one JSON object, or call ``human(console)`` for the summary."""
    if as_json or human is None:
        sys.stdout.write(json.dumps(jsonable(data)) + "\n")
    else:
        human(console)


F = TypeVar("F", bound=Callable[..., Any])


def _as_option(exc: BaseException, flags: Mapping[str, str]) -> str:
    """The message, with the argument a check named replaced by the option a user typed.

    A library check names its argument (``steps must be at least 1``); where the
    command has an option of that name, the user reads ``--steps must be at least 1``,
    so the command line need not check the same option again.
    """
    text = str(exc)
    name = getattr(exc, "argument", None)
    flag = flags.get(name) if name else None
    if flag and flag.startswith("--") and text.startswith(f"{name} "):
        return flag + text[len(name):]
    return text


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
            err_console.print(f"error: {_as_option(exc, flags)}", markup=False,
                              highlight=False, soft_wrap=True)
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
    """A model argument (JSON, TOML, MATLAB ``.mat`` or built-in name) to a discrete model."""
    if str(spec).lower().endswith(".mat"):
        if dt is not None:
            raise BadInput("--dt applies to an energy model (.toml); a .mat model has its own dt")
        return DiscreteModel.load_mat(spec)
    return load_model(spec, dt=dt)


def save_model(model: DiscreteModel, path: str | Path, *, force: bool = False) -> Path:
    """Write ``model`` as JSON, or as MATLAB ``A, B, dt`` when ``path`` ends in ``.mat``."""
    if str(path).lower().endswith(".mat"):
        return model.save_mat(path, force=force)
    return model.save(path, force=force)


# ----------------------------------------------------------------------------- the parser
def _plain_flags(command: Any, seen: set[int] | None = None) -> None:
    """Help texts that say what to type: a flag is ``--json``, not ``--json <bool>``.

    typer shows every boolean flag's type as ``<bool>``, which reads as if it
    took a value (``--json true``); an argument shows as ``{model}``. Give
    flags an empty type and arguments their upper-case name, once, for the
    whole command tree (the help option included).
    """
    from typer.core import TyperArgument, TyperOption

    seen = set() if seen is None else seen
    if id(command) in seen:
        return
    seen.add(id(command))
    params = list(getattr(command, "params", ()))
    try:
        import typer._click as tclick

        help_option = command.get_help_option(tclick.Context(command))
    except Exception:  # pragma: no cover - the help option is typer's business
        help_option = None
    if help_option is not None:
        params.append(help_option)
    for param in params:
        if isinstance(param, TyperOption) and param.is_flag and param.metavar is None:
            param.metavar = ""
        elif isinstance(param, TyperArgument) and param.metavar is None:
            param.metavar = param.name.upper()
    for sub in getattr(command, "commands", {}).values():
        _plain_flags(sub, seen)


def usage_error_sentence(exc: Any) -> str:
    """The one sentence for a command-line parser error (typer/click ``UsageError``).

    Bad choices say what was expected (``--method must be one of default,
    paper, got 'foo'``) without the validator's ``Value error,`` prefix; every
    message ends by naming the command's ``--help``.
    """
    ctx = getattr(exc, "ctx", None)
    where = ctx.command_path if ctx is not None else "deadbeat"
    param = getattr(exc, "param", None)
    message = exc.format_message() if hasattr(exc, "format_message") else str(exc)
    choices = getattr(getattr(param, "type_descriptor", None), "choices", None)
    if param is not None and choices:
        flag = next((o for o in getattr(param, "opts", ()) if o.startswith("--")), None)
        name = flag or param.name.upper()
        given = re.search(r"'([^']*)' is not one of", message)
        shown = [getattr(c, "value", c) for c in choices]
        message = (f"{name} must be one of {', '.join(map(str, shown))}"
                   + (f", got '{given.group(1)}'" if given else ""))
    message = re.sub(r"\bValue error, ", "", message).strip()
    message = " ".join(message.split())  # one line
    message = message[:1].lower() + message[1:] if message[:2] != message[:2].upper() \
        else message
    return f"{where}: {message.rstrip('.')} (see '{where} --help')"


def _group_class() -> type:
    from typer.core import TyperGroup

    class DeadbeatGroup(TyperGroup):
        """The ``deadbeat`` command group: parser errors as one sentence, plain flag help."""

        def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True,
                 **extra):
            import typer._click as tclick
            from typer._click.exceptions import NoArgsIsHelpError

            _plain_flags(self)
            if not standalone_mode:
                return super().main(args, prog_name, complete_var, standalone_mode, **extra)
            try:
                code = super().main(args, prog_name, complete_var, False, **extra)
            except NoArgsIsHelpError as exc:
                exc.show()
                sys.exit(exc.exit_code)
            except tclick.exceptions.UsageError as exc:
                err_console.print(f"error: {usage_error_sentence(exc)}", markup=False,
                                  highlight=False, soft_wrap=True)
                sys.exit(2)
            except tclick.exceptions.ClickException as exc:
                err_console.print(f"error: {' '.join(exc.format_message().split())}",
                                  markup=False, highlight=False, soft_wrap=True)
                sys.exit(exc.exit_code)
            except typer.Abort:
                err_console.print("aborted", highlight=False)
                sys.exit(1)
            # not standalone, typer returns the exit code of a typer.Exit (None: success)
            sys.exit(code if isinstance(code, int) else 0)

    return DeadbeatGroup


DeadbeatGroup = _group_class()
