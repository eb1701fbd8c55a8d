"""The on-board move (protocol version 3): the board runs the exported controller itself.

The host arms a move (ARM: the target, the longest run, the settling rule, the
travel limit); the board runs the controller in its sample interrupt at every tick
and streams each sample back (SAMPLE: counts latched at the tick, the command it
then holds); the host logs the samples as they come, acknowledges them (ACK, which
also keeps the board's watchdog fed and asks again for a sample lost on the line),
and judges the move exactly as a host-run one. :func:`run_on_board` is the host's
half and returns the same :class:`~deadbeat.hardware.LoopResult` as
:class:`~deadbeat.hardware.SampleLoop`.

Which controller a board runs is said by a 64-bit hash of the exported parameters
(:func:`controller_fingerprint`: the model's A, B and sample time, the controller,
its limit and mode, the DAC range) in the version-3 HELLO reply; the host computes
the hash it expects from its own model and options and refuses a board that runs
another (a stale firmware image). :func:`board_controller` is the Python controller
the exported C computes, which the emulator runs on-board and benchmarks compare
against.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..errors import ArgumentError, RigError
from ._loop import (
    PROGRESS_INTERVAL,
    LoopResult,
    _SigintGuard,
    end_safely,
    timing_stats,
    who_stops,
    with_shutdown,
)

if TYPE_CHECKING:
    from ..models import DiscreteModel

__all__ = [
    "BOARD_CONTROLLERS",
    "FINGERPRINT_FORMAT",
    "OnBoardSample",
    "OnBoardController",
    "END_REASONS",
    "board_controller",
    "board_umax",
    "controller_description",
    "controller_fingerprint",
    "run_on_board",
]

#: The controllers an on-board move runs (feedback laws with a rig step).
BOARD_CONTROLLERS = ("deadbeat", "saturating")
#: Tag of the hashed description; a change of what is hashed changes it.
FINGERPRINT_FORMAT = "deadbeat.board-controller/1"
#: SAMPLE end codes (docs/rig-protocol.md) -> the loop's reason.
END_REASONS = {1: "stopped", 2: "done", 3: "travel-limit", 4: "watchdog", 5: "interrupted",
               6: "controller", 7: "overrun"}
#: The host acknowledges at least every this many samples ...
ACK_EVERY = 8
#: ... or this often, s (well inside the shortest watchdog the board arms, 100 ms).
ACK_INTERVAL = 0.02
#: Waits of (timeout + one period) without a new sample before the host gives up.
STREAM_RETRIES = 3


def board_umax(model: DiscreteModel, umax) -> np.ndarray | None:
    """The command limit an export uses: ``umax`` as given, else the model's recorded one.

    ``inf`` for every input means no limit (None), as ``export-c --umax none``.

    Raises
    ------
    ModelError
        The model's recorded limit is malformed.
    ArgumentError
        ``umax`` is not one positive number or one per input (or ``inf`` for all).

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> m = load_model("experiment")
    >>> board_umax(m, None).tolist(), board_umax(m, 900).tolist(), board_umax(m, float("inf"))
    ([1300.0], [900.0], None)
    """
    from .._checks import as_limits

    if umax is None:
        return model.recorded_limits()
    return as_limits(umax, model.m, "umax", infinite="all")


def _parameters(model: DiscreteModel, controller: str, umax, mode, dac_range) -> dict:
    if controller not in BOARD_CONTROLLERS:
        raise ArgumentError(f"an on-board controller is one of {', '.join(BOARD_CONTROLLERS)}, got "
                            f"'{controller}'")
    limit = None if umax is None else [float(v) for v in np.atleast_1d(umax)]
    return {
        "format": FINGERPRINT_FORMAT,
        "controller": controller,
        "A": np.asarray(model.A, dtype=float).tolist(),
        "B": np.asarray(model.B, dtype=float).tolist(),
        "dt": float(model.dt),
        "umax": limit,
        "mode": mode if controller == "saturating" else None,
        "dac_range": [int(dac_range[0]), int(dac_range[1])],
    }


def controller_fingerprint(model: DiscreteModel, *, controller: str, umax=None,
                           mode: str | None = "robust",
                           dac_range: tuple[int, int] = (-2048, 2047)) -> int:
    """The 64-bit hash of an exported controller's parameters (never 0).

    The first 8 bytes of the SHA-256 of a canonical JSON text of the model's A, B and
    sample time (every float exactly), the controller, its limit ``umax`` (None: not
    limited), the saturating controller's ``mode`` and the DAC range. The export
    writes it into the firmware; a host computes it from the model and options it
    would export with.

    Raises
    ------
    RigError
        A controller that does not run on a board.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> m = load_model("experiment")
    >>> a = controller_fingerprint(m, controller="deadbeat", umax=[1300.0])
    >>> a == controller_fingerprint(m, controller="deadbeat", umax=[1300.0]), a != \\
    ...     controller_fingerprint(m, controller="deadbeat", umax=[1000.0])
    (True, True)
    """
    text = json.dumps(_parameters(model, controller, umax, mode, dac_range), sort_keys=True,
                      separators=(",", ":"))
    value = int.from_bytes(hashlib.sha256(text.encode("ascii")).digest()[:8], "big")
    return value or 1


def controller_description(model: DiscreteModel, *, controller: str, umax=None,
                           mode: str | None = "robust") -> str:
    """The controller in a few words, as a board's name says it.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> controller_description(load_model("experiment"), controller="deadbeat", umax=[1300.0])
    'deadbeat on experiment, |u| <= 1300, dt 5 ms'
    """
    lim = "not limited" if umax is None else "|u| <= " + ",".join(
        f"{v:g}" for v in np.atleast_1d(umax))
    what = f"saturating ({mode})" if controller == "saturating" else controller
    return f"{what} on {model.name}, {lim}, dt {model.dt * 1e3:g} ms"


def board_controller(model: DiscreteModel, *, controller: str, umax=None,
                     mode: str = "robust"):
    """The Python controller that the exported C of ``controller`` computes.

    ``deadbeat``: ``LinearFeedback(deadbeat_gain(A, B).G, umax=umax)``; ``saturating``:
    ``SaturatingController(model, umax=umax, mode=mode)``, as ``export_c`` builds them.

    Raises
    ------
    RigError
        A controller that does not run on a board, or a saturating one without umax.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> c = board_controller(load_model("experiment"), controller="deadbeat", umax=[1300.0])
    >>> c.make_step([-3000.0, -1000.0, 0.0, 0.0]).tolist()   # saturated at the limit
    [-1300.0]
    """
    from ..synthesis import LinearFeedback, SaturatingController, deadbeat_gain

    if controller == "deadbeat":
        return LinearFeedback(deadbeat_gain(model.A, model.B).G, umax=umax)
    if controller == "saturating":
        if umax is None:
            raise ArgumentError("the saturating controller needs umax")
        return SaturatingController(model, umax=umax, mode=mode)
    raise ArgumentError(f"an on-board controller is one of {', '.join(BOARD_CONTROLLERS)}, got "
                        f"'{controller}'")


class OnBoardController:
    """The controller a board runs on-board, as the emulator runs it.

    Parameters
    ----------
    model : DiscreteModel
    controller : {"deadbeat", "saturating"}
    umax : float or array_like, optional
        Default: the model's recorded limit (as ``export-c``).
    mode : {"robust", "time-optimal"}, optional
    dac_range : (int, int), optional

    Attributes
    ----------
    hash : int
        :func:`controller_fingerprint` of these parameters.
    description : str
    dt : float
        The sample period it was designed for, s.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> board = OnBoardController(load_model("experiment"), controller="deadbeat")
    >>> board.umax.tolist(), board.begin([3000, 1000]).step([0, 0]).tolist()
    ([1300.0], [-1300])
    """

    def __init__(self, model: DiscreteModel, *, controller: str, umax=None,
                 mode: str = "robust", dac_range: tuple[int, int] = (-2048, 2047)):
        self.model = model
        self.kind = controller
        self.umax = board_umax(model, umax)
        self.mode = mode
        self.dac_range = (int(dac_range[0]), int(dac_range[1]))
        self.hash = controller_fingerprint(model, controller=controller, umax=self.umax,
                                           mode=mode, dac_range=self.dac_range)
        self.description = controller_description(model, controller=controller, umax=self.umax,
                                                  mode=mode)
        self.dt = float(model.dt)
        self._controller = board_controller(model, controller=controller, umax=self.umax,
                                            mode=mode)

    def begin(self, target):
        """A fresh counts-in, DAC-out controller aimed at ``target`` (the rig step's reset)."""
        from ..synthesis import CountsController

        ctrl = CountsController(self._controller, target=[float(t) for t in target],
                                dac_range=self.dac_range)
        ctrl.reset()
        return ctrl


@dataclass(frozen=True)
class OnBoardSample:
    """One sample of an on-board move as the board streamed it.

    Attributes
    ----------
    sample : int
        ``k``, from 0.
    tick : int
        The board's tick at which the counts were latched.
    status : int
        Status bits since the previous sample.
    end : int
        0 while the move runs; else why it ended (:data:`END_REASONS`), and the
        command is the 0 the board now holds.
    detail : int
        For a travel limit the counter, for a controller failure its return code.
    counts : (n,) int ndarray
        Unwrapped counts (as :meth:`SerialRig.read` gives them).
    command : (m,) int ndarray
        The command the board applied from this sample on.
    """

    sample: int
    tick: int
    status: int
    end: int
    detail: int
    counts: np.ndarray
    command: np.ndarray


def run_on_board(rig, *, target: Sequence[float], steps: int, tol: float, rate_tol: float,
                 settle_samples: int, travel=None, log=None,
                 handle_sigint: bool = True, progress=None) -> LoopResult:
    """Arm an on-board move on ``rig``, log its samples as they stream in, return its result.

    Parameters
    ----------
    rig : SerialRig
        A board that speaks protocol version 3 and runs a controller.
    target : sequence of float
        Whole counts, one per counter.
    steps : int
        The longest run, samples (as :meth:`SampleLoop.run`'s ``steps``).
    tol, rate_tol : float
        Settled: every position within ``tol`` counts of the target and every
        one-sample difference within ``rate_tol``, ...
    settle_samples : int
        ... for this many samples in a row, and the board stops the move (0: run
        ``steps``).
    travel : sequence of (low, high), optional
        Soft limits per counter; outside them the board commands 0 and stops.
    log : LogWriter, optional
        Every sample is appended (and flushed) as it arrives, in the columns of
        :data:`LOG_COLUMNS`; the last row holds the command 0 the board ended with.
    handle_sigint : bool, optional
        Ctrl-C sends SAFE (the board stops, DAC at 0) and ends with ``"interrupted"``.
    progress : callable, optional
        ``progress(done, total)`` after a batch of samples, as :meth:`SampleLoop.run`'s.

    Returns
    -------
    LoopResult
        Its reasons are the sample loop's: ``"stopped"`` (settled), ``"done"``,
        ``"travel-limit"``, ``"watchdog"``, ``"overrun"`` (the host fell behind the
        stream), ``"interrupted"``.

    Raises
    ------
    RigError
        The board refused the move, the link failed, samples were lost for good, or
        the controller's step failed; after commanding 0, the message says at which
        sample and what the shutdown did.
    """
    info = rig.info()
    dt = info.dt
    n_dac = len(info.dac_channels)
    counts: list[np.ndarray] = []
    commands: list[np.ndarray] = []
    times: list[float] = []
    periods: list[float] = []
    late: list[bool] = []
    reason, message = "done", f"ran {steps} samples"
    guard = _SigintGuard(handle_sigint)
    k = 0
    first_tick = prev_tick = None
    next_report = -math.inf
    with guard:
        try:
            rig.arm(target, max_samples=steps, tol=tol, rate_tol=rate_tol,
                    settle_samples=settle_samples, travel=travel)
            safe_sent = False
            misses = 0
            ended = None
            while ended is None:
                if guard.hit and not safe_sent:
                    rig.safe()  # the board stops the move and sends its last sample first
                    safe_sent = True
                batch = rig.receive_samples(rig.timeout + dt)
                if not batch:
                    misses += 1
                    if misses > STREAM_RETRIES:
                        raise RigError(
                            f"no sample of the on-board move from the rig at {rig.url} for "
                            f"{misses * (rig.timeout + dt) * 1e3:.0f} ms (expected sample {k})")
                    continue
                misses = 0
                for s in batch:
                    k = s.sample
                    first_tick = s.tick if first_tick is None else first_tick
                    period = math.nan if prev_tick is None else (s.tick - prev_tick) * dt
                    is_late = prev_tick is not None and s.tick - prev_tick > 1
                    prev_tick = s.tick
                    counts.append(s.counts)
                    times.append((s.tick - first_tick) * dt)
                    periods.append(period)
                    late.append(is_late)
                    if log is not None:
                        log.append([k, round(times[-1], 6), *[int(v) for v in s.counts],
                                    *[int(v) for v in s.command],
                                    period if math.isnan(period) else round(period, 6),
                                    int(is_late)])
                    if s.end:
                        ended = s
                        break
                    commands.append(s.command)
                if progress is not None and (now := time.perf_counter()) >= next_report:
                    next_report = now + PROGRESS_INTERVAL
                    progress(len(commands), steps)
            reason = END_REASONS.get(ended.end, "stopped")
            message = _end_message(ended, info, steps, travel, safe_sent, rig)
            if reason == "controller":
                raise RigError(message)
            if reason == "interrupted" and not safe_sent:
                reason = "stopped"  # a SAFE from elsewhere: the move was stopped, not by us
        except RigError as exc:
            raise with_shutdown(RigError(f"at sample {k}: {exc}"), rig) from exc
        except BaseException as exc:
            with_shutdown(exc, rig)
            raise
        end_safely(rig)
    if progress is not None:
        progress(len(commands), steps)
    c = np.array(counts, dtype=np.int64).reshape(len(counts), -1)
    u = np.array(commands, dtype=np.int64).reshape(len(commands), n_dac)
    p = np.array(periods)
    lt = np.array(late, dtype=bool)
    return LoopResult(reason, c, u, np.array(times), p, lt,
                      timing_stats(p, lt, dt, paced=info.clocked), message)


def _end_message(s: OnBoardSample, info, steps, travel, safe_sent, rig) -> str:
    k = s.sample
    if s.end == 1:
        return f"the board stopped the move at sample {k}: settled"
    if s.end == 2:
        return f"ran {steps} samples"
    if s.end == 3:
        i = s.detail if s.detail < len(info.counter_channels) else 0
        lo, hi = (travel[i] if travel is not None else (math.nan, math.nan))
        return (f"counter '{info.counter_channels[i]}' at {int(s.counts[i])} counts left the "
                f"soft travel limit {lo:g}..{hi:g}")
    if s.end == 4:
        watchdog = info.watchdog
        limit = f", longer than its {watchdog:g} s watchdog" if watchdog else ""
        return (f"the board's watchdog commanded 0 before sample {k}: the host was silent"
                f"{limit} (a paused process or an overloaded machine), so the on-board move "
                "stopped and is not the one asked for")
    if s.end == 5:
        return "interrupted by Ctrl-C" if safe_sent else f"stopped by SAFE at sample {k}"
    if s.end == 6:
        return (f"the on-board controller failed at sample {k} (its rig step returned "
                f"{s.detail}); the board commanded 0")
    if s.end == 7:
        return (f"the host fell behind the board's stream at sample {k} (it acknowledged too "
                "few samples to be sent them again), so the board stopped the move")
    return f"the move ended at sample {k} (end code {s.end}); {who_stops(rig)}"
