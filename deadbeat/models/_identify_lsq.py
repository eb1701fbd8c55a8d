"""The least-squares core of identification: stacking, the fit, its covariance.

The fit works on the column-scaled stacked data ``[x(k)  u(k)  1  x(k+1)]``
(never a pseudoinverse of the badly scaled regressor: encoder counts, count
differences and DAC units differ by orders of magnitude): when the scaled
regressor is well conditioned, its R factor from the Cholesky factor of the
Gram matrix and the corrected seminormal equations (one pass over the data, as
accurate as QR there); otherwise one Householder QR, in place. With
differenced states only the position rows are fitted; the difference rows of
``[A B]`` are exact by construction (``row(p_diff) = row(p) - e_p``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ..errors import IdentificationError
from ._identify_data import _Data

__all__: list[str] = []

#: A column whose range over the data is below this fraction of its magnitude
#: is constant (to rounding): it carries no information about the dynamics.
CONSTANT_RTOL = 1e-12

#: Up to this condition number of the column-scaled regressor the fit takes the fast
#: path (Gram matrix, Cholesky, one correction step: error ~ condition^2 eps before the
#: correction, 1e-8 here, and QR-like after it); above it, Householder QR.
GRAM_COND_LIMIT = 1e4

@dataclass(frozen=True)
class _Regression:
    Z: np.ndarray  # (N, p) regressor [x(k) u(k)]
    Y: np.ndarray  # (N, q) fitted rows: x(k+1), positions only when states are differenced
    eq_rows: np.ndarray  # (N,) data-row number of x(k) of each equation
    scale: np.ndarray  # (p,) column scale of Z (RMS)
    yscale: np.ndarray  # (q,)
    ZtZ: np.ndarray | None = None  # Z^T Z and the column sums of Z (all equations), if known
    zsum: np.ndarray | None = None


def _stack(d: _Data, offset: bool = False) -> _Regression:
    """The regressor ``Z = [x(k) u(k)]`` (and a column of ones with ``offset``: a constant
    term in every equation) and the fitted rows ``Y`` of every transition of every run."""
    n = len(d.states)
    q = d.npos if d.npos else n
    Zs, Ys, rows = [], [], []
    for run in d.runs:
        if run.X.shape[0] < 2:
            continue
        parts = [run.X[:-1], run.U[:-1]]
        if offset:
            parts.append(np.ones((run.X.shape[0] - 1, 1)))
        Zs.append(np.hstack(parts))
        Ys.append(run.X[1:, :q])
        rows.append(run.rows[:-1])
    p = n + len(d.inputs) + (1 if offset else 0)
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
    names = d.states + d.inputs + (("offset",) if offset else ())
    ZtZ = Z.T @ Z  # reused by the fit
    zsum = np.ones(N) @ Z
    with np.errstate(over="ignore", invalid="ignore"):
        mean = zsum / N
        spread = np.diag(ZtZ) / N - mean * mean  # variance, up to rounding ~eps mean^2
        # only columns whose variance is not clearly positive need the exact test
        unsure = np.flatnonzero(~(spread > 1e-6 * mean * mean))
    const = [j for j in unsure if j < n + len(d.inputs)
             and np.ptp(Z[:, j]) <= CONSTANT_RTOL * np.max(np.abs(Z[:, j]))]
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
    cross: np.ndarray | None = None  # (q, q) residual cross products, data units

    def sigma(self, dof: int) -> np.ndarray:
        """Residual covariance of the fitted rows, ``dof`` degrees of freedom."""
        S = np.diag(self.rss) if self.cross is None else self.cross
        return S / max(dof, 1)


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
            ys = np.outer(reg.yscale, reg.yscale)
            cross0 = (resid.T @ resid) / ys
            # (r0 - Zs delta)^T (r0 - Zs delta) = r0^T r0 - delta^T Zs^T Zs delta, as
            # Zs^T r0 = Zs^T Zs delta
            cross = (cross0 - delta.T @ (R.T @ (R @ delta))) * ys
            fit = _Fit(np.ascontiguousarray(eta * reg.yscale / reg.scale[:, None]), R, R @ eta,
                       np.diag(cross).copy(), N, cross)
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
        tail = Rfull[p:, p + 1 :]
        cross = (tail.T @ tail) * np.outer(reg.yscale, reg.yscale)
        rss = np.diag(cross).copy()
        with np.errstate(all="ignore"):
            eta = scipy.linalg.solve_triangular(R, qty) if np.all(np.diag(R) != 0) else (
                np.linalg.lstsq(R, qty, rcond=None)[0])
        fit = _Fit(np.ascontiguousarray(eta * reg.yscale / reg.scale[:, None]), R, qty, rss, N,
                   cross)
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


def _assemble(theta: np.ndarray, npos: int, n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """[A B] from the fitted rows; difference rows exactly row(p) - e_p (a fitted offset,
    the last row of ``theta`` when there is one, is not part of them)."""
    AB = np.empty((n, n + m))
    AB[: theta.shape[1]] = theta[: n + m].T
    if npos:
        AB[npos:] = theta[: n + m].T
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


def _theta_covariance(fit: _Fit, reg: _Regression, dof: int) -> np.ndarray:
    """Covariance of the fitted coefficients ``vec(theta)`` (column-major: fitted row by
    fitted row), ``Sigma (x) (Z^T Z)^-1`` with ``Sigma`` the residual covariance of the
    fitted rows (estimated with ``dof`` degrees of freedom)."""
    p = reg.Z.shape[1]
    Rinv = scipy.linalg.solve_triangular(fit.R, np.eye(p))  # R of Z / scale
    ZtZ_inv = (Rinv @ Rinv.T) / np.outer(reg.scale, reg.scale)
    return np.kron(fit.sigma(dof), ZtZ_inv)
