"""Identification from test runs: the paper's least squares (eq. 3), done stably and robustly.

The paper fits ``[A B] = X1 [X0; U]^+`` to the samples of one test run. Here:

* the fit works on the column-scaled stacked data ``[x(k)  u(k)  1  x(k+1)]``
  (never a pseudoinverse of the badly scaled regressor: encoder counts, count
  differences and DAC units differ by orders of magnitude): when the scaled
  regressor is well conditioned, its R factor from the Cholesky factor of the
  Gram matrix and the corrected seminormal equations (one pass over the data,
  as accurate as QR there); otherwise one Householder QR, in place. Any number
  of runs are stacked without pairing samples across a run boundary;
* states are the measured positions plus their differences
  ``p(k) - p(k-1)`` (the experiment's ``x3 = x1(k) - x1(k-1)``), or every state
  as a column; the difference rows of ``[A B]`` are then exact by construction
  (``row(p_diff) = row(p) - e_p``);
* bad data are named: too short, not finite (with the row numbers), constant
  columns, and the input that a feedback law drove throughout (the paper's
  excitation failure, with its remedy);
* a robust mode finds spurious samples, reports their row numbers and skips
  every equation that uses them;
* the rigid-body eigenvalue at +1 can be imposed exactly (``A v = v``).
"""

from __future__ import annotations

import functools
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg

from ..errors import IdentificationError
from ._log import TestLog, read_log
from ._types import DiscreteModel

__all__ = ["IdentificationResult", "SpuriousSample", "identify"]

#: An input whose variation is explained by an affine function of the states
#: (``u = G x + c``) to within this fraction of its own variation carries no
#: information of its own: the regressor is then rank deficient up to the
#: measurement noise. A quantized PD law that ran throughout leaves ~3e-4 on the
#: paper's run; six override steps out of forty leave ~0.7. 1% separates them
#: with a wide margin on both sides.
EXCITATION_TOL = 1e-2

#: A column whose range over the data is below this fraction of its magnitude
#: is constant (to rounding): it carries no information about the dynamics.
CONSTANT_RTOL = 1e-12

#: Up to this condition number of the column-scaled regressor the fit takes the fast
#: path (Gram matrix, Cholesky, one correction step: error ~ condition^2 eps before the
#: correction, 1e-8 here, and QR-like after it); above it, Householder QR.
GRAM_COND_LIMIT = 1e4

#: Above this condition number (of the column-scaled regressor) the estimate is
#: dominated by noise in some direction; identification warns. 1/sqrt(eps):
#: half the digits of double precision are gone.
CONDITION_WARN = 1.0 / np.sqrt(np.finfo(float).eps)

#: Tukey bisquare tuning constant (95% efficiency at Gaussian noise): in the
#: robust iterations an equation whose one-step residual exceeds this many
#: robust standard deviations (MAD scale) in any state gets weight 0.
BISQUARE_C = 4.685

#: A sample is reported spurious (and every equation using it skipped) when it
#: leaves a residual beyond this many robust standard deviations. Gaussian noise
#: never gets there (P < 1e-50 per value, so a 10^6-sample log has no false
#: alarm), while unmodelled dynamics do reach ~10: on the paper's simulated run
#: the experiment model's own rounding (b3 != b1) leaves up to 10.4 at the switch
#: from the override to the PD law (200 random runs). The paper's spurious points
#: were "clearly spurious": hundreds of counts against a residual of ~0.7 count.
SPURIOUS_Z = 15.0

#: Residual scales below this fraction of the RMS of the predicted states are
#: rounding, not noise: the robust scale is floored there so that noise-free
#: data do not turn rounding errors into outliers.
SCALE_FLOOR = 1e-9

#: The robust iterations stop when no coefficient (column-scaled) changes by more than
#: this fraction of the largest: they only decide which samples to skip.
IRLS_TOL = 1e-7
IRLS_MAX_ITER = 50
#: Rounds of the robust mode's residual test with refit (skip the spurious rows, refit,
#: test every equation again) before it settles for the last set.
ROBUST_MAX_ROUNDS = 20

_REMEDY = (
    "override the controller with an input unrelated to the state for a few steps of the test "
    "run (for example the paper's +448 counts for 6 steps: deadbeat.models.step_override, or "
    "a PRBS: deadbeat.models.prbs)"
)


# ----------------------------------------------------------------------------- data preparation
@dataclass(frozen=True)
class _Run:
    X: np.ndarray  # (T, n) states
    U: np.ndarray  # (T, m) inputs; U[k] acts from sample k to k + 1
    rows: np.ndarray  # (T,) data-row number of each state sample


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
        blocks = [(Xall[r], Uall[r], r) for r in row_blocks]
        if dt is None:
            dt = meta.get("dt")
    else:
        source = "data"
        meta = {}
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

    runs = []
    for X, U, rows in blocks:
        if npos:
            if X.shape[0] < 1:
                continue
            Xs = np.hstack([X[1:], X[1:] - X[:-1]])
            U, rows = U[1:], rows[1:]
        else:
            Xs = X
        if tvec is not None:
            Xs = Xs - tvec
        runs.append(_Run(np.ascontiguousarray(Xs), np.ascontiguousarray(U), rows))
    return _Data(tuple(runs), state_names, tuple(inputs_n), npos, dt, tvec, source, meta)


# ----------------------------------------------------------------------------- the regression
@dataclass(frozen=True)
class _Regression:
    Z: np.ndarray  # (N, p) regressor [x(k) u(k)]
    Y: np.ndarray  # (N, q) fitted rows: x(k+1), positions only when states are differenced
    eq_rows: np.ndarray  # (N,) data-row number of x(k) of each equation
    scale: np.ndarray  # (p,) column scale of Z (RMS)
    yscale: np.ndarray  # (q,)
    ZtZ: np.ndarray | None = None  # Z^T Z and the column sums of Z (all equations), if known
    zsum: np.ndarray | None = None


