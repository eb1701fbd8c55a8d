"""The fixed-period sample loop: timing, safety, and a log row per sample.

Each sample ``k``: read ``x(k)`` (the counters the previous exchange returned),
ask the policy for ``u(k)``, append the row ``(k, t, x(k), u(k), period, late)``
to the log and flush it, then exchange ``u(k)`` for ``x(k+1)``. When the loop
ends for any reason (done, the policy stops, a soft travel limit, too many
overruns in a row, a trip of the board's watchdog, Ctrl-C, an exception, a
lost rig) the rig is commanded 0; the log holds every sample taken. A fault is
reported first and what the shutdown did after it: "DAC at 0", or, when the
link itself is gone, that commanding 0 failed too and the board's watchdog
stops the motor. Ctrl-C during the shutdown waits for it to finish.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import RigError
from ._rig import Rig, check_command

__all__ = ["SampleLoop", "LoopResult", "TimingStats", "LOG_COLUMNS", "timing_stats",
           "with_shutdown", "end_safely", "who_stops", "MAX_RUN_SAMPLES"]

#: Most samples one run may take: 83 minutes at 5 ms, far past any test run (41
#: samples) or move (seconds). The loop keeps every sample in memory (a few hundred
#: bytes each) and a longer run is a mistyped duration; checked before the rig moves.
MAX_RUN_SAMPLES = 1_000_000

#: Columns of a rig log, in order. ``identify`` reads ``motor``, ``load`` (positions) and
#: ``dac`` (input) from the header metadata; the rest are timing.
LOG_COLUMNS = ("sample", "time", "motor", "load", "dac", "period", "late")

#: A sample is an overrun when its work ends after the next tick. On a rig that keeps the
#: clock itself, when the rig reports a missed tick (``ticks_missed`` grew), or, for a rig
#: that cannot say, when the time between replies exceeds this many periods.
CLOCKED_OVERRUN_PERIODS = 1.5

#: Least time between two calls of a run's ``progress`` callback, s: a bar that moves four
#: times a second reads as live, and each redraw of a terminal's bar costs about 1 ms
#: (benchmarks/loop_progress.py), more than the slack of a 1 ms period; every sample
#: would be 200 redraws a second at 5 ms. Timed from the sample's own start (no extra
#: clock read).
PROGRESS_INTERVAL = 0.25

Policy = Callable[[int, np.ndarray], "int | Sequence[int] | None"]
#: ``progress(done, total)``: samples taken of at most ``total``.
ProgressCallback = Callable[[int, int], None]


@dataclass(frozen=True)
class TimingStats:
    """How well the loop kept its period.

    Attributes
    ----------
    dt : float
        The nominal period, s.
    samples : int
        Periods measured.
    median_error, p99_error, max_error : float
        Of ``|actual period - dt|``, s.
    jitter : float
        Standard deviation of the actual period, s.
    mean_period : float
        Mean time from one sample to the next, s (for an unpaced simulated rig: the
        computing time per sample).
    overruns, max_consecutive_overruns : int
    paced : bool
        Whether the loop kept a wall-clock period; unpaced (a simulated rig run as fast as
        it can) has no period to keep, and its errors are NaN.
    """

    dt: float
    samples: int
    median_error: float
    p99_error: float
    max_error: float
    jitter: float
    mean_period: float
    overruns: int
    max_consecutive_overruns: int
    paced: bool = True

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def timing_stats(periods: np.ndarray, late: np.ndarray, dt: float, *,
                 paced: bool = True) -> TimingStats:
    """Timing statistics of measured periods (the first sample has none: NaN is skipped)."""
    p = np.asarray(periods, dtype=float)
    p = p[np.isfinite(p)]
    late = np.asarray(late, dtype=bool)
    run = best = 0
    for flag in late:
        run = run + 1 if flag else 0
        best = max(best, run)
    if p.size == 0:
        return TimingStats(dt, 0, math.nan, math.nan, math.nan, math.nan, math.nan,
                           int(late.sum()), best, paced)
    if not paced:
        return TimingStats(dt, int(p.size), math.nan, math.nan, math.nan, float(np.std(p)),
                           float(p.mean()), 0, 0, False)
    err = np.abs(p - dt)
    return TimingStats(dt, int(p.size), float(np.median(err)), float(np.percentile(err, 99)),
                       float(err.max()), float(np.std(p)), float(p.mean()), int(late.sum()), best,
                       True)


@dataclass(frozen=True)
class LoopResult:
    """What a loop run did.

    Attributes
    ----------
    reason : str
        ``"done"`` (ran its samples), ``"stopped"`` (the policy said so),
        ``"travel-limit"``, ``"overrun"``, ``"watchdog"`` (the board reported that its
        watchdog commanded 0: the host was silent too long, the run is not the
        experiment asked for), ``"interrupted"`` (Ctrl-C).
    counts : (N+1, channels) int ndarray
        ``x(0) .. x(N)``.
    commands : (N, dac channels) int ndarray
        ``u(0) .. u(N-1)``.
    times, periods : (N+1,) ndarray
        Start of each sample from the loop's start, and the actual period before it.
    late : (N+1,) bool ndarray
        Deadline misses.
    timing : TimingStats
    message : str
        Why it ended, in words.
    """

    reason: str
    counts: np.ndarray
    commands: np.ndarray
    times: np.ndarray
    periods: np.ndarray
    late: np.ndarray
    timing: TimingStats
    message: str

    @property
    def samples(self) -> int:
        """Commands issued (``N``)."""
        return int(self.commands.shape[0])


class _SigintGuard:
    """Turn Ctrl-C into a count the loop polls, so that a frame or a shutdown is never cut short.

    ``hits`` counts the Ctrl-Cs while the guard is on; the process's own handler is
    back in place afterwards. Guards nest: one entered while an enclosing guard has
    already counted a Ctrl-C starts with it counted (the run stops at once), and the
    Ctrl-Cs a guard counted are the enclosing one's too, so that a procedure that
    keeps a guard on from its first loop to its close-out misses none in between.
    """

    _active: list[_SigintGuard] = []  # the guards on, innermost last (main thread only)

    def __init__(self, enabled: bool = True):
        self.enabled = enabled and threading.current_thread() is threading.main_thread()
        self.hits = 0
        self._previous = None

    @property
    def hit(self) -> bool:
        return self.hits > 0

    def __enter__(self):
        if self.enabled:
            if self._active and self._active[-1].hits:
                self.hits = 1  # a Ctrl-C came before this guard: it counts here too
            self._previous = signal.getsignal(signal.SIGINT)
            signal.signal(signal.SIGINT, self._handler)
            self._active.append(self)
        return self

    def _handler(self, signum, frame):  # noqa: ARG002
        self.hits += 1

    def __exit__(self, *exc):
        if self.enabled:
            signal.signal(signal.SIGINT, self._previous)
            if self in self._active:
                self._active.remove(self)
            if self.hits and self._active:
                self._active[-1].hits += self.hits


def who_stops(rig: Rig) -> str:
    """Who stops the motor when the host cannot: the board's watchdog, and after how long."""
    watchdog = getattr(rig.info(), "watchdog", None)
    if watchdog:
        return (f"the board's watchdog stops the motor (it commands 0 after {watchdog:g} s "
                "without a frame from the host)")
    return "the board's watchdog stops the motor (it commands 0 when the host goes silent)"


