"""The describing-function prediction of limit cycles in the saturated deadbeat loop.

The loop is ``x(k+1) = A x(k) + b sat(g^T x(k))`` (the paper's eq. 21). The
nonlinearity sees the linear part

    L(z) = g^T (zI - A)^-1 b,

and a harmonic-balance limit cycle of amplitude ``M`` (of ``g^T x``) and
frequency ``w`` needs ``DF(M) L(e^{iwT}) = 1`` (eq. 29): ``L`` real there and
``L = 1/DF(M) >= 1``.

What this module adds to the paper:

- ``L`` two ways, Faddeev-LeVerrier (eq. 31, any ``n``) and a direct solve.
- *Every* real crossing on ``(0, pi/T]``, found from the sign changes of
  ``F(w_N) = Re D Im N - Im D Re N`` on a dense log grid, refined by Brent's
  method, plus the real roots of ``F`` as a polynomial (so tangent roots are
  not missed), and the Nyquist point ``z = -1``, where ``L`` is always real.
- Each candidate's stability by Loeb's criterion, and optionally a simulation
  started on the predicted orbit, which tells the one the loop settles into.
  The paper reported a single, too-short period; on ``experiment`` there are
  two candidates and the stable one is the low-frequency one.

Multi-input loops: one channel saturates and the other channels stay linear
(their feedback is folded into the linear part). Several channels saturating at
once are not covered by this single-input describing-function analysis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.optimize

from .._checks import as_count, as_positive, one_of
from .._repr import short_repr
from ..errors import ModelError
from ..models import DiscreteModel
from ._saturation import _gain, saturated_deadbeat

__all__ = [
    "describing_function",
    "inverse_describing_function",
    "faddeev_leverrier",
    "LoopTransfer",
    "loop_transfer",
    "Crossing",
    "real_crossings",
    "LimitCycleCandidate",
    "limit_cycle_candidates",
    "matching_candidate",
]

#: Largest |Im L| / |L| accepted for a refined crossing (the refinement reaches ~1e-14).
CROSSING_REL_TOL = 1e-8
#: Relative distance in ``w_N`` below which two roots are the same crossing.
SAME_ROOT_RTOL = 1e-7
#: Relative period agreement that counts a simulated oscillation as a given candidate.
PERIOD_MATCH_RTOL = 0.10
#: The two ways :class:`LoopTransfer` evaluates ``L(z)``.
L_METHODS = ("direct", "faddeev-leverrier")


# --------------------------------------------------------------------- describing function
def describing_function(M, S: float = 1.0):
    """Describing function of a unit-slope saturation at level ``S`` (eq. 24, paper-notes sign).

    ``DF(M) = (2/pi) [asin(S/M) + (S/M) sqrt(1 - (S/M)^2)]`` for ``M > S``, else 1.

    Parameters
    ----------
    M : float or array_like
        Amplitude of the sinusoid entering the saturation (``M >= 0``).
    S : float
        Saturation level (positive).

    Returns
    -------
    float or ndarray
        The ratio of the output's fundamental amplitude to ``M``, in ``(0, 1]``.

    Raises
    ------
    ModelError
        ``S`` not positive, or ``M`` negative or not finite.

    Examples
    --------
    >>> from deadbeat.analysis import describing_function
    >>> round(describing_function(2.0), 6)
    0.608998
    >>> describing_function(0.5)
    1.0
    """
    S = as_positive(S, "S")
    M_arr = np.asarray(M, dtype=float)
    if not np.all(np.isfinite(M_arr)) or np.any(M_arr < 0):
        raise ModelError(f"M must be finite and non-negative, got {M!r}")
    r = np.divide(S, M_arr, out=np.full(M_arr.shape, np.inf), where=M_arr > 0)
    rc = np.minimum(r, 1.0)
    df = np.where(r >= 1.0, 1.0, (2.0 / np.pi) * (np.arcsin(rc) + rc * np.sqrt(1.0 - rc * rc)))
    return float(df) if df.ndim == 0 else df


def inverse_describing_function(DF, S: float = 1.0):
    """The amplitude ``M > S`` whose describing function is ``DF`` (``0 < DF < 1``).

    ``DF(M)`` is strictly decreasing for ``M > S`` (its derivative in ``r = S/M``
    is ``(4/pi) sqrt(1 - r^2) > 0``), so the inverse is unique; it is found by
    Brent's method on ``r`` in ``(0, 1)`` to machine precision. ``DF = 1``
    returns ``S`` (every ``M <= S`` has ``DF = 1``; ``S`` is the largest).

    Raises
    ------
    ModelError
        ``DF`` outside ``(0, 1]``.

    Examples
    --------
    >>> from deadbeat.analysis import describing_function, inverse_describing_function
    >>> round(inverse_describing_function(describing_function(7.5, 2.0), 2.0), 12)
    7.5
    """
    S = as_positive(S, "S")
    d = np.asarray(DF, dtype=float)
    if not np.all(np.isfinite(d)) or np.any(d <= 0) or np.any(d > 1):
        raise ModelError(f"DF must be in (0, 1], got {DF!r}")
    flat = d.ravel()
    out = np.empty_like(flat)
    for i, target in enumerate(flat):
        if target == 1.0:
            out[i] = S
            continue

        def f(r, target=target):
            return (2.0 / np.pi) * (math.asin(r) + r * math.sqrt(1.0 - r * r)) - target

        r = scipy.optimize.brentq(f, 0.0, 1.0, xtol=1e-300, rtol=4 * np.finfo(float).eps)
        out[i] = S / r
    out = out.reshape(d.shape)
    return float(out) if out.ndim == 0 else out


# --------------------------------------------------------------------- the linear part
def faddeev_leverrier(A) -> tuple[np.ndarray, np.ndarray]:
    """Faddeev-LeVerrier: ``adj(zI - A) = sum_k B_k z^(n-1-k)``, ``det = sum_k d_k z^(n-k)``.

    ``B_0 = I``, ``d_k = -tr(A B_(k-1)) / k``, ``B_k = A B_(k-1) + d_k I`` (eq. 31
    for any ``n``).

    Returns
    -------
    Bk : (n, n, n) ndarray
        ``B_0 .. B_(n-1)``.
    d : (n+1,) ndarray
        ``d_0 = 1, d_1 .. d_n`` (the characteristic polynomial, highest power first).

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat.analysis import faddeev_leverrier
    >>> Bk, d = faddeev_leverrier(np.diag([2.0, 3.0]))
    >>> d.tolist()
    [1.0, -5.0, 6.0]
    """
    A = np.asarray(A, dtype=float)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ModelError(f"A must be square, got shape {A.shape}")
    n = A.shape[0]
    Bk = np.empty((n, n, n))
    d = np.empty(n + 1)
    d[0] = 1.0
    Bprev = np.eye(n)
    Bk[0] = Bprev
    for k in range(1, n + 1):
        AB = A @ Bprev
        d[k] = -np.trace(AB) / k
        if k < n:
            Bprev = AB + d[k] * np.eye(n)
            Bk[k] = Bprev
    return Bk, d


@dataclass(frozen=True, eq=False)
class LoopTransfer:
    """``L(z) = g^T (zI - A)^-1 b``, the linear part the saturation sees.

    Attributes
    ----------
    A : (n, n) ndarray
        The loop's state matrix (for a multi-input model: ``A`` plus the linear
        feedback of the channels that do not saturate).
    b : (n,) ndarray
        Input column of the saturating channel.
    g : (n,) ndarray
        Gain row of the saturating channel (``u = sat(g^T x)``).
    dt : float
        Sample time in seconds.
    channel : int
        Which input saturates.
    numerator : (n,) ndarray
        ``g^T B_k b`` for ``k = 0 .. n-1`` (Faddeev-LeVerrier).
    denominator : (n+1,) ndarray
        ``d_0 = 1 .. d_n``.
    """

    A: np.ndarray
    b: np.ndarray
    g: np.ndarray
    dt: float
    channel: int
    numerator: np.ndarray
    denominator: np.ndarray

    def __repr__(self) -> str:
        return short_repr(self)

    @property
    def n(self) -> int:
        """Number of states."""
        return self.A.shape[0]

    def __call__(self, z, *, method: str = "direct"):
        """``L(z)`` at the points ``z`` (``method``: ``"direct"`` or ``"faddeev-leverrier"``)."""
        z = np.asarray(z, dtype=complex)
        one_of(method, L_METHODS, "method")
        if method == "direct":
            flat = z.ravel()
            eye = np.eye(self.n)
            mats = flat[:, None, None] * eye - self.A
            v = np.linalg.solve(mats, np.broadcast_to(self.b, (flat.size, self.n))[..., None])
            out = (v[..., 0] @ self.g).reshape(z.shape)
        else:
            out = np.polyval(self.numerator, z) / np.polyval(self.denominator, z)
        return complex(out) if out.ndim == 0 else out

    def derivative(self, z):
        """``dL/dz = -g^T (zI - A)^-2 b`` at one point ``z``."""
        mat = complex(z) * np.eye(self.n) - self.A
        v = np.linalg.solve(mat, self.b.astype(complex))
        return complex(-self.g @ np.linalg.solve(mat, v))

    def N(self, w_N):
        """Eq. 31's numerator: ``sum_k gB_kb (1+w)^(n-1-k) (1-w)^(k+1)``, ``w = i w_N``."""
        w = 1j * np.asarray(w_N, dtype=float)
        n = self.n
        return sum(
            c * (1 + w) ** (n - 1 - k) * (1 - w) ** (k + 1) for k, c in enumerate(self.numerator)
        )

    def D(self, w_N):
        """Eq. 31's denominator ``D(w_N)``: ``sum_k d_k (1+w)^(n-k) (1-w)^k``, ``w = i w_N``."""
        w = 1j * np.asarray(w_N, dtype=float)
        n = self.n
        return sum(c * (1 + w) ** (n - k) * (1 - w) ** k for k, c in enumerate(self.denominator))

    def F(self, w_N):
        """``F(w_N) = Re D Im N - Im D Re N`` (eq. 32); zero where ``L`` is real."""
        N, D = self.N(w_N), self.D(w_N)
        return D.real * N.imag - D.imag * N.real

    def F_polynomial(self) -> np.polynomial.Polynomial:
        """``F`` as a real polynomial in ``w_N`` (degree at most ``2n``)."""
        P = np.polynomial.Polynomial
        n = self.n
        one_p, one_m = P([1.0, 1j]), P([1.0, -1j])  # 1 + i w_N, 1 - i w_N
        N = sum(c * one_p ** (n - 1 - k) * one_m ** (k + 1) for k, c in enumerate(self.numerator))
        D = sum(c * one_p ** (n - k) * one_m**k for k, c in enumerate(self.denominator))
        Dc = P(np.conj(D.coef))  # conj(D(w_N)) for real w_N
        return P((N * Dc).coef.imag)


