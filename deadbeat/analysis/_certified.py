"""A certified safe region for the saturated loop ``u = sat(G x)`` (after Hu and Lin).

The describing function predicts; this module proves. With an auxiliary gain
``H`` and the ellipsoid ``E(P) = {x : x^T P x <= 1}``:

- if ``|h_i x| <= S_i`` on ``E(P)`` (``E(P)`` inside the linear region of ``H``),
  then for every ``x`` in ``E(P)``, ``sat(G x)`` lies in the convex hull of
  ``D G x + (I - D) H x`` over the ``2^m`` diagonal 0/1 matrices ``D``
  (Hu, Lin and Chen, "An analysis and design method for linear systems subject
  to actuator saturation and disturbance", Automatica 38, 2002, Lemma 1);
- if moreover every vertex ``A_D = A + B (D G + (I - D) H)`` contracts
  ``P`` (``A_D^T P A_D < P``), then ``E(P)`` is contractively invariant and
  every trajectory that starts in it converges to the origin.

With ``Q = P^-1`` and ``Y = H Q`` both conditions are LMIs. The SDP maximizes
the scale ``alpha`` such that ``alpha x0`` lies in ``E(P)`` (minimize
``t = 1/alpha^2`` subject to ``[[t, x0^T], [x0, Q]] >= 0``), solved with
cvxpy and Clarabel (SCS as the fallback). The answer is then *checked* in
floating point, not trusted: with ``Q = R R^T``, every ``||R^-1 A_D R||_2``
must be below 1 and every ``||h_i R||`` at most ``S_i``; a solution that fails
the first is rejected (``SolverError``), one that fails the second is shrunk.
So a certificate the simulation contradicts cannot be returned.

The problem is solved in scaled coordinates (input by ``S``, state by ``S / |G|``)
so that the SDP sees numbers near 1 even for the paper's counts.
"""

from __future__ import annotations

import itertools
import warnings
from dataclasses import dataclass

import numpy as np

from .._checks import as_number, as_vector, one_of, renamed
from .._repr import short_repr
from ..errors import ArgumentError, ModelError, SolverError
from ..models import DiscreteModel
from ._saturation import _gain, _limit

#: The SDP solvers tried, in this order (both ship with cvxpy).
SDP_SOLVERS = ("CLARABEL", "SCS")

__all__ = ["CertifiedRegion", "certified_region", "CONTRACTION_MARGIN"]

#: Required contraction of every vertex: ``A_D^T P A_D <= (1 - margin) P`` in the SDP.
#: It keeps the LMIs strict so that the floating-point check of the solution passes.
CONTRACTION_MARGIN = 1e-4


@dataclass(frozen=True, eq=False)
class CertifiedRegion:
    """An ellipsoid ``{x : x^T P x <= 1}`` from which ``u = sat(G x)`` provably converges.

    Attributes
    ----------
    alpha : float
        Largest scale found such that ``alpha * x0`` is certified.
    x0 : (n,) ndarray
        The direction the region was optimized for.
    P : (n, n) ndarray
        The ellipsoid's matrix.
    H : (m, n) ndarray
        The auxiliary gain of the certificate.
    umax : (m,) ndarray
        Saturation levels.
    contraction : float
        ``max_D ||R^-1 A_D R||_2`` (below 1: each step shrinks ``x^T P x``
        by at least the square of it).
    solver : str
        The SDP solver that produced it.
    """

    alpha: float
    x0: np.ndarray
    P: np.ndarray
    H: np.ndarray
    umax: np.ndarray
    contraction: float
    solver: str

    def __repr__(self) -> str:
        return short_repr(self)

    @property
    def limit(self) -> np.ndarray:
        """Deprecated name of :attr:`umax`."""
        warnings.warn("CertifiedRegion.limit is deprecated: use CertifiedRegion.umax",
                      DeprecationWarning, stacklevel=2)
        return self.umax

    def contains(self, x) -> bool:
        """Whether ``x`` lies in the certified ellipsoid."""
        x = np.asarray(x, dtype=float).reshape(-1)
        return bool(x @ self.P @ x <= 1.0)

    def simulated_ratio(self, onset_alpha: float) -> float:
        """``alpha`` over the simulated largest safe scale (1 would be tight)."""
        return self.alpha / float(onset_alpha)


def _vertices(m: int):
    for bits in itertools.product((0.0, 1.0), repeat=m):
        yield np.diag(bits)


