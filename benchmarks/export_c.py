"""Generated C against the Python controllers, and the saturating C against the OSQP baseline.

1. The compiled deadbeat step ``NAME_step`` (casadi-generated ``u = sat(G x)``):
   nanoseconds per call over a loop of 10^7 calls in C (the state changes every
   call and the commands are summed, so nothing is hoisted out of the loop),
   against the Python law ``LinearFeedback.make_step`` timed in this process.
   Target: under 50 ns per call.
2. The compiled saturating controller ``NAME_step`` (the structured dual solver,
   plain C99), per step over closed-loop moves: the 30/10- and 3000/1000-count
   moves of ``experiment`` at umax 1300 and a two-input move of ``two-link-belt``
   (limits 20 and 16 N m), in both modes. Baseline, in the same run: the OSQP
   code-generated controller that the export wrote before issue 12
   (``benchmarks/osqp_baseline.py``). Per step the best of three runs (timer and
   machine noise); the first (cold) step, the largest step, and the median over
   the moving steps (the first step up to the one where the move has settled).
   Targets: every step, the first included, under 100 us; that median under 10 us.

Both C programs are compiled here with ``cc -std=c99 -O2`` and timed with
``clock_gettime(CLOCK_MONOTONIC)`` around each ``NAME_step`` call.

Run: ``python benchmarks/export_c.py [--calls N] [--skip-saturating]``.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from deadbeat.models import load_model
from deadbeat.synthesis import LinearFeedback, export_c

DEADBEAT_TARGET_NS = 50.0
SATURATING_MAX_TARGET_US = 100.0
SATURATING_MEDIAN_TARGET_US = 10.0
#: (label, model, x0, settle tolerance in the model's units)
MOVES = [
    ("experiment 30/10", "experiment", [-30.0, -10.0, 0.0, 0.0], 0.5),
    ("experiment 3000/1000", "experiment", [-3000.0, -1000.0, 0.0, 0.0], 0.5),
    ("two-link-belt", "two-link-belt", [0.6, -0.9, 0.05, 0.3, -0.4, 1.2, -0.02, 0.5], 1e-3),
]
RUNS = 3

_DEADBEAT_BENCH = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "%(P)s.h"

int main(int argc, char **argv) {
    long calls = argc > 1 ? atol(argv[1]) : 10000000L;
    double x[%(P)s_NX] = {-30.0, -10.0, 0.5, 0.25}, u[%(P)s_NU], acc = 0.0;
    struct timespec t0, t1;
    long k;
    int rc = 0;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (k = 0; k < calls; ++k) {
        x[2] = 1e-6 * (double)(k & 1023);  /* a new state every call */
        rc |= %(P)s_step(x, u);
        acc += u[0];
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    printf("%%.6f %%d %%.17g\n",
           ((double)(t1.tv_sec - t0.tv_sec) * 1e9 + (double)(t1.tv_nsec - t0.tv_nsec)) / calls,
           rc, acc);
    return 0;
}
"""

_SATURATING_BENCH = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "%(P)s.h"
#include "%(P)s_plant.h"

