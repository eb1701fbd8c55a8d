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


#: RK4 substep size: ``h * max|eig(Ac)|`` at most this. The local error of RK4 on a mode
#: ``lambda`` is about ``(h lambda)^5 / 120``: 3e-11 per substep at 0.02, so about 1e-9 of
#: the state over a sample of ``dt |lambda| / 0.02`` substeps on the fastest mode of the
#: linearization, well inside what a hardware-in-the-loop test resolves.
RK4_STEP = 0.02
#: Most RK4 substeps per sample the generated plant step may take (a stiffer model is refused).
MAX_SUBSTEPS = 10_000


def nonlinear_step_function(name: str, mechanical, model):
    """One sample of the mechanical model under a held input, as code-generatable casadi.

    ``MechanicalModel.step_function`` integrates with CVODES, which casadi cannot
    generate as C; this is the same one-sample map by classical RK4 on
    ``dynamics_function()`` with ``N`` equal substeps (``N`` from :data:`RK4_STEP`),
    folded so that the C is a loop, not ``N`` copies.

    Returns
    -------
    (casadi.Function, x_star, u_star)
        ``name(x, u) -> xnext`` in absolute coordinates, and the endpoint and its
        holding input (the discrete model's deviation coordinates are ``x - x*``).
    """
    import casadi as ca

    from ..errors import ExportError

    f = mechanical.dynamics_function()
    n, m = int(f.size1_in(0)), int(f.size1_in(1))
    if (n, m) != (model.n, model.m):
        raise ExportError(
            f"mechanical model has {n} states and {m} inputs; the discrete model has "
            f"{model.n} and {model.m}"
        )
    lin = mechanical.linearize()
    rate = float(np.max(np.abs(np.linalg.eigvals(lin.Ac)))) if lin.n else 0.0
    substeps = max(1, int(np.ceil(model.dt * rate / RK4_STEP)))
    if substeps > MAX_SUBSTEPS:
        raise ExportError(
            f"the mechanical model is too stiff for a fixed-step plant step at dt = {model.dt}: "
            f"{substeps} RK4 substeps (at most {MAX_SUBSTEPS})"
        )
    h = model.dt / substeps
    x = ca.SX.sym("x", n)
    u = ca.SX.sym("u", m)
    k1 = f(x, u)
    k2 = f(x + h / 2 * k1, u)
    k3 = f(x + h / 2 * k2, u)
    k4 = f(x + h * k3, u)
    rk4 = ca.Function(f"{name}_rk4", [x, u], [x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    xm = ca.MX.sym("x", n)
    um = ca.MX.sym("u", m)
    xn = rk4.fold(substeps)(xm, ca.repmat(um, 1, substeps))
    fn = ca.Function(name, [xm, um], [xn], ["x", "u"], ["xnext"])
    x_star = np.asarray(mechanical.equilibrium_state, dtype=float).reshape(-1)
    u_star = np.asarray(mechanical.holding_input, dtype=float).reshape(-1)
    return fn, x_star, u_star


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
