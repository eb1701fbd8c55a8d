"""The rig's move that stops dead: planned to a release, ended in a free coast.

At rest the gear mesh of the rig carries no torque, so a stop that ends with the mesh
loaded has a floor: when the motor side sticks, the pulley and the load coast on (a residual
0.13 counts per sample is already 5 counts). This controller makes that coast the stop.
While the mesh carries no torque the pulley and the load are a free two-mass system with
viscous drag on the load only, and where their coast ends is a linear function of their
state that does not depend on the belt (the belt forces are internal):

    E = rho (th_l + (J2 w_l + rho Jp w_p) / b2)        (pulley rad; rho = r4 / r3)

``E`` moves only under the mesh torque (``dE/dt = rho^2 tg / b2``) and is frozen while the
motor side is in the gap. The move, per sample:

1. **take-up**: a creep at the identified breakaway level until the pulley's encoder moves
   (the motor side starts anywhere in the backlash; the plan starts on the driving flank);
2. **the plan** (:mod:`._release_plan`, computed before the move by :meth:`prepare`): the
   hybrid program of the identified drive, from the driving flank across the gap to the
   braking flank, ending in a *release state*: ``E`` on the target, the pulley still moving
   at :data:`RELEASE_SPEED` counts per sample (its coast, ``tau w``, starts outside a 25-count
   band), the belt relaxed, the last :data:`TAIL` samples gentle; the identified Coulomb level,
   corrected by the filter's bias, is added to each command;
3. **re-plans** every braking sample up to the tail, from the filter's state: the same
   program, all contact, its inequalities soft (Clarabel, one to three milliseconds);
4. **the release**: on the braking sample whose command would take ``E`` past the target,
   the command that puts it on the target (``E`` is linear in the state);
5. **the kick**: one sample of command (closed form from ``Jm`` and the Coulomb level) that
   sends the motor side alone across the gap to stop at its middle around the coast's end;
   then 0: the pulley and the load coast to ``E`` touching neither flank, the command constant.

The state comes from a Kalman filter of the pulley and the load on the two encoders
(:class:`CoastFilter`: rigid-contact or free model by the dead-reckoned gap, a motor-side
torque bias for the Coulomb level's error, process noise in proportion to the belt force).
The plan's search is solved before the move; a sample runs the filter, at most one re-plan
and closed forms. The design and its measurements: docs/rig-control.md, "The release".

A move for which the program has no plan (short moves: their one belt period needs a second
mesh reversal) falls back to :class:`~deadbeat.synthesis.FrictionBacklashController`.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np

from ..errors import ArgumentError, ModelError
from ._counts import round_half_away
from ._friction import RigNonlinearities
from ._release_plan import HybridDrive, PlanProblem, Replan, search_plan, solve_plan

__all__ = ["ReleaseController", "ReleasePlan", "CoastFilter", "RIG_DRIVE_KEY"]

#: The model file's ``meta`` key of the drive's physical parameters (written by
#: ``deadbeat.hardware.identify_rig``; the hardware layer's RIG_DRIVE_KEY).
RIG_DRIVE_KEY = "rig_drive"
#: The pulley's speed at the release, encoder counts per sample: its coast (``tau w``, about
#: 32 counts on the paper's rig) starts outside the 25-count settle band, so that the last
#: command change comes before the move counts as settled.
RELEASE_SPEED = 0.8
#: The plan's last samples keep the braking flank's mesh torque within this band (N m, 1 %
#: of the full torque): a model error there moves ``E`` little.
TAIL = 6
TAIL_TORQUE = 0.012
#: The filter: relative uncertainty of the belt force, a torque noise floor (N m), the speed
#: spread added at the landing (counts per sample: an impact the model does not know), and
#: the random walk of the motor-side torque bias (N m per sample).
BELT_REL = 0.12
TORQUE_NOISE = 2e-3
LANDING_SPREAD = 50.0
BIAS_WALK = 1e-4
#: The plan keeps this much of the command limit free, DAC counts: the braking re-plans and
#: the filter's correction of the Coulomb level (three standard errors of it are about 40)
#: use it.
PLAN_RESERVE = 150.0
#: The horizon search: from the rigid drive's bang-bang time at the full torque, in steps of
#: this many samples, up to this multiple of it.
HORIZON_STEP = 2
HORIZON_SPAN = 3.0
#: ... and the plan's horizon is this multiple of the shortest found: the shortest has its
#: constraints tight, no room for a model's error (3000 counts on the simulated rig: the
#: shortest, 46 samples, stopped 10 to 27 counts off; 52 samples within 3).
HORIZON_MARGIN = 1.1
#: A target whose load count is this far (counts) from where the pulley's leaves the relaxed
#: belt cannot be held at rest (the load has no friction to hold a stretched belt).
LOAD_CONSISTENCY = 5.0
#: The plan's family: the start speeds (pulley counts per sample) it is also solved from (the
#: take-up's creep meets the flank at up to about 40 counts per sample).
START_SPEEDS = (5.0, 10.0, 20.0, 30.0, 45.0)
#: ... and the filter's initial speed is that within this many counts per sample (the
#: impact's transient is not over).
START_SPEED_SPREAD = 5.0
#: A move's coast counts as ended when the model leaves less than this many counts of it.
COAST_LEFT = 0.5
#: The take-up's creep: the identified breakaway level (at least TAKE_UP_START times the
#: Coulomb level: a breakaway identified near the Coulomb level is an underestimate, a
#: gearmotor's is some 10 % above it), rising by TAKE_UP_RAMP DAC counts per sample up to
#: TAKE_UP_STRIBECK times the Coulomb level, never faster: the motor side's speed when it
#: meets the flank grows with the creep's excess over the Coulomb level (a creep across the
#: whole gap takes ten to twenty samples) ...
TAKE_UP_START = 1.1
TAKE_UP_RAMP = 2.0
TAKE_UP_STRIBECK = 1.2
#: ... and gives up after this many samples without the pulley moving (the plan starts then).
TAKE_UP_MAX = 60
#: After the flank is met the drive glides this many samples at the Coulomb level, the last
#: one's count difference the speed the plan starts from (the impact throws the light pulley
#: ahead; two or three samples measured it no better on the simulated rigs).
CONTACT_SAMPLES = 1


@dataclass(frozen=True)
class ReleasePlan:
    """A release move's plan: ``steps`` samples, the mesh's reversal at sample ``reversal``,
    the gap crossed in ``crossing`` samples; the effective commands (DAC counts less the
    Coulomb level), the start and the release state (rad from the target); ``family`` holds
    the same schedule's plans from starts with the drive already moving (pulley speed in
    rad/s, the load at rest), :meth:`commands_from` the plan for a measured start speed."""

    steps: int
    reversal: int
    crossing: int
    commands: np.ndarray
    start: np.ndarray
    release: np.ndarray
    family: tuple = ()

    def commands_from(self, speed: float) -> np.ndarray:
        """The plan for a start at the pulley speed ``speed`` (rad/s): linear between the
        family's two nearest (the program's solution is piecewise affine in its start),
        the family's last beyond it."""
        members = ((0.0, self.commands), *self.family)
        speeds = np.array([v for v, _ in members])
        if speed <= speeds[0] or len(members) == 1:
            return np.array(self.commands, dtype=float)
        j = int(np.searchsorted(speeds, speed))
        if j >= len(members):
            return np.array(members[-1][1], dtype=float)
        (v0, u0), (v1, u1) = members[j - 1], members[j]
        t = (speed - v0) / (v1 - v0)
        return (1 - t) * np.asarray(u0) + t * np.asarray(u1)

    @property
    def braking_start(self) -> int:
        """The first sample re-planned (two after the landing)."""
        return self.reversal + self.crossing + 2

    @property
    def replan_end(self) -> int:
        """The re-plans stop where the tail begins: a re-plan over a horizon that short
        drives the tail hard against a model error; the plan's own tail does not."""
        return self.steps - TAIL


