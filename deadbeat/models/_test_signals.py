"""Test signals that override the controller during an identification run.

A feedback law that runs throughout a test makes ``u`` a function of ``x``
and the data cannot separate ``A`` from ``B`` (the paper's eq. 3 remark). The
remedy is to override the controller for a few steps with an input unrelated
to the state: the paper used +448 DAC counts for the first 6 of 41 steps
(:func:`step_override`); a pseudo-random binary sequence (:func:`prbs`)
excites every frequency evenly.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .._checks import as_count
from ..errors import IdentificationError

__all__ = ["TestSignal", "prbs", "step_override"]


@dataclass(frozen=True, eq=False)
class TestSignal:
    """An override pattern: at step ``k`` where ``active[k]``, the input is ``values[k]``.

    Attributes
    ----------
    values : (steps, m) ndarray
        The override input (0 where not active).
    active : (steps,) bool ndarray
        Where the override replaces the controller's output.
    description : str
        What the signal is, for the log's metadata.

    Examples
    --------
    >>> from deadbeat.models import step_override
    >>> s = step_override(41)
    >>> s.apply(0, [-4500.0]).tolist(), s.apply(6, [-4500.0]).tolist()
    ([448.0], [-4500.0])
    """

    __test__ = False  # not a pytest test class, despite the name

    values: np.ndarray
    active: np.ndarray
    description: str = ""

    def __post_init__(self) -> None:
        values = np.array(self.values, dtype=float)
        if values.ndim == 1:
            values = values.reshape(-1, 1)
        active = np.array(self.active, dtype=bool).reshape(-1)
        if values.ndim != 2 or active.shape[0] != values.shape[0]:
            raise IdentificationError(
                f"values must be (steps, m) with one active flag per step, got {values.shape} "
                f"and {active.shape[0]} flags"
            )
        values.setflags(write=False)
        active.setflags(write=False)
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "active", active)

    @property
    def steps(self) -> int:
        """Length of the pattern in samples."""
        return self.values.shape[0]

    @property
    def m(self) -> int:
        """Number of inputs."""
        return self.values.shape[1]

    def apply(self, k: int, u: Sequence[float] | np.ndarray) -> np.ndarray:
        """The input at step ``k``: the override where active, else the controller's ``u``
        (also past the end of the pattern)."""
        u = np.asarray(u, dtype=float).reshape(-1)
        if 0 <= k < self.steps and self.active[k]:
            return self.values[k].copy()
        return u

    def to_meta(self) -> dict:
        """A JSON-ready record for a log's metadata (``test_signal``)."""
        idx = np.flatnonzero(self.active)
        return {
            "description": self.description,
            "steps": self.steps,
            "active_steps": [int(idx[0]), int(idx[-1]) + 1] if idx.size else [],
        }


def _count(value: object, name: str, *, minimum: int) -> int:
    return as_count(value, name, minimum=minimum, error=IdentificationError)


def _window(steps: int, start: int, duration: int | None) -> tuple[int, int]:
    steps = _count(steps, "steps", minimum=1)
    start = _count(start, "start", minimum=0)
    duration = steps - start if duration is None else _count(duration, "duration", minimum=1)
    if start + duration > steps:
        raise IdentificationError(
            f"the override (start {start}, duration {duration}) must fit in {steps} steps"
        )
    return steps, start


def step_override(
    steps: int,
    *,
    level: float | Sequence[float] = 448.0,
    duration: int = 6,
    start: int = 0,
) -> TestSignal:
    """A constant override for a few steps: the paper's +448 counts for the first 6 steps.

    Parameters
    ----------
    steps : int
        Length of the test run in samples (the paper: 41).
    level : float or sequence of float, optional
        The override input, one value per input (default 448 DAC counts).
    duration : int, optional
        Steps of override (default 6).
    start : int, optional
        First overridden step (default 0).

    Returns
    -------
    TestSignal

    Raises
    ------
    IdentificationError
        Counts that are not whole numbers, a window that does not fit, a
        non-finite level.

    Examples
    --------
    >>> from deadbeat.models import step_override
    >>> s = step_override(41)
    >>> int(s.active.sum()), s.values[:7, 0].tolist()
    (6, [448.0, 448.0, 448.0, 448.0, 448.0, 448.0, 0.0])
    """
    duration = _count(duration, "duration", minimum=1)
    steps, start = _window(steps, start, duration)
    lv = np.atleast_1d(np.asarray(level, dtype=float))
    if lv.ndim != 1 or not np.all(np.isfinite(lv)):
        raise IdentificationError(f"level must be finite numbers, one per input, got {level!r}")
    values = np.zeros((steps, lv.size))
    active = np.zeros(steps, bool)
    values[start : start + duration] = lv
    active[start : start + duration] = True
    desc = f"step override {lv.tolist()} for steps {start}..{start + duration - 1}"
    return TestSignal(values, active, desc)


