"""The verification move: a rig moved to a target under one controller, and judged."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .._checks import as_vector
from ..errors import ArgumentError, RigError
from ._judge import judge_move
from ._loop import (
    LOG_COLUMNS,
    SampleLoop,
    TimingStats,
    _SigintGuard,
)
from ._move_controllers import _check_on_board, move_controller
from ._rig import Rig
from ._run import (
    RIG_UMAX,
    MoveInterrupted,
    _close_out,
    _failed,
    _rig_meta,
    _stage,
    _travel,
    wait_for_rest,
)
from ._settings import MoveSettings, with_options

if TYPE_CHECKING:
    from ..models import DiscreteModel

__all__ = [
    "MoveResult",
    "move",
]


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


def move(rig: Rig, model: DiscreteModel | None, *, target: Sequence[float],
         settings: MoveSettings | None = None, log: str | os.PathLike | None = None,
         force: bool = False, progress=None, **options) -> MoveResult:
    """Move to ``target`` under one of :data:`MOVE_CONTROLLERS` and judge the result.

    Parameters
    ----------
    rig : Rig
    model : DiscreteModel or None
        The rig's model in counts (4 states ``[motor, load, motor_diff, load_diff]``,
        DAC input), e.g. identified from a test run; not needed for ``pd``.
    target : (float, float)
        Aim point in counts, from the counters' zero (``zero=True``: the start).
    settings : MoveSettings, optional
        The controller, its options, how long, how the move is judged (default:
        :class:`MoveSettings`, the PD law for 10 s).
    log : path-like, optional
        Log every sample there.
    force : bool, optional
        Overwrite ``log``.
    progress : callable, optional
        ``progress(done, total, what)``: samples done of at most ``total`` in the
        stage ``what`` ("pd move: waiting for rest", "pd move"), at most every
        :data:`~deadbeat.hardware._loop.PROGRESS_INTERVAL` s (None: no calls).
    **options
        Fields of :class:`MoveSettings` by keyword (``controller="deadbeat"``,
        ``duration=3.0``), replacing those of ``settings``.

    Returns
    -------
    MoveResult

    Raises
    ------
    ArgumentError
        A bad option (checked before the rig moves): an unknown ``controller``,
        ``mode`` or ``shaper``; a ``target`` that is not one finite count per counter
        (on-board: not whole counts); a ``duration``, ``tol``, ``rate_tol``, ``travel``
        or ``umax`` that is not positive, a negative ``settle_time``, a ``horizon``
        below 1; no model for a controller that needs one, or one that does not fit
        the rig (not 4 states and 1 input, another sample time); on-board, a
        controller the board cannot run; for the release controller's plan, a target
        the rig cannot hold at rest (after the wait for rest, before any command).
    RigError
        On-board, a board that runs no controller or another one than ``model`` and
        the options say (a stale firmware); or the move aborted: "the CONTROLLER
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

    s = with_options(MoveSettings, settings, options)  # checks its fields
    controller, duration, tol, rate_tol = s.controller, s.duration, s.tol, s.rate_tol
    settle_time, umax, travel, on_board = s.settle_time, s.umax, s.travel, s.on_board
    realtime, max_overruns = s.realtime, s.max_overruns
    info = rig.info()
    dt = info.dt
    target_arr = as_vector(target, len(info.counter_channels), "target",
                           what="counts, one per counter")
    if on_board:
        schedule, ctrl_meta = None, _check_on_board(rig, model, controller, umax, s.mode,
                                                    target_arr)
        counts_ctrl = None
    else:
        law = move_controller(controller, model).build(model, s, dt)
        ctrl, schedule, ctrl_meta = law.controller, law.schedule, law.meta
        counts_ctrl = CountsController(ctrl, target=target_arr,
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
            if s.from_rest:
                stage = f"the {controller} move's wait for the rig to come to rest"
                wait_for_rest(rig, realtime=realtime,
                              progress=_stage(progress, f"{controller} move: waiting for rest"))
                stage = what
            if s.zero:
                rig.zero()
            start = rig.read()
            calm = 0

            def policy(k: int, x: np.ndarray):
                nonlocal calm
                if schedule is not None:
                    at, amps = schedule
                    frac = float(amps[at <= k].sum())
                    counts_ctrl.target = start + frac * (target_arr - start)
                u = counts_ctrl.step(x)
                st = counts_ctrl.state
                settled = (np.max(np.abs(x - target_arr)) <= tol and st is not None
                           and np.max(np.abs(st[2:])) <= rate_tol)
                calm = calm + 1 if settled else 0
                # a controller still moving the rig where the judge cannot see it (a coast
                # to its end, slower than the rate tolerance) keeps the loop going
                if s.stop_when_settled and calm >= window and not getattr(ctrl, "coasting",
                                                                           False):
                    return None
                return u

            if on_board:
                from ._onboard import run_on_board

                loop = run_on_board(rig, target=target_arr, steps=steps, tol=tol,
                                    rate_tol=rate_tol,
                                    settle_samples=window if s.stop_when_settled else 0,
                                    travel=_travel(travel, start), log=writer,
                                    progress=_stage(progress, f"{controller} move on the board"))
            else:
                counts_ctrl.reset()
                prepare = getattr(ctrl, "prepare", None)
                if prepare is not None:
                    # a controller that plans the move from its start does it here, before
                    # the sample loop's clock starts (the rig is at rest, DAC at 0)
                    stage = f"the {controller} move's plan"
                    prepare(np.r_[start - target_arr, 0.0, 0.0])
                    meta["plan"] = ctrl.plan_summary()
                    stage = what
                loop = SampleLoop(rig, log=writer, realtime=realtime, max_overruns=max_overruns,
                                  travel_limit=_travel(travel, start)).run(
                    policy, steps=steps, progress=_stage(progress, f"{controller} move"))
        except BaseException as exc:
            fault = _failed(exc, rig, writer, stage, log)
            if fault is exc or isinstance(exc, ArgumentError):
                raise  # (a plan's refusal of the target: before the rig moved, DAC at 0)
            raise fault from exc
        if _close_out(rig, writer, what, log) or guard.hit or loop.reason == "interrupted":
            raise MoveInterrupted(f"the {controller} move was interrupted by Ctrl-C after "
                                  f"{loop.samples} samples (DAC at 0"
                                  + (f"; log: {log})" if log is not None else ")"))
    tail = "" if log is None else f"; log: {log}"
    if loop.reason not in ("done", "stopped"):
        # a stop for safety (travel limit, overruns, a watchdog trip): never judged settled
        raise RigError(f"{what} aborted at sample {loop.samples}: {loop.message}; DAC at 0{tail}")
    settled_step, limit_cycle = judge_move(loop.counts, target_arr, tol=tol, rate_tol=rate_tol,
                                           hold=window, reason=loop.reason, dt=dt)
    peak = int(np.abs(loop.commands).max()) if loop.commands.size else 0
    from ._rig_control import linear_bound_steps

    bound, source = linear_bound_steps(rig, model, target_arr - start,
                                       float(RIG_UMAX if umax is None else umax))
    return MoveResult(controller, target_arr, settled_step,
                      (loop.counts[-1] - target_arr), peak, limit_cycle, loop.reason,
                      loop.counts, loop.commands, loop.timing, float(tol),
                      None if log is None else Path(log), meta, bound, source)