def loop_transfer(model: DiscreteModel, G, *, channel: int = 0) -> LoopTransfer:
    """The linear part ``L(z)`` of the saturated loop ``u = sat(G x)`` seen by one channel.

    The two evaluations (``method="direct"``, ``"faddeev-leverrier"``) agree to
    about ``1e-10`` relative on the unit circle away from poles; near a pole on
    the circle (a rigid-body mode at ``z = 1``) both lose relative accuracy like
    ``eps / |z - p|^2``, which is the conditioning of ``L`` there, not a defect
    of either.

    Parameters
    ----------
    model : DiscreteModel
    G : (m, n) array_like
        Feedback gain, ``u = G x``.
    channel : int
        The input that saturates; the others act linearly (``A + sum_j b_j g_j``).

    Raises
    ------
    ModelError
        ``G`` of the wrong shape, or ``channel`` out of range.

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat.models import DiscreteModel
    >>> from deadbeat.analysis import loop_transfer
    >>> m = DiscreteModel([[0, 1], [0, 0]], [[0], [1]], 1.0)
    >>> L = loop_transfer(m, [[1.0, 0.0]])            # L(z) = 1/z^2
    >>> np.round(L(1j), 12)
    np.complex128(-1+0j)
    """
    G = _gain(model, G)
    m = model.m
    if not (isinstance(channel, (int, np.integer)) and 0 <= channel < m):
        raise ModelError(f"channel must be an input index in 0..{m - 1}, got {channel!r}")
    others = [j for j in range(m) if j != channel]
    A = model.A + model.B[:, others] @ G[others] if others else model.A.copy()
    b = model.B[:, channel].copy()
    g = G[channel].copy()
    Bk, d = faddeev_leverrier(A)
    numerator = np.array([g @ Bk[k] @ b for k in range(model.n)])
    for arr in (A, b, g, numerator, d):
        arr.setflags(write=False)
    return LoopTransfer(A, b, g, model.dt, int(channel), numerator, d)


