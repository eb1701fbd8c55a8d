"""Euler-Lagrange equations with Rayleigh dissipation, formed without time derivatives.

For ``L = T(q, q') - V(q)`` and a Rayleigh function ``D(q, q')``,

    d/dt(dT/dq') - dT/dq + dV/dq + dD/dq' = Q(q, q', u)

and since ``T`` has no explicit time dependence,
``d/dt(dT/dq'_i) = sum_j M_ij q''_j + sum_j (d2T/dq'_i dq_j) q'_j`` with the mass
matrix ``M_ij = d2T/dq'_i dq'_j``. So ``M q'' = f`` with

    f = Q - C q' + dT/dq - dV/dq - dD/dq',   C_ij = d2T/dq'_i dq_j.

Only partial derivatives of the energies are needed: no ``dynamicsymbols``, no
``simplify``.
"""

from __future__ import annotations

from collections.abc import Sequence

import sympy

__all__ = ["lagrange_equations"]


def lagrange_equations(
    kinetic: sympy.Expr,
    potential: sympy.Expr,
    dissipation: sympy.Expr,
    forces: Sequence[sympy.Expr],
    q: Sequence[sympy.Symbol],
    qd: Sequence[sympy.Symbol],
) -> tuple[sympy.Matrix, sympy.Matrix]:
    """Mass matrix ``M`` and forcing ``f`` of ``M(q, q') q'' = f(q, q', u)``.

    Parameters
    ----------
    kinetic, potential, dissipation : sympy.Expr
        ``T(q, q')``, ``V(q)`` and the Rayleigh function ``D(q, q')``.
    forces : sequence of sympy.Expr
        Generalized force on each coordinate (virtual work), may depend on inputs.
    q, qd : sequence of sympy.Symbol
        Coordinates and their velocities.

    Returns
    -------
    M : (n, n) sympy.Matrix
    f : (n, 1) sympy.Matrix

    Examples
    --------
    >>> import sympy
    >>> from deadbeat.models._lagrange import lagrange_equations
    >>> x, v, m, k, F = sympy.symbols("x v m k F")
    >>> M, f = lagrange_equations(m*v**2/2, k*x**2/2, sympy.S(0), [F], [x], [v])
    >>> (M[0], f[0])
    (m, F - k*x)
    """
    n = len(q)
    dT_dqd = [sympy.diff(kinetic, v) for v in qd]
    M = sympy.Matrix(n, n, lambda i, j: sympy.diff(dT_dqd[i], qd[j]))
    f = []
    for i in range(n):
        coupling = sum((sympy.diff(dT_dqd[i], q[j]) * qd[j] for j in range(n)), sympy.S.Zero)
        f.append(
            forces[i]
            - coupling
            + sympy.diff(kinetic, q[i])
            - sympy.diff(potential, q[i])
            - sympy.diff(dissipation, qd[i])
        )
    return M, sympy.Matrix(f)
