"""Design study for issue 14, second part: a stop that ends in a free coast (not a controller).

``rig_stop_study.py`` found that the stop has a precision floor: at rest the mesh carries
no torque, so the pulley and the load coast on after the motor side sticks, and a residual
speed of 0.13 counts per sample is already 5 counts. This study turns the floor into the
stop itself. While the mesh carries no torque, the pulley and the load are a free two-mass
system with viscous drag on the load only, and the point where their coast ends is a
linear function of their state that does not depend on the belt:

    E = th_l + (J2 w_l + rho Jp w_p) / b2      (load shaft; rho = r4 / r3; pulley: rho E)

(``d/dt (J2 w_l + rho Jp w_p) = -b2 w_l + rho tg``: the belt forces are internal, so with
the mesh torque ``tg`` at 0 the integral of ``w_l`` is that momentum over ``b2``). ``E``
moves only under the mesh torque (``dE/dt = rho tg / b2``, load shaft) and stays put across
the crossing.

So the move is planned (the study's hybrid QP: drive flank, crossing, braking flank) not to
rest but to a **release state**: ``E`` at the target, the pulley still moving at ``W_RELEASE``
counts per sample (so that its coast, ``tau w``, ``tau = (J2 + rho^2 Jp) / b2``, starts
outside the settle band: the command changes for the last time before the move counts as
settled), the belt relaxed, and a gentle last ``TAIL`` samples (mesh torque within
``TAIL_TORQUE`` on the braking flank, so that the model's errors move ``E`` little there).
On the braking sample where the state's ``E`` would cross the target, the command is the
one that puts ``E`` on it at the sample's end (``E`` is linear in the state); then one
**kick**: one sample of command that sends the motor side (alone, from the braking flank)
forward across the gap to stop, stuck, at the middle of the gap around the pulley's coast
endpoint (closed form from ``Jm`` and the Coulomb level), and 0 from then on. The pulley and
the load coast to ``E`` touching neither flank.

The plan's model is what ``identify_rig`` finds on the rig (the drive's grey box for the
inertias, belt and viscous terms, the nonlinearity run for the Coulomb level and the
backlash); the belt rows move with the model identified on the default rig. Executions:

- ``release + oracle``: re-planned every sample of the braking phase (up to the tail) from
  the simulator's true state (an oracle no controller has), the kick from it too;
- ``release + encoders``: the same from a Kalman filter of pulley and load (contact or free
  model, motor side dead-reckoned in the gap, a motor-side torque bias, belt-force-proportional
  process noise): the encoders alone;
- ``release + momentum``: that filter fed the drive's whole momentum from a law that knows
  neither belt nor mesh (:class:`MomentumFilter`).

Run: ``python benchmarks/rig_release_study.py`` (about 6 min; ``--move 9000 3000 70`` for
another move, a rig name to run one row; see :func:`main`).
"""

from __future__ import annotations

import math
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import rig_release_moves
import rig_stop_study as study
import scipy.linalg

from deadbeat.hardware import SimRig, load_simrig_config, settling
from deadbeat.hardware._rig_control import RIG_DRIVE_KEY, identify_rig
from deadbeat.synthesis import CoastFilter
from deadbeat.synthesis._release import BIAS_WALK  # the filters' bias random walk

#: The move (pulley / load counts) and its plan's length in samples (the linear bound: 28).
TARGET = (3000.0, 1000.0)
HORIZON = 48
#: The pulley's speed at the release, counts per sample: its coast, tau w, about 32 counts,
#: starts outside the 25-count settle band.
W_RELEASE = 0.8
#: The plan's last samples: mesh torque on the braking flank within this many N m (1 % of the
#: full torque), so that a model error there moves E by little.
TAIL = 6
TAIL_TORQUE = 0.012
#: ... as the study's plan takes it (its last command free: the kick follows).
RELEASE_END = {"end_samples": TAIL, "end_torque": TAIL_TORQUE, "end_command": None}
#: The re-plans stop where the tail begins: a re-plan over a horizon that short drives the tail
#: hard against a model error (on the belt -10 % rig the pulley turned back and the motor side
#: left the flank), the plan's own tail does not.
REPLAN_STOP = TAIL
#: Samples run after the plan (the coast, and the judge's 0.25 s hold).
AFTER = 120
#: The executions compared.
EXECUTIONS = ("oracle", "encoders", "momentum")