# --------------------------------------------------------------------- crossings
@dataclass(frozen=True)
class Crossing:
    """A frequency where ``L(e^{iwT})`` is real.

    Attributes
    ----------
    omega_N : float
        The w-plane frequency (``inf`` at the Nyquist point ``z = -1``).
    omega : float
        ``(1/T) atan2(2 w_N, 1 - w_N^2)`` in rad/s (eq. 30).
    re_L : float
        ``L`` there (real).
    nyquist : bool
        True for ``z = -1``.
    """

    omega_N: float
    omega: float
    re_L: float
    nyquist: bool


def omega_from_omega_N(omega_N, dt: float):
    """Eq. 30: ``w = (1/T) atan2(2 w_N, 1 - w_N^2)`` (``w_N = inf`` gives ``pi/T``)."""
    wn = np.asarray(omega_N, dtype=float)
    out = np.where(np.isinf(wn), np.pi, np.arctan2(2 * wn, 1 - wn * wn)) / dt
    return float(out) if out.ndim == 0 else out


def real_crossings(
    loop: LoopTransfer, *, grid: int = 20001, span: tuple[float, float] = (1e-9, 1e9)
) -> list[Crossing]:
    """Every ``w_N`` in ``(0, inf]`` where ``L`` is real, in increasing frequency.

    Sign changes of ``F`` on a log grid of ``grid`` points over ``span`` are
    refined by Brent's method; the polynomial roots of ``F`` that lie on the
    positive real axis are added (a tangent, sign-preserving root is otherwise
    missed); every root is checked (``|Im L| <= 1e-8 |L|``). Roots where ``D``
    vanishes (a pole of ``L`` on the unit circle) are left out. The Nyquist
    point ``z = -1`` (``w_N = inf``) is always included: there ``L`` is real.

    Examples
    --------
    >>> from deadbeat.models import DiscreteModel
    >>> from deadbeat.analysis import loop_transfer, real_crossings
    >>> m = DiscreteModel([[0, 1], [0, 0]], [[0], [1]], 1.0)
    >>> found = real_crossings(loop_transfer(m, [[1, 0]]))       # L(z) = 1/z^2
    >>> [(round(c.omega_N, 9), round(c.re_L, 9)) for c in found]
    [(1.0, -1.0), (inf, 1.0)]
    """
    lo, hi = span
    if not (0 < lo < hi and math.isfinite(hi)):
        raise ModelError(f"span must be 0 < low < high < inf, got {span!r}")
    grid = as_count(grid, "grid", minimum=3, what="points")
    wn = np.geomspace(lo, hi, grid)
    F = loop.F(wn)
    roots: list[float] = []

    def refine(a: float, b: float) -> float | None:
        fa, fb = float(loop.F(a)), float(loop.F(b))
        if fa == 0.0:
            return a
        if fb == 0.0:
            return b
        if fa * fb > 0:  # a sign change at rounding level only; verified (and dropped) below
            return a if abs(fa) < abs(fb) else b
        return scipy.optimize.brentq(loop.F, a, b, xtol=1e-300, rtol=4 * np.finfo(float).eps)

    for i in range(grid - 1):
        fa, fb = F[i], F[i + 1]
        if fa == 0.0:
            roots.append(float(wn[i]))
        elif fa * fb < 0:
            roots.append(refine(wn[i], wn[i + 1]))
    # Polynomial roots catch tangencies (even multiplicity) that do not change sign.
    poly = loop.F_polynomial()
    scale = np.max(np.abs(poly.coef)) if poly.coef.size else 0.0
    if scale > 0:
        trimmed = poly.trim(tol=scale * 1e-14)
        if trimmed.degree() >= 1:
            for r in trimmed.roots():
                if r.real > 0 and abs(r.imag) <= 1e-6 * abs(r):
                    roots.append(float(r.real))
    crossings: list[Crossing] = []
    accepted: list[float] = []
    for r in sorted(roots):
        if any(abs(r - a) <= SAME_ROOT_RTOL * max(r, a) for a in accepted):
            continue
        z = complex((1 + 1j * r) / (1 - 1j * r))
        D = loop.D(r)
        if abs(D) <= 1e-12 * (1 + r) ** loop.n:  # pole of L on the unit circle
            continue
        Lz = loop(z)
        if abs(Lz.imag) > CROSSING_REL_TOL * max(abs(Lz), 1e-300):
            continue
        accepted.append(r)
        crossings.append(Crossing(r, omega_from_omega_N(r, loop.dt), float(Lz.real), False))
    try:
        L_nyq = loop(-1.0 + 0j)
    except np.linalg.LinAlgError:  # an eigenvalue at z = -1: a pole, not a crossing
        L_nyq = complex(math.inf)
    if np.isfinite(L_nyq):
        crossings.append(Crossing(math.inf, math.pi / loop.dt, float(L_nyq.real), True))
    return crossings


