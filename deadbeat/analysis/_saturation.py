"""Closed-loop runs under actuator saturation: settling, limit cycles, their period.

Two ways to run a loop, both in error coordinates ``e = x - x_target`` and both
returning a :class:`SaturationRun`:

- :func:`simulate_closed_loop` runs any :class:`deadbeat.synthesis.Controller`
  step by step (``reset()``, then ``make_step(e)``), on the design model or on
  another ``plant`` (model error);
- :func:`saturated_deadbeat` is the fast path for the paper's loop
  ``u = sat(G e)`` (eq. 21), vectorized so that many levels, initial errors or
  plants run at once (the onset search and the robustness study use it).

A run is classified from its states, not from "did not settle in K steps", by the
package's one definition (:func:`deadbeat._linear.classify_tail`):

``settled``
    every state stays within ``tol`` from ``settled_step`` to the end;
``limit-cycle``
    a sustained oscillation: the saturation pattern repeats with a period
    ``P`` (exact), or the zero crossings of the tail's dominant component give
    a period estimate, the per-period amplitude neither decays nor grows
    (by more than 2% per period), and the swing leaves the settling band;
``diverging`` / ``decaying``
    the tail grows / shrinks (oscillating or not) without settling;
``offset``
    the error stays at a constant nonzero value;
``undecided``
    none of these over the run (run longer).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .._checks import as_count, as_gain, as_limits, as_positive, as_vector, renamed
from .._linear import (
    SETTLE_FRACTION,
    classify_tail,
    default_settle_tol,
    run_feedback,
    run_saturated,
    settled_steps,
)
from .._repr import short_repr
from ..errors import ArgumentError, ModelError
from ..models import DiscreteModel

__all__ = [
    "SaturationRun",
    "simulate_closed_loop",
    "saturated_deadbeat",
    "DEFAULT_TOL_FRACTION",
    "DEFAULT_STEPS",
    "MAX_STEPS",
    "MAX_TRAJECTORY_BYTES",
]

#: Default settling tolerance, as a fraction of the largest initial error component
#: (``tol = 1e-3 * max|e0_i|``; 0.03 counts for the paper's 30-count move): the
#: shared :data:`deadbeat._linear.SETTLE_FRACTION`.
DEFAULT_TOL_FRACTION = SETTLE_FRACTION
#: Default run length. The tail (second half) then holds 16 periods of the paper's
#: 31-sample oscillation, enough to tell a trend of 2% per period from the +-7%
#: period-to-period fluctuation of its quasi-periodic amplitude.
DEFAULT_STEPS = 1000
#: Longest run: a thousand times the default, some ten seconds of simulation at n = 4
#: (1e6 steps measured at 10.8 s); 1e9 steps would need 30 GB for the trajectory.
MAX_STEPS = 1_000_000
#: Largest memory the trajectories of one simulation (or one batch) may take: the
#: states, the requested and applied commands, in doubles. Checked before any work.
MAX_TRAJECTORY_BYTES = 2**30
#: A command within this fraction of its limit counts as saturated (general controllers).
SATURATION_RTOL = 1e-9
#: Relative difference of two sample times that still counts as the same one.
DT_RTOL = 1e-9
#: Steps between two progress reports of a step-by-step run (a call costs ~1 us; a
#: saturating step ~50 us, so a report every 50 steps is ~400 a second at most).
PROGRESS_EVERY = 50


@dataclass(frozen=True, eq=False)
class SaturationRun:
    """One closed-loop run and what a user asks of it next.

    Attributes
    ----------
    states : (K+1, n) ndarray
        Errors ``e(0) .. e(K)``.
    commands : (K, m) ndarray
        Commands applied (after saturation).
    settled_step : int or None
        First step from which every ``|e_i|`` stays within ``tol`` to the end
        of the run (None: not settled).
    limit_cycle : bool
        A sustained oscillation (see the module docstring).
    period_samples, period_s : float or None
        Its period in samples (exact integer when the saturation pattern
        repeats, otherwise a zero-crossing estimate) and in seconds.
    amplitude : (n,) ndarray or None
        Peak ``|e_i|`` of each state over the oscillating tail.
    command_amplitude : (m,) ndarray or None
        Peak requested command over the oscillating tail (``|G e|`` for the
        linear-feedback path, so ``command_amplitude / umax`` is the paper's
        "``g^T x`` swings to about 730 S"; applied command otherwise).
    peak_command : float
        Largest command magnitude over the run: requested (before saturation)
        for :func:`saturated_deadbeat`, returned by the controller otherwise.
    statuses : tuple of str
        Per-step controller status.
    tol : float
        The settling tolerance used.
    outcome : str
        ``"settled"``, ``"limit-cycle"``, ``"diverging"``, ``"decaying"``, ``"offset"``
        or ``"undecided"``.
    dt : float
        Sample time in seconds.
    umax : (m,) ndarray or None
        Saturation levels (None: none; ``inf``: an input without a limit).
    saturated : (K, m) ndarray of int
        ``+1``/``-1`` where a command sat at its upper/lower limit, else 0.
    state_names, input_names : tuple of str
        The model's names (for tables and figures).
    state_units, input_units : tuple of str
        The model's units (``DiscreteModel.state_units``; "" where unknown).
    time_unit : str
        The unit of ``dt`` (``"s"``, or a normalized time unit).
    """

    states: np.ndarray
    commands: np.ndarray
    settled_step: int | None
    limit_cycle: bool
    period_samples: float | None
    period_s: float | None
    amplitude: np.ndarray | None
    command_amplitude: np.ndarray | None
    peak_command: float
    statuses: tuple[str, ...]
    tol: float
    outcome: str
    dt: float
    umax: np.ndarray | None
    saturated: np.ndarray
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    state_units: tuple[str, ...] = ()
    input_units: tuple[str, ...] = ()
    time_unit: str = "s"

    def __repr__(self) -> str:
        return short_repr(self)

    @property
    def settled(self) -> bool:
        """Whether the run settled."""
        return self.settled_step is not None

    @property
    def limit(self) -> np.ndarray | None:
        """Deprecated name of :attr:`umax`."""
        warnings.warn("SaturationRun.limit is deprecated: use SaturationRun.umax",
                      DeprecationWarning, stacklevel=2)
        return self.umax

    @property
    def steps(self) -> int:
        """Number of steps run."""
        return self.commands.shape[0]

    def plot(self, *, title: str | None = None):
        """The errors (top) and the commands with their limits (bottom) against time.

        See :func:`deadbeat.analysis.plot_saturation_run`; returns the figure.
        """
        from ._plots import plot_saturation_run

        return plot_saturation_run(self, title=title)


# --------------------------------------------------------------------- checks
def _limit(umax, m: int) -> np.ndarray | None:
    """Saturation levels: one or ``m`` positive numbers, ``inf`` a linear channel."""
    return as_limits(umax, m, "umax", infinite="channel")


def _steps(steps) -> int:
    return as_count(steps, "steps", maximum=MAX_STEPS, why="(MAX_STEPS)")


def check_trajectory_size(steps: int, runs: int, n: int, m: int) -> None:
    """Refuse a simulation whose trajectories would pass :data:`MAX_TRAJECTORY_BYTES`.

    The estimate counts the states and twice the commands (requested and
    applied), in doubles, for every run of a batch.

    Raises
    ------
    ModelError
        The estimate, said in GiB, and the most steps that fit.
    """
    per_step = runs * (n + 2 * m) * 8
    need = (steps + 1) * per_step
    if need > MAX_TRAJECTORY_BYTES:
        most = MAX_TRAJECTORY_BYTES // per_step - 1
        raise ModelError(
            f"{steps} steps of {runs} run(s) with {n} states and {m} input(s) would need about "
            f"{need / 2**30:.1f} GiB for the trajectories (at most "
            f"{MAX_TRAJECTORY_BYTES / 2**30:g} GiB, MAX_TRAJECTORY_BYTES): ask for at most "
            f"{most} steps"
        )


def _tol(tol, x0) -> float:
    return default_settle_tol(x0) if tol is None else as_positive(tol, "tol")


def _gain(model: DiscreteModel, G) -> np.ndarray:
    """``G`` (or a ``DeadbeatGain``'s ``G``) as the model's ``m x n`` gain."""
    return as_gain(getattr(G, "G", G), model.m, model.n)


def _plant(model: DiscreteModel, plant: DiscreteModel | None) -> DiscreteModel:
    if plant is None:
        return model
    if not isinstance(plant, DiscreteModel):
        raise ArgumentError(f"plant must be a DiscreteModel, got {type(plant).__name__}")
    if (plant.n, plant.m) != (model.n, model.m):
        raise ArgumentError(
            f"plant must have {model.n} states and {model.m} inputs like the model, "
            f"got {plant.n} and {plant.m}"
        )
    if abs(plant.dt - model.dt) > DT_RTOL * model.dt:
        raise ArgumentError(f"plant must have the model's sample time {model.dt:g} s, "
                            f"got {plant.dt:g} s")
    return plant


def simulate_batch(A, B, G, X0, limits, steps: int):
    """:func:`deadbeat._linear.run_saturated` after the trajectory-size check."""
    X0 = np.asarray(X0, dtype=float)
    check_trajectory_size(steps, X0.shape[0], X0.shape[1], np.shape(G)[-2])
    return run_saturated(A, B, G, X0, limits, steps)


def settled_per_run(states: np.ndarray, tol) -> np.ndarray:
    """Per run (``states`` (P, K+1, n)), the settled step or -1; ``tol`` one or one per run."""
    return settled_steps(states, np.reshape(np.asarray(tol, dtype=float), (-1, 1)))


def _make_run(states, applied, requested, saturated, statuses, tol, model: DiscreteModel,
              umax) -> SaturationRun:
    verdict = classify_tail(states, tol, saturated=saturated)
    outcome, period, lc = verdict.outcome, verdict.period, verdict.limit_cycle
    amplitude = command_amplitude = None
    if lc:
        amplitude = np.max(np.abs(states[verdict.tail_start:]), axis=0)
        src = requested if requested is not None else applied
        command_amplitude = np.max(np.abs(src[verdict.tail_start:]), axis=0)
    src = requested if requested is not None else applied
    with np.errstate(invalid="ignore"):
        peak = float(np.nanmax(np.abs(src))) if src.size else 0.0
    for arr in (states, applied, saturated):
        arr.setflags(write=False)
    return SaturationRun(
        states=states, commands=applied, settled_step=verdict.settled_step, limit_cycle=lc,
        period_samples=period if lc else None, period_s=period * model.dt if lc else None,
        amplitude=amplitude, command_amplitude=command_amplitude, peak_command=peak,
        statuses=tuple(statuses), tol=float(tol), outcome=outcome, dt=float(model.dt),
        umax=umax, saturated=saturated, state_names=tuple(model.states),
        input_names=tuple(model.inputs), state_units=model.state_units,
        input_units=model.input_units, time_unit=model.time_unit,
    )


# --------------------------------------------------------------------- public runs
def saturated_deadbeat(
    model: DiscreteModel,
    G,
    x0,
    *,
    umax=None,
    steps: int = DEFAULT_STEPS,
    tol: float | None = None,
    plant: DiscreteModel | None = None,
    limit=None,
) -> SaturationRun:
    """The paper's saturated loop ``e(k+1) = A e + B sat(G e)`` (eq. 21), fast.

    Parameters
    ----------
    model : DiscreteModel
        The design model (its ``dt`` and shapes).
    G : (m, n) array_like
        Feedback gain, ``u = G e`` (``deadbeat_gain(A, B).G``).
    x0 : (n,) array_like
        Initial error ``x(0) - x_target``.
    umax : float or (m,) array_like, optional
        Saturation level per input (``inf`` for a linear channel; None: no limit).
    steps : int
        Run length ``K`` (default 1000).
    tol : float, optional
        Settling tolerance on every ``|e_i|``; default ``1e-3 * max|x0_i|``.
    plant : DiscreteModel, optional
        The system actually driven (default: ``model``).
    limit : float or (m,) array_like, optional
        Deprecated name of ``umax``.

    Returns
    -------
    SaturationRun

    Raises
    ------
    ModelError
        Shapes, non-finite values, a non-positive ``umax``, ``tol`` or ``steps``;
        ``steps`` above :data:`MAX_STEPS` or trajectories beyond
        :data:`MAX_TRAJECTORY_BYTES`; a ``plant`` of other size or sample time.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import deadbeat_gain
    >>> from deadbeat.analysis import saturated_deadbeat
    >>> m = load_model("experiment"); G = deadbeat_gain(m.A, m.B).G
    >>> saturated_deadbeat(m, G, [-30, -10, 0, 0], umax=240_000).settled_step
    6
    >>> run = saturated_deadbeat(m, G, [-30, -10, 0, 0], umax=150_000)
    >>> run.limit_cycle, round(run.period_samples)
    (True, 31)
    """
    G = _gain(model, G)
    x = as_vector(x0, model.n, "x0")
    lim = _limit(renamed(umax, limit, "umax", "limit"), model.m)
    K = _steps(steps)
    t = _tol(tol, x)
    p = _plant(model, plant)
    lim_row = np.full(model.m, np.inf) if lim is None else lim
    states, requested = simulate_batch(p.A, p.B, G, x[None], lim_row[None], K)
    states, requested = states[0], requested[0]
    applied = np.clip(requested, -lim_row, lim_row)
    with np.errstate(invalid="ignore"):  # NaN after an overflow counts as not saturated
        saturated = np.where(np.abs(requested) > lim_row, np.sign(requested), 0.0)
    saturated = np.nan_to_num(saturated).astype(np.int8)
    return _make_run(states, applied, requested, saturated, ("ok",) * K, t, model, lim)


def simulate_closed_loop(
    model: DiscreteModel,
    controller,
    x0,
    *,
    steps: int = DEFAULT_STEPS,
    tol: float | None = None,
    plant: DiscreteModel | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> SaturationRun:
    """Run any :class:`deadbeat.synthesis.Controller` in closed loop, one step at a time.

    The controller is reset, then each step ``u = controller.make_step(e)``
    (already limited to ``controller.umax``), ``controller.status`` is
    recorded, and ``e(k+1) = A_p e + B_p u`` on the plant.

    Parameters
    ----------
    model : DiscreteModel
        The design model (``dt``, shapes; the plant by default).
    controller : Controller
        Anything with ``reset()``, ``make_step(e)``, ``status`` and ``umax``.
    x0 : (n,) array_like
        Initial error.
    steps : int
        Run length (default 1000).
    tol : float, optional
        Settling tolerance; default ``1e-3 * max|x0_i|``.
    plant : DiscreteModel, optional
        Another model to drive (model error).
    progress : callable, optional
        Called as ``progress(done, steps)`` every :data:`PROGRESS_EVERY` steps
        and at the end (the command line's progress bar).

    Returns
    -------
    SaturationRun
        ``peak_command`` is the largest ``|u|`` the controller returned.

    Raises
    ------
    ModelError
        Bad shapes or values (a ``plant`` of other size or sample time), a
        controller that returns the wrong number of commands or non-finite ones,
        ``steps`` above :data:`MAX_STEPS` or trajectories beyond
        :data:`MAX_TRAJECTORY_BYTES`.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import LinearFeedback, deadbeat_gain
    >>> from deadbeat.analysis import simulate_closed_loop
    >>> m = load_model("experiment"); G = deadbeat_gain(m.A, m.B).G
    >>> run = simulate_closed_loop(m, LinearFeedback(G, umax=200_000), [-30, -10, 0, 0])
    >>> run.settled_step, run.limit_cycle
    (6, False)
    """
    for attr in ("reset", "make_step"):
        if not callable(getattr(controller, attr, None)):
            raise ArgumentError(f"controller must have a {attr}() method (a Controller)")
    x = as_vector(x0, model.n, "x0")
    K = _steps(steps)
    t = _tol(tol, x)
    p = _plant(model, plant)
    umax = getattr(controller, "umax", None)
    umax = None if umax is None else np.broadcast_to(np.asarray(umax, float), (model.m,))
    check_trajectory_size(K, 1, model.n, model.m)
    statuses: list[str] = []

    def law(e: np.ndarray) -> np.ndarray:
        u = controller.make_step(e)
        statuses.append(str(getattr(controller, "status", "ok")))
        done = len(statuses)
        if progress is not None and (done % PROGRESS_EVERY == 0 or done == K):
            progress(done, K)
        return u

    controller.reset()
    states, applied = run_feedback(p.A, p.B, law, x, K, name="controller")
    if umax is None:
        saturated = np.zeros((K, model.m), dtype=np.int8)
    else:
        at = np.abs(applied) >= umax * (1 - SATURATION_RTOL)
        saturated = (np.sign(applied) * at).astype(np.int8)
    return _make_run(states, applied, None, saturated, statuses, t, model,
                     None if umax is None else np.array(umax, dtype=float))