def drive_of(result, dt: float) -> study.Drive:
    """The plan's model: what ``identify_rig`` wrote (never the simulator's configuration)."""
    nl = result.nonlinearities
    return study.Drive.from_meta(result.model.meta[RIG_DRIVE_KEY]["parameters"],
                                 coulomb=float(nl.coulomb[0]), backlash_counts=nl.backlash,
                                 dt=dt)


def endpoint_row(d: study.Drive, scale: float) -> np.ndarray:
    """Where the pulley's free coast ends (pulley counts) is this row times the state
    ``[th_m, w_m, th_p, w_p, th_l, w_l]`` (the library's row, in counts)."""
    return scale * d.endpoint_row


def coast_endpoint(d: study.Drive, x: np.ndarray, scale: float) -> float:
    """Where the pulley's free coast ends (pulley counts)."""
    return float(endpoint_row(d, scale) @ x)


def release_state(d: study.Drive, scale: float) -> np.ndarray:
    """The plan's terminal state: the pulley ``tau w`` short of the target at ``W_RELEASE``
    (so that its coast ends on it: ``E`` on the target), the load with it, the belt relaxed,
    the motor side on the braking flank."""
    rho = d.r4 / d.r3
    tau = (d.J2 + rho**2 * d.Jp) / d.b2
    w = W_RELEASE / scale / d.dt
    th = TARGET[0] / scale - tau * w
    return np.array([th - d.half_gap, w, th, w, th / rho, w / rho])


def plan(d, N, kr, m, x0, xT, **options):
    """The study's hybrid plan to the release state ``xT``: its last ``TAIL`` samples gentle
    (mesh torque in ``[-TAIL_TORQUE, 0]``), its last command free (the kick follows)."""
    return study.plan(d, N, kr, m, x0, xT, **RELEASE_END, **options)


def kick(d: study.Drive, x: np.ndarray, endpoint: float) -> float:
    """The one-sample command that sends the motor side (at ``x[0]``, moving at ``x[1]``) to
    stop at the middle of the gap around the pulley's coast endpoint ``endpoint`` (rad at the
    pulley).

    The motor side alone: ``a1 = (kt u - Fc) / Jm`` for one sample from its speed ``v0``, then
    ``Fc / Jm`` to a stop; the travel ``v0 h + a1 h^2 / 2 + v1^2 / (2 a2)`` solved for ``a1``.
    """
    travel = endpoint - x[0]
    fc = d.coulomb * d.kt
    a2, h, v0 = fc / d.Jm, d.dt, x[1]
    qa, qb, qc = h * h / (2 * a2), h * h / 2 + v0 * h / a2, v0 * h + v0 * v0 / (2 * a2) - travel
    a1 = (-qb + math.sqrt(max(qb * qb - 4 * qa * qc, 0.0))) / (2 * qa)
    return (a1 * d.Jm + fc) / d.kt


class Estimator(CoastFilter):
    """The library's filter of pulley, load and a motor-side torque bias
    (:class:`~deadbeat.synthesis.CoastFilter`, rad) on the encoders' counts, started from the
    study's known state."""

    def __init__(self, d: study.Drive, x0: np.ndarray, scale: float, coulomb_se: float):
        super().__init__(d, x0, 1.0 / scale, coulomb_se, speed_var=1e-12)
        self.P[:4, :4] = np.eye(4) * 1e-12

    def correct(self, y) -> None:
        super().correct(np.asarray(y, dtype=float) * self.rad)


