"""Saturation analysis speed: vectorized onset search and simulation throughput.

Baseline (named, run in the same process): plain bisection with one plain
Python-loop simulation per level (``x = A x + B clip(G x)``, one step at a
time). Compared against ``deadbeat.analysis.find_onset``, which simulates a
grid of levels at once per round. Also the throughput in steps per second of
the plain loop, of ``simulate_closed_loop`` with ``LinearFeedback``, and of the
vectorized core (many runs at once).

Run: ``python benchmarks/saturation.py``
"""

from __future__ import annotations

import time

import numpy as np

from deadbeat.analysis import bisect_onset, find_onset, simulate_closed_loop
from deadbeat.analysis._saturation import settled_per_run, simulate_batch
from deadbeat.models import load_model
from deadbeat.synthesis import LinearFeedback, deadbeat_gain

E0 = np.array([-30.0, -10.0, 0.0, 0.0])
STEPS = 1000
RTOL = 1e-6
LOWER, UPPER = 150_000.0, 240_000.0


def plain_loop(A, B, G, x0, level, steps):
    """The baseline simulation: one step at a time in Python."""
    x = x0.copy()
    X = np.empty((steps + 1, x.size))
    X[0] = x
    for k in range(steps):
        u = np.clip(G @ x, -level, level)
        x = A @ x + B @ u
        X[k + 1] = x
    return X


def best_of(fn, repeat=3):
    times = []
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def main() -> None:
    m = load_model("experiment")
    G = deadbeat_gain(m.A, m.B).G
    A, B = m.A, m.B
    tol = 1e-3 * 30

    def settles_plain(level):
        X = plain_loop(A, B, G, E0, level, STEPS)
        return bool(np.all(np.max(np.abs(X), axis=1)[-1] <= tol))

    t_base, base = best_of(lambda: bisect_onset(settles_plain, LOWER, UPPER, rtol=RTOL), 2)
    t_vec, vec = best_of(
        lambda: find_onset(m, G, E0, lower=LOWER, upper=UPPER, rtol=RTOL, steps=STEPS)
    )
    assert vec.lower <= base.upper and base.lower <= vec.upper, (base, vec)
    print(f"onset search to rtol {RTOL:g} on experiment, {STEPS} steps per run")
    print(f"  baseline bisection, plain loop: {t_base * 1e3:8.1f} ms "
          f"({base.evaluations} runs, onset {base.onset:,.2f})")
    print(f"  find_onset (vectorized)       : {t_vec * 1e3:8.1f} ms "
          f"({vec.evaluations} runs in {vec.rounds} rounds, onset {vec.onset:,.2f})")
    print(f"  ratio baseline / vectorized   : {t_base / t_vec:8.1f}x")

    # Throughput, steps per second.
    t_plain, _ = best_of(lambda: plain_loop(A, B, G, E0, 150_000.0, STEPS))
    t_cl, _ = best_of(
        lambda: simulate_closed_loop(m, LinearFeedback(G, umax=150_000.0), E0, steps=STEPS)
    )
    P = 256
    levels = np.geomspace(LOWER, UPPER, P)[:, None]
    X0 = np.broadcast_to(E0, (P, 4))
    t_batch, (states, _) = best_of(lambda: simulate_batch(A, B, G, X0, levels, STEPS))
    settled_per_run(states, tol)
    sps_plain = STEPS / t_plain
    sps_cl = STEPS / t_cl
    sps_batch = P * STEPS / t_batch
    print("simulation throughput (steps per second)")
    print(f"  baseline plain loop             : {sps_plain:12,.0f}")
    print(f"  simulate_closed_loop (any ctrl) : {sps_cl:12,.0f}  ({sps_cl / sps_plain:.2f}x)")
    print(f"  vectorized core, {P} runs at once: {sps_batch:12,.0f}  "
          f"({sps_batch / sps_plain:.1f}x)")


if __name__ == "__main__":
    main()
