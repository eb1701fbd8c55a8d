"""The saturation-aware controller: per-step time, and settle steps against the physical limit.

1. Per-step controller time (median, 99th percentile, max, in ms) in Python for
   the 3000/1000-count move on ``experiment`` (umax 1300): the controller's
   fixed-structure OSQP problem, set up once and warm-started from the
   previous plan, against the same controller whose every QP is a cvxpy
   problem re-built from scratch (same matrices, same OSQP tolerances). Ratios
   printed; the first step (the horizon search from nothing) is shown apart.
2. Settle steps (tolerance 0.5 count) against the minimum-time bound (the LP
   bound of ``min_time_sequence``: 13 and 55 steps), as a ratio, for both modes
   on the exact model and for the robust mode under the belt-mode errors of
   the acceptance tests (frequency -10..+10 %, decay rate -+20 %, and their
   corner combinations).
3. The belt-drive table: saturated deadbeat, the saturating controller and the
   ZVD-shaped rigid-body move (open loop): time to settle and peak command.

Run: ``python benchmarks/saturating.py``.
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import scipy.linalg

from deadbeat.analysis import simulate_closed_loop
from deadbeat.models import load_model
from deadbeat.synthesis import (
    LinearFeedback,
    SaturatingController,
    deadbeat_gain,
    min_time_sequence,
    shaped_move,
)
from deadbeat.synthesis._saturating import FEASIBILITY_TOL

UMAX = 1300.0
TOL = 0.5
MOVES = {"30/10": [-30.0, -10.0, 0.0, 0.0], "3000/1000": [-3000.0, -1000.0, 0.0, 0.0]}
SINGLE = [(-0.10, 0.0), (-0.05, 0.0), (0.05, 0.0), (0.10, 0.0), (0.0, -0.20), (0.0, 0.20)]
CORNERS = [(f, d) for f in (-0.10, 0.10) for d in (-0.20, 0.20)]


def belt_mode_changed(model, frequency, decay):
    """The complex pair's ``Im s`` scaled by ``1 + frequency``, ``-Re s`` by ``1 + decay``."""
    A = model.A
    T, Z, r = scipy.linalg.schur(A, output="real", sort=lambda re, im: abs(im) < 1e-6)
    X = scipy.linalg.solve_sylvester(T[:r, :r], -T[r:, r:], -T[:r, r:])
    S = np.eye(A.shape[0])
    S[:r, r:] = X
    lam, W = np.linalg.eig(T[r:, r:])
    s = np.log(lam.astype(complex)) / model.dt
    s = s.real * (1 + decay) + 1j * s.imag * (1 + frequency)
    D = scipy.linalg.block_diag(T[:r, :r], (W @ np.diag(np.exp(s * model.dt)) @
                                            np.linalg.inv(W)).real)
    return model.replace(A=Z @ S @ D @ np.linalg.inv(S) @ Z.T)


class _Result:
    def __init__(self, x, status_val):
        self.x = x
        self.y = np.zeros(0)

        class Info:
            pass

        self.info = Info()
        self.info.status_val = status_val
        self.info.iter = 0


class RebuiltEveryStep(SaturatingController):
    """The same controller, each QP a fresh cvxpy problem (the baseline)."""

    def _solve(self, e, steps):
        import cvxpy as cp
        import osqp

        qp = self.qp
        lo, hi = qp.bounds(e, steps)
        z = cp.Variable(qp.n_variables)
        rows = np.isfinite(lo) | np.isfinite(hi)
        Acon = qp.Acon[rows]
        lo_f, hi_f = lo[rows], hi[rows]
        eq = lo_f == hi_f
        cons = [Acon[eq] @ z == lo_f[eq]]
        ineq_lo = ~eq & np.isfinite(lo_f)
        ineq_hi = ~eq & np.isfinite(hi_f)
        cons += [Acon[ineq_lo] @ z >= lo_f[ineq_lo], Acon[ineq_hi] @ z <= hi_f[ineq_hi]]
        nu = qp.horizon * qp.m
        obj = 0.5 * cp.sum_squares(z[:nu]) + qp.q @ z
        prob = cp.Problem(cp.Minimize(obj), cons)
        self.solves += 1
        try:
            prob.solve(solver=cp.OSQP, eps_abs=qp.settings["eps_abs"],
                       eps_rel=qp.settings["eps_rel"], max_iter=qp.settings["max_iter"],
                       polish=True, warm_start=False)
        except cp.error.SolverError:
            return _Result(np.full(qp.n_variables, np.nan), -1), False, False
        ok = prob.status in ("optimal", "optimal_inaccurate") and z.value is not None
        x = z.value if ok else np.full(qp.n_variables, np.nan)
        return _Result(x, osqp.SolverStatus.OSQP_SOLVED), ok, ok and x[-1] <= FEASIBILITY_TOL

    def _store(self, res):
        self._plan = res.x[: self.max_horizon * self.m].copy()
        self._warm = None


def step_times(controller, model, e0, steps):
    controller.reset()
    e = np.asarray(e0, dtype=float)
    times, statuses = [], []
    for _ in range(steps):
        t0 = time.perf_counter()
        u = controller.make_step(e)
        times.append(time.perf_counter() - t0)
        statuses.append(controller.status)
        e = model.A @ e + model.B @ u
    return np.array(times) * 1e3, statuses, e