# --------------------------------------------------------------------- candidates
@dataclass(frozen=True)
class LimitCycleCandidate:
    """A describing-function limit cycle: ``DF(M) L(e^{iwT}) = 1`` with ``L >= 1``.

    Attributes
    ----------
    channel : int
        The saturating input.
    omega_N : float
        w-plane frequency (``inf`` at the Nyquist point).
    omega : float
        Frequency in rad/s (eq. 30).
    period_s, period_samples : float
        ``2 pi / omega`` in seconds and in samples.
    re_L : float
        ``L`` at the crossing.
    DF : float
        ``1 / re_L``.
    amplitude_ratio : float
        ``M / S``: the amplitude of ``g^T x`` over the saturation level. At the
        Nyquist point the signal alternates ``+-M`` and the exact describing
        function of saturation is ``S/M``, so there ``M/S = re_L``.
    loeb_slope : float
        ``Im dL/dw`` at the crossing (s/rad).
    stable : bool
        Loeb's criterion: with ``DF`` decreasing in ``M``, the cycle is stable
        iff ``Im dL/dw < 0`` (a larger amplitude then decays).
    nyquist : bool
        True for the period-2 candidate at ``z = -1``.
    simulated_period_samples : float or None
        Period of the oscillation a simulation started on this candidate's
        predicted orbit settles into (None: it settled, or not simulated).
    attracting : bool or None
        Whether that simulation stays on this candidate (period within 10%).
    """

    channel: int
    omega_N: float
    omega: float
    period_s: float
    period_samples: float
    re_L: float
    DF: float
    amplitude_ratio: float
    loeb_slope: float
    stable: bool
    nyquist: bool
    simulated_period_samples: float | None = None
    attracting: bool | None = None

    def amplitude(self, S: float) -> float:
        """The predicted amplitude ``M`` of ``g^T x`` at saturation level ``S``."""
        return self.amplitude_ratio * as_positive(S, "S")


