"""The minimax N-step problem: the smallest largest ``|u_i(k)| / umax_i`` that reaches a target.

One LP, ``min t  s.t.  |v| <= t,  Cs v = D r``, in scaled units ``v = u / umax``
(:func:`._sequence_common.scaled_rows`). How it is solved is a strategy behind one
interface, ``solve(rhs) -> (v, t) | None`` (None: infeasible):

- :class:`CvxpyMinimaxLP`: a DPP-parametrized cvxpy problem (parameter: the
  right-hand side), compiled once, any LP solver cvxpy knows;
- :class:`HighsMinimaxLP`: one persistent HiGHS model whose equality bounds are
  updated per solve, so the dual simplex restarts from the previous optimal basis.

Both points are then polished on the vertex's active set, so the target is met to
rounding error, not to the solver's feasibility tolerance.
"""

from __future__ import annotations

import functools
import math
import os
import sys

import numpy as np
import scipy.linalg

from .._checks import one_of
from ..errors import SolverError
from ._sequence_common import (
    FEASIBILITY_RTOL,
    ControlSequence,
    _finish,
    _not_reachable,
    _start_and_target,
    _steps,
    _umax,
    reachability_matrix,
    scaled_rows,
)

__all__ = ["MinimaxProblem", "minimax_sequence", "CvxpyMinimaxLP", "HighsMinimaxLP", "BACKENDS"]

#: An entry of an LP vertex within this fraction of ``t`` counts as at the bound (active)
#: when the vertex is polished; the polished value may move ``t`` by no more than it.
ACTIVE_RTOL = 1e-6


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



class CvxpyMinimaxLP:
    """The minimax LP as a DPP-parametrized cvxpy problem (compiled once, re-solved per rhs).

    Parameters
    ----------
    Cs : (n, N m) ndarray
        Scaled equality rows.
    solver : str
        A cvxpy LP solver name.

    Attributes
    ----------
    columns : int
        Unknowns ``v`` (``N m``).
    problem : cvxpy.Problem
        The compiled problem; its one parameter is :attr:`rhs`.
    """

    def __init__(self, Cs: np.ndarray, solver: str = "HIGHS"):
        import cvxpy as cp

        if str(solver).upper() == "HIGHS":
            _highs_ready()
        self.solver = solver
        self.columns = Cs.shape[1]
        self.rhs = cp.Parameter(Cs.shape[0], name="rhs")
        self._v = cp.Variable(Cs.shape[1], name="v")
        self._t = cp.Variable(name="t")
        self.problem = cp.Problem(cp.Minimize(self._t),
                                  [Cs @ self._v == self.rhs, cp.abs(self._v) <= self._t])
        if not self.problem.is_dcp(dpp=True):  # pragma: no cover - construction guarantees it
            raise SolverError("the minimax problem is not DPP")

    def solve(self, r: np.ndarray) -> tuple[np.ndarray, float] | None:
        """The LP's point ``(v, t)`` for the right-hand side ``r``; None when infeasible."""
        import cvxpy as cp

        self.rhs.value = r
        try:
            self.problem.solve(solver=self.solver)
        except cp.error.SolverError as exc:
            raise SolverError(f"the minimax LP failed in {self.solver}: {exc}") from None
        status = self.problem.status
        if status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
            return None
        if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or self._v.value is None:
            raise SolverError(f"the minimax LP ended with status {status!r} in {self.solver}")
        return np.asarray(self._v.value, dtype=float), float(self._t.value)


class HighsMinimaxLP:
    """The minimax LP as one persistent HiGHS model, warm-started from the last basis.

    Columns ``[v, t]``; rows ``Cs v = r`` (only their bounds change per solve),
    ``v - t <= 0`` and ``-v - t <= 0``. About 20 times faster per re-solve than
    :class:`CvxpyMinimaxLP` (0.2 ms against 4 ms at ``N = 55`` on ``experiment``).

    Attributes
    ----------
    columns : int
        Unknowns ``v`` (``N m``).
    highs : highspy.Highs
        The persistent model.
    """

    def __init__(self, Cs: np.ndarray, solver: str = "HIGHS"):
        import highspy

        _highs_ready()
        self.solver = "HIGHS"
        n, nv = Cs.shape
        self.columns = nv
        inf = highspy.kHighsInf
        # column-wise: column j < nv holds Cs[:, j] (its nonzeros), +1 in row n + j and -1 in
        # row n + nv + j; the last column (t) holds -1 in the 2 nv bound rows
        keep = Cs != 0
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
        value[: start[nv]][body] = Cs.T[keep.T]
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
        self.highs = h
        self._eq_rows = np.arange(n, dtype=np.int32)


    def solve(self, r: np.ndarray) -> tuple[np.ndarray, float] | None:
        """The LP's point ``(v, t)`` for the right-hand side ``r``; None when infeasible."""
        import highspy

        h = self.highs
        h.changeRowsBounds(len(self._eq_rows), self._eq_rows, r, r)
        h.run()
        status = h.getModelStatus()
        if status == highspy.HighsModelStatus.kInfeasible:
            return None
        if status != highspy.HighsModelStatus.kOptimal:
            raise SolverError(f"the minimax LP ended with status {h.modelStatusToString(status)!r}"
                              " in HiGHS")
        x = np.asarray(h.getSolution().col_value, dtype=float)
        return x[:-1], float(x[-1])