class MomentumFilter:
    """The drive's whole momentum from the encoders, on a law that knows neither belt nor mesh.

    With ``Q = rho (Jm th_m + Jp th_p) + J2 th_l`` and ``M = dQ/dt`` (load shaft), the mesh
    and belt forces are internal: ``dM/dt = rho (kt u - Fc) - rho b1 w_m - b2 w_l`` in every
    mode, across the crossing and through the landing's impact (the viscous terms taken on
    the rigid drive, ``M / tau_r``). The Coulomb level ``Fc`` is a state (from the
    identification's value and standard error). ``Q`` is measured while the mesh is in
    contact (``th_m = th_p +- gap / 2``); across the gap the filter predicts only.
    """

    def __init__(self, d: study.Drive, scale: float, coulomb_se: float):
        rho = d.r4 / d.r3
        self.d, self.rho, self.scale = d, rho, scale
        self.tau = (rho**2 * d.J1 + d.J2) / (rho**2 * d.b1 + d.b2)
        a = np.array([[0.0, 1.0, 0.0], [0.0, -1.0 / self.tau, -rho], [0.0, 0.0, 0.0]])
        b = np.array([0.0, rho * d.kt, 0.0])
        M = scipy.linalg.expm(np.block([[a, b[:, None]], [np.zeros((1, 4))]]) * d.dt)
        self.A, self.B = M[:3, :3], M[:3, 3]
        self.x = np.array([0.0, 0.0, d.coulomb * d.kt])
        self.P = np.diag([1e-12, 1e-12, (coulomb_se * d.kt) ** 2])
        self.r = ((rho * d.J1) ** 2 + d.J2**2) / 12.0 / scale**2

    def start(self, th_m, th_p, th_l):
        d = self.d
        self.x[0] = self.rho * (d.Jm * th_m + d.Jp * th_p) + d.J2 * th_l

    def correct(self, y, side: float):
        """``y`` the encoders' counts, ``side`` +-1 the flank in contact."""
        d = self.d
        q = (self.rho * d.J1 * y[0] + d.J2 * y[1]) / self.scale
        q += self.rho * d.Jm * side * d.half_gap
        c = np.array([1.0, 0.0, 0.0])
        k = self.P @ c / (c @ self.P @ c + self.r)
        self.x = self.x + k * (q - self.x[0])
        self.P = self.P - np.outer(k, c @ self.P)

    def predict(self, command: float):
        self.x = self.A @ self.x + self.B * command
        self.P = self.A @ self.P @ self.A.T + np.diag([0.0, 0.0, (BIAS_WALK) ** 2])

    @property
    def coulomb(self) -> float:
        return self.x[2] / self.d.kt


def execute(cfg, d, kr, m, u, x0, xT, *, state: str, coulomb_se: float):
    """One move; ``state``: "oracle", "encoders" (the filter alone) or "momentum" (the filter
    with the momentum filter's M, Coulomb level and, across the gap, motor side)."""
    run = study.Run(cfg)
    scale = run.S
    rho = d.r4 / d.r3
    u = np.array(u, dtype=float)
    est = Estimator(d, x0, scale, coulomb_se)
    mom = MomentumFilter(d, scale, coulomb_se) if state == "momentum" else None
    if mom is not None:
        mom.start(*x0[[0, 2, 4]])
    u_prev, endpoint, release = 0.0, (math.nan, math.nan), None
    row = endpoint_row(d, scale)
    for k in range(HORIZON + AFTER):
        true = run.state()
        if k <= HORIZON and state != "oracle":
            y = run.counts()
            est.correct(y)
            if mom is not None:
                if est.mode != "free":
                    mom.correct(y, 1.0 if est.mode == "drive" else -1.0)
                q, mm = mom.x[0], mom.x[1]
                th_p, w_p, th_l, w_l = est.x[:4]
                if est.mode == "free":  # the motor side: what the momentum leaves to it
                    est.m = np.array([(q - rho * d.Jp * th_p - d.J2 * th_l) / (rho * d.Jm),
                                      (mm - rho * d.Jp * w_p - d.J2 * w_l) / (rho * d.Jm)])
                else:  # the drive's rigid speed carries the momentum the filter sees
                    delta = (mm - rho * d.J1 * w_p - d.J2 * w_l) / (rho * d.J1 + d.J2 / rho)
                    est.x[1] += delta
                    est.x[3] += delta / rho
                    est.m[1] = est.x[1]
                est.x[4] = -(mom.coulomb - d.coulomb) * d.kt
        z = true if state == "oracle" else est.state
        braking = kr + m + 2 <= k < HORIZON
        zz = z.copy()
        zz[0], zz[1] = zz[2] - d.half_gap, zz[3]  # on the braking flank
        if braking and not release and k < HORIZON - REPLAN_STOP:
            new = plan(d, HORIZON - k, 0, 0, zz, xT, u_start=u_prev, soft=True)
            if new is not None:
                u[k:] = new
        level = d.coulomb + (0.0 if state == "oracle" else est.bias)
        if release == "now" or (not release and k == HORIZON):
            e = coast_endpoint(d, z, scale)
            endpoint = (e, coast_endpoint(d, true, scale))
            run.step(kick(d, z, e / scale))
            release = "done"
        elif release == "done" or k >= HORIZON:
            run.step(0.0)
        else:
            uk = u[k]
            if braking:
                # the last braking sample: the command that puts E on the target at its end
                # (E is linear in the state), then the kick
                ahead = d.A["contact"] @ zz
                if row @ (ahead + d.B["contact"] * uk) <= TARGET[0]:
                    uk = (TARGET[0] - row @ ahead) / (row @ d.B["contact"])
                    uk = min(max(uk, -1300 - level), 1300 - level)
                    release = "now"
            # the Coulomb level: the identified one, corrected by the estimator's bias
            c = run.step(uk + level)
            u_prev = c - d.coulomb
            if state != "oracle":
                est.predict(u_prev)
            if mom is not None:
                mom.predict(c)
    h = np.array(run.rows)
    counts = h[:, :2] - 0.5
    settled = settling(counts, TARGET, hold=round(0.25 / cfg.dt))
    final = counts[-1] - np.array(TARGET)
    constant = settled is None or np.ptp(h[settled:, 2]) <= 2
    return settled, final, endpoint, constant


