"""Two-link belt drive, TOML to discrete A, B: deadbeat against sympy.physics.mechanics.

deadbeat: read and parse the TOML file, form the Euler-Lagrange equations from
partial derivatives of the energies, Jacobians evaluated numerically at the
endpoint, exact ZOH.

Baseline (same process, same model): ``LagrangesMethod`` on the same parsed
energies (coordinates as ``dynamicsymbols``, Rayleigh dissipation passed as
generalized forces), ``form_lagranges_equations()``, ``linearize(A_and_B=True)``
at the endpoint, parameter values substituted, the same exact ZOH. The baseline
is not charged for reading the file. sympy's cache is cleared before every run.

Run: ``python benchmarks/derive.py [--repeat N]``. Prints both times and the ratio.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import sympy
from sympy.core.cache import clear_cache
from sympy.physics.mechanics import LagrangesMethod, ReferenceFrame, dynamicsymbols

from deadbeat.models import ContinuousModel, MechanicalModel, library_path, load_energy_model

TARGET_S = 1.0  # the target for deadbeat's time


def deadbeat_route(path) -> tuple[np.ndarray, np.ndarray]:
    d = load_energy_model(path).to_discrete()
    return d.A, d.B


def baseline_route(mech: MechanicalModel) -> tuple[np.ndarray, np.ndarray]:
    q = dynamicsymbols(" ".join(f"q{i}" for i in range(len(mech.q))), seq=True)
    qd = [sympy.diff(c) for c in q]
    u = dynamicsymbols(" ".join(f"u{i}" for i in range(len(mech.u))), seq=True)
    sub = dict(zip(mech.q, q, strict=True)) | dict(zip(mech.qd, qd, strict=True)) | dict(
        zip(mech.u, u, strict=True))
    T, V, D = (e.xreplace(sub) for e in (mech.kinetic, mech.potential, mech.dissipation))
    N = ReferenceFrame("N")
    forces = [(N.orientnew(f"F{i}", "Axis", [q[i], N.z]),
               (mech.forces[i].xreplace(sub) - sympy.diff(D, qd[i])) * N.z)
              for i in range(len(q))]
    lm = LagrangesMethod(T - V, q, forcelist=forces, frame=N)
    lm.form_lagranges_equations()
    op = dict(zip(q, mech.equilibrium_state[0::2], strict=True))
    op |= {v: 0 for v in qd} | {sympy.diff(v): 0 for v in qd}
    op |= dict(zip(u, mech.holding_input, strict=True))
    A, B, _ = lm.linearize(q_ind=q, qd_ind=qd, A_and_B=True, op_point=op)
    values = {s: float(v) for s, v in mech.param_values.items()}
    A = np.array(A.xreplace(values).evalf(), dtype=float)
    B = np.array(B.xreplace(values).evalf(), dtype=float)
    n = len(q)
    perm = [k for i in range(n) for k in (i, n + i)]
    lin = ContinuousModel(A[np.ix_(perm, perm)], B[perm])
    d = lin.discretize(mech.default_dt)
    return d.A, d.B


def _time(fn, *args, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeat):
        clear_cache()  # sympy's global cache would hand later runs earlier results
        t0 = time.perf_counter()
        out = fn(*args)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3, help="runs of each route (median)")
    args = parser.parse_args()
    path = library_path("two-link-belt")
    mech = load_energy_model(path)
    deadbeat_route(path)  # warm up imports (numpy/scipy/lambdify machinery), not sympy's cache
    t_db, (A, B) = _time(deadbeat_route, path, repeat=args.repeat)
    t_lm, (A_lm, B_lm) = _time(baseline_route, mech, repeat=args.repeat)
    err = max(np.abs(A - A_lm).max() / np.abs(A_lm).max(), np.abs(B - B_lm).max() / np.abs(
        B_lm).max())
    print("two-link-belt TOML -> A, B (8 states, 2 inputs), median of", args.repeat)
    print(f"  deadbeat (parse + derive + Jacobians at endpoint + ZOH): {t_db * 1e3:8.1f} ms"
          f"  (target < {TARGET_S * 1e3:.0f} ms: {'met' if t_db < TARGET_S else 'MISSED'})")
    print(f"  LagrangesMethod + linearize + ZOH (baseline):             {t_lm * 1e3:8.1f} ms")
    print(f"  ratio baseline / deadbeat: {t_lm / t_db:.1f}x faster")
    print(f"  agreement: max relative difference of A, B {err:.1e}")


if __name__ == "__main__":
    main()
