"""The bounded minimum-norm N-step sequence: a QP in scaled units (OSQP, Clarabel fallback)."""

from __future__ import annotations

import numpy as np

from ..errors import InfeasibleError, SolverError
from ._minimax import MinimaxProblem
from ._sequence_common import (
    REACH_RTOL,
    ControlSequence,
    _finish,
    _lstsq_min_norm,
    _not_reachable,
    _start_and_target,
    _steps,
    _umax,
    reachability_matrix,
    scaled_rows,
)

__all__ = ["bounded_min_norm_sequence"]

#: OSQP's iteration cap: far above what a polished solve of the library's moves takes;
#: a stall beyond it goes to Clarabel.
OSQP_MAX_ITER = 200_000
#: OSQP's primal-infeasibility tolerance (the scaled rows have unit norm).
OSQP_PRIMAL_INFEASIBLE_TOL = 1e-9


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
    x0, target = _start_and_target(model, x0, target)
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
    Cs, D = scaled_rows(C, w)
    rs = D * r
    N = Cs.shape[1]
    P = sp.diags(w**2 / np.max(w) ** 2, format="csc")
    Acon = sp.vstack([sp.csc_matrix(Cs), sp.identity(N, format="csc")], format="csc")
    lo = np.concatenate([rs, -np.ones(N)])
    hi = np.concatenate([rs, np.ones(N)])
    solver = osqp.OSQP()
    solver.setup(P, np.zeros(N), Acon, lo, hi, eps_abs=eps, eps_rel=eps, polishing=True,
                 max_iter=OSQP_MAX_ITER, verbose=False,
                 eps_prim_inf=OSQP_PRIMAL_INFEASIBLE_TOL)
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