def prbs(
    steps: int,
    *,
    amplitude: float | Sequence[float] = 1.0,
    offset: float | Sequence[float] = 0.0,
    hold: int = 1,
    nbits: int | None = None,
    inputs: int = 1,
    start: int = 0,
    duration: int | None = None,
    seed: int | None = None,
) -> TestSignal:
    """A pseudo-random binary sequence ``offset +/- amplitude`` (a maximum-length sequence).

    Parameters
    ----------
    steps : int
        Length of the test run in samples.
    amplitude, offset : float or sequence of float, optional
        Levels ``offset + amplitude`` and ``offset - amplitude``, per input.
    hold : int, optional
        Samples each bit is held (lowers the bandwidth; default 1).
    nbits : int, optional
        Shift-register length; the sequence repeats every ``2**nbits - 1`` bits.
        Default: the smallest with a period at least as long as the signal
        (at least 4).
    inputs : int, optional
        Number of inputs; each gets the sequence shifted by ``period / inputs``
        bits (mutually nearly uncorrelated).
    start, duration : int, optional
        The window of steps where the signal overrides (default: all steps).
    seed : int, optional
        Picks the register's initial state (default: all ones, repeatable).

    Returns
    -------
    TestSignal

    Raises
    ------
    IdentificationError
        Counts that are not whole numbers or out of range, levels that are not
        finite or do not match ``inputs``.

    Examples
    --------
    >>> from deadbeat.models import prbs
    >>> s = prbs(7, amplitude=2.0, nbits=3)
    >>> s.values[:, 0].tolist()
    [2.0, 2.0, 2.0, -2.0, 2.0, -2.0, -2.0]
    """
    steps, start = _window(steps, start, duration)
    length = steps - start if duration is None else _count(duration, "duration", minimum=1)
    hold = _count(hold, "hold", minimum=1)
    inputs = _count(inputs, "inputs", minimum=1)
    bits_needed = -(-length // hold)
    if nbits is None:
        nbits = max(4, int(np.ceil(np.log2(bits_needed + 1))))
    nbits = _count(nbits, "nbits", minimum=2)
    if nbits > 32:
        raise IdentificationError(f"nbits must be at most 32, got {nbits}")
    amp = np.broadcast_to(np.asarray(amplitude, dtype=float), (inputs,)) if np.ndim(
        amplitude) == 0 else np.asarray(amplitude, dtype=float)
    off = np.broadcast_to(np.asarray(offset, dtype=float), (inputs,)) if np.ndim(
        offset) == 0 else np.asarray(offset, dtype=float)
    if amp.shape != (inputs,) or off.shape != (inputs,):
        raise IdentificationError(
            f"amplitude and offset must be one number or {inputs} (one per input), got "
            f"{np.shape(amplitude)} and {np.shape(offset)}"
        )
    if not (np.all(np.isfinite(amp)) and np.all(np.isfinite(off))):
        raise IdentificationError("amplitude and offset must be finite")
    state = None
    if seed is not None:
        rng = np.random.default_rng(seed)
        state = rng.integers(0, 2, nbits)
        if not state.any():
            state[0] = 1
    period = 2**nbits - 1
    shift = period // inputs
    total = bits_needed + shift * (inputs - 1)
    reps = -(-total // period)
    import scipy.signal  # here, not at import: it costs every command ~0.5 s to start

    seq, _ = scipy.signal.max_len_seq(nbits, state=state, length=period)
    seq = np.tile(seq, reps)
    values = np.zeros((steps, inputs))
    for j in range(inputs):
        bits = seq[j * shift : j * shift + bits_needed]
        levels = np.repeat(2.0 * bits - 1.0, hold)[:length]
        values[start : start + length, j] = off[j] + amp[j] * levels
    active = np.zeros(steps, bool)
    active[start : start + length] = True
    desc = (f"PRBS {nbits} bits, hold {hold}, amplitude {amp.tolist()}, offset {off.tolist()}, "
            f"steps {start}..{start + length - 1}")
    return TestSignal(values, active, desc)
