"""Open-loop N-step control sequences: deadbeat, minimum-norm, minimax, bounded, minimum-time.

Every sequence solves the forward form of eq. (7)

    x(N) = A^N x(0) + sum_k A^(N-1-k) B u(k) = C_N vec(U) + A^N x(0),

with ``C_N = [A^(N-1) B, ..., A B, B]`` and ``vec(U) = [u(0); ...; u(N-1)]``
(``docs/paper-notes.md``: the same minimum-norm solution as the paper's inverse-power
form, without inverting ``A``).

Scaling: on the paper's experiment the inputs are ~1e3 DAC counts and the
states 1e1-1e3 encoder counts. The linear and quadratic programs are
therefore solved in ``v = u / umax`` (so every bound is ``|v| <= 1``) with each
equality row divided by its 2-norm; an LP vertex is then polished by solving
its active set exactly, so the target is met to rounding error, not to the
solver's feasibility tolerance.
"""

from __future__ import annotations

import functools
import math
import os
import sys
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from .._repr import short_repr
from ..errors import InfeasibleError, ModelError, SolverError
from ._deadbeat import controllability_staircase

__all__ = [
    "ControlSequence",
    "MinimaxProblem",
    "MinimumTimeSearch",
    "reachability_matrix",
    "deadbeat_sequence",
    "min_norm_sequence",
    "minimax_sequence",
    "bounded_min_norm_sequence",
    "min_time_sequence",
]

#: Relative residual ``||C U - r|| / (||C|| ||U|| + ||r||)`` above which the target counts as
#: not reachable (a consistent system solved by SVD leaves ~1e-15; 1e-9 leaves six digits of
#: margin for ill-conditioned reachability matrices).
REACH_RTOL = 1e-9

#: A minimax value (largest ``|u_i| / umax_i``) up to ``1 + FEASIBILITY_RTOL`` counts as within
#: bounds (the polished LP vertex is exact to rounding; this only absorbs rounding).
FEASIBILITY_RTOL = 1e-9

_BACKENDS = ("cvxpy", "highs")

#: Default largest horizon the minimum-time search tries.
DEFAULT_MAX_STEPS = 1000


@dataclass(frozen=True, eq=False)
class ControlSequence:
    """An open-loop control sequence and what it does on the model.

    Attributes
    ----------
    U : (steps, m) ndarray
        ``U[k]`` is applied over sample ``k``.
    steps : int
        Number of samples ``N``.
    max_abs_u : (m,) ndarray
        Largest ``|u_i(k)|`` per input.
    final_error : (n,) ndarray
        ``x(N) - target`` from simulating the model with ``U`` (not from the
        solver's residual).
    status : str
        ``"ok"``; ``"exceeds-umax"`` when a minimax sequence is the best there
        is at this ``N`` but still exceeds the bounds.
    method : str
        ``"deadbeat"``, ``"min-norm"``, ``"minimax"``, ``"bounded-min-norm"``
        or ``"min-time"``.
    dt : float
        Sample time of the model; ``steps * dt`` is the manoeuvre's duration.
    x0, target : (n,) ndarray
        Where the sequence starts and where it is to end.
    states : (steps + 1, n) ndarray
        The simulated states ``x(0) .. x(N)``.
    umax : (m,) ndarray or None
        The bounds the sequence was designed for.
    """

    U: np.ndarray
    steps: int
    max_abs_u: np.ndarray
    final_error: np.ndarray
    status: str
    method: str
    dt: float
    x0: np.ndarray = field(repr=False)
    target: np.ndarray = field(repr=False)
    states: np.ndarray = field(repr=False)
    umax: np.ndarray | None = None

    def __repr__(self) -> str:
        return short_repr(self)

    @property
    def peak(self) -> float:
        """Largest ``|u|`` over all inputs and steps."""
        return float(np.max(self.max_abs_u)) if self.U.size else 0.0

    def plot(self, *, title: str | None = None):
        """The commands (with their bounds) and the states' error against time.

        Examples
        --------
        >>> from deadbeat.models import load_model
        >>> from deadbeat.synthesis import min_time_sequence
        >>> seq = min_time_sequence(load_model("experiment"), [-30, -10, 0, 0], umax=1300)
        >>> [ax.get_ylabel() for ax in seq.plot().axes]
        ['command (model input unit)', 'error x - target (model unit)']
        """
        from .._plotting import new_figure, style_axes

        fig, (ax1, ax2) = new_figure((7.0, 5.0), rows=2, sharex=True)
        t = np.arange(self.steps + 1) * self.dt
        for j in range(self.U.shape[1]):
            ax1.step(t[:-1], self.U[:, j], where="post", label=f"u{j + 1}")
            if self.umax is not None:
                ax1.axhline(self.umax[j], color="k", ls="--", lw=0.7,
                            label="bound" if j == 0 else None)
                ax1.axhline(-self.umax[j], color="k", ls="--", lw=0.7)
        err = self.states - self.target
        for i in range(err.shape[1]):
            ax2.plot(t, err[:, i], "o-", ms=3, label=f"x{i + 1}")
        style_axes(ax1, xlabel="", ylabel="command (model input unit)", legend=True)
        style_axes(ax2, xlabel="time (model time unit)", ylabel="error x - target (model unit)",
                   legend=True)
        fig.suptitle(title or f"{self.method} sequence: {self.steps} steps, peak "
                     f"{self.peak:.6g}", fontsize=10)
        return fig

    @property
    def peak_ratio(self) -> float | None:
        """Largest ``|u_i(k)| / umax_i`` (``None`` without bounds)."""
        if self.umax is None:
            return None
        return float(np.max(self.max_abs_u / self.umax)) if self.U.size else 0.0

    @property
    def duration(self) -> float:
        """``steps * dt``."""
        return self.steps * self.dt

    @property
    def final_error_norm(self) -> float:
        """``||x(N) - target||_2``."""
        return float(np.linalg.norm(self.final_error))


