"""Open-loop sequences and deadbeat gains: speed of the parametrized LP and the search, accuracy.

1. Minimax re-solve on ``experiment`` (N = 55, new x0 each time): the DPP
   ``MinimaxProblem`` built once and re-solved, against a fresh cvxpy problem
   built and solved each time (the same formulation), and against a direct
   ``scipy.optimize.linprog`` (HiGHS) call on the raw LP; and the persistent,
   warm-started HiGHS backend against all three.
2. Minimum time for the 3000/1000-count error at umax 1300 (answer 55):
   ``min_time_sequence`` (N found on the dual's structure, one minimax LP for the
   sequence) against the LP search it replaced (``MinimumTimeSearch.solve``:
   doubling-then-bisection on the minimax LP, persistent HiGHS), both from nothing
   (no cache), for the 3000/1000 and 30/10 errors; target under 5 ms for
   3000/1000. Then the LP search against a linear scan N = 1, 2, ... with the same
   LP, for both backends.
3. Accuracy of the deadbeat gain on ill-conditioned single-input systems (a
   nearly singular A, a badly scaled state): nilpotency residual of the default
   (staircase) method against the paper's inverse-power method and
   ``control.acker``.

Run: ``python benchmarks/sequences.py [--repeat N]``. Prints times and ratios.
"""

from __future__ import annotations

import argparse
import statistics
import time

import control
import numpy as np
import scipy.optimize

from deadbeat.models import load_model
from deadbeat.synthesis import (
    MinimaxProblem,
    MinimumTimeSearch,
    deadbeat_gain,
    min_time_sequence,
    reachability_matrix,
)

UMAX = 1300.0
LARGE = np.array([-3000.0, -1000.0, 0.0, 0.0])
SMALL = np.array([-30.0, -10.0, 0.0, 0.0])
MIN_TIME_TARGET_MS = 5.0


def _time(fn, repeat: int) -> float:
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs)


def _linprog_minimax(C, AN, x0, umax):
    nu = C.shape[1]
    c = np.zeros(nu + 1)
    c[-1] = 1.0
    A_eq = np.hstack([C, np.zeros((C.shape[0], 1))])
    w = np.full(nu, umax)
    A_ub = np.vstack([np.hstack([np.eye(nu), -w[:, None]]), np.hstack([-np.eye(nu), -w[:, None]])])
    res = scipy.optimize.linprog(c, A_ub=A_ub, b_ub=np.zeros(2 * nu), A_eq=A_eq, b_eq=-AN @ x0,
                                 bounds=[(None, None)] * (nu + 1), method="highs")
    return res.x[-1]


def bench_minimax(repeat: int) -> None:
    model = load_model("experiment")
    N = 55
    rng = np.random.default_rng(0)
    x0s = [LARGE * rng.uniform(0.5, 1.0) + rng.normal(size=4) for _ in range(20)]
    problem = MinimaxProblem(model, N, UMAX)
    problem.value(x0s[0])  # compile once (charged to nobody: built once per model and N)
    persistent = MinimaxProblem(model, N, UMAX, backend="highs")
    persistent.value(x0s[0])
    C, AN = reachability_matrix(model.A, model.B, N)

    def resolve():
        return [problem.value(x) for x in x0s]

    def resolve_highs():
        return [persistent.value(x) for x in x0s]

    def fresh():
        return [MinimaxProblem(model, N, UMAX).value(x) for x in x0s]

    def linprog():
        return [_linprog_minimax(C, AN, x, UMAX) for x in x0s]

    a, b, c, d = resolve(), fresh(), linprog(), resolve_highs()
    agree = max(abs(x - y) / abs(y) for x, y in zip(a, c, strict=True))
    assert np.allclose(a, b, rtol=1e-9) and np.allclose(a, d, rtol=1e-9)
    t_hi = _time(resolve_highs, repeat) / len(x0s)
    t_re = _time(resolve, repeat) / len(x0s)
    t_fresh = _time(fresh, repeat) / len(x0s)
    t_lp = _time(linprog, repeat) / len(x0s)
    print(f"1. minimax re-solve, experiment N = {N} ({len(x0s)} x0, per solve)")
    print(f"   parametrized (DPP) re-solve   {1e3 * t_re:8.2f} ms")
    print(f"   fresh cvxpy problem each time {1e3 * t_fresh:8.2f} ms   ratio fresh/re-solve "
          f"{t_fresh / t_re:5.2f}")
    print(f"   direct HiGHS linprog          {1e3 * t_lp:8.2f} ms   ratio linprog/re-solve "
          f"{t_lp / t_re:5.2f}")
    print(f"   persistent HiGHS (warm basis) {1e3 * t_hi:8.2f} ms   ratio re-solve/persistent "
          f"{t_re / t_hi:5.2f}, linprog/persistent {t_lp / t_hi:5.2f}")
    print(f"   largest relative difference of the minimax value vs linprog: {agree:.1e}")


