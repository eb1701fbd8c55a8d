"""The move judgement: whether and from when a rig move settled, and whether it ended in a
limit cycle."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    pass


# The models and synthesis layers are imported where they are used, so that the rig
# drivers and the emulator start without loading them (scipy.signal, sympy, casadi).

__all__ = [
    "settling",
    "detect_limit_cycle",
    "DEFAULT_TOL",
    "DEFAULT_RATE_TOL",
    "DEFAULT_SETTLE_TIME",
]

#: at the motor pulley, so a few tens of counts is as close as a fixed-gain loop can hold.
DEFAULT_TOL = 25.0
#: ... and the differences at most this many counts per sample (at rest: 0 or a jitter count).
DEFAULT_RATE_TOL = 2.0
#: ... for this long in a row, s.
DEFAULT_SETTLE_TIME = 0.25


def settling(counts: np.ndarray, target: Sequence[float], *, tol: float = DEFAULT_TOL,
             rate_tol: float = DEFAULT_RATE_TOL) -> int | None:
    """The first sample from which every later one is settled, or None.

    Settled: every position within ``tol`` counts of the target and every
    one-sample difference at most ``rate_tol`` counts.
    """
    c = np.asarray(counts, dtype=float)
    err = np.abs(c - np.asarray(target, dtype=float)).max(axis=1)
    rate = np.zeros(len(c))
    rate[1:] = np.abs(np.diff(c, axis=0)).max(axis=1)
    ok = (err <= tol) & (rate <= rate_tol)
    if not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    return 0 if bad.size == 0 else int(bad[-1] + 1)


def detect_limit_cycle(counts: np.ndarray, target: Sequence[float], *, tol: float = DEFAULT_TOL,
                       window: int) -> bool:
    """A sustained oscillation over the last ``window`` samples.

    The motor error must swing more than ``2 tol`` peak to peak in both halves of
    the window and not decay (the second half swings at least half as wide as
    the first), and its difference must change sign at least 4 times in the
    window (at least two cycles).
    """
    c = np.asarray(counts, dtype=float)
    if len(c) < max(window, 8):
        return False
    e = c[-window:, 0] - float(target[0])
    half = window // 2
    p2p = [np.ptp(e[:half]), np.ptp(e[half:])]
    d = np.diff(e)
    d = d[np.abs(d) >= 1.0]
    flips = int(np.count_nonzero(np.diff(np.sign(d)) != 0)) if d.size > 1 else 0
    return bool(min(p2p) > 2.0 * tol and p2p[1] >= 0.5 * p2p[0] and flips >= 4)


