"""Shared numerics of linear discrete-time systems ``x(k+1) = A x(k) + B u(k)``.

The lowest layer beside :mod:`deadbeat.errors`: models, synthesis, analysis
and hardware all use it, and it imports none of them. One definition each of

- **runs**: :func:`simulate` (open loop, batched), :func:`run_feedback`
  (any law ``u = law(e)``, one step at a time), :func:`run_saturated`
  (many saturated linear loops ``e+ = A e + B sat(G e)`` at once);
- **reachability**: :func:`matrix_powers`, :func:`reachability_matrix`,
  :func:`controllability_indices`, :func:`controllability_index`,
  :func:`nilpotency_residual`, :func:`is_nilpotent`;
- **how a run ends**: :func:`settled_step` / :func:`settled_steps` and
  :func:`classify_tail` (settled, limit cycle, diverging, decaying, offset),
  with :func:`is_limit_cycle` as its yes/no;
- **modes**: :func:`lightly_damped_modes`, :func:`is_lightly_damped`,
  :func:`eigenvalue_period` and the Schur + Sylvester :func:`modal_split`.

Settled
-------
A run ``e(0) .. e(K)`` is settled from step ``k`` when every component stays
within its tolerance, ``|e_i(j)| <= tol_i`` for every ``j`` from ``k`` to the
end, and that final stretch holds at least ``hold`` samples. ``tol`` may be
one number or one per component (a rig judges positions in counts and
one-sample differences in counts per sample: its state is both). The default
``hold = 1`` only asks the last sample to be inside; a rig that must *stay*
still asks for its settle time in samples. The default tolerance is
:data:`SETTLE_FRACTION` of the largest initial error component
(:func:`default_settle_tol`).

Limit cycle
-----------
Two definitions existed: the analysis layer's (period from the repeating
saturation pattern or the zero crossings of the tail's dominant component,
per-period amplitude change within 2%) and the rig procedure's (peak-to-peak
swing above ``2 tol`` in both halves of a window, the second at least half
the first, four sign changes of the difference). The analysis definition wins:
it measures the period, it is scale-free, and it tells a decaying ring from a
sustained oscillation (the rig rule calls a belt mode decaying by 10% per
period over a one-second window a limit cycle: ``0.9^4.5 = 0.62 >= 0.5``). From
the rig rule it keeps what the analysis rule lacked, the swing test: an
oscillation whose swing stays within the settling band is not a limit cycle
(quantization jitter of an encoder that stiction holds off target).
:func:`classify_tail` states it in full.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .errors import ArgumentError

__all__ = [
    "simulate",
    "run_feedback",
    "run_saturated",
    "matrix_powers",
    "reachability_matrix",
    "controllability_indices",
    "controllability_index",
    "nilpotency_residual",
    "is_nilpotent",
    "default_settle_tol",
    "settled_step",
    "settled_steps",
    "TailVerdict",
    "OUTCOMES",
    "classify_tail",
    "is_limit_cycle",
    "Mode",
    "is_lightly_damped",
    "lightly_damped_modes",
    "eigenvalue_period",
    "ModalSplit",
    "modal_split",
    "SETTLE_FRACTION",
    "DEFAULT_HOLD",
    "AMPLITUDE_DRIFT_TOL",
    "OFFSET_RTOL",
    "MIN_PERIODS",
    "MAX_DAMPING",
    "RIGID_TOL",
    "NILPOTENT_RTOL",
    "MODAL_MIN_STEPS",
    "MODAL_COND_LIMIT",
]

# --------------------------------------------------------------------- constants
#: Default settling tolerance, as a fraction of the largest initial error component
#: (``tol = 1e-3 * max|e0_i|``: 0.03 counts for the paper's 30-count move, far below the
#: encoder's one count, so "settled" means the linear run has really converged).
SETTLE_FRACTION = 1e-3
#: Default number of final samples a settled run must hold: one, the last sample. A
#: simulated linear run's end decides (nothing disturbs it later); a rig asks for more.
DEFAULT_HOLD = 1
#: Per-period relative amplitude change below which an oscillation counts as sustained.
#: The paper's 31-sample cycle fluctuates by +-7% from period to period (it is
#: quasi-periodic); a least-squares trend over the tail's periods is well inside 2%.
AMPLITUDE_DRIFT_TOL = 0.02
#: A tail that varies by less than this (relative) is a constant offset, not an oscillation.
OFFSET_RTOL = 1e-9
#: Fewest full periods the tail must hold before a period is reported (two cycles: one
#: alone cannot tell a period from a transient).
MIN_PERIODS = 2
#: A complex eigenvalue pair counts as a lightly damped mode when its damping ratio is below
#: this (the belt modes of the paper's models have 0.2-0.21; heavier damping needs no shaper
#: and no robust design).
MAX_DAMPING = 0.5
#: An eigenvalue within this distance of 1 is a rigid-body (integrator) eigenvalue, and one
#: whose imaginary part is below it is real: a double eigenvalue splits by ~sqrt(eps) = 1.5e-8
#: under rounding, well below this.
RIGID_TOL = 1e-6
#: Relative residual ``||M^k||_2 / max(1, ||A||_2^k)`` below which a closed loop counts as
#: nilpotent of index ``k``. Rounding gives about ``k eps`` times the conditioning of the
#: deadbeat gain (1e-14 on the library's models); 1e-8 leaves room for ill-conditioned pairs
#: while any real nonzero eigenvalue (``|lambda|^k >= 1e-8``) fails it.
NILPOTENT_RTOL = 1e-8
#: Open-loop runs at least this long use the modal recursion (:func:`simulate`); shorter
#: ones are faster as a plain loop.
MODAL_MIN_STEPS = 1000
#: The modal recursion is used while the eigenvector matrix is this well conditioned (its
#: rounding then stays below ~1e-10 relative); else the plain loop.
MODAL_COND_LIMIT = 1e6
#: Magnitudes flushed to zero in :func:`run_saturated` (far below any tolerance): a settled
#: deadbeat run decays through subnormal numbers, whose arithmetic is ~100x slower.
_FLUSH_BELOW = 1e-280
_FLUSH_EVERY = 4

#: What :func:`classify_tail` can say of a run.
OUTCOMES = ("settled", "limit-cycle", "diverging", "decaying", "offset", "undecided")


# --------------------------------------------------------------------- runs
def simulate(A, B, x0, U, *, method: str = "auto") -> np.ndarray:
    """States ``x(0) .. x(N)`` of ``x(k+1) = A x(k) + B u(k)``, one run or a batch.

    Parameters
    ----------
    A : (n, n) array_like
    B : (n, m) array_like
    x0 : (n,) or (P, n) array_like
        Initial state(s); a 2-D ``x0`` runs ``P`` runs at once.
    U : (N, m) or (P, N, m) array_like
        Inputs, one row per step (shared by every run when 2-D).
    method : {"auto", "loop", "modal"}
        ``"loop"``: the recursion itself. ``"modal"``: in the eigenvector basis each
        mode is a first-order recursion that ``scipy.signal.lfilter`` runs in C
        (accurate while the eigenvectors are well conditioned). ``"auto"``: modal
        for runs of at least :data:`MODAL_MIN_STEPS` steps of a single run when
        the eigenvector matrix's condition number is below :data:`MODAL_COND_LIMIT`
        (a rigid-body Jordan block is not), else the loop.

    Returns
    -------
    (N+1, n) or (P, N+1, n) ndarray

    Raises
    ------
    ArgumentError
        Shapes that do not fit, or an unknown ``method``.

    Examples
    --------
    >>> from deadbeat._linear import simulate
    >>> simulate([[1.0, 1.0], [0.0, 1.0]], [[0.5], [1.0]], [0.0, 0.0], [[1.0], [-1.0]]).tolist()
    [[0.0, 0.0], [0.5, 1.0], [1.0, 0.0]]
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    if B.ndim == 1:
        B = B.reshape(-1, 1)
    n, m = B.shape
    if A.shape != (n, n):
        raise ArgumentError(f"A must be {n}x{n} (like B's {n} rows), got shape {A.shape}")
    if method not in ("auto", "loop", "modal"):
        raise ArgumentError(f"method must be one of auto, loop, modal, got {method!r}")
    x0 = np.asarray(x0, dtype=float)
    batched = x0.ndim == 2
    X0 = x0.reshape(-1, n) if x0.size % n == 0 and x0.ndim <= 2 else None
    if X0 is None or (not batched and x0.size != n):
        raise ArgumentError(f"x0 must have {n} entries (one per state), got shape {x0.shape}")
    U = np.asarray(U, dtype=float)
    if U.ndim == 1:
        U = U.reshape(-1, 1) if m == 1 else U.reshape(1, -1)
    if U.ndim == 2:
        U = np.broadcast_to(U, (X0.shape[0],) + U.shape)
    if U.ndim != 3 or U.shape[0] != X0.shape[0] or U.shape[2] != m:
        raise ArgumentError(f"U must be (N, {m}) or ({X0.shape[0]}, N, {m}), got {U.shape}")
    N = U.shape[1]
    if method == "modal" or (method == "auto" and not batched and N >= MODAL_MIN_STEPS):
        X = _simulate_modal(A, B, X0[0], U[0], force=method == "modal")
        if X is not None:
            return X
    # Time-major: each step reads and writes one contiguous (P, n) block.
    X = np.empty((N + 1, X0.shape[0], n))
    X[0] = X0
    At, Bt = A.T, B.T
    Ut = U.transpose(1, 0, 2)
    for k in range(N):
        np.add(X[k] @ At, Ut[k] @ Bt, out=X[k + 1])
    X = X.transpose(1, 0, 2)
    return X if batched else X[0]