class CoastFilter:
    """Pulley, load and a motor-side torque bias from the two encoders (rad, forward).

    State ``[th_p, w_p, th_l, w_l, bias]``: the bias (N m, a random walk from the Coulomb
    level's standard error) is the torque the model misses on the motor side; the belt
    force's error drives pulley and load apart, in proportion to the force. The motor side
    is dead-reckoned: on a flank while the mesh is in contact, free across the gap from the
    sample the mesh torque would turn negative until it reaches the braking flank.
    """

    def __init__(self, d: HybridDrive, x0: np.ndarray, rad: float, coulomb_se: float,
                 speed_var: float):
        self.d = d
        self.x = np.r_[np.asarray(x0[2:], float), 0.0]
        self.m = np.array(x0[:2], float)
        pos = rad**2 / 12.0
        self.P = np.diag([pos, speed_var, pos, speed_var, (coulomb_se * d.kt) ** 2])
        self.C = np.zeros((2, 5))
        self.C[0, 0] = self.C[1, 2] = 1.0
        self.R = np.eye(2) * pos  # the encoders' quantization
        self.rad = rad
        self.mode = "drive"

    def correct(self, y: np.ndarray) -> None:
        d, P, C = self.d, self.P, self.C
        K = P @ C.T @ np.linalg.inv(C @ P @ C.T + self.R)
        self.x = self.x + K @ (y - C @ self.x)
        self.P = (np.eye(5) - K @ C) @ P
        if self.mode == "free" and self.m[0] - self.x[0] <= -d.half_gap:
            self.mode = "brake"
            self.x[1] = (d.Jm * self.m[1] + d.Jp * self.x[1]) / d.J1  # momentum shared
            spread = LANDING_SPREAD * self.rad / d.dt
            self.P[:4, :4] += np.diag([(spread * d.dt) ** 2, spread**2, 0.0,
                                       (0.1 * spread) ** 2])
        if self.mode != "free":
            side = d.half_gap if self.mode == "drive" else -d.half_gap
            self.m = np.array([self.x[0] + side, self.x[1]])

    def predict(self, u: float) -> None:
        """Advance one sample under the effective command ``u``."""
        d = self.d
        if self.mode == "drive" and d.mesh_torque(self.state, u) < 0:
            self.mode = "free"
        x = self.x
        f = d.k * (d.r3 * x[0] - d.r4 * x[2]) + d.c * (d.r3 * x[1] - d.r4 * x[3])
        A = np.eye(5)
        if self.mode == "free":
            A[:4, :4] = d.A["free"][2:, 2:]
            self.m = d.A["free"][:2, :2] @ self.m + d.B["free"][:2] * (u + x[4] / d.kt)
            self.x = A @ x
            J = d.Jp
        else:
            A[:4, :4] = d.A["contact"][2:, 2:]
            A[:4, 4] = d.B["contact"][2:] / d.kt
            self.x = A @ x
            self.x[:4] += d.B["contact"][2:] * u
            J = d.J1
        G = np.array([0.5 * d.dt**2 / J, d.dt / J, -0.5 * d.dt**2 * d.rho / d.J2,
                      -d.dt * d.rho / d.J2, 0.0]) * (BELT_REL * abs(d.r3 * f) + TORQUE_NOISE)
        self.P = A @ self.P @ A.T + np.outer(G, G) + np.diag([0, 0, 0, 0, BIAS_WALK**2])

    @property
    def bias(self) -> float:
        """The Coulomb level's correction, DAC counts (add to the model's)."""
        return -self.x[4] / self.d.kt

    @property
    def state(self) -> np.ndarray:
        """``[th_m, w_m, th_p, w_p, th_l, w_l]``."""
        return np.r_[self.m, self.x[:4]]