def main(argv: list[str]) -> int:
    """``python rig_release_study.py [--move P L N] [--schedule KR M] [RIG ...]``: the move to
    pulley / load counts P / L in a plan of N samples (default 3000 / 1000 in 48), on the rigs
    whose names start with a RIG word (default all); a known reversal sample and crossing
    skip the search."""
    global TARGET, HORIZON
    warnings.filterwarnings("ignore", module="cvxpy")
    schedule = None
    if argv[:1] == ["--move"]:
        TARGET, HORIZON, argv = (float(argv[1]), float(argv[2])), int(argv[3]), argv[4:]
    if argv[:1] == ["--schedule"]:
        schedule, argv = (int(argv[1]), int(argv[2])), argv[3:]
    t0 = time.perf_counter()
    base = load_simrig_config()
    configs = rig_release_moves.configs()
    if argv:
        wanted = {n for n, _, _ in configs if any(n.startswith(a) for a in argv)}
        configs = [c for c in configs if c[0] in wanted or c[0] == "default"]
    drives, ses = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, cfg, model_of in configs:
            if model_of is None:
                with SimRig(cfg) as rig:
                    res = identify_rig(rig, Path(tmp) / f"{len(drives)}.json", force=True)
                drives[name] = drive_of(res, cfg.dt)
                ses[name] = float(res.nonlinearities.uncertainty["coulomb"][0])
            else:
                drives[name], ses[name] = drives[model_of], ses[model_of]
    scale = base.counts_per_rev / (2 * math.pi)
    d0 = drives["default"]
    x0 = np.array([d0.half_gap, 0, 0, 0, 0, 0.0])
    found = (*schedule, None) if schedule else study.search(
        d0, HORIZON, x0, release_state(d0, scale), **RELEASE_END)
    if found is None:
        print(f"no release plan of {HORIZON} samples")
        return 1
    kr, m, _ = found
    print(f"{TARGET[0]:.0f} / {TARGET[1]:.0f}: release plan of N = {HORIZON} samples, "
          f"reversal at {kr}, crossing {m} samples, "
          f"release at {W_RELEASE} counts/sample (identified in, searched in "
          f"{time.perf_counter() - t0:.0f} s)")
    print(f"{'rig':18} {'coulomb':>8} {'backlash':>8} {'execution':19} {'settled':>8} "
          f"{'pulley':>7} {'load':>6} {'E est':>7} {'E true':>7} {'constant':>8}")
    for name, cfg, _ in configs:
        d = drives[name]
        x0 = np.array([d.half_gap, 0, 0, 0, 0, 0.0])
        xT = release_state(d, scale)
        u = plan(d, HORIZON, kr, m, x0, xT)
        if u is None:
            print(f"{name:18} no plan at reversal {kr}, crossing {m}")
            continue
        for state in EXECUTIONS:
            settled, final, (e_est, e_true), constant = execute(
                cfg, d, kr, m, u, x0, xT, state=state, coulomb_se=ses[name])
            label = f"release + {state}"
            print(f"{name:18} {d.coulomb:8.1f} {2 * d.half_gap * scale:8.1f} {label:19} "
                  f"{str(settled):>8} {final[0]:7.0f} {final[1]:6.0f} "
                  f"{e_est - TARGET[0]:7.1f} {e_true - TARGET[0]:7.1f} {str(constant):>8}",
                  flush=True)
    print(f"total {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
