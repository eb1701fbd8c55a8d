"""The controllers a rig move runs, each built from a model, and the on-board check."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from ..errors import ArgumentError, RigError
from ._rig import Rig

if TYPE_CHECKING:
    from ..models import DiscreteModel

# The models and synthesis layers are imported where they are used, so that the rig
# drivers and the emulator start without loading them (scipy.signal, sympy, casadi).

__all__ = [
    "CONTROLLERS",
    "MOVE_MODES",
    "SHAPERS",
    "TERMINAL_BELT_PERIODS",
    "rig_terminal_horizon",
    "RIG_NONLINEARITIES_KEY",
    "oscillation_period",
]

#: A model's meta key that makes ``move(controller="saturating")`` the rig controller (the
#: synthesis layer's RIG_NONLINEARITIES_KEY, repeated so that the drivers load no synthesis).
RIG_NONLINEARITIES_KEY = "rig_nonlinearities"

CONTROLLERS = ("pd", "deadbeat", "saturating", "shaped")
#: The saturating controller's modes on a rig.
MOVE_MODES = ("robust", "time-optimal")
#: The input shapers of the ``shaped`` controller (:func:`deadbeat.synthesis.input_shaper`).
SHAPERS = ("zv", "zvd", "ei")

#: The saturating controller's terminal horizon on a rig, in belt periods of the model. The
#: minimum-norm terminal law over one belt period and a tenth is gentle enough that the
#: gearhead backlash (120 counts) and stiction (350 DAC counts) do not turn it into a limit
#: cycle, and stiff enough that stiction stops the rig within a few tens of motor counts of
#: the target. Tuned on the simulated rig (plain minimum-norm law, 3000/1000-count moves from
#: six different backlash and belt states): the synthesis default (a few samples, or the
#: robust preset's detuned gain) chatters at +-1300 around the target; 1.0 period leaves
#: errors up to 65 motor counts and a sustained 40-count swing; 1.1 settles within 24 motor
#: (9 load) counts from every state; 1.3 periods stops 100 to 250 counts short (stiction
#: holds the rig before the target).
TERMINAL_BELT_PERIODS = 1.1


def oscillation_period(model: DiscreteModel) -> float:
    """Period (s) of the model's belt mode: its lightly damped mode of the highest frequency.

    :func:`deadbeat._linear.lightly_damped_modes` (a complex pair, not rigid, damping
    ratio below :data:`deadbeat._linear.MAX_DAMPING`); ``inf`` without one. A real
    negative eigenvalue or a heavily damped pair is no ringing of the belt.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.hardware import oscillation_period
    >>> round(oscillation_period(load_model("experiment")), 4)
    0.1089
    """
    from .._linear import lightly_damped_modes

    modes = lightly_damped_modes(model.A, model.dt)
    if not modes:
        return math.inf
    return max(modes, key=lambda md: md.damped_frequency).period


def rig_terminal_horizon(model: DiscreteModel) -> int:
    """The saturating controller's terminal horizon for a rig model, samples.

    :data:`TERMINAL_BELT_PERIODS` periods of the model's belt mode
    (:func:`oscillation_period`), rounded up; at least the model's order; ``4 n``
    for a model without a lightly damped mode.
    """
    period = oscillation_period(model)
    if not math.isfinite(period):
        return 4 * model.A.shape[0]
    return max(model.A.shape[0], math.ceil(TERMINAL_BELT_PERIODS * period / model.dt - 1e-9))


def _controller(kind: str, model: DiscreteModel | None, *, gains, umax, shaper_kind, dt,
                horizon=None, mode="robust"):
    """The error-state controller and, for ``shaped``, the reference schedule."""
    from ..synthesis import LinearFeedback

    if kind == "pd":
        return LinearFeedback([[gains[0], 0.0, gains[1], 0.0]]), None, {"gains": [
            [gains[0], 0.0, gains[1], 0.0]]}
    if model is None:
        raise ArgumentError(f"the {kind} controller needs a model (identify one from a test run)")
    if model.A.shape != (4, 4) or model.B.shape[1] != 1:
        raise ArgumentError(f"the rig's controllers need a 4-state, 1-input model "
                            f"[motor, load, motor_diff, load_diff], got {model.A.shape[0]} "
                            f"states and {model.B.shape[1]} inputs")
    if abs(model.dt - dt) > 1e-9:
        raise ArgumentError(f"the model's sample time {model.dt:g} s differs from the rig's "
                            f"{dt:g} s")
    if kind == "deadbeat":
        from ..synthesis import deadbeat_gain

        g = deadbeat_gain(model.A, model.B)
        return LinearFeedback(g.G), None, {"gains": np.asarray(g.G).tolist(), "index": g.index}
    if kind == "saturating" and RIG_NONLINEARITIES_KEY in model.meta:
        # the rig's nonlinearities are known (deadbeat rig identify): the controller that knows
        # them; the linear saturating controller below is for a model without them
        from ..synthesis import FrictionBacklashController

        ctrl = FrictionBacklashController(model, umax=umax, feedback_horizon=horizon)
        nl = ctrl.nonlinearities
        return ctrl, None, {"umax": umax, "rig_controller": "friction-backlash",
                            "feedback_horizon": ctrl.feedback_horizon,
                            "coulomb": list(nl.coulomb), "static": list(nl.static),
                            "backlash": nl.backlash}
    if kind == "saturating":
        from ..synthesis import SaturatingController

        if horizon is None:
            horizon = rig_terminal_horizon(model)
        # The plain minimum-norm terminal law (uncertainty=None): on the rig the dominant
        # model error is the gearhead's backlash and stiction, not the belt mode's
        # frequency, and the plain law over TERMINAL_BELT_PERIODS is what settles there.
        ctrl = SaturatingController(model, umax=umax, mode=mode, terminal_horizon=horizon,
                                    uncertainty=None)
        return ctrl, None, {"umax": umax, "rig_controller": "linear", "mode": mode,
                            "terminal_horizon": horizon,
                            "terminal_gain": np.asarray(ctrl.terminal_gain).tolist()}
    if kind == "shaped":
        from ..synthesis import input_shaper

        shaper = input_shaper(model, kind=shaper_kind)
        times = np.asarray(shaper.times, dtype=float)
        amps = np.asarray(shaper.amplitudes, dtype=float)
        steps = np.round(times / dt).astype(int)
        return LinearFeedback([[gains[0], 0.0, gains[1], 0.0]]), (steps, amps), {
            "gains": [[gains[0], 0.0, gains[1], 0.0]], "shaper": shaper_kind,
            "shaper_times": times.tolist(), "shaper_amplitudes": amps.tolist()}
    raise ArgumentError(f"controller must be one of {', '.join(CONTROLLERS)}, got '{kind}'")


def _check_on_board(rig: Rig, model, controller: str, umax, mode: str, target) -> dict:
    """Refuse an on-board move the board cannot run as asked; the log's controller metadata."""
    from ._onboard import BOARD_CONTROLLERS, board_umax, controller_description
    from ._onboard import controller_fingerprint as fingerprint

    info = rig.info()
    if controller not in BOARD_CONTROLLERS:
        raise ArgumentError(f"an on-board move runs the board's own controller, one of "
                            f"{', '.join(BOARD_CONTROLLERS)}; got '{controller}'")
    if model is None:
        raise ArgumentError(f"an on-board {controller} move needs the model the board's controller "
                            "was exported from (its hash is checked against the board's)")
    if np.any(target != np.round(target)):
        raise ArgumentError(f"an on-board move's target must be whole counts, got "
                            f"{target.tolist()}")
    limit = board_umax(model, umax)
    kind_mode = mode if controller == "saturating" else None
    expected = fingerprint(model, controller=controller, umax=limit, mode=kind_mode,
                           dac_range=(info.dac_min, info.dac_max))
    what = controller_description(model, controller=controller, umax=limit, mode=kind_mode)
    url = getattr(rig, "url", "the rig")
    if not getattr(info, "controller_hash", None):
        raise RigError(f"the rig at {url} runs no on-board controller (a board exported with "
                       "'deadbeat export-c MODEL --controller ... --board' speaking protocol "
                       "version 3 does)")
    if info.controller_hash != expected:
        raise RigError(
            f"the board at {url} runs another controller than this host expects: the board's "
            f"hash is {info.controller_hash:016x} ('{info.name}'), the host's "
            f"{expected:016x} ({what}); re-export (deadbeat export-c MODEL --controller "
            f"{controller} --board) and reflash the board, or give the host the model and "
            "options the board was exported with")
    return {"on_board": True, "controller_hash": f"{expected:016x}", "board": info.name,
            "umax": None if limit is None else limit.tolist(), "mode": kind_mode}


