"""The saturating controller's step, exactly, on the problem's own structure (its n-variable dual).

One step of :class:`~deadbeat.synthesis.SaturatingController`, in the scaled
units ``v = u / umax`` and ``w = e / x_scale``, asks two things of the
``N``-step problem::

    minimize 1/2 |v|^2   subject to   M_N v = r_N,   |v_i| <= 1,
    M_N = [As^(N-1) Bs, ..., As Bs, Bs],   r_N = -As^N w0,

is it feasible (can ``N`` samples of bounded commands reach the target), and
what is its solution. It has ``N m`` variables but only ``n`` equality rows.
Its dual, minimized over the ``n`` multipliers ``mu``, is

    f_N(mu) = -r_N' mu + sum_i huber(t_i' mu),   huber(c) = c^2/2 (|c| <= 1), |c| - 1/2,

with ``t_i`` the columns of ``M_N`` (the rows of :attr:`SaturatingDual.rows`):
convex, continuously differentiable, piecewise quadratic; its gradient is the
terminal residual ``M_N v - r_N`` at ``v = clip(M_N' mu, -1, 1)``. So:

- **feasible** when a ``mu`` makes that residual vanish: ``v`` is then the
  minimum-norm bounded sequence (the solution, in closed form);
- **infeasible** exactly when ``f_N`` is unbounded below, that is, when a
  direction ``d`` has ``r_N' d > sigma_N(d) = sum_{k<N} |Bs' (As^k)' d|_1``, the
  support function of the ``N``-step reachable set (:meth:`SaturatingDual.certified`).
  That inequality, checked in plain arithmetic with a rounding margin, is the
  proof; one ``d`` answers for every horizon at once.

:meth:`SaturatingDual.solve` minimizes ``f_N`` by semismooth Newton: the
generalized Hessian ``sum_{|t_i' mu| < 1} t_i t_i'`` (the free entries), a
Cholesky factorization whose pivots below :data:`PIVOT_RTOL` of the problem's
scale are raised to it (the rank-deficient case: the step then runs along the
null space), and an exact line search along the Newton direction (the
derivative along a ray is piecewise linear: its breakpoints are sorted and
swept). A direction along which ``f_N`` falls without bound is itself an
infeasibility certificate. Near the boundary Newton can repeat a two-step cycle
(the free set nearly singular): the cycle's net displacement is then tested as a
certificate and searched along exactly (an extrapolation; every step still
lowers ``f_N``). Every iterate is tested for both outcomes.
:meth:`SaturatingDual.search` finds the shortest feasible horizon: every
multiplier it meets, feasible or not, is tested as a certificate against all
horizons at once, so the bracket closes in a few solves.

Exactness, tolerances, fallbacks (the same in the generated C, see ``_export_saturating``):

- reachable: ``|M_N v - r_N|_inf <= FEASIBILITY_TOL * max(1, |r_N|_inf)`` with
  ``|v| <= 1`` by construction (rounding level once the active set is found);
- unreachable: a certificate ``r_N' d - sigma_N(d) > CERTIFICATE_RTOL (|r_N' d| +
  sigma_N(d))``;
- neither within :data:`NEWTON_ITERATIONS` (only when the target is very near the
  reachable set's boundary: within about ``1e-9``, relative, on the library's
  single-input models, ``1e-6`` on the two-input one): counted **unreachable**, so
  an unreachable horizon is never used; the search then takes a longer one;
- at most :data:`STEP_ITERATIONS` Newton iterations per controller step (a bounded
  time); when they run out the shortest reachable horizon found so far is used.

The receding warm start is exact: the previous step's ``mu`` solves the next
step's problem at the previous horizon minus one (the rows of ``M_(N-1)`` are the
last ``N - 1`` blocks of ``M_N``), and the previous certificate still proves the
horizon below it unreachable, when the plant is the model.

The LP (:func:`~deadbeat.synthesis.min_time_sequence`'s ``MinimumTimeSearch``)
and OSQP / cvxpy are the independent references the tests compare with.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dpotrf as _potrf
from scipy.linalg.lapack import dpotrs as _potrs

from .._checks import renamed
from ..errors import ArgumentError, ModelError

__all__ = [
    "SaturatingDual",
    "DualSolution",
    "HorizonSearch",
    "state_scale",
    "FEASIBILITY_TOL",
    "CERTIFICATE_RTOL",
    "PIVOT_RTOL",
    "PENALTY_RTOL",
    "NEWTON_ITERATIONS",
    "STEP_ITERATIONS",
]

#: A horizon is reachable when the bounded sequence ``clip(M' mu)`` meets the terminal condition
#: to this, relative to ``max(1, |r_N|_inf)`` (scaled state units). Once the active set is found
#: the residual is at rounding level (1e-14 and below on the library models): five digits of
#: margin. On ``experiment`` it is a few 1e-4 counts for the 3000/1000-count move.
FEASIBILITY_TOL = 1e-9

#: A direction proves a horizon unreachable when ``r' d`` exceeds the support function by this
#: fraction of ``|r' d| + sigma(d)``: the sums compare up to 64 * 1300 terms of rounding
#: ~1e-16 each, so 1e-9 is far above rounding and far below any margin that matters.
CERTIFICATE_RTOL = 1e-9

#: Cholesky pivots of the generalized Hessian below this fraction of the full problem's
#: diagonal (``diag(M_N M_N')``) are raised to it. Rounding leaves ~1e-16 relative on a
#: rank-deficient free set; 1e-12 keeps well-conditioned pivots untouched (they are 1e-8 and
#: above on the library models) and makes the step run along the null space otherwise.
PIVOT_RTOL = 1e-12

#: The best-reduction fallback (no horizon reaches the target) minimizes ``1/2 |v|^2 +
#: |M_H v - r_H|^2 / (2 rho)`` with ``rho`` this fraction of ``max diag(M_H M_H')``: the
#: terminal error dominates by nine orders of magnitude, so the command is, to that
#: precision, the bounded sequence that leaves the smallest terminal error (Euclidean, in
#: scaled state units), and the dual stays strongly convex (it converges in a few iterations).
PENALTY_RTOL = 1e-9

#: Iterations (Newton steps and extrapolations) of one horizon at most. A cold solve takes 1-13
#: on the library models, a warm one 0-2. Near the boundary of the reachable set it takes
#: more: on the single-input models at most 13 down to 3e-9 from it (relative, in the minimax
#: value); on the two-input ``two-link-belt``, whose reachable sets are very flat (their Gram
#: matrices have condition numbers near 1e9), at most 23 at 1e-5 and a tenth of the targets
#: more than 30 at 1e-7. A horizon still undecided then counts as unreachable (never the
#: other way round), and the search takes a longer one.
NEWTON_ITERATIONS = 40

#: Iterations of one controller step's horizon search at most, over every horizon it tries
#: (each try counts at least one): with the best-reduction fallback's NEWTON_ITERATIONS, the
#: bounded time of a step. A cold search takes 5-29 on the library models; over 18,000
#: closed-loop steps on plants with belt-mode errors up to 15 % in frequency and 30 % in decay
#: rate the median step took 0, the 99.9th percentile 22 and the largest 50 (a two-input
#: target near the boundary). When the budget runs out the step uses the shortest reachable
#: horizon found, else the stated fallback.
STEP_ITERATIONS = 60

def _clip1(x):
    """``np.clip(x, -1, 1)``, the same values at half the call overhead (the step's hot path)."""
    return np.minimum(np.maximum(x, -1.0), 1.0)


#: Where a state is not moved by the full command within a controllability index, its scale is
#: 1 (it cannot be reached anyway): below this fraction of the largest state's reach.
_SCALE_FLOOR = 1e-9


def state_scale(A: np.ndarray, B: np.ndarray, umax: np.ndarray, index: int) -> np.ndarray:
    """Per state, the largest change the full command makes over one controllability index.

    The scaled state ``w = e / x_scale`` makes every row of the terminal condition
    comparable (encoder positions grow by hundreds of counts per step where their
    differences grow by tens).
    """
    n = A.shape[0]
    reach = np.zeros(n)
    Ak = np.eye(n)
    for _ in range(max(int(index), 1)):
        reach = np.maximum(reach, np.max(np.abs(Ak @ B * umax), axis=1))
        Ak = A @ Ak
    floor = max(float(reach.max()), 1.0) * _SCALE_FLOOR
    return np.where(reach > floor, reach, 1.0)


@dataclass(frozen=True, eq=False)
class DualSolution:
    """One horizon solved by :meth:`SaturatingDual.solve`.

    Attributes
    ----------
    status : {"reachable", "unreachable", "undecided"}
        ``"undecided"``: neither outcome proven within the iteration cap (counted
        unreachable by :meth:`SaturatingDual.search`).
    horizon : int
    mu : (n,) ndarray
        The last multiplier (the optimum when reachable).
    direction : (n,) ndarray or None
        The infeasibility certificate when unreachable.
    iterations : int
        Newton iterations taken (0: the start already solved it).
    """

    status: str
    horizon: int
    mu: np.ndarray
    direction: np.ndarray | None
    iterations: int


@dataclass(frozen=True, eq=False)
class HorizonSearch:
    """The shortest reachable horizon, as :meth:`SaturatingDual.search` found it.

    Attributes
    ----------
    horizon : int or None
        The shortest reachable horizon found (``None``: none up to the largest).
    mu : (n,) ndarray or None
        Its multiplier; the plan is ``clip(M' mu)``.
    lower : int
        Every horizon below this is unreachable (proven by ``certificate``, or
        undecided within the cap and so not used).
    certificate : (n,) ndarray or None
        The direction that proves the most horizons unreachable.
    certified : int
        The largest horizon ``certificate`` proves unreachable (0: none).
    iterations : int
        Newton iterations used.
    solves : int
        Horizons tried.
    exhausted : bool
        The iteration budget ran out before the bracket closed.
    """

    horizon: int | None
    mu: np.ndarray | None
    lower: int
    certificate: np.ndarray | None
    certified: int
    iterations: int
    solves: int
    exhausted: bool

    @property
    def proven_minimal(self) -> bool:
        """The horizon is reachable and the one below it is proven unreachable."""
        return self.horizon is not None and (self.horizon == 1
                                             or self.certified >= self.horizon - 1)


class SaturatingDual:
    """The structured problem of one saturating-controller step, and its exact solver.

    Built once per controller: the scaled model and, for every number of steps
    to go ``k < H``, the rows ``t = (As^k Bs)'`` (:attr:`rows`, ``H m x n``): the
    columns of every ``M_N`` (``M_N' mu`` is ``rows[:N m] @ mu``, last command
    first). Nothing else depends on the error.

    Parameters
    ----------
    A : (n, n) array_like
    B : (n, m) array_like
    umax : (m,) array_like
        Positive limits.
    qp_horizon : int
        The QP's horizon ``H``: the largest horizon a step tries.
    horizon : int, optional
        Deprecated name of ``qp_horizon``.
    x_scale : (n,) array_like, optional
        State scaling; default :func:`state_scale` over ``index`` steps.
    index : int
        Controllability index (for the default scaling).

    Attributes
    ----------
    n, m, qp_horizon : int
        ``qp_horizon`` is ``H`` (``horizon``: its deprecated name).
    umax, x_scale : ndarray
    As, Bs : ndarray
        ``A`` and ``B`` in scaled units.
    rows : (H m, n) ndarray
        Row ``k m + j`` is ``(As^k Bs e_j)'``.
    powers : (H + 1, n, n) ndarray
        ``As^N``.
    pivot_floor : (H, n) ndarray
        Row ``N - 1``: the Cholesky pivot floors at horizon ``N``.
    seed_horizons : (k,) ndarray
        ``1, 2, 4, ..., H``: where a cold search's seed certificates are taken.
    seed_grams : (k, n, n) ndarray
        ``M_N M_N'`` at those horizons.

    Raises
    ------
    ModelError
        ``A`` is not square, ``B`` has another number of rows, ``umax`` is not one
        positive finite number per input, or ``qp_horizon`` is not a positive whole
        number (an :class:`~deadbeat.errors.ArgumentError` when it is missing, or given
        under both names).

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import SaturatingDual
    >>> m = load_model("experiment")
    >>> dual = SaturatingDual(m.A, m.B, [1300.0], qp_horizon=64, index=4)
    >>> R = dual.targets(np.array([-30.0, -10.0, 0.0, 0.0]) / dual.x_scale)
    >>> found = dual.search(R)
    >>> found.horizon, found.proven_minimal
    (13, True)
    """

    def __init__(self, A, B, umax, *, qp_horizon: int | None = None, x_scale=None,
                 index: int = 1, horizon: int | None = None):
        horizon = renamed(qp_horizon, horizon, "qp_horizon", "horizon")
        if horizon is None:
            exc = ArgumentError("qp_horizon (the largest horizon H) is required")
            exc.argument = "qp_horizon"
            raise exc
        A = np.atleast_2d(np.asarray(A, dtype=float))
        B = np.asarray(B, dtype=float)
        B = B.reshape(-1, 1) if B.ndim == 1 else B
        n, m = B.shape
        if A.shape != (n, n):
            raise ModelError(f"A must be {n}x{n} (B has {n} rows), got {A.shape}")
        try:
            umax = np.broadcast_to(np.asarray(umax, dtype=float), (m,)).copy()
        except ValueError:
            raise ModelError(f"umax must be one number or {m} (one per input)") from None
        if not np.all(np.isfinite(umax)) or np.any(umax <= 0):
            raise ModelError(f"umax must be positive and finite, got {umax.tolist()}")
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) \
                or horizon < 1:
            raise ModelError(
                f"qp_horizon must be a positive whole number of steps, got {horizon!r}")
        H = int(horizon)
        xs = state_scale(A, B, umax, index) if x_scale is None else np.asarray(x_scale, float)
        self.n, self.m, self.qp_horizon = n, m, H
        self.umax, self.x_scale = umax, xs
        self.As = A * xs[None, :] / xs[:, None]
        self.Bs = B * umax[None, :] / xs[:, None]
        rows = np.empty((H, m, n))
        powers = np.empty((H + 1, n, n))
        powers[0] = np.eye(n)
        G = self.Bs.copy()
        for k in range(H):
            rows[k] = G.T
            G = self.As @ G
            powers[k + 1] = self.As @ powers[k]
        self.rows = rows.reshape(H * m, n)
        self.powers = powers
        diag = np.cumsum((rows**2).sum(axis=1), axis=0)  # (H, n): diag(M_N M_N')
        top = np.maximum(diag.max(axis=1, keepdims=True), 1e-300)
        # a state no command reaches in N steps gets the floor of the largest one
        self.pivot_floor = PIVOT_RTOL * np.where(diag > PIVOT_RTOL * top, diag, top)
        self.penalty = PENALTY_RTOL * float(top[-1, 0])
        # the seeds of a cold search: the unconstrained minimum-norm multipliers
        # (M_N M_N')^-1 r_N at N = 1, 2, 4, ..., H, tried as certificates before any Newton
        # step (on the library models they prove all but the last 2-6 horizons unreachable)
        seeds = sorted({min(1 << k, H) for k in range(H.bit_length() + 1)})
        self.seed_horizons = np.array(seeds, dtype=int)
        self.seed_grams = np.array([self.rows[: N * m].T @ self.rows[: N * m] for N in seeds])
        for arr in (self.As, self.Bs, self.rows, self.powers, self.pivot_floor,
                    self.seed_horizons, self.seed_grams):
            arr.setflags(write=False)

    @property
    def horizon(self) -> int:
        """Deprecated name of :attr:`qp_horizon`."""
        warnings.warn("SaturatingDual.horizon is deprecated: use qp_horizon", DeprecationWarning,
                      stacklevel=2)
        return self.qp_horizon

    # ------------------------------------------------------------------ pieces
    def targets(self, w0: np.ndarray) -> np.ndarray:
        """``R[N] = r_N = -As^N w0`` for ``N = 0 .. H`` (``(H + 1, n)``)."""
        return -(self.powers @ np.asarray(w0, dtype=float))

    def support(self, d: np.ndarray, steps: int) -> float:
        """The support function of the N-step reachable set, ``sum_{k<N} |Bs' (As^k)' d|_1``."""
        return float(np.abs(self.rows[: steps * self.m] @ d).sum())

    def certified(self, d: np.ndarray | None, R: np.ndarray, top: int | None = None) -> int:
        """The largest horizon ``N <= top`` that ``d`` proves unreachable (0: none).

        ``N`` is unreachable when ``r_N' d - sigma_N(d) > CERTIFICATE_RTOL (|r_N' d| +
        sigma_N(d))``; feasibility is monotone in ``N`` (the target is held by zero
        command), so every shorter horizon is unreachable too.
        """
        top = self.qp_horizon if top is None else min(int(top), self.qp_horizon)
        if d is None or top < 1:
            return 0
        a = np.abs(self.rows[: top * self.m] @ d)
        sigma = np.cumsum(a.reshape(top, self.m).sum(axis=1))
        rd = R[1: top + 1] @ d
        bad = np.flatnonzero(rd - sigma > CERTIFICATE_RTOL * (np.abs(rd) + sigma))
        return 0 if bad.size == 0 else int(bad[-1]) + 1

    def plan(self, mu: np.ndarray, steps: int) -> np.ndarray:
        """The bounded sequence ``clip(M_N' mu)`` in time order, ``(steps, m)`` scaled."""
        v = _clip1(self.rows[: steps * self.m] @ mu).reshape(steps, self.m)
        return v[::-1]

    def first(self, mu: np.ndarray, steps: int) -> np.ndarray:
        """The first command of the plan, scaled: ``clip`` of block ``steps - 1``."""
        m = self.m
        return _clip1(self.rows[(steps - 1) * m: steps * m] @ mu)

    # ------------------------------------------------------------------ one horizon
    def solve(self, r: np.ndarray, steps: int, mu: np.ndarray | None = None, *,
              iterations: int = NEWTON_ITERATIONS, penalized: bool = False) -> DualSolution:
        """Minimize the dual ``f_N`` from ``mu`` (semismooth Newton, exact line search).

        Parameters
        ----------
        r : (n,) ndarray
            ``r_N`` (:meth:`targets`).
        steps : int
            ``N``, 1 .. H.
        mu : (n,) ndarray, optional
            Start (default 0).
        iterations : int
            Newton iterations at most.
        penalized : bool
            Minimize ``f_N + rho/2 |mu|^2`` instead (``rho`` from :data:`PENALTY_RTOL`):
            the best-reduction problem, always solvable; its ``"reachable"`` means
            converged.

        Returns
        -------
        DualSolution
        """
        T = self.rows[: steps * self.m]
        floor = self.pivot_floor[steps - 1]
        rho = self.penalty if penalized else 0.0
        mu = np.zeros(self.n) if mu is None else np.array(mu, dtype=float)
        tol = FEASIBILITY_TOL * max(1.0, float(np.abs(r).max()))
        last = None  # the previous Newton step and its image under T
        it = 0
        while True:
            c = T @ mu
            ac = np.abs(c)
            g = _clip1(c) @ T - r
            if rho:
                g = g + rho * mu
            gmax = float(np.abs(g).max())  # NaN when g is not finite
            if gmax <= tol:
                return DualSolution("reachable", steps, mu, None, it)
            if not rho and _certifies(r, mu, ac):
                return DualSolution("unreachable", steps, mu, mu, it)
            if it >= iterations or not math.isfinite(gmax):
                return DualSolution("undecided", steps, mu, None, it)
            it += 1
            if last is not None and last[2] is not None:
                # Near the boundary of the reachable set (a large or no dual optimum, a
                # nearly singular free set) Newton repeats a two-step cycle: its net
                # displacement is the certificate (OSQP tests its iterates' differences
                # likewise), else the exact line search along it leaps the cycle.
                d, image = last[2]
                last = None
                if not rho and _certifies(r, d, np.abs(image)):
                    return DualSolution("unreachable", steps, mu, d, it)
                d0 = float(g @ d)
                if d0 < 0.0:
                    s = _exact_line_search(c, image, d0, -float(r @ d) + rho * float(mu @ d),
                                           rho * float(d @ d))
                    if s == math.inf:
                        return DualSolution("unreachable", steps, mu, d, it)
                    mu = mu + s * d
                    continue
            TF = T[ac < 1.0]
            Hm = TF.T @ TF
            if rho:
                Hm[np.diag_indices_from(Hm)] += rho
            p = -_floored_cholesky_solve(Hm, g, floor)
            q = T @ p
            if not rho and _certifies(r, p, np.abs(q)):
                return DualSolution("unreachable", steps, mu, p, it)
            s = _exact_line_search(c, q, float(g @ p), -float(r @ p) + rho * float(mu @ p),
                                   rho * float(p @ p))
            if s == math.inf:  # f falls without bound along p: p is the certificate
                return DualSolution("unreachable", steps, mu, p, it)
            step, image = s * p, s * q
            mu = mu + step
            both = None if last is None else (step + last[0], image + last[1])
            last = (step, image, both)

    # ------------------------------------------------------------------ the horizon
    def search(self, R: np.ndarray, *, mu: np.ndarray | None = None, probe: int | None = None,
               direction: np.ndarray | None = None, budget: int = STEP_ITERATIONS
               ) -> HorizonSearch:
        """The shortest reachable horizon for the targets ``R`` (:meth:`targets`).

        Every horizon below ``lower`` is unreachable. A cold search (no ``mu``, no
        ``direction``) first tries the unconstrained minimum-norm multipliers
        ``(M_N M_N')^-1 r_N`` at ``N = 1, 2, 4, ..., H`` as certificates
        (:attr:`seed_horizons`). ``probe`` (the previous horizon minus one) is tried
        first, else ``lower``; while no horizon is known reachable
        the tries gallop upward (strides 1, 2, 4, ...); once one is, they gallop down from
        it (strides 1, 2, 4, ...) until one is not, then bisect between ``lower`` and the
        shortest reachable one: at most about ``2 log2(H)`` tries.
        Every multiplier a solve ends with, feasible or not, is tested as a
        certificate against all horizons (:meth:`certified`), which moves ``lower``
        by many steps at once (a cold search typically ends in 4-6 tries).

        Parameters
        ----------
        R : (H + 1, n) ndarray
        mu : (n,) ndarray, optional
            Start of every solve (the previous step's multiplier; default 0).
        probe : int, optional
            The first horizon tried (the previous horizon minus one).
        direction : (n,) ndarray, optional
            A certificate to try first (the previous step's).
        budget : int
            Newton iterations at most (each try counts at least one).
        """
        H = self.qp_horizon
        start = np.zeros(self.n) if mu is None else np.asarray(mu, dtype=float)
        cert = None
        certified = self.certified(direction, R)
        if certified:
            cert = direction
        if mu is None and direction is None:  # a cold search: the seed certificates first
            for N, gram in zip(self.seed_horizons, self.seed_grams, strict=True):
                d = _floored_cholesky_solve(gram, R[N], self.pivot_floor[N - 1])
                k = self.certified(d, R)
                if k > certified:
                    cert, certified = d, k
        lower = certified + 1
        upper = H + 1  # shortest reachable horizon found (H + 1: none)
        best = None
        used = solves = 0
        stride = down = 1
        bisecting = False  # an unreachable horizon seen below a reachable one
        probe = lower if probe is None else max(int(probe), lower)
        while lower < upper and lower <= H and used < budget:
            probe = min(max(probe, lower), upper - 1)
            sol = self.solve(R[probe], probe, start,
                             iterations=min(NEWTON_ITERATIONS, budget - used))
            used += max(sol.iterations, 1)
            solves += 1
            if sol.status == "reachable":
                upper, best, start = probe, sol.mu, sol.mu
                k = self.certified(sol.mu, R, top=probe - 1)
            elif sol.status == "unreachable":
                # the solve's own test proved `probe`; the same direction may prove more
                k = max(probe, self.certified(sol.direction, R, top=upper - 1))
            else:
                k = 0
                lower = max(lower, probe + 1)  # undecided: never used as reachable
            if k >= lower:
                lower, cert, certified = k + 1, (sol.mu if sol.status == "reachable"
                                                 else sol.direction), k
            if upper <= H and sol.status != "reachable":
                bisecting = True
            if upper <= H and not bisecting:
                # reachable and nothing unreachable seen above the bound yet: gallop down from
                # it (the shortest horizon is usually a step or two below the warm start, far
                # above what the certificates prove when the plant is not the model)
                probe = max(lower, upper - down)
                down *= 2
            elif upper <= H:  # bisect between the bounds
                probe = (lower + upper) // 2
            else:  # gallop upward from the last try, never below the proven bound
                probe = max(lower, probe + stride)
                stride *= 2
        return HorizonSearch(
            horizon=None if upper > H else upper, mu=best, lower=lower, certificate=cert,
            certified=certified, iterations=used, solves=solves,
            exhausted=lower < upper and lower <= H and used >= budget)


