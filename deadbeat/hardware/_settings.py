"""The rig procedures' settings: how a test run and a verification move run, one field each.

:class:`TestRunSettings` and :class:`MoveSettings` hold every option of
:func:`~deadbeat.hardware.test_run` and :func:`~deadbeat.hardware.move` that is not
the run's subject (the rig, the model, the target, the log): their defaults are the
paper's procedure on the paper's rig, and the ``deadbeat rig`` command takes its
defaults from them. Each checks its fields when made (:class:`~deadbeat.errors.ArgumentError`);
what depends on the rig (the number of counters, the DAC range, the torque limit) is
checked by the procedure.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .._checks import as_count, as_number, as_positive, as_vector, one_of
from ._judge import DEFAULT_RATE_TOL, DEFAULT_SETTLE_TIME, DEFAULT_TOL
from ._run import DEFAULT_TRAVEL, PAPER_PD_GAINS, RIG_UMAX

__all__ = [
    "MoveSettings",
    "TestRunSettings",
    "MOVE_CONTROLLERS",
    "CONTROLLERS",
    "MOVE_MODES",
    "SHAPERS",
    "with_options",
]

#: Controllers a move can run (synthesis's export has its own, EXPORT_CONTROLLERS).
MOVE_CONTROLLERS = ("pd", "deadbeat", "saturating", "shaped")
#: The old name of :data:`MOVE_CONTROLLERS` (``synthesis`` export's set is EXPORT_CONTROLLERS).
CONTROLLERS = MOVE_CONTROLLERS
#: The saturating controller's modes on a rig.
MOVE_MODES = ("robust", "time-optimal")
#: The input shapers of the ``shaped`` controller (:func:`deadbeat.synthesis.input_shaper`).
SHAPERS = ("zv", "zvd", "ei")
#: The test run's excitations (:mod:`deadbeat.hardware._excitation`; repeated here so
#: that the settings load without the excitation designs).
TEST_RUN_EXCITATIONS = ("override", "prbs", "chirp")


def _gains(value) -> tuple[float, float]:
    return tuple(as_vector(value, 2, "gains",
                           what="on motor position error and motor difference").tolist())


def _set(obj, name: str, value) -> None:
    object.__setattr__(obj, name, value)


@dataclass(frozen=True)
class MoveSettings:
    """How a verification move runs and is judged (:func:`~deadbeat.hardware.move`).

    Examples
    --------
    >>> from deadbeat.hardware import MoveSettings
    >>> s = MoveSettings(controller="saturating", duration=3.0)
    >>> s.tol, s.settle_time, s.umax
    (25.0, 0.25, 1300.0)
    >>> MoveSettings(tol=-1)
    Traceback (most recent call last):
    ...
    deadbeat.errors.ArgumentError: tol must be a positive number, got -1
    """

    controller: str = "pd"
    """``pd``: the paper's PD law; ``deadbeat``: ``u = sat(G e)``, the paper's deadbeat
    feedback, limited only by the DAC; ``saturating``: the saturation-aware terminal
    controller, limited to ``umax`` (with the rig's nonlinearities in the model's meta,
    from ``deadbeat rig identify``, the rig controller: friction compensation, backlash
    take-up, tracking of a shaped plan); ``shaped``: the PD law tracking a target stepped
    through an input shaper. One of :data:`MOVE_CONTROLLERS`."""
    duration: float = 10.0
    """Longest run, s."""
    tol: float = DEFAULT_TOL
    """Settled: every position error within this many counts ..."""
    rate_tol: float = DEFAULT_RATE_TOL
    """... every one-sample difference within this many counts ..."""
    settle_time: float = DEFAULT_SETTLE_TIME
    """... for this long in a row, s."""
    gains: tuple[float, float] = PAPER_PD_GAINS
    """PD gains on motor position error and motor difference (``pd`` and ``shaped``)."""
    umax: float | None = RIG_UMAX
    """Command limit of the saturating controller, DAC counts (the rig's torque
    saturation); on-board, the limit the board's controller was exported with (None:
    the model's recorded limit, as ``export-c``)."""
    shaper: str = "zv"
    """The ``shaped`` controller's input shaper, one of :data:`SHAPERS`."""
    horizon: int | None = None
    """The saturating controller's terminal horizon, samples (None:
    :func:`~deadbeat.hardware.rig_terminal_horizon`, 1.1 belt periods); for the rig
    controller its tracking law's horizon (None: three quarters of a belt period)."""
    mode: str = "robust"
    """The saturating controller's mode, one of :data:`MOVE_MODES`."""
    zero: bool = True
    """Zero the counters first (the target is then relative to the start)."""
    travel: float | Sequence[tuple[float, float]] | None = DEFAULT_TRAVEL
    """Soft travel limit: counts either side of the start, or per-counter ``(low,
    high)`` bounds; None for none."""
    realtime: bool | None = None
    """Pace the loop on the wall clock (None: as the rig asks); see :class:`SampleLoop`."""
    max_overruns: int = 5
    """Overruns in a row that stop the loop (:class:`SampleLoop`)."""
    stop_when_settled: bool = True
    """End the run once settled for ``settle_time``."""
    from_rest: bool = True
    """First hold 0 until the rig is at rest (:func:`~deadbeat.hardware.wait_for_rest`),
    so that the move starts from rest as the paper's Figs. 8-9 did."""
    on_board: bool = False
    """Run the board's own controller in its sample interrupt (protocol version 3)
    instead of the host's: ``controller`` (deadbeat or saturating), the model, ``umax``
    and ``mode`` must be those the board was exported with (their hash is checked)."""

    def __post_init__(self):
        one_of(self.controller, MOVE_CONTROLLERS, "controller")
        _set(self, "duration", as_positive(self.duration, "duration"))
        _set(self, "tol", as_positive(self.tol, "tol"))
        _set(self, "rate_tol", as_positive(self.rate_tol, "rate_tol"))
        _set(self, "settle_time", as_number(self.settle_time, "settle_time", low=0.0))
        _set(self, "gains", _gains(self.gains))
        if self.umax is not None and not self.on_board:  # on-board: board_umax checks it
            _set(self, "umax", as_positive(self.umax, "umax"))
        one_of(self.shaper, SHAPERS, "shaper")
        if self.horizon is not None:
            _set(self, "horizon", as_count(self.horizon, "horizon"))
        one_of(self.mode, MOVE_MODES, "mode")
        if self.travel is not None and np.isscalar(self.travel):
            _set(self, "travel", as_positive(self.travel, "travel"))
        _set(self, "max_overruns", as_count(self.max_overruns, "max_overruns"))


