"""Input shaping, the industry's usual answer to residual vibration: ZV, ZVD and EI shapers.

A shaper is a short train of impulses (times ``t_i``, amplitudes ``A_i`` that
sum to one) convolved with a rigid-body command, so that the lightly damped
modes are left at rest when the command ends (Singer and Seering 1990; the
extra-insensitive shaper of Singhose, Seering and Singer 1994). The residual
vibration of an impulse train on a mode of natural frequency ``w`` and damping
``z`` (``wd = w sqrt(1 - z^2)``), relative to a single unit impulse, is::

    V(w, z) = exp(-z w t_last) |sum_i A_i exp(z w t_i) exp(1j wd t_i)|

- ZV: ``V = 0`` at the design mode; two impulses half a damped period apart.
- ZVD: also ``dV/dw = 0``; three impulses over one damped period.
- EI: ``V = Vtol`` (5%) at the design mode with ``dV/dw = 0`` there, and
  ``V = 0`` at one frequency below and one above, which widens the band of
  frequencies kept under ``Vtol``; solved numerically for ``z > 0`` from the
  undamped closed form ``A = [(1+Vtol)/4, (1-Vtol)/2, (1+Vtol)/4]``.

The modes come from the model's discrete eigenvalues: ``s = log(lambda)/dt``
gives ``w = |s|`` and ``z = -Re(s)/|s|``. Several lightly damped modes get
the convolution of their shapers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.optimize

from .. import _linear
from .._checks import as_limits, as_positive, as_vector, one_of
from .._linear import MAX_DAMPING
from .._linear import RIGID_TOL as RIGID_TOL  # the shared constant, as _friction reads it here
from .._repr import short_repr
from ..errors import ModelError, SolverError

__all__ = [
    "SHAPER_KINDS",
    "VibrationMode",
    "Shaper",
    "ShapedMove",
    "lightly_damped_modes",
    "input_shaper",
    "residual_vibration",
    "shaped_move",
    "rigid_body_part",
]

#: The shaper families.
SHAPER_KINDS = ("zv", "zvd", "ei")

#: A damping ratio this close below zero is rounding of an undamped mode.
UNDAMPED_TOL = 1e-9

#: Relative test that the non-vibrating part of a model holds a start state (``A_r x = x``).
HOLD_RTOL = 1e-9

#: EI tolerance: the residual vibration allowed at the design frequency (Singhose et al. 5%).
EI_TOLERANCE = 0.05


@dataclass(frozen=True)
class VibrationMode:
    """A lightly damped mode: natural frequency ``frequency`` (rad/s) and damping ratio."""

    frequency: float
    damping: float

    @property
    def damped_frequency(self) -> float:
        """``w sqrt(1 - z^2)`` in rad/s."""
        return self.frequency * math.sqrt(1.0 - self.damping**2)

    @property
    def period(self) -> float:
        """Damped period ``2 pi / wd`` in s."""
        return 2.0 * math.pi / self.damped_frequency


def _mode(frequency, damping) -> VibrationMode:
    w, z = float(frequency), float(damping)
    if not (math.isfinite(w) and w > 0):
        raise ModelError(f"mode frequency must be a positive number of rad/s, got {frequency!r}")
    if not (math.isfinite(z) and 0 <= z < 1):
        raise ModelError(f"mode damping ratio must be in [0, 1), got {damping!r}")
    return VibrationMode(w, z)


def lightly_damped_modes(model, *, max_damping: float = MAX_DAMPING) -> tuple[VibrationMode, ...]:
    """The model's lightly damped modes, from its discrete eigenvalues, lowest frequency first.

    Parameters
    ----------
    model : DiscreteModel
    max_damping : float
        Largest damping ratio that counts as lightly damped.

    Returns
    -------
    tuple of VibrationMode

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import lightly_damped_modes
    >>> (belt,) = lightly_damped_modes(load_model("experiment"))
    >>> round(belt.period, 3), round(belt.damping, 3)
    (0.109, 0.199)
    """
    return tuple(VibrationMode(md.frequency, max(md.damping, 0.0))
                 for md in _linear.lightly_damped_modes(model.A, model.dt, max_damping=max_damping)
                 if md.damping > -UNDAMPED_TOL)  # unstable modes are not shaped


def _is_shaped(lam: complex, dt: float, max_damping: float) -> bool:
    """Whether the eigenvalue belongs to a mode :func:`lightly_damped_modes` returns."""
    if not _linear.is_lightly_damped(lam, dt, max_damping=max_damping):
        return False
    s = np.log(complex(lam)) / dt
    return -s.real / abs(s) > -UNDAMPED_TOL


def residual_vibration(times, amplitudes, frequency, damping=0.0) -> np.ndarray:
    """Residual vibration of an impulse train relative to one unit impulse (vectorized in w).

    Examples
    --------
    >>> import math
    >>> from deadbeat.synthesis import residual_vibration
    >>> w = 2 * math.pi
    >>> float(residual_vibration([0, 0.5], [0.5, 0.5], w).round(12))   # ZV of an undamped mode
    0.0
    """
    t = np.asarray(times, dtype=float)
    a = np.asarray(amplitudes, dtype=float)
    w = np.asarray(frequency, dtype=float)
    z = float(damping)
    wd = w * math.sqrt(1.0 - z * z)
    phase = np.exp(z * w[..., None] * (t - t[-1])) * np.exp(1j * wd[..., None] * t)
    return np.abs(phase @ a)


def _zv(mode: VibrationMode) -> tuple[np.ndarray, np.ndarray]:
    K = math.exp(-mode.damping * math.pi / math.sqrt(1 - mode.damping**2))
    half = mode.period / 2
    return np.array([0.0, half]), np.array([1.0, K]) / (1 + K)


def _zvd(mode: VibrationMode) -> tuple[np.ndarray, np.ndarray]:
    K = math.exp(-mode.damping * math.pi / math.sqrt(1 - mode.damping**2))
    half = mode.period / 2
    return np.array([0.0, half, 2 * half]), np.array([1.0, 2 * K, K * K]) / (1 + K) ** 2


def _ei(mode: VibrationMode, tol: float) -> tuple[np.ndarray, np.ndarray]:
    T = mode.period
    A1 = (1 + tol) / 4
    base_t, base_a = np.array([0.0, T / 2, T]), np.array([A1, (1 - tol) / 2, A1])
    if mode.damping == 0:
        return base_t, base_a
    w, z = mode.frequency, mode.damping
    # the undamped zero frequencies, relative to the design one
    r0 = math.acos(-(1 - tol) / (1 + tol)) / math.pi

    def equations(p, z):
        a1, a3, t2, t3, rl, rh = p
        a = np.array([a1, 1 - a1 - a3, a3])
        t = np.array([0.0, t2 * T, t3 * T])
        h = 1e-6 * w
        v0 = residual_vibration(t, a, w, z)
        dv = (residual_vibration(t, a, w + h, z) - residual_vibration(t, a, w - h, z)) / (2 * h)
        out = [float(v0) - tol, float(dv) * w]
        for r in (rl, rh):
            # the complex residual at r w (with the damping at that frequency): zero vibration
            wq = r * w
            wdq = wq * math.sqrt(1 - z * z)
            c = np.sum(a * np.exp(z * wq * (t - t[-1])) * np.exp(1j * wdq * t))
            out += [c.real, c.imag]
        return out

    # continuation in the damping ratio from the undamped closed form
    p = np.array([A1, A1, 0.5, 1.0, r0, 2 - r0])
    ier, msg, resid = 1, "", 0.0
    for zk in np.linspace(0.0, mode.damping, 11)[1:]:
        p, info, ier, msg = scipy.optimize.fsolve(equations, p, args=(zk,), full_output=True,
                                                  xtol=1e-13)
        resid = float(np.max(np.abs(equations(p, zk))))
        if ier != 1 and resid > 1e-9:
            break
    sol = p
    a1, a3, t2, t3 = sol[:4]
    a = np.array([a1, 1 - a1 - a3, a3])
    if resid > 1e-9 or np.any(a <= 0) or not (0 < t2 < t3):
        raise SolverError(
            f"EI shaper for w = {w:.6g} rad/s, damping {z:.4g}: the design equations did not "
            f"converge ({msg.strip()}; residual {resid:.2e})"
        )
    return np.array([0.0, t2 * T, t3 * T]), a


def _convolve(first, second):
    t1, a1 = first
    t2, a2 = second
    t = (t1[:, None] + t2[None, :]).ravel()
    a = (a1[:, None] * a2[None, :]).ravel()
    order = np.argsort(t, kind="stable")
    return t[order], a[order]


@dataclass(frozen=True, eq=False)
class Shaper:
    """An impulse train: ``times`` (s, from 0) and ``amplitudes`` (positive, summing to 1).

    Attributes
    ----------
    kind : str
        ``"zv"``, ``"zvd"`` or ``"ei"``.
    times, amplitudes : ndarray
    modes : tuple of VibrationMode
        The modes it was designed for.
    tolerance : float
        The EI shaper's vibration level at the design frequency (0 for ZV, ZVD).
    """

    kind: str
    times: np.ndarray
    amplitudes: np.ndarray
    modes: tuple[VibrationMode, ...]
    tolerance: float = 0.0

    def __repr__(self) -> str:
        return short_repr(self)

    @property
    def duration(self) -> float:
        """The delay the shaper adds to a move (its last impulse time), in s."""
        return float(self.times[-1])

    def residual_vibration(self, frequency, damping=None) -> np.ndarray:
        """Residual vibration (relative to an unshaped impulse) on a mode at ``frequency`` rad/s.

        ``damping`` defaults to the first design mode's damping ratio.
        """
        z = self.modes[0].damping if damping is None else damping
        return residual_vibration(self.times, self.amplitudes, frequency, z)

    def sensitivity(self, ratios=None, *, mode: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """The sensitivity curve: residual vibration against ``w / w_design`` for a design mode.

        Returns ``(ratios, vibration)``; default ratios 0.5 to 1.5.
        """
        r = np.linspace(0.5, 1.5, 401) if ratios is None else np.asarray(ratios, dtype=float)
        m = self.modes[mode]
        return r, self.residual_vibration(r * m.frequency, m.damping)

    def insensitivity(self, level: float = 0.05, *, mode: int = 0) -> tuple[float, float]:
        """The band of frequency ratios around 1 where residual vibration is at most ``level``.

        Returns ``(low, high)`` ratios ``w / w_design`` (the ``level`` crossings nearest to 1).
        """
        m = self.modes[mode]

        def excess(r):
            return float(self.residual_vibration(r * m.frequency, m.damping)) - level

        if excess(1.0) > 1e-12:
            raise ModelError(
                f"residual vibration at the design frequency is {excess(1.0) + level:.4g}, "
                f"above level {level}"
            )
        grid = np.linspace(1.0, 2.0, 2001)
        edges = []
        for direction in (-1, 1):
            r = 1.0 + direction * (grid - 1.0) * (0.999 if direction < 0 else 1.0)
            values = np.array([excess(x) for x in r])
            values[0] = min(values[0], 0.0)  # EI: exactly at the level at the design frequency
            k = int(np.argmax(values > 0))
            if values[k] <= 0:
                edges.append(float(r[-1]))
                continue
            edges.append(float(scipy.optimize.brentq(
                lambda x: excess(x) if x != 1.0 else -abs(excess(x)), r[k - 1], r[k], xtol=1e-12
            )))
        return edges[0], edges[1]

    def sampled(self, dt: float) -> np.ndarray:
        """The shaper on a sample grid: weights per sample, each impulse split linearly.

        An impulse at ``t`` between samples ``k dt`` and ``(k+1) dt`` gives
        weight to both in proportion to nearness (amplitudes still sum to 1, so
        a rigid-body move keeps its length); exact where ``t`` is on the grid.
        """
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0):
            raise ModelError(f"dt must be a positive number of seconds, got {dt!r}")
        pos = self.times / dt
        w = np.zeros(int(math.floor(pos[-1] + 1e-9)) + 2)
        for p, a in zip(pos, self.amplitudes, strict=True):
            k = int(math.floor(p + 1e-9))
            frac = max(p - k, 0.0)
            w[k] += a * (1 - frac)
            w[k + 1] += a * frac
        return np.trim_zeros(w, "b")

    def shape(self, U, dt: float) -> np.ndarray:
        """The shaped command: ``U`` (steps x inputs) convolved with :meth:`sampled`."""
        U = np.asarray(U, dtype=float)
        U = U.reshape(-1, 1) if U.ndim == 1 else U
        w = self.sampled(dt)
        return np.column_stack([np.convolve(U[:, j], w) for j in range(U.shape[1])])


def input_shaper(model_or_mode, *, kind: str = "zv", tolerance: float = EI_TOLERANCE,
                 max_damping: float = MAX_DAMPING) -> Shaper:
    """A ZV, ZVD or EI shaper for a model's lightly damped modes, or for one given mode.

    Parameters
    ----------
    model_or_mode : DiscreteModel, VibrationMode or (frequency, damping)
        A model (every lightly damped mode, shapers convolved) or one mode
        (natural frequency in rad/s, damping ratio).
    kind : {"zv", "zvd", "ei"}
    tolerance : float
        EI only: the vibration level allowed at the design frequency.
    max_damping : float
        Models only: the damping ratio below which a mode is shaped.

    Returns
    -------
    Shaper

    Raises
    ------
    ModelError
        Unknown ``kind``, bad mode values, a model without lightly damped modes.
    SolverError
        The damped EI design equations did not converge.

    Examples
    --------
    >>> from deadbeat.synthesis import input_shaper
    >>> s = input_shaper((2 * 3.141592653589793, 0.0), kind="zvd")
    >>> s.times.round(6).tolist(), s.amplitudes.round(6).tolist()
    ([0.0, 0.5, 1.0], [0.25, 0.5, 0.25])
    """
    one_of(kind, SHAPER_KINDS, "kind")
    if isinstance(model_or_mode, VibrationMode):
        modes = (_mode(model_or_mode.frequency, model_or_mode.damping),)
    elif isinstance(model_or_mode, (tuple, list)) and len(model_or_mode) == 2:
        modes = (_mode(*model_or_mode),)
    elif hasattr(model_or_mode, "A") and hasattr(model_or_mode, "dt"):
        modes = lightly_damped_modes(model_or_mode, max_damping=max_damping)
        if not modes:
            raise ModelError(
                f"model '{model_or_mode.name}' has no lightly damped mode (complex eigenvalues "
                f"with damping ratio below {max_damping}) to shape"
            )
    else:
        raise TypeError(
            "model_or_mode must be a DiscreteModel, a VibrationMode or a (frequency, damping) "
            f"pair, got {type(model_or_mode).__name__}"
        )
    tol = float(tolerance)
    if kind == "ei" and not (0 < tol < 1):
        raise ModelError(f"tolerance must be in (0, 1), got {tolerance!r}")
    design = {"zv": _zv, "zvd": _zvd, "ei": lambda m: _ei(m, tol)}[kind]
    train = design(modes[0])
    for mode in modes[1:]:
        train = _convolve(train, design(mode))
    return Shaper(kind, train[0], train[1], modes, tol if kind == "ei" else 0.0)


def rigid_body_part(model, *, max_damping: float = MAX_DAMPING):
    """Split off the lightly damped modes: the rest of the model and the map to its coordinates.

    An ordered real Schur form puts the lightly damped eigenvalues last; a
    Sylvester equation removes the coupling block, so ``x_r = T x`` obeys
    ``x_r(k+1) = A_r x_r(k) + B_r u(k)`` exactly (the rigid-body and other
    modes, without the vibration).

    Returns
    -------
    (DiscreteModel, (r, n) ndarray)
        The reduced model and ``T``.
    """
    split = _linear.modal_split(model.A, lambda lam: _is_shaped(lam, model.dt, max_damping))
    if split.r == model.n:
        return model, np.eye(model.n)
    T11, Tr = split.kept, split.to_kept
    from ..models import DiscreteModel

    reduced = DiscreteModel(T11, Tr @ model.B, model.dt, meta={"name": f"{model.name}-rigid"})
    return reduced, Tr


@dataclass(frozen=True, eq=False)
class ShapedMove:
    """An input-shaped open-loop move and how it ends on the full model.

    Attributes
    ----------
    unshaped : (N, m) ndarray
        The rigid-body minimum-time command (the lightly damped modes removed).
    commands : (K, m) ndarray
        The shaped command (``unshaped`` convolved with the sampled shaper).
    states : (steps+1, n) ndarray
        Errors on the full model under the shaped command, then zero command.
    settled_step : int or None
        First step from which every ``|e_i| <= tol`` to the end of the run.
    peak_command : float
    residual : float
        Largest ``|e_i|`` after the command ends (the vibration left).
    shaper : Shaper
    tol : float
    dt : float
    holds_start : bool
        Whether the model without its vibration modes holds ``x0`` (an
        equilibrium there). Only then can an open-loop shaped move end at rest:
        on a model with an unstable or decaying non-vibrating mode (the
        identified ``experiment`` has 1.018 and 0.967) it drifts.
    """

    unshaped: np.ndarray
    commands: np.ndarray
    states: np.ndarray
    settled_step: int | None
    peak_command: float
    residual: float
    shaper: Shaper
    tol: float
    dt: float
    holds_start: bool = True

    def __repr__(self) -> str:
        return short_repr(self)

    @property
    def settle_time(self) -> float | None:
        """``settled_step * dt`` in s."""
        return None if self.settled_step is None else self.settled_step * self.dt


def shaped_move(model, x0, *, umax, kind: str = "zvd", tol: float | None = None,
                steps: int | None = None) -> ShapedMove:
    """The industry baseline: a shaped rigid-body minimum-time move from the error ``x0``.

    The command is the minimum-time bounded sequence (``min_time_sequence``)
    for the model without its lightly damped modes (:func:`rigid_body_part`),
    a bang-bang move at ``umax``, convolved with the sampled shaper, and run
    open loop on the full model. The shaper's amplitudes sum to one, so the
    shaped command never exceeds ``umax`` and the rigid-body part still ends at
    the target when ``x0`` is at rest (an equilibrium of the rigid-body part).

    Parameters
    ----------
    model : DiscreteModel
    x0 : (n,) array_like
        Initial error.
    umax : float or (m,) array_like
    kind : {"zv", "zvd", "ei"}
    tol : float, optional
        Settling tolerance (default ``SETTLE_FRACTION max|x0_i|``, ``1e-3``).
    steps : int, optional
        Run length (default: the command plus 200 samples).

    Returns
    -------
    ShapedMove

    Raises
    ------
    ArgumentError
        ``x0`` not ``n`` finite numbers, ``umax`` not one or ``m`` positive finite
        numbers, or ``tol`` not positive.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import shaped_move
    >>> mv = shaped_move(load_model("belt-drive"), [-1.0, 0, -0.5, 0], umax=20, kind="zvd")
    >>> mv.peak_command <= 20, mv.settled_step is not None
    (True, True)
    """
    from ._sequences import min_time_sequence

    x0 = as_vector(x0, model.n, "x0")
    umax = as_limits(umax, model.m, "umax")
    shaper = input_shaper(model, kind=kind)
    reduced, Tr = rigid_body_part(model)
    seq = min_time_sequence(reduced, Tr @ x0, umax=umax)
    unshaped = np.asarray(seq.U, dtype=float)
    U = shaper.shape(unshaped, model.dt)
    total = U.shape[0] + 200 if steps is None else int(steps)
    full = np.zeros((max(total, U.shape[0]), model.m))
    full[: U.shape[0]] = U
    X = model.simulate(x0, full)
    tol = _linear.default_settle_tol(x0) if tol is None else as_positive(tol, "tol")
    settled_step = _linear.settled_step(X, tol)
    residual = float(np.abs(X[U.shape[0]:]).max())
    xr = Tr @ x0
    holds = bool(np.abs(reduced.A @ xr - xr).max() <= HOLD_RTOL * max(np.abs(xr).max(), 1e-300))
    return ShapedMove(unshaped, U, X, settled_step, float(np.abs(U).max()), residual, shaper,
                      tol, model.dt, holds)