def _certifies(r: np.ndarray, d: np.ndarray, abs_image: np.ndarray) -> bool:
    """``r' d - sigma(d) > CERTIFICATE_RTOL (|r' d| + sigma(d))``, with ``abs_image = |M' d|``."""
    sigma, rd = float(abs_image.sum()), float(r @ d)
    return rd - sigma > CERTIFICATE_RTOL * (abs(rd) + sigma)


def _floored_cholesky_solve(Hm: np.ndarray, g: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """``Hm^-1 g`` by Cholesky, each pivot raised to at least ``floor`` (the rank-deficient case).

    LAPACK's factorization is used when every pivot clears its floor (then the two
    are the same factorization); otherwise the floored one, column by column.
    """
    L, info = _potrf(Hm, lower=1, clean=0)
    if info == 0 and bool((L.diagonal() ** 2 > floor).all()):
        return _potrs(L, g, lower=1)[0]
    n = g.size
    L = np.zeros((n, n))
    for j in range(n):
        lj = L[j, :j]
        d = Hm[j, j] - lj @ lj
        if not d > floor[j]:
            d = floor[j]
        dj = math.sqrt(d)
        L[j, j] = dj
        if j + 1 < n:
            L[j + 1:, j] = (Hm[j + 1:, j] - L[j + 1:, :j] @ lj) / dj
    return _potrs(L, g, lower=1)[0]


def _exact_line_search(c: np.ndarray, q: np.ndarray, d0: float, a0: float, kappa: float
                       ) -> float:
    """The minimizer ``s > 0`` of the dual along ``c + s q`` (``math.inf``: unbounded below).

    The derivative ``phi'(s) = a0 + sum_i q_i clip(c_i + s q_i) + kappa s`` is
    continuous, nondecreasing and piecewise linear; ``d0 = phi'(0) < 0``. Each entry
    adds ``q_i^2`` to the slope while ``|c_i + s q_i| < 1``: the breakpoints, sorted and
    swept, give the root exactly. Past the last one the slope is ``kappa``; with
    ``kappa = 0`` the derivative is then ``a0 + sum |q_i|``, and a negative value
    (beyond the certificate margin) means unbounded.
    """
    # the Newton step's own piece first: the root of the linear piece through s = 1, kept when
    # every entry has the same status (below, free, above) there as at s = 1, so that no
    # breakpoint lies between them (the usual case near the solution); the status of an entry
    # is the sign of what clipping removes from it
    c1 = c + q
    k1 = _clip1(c1)
    side1 = np.sign(c1 - k1)
    q2 = q * q
    slope1 = kappa + float(q2 @ (side1 == 0.0))
    if slope1 > 0.0:
        root = 1.0 - (a0 + float(q @ k1) + kappa) / slope1
        if root > 0.0:
            cr = c + root * q
            if bool((np.sign(cr - _clip1(cr)) == side1).all()):
                return root
    nz = q != 0.0
    cq, qq, q2 = c[nz], q[nz], q2[nz]
    s1 = (-1.0 - cq) / qq
    s2 = (1.0 - cq) / qq
    lo = np.minimum(s1, s2)
    hi = np.maximum(s1, s2)
    slope0 = kappa + float(q2[(lo < 0.0) & (hi > 0.0)].sum())
    enter = lo >= 0.0
    leave = hi > 0.0
    at = np.concatenate([lo[enter], hi[leave]])
    change = np.concatenate([q2[enter], -q2[leave]])
    order = np.argsort(at, kind="stable")
    at, change = at[order], change[order]
    # accumulated in event order from slope0 and d0, as the generated C does
    slopes = np.cumsum(np.concatenate(([slope0], change)))  # the slope before each event
    values = np.cumsum(np.concatenate(([d0], slopes[:-1] * np.diff(np.concatenate(([0.0],
                                                                                 at))))))[1:]
    cross = np.flatnonzero(values >= 0.0)
    if cross.size:
        j = int(cross[0])
        s0, v0 = (0.0, d0) if j == 0 else (float(at[j - 1]), float(values[j - 1]))
        slope = float(slopes[j])
        return float(at[j]) if slope <= 0.0 else min(s0 - v0 / slope, float(at[j]))
    s_last, v_last = (0.0, d0) if at.size == 0 else (float(at[-1]), float(values[-1]))
    if kappa > 0.0:
        return s_last - v_last / kappa
    recession = a0 + float(np.abs(qq).sum())
    if -recession > CERTIFICATE_RTOL * (abs(a0) + float(np.abs(qq).sum())):
        return math.inf
    return s_last if s_last > 0.0 else 1.0
