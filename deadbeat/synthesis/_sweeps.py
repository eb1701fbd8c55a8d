"""The paper's desaturation studies: sample time, number of steps, switch-on time.

Each study re-discretizes a continuous model (exact zero-order hold) at every
sample time it tries, so it takes a model that has one: a
:class:`~deadbeat.models.ContinuousModel`, a mechanical model (anything with
``linearize()``), a discrete model derived from one (its ``meta['continuous']``),
or a model argument (an energy-model ``.toml`` file or a built-in name such as
``flexible-arm``).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.optimize

from .._checks import as_positive_vector, as_vector
from .._repr import short_repr
from ..errors import InfeasibleError, ModelError
from ..models import ContinuousModel, DiscreteModel
from ..models import continuous_model as _continuous_model
from ._sequences import ControlSequence, deadbeat_sequence, min_norm_sequence

__all__ = [
    "BangBang",
    "DtSweep",
    "StepsSweep",
    "SwitchOnSweep",
    "bang_bang_torque",
    "continuous_model",
    "dt_sweep",
    "steps_sweep",
    "switch_on_sweep",
]


def continuous_model(model) -> ContinuousModel:
    """Deprecated: :func:`deadbeat.models.continuous_model` (a model resolver lives in models).

    Examples
    --------
    >>> import warnings
    >>> from deadbeat.synthesis import continuous_model
    >>> with warnings.catch_warnings():
    ...     warnings.simplefilter("ignore", DeprecationWarning)
    ...     continuous_model("flexible-arm").n
    4
    """
    warnings.warn("deadbeat.synthesis.continuous_model is deprecated: use "
                  "deadbeat.models.continuous_model", DeprecationWarning, stacklevel=2)
    return _continuous_model(model)


def _periods(cm: ContinuousModel) -> tuple[float, ...]:
    """Periods ``2 pi / omega`` of the oscillatory modes, longest first."""
    eig = np.linalg.eigvals(cm.Ac)
    omegas = sorted({round(abs(float(e.imag)), 12) for e in eig if abs(e.imag) > 1e-9})
    return tuple(2 * math.pi / w for w in omegas)


def _sequence(d: DiscreteModel, x0, steps: int | None, target) -> ControlSequence:
    if steps is None:
        return deadbeat_sequence(d, x0, target=target)
    return min_norm_sequence(d, x0, steps=steps, target=target)


# ----------------------------------------------------------------------------- dt sweep
@dataclass(frozen=True, eq=False)
class DtSweep:
    """The peak control of an ``N``-step sequence against the sample time.

    Attributes
    ----------
    dts, peaks : (k,) ndarray
        Sample times and the largest ``|u|`` of the sequence at each.
    steps : int
        ``N`` (the controllability index for the deadbeat sequence).
    sequences : tuple of ControlSequence
    periods : tuple of float
        Periods of the model's oscillatory modes (longest first), to read
        ``dts`` as fractions of a period.
    """

    dts: np.ndarray
    peaks: np.ndarray
    steps: int
    sequences: tuple[ControlSequence, ...]
    periods: tuple[float, ...]

    def __repr__(self) -> str:
        return short_repr(self)

    @property
    def best_dt(self) -> float:
        """The sample time of the smallest peak."""
        return float(self.dts[int(np.argmin(self.peaks))])

    @property
    def min_peak(self) -> float:
        """The smallest peak."""
        return float(np.min(self.peaks))

    def plot(self, *, title: str | None = None):
        """The peak control against the sample time (log scale), the modes' periods marked.

        Examples
        --------
        >>> from deadbeat.synthesis import dt_sweep
        >>> fig = dt_sweep("flexible-arm", [-0.0389, 1.08, 0, 0], [0.05, 0.08, 0.1]).plot()
        >>> fig.axes[0].get_xlabel()
        'sample time (model time unit)'
        """
        from .._plotting import new_figure, style_axes

        fig, (ax,) = new_figure(rows=1)
        ax.semilogy(self.dts, self.peaks, "o-", ms=3, label="peak |u|")
        for i, period in enumerate(p for p in self.periods if p <= float(np.max(self.dts))):
            ax.axvline(period, color="C3", lw=0.8, ls="--",
                       label="period of a mode" if i == 0 else None)
        style_axes(ax, xlabel="sample time (model time unit)",
                   ylabel="peak |u| (model input unit)", log=True,
                   title=title or f"Peak of the {self.steps}-step sequence against dt")
        return fig

    def rows(self) -> list[dict]:
        """One dict per sample time (``dt``, ``dt_over_period``, ``peak``, ``U``)."""
        period = self.periods[0] if self.periods else None
        return [
            {"dt": float(dt), "dt_over_period": None if period is None else float(dt / period),
             "peak": float(p), "U": s.U}
            for dt, p, s in zip(self.dts, self.peaks, self.sequences, strict=True)
        ]


def dt_sweep(model, x0, dts, *, steps: int | None = None, target=None,
             progress: Callable[[int, int], None] | None = None) -> DtSweep:
    """The peak of the deadbeat (or ``N``-step minimum-norm) sequence as a function of ``dt``.

    Parameters
    ----------
    model : ContinuousModel, MechanicalModel, DiscreteModel or model file
        Re-discretized (exact zero-order hold) at every ``dt``.
    x0 : (n,) array_like
        Error at the start of the terminal manoeuvre.
    dts : sequence of float
        Sample times (in the model's time unit: normalized for ``flexible-arm``).
    steps : int, optional
        ``N`` for minimum-norm sequences; default the open-loop deadbeat sequence.
    target : (n,) array_like, optional
    progress : callable, optional
        Called as ``progress(done, total)`` after each sample time (the command
        line's progress bar).

    Returns
    -------
    DtSweep

    Examples
    --------
    >>> from deadbeat.synthesis import dt_sweep
    >>> s = dt_sweep("flexible-arm", [-0.0389, 1.08, 0, 0], [0.08, 0.1])
    >>> s.peaks.round(2).tolist()
    [10.63, 9.71]
    """
    cm = _continuous_model(model)
    dts = as_positive_vector(dts, "dts")
    seqs = []
    for i, dt in enumerate(dts):
        seqs.append(_sequence(cm.discretize(dt), x0, steps, target))
        if progress is not None:
            progress(i + 1, dts.size)
    seqs = tuple(seqs)
    peaks = np.array([s.peak for s in seqs])
    return DtSweep(dts, peaks, seqs[0].steps, seqs, _periods(cm))


# ----------------------------------------------------------------------------- steps sweep
@dataclass(frozen=True, eq=False)
class StepsSweep:
    """For each ``N``, the sample time at which the ``N``-step minimum-norm peak equals ``level``.

    Attributes
    ----------
    steps : (k,) ndarray of int
    dts : (k,) ndarray
        The sample time found for each ``N``.
    totals : (k,) ndarray
        ``N dt``, the manoeuvre's duration.
    peaks : (k,) ndarray
        The peak reached (``level`` to the root finder's tolerance).
    level : float
    sequences : tuple of ControlSequence
    """

    steps: np.ndarray
    dts: np.ndarray
    totals: np.ndarray
    peaks: np.ndarray
    level: float
    sequences: tuple[ControlSequence, ...]

    def __repr__(self) -> str:
        return short_repr(self)

    @property
    def spread(self) -> float:
        """``(max - min) / min`` of the total times."""
        return float((np.max(self.totals) - np.min(self.totals)) / np.min(self.totals))

    def rows(self) -> list[dict]:
        """One dict per ``N`` (``steps``, ``dt``, ``total``, ``peak``, ``U``)."""
        return [
            {"steps": int(n), "dt": float(dt), "total": float(t), "peak": float(p), "U": s.U}
            for n, dt, t, p, s in zip(self.steps, self.dts, self.totals, self.peaks,
                                      self.sequences, strict=True)
        ]


#: Relative tolerance on dt of the root find (the peak's sensitivity to dt is at most
#: ~dt^-5 on the paper's models, so this puts the peak within ~1e-10 relative of the level).
DT_XTOL = 1e-12


def steps_sweep(model, x0, steps: Sequence[int], *, level: float,
                dt_range: tuple[float, float], grid: int = 200, target=None,
                progress: Callable[[int, int], None] | None = None) -> StepsSweep:
    """For each ``N``, find the ``dt`` that brings the ``N``-step minimum-norm peak to ``level``.

    The peak falls steeply as ``dt`` grows from small values, has local bumps,
    and near a period rises again, so a plain bracketing on the whole range can
    land on the wrong branch. The root find scans a geometric grid of ``dt``
    upward from ``dt_range[0]`` for the first crossing of ``level`` (the
    smallest such ``dt``: the fast branch the paper tunes on) and then refines
    it with Brent's method on ``log(peak / level)``.

    Parameters
    ----------
    model : ContinuousModel, MechanicalModel, DiscreteModel or model file
    x0 : (n,) array_like
    steps : sequence of int
        The ``N`` to tune (each at least the controllability index).
    level : float
        The peak control to reach.
    dt_range : (float, float)
        Where to look; the peak at ``dt_range[0]`` must exceed ``level``.
    grid : int
        Points of the scan.
    progress : callable, optional
        Called as ``progress(done, total)`` after each number of steps is tuned (the command
        line's progress bar).

    Returns
    -------
    StepsSweep

    Raises
    ------
    InfeasibleError
        For some ``N`` the peak does not cross ``level`` inside ``dt_range``
        (the message says which way to move the range).

    Examples
    --------
    >>> from deadbeat.synthesis import steps_sweep
    >>> s = steps_sweep("flexible-arm", [0.0014, 0.00015, -0.00013, -0.000014], [4, 6],
    ...                 level=2.0, dt_range=(0.004, 0.06))
    >>> bool(s.spread < 0.15), s.peaks.round(6).tolist()
    (True, [2.0, 2.0])
    """
    cm = _continuous_model(model)
    level = float(level)
    if not math.isfinite(level) or level <= 0:
        raise ModelError(f"level must be a positive peak control, got {level!r}")
    lo, hi = (float(v) for v in dt_range)
    if not (0 < lo < hi and math.isfinite(hi)):
        raise ModelError(f"dt_range must be two sample times 0 < lo < hi, got {dt_range!r}")
    if grid < 2:
        raise ModelError(f"grid must be at least 2, got {grid}")
    grid_dts = np.geomspace(lo, hi, int(grid))
    grid_models = [cm.discretize(dt) for dt in grid_dts]  # shared by every N
    found_dt, found_seq = [], []
    steps_arr = np.array([int(n) for n in steps], dtype=int)
    if steps_arr.size == 0:
        raise ModelError("steps must name at least one number of steps")

    for N in steps_arr:
        def peak(dt: float, N: int = int(N)) -> float:
            return min_norm_sequence(cm.discretize(dt), x0, steps=N, target=target).peak

        values = np.array([
            min_norm_sequence(d, x0, steps=int(N), target=target).peak for d in grid_models
        ])
        if values[0] <= level:
            raise InfeasibleError(
                f"for N = {N} the peak at dt = {lo:g} is already {values[0]:.4g} <= level "
                f"{level:g}: lower dt_range's minimum"
            )
        below = np.nonzero(values <= level)[0]
        if below.size == 0:
            raise InfeasibleError(
                f"for N = {N} the peak stays above level {level:g} over dt in [{lo:g}, {hi:g}] "
                f"(smallest {values.min():.4g} at dt = {grid_dts[np.argmin(values)]:.4g}): "
                "raise the level or the range"
            )
        i = int(below[0])
        a, b = grid_dts[i - 1], grid_dts[i]
        root = scipy.optimize.brentq(lambda dt, p=peak: math.log(p(dt) / level), a, b,
                                     xtol=DT_XTOL * a, rtol=4 * np.finfo(float).eps)
        found_dt.append(root)
        found_seq.append(min_norm_sequence(cm.discretize(root), x0, steps=int(N),
                                           target=target))
        if progress is not None:
            progress(len(found_dt), steps_arr.size)
    dts = np.array(found_dt)
    return StepsSweep(steps_arr, dts, steps_arr * dts, np.array([s.peak for s in found_seq]),
                      level, tuple(found_seq))


# ----------------------------------------------------------------------------- switch-on
@dataclass(frozen=True, eq=False)
class BangBang:
    """A rigid-body bang-bang torque history: ``+level``, then ``-level``, then zero.

    Attributes
    ----------
    level : float
        Torque (signed) during the first phase.
    switch_time : float
        When the torque reverses.
    duration : float
        When it stops (the rigid body arrives at rest when ``switch_time`` is
        half of it).
    distance, inertia : float
        What it was designed for (``theta'' = u / inertia``).
    """

    level: float
    switch_time: float
    duration: float
    distance: float
    inertia: float

    def torque(self, t) -> np.ndarray:
        """The torque at times ``t`` (right-continuous)."""
        t = np.asarray(t, dtype=float)
        return np.where(t < self.switch_time, self.level,
                        np.where(t < self.duration, -self.level, 0.0)) * (t >= 0)

    def pieces(self, until: float) -> list[tuple[float, float]]:
        """``(length, torque)`` of the constant pieces from 0 to ``until``."""
        edges = [0.0, self.switch_time, self.duration]
        out = []
        for k, value in enumerate((self.level, -self.level, 0.0)):
            start = edges[k]
            end = edges[k + 1] if k + 1 < len(edges) else math.inf
            stop = min(end, until)
            if stop > start:
                out.append((stop - start, value))
        return out

    def rigid_state(self, t: float) -> tuple[float, float]:
        """Angle and rate of the rigid body at time ``t`` (from rest at 0)."""
        pos = vel = 0.0
        for length, value in self.pieces(t):
            acc = value / self.inertia
            pos += vel * length + 0.5 * acc * length**2
            vel += acc * length
        return pos, vel


def bang_bang_torque(distance: float, duration: float, *, inertia: float = 1.0,
                     switch_time: float | None = None) -> BangBang:
    """The bang-bang torque that moves a rigid body ``distance`` in ``duration``, at rest.

    ``level = 4 distance inertia / duration^2``, reversed at ``duration / 2``.

    Parameters
    ----------
    distance : float
        Angle to travel (signed).
    duration : float
        Time of the manoeuvre (model time unit).
    inertia : float
        Rigid-body inertia in model units, ``theta'' = u / inertia`` (1.1 for
        ``flexible-arm``: ``(I + M R^2) / I`` with normalized control).
    switch_time : float, optional
        Reverse the torque at another time (the paper's Table 1 manoeuvre
        reverses at 0.57 and switches the terminal controller on at 0.71); the
        level stays the rigid-body optimum's.

    Examples
    --------
    >>> from deadbeat.synthesis import bang_bang_torque
    >>> bb = bang_bang_torque(0.6313, 1.0, inertia=1.1)
    >>> round(bb.level, 2), bb.rigid_state(1.0)[1]
    (2.78, 0.0)
    """
    for name, value in (("distance", distance), ("duration", duration), ("inertia", inertia)):
        if not math.isfinite(float(value)):
            raise ModelError(f"{name} must be finite, got {value!r}")
    if duration <= 0 or inertia <= 0:
        raise ModelError(f"duration and inertia must be positive, got {duration!r}, {inertia!r}")
    ts = duration / 2 if switch_time is None else float(switch_time)
    if not 0 <= ts <= duration:
        raise ModelError(f"switch_time must lie in [0, duration = {duration}], got {ts!r}")
    level = 4.0 * distance * inertia / duration**2
    return BangBang(level, ts, float(duration), float(distance), float(inertia))


@dataclass(frozen=True, eq=False)
class SwitchOnSweep:
    """The peak terminal control against the time the terminal controller starts.

    Attributes
    ----------
    times : (k,) ndarray
        Switch-on times.
    peaks : (k,) ndarray
        Peak of the terminal sequence started at each.
    errors : (k, n) ndarray
        The error ``x(t_on) - target`` the terminal controller starts from.
    sequences : tuple of ControlSequence
    dt : float
    """

    times: np.ndarray
    peaks: np.ndarray
    errors: np.ndarray
    sequences: tuple[ControlSequence, ...]
    dt: float

    def __repr__(self) -> str:
        return short_repr(self)

    def rows(self) -> list[dict]:
        """One dict per switch-on time (``t_on``, ``peak``, ``error``, ``U``)."""
        return [
            {"t_on": float(t), "peak": float(p), "error": e, "U": s.U}
            for t, p, e, s in zip(self.times, self.peaks, self.errors, self.sequences,
                                  strict=True)
        ]


def switch_on_sweep(model, torque: BangBang, times, *, dt: float, x_start=None, target=None,
                    steps: int | None = None,
                    progress: Callable[[int, int], None] | None = None) -> SwitchOnSweep:
    """Peak terminal control as a function of when the terminal controller starts.

    The manoeuvre applies ``torque`` from ``x_start`` (exactly: the continuous
    model is propagated over each constant piece by its matrix exponential)
    until ``t_on``; then the deadbeat (or ``N``-step minimum-norm) sequence
    at sample time ``dt`` takes the error to zero.

    Parameters
    ----------
    model : ContinuousModel, MechanicalModel, DiscreteModel or model file
        In deviation coordinates about the endpoint (the state is the error).
    torque : BangBang
        From :func:`bang_bang_torque`; it drives the model's first input (others
        stay at zero until the terminal controller starts).
    times : sequence of float
        Switch-on times.
    dt : float
        Sample time of the terminal controller.
    x_start : (n,) array_like, optional
        State at time 0; default at rest at the start of a rigid-body move of
        ``torque.distance`` along the first coordinate (``[-distance, 0, ...]``).
    target : (n,) array_like, optional
        Default the origin (the endpoint).
    steps : int, optional
        ``N`` for minimum-norm sequences; default deadbeat.
    progress : callable, optional
        Called as ``progress(done, total)`` after each switch-on time (the command
        line's progress bar).

    Examples
    --------
    >>> from deadbeat.synthesis import bang_bang_torque, switch_on_sweep
    >>> bb = bang_bang_torque(0.6313, 1.0, inertia=1.1)
    >>> s = switch_on_sweep("flexible-arm", bb, [0.9, 1.0], dt=0.09)
    >>> bool(s.peaks[1] < s.peaks[0])
    True
    """
    cm = _continuous_model(model)
    n = cm.n
    times = np.asarray(times, dtype=float).reshape(-1)
    if times.size == 0 or not np.all(np.isfinite(times)) or np.any(times < 0):
        raise ModelError(f"times must be switch-on times >= 0, got {times.tolist()}")
    if x_start is None:
        x_start = np.zeros(n)
        x_start[0] = -torque.distance
    x_start = as_vector(x_start, n, "x_start")
    tgt = np.zeros(n) if target is None else as_vector(target, n, "target")
    terminal = cm.discretize(dt)
    errors, seqs = [], []
    for t_on in times:
        x = x_start.copy()
        for length, value in torque.pieces(float(t_on)):
            piece = cm.discretize(length)
            x = piece.A @ x + piece.B[:, 0] * value  # the torque drives the first input
        errors.append(x - tgt)
        seqs.append(_sequence(terminal, x, steps, tgt))
        if progress is not None:
            progress(len(seqs), times.size)
    return SwitchOnSweep(times, np.array([s.peak for s in seqs]), np.array(errors), tuple(seqs),
                         float(dt))
