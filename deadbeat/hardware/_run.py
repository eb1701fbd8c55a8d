"""What every rig procedure's run shares: its errors, the fault and close-out handling,
the wait for rest, the rig's metadata and limits, and the constants of the paper's rig."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import DeadbeatError, RigError
from ._loop import (
    SampleLoop,
    _SigintGuard,
    end_safely,
    with_shutdown,
)
from ._rig import Rig

__all__ = [
    "MoveAborted",
    "MoveInterrupted",
    "wait_for_rest",
    "rig_torque_limit",
    "DEFAULT_UMAX",
    "PAPER_PD_GAINS",
    "RIG_UMAX",
    "DEFAULT_TRAVEL",
    "REST_TIME",
    "REST_TIMEOUT",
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
#: The saturating controller's command limit on a host-run move when none is given: the
#: paper's rig's torque saturation (Fig. 10), DAC counts.
RIG_UMAX = 1300.0
#: Settled: every position error within this many counts. Stiction holds the rig still
#: wherever the command is below ~350 DAC counts, and the gearhead backlash is 120 counts
#: Default soft travel limit: one revolution of either pulley from the start, counts.
DEFAULT_TRAVEL = 86400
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