# ----------------------------------------------------------------------------- helpers
def _vector(value, n: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.size != n:
        raise ModelError(f"{name} must have {n} entries (one per state), got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ModelError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def _umax(value, m: int) -> np.ndarray:
    try:
        arr = np.broadcast_to(np.asarray(value, dtype=float), (m,)).copy()
    except ValueError:
        raise ModelError(
            f"umax must be one number or {m} (one per input), got {np.size(value)}"
        ) from None
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ModelError(f"umax must be positive and finite, got {arr.tolist()}")
    return arr


def _steps(value, name: str = "steps") -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ModelError(f"{name} must be a whole number of samples, got {value!r}")
    if value < 1:
        raise ModelError(f"{name} must be at least 1, got {value}")
    return int(value)


def reachability_matrix(A, B, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """``C_N = [A^(N-1) B, ..., A B, B]`` and ``A^N`` (``x(N) = A^N x0 + C_N vec(U)``).

    Examples
    --------
    >>> from deadbeat.synthesis import reachability_matrix
    >>> C, AN = reachability_matrix([[1, 1], [0, 1]], [[0.5], [1]], 2)
    >>> C.tolist()
    [[1.5, 0.5], [1.0, 1.0]]
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    if B.ndim == 1:
        B = B.reshape(-1, 1)
    n, m = B.shape
    steps = _steps(steps)
    C = np.empty((n, steps * m))
    P = B
    AN = np.eye(n)
    for k in range(steps - 1, -1, -1):
        C[:, k * m:(k + 1) * m] = P
        P = A @ P
        AN = A @ AN
    return C, AN


def _controllability_index(model) -> tuple[int, int]:
    st = controllability_staircase(model.A, model.B)
    return len(st.blocks), st.controllable_dimension


def _finish(model, x0, target, U, method, status="ok", umax=None) -> ControlSequence:
    U = np.asarray(U, dtype=float).reshape(-1, model.m)
    X = model.simulate(x0, U) if U.shape[0] else x0.reshape(1, -1)
    final = X[-1] - target
    peaks = np.max(np.abs(U), axis=0) if U.shape[0] else np.zeros(model.m)
    for arr in (U, peaks, final, X):
        arr.setflags(write=False)
    return ControlSequence(
        U=U, steps=U.shape[0], max_abs_u=peaks, final_error=final, status=status,
        method=method, dt=model.dt, x0=x0.copy(), target=target.copy(), states=X, umax=umax,
    )


def _not_reachable(model, steps: int, residual: float) -> InfeasibleError:
    index, dim = _controllability_index(model)
    if dim < model.n:
        why = (f"the model is not controllable (controllable subspace of dimension {dim} "
               f"of {model.n})")
    elif steps < index:
        why = (f"{steps} step(s) is below the controllability index {index}: "
               f"use steps >= {index}")
    else:
        why = "the target is outside the reachable set"
    return InfeasibleError(
        f"the target is not reachable from x0 in {steps} step(s) (relative residual "
        f"{residual:.2g}): {why}"
    )


def _lstsq_min_norm(C: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, float]:
    """Minimum-norm solution of ``C U = r`` by SVD (the pseudo-inverse solution)."""
    U = scipy.linalg.lstsq(C, r, lapack_driver="gelsd")[0]
    scale = np.linalg.norm(C, 2) * np.linalg.norm(U) + np.linalg.norm(r)
    residual = float(np.linalg.norm(C @ U - r) / scale) if scale > 0 else 0.0
    return U, residual


# ----------------------------------------------------------------------------- closed forms
def min_norm_sequence(model, x0, *, steps: int, target=None) -> ControlSequence:
    """The minimum-norm ``N``-step sequence to ``x(N) = target`` (eq. 9, pseudo-inverse).

    Parameters
    ----------
    model : DiscreteModel
    x0 : (n,) array_like
        Initial state (error coordinates when ``target`` is zero).
    steps : int
        Number of samples ``N``.
    target : (n,) array_like, optional
        Required ``x(N)``; default the origin.

    Returns
    -------
    ControlSequence
        ``U = pinv(C_N) (target - A^N x0)``, the smallest ``||vec(U)||_2``.

    Raises
    ------
    InfeasibleError
        The target is not reachable in ``steps`` samples (``steps`` below the
        controllability index, or an uncontrollable model); the message says which.

    Examples
    --------
    >>> from deadbeat.models import DiscreteModel
    >>> from deadbeat.synthesis import min_norm_sequence
    >>> m = DiscreteModel([[1, 1], [0, 1]], [[0.5], [1]], 1.0)
    >>> s = min_norm_sequence(m, [1, 0], steps=2)
    >>> s.U.ravel().round(6).tolist(), bool(abs(s.final_error).max() < 1e-12)
    ([-1.0, 1.0], True)
    """
    steps = _steps(steps)
    x0 = _vector(x0, model.n, "x0")
    target = np.zeros(model.n) if target is None else _vector(target, model.n, "target")
    C, AN = reachability_matrix(model.A, model.B, steps)
    U, residual = _lstsq_min_norm(C, target - AN @ x0)
    if residual > REACH_RTOL:
        raise _not_reachable(model, steps, residual)
    return _finish(model, x0, target, U, "min-norm")


def deadbeat_sequence(model, x0, *, target=None) -> ControlSequence:
    """Open-loop deadbeat: reach ``target`` in the fewest steps (the controllability index).

    For a single input the sequence is unique (``C_N`` square); with several
    inputs the minimum-norm one among those of minimal length is returned.

    Raises
    ------
    InfeasibleError
        The model is not controllable.

    Examples
    --------
    >>> from deadbeat.models import DiscreteModel
    >>> from deadbeat.synthesis import deadbeat_sequence
    >>> m = DiscreteModel([[1, 1], [0, 1]], [[0.5], [1]], 1.0)
    >>> deadbeat_sequence(m, [1, 0]).steps
    2
    """
    x0 = _vector(x0, model.n, "x0")
    index, dim = _controllability_index(model)
    if dim < model.n:
        raise _not_reachable(model, max(index, 1), float("nan"))
    seq = min_norm_sequence(model, x0, steps=index, target=target)
    return _finish(model, x0, seq.target, seq.U, "deadbeat")


# ----------------------------------------------------------------------------- minimax LP
@functools.cache
def _highs_ready() -> None:
    """Create the first HiGHS instance with stdout muted.

    HiGHS prints a copyright banner to the C-level stdout when the first
    instance in a process is created, which would corrupt ``--json`` output.
    """
    try:
        import highspy
    except ImportError:  # pragma: no cover - a dependency
        return
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            highspy.Highs()
    finally:
        os.dup2(saved, 1)
        os.close(saved)


class MinimaxProblem:
    """The minimax ``N``-step problem, built once and re-solved for new ``x0`` and targets.

    ``min t  s.t.  |u_i(k)| <= t umax_i,  x(N) = target``, an LP in
    ``v = u / umax`` with row-normalized equalities. It is a DPP-parametrized
    cvxpy problem (parameters ``x0`` and ``target``): cvxpy compiles it once,
    and each :meth:`solve` only refreshes the data and calls the solver
    (HiGHS by default, whose simplex vertex is then polished exactly).

    Parameters
    ----------
    model : DiscreteModel
    steps : int
        Horizon ``N``.
    umax : float or (m,) array_like, optional
        Per-input bounds. The optimum's value ``t`` is the largest
        ``|u_i| / umax_i``; ``t <= 1`` means the bounds can be met at this ``N``.
        Default 1 (minimize the largest ``|u|``).
    solver : str
        A cvxpy LP solver name (default ``"HIGHS"``; ``backend="cvxpy"`` only).
    backend : {"cvxpy", "highs"}
        ``"cvxpy"``: the DPP-parametrized cvxpy problem (any LP solver cvxpy
        knows). ``"highs"``: the same LP as one persistent HiGHS model whose
        equality bounds are updated per solve, so the dual simplex restarts
        from the previous optimal basis: about 20 times faster per re-solve
        (0.2 ms against 4 ms at ``N = 55`` on ``experiment``), for
        receding-horizon use. Both give the same polished vertex.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import MinimaxProblem
    >>> p = MinimaxProblem(load_model("experiment"), 13, umax=1300)
    >>> s = p.solve([-30, -10, 0, 0])
    >>> round(s.peak), s.status
    (1005, 'ok')
    >>> p.feasible([-300, -100, 0, 0])
    False
    """

    def __init__(self, model, steps: int, umax=None, *, solver: str = "HIGHS",
                 backend: str = "cvxpy"):
        if backend not in _BACKENDS:
            raise ModelError(f"backend must be one of {list(_BACKENDS)}, got {backend!r}")
        if backend == "highs" or solver.upper() == "HIGHS":
            _highs_ready()
        self.model = model
        self.steps = _steps(steps)
        self.umax = None if umax is None else _umax(umax, model.m)
        self.solver = "HIGHS" if backend == "highs" else solver
        self.backend = backend
        n, m = model.n, model.m
        weights = np.ones(m) if self.umax is None else self.umax
        C, AN = reachability_matrix(model.A, model.B, self.steps)
        Cs = C * np.tile(weights, self.steps)  # columns in units of umax
        row = np.linalg.norm(Cs, axis=1)
        row[row == 0] = 1.0
        D = 1.0 / row
        self._C = C
        self._AN = AN
        self._Cs = Cs * D[:, None]
        self._D = D
        self._weights = np.tile(weights, self.steps)
        self._last_key: tuple[bytes, bytes] | None = None
        self._last: tuple[np.ndarray, float] | None = None
        if backend == "highs":
            self._build_highs()
            return
        import cvxpy as cp

        self.x0 = cp.Parameter(n, name="x0")
        self.target = cp.Parameter(n, name="target")
        self._v = cp.Variable(self.steps * m, name="v")
        self._t = cp.Variable(name="t")
        rhs = np.diag(D) @ self.target - (D[:, None] * AN) @ self.x0
        self._problem = cp.Problem(
            cp.Minimize(self._t),
            [self._Cs @ self._v == rhs, cp.abs(self._v) <= self._t],
        )
        if not self._problem.is_dcp(dpp=True):  # pragma: no cover - construction guarantees it
            raise SolverError("the minimax problem is not DPP")

    def _build_highs(self) -> None:
        """The same LP as one persistent HiGHS model: columns ``[v, t]``, rows
        ``Cs v = r`` (only their bounds change per solve), ``v - t <= 0``, ``-v - t <= 0``.
        The simplex restarts from the previous optimal basis."""
        import highspy

        n = self._Cs.shape[0]
        nv = self._Cs.shape[1]
        inf = highspy.kHighsInf
        # column-wise: column j < nv holds Cs[:, j] (its nonzeros), +1 in row n + j and -1 in
        # row n + nv + j; the last column (t) holds -1 in the 2 nv bound rows
        keep = self._Cs != 0
        counts = keep.sum(axis=0) + 2
        start = np.zeros(nv + 2, dtype=np.int64)
        start[1:nv + 1] = np.cumsum(counts)
        start[nv + 1] = start[nv] + 2 * nv
        rows_of = np.broadcast_to(np.arange(n)[:, None], (n, nv))
        index = np.empty(start[-1], dtype=np.int32)
        value = np.empty(start[-1])
        ends = start[1:nv + 1]
        body = np.ones(start[nv], dtype=bool)
        body[ends - 1] = False
        body[ends - 2] = False
        index[: start[nv]][body] = rows_of.T[keep.T]
        value[: start[nv]][body] = self._Cs.T[keep.T]
        index[ends - 2] = n + np.arange(nv)
        value[ends - 2] = 1.0
        index[ends - 1] = n + nv + np.arange(nv)
        value[ends - 1] = -1.0
        index[start[nv]:] = n + np.arange(2 * nv)
        value[start[nv]:] = -1.0

        class A:  # the CSC arrays HiGHS takes
            indptr, indices, data = start, index, value

        lp = highspy.HighsLp()
        lp.num_col_ = nv + 1
        lp.num_row_ = n + 2 * nv
        lp.col_cost_ = np.r_[np.zeros(nv), 1.0]
        lp.col_lower_ = np.r_[np.full(nv, -inf), 0.0]
        lp.col_upper_ = np.full(nv + 1, inf)
        lp.row_lower_ = np.r_[np.zeros(n), np.full(2 * nv, -inf)]
        lp.row_upper_ = np.zeros(n + 2 * nv)
        lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
        lp.a_matrix_.start_ = A.indptr
        lp.a_matrix_.index_ = A.indices
        lp.a_matrix_.value_ = A.data
        h = highspy.Highs()
        h.setOptionValue("output_flag", False)
        status = h.passModel(lp)
        if status == highspy.HighsStatus.kError:  # pragma: no cover - construction guarantees
            raise SolverError("HiGHS rejected the minimax LP")
        self._highs = h
        self._eq_rows = np.arange(n, dtype=np.int32)

    # ------------------------------------------------------------------ core
    def _rhs(self, x0: np.ndarray, target: np.ndarray) -> np.ndarray:
        return self._D * (target - self._AN @ x0)

    def _solve_v(self, x0: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, float] | None:
        """The optimal scaled sequence ``v`` and value ``t``; ``None`` when unreachable."""
        import cvxpy as cp

        key = (x0.tobytes(), target.tobytes())
        if key == self._last_key:  # value() then solve() for the same x0: one LP
            return self._last
        out = self._solve_v_uncached(x0, target, cp)
        self._last_key, self._last = key, out
        return out

    def _solve_v_uncached(self, x0: np.ndarray, target: np.ndarray, cp):
        r = self._rhs(x0, target)
        if not np.any(r):
            return np.zeros(self._Cs.shape[1]), 0.0
        if self.backend == "highs":
            return self._solve_highs(r)
        self.x0.value = x0
        self.target.value = target
        try:
            self._problem.solve(solver=self.solver)
        except cp.error.SolverError as exc:
            raise SolverError(f"the minimax LP failed in {self.solver}: {exc}") from None
        status = self._problem.status
        if status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
            return None
        if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or self._v.value is None:
            raise SolverError(f"the minimax LP ended with status {status!r} in {self.solver}")
        v, t = self._polish(np.asarray(self._v.value, dtype=float), float(self._t.value), r)
        return v, t

    def _solve_highs(self, r: np.ndarray) -> tuple[np.ndarray, float] | None:
        import highspy

        h = self._highs
        h.changeRowsBounds(len(self._eq_rows), self._eq_rows, r, r)
        h.run()
        status = h.getModelStatus()
        if status == highspy.HighsModelStatus.kInfeasible:
            return None
        if status != highspy.HighsModelStatus.kOptimal:
            raise SolverError(f"the minimax LP ended with status {h.modelStatusToString(status)!r}"
                              " in HiGHS")
        x = np.asarray(h.getSolution().col_value, dtype=float)
        return self._polish(x[:-1], float(x[-1]), r)

    def _polish(self, v: np.ndarray, t: float, r: np.ndarray) -> tuple[np.ndarray, float]:
        """Solve the LP vertex's active set exactly: ``v_i = s_i t`` on the active entries.

        Unknowns: the free entries and ``t``; equations: ``Cs v = r``. Taken
        only if it stays a valid, no worse point (else the solver's point is kept).
        """
        Cs = self._Cs
        if t <= 0:
            return v, t
        active = np.abs(np.abs(v) - t) <= 1e-6 * t
        signs = np.sign(v[active])
        M = np.column_stack([Cs[:, ~active], Cs[:, active] @ signs])
        sol, *_ = scipy.linalg.lstsq(M, r, lapack_driver="gelsd")
        v_new = np.empty_like(v)
        v_new[~active] = sol[:-1]
        t_new = float(sol[-1])
        v_new[active] = signs * t_new
        ok = (
            t_new > 0
            and np.all(np.abs(v_new) <= t_new * (1 + 1e-9))
            and abs(t_new - t) <= 1e-6 * t
            and np.linalg.norm(Cs @ v_new - r) <= np.linalg.norm(Cs @ v - r) + 1e-15
        )
        return (v_new, t_new) if ok else (v, t)

    def _args(self, x0, target) -> tuple[np.ndarray, np.ndarray]:
        x0 = _vector(x0, self.model.n, "x0")
        target = (np.zeros(self.model.n) if target is None
                  else _vector(target, self.model.n, "target"))
        return x0, target

    # ------------------------------------------------------------------ public
    def value(self, x0, target=None) -> float:
        """The minimax value ``t`` (largest ``|u_i| / umax_i``); ``inf`` when unreachable."""
        x0, target = self._args(x0, target)
        out = self._solve_v(x0, target)
        return math.inf if out is None else out[1]

    def feasible(self, x0, target=None) -> bool:
        """Whether some sequence within the bounds reaches ``target`` in ``steps`` samples."""
        return self.value(x0, target) <= 1.0 + FEASIBILITY_RTOL

    def solve(self, x0, target=None) -> ControlSequence:
        """The minimax sequence for this ``x0`` and ``target``.

        Returns
        -------
        ControlSequence
            ``status`` ``"ok"`` when it meets ``umax`` (or there is no ``umax``),
            ``"exceeds-umax"`` when even the minimax sequence exceeds it.

        Raises
        ------
        InfeasibleError
            The target is not reachable in ``steps`` samples at all.
        SolverError
            The LP solver failed.
        """
        x0, target = self._args(x0, target)
        out = self._solve_v(x0, target)
        if out is None:
            raise _not_reachable(self.model, self.steps, float("inf"))
        v, t = out
        U = v * self._weights
        status = "ok"
        if self.umax is not None and t > 1.0 + FEASIBILITY_RTOL:
            status = "exceeds-umax"
        return _finish(self.model, x0, target, U, "minimax", status, self.umax)


def minimax_sequence(model, x0, *, steps: int, umax=None, target=None,
                     solver: str = "HIGHS") -> ControlSequence:
    """The ``N``-step sequence with the smallest largest ``|u_i(k)| / umax_i`` (an LP).

    Parameters
    ----------
    model : DiscreteModel
    x0 : (n,) array_like
    steps : int
    umax : float or (m,) array_like, optional
        Per-input bounds (weights of the peak; default 1).
    target : (n,) array_like, optional
        Required ``x(N)``; default the origin.
    solver : str
        cvxpy LP solver (default HiGHS).

    Returns
    -------
    ControlSequence
        ``status`` ``"exceeds-umax"`` when the bounds cannot be met at this ``N``.

    Raises
    ------
    InfeasibleError
        The target is not reachable in ``steps`` samples.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import minimax_sequence
    >>> s = minimax_sequence(load_model("experiment"), [-30, -10, 0, 0], steps=12, umax=1300)
    >>> round(s.peak), s.status
    (1438, 'exceeds-umax')
    """
    return MinimaxProblem(model, steps, umax, solver=solver).solve(x0, target)


# ----------------------------------------------------------------------------- bounded QP
def bounded_min_norm_sequence(model, x0, *, steps: int, umax, target=None,
                              eps: float = 1e-10) -> ControlSequence:
    """The minimum-norm ``N``-step sequence subject to ``|u_i(k)| <= umax_i`` (a QP, OSQP).

    Solved in ``v = u / umax`` with normalized equality rows; OSQP's solution
    polishing recovers the exact active set.

    Parameters
    ----------
    model : DiscreteModel
    x0 : (n,) array_like
    steps : int
    umax : float or (m,) array_like
    target : (n,) array_like, optional
    eps : float
        OSQP's absolute and relative tolerances.

    Raises
    ------
    InfeasibleError
        No sequence within the bounds reaches the target in ``steps`` samples
        (the minimax value is in the message), or it is not reachable at all.
    SolverError
        OSQP did not converge.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import bounded_min_norm_sequence
    >>> s = bounded_min_norm_sequence(load_model("experiment"), [-30, -10, 0, 0],
    ...                               steps=20, umax=1300)
    >>> bool(s.peak <= 1300 * (1 + 1e-6)), bool(s.final_error_norm < 1e-6)
    (True, True)
    """
    import osqp
    import scipy.sparse as sp

    steps = _steps(steps)
    x0 = _vector(x0, model.n, "x0")
    target = np.zeros(model.n) if target is None else _vector(target, model.n, "target")
    umax_v = _umax(umax, model.m)
    C, AN = reachability_matrix(model.A, model.B, steps)
    r = target - AN @ x0
    # reachable at all? (cheap SVD check, gives the right message)
    U0, residual = _lstsq_min_norm(C, r)
    if residual > REACH_RTOL:
        raise _not_reachable(model, steps, residual)
    w = np.tile(umax_v, steps)
    if np.all(np.abs(U0) <= w):  # the unbounded minimum-norm sequence already fits
        return _finish(model, x0, target, U0, "bounded-min-norm", "ok", umax_v)
    Cs = C * w
    row = np.linalg.norm(Cs, axis=1)
    row[row == 0] = 1.0
    Cs = Cs / row[:, None]
    rs = r / row
    N = Cs.shape[1]
    P = sp.diags(w**2 / np.max(w) ** 2, format="csc")
    Acon = sp.vstack([sp.csc_matrix(Cs), sp.identity(N, format="csc")], format="csc")
    lo = np.concatenate([rs, -np.ones(N)])
    hi = np.concatenate([rs, np.ones(N)])
    solver = osqp.OSQP()
    solver.setup(P, np.zeros(N), Acon, lo, hi, eps_abs=eps, eps_rel=eps, polishing=True,
                 max_iter=200000, verbose=False, eps_prim_inf=1e-9)
    res = solver.solve(raise_error=False)  # statuses are handled below
    status = str(res.info.status).lower()
    if "primal infeasible" in status:
        t = MinimaxProblem(model, steps, umax_v).value(x0, target)
        raise InfeasibleError(
            f"no sequence with |u| <= umax reaches the target in {steps} steps: the smallest "
            f"possible peak is {t:.6g} times umax (use more steps or a larger umax)"
        )
    if not status.startswith("solved") or res.x is None:
        # ADMM can stall on badly conditioned reachability matrices; the interior-point
        # solver Clarabel does not, at a higher cost per problem
        v = _bounded_min_norm_clarabel(Cs, rs, w / np.max(w), f"OSQP: {res.info.status}")
    else:
        v = np.asarray(res.x, dtype=float)
    v = np.clip(v, -1.0, 1.0)
    return _finish(model, x0, target, v * w, "bounded-min-norm", "ok", umax_v)


def _bounded_min_norm_clarabel(Cs: np.ndarray, rs: np.ndarray, weight: np.ndarray,
                               why: str) -> np.ndarray:
    """The bounded minimum-norm QP in scaled units, by Clarabel (the fallback of OSQP)."""
    import cvxpy as cp

    v = cp.Variable(Cs.shape[1])
    problem = cp.Problem(cp.Minimize(cp.sum_squares(cp.multiply(weight, v))),
                         [Cs @ v == rs, cp.abs(v) <= 1])
    try:
        problem.solve(solver=cp.CLARABEL)
    except cp.error.SolverError as exc:
        raise SolverError(f"the bounded minimum-norm QP failed ({why}; Clarabel: {exc})") from None
    if problem.status not in ("optimal", "optimal_inaccurate") or v.value is None:
        raise SolverError(f"the bounded minimum-norm QP failed ({why}; Clarabel: "
                          f"{problem.status})")
    return np.asarray(v.value, dtype=float)


# ----------------------------------------------------------------------------- minimum time
class MinimumTimeSearch:
    """Minimum-time bounded control: the smallest ``N`` at which ``|u_i| <= umax_i`` suffices.

    Feasibility at ``N`` is the minimax LP's value ``<= 1``. When the target is
    an equilibrium that a bounded input holds, feasibility is monotone in ``N``
    (reach it, then hold it), so the search doubles ``N`` until feasible and
    then bisects: ``O(log N)`` LPs, not ``N``. For any other target it scans
    ``N`` upward (the answer need not be monotone). One :class:`MinimaxProblem`
    per horizon is built and kept, so repeated searches (a receding-horizon
    controller) only re-solve.

    Parameters
    ----------
    model : DiscreteModel
    umax : float or (m,) array_like
    max_steps : int
        Largest horizon tried.
    solver : str
        cvxpy LP solver (``backend="cvxpy"`` only).
    backend : {"highs", "cvxpy"}
        The :class:`MinimaxProblem` backend; default ``"highs"`` (persistent,
        warm-started: a receding-horizon controller re-solves every sample).

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import MinimumTimeSearch
    >>> search = MinimumTimeSearch(load_model("experiment"), umax=1300)
    >>> search.solve([-30, -10, 0, 0]).steps
    13
    """

    def __init__(self, model, umax, *, max_steps: int = DEFAULT_MAX_STEPS,
                 solver: str = "HIGHS", backend: str = "highs"):
        if backend not in _BACKENDS:
            raise ModelError(f"backend must be one of {list(_BACKENDS)}, got {backend!r}")
        self.model = model
        self.umax = _umax(umax, model.m)
        self.max_steps = _steps(max_steps, "max_steps")
        self.solver = solver
        self.backend = backend
        self._problems: dict[int, MinimaxProblem] = {}
        #: Horizons whose LP was solved by the last search, in order.
        self.tried: list[int] = []

    def problem(self, steps: int) -> MinimaxProblem:
        """The (cached) minimax problem at horizon ``steps``."""
        steps = _steps(steps)
        if steps not in self._problems:
            self._problems[steps] = MinimaxProblem(self.model, steps, self.umax,
                                                   solver=self.solver, backend=self.backend)
        return self._problems[steps]

    def _feasible(self, steps: int, x0, target) -> bool:
        self.tried.append(steps)
        return self.problem(steps).value(x0, target) <= 1.0 + FEASIBILITY_RTOL

    def _held_by_bounded_input(self, target: np.ndarray) -> bool:
        A, B = self.model.A, self.model.B
        d = target - A @ target
        if not np.any(d):
            return True
        u, *_ = scipy.linalg.lstsq(B, d)
        scale = np.linalg.norm(A, 2) * np.linalg.norm(target) + np.linalg.norm(d)
        return (np.linalg.norm(B @ u - d) <= REACH_RTOL * scale
                and bool(np.all(np.abs(u) <= self.umax)))

    def steps(self, x0, target=None, *, hint: int | None = None) -> int:
        """The minimum number of steps (0 when ``x0`` is the target).

        Parameters
        ----------
        hint : int, optional
            A guess (a receding-horizon controller passes last step's answer
            minus one); the doubling starts there, in both directions.

        Raises
        ------
        InfeasibleError
            Not reachable within ``max_steps``.
        """
        x0 = _vector(x0, self.model.n, "x0")
        target = np.zeros(self.model.n) if target is None else _vector(target, self.model.n,
                                                                       "target")
        self.tried = []
        if np.array_equal(x0, target):
            return 0
        top = self.max_steps
        if not self._held_by_bounded_input(target):
            for N in range(1, top + 1):
                if self._feasible(N, x0, target):
                    return N
            raise self._too_far(x0, target)
        # bracket: lo infeasible (0 counts as infeasible), hi feasible
        if hint is not None and 1 <= int(hint) <= top:
            start = int(hint)
        else:
            start = 1
        if self._feasible(start, x0, target):
            hi, lo, gap = start, 0, 1
            while hi - gap >= 1:  # walk down by doubling gaps
                probe = hi - gap
                if self._feasible(probe, x0, target):
                    hi, gap = probe, gap * 2
                else:
                    lo = probe
                    break
            else:
                lo = 0
        else:
            lo, step = start, 1
            while True:
                probe = min(lo + step, top)
                if self._feasible(probe, x0, target):
                    hi = probe
                    break
                if probe == top:
                    raise self._too_far(x0, target)
                lo, step = probe, step * 2
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if self._feasible(mid, x0, target):
                hi = mid
            else:
                lo = mid
        return hi

    def _too_far(self, x0, target) -> InfeasibleError:
        t = self.problem(self.max_steps).value(x0, target)
        extra = ("the target is not reachable" if math.isinf(t)
                 else f"at {self.max_steps} steps the smallest peak is {t:.4g} times umax")
        return InfeasibleError(
            f"no sequence with |u| <= umax = {self.umax.tolist()} reaches the target within "
            f"max_steps = {self.max_steps}: {extra}"
        )

    def solve(self, x0, target=None, *, hint: int | None = None) -> ControlSequence:
        """The minimax sequence at the minimum number of steps (``method="min-time"``)."""
        x0 = _vector(x0, self.model.n, "x0")
        target = np.zeros(self.model.n) if target is None else _vector(target, self.model.n,
                                                                       "target")
        N = self.steps(x0, target, hint=hint)
        if N == 0:
            return _finish(self.model, x0, target, np.zeros((0, self.model.m)), "min-time",
                           "ok", self.umax)
        seq = self.problem(N).solve(x0, target)
        return _finish(self.model, x0, target, seq.U, "min-time", seq.status, self.umax)


def min_time_sequence(model, x0, *, umax, target=None, max_steps: int = DEFAULT_MAX_STEPS,
                      solver: str = "HIGHS", backend: str = "highs") -> ControlSequence:
    """The fewest steps in which ``|u_i| <= umax_i`` reaches ``target``; its minimax sequence.

    The number of steps is found on the problem's own structure
    (:class:`SaturatingDual`, as the saturating controller does): for each
    horizon tried, the bounded minimum-norm sequence proves it reachable, or a
    direction ``d`` with ``r_N' d`` above the reachable set's support function
    proves it (and every shorter horizon) unreachable. The minimax LP
    (:class:`MinimumTimeSearch`, the tests' reference) decides only where the
    structured solver cannot within its iteration cap (a target within about
    1e-9 of a reachable set's boundary), and for a target that the model does
    not hold with zero command. The returned sequence is the minimax one at that
    number of steps (one LP, ``solver`` and ``backend`` as in :class:`MinimaxProblem`).

    Raises
    ------
    InfeasibleError
        Not reachable within ``max_steps``.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import min_time_sequence
    >>> s = min_time_sequence(load_model("experiment"), [-30, -10, 0, 0], umax=1300)
    >>> s.steps, round(s.peak)
    (13, 1005)
    """
    search = MinimumTimeSearch(model, umax, max_steps=max_steps, solver=solver, backend=backend)
    x0 = _vector(x0, model.n, "x0")
    target = np.zeros(model.n) if target is None else _vector(target, model.n, "target")
    if np.array_equal(x0, target):
        return search.solve(x0, target)
    steps = _structured_min_steps(model, x0 - target, search) if _is_fixed_point(
        model, target) else None
    if steps is None:
        return search.solve(x0, target)
    problem = search.problem(steps)
    out = problem._solve_v(x0, target)
    if out is None:  # pragma: no cover - the structure proved `steps` reachable
        raise _not_reachable(model, steps, float("inf"))
    v, t = out
    status = "exceeds-umax" if t > 1.0 + FEASIBILITY_RTOL else "ok"
    return _finish(model, x0, target, v * problem._weights, "min-time", status, search.umax)


#: The structured minimum-time search starts with this many steps and doubles them (up to
#: ``max_steps``) while the target is proven out of reach: the reachable sets' rows are built
#: only as far as needed (64 covers the library's moves at their limits).
STRUCTURED_FIRST_HORIZON = 64


def _is_fixed_point(model, target: np.ndarray) -> bool:
    """``A target == target`` (to rounding): the target is held by zero command."""
    scale = np.linalg.norm(model.A, 2) * np.linalg.norm(target) + np.linalg.norm(target)
    return bool(np.linalg.norm(model.A @ target - target) <= REACH_RTOL * max(scale, 1e-300))


def _structured_min_steps(model, e: np.ndarray, search: MinimumTimeSearch) -> int | None:
    """The minimum number of steps from the error ``e`` on the dual's structure.

    ``None`` when only the LP can decide (undecided horizons within the iteration
    cap, or reachable sets too large for floating point). Raises the search's
    ``InfeasibleError`` when ``max_steps`` is proven too few.
    """
    from ._dual import STEP_ITERATIONS, SaturatingDual

    top = search.max_steps
    horizon = min(STRUCTURED_FIRST_HORIZON, top)
    mu = direction = None
    while True:
        dual = SaturatingDual(model.A, model.B, search.umax, horizon=horizon, index=model.n)
        if not (np.all(np.isfinite(dual.rows)) and np.all(np.isfinite(dual.powers))):
            return None
        R = dual.targets(e / dual.x_scale)
        found = dual.search(R, mu=mu, direction=direction, budget=4 * STEP_ITERATIONS)
        if found.horizon is not None:
            if found.proven_minimal:
                return found.horizon
            return None
        if found.certified < horizon:  # undecided at the largest horizon
            return None
        if horizon >= top:
            zero = np.zeros(model.n)
            raise search._too_far(e, zero)
        horizon = min(2 * horizon, top)
        direction = found.certificate
        mu = None