def stats(t):
    return f"median {np.median(t):8.3f}  p99 {np.percentile(t, 99):8.3f}  max {t.max():8.3f}"


def main() -> None:
    warnings.filterwarnings("ignore", message="Solution may be inaccurate")
    model = load_model("experiment")
    e0 = MOVES["3000/1000"]
    print("1. per-step controller time, 3000/1000 move on experiment (ms)")
    for mode in ("time-optimal", "robust"):
        fast = SaturatingController(model, umax=UMAX, mode=mode)
        slow = RebuiltEveryStep(model, umax=UMAX, mode=mode)
        tf, sf, ef = step_times(fast, model, e0, 70)
        ts, ss, es = step_times(slow, model, e0, 70)
        same = sum(a == b for a, b in zip(sf, ss, strict=True))
        qp = np.array([s != "terminal" for s in sf]) & np.array([s != "terminal" for s in ss])
        print(f"  {mode}: {qp.sum()} QP steps of 70 (statuses agree on {same} of 70), final "
              f"error {np.abs(ef).max():.2e} (baseline {np.abs(es).max():.2e})")
        print(f"    first step (horizon search)  fixed OSQP {tf[0]:8.3f}   rebuilt cvxpy "
              f"{ts[0]:8.3f}   ratio {ts[0] / tf[0]:6.1f}x")
        sel = qp.copy()
        sel[0] = False
        print(f"    later QP steps, fixed OSQP    {stats(tf[sel])}")
        print(f"    later QP steps, rebuilt cvxpy {stats(ts[sel])}")
        print(f"    ratio rebuilt / fixed: median {np.median(ts[sel]) / np.median(tf[sel]):6.1f}x"
              f"  p99 {np.percentile(ts[sel], 99) / np.percentile(tf[sel], 99):6.1f}x"
              f"  max {ts[sel].max() / tf[sel].max():6.1f}x")
        term = np.array([s == "terminal" for s in sf])
        print(f"    terminal steps (linear law)   {stats(tf[term])}")

    print("\n2. settle steps / minimum-time bound (tolerance 0.5 count)")
    for name, x0 in MOVES.items():
        bound = min_time_sequence(model, x0, umax=UMAX).steps
        row = []
        for mode in ("time-optimal", "robust"):
            c = SaturatingController(model, umax=UMAX, mode=mode)
            r = simulate_closed_loop(model, c, x0, steps=400, tol=TOL)
            row.append(f"{mode} {r.settled_step}/{bound} = {r.settled_step / bound:.2f}")
        print(f"  {name}: exact model: " + ", ".join(row))
        c = SaturatingController(model, umax=UMAX)
        for label, cases in (("single changes", SINGLE), ("corner combinations", CORNERS)):
            ratios = []
            for f, d in cases:
                r = simulate_closed_loop(model, c, x0, steps=400, tol=TOL,
                                         plant=belt_mode_changed(model, f, d))
                ratios.append(np.inf if r.settled_step is None else r.settled_step / bound)
            cells = " ".join(f"({f:+.2f},{d:+.2f}) {q:.2f}" for (f, d), q in zip(cases, ratios,
                                                                                 strict=True))
            print(f"    robust, {label}: worst {max(ratios):.2f}   {cells}")

    print("\n3. belt drive (torque limit 20 N m), move motor 1 rad / load 0.5 rad, tol 1e-3 rad")
    belt = load_model("belt-drive")
    x0 = [-1.0, 0.0, -0.5, 0.0]
    umax = belt.meta["umax"]
    bound = min_time_sequence(belt, x0, umax=umax).steps
    G = deadbeat_gain(belt.A, belt.B).G
    rows = []
    r = simulate_closed_loop(belt, LinearFeedback(G, umax=umax), x0, steps=600, tol=1e-3)
    rows.append(("saturated deadbeat", r.settled_step, r.peak_command))
    for mode in ("time-optimal", "robust"):
        r = simulate_closed_loop(belt, SaturatingController(belt, umax=umax, mode=mode), x0,
                                 steps=600, tol=1e-3)
        rows.append((f"saturating ({mode})", r.settled_step, r.peak_command))
    for kind in ("zv", "zvd", "ei"):
        mv = shaped_move(belt, x0, umax=umax, kind=kind, tol=1e-3)
        rows.append((f"{kind.upper()}-shaped bang-bang", mv.settled_step, mv.peak_command))
    print(f"  minimum-time bound {bound} steps ({bound * belt.dt:.3f} s)")
    print(f"  {'controller':28s} {'settle (steps)':>14s} {'settle (s)':>10s} {'x bound':>8s} "
          f"{'peak (N m)':>10s}")
    for name, k, peak in rows:
        ks = "never" if k is None else str(k)
        ts = "-" if k is None else f"{k * belt.dt:.3f}"
        ratio = "-" if k is None else f"{k / bound:.2f}"
        print(f"  {name:28s} {ks:>14s} {ts:>10s} {ratio:>8s} {peak:10.2f}")
    c = SaturatingController(belt, umax=umax)
    worst = 0.0
    for f, d in SINGLE:
        r = simulate_closed_loop(belt, c, x0, steps=600, tol=1e-3,
                                 plant=belt_mode_changed(belt, f, d))
        worst = max(worst, np.inf if r.settled_step is None else r.settled_step / bound)
    print(f"  robust saturating under the belt-mode errors: worst settle / bound {worst:.2f}")


if __name__ == "__main__":
    main()
