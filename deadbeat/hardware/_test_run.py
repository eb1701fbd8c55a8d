"""The identification test run (the paper's, or a designed one) and its log."""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._checks import as_vector
from ..errors import ArgumentError, RigError
from ._loop import (
    LOG_COLUMNS,
    LoopResult,
    SampleLoop,
)
from ._rig import Rig
from ._run import (
    MoveInterrupted,
    _close_out,
    _failed,
    _rig_meta,
    _stage,
    rig_torque_limit,
    wait_for_rest,
)
from ._settings import TestRunSettings, with_options

__all__ = [
    "TestRunResult",
    "test_run",
]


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


def test_run(rig: Rig, path: str | os.PathLike, settings: TestRunSettings | None = None, *,
             force: bool = False, progress=None, **options) -> TestRunResult:
    """Run an identification test and log it: the paper's, or a designed one.

    Parameters
    ----------
    rig : Rig
    path : path-like
        The log file (not overwritten unless ``force``).
    settings : TestRunSettings, optional
        The excitation, its commands and limits (default: the paper's run).
    force : bool, optional
        Overwrite ``path``.
    progress : callable, optional
        ``progress(done, total, what)``: samples done of at most ``total`` in the
        stage ``what`` ("test run: pre-move", "test run"), at most every
        :data:`~deadbeat.hardware._loop.PROGRESS_INTERVAL` s (None: no calls).
    **options
        Fields of :class:`TestRunSettings` by keyword (``samples=41``), replacing
        those of ``settings``.

    Returns
    -------
    TestRunResult

    Raises
    ------
    ArgumentError
        A bad option: fewer than 2 ``samples``, a negative ``override_steps`` or
        ``premove_time``, a command outside the DAC range or beyond ``umax``, a
        ``target`` of the wrong length, an unknown ``excitation``, or a ``duration``,
        ``umax`` or ``travel`` that is not a positive number (checked before the rig
        moves).
    RigError
        The run aborted (the rig failed or left the travel limit): "the test run
        aborted at sample K: " the cause (the rig's fault first), what commanding 0
        did, and the log, which keeps every sample taken.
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
    from ._excitation import OneWayExcitation, design_excitation

    s = with_options(TestRunSettings, settings, options)  # checks its fields
    excitation, premove, premove_time, override = (s.excitation, s.premove, s.premove_time,
                                                   s.override)
    override_steps, gains, samples, duration = s.override_steps, s.gains, s.samples, s.duration
    realtime, max_overruns, travel = s.realtime, s.max_overruns, s.travel
    info = rig.info()
    limit = rig_torque_limit(rig) if s.umax is None else s.umax
    one_way = excitation != "override"
    target = as_vector(s.target, len(info.counter_channels), "target",
                       what="counts, one per counter").tolist()
    if duration is not None:
        if not one_way:
            samples = max(2, int(round(duration / info.dt)) + 1)
    design = design_excitation(excitation, dt=info.dt, duration=2.0 if duration is None
                               else duration, umax=limit, travel=travel)
    if one_way:
        samples = design.samples
    else:
        design = dataclasses.replace(design, samples=int(samples))
    for name, v in (("premove", premove), ("override", override)):
        if not info.dac_min <= int(v) <= info.dac_max:
            raise ArgumentError(f"{name} must lie in {info.dac_min}..{info.dac_max}, got {v}")
        if not one_way and abs(int(v)) > limit:
            raise ArgumentError(f"{name} {v} is beyond the rig's torque limit {limit:g}")
    lo, hi = max(info.dac_min, -math.floor(limit)), min(info.dac_max, math.floor(limit))
    pd = CountsController(LinearFeedback([[gains[0], 0.0, gains[1], 0.0]]), target=target,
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
    if s.assess:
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