def _try_safe(rig: Rig) -> Exception | None:
    try:
        rig.safe()
    except Exception as exc:  # the link may be gone: the board's watchdog takes over
        return exc
    return None


def with_shutdown(fault: BaseException, rig: Rig) -> BaseException:
    """Command 0 after ``fault``; the exception to raise, the fault first, the shutdown after.

    A :class:`~deadbeat.errors.RigError` comes back as a new ``RigError`` whose message
    is the fault's, then ``"; "`` and what commanding 0 did: ``"DAC at 0"``, or that
    it failed too and who stops the motor instead (:func:`who_stops`); any other
    exception gets that as a note. Either carries it as ``shutdown``, and an
    exception that already does comes back unchanged (one shutdown per fault).
    """
    if getattr(fault, "shutdown", None) is not None:
        return fault
    failed = _try_safe(rig)
    account = "DAC at 0" if failed is None else (
        f"commanding 0 failed too ({failed}), so {who_stops(rig)}")
    if isinstance(fault, RigError):
        out: BaseException = RigError(f"{fault}; {account}")
        out.__cause__ = fault
    else:
        out = fault
        out.add_note(account)
    out.shutdown = account
    return out


def end_safely(rig: Rig) -> None:
    """Command 0 at the end of a run.

    Raises
    ------
    RigError
        The rig could not be reached: the message says so and who stops the motor.
    """
    failed = _try_safe(rig)
    if failed is not None:
        err = RigError(f"commanding 0 at the end of the run failed ({failed}), so "
                       f"{who_stops(rig)}")
        err.shutdown = err.args[0]
        raise err from failed