def _stack(d: _Data) -> _Regression:
    n = len(d.states)
    q = d.npos if d.npos else n
    Zs, Ys, rows = [], [], []
    for run in d.runs:
        if run.X.shape[0] < 2:
            continue
        Zs.append(np.hstack([run.X[:-1], run.U[:-1]]))
        Ys.append(run.X[1:, :q])
        rows.append(run.rows[:-1])
    p = n + len(d.inputs)
    N = sum(z.shape[0] for z in Zs)
    if N < p:
        first = " (the first sample of each run has no difference and is not a state)" if (
            d.npos) else ""
        raise IdentificationError(
            f"{d.source}: too short: {n} states and {len(d.inputs)} input(s) need at least "
            f"{p} transitions (pairs of consecutive samples in one run), got {N} from "
            f"{len(d.runs)} run(s){first}; record a longer test run"
        )
    Z = np.concatenate(Zs) if len(Zs) > 1 else Zs[0]
    Y = np.concatenate(Ys) if len(Ys) > 1 else Ys[0]
    eq_rows = np.concatenate(rows)
    names = d.states + d.inputs
    ZtZ = Z.T @ Z  # reused by the fit
    zsum = np.ones(N) @ Z
    with np.errstate(over="ignore", invalid="ignore"):
        mean = zsum / N
        spread = np.diag(ZtZ) / N - mean * mean  # variance, up to rounding ~eps mean^2
        # only columns whose variance is not clearly positive need the exact test
        unsure = np.flatnonzero(~(spread > 1e-6 * mean * mean))
    const = [j for j in unsure if np.ptp(Z[:, j]) <= CONSTANT_RTOL * np.max(np.abs(Z[:, j]))]
    if const:
        which = ", ".join(f"'{names[j]}' (= {Z[0, j]:g})" for j in const)
        raise IdentificationError(
            f"{d.source}: constant column(s) {which} over the {N} samples used: a constant "
            "column says nothing about the dynamics; excite it in the test run or leave it out"
        )
    with np.errstate(over="ignore", invalid="ignore"):
        scale = np.sqrt(np.diag(ZtZ) / N)
    if not np.all(np.isfinite(scale)):  # squares overflow: rescale first, no Gram reuse
        scale, ZtZ, zsum = _rms(Z), None, None
    yscale = _rms(Y)
    yscale[yscale == 0] = 1.0
    return _Regression(Z, Y, eq_rows, scale, yscale, ZtZ, zsum)


def _rms(M: np.ndarray) -> np.ndarray:
    """Column RMS (one pass; rescaled first where the squares would overflow)."""
    with np.errstate(over="ignore", invalid="ignore"):
        rms = np.sqrt(np.einsum("ij,ij->j", M, M) / M.shape[0])
    if not np.all(np.isfinite(rms)):
        big = np.max(np.abs(M), axis=0)
        safe = np.where(big > 0, big, 1.0)
        rms = safe * np.sqrt(np.mean((M / safe) ** 2, axis=0)) * (big > 0)
    return rms


@dataclass(frozen=True)
class _Fit:
    theta: np.ndarray  # (p, q) unscaled: Y ~ Z theta
    R: np.ndarray  # (p, p) R factor of the scaled regressor
    qty: np.ndarray  # (p, q) Q^T Y (scaled)
    rss: np.ndarray  # (q,) residual sum of squares, data units
    N: int


def _qr_fit(reg: _Regression, keep: np.ndarray | None = None) -> tuple[_Fit, np.ndarray]:
    """Least squares of ``Y`` on ``Z``; returns the fit and the R factor of ``[Z/s  1]``.

    Fast path, when the column-scaled regressor is well conditioned (condition at most
    ``GRAM_COND_LIMIT``): the Gram matrix of ``[Z/s  1  Y/sy]`` (BLAS, no copy of the
    data), whose Cholesky factor is the R factor of that matrix; the seminormal equations
    ``R^T R eta = Z^T Y`` are solved and corrected once with the residual computed from
    the data (Bjorck's corrected seminormal equations: as accurate as Householder QR
    while ``condition^2 eps << 1``). Otherwise, and whenever the Cholesky factorization
    fails (rank deficiency, exact fits), one Householder QR (LAPACK ``dgeqrf``) of the
    same matrix, in place.
    """
    Z, Y = reg.Z, reg.Y
    if keep is not None:
        Z, Y = Z[keep], Y[keep]
    N, p = Z.shape
    q = Y.shape[1]
    k = p + 1 + q
    fit = None
    if N >= k:
        ds = np.r_[reg.scale, 1.0]
        G01 = np.empty((p + 1, p + 1))
        known = keep is None and reg.ZtZ is not None
        G01[:p, :p] = reg.ZtZ if known else Z.T @ Z
        G01[:p, p] = G01[p, :p] = reg.zsum if known else Z.sum(axis=0)
        G01[p, p] = N
        G01 /= np.outer(ds, ds)
        try:
            R01 = scipy.linalg.cholesky(G01, lower=False, check_finite=False)
            R = R01[:p, :p]
            sv = np.linalg.svd(R, compute_uv=False)
            fast = bool(sv[-1] > 0 and sv[0] / sv[-1] <= GRAM_COND_LIMIT)
        except np.linalg.LinAlgError:
            fast = False
        if fast:
            def solve(rhs: np.ndarray) -> np.ndarray:  # (Zs^T Zs)^-1 rhs
                return scipy.linalg.cho_solve((R, False), rhs, check_finite=False)

            ZtY = (Z.T @ Y) / np.outer(reg.scale, reg.yscale)
            eta = solve(ZtY)
            # (small factors C-contiguous: numpy's matmul leaves BLAS for strided operands)
            resid = Y - Z @ np.ascontiguousarray(eta * reg.yscale / reg.scale[:, None])
            ZtR = (Z.T @ resid) / np.outer(reg.scale, reg.yscale)
            delta = solve(ZtR)  # one correction step
            eta += delta
            rss0 = np.einsum("ij,ij->j", resid, resid) / reg.yscale**2
            # ||r0 - Zs delta||^2 = ||r0||^2 - delta^T Zs^T Zs delta, as Zs^T r0 = Zs^T Zs delta
            rss = (rss0 - np.einsum("ij,ij->j", delta, R.T @ R @ delta)) * reg.yscale**2
            fit = _Fit(np.ascontiguousarray(eta * reg.yscale / reg.scale[:, None]), R, R @ eta,
                       rss, N)
    if fit is None:
        M = np.empty((N, k), order="F")  # column-major: LAPACK works in place
        np.divide(Z, reg.scale, out=M[:, :p])
        M[:, p] = 1.0
        np.divide(Y, reg.yscale, out=M[:, p + 1 :])
        qr, _, _, info = scipy.linalg.lapack.dgeqrf(M, overwrite_a=True)
        if info != 0:  # pragma: no cover - LAPACK argument errors only
            raise RuntimeError(f"LAPACK dgeqrf failed (info {info})")
        Rfull = np.triu(qr[: min(N, k)])
        if Rfull.shape[0] < k:  # fewer rows than columns: pad
            Rfull = np.vstack([Rfull, np.zeros((k - Rfull.shape[0], k))])
        R = Rfull[:p, :p]
        qty = Rfull[:p, p + 1 :]
        # Residual of Y on Z alone: everything below the first p rows (constant row included).
        rss = np.sum(Rfull[p:, p + 1 :] ** 2, axis=0) * reg.yscale**2
        with np.errstate(all="ignore"):
            eta = scipy.linalg.solve_triangular(R, qty) if np.all(np.diag(R) != 0) else (
                np.linalg.lstsq(R, qty, rcond=None)[0])
        fit = _Fit(np.ascontiguousarray(eta * reg.yscale / reg.scale[:, None]), R, qty, rss, N)
        R01 = Rfull[: p + 1, : p + 1]
    return fit, R01