def _simulate_modal(A, B, x0, U, *, force: bool) -> np.ndarray | None:
    lam, V = np.linalg.eig(A)
    if not force and np.linalg.cond(V) > MODAL_COND_LIMIT:
        return None
    import scipy.signal

    drive = np.linalg.solve(V, np.c_[x0.astype(complex), B @ U.T])  # (n, N+1)
    Z = np.empty_like(drive)
    for i, li in enumerate(lam):  # z(0) = z0, z(k+1) = lam z(k) + b(k)
        Z[i] = scipy.signal.lfilter([1.0], [1.0, -li], drive[i])
    return np.real(V @ Z).T


def run_feedback(A, B, law: Callable[[np.ndarray], np.ndarray], x0, steps: int, *,
                 name: str = "the law") -> tuple[np.ndarray, np.ndarray]:
    """A closed loop ``e(k+1) = A e(k) + B u(k)``, ``u(k) = law(e(k))``, step by step.

    ``law`` gets a copy of the error (it may keep it). A run that overflows keeps
    going with ``inf``/``NaN`` (the caller judges it); a law that returns the wrong
    number of commands, or non-finite ones from a finite error, is refused.

    Parameters
    ----------
    A : (n, n) array_like
    B : (n, m) array_like
    law : callable
        ``law(e) -> u``, for example ``controller.make_step`` after ``controller.reset()``.
    x0 : (n,) array_like
    steps : int
    name : str
        What the law is, in the error messages (``"controller"``).

    Returns
    -------
    states : (steps+1, n) ndarray
    commands : (steps, m) ndarray

    Raises
    ------
    ArgumentError
        The law returned the wrong number of commands, or a non-finite command for a
        finite error.

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat._linear import run_feedback
    >>> A, B = np.array([[1.0, 1.0], [0.0, 1.0]]), np.array([[0.5], [1.0]])
    >>> G = np.array([[-1.0, -1.5]])             # deadbeat: (A + B G)^2 = 0
    >>> X, U = run_feedback(A, B, lambda e: G @ e, [1.0, 0.0], 3)
    >>> np.abs(X[2:]).max() < 1e-15
    np.True_
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float).reshape(A.shape[0], -1)
    n, m = B.shape
    x = np.asarray(x0, dtype=float).reshape(-1).copy()
    X = np.empty((steps + 1, n))
    U = np.empty((steps, m))
    X[0] = x
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(steps):
            u = np.asarray(law(x.copy()), dtype=float).reshape(-1)
            if u.size != m:
                raise ArgumentError(
                    f"{name} returned {u.size} command(s) at step {k}, expected {m} "
                    "(one per input)")
            if not np.all(np.isfinite(u)) and np.all(np.isfinite(x)):
                raise ArgumentError(f"{name} returned a non-finite command {u.tolist()} at "
                                    f"step {k}")
            U[k] = u
            x = A @ x + B @ u
            X[k + 1] = x
    return X, U


def run_saturated(A, B, G, X0, limits, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Many saturated linear loops ``e(k+1) = A e + B sat(G e)`` at once.

    Parameters
    ----------
    A : (n, n) or (P, n, n) ndarray
    B : (n, m) or (P, n, m) ndarray
    G : (m, n) or (P, m, n) ndarray
    X0 : (P, n) ndarray
    limits : (P, m) or (m,) ndarray
        Saturation levels (``inf``: a linear channel).
    steps : int

    Returns
    -------
    states : (P, steps+1, n) ndarray
    requested : (P, steps, m) ndarray
        ``G e`` before saturation.

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat._linear import run_saturated
    >>> X, V = run_saturated(np.eye(1), np.eye(1), -np.eye(1), [[3.0]], [[1.0]], 3)
    >>> X[0, :, 0].tolist(), V[0, :, 0].tolist()
    ([3.0, 2.0, 1.0, 0.0], [-3.0, -2.0, -1.0])
    """
    X0 = np.asarray(X0, dtype=float)
    A, B, G = (np.asarray(v, dtype=float) for v in (A, B, G))
    P, n = X0.shape
    m = G.shape[-2]
    states = np.empty((steps + 1, P, n))
    requested = np.empty((steps, P, m))
    states[0] = X0
    hi = np.broadcast_to(np.asarray(limits, dtype=float), (P, m))
    lo = -hi
    batched = max(A.ndim, B.ndim, G.ndim) == 3
    Bt = np.swapaxes(B, -1, -2)
    with np.errstate(over="ignore", invalid="ignore"):
        if batched:
            At = np.swapaxes(A, -1, -2)
            GT = np.swapaxes(G, -1, -2)
            for k in range(steps):
                x = states[k]
                v = (x[:, None, :] @ GT)[:, 0]
                requested[k] = v
                u = np.minimum(np.maximum(v, lo), hi)
                np.add((x[:, None, :] @ At)[:, 0], (u[:, None, :] @ Bt)[:, 0], out=states[k + 1])
                if k % _FLUSH_EVERY == 0:
                    _flush(states[k + 1])
        else:
            # One product gives both A x and G x: x @ [A^T | G^T].
            W = np.ascontiguousarray(np.hstack([A.T, G.T]))
            for k in range(steps):
                y = states[k] @ W
                v = y[:, n:]
                requested[k] = v
                u = np.minimum(np.maximum(v, lo), hi)
                np.add(y[:, :n], u @ Bt, out=states[k + 1])
                if k % _FLUSH_EVERY == 0:
                    _flush(states[k + 1])
    return states.transpose(1, 0, 2), requested.transpose(1, 0, 2)


