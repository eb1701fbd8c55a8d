"""The release move's plan: the rig's hybrid drive model and its quadratic programs.

The drive (:class:`HybridDrive`) is the identified grey box of the rig (motor side ``Jm``,
pulley ``Jp``, a belt of stiffness ``k`` and damping ``c`` between radii ``r3`` and ``r4``,
the load ``J2``, viscous terms ``b1`` and ``b2``, torque per DAC count ``kt``) with the
gearhead's backlash between the motor side and the pulley: in **contact** the mesh is rigid
(motor side and pulley one inertia ``J1``), in the gap (**free**) the motor side moves alone.
Its state is ``[th_m, w_m, th_p, w_p, th_l, w_l]`` (rad, rad/s, the move's direction
positive) and its input the *effective* command ``u``: DAC counts less the Coulomb level,
which the caller adds.

The plan is one quadratic program per schedule: the mesh drives the pulley up to the
reversal sample ``kr``, the motor side crosses the gap in ``m`` samples and lands on the
braking flank, which it keeps to the end; the mesh torque keeps a margin of its sign in each
phase (contact definite, the crossing crisp), the speeds never go negative and, once braking,
never rise again; the last samples' mesh torque stays in a narrow band; the command's
third difference is minimized. The state is condensed (``x_k = F_k x0 + G_k u``) and the
program solved by Clarabel; :func:`search_plan` finds the schedule.

The re-plans of the braking phase (all contact) are the same program from the state of the
sample, with its inequalities soft (a model error must not leave no plan): one to three
milliseconds each in Clarabel on a 24-sample horizon.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
import scipy.sparse as sp

from ..errors import ModelError

__all__ = ["HybridDrive", "PlanProblem", "solve_plan", "search_plan"]

#: Mesh-torque margin of the plan, N m (3 % of the full 1300-count torque on the paper's rig):
#: contact must be definite on the driving flank, at the separation and on the braking flank.
TORQUE_MARGIN = 0.05
#: Weight of the soft constraints' violations (N m or rad) in the re-plans.
SOFT_WEIGHT = 1e7
#: The crossings' lengths a schedule search tries, samples.
CROSSINGS = (3, 4, 5, 6, 8)


@dataclass
class HybridDrive:
    """The drive's hybrid model: rigid mesh in contact, the motor side free in the gap.

    Parameters are SI (the model file's ``meta['rig_drive']['parameters']``); ``coulomb`` is
    the Coulomb level in DAC counts and ``half_gap`` half the backlash, rad at the pulley.
    """

    J1: float
    Jp: float
    J2: float
    k: float
    c: float
    b1: float
    b2: float
    kt: float
    r3: float
    r4: float
    coulomb: float
    half_gap: float
    dt: float
    A: dict = field(init=False, repr=False)
    B: dict = field(init=False, repr=False)

    def __post_init__(self) -> None:
        values = [self.J1, self.Jp, self.J2, self.k, self.c, self.b1, self.b2, self.kt,
                  self.r3, self.r4, self.half_gap, self.dt]
        if not all(math.isfinite(v) and v > 0 for v in values) or self.J1 <= self.Jp:
            raise ModelError(f"the hybrid drive needs positive parameters and J1 > Jp, got "
                             f"{self!r}")
        self.Jm = self.J1 - self.Jp
        self.rho = self.r4 / self.r3
        #: the belt force's row of the state (N per rad, N s per rad)
        self.belt = np.array([0, 0, self.k * self.r3, self.c * self.r3,
                              -self.k * self.r4, -self.c * self.r4])
        load = (self.r4 * self.belt - np.array([0, 0, 0, 0, 0, self.b2])) / self.J2
        contact = np.zeros((6, 6))
        contact[0, 1] = contact[2, 3] = contact[4, 5] = 1
        row = -self.r3 * self.belt / self.J1
        row[3] -= self.b1 / self.J1
        contact[1] = contact[3] = row
        contact[5] = load
        free = np.zeros((6, 6))
        free[0, 1] = free[2, 3] = free[4, 5] = 1
        free[1, 1] = -self.b1 / self.Jm
        free[3] = -self.r3 * self.belt / self.Jp
        free[5] = load
        gains = {"contact": self.kt / self.J1, "free": self.kt / self.Jm}
        self.A, self.B = {}, {}
        for name, Ac in (("contact", contact), ("free", free)):
            Bc = np.zeros(6)
            Bc[1] = gains[name]
            if name == "contact":
                Bc[3] = gains[name]
            M = scipy.linalg.expm(np.block([[Ac, Bc[:, None]], [np.zeros((1, 7))]]) * self.dt)
            self.A[name], self.B[name] = M[:6, :6], M[:6, 6]
        # the mesh torque in contact: torque_row @ x + torque_gain * u
        f = self.r3 * self.belt
        self.torque_row = (1 - self.Jp / self.J1) * f
        self.torque_row[3] -= self.Jp * self.b1 / self.J1
        self.torque_gain = self.Jp * self.kt / self.J1
        #: where the free coast of pulley and load ends (pulley rad) is this row times the
        #: state: ``rho (th_l + (J2 w_l + rho Jp w_p) / b2)`` (the belt forces are internal)
        self.endpoint_row = self.rho * np.array(
            [0.0, 0.0, 0.0, self.rho * self.Jp / self.b2, 1.0, self.J2 / self.b2])
        #: the free coast's time constant, s
        self.coast_tau = (self.J2 + self.rho**2 * self.Jp) / self.b2

    @classmethod
    def from_meta(cls, parameters: dict[str, Any], *, coulomb: float, backlash_counts: float,
                  dt: float, where: str = "model") -> HybridDrive:
        """The drive of ``meta['rig_drive']['parameters']`` with the identified Coulomb level
        (DAC counts) and backlash (pulley encoder counts)."""
        need = ("J1", "Jp", "J2", "k", "c", "b1", "b2", "kt", "r3", "r4", "rad")
        missing = [n for n in need if n not in parameters]
        if missing:
            raise ModelError(f"{where}: meta['rig_drive']['parameters'] lacks "
                             f"{', '.join(missing)} (identify the rig with deadbeat rig "
                             "identify)")
        try:
            p = {n: float(parameters[n]) for n in need}
        except (TypeError, ValueError) as exc:
            raise ModelError(f"{where}: meta['rig_drive']['parameters'] must be numbers: "
                             f"{exc}") from None
        try:
            return cls(p["J1"], p["Jp"], p["J2"], p["k"], p["c"], p["b1"], p["b2"], p["kt"],
                       p["r3"], p["r4"], float(coulomb),
                       0.5 * float(backlash_counts) * p["rad"], float(dt))
        except ModelError as exc:
            raise ModelError(f"{where}: {exc}") from None

    def mesh_torque(self, x, u):
        """Torque the rigid mesh passes to the pulley under the effective command ``u``
        (numbers, or expressions of a modelling layer such as cvxpy's)."""
        return self.torque_row @ x + self.torque_gain * u

    def release_state(self, speed: float) -> np.ndarray:
        """The plan's end relative to the target (pulley at 0): the pulley ``tau w`` short of
        it at ``speed`` (rad/s, so that its coast ends on it), the load with it, the belt
        relaxed, the motor side on the braking flank."""
        th = -self.coast_tau * speed
        return np.array([th - self.half_gap, speed, th, speed, th / self.rho,
                         speed / self.rho])


def _phases(N: int, kr: int, m: int) -> list[str]:
    return ["contact" if (k < kr or k >= kr + m) else "free" for k in range(N)]


@dataclass
class PlanProblem:
    """One schedule's program: the end of the plan's tail, its last command free or not.

    ``tail`` samples at the end keep the braking flank's mesh torque in
    ``[-tail_torque, 0]``; ``umax`` bounds ``u + coulomb``.
    """

    drive: HybridDrive
    N: int
    kr: int
    m: int
    umax: float
    tail: int
    tail_torque: float

    def condensed(self, x0: np.ndarray):
        """``X = F x0 + G u`` stacked over samples 0..N (6 rows each)."""
        d, N = self.drive, self.N
        ph = _phases(N, self.kr, self.m)
        F = np.empty((N + 1, 6, 6))
        G = np.zeros((N + 1, 6, N))
        F[0] = np.eye(6)
        for k in range(N):
            A, B = d.A[ph[k]], d.B[ph[k]]
            F[k + 1] = A @ F[k]
            G[k + 1] = A @ G[k]
            G[k + 1][:, k] += B
        return ph, F, G

    def rows(self, x0: np.ndarray, xT: np.ndarray):
        """The program's constraints as ``(Aeq, beq, Ain, bin)``: ``Aeq u = beq`` and
        ``Ain u <= bin`` (the command bounds included)."""
        d, N, kr, m = self.drive, self.N, self.kr, self.m
        ph, F, G = self.condensed(x0)
        X0 = F @ x0  # (N+1, 6)
        ins: list[tuple[np.ndarray, float]] = []  # (a, b): a u + b <= 0

        def lin(k, i):
            return G[k][i], X0[k][i]

        def torque(k):
            a = d.torque_row @ G[k]
            a = a.copy()
            a[k] += d.torque_gain
            return a, float(d.torque_row @ X0[k])

        for k in range(N):
            if ph[k] == "contact":
                a, b = torque(k)
                if k < kr:
                    ins.append((-a, (TORQUE_MARGIN if k > 0 else 0.0) - b))
                elif k < N - self.tail:
                    ins.append((a, b + TORQUE_MARGIN))
                else:
                    ins.append((a, b))
                    ins.append((-a, -b - self.tail_torque))
                if k > kr + m:
                    a1, b1 = lin(k + 1, 3)
                    a0, b0 = lin(k, 3)
                    ins.append((a1 - a0, b1 - b0))
            elif k == kr and kr > 0:
                a, b = torque(k)
                ins.append((a, b + TORQUE_MARGIN))
            if ph[k] == "free":
                a0, b0 = lin(k + 1, 0)
                a2, b2 = lin(k + 1, 2)
                ins.append((a0 - a2, b0 - b2 - d.half_gap))
                ins.append((a2 - a0, b2 - b0 - d.half_gap))
            # the speeds never go negative (in contact the two rows are one: the soft re-plans
            # weigh a negative speed twice, which the braking needs against a belt softer than
            # the model's)
            for i in (1, 3):
                a, b = lin(k + 1, i)
                ins.append((-a, -b))
        eqs: list[tuple[np.ndarray, float]] = []
        if m and kr + m <= N:
            a0, b0 = lin(kr + m, 0)
            a2, b2 = lin(kr + m, 2)
            a1, b1 = lin(kr + m, 1)
            a3, b3 = lin(kr + m, 3)
            eqs += [(a0 - a2, b0 - b2 + d.half_gap), (a1 - a3, b1 - b3)]
        for i in (2, 3, 4, 5):
            a, b = lin(N, i)
            eqs.append((a, b - xT[i]))
        Aeq = np.array([a for a, _ in eqs])
        beq = -np.array([b for _, b in eqs])
        Ain = np.array([a for a, _ in ins])
        bin_ = -np.array([b for _, b in ins])
        return Aeq, beq, Ain, bin_

    def objective(self, u_start: float, end_command: float | None):
        """``(P, q, r)`` of the third differences of ``[u_start, u, end_command]``:
        ``u' P u + 2 q' u + r``."""
        N = self.N
        L = N + 1 + (0 if end_command is None else 1)
        order = min(3, L - 1)
        D = np.diff(np.eye(L), order, axis=0)
        Du = D[:, 1:N + 1]
        c = D[:, 0] * u_start + (0.0 if end_command is None else D[:, N + 1] * end_command)
        return Du.T @ Du, Du.T @ c, float(c @ c)


def solve_plan(problem: PlanProblem, x0: np.ndarray, xT: np.ndarray, *, u_start: float = 0.0,
               end_command: float | None = 0.0, soft: bool = False) -> np.ndarray | None:
    """The plan's effective commands, or None if the program is infeasible.

    ``soft``: the inequalities (not the command bounds, not the equalities) may be violated at
    :data:`SOFT_WEIGHT` per unit (the re-plans: a model error must not leave no plan).
    """
    found = _solve(problem, x0, xT, u_start, end_command, soft)
    return None if found is None else found[0]


def _bounds(problem: PlanProblem) -> tuple[np.ndarray, np.ndarray]:
    """``|u + coulomb| <= umax`` as rows ``A u <= b``."""
    N, c = problem.N, problem.drive.coulomb
    return (np.vstack([np.eye(N), -np.eye(N)]),
            np.r_[np.full(N, problem.umax - c), np.full(N, problem.umax + c)])


def _solve(problem, x0, xT, u_start, end_command, soft):
    """``(u, slack)`` of the program (``slack`` the soft inequalities' violations, zeros when
    hard), or None."""
    import clarabel

    N = problem.N
    Aeq, beq, Ain, bin_ = problem.rows(x0, xT)
    P, q, _ = problem.objective(u_start, end_command)
    n_in = Ain.shape[0]
    box, box_b = _bounds(problem)
    if soft:
        nv = N + n_in
        Pf = np.zeros((nv, nv))
        Pf[:N, :N] = 2 * P
        qf = np.r_[2 * q, np.full(n_in, SOFT_WEIGHT)]
        A = np.block([
            [Aeq, np.zeros((Aeq.shape[0], n_in))],
            [Ain, -np.eye(n_in)],
            [np.zeros((n_in, N)), -np.eye(n_in)],
            [box, np.zeros((2 * N, n_in))],
        ])
        b = np.r_[beq, bin_, np.zeros(n_in), box_b]
        cones = [clarabel.ZeroConeT(Aeq.shape[0]),
                 clarabel.NonnegativeConeT(2 * n_in + 2 * N)]
    else:
        Pf, qf = 2 * P, 2 * q
        A = np.vstack([Aeq, Ain, box])
        b = np.r_[beq, bin_, box_b]
        cones = [clarabel.ZeroConeT(Aeq.shape[0]), clarabel.NonnegativeConeT(n_in + 2 * N)]
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    solver = clarabel.DefaultSolver(sp.csc_matrix(np.triu(Pf)), qf, sp.csc_matrix(A), b, cones,
                                    settings)
    sol = solver.solve()
    if str(sol.status) not in ("Solved", "AlmostSolved"):
        return None
    x = np.asarray(sol.x, dtype=float)
    return x[:N], (x[N:] if soft else np.zeros(n_in))


def search_plan(drive: HybridDrive, N: int, x0: np.ndarray, xT: np.ndarray, *, umax: float,
                tail: int, tail_torque: float, end_command: float | None = None):
    """The smoothest feasible schedule of horizon ``N``: ``(kr, m, u)`` or None."""
    best = None
    for kr in range(N // 5, 3 * N // 4):
        for m in CROSSINGS:
            prob = PlanProblem(drive, N, kr, m, umax, tail, tail_torque)
            u = solve_plan(prob, x0, xT, end_command=end_command)
            if u is not None:
                cost = float(np.sum(np.diff(np.r_[0.0, u, [] if end_command is None
                                                  else [end_command]], 3) ** 2))
                if best is None or cost < best[0]:
                    best = (cost, kr, m, u)
    return None if best is None else best[1:]




class Replan:
    """The soft re-plan of one all-contact program, set up for solving it every sample.

    Its rows do not depend on the start and its right-hand sides are affine in the contact
    state ``z`` (its linear cost in the previous command), so the matrices are built once
    and a sample only forms two vectors before Clarabel solves it (iterative refinement off:
    the commands agree with :func:`solve_plan`'s to about 1e-7 DAC counts, a third faster).
    """

    def __init__(self, problem: PlanProblem, xT: np.ndarray, *,
                 end_command: float | None = None):
        import clarabel

        if problem.kr or problem.m:
            raise ModelError("a re-plan is all contact (kr = m = 0)")
        self.N = N = problem.N
        xT = np.asarray(xT, dtype=float)
        Aeq, beq0, Ain, bin0 = problem.rows(np.zeros(6), xT)
        unit = [problem.rows(e, xT) for e in np.eye(6)]
        beq_z = np.array([u[1] - beq0 for u in unit]).T
        bin_z = np.array([u[3] - bin0 for u in unit]).T
        P, q0, _ = problem.objective(0.0, end_command)
        _, q1, _ = problem.objective(1.0, end_command)
        n_eq, n_in = Aeq.shape[0], Ain.shape[0]
        box, box_b = _bounds(problem)
        nv = N + n_in
        Pf = np.zeros((nv, nv))
        Pf[:N, :N] = 2 * P
        self.P = sp.csc_matrix(np.triu(Pf))
        self.A = sp.csc_matrix(np.block([
            [Aeq, np.zeros((n_eq, n_in))],
            [Ain, -np.eye(n_in)],
            [np.zeros((n_in, N)), -np.eye(n_in)],
            [box, np.zeros((2 * N, n_in))],
        ]))
        self.b0 = np.r_[beq0, bin0, np.zeros(n_in), box_b]
        self.b_z = np.vstack([beq_z, bin_z, np.zeros((n_in + 2 * N, 6))])
        self.q0 = np.r_[2 * q0, np.full(n_in, SOFT_WEIGHT)]
        self.q_u = np.r_[2 * (q1 - q0), np.zeros(n_in)]
        self.cones = [clarabel.ZeroConeT(n_eq), clarabel.NonnegativeConeT(2 * n_in + 2 * N)]
        self.settings = clarabel.DefaultSettings()
        self.settings.verbose = False
        self.settings.iterative_refinement_enable = False
        self._clarabel = clarabel

    def solve(self, z: np.ndarray, u_start: float) -> np.ndarray | None:
        """The effective commands from the contact state ``z`` after ``u_start``, or None."""
        solver = self._clarabel.DefaultSolver(self.P, self.q0 + self.q_u * u_start, self.A,
                                              self.b0 + self.b_z @ z, self.cones, self.settings)
        sol = solver.solve()
        if str(sol.status) not in ("Solved", "AlmostSolved"):
            return None
        return np.asarray(sol.x[:self.N], dtype=float)
