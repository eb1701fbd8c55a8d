"""Open-loop N-step control sequences: deadbeat, minimum-norm, minimax, bounded, minimum-time.

This module holds the closed-form sequences (minimum-norm by the pseudo-inverse,
open-loop deadbeat) and gathers the others behind one import: the minimax LP
(:mod:`._minimax`), the bounded minimum-norm QP (:mod:`._bounded`) and the
minimum-time search (:mod:`._min_time`). What they share (the result type, the
reachability rows, the scaling) is in :mod:`._sequence_common`.
"""

from __future__ import annotations

from ._bounded import bounded_min_norm_sequence
from ._min_time import MinimumTimeSearch, min_time_sequence
from ._minimax import MinimaxProblem, minimax_sequence
from ._sequence_common import (
    REACH_RTOL,
    ControlSequence,
    _controllability_index,
    _finish,
    _lstsq_min_norm,
    _not_reachable,
    _start_and_target,
    _steps,
    reachability_matrix,
)

__all__ = [
    "ControlSequence",
    "MinimaxProblem",
    "MinimumTimeSearch",
    "reachability_matrix",
    "deadbeat_sequence",
    "min_norm_sequence",
    "minimax_sequence",
    "bounded_min_norm_sequence",
    "min_time_sequence",
]


def min_norm_sequence(model, x0, *, steps: int, target=None) -> ControlSequence:
    """The minimum-norm ``N``-step sequence to ``x(N) = target`` (eq. 9, pseudo-inverse).

    Parameters
    ----------
    model : DiscreteModel
    x0 : (n,) array_like
        Initial state (error coordinates when ``target`` is zero).
    steps : int
        Number of samples ``N``.
    target : (n,) array_like, optional
        Required ``x(N)``; default the origin.

    Returns
    -------
    ControlSequence
        ``U = pinv(C_N) (target - A^N x0)``, the smallest ``||vec(U)||_2``.

    Raises
    ------
    InfeasibleError
        The target is not reachable in ``steps`` samples (``steps`` below the
        controllability index, or an uncontrollable model); the message says which.

    Examples
    --------
    >>> from deadbeat.models import DiscreteModel
    >>> from deadbeat.synthesis import min_norm_sequence
    >>> m = DiscreteModel([[1, 1], [0, 1]], [[0.5], [1]], 1.0)
    >>> s = min_norm_sequence(m, [1, 0], steps=2)
    >>> s.U.ravel().round(6).tolist(), bool(abs(s.final_error).max() < 1e-12)
    ([-1.0, 1.0], True)
    """
    steps = _steps(steps)
    x0, target = _start_and_target(model, x0, target)
    C, AN = reachability_matrix(model.A, model.B, steps)
    U, residual = _lstsq_min_norm(C, target - AN @ x0)
    if residual > REACH_RTOL:
        raise _not_reachable(model, steps, residual)
    return _finish(model, x0, target, U, "min-norm")


def deadbeat_sequence(model, x0, *, target=None) -> ControlSequence:
    """Open-loop deadbeat: reach ``target`` in the fewest steps (the controllability index).

    For a single input the sequence is unique (``C_N`` square); with several
    inputs the minimum-norm one among those of minimal length is returned.

    Raises
    ------
    InfeasibleError
        The model is not controllable.

    Examples
    --------
    >>> from deadbeat.models import DiscreteModel
    >>> from deadbeat.synthesis import deadbeat_sequence
    >>> m = DiscreteModel([[1, 1], [0, 1]], [[0.5], [1]], 1.0)
    >>> deadbeat_sequence(m, [1, 0]).steps
    2
    """
    x0, _ = _start_and_target(model, x0, None)
    index, dim = _controllability_index(model)
    if dim < model.n:
        raise _not_reachable(model, max(index, 1), float("nan"))
    seq = min_norm_sequence(model, x0, steps=index, target=target)
    return _finish(model, x0, seq.target, seq.U, "deadbeat")
