"""The operator's procedures, as the paper ran them: test run, verification move, session.

- :func:`test_run`: the identification test (EXPERIMENTS, "The Identification
  Step"): a pre-move at -448 DAC counts, the counters zeroed, then 41 samples at
  5 ms: +448 for the first six, then the PD law (gains 0.5 on motor position, 3
  on motor difference) aimed at 9000/3000 counts. The log's header names its
  inputs and positions, so ``deadbeat identify log.csv`` needs no options.
- :func:`move`: a verification move to a target under a PD, deadbeat,
  saturation-aware or input-shaped controller, run until the error settles or
  the time is up; the answer says whether it settled, how far off it ended, the
  peak command, whether it limit-cycled, and how well the loop kept time.
- :func:`session`: the whole procedure for an operator who knows no control theory.

All controllers work in error coordinates on the differenced state
``[x1 - t1, x2 - t2, x1(k) - x1(k-1), x2(k) - x2(k-1)]`` in counts; commands are
rounded (half away from zero) and limited to the DAC range.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import DeadbeatError, RigError
from ._loop import (
    LOG_COLUMNS,
    LoopResult,
    SampleLoop,
    TimingStats,
    _SigintGuard,
    end_safely,
    with_shutdown,
)
from ._rig import Rig

#: A model's meta key that makes ``move(controller="saturating")`` the rig controller (the
#: synthesis layer's RIG_NONLINEARITIES_KEY, repeated so that the drivers load no synthesis).
RIG_NONLINEARITIES_KEY = "rig_nonlinearities"

if TYPE_CHECKING:
    from ..models import DiscreteModel

# The models and synthesis layers are imported where they are used, so that the rig
# drivers and the emulator start without loading them (scipy.signal, sympy, casadi).

__all__ = [
    "MoveAborted",
    "MoveInterrupted",
    "SessionResult",
    "TestRunResult",
    "oscillation_period",
    "session",
    "MoveResult",
    "test_run",
    "move",
    "settling",
    "detect_limit_cycle",
    "CONTROLLERS",
    "DEFAULT_TOL",
    "DEFAULT_SETTLE_TIME",
    "PAPER_PD_GAINS",
    "wait_for_rest",
    "rig_terminal_horizon",
    "TERMINAL_BELT_PERIODS",
    "verification_table",
    "nonlinearity_table",
    "DEFAULT_UMAX",
    "rig_torque_limit",
]

class MoveInterrupted(RigError):
    """A procedure was stopped by Ctrl-C; the DAC is at 0 and the log is intact."""


class MoveAborted(RigError):
    """Verification moves of a session (or the demo) aborted; the rest ran, the report is written.

    The message is one sentence per aborted move, each naming the move, the cause,
    what the shutdown did and the move's partial log.

    Attributes
    ----------
    moves : dict of str to str
        Each aborted move's controller and its sentence.
    result : SessionResult or DemoResult or None
        What did run (None when nothing was written).
    """

    def __init__(self, message: str, *, moves: dict[str, str], result: Any = None):
        super().__init__(message)
        self.moves = dict(moves)
        self.result = result


def _failed(exc: BaseException, rig: Rig, writer, what: str, log) -> BaseException:
    """The exception a procedure raises when its run fails, after the log is closed and 0 sent.

    A rig fault or any other deadbeat error becomes a :class:`RigError` saying
    ``"{what} aborted ..."``, then the fault, what commanding 0 did, and the log
    kept; Ctrl-C (:class:`MoveInterrupted`) and other exceptions pass unchanged.
    A Ctrl-C meanwhile waits for the log and the command.
    """
    with _SigintGuard():
        if writer is not None:
            writer.close()
        if isinstance(exc, MoveInterrupted):  # its loop commanded 0 already; once more
            try:
                rig.safe()
            except Exception:  # noqa: S110 (its loop's shutdown is what its message reports)
                pass
            return exc
        fault = with_shutdown(exc, rig)
    if not isinstance(fault, DeadbeatError):
        return fault  # a bug, not a rig fault: its traceback, with the shutdown noted
    text = str(fault) if isinstance(fault, RigError) else (
        f"{type(fault).__name__}: {fault}; {fault.shutdown}")
    sep = " " if text.startswith("at sample ") else ": "
    out = RigError(f"{what} aborted{sep}{text}" + ("" if log is None else f"; log: {log}"))
    out.shutdown = fault.shutdown
    return out


def _close_out(rig: Rig, writer, what: str, log) -> bool:
    """Close the log and command 0 once a run is over; whether Ctrl-C came meanwhile.

    Ctrl-C waits for both. A rig that cannot be reached any more is a RigError
    naming ``what`` and who stops the motor.
    """
    with _SigintGuard() as guard:
        if writer is not None:
            writer.close()
        try:
            end_safely(rig)
        except RigError as exc:
            raise RigError(f"{what} ran, but {exc}" + ("" if log is None else f"; log: {log}")
                           ) from exc
    return guard.hit


#: The paper's PD gains: 0.5 on motor position error, 3 on the motor difference x3.
PAPER_PD_GAINS = (0.5, 3.0)
#: Controllers a move can run.
CONTROLLERS = ("pd", "deadbeat", "saturating", "shaped")
#: The saturating controller's command limit on a host-run move when none is given: the
#: paper's rig's torque saturation (Fig. 10), DAC counts.
RIG_UMAX = 1300.0
#: Settled: every position error within this many counts. Stiction holds the rig still
#: wherever the command is below ~350 DAC counts, and the gearhead backlash is 120 counts
#: at the motor pulley, so a few tens of counts is as close as a fixed-gain loop can hold.
DEFAULT_TOL = 25.0
#: ... and the differences at most this many counts per sample (at rest: 0 or a jitter count).
DEFAULT_RATE_TOL = 2.0
#: ... for this long in a row, s.
DEFAULT_SETTLE_TIME = 0.25
#: Default soft travel limit: one revolution of either pulley from the start, counts.
DEFAULT_TRAVEL = 86400
#: The saturating controller's terminal horizon on a rig, in belt periods of the model. The
#: minimum-norm terminal law over one belt period and a tenth is gentle enough that the
#: gearhead backlash (120 counts) and stiction (350 DAC counts) do not turn it into a limit
#: cycle, and stiff enough that stiction stops the rig within a few tens of motor counts of
#: the target. Tuned on the simulated rig (plain minimum-norm law, 3000/1000-count moves from
#: six different backlash and belt states): the synthesis default (a few samples, or the
#: robust preset's detuned gain) chatters at +-1300 around the target; 1.0 period leaves
#: errors up to 65 motor counts and a sustained 40-count swing; 1.1 settles within 24 motor
#: (9 load) counts from every state; 1.3 periods stops 100 to 250 counts short (stiction
#: holds the rig before the target).
TERMINAL_BELT_PERIODS = 1.1
#: A move starts from rest: the counters unchanged for this long at command 0, s ...
REST_TIME = 0.1
#: ... waiting at most this long for it, s.
REST_TIMEOUT = 5.0


def _stage(progress, what: str):
    """The sample loop's ``(done, total)`` callback that reports ``progress(done, total,
    what)``; None without ``progress`` (the loop then pays nothing for it)."""
    if progress is None:
        return None
    return lambda done, total: progress(done, total, what)


def wait_for_rest(rig: Rig, *, rest_time: float = REST_TIME, timeout: float = REST_TIMEOUT,
                  realtime: bool | None = None, progress=None) -> int:
    """Hold 0 until the counters stop changing for ``rest_time``; return the samples waited.

    ``progress(done, total)``, if given, is the sample loop's (:meth:`SampleLoop.run`).

    Raises
    ------
    RigError
        Still moving after ``timeout``.
    """
    dt = rig.info().dt
    need = max(2, math.ceil(rest_time / dt))
    last = None
    still = 0

    def policy(k, x):
        nonlocal last, still
        still = still + 1 if last is not None and np.array_equal(x, last) else 0
        last = x.copy()
        return None if still >= need else 0

    res = SampleLoop(rig, realtime=realtime).run(policy, steps=max(1, math.ceil(timeout / dt)),
                                                 progress=progress)
    if res.reason == "interrupted":
        raise MoveInterrupted("interrupted by Ctrl-C while waiting for the rig to come to rest "
                              "(DAC at 0)")
    if res.reason == "done":
        raise RigError(f"the rig did not come to rest within {timeout:g} s at command 0")
    if res.reason != "stopped":
        raise RigError(f"at sample {res.samples} of the wait for the rig to come to rest: "
                       f"{res.message}")
    return res.samples


def _rig_meta(rig: Rig) -> dict[str, Any]:
    meta = {"rig": rig.info().as_dict()}
    config = getattr(rig, "config", None)
    if config is not None and hasattr(config, "__dataclass_fields__"):
        from ._simrig import config_dict

        meta["rig_config"] = config_dict(config)
    return meta


def _travel(travel: float | Sequence[tuple[float, float]] | None, start: np.ndarray):
    if travel is None:
        return None
    if np.isscalar(travel):
        t = float(travel)
        return [(float(s) - t, float(s) + t) for s in start]
    return travel


@dataclass(frozen=True)
class TestRunResult:
    """A test run: where its log is and what was done.

    Attributes
    ----------
    path : Path
        The log (``deadbeat identify PATH`` reads it).
    rows : int
        Data rows (the paper: 41).
    loop : LoopResult
    meta : dict
        The log's header metadata.
    belt_mode : ModeEstimate or None
        With ``assess``: the shortest-period oscillatory mode of the robust
        least-squares fit of the log, with the standard errors of its period and
        damping: how well the run knows the belt mode.
    warnings : tuple of str
        With ``assess``: what the fit says about the model (``identify``'s warnings).
    """

    __test__ = False  # not a pytest test class

    path: Path
    rows: int
    loop: LoopResult
    meta: dict
    belt_mode: Any = None
    warnings: tuple[str, ...] = ()


#: The torque limit of a rig that does not say (the paper's rig, Fig. 10), DAC counts.
DEFAULT_UMAX = 1300.0


def rig_torque_limit(rig: Rig) -> float:
    """The command beyond which the rig's torque no longer grows, DAC counts: a simulated
    rig's ``torque_limit_counts``, else ``DEFAULT_UMAX`` (the paper's rig), and never more
    than the DAC range."""
    info = rig.info()
    config = getattr(rig, "config", None)
    limit = float(getattr(config, "torque_limit_counts", DEFAULT_UMAX))
    return min(limit, float(info.dac_max), float(-info.dac_min))


def test_run(rig: Rig, path: str | os.PathLike, *, premove: int = -448,
             premove_time: float = 10.0, override: int = 448, override_steps: int = 6,
             gains: tuple[float, float] = PAPER_PD_GAINS,
             target: Sequence[float] = (9000, 3000), samples: int = 41, force: bool = False,
             realtime: bool | None = None, max_overruns: int = 5,
             excitation: str = "override", duration: float | None = None,
             umax: float | None = None, travel: float = DEFAULT_TRAVEL,
             assess: bool = True, progress=None) -> TestRunResult:
    """Run an identification test and log it: the paper's, or a designed one.

    Parameters
    ----------
    rig : Rig
    path : path-like
        The log file (not overwritten unless ``force``).
    premove : int, optional
        ``override``: command held before the logged samples (the paper: -448 for
        about 10 s), so that the run starts with a velocity; 0 with ``premove_time=0``
        starts at rest.
    premove_time : float, optional
        How long, s.
    override : int, optional
        Command of the first ``override_steps`` logged samples (the paper: +448 for 6):
        without it the PD law drives the input throughout and ``A``, ``B`` cannot be
        told apart.
    gains : (float, float), optional
        PD gains on motor position error and motor difference.
    target : (float, float), optional
        The PD law's aim point, counts.
    samples : int, optional
        ``override``: logged samples (the paper: 41 at 5 ms).
    force : bool, optional
        Overwrite ``path``.
    realtime, max_overruns : optional
        Passed to :class:`SampleLoop`.
    excitation : {"override", "prbs", "chirp"}, optional
        The design (:mod:`deadbeat.hardware._excitation`): the paper's override and
        PD law, or a one-directional PRBS or chirp on a slow speed loop.
    duration : float, optional
        Logged time, s: ``prbs`` and ``chirp`` (default 2 s); for ``override`` it
        sets ``samples``.
    umax : float, optional
        The rig's torque limit, DAC counts: no command beyond it (default:
        :func:`rig_torque_limit`; recorded as the log's ``umax``, where
        ``identify`` clips).
    travel : float, optional
        Counts either side of the start the counters may move (designed runs:
        the cruise speed is chosen to stay within it, and the run stops if not).
    assess : bool, optional
        Identify the log (robust mode) and report the belt mode's period and
        damping with their standard errors.
    progress : callable, optional
        ``progress(done, total, what)``: samples done of at most ``total`` in the
        stage ``what`` ("test run: pre-move", "test run"), at most every
        :data:`~deadbeat.hardware._loop.PROGRESS_INTERVAL` s (None: no calls).

    Returns
    -------
    TestRunResult

    Raises
    ------
    RigError
        Fewer than 2 ``samples``, a negative ``override_steps`` or ``premove_time``,
        a command outside the DAC range or beyond ``umax``, a ``target`` of the
        wrong length, an unknown ``excitation`` or a bad ``duration``, ``umax`` or
        ``travel``; or the run aborted (the rig failed or left the travel limit):
        "the test run aborted at sample K: " the cause (the rig's fault first),
        what commanding 0 did, and the log, which keeps every sample taken.
    MoveInterrupted
        Ctrl-C (DAC at 0, the log intact).
    FileExistsError
        ``path`` exists and ``force`` is false (checked before the rig moves).

    Examples
    --------
    >>> import tempfile, os
    >>> from deadbeat.hardware import SimRig, test_run
    >>> from deadbeat.models import identify
    >>> path = os.path.join(tempfile.mkdtemp(), "test.csv")
    >>> with SimRig() as rig:
    ...     run = test_run(rig, path, assess=False)
    >>> run.rows, run.meta["umax"], identify(path).model.states
    (41, [1300.0], ('motor', 'load', 'motor_diff', 'load_diff'))
    """
    from ..models import LogWriter
    from ..synthesis import CountsController, LinearFeedback
    from ._excitation import EXCITATIONS, OneWayExcitation, design_excitation

    info = rig.info()
    if excitation not in EXCITATIONS:
        raise RigError(f"excitation must be one of {', '.join(EXCITATIONS)}, got "
                       f"'{excitation}'")
    limit = rig_torque_limit(rig) if umax is None else float(umax)
    if not (math.isfinite(limit) and limit > 0):
        raise RigError(f"umax must be a positive number of DAC counts, got {umax!r}")
    one_way = excitation != "override"
    if duration is not None and not one_way:
        if not (math.isfinite(duration) and duration > 0):
            raise RigError(f"duration must be a positive number of seconds, got {duration}")
        samples = max(2, int(round(duration / info.dt)) + 1)
    design = design_excitation(excitation, dt=info.dt, duration=2.0 if duration is None
                               else duration, umax=limit, travel=float(travel))
    if one_way:
        samples = design.samples
    else:
        design = dataclasses.replace(design, samples=int(samples))
    if samples < 2:
        raise RigError(f"a test run needs at least 2 samples, got {samples}")
    if override_steps < 0 or premove_time < 0:
        raise RigError("override_steps and premove_time must be 0 or more")
    for name, v in (("premove", premove), ("override", override)):
        if not info.dac_min <= int(v) <= info.dac_max:
            raise RigError(f"{name} must lie in {info.dac_min}..{info.dac_max}, got {v}")
        if not one_way and abs(int(v)) > limit:
            raise RigError(f"{name} {v} is beyond the rig's torque limit {limit:g}")
    target = [float(t) for t in target]
    if len(target) != len(info.counter_channels):
        raise RigError(f"target needs {len(info.counter_channels)} counts, got {len(target)}")
    lo, hi = max(info.dac_min, -math.floor(limit)), min(info.dac_max, math.floor(limit))
    pd = CountsController(LinearFeedback([[gains[0], 0.0, gains[1], 0.0]]), aim=target,
                          dac_range=(lo, hi))
    meta = {
        "dt": info.dt,
        "inputs": ["dac"],
        "positions": ["motor", "load"],
        "procedure": "test-run",
        "umax": [limit],
        "excitation": design.to_meta(),
        "units": {"positions": "encoder counts", "inputs": "DAC counts", "time": "s"},
        **_rig_meta(rig),
    }
    if one_way:
        # one direction throughout: Coulomb friction is a constant the fit carries
        meta["offset"] = True
    else:
        meta.update({
            "target": target,
            "controller": "pd",
            "gains": [[gains[0], 0.0, gains[1], 0.0]],
            "premove": {"command": int(premove), "time": premove_time},
            "override": {"command": int(override), "steps": override_steps},
        })
    log = LogWriter(path, LOG_COLUMNS, meta, force=force)
    log.open()  # fails now, before the rig moves, if the file exists
    stage = "the test run's pre-move"
    try:
        if one_way:
            wait_for_rest(rig, realtime=realtime,
                          progress=_stage(progress, "test run: waiting for rest"))
            rig.zero()  # at rest: the belt relaxed at the counters' zero
            ctrl = OneWayExcitation(design)
            pre = SampleLoop(rig, realtime=realtime).run(
                lambda k, x: ctrl.premove(x), steps=design.premove_samples,
                progress=_stage(progress, "test run: pre-move"))
            policy = ctrl.step
            limits = [(-float(travel), float(travel))] * len(info.counter_channels)
        else:
            pre = None
            if premove_time > 0:
                n = max(1, round(premove_time / info.dt))
                pre = SampleLoop(rig, realtime=realtime).run(
                    lambda k, x: int(premove), steps=n,
                    progress=_stage(progress, "test run: pre-move"))
            limits = None
        if pre is not None:
            if pre.reason == "interrupted":
                raise MoveInterrupted("the test run was interrupted by Ctrl-C during the "
                                      "pre-move (DAC at 0; nothing logged)")
            if pre.reason != "done":
                raise RigError(f"at sample {pre.samples}: {pre.message}")
        stage = "the test run"
        if not one_way:
            rig.zero()
            pd.reset()

            def policy(k: int, x: np.ndarray):
                u = pd.step(x)  # keep the differencing current through the override
                return [int(override)] if k < override_steps else u

        loop = SampleLoop(rig, log=log, realtime=realtime, max_overruns=max_overruns,
                          travel_limit=limits).run(policy, steps=samples - 1,
                                                   progress=_stage(progress, "test run"))
    except BaseException as exc:
        fault = _failed(exc, rig, log, stage, path)
        if fault is exc:
            raise
        raise fault from exc
    if _close_out(rig, log, "the test run", path) or loop.reason == "interrupted":
        raise MoveInterrupted(f"the test run was interrupted by Ctrl-C after {loop.samples} "
                              f"samples (DAC at 0; log: {path})")
    if loop.reason != "done":
        raise RigError(f"the test run aborted at sample {loop.samples}: {loop.message}; DAC at 0; "
                       f"log: {path}")
    belt, notes = None, ()
    if assess:
        belt, notes = _assess(Path(path))
    return TestRunResult(Path(path), log.rows, loop, meta, belt, notes)


def _assess(path: Path):
    """The belt mode (shortest-period oscillatory mode) of the log's robust fit, with its
    standard errors, and the fit's warnings."""
    import warnings as _warnings

    from ..errors import IdentificationError
    from ..models import IdentificationWarning, identify

    try:
        with _warnings.catch_warnings():
            _warnings.simplefilter("ignore", IdentificationWarning)
            res = identify(path, robust=True)
    except IdentificationError as exc:
        return None, (str(exc),)
    return (res.modes[0] if res.modes else None), tuple(res.warnings)


test_run.__test__ = False  # a procedure, not a pytest test, despite the name


# Moves ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MoveResult:
    """A verification move.

    Attributes
    ----------
    controller : str
    target : (2,) ndarray
        Aim point, counts (from the counters' zero at the start of the move).
    settled_step : int or None
        First sample of the stretch that stayed settled to the end, if any.
    final_error : (2,) ndarray
        Position error at the last sample, counts.
    peak_command : int
        Largest ``|u|``, DAC counts.
    limit_cycle : bool
        A sustained oscillation at the end of the run (never settled).
    reason : str
        Why the loop ended (``"stopped"``: settled; ``"done"``: time up; ...).
    counts : (N+1, 2) ndarray
    commands : (N, 1) ndarray
    timing : TimingStats
    tol : float
    log : Path or None
    meta : dict
        The log's header (the controller's settings).
    bound_steps : int or None
        The minimum time of the move on the rig's linear model at the command limit
        (:func:`~deadbeat.hardware.linear_bound_steps`), samples.
    bound_source : str
        ``"rig"`` (the rig's own linear model), ``"model"`` (the design model) or ``"none"``.
    """

    controller: str
    target: np.ndarray
    settled_step: int | None
    final_error: np.ndarray
    peak_command: int
    limit_cycle: bool
    reason: str
    counts: np.ndarray
    commands: np.ndarray
    timing: TimingStats
    tol: float
    log: Path | None = None
    meta: dict = field(default_factory=dict)
    bound_steps: int | None = None
    bound_source: str = "none"

    @property
    def settle_time(self) -> float | None:
        """``settled_step`` in s (None: not settled)."""
        return None if self.settled_step is None else self.settled_step * self.timing.dt

    @property
    def times_bound(self) -> float | None:
        """The settle time in multiples of the minimum-time bound (None: either missing)."""
        if self.settled_step is None or not self.bound_steps:
            return None
        return self.settled_step / self.bound_steps

    @property
    def overshoot(self) -> np.ndarray:
        """Largest excursion of each position past its target, as a fraction of its move."""
        out = np.zeros(self.target.size)
        for i in range(self.target.size):
            span = self.target[i] - self.counts[0, i]
            if span != 0:
                past = (self.counts[:, i] - self.target[i]) * np.sign(span)
                out[i] = max(0.0, float(past.max())) / abs(span)
        return out

    def summary(self) -> dict[str, Any]:
        """The numbers ``rig move --json`` prints."""
        return {
            "controller": self.controller,
            "target": self.target.tolist(),
            "settled_step": self.settled_step,
            "settled_time": self.settle_time,
            "settle_time": self.settle_time,
            "bound_steps": self.bound_steps,
            "bound_source": self.bound_source,
            "times_bound": self.times_bound,
            "final_error": self.final_error.tolist(),
            "peak_command": self.peak_command,
            "limit_cycle": self.limit_cycle,
            "overshoot": self.overshoot.tolist(),
            "samples": int(self.commands.shape[0]),
            "reason": self.reason,
            "tol": self.tol,
            "on_board": bool(self.meta.get("on_board", False)),
            "timing": self.timing.as_dict(),
            "log": None if self.log is None else str(self.log),
        }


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


def rig_terminal_horizon(model: DiscreteModel) -> int:
    """The saturating controller's terminal horizon for a rig model, samples.

    :data:`TERMINAL_BELT_PERIODS` periods of the model's oscillatory (belt) mode,
    rounded up; at least the model's order.
    """
    period = oscillation_period(model)
    if not math.isfinite(period):
        return 4 * model.A.shape[0]
    return max(model.A.shape[0], math.ceil(TERMINAL_BELT_PERIODS * period / model.dt - 1e-9))


def _controller(kind: str, model: DiscreteModel | None, *, gains, umax, shaper_kind, dt,
                horizon=None, mode="robust"):
    """The error-state controller and, for ``shaped``, the reference schedule."""
    from ..synthesis import LinearFeedback

    if kind == "pd":
        return LinearFeedback([[gains[0], 0.0, gains[1], 0.0]]), None, {"gains": [
            [gains[0], 0.0, gains[1], 0.0]]}
    if model is None:
        raise RigError(f"the {kind} controller needs a model (identify one from a test run)")
    if model.A.shape != (4, 4) or model.B.shape[1] != 1:
        raise RigError(f"the rig's controllers need a 4-state, 1-input model "
                       f"[motor, load, motor_diff, load_diff], got {model.A.shape[0]} states and "
                       f"{model.B.shape[1]} inputs")
    if abs(model.dt - dt) > 1e-9:
        raise RigError(f"the model's sample time {model.dt:g} s differs from the rig's {dt:g} s")
    if kind == "deadbeat":
        from ..synthesis import deadbeat_gain

        g = deadbeat_gain(model.A, model.B)
        return LinearFeedback(g.G), None, {"gains": np.asarray(g.G).tolist(), "index": g.index}
    if kind == "saturating" and RIG_NONLINEARITIES_KEY in model.meta:
        # the rig's nonlinearities are known (deadbeat rig identify): the controller that knows
        # them; the linear saturating controller below is for a model without them
        from ..synthesis import FrictionBacklashController

        ctrl = FrictionBacklashController(model, umax=umax, feedback_horizon=horizon)
        nl = ctrl.nonlinearities
        return ctrl, None, {"umax": umax, "rig_controller": "friction-backlash",
                            "feedback_horizon": ctrl.feedback_horizon,
                            "coulomb": list(nl.coulomb), "static": list(nl.static),
                            "backlash": nl.backlash}
    if kind == "saturating":
        from ..synthesis import SaturatingController

        if horizon is None:
            horizon = rig_terminal_horizon(model)
        # The plain minimum-norm terminal law (uncertainty=None): on the rig the dominant
        # model error is the gearhead's backlash and stiction, not the belt mode's
        # frequency, and the plain law over TERMINAL_BELT_PERIODS is what settles there.
        ctrl = SaturatingController(model, umax=umax, mode=mode, terminal_horizon=horizon,
                                    uncertainty=None)
        return ctrl, None, {"umax": umax, "rig_controller": "linear", "mode": mode,
                            "terminal_horizon": horizon,
                            "terminal_gain": np.asarray(ctrl.terminal_gain).tolist()}
    if kind == "shaped":
        from ..synthesis import input_shaper

        shaper = input_shaper(model, kind=shaper_kind)
        times = np.asarray(shaper.times, dtype=float)
        amps = np.asarray(shaper.amplitudes, dtype=float)
        steps = np.round(times / dt).astype(int)
        return LinearFeedback([[gains[0], 0.0, gains[1], 0.0]]), (steps, amps), {
            "gains": [[gains[0], 0.0, gains[1], 0.0]], "shaper": shaper_kind,
            "shaper_times": times.tolist(), "shaper_amplitudes": amps.tolist()}
    raise RigError(f"controller must be one of {', '.join(CONTROLLERS)}, got '{kind}'")


def _check_on_board(rig: Rig, model, controller: str, umax, mode: str, target) -> dict:
    """Refuse an on-board move the board cannot run as asked; the log's controller metadata."""
    from ._onboard import BOARD_CONTROLLERS, board_umax, controller_description
    from ._onboard import controller_fingerprint as fingerprint

    info = rig.info()
    if controller not in BOARD_CONTROLLERS:
        raise RigError(f"an on-board move runs the board's own controller, one of "
                       f"{', '.join(BOARD_CONTROLLERS)}; got '{controller}'")
    if model is None:
        raise RigError(f"an on-board {controller} move needs the model the board's controller "
                       "was exported from (its hash is checked against the board's)")
    if np.any(target != np.round(target)):
        raise RigError(f"an on-board move's target must be whole counts, got {target.tolist()}")
    limit = board_umax(model, umax)
    kind_mode = mode if controller == "saturating" else None
    expected = fingerprint(model, controller=controller, umax=limit, mode=kind_mode,
                           dac_range=(info.dac_min, info.dac_max))
    what = controller_description(model, controller=controller, umax=limit, mode=kind_mode)
    url = getattr(rig, "url", "the rig")
    if not getattr(info, "controller_hash", None):
        raise RigError(f"the rig at {url} runs no on-board controller (a board exported with "
                       "'deadbeat export-c MODEL --controller ... --board' speaking protocol "
                       "version 3 does)")
    if info.controller_hash != expected:
        raise RigError(
            f"the board at {url} runs another controller than this host expects: the board's "
            f"hash is {info.controller_hash:016x} ('{info.name}'), the host's "
            f"{expected:016x} ({what}); re-export (deadbeat export-c MODEL --controller "
            f"{controller} --board) and reflash the board, or give the host the model and "
            "options the board was exported with")
    return {"on_board": True, "controller_hash": f"{expected:016x}", "board": info.name,
            "umax": None if limit is None else limit.tolist(), "mode": kind_mode}


def move(rig: Rig, model: DiscreteModel | None, *, target: Sequence[float],
         controller: str = "pd", duration: float = 10.0, log: str | os.PathLike | None = None,
         force: bool = False, tol: float = DEFAULT_TOL, rate_tol: float = DEFAULT_RATE_TOL,
         settle_time: float = DEFAULT_SETTLE_TIME, gains: tuple[float, float] = PAPER_PD_GAINS,
         umax: float = 1300.0, shaper: str = "zv", zero: bool = True,
         travel: float | Sequence[tuple[float, float]] | None = DEFAULT_TRAVEL,
         realtime: bool | None = None, stop_when_settled: bool = True,
         from_rest: bool = True, max_overruns: int = 5, horizon: int | None = None,
         mode: str = "robust", on_board: bool = False, progress=None) -> MoveResult:
    """Move to ``target`` under one of :data:`CONTROLLERS` and judge the result.

    Parameters
    ----------
    rig : Rig
    model : DiscreteModel or None
        The rig's model in counts (4 states ``[motor, load, motor_diff, load_diff]``,
        DAC input), e.g. identified from a test run; not needed for ``pd``.
    target : (float, float)
        Aim point in counts, from the counters' zero (``zero=True``: the start).
    controller : {"pd", "deadbeat", "saturating", "shaped"}
        ``pd``: the paper's PD law; ``deadbeat``: ``u = sat(g e)``, the paper's
        deadbeat feedback (``deadbeat_gain``), limited only by the DAC;
        ``saturating``: the saturation-aware terminal controller, limited to ``umax``:
        with the rig's nonlinearities in the model's meta (``deadbeat rig identify``)
        the rig controller (:class:`~deadbeat.synthesis.FrictionBacklashController`:
        friction compensation, backlash take-up, tracking of a shaped plan), else
        the linear :class:`~deadbeat.synthesis.SaturatingController`;
        ``shaped``: the PD law tracking a target stepped through an input shaper.
    duration : float, optional
        Longest run, s (default 10).
    log : path-like, optional
        Log every sample there.
    tol, rate_tol, settle_time : float, optional
        Settled: position errors within ``tol`` counts, differences within
        ``rate_tol``, for ``settle_time`` s in a row.
    gains : (float, float), optional
        PD gains (``pd`` and ``shaped``).
    umax : float, optional
        Command limit of the saturating controller (the rig's torque saturation,
        1300 DAC counts on the paper's rig); with ``on_board``, the limit the board's
        controller was exported with (None: the model's recorded limit, as
        ``export-c``).
    horizon : int, optional
        The saturating controller's terminal horizon, samples (default
        :func:`rig_terminal_horizon`: 1.1 belt periods, gentle enough for the
        gearhead's backlash and stiction); for the rig controller, its tracking
        law's horizon (default three quarters of a belt period).
    mode : {"robust", "time-optimal"}, optional
        The saturating controller's mode.
    shaper : {"zv", "zvd", "ei"}, optional
    zero : bool, optional
        Zero the counters first (the target is then relative to the start).
    travel : float or sequence of (low, high), optional
        Soft travel limit: counts either side of the start, or per-counter bounds;
        None for none.
    realtime, max_overruns : optional
        Passed to :class:`SampleLoop`.
    stop_when_settled : bool, optional
        End the run once settled for ``settle_time``.
    from_rest : bool, optional
        First hold 0 until the rig is at rest (:func:`wait_for_rest`), so that the
        move starts from a rest position as the paper's Figs. 8-9 did.
    on_board : bool, optional
        Run the board's own controller in its sample interrupt (protocol version 3,
        :func:`run_on_board`) instead of the host's: ``controller`` (deadbeat or
        saturating), ``model``, ``umax`` and ``mode`` must be those the board was
        exported with (their hash is checked against the board's). The samples are
        logged and the move judged exactly as a host-run move.
    progress : callable, optional
        ``progress(done, total, what)``: samples done of at most ``total`` in the
        stage ``what`` ("pd move: waiting for rest", "pd move"), at most every
        :data:`~deadbeat.hardware._loop.PROGRESS_INTERVAL` s (None: no calls).

    Returns
    -------
    MoveResult

    Raises
    ------
    RigError
        A model that does not fit the rig; on-board, a board that runs no controller
        or another one than ``model`` and the options say (a stale firmware), or a
        target that is not whole counts; or the move aborted: "the CONTROLLER
        move aborted at sample K: " the cause (a rig fault first, or a safety stop:
        the travel limit, overruns in a row, a trip of the board's watchdog), what
        commanding 0 did, and the log, which keeps every sample taken. A move that
        aborts is never judged settled.
    MoveInterrupted
        Ctrl-C, once or twice (DAC at 0, the log intact).
    FileExistsError
        ``log`` exists and ``force`` is false (checked before the rig moves).

    Examples
    --------
    >>> from deadbeat.hardware import SimRig, move
    >>> with SimRig() as rig:
    ...     res = move(rig, None, target=[3000, 1000], controller="pd", duration=2.0)
    >>> bool(res.overshoot[1] > 0), res.peak_command   # the load overshoots
    (True, 1500)
    """
    from ..models import LogWriter
    from ..synthesis import CountsController

    info = rig.info()
    dt = info.dt
    if controller not in CONTROLLERS:
        raise RigError(f"controller must be one of {', '.join(CONTROLLERS)}, got '{controller}'")
    target_arr = np.asarray([float(t) for t in target])
    if target_arr.shape != (len(info.counter_channels),) or not np.all(np.isfinite(target_arr)):
        raise RigError(f"target needs {len(info.counter_channels)} finite counts, got "
                       f"{list(target)}")
    if not duration > 0:
        raise RigError(f"duration must be positive, got {duration}")
    if on_board:
        schedule, ctrl_meta = None, _check_on_board(rig, model, controller, umax, mode,
                                                    target_arr)
        counts_ctrl = None
    else:
        ctrl, schedule, ctrl_meta = _controller(
            controller, model, gains=gains, umax=float(RIG_UMAX if umax is None else umax),
            shaper_kind=shaper, dt=dt, horizon=horizon, mode=mode)
        counts_ctrl = CountsController(ctrl, aim=target_arr,
                                       dac_range=(info.dac_min, info.dac_max))
    steps = max(1, math.ceil(duration / dt - 1e-9))
    window = max(2, math.ceil(settle_time / dt))
    meta = {
        "dt": dt,
        "inputs": ["dac"],
        "positions": ["motor", "load"],
        "target": target_arr.tolist(),
        "procedure": "move",
        "controller": controller,
        **ctrl_meta,
        "model": None if model is None else {"name": model.meta.get("name"), "A": model.A.tolist(),
                                             "B": model.B.tolist(), "dt": model.dt},
        "settle": {"tol": tol, "rate_tol": rate_tol, "time": settle_time},
        **_rig_meta(rig),
    }
    writer = None
    if log is not None:
        writer = LogWriter(log, LOG_COLUMNS, meta, force=force)
        writer.open()
    what = f"the {controller} move"
    stage = what
    # one guard from the wait for rest to the close-out: a Ctrl-C that comes between the
    # loop's end and the close-out (a second one, say) is counted, never raised mid-shutdown
    with _SigintGuard() as guard:
        try:
            if from_rest:
                stage = f"the {controller} move's wait for the rig to come to rest"
                wait_for_rest(rig, realtime=realtime,
                              progress=_stage(progress, f"{controller} move: waiting for rest"))
                stage = what
            if zero:
                rig.zero()
            start = rig.read()
            calm = 0

            def policy(k: int, x: np.ndarray):
                nonlocal calm
                if schedule is not None:
                    s, a = schedule
                    frac = float(a[s <= k].sum())
                    counts_ctrl.aim = start + frac * (target_arr - start)
                u = counts_ctrl.step(x)
                st = counts_ctrl.state
                settled = (np.max(np.abs(x - target_arr)) <= tol and st is not None
                           and np.max(np.abs(st[2:])) <= rate_tol)
                calm = calm + 1 if settled else 0
                if stop_when_settled and calm >= window:
                    return None
                return u

            if on_board:
                from ._onboard import run_on_board

                loop = run_on_board(rig, target=target_arr, steps=steps, tol=tol,
                                    rate_tol=rate_tol,
                                    settle_samples=window if stop_when_settled else 0,
                                    travel=_travel(travel, start), log=writer,
                                    progress=_stage(progress, f"{controller} move on the board"))
            else:
                counts_ctrl.reset()
                loop = SampleLoop(rig, log=writer, realtime=realtime, max_overruns=max_overruns,
                                  travel_limit=_travel(travel, start)).run(
                    policy, steps=steps, progress=_stage(progress, f"{controller} move"))
        except BaseException as exc:
            fault = _failed(exc, rig, writer, stage, log)
            if fault is exc:
                raise
            raise fault from exc
        if _close_out(rig, writer, what, log) or guard.hit or loop.reason == "interrupted":
            raise MoveInterrupted(f"the {controller} move was interrupted by Ctrl-C after "
                                  f"{loop.samples} samples (DAC at 0"
                                  + (f"; log: {log})" if log is not None else ")"))
    tail = "" if log is None else f"; log: {log}"
    if loop.reason not in ("done", "stopped"):
        # a stop for safety (travel limit, overruns, a watchdog trip): never judged settled
        raise RigError(f"{what} aborted at sample {loop.samples}: {loop.message}; DAC at 0{tail}")
    settled_step = settling(loop.counts, target_arr, tol=tol, rate_tol=rate_tol)
    if settled_step is not None and loop.counts.shape[0] - settled_step < window and (
        loop.reason != "stopped"
    ):
        settled_step = None  # not settled long enough before the time ran out
    lc_window = min(len(loop.counts) // 2, max(window, round(1.0 / dt)))
    limit_cycle = settled_step is None and detect_limit_cycle(loop.counts, target_arr, tol=tol,
                                                              window=lc_window)
    peak = int(np.abs(loop.commands).max()) if loop.commands.size else 0
    from ._rig_control import linear_bound_steps

    bound, source = linear_bound_steps(rig, model, target_arr - start,
                                       float(RIG_UMAX if umax is None else umax))
    return MoveResult(controller, target_arr, settled_step,
                      (loop.counts[-1] - target_arr), peak, limit_cycle, loop.reason,
                      loop.counts, loop.commands, loop.timing, float(tol),
                      None if log is None else Path(log), meta, bound, source)


# Session ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class SessionResult:
    """The whole procedure's results.

    Attributes
    ----------
    out_dir : Path
    test_run : TestRunResult
    identification : IdentificationResult
    model_path : Path
    belt_period : float
        Period of the identified model's oscillatory mode, s.
    gain : (1, 4) ndarray
        Deadbeat gain on the identified model.
    moves : dict of str to MoveResult
        ``pd``, ``deadbeat``, ``saturating`` and ``shaped``.
    report : Path
        ``report.html`` in ``out_dir``.
    notes : tuple of str
        What the operator should know: spurious test-run rows skipped, a verification
        move that aborted (say, a controller too slow for the sample period) and why.
    rig_identification : RigIdentification or None
        The nonlinearities (Coulomb friction, breakaway, backlash) from the dedicated
        test run (:func:`~deadbeat.hardware.identify_rig`); None if it failed (a note
        says why).
    rig_model_path : Path or None
        ``rig-model.json``: the model with them (the rig controller's model).
    """

    out_dir: Path
    test_run: TestRunResult
    identification: Any
    model_path: Path
    belt_period: float
    gain: np.ndarray
    moves: dict
    report: Path
    notes: tuple[str, ...]
    rig_identification: Any = None
    rig_model_path: Path | None = None

    def summary(self) -> dict[str, Any]:
        ident = self.identification
        rig = self.rig_identification
        return {
            "rig_model": None if self.rig_model_path is None else str(self.rig_model_path),
            "nonlinearities": None if rig is None else rig.summary(),
            "out_dir": str(self.out_dir),
            "test_run_log": str(self.test_run.path),
            "model": str(self.model_path),
            "belt_period": self.belt_period,
            "eigenvalues": [[float(z.real), float(z.imag)] for z in ident.eigenvalues],
            "outliers": list(ident.outliers),
            "residual_rms": np.asarray(ident.residual_rms).tolist(),
            "G": np.asarray(self.gain).tolist(),
            "moves": {k: v.summary() for k, v in self.moves.items()},
            "report": str(self.report),
            "notes": list(self.notes),
        }


def oscillation_period(model: DiscreteModel) -> float:
    """Period (s) of the discrete model's eigenvalue with the largest angle (the belt mode)."""
    ev = np.linalg.eigvals(model.A)
    z = ev[np.argmax(np.abs(np.angle(ev)))]
    ang = abs(float(np.angle(z)))
    return math.inf if ang == 0 else 2.0 * math.pi / ang * model.dt


def _plot_move(moves: dict, target, dt):
    """Motor and load positions beside each other, and the command, against time."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9.0, 6.0))
    axes = fig.subplots(2, 2, sharex=True)
    (ax_m, ax_l), (ax_u, ax_e) = axes
    for name, mv in moves.items():
        t = np.arange(mv.counts.shape[0]) * dt
        ax_m.plot(t, mv.counts[:, 0], label=name, lw=1)
        ax_l.plot(t, mv.counts[:, 1], label=name, lw=1)
        ax_u.step(np.arange(mv.commands.shape[0]) * dt, mv.commands[:, 0], where="post", lw=1,
                  label=name)
        ax_e.plot(t, mv.counts[:, 1] - target[1], label=name, lw=1)
    ax_m.axhline(target[0], color="k", lw=0.5, ls="--")
    ax_l.axhline(target[1], color="k", lw=0.5, ls="--")
    ax_e.axhline(0.0, color="k", lw=0.5, ls="--")
    ax_e.set_ylim(-50, 50)
    ax_m.set_ylabel("motor position, counts")
    ax_l.set_ylabel("load position, counts")
    ax_u.set_ylabel("command, DAC counts")
    ax_e.set_ylabel("load error, counts (+-50)")
    for ax in axes[1]:
        ax.set_xlabel("time, s")
    ax_m.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return fig


def nonlinearity_table(ident) -> tuple[list[str], list[list]]:
    """The identified nonlinearities with their standard errors (a report table)."""
    nl = ident.nonlinearities
    se = nl.uncertainty
    head = ["quantity", "increasing count", "decreasing count", "unit"]

    def pm(values, errors):
        return [f"{v:.1f} +- {e:.1f}" for v, e in zip(values, errors, strict=True)]

    rows = [["Coulomb friction", *pm(nl.coulomb, se.get("coulomb", (0, 0))), "DAC counts"],
            ["breakaway (at most)", *pm(nl.static, se.get("static", (0, 0))), "DAC counts"],
            ["backlash", f"{nl.backlash:.1f} +- {float(se.get('backlash', 0.0)):.1f}", "",
             "motor encoder counts"]]
    return head, rows


def verification_table(moves: dict, dt: float) -> tuple[list[str], list[list]]:
    """The verification moves side by side: time to settle beside the minimum-time bound.

    Columns: the controller, the time to settle (s), the linear model's minimum time
    at the command limit (samples) and the settle time in multiples of it ("x bound"),
    the final error of the motor and of the load, the peak command and whether the
    move limit-cycled.
    """
    head = ["controller", "time to settle (s)", "bound (samples)", "x bound",
            "final error motor / load (counts)", "peak command", "limit cycle"]
    rows = []
    for k, v in moves.items():
        rows.append([
            k, "-" if v.settle_time is None else f"{v.settle_time:.3f}",
            "-" if v.bound_steps is None else v.bound_steps,
            "-" if v.times_bound is None else f"{v.times_bound:.2f}",
            " / ".join(f"{e:+.0f}" for e in v.final_error), v.peak_command,
            "yes" if v.limit_cycle else "no"])
    return head, rows


def _plot_fit(log_path, model: DiscreteModel):
    from ..analysis import plot_model_against_data
    from ..models import read_log

    log = read_log(log_path)
    p = np.column_stack([log.column("motor"), log.column("load")])
    u = log.column("dac")
    X = np.column_stack([p[1:], p[1:] - p[:-1]])
    U = u[1:-1].reshape(-1, 1)
    # from the state at the second sample, as the paper's Figs. 4-7 (absolute coordinates)
    return plot_model_against_data(model, X, U, start=1)  # house style: labels with units


def _link_alive(rig: Rig) -> bool:
    """Whether the rig still answers (a move that failed for its own reasons, not the link)."""
    try:
        rig.read()
    except RigError:
        return False
    return True


def session(rig: Rig, out_dir: str | os.PathLike, *, target: Sequence[float] = (3000, 1000),
            duration: float = 3.0, umax: float = 1300.0, force: bool = False,
            realtime: bool | None = None, test_run_options: dict | None = None,
            progress=None) -> SessionResult:
    """Test runs, identification, deadbeat gains, verification moves and a report.

    The paper's test run gives the linear model of the verification moves; the
    dedicated test run (:func:`~deadbeat.hardware.identify_rig`) the friction and
    backlash (``rig-model.json``, for the rig controller of ``rig move``).

    Parameters
    ----------
    rig : Rig
    out_dir : path-like
        A new or empty folder (an existing non-empty one only with ``force``).
    target : (float, float), optional
        The verification moves' aim (the paper's Figs. 8-9: 3000 and 1000 counts).
    duration : float, optional
        Longest verification move, s.
    umax : float, optional
        The rig's real command limit (torque saturation), for the saturating controller.
    force : bool, optional
    realtime : bool, optional
    test_run_options : dict, optional
        Keyword arguments of :func:`test_run`.
    progress : callable, optional
        ``progress(done, total, what)``: ``what`` is "session I/N: " and the stage
        (test run, identification, each move, the nonlinearity test run, the
        report); ``done`` of ``total`` counts that stage's samples (1 of 1 for a
        stage without a sample loop). None: no calls.

    Returns
    -------
    SessionResult

    Raises
    ------
    FileExistsError
        ``out_dir`` is not empty and ``force`` is false.
    MoveAborted
        A verification move aborted (a safety stop, a controller too slow for the
        sample period, a rig fault): the other moves ran, the report is written
        and the exception's ``result`` holds the session; its message names each
        aborted move, its cause and its partial log.
    MoveInterrupted
        Ctrl-C (DAC at 0, the logs intact).
    RigError
        The test run failed, or the link to the rig was lost (the message names the
        move, the cause and what the shutdown did).
    """
    import warnings

    from ..analysis import Report, prepare_output_dir
    from ..models import IdentificationWarning, identify
    from ..synthesis import deadbeat_gain

    out = prepare_output_dir(out_dir, default_stem="rig-session", force=force)
    notes: list[str] = []
    kinds = ("pd", "deadbeat", "saturating", "shaped")
    stages = 4 + len(kinds)  # test run, identification, the moves, nonlinearities, report

    def stage(i: int, name: str):
        """The stage's ``progress(done, total, what)``; announced at once (0 of 1)."""
        if progress is None:
            return None
        label = f"session {i}/{stages}: "
        progress(0, 1, label + name)
        return lambda done, total, what: progress(done, total, label + what)

    run = test_run(rig, out / "test-run.csv", force=force, realtime=realtime,
                   **{"progress": stage(1, "test run"), **(test_run_options or {})})
    stage(2, "identification")
    # the rigid-body eigenvalue imposed: a short run leaves it a complex pair otherwise; the
    # fit's warnings go into the notes (and the report)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        ident = identify(run.path, robust=True, unit_eigenvalue=True, name="rig-identified")
    model = ident.model
    notes += [f"identification: {w}" for w in ident.warnings]
    if ident.outliers:
        notes.append(f"identification repaired spurious test-run rows {list(ident.outliers)}")
    model_path = model.save(out / "model.json", force=force)
    period = oscillation_period(model)
    gain = deadbeat_gain(model.A, model.B)
    moves: dict[str, MoveResult] = {}
    aborted: dict[str, str] = {}
    for i, kind in enumerate(kinds):
        try:
            moves[kind] = move(rig, model, target=target, controller=kind, duration=duration,
                               log=out / f"move-{kind}.csv", force=force, umax=umax,
                               realtime=realtime, progress=stage(3 + i, f"{kind} move"))
        except MoveInterrupted:
            raise
        except RigError as exc:
            # The DAC is at 0 and the partial log kept; the others run while the link answers.
            if not _link_alive(rig):
                raise
            aborted[kind] = str(exc)
            notes.append(str(exc))
    if not moves:
        raise MoveAborted(f"every verification move aborted: {'; '.join(notes)}", moves=aborted)
    # the nonlinearities, from their own short test run, for the rig controller: after the
    # verification moves, so that they start where the paper's procedure leaves the rig
    from ..errors import IdentificationError
    from ._rig_control import identify_rig

    rig_ident = rig_model_path = None
    try:
        rig_ident = identify_rig(rig, out / "rig-model.json", log=out / "rig-test-run.csv",
                                 umax=umax, force=force, realtime=realtime,
                                 progress=stage(stages - 1, "nonlinearity test run"))
        rig_model_path = out / "rig-model.json"
    except IdentificationError as exc:
        notes.append(f"the rig's nonlinearities could not be identified ({exc})")
    stage(stages, "report")
    dt = rig.info().dt
    rep = Report("Rig session", intro=(
        "The paper's operator workflow on this rig: an identification test run, a model by "
        "least squares (spurious samples repaired), the deadbeat gain, and verification moves."))
    rep.section("Identification")
    rep.text(f"Test run: {run.rows} samples at {dt * 1e3:g} ms (`{run.path.name}`). "
             f"Identified oscillatory mode: period {period:.4f} s. Model: `{model_path.name}`.")
    rep.table(["eigenvalue", "|z|", "angle, rad"],
              [[f"{z.real:.4f}{z.imag:+.4f}i", abs(z), float(np.angle(z))]
               for z in ident.eigenvalues])
    rep.figure(_plot_fit(run.path, model), "fit.png",
               caption="Test-run data and the identified model's prediction (Figs. 4-7).")
    if rig_ident is not None:
        rep.section("Friction and backlash")
        rep.text(f"From the dedicated test run (`rig-test-run.csv`, "
                 f"{rig_ident.linear.samples} samples fitted), in `rig-model.json` for the rig "
                 "controller (`deadbeat rig move --controller saturating --model "
                 "rig-model.json`). The saturating move below runs the linear saturating "
                 "controller: the rig controller does not yet stop closer (docs/rig-control.md).")
        rep.table(*nonlinearity_table(rig_ident))
    rep.section("Deadbeat gain")
    rep.table(["g1", "g2", "g3", "g4"], [list(np.asarray(gain.G).ravel())])
    rep.section("Verification moves")
    rep.table(*verification_table(moves, dt))
    rep.figure(_plot_move(moves, target, dt), "moves.png",
               caption="Motor and load positions and the command of each verification move "
                       "(Figs. 8-9), counts against s.")
    for note in notes:
        rep.text(f"Note: {note}.")
    report = rep.write(out, force=True)
    result = SessionResult(out, run, ident, model_path, period, np.asarray(gain.G), moves, report,
                           tuple(notes), rig_ident, rig_model_path)
    if aborted:
        raise MoveAborted(f"{'; '.join(aborted.values())}; the other moves and the report are in "
                          f"{out}", moves=aborted, result=result)
    return result
