"""What every open-loop sequence solver shares: the result, the checks, the reachability rows.

Every sequence solves the forward form of eq. (7)

    x(N) = A^N x(0) + sum_k A^(N-1-k) B u(k) = C_N vec(U) + A^N x(0),

with ``C_N = [A^(N-1) B, ..., A B, B]`` and ``vec(U) = [u(0); ...; u(N-1)]``
(``docs/paper-notes.md``: the same minimum-norm solution as the paper's inverse-power
form, without inverting ``A``).

Scaling: on the paper's experiment the inputs are ~1e3 DAC counts and the
states 1e1-1e3 encoder counts. The linear and quadratic programs are
therefore solved in ``v = u / umax`` (so every bound is ``|v| <= 1``) with each
equality row divided by its 2-norm (:func:`scaled_rows`, the one place that
does it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from .. import _linear
from .._checks import as_count, as_limits, as_vector
from .._repr import short_repr
from ..errors import InfeasibleError
from ._deadbeat import controllability_staircase

__all__ = ["ControlSequence", "reachability_matrix", "REACH_RTOL", "FEASIBILITY_RTOL"]

#: Relative residual ``||C U - r|| / (||C|| ||U|| + ||r||)`` above which the target counts as
#: not reachable (a consistent system solved by SVD leaves ~1e-15; 1e-9 leaves six digits of
#: margin for ill-conditioned reachability matrices).
REACH_RTOL = 1e-9

#: A minimax value (largest ``|u_i| / umax_i``) up to ``1 + FEASIBILITY_RTOL`` counts as within
#: bounds (the polished LP vertex is exact to rounding; this only absorbs rounding).
FEASIBILITY_RTOL = 1e-9


@dataclass(frozen=True, eq=False)
class ControlSequence:
    """An open-loop control sequence and what it does on the model.

    Attributes
    ----------
    U : (steps, m) ndarray
        ``U[k]`` is applied over sample ``k``.
    steps : int
        Number of samples ``N``.
    max_abs_u : (m,) ndarray
        Largest ``|u_i(k)|`` per input.
    final_error : (n,) ndarray
        ``x(N) - target`` from simulating the model with ``U`` (not from the
        solver's residual).
    status : str
        ``"ok"``; ``"exceeds-umax"`` when a minimax sequence is the best there
        is at this ``N`` but still exceeds the bounds.
    method : str
        ``"deadbeat"``, ``"min-norm"``, ``"minimax"``, ``"bounded-min-norm"``
        or ``"min-time"``.
    dt : float
        Sample time of the model; ``steps * dt`` is the manoeuvre's duration.
    x0, target : (n,) ndarray
        Where the sequence starts and where it is to end.
    states : (steps + 1, n) ndarray
        The simulated states ``x(0) .. x(N)``.
    umax : (m,) ndarray or None
        The bounds the sequence was designed for.
    """

    U: np.ndarray
    steps: int
    max_abs_u: np.ndarray
    final_error: np.ndarray
    status: str
    method: str
    dt: float
    x0: np.ndarray = field(repr=False)
    target: np.ndarray = field(repr=False)
    states: np.ndarray = field(repr=False)
    umax: np.ndarray | None = None

    def __repr__(self) -> str:
        return short_repr(self)

    @property
    def peak(self) -> float:
        """Largest ``|u|`` over all inputs and steps."""
        return float(np.max(self.max_abs_u)) if self.U.size else 0.0

    def plot(self, *, title: str | None = None):
        """The commands (with their bounds) and the states' error against time.

        Examples
        --------
        >>> from deadbeat.models import load_model
        >>> from deadbeat.synthesis import min_time_sequence
        >>> seq = min_time_sequence(load_model("experiment"), [-30, -10, 0, 0], umax=1300)
        >>> [ax.get_ylabel() for ax in seq.plot().axes]
        ['command (model input unit)', 'error x - target (model unit)']
        """
        from .._plotting import new_figure, style_axes

        fig, (ax1, ax2) = new_figure((7.0, 5.0), rows=2, sharex=True)
        t = np.arange(self.steps + 1) * self.dt
        for j in range(self.U.shape[1]):
            ax1.step(t[:-1], self.U[:, j], where="post", label=f"u{j + 1}")
            if self.umax is not None:
                ax1.axhline(self.umax[j], color="k", ls="--", lw=0.7,
                            label="bound" if j == 0 else None)
                ax1.axhline(-self.umax[j], color="k", ls="--", lw=0.7)
        err = self.states - self.target
        for i in range(err.shape[1]):
            ax2.plot(t, err[:, i], "o-", ms=3, label=f"x{i + 1}")
        style_axes(ax1, xlabel="", ylabel="command (model input unit)", legend=True)
        style_axes(ax2, xlabel="time (model time unit)", ylabel="error x - target (model unit)",
                   legend=True)
        fig.suptitle(title or f"{self.method} sequence: {self.steps} steps, peak "
                     f"{self.peak:.6g}", fontsize=10)
        return fig

    @property
    def peak_ratio(self) -> float | None:
        """Largest ``|u_i(k)| / umax_i`` (``None`` without bounds)."""
        if self.umax is None:
            return None
        return float(np.max(self.max_abs_u / self.umax)) if self.U.size else 0.0

    @property
    def duration(self) -> float:
        """``steps * dt``."""
        return self.steps * self.dt

    @property
    def final_error_norm(self) -> float:
        """``||x(N) - target||_2``."""
        return float(np.linalg.norm(self.final_error))


# ----------------------------------------------------------------------------- checks
def _steps(value, name: str = "steps") -> int:
    return as_count(value, name)


def _umax(value, m: int) -> np.ndarray:
    return as_limits(value, m, "umax")


def _start_and_target(model, x0, target) -> tuple[np.ndarray, np.ndarray]:
    """``x0`` and ``target`` (default the origin) as the model's state vectors."""
    x0 = as_vector(x0, model.n, "x0")
    target = np.zeros(model.n) if target is None else as_vector(target, model.n, "target")
    return x0, target


# ----------------------------------------------------------------------------- rows
def reachability_matrix(A, B, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """``C_N = [A^(N-1) B, ..., A B, B]`` and ``A^N`` (``x(N) = A^N x0 + C_N vec(U)``).

    :func:`deadbeat._linear.reachability_matrix` after checking ``steps``.

    Raises
    ------
    ArgumentError
        ``steps`` not a whole number of at least 1.

    Examples
    --------
    >>> from deadbeat.synthesis import reachability_matrix
    >>> C, AN = reachability_matrix([[1, 1], [0, 1]], [[0.5], [1]], 2)
    >>> C.tolist()
    [[1.5, 0.5], [1.0, 1.0]]
    """
    return _linear.reachability_matrix(A, B, _steps(steps))


def scaled_rows(C: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``C`` in units of ``weights`` (per column) with each row divided by its 2-norm.

    Returns ``(Cs, D)``: ``Cs = diag(D) C diag(weights)``, ``D = 1 / row norms`` (1 for
    a zero row), so ``C u = r`` is ``Cs v = D r`` with ``v = u / weights``.
    """
    Cs = C * weights
    row = np.linalg.norm(Cs, axis=1)
    row[row == 0] = 1.0
    D = 1.0 / row
    return Cs * D[:, None], D


def _controllability_index(model) -> tuple[int, int]:
    st = controllability_staircase(model.A, model.B)
    return len(st.blocks), st.controllable_dimension


def _finish(model, x0, target, U, method, status="ok", umax=None) -> ControlSequence:
    """The :class:`ControlSequence` of ``U`` simulated on the model from ``x0``."""
    U = np.asarray(U, dtype=float).reshape(-1, model.m)
    X = model.simulate(x0, U) if U.shape[0] else x0.reshape(1, -1)
    final = X[-1] - target
    peaks = np.max(np.abs(U), axis=0) if U.shape[0] else np.zeros(model.m)
    for arr in (U, peaks, final, X):
        arr.setflags(write=False)
    return ControlSequence(
        U=U, steps=U.shape[0], max_abs_u=peaks, final_error=final, status=status,
        method=method, dt=model.dt, x0=x0.copy(), target=target.copy(), states=X, umax=umax,
    )


def _not_reachable(model, steps: int, residual: float) -> InfeasibleError:
    index, dim = _controllability_index(model)
    if dim < model.n:
        why = (f"the model is not controllable (controllable subspace of dimension {dim} "
               f"of {model.n})")
    elif steps < index:
        why = (f"{steps} step(s) is below the controllability index {index}: "
               f"use steps >= {index}")
    else:
        why = "the target is outside the reachable set"
    return InfeasibleError(
        f"the target is not reachable from x0 in {steps} step(s) (relative residual "
        f"{residual:.2g}): {why}"
    )


def _lstsq_min_norm(C: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, float]:
    """Minimum-norm solution of ``C U = r`` by SVD (the pseudo-inverse solution)."""
    U = scipy.linalg.lstsq(C, r, lapack_driver="gelsd")[0]
    scale = np.linalg.norm(C, 2) * np.linalg.norm(U) + np.linalg.norm(r)
    residual = float(np.linalg.norm(C @ U - r) / scale) if scale > 0 else 0.0
    return U, residual
