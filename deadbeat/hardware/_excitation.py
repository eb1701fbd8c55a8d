"""Designed test runs: inputs that identify the rig well, within its torque and travel limits.

Three designs (``deadbeat rig test-run --excitation ...``):

* ``override`` -- the paper's run: a pre-move, a few override steps, then the PD law
  (:func:`~deadbeat.hardware.test_run`'s defaults); its commands clipped at the
  torque limit.
* ``prbs`` -- one-directional: a slow speed loop (proportional-integral on the motor
  counter's difference) holds a cruise speed chosen so that the run stays within
  the travel limit, and a pseudo-random binary sequence of a third of the cruise
  command rides on it. The motor never reverses and its torque never leaves the
  side it pushes on, so Coulomb friction is a constant (the fit's offset) and the
  gearhead backlash stays closed on one side, as in the paper's constant-speed
  pre-move. Bit held one sample: a flat spectrum to the Nyquist frequency, which
  also keeps the black-box model's structural bias small (a differenced-state
  model has no term for the previous input; its effect grows with the hold).
* ``chirp`` -- the same with a sine sweep across the band instead of the PRBS.

The designs use no model of the rig: only its torque limit, the travel limit, the
sample time and the duration. The direction in which a positive command turns
the motor counter is found at the start of the pre-move.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import ArgumentError, RigError

__all__ = ["EXCITATIONS", "ExcitationDesign", "OneWayExcitation", "design_excitation"]

#: The designs ``test_run`` knows.
EXCITATIONS = ("override", "prbs", "chirp")

#: Share of the travel limit a one-directional run may use (pre-move included): the
#: cruise speed is chosen from it. 0.85: the speed loop overshoots its cruise speed by
#: a few percent and the dither moves the position around its ramp.
TRAVEL_SHARE = 0.85

#: The dither's amplitude as a share of the command that holds the cruise speed. The
#: motor's torque then stays on the pushing side of the gearhead (the backlash stays
#: closed) and above the friction it must overcome: on the simulated rig, the mesh gap
#: never opened and the motor never slowed to a stop with a third (instrumented runs at
#: 150-200 counts per sample); at 1/2 the gap opened 7% of the time.
DITHER_SHARE = 1.0 / 3.0

#: Speed loop: proportional gain on the speed error (DAC counts per count/sample) and
#: integral gain (per sample). The rig's rigid-body time constant is ~40 samples and its
#: speed gain ~0.7 count/sample per DAC count above friction, so 2.0 closes the loop about
#: 2.4 times faster than the open loop, and 0.05 (an integral time of 40 samples) finds
#: the cruise command in the pre-move. The loop only holds the mean speed: the dither,
#: not the loop, excites the rig.
SPEED_KP = 2.0
SPEED_KI = 0.05

#: Pre-move (not logged): the speed loop brings the rig to its cruise speed, s.
PREMOVE_TIME = 0.4

#: The command of the first pre-move samples, as a share of the torque limit, until the
#: motor counter moves (static friction is overcome and the direction is known).
BREAKAWAY_SHARE = 0.5

#: A chirp sweeps from this many cycles per run to this share of the Nyquist frequency.
CHIRP_START_CYCLES = 2.0
CHIRP_END_NYQUIST = 0.5


@dataclass(frozen=True)
class ExcitationDesign:
    """What a designed run will do.

    Attributes
    ----------
    kind : str
        ``"override"``, ``"prbs"`` or ``"chirp"``.
    samples : int
        Logged samples.
    dt : float
        Sample time, s.
    umax : float
        The torque limit the commands stay within, DAC counts.
    travel : float
        Counts either side of the start the motor counter may move.
    cruise_speed : float
        One-directional designs: the mean speed of the motor counter, counts per
        sample (0 for ``override``).
    premove_samples : int
        Unlogged samples before the run (one-directional designs).
    """

    kind: str
    samples: int
    dt: float
    umax: float
    travel: float
    cruise_speed: float = 0.0
    premove_samples: int = 0

    def to_meta(self) -> dict:
        """For the log's metadata (``excitation``)."""
        return {"kind": self.kind, "samples": self.samples, "umax": self.umax,
                "travel": self.travel, "cruise_speed": self.cruise_speed,
                "premove_samples": self.premove_samples,
                "dither_share": DITHER_SHARE if self.kind != "override" else None}


