"""The test-run log: a CSV file with a metadata header, read by ``identify``.

Format (``docs/log-format.md``)::

    # deadbeat-log/1
    # dt: 0.005
    # inputs: ["dac"]
    # positions: ["motor", "load"]
    # target: [9000, 3000]
    run,motor,load,dac
    0,0,0,448
    0,-12,-3,448
    ...

Metadata lines come first, each ``# key: <JSON value>``; then one header row
of column names; then one data row per sample. Row numbers count data rows
from 0. Row ``k`` holds the measurements taken at sample ``k`` and the command
issued at sample ``k`` (held until sample ``k + 1``), so that
``x(k+1) = A x(k) + B u(k)`` relates rows ``k`` and ``k + 1``.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import IdentificationError
from ._types import (
    MAX_JSON_DEPTH,
    MAX_MODEL_INPUTS,
    MAX_MODEL_STATES,
    check_json_depth,
    read_text_file,
)

__all__ = ["LOG_FORMAT", "TestLog", "read_log", "LogWriter", "MAX_LOG_FILE_BYTES",
           "TIME_COLUMNS", "TIME_STEP_RTOL"]

#: The first line of a log file.
LOG_FORMAT = "deadbeat-log/1"

#: Largest log file read, in bytes: about 3e7 samples of four columns (a day at
#: 5 ms); an identification run has 41. Larger files are refused unread.
MAX_LOG_FILE_BYTES = 2**30

#: Most columns each name-list key may give (the model's limits).
_NAME_LIST_LIMITS = {"inputs": MAX_MODEL_INPUTS, "positions": MAX_MODEL_STATES // 2,
                     "states": MAX_MODEL_STATES}

_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_.-]*\Z")

#: Names of a time column (seconds) from which a log without ``dt`` metadata gets its
#: sample time.
TIME_COLUMNS = ("time", "t", "time_s")
#: Largest relative deviation of one step of a time column from the mean step. A time
#: written with 4 significant digits (1/300 s as 0.003333) is off by 1.5e-4 relative;
#: a log whose steps differ by more is sampled irregularly, and x(k+1) = A x(k) + B u(k)
#: with one A does not describe it.
TIME_STEP_RTOL = 1e-3
#: The name given to pandas' unnamed index column (``DataFrame.to_csv``'s first column).
INDEX_COLUMN = "index"
#: Separators a spreadsheet writes instead of commas, and how to say them.
_OTHER_SEPARATORS = {";": "semicolons (';')", "\t": "tabs"}
_NAME_LIST_KEYS = ("inputs", "positions", "states")


def _where(source: str | None) -> str:
    return f"{source}: " if source else ""


def _check_meta(meta: Mapping[str, Any], columns: Sequence[str], source: str | None) -> None:
    """The keys ``identify`` reads must have the right types and name existing columns."""
    where = _where(source)
    for key in _NAME_LIST_KEYS:
        if key not in meta:
            continue
        value = meta[key]
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value) or not value:
            raise IdentificationError(
                f"{where}field '{key}': expected a non-empty JSON list of column names, "
                f"got {_shown(meta[key])}"
            )
        if len(value) > _NAME_LIST_LIMITS[key]:
            raise IdentificationError(
                f"{where}field '{key}': {len(value)} columns named; a model has at most "
                f"{_NAME_LIST_LIMITS[key]} {key} (MAX_MODEL_STATES {MAX_MODEL_STATES}, "
                f"MAX_MODEL_INPUTS {MAX_MODEL_INPUTS})"
            )
        missing = [v for v in value if v not in columns]
        if missing:
            raise IdentificationError(
                f"{where}field '{key}': no column named {_listed(missing)} "
                f"(columns: {_listed(columns)})"
            )
    if "dt" in meta:
        dt = meta["dt"]
        ok = isinstance(dt, (int, float)) and not isinstance(dt, bool)
        if not ok or not math.isfinite(dt) or dt <= 0:
            raise IdentificationError(
                f"{where}field 'dt': expected a positive number of seconds, got {_shown(dt)}"
            )
    if "target" in meta:
        target = meta["target"]
        entries = target if isinstance(target, list) else [target]
        if not entries or not all(_is_real(v) for v in entries):
            raise IdentificationError(
                f"{where}field 'target': expected a JSON list of numbers (one per position or "
                f"per state), got {_shown(target)}"
            )
    if "run_column" in meta and (not isinstance(meta["run_column"], str)
                                 or meta["run_column"] not in columns):
        raise IdentificationError(
            f"{where}field 'run_column': no column named {_shown(meta['run_column'])} "
            f"(columns: {_listed(columns)})"
        )


def _is_real(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _shown(value: Any, limit: int = 80) -> str:
    """A JSON value for an error message, cut to ``limit`` characters."""
    try:
        text = json.dumps(value)
    except (TypeError, ValueError, RecursionError):
        text = repr(value)
    return text if len(text) <= limit else f"{text[:limit - 20]}...({len(text)} characters)"


def _listed(names: Sequence[str], limit: int = 20) -> str:
    """Names for an error message: at most ``limit`` of them, then how many in all."""
    names = list(names)
    if len(names) <= limit:
        return ", ".join(names)
    return ", ".join(names[:limit]) + f", ... ({len(names)} in all)"


@dataclass(frozen=True, eq=False)
class TestLog:
    """A test run as recorded: named columns of samples plus metadata.

    Parameters
    ----------
    columns : sequence of str
        Column names, distinct.
    data : (rows, columns) array_like
        One row per sample; row numbers count from 0.
    meta : mapping, optional
        What the run was: ``dt`` (s), ``inputs`` (command columns),
        ``positions`` (measured positions; ``identify`` differences them) or
        ``states`` (all states as columns), ``target`` (aim point),
        ``run_column``, and anything else (rig, operator, date).
    source : str, optional
        Where the log came from (a file name), used in error messages.

    Examples
    --------
    >>> from deadbeat.models import TestLog
    >>> log = TestLog(["x", "u"], [[0, 1], [1, 0]], {"inputs": ["u"], "states": ["x"]})
    >>> log.column("x").tolist()
    [0.0, 1.0]
    """

    __test__ = False  # not a pytest test class, despite the name

    columns: tuple[str, ...]
    data: np.ndarray
    meta: Mapping[str, Any] = field(default_factory=dict)
    source: str | None = None

    def __post_init__(self) -> None:
        columns = tuple(str(c) for c in self.columns)
        where = _where(self.source)
        if not columns:
            raise IdentificationError(f"{where}a log needs at least one column")
        dupes = sorted({c for c in columns if columns.count(c) > 1})
        if dupes:
            raise IdentificationError(f"{where}column names must be distinct, got {dupes} twice")
        data = np.array(self.data, dtype=float)
        if data.ndim == 1 and data.size == 0:
            data = data.reshape(0, len(columns))
        if data.ndim != 2 or data.shape[1] != len(columns):
            raise IdentificationError(
                f"{where}data must have {len(columns)} column(s) ({', '.join(columns)}), "
                f"got shape {data.shape}"
            )
        data.setflags(write=False)
        meta = dict(self.meta)
        _check_meta(meta, columns, self.source)
        object.__setattr__(self, "columns", columns)
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "meta", meta)

    @property
    def rows(self) -> int:
        """Number of data rows."""
        return self.data.shape[0]

    def index(self, name: str) -> int:
        """Position of column ``name``; an unknown name is an :class:`IdentificationError`."""
        try:
            return self.columns.index(name)
        except ValueError:
            names = ", ".join(self.columns)
            raise IdentificationError(
                f"{_where(self.source)}no column named '{name}' (columns: {names})"
            ) from None

    def column(self, name: str) -> np.ndarray:
        """The samples of one column (a read-only view)."""
        return self.data[:, self.index(name)]

    def select(self, names: Sequence[str]) -> np.ndarray:
        """The samples of several columns, ``(rows, len(names))``."""
        return self.data[:, [self.index(n) for n in names]]

    def write(self, path: str | os.PathLike, *, force: bool = False) -> Path:
        """Write the log in the CSV format (atomically; an existing file needs ``force``)."""
        from .._files import write_atomic

        buf = io.StringIO()
        buf.write(_header_text(self.columns, self.meta))
        for row in self.data:
            buf.write(_row_text(row))
        return write_atomic(path, buf.getvalue(), force=force)


def _format_value(value: float) -> str:
    v = float(value)
    if math.isfinite(v) and v.is_integer() and abs(v) < 2**53:
        return str(int(v))
    return repr(v)  # shortest text that reads back to the same double; 'nan', 'inf'


def _row_text(row: Iterable[float]) -> str:
    return ",".join(_format_value(v) for v in row) + "\n"


def _header_text(columns: Sequence[str], meta: Mapping[str, Any]) -> str:
    from ._types import _jsonable

    lines = [f"# {LOG_FORMAT}"]
    for key, value in meta.items():
        key = str(key)
        if not _KEY.match(key):
            raise IdentificationError(
                f"log metadata key {key!r} must be a name (letters, digits, _ . -)"
            )
        lines.append(f"# {key}: {json.dumps(_jsonable(value))}")
    for name in columns:
        if not name or any(ch in name for ch in ",\n\r\"#") or name != name.strip():
            raise IdentificationError(
                f"log column name {name!r} must be non-empty, without commas, quotes, '#', "
                "line breaks or surrounding spaces"
            )
    lines.append(",".join(columns))
    return "\n".join(lines) + "\n"


def read_log(path: str | os.PathLike) -> TestLog:
    """Read a test-run log (``docs/log-format.md``).

    A plain CSV file with a header row and no metadata reads too (then the
    columns to use are named by the caller). An empty cell reads as NaN (a
    sample that is missing), which ``identify`` reports by row number.

    A file written by ``pandas.DataFrame.to_csv`` reads as it is: its unnamed
    first column (the index) is dropped when it holds the row numbers 0..N-1
    and kept as column ``index`` otherwise. Without ``dt`` metadata, a column
    named ``time`` (or ``t``, ``time_s``), in seconds and evenly spaced within
    :data:`TIME_STEP_RTOL`, gives the sample time (``meta['dt']``, and
    ``meta['time_column']`` names the column).

    Parameters
    ----------
    path : path-like

    Returns
    -------
    TestLog

    Raises
    ------
    IdentificationError
        The file cannot be read, has another format version, a metadata line is
        not ``# key: <JSON>``, a row has the wrong number of fields, or a field
        is not a number (the message names the file, the row and the column).
        A final row cut short (a run that stopped while writing) is dropped
        with a warning instead.

    Examples
    --------
    >>> import tempfile, os
    >>> from deadbeat.models import LogWriter, read_log
    >>> path = os.path.join(tempfile.mkdtemp(), "run.csv")
    >>> with LogWriter(path, ["x", "u"], {"dt": 0.01, "inputs": ["u"]}) as log:
    ...     log.append([0.0, 1.0])
    ...     log.append([0.5, -1.0])
    >>> read_log(path).column("u").tolist()
    [1.0, -1.0]
    """
    path = Path(path)
    source = str(path)
    text = read_text_file(path, IdentificationError, "log", limit=MAX_LOG_FILE_BYTES)
    return _parse(text, source)


def _parse(text: str, source: str) -> TestLog:
    lines = text.splitlines(keepends=True)
    meta: dict[str, Any] = {}
    written_by_logwriter = False
    i = 0
    while i < len(lines) and (lines[i].startswith("#") or not lines[i].strip()):
        raw = lines[i]
        line = raw[1:].strip() if raw.startswith("#") else ""
        i += 1
        if not line:
            continue
        if line.startswith("deadbeat-log/"):
            if line != LOG_FORMAT:
                raise IdentificationError(
                    f"{source}, line {i}: expected the format '{LOG_FORMAT}', got '{line}'"
                )
            written_by_logwriter = True
            continue
        key, sep, value = line.partition(":")
        key = key.strip()
        if not sep or not _KEY.match(key):
            raise IdentificationError(
                f"{source}, line {i}: expected a metadata line '# key: <JSON value>', got {raw!r}"
            )
        try:
            meta[key] = json.loads(value)
        except json.JSONDecodeError as exc:
            raise IdentificationError(
                f"{source}, line {i}: field '{key}': expected a JSON value, got "
                f"{_shown(value.strip())} ({exc.msg})"
            ) from None
        except RecursionError:
            raise IdentificationError(
                f"{source}, line {i}: field '{key}': JSON nested deeper than Python can read "
                f"(at most {MAX_JSON_DEPTH} levels are accepted)"
            ) from None
        deep = check_json_depth(meta[key])
        if deep is not None:
            raise IdentificationError(
                f"{source}, line {i}: field '{key}': JSON nested deeper than {MAX_JSON_DEPTH} "
                f"levels (at {deep[:60]})"
            )
    if i >= len(lines):
        raise IdentificationError(f"{source}: expected a header row of column names, got none")
    header_text = lines[i].rstrip("\r\n")
    for sep, said in _OTHER_SEPARATORS.items():
        if sep in header_text and header_text.count(sep) >= header_text.count(","):
            raise IdentificationError(
                f"{source}, line {i + 1}: the columns are separated by {said}, as a spreadsheet "
                "set to a decimal-comma language writes them; deadbeat reads comma-separated "
                "values with '.' decimals: save the file as CSV with ',' between columns "
                f"(header read: {header_text[:60]!r})"
            )
    columns = [c.strip() for c in header_text.split(",")]
    pandas_index = len(columns) > 1 and not columns[0] and all(columns[1:])
    if pandas_index:  # DataFrame.to_csv writes its index first, under an empty name
        columns[0] = INDEX_COLUMN if INDEX_COLUMN not in columns else "_" + INDEX_COLUMN
    if any(not c for c in columns):
        raise IdentificationError(
            f"{source}, line {i + 1}: header row has an empty column name: {lines[i].strip()!r}"
        )
    header_line = i + 1
    body = lines[i + 1 :]
    while body and not body[-1].strip():
        body.pop()
    ncol = len(columns)
    # A run that stopped while writing may leave its last row incomplete. LogWriter ends
    # every row with a newline; other CSV writers may not, so there only a short row counts.
    last_cut = bool(body) and not body[-1].endswith("\n")
    if last_cut and (written_by_logwriter or body[-1].count(",") + 1 != ncol):
        warnings.warn(
            f"{source}: dropped the incomplete last row (data row {len(body) - 1}: "
            f"{body[-1].strip()!r}); the run stopped while writing it",
            stacklevel=3,
        )
        body.pop()
    data = _parse_rows(body, columns, source, header_line)
    if pandas_index and data.shape[0] and np.array_equal(data[:, 0], np.arange(data.shape[0])):
        # row numbers 0, 1, ... carry nothing: drop them (any other index is kept as a column)
        columns, data = columns[1:], data[:, 1:]
        meta.setdefault("index_column", "dropped: pandas row numbers 0..N-1")
    if "dt" not in meta:
        _dt_from_time_column(meta, columns, data, source)
    return TestLog(tuple(columns), data, meta, source=source)


def _dt_from_time_column(meta: dict[str, Any], columns: Sequence[str], data: np.ndarray,
                         source: str) -> None:
    """Set ``meta['dt']`` from a uniform time column (seconds), if the log has one.

    Raises
    ------
    IdentificationError
        The time column is not finite, not increasing, or not uniform within
        :data:`TIME_STEP_RTOL` (the message names the first bad row).
    """
    name = next((c for c in TIME_COLUMNS if c in columns), None)
    if name is None or data.shape[0] < 2:
        return
    t = data[:, list(columns).index(name)]
    where = f"{source}, column '{name}'"
    if not np.all(np.isfinite(t)):
        bad = int(np.nonzero(~np.isfinite(t))[0][0])
        raise IdentificationError(f"{where}: the time at data row {bad} is not a number; "
                                  "the sample time is read from this column (no 'dt' metadata)")
    steps = np.diff(t)
    dt = float((t[-1] - t[0]) / (t.size - 1))
    if not dt > 0 or np.any(steps <= 0):
        bad = int(np.nonzero(steps <= 0)[0][0]) + 1 if np.any(steps <= 0) else 1
        raise IdentificationError(f"{where}: time must increase from row to row, but data row "
                                  f"{bad} is at {t[bad]!r} s after {t[bad - 1]!r} s")
    off = np.abs(steps - dt) > TIME_STEP_RTOL * dt
    if np.any(off):
        bad = int(np.nonzero(off)[0][0]) + 1
        raise IdentificationError(
            f"{where}: the samples are not evenly spaced: data row {bad} comes "
            f"{steps[bad - 1]:.6g} s after the one before, the mean step is {dt:.6g} s "
            f"(allowed: within {TIME_STEP_RTOL:g} of it, TIME_STEP_RTOL); identification "
            "needs one sample time: resample the log, or give dt"
        )
    meta["dt"] = dt
    meta["time_column"] = name


def _parse_rows(body: list[str], columns: list[str], source: str, header_line: int) -> np.ndarray:
    ncol = len(columns)
    if not body:
        return np.empty((0, ncol))
    try:
        data = np.loadtxt(
            io.StringIO("".join(body)), delimiter=",", dtype=float, comments=None, ndmin=2,
            converters=None,
        )
        if data.shape[1] == ncol and data.shape[0] == len(body):
            return data
    except ValueError:
        pass
    # Slow path: find the first bad row and say exactly what is wrong with it.
    data = np.empty((len(body), ncol))
    for r, line in enumerate(body):
        fields = line.rstrip("\r\n").split(",")
        where = f"{source}, data row {r} (line {header_line + 1 + r})"
        if len(fields) != ncol:
            raise IdentificationError(
                f"{where}: expected {ncol} fields ({', '.join(columns)}), got {len(fields)}"
            )
        for c, value in enumerate(fields):
            value = value.strip()
            if not value:
                data[r, c] = math.nan
                continue
            try:
                data[r, c] = float(value)
            except ValueError:
                raise IdentificationError(
                    f"{where}, column '{columns[c]}': expected a number, got {value!r}"
                ) from None
    return data


class LogWriter:
    """Write a test-run log one sample at a time, flushing every row.

    A context manager: the header (format line, metadata, column names) is
    written on entry, each :meth:`append` writes one CSV row and flushes it to
    the operating system, so a run that fails keeps every sample logged up to
    the failure. The file is opened exclusively: an existing file is an error
    unless ``force``.

    Parameters
    ----------
    path : path-like
        The log file.
    columns : sequence of str
        Column names (no commas, quotes, ``#`` or line breaks).
    meta : mapping
        Metadata written as ``# key: <JSON>`` lines (``dt``, ``inputs``,
        ``positions`` or ``states``, ``target``, ...).
    force : bool, optional
        Replace an existing file.
    sync : bool, optional
        Also ``fsync`` after every row (survives a power cut, costs a disk
        write per sample). Default off: flushing survives a crash of the program.

    Examples
    --------
    >>> import tempfile, os
    >>> from deadbeat.models import LogWriter
    >>> path = os.path.join(tempfile.mkdtemp(), "run.csv")
    >>> with LogWriter(path, ["motor", "load", "dac"], {"dt": 0.005}) as log:
    ...     log.append([0, 0, 448])
    >>> log.rows
    1
    """

    def __init__(
        self,
        path: str | os.PathLike,
        columns: Sequence[str],
        meta: Mapping[str, Any] | None = None,
        *,
        force: bool = False,
        sync: bool = False,
    ) -> None:
        self.path = Path(path)
        self.columns = tuple(str(c) for c in columns)
        self.meta = dict(meta or {})
        self.force = force
        self.sync = sync
        self.rows = 0
        if not self.columns:
            raise IdentificationError(f"{self.path}: a log needs at least one column")
        dupes = sorted({c for c in self.columns if self.columns.count(c) > 1})
        if dupes:
            raise IdentificationError(f"{self.path}: column names must be distinct, got {dupes}")
        _check_meta(self.meta, self.columns, str(self.path))
        self._header = _header_text(self.columns, self.meta)  # validates names and keys
        self._fh: io.TextIOWrapper | None = None

    def open(self) -> LogWriter:
        """Create the file and write the header (``with`` does this for you).

        Raises
        ------
        FileExistsError
            The file exists and ``force`` is false.
        OutputPathError
            The file cannot be created there (the message names it).
        """
        if self._fh is not None:
            return self
        from .._files import output_error

        if self.path.exists() and not self.force:
            raise FileExistsError(f"{self.path} exists; pass --force to overwrite it")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "w" if self.force else "x", encoding="utf-8",
                            newline="\n")
            self._fh.write(self._header)
            self._flush()
        except FileExistsError:
            raise FileExistsError(f"{self.path} exists; pass --force to overwrite it") from None
        except OSError as exc:
            if self._fh is not None:
                self._fh.close()
                self._fh = None
            raise output_error(self.path, exc) from None
        return self

    def _flush(self) -> None:
        assert self._fh is not None
        self._fh.flush()
        if self.sync:
            os.fsync(self._fh.fileno())

    def append(self, row: Sequence[float]) -> None:
        """Write one sample (one value per column) and flush it.

        Raises
        ------
        IdentificationError
            The row has the wrong number of values, or a value is not a number.
        """
        if self._fh is None:
            raise RuntimeError(f"{self.path}: LogWriter is not open (use it in a 'with' block)")
        values = list(row)
        if len(values) != len(self.columns):
            raise IdentificationError(
                f"{self.path}: data row {self.rows}: expected {len(self.columns)} values "
                f"({', '.join(self.columns)}), got {len(values)}"
            )
        try:
            text = _row_text(values)
        except (TypeError, ValueError):
            raise IdentificationError(
                f"{self.path}: data row {self.rows}: expected numbers, got {values!r}"
            ) from None
        self._fh.write(text)
        self._flush()
        self.rows += 1

    def extend(self, rows: Iterable[Sequence[float]]) -> None:
        """Append several rows."""
        for row in rows:
            self.append(row)

    def close(self) -> None:
        """Flush and close the file (idempotent)."""
        if self._fh is not None:
            self._flush()
            self._fh.close()
            self._fh = None

    def __enter__(self) -> LogWriter:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()