def _candidate_orbit_state(loop: LoopTransfer, cand: LimitCycleCandidate, S: float):
    """A state on the predicted orbit: ``x(k) = Im(v e^{iwkT})`` with ``g^T x = M sin(wkT)``."""
    z = np.exp(1j * cand.omega * loop.dt)
    M = cand.amplitude(S)
    v = np.linalg.solve(z * np.eye(loop.n) - loop.A, loop.b.astype(complex)) * cand.DF * M
    # g^T v = DF M L = M; start a quarter period in so that g^T x(0) = M (the peak).
    return np.imag(v * 1j)


def limit_cycle_candidates(
    model: DiscreteModel,
    G,
    *,
    channel: int | None = None,
    simulate: bool = True,
    perturbation: float = 0.05,
    steps: int = 2000,
) -> list[LimitCycleCandidate]:
    """Every describing-function limit-cycle candidate of ``u = sat(G x)``, judged.

    Parameters
    ----------
    model : DiscreteModel
    G : (m, n) array_like
        The feedback gain (``deadbeat_gain(A, B).G`` for the paper's loop).
    channel : int, optional
        The saturating input (the others linear). Default: every channel of a
        multi-input model in turn; channel 0 of a single-input one.
    simulate : bool
        Also start a saturated simulation on each candidate's predicted orbit
        (amplitude scaled by ``1 + perturbation``; the loop is homogeneous in
        the level, so ``S = 1`` loses nothing) and record the period it
        settles into and whether that is this candidate.
    perturbation : float
        Relative amplitude offset of that start.
    steps : int
        Length of that simulation.

    Returns
    -------
    list of LimitCycleCandidate
        Crossings with ``L >= 1``, by channel and increasing frequency.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import deadbeat_gain
    >>> from deadbeat.analysis import limit_cycle_candidates
    >>> m = load_model("experiment")
    >>> cands = limit_cycle_candidates(m, deadbeat_gain(m.A, m.B).G)
    >>> [(round(c.omega, 1), c.stable) for c in cands]
    [(40.4, True), (307.0, False)]
    """
    G = _gain(model, G)
    channels = range(model.m) if channel is None else [channel]
    out: list[LimitCycleCandidate] = []
    for ch in channels:
        loop = loop_transfer(model, G, channel=ch)
        for c in real_crossings(loop):
            if c.re_L < 1.0:
                continue
            DF = 1.0 / c.re_L
            if c.nyquist:
                ratio = c.re_L
            else:
                ratio = inverse_describing_function(DF) if DF < 1.0 else 1.0
            z = np.exp(1j * c.omega * model.dt)
            slope = (loop.derivative(z) * 1j * model.dt * z).imag
            period_samples = 2 * math.pi / (c.omega * model.dt)
            out.append(
                LimitCycleCandidate(
                    channel=ch, omega_N=c.omega_N, omega=c.omega,
                    period_s=period_samples * model.dt, period_samples=period_samples,
                    re_L=c.re_L, DF=DF, amplitude_ratio=float(ratio), loeb_slope=float(slope),
                    stable=bool(slope < 0), nyquist=c.nyquist,
                )
            )
    if simulate:
        out = [_simulate_candidate(model, G, c, perturbation, steps) for c in out]
    return out


