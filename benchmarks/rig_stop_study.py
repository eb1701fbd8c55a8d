"""Design study for issue 14: what it takes to stop the simulated rig dead (not a controller).

The rig controller on main (:class:`deadbeat.synthesis.FrictionBacklashController`) ends
a 3000/1000 move about one backlash width off. This study asks whether a different
design can stop within 5 counts, and what it needs, before anyone builds it. It uses
the simulated rig's true parameters and, where it says so, its true internal state
(an *oracle* no controller has); every number it prints is a property of the design on
the simulator, measured the same way for every row.

The design studied is a **hybrid plan**: the move is planned on a piecewise-linear
model of the drive with one mesh reversal:

1. *drive*: motor side and pulley one rigid body on the driving flank (mesh torque
   ``tg >= margin``);
2. *free*: the motor side crosses the backlash on its own (its inertia ``Jm = J1 - Jp``,
   Coulomb friction), while the pulley and the load coast on the belt; the crossing
   starts with a command that would pull in contact (a crisp separation) and ends in a
   **planned soft landing** on the braking flank (relative position ``-gap``, relative
   speed 0);
3. *brake*: rigid again, on the braking flank (``tg <= -margin`` until the last samples),
   the pulley's speed never rising again, ending at rest at the target with the belt
   relaxed; the command then goes to 0 and the motor side sticks.

The plan is a QP (minimum jerk of the command, the terminal state and the landing as
equalities, the rest as inequalities; cvxpy with Clarabel), searched over the reversal
sample and the crossing length for a given horizon. Executions compared, 3000/1000
from rest, motor side on the driving flank:

- ``lumped plan``: one rigid-contact model with no gap (what a linear model knows);
- ``hybrid plan``: the hybrid plan, open loop, Coulomb level exact;
- ``hybrid + oracle``: re-planned every sample from the simulator's true state (motor
  side projected onto the pulley while in contact), with the Coulomb level learnt during
  the drive phase from the *encoders* by the drive's momentum balance
  (``rho J1 th_p + J2 th_l``, ``rho = r4 / r3``: belt forces are internal, so the
  estimate does not depend on the belt's stiffness);
- ``hybrid + encoders``: the same, the state from the two encoders only (a Kalman
  filter of pulley and load per mode, the motor side dead-reckoned across the gap).

on the default rig and on the issue's robustness configurations (the plan always uses
the default parameters). Run: ``python benchmarks/rig_stop_study.py`` (about 10 min).
"""

from __future__ import annotations

import math
import sys
import time
import warnings
from dataclasses import replace

import cvxpy as cp
import numpy as np

from deadbeat.hardware import load_simrig_config
from deadbeat.hardware._simrig import SimPlant
from deadbeat.synthesis import HybridDrive

#: Mesh-torque margins of the plan, N m (3 % of the full 1300-count torque): contact must be
#: definite on the driving flank, at the separation and on the braking flank ...
TORQUE_MARGIN = 0.05
#: ... except over the last samples, where the stop needs the mesh torque to go to 0.
END_SAMPLES = 6
#: A settled move: both encoders within this many counts from here to the end of the run.
FINAL_TOL = 5.0
#: Samples run after the plan's end.
AFTER = 60
#: Weight of the soft constraints of the re-plans (violations in N m or rad).
SOFT_WEIGHT = 1e7
#: Kalman filter of ``hybrid + encoders``: speed process noise (rad/s)^2 per sample.
SPEED_NOISE = 4e-3


class Drive(HybridDrive):
    """The drive's hybrid model (rigid mesh in contact, free motor side in the gap): the
    library's :class:`~deadbeat.synthesis.HybridDrive`, built here from a simulator's
    configuration (the study's oracle model)."""

    @classmethod
    def of(cls, cfg):
        return cls(cfg.motor_inertia + cfg.motor_pulley_inertia, cfg.motor_pulley_inertia,
                   cfg.load_inertia, cfg.belt_strands * cfg.belt_stiffness, cfg.belt_damping,
                   cfg.motor_viscous, cfg.load_viscous, cfg.torque_per_count, cfg.motor_radius,
                   cfg.load_radius, cfg.kinetic_friction_counts,
                   0.5 * math.radians(cfg.backlash_deg), cfg.dt)