def certified_region(
    model: DiscreteModel,
    G,
    x0,
    *,
    umax=None,
    solver: str | None = None,
    margin: float = CONTRACTION_MARGIN,
    limit=None,
) -> CertifiedRegion:
    """The largest ``alpha`` such that ``alpha * x0`` provably converges under ``u = sat(G x)``.

    Parameters
    ----------
    model : DiscreteModel
    G : (m, n) array_like
        Feedback gain (``u = G x``); ``A + B G`` must be Schur stable.
    x0 : (n,) array_like
        Direction of the initial error.
    umax : float or (m,) array_like
        Saturation level per input (required).
    solver : str, optional
        ``"CLARABEL"`` or ``"SCS"`` (default: Clarabel, then SCS if it fails).
    margin : float
        Contraction margin of the LMIs (see ``CONTRACTION_MARGIN``).
    limit : float or (m,) array_like, optional
        Deprecated name of ``umax``.

    Returns
    -------
    CertifiedRegion

    Raises
    ------
    ModelError
        Bad shapes, ``x0 = 0``, a non-positive or infinite ``umax``, ``A + B G``
        not Schur stable.
    SolverError
        The SDP fails, or its answer does not pass the floating-point check.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import deadbeat_gain
    >>> from deadbeat.analysis import certified_region
    >>> m = load_model("experiment"); G = deadbeat_gain(m.A, m.B).G
    >>> r = certified_region(m, G, [-30, -10, 0, 0], umax=150_000)
    >>> 0 < r.alpha < 150_000 / 183_930          # never beyond the simulated onset
    True
    """
    import cvxpy as cp

    G = _gain(model, G)
    x = as_vector(x0, model.n, "x0")
    lim = _limit(renamed(umax, limit, "umax", "limit"), model.m)
    if lim is None or not np.all(np.isfinite(lim)):
        raise ArgumentError("umax must be finite on every input for a certified region")
    if not np.any(x):
        raise ModelError("x0 must not be zero: it gives the direction to certify")
    margin = as_number(margin, "margin", low=0.0, high=1.0, low_open=True, high_open=True)
    n, m = model.n, model.m
    radius = np.max(np.abs(np.linalg.eigvals(model.A + model.B @ G)))
    if radius >= 1:
        raise ModelError(
            "A + B G must be Schur stable for a certified region, "
            f"its spectral radius is {radius:.4g}"
        )
    # Scaled coordinates: x = c xi, u = S v. Then xi+ = A xi + Bs sat1(Gs xi).
    # c = S / |G|: the scaled gain has entries of order 1 and so, through |h_i xi| <= 1,
    # does the ellipsoid; the answer does not depend on c (sat_S(G x) = S sat_1(G x / S)).
    c = float(np.min(lim / np.max(np.abs(G), axis=1).clip(min=1e-300)))
    Bs = model.B * lim / c
    Gs = (G * c) / lim[:, None]
    A = model.A
    xi0 = x / c
    xi0 = xi0 / np.linalg.norm(xi0)  # a unit direction keeps t = 1/alpha^2 of order 1

    Q = cp.Variable((n, n), symmetric=True)
    Y = cp.Variable((m, n))
    t = cp.Variable()
    cons = []
    for D in _vertices(m):
        AQ = A @ Q + Bs @ (D @ Gs @ Q + (np.eye(m) - D) @ Y)
        cons.append(cp.bmat([[(1 - margin) * Q, AQ.T], [AQ, Q]]) >> 0)
    for i in range(m):
        cons.append(cp.bmat([[np.ones((1, 1)), Y[i : i + 1, :]], [Y[i : i + 1, :].T, Q]]) >> 0)
    cons.append(cp.bmat([[cp.reshape(t, (1, 1), order="C"), xi0[None, :]], [xi0[:, None], Q]]) >> 0)
    prob = cp.Problem(cp.Minimize(t), cons)
    order = [one_of(str(solver).upper(), SDP_SOLVERS, "solver")] if solver else SDP_SOLVERS
    last = "not solved"
    for name in order:
        try:
            opts = {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 20_000} if name == "SCS" else {}
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # inaccuracy is checked below
                prob.solve(solver=name, **opts)
        except cp.error.SolverError as exc:
            last = f"{name}: {exc}"
            continue
        if prob.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and Q.value is not None:
            try:
                return _verified(model, G, x, lim, c, Q.value, Y.value, name)
            except SolverError as exc:
                last = f"{name}: {exc}"
                continue
        last = f"{name}: status {prob.status}"
    raise SolverError(f"the certified-region SDP failed ({last})")


def _verified(model, G, x, lim, c, Qv, Yv, solver_name) -> CertifiedRegion:
    """Check the SDP's answer in floating point and map it back to the model's units."""
    m = model.m
    Qv = 0.5 * (Qv + Qv.T)
    try:
        R = np.linalg.cholesky(Qv)
    except np.linalg.LinAlgError:
        raise SolverError("the SDP's Q is not positive definite") from None
    Hs = np.linalg.solve(Qv, Yv.T).T  # H = Y Q^-1 in scaled coordinates
    Bs = model.B * lim / c
    Gs = (G * c) / lim[:, None]
    worst = 0.0
    for D in _vertices(m):
        AD = model.A + Bs @ (D @ Gs + (np.eye(m) - D) @ Hs)
        M = np.linalg.solve(R, AD @ R)
        worst = max(worst, float(np.linalg.norm(M, 2)))
    if not worst < 1.0:
        raise SolverError(f"a vertex of the certificate does not contract (norm {worst:.6g})")
    # Linear-region inclusion ||h_i R|| <= 1; shrink the ellipsoid if the solver overshot.
    reach = max(float(np.linalg.norm(Hs[i] @ R)) for i in range(m))
    if reach > 1.0:
        R = R / reach
    Rinv_x = np.linalg.solve(R, x / c)
    alpha = 1.0 / float(np.linalg.norm(Rinv_x)) * (1 - 1e-12)
    # Back to model units: xi = x / c, so P = Pxi / c^2, H = lim * Hs / c.
    Pxi = np.linalg.inv(R @ R.T)
    P = 0.5 * (Pxi + Pxi.T) / c**2
    H = (Hs * lim[:, None]) / c
    for arr in (P, H, x, lim):
        arr.setflags(write=False)
    return CertifiedRegion(float(alpha), x, P, H, lim, worst, solver_name)