def bench_min_time(repeat: int) -> None:
    model = load_model("experiment")
    print("2. minimum time at umax 1300: min_time_sequence (structure) vs the LP search")
    for label, x0, answer in (("3000/1000", LARGE, 55), ("30/10", SMALL, 13)):
        def structured(x0=x0):
            return min_time_sequence(model, x0, umax=UMAX)

        def lp_search(x0=x0):
            return MinimumTimeSearch(model, UMAX).solve(x0)

        a, b = structured(), lp_search()
        assert a.steps == b.steps == answer and abs(a.peak - b.peak) <= 1e-9 * b.peak
        t_new = _time(structured, max(repeat, 10))
        t_lp = _time(lp_search, max(repeat, 10))
        verdict = ("" if label != "3000/1000" else
                   f"   target < {MIN_TIME_TARGET_MS:g} ms: "
                   f"{'met' if 1e3 * t_new < MIN_TIME_TARGET_MS else 'MISSED'}")
        print(f"   {label}: min_time_sequence {1e3 * t_new:7.2f} ms   LP search "
              f"{1e3 * t_lp:7.2f} ms   ratio {t_lp / t_new:5.1f}x   (N = {answer}, same "
              f"minimax peak {a.peak:.1f}){verdict}")
    print("   the LP search, error [-3000, -1000, 0, 0] (answer 55):")
    for backend in ("cvxpy", "highs"):
        def search(backend=backend):
            s = MinimumTimeSearch(model, UMAX, backend=backend)
            return s.min_steps(LARGE), len(s.tried)

        def scan(backend=backend):
            s = MinimumTimeSearch(model, UMAX, backend=backend)
            for N in range(1, 1000):
                if s.problem(N).feasible(LARGE):
                    return N, N
            raise RuntimeError("not found")

        (n1, lps1), (n2, lps2) = search(), scan()
        assert n1 == n2 == 55
        t_search = _time(search, repeat)
        t_scan = _time(scan, repeat)
        print(f"   {backend} backend:")
        print(f"     doubling + bisection  {1e3 * t_search:8.1f} ms ({lps1} LPs)")
        print(f"     linear scan from 1    {1e3 * t_scan:8.1f} ms ({lps2} LPs)   "
              f"ratio scan/search {t_scan / t_search:5.2f}")
    # a receding-horizon loop: re-search every sample from the last horizon minus one
    for backend in ("cvxpy", "highs"):
        s = MinimumTimeSearch(model, UMAX, backend=backend)
        s.solve(LARGE)  # build the problems once (a controller does this at setup)
        for N in range(1, 56):
            s.problem(N)

        def loop(s=s):
            x, N, lps = LARGE.copy(), None, 0
            while N != 0:
                seq = s.solve(x, hint=None if N is None else max(N - 1, 1))
                lps += len(s.tried)
                N = seq.steps
                if N:
                    x = model.A @ x + model.B @ seq.U[0]
                if np.linalg.norm(x) < 1e-6:
                    break
            return lps

        lps = loop()
        t_loop = _time(loop, repeat)
        print(f"     receding-horizon loop, {backend}: {1e3 * t_loop:7.1f} ms for 55 samples "
              f"({1e3 * t_loop / 55:5.2f} ms per sample, {lps} LPs)")


def _systems(kind: str, count: int, rng) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    while len(out) < count:
        n = int(rng.integers(4, 9))
        A = rng.normal(size=(n, n)) / np.sqrt(n)
        B = rng.normal(size=(n, 1))
        if kind == "near-singular":
            V = rng.normal(size=(n, n))
            lam = rng.uniform(0.2, 1.2, size=n)
            lam[0] = 10.0 ** rng.uniform(-6, -2)
            A = V @ np.diag(lam) @ np.linalg.inv(V)
        elif kind == "badly scaled":
            s = 10.0 ** rng.uniform(-3, 3, size=n)
            A = A / s[None, :] * s[:, None]
            B = B * s[:, None]
        if np.linalg.matrix_rank(control.ctrb(A, B)) == n:
            out.append((A, B))
    return out


def _residual(A, B, G, index):
    Ac = A + B @ G
    return float(np.linalg.norm(np.linalg.matrix_power(Ac, index), 2)
                 / max(1.0, np.linalg.norm(A, 2) ** index))


def bench_accuracy() -> None:
    rng = np.random.default_rng(1)
    print("3. deadbeat gain accuracy, single input, nilpotency residual "
          "||(A+BG)^n|| / max(1, ||A||^n): median / max / failures / share under 1e-8")
    for kind in ("near-singular", "badly scaled"):
        res = {"default": [], "paper": [], "acker": []}
        fails = {"default": 0, "paper": 0, "acker": 0}
        for A, B in _systems(kind, 60, rng):
            n = A.shape[0]
            res["default"].append(deadbeat_gain(A, B).nilpotency_residual)
            try:
                res["paper"].append(deadbeat_gain(A, B, method="paper").nilpotency_residual)
            except Exception:  # the inverse powers lost rank
                fails["paper"] += 1
            try:
                K = np.atleast_2d(control.acker(A, B, np.zeros(n)))
                res["acker"].append(_residual(A, B, -K, n))
            except Exception:
                fails["acker"] += 1
        med_default = statistics.median(res["default"])
        print(f"   {kind}:")
        for name, values in res.items():
            if values:
                med = statistics.median(values)
                share = sum(v < 1e-8 for v in values) / (len(values) + fails[name])
                print(f"     {name:8s} {med:9.2e} / {max(values):9.2e} / {fails[name]:2d} / "
                      f"{share:4.0%}   median ratio to default {med / med_default:9.3g}")
            else:
                print(f"     {name:8s} all {fails[name]} failed")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3, help="Timed repetitions (median).")
    args = parser.parse_args()
    bench_minimax(args.repeat)
    bench_min_time(args.repeat)
    bench_accuracy()


if __name__ == "__main__":
    main()