int main(int argc, char **argv) {
    long steps = argc > 1 ? atol(argv[1]) : 120L;
    double x[%(P)s_NX] = {%(X0)s}, u[%(P)s_NU], xn[%(P)s_NX];
    struct timespec t0, t1;
    long k;
    int i, rc;
    %(P)s_reset();
    for (k = 0; k < steps; ++k) {
        clock_gettime(CLOCK_MONOTONIC, &t0);
        rc = %(P)s_step(x, u);
        clock_gettime(CLOCK_MONOTONIC, &t1);
        printf("%%.1f %%d %%d %%d", (double)(t1.tv_sec - t0.tv_sec) * 1e9
               + (double)(t1.tv_nsec - t0.tv_nsec), rc, %(P)s_status(), %(ITER)s);
        for (i = 0; i < %(P)s_NX; ++i) printf(" %%.17g", x[i]);
        printf("\n");
        %(P)s_plant_step(x, u, xn);
        for (i = 0; i < %(P)s_NX; ++i) x[i] = xn[i];
    }
    return 0;
}
"""


def _cc() -> str:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    sys.exit("no C compiler found ($CC, cc, gcc, clang)")


def _compile(result, bench_src: str, work: Path, name: str) -> Path:
    src = work / f"{name}.c"
    src.write_text(bench_src)
    exe = work / name
    d = result.out_dir
    subprocess.run([_cc(), "-std=c99", "-O2", f"-I{d}", str(d / f"{result.prefix}.c"),
                    str(d / f"{result.prefix}_plant.c"), str(src), "-o", str(exe), "-lm"],
                   check=True)
    return exe


def bench_deadbeat(model, work: Path, calls: int) -> None:
    r = export_c(model, out_dir=work / "deadbeat")
    exe = _compile(r, _DEADBEAT_BENCH % {"P": r.prefix}, work, "bench_deadbeat")
    runs = []
    for _ in range(3):
        out = subprocess.run([str(exe), str(calls)], capture_output=True, text=True,
                             check=True).stdout.split()
        assert out[1] == "0"
        runs.append(float(out[0]))
    c_ns = min(runs)

    law = LinearFeedback(r.gain, umax=r.umax)
    x = np.array([-30.0, -10.0, 0.5, 0.25])
    n_py = 100_000
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for k in range(n_py):
            x[2] = 1e-6 * (k & 1023)
            law.make_step(x)
        best = min(best, (time.perf_counter() - t0) / n_py * 1e9)
    print("1. deadbeat step, experiment (4 states, 1 input), umax 1300")
    verdict = "met" if c_ns < DEADBEAT_TARGET_NS else "MISSED"
    print(f"  compiled C   : {c_ns:8.2f} ns/call  (best of 3 loops of {calls:.0e} calls; "
          f"target < {DEADBEAT_TARGET_NS:g} ns: {verdict})")
    print(f"  Python law   : {best:8.1f} ns/call  (LinearFeedback.make_step, best of 3 x {n_py})")
    print(f"  ratio        : Python / C = {best / c_ns:,.0f}")


def _c_runs(exe: Path, steps: int, n: int):
    """Per-step times (us, best of RUNS), statuses and states of the C closed loop."""
    runs = []
    for _ in range(RUNS):
        out = subprocess.run([str(exe), str(steps)], capture_output=True, text=True,
                             check=True).stdout.splitlines()
        rows = [line.split() for line in out]
        assert all(r[1] == "0" for r in rows)
        runs.append([float(r[0]) / 1e3 for r in rows])
    X = np.array([[float(v) for v in r[4:4 + n]] for r in rows])
    return np.min(np.array(runs), axis=0), [int(r[2]) for r in rows], X, [int(r[3]) for r in rows]


_WORST_BENCH = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
#include "sat_capped.c"

/* sat.c's solver with no verdict possible (a negative tolerance, certificates off): every iteration
 * is real Newton work at the largest horizon, the step budget's worst case */
static double now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec * 1e6 + (double)t.tv_nsec * 1e-3;
}

int main(void) {
    double x[sat_NX] = {%(X0)s}, u[sat_NU], mu[sat_NX], dir[sat_NX], best = 1e300, t0, t;
    int used1 = 0, used2 = 0, rep, i;
    for (rep = 0; rep < 5; ++rep) {
        sat_reset();
        sat_step(x, u); /* fills sat_R for this error */
        for (i = 0; i < sat_NX; ++i) mu[i] = 0;
        t0 = now();
        sat_solve(sat_R + sat_H * sat_NX, sat_H, mu, sat_STEP_ITERATIONS, 0, &used1, dir);
        for (i = 0; i < sat_NX; ++i) mu[i] = 0;
        sat_solve(sat_R + sat_H * sat_NX, sat_H, mu, sat_NEWTON_ITERATIONS, 1, &used2, dir);
        t = now() - t0;
        if (t < best) best = t;
    }
    printf("%%.2f %%d %%d\n", best, used1, used2);
    return 0;
}
"""


def _worst_step_us(result, work: Path, tag: str, x0) -> dict:
    d = result.out_dir
    capped = (d / "sat.c").read_text()
    capped = re.sub(r"#define sat_FEASIBILITY_TOL \S+", "#define sat_FEASIBILITY_TOL -1.0", capped)
    capped = re.sub(r"#define sat_CERTIFICATE_RTOL \S+", "#define sat_CERTIFICATE_RTOL 1e300",
                    capped)
    (d / "sat_capped.c").write_text(capped)
    src = work / f"worst_{tag}.c"
    src.write_text(_WORST_BENCH % {"X0": ", ".join(map(repr, x0))})
    exe = work / f"worst_{tag}"
    subprocess.run([_cc(), "-std=c99", "-O2", f"-I{d}", str(src), "-o", str(exe), "-lm"],
                   check=True)
    us, a, b = subprocess.run([str(exe)], capture_output=True, text=True,
                              check=True).stdout.split()
    return {"us": float(us), "search": int(a), "penalized": int(b)}


