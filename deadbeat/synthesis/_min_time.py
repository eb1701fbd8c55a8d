"""Minimum-time bounded control: the fewest steps in which ``|u_i| <= umax_i`` reaches a target."""

from __future__ import annotations

import math
import warnings

import numpy as np
import scipy.linalg

from .._checks import one_of, renamed
from ..errors import InfeasibleError
from ._minimax import BACKENDS, MinimaxProblem
from ._sequence_common import (
    FEASIBILITY_RTOL,
    REACH_RTOL,
    ControlSequence,
    _finish,
    _not_reachable,
    _start_and_target,
    _steps,
    _umax,
)

__all__ = ["MinimumTimeSearch", "min_time_sequence", "DEFAULT_MAX_HORIZON"]

#: Default largest horizon the minimum-time search tries.
DEFAULT_MAX_HORIZON = 1000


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
    max_horizon : int
        Largest horizon tried.
    solver : str
        cvxpy LP solver (``backend="cvxpy"`` only).
    backend : {"highs", "cvxpy"}
        The :class:`MinimaxProblem` backend; default ``"highs"`` (persistent,
        warm-started: a receding-horizon controller re-solves every sample).
    max_steps : int, optional
        Deprecated name of ``max_horizon`` (warns).

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import MinimumTimeSearch
    >>> search = MinimumTimeSearch(load_model("experiment"), umax=1300)
    >>> search.solve([-30, -10, 0, 0]).steps
    13
    """

    def __init__(self, model, umax, *, max_horizon: int = DEFAULT_MAX_HORIZON,
                 solver: str = "HIGHS", backend: str = "highs", max_steps: int | None = None):
        one_of(backend, BACKENDS, "backend")
        self.model = model
        self.umax = _umax(umax, model.m)
        max_horizon = renamed(max_horizon, max_steps, "max_horizon", "max_steps",
                              default=DEFAULT_MAX_HORIZON)
        self.max_horizon = _steps(max_horizon, "max_horizon")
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

    @property
    def max_steps(self) -> int:
        """Deprecated name of :attr:`max_horizon`."""
        warnings.warn("MinimumTimeSearch.max_steps is deprecated: use max_horizon",
                      DeprecationWarning, stacklevel=2)
        return self.max_horizon

    def steps(self, x0, target=None, *, hint: int | None = None) -> int:
        """Deprecated name of :meth:`min_steps` (``steps`` is a count, not a method)."""
        warnings.warn("MinimumTimeSearch.steps() is deprecated: use min_steps()",
                      DeprecationWarning, stacklevel=2)
        return self.min_steps(x0, target, hint=hint)

    def min_steps(self, x0, target=None, *, hint: int | None = None) -> int:
        """The minimum number of steps (0 when ``x0`` is the target).

        Parameters
        ----------
        hint : int, optional
            A guess (a receding-horizon controller passes last step's answer
            minus one); the doubling starts there, in both directions.

        Raises
        ------
        InfeasibleError
            Not reachable within ``max_horizon``.
        """
        x0, target = _start_and_target(self.model, x0, target)
        self.tried = []
        if np.array_equal(x0, target):
            return 0
        top = self.max_horizon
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
        t = self.problem(self.max_horizon).value(x0, target)
        extra = ("the target is not reachable" if math.isinf(t)
                 else f"at {self.max_horizon} steps the smallest peak is {t:.4g} times umax")
        return InfeasibleError(
            f"no sequence with |u| <= umax = {self.umax.tolist()} reaches the target within "
            f"max_horizon = {self.max_horizon}: {extra}"
        )

    def solve(self, x0, target=None, *, hint: int | None = None) -> ControlSequence:
        """The minimax sequence at the minimum number of steps (``method="min-time"``)."""
        x0, target = _start_and_target(self.model, x0, target)
        N = self.min_steps(x0, target, hint=hint)
        if N == 0:
            return _finish(self.model, x0, target, np.zeros((0, self.model.m)), "min-time",
                           "ok", self.umax)
        seq = self.problem(N).solve(x0, target)
        return _finish(self.model, x0, target, seq.U, "min-time", seq.status, self.umax)


def min_time_sequence(model, x0, *, umax, target=None, max_horizon: int = DEFAULT_MAX_HORIZON,
                      solver: str = "HIGHS", backend: str = "highs",
                      max_steps: int | None = None) -> ControlSequence:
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

    ``max_steps`` is the deprecated name of ``max_horizon`` (warns).

    Raises
    ------
    InfeasibleError
        Not reachable within ``max_horizon``.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import min_time_sequence
    >>> s = min_time_sequence(load_model("experiment"), [-30, -10, 0, 0], umax=1300)
    >>> s.steps, round(s.peak)
    (13, 1005)
    """
    max_horizon = renamed(max_horizon, max_steps, "max_horizon", "max_steps",
                          default=DEFAULT_MAX_HORIZON)
    search = MinimumTimeSearch(model, umax, max_horizon=max_horizon, solver=solver,
                               backend=backend)
    x0, target = _start_and_target(model, x0, target)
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
    return _finish(model, x0, target, v * problem.weights, "min-time", status, search.umax)


#: The structured minimum-time search starts with this many steps and doubles them (up to
#: ``max_horizon``) while the target is proven out of reach: the reachable sets' rows are built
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
    ``InfeasibleError`` when ``max_horizon`` is proven too few.
    """
    from ._dual import STEP_ITERATIONS, SaturatingDual

    top = search.max_horizon
    horizon = min(STRUCTURED_FIRST_HORIZON, top)
    mu = direction = None
    while True:
        dual = SaturatingDual(model.A, model.B, search.umax, qp_horizon=horizon, index=model.n)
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