def _simulate_candidate(model, G, cand, perturbation, steps):

    loop = loop_transfer(model, G, channel=cand.channel)
    x0 = _candidate_orbit_state(loop, cand, 1.0) * (1.0 + perturbation)
    limit = np.full(model.m, np.inf)
    limit[cand.channel] = 1.0
    run = saturated_deadbeat(model, G, x0, umax=limit, steps=steps)
    if not run.limit_cycle:
        return _replace(cand, simulated_period_samples=None, attracting=False)
    agree = abs(run.period_samples - cand.period_samples) <= PERIOD_MATCH_RTOL * cand.period_samples
    return _replace(cand, simulated_period_samples=run.period_samples, attracting=bool(agree))


def _replace(c, **kw):
    from dataclasses import replace

    return replace(c, **kw)


def matching_candidate(candidates, run, *, rtol: float = PERIOD_MATCH_RTOL):
    """The candidate whose period is nearest a simulated limit cycle's (within ``rtol``).

    Returns None if ``run`` has no limit cycle or no candidate is within ``rtol``.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import deadbeat_gain
    >>> from deadbeat.analysis import limit_cycle_candidates, matching_candidate
    >>> from deadbeat.analysis import saturated_deadbeat
    >>> m = load_model("experiment"); G = deadbeat_gain(m.A, m.B).G
    >>> run = saturated_deadbeat(m, G, [-30, -10, 0, 0], umax=150_000)
    >>> round(matching_candidate(limit_cycle_candidates(m, G, simulate=False), run).omega, 1)
    40.4
    """
    if not getattr(run, "limit_cycle", False) or run.period_samples is None:
        return None
    best = None
    for c in candidates:
        err = abs(c.period_samples - run.period_samples) / c.period_samples
        if err <= rtol and (best is None or err < best[0]):
            best = (err, c)
    return None if best is None else best[1]


