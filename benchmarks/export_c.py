"""Generated C against the Python controllers, on the ``experiment`` model.

1. The compiled deadbeat step ``NAME_step`` (casadi-generated ``u = sat(G x)``):
   nanoseconds per call over a loop of 10^7 calls in C (the state changes every
   call and the commands are summed, so nothing is hoisted out of the loop),
   against the Python law ``LinearFeedback.make_step`` timed in this process.
   Target: under 50 ns per call.
2. The compiled saturating controller ``NAME_step`` (OSQP-generated solver), per
   step over the closed-loop 3000/1000-count move at umax 1300: median, 99th
   percentile and max in microseconds, against the Python ``SaturatingController``
   on the same move in this process. Targets: max under 500 us, median under 100 us.

Both C programs are compiled here with ``cc -std=c99 -O2`` (the exports' own flags)
and timed with ``clock_gettime(CLOCK_MONOTONIC)``.

Run: ``python benchmarks/export_c.py [--calls N] [--skip-saturating]``.
"""

from __future__ import annotations

import argparse
import os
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
SATURATING_MAX_TARGET_US = 500.0
SATURATING_MEDIAN_TARGET_US = 100.0
MOVE = [-3000.0, -1000.0, 0.0, 0.0]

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
    int i;
    %(P)s_reset();
    for (k = 0; k < steps; ++k) {
        clock_gettime(CLOCK_MONOTONIC, &t0);
        int rc = %(P)s_step(x, u);
        clock_gettime(CLOCK_MONOTONIC, &t1);
        printf("%%.1f %%d %%d %%.17g %%d\n",
               (double)(t1.tv_sec - t0.tv_sec) * 1e9 + (double)(t1.tv_nsec - t0.tv_nsec),
               rc, %(P)s_status(), u[0], %(P)s_solves());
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
    incs = [f"-I{d / sub}" for sub in result.details.get("include_dirs", ())]
    objs = []
    own = {f"{result.prefix}.c", f"{result.prefix}_plant.c", "example_main.c"}
    for i, c in enumerate(sorted(d.glob("**/*.c"))):
        if c.name in own and c.parent == d:
            continue
        obj = work / f"tp{i}.o"
        subprocess.run([_cc(), *result.details.get("third_party_cflags", ()), *incs, "-c",
                        str(c), "-o", str(obj)], check=True)
        objs.append(str(obj))
    subprocess.run([_cc(), "-std=c99", "-O2", f"-I{d}", *incs, str(d / f"{result.prefix}.c"),
                    str(d / f"{result.prefix}_plant.c"), str(src), *objs, "-o", str(exe), "-lm"],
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
    print("deadbeat step, experiment (4 states, 1 input), umax 1300")
    verdict = "met" if c_ns < DEADBEAT_TARGET_NS else "MISSED"
    print(f"  compiled C   : {c_ns:8.2f} ns/call  (best of 3 loops of {calls:.0e} calls; "
          f"target < {DEADBEAT_TARGET_NS:g} ns: {verdict})")
    print(f"  Python law   : {best:8.1f} ns/call  (LinearFeedback.make_step, best of 3 x {n_py})")
    print(f"  ratio        : Python / C = {best / c_ns:,.0f}")


def bench_saturating(model, work: Path) -> None:
    try:
        from deadbeat.synthesis import SaturatingController
    except ImportError:
        print("saturating step: SaturatingController is not available; skipped")
        return
    r = export_c(model, controller="saturating", out_dir=work / "saturating", umax=1300,
                 x0=MOVE)
    steps = 120
    exe = _compile(r, _SATURATING_BENCH % {"P": r.prefix, "X0": ", ".join(map(repr, MOVE))},
                   work, "bench_saturating")
    runs = []
    for _ in range(3):
        out = subprocess.run([str(exe), str(steps)], capture_output=True, text=True,
                             check=True).stdout.splitlines()
        runs.append([float(line.split()[0]) / 1e3 for line in out])
        c_status = np.array([int(line.split()[2]) for line in out])
        c_solves = np.array([int(line.split()[4]) for line in out])
    c_us = np.min(np.array(runs), axis=0)  # per step, the best of three runs (timer noise)

    ctl = SaturatingController(model, umax=1300, **r.details.get("controller_kwargs", {}))
    py_us = []
    for _ in range(2):
        ctl.reset()
        x = np.array(MOVE)
        times = []
        for _ in range(steps):
            t0 = time.perf_counter()
            u = ctl.make_step(x)
            times.append((time.perf_counter() - t0) * 1e6)
            x = model.A @ x + model.B @ u
        py_us.append(times)
    py = np.min(np.array(py_us), axis=0)

    def stats(v):
        return statistics.median(v), float(np.percentile(v, 99)), float(np.max(v))

    # the move: from the first step to the one where the error has settled (0.5 count)
    settle = _settle_step(model, ctl, MOVE)
    move = slice(0, settle + 1)
    warm = slice(1, settle + 1)
    print(f"saturating step, 3000/1000 move, umax 1300, {r.details.get('solver', 'OSQP')}; "
          f"the move settles (0.5 count) at step {settle}")
    for label, sl in (("whole move", move), ("after step 0", warm)):
        cm, cp, cx = stats(c_us[sl])
        pm, pp, px = stats(py[sl])
        print(f"  {label:13s} C     : median {cm:8.2f} us, p99 {cp:8.2f} us, max {cx:9.2f} us")
        print(f"  {label:13s} Python: median {pm:8.2f} us, p99 {pp:8.2f} us, max {px:9.2f} us"
              f"   (Python / C: median {pm / cm:,.1f}, max {px / cx:,.1f})")
    print(f"  step 0 (cold search, {int(c_solves[0])} QP solves): C {c_us[0]:,.0f} us, "
          f"Python {py[0]:,.0f} us")
    cm, _, cx = stats(c_us[move])

    def verdict(ok: bool) -> str:
        return "met" if ok else "MISSED"

    print(f"  targets: median < {SATURATING_MEDIAN_TARGET_US:g} us: "
          f"{verdict(cm < SATURATING_MEDIAN_TARGET_US)}; max < {SATURATING_MAX_TARGET_US:g} us: "
          f"{verdict(cx < SATURATING_MAX_TARGET_US)} (after step 0: "
          f"{verdict(np.max(c_us[warm]) < SATURATING_MAX_TARGET_US)})")
    print(f"  statuses, C: {sorted(set(int(v) for v in c_status[move]))} "
          "(1 min-time, 2 terminal)")


def _settle_step(model, controller, x0, tol=0.5) -> int:
    controller.reset()
    x = np.array(x0, dtype=float)
    settled = None
    for k in range(400):
        if np.max(np.abs(x)) <= tol:
            settled = k if settled is None else settled
        else:
            settled = None
        x = model.A @ x + model.B @ controller.make_step(x)
    return settled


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
            bench_saturating(model, work)


if __name__ == "__main__":
    main()
