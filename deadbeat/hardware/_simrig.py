"""A simulated rig: the paper's belt-drive apparatus, integrated between samples.

Three bodies, angles at the gearhead output (the motor pulley shaft) and at the
load shaft:

- the motor side: rotor inertia reflected through the 5.5:1 gearhead, driven by
  the command (torque per DAC count, saturating near 1300 counts), with stiction
  (no motion below about 350 counts), Coulomb and viscous friction;
- the motor pulley, coupled to the motor side through the gearhead's backlash
  (a dead zone of 0.5 degree, then a stiff, damped gear mesh);
- the load pulley with the dumbbell (two 10 lb disks at the ends of a 10 in rod),
  coupled to the motor pulley by a 3:1 belt of two strands (stiffness and damping
  such that the belt mode's period is about 0.11 s).

Encoders of 86,400 counts per revolution on both pulleys feed 12-bit up/down
counters; the D/A takes -2048..2047. The dynamics are integrated under the held
command with a fixed-step semi-implicit Euler scheme (stiction by the Karnopp
rule at each step), so that a run is fast and exactly repeatable. Noise and
spurious counter reads are optional and seeded. Every parameter lives in
``simrig.toml`` beside this module.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from .._linear import lightly_damped_modes
from ..errors import ModelFileError, RigError
from ._rig import CounterUnwrapper, RigInfo, check_command

__all__ = ["SimRigConfig", "SimPlant", "SimRig", "load_simrig_config", "DEFAULT_SIMRIG_CONFIG"]

_LB = 0.45359237  # kg
_INCH = 0.0254  # m

#: The file with the paper's apparatus defaults.
DEFAULT_SIMRIG_CONFIG = "simrig.toml"

# (section, key) in the TOML file -> field of SimRigConfig, and whether it must be > 0.
_TOML_FIELDS: dict[tuple[str, str], tuple[str, type, bool]] = {
    ("rig", "name"): ("name", str, False),
    ("rig", "dt"): ("dt", float, True),
    ("rig", "dt_min"): ("dt_min", float, True),
    ("rig", "dt_max"): ("dt_max", float, True),
    ("rig", "counter_bits"): ("counter_bits", int, True),
    ("rig", "counts_per_rev"): ("counts_per_rev", int, True),
    ("rig", "dac_bits"): ("dac_bits", int, True),
    ("rig", "dac_volts"): ("dac_volts", float, True),
    ("rig", "encoder_sign"): ("encoder_sign", int, False),
    ("motor", "rotor_inertia"): ("rotor_inertia", float, True),
    ("motor", "gear_ratio"): ("gear_ratio", float, True),
    ("motor", "backlash_deg"): ("backlash_deg", float, False),
    ("motor", "torque_per_count"): ("torque_per_count", float, True),
    ("motor", "torque_limit_counts"): ("torque_limit_counts", float, True),
    ("motor", "saturation"): ("saturation", str, False),
    ("motor", "static_friction_counts"): ("static_friction_counts", float, False),
    ("motor", "kinetic_friction_counts"): ("kinetic_friction_counts", float, False),
    ("motor", "viscous"): ("motor_viscous", float, False),
    ("motor", "mesh_stiffness"): ("mesh_stiffness", float, True),
    ("motor", "mesh_damping"): ("mesh_damping", float, False),
    ("pulleys", "motor_radius"): ("motor_radius", float, True),
    ("pulleys", "load_radius"): ("load_radius", float, True),
    ("pulleys", "motor_pulley_inertia"): ("motor_pulley_inertia", float, True),
    ("belt", "strands"): ("belt_strands", int, True),
    ("belt", "stiffness"): ("belt_stiffness", float, True),
    ("belt", "damping"): ("belt_damping", float, False),
    ("load", "disk_mass_lb"): ("disk_mass_lb", float, False),
    ("load", "rod_length_in"): ("rod_length_in", float, False),
    ("load", "hub_inertia"): ("hub_inertia", float, True),
    ("load", "viscous"): ("load_viscous", float, False),
    ("simulation", "max_substep"): ("max_substep", float, True),
    ("noise", "seed"): ("seed", int, False),
    ("noise", "angle_counts"): ("angle_counts", float, False),
    ("noise", "spurious_rate"): ("spurious_rate", float, False),
}


@dataclass(frozen=True)
class SimRigConfig:
    """Every parameter of the simulated rig (defaults: ``simrig.toml``, the paper's apparatus).

    The TOML sections and keys are documented in the file; the fields here carry
    the same names (``motor.viscous`` is ``motor_viscous``, ``belt.stiffness`` is
    ``belt_stiffness``, and so on). Use :func:`load_simrig_config` to read one and
    :func:`dataclasses.replace` to change a field.
    """

    name: str
    dt: float
    dt_min: float
    dt_max: float
    counter_bits: int
    counts_per_rev: int
    dac_bits: int
    dac_volts: float
    encoder_sign: int
    rotor_inertia: float
    gear_ratio: float
    backlash_deg: float
    torque_per_count: float
    torque_limit_counts: float
    saturation: str
    static_friction_counts: float
    kinetic_friction_counts: float
    motor_viscous: float
    mesh_stiffness: float
    mesh_damping: float
    motor_radius: float
    load_radius: float
    motor_pulley_inertia: float
    belt_strands: int
    belt_stiffness: float
    belt_damping: float
    disk_mass_lb: float
    rod_length_in: float
    hub_inertia: float
    load_viscous: float
    max_substep: float
    seed: int
    angle_counts: float
    spurious_rate: float
    source: str | None = None

    def __post_init__(self) -> None:
        where = self.source or "simrig config"

        def bad(field: str, expected: str) -> ModelFileError:
            return ModelFileError(f"expected {expected}, got {getattr(self, field)!r}",
                                  path=where, field=field)

        if self.encoder_sign not in (-1, 1):
            raise bad("encoder_sign", "-1 or 1")
        if not 2 <= self.counter_bits <= 16:
            raise bad("counter_bits", "an integer in 2..16 (the wire protocol carries 16 bits)")
        if not 2 <= self.dac_bits <= 16:
            raise bad("dac_bits", "an integer in 2..16")
        if not self.dt_min <= self.dt <= self.dt_max:
            raise bad("dt", f"a sample time within dt_min..dt_max ({self.dt_min}..{self.dt_max} s)")
        if self.kinetic_friction_counts > self.static_friction_counts:
            raise bad("kinetic_friction_counts", "at most static_friction_counts")
        if not 0.0 <= self.spurious_rate <= 1.0:
            raise bad("spurious_rate", "a probability in 0..1")
        if self.saturation not in ("voltage", "torque"):
            raise bad("saturation", "'voltage' or 'torque'")
        if self.max_substep > self.dt_min:
            raise bad("max_substep", f"at most dt_min ({self.dt_min} s)")

    # Derived quantities -------------------------------------------------------------------

    @property
    def dac_min(self) -> int:
        return -(1 << (self.dac_bits - 1))

    @property
    def dac_max(self) -> int:
        return (1 << (self.dac_bits - 1)) - 1

    @property
    def motor_inertia(self) -> float:
        """Rotor inertia reflected to the gearhead output, kg m^2."""
        return self.rotor_inertia * self.gear_ratio**2

    @property
    def load_inertia(self) -> float:
        """Dumbbell (two point masses at half the rod length) plus hub, kg m^2."""
        m = self.disk_mass_lb * _LB
        r = 0.5 * self.rod_length_in * _INCH
        return 2.0 * m * r * r + self.hub_inertia

    @property
    def rigid_viscous(self) -> float:
        """Viscous friction of the rigid drive at the gearhead output, N m s/rad."""
        ratio = self.load_radius / self.motor_radius
        return self.motor_viscous + self.load_viscous / ratio**2

    @property
    def no_load_speed(self) -> float:
        """Voltage saturation: gearhead-output speed at which no motoring torque is left, rad/s.

        Chosen so that the steady speed stops rising at ``torque_limit_counts``: at the
        speed a command of that level sustains, the torque left is exactly that command's.
        """
        full = float(1 << (self.dac_bits - 1))
        w_star = self.torque_per_count * (self.torque_limit_counts - self.kinetic_friction_counts)
        w_star /= self.rigid_viscous
        return w_star / (1.0 - self.torque_limit_counts / full)

    @property
    def backlash_counts(self) -> float:
        """The backlash seen by the motor-pulley encoder, counts."""
        return self.backlash_deg / 360.0 * self.counts_per_rev

    def linear_model(self) -> tuple[np.ndarray, np.ndarray]:
        """The linear engaged model ``d/dt [th_p, w_p, th_l, w_l] = Ac x + Bc u`` (u in DAC counts).

        Gear mesh rigid and engaged, no Coulomb friction or saturation: the
        model an identification should find. Angles in rad at the two pulleys.
        """
        J1 = self.motor_inertia + self.motor_pulley_inertia
        J2 = self.load_inertia
        r3, r4 = self.motor_radius, self.load_radius
        k = self.belt_strands * self.belt_stiffness
        c = self.belt_damping
        b1, b2 = self.motor_viscous, self.load_viscous
        Ac = np.array([
            [0.0, 1.0, 0.0, 0.0],
            [-k * r3 * r3 / J1, -(c * r3 * r3 + b1) / J1, k * r3 * r4 / J1, c * r3 * r4 / J1],
            [0.0, 0.0, 0.0, 1.0],
            [k * r3 * r4 / J2, c * r3 * r4 / J2, -k * r4 * r4 / J2, -(c * r4 * r4 + b2) / J2],
        ])
        Bc = np.array([[0.0], [self.torque_per_count / J1], [0.0], [0.0]])
        return Ac, Bc

    def belt_mode(self) -> tuple[float, float]:
        """Period (s) and damping ratio of the belt mode of :meth:`linear_model` (none: inf, 1)."""
        # any oscillatory pair (damping ratio below 1), the highest-frequency one
        modes = lightly_damped_modes(self.linear_model()[0], discrete=False, max_damping=1.0)
        if not modes:
            return math.inf, 1.0
        belt = modes[-1]
        return belt.period, belt.damping


def _read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ModelFileError(f"not valid TOML: {exc}", path=str(path)) from None


def _flatten(doc: dict, source: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    sections = sorted({s for s, _ in _TOML_FIELDS})
    for section, table in doc.items():
        if not isinstance(table, dict) or section not in sections:
            raise ModelFileError(
                f"unknown section (expected one of {', '.join(sections)})",
                path=source, field=section,
            )
        for key, value in table.items():
            entry = _TOML_FIELDS.get((section, key))
            if entry is None:
                known = sorted(k for s, k in _TOML_FIELDS if s == section)
                raise ModelFileError(
                    f"unknown key (expected one of {', '.join(known)})",
                    path=source, field=f"{section}.{key}",
                )
            name, kind, positive = entry
            where = f"{section}.{key}"
            if kind is str:
                if not isinstance(value, str):
                    raise ModelFileError(f"expected a string, got {value!r}", path=source,
                                         field=where)
            elif kind is int:
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ModelFileError(f"expected an integer, got {value!r}", path=source,
                                         field=where)
            else:
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                    math.isfinite(value)
                ):
                    raise ModelFileError(f"expected a finite number, got {value!r}", path=source,
                                         field=where)
                value = float(value)
            if kind is not str and (value <= 0 if positive else value < 0) and name != (
                "encoder_sign"
            ):
                sign = "positive" if positive else "non-negative"
                raise ModelFileError(
                    f"expected a {sign} number, got {value!r}",
                    path=source, field=where,
                )
            out[name] = value
    return out


def load_simrig_config(path: str | os.PathLike | None = None, **overrides: Any) -> SimRigConfig:
    """The simulated rig's parameters: the defaults, a file's values over them, then overrides.

    Parameters
    ----------
    path : path-like, optional
        A TOML file with any of the sections and keys of the default
        ``simrig.toml``; keys it leaves out keep their defaults.
    **overrides
        Field values of :class:`SimRigConfig` (``dt=0.001``, ``spurious_rate=0.01``).

    Raises
    ------
    ModelFileError
        An unknown section or key, a value of the wrong type or sign, a file
        that is not TOML; the message names the file and the field.

    Examples
    --------
    >>> from deadbeat.hardware import load_simrig_config
    >>> cfg = load_simrig_config()
    >>> cfg.counts_per_rev, cfg.dt, round(cfg.belt_mode()[0], 3)
    (86400, 0.005, 0.11)
    """
    default = resources.files("deadbeat.hardware").joinpath(DEFAULT_SIMRIG_CONFIG)
    values = _flatten(tomllib.loads(default.read_text(encoding="utf-8")), DEFAULT_SIMRIG_CONFIG)
    source = None
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"{p}: no such rig configuration file")
        values.update(_flatten(_read_toml(p), str(p)))
        source = str(p)
    names = {f.name for f in fields(SimRigConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise TypeError(f"unknown SimRigConfig field(s): {', '.join(unknown)}")
    values.update(overrides)
    return SimRigConfig(**values, source=source)


class SimPlant:
    """The rig's physics: held command in, raw 12-bit counters out.

    The emulator drives this directly (it sends raw counters over the wire);
    :class:`SimRig` wraps it into a :class:`~deadbeat.hardware.Rig`.

    Parameters
    ----------
    config : SimRigConfig
    """

    def __init__(self, config: SimRigConfig):
        self.config = config
        c = config
        self._Jm = c.motor_inertia
        self._Jp = c.motor_pulley_inertia
        self._Jl = c.load_inertia
        self._half_gap = 0.5 * math.radians(c.backlash_deg)
        self._kt = c.torque_per_count
        self._tau_lim = c.torque_per_count * c.torque_limit_counts
        self._voltage = c.saturation == "voltage" and c.torque_limit_counts < (
            1 << (c.dac_bits - 1))
        if self._voltage:
            self._tau_lim = c.torque_per_count * float(1 << (c.dac_bits - 1))
            self._w0 = c.no_load_speed
        self._tau_s = c.torque_per_count * c.static_friction_counts
        self._tau_c = c.torque_per_count * c.kinetic_friction_counts
        self._kb = c.belt_strands * c.belt_stiffness
        self._count_scale = c.encoder_sign * c.counts_per_rev / (2.0 * math.pi)
        self._range = 1 << c.counter_bits
        self.rng = np.random.default_rng(c.seed)
        self.reset()

    def reset(self) -> None:
        """At rest, belt relaxed, gear mesh in the middle of its backlash, counters 0."""
        self.th_m = self.w_m = self.th_p = self.w_p = self.th_l = self.w_l = 0.0
        self.stuck = True
        self.time = 0.0
        self.command = np.zeros(1, dtype=np.int64)
        self._offset = np.zeros(2, dtype=np.int64)
        self.rng = np.random.default_rng(self.config.seed)

    def apply(self, dac) -> None:
        """Hold ``dac`` (already checked) from now on."""
        self.command = np.asarray(dac, dtype=np.int64).reshape(1).copy()

    def encoder_counts(self) -> np.ndarray:
        """The encoders' counts (motor pulley, load pulley) since power-up, exact."""
        s = self._count_scale
        return np.array([math.floor(s * self.th_p), math.floor(s * self.th_l)], dtype=np.int64)

    def zero(self) -> None:
        """Set both counters to 0 at the present position."""
        self._offset = self.encoder_counts()

    def raw(self) -> np.ndarray:
        """Latch the counters: the raw ``counter_bits``-wide values, with noise if configured."""
        c = self.config
        if c.angle_counts > 0:
            s = self._count_scale
            jitter = self.rng.normal(0.0, c.angle_counts, 2)
            counts = np.array([math.floor(s * self.th_p + jitter[0]),
                               math.floor(s * self.th_l + jitter[1])], dtype=np.int64)
        else:
            counts = self.encoder_counts()
        raw = (counts - self._offset) % self._range
        if c.spurious_rate > 0 and self.rng.random() < c.spurious_rate:
            # A read caught mid-carry on the 8-bit port: a bit of the upper byte comes out
            # wrong (bit 8 or 9 for 12-bit counters: 256 or 512 counts, a jump the
            # unwrapper accepts, so the glitch reaches the log as the paper's did).
            channel = int(self.rng.integers(0, 2))
            low = min(8, c.counter_bits - 3)
            bit = int(self.rng.integers(max(low, 0), max(c.counter_bits - 2, low + 1)))
            raw[channel] ^= 1 << bit
        return raw

    def state(self) -> dict[str, float]:
        """Physical state: angles (rad) and speeds (rad/s) of motor side, pulley and load."""
        return {"motor": self.th_m, "motor_speed": self.w_m, "pulley": self.th_p,
                "pulley_speed": self.w_p, "load": self.th_l, "load_speed": self.w_l,
                "stuck": self.stuck, "time": self.time}

    def advance(self, duration: float) -> None:
        """Integrate ``duration`` seconds under the held command."""
        if duration <= 0:
            return
        c = self.config
        n = max(1, math.ceil(duration / c.max_substep - 1e-9))
        h = duration / n
        u = float(self.command[0])
        tau = self._kt * u
        tau = min(max(tau, -self._tau_lim), self._tau_lim)
        Jm, Jp, Jl = self._Jm, self._Jp, self._Jl
        hg, kg, cg = self._half_gap, c.mesh_stiffness, c.mesh_damping
        r3, r4, kb, cb = c.motor_radius, c.load_radius, self._kb, c.belt_damping
        bm, bl = c.motor_viscous, c.load_viscous
        tau_s, tau_c = self._tau_s, self._tau_c
        thm, wm, thp, wp, thl, wl, stuck = (
            self.th_m, self.w_m, self.th_p, self.w_p, self.th_l, self.w_l, self.stuck
        )
        hJm, hJp, hJl = h / Jm, h / Jp, h / Jl
        voltage = self._voltage
        tau_cmd = tau
        if voltage:
            tau_full, inv_w0 = self._tau_lim, 1.0 / self._w0
        for _ in range(n):
            if voltage and tau_cmd * wm > 0.0:
                # Motoring: the back-EMF leaves only part of the supply voltage for current.
                avail = tau_full * (1.0 - abs(wm) * inv_w0)
                if avail < 0.0:
                    avail = 0.0
                tau = tau_cmd if abs(tau_cmd) <= avail else (avail if tau_cmd > 0 else -avail)
            else:
                tau = tau_cmd
            d = thm - thp
            if d > hg:
                tg = kg * (d - hg) + cg * (wm - wp)
                if tg < 0.0:
                    tg = 0.0
            elif d < -hg:
                tg = kg * (d + hg) + cg * (wm - wp)
                if tg > 0.0:
                    tg = 0.0
            else:
                tg = 0.0
            f = kb * (r3 * thp - r4 * thl) + cb * (r3 * wp - r4 * wl)
            drive = tau - tg
            if stuck:
                # Karnopp: stays stuck until the drive exceeds static friction.
                if drive > tau_s:
                    stuck = False
                    wm = hJm * (drive - tau_c)
                elif drive < -tau_s:
                    stuck = False
                    wm = hJm * (drive + tau_c)
            else:
                wn = wm + hJm * (drive - (tau_c if wm > 0.0 else -tau_c) - bm * wm)
                if wn * wm <= 0.0:
                    wm = 0.0
                    stuck = True
                else:
                    wm = wn
            wp += hJp * (tg - r3 * f)
            wl += hJl * (r4 * f - bl * wl)
            thm += h * wm
            thp += h * wp
            thl += h * wl
        self.th_m, self.w_m, self.th_p, self.w_p, self.th_l, self.w_l, self.stuck = (
            thm, wm, thp, wp, thl, wl, stuck
        )
        self.time += duration


class SimRig:
    """The simulated rig as a :class:`~deadbeat.hardware.Rig`, in-process, one sample per exchange.

    ``exchange(u)`` holds ``u`` for one sample period, integrates the plant and
    returns the counters latched at the end (unwrapped from the 12-bit values),
    so that row ``k`` of a log holds ``x(k)`` and ``u(k)`` and
    ``x(k+1) = f(x(k), u(k))`` exactly, as on the paper's interrupt-driven rig.

    Parameters
    ----------
    config : SimRigConfig or path-like, optional
        Parameters (default: the paper's apparatus, ``simrig.toml``).
    dt : float, optional
        Sample period in s (default: the configuration's).
    seed : int, optional
        Seed of the noise and spurious reads (default: the configuration's).

    Examples
    --------
    >>> from deadbeat.hardware import SimRig
    >>> with SimRig() as rig:
    ...     before = rig.read()
    ...     for _ in range(40):
    ...         after = rig.exchange(800)
    >>> bool(after[0] < before[0])   # a positive command turns the counters down
    True
    """

    def __init__(self, config: SimRigConfig | str | os.PathLike | None = None, *,
                 dt: float | None = None, seed: int | None = None):
        if config is None or isinstance(config, (str, os.PathLike)):
            config = load_simrig_config(config)
        overrides: dict[str, Any] = {}
        if dt is not None:
            overrides["dt"] = float(dt)
        if seed is not None:
            overrides["seed"] = int(seed)
        if overrides:
            config = replace(config, **overrides)
        self.config = config
        self.plant = SimPlant(config)
        self._info = RigInfo(
            name=config.name, dac_channels=("dac",), counter_channels=("motor", "load"),
            counter_bits=config.counter_bits, counts_per_rev=config.counts_per_rev,
            dac_min=config.dac_min, dac_max=config.dac_max,
            volts_per_count=2.0 * config.dac_volts / (1 << config.dac_bits),
            dt=config.dt, dt_min=config.dt_min, dt_max=config.dt_max, clocked=False,
        )
        self._unwrap = CounterUnwrapper(config.counter_bits, self._info.counter_channels)
        self._unwrap.update(self.plant.raw())
        self._closed = False

    def info(self) -> RigInfo:
        return self._info

    def _check_open(self) -> None:
        if self._closed:
            raise RigError("the simulated rig is closed")

    def read(self) -> np.ndarray:
        self._check_open()
        return self._unwrap.update(self.plant.raw())

    def exchange(self, dac) -> np.ndarray:
        self._check_open()
        self.plant.apply(check_command(dac, self._info))
        self.plant.advance(self._info.dt)
        return self._unwrap.update(self.plant.raw())

    def advance(self, seconds: float) -> None:
        """Let ``seconds`` pass under the held command without reading the counters."""
        self._check_open()
        self.plant.advance(float(seconds))

    def zero(self) -> None:
        self._check_open()
        self.plant.zero()
        self._unwrap.reset(self.plant.raw())

    def safe(self) -> None:
        if not self._closed:
            self.plant.apply([0])

    @property
    def command(self) -> np.ndarray:
        """The command now held."""
        return self.plant.command.copy()

    def close(self) -> None:
        self.safe()
        self._closed = True

    def __enter__(self) -> SimRig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"SimRig(dt={self._info.dt}, t={self.plant.time:.3f} s)"


def config_dict(config: SimRigConfig) -> dict[str, Any]:
    """A configuration as a plain dict (for log headers)."""
    d = asdict(config)
    d.pop("source", None)
    return d