def phases(N, kr, m):
    return ["contact" if (k < kr or k >= kr + m) else "free" for k in range(N)]


def plan(d, N, kr, m, x0, rest, *, umax=1300.0, coulomb=None, u_start=0.0, soft=False,
         terminal_soft=False, end_samples=END_SAMPLES, end_torque=None, end_command=0.0):
    """The hybrid plan's effective commands (``u - coulomb``), or None if infeasible.

    The plan ends in the state ``rest`` (pulley and load; at rest here, moving in
    ``rig_release_study.py``); over its last ``end_samples`` the braking flank's mesh torque
    only has to be at most 0 (and at least ``-end_torque`` N m, if given); the jerk is taken
    to a final command ``end_command`` (None: the plan's last command is free).
    """
    coulomb = d.coulomb if coulomb is None else coulomb
    u = cp.Variable(N)
    ph = phases(N, kr, m)
    xs = [x0]
    for k in range(N):
        xs.append(d.A[ph[k]] @ xs[-1] + d.B[ph[k]] * u[k])
    hard = [cp.abs(u + coulomb) <= umax]
    inequalities = []  # expressions that must be <= 0
    for k in range(N):
        x, xn = xs[k], xs[k + 1]
        if ph[k] == "contact":
            tg = d.mesh_torque(x, u[k])
            if k < kr:
                inequalities.append((TORQUE_MARGIN if k > 0 else 0.0) - tg)
            elif k < N - end_samples:
                inequalities.append(tg + TORQUE_MARGIN)
            else:
                inequalities.append(tg)
                if end_torque is not None:
                    inequalities.append(-tg - end_torque)
            if k > kr + m:
                inequalities.append(xs[k + 1][3] - xs[k][3])  # braking: never speeding up
        elif k == kr and kr > 0:
            inequalities.append(d.mesh_torque(x, u[k]) + TORQUE_MARGIN)  # crisp separation
        if ph[k] == "free":
            inequalities += [xn[0] - xn[2] - d.half_gap, -d.half_gap - (xn[0] - xn[2])]
        inequalities += [-xn[1], -xn[3]]
    equalities = []
    if m and kr + m <= N:
        xl = xs[kr + m]
        equalities += [xl[0] - xl[2] + d.half_gap, xl[1] - xl[3]]
    xN = xs[N]
    terminal = [xN[i] - rest[i] for i in (2, 3, 4, 5)]
    penalty = 0
    if soft:
        slack = cp.Variable(len(inequalities), nonneg=True)
        hard += [g <= slack[i] for i, g in enumerate(inequalities)]
        penalty = SOFT_WEIGHT * cp.sum(slack)
    else:
        hard += [g <= 0 for g in inequalities]
    hard += [e == 0 for e in equalities]
    if terminal_soft:
        S = 86400 / (2 * math.pi)
        scale = np.array([S, S * d.dt, S, S * d.dt])
        penalty = penalty + 1e6 * cp.sum_squares(cp.multiply(scale, cp.hstack(terminal)))
    else:
        hard += [t == 0 for t in terminal]
    commands = cp.hstack([np.array([u_start]), u]
                         + ([] if end_command is None else [np.array([end_command])]))
    smooth = cp.sum_squares(cp.diff(commands, min(3, commands.shape[0] - 1)))
    prob = cp.Problem(cp.Minimize(penalty + smooth), hard)
    try:
        prob.solve(solver=cp.CLARABEL)
    except cp.SolverError:
        return None
    return u.value if prob.status in ("optimal", "optimal_inaccurate") else None


