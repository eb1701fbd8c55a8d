"""casadi code generation for the exported laws and the model step.

The feedback law and the plant step are casadi ``Function`` objects built on
scalar (SX) expressions, so the generated C is straight-line arithmetic with
every constant printed to 17 significant digits, the products summed in state
order, no loop and no work array. :func:`generate` returns the C text of one
``CodeGenerator`` holding every function, prefixed so that two exports link
into one firmware image without a clash, and the work-vector sizes the
caller's wrapper allocates statically (no heap in any step).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CasadiCode", "law_function", "linear_step_function", "generate"]


@dataclass(frozen=True)
class CasadiCode:
    """Generated C text and, per function name, ``(sz_arg, sz_res, sz_iw, sz_w)``."""

    source: str
    sizes: dict
    version: str


def law_function(name: str, G: np.ndarray, umax: np.ndarray | None):
    """``u = sat(G x)``: the saturated linear law as a casadi Function ``name(x) -> u``."""
    import casadi as ca

    m, n = G.shape
    x = ca.SX.sym("x", n)
    u = ca.mtimes(ca.DM(G), x)
    if umax is not None:
        lim = ca.DM(umax.reshape(m, 1))
        u = ca.fmin(ca.fmax(u, -lim), lim)
    return ca.Function(name, [x], [u], ["x"], ["u"])


def linear_step_function(name: str, A: np.ndarray, B: np.ndarray):
    """``x(k+1) = A x(k) + B u(k)`` as a casadi Function ``name(x, u) -> xnext``."""
    import casadi as ca

    n, m = B.shape
    x = ca.SX.sym("x", n)
    u = ca.SX.sym("u", m)
    xn = ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u)
    return ca.Function(name, [x, u], [xn], ["x", "u"], ["xnext"])


def generate(functions, *, prefix: str, use_float: bool) -> CasadiCode:
    """C text of ``functions`` from one casadi ``CodeGenerator``.

    Parameters
    ----------
    functions : sequence of casadi.Function
    prefix : str
        A C identifier; casadi's internal helpers are named ``prefix_...``.
    use_float : bool
        ``casadi_real`` is ``float`` instead of ``double``.
    """
    import casadi as ca

    opts = {
        "prefix": prefix,
        "casadi_real": "float" if use_float else "double",
        "casadi_int": "int",
        "with_header": False,
        "with_mem": False,
        "with_export": False,
        "verbose": False,
    }
    cg = ca.CodeGenerator(f"{prefix}.c", opts)
    sizes = {}
    for f in functions:
        cg.add(f)
        sizes[f.name()] = (f.sz_arg(), f.sz_res(), f.sz_iw(), f.sz_w())
    return CasadiCode(cg.dump(), sizes, ca.__version__)
