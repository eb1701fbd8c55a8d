"""The saturation-aware controller: per-step time, and settle steps against the physical limit.

1. Per-step controller time in Python (ms) on the 30/10- and 3000/1000-count moves
   of ``experiment`` at umax 1300 and a two-input move of ``two-link-belt``, both
   modes: ``SaturatingController`` (the structured dual solver) against the
   controller as it was before issue 12, one OSQP QP per horizon tried
   (``benchmarks/osqp_baseline.py``), run in this process on the same moves. The
   first (cold) step, the largest step, and the median over the moving steps (the
   first up to the one where the move has settled), per step the best of five runs.
   Targets: every step, the first included, under 2 ms; that median under 0.3 ms.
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

import statistics
import sys
import time
import warnings
from pathlib import Path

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
from deadbeat.synthesis._dual import NEWTON_ITERATIONS

sys.path.insert(0, str(Path(__file__).resolve().parent))
from osqp_baseline import OsqpSaturatingController  # noqa: E402

UMAX = 1300.0
TOL = 0.5
MOVES = {"30/10": [-30.0, -10.0, 0.0, 0.0], "3000/1000": [-3000.0, -1000.0, 0.0, 0.0]}
#: the timed moves: (label, model, x0, settle tolerance in the model's units)
TIMED = [
    ("experiment 30/10", "experiment", MOVES["30/10"], TOL),
    ("experiment 3000/1000", "experiment", MOVES["3000/1000"], TOL),
    ("two-link-belt", "two-link-belt", [0.6, -0.9, 0.05, 0.3, -0.4, 1.2, -0.02, 0.5], 1e-3),
]
PY_MAX_TARGET_MS = 2.0
PY_MEDIAN_TARGET_MS = 0.3
RUNS = 5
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


def step_times(controller, model, e0, steps):
    """Per-step times (ms) over the closed loop on the model, the states and the statuses."""
    controller.reset()
    e = np.asarray(e0, dtype=float)
    times, states, statuses = [], [e], []
    for _ in range(steps):
        t0 = time.perf_counter()
        u = controller.make_step(e)
        times.append(time.perf_counter() - t0)
        statuses.append((controller.status, getattr(controller, "iterations", 0)))
        e = model.A @ e + model.B @ u
        states.append(e)
    return np.array(times) * 1e3, np.array(states), statuses


def best_times(controller, model, e0, steps):
    runs = [step_times(controller, model, e0, steps) for _ in range(RUNS)]
    return np.min(np.array([r[0] for r in runs]), axis=0), runs[0][1], runs[0][2]


def capped_step(controller, e0):
    """The step budget's worst case: every iteration real Newton work at the largest horizon.

    With no verdict possible (a negative tolerance, certificates off), STEP_ITERATIONS iterations of
    the search and NEWTON_ITERATIONS of the penalized fallback, both at ``H``. Best of RUNS,
    ms, and the iterations taken.
    """
    from deadbeat.synthesis import _dual

    dual = controller.dual
    R = dual.targets(np.asarray(e0, dtype=float) / dual.x_scale)
    H = dual.qp_horizon
    saved = _dual.FEASIBILITY_TOL, _dual.CERTIFICATE_RTOL
    _dual.FEASIBILITY_TOL, _dual.CERTIFICATE_RTOL = -1.0, 1e300
    try:
        times = []
        for _ in range(RUNS):
            t0 = time.perf_counter()
            a = dual.solve(R[H], H, iterations=_dual.STEP_ITERATIONS)
            b = dual.solve(R[H], H, iterations=NEWTON_ITERATIONS, penalized=True)
            times.append(time.perf_counter() - t0)
        return min(times) * 1e3, a.iterations + b.iterations
    finally:
        _dual.FEASIBILITY_TOL, _dual.CERTIFICATE_RTOL = saved


def settled(X, tol):
    big = np.nonzero(np.max(np.abs(X), axis=1) > tol)[0]
    return 0 if big.size == 0 else int(big[-1]) + 1


def stats(t):
    return f"median {np.median(t):8.3f}  p99 {np.percentile(t, 99):8.3f}  max {t.max():8.3f}"


def main() -> None:
    warnings.filterwarnings("ignore", message="Solution may be inaccurate")
    model = load_model("experiment")
    print("1. per-step controller time in Python (ms): new = structured dual, baseline = "
          "one OSQP QP per horizon (before issue 12), same moves, same run")
    ok = {"max": True, "median": True}
    for label, name, x0, tol in TIMED:
        m = load_model(name)
        for mode in ("time-optimal", "robust"):
            new = SaturatingController(m, mode=mode)
            old = OsqpSaturatingController(m, mode=mode)
            t_new, X_new, st_new = best_times(new, m, x0, 100)
            t_old, X_old, _ = best_times(old, m, x0, 100)
            k_new, k_old = settled(X_new, tol), settled(X_old, tol)
            med_new = statistics.median(t_new[: max(k_new, 1)])
            med_old = statistics.median(t_old[: max(k_old, 1)])
            print(f"  {label}, {mode}: settles at step {k_new} (baseline {k_old})")
            print(f"    first step    new {t_new[0]:8.3f}   baseline {t_old[0]:8.3f}   ratio "
                  f"{t_old[0] / t_new[0]:7.1f}x")
            print(f"    max step      new {t_new.max():8.3f}   baseline {t_old.max():8.3f}   "
                  f"ratio {t_old.max() / t_new.max():7.1f}x")
            print(f"    median moving new {med_new:8.3f}   baseline {med_old:8.3f}   ratio "
                  f"{med_old / med_new:7.1f}x")
            cap_ms, cap_iters = capped_step(new, x0)
            print(f"    cold step {st_new[0][1]} iterations; at the cap, every iteration at "
                  f"the largest horizon H = {new.max_horizon} ({cap_iters} iterations): "
                  f"{cap_ms:.1f} ms")
            later = [k for k in range(1, k_new) if st_new[k][0] == "min-time"]
            if later:
                print(f"    median of the {len(later)} later min-time steps: new "
                      f"{statistics.median(t_new[later]):.3f}")
            ok["max"] &= bool(t_new.max() < PY_MAX_TARGET_MS)
            ok["median"] &= bool(med_new < PY_MEDIAN_TARGET_MS)
    print(f"  targets: every step (first included) < {PY_MAX_TARGET_MS:g} ms: "
          f"{'met' if ok['max'] else 'MISSED'}; median over moving steps < "
          f"{PY_MEDIAN_TARGET_MS:g} ms: {'met' if ok['median'] else 'MISSED'}")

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