def kick(d: HybridDrive, x: np.ndarray, endpoint: float) -> float:
    """The one-sample command (DAC counts, Coulomb level included) that sends the motor side
    (at ``x[0]``, moving at ``x[1]``) to stop inside the gap around the pulley's coast, whose
    end is ``endpoint`` (rad at the pulley).

    The motor side alone: ``a1 = (kt u - Fc) / Jm`` for one sample from its speed ``v0``, then
    ``Fc / Jm`` to a stop; the travel ``v0 h + a1 h^2 / 2 + v1^2 / (2 a2)`` solved for ``a1``.
    It stops at ``t_s`` while the pulley, coasting (``tau``) from ``x[2]``, is still short of
    its end; the aim is the middle of where the motor side then clears both flanks, at its
    stop (below the pulley's place then plus half the gap) and after the coast (above the end
    less half the gap): half-way between the pulley's place at the stop and the end.
    """
    fc = d.coulomb * d.kt
    a2, h, v0 = fc / d.Jm, d.dt, x[1]

    def accel(aim: float) -> float:
        travel = aim - x[0]
        qa, qb = h * h / (2 * a2), h * h / 2 + v0 * h / a2
        qc = v0 * h + v0 * v0 / (2 * a2) - travel
        return (-qb + math.sqrt(max(qb * qb - 4 * qa * qc, 0.0))) / (2 * qa)

    aim = endpoint
    for _ in range(20):  # the aim moves the stop's time a little: a fixed point, fast
        a1 = accel(aim)
        stop = h + max(v0 + a1 * h, 0.0) / a2
        pulley = endpoint - (endpoint - x[2]) * math.exp(-stop / d.coast_tau)
        aim, previous = 0.5 * (endpoint + pulley), aim
        if abs(aim - previous) <= 1e-12:
            break
    return (accel(aim) * d.Jm + fc) / d.kt


