"""Identification data: a log or arrays to runs of states and inputs.

Column names and the sample time come from the log's metadata or the arguments;
the inputs are clipped at the actuator's limit when one is known (the log's
``umax``: the torque the plant received, not the command the program wrote);
positions are differenced into states (``p(k) - p(k-1)``); the aim point is
subtracted for error coordinates. Bad data are named: not finite (row numbers),
a run that comes back, missing names; rows that repeat the row before while
the plant moves are collected for a warning.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import IdentificationError
from ._log import TestLog, read_log

__all__: list[str] = []

@dataclass(frozen=True)
class _Run:
    X: np.ndarray  # (T, n) states
    U: np.ndarray  # (T, m) inputs; U[k] acts from sample k to k + 1
    rows: np.ndarray  # (T,) data-row number of each state sample
    raw: np.ndarray  # (T_raw, ncols) the logged position (or state) columns of the run
    raw_rows: np.ndarray  # (T_raw,) their data-row numbers (raw_rows[-T:] == rows)
    Uraw: np.ndarray  # (T_raw, m) the inputs of every raw row (clipped at umax)


@dataclass(frozen=True)
class _Data:
    runs: tuple[_Run, ...]
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    npos: int  # > 0: states are npos positions followed by their npos differences
    dt: float
    target: np.ndarray | None
    source: str
    meta: dict[str, Any]
    umax: np.ndarray | None = None  # the actuator limit the inputs were clipped at
    clipped: int = 0  # input samples clipped
    duplicates: tuple[int, ...] = ()  # rows that repeat the row before while moving
    late: tuple[int, ...] = ()  # rows sampled late (left out, their runs split there)


def _names_arg(value: Any, what: str) -> list[str] | None:
    if value is None:
        return None
    if isinstance(value, str):
        value = [v.strip() for v in value.split(",") if v.strip()]
    names = [str(v) for v in value]
    if not names:
        raise IdentificationError(f"{what} must name at least one column")
    if len(set(names)) != len(names):
        raise IdentificationError(f"{what} must be distinct, got {names}")
    return names


def _split_runs(log: TestLog, run_column: str | None) -> list[np.ndarray]:
    """Row numbers of each run (contiguous blocks of one value of the run column)."""
    if run_column is None:
        return [np.arange(log.rows)]
    ids = log.column(run_column)
    bad = np.flatnonzero(~np.isfinite(ids))
    if bad.size:
        raise IdentificationError(
            f"{log.source or 'log'}: run column '{run_column}' is not finite in data row(s) "
            f"{_row_list(bad)}"
        )
    starts = np.r_[0, np.flatnonzero(np.diff(ids) != 0) + 1]
    ends = np.r_[starts[1:], log.rows]
    seen: dict[float, int] = {}
    for s in starts:
        value = float(ids[s])
        if value in seen:
            raise IdentificationError(
                f"{log.source or 'log'}: run column '{run_column}': run {value:g} comes back at "
                f"data row {s} after other runs (first seen at row {seen[value]}); the rows of "
                "a run must be consecutive"
            )
        seen[value] = int(s)
    return [np.arange(s, e) for s, e in zip(starts, ends, strict=True)]


#: The log column a rig's sample loop sets where a sample was taken after the board's tick
#: (the host was busy): the previous command was held for more than one period.
LATE_COLUMN = "late"


def _late_rows(log: TestLog) -> np.ndarray:
    """Data rows the log marks late (none if it has no ``late`` column)."""
    if LATE_COLUMN not in log.columns:
        return np.zeros(0, dtype=int)
    flags = log.column(LATE_COLUMN)
    bad = np.flatnonzero(~np.isin(flags, (0.0, 1.0)))
    if bad.size:
        raise IdentificationError(
            f"{log.source or 'log'}: column '{LATE_COLUMN}' must be 0 or 1 (a rig's sample "
            f"loop writes it), got {float(flags[bad[0]])!r} in data row(s) {_row_list(bad)}")
    return np.flatnonzero(flags == 1.0)


def _split_at(blocks: list[np.ndarray], late: np.ndarray) -> list[np.ndarray]:
    """The runs with every late row left out and each run split there.

    A late row ``k`` held the command ``u(k-1)`` for more than one period and
    ``u(k)`` for less: neither transition into it nor out of it is the model's
    (and with differenced positions the state after it spans the late interval:
    that run starts one row later, as every run's first row does).
    """
    late_set = set(int(r) for r in late)
    out = []
    for rows in blocks:
        cut = [i for i, r in enumerate(rows) if int(r) in late_set]
        start = 0
        for i in cut + [len(rows)]:
            if i > start:
                out.append(rows[start:i])
            start = i + 1
    return out


def _row_list(rows: Sequence[int] | np.ndarray, limit: int = 12) -> str:
    rows = [int(r) for r in rows]
    text = ", ".join(str(r) for r in rows[:limit])
    return text + (f", ... ({len(rows)} rows)" if len(rows) > limit else "")


def _prepare(
    data: Any,
    *,
    inputs: Any,
    positions: Any,
    states: Any,
    dt: float | None,
    run_column: str | None,
    target: Any,
    umax: Any = None,
) -> _Data:
    inputs_n = _names_arg(inputs, "inputs")
    positions_n = _names_arg(positions, "positions")
    states_n = _names_arg(states, "states")
    if positions_n is not None and states_n is not None:
        raise IdentificationError("give positions (states are positions and their differences) "
                                  "or states (every state a column), not both")

    if isinstance(data, (str, os.PathLike)):
        data = read_log(data)
    if isinstance(data, TestLog):
        log = data
        source = log.source or "log"
        meta = dict(log.meta)
        if inputs_n is None:
            inputs_n = _names_arg(meta.get("inputs"), "inputs")
        if positions_n is None and states_n is None:
            positions_n = _names_arg(meta.get("positions"), "positions")
            states_n = _names_arg(meta.get("states"), "states")
            if positions_n is not None and states_n is not None:
                raise IdentificationError(f"{source}: the metadata name both 'positions' and "
                                          "'states'; give one of them")
        if inputs_n is None:
            raise IdentificationError(
                f"{source}: which columns are the inputs? The log's metadata have no 'inputs'; "
                f"name them (inputs=..., --inputs; columns: {', '.join(log.columns)})"
            )
        if positions_n is None and states_n is None:
            raise IdentificationError(
                f"{source}: which columns are the states? The log's metadata have neither "
                "'positions' nor 'states'; name them (positions=... / --positions, or "
                f"states=... / --states; columns: {', '.join(log.columns)})"
            )
        if run_column is None:
            run_column = meta.get("run_column")
        xcols = positions_n if positions_n is not None else states_n
        overlap = sorted(set(xcols) & set(inputs_n))
        if overlap:
            raise IdentificationError(f"{source}: column(s) {overlap} named as state and input")
        if run_column is not None and run_column in set(xcols) | set(inputs_n):
            raise IdentificationError(f"{source}: run column '{run_column}' is also a state "
                                      "or an input")
        Xall = log.select(xcols)
        Uall = log.select(inputs_n)
        row_blocks = _split_runs(log, run_column)
        late_rows = _late_rows(log)
        if late_rows.size:
            row_blocks = _split_at(row_blocks, late_rows)
        blocks = [(Xall[r], Uall[r], r) for r in row_blocks]
        if dt is None:
            dt = meta.get("dt")
    else:
        source = "data"
        meta = {}
        late_rows = np.zeros(0, dtype=int)
        if run_column is not None:
            raise IdentificationError("run_column applies to a log; give arrays as a list of "
                                      "(X, U) runs instead")
        if isinstance(data, tuple) and len(data) == 2 and not isinstance(data[0], tuple):
            data = [data]
        try:
            pairs = [(np.asarray(X, dtype=float), np.asarray(U, dtype=float)) for X, U in data]
        except (TypeError, ValueError):
            raise IdentificationError(
                "data must be a TestLog, a log file, an (X, U) pair of arrays, or a list of "
                "(X, U) runs"
            ) from None
        blocks = []
        offset = 0
        for i, (X, U) in enumerate(pairs):
            X = X.reshape(-1, 1) if X.ndim == 1 else X
            if U.ndim == 1:
                U = U.reshape(-1, 1)
            if X.ndim != 2 or U.ndim != 2:
                raise IdentificationError(f"run {i}: X and U must be 2-D (samples x columns)")
            if U.shape[0] == X.shape[0] - 1:  # the last sample's input is not needed
                U = np.vstack([U, np.full((1, U.shape[1]), np.nan)])
            if U.shape[0] != X.shape[0]:
                raise IdentificationError(
                    f"run {i}: U must have one row per sample of X ({X.shape[0]}) or one less, "
                    f"got {U.shape[0]}"
                )
            blocks.append((X, U, np.arange(offset, offset + X.shape[0])))
            offset += X.shape[0]
        if not blocks:
            raise IdentificationError("no runs given")
        ncol = {b[0].shape[1] for b in blocks}
        mcol = {b[1].shape[1] for b in blocks}
        if len(ncol) != 1 or len(mcol) != 1:
            raise IdentificationError(
                f"every run must have the same columns; got state columns {sorted(ncol)}, "
                f"input columns {sorted(mcol)}"
            )
        nx, nu = ncol.pop(), mcol.pop()
        xcols = positions_n if positions_n is not None else states_n
        if xcols is None:
            xcols = [f"x{i + 1}" for i in range(nx)]
            states_n = xcols
        if len(xcols) != nx:
            kind = "positions" if positions_n is not None else "states"
            raise IdentificationError(f"{kind} names {len(xcols)} columns, X has {nx}")
        if inputs_n is None:
            inputs_n = [f"u{i + 1}" for i in range(nu)]
        if len(inputs_n) != nu:
            raise IdentificationError(f"inputs names {len(inputs_n)} columns, U has {nu}")

    if dt is None:
        raise IdentificationError(
            f"{source}: the sample time is not known: the log's metadata have no 'dt'; give "
            "dt=... (--dt)"
        )
    try:
        dt = float(dt)
    except (TypeError, ValueError):
        raise IdentificationError(f"{source}: dt must be a number of seconds, got {dt!r}") from None
    if not np.isfinite(dt) or dt <= 0:
        raise IdentificationError(f"{source}: dt must be a positive number of seconds, got {dt}")

    # Non-finite values in the cells that are used (the last input of a run is not).
    bad_rows: set[int] = set()
    bad_cols: set[str] = set()
    for X, U, rows in blocks:
        with np.errstate(over="ignore", invalid="ignore"):  # a finite sum: all finite (fast)
            if np.isfinite(np.sum(X)) and np.isfinite(np.sum(U[:-1])):
                continue
        bx = ~np.isfinite(X)
        bu = ~np.isfinite(U[:-1]) if U.shape[0] else np.zeros((0, U.shape[1]), bool)
        for b, names, rr in ((bx, xcols, rows), (bu, inputs_n, rows[:-1])):
            r, c = np.nonzero(b)
            bad_rows.update(int(v) for v in rr[r])
            bad_cols.update(names[j] for j in np.unique(c))
    if bad_rows:
        raise IdentificationError(
            f"{source}: values are not finite (NaN, inf or empty) in data row(s) "
            f"{_row_list(sorted(bad_rows))} (column(s) {', '.join(sorted(bad_cols))}); "
            "remove or repair those rows, or split the log into runs around them"
        )

    npos = len(xcols) if positions_n is not None else 0
    if npos:
        state_names = tuple(xcols) + tuple(f"{p}_diff" for p in xcols)
    else:
        state_names = tuple(xcols)
    n = len(state_names)

    # Aim point: subtract it (identification in error coordinates).
    tvec = None
    if target is not None:
        if isinstance(target, str):
            if target != "log":
                raise IdentificationError(f"target must be numbers or 'log', got {target!r}")
            if "target" not in meta:
                raise IdentificationError(f"{source}: target 'log' asked for, but the log's "
                                          "metadata have no 'target'")
            target = meta["target"]
        try:
            tvec = np.asarray(target, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise IdentificationError(f"{source}: target must be numbers, got {target!r}") from None
        if tvec.size == npos and npos:
            tvec = np.r_[tvec, np.zeros(npos)]
        if tvec.size != n:
            want = f"{npos} (one per position) or {n}" if npos else f"{n} (one per state)"
            raise IdentificationError(f"{source}: target must have {want} numbers, got {tvec.size}")
        if not np.all(np.isfinite(tvec)):
            raise IdentificationError(f"{source}: target must be finite, got {tvec.tolist()}")

    limits = _limits(umax, meta, len(inputs_n), source)
    clipped = 0
    duplicates: list[int] = []
    runs = []
    for X, U, rows in blocks:
        if limits is not None:
            used = U[:-1]  # the last input of a run is not used (and may be missing)
            # counted where an equation uses it (not the first row's with differences)
            clipped += int(np.count_nonzero(np.abs(used[1 if npos else 0:]) > limits))
            U = np.r_[np.clip(used, -limits, limits), U[-1:]]
        duplicates += _repeated_rows(X, U, rows)
        if npos and X.shape[0] < 1:
            continue
        runs.append(_make_run(X, U, rows, npos, tvec))
    return _Data(tuple(runs), state_names, tuple(inputs_n), npos, dt, tvec, source, meta,
                 limits, clipped, tuple(duplicates), tuple(int(r) for r in late_rows))


def _make_run(raw: np.ndarray, Uraw: np.ndarray, raw_rows: np.ndarray, npos: int,
              tvec: np.ndarray | None) -> _Run:
    """A run's states from its logged columns: positions differenced when ``npos``."""
    X, U, rows = raw, Uraw, raw_rows
    if npos:
        Xs = np.hstack([X[1:], X[1:] - X[:-1]])
        U, rows = U[1:], rows[1:]
    else:
        Xs = X
    if tvec is not None:
        Xs = Xs - tvec
    return _Run(np.ascontiguousarray(Xs), np.ascontiguousarray(U), rows, raw, raw_rows, Uraw)


def _repaired(d: _Data, cells) -> _Data:
    """``d`` with the errors of ``cells`` (row, "state"|"input", column, error) removed."""
    if not cells:
        return d
    runs = []
    for run in d.runs:
        raw, Uraw = run.raw.copy(), run.Uraw.copy()
        first = int(run.raw_rows[0]) if run.raw_rows.size else 0
        for row, kind, col, delta in cells:
            i = row - first
            if 0 <= i < raw.shape[0] and run.raw_rows[i] == row:
                if kind == "state":
                    raw[i, col] -= delta
                else:
                    Uraw[i, col] -= delta
        runs.append(_make_run(raw, Uraw, run.raw_rows, d.npos, d.target))
    return dataclasses.replace(d, runs=tuple(runs))


def _limits(umax: Any, meta: Mapping[str, Any], m: int, source: str) -> np.ndarray | None:
    """The actuator limit, one per input: ``umax`` if given, else the log's ``umax``."""
    where = "umax"
    if umax is None:
        umax = meta.get("umax")
        where = "field 'umax' of the log's metadata"
        if umax is None:
            return None
    try:
        arr = np.broadcast_to(np.asarray(umax, dtype=float), (m,)).copy()
    except (TypeError, ValueError):
        arr = None
    if arr is None or isinstance(umax, bool) or np.any(np.isnan(arr)) or np.any(arr <= 0):
        raise IdentificationError(
            f"{source}: {where}: expected the actuator limit as one positive number or {m} "
            f"(one per input), got {umax!r}"
        )
    return None if np.all(np.isinf(arr)) else arr


def _repeated_rows(X: np.ndarray, U: np.ndarray, rows: np.ndarray) -> list[int]:
    """Rows that repeat the row before exactly (every used column) while the plant moved.

    A row logged twice makes the transition between the copies say "no motion" in the
    middle of a motion. A rest stretch (several equal rows) is not a repeat: the row
    before the pair and the row after it must both differ from it.
    """
    T = X.shape[0]
    if T < 3:
        return []
    moved = np.any(X[1:] != X[:-1], axis=1)  # moved[k]: row k + 1 differs from row k
    k = np.flatnonzero(~moved[1:-1] & moved[:-2] & moved[2:]) + 2  # row k repeats k - 1
    if U.shape[0] == T and k.size:  # ... in every input too
        k = k[np.all(U[k] == U[k - 1], axis=1)]
    return [int(r) for r in rows[k]]