def _settled(X: np.ndarray, tol: float) -> int:
    big = np.nonzero(np.max(np.abs(X), axis=1) > tol)[0]
    return 0 if big.size == 0 else int(big[-1]) + 1


def bench_saturating(work: Path) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from osqp_baseline import build_osqp_example, write_osqp_export

    from deadbeat.synthesis import SaturatingController

    steps = 120
    verdicts = {"first": True, "max": True, "median": True}
    print("2. saturating step in C, per step (us): new = structured dual, baseline = OSQP "
          "code generation (before issue 12), same moves, same run")
    for label, name, x0, tol in MOVES:
        model = load_model(name)
        for mode in ("time-optimal", "robust"):
            ctrl = SaturatingController(model, mode=mode)
            tag = f"{name.replace('-', '_')}_{mode.replace('-', '_')}"
            r = export_c(model, controller="saturating", mode=mode, saturating=ctrl,
                         out_dir=work / f"new_{tag}", prefix="sat", x0=x0, force=True)
            src = _SATURATING_BENCH % {"P": "sat", "X0": ", ".join(map(repr, x0)),
                                       "ITER": "sat_iterations()"}
            new_us, new_status, X, iters = _c_runs(_compile(r, src, work, f"bench_{tag}"),
                                                   steps, model.n)
            old_dir = write_osqp_export(model, work / f"old_{tag}", umax=ctrl.umax, mode=mode,
                                        x0=x0, prefix="base")
            old_src = _SATURATING_BENCH % {"P": "base", "X0": ", ".join(map(repr, x0)),
                                           "ITER": "base_solves()"}
            old_exe = build_osqp_example(old_dir, old_src, work / f"old_{tag}.exe", prefix="base")
            old_us, _, X_old, _ = _c_runs(old_exe, steps, model.n)
            settle = _settled(X, tol)
            settle_old = _settled(X_old, tol)
            moving = slice(0, max(settle, 1))
            new_med, old_med = statistics.median(new_us[moving]), statistics.median(
                old_us[: max(settle_old, 1)])
            print(f"  {label}, {mode}: settles at step {settle} (baseline {settle_old}); "
                  f"statuses {sorted(set(new_status[:settle + 1]))}")
            print(f"    first step   new {new_us[0]:9.2f}   baseline {old_us[0]:10.2f}   "
                  f"ratio {old_us[0] / new_us[0]:8.1f}x")
            print(f"    max step     new {new_us.max():9.2f}   baseline {old_us.max():10.2f}   "
                  f"ratio {old_us.max() / new_us.max():8.1f}x")
            print(f"    median moving new {new_med:8.2f}   baseline {old_med:10.2f}   "
                  f"ratio {old_med / new_med:8.1f}x")
            cap = _worst_step_us(r, work, tag, x0)
            print(f"    cold step {iters[0]} iterations; at the cap, every iteration at the "
                  f"largest horizon H = {ctrl.max_horizon} ({cap['search']} + {cap['penalized']} "
                  f"iterations): {cap['us']:.0f} us")
            qp = [k for k in range(1, settle) if new_status[k] == 1]  # later min-time steps
            if qp:
                print(f"    median of the {len(qp)} later min-time steps: new "
                      f"{statistics.median(new_us[qp]):.2f}")
            verdicts["first"] &= bool(new_us[0] < SATURATING_MAX_TARGET_US)
            verdicts["max"] &= bool(new_us.max() < SATURATING_MAX_TARGET_US)
            verdicts["median"] &= bool(new_med < SATURATING_MEDIAN_TARGET_US)

    def verdict(ok: bool) -> str:
        return "met" if ok else "MISSED"

    print(f"  targets: every step (first included) < {SATURATING_MAX_TARGET_US:g} us: "
          f"{verdict(verdicts['first'] and verdicts['max'])}; median over moving steps < "
          f"{SATURATING_MEDIAN_TARGET_US:g} us: {verdict(verdicts['median'])}")
    return verdicts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=10_000_000, help="C loop length (deadbeat).")
    ap.add_argument("--skip-saturating", action="store_true", help="Only the deadbeat step.")
    args = ap.parse_args()
    model = load_model("experiment")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        bench_deadbeat(model, work, args.calls)
        if not args.skip_saturating:
            bench_saturating(work)


if __name__ == "__main__":
    main()
