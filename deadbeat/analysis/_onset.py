"""The onset of sustained oscillation: the saturation level below which the loop no longer settles.

For the paper's loop ``u = sat(G e)`` from a given ``x0``, the level ``S`` is
searched to a stated relative precision. Each round simulates a whole grid of
levels at once (:func:`deadbeat.analysis.saturated_deadbeat`'s vectorized
core), so a round shrinks the bracket by ``levels_per_round + 1`` instead of
bisection's 2; :func:`bisect_onset` is plain bisection on any predicate (any
controller), the baseline ``benchmarks/saturation.py`` compares against.

The search assumes that settling is monotone in ``S`` (true on the paper's
study); a round whose grid shows a settling level below a failing one reports
``monotone=False`` and the search keeps the highest transition.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .._checks import as_count, as_limits, as_number, as_vector
from ..errors import ArgumentError, ModelError
from ..models import DiscreteModel
from ._saturation import (
    DEFAULT_STEPS,
    _gain,
    _plant,
    _steps,
    _tol,
    settled_per_run,
    simulate_batch,
)

__all__ = ["OnsetResult", "find_onset", "bisect_onset", "DEFAULT_ONSET_RTOL"]

#: Default relative width of the final bracket (0.18 counts at the paper's 183,930).
DEFAULT_ONSET_RTOL = 1e-6
#: Default lowest level searched, as a fraction of the unsaturated peak command.
DEFAULT_LOWER_FRACTION = 1e-6


@dataclass(frozen=True)
class OnsetResult:
    """Where the saturated loop stops settling.

    Attributes
    ----------
    onset : float or None
        Midpoint of the final bracket (None when there is no transition in the
        searched range: see ``note``).
    lower : float or None
        Highest level found not to settle.
    upper : float or None
        Lowest level above ``lower`` found to settle.
    rtol : float
        Requested relative precision: ``(upper - lower) / upper <= rtol``.
    evaluations : int
        Closed-loop runs simulated.
    rounds : int
        Search rounds (each one batch of runs).
    monotone : bool
        False if some round saw a level settle below one that failed.
    note : str
        Empty, or why there is no onset.
    """

    onset: float | None
    lower: float | None
    upper: float | None
    rtol: float
    evaluations: int
    rounds: int
    monotone: bool = True
    note: str = ""


def _check_rtol(rtol) -> float:
    return as_number(rtol, "rtol", low=0.0, high=1.0, low_open=True, high_open=True)


def find_onset(
    model: DiscreteModel,
    G,
    x0,
    *,
    lower: float | None = None,
    upper: float | None = None,
    rtol: float = DEFAULT_ONSET_RTOL,
    steps: int = DEFAULT_STEPS,
    tol: float | None = None,
    plant: DiscreteModel | None = None,
    weights=None,
    levels_per_round: int = 31,
    progress: Callable[[int, int], None] | None = None,
) -> OnsetResult:
    """The saturation level below which ``u = sat(G e)`` from ``x0`` no longer settles.

    Parameters
    ----------
    model : DiscreteModel
    G : (m, n) array_like
        Feedback gain (``deadbeat_gain(A, B).G``).
    x0 : (n,) array_like
        Initial error.
    lower, upper : float, optional
        Initial bracket. Default ``upper``: the unsaturated run's peak command
        (no level above it saturates); ``lower``: ``1e-6`` of that.
    rtol : float
        Relative precision of the final bracket (default ``1e-6``).
    steps, tol :
        Run length and settling tolerance of each run (as in
        :func:`saturated_deadbeat`).
    plant : DiscreteModel, optional
        The system driven (model error).
    weights : (m,) array_like, optional
        Per-input levels are ``S * weights`` (default: the same ``S`` on every input).
    levels_per_round : int
        Levels simulated at once per round.
    progress : callable, optional
        Called as ``progress(round, rounds)`` after each round, ``rounds`` the
        number the bracket needs to reach ``rtol`` (the command line's progress bar).

    Returns
    -------
    OnsetResult

    Raises
    ------
    ModelError
        Bad shapes, a bracket that is not ``0 < lower < upper``, ``rtol`` not in (0, 1).

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import deadbeat_gain
    >>> from deadbeat.analysis import find_onset
    >>> m = load_model("experiment"); G = deadbeat_gain(m.A, m.B).G
    >>> r = find_onset(m, G, [-30, -10, 0, 0])
    >>> 183_550 < r.lower < r.upper < 184_000
    True
    """
    G = _gain(model, G)
    x = as_vector(x0, model.n, "x0")
    K = _steps(steps)
    t = _tol(tol, x)
    p = _plant(model, plant)
    rtol = _check_rtol(rtol)
    levels_per_round = as_count(levels_per_round, "levels_per_round")
    w = np.ones(model.m) if weights is None else as_limits(weights, model.m, "weights")

    def settle(levels: np.ndarray) -> np.ndarray:
        X0 = np.broadcast_to(x, (levels.size, model.n))
        states, _ = simulate_batch(p.A, p.B, G, X0, levels[:, None] * w, K)
        return settled_per_run(states, t) >= 0

    evaluations = 0
    if upper is None:
        states, req = simulate_batch(p.A, p.B, G, x[None], np.full((1, model.m), np.inf), K)
        evaluations += 1
        peak = float(np.max(np.abs(req) / w))
        if settled_per_run(states, t)[0] < 0:
            return OnsetResult(None, None, None, rtol, evaluations, 0,
                               note="the loop does not settle even without saturation")
        if peak == 0:
            return OnsetResult(None, None, None, rtol, evaluations, 0,
                               note="the loop never commands anything from this x0")
        upper = peak * (1 + 1e-12)
        upper_ok = True
    else:
        upper_ok = None
    if lower is None:
        lower = upper * DEFAULT_LOWER_FRACTION
    lower, upper = float(lower), float(upper)
    if not (0 < lower < upper) or not math.isfinite(upper):
        raise ArgumentError(f"the bracket must satisfy 0 < lower < upper, got [{lower}, {upper}]")
    rounds = 0
    monotone = True
    while rounds == 0 or (upper - lower) > rtol * upper:
        grid = np.geomspace(lower, upper, levels_per_round + 2)
        # The first round also checks the bracket's ends (in the same batch).
        levels = grid if rounds == 0 else grid[1:-1]
        if rounds == 0 and upper_ok:
            levels = grid[:-1]
        good = settle(levels)
        evaluations += levels.size
        if progress is not None:
            # each round shrinks the bracket (in log) by levels_per_round + 1
            need = math.log(max(upper / lower, 1 + rtol)) / math.log1p(rtol)
            left = math.ceil(math.log(max(need, 1.0)) / math.log(levels_per_round + 1))
            progress(rounds + 1, rounds + 1 + max(left - 1, 0))
        if rounds == 0:
            if good[0]:
                return OnsetResult(None, None, lower, rtol, evaluations, 0,
                                   note=f"the loop settles at every level down to {lower:g}")
            if upper_ok is None:
                if not good[-1]:
                    return OnsetResult(
                        None, None, upper, rtol, evaluations, 0,
                        note=f"the loop does not settle even at the upper level {upper:g}",
                    )
                levels, good = levels[:-1], good[:-1]
            levels, good = levels[1:], good[1:]
        rounds += 1
        fails = np.nonzero(~good)[0]
        if fails.size and good[: fails[-1]].any():
            monotone = False
        if fails.size:
            j = fails[-1]
            lower = float(levels[j])
            upper = float(levels[j + 1]) if j + 1 < levels.size else upper
        else:
            upper = float(levels[0])
    return OnsetResult(0.5 * (lower + upper), lower, upper, rtol, evaluations, rounds, monotone)


def bisect_onset(
    settles: Callable[[float], bool],
    lower: float,
    upper: float,
    *,
    rtol: float = DEFAULT_ONSET_RTOL,
    progress: Callable[[int, int], None] | None = None,
) -> OnsetResult:
    """Plain bisection for the onset with any predicate ``settles(level) -> bool``.

    ``settles(lower)`` must be False and ``settles(upper)`` True; each step
    halves the bracket at its geometric midpoint. Use it for controllers the
    vectorized path does not cover (``SaturatingController`` rebuilt per level).
    ``progress(done, total)``, if given, is called after each evaluation of
    ``settles`` (``total``: the evaluations the bracket needs to reach ``rtol``).

    Raises
    ------
    ModelError
        A bracket that is not ``0 < lower < upper``, or ends that do not
        bracket a transition.

    Examples
    --------
    >>> from deadbeat.analysis import bisect_onset
    >>> r = bisect_onset(lambda s: s >= 2.5, 1.0, 4.0, rtol=1e-9)
    >>> round(r.onset, 6)
    2.5
    """
    rtol = _check_rtol(rtol)
    lower, upper = float(lower), float(upper)
    if not (0 < lower < upper) or not math.isfinite(upper):
        raise ArgumentError(f"the bracket must satisfy 0 < lower < upper, got [{lower}, {upper}]")
    # bisecting log(upper / lower) down to about rtol takes this many midpoints
    total = 2 + max(0, math.ceil(math.log2(math.log(upper / lower) / math.log1p(rtol))))

    def tell(done: int) -> None:
        if progress is not None:
            progress(done, max(total, done))

    if settles(lower):
        raise ModelError(f"the loop settles at the lower level {lower:g}: no onset above it")
    tell(1)
    if not settles(upper):
        raise ModelError(f"the loop does not settle at the upper level {upper:g}")
    evaluations, rounds = 2, 0
    tell(evaluations)
    while (upper - lower) > rtol * upper:
        mid = math.sqrt(lower * upper)
        if settles(mid):
            upper = mid
        else:
            lower = mid
        evaluations += 1
        rounds += 1
        tell(evaluations)
    return OnsetResult(0.5 * (lower + upper), lower, upper, rtol, evaluations, rounds)