def describing_function_table(model: DiscreteModel, G, *, channel: int | None = None,
                              candidates: list[LimitCycleCandidate] | None = None
                              ) -> tuple[list[str], list[list[str]]]:
    """Every real crossing of the describing-function condition, each with its verdict.

    One row per crossing of ``Im L = 0`` (the Nyquist point included), per
    saturating channel: the limit-cycle candidates (``L >= 1``) with their
    period, amplitude ratio, Loeb stability and whether the simulation settles
    into them, and the crossings with ``L < 1``, which no saturation level can
    turn into a limit cycle (the describing function is at most 1), said so.
    For a report's table (``Report.table(*describing_function_table(m, G))``).

    Parameters
    ----------
    model : DiscreteModel
    G : (m, n) array_like
    channel : int, optional
        One saturating input (default: each in turn).
    candidates : list of LimitCycleCandidate, optional
        Already computed by :func:`limit_cycle_candidates` (else computed here).

    Returns
    -------
    header, rows : list of str, list of list of str

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import deadbeat_gain
    >>> from deadbeat.analysis import describing_function_table
    >>> m = load_model("experiment")
    >>> header, rows = describing_function_table(m, deadbeat_gain(m.A, m.B).G)
    >>> [r[-1] for r in rows]
    ['yes: stable (Loeb), the simulation settles into it', 'yes: unstable (Loeb)', 'no: L < 1']
    """
    G = np.atleast_2d(np.asarray(getattr(G, "G", G), dtype=float))  # or a DeadbeatGain
    cands = (limit_cycle_candidates(model, G, channel=channel) if candidates is None
             else candidates)
    channels = range(model.m) if channel is None else (channel,)
    header = ["channel", "w_N", "w (rad/s)", "period (s)", "period (samples)", "Re L", "DF",
              "M/S", "limit cycle possible"]
    rows = []
    for ch in channels:
        loop = loop_transfer(model, G, channel=ch)
        for c in real_crossings(loop):
            match = next((k for k in cands if k.channel == ch and k.nyquist == c.nyquist
                          and math.isclose(k.omega, c.omega, rel_tol=1e-9)), None)
            period_s = 2 * math.pi / c.omega if c.omega > 0 else math.inf
            name = model.inputs[ch]
            wn = "inf (z = -1)" if c.nyquist else f"{c.omega_N:.6g}"
            if match is None:
                rows.append([name, wn, f"{c.omega:.6g}", f"{period_s:.6g}",
                             f"{period_s / model.dt:.4g}", f"{c.re_L:.6g}", "-", "-",
                             "no: L < 1" if c.re_L < 1 else "no"])
                continue
            verdict = "yes: " + ("stable (Loeb)" if match.stable else "unstable (Loeb)")
            if match.attracting:
                verdict += ", the simulation settles into it"
            rows.append([name, wn, f"{match.omega:.6g}", f"{match.period_s:.6g}",
                         f"{match.period_samples:.4g}", f"{match.re_L:.6g}", f"{match.DF:.4g}",
                         f"{match.amplitude_ratio:.6g}", verdict])
    return header, rows