def design_excitation(kind: str, *, dt: float, duration: float, umax: float,
                      travel: float) -> ExcitationDesign:
    """The design of a test run of ``duration`` seconds.

    Parameters
    ----------
    kind : {"override", "prbs", "chirp"}
    dt : float
        Sample time, s.
    duration : float
        Logged time, s.
    umax : float
        Torque limit, DAC counts.
    travel : float
        Counts the motor counter may move either side of the start.

    Returns
    -------
    ExcitationDesign

    Raises
    ------
    ArgumentError
        An unknown kind, or a duration, limit or travel that is not positive.

    Examples
    --------
    >>> from deadbeat.hardware import design_excitation
    >>> d = design_excitation("prbs", dt=0.005, duration=2.0, umax=1300, travel=86400)
    >>> d.samples, round(d.cruise_speed)
    (401, 167)
    """
    if kind not in EXCITATIONS:
        raise ArgumentError(f"excitation must be one of {', '.join(EXCITATIONS)}, got '{kind}'")
    for name, v in (("duration", duration), ("umax", umax), ("travel", travel), ("dt", dt)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ArgumentError(f"{name} must be a positive number, got {v!r}")
    samples = max(2, int(round(duration / dt)) + 1)
    if kind == "override":
        return ExcitationDesign(kind, samples, dt, float(umax), float(travel))
    pre = max(1, int(round(PREMOVE_TIME / dt)))
    # the pre-move accelerates roughly linearly to the cruise speed: half its samples' worth
    cruise = TRAVEL_SHARE * travel / (samples + pre / 2)
    return ExcitationDesign(kind, samples, dt, float(umax), float(travel), cruise, pre)


@dataclass
class OneWayExcitation:
    """The controller of a one-directional designed run (``prbs`` or ``chirp``).

    Call :meth:`premove` for each pre-move sample, then :meth:`step` for each logged one;
    both take the counters and return the command (an int within ``+-umax``).
    """

    design: ExcitationDesign
    seed: int = 1
    _direction: float = field(default=0.0, init=False)
    _integral: float = field(default=0.0, init=False)
    _prev: float | None = field(default=None, init=False)
    _dither: np.ndarray = field(default_factory=lambda: np.zeros(0), init=False)
    _start: float | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        d = self.design
        n = d.samples
        if d.kind == "prbs":
            from ..models import prbs

            self._dither = prbs(n, amplitude=1.0, hold=1, seed=self.seed).values[:, 0]
        else:
            t = np.arange(n) * d.dt
            T = n * d.dt
            f0 = CHIRP_START_CYCLES / T
            f1 = CHIRP_END_NYQUIST * 0.5 / d.dt
            self._dither = np.sin(2 * math.pi * (f0 * t + (f1 - f0) * t * t / (2 * T)))

    @property
    def direction(self) -> float:
        """+1 when a positive command turns the motor counter up, -1 when down."""
        return self._direction

    def _speed(self, motor: float) -> float:
        v = 0.0 if self._prev is None else (motor - self._prev) * self._direction
        self._prev = motor
        return v

    def _clip(self, u: float) -> int:
        lim = math.floor(self.design.umax)
        return int(max(-lim, min(lim, round(u))))

    def premove(self, counts) -> int:
        """One pre-move sample: breakaway until the counter moves, then the speed loop."""
        motor = float(counts[0])
        if self._start is None:
            self._start = motor
        d = self.design
        if self._direction == 0.0:
            if self._prev is not None and motor != self._start:
                self._direction = 1.0 if motor > self._start else -1.0
                self._integral = BREAKAWAY_SHARE * d.umax
            else:
                self._prev = motor
                return self._clip(BREAKAWAY_SHARE * d.umax)
        return self._clip(self._loop(motor, 0.0))

    def _loop(self, motor: float, dither: float) -> float:
        v = self._speed(motor)
        e = self.design.cruise_speed - v
        self._integral = min(max(self._integral + SPEED_KI * e, 0.0), self.design.umax)
        return self._integral + SPEED_KP * e + dither

    def step(self, k: int, counts) -> int:
        """Logged sample ``k``: the speed loop plus the dither."""
        if self._direction == 0.0:
            raise RigError("the designed run's motor never moved in its pre-move: is the "
                           "amplifier on and the torque limit high enough?")
        amplitude = DITHER_SHARE * self._integral
        dither = amplitude * float(self._dither[min(k, self._dither.size - 1)])
        return self._clip(self._loop(float(counts[0]), dither))