def _excitation(Rfull: np.ndarray, n: int, m: int) -> np.ndarray:
    """For each input: the part of its variation no affine function of the states and the
    other inputs explains, as a fraction of its variation."""
    p = n + m
    const = p
    out = np.empty(m)
    for j in range(m):
        col = n + j
        others = [n + i for i in range(m) if i != j]
        r = np.linalg.qr(Rfull[:, list(range(n)) + [const] + others + [col]], mode="r")
        unexplained = abs(r[-1, -1]) if r.shape[0] >= r.shape[1] else 0.0
        rc = np.linalg.qr(Rfull[:, [const, col]], mode="r")
        variation = abs(rc[1, 1])
        out[j] = unexplained / variation if variation > 0 else 0.0
    return out


#: Above this many equations the robust iterations run on an evenly strided subsample of
#: this size (plenty to fix a robust fit and its scale: their relative errors are
#: ~1/sqrt(size)); every equation is then judged against that fit.
ROBUST_SAMPLE = 100_000


def _robust_scale(R: np.ndarray, base: np.ndarray | None, floor: np.ndarray) -> np.ndarray:
    """Per fitted state: 1.4826 MAD of the residuals of the equations in ``base`` (all when
    None), floored at ``SCALE_FLOOR * floor``."""
    Rb = R if base is None else R[base]
    s = 1.4826 * np.median(np.abs(Rb - np.median(Rb, axis=0)), axis=0)
    return np.maximum(s, SCALE_FLOOR * floor)


