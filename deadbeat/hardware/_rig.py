"""The rig interface every driver implements, its description, and counter unwrapping.

A rig has D/A channels for the motor commands and up/down counters on the
encoders. The host writes a command and reads the counters in one round trip
(:meth:`Rig.exchange`). The counters are narrow (12 bits on the paper's rig),
so the host unwraps them into unbounded counts; a jump between two reads of more
than half the counter range cannot be told from a wrap and is an error, which
is why the paper's rig was read at least every 50 ms. The unwrapper is told how
many sample periods passed since the last read (a late sample), and bounds the
change by the rig's top speed over that time: it takes the one change within
the bound, and refuses when none or several are.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import RigError

__all__ = ["Rig", "RigInfo", "CounterUnwrapper", "check_command"]


@dataclass(frozen=True)
class RigInfo:
    """What a rig reports about itself (the handshake's answer).

    Attributes
    ----------
    name : str
        The rig's name (``"simrig"`` for the simulated rig).
    dac_channels : tuple of str
        Names of the D/A (command) channels, e.g. ``("dac",)``.
    counter_channels : tuple of str
        Names of the encoder counters, e.g. ``("motor", "load")``.
    counter_bits : int
        Width of the up/down counters (12 on the paper's rig).
    counts_per_rev : int
        Encoder counts per revolution of the shaft each encoder is on.
    dac_min, dac_max : int
        The command range in DAC counts (-2048..2047 for 12 bits).
    volts_per_count : float
        D/A resolution (10 V / 4096 = 2.44 mV on the paper's rig).
    dt : float
        The sample period the rig runs at, in s.
    dt_min, dt_max : float
        The sample periods the rig supports (0.5 ms to 50 ms on the paper's rig).
    clocked : bool
        True when the rig keeps the sample clock itself (a board, or the emulator in
        wall-clock mode): :meth:`Rig.exchange` then blocks until the next tick.
        False for a simulated rig that advances one sample per exchange.
    watchdog : float or None
        The silence after which the board commands 0 itself, s (None: no watchdog,
        or the board did not say).
    controller_hash : int or None
        The hash of the controller the board runs on-board (protocol version 3;
        :func:`~deadbeat.hardware.controller_fingerprint`), None when it runs none
        or does not say.
    """

    name: str
    dac_channels: tuple[str, ...]
    counter_channels: tuple[str, ...]
    counter_bits: int
    counts_per_rev: int
    dac_min: int
    dac_max: int
    volts_per_count: float
    dt: float
    dt_min: float
    dt_max: float
    clocked: bool = False
    watchdog: float | None = None
    controller_hash: int | None = None

    @property
    def counter_range(self) -> int:
        """Number of distinct counter values, ``2**counter_bits``."""
        return 1 << self.counter_bits

    def radians(self, counts) -> np.ndarray:
        """Encoder counts to shaft angle in rad."""
        return np.asarray(counts, dtype=float) * (2.0 * np.pi / self.counts_per_rev)

    def volts(self, dac) -> np.ndarray:
        """DAC counts to volts."""
        return np.asarray(dac, dtype=float) * self.volts_per_count

    def as_dict(self) -> dict:
        """The fields as plain JSON-able values (for log headers)."""
        return {
            "name": self.name,
            "dac_channels": list(self.dac_channels),
            "counter_channels": list(self.counter_channels),
            "counter_bits": self.counter_bits,
            "counts_per_rev": self.counts_per_rev,
            "dac_min": self.dac_min,
            "dac_max": self.dac_max,
            "volts_per_count": self.volts_per_count,
            "dt": self.dt,
            "dt_min": self.dt_min,
            "dt_max": self.dt_max,
            "clocked": self.clocked,
            "watchdog": self.watchdog,
            "controller_hash": None if self.controller_hash is None
            else f"{self.controller_hash:016x}",
        }


@runtime_checkable
class Rig(Protocol):
    """What the sample loop and the procedures need of a rig.

    A rig is a context manager whose exit always commands 0 and closes it.
    Counts are unwrapped encoder counts (int64), commands are DAC counts.
    """

    def info(self) -> RigInfo:
        """The rig's description."""

    def read(self) -> np.ndarray:
        """The counters now, without changing the command (or advancing the plant)."""

    def exchange(self, dac) -> np.ndarray:
        """Apply ``dac`` and return the counters latched at the next sample instant."""

    def zero(self) -> None:
        """Set the counters to zero."""

    def safe(self) -> None:
        """Command 0 on every channel."""

    def close(self) -> None:
        """Command 0 and release the rig."""

    def __enter__(self) -> Rig: ...

    def __exit__(self, *exc) -> None: ...


def check_command(dac, info: RigInfo) -> np.ndarray:
    """A command as an int array of one value per D/A channel, within the DAC range.

    Raises
    ------
    RigError
        Wrong number of channels, not an integer, or outside ``dac_min..dac_max``.
    """
    arr = np.atleast_1d(np.asarray(dac))
    n = len(info.dac_channels)
    if arr.shape != (n,):
        raise RigError(f"a command needs {n} value(s) (one per D/A channel), got shape {arr.shape}")
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
            raise RigError(f"a command must be whole DAC counts, got {arr.tolist()}")
    elif arr.dtype.kind not in "iu":
        raise RigError(f"a command must be whole DAC counts, got {arr.tolist()}")
    arr = arr.astype(np.int64)
    if np.any(arr < info.dac_min) or np.any(arr > info.dac_max):
        raise RigError(
            f"a command must lie in {info.dac_min}..{info.dac_max} DAC counts, got {arr.tolist()}"
        )
    return arr


class CounterUnwrapper:
    """Unwrap narrow up/down counters into unbounded counts.

    Between two reads the true change is one of the raw difference plus a whole
    number of counter ranges. The counter is trusted to move at most
    ``max_step`` counts per sample period (default 3/8 of the range, 1536 counts
    for 12 bits: the rig's top speed, or the old contract that it is read every
    period), so over ``periods`` sample periods the change lies within
    ``max_step * periods``. The one change within that bound is taken; when there
    is none (the counter moved faster than it can) or more than one (a late read:
    a wrap cannot be told apart) the reading is a
    :class:`~deadbeat.errors.RigError`, never a silent wrap. At one period the
    rule is the plain one: the difference folded into ``[-2**(bits-1),
    2**(bits-1))``, refused beyond ``max_step``; the guard band between 3/8 and
    1/2 of the range catches a rig that speeds up towards aliasing before any
    count is lost.

    Parameters
    ----------
    bits : int
        Counter width.
    channels : sequence of str
        Counter names (for messages).
    max_step : int, optional
        The largest change accepted per sample period; default 3/8 of the counter
        range. At most half the range minus one.

    Examples
    --------
    >>> from deadbeat.hardware import CounterUnwrapper
    >>> u = CounterUnwrapper(12, ["motor"], max_step=700)
    >>> u.update([0]).tolist(), u.update([4000]).tolist(), u.update([100]).tolist()
    ([0], [-96], [100])

    Read three periods late at up to 700 counts per period, a raw change of +1900
    is +1900 (-2196 would need 732 a period):

    >>> u.update([2000], periods=3).tolist()
    [2000]
    """

    def __init__(self, bits: int, channels: Sequence[str], *, max_step: int | None = None):
        if not 2 <= bits <= 32:
            raise RigError(f"counter bits must be in 2..32, got {bits}")
        self.bits = int(bits)
        self.range = 1 << self.bits
        self.channels = tuple(channels)
        half = self.range // 2
        self.max_step = (3 * self.range) // 8 if max_step is None else int(max_step)
        if not 0 < self.max_step < half:
            raise RigError(f"max_step must be in 1..{half - 1}, got {self.max_step}")
        self._raw: np.ndarray | None = None
        self._counts = np.zeros(len(self.channels), dtype=np.int64)

    def reset(self, raw=None) -> None:
        """Start again at zero counts, taking ``raw`` (if given) as the zero reading."""
        self._counts = np.zeros(len(self.channels), dtype=np.int64)
        self._raw = None if raw is None else self._check_raw(raw)

    @property
    def counts(self) -> np.ndarray:
        """The unwrapped counts after the last update."""
        return self._counts.copy()

    def _check_raw(self, raw) -> np.ndarray:
        arr = np.asarray(raw, dtype=np.int64).reshape(-1)
        if arr.shape != (len(self.channels),):
            raise RigError(
                f"expected {len(self.channels)} counter value(s), got {arr.size}"
            )
        if np.any(arr < 0) or np.any(arr >= self.range):
            raise RigError(
                f"counter values must lie in 0..{self.range - 1} for {self.bits}-bit counters, "
                f"got {arr.tolist()}"
            )
        return arr

    def update(self, raw, *, periods: float = 1.0) -> np.ndarray:
        """Take one reading of the raw counters; return the unwrapped counts.

        Parameters
        ----------
        raw : sequence of int
            The counters as read, ``0 .. 2**bits - 1``.
        periods : float, optional
            Sample periods since the last reading (at least 1 is assumed): a late
            reading widens the bound on the change to ``max_step * periods``.

        Raises
        ------
        RigError
            No change, or more than one, lies within the bound (a counter moved
            faster than ``max_step`` a period, or was read too late to tell a wrap).
        """
        arr = self._check_raw(raw)
        half = self.range // 2
        if self._raw is None:
            # The first reading defines the origin of the raw counter; the unwrapped count
            # is that raw value read as a signed number.
            self._counts = np.where(arr >= half, arr - self.range, arr).astype(np.int64)
            self._raw = arr
            return self._counts.copy()
        delta = (arr - self._raw + half) % self.range - half
        periods = max(1.0, float(periods))
        if periods == 1.0:
            bad = np.abs(delta) > self.max_step
            if np.any(bad):
                i = int(np.argmax(bad))
                raise RigError(
                    f"counter '{self.channels[i]}' jumped from raw {int(self._raw[i])} to "
                    f"{int(arr[i])}: a change of {int(delta[i])} counts or "
                    f"{int(delta[i]) - int(np.sign(delta[i])) * self.range} across a wrap, more "
                    f"than the {self.max_step} a {self.bits}-bit counter is trusted to move "
                    "between reads; read it more often"
                )
        else:
            bound = int(math.floor(self.max_step * periods))
            lowest = -((bound + delta) // self.range)  # the fewest ranges to add ...
            highest = (bound - delta) // self.range  # ... and the most, staying within bound
            ok = lowest == highest
            if not np.all(ok):
                i = int(np.argmax(~ok))
                self._refuse_late(i, int(arr[i]), int(delta[i]), bound, periods,
                                  int(highest[i] - lowest[i] + 1))
            delta = delta + lowest * self.range
        self._raw = arr
        self._counts = self._counts + delta
        return self._counts.copy()

    def _refuse_late(self, i: int, raw: int, delta: int, bound: int, periods: float,
                     candidates: int) -> None:
        where = (f"counter '{self.channels[i]}' jumped from raw {int(self._raw[i])} to {raw} "
                 f"in {periods:g} sample periods")
        if candidates <= 0:
            raise RigError(f"{where}: a change of {delta} counts or "
                           f"{delta - int(np.sign(delta)) * self.range} across a wrap, more than "
                           f"the {bound} it can move in that time at {self.max_step} counts a "
                           "period; read it more often")
        others = sorted((delta + j * self.range for j in range(-2, 3)
                         if abs(delta + j * self.range) <= bound), key=abs)
        raise RigError(f"{where}: at up to {self.max_step} counts a period it may have moved "
                       f"{' or '.join(str(c) for c in others[:3])} counts, which a "
                       f"{self.bits}-bit counter cannot tell apart, so its position is lost; "
                       "read it more often")
