"""Closed-loop runs under actuator saturation: settling, limit cycles, their period.

Two ways to run a loop, both in error coordinates ``e = x - x_target`` and both
returning a :class:`SaturationRun`:

- :func:`simulate_closed_loop` runs any :class:`deadbeat.synthesis.Controller`
  step by step (``reset()``, then ``make_step(e)``), on the design model or on
  another ``plant`` (model error);
- :func:`saturated_deadbeat` is the fast path for the paper's loop
  ``u = sat(G e)`` (eq. 21), vectorized so that many levels, initial errors or
  plants run at once (the onset search and the robustness study use it).

A run is classified from its states, not from "did not settle in K steps":

``settled``
    every state stays within ``tol`` from ``settled_step`` to the end;
``limit-cycle``
    a sustained oscillation: the saturation pattern repeats with a period
    ``P`` (exact), or the zero crossings of the tail's dominant component give
    a period estimate and the per-period amplitude neither decays nor grows
    (by more than 2% per period);
``diverging`` / ``decaying``
    the tail grows / shrinks (oscillating or not) without settling;
``offset``
    the error stays at a constant nonzero value;
``undecided``
    none of these over the run (run longer).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .._repr import short_repr
from ..errors import ModelError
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
#: (``tol = 1e-3 * max|e0_i|``; 0.03 counts for the paper's 30-count move).
DEFAULT_TOL_FRACTION = 1e-3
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
#: Per-period relative amplitude change below which an oscillation counts as sustained.
AMPLITUDE_DRIFT_TOL = 0.02
#: A command within this fraction of its limit counts as saturated (general controllers).
SATURATION_RTOL = 1e-9
#: Magnitudes flushed to zero in the vectorized core (far below any tolerance).
_FLUSH_BELOW = 1e-280
_FLUSH_EVERY = 4
#: A tail that varies by less than this (relative) is a constant offset, not an oscillation.
OFFSET_RTOL = 1e-9
#: Fewest full periods the tail must hold before a period is reported.
MIN_PERIODS = 2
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
        linear-feedback path, so ``command_amplitude / limit`` is the paper's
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
    limit : (m,) ndarray or None
        Saturation levels (None: none).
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
    limit: np.ndarray | None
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
def _vector(x0, n: int, name: str = "x0") -> np.ndarray:
    x = np.asarray(x0, dtype=float).reshape(-1)
    if x.size != n:
        raise ModelError(f"{name} must have {n} entries (one per state), got {x.size}")
    if not np.all(np.isfinite(x)):
        raise ModelError(f"{name} must be finite, got {x.tolist()}")
    return x


def _limit(limit, m: int) -> np.ndarray | None:
    if limit is None:
        return None
    arr = np.asarray(limit, dtype=float)
    try:
        arr = np.broadcast_to(arr, (m,)).astype(float)
    except ValueError:
        raise ModelError(
            f"limit must be one level or {m} levels (one per input), got {limit!r}"
        ) from None
    if np.any(np.isnan(arr)) or np.any(arr <= 0):
        raise ModelError(f"limit must be positive, got {arr.tolist()}")
    return arr


def _steps(steps) -> int:
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ModelError(f"steps must be a positive integer, got {steps!r}")
    if steps > MAX_STEPS:
        raise ModelError(f"steps must be at most {MAX_STEPS} (MAX_STEPS), got {steps}")
    return int(steps)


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


def default_tol(x0) -> float:
    """``DEFAULT_TOL_FRACTION * max|x0_i|`` (or that fraction of 1 for a zero ``x0``)."""
    scale = float(np.max(np.abs(x0))) if np.size(x0) else 0.0
    return DEFAULT_TOL_FRACTION * (scale if scale > 0 else 1.0)


def _tol(tol, x0) -> float:
    if tol is None:
        return default_tol(x0)
    t = float(tol)
    if not math.isfinite(t) or t <= 0:
        raise ModelError(f"tol must be a positive number, got {tol!r}")
    return t


def _gain(model: DiscreteModel, G) -> np.ndarray:
    G = np.atleast_2d(np.asarray(getattr(G, "G", G), dtype=float))  # or a DeadbeatGain
    if G.shape != (model.m, model.n):
        raise ModelError(f"G must be {model.m}x{model.n} (inputs x states), got {G.shape}")
    if not np.all(np.isfinite(G)):
        raise ModelError("G must be finite")
    return G


def _plant(model: DiscreteModel, plant: DiscreteModel | None) -> DiscreteModel:
    if plant is None:
        return model
    if not isinstance(plant, DiscreteModel):
        raise ModelError(f"plant must be a DiscreteModel, got {type(plant).__name__}")
    if (plant.n, plant.m) != (model.n, model.m):
        raise ModelError(
            f"plant must have {model.n} states and {model.m} inputs like the model, "
            f"got {plant.n} and {plant.m}"
        )
    if abs(plant.dt - model.dt) > 1e-9 * model.dt:
        raise ModelError(f"plant must have the model's sample time {model.dt:g} s, "
                         f"got {plant.dt:g} s")
    return plant


# --------------------------------------------------------------------- simulation cores
def simulate_batch(A, B, G, X0, limits, steps: int):
    """Run many saturated loops ``e+ = A e + B sat(G e)`` at once.

    Parameters
    ----------
    A : (n, n) or (P, n, n) ndarray
    B : (n, m) or (P, n, m) ndarray
    G : (m, n) or (P, m, n) ndarray
    X0 : (P, n) ndarray
    limits : (P, m) ndarray (``inf`` for no limit)
    steps : int

    Returns
    -------
    states : (P, K+1, n) ndarray
    requested : (P, K, m) ndarray
        ``G e`` before saturation.
    """
    X0 = np.asarray(X0, dtype=float)
    P, n = X0.shape
    m = G.shape[-2]
    check_trajectory_size(steps, P, n, m)
    # Time-major buffers: each step reads and writes one contiguous (P, n) block.
    states = np.empty((steps + 1, P, n))
    requested = np.empty((steps, P, m))
    states[0] = X0
    hi = np.asarray(limits, dtype=float)
    lo = -hi
    batched = max(np.ndim(A), np.ndim(B), np.ndim(G)) == 3
    Bt = np.swapaxes(B, -1, -2)
    with np.errstate(over="ignore", invalid="ignore"):
        if batched:
            At = np.swapaxes(A, -1, -2)
            GT = np.swapaxes(G, -1, -2)
            for k in range(steps):
                x = states[k]
                v = (x[:, None, :] @ GT)[:, 0]
                requested[k] = v
                u = np.minimum(np.maximum(v, lo), hi)
                np.add((x[:, None, :] @ At)[:, 0], (u[:, None, :] @ Bt)[:, 0], out=states[k + 1])
                if k % _FLUSH_EVERY == 0:
                    _flush(states[k + 1])
        else:
            # One product gives both A x and G x: x @ [A^T | G^T].
            W = np.ascontiguousarray(np.hstack([A.T, G.T]))
            for k in range(steps):
                y = states[k] @ W
                v = y[:, n:]
                requested[k] = v
                u = np.minimum(np.maximum(v, lo), hi)
                np.add(y[:, :n], u @ Bt, out=states[k + 1])
                if k % _FLUSH_EVERY == 0:
                    _flush(states[k + 1])
    return states.transpose(1, 0, 2), requested.transpose(1, 0, 2)


def _flush(x: np.ndarray) -> None:
    """Zero magnitudes below ``_FLUSH_BELOW`` in place.

    A settled deadbeat run decays through subnormal numbers, whose arithmetic is
    ~100x slower; values this small are zero for any tolerance.
    """
    np.copyto(x, 0.0, where=np.abs(x) < _FLUSH_BELOW)


def settled_steps(states: np.ndarray, tol) -> np.ndarray:
    """Per run (``states`` (P, K+1, n)): the settled step, or -1 where not settled."""
    err = np.max(np.abs(states), axis=-1)  # (P, K+1)
    tol = np.asarray(tol, dtype=float).reshape(-1, 1)
    bad = ~(err <= tol)  # NaN counts as not settled
    ok = ~bad[:, -1]
    K1 = err.shape[1]
    last_bad = np.where(bad.any(axis=1), K1 - 1 - np.argmax(bad[:, ::-1], axis=1), -1)
    return np.where(ok, last_bad + 1, -1)


# --------------------------------------------------------------------- classification
def _pattern_period(pattern: np.ndarray, max_period: int) -> int | None:
    """Smallest ``P`` with ``pattern[k] == pattern[k+P]`` over the whole tail (not all zero)."""
    if not np.any(pattern):
        return None
    for P in range(1, max_period + 1):
        if np.array_equal(pattern[P:], pattern[:-P]):
            return P
    return None


def _crossing_period(y: np.ndarray) -> float | None:
    """Mean spacing of the upward zero crossings of ``y`` (linear interpolation)."""
    s = np.signbit(y)
    idx = np.nonzero(s[:-1] & ~s[1:])[0]  # y[k] < 0 <= y[k+1]
    if idx.size < MIN_PERIODS + 1:
        return None
    frac = y[idx] / (y[idx] - y[idx + 1])
    t = idx + frac
    return float((t[-1] - t[0]) / (t.size - 1))


def _classify(states, saturated, tol):
    """(settled_step, outcome, period_samples, tail slice) from one run."""
    K = states.shape[0] - 1
    err = np.max(np.abs(states), axis=1)
    finite = np.all(np.isfinite(states), axis=1)
    if not finite[-1]:
        return None, "diverging", None, None
    if err[-1] <= tol:
        bad = np.nonzero(err > tol)[0]
        return (int(bad[-1]) + 1 if bad.size else 0), "settled", None, None
    start = K // 2
    tail = states[start:]
    scale = np.sqrt(np.mean(tail**2, axis=0))
    scale[scale == 0] = 1.0
    Z = tail / scale
    Zc = Z - Z.mean(axis=0)
    if np.max(np.abs(Zc)) <= OFFSET_RTOL * np.max(np.abs(Z)):
        return None, "offset", None, None  # a constant error the loop cannot remove
    # Dominant direction of the tail's variation; its projection is the signal whose
    # zero crossings give the period when the saturation pattern does not repeat exactly.
    _, _, vt = np.linalg.svd(Zc, full_matrices=False)
    y = Zc @ vt[0]
    pattern = saturated[start:]
    exact = _pattern_period(pattern.reshape(pattern.shape[0], -1), pattern.shape[0] // 3)
    period = _crossing_period(y)
    if exact is not None and exact >= 2:
        # The saturation pattern repeats exactly every `exact` samples; that orbit may hold
        # several oscillations (15 + 16 + 15 + 16 samples is one 62-sample orbit of two
        # 31-sample cycles), so the oscillation's period is `exact` over their count.
        cycles = max(1, round(exact / period)) if period else 1
        period = exact / cycles
    norms = np.max(np.abs(Z), axis=1)
    if period is None:
        grow = norms[-1] / max(norms[0], 1e-300)
        if grow > 1 + AMPLITUDE_DRIFT_TOL:
            return None, "diverging", None, None
        if grow < 1 - AMPLITUDE_DRIFT_TOL:
            return None, "decaying", None, None
        return None, "undecided", None, None
    w = max(int(math.ceil(period)), 1)
    nwin = norms.size // w
    if nwin < MIN_PERIODS:
        return None, "undecided", None, None
    peaks = norms[-nwin * w:].reshape(nwin, w).max(axis=1)
    slope = np.polyfit(np.arange(nwin), np.log(np.maximum(peaks, 1e-300)), 1)[0]
    rho = math.exp(slope * period / w)  # amplitude change per period
    if rho > 1 + AMPLITUDE_DRIFT_TOL:
        return None, "diverging", float(period), None
    if rho < 1 - AMPLITUDE_DRIFT_TOL:
        return None, "decaying", float(period), None
    return None, "limit-cycle", float(period), slice(start, None)


def _make_run(states, applied, requested, saturated, statuses, tol, model: DiscreteModel,
              limit) -> SaturationRun:
    settled_step, outcome, period, tail = _classify(states, saturated, tol)
    lc = outcome == "limit-cycle"
    amplitude = command_amplitude = None
    if lc:
        amplitude = np.max(np.abs(states[tail]), axis=0)
        src = requested if requested is not None else applied
        command_amplitude = np.max(np.abs(src[tail.start:]), axis=0)
    src = requested if requested is not None else applied
    with np.errstate(invalid="ignore"):
        peak = float(np.nanmax(np.abs(src))) if src.size else 0.0
    for arr in (states, applied, saturated):
        arr.setflags(write=False)
    return SaturationRun(
        states=states, commands=applied, settled_step=settled_step, limit_cycle=lc,
        period_samples=period if lc else None, period_s=period * model.dt if lc else None,
        amplitude=amplitude, command_amplitude=command_amplitude, peak_command=peak,
        statuses=tuple(statuses), tol=float(tol), outcome=outcome, dt=float(model.dt),
        limit=limit, saturated=saturated, state_names=tuple(model.states),
        input_names=tuple(model.inputs), state_units=model.state_units,
        input_units=model.input_units, time_unit=model.time_unit,
    )


# --------------------------------------------------------------------- public runs
def saturated_deadbeat(
    model: DiscreteModel,
    G,
    x0,
    *,
    limit=None,
    steps: int = DEFAULT_STEPS,
    tol: float | None = None,
    plant: DiscreteModel | None = None,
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
    limit : float or (m,) array_like, optional
        Saturation level per input (``inf`` for a linear channel; None: no limit).
    steps : int
        Run length ``K`` (default 1000).
    tol : float, optional
        Settling tolerance on every ``|e_i|``; default ``1e-3 * max|x0_i|``.
    plant : DiscreteModel, optional
        The system actually driven (default: ``model``).

    Returns
    -------
    SaturationRun

    Raises
    ------
    ModelError
        Shapes, non-finite values, a non-positive ``limit``, ``tol`` or ``steps``;
        ``steps`` above :data:`MAX_STEPS` or trajectories beyond
        :data:`MAX_TRAJECTORY_BYTES`; a ``plant`` of other size or sample time.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import deadbeat_gain
    >>> from deadbeat.analysis import saturated_deadbeat
    >>> m = load_model("experiment"); G = deadbeat_gain(m.A, m.B).G
    >>> saturated_deadbeat(m, G, [-30, -10, 0, 0], limit=240_000).settled_step
    6
    >>> run = saturated_deadbeat(m, G, [-30, -10, 0, 0], limit=150_000)
    >>> run.limit_cycle, round(run.period_samples)
    (True, 31)
    """
    G = _gain(model, G)
    x = _vector(x0, model.n)
    lim = _limit(limit, model.m)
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
            raise ModelError(f"controller must have a {attr}() method (a Controller)")
    x = _vector(x0, model.n)
    K = _steps(steps)
    t = _tol(tol, x)
    p = _plant(model, plant)
    umax = getattr(controller, "umax", None)
    umax = None if umax is None else np.broadcast_to(np.asarray(umax, float), (model.m,))
    check_trajectory_size(K, 1, model.n, model.m)
    states = np.empty((K + 1, model.n))
    applied = np.empty((K, model.m))
    statuses = []
    states[0] = x
    controller.reset()
    A, B = p.A, p.B
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(K):
            u = np.asarray(controller.make_step(x.copy()), dtype=float).reshape(-1)
            if u.size != model.m:
                raise ModelError(
                    f"controller returned {u.size} command(s), expected {model.m} (one per input)"
                )
            if not np.all(np.isfinite(u)) and np.all(np.isfinite(x)):
                raise ModelError(
                    f"controller returned a non-finite command {u.tolist()} at step {k}"
                )
            applied[k] = u
            statuses.append(str(getattr(controller, "status", "ok")))
            x = A @ x + B @ u
            states[k + 1] = x
            if progress is not None and ((k + 1) % PROGRESS_EVERY == 0 or k + 1 == K):
                progress(k + 1, K)
    if umax is None:
        saturated = np.zeros((K, model.m), dtype=np.int8)
    else:
        at = np.abs(applied) >= umax * (1 - SATURATION_RTOL)
        saturated = (np.sign(applied) * at).astype(np.int8)
    return _make_run(states, applied, None, saturated, statuses, t, model,
                     None if umax is None else np.array(umax, dtype=float))