def _robust_fit(reg: _Regression, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tukey-bisquare IRLS on the equations in ``keep`` (scale re-estimated each step).

    The iterations only decide which samples to skip (the reported estimate is a
    QR refit), so they use the weighted normal equations of the column-scaled data
    ``[Z/s  Y/sy]``. Returns ``theta`` and the robust residual scale (per fitted
    state, data units).
    """
    p = reg.Z.shape[1]
    kept = np.flatnonzero(keep)
    if kept.size > ROBUST_SAMPLE:  # iterate on an even subsample, then judge every sample
        sub = kept[np.linspace(0, kept.size - 1, ROBUST_SAMPLE).astype(np.intp)]
        part = _Regression(reg.Z[sub], reg.Y[sub], reg.eq_rows[sub], reg.scale, reg.yscale)
        return _robust_fit(part, np.ones(sub.size, bool))
    M = np.hstack([reg.Z / reg.scale, reg.Y / reg.yscale])
    Zs, Ys = M[:, :p], M[:, p:]
    unit = np.ones(Ys.shape[1])

    def solve(w: np.ndarray) -> np.ndarray:
        W = M * np.sqrt(w)[:, None]
        G = W.T @ W
        return np.ascontiguousarray(scipy.linalg.solve(G[:p, :p], G[:p, p:], assume_a="pos"))

    w = keep.astype(float)
    eta = solve(w)
    for _ in range(IRLS_MAX_ITER):
        R = Ys - Zs @ eta
        s = _robust_scale(R, w > 0, unit)  # scaled units: every RMS is 1
        np.abs(R, out=R)
        R /= s
        u = np.minimum(R.max(axis=1) / BISQUARE_C, 1.0)
        w_new = (1.0 - u * u) ** 2
        w_new[~keep] = 0.0
        if np.count_nonzero(w_new) < p:
            break
        w = w_new
        try:
            eta_new = solve(w)
        except (np.linalg.LinAlgError, ValueError):
            break
        change = np.max(np.abs(eta_new - eta)) / max(np.max(np.abs(eta)), 1e-300)
        eta = eta_new
        if change < IRLS_TOL:
            break
    theta = np.ascontiguousarray(eta * reg.yscale / reg.scale[:, None])
    R = Ys - Zs @ eta
    return theta, _robust_scale(R, keep & (w > 0), unit) * reg.yscale


def _signatures(row: int, theta: np.ndarray, eq_at, n: int, npos: int, m: int):
    """For each sample of data row ``row`` (each state or position column, each input): the
    change of the one-step residuals per unit error in that sample, as a list of
    ``(kind, column, [(equation, vector), ...])``."""
    q = theta.shape[1]
    out = []
    e_now, e_next, e_prev = eq_at(row), eq_at(row + 1), eq_at(row - 1)
    if npos:  # x(k) = [p(k), p(k) - p(k-1)]; fitted rows are the positions
        for j in range(npos):
            parts = []
            if e_prev is not None:  # row is x(k+1) of equation row-1
                v = np.zeros(q)
                v[j] = 1.0
                parts.append((e_prev, v))
            if e_now is not None:  # row is x(k): position and difference
                parts.append((e_now, -(theta[j] + theta[npos + j])))
            if e_next is not None:  # row is p(k-1) in the difference of x(k) = row + 1
                parts.append((e_next, theta[npos + j].copy()))
            if parts:
                out.append(("state", j, parts))
    else:
        for j in range(n):
            parts = []
            if e_prev is not None:
                v = np.zeros(q)
                v[j] = 1.0
                parts.append((e_prev, v))
            if e_now is not None:
                parts.append((e_now, -theta[j]))
            if parts:
                out.append(("state", j, parts))
    if e_now is not None:
        for j in range(m):
            out.append(("input", j, [(e_now, -theta[n + j])]))
    return out


def _attribute(
    R: np.ndarray, s: np.ndarray, usable: np.ndarray, theta: np.ndarray, reg: _Regression,
    n: int, npos: int, m: int, *, inputs: bool = True, weight: np.ndarray | None = None,
) -> tuple[list[tuple[int, str, int, float]], bool]:
    """The spurious samples that explain the flagged equations: ``(row, kind, column, size)``.

    A wrong sample spoils the one-step residuals of the equations that use it with
    a known pattern (a state sample: the equation it ends and the ones it starts;
    a position with differenced states: three equations; an input: one equation,
    along its column of ``B``). Orthogonal least squares on the standardized
    residuals: add the sample whose pattern, fitted jointly with those already
    taken, explains the most, until no usable equation exceeds ``SPURIOUS_Z``;
    then drop any sample the others explain without it.
    ``inputs=False`` considers state samples only; ``weight`` scales each equation
    (studentization). Returns the samples and whether they explain every flagged
    equation.
    """
    eq_rows = reg.eq_rows
    N = eq_rows.size

    def eq_at(row: int):
        i = int(np.searchsorted(eq_rows, row))
        if i < N and eq_rows[i] == row and usable[i]:
            return i
        return None

    cw = np.ones(N) if weight is None else weight
    R0 = np.where(usable[:, None], R, 0.0) / s * cw[:, None]

    def joint(cells: list) -> tuple[np.ndarray, list[int], np.ndarray]:
        """Errors of ``cells`` fitted jointly; the equations they touch and the residual
        left there (adjacent samples share equations)."""
        eqs = sorted({e for _, parts in cells for e, _ in parts})
        where = {e: i for i, e in enumerate(eqs)}
        S = np.zeros((len(eqs), R0.shape[1], len(cells)))
        for j, (_, parts) in enumerate(cells):
            for e, v in parts:
                S[where[e], :, j] += cw[e] * v / s
        S2 = S.reshape(-1, len(cells))
        target = R0[eqs].reshape(-1)
        deltas = np.linalg.lstsq(S2, target, rcond=None)[0]
        return deltas, eqs, (target - S2 @ deltas).reshape(len(eqs), -1)

    def residual(cells: list) -> np.ndarray:
        out = R0.copy()
        if cells:
            _, eqs, left = joint(cells)
            out[eqs] = left
        return out

    chosen: list = []  # [((row, kind, col), parts)]
    Rn = R0
    for _ in range(4 * int(np.count_nonzero(np.max(np.abs(R0), axis=1) > SPURIOUS_Z)) + 8):
        active = np.flatnonzero(np.max(np.abs(Rn), axis=1) > SPURIOUS_Z)
        if active.size == 0:
            break
        rows = set()
        for e in active:
            k = int(eq_rows[e])
            rows.update(range(k - 1, k + 2) if npos else (k, k + 1))
        have = {key for key, _ in chosen}
        best = None
        for row in sorted(rows):
            for kind, col, parts in _signatures(row, theta, eq_at, n, npos, m):
                key = (row, kind, col)
                if key in have or (kind == "input" and not inputs):
                    continue
                # orthogonal least squares: the sample whose joint refit with the chosen
                # ones leaves the least standardized residual
                _, eqs, left = joint(chosen + [(key, parts)])
                gain = float(np.sum(R0[eqs] ** 2) - np.sum(left**2))
                if best is None or gain > best[0]:
                    best = (gain, (key, parts))
        if best is None:
            break
        chosen.append(best[1])
        Rn = residual(chosen)
    # prune: drop any sample the others explain without it
    pruned = True
    while pruned and len(chosen) > 1:
        pruned = False
        for i in range(len(chosen)):
            rest = chosen[:i] + chosen[i + 1 :]
            if not np.any(np.max(np.abs(residual(rest)), axis=1) > SPURIOUS_Z):
                chosen = rest
                pruned = True
                break
    Rn = residual(chosen)
    deltas = joint(chosen)[0] if chosen else np.zeros(0)
    found = [(row, kind, col, float(dv))
             for ((row, kind, col), _), dv in zip(chosen, deltas, strict=True)]
    return found, not bool(np.any(np.max(np.abs(Rn), axis=1) > SPURIOUS_Z))


def _explain(
    R: np.ndarray, s: np.ndarray, theta: np.ndarray, reg: _Regression, n: int, npos: int,
    m: int, weight: np.ndarray | None = None,
) -> list[tuple[int, str, int, float]]:
    """The fewest spurious samples that explain the residuals beyond ``SPURIOUS_Z``.

    Two pursuits: state (sensor) samples only, and all samples; the first wins when it
    explains everything with no more samples than the second. Encoders glitch, the
    logged command is what the program computed, and near the ends of a run or with a
    small ``A`` a wrong state and a wrong input can leave the same pattern.
    """
    usable = np.ones(reg.eq_rows.size, bool)
    w = np.ones(reg.eq_rows.size) if weight is None else weight
    if not np.any(np.max(np.abs(R) / s, axis=1) * w > SPURIOUS_Z):
        return []
    states, ok_states = _attribute(R, s, usable, theta, reg, n, npos, m, inputs=False,
                                   weight=w)
    both, ok_both = _attribute(R, s, usable, theta, reg, n, npos, m, weight=w)
    if ok_states and (not ok_both or len(states) <= len(both)):
        return states
    return both


def _touched_rows(eq_rows: np.ndarray, differenced: bool) -> np.ndarray:
    """Data rows whose state samples each equation uses, (N, 2 or 3)."""
    if differenced:  # x(k) uses rows k-1, k; x(k+1) uses rows k, k+1
        return np.c_[eq_rows - 1, eq_rows, eq_rows + 1]
    return np.c_[eq_rows, eq_rows + 1]


def _equations_using(rows: Sequence[int], reg: _Regression, differenced: bool) -> np.ndarray:
    touched = _touched_rows(reg.eq_rows, differenced)
    rows_arr = np.asarray(list(rows), dtype=int)
    return np.isin(touched, rows_arr).any(axis=1) | np.isin(reg.eq_rows, rows_arr)


# ----------------------------------------------------------------------------- assembling A, B
def _assemble(theta: np.ndarray, npos: int, n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """[A B] from the fitted rows; difference rows exactly row(p) - e_p."""
    AB = np.empty((n, n + m))
    AB[: theta.shape[1]] = theta.T
    if npos:
        AB[npos:] = theta.T
        AB[npos:, :npos] -= np.eye(npos)
    return AB[:, :n], AB[:, n:]


def _unit_eigen_fit(
    fit: _Fit, reg: _Regression, v: np.ndarray, npos: int, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """Least squares subject to ``A v = v`` (one equality per fitted row), from the QR.

    For row i: minimize ||q_i - R eta||, c_s^T eta = v_i with c_s = D^-1 [v; 0]. With
    w = R^-T c_s: eta = eta_u - R^-1 w (c_s^T eta_u - v_i) / ||w||^2; the residual sum of
    squares grows by (c_s^T eta_u - v_i)^2 / ||w||^2 (in scaled units).
    """
    p = reg.Z.shape[1]
    c = np.zeros(p)
    c[:n] = v
    cs = c / reg.scale
    w = scipy.linalg.solve_triangular(fit.R, cs, trans="T")
    ww = float(w @ w)
    q = fit.theta.shape[1]
    eta_u = fit.theta * reg.scale[:, None] / reg.yscale  # (p, q) scaled
    vs = v[:q] / reg.yscale  # right-hand side in scaled units of each fitted row
    gap = cs @ eta_u - vs  # (q,)
    corr = scipy.linalg.solve_triangular(fit.R, w)
    eta = eta_u - np.outer(corr, gap) / ww
    theta = eta * reg.yscale / reg.scale[:, None]
    rss = fit.rss + gap**2 / ww * reg.yscale**2
    return theta, rss


def _derive_eigenvector(A: np.ndarray, npos: int) -> np.ndarray:
    """The direction v that (A - I) v is smallest on: the rigid-body motion. With differenced
    states v has zero differences (constant positions)."""
    n = A.shape[0]
    M = A - np.eye(n)
    if npos:
        M = M[:, :npos]
    _, _, vt = np.linalg.svd(M)
    v = vt[-1]
    v = v * np.sign(v[np.argmax(np.abs(v))])
    if npos:
        v = np.r_[v, np.zeros(npos)]
    return v


# ----------------------------------------------------------------------------- the result
@dataclass(frozen=True)
class SpuriousSample:
    """A sample the robust mode found wrong: data ``row``, ``column`` and the estimated
    ``error`` (how far the logged value is off, in the column's units)."""

    row: int
    column: str
    error: float


@dataclass(frozen=True, eq=False)
class IdentificationResult:
    """A model identified from test runs, with the numbers that say how far to trust it.

    Attributes
    ----------
    model : DiscreteModel
        The identified ``x(k+1) = A x(k) + B u(k)``. With differenced states
        the state is ``[positions, their differences]`` (``motor``, ...,
        ``motor_diff``, ...). ``meta`` records the source, the coordinates,
        the target, the state definition and these diagnostics.
    residual_rms : (n,) ndarray
        One-step prediction residual, RMS per state, in data units.
    rank : int
        Numerical rank of the column-scaled regressor ``[x(k) u(k)]``
        (full rank is ``n + m``).
    condition : float
        Its condition number (column-scaled: each column divided by its RMS).
    condition_unscaled : float
        The condition number of the raw regressor, for comparison.
    singular_values : (n + m,) ndarray
        Singular values of the column-scaled regressor.
    column_scale : (n + m,) ndarray
        The RMS of each regressor column (the scaling used).
    excitation : (m,) ndarray
        Per input, the fraction of its variation that no affine function of
        the states (and the other inputs) explains; below
        ``EXCITATION_TOL`` identification refuses.
    outliers : tuple of int
        Data-row numbers found spurious by the robust mode (empty otherwise);
        every equation using them was skipped.
    spurious : tuple of SpuriousSample
        The same, per sample: row, column and estimated error.
    eigenvalues : (n,) complex ndarray
        Eigenvalues of ``A``, largest modulus first (with ``unit_eigenvalue``
        the imposed 1 is deflated exactly).
    fit : (n,) ndarray
        Per state, the free run's normalized RMS error against the data (0
        is perfect), as in the paper's Figs. 4-7; computed on first use
        (:meth:`free_run` gives the trajectories).
    samples : int
        Number of equations (transitions ``k -> k+1``) the fit used.
    runs : int
        Number of runs.
    target : (n,) ndarray or None
        The aim point subtracted before identifying (error coordinates), or
        None (absolute coordinates: apply ``u = G (x - x_target)``).
    unconstrained : DiscreteModel or None
        With ``unit_eigenvalue``: the plain fit, for comparison.
    unconstrained_residual_rms : (n,) ndarray or None
        Its one-step residual.
    eigenvector : (n,) ndarray or None
        With ``unit_eigenvalue``: the ``v`` of ``A v = v``.
    """

    model: DiscreteModel
    residual_rms: np.ndarray
    rank: int
    condition: float
    condition_unscaled: float
    singular_values: np.ndarray
    column_scale: np.ndarray
    excitation: np.ndarray
    outliers: tuple[int, ...]
    eigenvalues: np.ndarray
    samples: int
    runs: int
    target: np.ndarray | None = None
    unconstrained: DiscreteModel | None = None
    unconstrained_residual_rms: np.ndarray | None = None
    eigenvector: np.ndarray | None = None
    spurious: tuple[SpuriousSample, ...] = ()
    _data: _Data | None = field(default=None, repr=False)

    @property
    def A(self) -> np.ndarray:
        """The identified ``A``."""
        return self.model.A

    @property
    def B(self) -> np.ndarray:
        """The identified ``B``."""
        return self.model.B

    def free_run(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per run: ``(data, simulated)`` states, the model run free from the run's first state
        (the second sample with differenced states) under the logged inputs (Figs. 4-7)."""
        out = []
        for run in self._data.runs if self._data is not None else ():
            if run.X.shape[0] < 1:
                continue
            with np.errstate(over="ignore", invalid="ignore"):  # an unstable model diverges
                sim = _free_run(self.model, run.X[0], run.U[:-1])
            out.append((run.X, sim))
        return out

    @functools.cached_property
    def fit(self) -> np.ndarray:
        """Per state: normalized RMS error of the free run against the data,
        ``rms(sim - data) / rms(data - mean(data))`` over all runs (0 is a perfect free
        run, 1 is no better than the mean; inf where the free run diverges, as an
        unstable model's does over a long log). Computed on first use."""
        pairs = self.free_run()
        data = np.concatenate([d for d, _ in pairs])
        sim = np.concatenate([s for _, s in pairs])
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            err = np.sqrt(np.mean((sim - data) ** 2, axis=0))
            spread = np.sqrt(np.mean((data - data.mean(axis=0)) ** 2, axis=0))
            fit = err / np.where(spread > 0, spread, 1.0)
        return np.where(np.isfinite(fit) & (spread > 0), fit, np.inf)

    def summary(self) -> dict[str, Any]:
        """The numbers a report shows (JSON-ready apart from numpy arrays)."""
        out = {
            "states": list(self.model.states),
            "inputs": list(self.model.inputs),
            "dt": self.model.dt,
            "A": self.A,
            "B": self.B,
            "residual_rms": self.residual_rms,
            "rank": self.rank,
            "condition": self.condition,
            "condition_unscaled": self.condition_unscaled,
            "singular_values": self.singular_values,
            "excitation": self.excitation,
            "outliers": list(self.outliers),
            "spurious": [{"row": c.row, "column": c.column, "error": c.error}
                         for c in self.spurious],
            "eigenvalues": self.eigenvalues,
            "fit": self.fit,
            "samples": self.samples,
            "runs": self.runs,
            "target": self.target,
            "coordinates": "error" if self.target is not None else "absolute",
        }
        if self.unconstrained is not None:
            out["eigenvector"] = self.eigenvector
            out["unconstrained"] = {
                "A": self.unconstrained.A,
                "B": self.unconstrained.B,
                "residual_rms": self.unconstrained_residual_rms,
                "eigenvalues": self.unconstrained.eigenvalues(),
            }
        return out


#: The modal free run (below) is used while the eigenvector matrix is this well
#: conditioned (its rounding then stays below ~1e-10 relative); else the plain loop.
MODAL_COND_LIMIT = 1e6


def _free_run(model: DiscreteModel, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
    """``model.simulate(x0, U)``, fast for long runs: in modal coordinates each mode is a
    first-order recursion that ``scipy.signal.lfilter`` runs in C. Near-defective
    ``A`` (a rigid-body Jordan block) takes the plain loop."""
    N = U.shape[0]
    if N < 1000:
        return model.simulate(x0, U)
    lam, V = np.linalg.eig(model.A)
    if np.linalg.cond(V) > MODAL_COND_LIMIT:
        return model.simulate(x0, U)
    import scipy.signal

    drive = np.linalg.solve(V, np.c_[x0.astype(complex), (model.B @ U.T)])  # (n, N+1)
    Zm = np.empty_like(drive)
    for i, li in enumerate(lam):  # z(0) = z0, z(k+1) = lam z(k) + b(k)
        Zm[i] = scipy.signal.lfilter([1.0], [1.0, -li], drive[i])
    return np.real(V @ Zm).T


def _sorted_eigs(A: np.ndarray, v: np.ndarray | None = None) -> np.ndarray:
    """Eigenvalues of ``A``, largest modulus first. With ``A v = v`` imposed, 1 is deflated
    exactly (a reflection with first column ``v`` makes ``Q^T A Q = [[1, *], [0, A22]]``):
    the rigid-body eigenvalue is often double and defective (position and velocity), and
    ``eigvals`` of a defective matrix is only accurate to ~sqrt(eps)."""
    if v is None:
        ev = np.linalg.eigvals(A)
    else:
        n = A.shape[0]
        Q, _ = np.linalg.qr(np.reshape(v, (-1, 1)), mode="complete")  # Householder, Q e1 ~ v
        T = Q.T @ A @ Q
        ev = np.r_[1.0 + 0j, np.linalg.eigvals(T[1:, 1:])] if n > 1 else np.array([1.0 + 0j])
    return ev[np.lexsort((ev.imag, -np.abs(ev)))]


def identify(
    data: Any,
    *,
    inputs: Sequence[str] | str | None = None,
    positions: Sequence[str] | str | None = None,
    states: Sequence[str] | str | None = None,
    dt: float | None = None,
    run_column: str | None = None,
    target: Any = None,
    robust: bool = False,
    unit_eigenvalue: bool | Sequence[float] = False,
    name: str | None = None,
) -> IdentificationResult:
    """Identify ``x(k+1) = A x(k) + B u(k)`` from test runs by least squares (paper eq. 3).

    Parameters
    ----------
    data : TestLog, path, (X, U) or list of (X, U)
        A log (``docs/log-format.md``) or its file; or arrays: ``X`` (T, n)
        samples of the state (or of the positions, see ``positions``) and ``U``
        (T or T-1, m) inputs, ``U[k]`` held from sample ``k`` to ``k + 1``; a
        list of such pairs is several runs, and row numbers then count the
        rows of all runs one after the other.
    inputs : sequence of str, optional
        Input columns (default: the log's ``inputs``; for arrays, names).
    positions : sequence of str, optional
        Position columns: the states are these and their differences
        ``p(k) - p(k-1)``, the first sample of each run is dropped (it has no
        difference), and the difference rows of ``[A B]`` are exactly
        ``row(p) - e_p`` (they are that in exact arithmetic from such data).
    states : sequence of str, optional
        Or: every state measured, one column each.
    dt : float, optional
        Sample time (default: the log's ``dt``).
    run_column : str, optional
        Column that numbers the runs in one log (default: the log's
        ``run_column``); no equation pairs samples of two runs.
    target : array_like or "log", optional
        Aim point to subtract before identifying (error coordinates: then
        apply ``u = G x``). One number per position (differences aim at 0) or
        per state; ``"log"`` takes the log's ``target``. Default: absolute
        coordinates (then apply ``u = G (x - x_target)``); the log's target is
        kept in ``model.meta['target']``. The paper found both ways equivalent
        in practice; they differ by ``(A - I) x_target`` unless ``A`` has the
        eigenvalue 1 in the target's direction.
    robust : bool, optional
        Find spurious samples: a Tukey-bisquare iteratively reweighted fit
        of the one-step residuals (MAD scale); the residuals beyond
        ``SPURIOUS_Z`` robust standard deviations are explained by the
        samples whose error pattern matches them (a wrong position spoils the
        three equations that use it in a known way, a wrong input one), those
        samples' rows are skipped with every equation that uses them, and the
        fit is redone; repeated until the kept data have no outlier. Rows in
        ``outliers``, the samples and their errors in ``spurious``. Clean
        data give exactly the plain fit.
    unit_eigenvalue : bool or array_like, optional
        Impose ``A v = v`` exactly: ``True`` derives ``v`` from the plain fit
        (the direction that ``A - I`` shrinks most; with differenced states
        constant positions, zero differences), an array gives ``v``. The
        plain fit is reported as ``unconstrained``.
    name : str, optional
        Name of the model (default ``"identified"``).

    Returns
    -------
    IdentificationResult

    Raises
    ------
    IdentificationError
        Columns not named or unknown, no sample time, not finite values (the
        row numbers), too few samples for ``n + m`` unknowns, a constant
        column, an input that a feedback law drove throughout (with the
        remedy: override the controller for a few steps), states that are
        linearly dependent over the data, a bad ``target`` or eigenvector.

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat.models import DiscreteModel, identify, prbs
    >>> true = DiscreteModel([[1.0, 0.1], [-0.2, 0.9]], [[0.0], [0.1]], 0.1)
    >>> U = prbs(50, amplitude=1.0).values
    >>> X = true.simulate([0.0, 0.0], U)
    >>> res = identify((X, U), dt=0.1)
    >>> bool(np.allclose(res.A, true.A)), res.rank
    (True, 3)
    """
    d = _prepare(data, inputs=inputs, positions=positions, states=states, dt=dt,
                 run_column=run_column, target=target)
    n, m = len(d.states), len(d.inputs)
    reg = _stack(d)
    fit, R01 = _qr_fit(reg)

    sv = np.linalg.svd(fit.R, compute_uv=False)
    N, p = reg.Z.shape
    rank_tol = sv[0] * max(N, p) * np.finfo(float).eps
    rank = int(np.count_nonzero(sv > rank_tol))
    condition = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")

    excitation = _excitation(R01, n, m)
    poor = np.flatnonzero(excitation < EXCITATION_TOL)
    if poor.size:
        which = ", ".join(f"'{d.inputs[j]}' ({100 * excitation[j]:.2g}% of its variation left)"
                          for j in poor)
        raise IdentificationError(
            f"{d.source}: not enough excitation: input {which} is (nearly) an affine function of "
            "the states over the whole run, as when a feedback controller (PD) drove it "
            "throughout; the data then give only A + B G, not A and B. Remedy: " + _REMEDY
        )
    if rank < p:
        raise IdentificationError(
            f"{d.source}: the regressor [x u] has rank {rank} < {p} (n + m): the states are "
            f"linearly dependent over the data (singular values {np.array2string(sv, precision=3)}"
            "); excite every mode in the test run (a longer run, an override input such as a "
            "PRBS) or remove a redundant state column"
        )
    if condition > CONDITION_WARN:
        warnings.warn(
            f"{d.source}: the column-scaled regressor has condition number {condition:.3g}: "
            "some combination of states and inputs is barely excited, and its part of the "
            "estimate is mostly noise",
            stacklevel=2,
        )
    sv_raw = np.linalg.svd(fit.R * reg.scale, compute_uv=False)
    condition_unscaled = float(sv_raw[0] / sv_raw[-1]) if sv_raw[-1] > 0 else float("inf")

    outliers: list[int] = []
    details: list[SpuriousSample] = []
    if robust:
        # Start from a Tukey-bisquare fit; then the residual test with refit: skip the rows
        # the spurious samples are in, refit by least squares on the rest, test every
        # equation against that fit, until the set of rows no longer changes.
        theta_r, scale_r = _robust_fit(reg, np.ones(N, bool))
        cells = _explain(reg.Y - reg.Z @ theta_r, scale_r, theta_r, reg, n, d.npos, m)
        seen: set[tuple[int, ...]] = set()
        for _ in range(ROBUST_MAX_ROUNDS):
            rows = tuple(sorted({c[0] for c in cells}))
            if not rows or rows in seen:
                break
            seen.add(rows)
            keep = ~_equations_using(rows, reg, d.npos > 0)
            if np.count_nonzero(keep) < p:
                break
            refit, _ = _qr_fit(reg, keep)
            R = reg.Y - reg.Z @ refit.theta
            # studentize: a kept equation's residual by sqrt(1 - h), a skipped one's
            # (a prediction) by sqrt(1 + h), h its leverage under the refit
            Wl = scipy.linalg.solve_triangular(refit.R, (reg.Z / reg.scale).T, trans="T")
            h = np.einsum("ij,ij->j", Wl, Wl)
            weight = np.where(keep, 1 / np.sqrt(np.maximum(1 - h, 1e-12)), 1 / np.sqrt(1 + h))
            cells = _explain(R, _robust_scale(R, keep, reg.yscale), refit.theta, reg, n,
                             d.npos, m, weight)
        outliers = sorted({c[0] for c in cells})
        names = d.states[: d.npos] if d.npos else d.states
        for row, kind, col, delta in cells:
            column = names[col] if kind == "state" else d.inputs[col]
            details.append(SpuriousSample(int(row), column, float(delta)))
        if outliers:
            keep = ~_equations_using(outliers, reg, d.npos > 0)
            if np.count_nonzero(keep) < p:
                raise IdentificationError(
                    f"{d.source}: robust mode rejected data rows {_row_list(outliers)}, which "
                    f"leaves {np.count_nonzero(keep)} equations for {p} unknowns; the data do "
                    "not follow one linear model; check the log"
                )
            fit, _ = _qr_fit(reg, keep)

    samples = fit.N
    theta, rss = fit.theta, fit.rss
    unconstrained = None
    unconstrained_rms = None
    v_used = None
    A, B = _assemble(theta, d.npos, n, m)

    def rms_all(rss_q: np.ndarray) -> np.ndarray:
        r = np.sqrt(rss_q / samples)
        return np.r_[r, r] if d.npos else r  # a difference row's residual is its position's

    base_meta = _model_meta(d, robust, outliers, samples, name)
    if unit_eigenvalue is not False and unit_eigenvalue is not None:
        if unit_eigenvalue is True:
            v = _derive_eigenvector(A, d.npos)
        else:
            v = np.asarray(unit_eigenvalue, dtype=float).reshape(-1)
            if v.size != n or not np.all(np.isfinite(v)) or not np.any(v):
                raise IdentificationError(
                    f"eigenvector v of A v = v (unit_eigenvalue, --eigenvector): expected "
                    f"{n} finite numbers, not all 0, got {v.tolist()}"
                )
            if d.npos and np.any(v[d.npos:] != 0):
                raise IdentificationError(
                    "eigenvector v of A v = v (unit_eigenvalue, --eigenvector): with "
                    "differenced states an eigenvector of eigenvalue 1 has constant positions, "
                    f"so its difference entries must be 0, got {v.tolist()}"
                )
            v = v / np.linalg.norm(v)
        unconstrained = DiscreteModel(A, B, d.dt, d.states, d.inputs,
                                      {**base_meta, "name": (name or "identified") +
                                       " (unconstrained)"})
        unconstrained_rms = rms_all(rss)
        theta, rss = _unit_eigen_fit(fit, reg, v[:n], d.npos, n)
        A, B = _assemble(theta, d.npos, n, m)
        v_used = v

    residual_rms = rms_all(rss)
    meta = dict(base_meta)
    meta["identification"] = {
        **meta["identification"],
        "residual_rms": residual_rms.tolist(),
        "rank": rank,
        "condition": condition,
        "unit_eigenvector": None if v_used is None else v_used.tolist(),
    }
    model = DiscreteModel(A, B, d.dt, d.states, d.inputs, meta)
    return IdentificationResult(
        model=model,
        residual_rms=residual_rms,
        rank=rank,
        condition=condition,
        condition_unscaled=condition_unscaled,
        singular_values=sv,
        column_scale=reg.scale.copy(),
        excitation=excitation,
        outliers=tuple(int(r) for r in outliers),
        eigenvalues=_sorted_eigs(A, v_used),
        samples=samples,
        runs=len(d.runs),
        target=d.target,
        unconstrained=unconstrained,
        unconstrained_residual_rms=unconstrained_rms,
        eigenvector=v_used,
        spurious=tuple(sorted(details, key=lambda c: (c.row, c.column))),
        _data=d,
    )


def _model_meta(d: _Data, robust: bool, outliers: list[int], samples: int,
                name: str | None) -> dict[str, Any]:
    meta: dict[str, Any] = {"name": name or "identified"}
    meta["source"] = d.source
    if d.npos:
        pos = d.states[: d.npos]
        meta["state_definition"] = ", ".join(f"{p}_diff = {p}(k) - {p}(k-1)" for p in pos)
        meta["differences"] = {f"{p}_diff": p for p in pos}
    if d.target is not None:
        meta["coordinates"] = "error"
        meta["target"] = d.target.tolist()
    else:
        meta["coordinates"] = "absolute"
        if "target" in d.meta:
            meta["target"] = d.meta["target"]
    meta["identification"] = {
        "method": "least squares, Householder QR of the column-scaled regressor",
        "runs": len(d.runs),
        "samples": samples,
        "robust": robust,
        "outliers": list(outliers),
    }
    if isinstance(d.meta.get("units"), Mapping):
        meta["units"] = d.meta["units"]
    limit = _log_input_limit(d.meta)
    if limit is not None:  # the rig's command limit, so that --limit need not be given again
        meta["dac_limit"] = limit
    return meta


def _log_input_limit(log_meta: Mapping[str, Any]) -> float | list[float] | None:
    """The input limit a log records: ``umax`` / ``dac_limit``, or its rig's DAC range.

    A rig's DAC spans ``dac_min .. dac_max`` (-2048 .. 2047 for 12 bits): the
    limit is the smaller magnitude, so that ``|u| <= limit`` is always sendable.
    """
    for key in ("umax", "dac_limit"):
        value = log_meta.get(key)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0:
            return float(value)
        if isinstance(value, list) and value and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in value):
            return [float(v) for v in value]
    rig = log_meta.get("rig")
    if isinstance(rig, Mapping):
        lo, hi = rig.get("dac_min"), rig.get("dac_max")
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (lo, hi)) \
                and lo < 0 < hi:
            return float(min(-lo, hi))
    return None