def _search(d, N, x0, xT, umax):
    return search_plan(d, N, x0, xT, umax=umax - PLAN_RESERVE, tail=TAIL,
                       tail_torque=TAIL_TORQUE, end_command=None)


def plan_release(d: HybridDrive, distance: float, *, umax: float, count: float,
                 horizon: int | None = None) -> ReleasePlan | None:
    """The release plan of a move of ``distance`` (pulley rad, > 0) from rest on the driving
    flank; None if no horizon of the search has one. ``count`` is
    the pulley encoder's count, rad.

    ``horizon``: the plan's length in samples (default: :data:`HORIZON_MARGIN` times the
    shortest that has a plan, searched from the rigid drive's bang-bang time up to
    :data:`HORIZON_SPAN` times it).
    """
    x0 = np.array([d.half_gap - distance, 0.0, -distance, 0.0, -distance / d.rho, 0.0])
    xT = d.release_state(RELEASE_SPEED * count / d.dt)
    if horizon is None:
        torque = d.kt * (umax - PLAN_RESERVE - d.coulomb)
        inertia = d.J1 + d.J2 / d.rho**2
        bang = 2.0 * math.sqrt(distance * inertia / torque) / d.dt
        first = max(TAIL + 8, math.ceil(bang))
        candidates = range(first, math.ceil(HORIZON_SPAN * bang) + HORIZON_STEP, HORIZON_STEP)
    else:
        candidates = [int(horizon)]
    shortest = None
    for N in candidates:
        found = _search(d, N, x0, xT, umax)
        if found is not None:
            shortest = N
            break
    if shortest is None:
        return None
    if horizon is None:
        # the shortest plan has its constraints tight (HORIZON_MARGIN)
        for N in range(math.ceil(HORIZON_MARGIN * shortest), math.ceil(
                HORIZON_SPAN * shortest) + 1):
            found = _search(d, N, x0, xT, umax)
            if found is not None:
                break
        else:
            N, found = shortest, _search(d, shortest, x0, xT, umax)
    kr, m, u = found
    # the take-up meets the flank at some speed: the same schedule from moving starts
    problem = PlanProblem(d, N, kr, m, umax - PLAN_RESERVE, TAIL, TAIL_TORQUE)
    family = []
    for v in START_SPEEDS:
        w = v * count / d.dt
        start = x0.copy()
        start[1] = start[3] = w
        moving = solve_plan(problem, start, xT, end_command=None)
        if moving is not None:
            family.append((w, moving))
    return ReleasePlan(N, kr, m, u, x0, xT, tuple(family))


