"""The rig's terminal controller as C: ``templates/friction_step.c.in`` filled from the controller.

:class:`~deadbeat.synthesis.FrictionBacklashController` plans each move in its
first step and then tracks it; the template is the same algorithm in C99 with
the same tables (the rigid part's reachability rows, powers and Gram
matrices, the motor row's responses, the shaper, the tracking law), the same
thresholds and the same search. Every number comes from the Python controller
object; the tests compare the two step by step (and on a logged rig move).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..errors import ExportError
from ._export_names import c_array, c_number
from ._export_templates import render

__all__ = ["RigControllerParts", "rig_controller_parts", "RIG_STATUS_CODES"]

#: ``NAME_status()`` codes.
RIG_STATUS_CODES = {"ok": 0, "drive": 1, "transit": 2, "brake": 3, "settle": 4, "hold": 5,
                    "solver-failed": 6}



@dataclass(frozen=True)
class RigControllerParts:
    """What ``export_c`` splices into the folder for the rig controller."""

    body: str
    header: str
    readme: str
    details: Mapping[str, object]


def _controller(model, umax, controller):
    from ._friction import FrictionBacklashController

    if controller is None:
        try:
            return FrictionBacklashController(model, umax=umax)
        except ValueError as exc:
            raise ExportError(f"no rig controller for this model: {exc}") from exc
    if not isinstance(controller, FrictionBacklashController):
        raise ExportError(f"the rig controller must be a FrictionBacklashController, got "
                          f"{type(controller).__name__}")
    if not (np.array_equal(controller.model.A, model.A)
            and np.array_equal(controller.model.B, model.B)):
        raise ExportError("the FrictionBacklashController was designed on another model")
    if umax is not None and not np.array_equal(controller.umax, np.asarray(umax, float)):
        raise ExportError(f"the FrictionBacklashController has umax {controller.umax.tolist()}, "
                          f"not {np.asarray(umax).tolist()}")
    return controller


def rig_controller_parts(model, umax, *, prefix: str, use_float: bool, controller=None
                         ) -> RigControllerParts:
    """Generate the rig controller's C for :func:`export_c`."""
    from . import _friction as fr

    ctrl = _controller(model, umax, controller)
    nl = ctrl.nonlinearities
    P = prefix

    def arr(values) -> str:
        return c_array(np.asarray(values, dtype=float).ravel(), use_float=use_float)

    def num(v) -> str:
        return c_number(float(v), use_float=use_float)

    H = fr.MAX_PLAN_STEPS
    D = ctrl.shaper_delay
    L = ctrl.motor_free.shape[0]
    if L != H + D + 2:
        raise ExportError("internal: the motor-row tables do not have HMAX + DZ + 2 rows")
    body = render("friction_step.c.in",
        P=P,
        REAL="float" if use_float else "double",
        N1=ctrl.n + 1,
        R=ctrl.Ar.shape[0],
        HMAX=H,
        DZ=D,
        MINPLAN=fr.MIN_PLAN_STEPS,
        GALLOP=num(fr.PLAN_GALLOP),
        UNIMODAL=num(fr.UNIMODAL_TOLERANCE),
        REVERSE=num(fr.REVERSE_TOLERANCE),
        LEAD=fr.TRANSIT_LEAD,
        MINBRAKE=num(fr.MIN_TRANSIT_BRAKE),
        MAXTRANSIT=fr.MAX_TRANSIT_STEPS,
        REST=fr.REST_SAMPLES,
        MOTION=num(fr.MOTION_COUNTS),
        FBLIMIT=num(fr.FEEDBACK_LIMIT),
        OBSSKIP=fr.OBSERVER_SKIP,
        OBSMIN=fr.OBSERVER_MIN_SAMPLES,
        OBSMAX=num(fr.OBSERVER_MAX_FRACTION),
        PLANLIMIT=num(ctrl.plan_limit),
        BACKLASH=num(nl.backlash),
        MOTORGAIN=num(ctrl.motor_gain),
        GAINSIGN=num(ctrl.gain_sign),
        FABS="fabsf" if use_float else "fabs",
        SQRT="sqrtf" if use_float else "sqrt",
        CEIL="ceilf" if use_float else "ceil",
        UMAX=num(ctrl.umax[0]),
        COULOMB=", ".join(num(v) for v in nl.coulomb),
        STATIC=", ".join(num(v) for v in nl.static),
        A=arr(ctrl.A),
        B=arr(ctrl.B),
        TR=arr(ctrl.Tr),
        ER=arr(ctrl.Er),
        ROWS=arr(ctrl.plan_rows),
        POWERS=arr(ctrl.plan_powers),
        GRAMS=arr(ctrl.plan_grams),
        FLOORS=arr(ctrl.plan_floors),
        RPOW=arr(ctrl.rigid_powers),
        CORR=arr(ctrl.end_correction),
        MFREE=arr(ctrl.motor_free),
        MIMP=arr(ctrl.motor_impulse),
        SHAPER=arr(ctrl.shaper),
        GAIN=arr(ctrl.gain),
    )
    header = render("friction_step.h.in", P=P)
    size = 4 if use_float else 8
    n1, r = ctrl.n + 1, ctrl.Ar.shape[0]
    rj = r + 1
    const_bytes = size * (3 + 2 + 2 + n1 * n1 + n1 + 2 * r * n1 + H * rj + (H + 1) * rj * rj
                          + H * rj * rj + H * rj + (H + 1) * r * r + r * r + L * n1 + L
                          + D + 1 + n1)
    work_bytes = size * (2 * (H + D) + H + (H + D + 1) + n1 + 2)
    readme = "\n".join([
        "## The rig controller",
        "",
        f"`{P}_step` is `deadbeat.synthesis.FrictionBacklashController` transcribed: on the "
        "first step after a reset it plans the move (a minimum-jerk move of the model's "
        "rigid part, shaped by a ZV shaper for the belt mode, the shortest whose command "
        f"stays within {ctrl.plan_limit:.0f} DAC counts and whose reference motor speed rises "
        "and falls once), then tracks it with the identified Coulomb friction "
        f"({nl.coulomb[0]:.0f} / {nl.coulomb[1]:.0f} DAC counts, increasing / decreasing "
        f"count) added; at the predicted mesh reversal the feedback is suspended while the "
        f"motor side crosses the {nl.backlash:.0f}-count backlash, the rest of the plan is "
        "recomputed from the measured state, and from then on the feedback never pushes "
        "(the mesh stays on the braking flank); at rest after the plan the command is held "
        f"at 0. `{P}_status()` says which phase the last step was in.",
        "",
        f"Bounded time, no allocation: the first step evaluates at most about "
        f"2 log2({H}) plans of O({H + D}) operations, the step after the mesh reversal one, "
        f"every other step O({n1}^2). Static data: {const_bytes} bytes of constant tables "
        f"(flash) and {work_bytes} bytes of work arrays (RAM). Call `{P}_reset()` before "
        "every move.",
    ])
    details = {
        "controller": "FrictionBacklashController",
        "plan_limit": ctrl.plan_limit,
        "max_plan_steps": H,
        "shaper_delay": D,
        "feedback_horizon": ctrl.feedback_horizon,
        "coulomb": list(nl.coulomb),
        "static": list(nl.static),
        "backlash": nl.backlash,
        "const_bytes": int(const_bytes),
        "work_bytes": int(work_bytes),
        "status_codes": dict(RIG_STATUS_CODES),
    }
    return RigControllerParts(body=body, header=header, readme=readme, details=details)
