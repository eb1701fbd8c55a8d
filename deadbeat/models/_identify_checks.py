"""What an identified model's own uncertainty says about it: modes with standard errors,
and the sentences that say when a model is not physical.

Every identification (least squares or grey box) hands this module its ``A``, the
derivatives of ``A`` (and ``B``) with respect to its free coefficients and their
covariance. First-order perturbation of the eigenvalues (``dlambda = w^H dA v``
with ``w^H v = 1``) then gives each eigenvalue's standard error, and the delta
method the standard errors of each oscillatory mode's period and damping ratio.
The checks compare what the fit found with what its uncertainty allows:

* an eigenvalue outside the unit circle by more than ``UNSTABLE_SIGMAS``
  standard errors (a passive mechanism is not unstable);
* a complex pair where a rigid-body eigenvalue at 1 is expected (the states are
  measured positions and their differences, or the caller says so): the fit
  made the rigid-body motion a slow oscillation;
* an oscillatory mode outside the band the samples resolve (a period longer
  than the longest run: not one cycle observed), or a real negative eigenvalue
  (a sign flip every sample, at the Nyquist frequency);
* an input whose own effect (its column of ``B``) the data resolve to worse
  than ``EXCITATION_RSE_WARN`` (relative standard error).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["IdentificationWarning", "ModeEstimate"]

#: An eigenvalue counts as outside the unit circle (or a pair as complex, or an eigenvalue
#: as negative) when it is more than this many of its standard errors beyond: 3 sigma, a
#: 0.13% one-sided chance for a model that is really on the boundary.
UNSTABLE_SIGMAS = 3.0

#: Below this distance no eigenvalue counts as off the unit circle, complex or negative,
#: whatever its standard error: a double (defective) eigenvalue, such as a rigid body's
#: position and velocity at 1, comes out of eig only to ~sqrt(eps) = 1.5e-8, and a model
#: whose eigenvalue is fixed by its structure has a standard error of 0.
EIGEN_ATOL = 1e-6

#: An input's own effect is "resolved" when its column of B is known to this relative
#: standard error. 10%: the paper's deadbeat gain needs its model to about 1% (the
#: experiment model's load gains are ~1e4, and a measured fit off by
#: ~18% in one B entry destabilized the true loop); at 10% in the norm of B no gain
#: computed from the fit can be trusted, and the test run needs more excitation.
EXCITATION_RSE_WARN = 0.10


class IdentificationWarning(UserWarning):
    """An identified model that the data do not support, or that is not physical."""


@dataclass(frozen=True)
class ModeEstimate:
    """An oscillatory mode of an identified model (a complex pair), with standard errors.

    Attributes
    ----------
    eigenvalue : complex
        The discrete eigenvalue with positive imaginary part.
    period : float
        Damped period, s: ``2 pi dt / angle(z)`` (the paper's "belt period").
    damping : float
        Damping ratio of ``s = log(z) / dt``: ``-Re(s) / |s|``.
    period_se, damping_se : float
        Their standard errors from the fit's covariance (first order); NaN when
        the fit has no covariance.
    """

    eigenvalue: complex
    period: float
    damping: float
    period_se: float = math.nan
    damping_se: float = math.nan

    def as_dict(self) -> dict:
        """JSON-ready."""
        z = complex(self.eigenvalue)
        return {"eigenvalue": [z.real, z.imag], "period": self.period,
                "period_se": self.period_se, "damping": self.damping,
                "damping_se": self.damping_se}


def eigen_sensitivity(A: np.ndarray, dA: np.ndarray | None):
    """Eigenvalues of ``A`` and their derivatives ``(n, K)`` along ``dA`` (K, n, n)."""
    lam, V = np.linalg.eig(A)
    if dA is None:
        return lam, None
    try:
        W = np.linalg.inv(V)  # rows: left eigenvectors with w_i^H v_i = 1
    except np.linalg.LinAlgError:
        return lam, None
    if not np.all(np.isfinite(W)) or np.linalg.cond(V) > 1e12:
        return lam, None  # defective: first-order perturbation does not apply
    grad = np.einsum("ij,kjl,li->ik", W, dA, V)
    return lam, grad


def _var(grad_row: np.ndarray, cov: np.ndarray) -> float:
    return float(max(grad_row @ cov @ grad_row, 0.0))


def eigen_se(lam: np.ndarray, grad: np.ndarray | None, cov: np.ndarray | None):
    """Standard errors of ``|z|``, ``Re z`` and ``Im z`` of each eigenvalue."""
    n = lam.size
    if grad is None or cov is None:
        nan = np.full(n, np.nan)
        return nan, nan.copy(), nan.copy()
    se_abs, se_re, se_im = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        g = grad[i]
        z = lam[i]
        g_abs = np.real(np.conj(z) * g) / max(abs(z), 1e-300)
        se_abs[i] = math.sqrt(_var(g_abs, cov))
        se_re[i] = math.sqrt(_var(g.real, cov))
        se_im[i] = math.sqrt(_var(g.imag, cov))
    return se_abs, se_re, se_im


def mode_estimates(A: np.ndarray, dt: float, grad: np.ndarray | None,
                   cov: np.ndarray | None, lam: np.ndarray | None = None
                   ) -> tuple[ModeEstimate, ...]:
    """Every complex pair of ``A`` as a :class:`ModeEstimate`, shortest period first."""
    if lam is None:
        lam = np.linalg.eigvals(A)
    out = []
    for i, z in enumerate(lam):
        if z.imag <= 0 or abs(z) == 0:
            continue
        s = np.log(z) / dt
        a, b = s.real, s.imag
        mag = abs(s)
        period = 2 * math.pi / b
        damping = -a / mag
        p_se = d_se = math.nan
        if grad is not None and cov is not None:
            ds = grad[i] / (z * dt)  # d s / d theta
            g_period = -2 * math.pi / b**2 * ds.imag
            g_damp = (-(b * b) * ds.real + a * b * ds.imag) / mag**3
            p_se = math.sqrt(_var(g_period, cov))
            d_se = math.sqrt(_var(g_damp, cov))
        out.append(ModeEstimate(complex(z), float(period), float(damping), p_se, d_se))
    return tuple(sorted(out, key=lambda e: e.period))


def _z(z: complex) -> str:
    return f"{z.real:.4g}{z.imag:+.3g}j" if abs(z.imag) > 0 else f"{z.real:.4g}"


def physical_warnings(lam: np.ndarray, grad: np.ndarray | None, cov: np.ndarray | None, *,
                      dt: float, record: float, rigid_body: bool, imposed_one: bool = False
                      ) -> list[str]:
    """The sentences that say where the model is not physical (see the module docstring).

    ``record`` is the longest run, s; ``rigid_body`` says a rigid-body eigenvalue at 1
    is expected; ``imposed_one`` that ``A v = v`` was imposed (the eigenvalue 1 is then
    exact and not judged)."""
    out: list[str] = []
    se_abs, se_re, se_im = eigen_se(lam, grad, cov)
    k = UNSTABLE_SIGMAS

    def beyond(value: float, se: float) -> bool:
        return value > max(k * se if math.isfinite(se) else 0.0, EIGEN_ATOL)

    reported_unstable = set()
    for i, z in enumerate(lam):
        if z.imag < 0:
            continue
        if imposed_one and abs(z - 1) < 1e-12:
            continue
        if beyond(abs(z) - 1, se_abs[i]):
            reported_unstable.add(i)
            sig = (f", {(abs(z) - 1) / se_abs[i]:.3g} standard errors outside"
                   if math.isfinite(se_abs[i]) and se_abs[i] > 0 else "")
            out.append(
                f"eigenvalue {_z(z)} lies outside the unit circle (|z| = {abs(z):.4g}{sig}): "
                "the model is unstable where a damped mechanism is not; suspect spurious "
                "samples, a saturated input logged as commanded, friction, or too short a run"
            )
    if rigid_body and not imposed_one and lam.size:
        i = int(np.argmin(np.abs(lam - 1)))
        z = lam[i]
        if beyond(abs(z.imag), se_im[i]):
            period = 2 * math.pi * dt / abs(np.angle(z))
            out.append(
                f"the eigenvalue nearest 1 is a complex pair {_z(complex(z.real, abs(z.imag)))}"
                f" where the rigid-body motion should give a real eigenvalue at 1: the fit made "
                f"it an oscillation of period {period:.3g} s; impose it with --unit-eigenvalue "
                "(unit_eigenvalue=True) or record a longer run"
            )
    for i, z in enumerate(lam):
        if z.imag > 0 and beyond(z.imag, se_im[i]) and not (rigid_body and i == int(
                np.argmin(np.abs(lam - 1)))):
            period = 2 * math.pi * dt / abs(np.angle(z))
            if period > record:
                out.append(
                    f"the oscillatory mode {_z(z)} has a period of {period:.3g} s, longer than "
                    f"the longest run ({record:.3g} s): the data hold less than one cycle of it"
                )
        elif abs(z.imag) == 0 and beyond(-z.real, se_re[i]):
            out.append(
                f"eigenvalue {z.real:.4g} is negative: an oscillation at the Nyquist frequency "
                f"(a sign flip every sample of {dt:g} s), not a mode the samples resolve"
            )
    return out


def excitation_warnings(inputs, rse: np.ndarray, fraction: np.ndarray) -> list[str]:
    """One sentence per input whose own effect the data resolve to worse than
    ``EXCITATION_RSE_WARN``."""
    out = []
    for name, r, f in zip(inputs, rse, fraction, strict=True):
        if not r <= EXCITATION_RSE_WARN:
            known = f"{100 * r:.3g}%" if math.isfinite(r) else "not at all"
            out.append(
                f"input '{name}' is not excited enough: its effect (column of B) is known only "
                f"to {known} (relative standard error; resolved means within "
                f"{100 * EXCITATION_RSE_WARN:g}%), with {100 * f:.3g}% of its variation not "
                "explained by the states; override the controller for longer (a PRBS within "
                "the actuator limit: deadbeat rig test-run --excitation prbs) or record a "
                "longer run"
            )
    return out
