"""The move judgement: whether and from when a rig move settled, and whether it ended in a
limit cycle, by the shared definitions of :mod:`deadbeat._linear`.

A rig's state is its positions and their one-sample differences, both in counts: a
move is settled from the first sample from which every position stays within ``tol``
of the target and every difference within ``rate_tol``, for the settle time
(:func:`deadbeat._linear.settled_step` with one band per state and ``hold`` the settle
time in samples); it ended in a limit cycle when the position errors' tail is a
sustained oscillation swinging beyond ``tol`` (:func:`deadbeat._linear.classify_tail`:
a measured period, the per-period amplitude neither growing nor decaying by more than
2%), not a decaying ring.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .._linear import classify_tail, settled_step

__all__ = [
    "settling",
    "detect_limit_cycle",
    "judge_move",
    "DEFAULT_TOL",
    "DEFAULT_RATE_TOL",
    "DEFAULT_SETTLE_TIME",
    "LIMIT_CYCLE_WINDOW",
]

#: Settled: every position error within this many counts. Stiction holds the rig still
#: wherever the command is below ~350 DAC counts, and the gearhead backlash is 120 counts
#: at the motor pulley, so a few tens of counts is as close as a fixed-gain loop can hold.
DEFAULT_TOL = 25.0
#: ... and the differences at most this many counts per sample (at rest: 0 or a jitter count).
DEFAULT_RATE_TOL = 2.0
#: ... for this long in a row, s.
DEFAULT_SETTLE_TIME = 0.25
#: The tail a limit cycle is judged on, s (at least the settle time, at most half the run):
#: about nine periods of the paper's belt mode (0.109 s), where the shared definition asks
#: for two.
LIMIT_CYCLE_WINDOW = 1.0


def _rig_errors(counts, target) -> tuple[np.ndarray, int]:
    """``[positions - target, one-sample differences]`` per sample (the first difference 0),
    and the number of positions."""
    c = np.asarray(counts, dtype=float)
    if c.ndim == 1:
        c = c[:, None]
    diffs = np.zeros_like(c)
    diffs[1:] = np.diff(c, axis=0)
    return np.c_[c - np.asarray(target, dtype=float), diffs], c.shape[1]


def settling(counts: np.ndarray, target: Sequence[float], *, tol: float = DEFAULT_TOL,
             rate_tol: float = DEFAULT_RATE_TOL, hold: int = 1) -> int | None:
    """The first sample from which every later one is settled, or None.

    Settled: every position within ``tol`` counts of the target and every
    one-sample difference at most ``rate_tol`` counts (the first sample's
    difference counts as 0), from that sample to the end, which holds at least
    ``hold`` samples (:func:`deadbeat._linear.settled_step`).

    Examples
    --------
    >>> from deadbeat.hardware import settling
    >>> counts = [[0, 0], [2900, 980], [2990, 995], [2990, 995], [2991, 995]]
    >>> settling(counts, [3000, 1000]), settling(counts, [3000, 1000], hold=4)
    (3, None)
    """
    errors, p = _rig_errors(counts, target)
    return settled_step(errors, [float(tol)] * p + [float(rate_tol)] * p, hold=max(1, hold))


def detect_limit_cycle(counts: np.ndarray, target: Sequence[float], *, tol: float = DEFAULT_TOL,
                       window: int) -> bool:
    """A sustained oscillation of the positions over the last ``window`` samples.

    :func:`deadbeat._linear.classify_tail` on the position errors with the band
    ``tol``: a period found, the per-period amplitude within 2% of constant (a
    decaying ring is not a limit cycle) and a swing beyond ``tol``.

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat.hardware import detect_limit_cycle
    >>> k = np.arange(400)
    >>> ring = 60 * np.sin(2 * np.pi * k / 22)
    >>> counts = np.c_[3000 + ring, 1000 + ring / 3]
    >>> detect_limit_cycle(counts, [3000, 1000], window=200)
    True
    >>> decaying = np.c_[3000 + ring * 0.99 ** k, 1000 + ring / 3 * 0.99 ** k]
    >>> detect_limit_cycle(decaying, [3000, 1000], window=200)
    False
    """
    errors, p = _rig_errors(counts, target)
    if errors.shape[0] < 8:
        return False
    return classify_tail(errors[:, :p], float(tol), tail=int(window)).limit_cycle


def judge_move(counts: np.ndarray, target, *, tol: float, rate_tol: float, hold: int,
               reason: str, dt: float) -> tuple[int | None, bool]:
    """A move's settled sample (None: not settled for ``hold`` samples) and whether it ended
    in a limit cycle.

    A loop that stopped itself once settled (``reason == "stopped"``) is settled from
    the stretch it saw: its last samples are the settled stretch, so it is not asked
    to hold again (its first sample's difference, taken from the counts alone, may
    differ from the one the loop judged).
    """
    step = settling(counts, target, tol=tol, rate_tol=rate_tol,
                    hold=1 if reason == "stopped" else hold)
    if step is not None:
        return step, False
    window = min(len(counts) // 2, max(hold, round(LIMIT_CYCLE_WINDOW / dt)))
    return None, detect_limit_cycle(counts, target, tol=tol, window=window)

