"""A terminal controller that knows the rig: Coulomb friction, gear backlash, a soft belt.

The saturating controller (:class:`~deadbeat.synthesis.SaturatingController`)
is exact on a linear model. The paper's rig is not linear near rest: a
gearmotor whose Coulomb friction is a quarter of the torque limit and that
sticks below its breakaway level, a gearhead backlash (the motor side and the
pulley part company over about 120 encoder counts), and a soft belt to a load
twenty times heavier than the motor side. On such a drive the receding
minimum-time law chatters: each of its command reversals sends the motor side
across the backlash gap, and a motor that stops mid-move sticks.
:class:`FrictionBacklashController` is built for it:

- **the plan** (computed in the first step, in bounded time): a
  minimum-jerk move of the model's rigid-body part (the belt mode split off),
  shaped by a ZV shaper for the belt mode, so that the reference ends at rest
  with no belt vibration; its horizon is the shortest for which the shaped
  command stays within ``umax`` less the friction compensation and the
  feedback reserve, and the reference motor speed rises and falls once (a
  motor that keeps moving in one direction has a known friction sign and
  crosses the backlash only once). The shaped command's end point is corrected
  in closed form so that the reference ends exactly at the target;
- **friction compensation**: the identified Coulomb level of the direction of
  motion is added to every command while the reference moves (the breakaway
  level until the motor first moves);
- **backlash take-up**: the one mesh reversal of the move (drive flank to
  braking flank) is predicted from the reference: where the torque the motor
  side must pass to the pulley, ``u - a / g`` (``g`` the drive's acceleration
  per DAC count), changes sign. For the time the motor side takes to cross the
  gap (from the identified width and ``g``) the feedback is
  suspended (the pulley is free then; its error is not the controller's to
  correct); from then on the feedback may brake more or less but never push:
  the mesh stays loaded on the braking flank through the final approach. Once
  across, the rest of the plan is recomputed from the measured state: the
  pulley flew ahead of the motor side by the gap and the belt's state the plan
  assumed is gone;
- **tracking feedback** on the error from the reference, a receding
  minimum-norm law over most of a belt period (:data:`FEEDBACK_BELT_PERIODS`);
- **the end**: when the reference has ended and both encoders are at rest the
  command is held constant (0: the motor sticks, nothing pulls the mesh open).

The nonlinearities come from the model file (``meta['rig_nonlinearities']``,
written by ``deadbeat.hardware.identify_rig_nonlinearities``); the controller
never reads a simulated rig's configuration.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import _linear
from ..errors import ModelError
from ._controller import saturate
from ._dual import PIVOT_RTOL, _floored_cholesky_solve
from ._saturating import minimum_norm_gain

__all__ = [
    "RigNonlinearities",
    "FrictionBacklashController",
    "RIG_NONLINEARITIES_KEY",
    "FRICTION_STATUSES",
    "FEEDBACK_BELT_PERIODS",
]

#: The model-file key (under ``meta``) of the identified nonlinearities.
RIG_NONLINEARITIES_KEY = "rig_nonlinearities"

#: What a step did (``controller.status``).
FRICTION_STATUSES = {
    "ok": "reset, no step yet",
    "drive": "tracking the plan, motor side on the driving flank",
    "transit": "the motor side crosses the backlash gap to the braking flank (feedback off)",
    "brake": "tracking the plan on the braking flank (the feedback never pushes)",
    "settle": "the plan has ended; tracking the target until both encoders are at rest",
    "hold": "at rest after the plan: the command is held constant",
    "solver-failed": "the error was not finite: command 0",
}

#: Feedback horizon in periods of the model's belt mode: the receding minimum-norm law over
#: three quarters of a belt period (16 samples on the paper's rig) is the stiffest law that
#: does not make the motor side dwell (the shorter ones stop it to let the belt catch up,
#: and a stopped motor sticks); one period or more leaves the tracking error of a friction
#: error uncorrected by the end of the move (measured on the simulated rig, benchmarks).
FEEDBACK_BELT_PERIODS = 0.75
#: The plan keeps this much of the limit free for the feedback, DAC counts (``umax`` less
#: friction less this is the plan's bound) ...
FEEDBACK_RESERVE = 200.0
#: ... and the feedback is clipped to this (it may cancel the plan's braking after a mesh
#: reversal that left the rig behind its reference; the total is then clipped to ``umax``).
FEEDBACK_LIMIT = 600.0
#: The reference motor speed may fall this fraction of its peak before the peak, or rise as
#: much after it, and still count as rising once and falling once: the ZV-shaped plan's belt
#: response wobbles by a few percent; a dip of a fifth is where the rig's motor side starts
#: to stall at the mesh reversal (a stalled motor sticks).
UNIMODAL_TOLERANCE = 0.2
#: ... and it may run backwards by at most this, counts per sample (rounding of a rest start).
REVERSE_TOLERANCE = 0.5
#: Shortest and longest plan horizons searched, samples (before the shaper's delay). The
#: longest is 1.5 s at 5 ms: a move that needs longer is given the longest plan clipped.
MIN_PLAN_STEPS = 4
MAX_PLAN_STEPS = 300
#: Horizon search: gallop (double) from MIN_PLAN_STEPS until a plan is acceptable, then bisect
#: between the last two: about 2 log2(MAX_PLAN_STEPS) plans at most.
PLAN_GALLOP = 2.0
#: The feedback is suspended from this many samples before the predicted mesh reversal.
TRANSIT_LEAD = 1
#: The motor side's braking command used to time its crossing of the gap is at least this
#: many DAC counts (the reference's own braking right after the reversal is often smaller).
MIN_TRANSIT_BRAKE = 50.0
#: Most samples the crossing is allowed (a very gentle braking would suspend the feedback
#: for a long time: 10 samples are 50 ms, half a belt period).
MAX_TRANSIT_STEPS = 10
#: At rest: both encoders unchanged for this many samples in a row.
REST_SAMPLES = 3
#: Friction observer: over the drive phase the motor's one-step prediction error, divided
#: by the drive's gain, is the friction the compensation missed; averaged from this many
#: samples after the motor first moved (the breakaway and the first belt swing) ...
OBSERVER_SKIP = 4
#: ... over at least this many samples, it corrects the Coulomb level from the mesh reversal
#: on (the braking flank's approach is where a friction error decides where the motor stops)
OBSERVER_MIN_SAMPLES = 4
#: ... by at most this fraction of the identified level.
OBSERVER_MAX_FRACTION = 0.5
#: The motor counter moved: one count or more since the previous sample.
MOTION_COUNTS = 1.0


def _pair(value: Any, name: str, where: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ModelError(f"{where}: '{name}' must be two numbers (increasing, decreasing), "
                         f"got {value!r}") from None
    if not (math.isfinite(a) and math.isfinite(b)) or a < 0 or b < 0:
        raise ModelError(f"{where}: '{name}' must be two non-negative finite numbers, got "
                         f"{[a, b]}")
    return a, b


def _positive(value: Any, name: str, where: str, *, allow_zero: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ModelError(f"{where}: '{name}' must be a number, got {value!r}") from None
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        kind = "non-negative" if allow_zero else "positive"
        raise ModelError(f"{where}: '{name}' must be a {kind} finite number, got {value!r}")
    return v


@dataclass(frozen=True)
class RigNonlinearities:
    """What a rig's drive adds to its linear model, as identified from a test run.

    Directions are those of the motor encoder's count: ``increasing`` /
    ``decreasing``. Levels are DAC counts (the command that just balances the
    effect), distances encoder counts of the motor (pulley) encoder.

    Attributes
    ----------
    coulomb : (float, float)
        Coulomb (kinetic) friction, DAC counts, while the motor count increases /
        decreases.
    static : (float, float)
        Breakaway level from rest, DAC counts.
    backlash : float
        The gear backlash seen by the motor encoder: how far the pulley moves
        with the motor side held, counts.
    delayed_input : (n,) ndarray
        The model's response to the previous sample's command (a zero-order
        hold of a fourth-order drive in differenced positions needs it), added
        as ``x(k+1) = A x(k) + B u(k) + delayed_input u(k-1)``.
    uncertainty : dict
        Standard errors (same keys and units), as identified.
    source : str or None
        The test run they were identified from.

    Raises
    ------
    ModelError
        From :meth:`from_meta`: a missing or malformed entry (named).

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat.synthesis import RigNonlinearities
    >>> nl = RigNonlinearities((320.0, 318.0), (350.0, 352.0), 120.0, np.zeros(4))
    >>> RigNonlinearities.from_meta({"rig_nonlinearities": nl.to_meta()}, 4).backlash
    120.0
    """

    coulomb: tuple[float, float]
    static: tuple[float, float]
    backlash: float
    delayed_input: np.ndarray
    uncertainty: Mapping[str, Any] = field(default_factory=dict)
    source: str | None = None

    def __post_init__(self) -> None:
        where = "rig nonlinearities"
        object.__setattr__(self, "coulomb", _pair(self.coulomb, "coulomb", where))
        object.__setattr__(self, "static", _pair(self.static, "static", where))
        object.__setattr__(self, "backlash", _positive(self.backlash, "backlash", where,
                                                       allow_zero=True))
        d = np.asarray(self.delayed_input, dtype=float).reshape(-1)
        if not np.all(np.isfinite(d)):
            raise ModelError(f"{where}: 'delayed_input' must be finite, got {d.tolist()}")
        object.__setattr__(self, "delayed_input", d)
        object.__setattr__(self, "uncertainty", dict(self.uncertainty))

    def level(self, direction: float) -> float:
        """The Coulomb level for motion of the motor count in ``direction`` (+1 or -1)."""
        return self.coulomb[0] if direction > 0 else self.coulomb[1]

    def breakaway(self, direction: float) -> float:
        """The breakaway level for ``direction``."""
        return self.static[0] if direction > 0 else self.static[1]

    def to_meta(self) -> dict[str, Any]:
        """The model-file entry (``meta['rig_nonlinearities']``), plain JSON."""
        return {
            "coulomb": {"increasing": self.coulomb[0], "decreasing": self.coulomb[1]},
            "static": {"increasing": self.static[0], "decreasing": self.static[1]},
            "backlash": self.backlash,
            "delayed_input": self.delayed_input.tolist(),
            "uncertainty": dict(self.uncertainty),
            "source": self.source,
            "units": {"coulomb": "DAC counts", "static": "DAC counts",
                      "backlash": "motor encoder counts",
                      "delayed_input": "state units per DAC count (previous sample)"},
        }

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any], n: int, *, where: str = "model"
                  ) -> RigNonlinearities:
        """Read ``meta['rig_nonlinearities']`` of a model with ``n`` states.

        Raises
        ------
        ModelError
            The entry is missing (the message says how to identify it) or malformed.
        """
        entry = meta.get(RIG_NONLINEARITIES_KEY) if isinstance(meta, Mapping) else None
        if entry is None:
            raise ModelError(
                f"{where} has no meta['{RIG_NONLINEARITIES_KEY}'] (Coulomb friction, backlash): "
                "identify them on the rig first ('deadbeat rig identify -o model.json', or "
                "deadbeat.hardware.identify_rig)")
        if not isinstance(entry, Mapping):
            raise ModelError(f"{where}: meta['{RIG_NONLINEARITIES_KEY}'] must be an object")
        w = f"{where}: meta['{RIG_NONLINEARITIES_KEY}']"

        def directional(key):
            value = entry.get(key)
            if not isinstance(value, Mapping):
                raise ModelError(f"{w}['{key}'] must be an object with 'increasing' and "
                                 f"'decreasing', got {value!r}")
            return _pair((value.get("increasing"), value.get("decreasing")), key, w)

        delayed = entry.get("delayed_input")
        try:
            d = np.asarray(delayed, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise ModelError(f"{w}['delayed_input'] must be {n} numbers, got {delayed!r}"
                             ) from None
        if d.size != n:
            raise ModelError(f"{w}['delayed_input'] must be {n} numbers, got {d.size}")
        uncertainty = entry.get("uncertainty") or {}
        if not isinstance(uncertainty, Mapping):
            raise ModelError(f"{w}['uncertainty'] must be an object")
        source = entry.get("source")
        return cls(directional("coulomb"), directional("static"),
                   _positive(entry.get("backlash"), "backlash", w, allow_zero=True),
                   d, dict(uncertainty),
                   None if source is None else str(source))


def _belt_period_steps(A: np.ndarray) -> float:
    """Period of the eigenvalue with the largest angle, samples (inf: none)."""
    ev = np.linalg.eigvals(A)
    ang = float(np.max(np.abs(np.angle(ev))))
    return math.inf if ang == 0 else 2.0 * math.pi / ang


def _rigid_split(A: np.ndarray, dt: float):
    """The model without its lightly damped modes: ``(A_r, T_r, E_r)``, ``x_r = T_r x``.

    ``E_r`` embeds a rigid-part state back (``T_r E_r = I``). The split is
    :func:`~deadbeat.synthesis.rigid_body_part`'s (the shared ordered Schur + Sylvester
    split, :func:`deadbeat._linear.modal_split`, with the shaper's choice of modes).
    """
    from ._shaping import MAX_DAMPING, _is_shaped

    split = _linear.modal_split(A, lambda lam: _is_shaped(lam, dt, MAX_DAMPING))
    if split.r == A.shape[0]:
        raise ModelError("the model has no lightly damped (belt) mode to split off")
    return split.kept, split.to_kept, split.left[:, :split.r]


class FrictionBacklashController:
    """Saturation-aware terminal control of a drive with Coulomb friction and gear backlash.

    A :class:`~deadbeat.synthesis.Controller` on the error state ``e = x -
    x_target`` of a rig model in differenced counts (``[motor, load, motor_diff,
    load_diff]``), DAC input. See the module docstring for the design.

    Parameters
    ----------
    model : DiscreteModel
        The rig model, with ``meta['rig_nonlinearities']`` (or pass ``nonlinearities``).
    umax : float, optional
        The rig's command limit (torque saturation), DAC counts; default the
        model's recorded limit.
    nonlinearities : RigNonlinearities, optional
        Default: read from the model's meta.
    feedback_horizon : int, optional
        Horizon of the tracking law, samples (default :data:`FEEDBACK_BELT_PERIODS`
        of the belt period).

    Attributes
    ----------
    umax : (1,) ndarray
    status : str
        The last step's status (:data:`FRICTION_STATUSES`).
    plan_steps : int or None
        The plan's horizon (before the shaper's delay) of the current move.
    reference_length : int or None
        Samples of the shaped reference command.
    reversal : int or None
        The sample of the predicted mesh reversal (None: none in the move).
    transit_steps : int
        Samples the feedback is suspended for the crossing of the gap.
    gain : (1, n + 1) ndarray
        The tracking law on ``[e, u_eff(k-1)]``.

    Raises
    ------
    ModelError
        A model that is not a 4-state, 1-input rig model, has no belt mode, no
        (or malformed) nonlinearities; a non-positive ``umax`` or one that leaves
        no room for a plan after friction and the feedback reserve.

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import FrictionBacklashController, RigNonlinearities
    >>> m = load_model("experiment")
    >>> nl = RigNonlinearities((320.0, 320.0), (350.0, 350.0), 120.0, np.zeros(4))
    >>> c = FrictionBacklashController(m, umax=1300, nonlinearities=nl)
    >>> u = c.make_step([-3000.0, -1000.0, 0.0, 0.0])
    >>> bool(abs(u[0]) <= 1300), c.status
    (True, 'drive')
    """

    def __init__(self, model, *, umax=None, nonlinearities: RigNonlinearities | None = None,
                 feedback_horizon: int | None = None):
        if model.n != 4 or model.m != 1:
            raise ModelError(f"the rig controller needs a 4-state, 1-input model [motor, load, "
                             f"motor_diff, load_diff], got {model.n} states and {model.m} inputs")
        self.model = model
        nl = nonlinearities if nonlinearities is not None else RigNonlinearities.from_meta(
            model.meta, model.n, where=f"model '{model.name}'")
        if nl.delayed_input.size != model.n:
            raise ModelError(f"nonlinearities' delayed_input must have {model.n} entries, got "
                             f"{nl.delayed_input.size}")
        self.nonlinearities = nl
        if umax is None:
            umax = model.recorded_limits()
            if umax is None:
                raise ModelError(f"umax is needed: model '{model.name}' records no input limit")
        umax = float(np.asarray(umax, dtype=float).reshape(-1)[0])
        if not (math.isfinite(umax) and umax > 0):
            raise ModelError(f"umax must be a positive number of DAC counts, got {umax}")
        self.umax = np.array([umax])
        self.plan_limit = umax - max(max(nl.coulomb), max(nl.static)) - FEEDBACK_RESERVE
        if self.plan_limit <= 0:
            raise ModelError(f"umax {umax:g} leaves no room for a plan: friction "
                             f"{max(nl.coulomb):g}/{max(nl.static):g} and the feedback reserve "
                             f"{FEEDBACK_RESERVE:g} DAC counts take it all")
        n = model.n
        A = np.zeros((n + 1, n + 1))
        A[:n, :n] = model.A
        A[:n, n] = nl.delayed_input
        B = np.zeros(n + 1)
        B[:n] = model.B[:, 0]
        B[n] = 1.0
        self.A, self.B = A, B
        gain = B[0] + A[0, n]  # the motor position's response to a held command, per sample
        if gain == 0:
            raise ModelError("the model's motor does not respond to the command")
        self.gain_sign = float(np.sign(gain))
        #: the motor side's acceleration per DAC count, counts per sample squared: the drive's,
        #: as the model has it (the motor side is the larger part of the drive's inertia on a
        #: gearmotor; the pulley's own share is not observable from the two encoders)
        self.motor_gain = abs(float(gain))
        Ar, Tr, Er = _rigid_split(A, model.dt)
        self.Ar, self.Tr, self.Er = Ar, Tr, Er
        r = Ar.shape[0]
        Br = Tr @ B
        # the rigid part with the command as a state: z = [x_r, w(k-1)], input dw
        Aj = np.zeros((r + 1, r + 1))
        Aj[:r, :r] = Ar
        Aj[:r, r] = Br
        Aj[r, r] = 1.0
        Bj = np.zeros(r + 1)
        Bj[:r] = Br
        Bj[r] = 1.0
        from ._shaping import input_shaper

        self.shaper = np.asarray(input_shaper(model, kind="zv").sampled(model.dt), dtype=float)
        D = self.shaper.size - 1
        self.shaper_delay = D
        H = MAX_PLAN_STEPS
        rows = np.empty((H, r + 1))
        powers = np.empty((H + 1, r + 1, r + 1))
        powers[0] = np.eye(r + 1)
        v = Bj.copy()
        for k in range(H):
            rows[k] = v
            v = Aj @ v
            powers[k + 1] = Aj @ powers[k]
        self.plan_rows = rows  # (Aj^k Bj)', k steps to go
        self.plan_powers = powers
        self.plan_grams = np.cumsum(np.einsum("ki,kj->kij", rows, rows), axis=0)
        diag = np.einsum("kii->ki", self.plan_grams)
        self.plan_floors = PIVOT_RTOL * np.maximum(diag, diag.max(axis=1, keepdims=True)
                                                   * PIVOT_RTOL)
        # S = sum_i s_i Ar^(D-i): the shaped command's rigid end point (module docstring)
        Arp = [np.eye(r)]
        for _ in range(D):
            Arp.append(Ar @ Arp[-1])
        S = sum(self.shaper[i] * Arp[D - i] for i in range(D + 1))
        self.end_correction = np.eye(r) - np.linalg.solve(S, Arp[D])  # t = corr Ar^N z0
        self.rigid_powers = np.empty((H + 1, r, r))
        self.rigid_powers[0] = np.eye(r)
        for k in range(H):
            self.rigid_powers[k + 1] = Ar @ self.rigid_powers[k]
        # the motor row of the full model's responses, for the plan's checks
        L = H + D + 2
        c = np.zeros(n + 1)
        c[0] = 1.0
        free = np.empty((L, n + 1))
        impulse = np.empty(L)
        row = c.copy()
        for k in range(L):
            free[k] = row
            impulse[k] = row @ B
            row = row @ A
        self.motor_free = free  # c' A^k
        self.motor_impulse = impulse  # c' A^k B
        period = _belt_period_steps(model.A)
        if feedback_horizon is None:
            feedback_horizon = max(n + 1, math.ceil(FEEDBACK_BELT_PERIODS * period - 1e-9))
        self.feedback_horizon = int(feedback_horizon)
        self.gain = minimum_norm_gain(A, B.reshape(-1, 1), self.feedback_horizon)
        for arr in (self.plan_rows, self.plan_powers, self.plan_grams, self.plan_floors,
                    self.end_correction,
                    self.rigid_powers, self.motor_free, self.motor_impulse, self.gain):
            arr.setflags(write=False)
        self.reset()

    # ------------------------------------------------------------------ state
    @property
    def n(self) -> int:
        return self.model.n

    @property
    def m(self) -> int:
        return 1

    def reset(self) -> None:
        """Forget the move (before a new one)."""
        self.status = "ok"
        self.plan_steps: int | None = None
        self.reference_length: int | None = None
        self.reversal: int | None = None
        self.transit_steps = 0
        self._k = 0
        self._u_ref: np.ndarray | None = None
        self._x_ref: np.ndarray | None = None
        self._u_prev = 0.0
        self._direction = 1.0
        self._moved = False
        self._friction_on = True
        self._still = 0
        self._held: float | None = None
        self._replanned = False
        self._x_last: np.ndarray | None = None
        self._u_last = 0.0
        self._moved_at: int | None = None
        self._obs_sum = 0.0
        self._obs_n = 0
        self.friction_correction = 0.0

    def __repr__(self) -> str:
        nl = self.nonlinearities
        return (f"FrictionBacklashController(model={self.model.name!r}, umax={self.umax[0]:g}, "
                f"coulomb={list(nl.coulomb)}, backlash={nl.backlash:g}, "
                f"feedback_horizon={self.feedback_horizon})")

    # ------------------------------------------------------------------ the plan
    def _plan_for(self, z0: np.ndarray, steps: int, w0: float = 0.0) -> np.ndarray:
        """The shaped reference command of horizon ``steps`` from the rigid state ``z0``.

        ``w0`` is the command the plan starts from (its jerk is what is minimized).
        """
        r = self.Ar.shape[0]
        target = self.end_correction @ (self.rigid_powers[steps] @ z0)
        zj = np.zeros(r + 1)
        zj[:r] = z0
        zj[r] = w0
        goal = np.zeros(r + 1)
        goal[:r] = target
        # the rigid part's delayed-input coordinate duplicates the command state: the Gram
        # matrix is singular along their difference, and the floored Cholesky solve (the
        # saturating controller's) takes the minimum-norm step there
        lam = _floored_cholesky_solve(self.plan_grams[steps - 1], goal - self.plan_powers[steps]
                                      @ zj, self.plan_floors[steps - 1])
        dw = self.plan_rows[:steps][::-1] @ lam
        w = w0 + np.cumsum(dw)
        return np.convolve(w, self.shaper)

    def _acceptable(self, u: np.ndarray, x0: np.ndarray) -> bool:
        if float(np.abs(u).max()) > self.plan_limit:
            return False
        p = self._motor_reference(u, x0)
        v = np.diff(p) * self._direction
        peak = float(v.max())
        if peak <= 0:
            return True  # already there: nothing to rise or fall
        top = int(np.argmax(v))
        tol = UNIMODAL_TOLERANCE * peak
        rising = np.maximum.accumulate(v[: top + 1]) - v[: top + 1]
        falling = np.maximum.accumulate(v[top:][::-1])[::-1] - v[top:]
        return bool(rising.max() <= tol and falling.max() <= tol
                    and v.min() >= -REVERSE_TOLERANCE)

    def _motor_reference(self, u: np.ndarray, x0: np.ndarray) -> np.ndarray:
        """Motor positions of the reference, ``x_ref(0..len(u))``."""
        L = u.size + 1
        forced = np.convolve(self.motor_impulse[: L - 1], u)[: L - 1]
        p = self.motor_free[:L] @ x0
        p[1:] += forced
        return p

    def _search(self, x0: np.ndarray) -> tuple[int, np.ndarray]:
        """The shortest acceptable horizon (gallop, then bisect) and its shaped command."""
        z0 = self.Tr @ x0
        lo, hi = MIN_PLAN_STEPS - 1, None
        steps = MIN_PLAN_STEPS
        plans = {}
        while steps <= MAX_PLAN_STEPS:
            plans[steps] = u = self._plan_for(z0, steps)
            if self._acceptable(u, x0):
                hi = steps
                break
            lo = steps
            steps = max(steps + 1, int(steps * PLAN_GALLOP))
        if hi is None:
            steps = MAX_PLAN_STEPS
            return steps, np.clip(plans.get(steps, self._plan_for(z0, steps)), -self.plan_limit,
                                  self.plan_limit)
        while hi - lo > 1:
            mid = (lo + hi) // 2
            u = self._plan_for(z0, mid)
            if self._acceptable(u, x0):
                hi, plans[mid] = mid, u
            else:
                lo = mid
        return hi, plans[hi]

    def _reversal(self, u: np.ndarray, x0: np.ndarray) -> tuple[int | None, int]:
        """The predicted mesh reversal (drive to braking flank) and the gap's crossing time."""
        p = self._motor_reference(u, x0)
        a = p[2:] - 2.0 * p[1:-1] + p[:-2]  # over sample k -> k+1
        s = self._direction * self.gain_sign
        torque = s * u[: a.size] - self._direction * a / self.motor_gain
        for k in range(1, torque.size):
            if torque[k - 1] > 0.0 >= torque[k]:
                brake = max(MIN_TRANSIT_BRAKE, float(-np.min(s * u[k: k + 4])))
                steps = math.ceil(math.sqrt(2.0 * self.nonlinearities.backlash / (
                    self.motor_gain * brake)) - 1e-9)
                return k, min(MAX_TRANSIT_STEPS, max(steps, 1))
        return None, 0

    # ------------------------------------------------------------------ the law
    def make_step(self, e) -> np.ndarray:
        """The command for the error ``e`` (4 entries), within ``umax``; never raises mid-run."""
        e = np.asarray(e, dtype=float).reshape(-1)
        if e.size != self.n:
            raise ModelError(f"e must have {self.n} entries, got {e.size}")
        if not np.all(np.isfinite(e)):
            self.status = "solver-failed"
            return np.zeros(1)
        if self._held is not None:
            self.status = "hold"
            return np.array([self._held])
        x = np.empty(self.n + 1)
        x[: self.n] = e
        x[self.n] = self._u_prev
        nl = self.nonlinearities
        if self._u_ref is None:
            self._direction = 1.0 if e[0] < 0 else -1.0
            x0 = self.Er @ (self.Tr @ x)
            steps, u = self._search(x0)
            self.plan_steps, self._u_ref = steps, u
            self.reference_length = u.size
            self._x_ref = x0
            self.reversal, self.transit_steps = self._reversal(u, x0)
        k = self._k
        kr = self.reversal
        if kr is not None and k == kr + self.transit_steps + 1 and not self._replanned:
            # the motor side has crossed the gap: the pulley flew ahead of it and the belt's
            # state the plan assumed is gone; the rest of the plan starts afresh from the
            # measured state (its rigid part; the feedback takes the belt's swing)
            self._replanned = True
            rest = self._u_ref.size - k - self.shaper_delay
            if rest >= MIN_PLAN_STEPS:
                z = self.Tr @ x
                new = self._plan_for(z, rest, float(self._u_ref[k]))
                self._u_ref = np.concatenate([self._u_ref[:k], new])
                self.reference_length = self._u_ref.size
                self._x_ref = x.copy()  # the reference goes on from the measured state
        L = self._u_ref.size
        in_plan = k < L
        u_ref = float(self._u_ref[k]) if in_plan else 0.0
        if abs(e[2]) >= MOTION_COUNTS and not self._moved:
            self._moved = True
            self._moved_at = k
        s = self._direction * self.gain_sign
        if (self._x_last is not None and self._moved_at is not None
                and k >= self._moved_at + OBSERVER_SKIP
                and (kr is None or k < kr - TRANSIT_LEAD)):
            # the friction the compensation missed: the motor's prediction error
            predicted = float(self.A[0] @ self._x_last) + self.B[0] * self._u_last
            self._obs_sum += -(e[0] - predicted) / (self._direction * self.motor_gain)
            self._obs_n += 1
        if kr is not None and k == kr - TRANSIT_LEAD and self._obs_n >= OBSERVER_MIN_SAMPLES:
            limit = OBSERVER_MAX_FRACTION * nl.level(self._direction)
            self.friction_correction = min(max(self._obs_sum / self._obs_n, -limit), limit)
        if in_plan:
            self._friction_on = True
        elif abs(e[2]) < MOTION_COUNTS:
            self._friction_on = False  # stopped after the plan: friction holds it now
        level = (nl.level(self._direction) + self.friction_correction if self._moved
                 else nl.breakaway(self._direction))
        u_fric = s * level if self._friction_on else 0.0
        u_fb = float(self.gain[0] @ (x - self._x_ref))
        u_fb = min(max(u_fb, -FEEDBACK_LIMIT), FEEDBACK_LIMIT)
        phase = "drive" if in_plan else "settle"
        if kr is not None and k >= kr - TRANSIT_LEAD:
            if k <= kr + self.transit_steps and in_plan:
                phase = "transit"
                u_fb = 0.0
            else:
                if in_plan:
                    phase = "brake"
                if s * (u_ref + u_fb) > 0.0:  # never push the motor side off the braking flank
                    u_fb = -u_ref
        u_eff = u_ref + u_fb
        u = u_eff + u_fric
        if not in_plan and abs(e[2]) < MOTION_COUNTS and abs(e[3]) < MOTION_COUNTS:
            self._still += 1
        else:
            self._still = 0
        if self._still >= REST_SAMPLES:
            self._held = 0.0
            self.status = "hold"
            return np.zeros(1)
        u = float(saturate(np.array([u]), self.umax)[0])
        self._x_last = x
        self._u_last = u - u_fric
        self._u_prev = u - u_fric
        self._x_ref = self.A @ self._x_ref + self.B * u_ref
        self._k = k + 1
        self.status = phase
        return np.array([u])