class SampleLoop:
    """Run a policy on a rig at a fixed period, safely, logging every sample.

    Parameters
    ----------
    rig : Rig
    log : LogWriter, optional
        An open :class:`deadbeat.models.LogWriter` with :data:`LOG_COLUMNS`; every
        sample is appended (and flushed) as it is taken.
    realtime : bool, optional
        Pace samples on the wall clock. Default: only when the rig keeps the
        clock itself is it paced by the rig; a simulated rig runs as fast as it
        can (its time is simulated).
    max_overruns : int, optional
        Stop after this many overruns in a row (default 5).
    travel_limit : sequence of (low, high), optional
        Soft limits per counter in counts: outside them the loop commands 0 and stops.
    handle_sigint : bool, optional
        Catch Ctrl-C: command 0, keep the log, end with reason ``"interrupted"``.

    Examples
    --------
    >>> from deadbeat.hardware import SampleLoop, SimRig
    >>> with SimRig() as rig:
    ...     result = SampleLoop(rig).run(lambda k, x: 600, steps=20)
    >>> result.reason, result.samples, int(rig.command[0])
    ('done', 20, 0)
    """

    def __init__(self, rig: Rig, *, log=None, realtime: bool | None = None,
                 max_overruns: int = 5, travel_limit: Sequence[tuple[float, float]] | None = None,
                 handle_sigint: bool = True):
        self.rig = rig
        self.info = rig.info()
        dt = self.info.dt
        if not self.info.dt_min - 1e-12 <= dt <= self.info.dt_max + 1e-12:
            raise RigError(f"sample period {dt * 1e3:g} ms is outside the rig's "
                           f"{self.info.dt_min * 1e3:g}..{self.info.dt_max * 1e3:g} ms")
        if max_overruns < 1:
            raise RigError(f"max_overruns must be at least 1, got {max_overruns}")
        self.dt = dt
        self.log = log
        self.realtime = realtime
        self.max_overruns = int(max_overruns)
        self.travel_limit = None
        if travel_limit is not None:
            lim = np.asarray(travel_limit, dtype=float)
            if lim.shape != (len(self.info.counter_channels), 2) or np.any(lim[:, 0] >= lim[:, 1]):
                raise RigError(f"travel_limit needs one (low, high) per counter with low < high, "
                               f"got {lim.tolist()}")
            self.travel_limit = lim
        self.handle_sigint = handle_sigint

    def _travel_violation(self, x: np.ndarray) -> str | None:
        if self.travel_limit is None:
            return None
        for i, name in enumerate(self.info.counter_channels):
            lo, hi = self.travel_limit[i]
            if not lo <= x[i] <= hi:
                return (f"counter '{name}' at {int(x[i])} counts left the soft travel limit "
                        f"{lo:g}..{hi:g}")
        return None

    def run(self, policy: Policy, *, steps: int,
            progress: ProgressCallback | None = None) -> LoopResult:
        """Run ``policy(k, x_k) -> u_k`` (``None`` stops) for at most ``steps`` samples.

        ``progress(done, total)``, if given, is called after a sample's exchange (in
        the slack before the next one) at most every :data:`PROGRESS_INTERVAL` s, and
        once when the run ends; None costs one comparison per sample.

        Raises
        ------
        RigError
            From the rig (lost, faulty, counters that cannot be unwrapped), after
            commanding 0: the message says at which sample, what failed, and then
            what the shutdown did; the log keeps every sample up to the failure.
            Before anything moves: ``steps`` negative or above :data:`MAX_RUN_SAMPLES`.
        """
        if steps < 0:
            raise RigError(f"steps must be 0 or more, got {steps}")
        if steps > MAX_RUN_SAMPLES:
            raise RigError(f"a run takes at most {MAX_RUN_SAMPLES} samples (MAX_RUN_SAMPLES), "
                           f"got {steps}")
        rig, dt, info = self.rig, self.dt, self.info
        paced = info.clocked if self.realtime is None else self.realtime
        host_paced = paced and not info.clocked
        n_dac = len(info.dac_channels)
        counts: list[np.ndarray] = []
        commands: list[np.ndarray] = []
        times: list[float] = []
        periods: list[float] = []
        late: list[bool] = []
        reason, message = "done", f"ran {steps} samples"
        consecutive = 0
        guard = _SigintGuard(self.handle_sigint)
        clock = time.perf_counter
        next_report = -math.inf
        k = 0
        with guard:  # on through the shutdown: a second Ctrl-C does not cut SAFE short
            try:
                t0 = clock()
                x = rig.read()
                prev_start = None
                missed_before = getattr(rig, "ticks_missed", 0)
                trips_before = getattr(rig, "watchdog_trips", 0)
                for k in range(steps + 1):
                    if host_paced:
                        target = t0 + k * dt
                        while True:
                            left = target - clock()
                            if left <= 0:
                                break
                            if left > 2e-3:
                                time.sleep(left - 1e-3)
                    start = clock()
                    period = math.nan if prev_start is None else start - prev_start
                    prev_start = start
                    if paced and k > 0:
                        if info.clocked:
                            missed = getattr(rig, "ticks_missed", None)
                            if missed is not None:
                                is_late = missed > missed_before
                                missed_before = missed
                            else:
                                is_late = period > CLOCKED_OVERRUN_PERIODS * dt
                        else:
                            is_late = start > t0 + k * dt + dt
                    else:
                        is_late = False
                    consecutive = consecutive + 1 if is_late else 0
                    counts.append(x)
                    times.append(start - t0)
                    periods.append(period)
                    late.append(is_late)
                    stop_reason = None
                    trips = getattr(rig, "watchdog_trips", 0)
                    if guard.hit:
                        stop_reason = ("interrupted", "interrupted by Ctrl-C")
                    elif trips > trips_before:
                        stop_reason = ("watchdog", self._watchdog_message(k, periods))
                    elif (violation := self._travel_violation(x)) is not None:
                        stop_reason = ("travel-limit", violation)
                    elif consecutive >= self.max_overruns:
                        stop_reason = ("overrun", f"{consecutive} overruns in a row (last period "
                                       f"{period * 1e3:.2f} ms for {dt * 1e3:g} ms)")
                    u = None
                    if stop_reason is None and k < steps:
                        u = policy(k, x)
                        if u is None:
                            stop_reason = ("stopped", f"the policy stopped at sample {k}")
                    elif stop_reason is None:
                        stop_reason = ("done", f"ran {steps} samples")
                    if stop_reason is not None:
                        reason, message = stop_reason
                        self._log(k, start - t0, x, np.zeros(n_dac, dtype=np.int64), period,
                                  is_late)
                        break
                    u = check_command(u, info)  # whole DAC counts in range, or RigError
                    self._log(k, start - t0, x, u, period, is_late)
                    commands.append(u)
                    x = rig.exchange(u)
                    if progress is not None and start >= next_report:
                        next_report = start + PROGRESS_INTERVAL
                        progress(k + 1, steps)
            except RigError as exc:
                raise with_shutdown(RigError(f"at sample {k}: {exc}"), rig) from exc
            except BaseException as exc:
                with_shutdown(exc, rig)  # not a rig fault: the shutdown is noted on it
                raise
            end_safely(rig)
        if progress is not None:
            progress(len(commands), steps)
        c = np.array(counts, dtype=np.int64).reshape(len(counts), -1)
        u = np.array(commands, dtype=np.int64).reshape(len(commands), n_dac)
        p = np.array(periods)
        lt = np.array(late, dtype=bool)
        return LoopResult(reason, c, u, np.array(times), p, lt,
                          timing_stats(p, lt, dt, paced=paced), message)

    def _watchdog_message(self, k: int, periods: list[float]) -> str:
        recent = [p for p in periods[-3:] if math.isfinite(p)]
        watchdog = self.info.watchdog
        silent = f" for up to {max(recent):.3g} s" if recent else ""
        limit = f", longer than its {watchdog:g} s watchdog" if watchdog else ""
        return (f"the board's watchdog commanded 0 before sample {k}: the host was silent"
                f"{silent}{limit} (a paused process or an overloaded machine), so the rig "
                "coasted and the run is not the one asked for")

    def _log(self, k, t, x, u, period, is_late) -> None:
        if self.log is None:
            return
        self.log.append([k, round(t, 6), *[int(v) for v in x], *[int(v) for v in u],
                         period if math.isnan(period) else round(period, 6), int(is_late)])
