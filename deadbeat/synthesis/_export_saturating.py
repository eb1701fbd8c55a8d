"""The saturating controller as C: the structured solver of ``_dual`` transcribed, no solver code.

:class:`~deadbeat.synthesis.SaturatingController` solves each minimum-time step
exactly on the problem's structure (:class:`~deadbeat.synthesis.SaturatingDual`:
semismooth Newton on the ``n`` dual multipliers, certificates for every
horizon). ``templates/saturating_step.c.in`` is the same algorithm in C99, with
the same iteration caps, tolerances and fallbacks; this module fills it with the
controller's numbers (the scaled model, the rows ``(As^k Bs)'`` of every
reachability matrix, the Cholesky pivot floors, the terminal law and its
admission test). Nothing is allocated at run time and no third-party code is
needed: every file compiles under ``cc -std=c99 -Wall -Wextra -Werror -pedantic``.

This is a transcription, not a second design: every number comes from the
Python controller object, and the tests compare the two step by step.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from string import Template

import numpy as np

from ..errors import ExportError
from ._export_names import c_array, c_number

__all__ = [
    "SaturatingParts",
    "saturating_parts",
    "STATUS_CODES",
    "FEASIBILITY_TOL_FLOAT",
    "CERTIFICATE_RTOL_FLOAT",
    "PIVOT_RTOL_FLOAT",
    "FLOAT_GRAM_CONDITION",
]

#: ``NAME_status()`` codes.
STATUS_CODES = {"ok": 0, "min-time": 1, "terminal": 2, "infeasible": 3, "solver-failed": 4}

#: With ``--float`` the terminal residual is resolved to a few hundred float epsilons of
#: ``max(1, |r|)`` (sums of up to 64 m terms of single-precision rounding, ~1e-7 each).
FEASIBILITY_TOL_FLOAT = 1e-5
#: With ``--float`` a certificate needs this margin (the same sums in single precision).
CERTIFICATE_RTOL_FLOAT = 1e-5
#: With ``--float`` Cholesky pivots below this fraction of the diagonal are floored: single
#: precision resolves a pivot to about n epsilons of the diagonal (6e-8 each).
PIVOT_RTOL_FLOAT = 1e-6
#: A ``--float`` export warns when the largest reachability Gram matrix ``M_H M_H'`` (scaled)
#: has a condition number above this: single precision (6e-8) then resolves its smallest
#: directions to no better than a few percent, and the controller may take extra steps or
#: run out of iterations (``two-link-belt``: ~1e9; the single-input library models: ~1e4-1e5,
#: where the float and double controllers settle on the same step).
FLOAT_GRAM_CONDITION = 1e6

_HEADER = """
/* The saturating controller's status after each ${P}_step (${P}_status). */
#define ${P}_HAS_STATUS 1
#define ${P}_STATUS_OK 0            /* reset, no step yet */
#define ${P}_STATUS_MIN_TIME 1      /* receding-horizon minimum-time step */
#define ${P}_STATUS_TERMINAL 2      /* the linear terminal law, unsaturated on its path */
#define ${P}_STATUS_INFEASIBLE 3    /* fallback: target beyond ${P}_MAX_HORIZON, best reduction */
#define ${P}_STATUS_SOLVER_FAILED 4 /* fallback: iteration budget out; shifted plan or the law */
#define ${P}_MAX_HORIZON $H
int ${P}_status(void);
int ${P}_horizon(void);    /* the last minimum-time horizon N (0 in the terminal phase) */
int ${P}_solves(void);     /* horizons tried in the last step */
int ${P}_iterations(void); /* Newton iterations in the last step (bounded: see ${P}.c) */
"""


@dataclass(frozen=True)
class SaturatingParts:
    """What ``export_c`` splices into the folder for the saturating controller."""

    body: str
    header: str
    readme: str
    details: Mapping[str, object]


def _controller(model, umax, mode, controller):
    from ._saturating import SaturatingController

    if controller is None:
        try:
            return SaturatingController(model, umax=umax, mode=mode)
        except ValueError as exc:  # a bad mode, a model that is not controllable
            raise ExportError(f"no saturating controller for this model: {exc}") from exc
    if not isinstance(controller, SaturatingController):
        raise ExportError(
            f"saturating must be a SaturatingController, got {type(controller).__name__}"
        )
    if controller.model.n != model.n or controller.model.m != model.m or not (
        np.array_equal(controller.model.A, model.A) and np.array_equal(controller.model.B, model.B)
    ):
        raise ExportError("the SaturatingController was designed on another model")
    if not np.array_equal(controller.umax, umax):
        raise ExportError(
            f"the SaturatingController has umax {controller.umax.tolist()}, not {umax.tolist()}"
        )
    return controller


def _template() -> str:
    return (resources.files("deadbeat.synthesis") / "templates" / "saturating_step.c.in"
            ).read_text(encoding="utf-8")


def saturating_parts(model, umax: np.ndarray, *, prefix: str, use_float: bool, mode: str,
                     controller=None) -> SaturatingParts:
    """Generate the saturating controller's C for :func:`export_c`."""
    from . import _dual
    from . import _saturating as sat

    ctrl = _controller(model, umax, mode, controller)
    dual = ctrl.dual
    P = prefix
    real = "float" if use_float else "double"
    floor = dual.pivot_floor
    feas, cert = _dual.FEASIBILITY_TOL, _dual.CERTIFICATE_RTOL
    if use_float:
        floor = floor / _dual.PIVOT_RTOL * PIVOT_RTOL_FLOAT
        feas, cert = FEASIBILITY_TOL_FLOAT, CERTIFICATE_RTOL_FLOAT

    def arr(values) -> str:
        return c_array(np.asarray(values, dtype=float).ravel(), use_float=use_float)

    nadm = ctrl.admissibility.shape[0]
    gram = float(np.linalg.cond(dual.rows.T @ dual.rows))
    if use_float and gram > FLOAT_GRAM_CONDITION:
        warnings.warn(
            f"single precision cannot resolve model '{model.name}''s reachable sets: their Gram "
            f"matrix has condition number {gram:.1e} (float resolves about 1e7); the float "
            "controller may take extra steps or run out of iterations near the edge of "
            "reachability; export in double precision", stacklevel=3)
    body = Template(_template()).substitute(
        P=P,
        REAL=real,
        MODE=ctrl.mode,
        H=dual.horizon,
        NADM=nadm,
        NEWTON=_dual.NEWTON_ITERATIONS,
        STEP=_dual.STEP_ITERATIONS,
        FEAS=c_number(feas, use_float=use_float),
        CERT=c_number(cert, use_float=use_float),
        BOUND=c_number(sat.BOUND_RTOL, use_float=use_float),
        PENALTY=c_number(dual.penalty, use_float=use_float),
        FABS="fabsf" if use_float else "fabs",
        SQRT="sqrtf" if use_float else "sqrt",
        UMAX=arr(ctrl.umax),
        XSCALE=arr(dual.x_scale),
        AS=arr(dual.As),
        ROWS=arr(dual.rows),
        FLOOR=arr(floor),
        GAIN=arr(ctrl.terminal_gain),
        NSEEDS=len(dual.seed_horizons),
        SEEDN=", ".join(str(int(N)) for N in dual.seed_horizons),
        SEEDG=arr(dual.seed_grams),
        ADM=arr(ctrl.admissibility),
    )
    header = Template(_HEADER).substitute(P=P, H=dual.horizon)
    n, m, H = dual.n, dual.m, dual.horizon
    size = 4 if use_float else 8
    const_bytes = size * (m + n + n * n + H * m * n + H * n + m * n + nadm * n
                          + len(dual.seed_horizons) * n * n) + 4 * len(dual.seed_horizons)
    work_bytes = size * ((H + 1) * n + 5 * H * m + 4 * H * m + 2 * n * n + H * m + 3 * n) \
        + H * m
    readme = "\n".join([
        "## The saturating controller",
        "",
        f"`{P}_step` is `deadbeat.synthesis.SaturatingController` (mode `{ctrl.mode}`, terminal "
        f"horizon {ctrl.terminal_horizon}, largest horizon {H}) transcribed: far from the "
        "endpoint a receding-horizon minimum-time step (the shortest horizon whose bounded "
        "commands reach the target, and the minimum-norm such sequence); near it the linear "
        "terminal law, once it stays within umax along its whole predicted path. After each "
        f"step `{P}_status()` says what it did: `{P}_STATUS_MIN_TIME`, `{P}_STATUS_TERMINAL`, "
        f"`{P}_STATUS_INFEASIBLE` (target beyond {H} steps: the bounded command that leaves "
        f"the smallest terminal error) or `{P}_STATUS_SOLVER_FAILED` (the iteration budget "
        f"ran out: the previous plan shifted, or the saturated terminal law); `{P}_horizon()` "
        f"is the horizon N of the last minimum-time step. The state of the warm start lives "
        f"inside the module (`{P}_reset()` before a move).",
        "",
        "How a step is solved: the minimum-norm bounded sequence is `v = clip(M_N' mu)` "
        f"for the {n} multipliers `mu` of its dual, found by semismooth Newton (an "
        f"{n} x {n} Cholesky solve per iteration, an exact line search); a direction `d` "
        "with `r_N' d` above the reachable set's support function proves horizon N, and "
        "every shorter one, unreachable. Each step starts from the previous step's "
        "multiplier and certificate, which solve the next step's problem exactly when the "
        "plant is the model: a moving step then costs one residual check and one "
        "certificate check. The first step after a reset searches the horizon from scratch "
        "(a few Newton iterations for each of a few horizons).",
        "",
        f"Bounded time, no allocation: at most {_dual.STEP_ITERATIONS} + "
        f"{_dual.NEWTON_ITERATIONS} iterations per step (`{P}_STEP_ITERATIONS` + "
        f"`{P}_NEWTON_ITERATIONS`), each O(H m n + n^3) operations; `{P}_iterations()` says "
        "how many the last step took. A horizon that its iteration cap leaves undecided "
        "counts as unreachable (an unreachable horizon is never used). Static data: "
        f"{const_bytes} bytes of constant tables (flash) and {work_bytes} bytes of work "
        "arrays (RAM). No third-party sources: every file compiles warning-free with "
        "`cc -std=c99 -Wall -Wextra -Werror -pedantic`.",
    ])
    if use_float:
        readme += (
            "\n\nSingle precision: the terminal condition is resolved to "
            f"{FEASIBILITY_TOL_FLOAT:g} of the scaled target (double: {_dual.FEASIBILITY_TOL:g}), "
            "so near the edge of reachability the float controller may take one step more "
            "than the double one. The reachable sets' Gram matrix here has condition number "
            f"{gram:.1e}" + (" (fine for single precision)." if gram <= FLOAT_GRAM_CONDITION
                             else ": too large for single precision; use double.")
        )
    details = {
        "solver": "structured dual (semismooth Newton on the n multipliers), no solver sources",
        "mode": ctrl.mode,
        "terminal_horizon": ctrl.terminal_horizon,
        "max_horizon": H,
        "newton_iterations": _dual.NEWTON_ITERATIONS,
        "step_iterations": _dual.STEP_ITERATIONS,
        "feasibility_tol": feas,
        "certificate_rtol": cert,
        "admissibility_rows": int(nadm),
        "gram_condition": gram,
        "const_bytes": int(const_bytes),
        "work_bytes": int(work_bytes),
        "status_codes": dict(STATUS_CODES),
        "controller_kwargs": {"mode": ctrl.mode},
    }
    return SaturatingParts(body=body, header=header, readme=readme, details=details)