#: The LP strategies by name (``MinimaxProblem(backend=...)``).
BACKENDS = {"cvxpy": CvxpyMinimaxLP, "highs": HighsMinimaxLP}


def _polish(Cs: np.ndarray, v: np.ndarray, t: float, r: np.ndarray) -> tuple[np.ndarray, float]:
    """Solve the LP vertex's active set exactly: ``v_i = s_i t`` on the active entries.

    Unknowns: the free entries and ``t``; equations: ``Cs v = r``. Taken
    only if it stays a valid, no worse point (else the solver's point is kept).
    """
    if t <= 0:
        return v, t
    active = np.abs(np.abs(v) - t) <= ACTIVE_RTOL * t
    signs = np.sign(v[active])
    M = np.column_stack([Cs[:, ~active], Cs[:, active] @ signs])
    sol, *_ = scipy.linalg.lstsq(M, r, lapack_driver="gelsd")
    v_new = np.empty_like(v)
    v_new[~active] = sol[:-1]
    t_new = float(sol[-1])
    v_new[active] = signs * t_new
    ok = (
        t_new > 0
        and np.all(np.abs(v_new) <= t_new * (1 + FEASIBILITY_RTOL))
        and abs(t_new - t) <= ACTIVE_RTOL * t
        and np.linalg.norm(Cs @ v_new - r) <= np.linalg.norm(Cs @ v - r) + 1e-15
    )
    return (v_new, t_new) if ok else (v, t)


class MinimaxProblem:
    """The minimax ``N``-step problem, built once and re-solved for new ``x0`` and targets.

    ``min t  s.t.  |u_i(k)| <= t umax_i,  x(N) = target``, an LP in
    ``v = u / umax`` with row-normalized equalities, solved by the strategy
    :attr:`lp` (:data:`BACKENDS`): it is built once, and each :meth:`solve` only
    refreshes the right-hand side and calls the solver (HiGHS by default, whose
    simplex vertex is then polished exactly).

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
        :class:`CvxpyMinimaxLP` (any LP solver cvxpy knows) or
        :class:`HighsMinimaxLP` (persistent, warm-started: for receding-horizon
        use). Both give the same polished vertex.

    Attributes
    ----------
    lp : CvxpyMinimaxLP or HighsMinimaxLP
        The LP strategy.
    weights : (steps * m,) ndarray
        ``umax`` tiled over the horizon: ``U = v * weights``.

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
        one_of(backend, tuple(BACKENDS), "backend")
        self.model = model
        self.steps = _steps(steps)
        self.umax = None if umax is None else _umax(umax, model.m)
        self.backend = backend
        weights = np.ones(model.m) if self.umax is None else self.umax
        C, AN = reachability_matrix(model.A, model.B, self.steps)
        self.weights = np.tile(weights, self.steps)
        self._AN = AN
        self._Cs, self._D = scaled_rows(C, self.weights)
        #: The LP strategy (:data:`BACKENDS`).
        self.lp = BACKENDS[backend](self._Cs, solver)
        self.solver = self.lp.solver
        self._last_key: tuple[bytes, bytes] | None = None
        self._last: tuple[np.ndarray, float] | None = None

    # ------------------------------------------------------------------ core
    def _solve_v(self, x0: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, float] | None:
        """The optimal scaled sequence ``v`` and value ``t``; ``None`` when unreachable."""
        key = (x0.tobytes(), target.tobytes())
        if key == self._last_key:  # value() then solve() for the same x0: one LP
            return self._last
        out = self._solve_v_uncached(x0, target)
        self._last_key, self._last = key, out
        return out

    def _solve_v_uncached(self, x0: np.ndarray, target: np.ndarray):
        r = self._D * (target - self._AN @ x0)
        if not np.any(r):
            return np.zeros(self._Cs.shape[1]), 0.0
        out = self.lp.solve(r)
        return None if out is None else _polish(self._Cs, *out, r)

    def _args(self, x0, target) -> tuple[np.ndarray, np.ndarray]:
        return _start_and_target(self.model, x0, target)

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
        U = v * self.weights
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