def _flush(x: np.ndarray) -> None:
    np.copyto(x, 0.0, where=np.abs(x) < _FLUSH_BELOW)


# --------------------------------------------------------------------- reachability
def matrix_powers(A, k: int) -> np.ndarray:
    """``[I, A, A^2, ..., A^k]`` as a ``(k+1, n, n)`` stack.

    Examples
    --------
    >>> from deadbeat._linear import matrix_powers
    >>> matrix_powers([[0.0, 1.0], [0.0, 0.0]], 2)[2].tolist()
    [[0.0, 0.0], [0.0, 0.0]]
    """
    A = np.asarray(A, dtype=float)
    out = np.empty((k + 1,) + A.shape)
    out[0] = np.eye(A.shape[0])
    for j in range(k):
        out[j + 1] = A @ out[j]
    return out


def reachability_matrix(A, B, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """``C_N = [A^(N-1) B, ..., A B, B]`` and ``A^N``, so ``x(N) = A^N x0 + C_N vec(U)``.

    ``vec(U)`` stacks ``u(0), u(1), ..., u(N-1)`` (``u(0)`` first). Note the block
    order: the first block multiplies ``u(0)``; python-control's ``ctrb`` is the
    other way round, ``[B, A B, ...]``.

    Examples
    --------
    >>> from deadbeat._linear import reachability_matrix
    >>> C, AN = reachability_matrix([[1, 1], [0, 1]], [[0.5], [1]], 2)
    >>> C.tolist(), AN.tolist()
    ([[1.5, 0.5], [1.0, 1.0]], [[1.0, 2.0], [0.0, 1.0]])
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    if B.ndim == 1:
        B = B.reshape(-1, 1)
    n, m = B.shape
    C = np.empty((n, steps * m))
    P = B
    AN = np.eye(n)
    for k in range(steps - 1, -1, -1):
        C[:, k * m:(k + 1) * m] = P
        P = A @ P
        AN = A @ AN
    return C, AN


def rank_tol(A, B) -> float:
    """SLICOT AB01ND's default rank tolerance ``n^2 eps max(||A||_F, ||B||_F)``."""
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    n = A.shape[0]
    scale = max(np.linalg.norm(A, "fro"), np.linalg.norm(B, "fro"), np.finfo(float).tiny)
    return n * n * np.finfo(float).eps * scale


def controllability_indices(A, B, *, tol: float | None = None) -> tuple[int, ...]:
    """Per-input (Luenberger) controllability indices of ``(A, B)``.

    The scan of ``[B, A B, A^2 B, ...]`` level by level, inputs left to right:
    each candidate ``A^k b_j`` is tested as ``A r`` with ``r`` the orthonormalized
    residual of ``A^(k-1) b_j`` (the same span, without forming powers). Once
    ``A^k b_j`` depends on the columns kept, every later power of ``b_j`` does, so
    the input leaves the scan. Their sum is the dimension of the controllable
    subspace; ``(A, B)`` is controllable when it is ``n``.

    Parameters
    ----------
    A : (n, n) array_like
    B : (n, m) array_like
    tol : float, optional
        A residual at or below it is dependent (default :func:`rank_tol`; never below
        ``1e3 eps`` times the candidate's norm).

    Examples
    --------
    >>> from deadbeat._linear import controllability_indices
    >>> controllability_indices([[0, 1, 0], [0, 0, 0], [0, 0, 0]], [[0, 0], [1, 0], [0, 1]])
    (2, 1)
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    if B.ndim == 1:
        B = B.reshape(-1, 1)
    n, m = B.shape
    tol = rank_tol(A, B) if tol is None else float(tol)
    basis = np.zeros((n, 0))
    indices = [0] * m
    active = list(range(m))
    current = {j: B[:, j] for j in range(m)}
    level = 0
    while active and basis.shape[1] < n:
        still = []
        for j in active:
            v = current[j]
            w = v - basis @ (basis.T @ v)
            w = w - basis @ (basis.T @ w)  # re-orthogonalize
            norm_w = np.linalg.norm(w)
            if norm_w > max(tol, 1e3 * np.finfo(float).eps * np.linalg.norm(v)):
                q = w / norm_w
                basis = np.column_stack([basis, q])
                indices[j] = level + 1
                current[j] = A @ q
                still.append(j)
                if basis.shape[1] == n:
                    break
        active = still
        level += 1
    return tuple(indices)


def controllability_index(A, B, *, tol: float | None = None) -> int | None:
    """The smallest ``N`` with ``rank C_N = n`` (the deadbeat step count), or None.

    The largest Luenberger index (:func:`controllability_indices`); None when
    ``(A, B)`` is not controllable.

    Examples
    --------
    >>> from deadbeat._linear import controllability_index
    >>> controllability_index([[1, 1], [0, 1]], [[0.5], [1]])
    2
    >>> controllability_index([[1, 0], [0, 1]], [[1], [1]]) is None
    True
    """
    idx = controllability_indices(A, B, tol=tol)
    return max(idx) if sum(idx) == np.asarray(A).shape[0] else None


def nilpotency_residual(M, index: int, *, scale: float | None = None) -> float:
    """``||M^index||_2 / max(1, scale^index)``: zero for a nilpotent closed loop of that index.

    ``scale`` is the open loop's ``||A||_2`` (default ``||M||_2``), so the residual
    is relative to what the powers would be without the feedback.

    Examples
    --------
    >>> from deadbeat._linear import nilpotency_residual
    >>> nilpotency_residual([[0.0, 1.0], [0.0, 0.0]], 2)
    0.0
    """
    M = np.asarray(M, dtype=float)
    s = np.linalg.norm(M, 2) if scale is None else float(scale)
    return float(np.linalg.norm(np.linalg.matrix_power(M, index), 2) / max(1.0, s**index))


def is_nilpotent(M, index: int, *, scale: float | None = None,
                 rtol: float = NILPOTENT_RTOL) -> bool:
    """Whether ``M^index`` vanishes to :data:`NILPOTENT_RTOL` (:func:`nilpotency_residual`).

    Examples
    --------
    >>> from deadbeat._linear import is_nilpotent
    >>> is_nilpotent([[0.0, 1.0], [0.0, 0.0]], 2), is_nilpotent([[0.5, 1.0], [0.0, 0.0]], 2)
    (True, False)
    """
    return nilpotency_residual(M, index, scale=scale) <= rtol


# --------------------------------------------------------------------- settled
def default_settle_tol(x0) -> float:
    """:data:`SETTLE_FRACTION` times ``max|x0_i|`` (that fraction of 1 for a zero ``x0``).

    Examples
    --------
    >>> from deadbeat._linear import default_settle_tol
    >>> round(default_settle_tol([-30, -10, 0, 0]), 12)
    0.03
    """
    scale = float(np.max(np.abs(x0))) if np.size(x0) else 0.0
    return SETTLE_FRACTION * (scale if scale > 0 else 1.0)


def settled_steps(errors, tol, *, hold: int = DEFAULT_HOLD) -> np.ndarray:
    """Per run, the first step from which it stays settled to the end; -1 where it does not.

    Parameters
    ----------
    errors : (..., K+1, n) array_like
        Errors from the target (states in error coordinates), one run or a batch.
    tol : float or array_like
        Tolerance on ``|e_i|``, broadcast against one step's errors ``(..., n)``: one
        number, ``(n,)`` one per component, ``(..., 1)`` one per run, ``(..., n)``
        both. ``NaN`` errors count as outside.
    hold : int
        The settled stretch must hold at least this many samples at the end of the
        run (default :data:`DEFAULT_HOLD`).

    Returns
    -------
    (...) ndarray of int

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat._linear import settled_steps
    >>> e = np.array([[[5.0], [2.0], [0.5], [0.1]], [[5.0], [0.0], [3.0], [0.0]]])
    >>> settled_steps(e, 1.0).tolist(), settled_steps(e, 1.0, hold=3).tolist()
    ([2, 3], [-1, -1])
    """
    E = np.abs(np.asarray(errors, dtype=float))
    t = np.asarray(tol, dtype=float)
    try:
        t = np.broadcast_to(np.expand_dims(t, -2) if t.ndim else t,
                            E.shape[:-2] + (1,) + E.shape[-1:])
    except ValueError:
        raise ArgumentError(f"tol must broadcast to (runs, {E.shape[-1]}) per step "
                            f"(one number, (n,), (runs, 1) or (runs, n)), got shape "
                            f"{t.shape}") from None
    with np.errstate(invalid="ignore"):
        inside = np.all(E <= t, axis=-1)  # (..., K+1); NaN is not inside
    K1 = inside.shape[-1]
    bad = ~inside
    any_bad = bad.any(axis=-1)
    last_bad = np.where(any_bad, K1 - 1 - np.argmax(bad[..., ::-1], axis=-1), -1)
    first = last_bad + 1
    return np.where(K1 - first >= max(int(hold), 1), first, -1)


def settled_step(errors, tol, *, hold: int = DEFAULT_HOLD) -> int | None:
    """The first step from which one run stays settled to the end (None: not settled).

    The definition is the module's (see its docstring): every ``|e_i(j)| <= tol_i``
    from that step to the end of the run, which holds at least ``hold`` samples.

    Parameters
    ----------
    errors : (K+1, n) array_like
    tol : float or (n,) array_like
    hold : int

    Examples
    --------
    >>> from deadbeat._linear import settled_step
    >>> settled_step([[5.0, 0.0], [0.5, 0.2], [0.1, 0.0]], 1.0)
    1
    >>> settled_step([[5.0, 0.0], [0.5, 0.2], [0.1, 3.0]], [1.0, 5.0])
    1
    >>> settled_step([[5.0, 0.0], [0.5, 0.2], [2.0, 0.0]], 1.0) is None
    True
    """
    E = np.asarray(errors, dtype=float)
    if E.ndim == 1:
        E = E[:, None]
    k = int(settled_steps(E, tol, hold=hold))
    return None if k < 0 else k


# --------------------------------------------------------------------- limit cycles
@dataclass(frozen=True)
class TailVerdict:
    """How a run ends (:func:`classify_tail`).

    Attributes
    ----------
    outcome : str
        One of :data:`OUTCOMES`.
    settled_step : int or None
        Where ``outcome == "settled"``: the first step of the final settled stretch.
    period : float or None
        The oscillation's period in samples (exact where the saturation pattern
        repeats, otherwise a zero-crossing estimate), where one was found.
    tail_start : int or None
        First sample of the stretch judged, for a limit cycle.
    """

    outcome: str
    settled_step: int | None = None
    period: float | None = None
    tail_start: int | None = None

    @property
    def limit_cycle(self) -> bool:
        """Whether the run ends in a sustained oscillation."""
        return self.outcome == "limit-cycle"


def _pattern_period(pattern: np.ndarray, max_period: int) -> int | None:
    """Smallest ``P`` with ``pattern[k] == pattern[k+P]`` over the whole tail (not all zero)."""
    if not np.any(pattern):
        return None
    for P in range(1, max_period + 1):
        if np.array_equal(pattern[P:], pattern[:-P]):
            return P
    return None


def _crossing_period(y: np.ndarray) -> float | None:
    """Mean spacing of the upward zero crossings of ``y`` (linear interpolation)."""
    s = np.signbit(y)
    idx = np.nonzero(s[:-1] & ~s[1:])[0]  # y[k] < 0 <= y[k+1]
    if idx.size < MIN_PERIODS + 1:
        return None
    frac = y[idx] / (y[idx] - y[idx + 1])
    t = idx + frac
    return float((t[-1] - t[0]) / (t.size - 1))


def classify_tail(errors, tol, *, saturated=None, tail: int | None = None,
                  hold: int = DEFAULT_HOLD) -> TailVerdict:
    """How a run ``e(0) .. e(K)`` ends: settled, in a limit cycle, or neither.

    In this order:

    ``diverging``
        the last sample is not finite;
    ``settled``
        :func:`settled_step` (with ``tol`` and ``hold``) finds a step;
    ``offset``
        the tail (the last ``tail`` samples, default the second half) varies by less
        than :data:`OFFSET_RTOL` of its size: a constant error the loop cannot remove;
    ``limit-cycle``
        a period ``P`` is found, from the saturation pattern repeating exactly
        (``saturated``, when given: an orbit of several oscillations counts as its
        number of them) or from the zero crossings of the tail's dominant
        component (its first principal direction, at least :data:`MIN_PERIODS`
        cycles); the per-period peak amplitude neither grows nor decays by more than
        :data:`AMPLITUDE_DRIFT_TOL` per period (a least-squares trend over the
        tail's periods); and the swing itself leaves the settling band: half the
        peak-to-peak of some component over the tail exceeds its ``tol``;
    ``diverging`` / ``decaying``
        the per-period amplitude (or, without a period, the tail's size from its
        first to its last sample) grows / shrinks by more than that;
    ``undecided``
        none of these (the tail is too short for two periods, or an oscillation
        that stays within the band without settling: run longer).

    Parameters
    ----------
    errors : (K+1, n) array_like
        Errors from the target.
    tol : float or (n,) array_like
        The settling band (per component).
    saturated : (K, m) array_like, optional
        ``+1``/``-1`` where a command sat at its upper/lower limit, else 0.
    tail : int, optional
        Samples judged at the end (default ``K // 2 + 1``: the second half).
    hold : int
        Settled stretch at the end (:func:`settled_step`).

    Returns
    -------
    TailVerdict

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat._linear import classify_tail
    >>> k = np.arange(400)
    >>> ring = np.c_[np.sin(2 * np.pi * k / 25)]
    >>> v = classify_tail(ring, 0.1)
    >>> v.outcome, round(v.period, 6)
    ('limit-cycle', 25.0)
    >>> classify_tail(ring * 0.997 ** k[:, None], 0.001).outcome
    'decaying'
    >>> classify_tail(ring * 0.05, 0.1).outcome          # inside the band all along
    'settled'
    """
    E = np.asarray(errors, dtype=float)
    if E.ndim == 1:
        E = E[:, None]
    K = E.shape[0] - 1
    tol_arr = np.broadcast_to(np.asarray(tol, dtype=float), (E.shape[1],))
    if not np.all(np.isfinite(E[-1])):
        return TailVerdict("diverging")
    step = settled_step(E, tol_arr, hold=hold)
    if step is not None:
        return TailVerdict("settled", settled_step=step)
    start = K // 2 if tail is None else max(0, E.shape[0] - int(tail))
    T = E[start:]
    scale = np.sqrt(np.mean(T**2, axis=0))
    scale[scale == 0] = 1.0
    Z = T / scale
    Zc = Z - Z.mean(axis=0)
    if np.max(np.abs(Zc)) <= OFFSET_RTOL * np.max(np.abs(Z)):
        return TailVerdict("offset")
    # Dominant direction of the tail's variation; its projection is the signal whose
    # zero crossings give the period when the saturation pattern does not repeat exactly.
    _, _, vt = np.linalg.svd(Zc, full_matrices=False)
    y = Zc @ vt[0]
    period = _crossing_period(y)
    if saturated is not None:
        pattern = np.asarray(saturated)[start:]
        pattern = pattern.reshape(pattern.shape[0], -1)
        exact = _pattern_period(pattern, pattern.shape[0] // 3)
        if exact is not None and exact >= 2:
            # The saturation pattern repeats exactly every `exact` samples; that orbit may
            # hold several oscillations (15 + 16 + 15 + 16 samples is one 62-sample orbit of
            # two 31-sample cycles), so the period is `exact` over their count.
            cycles = max(1, round(exact / period)) if period else 1
            period = exact / cycles
    norms = np.max(np.abs(Z), axis=1)
    if period is None:
        grow = norms[-1] / max(norms[0], 1e-300)
        if grow > 1 + AMPLITUDE_DRIFT_TOL:
            return TailVerdict("diverging")
        if grow < 1 - AMPLITUDE_DRIFT_TOL:
            return TailVerdict("decaying")
        return TailVerdict("undecided")
    w = max(int(math.ceil(period)), 1)
    nwin = norms.size // w
    if nwin < MIN_PERIODS:
        return TailVerdict("undecided")
    peaks = norms[-nwin * w:].reshape(nwin, w).max(axis=1)
    slope = np.polyfit(np.arange(nwin), np.log(np.maximum(peaks, 1e-300)), 1)[0]
    rho = math.exp(slope * period / w)  # amplitude change per period
    if rho > 1 + AMPLITUDE_DRIFT_TOL:
        return TailVerdict("diverging", period=float(period))
    if rho < 1 - AMPLITUDE_DRIFT_TOL:
        return TailVerdict("decaying", period=float(period))
    swing = 0.5 * np.ptp(T, axis=0)
    if not np.any(swing > tol_arr):
        return TailVerdict("undecided", period=float(period))
    return TailVerdict("limit-cycle", period=float(period), tail_start=int(start))


def is_limit_cycle(errors, tol, *, saturated=None, tail: int | None = None,
                   hold: int = DEFAULT_HOLD) -> bool:
    """Whether :func:`classify_tail` finds a sustained oscillation at the end of the run.

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat._linear import is_limit_cycle
    >>> k = np.arange(300)
    >>> is_limit_cycle(30 * np.sign(np.sin(2 * np.pi * (k + 0.5) / 20)), 25.0)
    True
    """
    return classify_tail(errors, tol, saturated=saturated, tail=tail, hold=hold).limit_cycle


# --------------------------------------------------------------------- modes
@dataclass(frozen=True)
class Mode:
    """An oscillatory mode: one eigenvalue of a conjugate pair (``Im > 0``).

    Attributes
    ----------
    eigenvalue : complex
        As given (discrete ``z`` or continuous ``s``).
    frequency : float
        Natural frequency ``|s|``, rad/s (rad/sample for a discrete model without ``dt``).
    damping : float
        Damping ratio ``-Re s / |s|`` (negative: an unstable oscillation).
    """

    eigenvalue: complex
    frequency: float
    damping: float

    @property
    def damped_frequency(self) -> float:
        """``|Im s| = w sqrt(1 - z^2)``."""
        return self.frequency * math.sqrt(max(0.0, 1.0 - self.damping**2))

    @property
    def period(self) -> float:
        """Damped period ``2 pi / w_d``."""
        return 2.0 * math.pi / self.damped_frequency


def _continuous(lam: complex, dt: float | None, discrete: bool) -> complex:
    return complex(np.log(complex(lam))) / (1.0 if dt is None else dt) if discrete else lam


def is_lightly_damped(lam: complex, dt: float | None = None, *, discrete: bool = True,
                      max_damping: float = MAX_DAMPING) -> bool:
    """Whether the eigenvalue ``lam`` belongs to a lightly damped (oscillatory) pair.

    Complex (``|Im lam| >= RIGID_TOL``), not a rigid-body eigenvalue (discrete:
    ``|lam - 1| >= RIGID_TOL``, not 0; continuous: ``|lam| >= RIGID_TOL``), and a
    damping ratio of ``s`` below ``max_damping`` (an unstable pair, negative
    damping, counts: callers that only treat stable modes filter on ``damping``).

    Parameters
    ----------
    lam : complex
    dt : float, optional
        Sample time of a discrete eigenvalue (``s = log(lam) / dt``); the damping
        ratio does not depend on it.
    discrete : bool
        ``lam`` is a discrete ``z`` (default) or a continuous ``s``.
    max_damping : float

    Examples
    --------
    >>> from deadbeat._linear import is_lightly_damped
    >>> is_lightly_damped(0.9 + 0.3j), is_lightly_damped(0.5 + 0.0j), is_lightly_damped(1.0 + 1e-8j)
    (True, False, False)
    """
    lam = complex(lam)
    if abs(lam.imag) < RIGID_TOL:
        return False
    if discrete and (abs(lam - 1.0) < RIGID_TOL or lam == 0):
        return False
    if not discrete and abs(lam) < RIGID_TOL:
        return False
    s = _continuous(lam, dt, discrete)
    return -s.real / abs(s) < max_damping


def lightly_damped_modes(A, dt: float | None = None, *, discrete: bool = True,
                         max_damping: float = MAX_DAMPING) -> tuple[Mode, ...]:
    """The lightly damped modes of ``A`` (:func:`is_lightly_damped`), lowest frequency first.

    Parameters
    ----------
    A : (n, n) array_like
        Discrete (default) or continuous (``discrete=False``) system matrix.
    dt : float, optional
        Sample time of a discrete ``A`` (frequencies in rad/s; without it rad/sample).
    discrete : bool
    max_damping : float

    Returns
    -------
    tuple of Mode

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat._linear import lightly_damped_modes
    >>> m = load_model("experiment")
    >>> (belt,) = lightly_damped_modes(m.A, m.dt)
    >>> round(belt.period, 3), round(belt.damping, 3)
    (0.109, 0.199)
    """
    out = []
    for lam in np.linalg.eigvals(np.asarray(A, dtype=float)):
        if lam.imag <= 0 or not is_lightly_damped(lam, dt, discrete=discrete,
                                                  max_damping=max_damping):
            continue
        s = _continuous(lam, dt, discrete)
        out.append(Mode(complex(lam), float(abs(s)), float(-s.real / abs(s))))
    return tuple(sorted(out, key=lambda md: md.frequency))


def eigenvalue_period(z: complex, dt: float = 1.0) -> float:
    """Period of a discrete eigenvalue's oscillation, ``2 pi dt / |arg z|`` (``inf`` if real).

    Examples
    --------
    >>> from deadbeat._linear import eigenvalue_period
    >>> round(eigenvalue_period(1j, 0.01), 12), eigenvalue_period(0.5)
    (0.04, inf)
    """
    ang = abs(float(np.angle(complex(z))))
    return math.inf if ang == 0 else 2.0 * math.pi * dt / ang


@dataclass(frozen=True, eq=False)
class ModalSplit:
    """``A = left @ blockdiag(kept, split) @ right`` (:func:`modal_split`).

    Attributes
    ----------
    kept : (r, r) ndarray
        The block of the eigenvalues not selected (quasi-triangular, real).
    split : (n-r, n-r) ndarray
        The block of the selected eigenvalues.
    left : (n, n) ndarray
        ``Z S`` with ``Z`` the Schur vectors and ``S = [[I, X], [0, I]]``.
    right : (n, n) ndarray
        ``left^-1 = S^-1 Z^T``; its first ``r`` rows map ``x`` to the kept
        coordinates (:attr:`to_kept`).
    """

    kept: np.ndarray
    split: np.ndarray
    left: np.ndarray
    right: np.ndarray

    @property
    def r(self) -> int:
        """Dimension of the kept part."""
        return self.kept.shape[0]

    @property
    def to_kept(self) -> np.ndarray:
        """``(r, n)``: ``x_r = to_kept @ x`` obeys ``x_r+ = kept x_r + to_kept B u`` exactly."""
        return self.right[: self.r]

    def rebuild(self, split: np.ndarray | None = None) -> np.ndarray:
        """``A`` again, with the selected block replaced by ``split`` when given."""
        n = self.left.shape[0]
        D = np.zeros((n, n))
        D[: self.r, : self.r] = self.kept
        D[self.r:, self.r:] = self.split if split is None else split
        return self.left @ D @ self.right


def modal_split(A, select: Callable[[complex], bool]) -> ModalSplit:
    """Split the eigenvalues ``select`` picks off ``A``: ordered real Schur form + Sylvester.

    An ordered real Schur form ``A = Z T Z^T`` puts the selected eigenvalues last;
    the Sylvester equation ``T11 X - X T22 = -T12`` removes the coupling, so
    ``S^-1 T S`` is block diagonal with ``S = [[I, X], [0, I]]``. Works for a
    defective (rigid-body) kept part, where an eigenvector basis does not exist.
    The two blocks must not share an eigenvalue.

    Parameters
    ----------
    A : (n, n) array_like
    select : callable
        ``select(lam) -> bool`` for each eigenvalue (conjugates alike).

    Returns
    -------
    ModalSplit

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat._linear import is_lightly_damped, modal_split
    >>> A = np.array([[1.0, 0.01, 0.0], [0.0, 0.9, 0.4], [0.0, -0.4, 0.9]])
    >>> sp = modal_split(A, is_lightly_damped)
    >>> sp.r, bool(np.allclose(sp.rebuild(), A))
    (1, True)
    """
    import scipy.linalg

    A = np.asarray(A, dtype=float)
    n = A.shape[0]
    T, Z, r = scipy.linalg.schur(A, output="real",
                                 sort=lambda re, im: not select(complex(re, im)))
    X = scipy.linalg.solve_sylvester(T[:r, :r], -T[r:, r:], -T[:r, r:])
    S = np.eye(n)
    S[:r, r:] = X
    Sinv = np.eye(n)
    Sinv[:r, r:] = -X
    return ModalSplit(T[:r, :r].copy(), T[r:, r:].copy(), Z @ S, Sinv @ Z.T)
