"""Identification of a 10^6-sample, 4-state, 1-input log: deadbeat against eq. (3) as written.

deadbeat: ``identify((X, U), dt=...)``: column-scaled stacked regressor; since
its condition number (229) is below ``GRAM_COND_LIMIT`` the fast path runs (the
Gram matrix by BLAS, its Cholesky factor as the R factor, the corrected
seminormal equations: one correction step with the residual from the data, as
accurate as Householder QR here), plus every diagnostic it reports (singular
values and condition of the scaled regressor, rank, excitation, residual RMS).

Baseline (same process, same arrays): the paper's formula as printed,
``[A B] = X1 @ numpy.linalg.pinv([X0; U])``, stacking included.

The data: the experiment model (encoder counts, DAC counts) under its PD law
with a PRBS of +/-448 DAC counts added, 10^6 samples, measurement noise of a
third of a count. Also printed: the robust mode's cost over the plain fit on
the same log, clean and with 10 encoder glitches (the target: within 5x), and
(for the record) the accuracy of the estimates. The robust mode starts from
least trimmed squares on elemental subsets of an evenly strided subsample of
2000 equations, then flags and explains every equation of the log and repairs
the samples it finds (``deadbeat/models/_identify_robust.py``).

Times are the best of R runs (the machine is shared; single-threaded BLAS,
``OPENBLAS_NUM_THREADS=1``, gives the steadiest numbers).

Run: ``python benchmarks/identify.py [--samples N] [--repeat R]``.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from deadbeat.models import IdentificationWarning, identify, load_model, prbs


def make_log(samples: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    model = load_model("experiment")
    A, B = model.A, model.B.ravel()
    pd = np.array([0.5, 0.0, 3.0, 0.0])
    Acl = A + np.outer(B, pd)
    dither = prbs(samples, amplitude=448.0, hold=3, seed=seed).values[:, 0]
    X = np.empty((samples + 1, 4))
    rest = np.array([9000.0, 3000.0, 0.0, 0.0])
    X[0] = 0.0  # deviation from the aim point
    # x(k+1) - rest = Acl (x(k) - rest) + B w(k) + (A - I) rest: the loop around the aim point
    offset = (A - np.eye(4)) @ rest
    Bw = np.outer(dither, B) + offset
    x = X[0].copy()
    for k in range(samples):
        x = Acl @ x + Bw[k]
        X[k + 1] = x
    X += rest
    U = pd @ (X[:-1] - rest).T + dither
    rng = np.random.default_rng(seed)
    X = X + rng.normal(scale=1 / 3, size=X.shape)
    return X, U.reshape(-1, 1), np.c_[A, B]


def time_it(fn, repeat: int) -> float:
    """Best of ``repeat`` wall-clock runs (the least disturbed by other processes)."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def baseline(X: np.ndarray, U: np.ndarray) -> np.ndarray:
    X0U = np.vstack([X[:-1].T, U.T])  # (n + m) x N
    X1 = X[1:].T
    return X1 @ np.linalg.pinv(X0U)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=1_000_000)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()

    # the experiment model's own eigenvalue at 1.018 is outside the unit circle: identify
    # says so on every fit of its data; the benchmark is about time
    warnings.simplefilter("ignore", IdentificationWarning)
    X, U, true = make_log(args.samples)
    res = identify((X, U), dt=0.005)
    theta_pinv = baseline(X, U)
    t_id = time_it(lambda: identify((X, U), dt=0.005), args.repeat)
    t_pinv = time_it(lambda: baseline(X, U), args.repeat)
    t_rob = time_it(lambda: identify((X, U), dt=0.005, robust=True), args.repeat)
    rob = identify((X, U), dt=0.005, robust=True)
    # the same log with 10 encoder glitches of 50 counts (~150 noise sigmas)
    rng = np.random.default_rng(7)
    rows = np.sort(rng.choice(np.arange(10, args.samples - 10), 10, replace=False))
    Xg = X.copy()
    Xg[rows, rng.integers(0, 2, 10)] += 50.0
    glitched = identify((Xg, U), dt=0.005, robust=True)
    t_glitch = time_it(lambda: identify((Xg, U), dt=0.005, robust=True), args.repeat)

    est = np.c_[res.A, res.B]
    scale = res.column_scale

    def err(theta: np.ndarray) -> float:  # relative error, column-scaled so B counts
        return float(np.linalg.norm((theta - true) * scale) / np.linalg.norm(true * scale))

    print(f"log: {args.samples} samples, 4 states (encoder counts), 1 input (DAC counts)")
    print(f"regressor condition: column-scaled {res.condition:.4g}, raw "
          f"{res.condition_unscaled:.4g}")
    print(f"deadbeat identify                {t_id * 1e3:9.1f} ms   error {err(est):.3e}")
    print(f"baseline X1 @ pinv([X0; U])      {t_pinv * 1e3:9.1f} ms   error "
          f"{err(theta_pinv):.3e}")
    print(f"ratio baseline / deadbeat        {t_pinv / t_id:9.2f}")
    print(f"robust mode                      {t_rob * 1e3:9.1f} ms   error "
          f"{err(np.c_[rob.A, rob.B]):.3e}   {len(rob.outliers)} spurious rows")
    print(f"ratio robust / plain             {t_rob / t_id:9.2f}")
    found = sorted(glitched.outliers) == rows.tolist()
    print(f"robust mode, 10 injected glitches: found {'exactly those rows' if found else 'rows '}"
          f"{'' if found else glitched.outliers}, error {err(np.c_[glitched.A, glitched.B]):.3e}")
    print(f"robust mode, 10 glitches         {t_glitch * 1e3:9.1f} ms   ratio to plain "
          f"{t_glitch / t_id:.2f}")


if __name__ == "__main__":
    main()
