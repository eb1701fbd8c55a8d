"""The controllers a rig move runs, each built from a model, and the on-board check."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .._checks import one_of
from ..errors import ArgumentError, RigError
from ._rig import Rig
from ._rig_control import RIG_DRIVE_KEY  # with the drive's parameters: the release
from ._run import RIG_UMAX
from ._settings import MOVE_CONTROLLERS

if TYPE_CHECKING:
    from ..models import DiscreteModel

__all__ = [
    "MoveLaw",
    "PD",
    "Deadbeat",
    "Saturating",
    "FrictionBacklash",
    "Release",
    "Shaped",
    "STRATEGIES",
    "move_controller",
    "TERMINAL_BELT_PERIODS",
    "rig_terminal_horizon",
    "RIG_NONLINEARITIES_KEY",
    "oscillation_period",
]

#: A model's meta key that makes ``move(controller="saturating")`` the rig controller (the
#: synthesis layer's RIG_NONLINEARITIES_KEY, repeated so that the drivers load no synthesis).
RIG_NONLINEARITIES_KEY = "rig_nonlinearities"

#: A model's sample time may differ from the rig's by this much, s (a model file stores
#: ``dt`` as text: 0.005 comes back as 0.005 or within a rounding of it, never 1e-9 off).
MODEL_DT_TOL = 1e-9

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


@dataclass(frozen=True)
class MoveLaw:
    """What a move runs: the error-state controller, the reference schedule (``shaped``:
    the shaper's ``(steps, amplitudes)``, else None) and the log's controller metadata."""

    controller: Any
    schedule: tuple[np.ndarray, np.ndarray] | None
    meta: dict


def _check_model(name: str, model: DiscreteModel | None, dt: float) -> DiscreteModel:
    if model is None:
        raise ArgumentError(f"the {name} controller needs a model (identify one from a test run)")
    if model.A.shape != (4, 4) or model.B.shape[1] != 1:
        raise ArgumentError(f"the rig's controllers need a 4-state, 1-input model "
                            f"[motor, load, motor_diff, load_diff], got {model.A.shape[0]} "
                            f"states and {model.B.shape[1]} inputs")
    if abs(model.dt - dt) > MODEL_DT_TOL:
        raise ArgumentError(f"the model's sample time {model.dt:g} s differs from the rig's "
                            f"{dt:g} s")
    return model


def _pd_row(gains) -> list[list[float]]:
    return [[float(gains[0]), 0.0, float(gains[1]), 0.0]]


class PD:
    """The paper's PD law on motor position error and motor difference; no model needed."""

    name = "pd"

    def build(self, model, settings, dt: float) -> MoveLaw:
        from ..synthesis import LinearFeedback

        return MoveLaw(LinearFeedback(_pd_row(settings.gains)), None,
                       {"gains": _pd_row(settings.gains)})


class Deadbeat:
    """The paper's deadbeat feedback ``u = sat(G e)`` on the model, limited only by the DAC."""

    name = "deadbeat"

    def build(self, model, settings, dt: float) -> MoveLaw:
        from ..synthesis import LinearFeedback, deadbeat_gain

        model = _check_model(self.name, model, dt)
        g = deadbeat_gain(model.A, model.B)
        return MoveLaw(LinearFeedback(g.G), None,
                       {"gains": np.asarray(g.G).tolist(), "index": g.index})


class Saturating:
    """The linear saturation-aware terminal controller, limited to ``umax``, with the plain
    minimum-norm terminal law over :func:`rig_terminal_horizon` (on the rig the dominant
    model error is the gearhead's backlash and stiction, not the belt mode's frequency,
    and the plain law over TERMINAL_BELT_PERIODS is what settles there)."""

    name = "saturating"

    def build(self, model, settings, dt: float) -> MoveLaw:
        from ..synthesis import SaturatingController

        model = _check_model(self.name, model, dt)
        umax = float(RIG_UMAX if settings.umax is None else settings.umax)
        horizon = rig_terminal_horizon(model) if settings.horizon is None else settings.horizon
        ctrl = SaturatingController(model, umax=umax, mode=settings.mode,
                                    terminal_horizon=horizon, uncertainty=None)
        return MoveLaw(ctrl, None, {"umax": umax, "rig_controller": "linear",
                                    "mode": settings.mode, "terminal_horizon": horizon,
                                    "terminal_gain": np.asarray(ctrl.terminal_gain).tolist()})


def _rig_law(kind: str, model, settings, dt: float) -> MoveLaw:
    """A rig controller's law (``kind`` ``friction-backlash`` or ``release``) and its log's
    metadata: the limit, the identified nonlinearities and the controller's horizon option."""
    from ..synthesis import FrictionBacklashController, ReleaseController

    model = _check_model("saturating", model, dt)
    umax = float(RIG_UMAX if settings.umax is None else settings.umax)
    if kind == "release":
        ctrl, horizon = ReleaseController(model, umax=umax, horizon=settings.horizon), {
            "horizon": settings.horizon}
    else:
        ctrl = FrictionBacklashController(model, umax=umax, feedback_horizon=settings.horizon)
        horizon = {"feedback_horizon": ctrl.feedback_horizon}
    nl = ctrl.nonlinearities
    return MoveLaw(ctrl, None, {"umax": umax, "rig_controller": kind, **horizon,
                                "coulomb": list(nl.coulomb), "static": list(nl.static),
                                "backlash": nl.backlash})


class FrictionBacklash:
    """The rig controller: the model's identified nonlinearities (``deadbeat rig identify``)
    compensated (friction, backlash take-up) around a shaped plan; ``saturating`` on a
    model that has them but not the drive's parameters."""

    name = "saturating"

    def build(self, model, settings, dt: float) -> MoveLaw:
        return _rig_law("friction-backlash", model, settings, dt)


class Release:
    """The rig controller that stops dead (``ReleaseController``): a plan of the identified
    drive to a release into a free coast; ``saturating`` on a model with the rig's
    nonlinearities and drive (``deadbeat rig identify``). A move it has no plan for runs the
    friction-backlash controller."""

    name = "saturating"

    def build(self, model, settings, dt: float) -> MoveLaw:
        return _rig_law("release", model, settings, dt)


class Shaped:
    """The PD law tracking a target stepped through an input shaper of the model's belt mode."""

    name = "shaped"

    def build(self, model, settings, dt: float) -> MoveLaw:
        from ..synthesis import LinearFeedback, input_shaper

        shaper = input_shaper(_check_model(self.name, model, dt), kind=settings.shaper)
        times = np.asarray(shaper.times, dtype=float)
        amps = np.asarray(shaper.amplitudes, dtype=float)
        steps = np.round(times / dt).astype(int)
        return MoveLaw(LinearFeedback(_pd_row(settings.gains)), (steps, amps), {
            "gains": _pd_row(settings.gains), "shaper": settings.shaper,
            "shaper_times": times.tolist(), "shaper_amplitudes": amps.tolist()})


#: Each of :data:`MOVE_CONTROLLERS` and the strategy that builds its law from a model.
STRATEGIES = {"pd": PD(), "deadbeat": Deadbeat(), "saturating": Saturating(),
              "shaped": Shaped()}


def move_controller(kind: str, model: DiscreteModel | None):
    """The strategy a move of ``kind`` runs: ``saturating`` on a model with the rig's
    nonlinearities in its meta is the rig controller: :class:`Release` with the drive's
    parameters too (``meta['rig_drive']``), else :class:`FrictionBacklash`.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.hardware import MoveSettings
    >>> from deadbeat.hardware._move_controllers import move_controller
    >>> m = load_model("experiment")
    >>> law = move_controller("deadbeat", m).build(m, MoveSettings(), m.dt)
    >>> law.meta["index"], law.schedule is None
    (4, True)
    """
    one_of(kind, MOVE_CONTROLLERS, "controller")
    if kind == "saturating" and model is not None and RIG_NONLINEARITIES_KEY in model.meta:
        return Release() if RIG_DRIVE_KEY in model.meta else FrictionBacklash()
    return STRATEGIES[kind]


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