@dataclass(frozen=True)
class TestRunSettings:
    """How an identification test run excites the rig (:func:`~deadbeat.hardware.test_run`).

    The defaults are the paper's run (EXPERIMENTS, "The Identification Step").

    Examples
    --------
    >>> from deadbeat.hardware import TestRunSettings
    >>> s = TestRunSettings()
    >>> s.samples, s.premove, s.override, s.override_steps, s.gains, s.target
    (41, -448, 448, 6, (0.5, 3.0), (9000.0, 3000.0))
    """

    __test__ = False  # not a pytest test class

    excitation: str = "override"
    """``override``: the paper's pre-move, override steps and PD law; ``prbs`` or
    ``chirp``: a one-directional PRBS or chirp on a slow speed loop
    (:mod:`deadbeat.hardware._excitation`)."""
    premove: int = -448
    """``override``: command held before the logged samples, DAC counts, so that the
    run starts with a velocity (the paper: -448 for about 10 s)."""
    premove_time: float = 10.0
    """How long, s (0: start at rest)."""
    override: int = 448
    """Command of the first ``override_steps`` logged samples (the paper: +448 for 6):
    without it the PD law drives the input throughout and ``A``, ``B`` cannot be told
    apart."""
    override_steps: int = 6
    """How many logged samples the override lasts."""
    gains: tuple[float, float] = PAPER_PD_GAINS
    """PD gains on motor position error and motor difference."""
    target: tuple[float, ...] = (9000.0, 3000.0)
    """The PD law's aim point, counts."""
    samples: int = 41
    """``override``: logged samples (the paper: 41 at 5 ms)."""
    duration: float | None = None
    """Logged time, s: ``prbs`` and ``chirp`` (None: 2 s); for ``override`` it sets
    ``samples``."""
    umax: float | None = None
    """The rig's torque limit, DAC counts: no command beyond it (None:
    :func:`~deadbeat.hardware.rig_torque_limit`); recorded as the log's ``umax``."""
    travel: float = DEFAULT_TRAVEL
    """Counts either side of the start the counters may move (designed runs choose
    their cruise speed to stay within it, and stop if not)."""
    assess: bool = True
    """Identify the log (robust mode) and report the belt mode's period and damping
    with their standard errors."""
    realtime: bool | None = None
    """Pace the loop on the wall clock (None: as the rig asks)."""
    max_overruns: int = 5
    """Overruns in a row that stop the loop."""

    def __post_init__(self):
        one_of(self.excitation, TEST_RUN_EXCITATIONS, "excitation")
        if self.excitation == "override":
            _set(self, "samples", as_count(self.samples, "samples", minimum=2))
        _set(self, "override_steps", as_count(self.override_steps, "override_steps", minimum=0))
        _set(self, "premove_time", as_number(self.premove_time, "premove_time", low=0.0))
        _set(self, "gains", _gains(self.gains))
        _set(self, "target", tuple(as_vector(self.target, np.size(self.target), "target",
                                             what="counts").tolist()))
        if self.duration is not None:
            _set(self, "duration", as_positive(self.duration, "duration"))
        if self.umax is not None:
            _set(self, "umax", as_positive(self.umax, "umax"))
        _set(self, "travel", as_positive(self.travel, "travel"))
        _set(self, "max_overruns", as_count(self.max_overruns, "max_overruns"))


def with_options(kind: type, settings, options: dict):
    """``settings`` (default ``kind()``) with the keyword ``options`` replacing its fields:
    the procedures' old keyword form. An unknown keyword is a TypeError, as Python's."""
    base = kind() if settings is None else settings
    if not isinstance(base, kind):
        raise TypeError(f"settings must be a {kind.__name__}, got {type(settings).__name__}")
    if not options:
        return base
    names = {f.name for f in dataclasses.fields(kind)}
    unknown = sorted(set(options) - names)
    if unknown:
        raise TypeError(f"unexpected keyword argument{'s' if len(unknown) > 1 else ''} "
                        f"{', '.join(repr(u) for u in unknown)} (the {kind.__name__} fields "
                        f"are {', '.join(sorted(names))})")
    return dataclasses.replace(base, **options)
