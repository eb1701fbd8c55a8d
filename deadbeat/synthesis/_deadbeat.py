"""Deadbeat state feedback: ``u = G x`` with ``A + B G`` nilpotent of the controllability index.

Two constructions:

``method="paper"``
    The paper's eq. (5)-(6), read as in ``docs/paper-notes.md``: the inverse-power
    matrix ``F = [A^-1 B, A^-2 B, ...]`` scanned from the left with dependent
    columns deleted, and ``g^T F_sel = [-I_m 0 ... 0]``. Needs ``A``
    invertible, and forms powers of ``A^-1`` explicitly, so it loses accuracy
    when ``A`` is ill-conditioned.

``method="default"``
    Balancing (an exact power-of-two diagonal scaling of states and inputs,
    LAPACK's ``gebal``), then the controllability staircase (orthogonal
    similarity to block Hessenberg form, as in SLICOT's AB01ND) followed by a
    block back-substitution that only solves with the full-row-rank
    subdiagonal blocks of the staircase.
    No power of ``A`` and no inverse of ``A`` is formed, so singular ``A``
    (delay states) is fine, and every rank decision is made on an orthogonally
    reduced block, where it is well-conditioned.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from .._checks import as_matrix, one_of
from .._linear import controllability_indices, nilpotency_residual, rank_tol
from .._repr import short_repr
from ..errors import ArgumentError, ModelError, NotControllableError, SolverError

__all__ = ["DeadbeatGain", "deadbeat_gain", "controllability_staircase", "Staircase"]

_METHODS = ("default", "paper")


@dataclass(frozen=True, eq=False)
class DeadbeatGain:
    """A deadbeat feedback gain and what a user checks next.

    Attributes
    ----------
    G : (m, n) ndarray
        The gain, paper convention ``u = G e`` (python-control: ``K = -G``).
    index : int
        Nilpotency index of ``A + B G``: the controllability index, the number
        of steps the closed loop needs to bring any error to zero.
    controllability_indices : tuple of int
        Per input (column of ``B``, in order), the number of independent
        columns ``b_j, A b_j, ...`` it contributes (Luenberger's indices;
        0 for an input that is a combination of earlier ones).
    closed_loop_eigenvalues : (n,) complex ndarray
        Eigenvalues of ``A + B G`` as computed (ideally all zero; a nilpotent
        matrix's eigenvalues are very sensitive, so expect ``~eps^(1/index)``).
    nilpotency_residual : float
        ``||(A + B G)^index||_2 / max(1, ||A||_2^index)``.
    method : str
        ``"default"`` or ``"paper"``.
    """

    G: np.ndarray
    index: int
    controllability_indices: tuple[int, ...]
    closed_loop_eigenvalues: np.ndarray
    nilpotency_residual: float
    method: str

    def __repr__(self) -> str:
        return short_repr(self)

    @property
    def K(self) -> np.ndarray:
        """The gain in python-control's convention ``u = -K x`` (``K = -G``)."""
        return -self.G

    def controller(self, umax=None):
        """The saturated feedback ``u = sat(G e)`` as a :class:`LinearFeedback`.

        Examples
        --------
        >>> from deadbeat.synthesis import deadbeat_gain
        >>> c = deadbeat_gain([[1, 1], [0, 1]], [[0.5], [1]]).controller(umax=1.0)
        >>> c.make_step([4.0, 0.0]).tolist()   # G e = -4, limited to -1
        [-1.0]
        """
        from ._controller import LinearFeedback

        return LinearFeedback(self.G, umax=umax)


@dataclass(frozen=True, eq=False)
class Staircase:
    """The controllability staircase form ``H = Q^T A Q``, ``Q^T B = [B1; 0]``.

    Attributes
    ----------
    Q : (n, n) ndarray
        Orthogonal transformation.
    H : (n, n) ndarray
        ``Q^T A Q``, block upper Hessenberg on the controllable part.
    B : (n, m) ndarray
        ``Q^T B``; only its first ``blocks[0]`` rows are nonzero.
    blocks : tuple of int
        Sizes ``n_1 >= n_2 >= ... >= n_k`` of the staircase blocks; ``k`` is
        the controllability index and ``sum(blocks)`` the dimension of the
        controllable subspace.
    """

    Q: np.ndarray
    H: np.ndarray
    B: np.ndarray
    blocks: tuple[int, ...]

    def __repr__(self) -> str:
        return short_repr(self)

    @property
    def controllable_dimension(self) -> int:
        """Dimension of the controllable subspace."""
        return int(sum(self.blocks))


def _check_pair(A, B) -> tuple[np.ndarray, np.ndarray]:
    if B is None:  # a model: anything with A and B (DiscreteModel, python-control StateSpace)
        if not (hasattr(A, "A") and hasattr(A, "B")):
            raise ArgumentError(f"give the pair A, B or a model with A and B (a DiscreteModel), "
                                f"got only {type(A).__name__}")
        A, B = A.A, A.B
    elif hasattr(A, "A") and hasattr(A, "B") and not isinstance(A, np.ndarray):
        raise ArgumentError("give a model alone, or the matrices A and B, not a model and B")
    A = as_matrix(A, "A", square=True)
    B = np.asarray(B, dtype=float) if np.ndim(B) != 1 else np.reshape(B, (-1, 1))
    B = as_matrix(B, "B", shape=(A.shape[0], None))
    if B.shape[1] == 0:
        raise ArgumentError("B must have at least one input column")
    return A.copy(), B.copy()


def controllability_staircase(A, B=None, *, tol: float | None = None) -> Staircase:
    """Reduce ``(A, B)`` to controllability staircase form by orthogonal similarity.

    Parameters
    ----------
    A : (n, n) array_like, or DiscreteModel
        The state matrix, or a model (then ``B`` is left out).
    B : (n, m) array_like, optional
    tol : float, optional
        Singular values at or below ``tol`` count as zero in the rank
        decisions (default SLICOT's ``n^2 eps max(||A||_F, ||B||_F)``).

    Returns
    -------
    Staircase

    Examples
    --------
    >>> from deadbeat.synthesis import controllability_staircase
    >>> s = controllability_staircase([[0, 1], [0, 0]], [[0], [1]])
    >>> s.blocks
    (1, 1)
    """
    A, B = _check_pair(A, B)
    n = A.shape[0]
    tol = rank_tol(A, B) if tol is None else float(tol)
    Q = np.eye(n)
    H = A.copy()
    Bt = B.copy()
    blocks: list[int] = []
    start = 0  # first row of the part not yet reduced
    prev = Bt  # the block whose rows below `start` are reduced next
    prev_cols = slice(0, B.shape[1])
    while start < n:
        sub = prev[start:, :] if prev is Bt else H[start:, prev_cols]
        U, s, _ = np.linalg.svd(sub, full_matrices=True)
        rank = int(np.sum(s > tol))
        if rank == 0:
            break
        # rotate rows and columns start: by U
        H[start:, :] = U.T @ H[start:, :]
        H[:, start:] = H[:, start:] @ U
        Bt[start:, :] = U.T @ Bt[start:, :]
        Q[:, start:] = Q[:, start:] @ U
        # zero the rows that are numerically zero in the reduced block
        if prev is Bt:
            Bt[start + rank:, :] = 0.0
        else:
            H[start + rank:, prev_cols] = 0.0
        blocks.append(rank)
        prev = H
        prev_cols = slice(start, start + rank)
        start += rank
    return Staircase(Q, H, Bt, tuple(blocks))


def _balance(A: np.ndarray, B: np.ndarray):
    """Diagonal scaling of ``[[A, B], [0, 0]]`` by powers of two (LAPACK's balancing).

    Returns ``A' = D^-1 A D``, ``B' = D^-1 B E`` and the diagonals ``d``, ``e``.
    """
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    _, (scale, _) = scipy.linalg.matrix_balance(M, permute=False, separate=True)
    d, e = scale[:n], scale[n:]
    return A * d[None, :] / d[:, None], B * e[None, :] / d[:, None], d, e


def _pbh_uncontrollable(A: np.ndarray, B: np.ndarray, tol: float) -> list[complex]:
    """Eigenvalues ``lam`` of ``A`` with ``rank [A - lam I, B] < n`` (the PBH test)."""
    n = A.shape[0]
    found: list[complex] = []
    for lam in np.linalg.eigvals(A):
        if any(abs(lam - f) <= 1e3 * tol for f in found):
            continue
        M = np.hstack([A - lam * np.eye(n), B])
        smin = np.linalg.svd(M, compute_uv=False)[-1]
        if smin <= 1e3 * tol:  # eigenvalues carry O(sqrt(eps)) error for defective A
            found.append(complex(lam))
    return found


def _format_eig(lam: complex) -> str:
    if abs(lam.imag) <= 1e-12 * max(1.0, abs(lam)):
        return f"{lam.real:.6g}"
    sign = "+" if lam.imag >= 0 else "-"
    return f"{lam.real:.6g}{sign}{abs(lam.imag):.6g}j"


def _raise_not_controllable(A: np.ndarray, B: np.ndarray, st: Staircase, tol: float) -> None:
    n = A.shape[0]
    r = st.controllable_dimension
    eigs = _pbh_uncontrollable(A, B, tol)
    if not eigs:  # borderline: the staircase's uncontrollable block names them
        eigs = [complex(v) for v in np.linalg.eigvals(st.H[r:, r:])]
    names = ", ".join(_format_eig(e) for e in eigs)
    raise NotControllableError(
        f"(A, B) is not controllable: the controllable subspace has dimension {r} of {n}; "
        f"uncontrollable eigenvalue(s) by the PBH test: {names}"
    )


def _paper_gain(A: np.ndarray, B: np.ndarray, tol: float) -> tuple[np.ndarray, tuple[int, ...]]:
    n, m = B.shape
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", scipy.linalg.LinAlgWarning)  # singular A: raised below
        lu = scipy.linalg.lu_factor(A, check_finite=False)
    diag = np.abs(np.diag(lu[0]))
    if np.min(diag) <= np.finfo(float).eps * n * max(np.max(diag), np.finfo(float).tiny):
        raise ModelError(
            "the paper's method needs A invertible (it uses A^-1, A^-2, ...); A is singular: "
            "use method='default'"
        )
    # scan [A^-1 B, A^-2 B, ...] from the left, keeping independent columns
    power = scipy.linalg.lu_solve(lu, B, check_finite=False)  # A^-1 B
    kept_cols: list[np.ndarray] = []
    kept_tags: list[tuple[int, int]] = []  # (input j, power k)
    ortho = np.zeros((n, 0))
    indices = [0] * m
    active = list(range(m))
    k = 1
    while active and len(kept_cols) < n:
        still = []
        for j in active:
            v = power[:, j]
            w = v - ortho @ (ortho.T @ v)
            w = w - ortho @ (ortho.T @ w)
            if np.linalg.norm(w) > n * np.finfo(float).eps * np.linalg.norm(v):  # matrix_rank
                ortho = np.column_stack([ortho, w / np.linalg.norm(w)])
                kept_cols.append(v)
                kept_tags.append((j, k))
                indices[j] = k
                still.append(j)
                if len(kept_cols) == n:
                    break
        active = still
        power = scipy.linalg.lu_solve(lu, power, check_finite=False)
        k += 1
    if len(kept_cols) < n:
        return None, tuple(indices)  # rank lost: the caller reports it
    F = np.column_stack(kept_cols)
    rhs = np.zeros((m, n))
    for col, (j, kk) in enumerate(kept_tags):
        if kk == 1:
            rhs[j, col] = -1.0
    # g^T F_sel = rhs  <=>  F_sel^T g = rhs^T
    G = np.linalg.solve(F.T, rhs.T).T
    return G, tuple(indices)


def _staircase_gain(st: Staircase) -> np.ndarray:
    """Deadbeat gain from the staircase form by block back-substitution.

    Row blocks ``T_i = [0 .. I T_i,i+1 .. T_i,k]`` with ``T_k = [0 .. 0 I]`` and
    ``H_(i+1,i) T_i = T_(i+1) H`` (solvable: the subdiagonal blocks have full
    row rank; the minimum-norm solution is taken). Then ``T (H + B1 F) =
    S T`` with ``S`` the block shift of the subdiagonal blocks, once
    ``T_1 (H + B F) = 0``, i.e. ``F = -B1^+ T_1 H``. ``S^k = 0`` and
    ``S^(k-1) != 0``: nilpotent of index exactly ``k``.
    """
    H, Bt, blocks = st.H, st.B, st.blocks
    n = H.shape[0]
    k = len(blocks)
    offs = np.concatenate([[0], np.cumsum(blocks)]).astype(int)
    T = np.zeros((blocks[-1], n))
    T[:, offs[k - 1]:offs[k]] = np.eye(blocks[-1])
    for i in range(k - 2, -1, -1):  # block i (0-based) from block i+1
        M = T @ H  # n_{i+1} x n; columns before block i are zero
        sub = H[offs[i + 1]:offs[i + 2], offs[i]:offs[i + 1]]  # H_(i+1, i), full row rank
        rest = M[:, offs[i + 1]:]
        X = np.linalg.lstsq(sub, rest, rcond=None)[0]  # minimum-norm right solution
        T = np.zeros((blocks[i], n))
        T[:, offs[i]:offs[i + 1]] = np.eye(blocks[i])
        T[:, offs[i + 1]:] = X
    B1 = Bt[:blocks[0], :]
    F = -np.linalg.pinv(B1) @ (T @ H)
    return F


def deadbeat_gain(A, B=None, *, method: str = "default",
                  tol: float | None = None) -> DeadbeatGain:
    """Deadbeat state feedback ``u = G x``: ``A + B G`` nilpotent of the controllability index.

    Parameters
    ----------
    A : (n, n) array_like, or DiscreteModel
        The state matrix, or a model (then ``B`` is left out): ``deadbeat_gain(model)``.
    B : (n, m) array_like, optional
        A vector is read as a single input column.
    method : {"default", "paper"}
        ``"paper"``: the paper's eq. (5)-(6) as read in ``docs/paper-notes.md`` (inverse
        powers of ``A``, columns scanned from the left, ``g^T F_sel = [-I 0]``);
        needs ``A`` invertible. ``"default"``: balancing, the controllability
        staircase by orthogonal transformations and a block back-substitution on
        its full-row-rank subdiagonal blocks. The default never inverts ``A`` or
        forms its powers, so it works with singular ``A`` (delay states) and
        keeps the nilpotency residual near machine precision where the inverse
        powers of an ill-conditioned ``A`` lose digits. For a single input both
        equal Ackermann's formula with all poles at zero (the gain is unique);
        for several inputs the gains differ (deadbeat gains are not unique) but
        both reach the controllability index.
    tol : float, optional
        Rank tolerance (default ``n^2 eps max(||A||_F, ||B||_F)``).

    Returns
    -------
    DeadbeatGain

    Raises
    ------
    NotControllableError
        ``(A, B)`` is not controllable; the message names the uncontrollable
        eigenvalues (PBH test) and the controllable subspace's dimension.
    ModelError
        Bad shapes or values; ``method="paper"`` with singular ``A``; an
        unknown method.
    SolverError
        ``method="paper"`` only: the inverse powers of an ill-conditioned
        ``A`` lost the rank of a controllable pair.

    Examples
    --------
    >>> from deadbeat.synthesis import deadbeat_gain
    >>> dg = deadbeat_gain([[1, 1], [0, 1]], [[0.5], [1]])
    >>> dg.G.round(6).tolist(), dg.index
    ([[-1.0, -1.5]], 2)
        >>> from deadbeat.models import load_model
    >>> deadbeat_gain(load_model("experiment")).G.round(1).tolist()   # a model: its A and B
    [[-104.7, 8942.0, -184.5, 12760.4]]
"""
    one_of(method, _METHODS, "method")
    A, B = _check_pair(A, B)
    n = A.shape[0]
    # Balance first: x = diag(d) x', u = diag(e) u' with powers of two (exact), so that
    # badly scaled states (counts next to radians) do not mix in the orthogonal steps.
    Ab, Bb, d, e = _balance(A, B)
    tol_b = rank_tol(Ab, Bb) if tol is None else float(tol)
    tol = rank_tol(A, B) if tol is None else float(tol)
    st = controllability_staircase(Ab, Bb, tol=tol_b)
    if st.controllable_dimension < n:
        _raise_not_controllable(A, B, st, tol)
    if method == "paper":
        G, indices = _paper_gain(A, B, tol)
        if G is None:  # the inverse powers lost the rank the staircase finds
            raise SolverError(
                f"the paper's method lost rank in the inverse powers A^-k B (cond(A) = "
                f"{np.linalg.cond(A):.3g}): only {sum(indices)} of {n} columns stay "
                "independent; use method='default'"
            )
    else:
        Gb = _staircase_gain(st) @ st.Q.T  # u' = Gb x'
        G = Gb * e[:, None] / d[None, :]  # u = diag(e) Gb diag(1/d) x
        indices = controllability_indices(Ab, Bb, tol=tol_b)
    index = len(st.blocks)
    Ac = A + B @ G
    normA = np.linalg.norm(A, 2)
    residual = nilpotency_residual(Ac, index, scale=normA)
    G.setflags(write=False)
    eig = np.linalg.eigvals(Ac)
    eig.setflags(write=False)
    return DeadbeatGain(G, index, indices, eig, residual, method)
