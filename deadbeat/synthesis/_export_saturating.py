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

import numpy as np

from ..errors import ExportError
from ._export_names import c_array, c_number
from ._export_templates import render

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
    body = render(
        "saturating_step.c.in",
        P=P,
        REAL=real,
        MODE=ctrl.mode,
        H=dual.qp_horizon,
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
    header = render("saturating_step.h.in", P=P, H=dual.qp_horizon)
    n, m, H = dual.n, dual.m, dual.qp_horizon
    size = 4 if use_float else 8
    const_bytes = size * (m + n + n * n + H * m * n + H * n + m * n + nadm * n
                          + len(dual.seed_horizons) * n * n) + 4 * len(dual.seed_horizons)
    work_bytes = size * ((H + 1) * n + 5 * H * m + 4 * H * m + 2 * n * n + H * m + 3 * n) \
        + H * m
    readme = render(
        "saturating_README.md.in", P=P, MODE=ctrl.mode, TERMINAL_HORIZON=ctrl.terminal_horizon,
        H=H, NX=n, STEP=_dual.STEP_ITERATIONS, NEWTON=_dual.NEWTON_ITERATIONS,
        CONST_BYTES=const_bytes, WORK_BYTES=work_bytes, FLOAT=use_float,
        FEAS_FLOAT=f"{FEASIBILITY_TOL_FLOAT:g}", FEAS_DOUBLE=f"{_dual.FEASIBILITY_TOL:g}",
        GRAM=f"{gram:.1e}", GRAM_OK=gram <= FLOAT_GRAM_CONDITION,
    ).rstrip("\n")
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