class ReleaseController:
    """The rig's controller that stops dead (module docstring): a plan to a release state,
    re-planned while braking, ended by a kick into a free coast.

    Parameters
    ----------
    model : DiscreteModel
        The rig's 4-state count model with ``meta['rig_nonlinearities']`` and
        ``meta['rig_drive']`` (``deadbeat rig identify``).
    umax : float, optional
        The command limit, DAC counts (default: the model's recorded limit).
    horizon : int, optional
        The plan's length in samples (default: the shortest with a plan).

    Notes
    -----
    :meth:`prepare` computes the plan for the error state at the move's start (a second or
    two: call it before the sample loop); :meth:`make_step` runs one sample in closed form.
    Without a plan (a move too short for the one-reversal schedule) every sample is the
    :class:`~deadbeat.synthesis.FrictionBacklashController`'s.
    """

    def __init__(self, model, *, umax=None, horizon: int | None = None,
                 nonlinearities: RigNonlinearities | None = None):
        from ._friction import FrictionBacklashController

        where = f"model '{model.name}'"
        self.fallback = FrictionBacklashController(model, umax=umax,
                                                   nonlinearities=nonlinearities)
        self.model = model
        self.nonlinearities = self.fallback.nonlinearities
        self.umax = self.fallback.umax
        entry = model.meta.get(RIG_DRIVE_KEY)
        if not isinstance(entry, dict) or not isinstance(entry.get("parameters"), dict):
            raise ModelError(f"{where} has no meta['{RIG_DRIVE_KEY}'] (the drive's physical "
                             "parameters): identify the rig with 'deadbeat rig identify'")
        p = entry["parameters"]
        try:
            self.rad = float(p["rad"])
            self.encoder_sign = float(p.get("encoder_sign", 1.0))
        except (KeyError, TypeError, ValueError):
            raise ModelError(f"{where}: meta['{RIG_DRIVE_KEY}']['parameters'] needs 'rad' and "
                             "'encoder_sign' numbers") from None
        if not (math.isfinite(self.rad) and self.rad > 0) or abs(self.encoder_sign) != 1:
            raise ModelError(f"{where}: meta['{RIG_DRIVE_KEY}']['parameters'] has rad "
                             f"{self.rad!r} (positive) and encoder_sign {self.encoder_sign!r} "
                             "(+-1)")
        self.horizon = horizon
        # the drive, checked now rather than at the move's start (a move copies it with the
        # Coulomb level of its direction)
        nl = self.nonlinearities
        self._drive = HybridDrive.from_meta(p, coulomb=nl.coulomb[0],
                                            backlash_counts=nl.backlash, dt=model.dt,
                                            where=where)
        self.reset()

    @property
    def n(self) -> int:
        return 4

    @property
    def coasting(self) -> bool:
        """Whether the pulley's coast after the release is still more than
        :data:`COAST_LEFT` counts from its end (by the drive's coast time constant)."""
        if self.status != "released" or self._coast is None:
            return False
        k0, left = self._coast
        remaining = left * math.exp(-(self._k - k0) * self.drive.dt / self.drive.coast_tau)
        return remaining > COAST_LEFT

    @property
    def m(self) -> int:
        return 1

    def reset(self) -> None:
        """Forget the move (before a new one)."""
        self.fallback.reset()
        self.plan: ReleasePlan | None = None
        self.drive: HybridDrive | None = None
        self.status = "idle"
        self.release_step: int | None = None
        self.endpoint: float | None = None
        self._prepared = False
        self._k = 0
        self._u: np.ndarray | None = None
        self._u_prev = 0.0
        self._release: str | None = None
        self._filter: CoastFilter | None = None
        self._take_up = 0
        self._creep = 0.0
        self._contact = 0
        self._coast: tuple[int, float] | None = None
        self._replans: dict = {}
        self._start_count = 0.0

    def __repr__(self) -> str:
        nl = self.nonlinearities
        return (f"ReleaseController(model={self.model.name!r}, umax={self.umax[0]:g}, "
                f"coulomb={list(nl.coulomb)}, backlash={nl.backlash:g})")

    # ------------------------------------------------------------------ the plan
    def prepare(self, e) -> ReleasePlan | None:
        """Plan the move from the error state ``e`` (counts from the target, at rest);
        None: no release plan, the fallback controller runs the move."""
        e = np.asarray(e, dtype=float).reshape(-1)
        if e.size != 4 or not np.all(np.isfinite(e)):
            raise ModelError(f"e must be 4 finite numbers, got {e.tolist()}")
        self._prepared = True
        if e[0] == 0:
            self.status = "hold"
            return None
        nl = self.nonlinearities
        self.direction = 1.0 if e[0] < 0 else -1.0  # of the counts
        rho = self._drive.rho
        self.load_offset = e[1] - e[0] / rho
        if abs(self.load_offset) > LOAD_CONSISTENCY:
            raise ArgumentError(
                f"the target's load count is {self.load_offset:+.1f} counts from where the "
                f"pulley's target leaves the load with the belt relaxed (pulley / {rho:g}); "
                "the rig cannot hold it at rest: aim the load "
                f"{-e[0] / rho:+.0f} counts from its start")
        level = nl.level(self.direction)
        se = nl.uncertainty.get("coulomb", [0.0, 0.0])
        try:
            self.coulomb_se = float(se[0] if self.direction > 0 else se[1])
        except (TypeError, IndexError, ValueError):
            self.coulomb_se = 0.0
        d = copy.copy(self._drive)
        d.coulomb = level
        self.drive = d
        self.plan = plan = plan_release(d, abs(e[0]) * self.rad, umax=float(self.umax[0]),
                                        count=self.rad, horizon=self.horizon)
        if plan is not None:  # the braking samples' re-plans, set up before the move
            self._replans = {
                plan.steps - k: Replan(PlanProblem(d, plan.steps - k, 0, 0,
                                                   float(self.umax[0]), TAIL, TAIL_TORQUE),
                                       plan.release)
                for k in range(plan.braking_start, plan.replan_end)}
        self.status = "take-up" if self.plan is not None else "fallback"
        return self.plan

    def plan_summary(self) -> dict:
        """What :meth:`prepare` planned, plain JSON: the horizon, the reversal sample, the
        crossing's samples (None without a plan: the fallback runs the move)."""
        p = self.plan
        return {"release": p is not None, "steps": None if p is None else p.steps,
                "reversal": None if p is None else p.reversal,
                "crossing": None if p is None else p.crossing,
                "controller": "release" if p is not None else (
                    "hold" if self.status == "hold" else "friction-backlash")}

    # ------------------------------------------------------------------ one sample
    def _forward(self, e: np.ndarray) -> tuple[float, float]:
        """Pulley and load, rad from the target in the move's direction."""
        s = self.direction
        return s * e[0] * self.rad, s * (e[1] - self.load_offset) * self.rad

    def _command(self, u_forward: float) -> float:
        """The DAC command (rounded, within umax) of a forward command."""
        c = round_half_away(self.direction * self.encoder_sign * u_forward)
        lim = math.floor(float(self.umax[0]))
        return float(min(max(c, -lim), lim))

    def make_step(self, e) -> np.ndarray:
        """The command for the error ``e`` (4 entries); never raises mid-run."""
        e = np.asarray(e, dtype=float).reshape(-1)
        if e.size != 4:
            raise ModelError(f"e must have 4 entries, got {e.size}")
        if not self._prepared:
            self.prepare(e)
        if not np.all(np.isfinite(e)):
            self.status = "solver-failed"
            return np.zeros(1)
        if self.status == "fallback":
            return self.fallback.make_step(e)
        if self.status == "hold":
            return np.zeros(1)
        if self.status == "released":
            self._k += 1
            return np.zeros(1)
        if self.status == "take-up":
            if self._take_up == 0:
                self._start_count = e[0]
            moved = self.direction * (e[0] - self._start_count) >= 1.0
            if not moved and self._take_up < TAKE_UP_MAX:
                # a creep from the identified breakaway level, rising (the level is known
                # within its uncertainty) until the pulley's encoder moves
                nl = self.nonlinearities
                level = nl.level(self.direction)
                start = max(nl.breakaway(self.direction), TAKE_UP_START * level)
                top = max(start, TAKE_UP_STRIBECK * level)
                self._creep = min(start + TAKE_UP_RAMP * self._take_up, top)
                self._take_up += 1
                return np.array([self._command(self._creep)])
            # the flank is met, at some speed: the impact throws the light pulley ahead into
            # the gap and the motor side follows it; CONTACT_SAMPLES at the Coulomb level
            # (the drive glides on) until they move together, the last one's count
            # difference the speed the plan starts from
            self.status = "contact"
            self._contact = 0
        if self.status == "contact":
            if self._contact < CONTACT_SAMPLES:
                self._contact += 1
                return np.array([self._command(self.nonlinearities.level(self.direction))])
            self._begin(e)
        return np.array([self._plan_step(e)])

    def _begin(self, e: np.ndarray) -> None:
        """The plan starts: the motor side on the driving flank, the filter from the counts."""
        d = self.drive
        p, load = self._forward(e)
        speed = self.direction * e[2] * self.rad / d.dt
        x0 = np.array([p + d.half_gap, speed, p, speed, load, speed / d.rho])
        self._filter = CoastFilter(d, x0, self.rad, self.coulomb_se,
                                   speed_var=(START_SPEED_SPREAD * self.rad / d.dt) ** 2)
        self._u = self.plan.commands_from(speed)
        self._k = 0
        self._u_prev = 0.0
        self.status = "drive"

    def _plan_step(self, e: np.ndarray) -> float:
        d, plan, f = self.drive, self.plan, self._filter
        k, N = self._k, plan.steps
        self._k = k + 1
        f.correct(np.array(self._forward(e)))
        z = f.state
        if self._release == "done" or (k > N):
            return 0.0
        if self._release is None and k == N:
            self._release = "now"  # the plan ended without E crossing: release where it is
        zz = z.copy()
        zz[0], zz[1] = zz[2] - d.half_gap, zz[3]  # on the braking flank
        braking = plan.braking_start <= k
        if braking and self._release is None and k < plan.replan_end:
            new = self._replans[N - k].solve(zz, self._u_prev)
            if new is not None:
                self._u[k:] = new
        level = d.coulomb + f.bias
        if self._release == "now":
            self.endpoint = float(d.endpoint_row @ z)
            self._coast = (k, abs(self.endpoint - z[2]) / self.rad)
            c = self._command(kick(d, z, self.endpoint))
            self._release = "done"
            self.status = "released"
            return c
        uk = float(self._u[k])
        self.status = "brake" if braking else ("drive" if k < plan.reversal else "cross")
        if braking:
            # the release: the command that puts E on the target at the sample's end
            ahead = d.A["contact"] @ zz
            row = d.endpoint_row
            if row @ (ahead + d.B["contact"] * uk) <= 0.0:
                uk = float(-(row @ ahead) / (row @ d.B["contact"]))
                lim = float(self.umax[0])
                uk = min(max(uk, -lim - level), lim - level)
                self._release = "now"
                self.release_step = k
        c = self._command(uk + level)
        u_eff = self.direction * self.encoder_sign * c - d.coulomb
        self._u_prev = u_eff
        f.predict(u_eff)
        return c