def search(d, N, x0, rest, **options):
    """The smoothest feasible reversal sample and crossing length for horizon N (``options``:
    :func:`plan`'s)."""
    end = options.get("end_command", 0.0)
    best = None
    for kr in range(N // 5, 3 * N // 4):
        for m in (3, 4, 5, 6, 8):
            u = plan(d, N, kr, m, x0, rest, **options)
            if u is not None:
                cost = float(np.sum(np.diff(np.r_[0.0, u, [] if end is None else [end]], 3) ** 2))
                if best is None or cost < best[0]:
                    best = (cost, kr, m, u)
    return None if best is None else best[1:]


class Run:
    """One move on the simulated plant; records both encoders and the command."""

    def __init__(self, cfg):
        self.plant = SimPlant(cfg)
        self.plant.th_m = 0.5 * math.radians(cfg.backlash_deg)  # on the driving flank
        self.S = cfg.counts_per_rev / (2 * math.pi)
        self.rows = []
        self.coulomb = math.nan  # the Coulomb level the execution used last

    def counts(self):
        p = self.plant
        return np.array([math.floor(self.S * p.th_p), math.floor(self.S * p.th_l)]) + 0.5

    def state(self):
        p = self.plant
        return np.array([p.th_m, p.w_m, p.th_p, p.w_p, p.th_l, p.w_l])

    def step(self, command, umax=1300):
        c = int(max(-umax, min(umax, round(command))))
        self.plant.apply([c])
        self.plant.advance(self.plant.config.dt)
        self.rows.append((*self.counts(), c))
        return c

    def verdict(self, target):
        h = np.array(self.rows)
        ok = (np.abs(h[:, 0] - 0.5 - target[0]) <= FINAL_TOL) & (
            np.abs(h[:, 1] - 0.5 - target[1]) <= FINAL_TOL)
        settled = next((i + 1 for i in range(len(ok)) if ok[i:].all()), None)
        return settled, h[-1, 0] - 0.5 - target[0], h[-1, 1] - 0.5 - target[1]


class MomentumFriction:
    """The Coulomb level from the encoders over the drive phase, by the momentum balance."""

    def __init__(self, d):
        self.d, self.samples = d, []

    def add(self, y3, c2):
        d = self.d
        rho = d.r4 / d.r3
        S = 86400 / (2 * math.pi)
        th = [(rho * d.J1 * a + d.J2 * b) / S for a, b in y3]
        vp = (y3[2][0] - y3[0][0]) / (2 * d.dt * S)
        vl = (y3[2][1] - y3[0][1]) / (2 * d.dt * S)
        acc = (th[2] - 2 * th[1] + th[0]) / d.dt**2 + rho * d.b1 * vp + d.b2 * vl
        self.samples.append(0.5 * (c2[0] + c2[1]) - acc / (rho * d.kt))

    @property
    def level(self):
        return float(np.mean(self.samples))


def open_loop(cfg, d, u, coulomb):
    run = Run(cfg)
    run.coulomb = coulomb
    for k in range(len(u) + AFTER):
        run.step(u[k] + coulomb if k < len(u) else 0.0)
    return run


def lumped_plan(d, N, x0, rest):
    """One rigid-contact model, no gap: the best a linear model's plan can do."""
    u = cp.Variable(N)
    xs = [x0]
    for k in range(N):
        xs.append(d.A["contact"] @ xs[-1] + d.B["contact"] * u[k])
    cons = [cp.abs(u + d.coulomb) <= 1300, xs[N][2] == rest[2], xs[N][3] == 0,
            xs[N][4] == rest[4], xs[N][5] == 0] + [xs[k][3] >= 0 for k in range(1, N + 1)]
    smooth = cp.sum_squares(cp.diff(cp.hstack([np.zeros(1), u, np.zeros(1)]), 3))
    cp.Problem(cp.Minimize(smooth), cons).solve(solver=cp.CLARABEL)
    return u.value


def closed_loop(cfg, d, N, kr, m, u, x0, rest, *, oracle: bool):
    """Re-plan every sample: drive phase (learning friction), crossing open loop, braking."""
    run = Run(cfg)
    u = np.array(u, dtype=float)
    friction = MomentumFriction(d)
    coulomb, u_prev = d.coulomb, 0.0
    ys, cs = [], [0.0]
    mode = "drive"
    z = x0.copy()
    P = np.eye(4) * 1e-12
    C = np.zeros((2, 4))
    C[0, 0] = C[1, 2] = 86400 / (2 * math.pi)
    R = np.eye(2) / 12.0  # the encoders' quantization
    for k in range(N + AFTER):
        y = run.counts()
        ys.append(y)
        if oracle:
            z = run.state()
            mode = "drive" if k < kr else ("free" if k < kr + m else "brake")
        elif k <= N:
            K = P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
            z[2:] = z[2:] + K @ (y - C @ z[2:])
            P = (np.eye(4) - K @ C) @ P
            if mode == "free" and z[0] - z[2] <= -d.half_gap:
                mode = "brake"
                z[3] = (d.Jm * z[1] + d.Jp * z[3]) / d.J1
        if mode != "free":
            z[0] = z[2] + (d.half_gap if mode == "drive" else -d.half_gap)
            z[1] = z[3]
        if 3 <= k < kr - 1:
            friction.add(ys[-3:], cs[-2:])
        new = None
        if 4 <= k <= kr - 2 and mode == "drive":
            new = plan(d, N - k, kr - k, m, z, rest, coulomb=friction.level, u_start=u_prev,
                       soft=True)
            if new is not None:
                coulomb = friction.level
        elif mode == "brake" and k < N - 1 and (not oracle or k >= kr + m + 2):
            new = plan(d, N - k, 0, 0, z, rest, coulomb=coulomb, u_start=u_prev, soft=True,
                       terminal_soft=N - k < END_SAMPLES)
        if new is not None:
            u[k:] = new
        run.coulomb = coulomb
        c = run.step(u[k] + coulomb if k < N else 0.0)
        cs.append(c)
        u_prev = c - coulomb
        if not oracle and k < N:
            if mode == "drive" and d.mesh_torque(z, u_prev) < 0:
                mode = "free"
            ph = "free" if mode == "free" else "contact"
            z = d.A[ph] @ z + d.B[ph] * u_prev
            Ai = d.A[ph][2:, 2:]
            P = Ai @ P @ Ai.T + np.diag([1e-10, SPEED_NOISE, 1e-10, 0.1 * SPEED_NOISE])
    return run


def main() -> int:
    warnings.filterwarnings("ignore", module="cvxpy")
    base = load_simrig_config()
    d = Drive.of(base)
    S = base.counts_per_rev / (2 * math.pi)
    target = (3000.0, 1000.0)
    T = target[0] / S
    x0 = np.array([d.half_gap, 0, 0, 0, 0, 0.0])
    rest = np.array([T - d.half_gap, 0, T, 0, T * d.r3 / d.r4, 0])
    t0 = time.perf_counter()
    N = 48
    found = search(d, N, x0, rest)
    if found is None:
        print(f"no hybrid plan of {N} samples")
        return 1
    kr, m, u = found
    u_lumped = lumped_plan(d, N, x0, rest)
    print(f"hybrid plan: N = {N} samples ({N * base.dt:.3f} s; the linear bound is 28), "
          f"reversal at {kr}, crossing {m} samples; searched in {time.perf_counter() - t0:.1f} s")
    configs = [
        ("default", base),
        ("friction -30%", replace(base, kinetic_friction_counts=224, static_friction_counts=245)),
        ("friction +30%", replace(base, kinetic_friction_counts=416, static_friction_counts=455)),
        ("belt +10%", replace(base, belt_stiffness=base.belt_stiffness * 1.1)),
        ("belt -10%", replace(base, belt_stiffness=base.belt_stiffness * 0.9)),
        ("backlash 0.25 deg", replace(base, backlash_deg=0.25)),
        ("backlash 1.0 deg", replace(base, backlash_deg=1.0)),
    ]
    print(f"{'rig':18} {'execution':18} {'settled':>8} {'pulley':>8} {'load':>8} "
          f"{'coulomb':>8}")
    for name, cfg in configs:
        rows = [("lumped plan", open_loop(cfg, d, u_lumped, d.coulomb)),
                ("hybrid plan", open_loop(cfg, d, u, d.coulomb)),
                ("hybrid + oracle", closed_loop(cfg, d, N, kr, m, u, x0, rest, oracle=True)),
                ("hybrid + encoders", closed_loop(cfg, d, N, kr, m, u, x0, rest, oracle=False))]
        for label, run in rows:
            settled, ep, el = run.verdict(target)
            print(f"{name:18} {label:18} {str(settled):>8} {ep:8.1f} {el:8.1f} "
                  f"{run.coulomb:8.1f}", flush=True)
    print(f"total {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
