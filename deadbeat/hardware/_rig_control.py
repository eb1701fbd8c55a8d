"""The rig's nonlinearities, identified: a short dedicated test run and what it measures.

The linear model of the paper's identification cannot see what makes the rig
hard to stop: Coulomb friction (a quarter of the torque limit on the paper's
rig), the breakaway level, the gearhead's backlash. :func:`nonlinearity_test_run`
runs a short test (about 4 s at 5 ms) built so that each is measured directly:

1. **linear model** (``"sine"`` segment): a slow sine command (period
   :data:`SINE_PERIOD`, amplitude :data:`SINE_AMPLITUDE`) with a PRBS dither
   (:data:`SINE_DITHER`), after a breakaway ramp. Fitted by
   :func:`deadbeat.models.identify` on the samples where the motor moves in one
   direction with the gear mesh loaded (away from the command's zero crossings,
   where the mesh changes flank), with the previous sample's command and the
   direction of motion as extra regressor columns: the first because a
   zero-order hold of a fourth-order drive in differenced positions needs it
   (without it the fit's gain is off by a factor of two on the paper's rig), the
   second to take the Coulomb friction out of ``A`` and ``B``;
   The direction column's gain is the Coulomb level (the mean one-step residual
   of each direction's samples splits it per direction; standard errors by the
   jackknife over the runs of samples);
2. **holds** (``"hold"`` segments): the motor held at :data:`HOLD_SPEED` by a
   velocity loop, so that the mesh is loaded and the belt quiet before a coast;
3. **breakaway** (``"ramp"`` segments started with the mesh loaded in the
   ramp's direction): the command at which the motor first moves;
4. **backlash** (``"coast"`` segments): at a steady speed the command is cut;
   the motor side stops at once (it is light and its friction is high) and the
   pulley and the load coast on until the pulley meets the motor side's other
   flank: the pulley's travel up to that impact is the gap.

:func:`identify_rig_nonlinearities` does the fitting and writes everything into
the model's ``meta['rig_nonlinearities']``
(:class:`~deadbeat.synthesis.RigNonlinearities`), with standard errors, for the
rig's controller (:class:`~deadbeat.synthesis.FrictionBacklashController`).

The controller also needs the drive's physical parameters (the motor side's and
the pulley's inertias, the belt, the viscous friction), which the pieces of the
sine segment (each shorter than a belt period) fit poorly. They come from a
designed one-directional test run (:func:`~deadbeat.hardware.test_run`,
``excitation="prbs"``: the mesh stays loaded on one flank and the Coulomb
friction is a constant input offset) and a grey-box fit of the library energy
model ``rig-joint`` to it (:func:`identify_rig_drive`, the free parameters
:data:`DRIVE_FREE`), written as ``meta[RIG_DRIVE_KEY]``. With the belt and the
load known, the coasts' flights (pulley and load a free two-mass system while the
motor side is stuck) give the pulley's own inertia, which the drive's run cannot
separate from the motor side's (``meta['rig_nonlinearities']['pulley_inertia']``).
:func:`identify_rig` does all of it on a rig and saves the model.
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._checks import as_positive
from ..errors import IdentificationError, RigError
from ._loop import LOG_COLUMNS, SampleLoop
from ._rig import Rig
from ._run import RIG_UMAX

__all__ = [
    "NonlinearityTestRun",
    "RigIdentification",
    "nonlinearity_test_run",
    "identify_rig_nonlinearities",
    "identify_rig",
    "identify_rig_drive",
    "linear_bound_steps",
    "RIG_DRIVE_KEY",
    "DRIVE_FREE",
    "DRIVE_MODEL",
    "HOLD_SPEED",
    "MAX_BOUND_STEPS",
    "PULLEY_MAX_RSE",
]

#: Breakaway ramps rise by this many DAC counts per sample: the breakaway level is known to
#: a few steps (the paper's rig breaks away between 340 and 360 counts, Fig. 10).
RAMP_RATE = 5
#: The motor moved: the count changed in the commanded direction on this many samples in a
#: row (one count alone can be the pulley settling in the gap after a coast).
MOTION_SAMPLES = 2
#: A ramp gives up (the rig does not move) at this command, DAC counts.
RAMP_LIMIT = 1000
#: The sine segment: period (samples), amplitude and dither (DAC counts), cycles. A period of
#: 80 samples (0.4 s) is four belt periods: slow enough that the mesh changes flank only near
#: the command's zero crossings, fast enough to stay within a few thousand counts; the dither
#: excites the belt mode and keeps the command apart from the state (``identify``'s
#: excitation test).
SINE_PERIOD = 80
SINE_AMPLITUDE = 700.0
SINE_DITHER = 100.0
SINE_CYCLES = 4.5
#: Samples at command 0 between segments (the rig comes to rest) at least ...
REST_STEPS = 20
#: ... and until the motor count has not changed for this many samples.
REST_STILL = 10
#: Before a coast the motor count's speed is held at this, counts per sample: fast enough
#: that the pulley and load coast across a gap of up to ~300 counts before the load's own
#: drag stops them (their time constant is about 40 samples on the paper's rig) ...
HOLD_SPEED = 12.0
#: ... for this many samples (the mesh is loaded and the belt quiet at the cut).
HOLD_STEPS = 70
#: The velocity loop of the holds: proportional and integral gains (DAC counts per count
#: per sample): the integral finds the friction within ~10 samples.
HOLD_KP = 3.0
HOLD_KI = 1.0
#: After a hold the command is cut for this many samples (the coast and the flight).
COAST_STEPS = 60
#: The flight ends at the impact: after the flight's fastest sample, the first sample that
#: moves at most STOPPED_SPEED counts after one that moved more than IMPACT_SPEED (the pulley
#: stops dead against the motor side's other flank; the belt's swing only slows it).
IMPACT_SPEED = 2.0
STOPPED_SPEED = 1.0
#: A coast counts only when the motor was moving at the cut (so that the velocity loop was
#: pushing: the mesh loaded on the driving flank), at least this many counts per sample.
MIN_CUT_SPEED = 2.0
#: Samples fitted by ``identify``: the motor moved at least this many counts per sample ...
FIT_MIN_SPEED = 3.0
#: ... and the command was at least this far from zero, DAC counts, for this many samples
#: either side (the mesh changes flank at the sine's zero crossings).
FIT_MIN_COMMAND = 250.0
FIT_GUARD = 3
#: A run of fitted samples shorter than this is dropped (one equation needs three samples).
FIT_MIN_RUN = 4

#: The model file's ``meta`` key of the drive's physical parameters (:func:`identify_rig`).
RIG_DRIVE_KEY = "rig_drive"
#: The energy model of the drive (library ``rig_joint.toml``) ...
DRIVE_MODEL = "rig-joint"
#: ... and the parameters fitted to the designed run. The torque constant stays the data
#: sheet's: with it free, one common scale of it, the inertias, the belt and the viscous
#: friction leaves the motion unchanged (only ``kt / J1`` is identifiable). The pulley's
#: share ``Jp`` of ``J1 = Jm + Jp`` stays the drawing's: with the mesh loaded the two move
#: as one, so the run holds only their sum.
DRIVE_FREE = ("Jm", "J2", "k", "c", "b1", "b2")
#: The drive's designed test run: logged seconds (the default of the designed runs, whose
#: belt period issue 18 measured within 0.5% on several rig configurations).
DRIVE_DURATION = 2.0
#: What the parameters of ``meta[RIG_DRIVE_KEY]`` are in.
DRIVE_UNITS = ("SI: Jm, Jp, J1, J2 kg m^2; k N/m; c N s/m; b1, b2 N m s/rad; kt N m per DAC "
               "count (at the gearhead output); r3, r4 m; counts_per_rev counts per "
               "revolution; encoder_sign +-1 (the way a positive command turns the counters)")


@dataclass(frozen=True)
class NonlinearityTestRun:
    """The dedicated test run: its log and the segments it ran.

    Attributes
    ----------
    path : Path
    rows : int
    segments : tuple of dict
        ``{"kind", "start", "end", "direction", ...}`` in sample numbers of the log.
    meta : dict
    """

    path: Path
    rows: int
    segments: tuple[dict, ...]
    meta: dict


class _TestPolicy:
    """The test run as a sample-loop policy: segments one after the other."""

    def __init__(self, dac_range: tuple[int, int], umax: float, seed: int):
        from ..models import prbs

        self.lo, self.hi = dac_range
        self.umax = float(umax)
        n_sine = int(round(SINE_CYCLES * SINE_PERIOD))
        self.dither = prbs(n_sine, amplitude=SINE_DITHER, seed=seed).values.ravel()
        self.plan: list[tuple[str, int]] = [("ramp", +1), ("sine", +1), ("rest", 0)]
        # a ramp right after a coast the other way starts with the mesh loaded (a clean
        # breakaway); a step right after a coast the same way starts with the motor side on the
        # far flank (it crosses the gap alone first)
        for direction in (+1, -1, +1, -1, +1):
            self.plan += [("ramp", direction), ("hold", direction), ("coast", direction),
                          ("rest", 0)]
        self.clean: dict[int, float] = {}
        self.last_coast = None
        self.segments: list[dict] = []
        self.index = -1
        self.prev = None
        self.breakaway: dict[int, float] = {}
        self._next()

    def _next(self) -> None:
        self.index += 1
        if self.index < len(self.plan):
            kind, direction = self.plan[self.index]
            self.kind, self.direction = kind, direction
            self.segments.append({"kind": kind, "direction": direction, "start": None,
                                  "end": None})
            self.j = 0
            self.integral = 0.0
            self.still = 0
            self.run_of_motion = 0

    def _moving(self, d: int, v: float) -> bool:
        """The count moved in direction ``d`` on MOTION_SAMPLES samples in a row (now)."""
        self.run_of_motion = self.run_of_motion + 1 if d * v >= 1.0 else 0
        return self.run_of_motion >= MOTION_SAMPLES

    def _clip(self, u: float) -> int:
        u = max(-self.umax, min(self.umax, u))
        return int(max(self.lo, min(self.hi, round(u))))

    def __call__(self, k: int, x: np.ndarray):
        v = 0.0 if self.prev is None else float(x[0] - self.prev[0])
        self.prev = x.copy()
        while self.index < len(self.plan):
            seg = self.segments[-1]
            if seg["start"] is None:
                seg["start"] = k
            u = self._command(k, v)
            if u is not None:
                self.j += 1
                return self._clip(u)
            seg["end"] = k
            self._next()
        return None

    def _command(self, k: int, v: float):
        """This segment's command, or None when it is over."""
        kind, d, j = self.kind, self.direction, self.j
        seg = self.segments[-1]
        # the encoders count down for a positive command on the paper's rig; the loop does not
        # assume it: the direction of motion is that of the count, and the command's sign is
        # learned from the first ramp
        sign = getattr(self, "command_sign", None)
        if kind == "ramp":
            if sign is not None and j > 0 and d * v >= 1.0 and "first_motion" not in seg:
                seg["first_motion"] = k
                seg["first_motion_command"] = abs(self.last_u)
            if sign is None and j > 0 and abs(v) >= 1.0 and self.run_of_motion == 0:
                self.first_sign = float(np.sign(v))
            moved = (sign is None and j > 0 and self._moving(getattr(self, "first_sign", 0.0), v)
                     ) or (sign is not None and self._moving(d, v))
            if moved:
                if sign is None:  # the first ramp: which way a positive command turns the count
                    self.command_sign = float(np.sign(v) * np.sign(self.last_u))
                    seg["direction"] = int(np.sign(v))
                seg["breakaway"] = abs(self.last_u)
                seg["after_coast"] = self.last_coast
                if self.last_coast == -d and "first_motion_command" in seg:
                    self.clean[d] = seg["first_motion_command"]
                seg["moved_at"] = k
                return None
            if RAMP_RATE * (j + 1) > RAMP_LIMIT:
                raise RigError(f"the rig did not move with a command of {RAMP_LIMIT} DAC counts")
            s = 1.0 if sign is None else sign * d
            self.last_u = s * RAMP_RATE * (j + 1)
            return self.last_u
        s = self.command_sign * d
        if kind == "sine":
            n = self.dither.size
            if j >= n:
                return None
            # the last half cycle fades out, so that the rig comes to rest at the end
            fade = min(1.0, (n - j) / (0.5 * SINE_PERIOD))
            return fade * (s * SINE_AMPLITUDE * math.sin(2.0 * math.pi * j / SINE_PERIOD)
                           + float(self.dither[j]))
        if kind == "rest":
            self.still = self.still + 1 if v == 0 else 0
            return None if (self.still >= REST_STILL and j >= REST_STEPS) or j > 400 else 0.0
        if kind == "hold":
            if j >= HOLD_STEPS:
                return None
            err = HOLD_SPEED - d * v
            if j == 0:
                self.integral = self.clean.get(d, self.base)
            self.integral += HOLD_KI * err
            seg["target_speed"] = HOLD_SPEED
            return s * (self.integral + HOLD_KP * err)
        if kind == "coast":
            if j == 0:
                self.last_coast = d
            return None if j >= COAST_STEPS else 0.0
        raise AssertionError(kind)

    # levels used by later segments
    @property
    def base(self) -> float:
        """The highest breakaway level seen so far (a ramp that started with the pulley off
        the motor side's flank reads high: a step above it surely breaks away)."""
        levels = [s["breakaway"] for s in self.segments if "breakaway" in s]
        return float(max(levels)) if levels else 0.0



def nonlinearity_test_run(rig: Rig, path: str | os.PathLike, *, umax: float = 1300.0,
                          force: bool = False, realtime: bool | None = None,
                          max_overruns: int = 5, seed: int = 0,
                          progress=None) -> NonlinearityTestRun:
    """Run the dedicated test for friction, breakaway, backlash (and the linear model); log it.

    Parameters
    ----------
    rig : Rig
    path : path-like
        The log (not overwritten unless ``force``).
    umax : float, optional
        The rig's command limit (torque saturation); no command exceeds it, so that
        the logged command is the one the drive received.
    force, realtime, max_overruns : optional
        As in :func:`~deadbeat.hardware.test_run`.
    seed : int, optional
        Seed of the sine segment's dither.
    progress : callable, optional
        ``progress(done, total, what)``: samples done of at most ``total`` in the
        stage ``what``, as in :func:`~deadbeat.hardware.move` (None: no calls).

    Returns
    -------
    NonlinearityTestRun

    Raises
    ------
    ArgumentError
        ``umax`` is not positive (before the rig moves).
    RigError
        The rig did not move at :data:`RAMP_LIMIT`, or the run aborted ("the
        nonlinearity test run aborted at sample K: " the cause, DAC at 0, the log kept).
    MoveInterrupted
        Ctrl-C (DAC at 0, the log intact).
    FileExistsError
        ``path`` exists and ``force`` is false (checked before the rig moves).

    Examples
    --------
    >>> import tempfile, os
    >>> from deadbeat.hardware import SimRig, nonlinearity_test_run
    >>> path = os.path.join(tempfile.mkdtemp(), "nl.csv")
    >>> with SimRig() as rig:
    ...     run = nonlinearity_test_run(rig, path)
    >>> sorted({s["kind"] for s in run.segments})[:3]
    ['coast', 'hold', 'ramp']
    """
    from ..models import LogWriter
    from ._run import MoveInterrupted, _close_out, _failed, _rig_meta, _stage, wait_for_rest

    info = rig.info()
    umax = as_positive(umax, "umax")
    policy = _TestPolicy((info.dac_min, info.dac_max), umax, seed)
    meta = {
        "dt": info.dt,
        "inputs": ["dac"],
        "positions": ["motor", "load"],
        "procedure": "nonlinearity-test-run",
        "umax": float(umax),
        "units": {"positions": "encoder counts", "inputs": "DAC counts", "time": "s"},
        **_rig_meta(rig),
    }
    log = LogWriter(path, LOG_COLUMNS, meta, force=force)
    log.open()
    what = "the nonlinearity test run"
    try:
        # the first ramp learns the command's sign
        wait_for_rest(rig, realtime=realtime,
                      progress=_stage(progress, "nonlinearity test run: waiting for rest"))
        rig.zero()
        loop = SampleLoop(rig, log=log, realtime=realtime, max_overruns=max_overruns).run(
            policy, steps=20_000, progress=_stage(progress, "nonlinearity test run"))
    except BaseException as exc:
        fault = _failed(exc, rig, log, what, path)
        if fault is exc:
            raise
        raise fault from exc
    if _close_out(rig, log, what, path) or loop.reason == "interrupted":
        raise MoveInterrupted(f"{what} was interrupted by Ctrl-C after {loop.samples} samples "
                              f"(DAC at 0; log: {path})")
    if loop.reason != "stopped":
        raise RigError(f"{what} aborted at sample {loop.samples}: {loop.message}; DAC at 0; "
                       f"log: {path}")
    segments = tuple(s for s in policy.segments if s["start"] is not None)
    # the segments go into a sidecar so that the log stays what identify reads
    _write_segments(Path(path), segments, force=True)
    return NonlinearityTestRun(Path(path), log.rows, segments, meta)


def _segments_path(path: Path) -> Path:
    return path.with_name(path.name + ".segments.json")


def _write_segments(path: Path, segments, *, force: bool) -> None:
    import json

    from .._files import write_atomic

    write_atomic(_segments_path(path), json.dumps([dict(s) for s in segments], indent=1) + "\n",
                 force=force)


def _read_segments(path: Path) -> list[dict]:
    import json

    p = _segments_path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise IdentificationError(f"{path}: no segment list beside it ({p.name}): identify a "
                                  "log of deadbeat.hardware.nonlinearity_test_run") from None
    except (OSError, ValueError) as exc:
        raise IdentificationError(f"{p}: not a segment list: {exc}") from None
    if not isinstance(data, list) or not all(isinstance(s, dict) and "kind" in s for s in data):
        raise IdentificationError(f"{p}: expected a list of segments with 'kind'")
    return data


@dataclass(frozen=True)
class RigIdentification:
    """What the dedicated test run found.

    Attributes
    ----------
    model : DiscreteModel
        The linear model with ``meta['rig_nonlinearities']``.
    nonlinearities : RigNonlinearities
    linear : IdentificationResult
        The linear fit (``identify`` on the sine segment, with the extra columns).
    regression_coulomb : float
        The linear fit's own (symmetric) Coulomb estimate, for comparison.
    flights : tuple of float
        Each coast's pulley travel to the impact (the backlash estimates), counts.
    drive : GreyBoxResult or None
        The grey-box fit of the drive (:func:`identify_rig_drive`; its entry
        ``model.meta[RIG_DRIVE_KEY]``), None when only the nonlinearities were fitted
        (:func:`identify_rig_nonlinearities`).
    pulley_inertia : (float, float, int) or None
        The pulley's inertia from its flights across the gap (kg m^2), its standard
        error and the number of flights (:func:`identify_rig`, with the drive), also
        when it was not written (a relative standard error above
        :data:`PULLEY_MAX_RSE`); None when it could not be fitted.
    drive_error : str or None
        Why the drive's fit was refused (:func:`identify_rig`), if it was: the model
        file then has the nonlinearities but no ``meta[RIG_DRIVE_KEY]``.
    """

    model: Any
    nonlinearities: Any
    linear: Any
    regression_coulomb: float
    flights: tuple[float, ...]
    drive: Any = None
    pulley_inertia: tuple[float, float, int] | None = None
    drive_error: str | None = None

    def summary(self) -> dict[str, Any]:
        nl = self.nonlinearities
        return {
            "coulomb": {"increasing": nl.coulomb[0], "decreasing": nl.coulomb[1]},
            "static": {"increasing": nl.static[0], "decreasing": nl.static[1]},
            "backlash": nl.backlash,
            "uncertainty": dict(nl.uncertainty),
            "regression_coulomb": self.regression_coulomb,
            "flights": list(self.flights),
            "eigenvalues": [[float(z.real), float(z.imag)] for z in self.linear.eigenvalues],
            "residual_rms": np.asarray(self.linear.residual_rms).tolist(),
            **({} if self.drive is None
               else {"drive": self.model.meta.get(RIG_DRIVE_KEY)}),
            **({} if self.drive_error is None else {"drive_error": self.drive_error}),
            **({} if self.pulley_inertia is None else {"pulley_inertia": {
                "value": self.pulley_inertia[0], "se": self.pulley_inertia[1],
                "flights": self.pulley_inertia[2],
                "written": "pulley_inertia" in self.model.meta.get(
                    "rig_nonlinearities", {})}}),
        }


def _mean_se(values: Sequence[float]) -> tuple[float, float]:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return math.nan, math.nan
    se = float(a.std(ddof=1) / math.sqrt(a.size)) if a.size > 1 else math.nan
    return float(a.mean()), se


def identify_rig_nonlinearities(path: str | os.PathLike, *, name: str = "rig-identified"
                                ) -> RigIdentification:
    """Fit the linear model and the nonlinearities from a :func:`nonlinearity_test_run` log.

    Parameters
    ----------
    path : path-like
        The log (its segment list ``PATH.segments.json`` beside it).
    name : str, optional
        The model's name.

    Returns
    -------
    RigIdentification

    Raises
    ------
    IdentificationError
        A log without its segment list or a segment missing (named), a sine segment
        with late samples (a host that missed the board's tick), or a fit that failed
        (``identify``'s error).

    Examples
    --------
    >>> import tempfile, os
    >>> from deadbeat.hardware import SimRig, nonlinearity_test_run, identify_rig_nonlinearities
    >>> path = os.path.join(tempfile.mkdtemp(), "nl.csv")
    >>> with SimRig() as rig:
    ...     _ = nonlinearity_test_run(rig, path)
    >>> res = identify_rig_nonlinearities(path)
    >>> 250 < res.nonlinearities.coulomb[0] < 400, 90 < res.nonlinearities.backlash < 150
    (True, True)
    """
    from ..models import IdentificationWarning, TestLog, identify, read_log
    from ..synthesis import RigNonlinearities

    path = Path(path)
    log = read_log(path)
    segments = _read_segments(path)
    p = log.select(["motor", "load"]).astype(float)
    u = log.column("dac").astype(float)
    N = p.shape[0]
    v = np.zeros(N)
    v[1:] = np.diff(p[:, 0])  # v[k] = p(k) - p(k-1)

    def seg_of(kind, direction=None):
        return [s for s in segments if s["kind"] == kind and s.get("end") is not None
                and (direction is None or s["direction"] == direction)]

    first_ramp = next((s for s in segments if s["kind"] == "ramp" and "moved_at" in s), None)
    if first_ramp is None:
        raise IdentificationError(f"{path}: no ramp that moved the rig")
    k = first_ramp["moved_at"]
    command_sign = float(np.sign(v[k]) * np.sign(u[k - 1])) if k > 0 else 1.0

    # 1. the linear model and the Coulomb friction: the sine segment, mesh loaded, one
    #    direction of motion per run, the direction as a regressor column
    sine = seg_of("sine")
    if not sine:
        raise IdentificationError(f"{path}: no sine segment")
    a, b = sine[0]["start"], sine[0]["end"]
    ok = np.zeros(N, dtype=bool)
    ok[a + 1: b] = True
    if "late" in log.columns:
        # A late sample (taken after the board's tick: the host was busy) held the previous
        # command for more than one period. Leaving its equations out is not enough: measured
        # on the simulated rig, one late sample in 25 of the sine segment moves the Coulomb
        # estimate from ~310 to 9-170 counts (or below zero), so the fit refuses such a run.
        late = np.flatnonzero(log.column("late").astype(bool)[a: b + 1]) + a
        if late.size:
            raise IdentificationError(
                f"{path}: {late.size} sample(s) of the sine segment (rows {a}-{b}) were late "
                f"(the first at row {late[0]}): the host missed the board's tick, the command "
                "was held longer than one period and the friction fit would be biased; run "
                "the test again on a host that keeps the period")
    vn = np.zeros(N)
    vn[:-1] = np.diff(p[:, 0])  # motion over the sample ahead
    ok &= (np.abs(vn) >= FIT_MIN_SPEED) & (np.abs(v) >= FIT_MIN_SPEED)
    ok[1:] &= np.sign(vn[1:]) == np.sign(vn[:-1])
    for k in np.flatnonzero(np.abs(u) < FIT_MIN_COMMAND):
        ok[max(0, k - FIT_GUARD): k + FIT_GUARD + 1] = False
    run = np.zeros(N, dtype=int)
    r = 0
    for k in range(1, N):
        if ok[k] and not ok[k - 1]:
            r += 1
        run[k] = r if ok[k] else 0
    counts = np.bincount(run)
    keep = [k for k in range(1, N - 1) if run[k] and counts[run[k]] >= FIT_MIN_RUN]
    if len(keep) < 20:
        raise IdentificationError(f"{path}: too few samples with the mesh loaded in the sine "
                                  f"segment ({len(keep)})")
    rows = np.array([[run[k], k, p[k, 0], p[k, 1], u[k], u[k - 1], np.sign(vn[k])]
                     for k in keep])

    def fit(rows):
        fit_log = TestLog(["run", "sample", "motor", "load", "dac", "dac_prev", "direction"], rows,
                          {"dt": log.meta.get("dt"), "positions": ["motor", "load"],
                           "inputs": ["dac", "dac_prev", "direction"], "run_column": "run"},
                          source=f"{path} (sine segment)")
        # the drive is a rigid body on a belt: a unit eigenvalue (A v = v, positions held)
        # exactly; a fit left free puts it a few 1e-3 off, which a plan of a few hundred
        # samples turns into tens of counts of drift
        # its warnings stay in res.warnings (RigIdentification.linear): the runs are pieces
        # of one segment by design, each shorter than the belt period, and the jackknife
        # refits them once per run, so emitted they would repeat the same words dozens of times
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", IdentificationWarning)
            res = identify(fit_log, name=name, unit_eigenvalue=True)
        B = res.model.B
        g = B[:2, 0] + B[:2, 1]  # the positions' response to a held command
        # friction opposes the count's motion: the effective command is u - level * d * s,
        # s the command sign that turns the count up; the direction column's gain is thus
        # -level s g. Per direction, the mean one-step residual of the positions adds to it.
        level = float(-(B[:2, 2] @ g) / (g @ g)) * command_sign
        A = res.model.A
        ks = rows[:, 1].astype(int)
        X = np.column_stack([p[ks], p[ks] - p[ks - 1]])
        pred = X @ A[:2].T + rows[:, 4:7] @ B[:2].T
        nxt = p[ks + 1]
        levels = {}
        for d in (+1, -1):
            sel = rows[:, 6] == d
            if not np.any(sel):
                raise IdentificationError(f"{path}: the sine segment never moved in direction {d}")
            resid = (nxt[sel] - pred[sel]).mean(axis=0)
            levels[d] = level - float(resid @ g / (g @ g)) * command_sign * d
        return res, levels, level

    linear, coulomb, regression = fit(rows)
    # standard errors by the jackknife over the runs (leave one run out)
    ids = np.unique(rows[:, 0])
    jack = []
    for i in ids:
        sel = rows[:, 0] != i
        if np.count_nonzero(sel) >= 20:
            try:
                jack.append(fit(rows[sel])[1])
            except IdentificationError:
                continue
    coulomb_se = {}
    for d in (+1, -1):
        vals = np.array([j[d] for j in jack])
        nj = vals.size
        coulomb_se[d] = float(math.sqrt((nj - 1) / nj * np.sum((vals - vals.mean()) ** 2))) \
            if nj > 1 else math.nan
    B = linear.model.B

    # 2. breakaway: ramps started with the mesh loaded in their direction (after a coast the
    #    other way), at the first count of motion
    static, static_se = {}, {}
    for d in (+1, -1):
        levels = [float(s["breakaway"]) for s in seg_of("ramp", d)
                  if s.get("after_coast") == -d and "breakaway" in s]
        if not levels:
            raise IdentificationError(f"{path}: no breakaway ramp in direction {d} that started "
                                      "with the mesh loaded")
        static[d], se = _mean_se(levels)
        # the level at which the motion persisted (MOTION_SAMPLES): an upper bound of the
        # breakaway by the ramp's rise over those samples
        static_se[d] = max(se if math.isfinite(se) else 0.0, RAMP_RATE * MOTION_SAMPLES)
        static[d] = max(static[d], coulomb[d])  # breakaway is never below the kinetic level

    # 3. backlash: the coasts after steady holds
    flights = []
    for s in seg_of("coast"):
        d, a, b = s["direction"], s["start"], s["end"]
        before = d * v[a - 1: a + 1]
        if before.size < 2 or np.min(before) < MIN_CUT_SPEED:
            continue  # not moving at the cut: the mesh may not have been loaded
        post = d * np.diff(p[a: b + 1, 0])  # speed over each sample after the cut
        if post.size < 3:
            continue
        # the belt first swings the light pulley back and forth; the impact is the first
        # sharp drop after the flight's fastest sample
        top = int(np.argmax(post))
        hit = next((i for i in range(max(top, 1) + 1, post.size)
                    if post[i - 1] > IMPACT_SPEED and post[i] <= STOPPED_SPEED), None)
        if hit is not None:
            flights.append(float(post[:hit].sum()))
    if not flights:
        raise IdentificationError(f"{path}: no coast reached the motor side's other flank "
                                  "(the backlash); hold the speed steady before the cut")
    backlash, backlash_se = _mean_se(flights)
    if not math.isfinite(backlash_se):
        backlash_se = HOLD_SPEED / 2.0

    def pair(dct):
        return (dct[+1], dct[-1])

    if not all(0 <= level < math.inf for level in pair(coulomb)):
        raise IdentificationError(
            f"{path}: the sine segment's fit gives Coulomb levels of "
            f"{coulomb[+1]:.4g} / {coulomb[-1]:.4g} DAC counts (increasing / decreasing), not "
            "a friction (non-negative): the run does not hold what the fit assumes (one "
            "direction of motion per run, the mesh loaded); run the test again")
    nl = RigNonlinearities(
        pair(coulomb), pair(static), backlash, B[:, 1],
        uncertainty={"coulomb": list(pair(coulomb_se)), "static": list(pair(static_se)),
                     "backlash": backlash_se},
        source=path.name)
    m = linear.model
    meta = dict(m.meta)
    meta["rig_nonlinearities"] = nl.to_meta()
    meta["dac_limit"] = float(log.meta.get("umax", 1300.0))
    model = m.replace(B=B[:, :1], inputs=("dac",), meta=meta)
    return RigIdentification(model, nl, linear, abs(regression), tuple(flights))


def _drive_log(path: Path):
    """The drive's log, read and checked before the fit: a designed one-directional run
    (its metadata's ``offset``), motor and dac columns, no late sample."""
    from ..models import read_log

    log = read_log(path)
    missing = [c for c in ("motor", "dac") if c not in log.columns]
    if missing:
        raise IdentificationError(f"{path}: no column(s) {', '.join(missing)}: not a test-run "
                                  "log of the rig")
    if log.meta.get("offset") is not True:
        excitation = log.meta.get("excitation")
        kind = excitation.get("kind") if isinstance(excitation, dict) else None
        what = f"excitation {kind!r}" if kind else f"procedure {log.meta.get('procedure')!r}"
        raise IdentificationError(
            f"{path}: not a designed one-directional test run ({what}; its metadata has no "
            "'offset: true'): the drive's fit needs the gear mesh loaded on one flank and "
            "the Coulomb friction one constant; record it with deadbeat rig test-run "
            "--excitation prbs")
    if "late" in log.columns:
        # measured on the simulated rig: one late sample (the previous command held one
        # period longer) in a 2 s designed run moves the fitted inertias and belt by ~8%
        # and the viscous friction by 25-55%; one in 100 stops the fit converging
        late = np.flatnonzero(log.column("late").astype(bool))
        if late.size:
            raise IdentificationError(
                f"{path}: {late.size} sample(s) were late (the first at row {late[0]}): the "
                "host missed the board's tick and held a command longer than one period, "
                "which an output-error fit carries into every later sample; run the test "
                "again on a host that keeps the period")
    return log


def _check_one_way(path: Path, log, spurious) -> None:
    """What the drive's model assumes, on the samples the fit kept: the motor count moves
    the same way on every sample and every used command has one sign (the mesh stays
    loaded on one flank, the Coulomb friction is one constant). The robust fit's spurious
    reads (``(row, column)``) are left out: a garbled motor read, and the commands of
    its row and the next (a loop's speed is the difference of the last two reads)."""
    motor = log.column("motor").astype(float)
    dac = log.column("dac").astype(float)
    rows = np.arange(motor.size)
    bad_motor = {r for r, col in spurious if col == "motor"}
    kept = np.array([r for r in rows if r not in bad_motor], dtype=int)
    steps = np.diff(motor[kept])
    way = float(np.sign(np.sum(steps)))
    wrong = np.flatnonzero(np.sign(steps) != way) if way else np.arange(steps.size)
    if wrong.size:
        raise IdentificationError(
            f"{path}: the motor count stops or reverses at row {kept[wrong[0] + 1]} "
            f"({wrong.size} sample(s)): the drive's fit needs a one-directional run (the "
            "gear mesh loaded on one flank, the Coulomb friction one constant): record it "
            "with deadbeat rig test-run --excitation prbs")
    garbled = {q for r, _ in spurious for q in (r, r + 1)}
    used = np.array([r for r in rows[:-1] if r not in garbled], dtype=int)  # the last
    side = float(np.sign(np.sum(dac[used])))                                # row's is unused
    wrong = np.flatnonzero(np.sign(dac[used]) != side) if side else np.arange(used.size)
    if wrong.size:
        raise IdentificationError(
            f"{path}: the command is zero or changes sign at row {used[wrong[0]]} "
            f"({wrong.size} sample(s)): the gear mesh may leave its flank (the backlash "
            "opens), which the drive's model does not hold; record a designed run "
            "(deadbeat rig test-run --excitation prbs)")


def identify_rig_drive(path: str | os.PathLike):
    """The drive's physical parameters from a designed one-directional test run.

    A grey-box fit (:func:`~deadbeat.models.identify_greybox`, robust, a constant
    input offset for the Coulomb friction) of the library energy model
    :data:`DRIVE_MODEL` with :data:`DRIVE_FREE` free: the motor side's inertia
    ``Jm`` (so ``J1 = Jm + Jp`` with the pulley's ``Jp`` from the drawing), the
    load's ``J2``, the belt's ``k`` and ``c``, the viscous ``b1`` and ``b2``; the
    torque constant ``kt``, the radii and the encoders stay the file's.

    Parameters
    ----------
    path : path-like
        The log of :func:`~deadbeat.hardware.test_run` with ``excitation="prbs"``
        (or ``"chirp"``): the motor count moves one way on every sample and the
        command keeps one sign.

    Returns
    -------
    GreyBoxResult
        Its ``warnings`` hold the fit's :class:`~deadbeat.models.IdentificationWarning`
        sentences (not emitted).

    Raises
    ------
    IdentificationError
        The log cannot be read, is not a designed one-directional run (its
        metadata's ``offset`` is not true; or, the robust fit's spurious reads left
        out, the motor count stops or reverses or the command is zero or changes
        sign: the row named), has late samples, or the fit does not converge or
        gives a parameter that is not positive; the message names the log.

    Examples
    --------
    >>> import tempfile, os
    >>> from deadbeat.hardware import SimRig, identify_rig_drive, test_run
    >>> path = os.path.join(tempfile.mkdtemp(), "drive.csv")
    >>> with SimRig() as rig:
    ...     _ = test_run(rig, path, excitation="prbs", assess=False)
    >>> fit = identify_rig_drive(path)
    >>> round(fit.parameters["J1"], 4), round(fit.parameters["k"], -2)
    (0.0055, 35300.0)
    """
    from ..errors import SolverError
    from ..models import IdentificationWarning, identify, identify_greybox

    path = Path(path)
    log = _drive_log(path)
    with warnings.catch_warnings():
        # the grey box's warnings stay in its result's; the black box's are its own
        warnings.simplefilter("ignore", IdentificationWarning)
        # the robust black box first (a fraction of the grey box's time): its spurious reads
        # are left out of the check, and a run that breaks the model's assumptions is named
        # before an output-error fit spends its iterations on it
        try:
            spurious = identify(log, robust=True, offset=True).spurious
            _check_one_way(path, log, {(int(s.row), s.column) for s in spurious})
            gb = identify_greybox(log, DRIVE_MODEL, free=DRIVE_FREE, robust=True, offset=True,
                                  name="rig-drive")
        except SolverError as exc:
            raise IdentificationError(str(exc)) from exc
    bad = [f"{n} = {v:.4g}" for n, v in zip(gb.free, gb.estimates, strict=True)
           if not (math.isfinite(v) and v > 0)]
    if bad:
        raise IdentificationError(
            f"{path}: the drive's fit gives {', '.join(bad)}, not a physical value "
            "(positive): the run does not hold what the energy model assumes; run it again")
    return gb


def _drive_meta(gb, path: Path) -> dict[str, Any]:
    """``meta[RIG_DRIVE_KEY]`` of a drive fit."""
    se = {n: float(s) for n, s in zip(gb.free, gb.standard_errors, strict=True)}
    if "Jm" in se and "Jp" not in se:
        se["J1"] = se["Jm"]  # J1 = Jm + Jp, Jp the drawing's
    return {
        "model": DRIVE_MODEL,
        "parameters": {n: float(v) for n, v in gb.parameters.items()},
        "free": list(gb.free),
        "standard_errors": se,
        "source": str(path),
        "units": DRIVE_UNITS,
    }


#: The pulley's flights (the coasts) fitted for its inertia: the cut's own sample period is
#: left out (the compressed mesh springs back and the motor side stops within it: 2 ms at
#: HOLD_SPEED on the paper's rig) ...
FLIGHT_SKIP = 1
#: ... and a flight ends this many counts before the far flank (the coast's largest travel,
#: at most the backlash estimate): the mesh's deflection under the hold torque (about 3
#: counts on the paper's rig) and the count's quantization make the flank-to-flank travel
#: differ by a few counts from coast to coast; a sample that near may be after the impact.
FLIGHT_MARGIN = 5.0
#: A flight fitted has at least this many samples (two positions each; four unknowns of its
#: initial state).
FLIGHT_MIN_SAMPLES = 4
#: The pulley's inertia is written only when the flights determine it to this relative
#: standard error: three of them within 15% (what a plan on the drive's inertias needs).
#: Otherwise (short flights across a narrow backlash, few clean coasts) the drawing's value
#: stays the only one.
PULLEY_MAX_RSE = 0.05


def _flight_windows(p: np.ndarray, segments, backlash: float) -> list[np.ndarray]:
    """Each coast's free flight: the pulley and load positions (counts) from the moment the
    pulley left the stuck motor side's driving flank until just before the far flank."""
    v = np.zeros(p.shape[0])
    v[1:] = np.diff(p[:, 0])
    windows = []
    for s in segments:
        if s["kind"] != "coast" or s.get("end") is None:
            continue
        d, a, b = s["direction"], s["start"], s["end"]
        before = d * v[a - 1: a + 1]
        if before.size < 2 or np.min(before) < MIN_CUT_SPEED:
            continue  # not moving at the cut: the mesh may not have been loaded
        travel = d * (p[a: b + 1, 0] - p[a, 0])
        post = np.diff(travel)
        if post.size <= FLIGHT_SKIP:
            continue
        far = float(travel.max())  # the far flank (the mesh compressed by the impact)
        if far < backlash - FLIGHT_MARGIN:
            continue  # it did not reach the far flank: not a flight across the gap
        limit = min(far, backlash) - FLIGHT_MARGIN
        # the belt, stretched at the cut, may hold the pulley against the stopped motor side
        # for a few samples: the flight starts after the last sample at rest before the
        # fastest one (plus one: the release lies somewhere in the sample that moved)
        top = FLIGHT_SKIP + int(np.argmax(post[FLIGHT_SKIP:]))
        rest = [i for i in range(FLIGHT_SKIP, top) if post[i] <= STOPPED_SPEED]
        start = rest[-1] + 2 if rest else FLIGHT_SKIP
        end = start
        while (end < travel.size and travel[end] < limit
               and (end == start or post[end - 1] > STOPPED_SPEED)):
            end += 1
        if end - start >= FLIGHT_MIN_SAMPLES:
            windows.append(p[a + start: a + end])
    return windows


def _flight_matrix(Jp: float, q: dict[str, float]) -> np.ndarray:
    """``d/dt [pulley, pulley_dot, load, load_dot]`` of the free flight: the pulley (no motor
    side, no viscous friction of its own: ``b1`` is the motor side's) and the load on the
    belt; the same in counts as in radians (one scale for both encoders)."""
    k, c, r3, r4, J2, b2 = (q[n] for n in ("k", "c", "r3", "r4", "J2", "b2"))
    return np.array([
        [0.0, 1.0, 0.0, 0.0],
        [-k * r3 * r3 / Jp, -c * r3 * r3 / Jp, k * r3 * r4 / Jp, c * r3 * r4 / Jp],
        [0.0, 0.0, 0.0, 1.0],
        [k * r3 * r4 / J2, c * r3 * r4 / J2, -k * r4 * r4 / J2, -(c * r4 * r4 + b2) / J2],
    ])


def _pulley_inertia(p: np.ndarray, segments, backlash: float, drive: dict[str, float],
                    dt: float) -> tuple[float, float, int] | None:
    """The pulley's inertia from its flights across the gap, with its standard error.

    While the motor side is stuck and the pulley crosses the gap, pulley and load are a free
    two-mass belt system; with the belt and the load from the drive's fit, output-error
    least squares of every flight (each its own initial state) over ``log Jp`` gives the
    pulley's inertia. None: no usable flight, or a fit that fails or leaves the range
    ``0 < Jp < J1``."""
    import scipy.linalg
    import scipy.optimize

    windows = _flight_windows(p, segments, backlash)
    if not windows:
        return None

    def residuals(z):
        Ad = scipy.linalg.expm(_flight_matrix(math.exp(z[0]), drive) * dt)
        out = []
        for i, P in enumerate(windows):
            x = np.empty((P.shape[0], 4))
            x[0] = z[1 + 4 * i: 5 + 4 * i]
            for t in range(1, P.shape[0]):
                x[t] = Ad @ x[t - 1]
            out.append((x[:, [0, 2]] - P).ravel())
        return np.concatenate(out)

    z0 = [math.log(drive["Jp"])]
    for P in windows:
        vel = (P[1] - P[0]) / dt
        z0 += [P[0, 0], vel[0], P[0, 1], vel[1]]
    try:
        sol = scipy.optimize.least_squares(residuals, np.array(z0), x_scale="jac")
    except (ValueError, np.linalg.LinAlgError):
        return None
    n, m = sol.jac.shape
    if not sol.success or n <= m:
        return None
    s2 = float(sol.fun @ sol.fun) / (n - m)
    cov = s2 * np.linalg.pinv(sol.jac.T @ sol.jac)
    Jp = math.exp(sol.x[0])
    se = Jp * math.sqrt(max(cov[0, 0], 0.0))  # d Jp = Jp d log Jp
    if not (0.0 < Jp < drive["J1"] and math.isfinite(se)):
        return None
    return Jp, se, len(windows)


def _pulley_from_log(path: Path, backlash: float, drive: dict[str, float]):
    """:func:`_pulley_inertia` of a nonlinearity test run's log."""
    from ..models import read_log

    log = read_log(path)
    p = log.select(["motor", "load"]).astype(float)
    return _pulley_inertia(p, _read_segments(path), backlash, drive, float(log.meta["dt"]))


def identify_rig(rig: Rig, out: str | os.PathLike, *, log: str | os.PathLike | None = None,
                 drive_log: str | os.PathLike | None = None, drive=None,
                 umax: float = RIG_UMAX, force: bool = False, realtime: bool | None = None,
                 max_overruns: int = 5, progress=None) -> RigIdentification:
    """Run the drive's and the nonlinearities' test runs, identify, and save the model ``out``.

    First a designed one-directional test run for the drive's physical parameters
    (:func:`~deadbeat.hardware.test_run` with ``excitation="prbs"``:
    0.4 s of pre-move and :data:`DRIVE_DURATION` s logged, at most one
    revolution of travel; fitted by :func:`identify_rig_drive`), then
    :func:`nonlinearity_test_run` (about 8 s at 5 ms, fitted by
    :func:`identify_rig_nonlinearities`): about 12 s of rig time with the waits for
    rest, and a few seconds of fitting.

    The pulley's inertia is then measured too: in the nonlinearity run's coasts
    the motor side is stuck and the pulley crosses the gap on the belt alone, a
    free two-mass system whose fast mode (``omega^2 = k r3^2 / Jp + k r4^2 / J2``)
    gives ``Jp`` with the belt and the load from the drive's fit (output-error
    least squares of every flight). Written as
    ``meta['rig_nonlinearities']['pulley_inertia']`` (kg m^2, its standard error
    under ``'uncertainty'``) when its relative standard error is at most
    :data:`PULLEY_MAX_RSE`; ``meta[RIG_DRIVE_KEY]`` keeps the drawing's ``Jp``.

    Parameters
    ----------
    rig : Rig
    out : path-like
        The model JSON (the nonlinearity run's linear model, with
        ``meta['rig_nonlinearities']`` and ``meta[RIG_DRIVE_KEY]``), not overwritten
        unless ``force``.
    log : path-like, optional
        The nonlinearity test run's log (default: ``out`` with ``.test.csv``).
    drive_log : path-like, optional
        The drive's test run's log (default: ``out`` with ``.drive.csv``).
    drive : GreyBoxResult, optional
        The drive's fit of an earlier designed run (:func:`identify_rig_drive` of its
        log, e.g. the identification run of a session): the drive's test run is then
        skipped and ``drive_log`` unused; ``meta[RIG_DRIVE_KEY]['source']`` is that
        fit's log.
    umax, force, realtime, max_overruns, progress : optional
        As in :func:`nonlinearity_test_run` (the drive's run's progress stages are
        those of :func:`~deadbeat.hardware.test_run`).

    Returns
    -------
    RigIdentification
        With ``drive``, the drive's fit, and ``pulley_inertia``; when the drive's fit
        is refused (:func:`identify_rig_drive`'s IdentificationError), the model file
        is written without ``meta[RIG_DRIVE_KEY]`` and ``drive_error`` says why.

    Raises
    ------
    ArgumentError
        ``out``, ``log`` and ``drive_log`` are not three different files, or
        ``drive`` is not a fit of :func:`identify_rig_drive` (before the rig moves).
    FileExistsError
        ``out`` or either log exists and ``force`` is false (before the rig moves).
    RigError, IdentificationError
        As in :func:`~deadbeat.hardware.test_run`, :func:`nonlinearity_test_run` and
        :func:`identify_rig_nonlinearities`.
    """
    from ..errors import ArgumentError
    from ._test_run import test_run

    out = Path(out)
    log = out.with_suffix(".test.csv") if log is None else Path(log)
    drive_log = out.with_suffix(".drive.csv") if drive_log is None else Path(drive_log)
    if drive is not None:
        if tuple(getattr(drive, "free", ())) != DRIVE_FREE or "Jp" not in getattr(
                drive, "parameters", {}):
            raise ArgumentError(f"drive must be a fit of identify_rig_drive (free "
                                f"{', '.join(DRIVE_FREE)}), got {type(drive).__name__}")
        drive_log = Path(drive.source)
    paths = (out, log) if drive is not None else (out, log, drive_log)
    if len({os.path.abspath(q) for q in paths}) < len(paths):
        raise ArgumentError(f"the model ({out}), the nonlinearity log ({log}) and the drive's "
                            f"log ({drive_log}) must be three different files")
    for q in paths:
        if q.exists() and not force:
            raise FileExistsError(f"{q} exists; pass force=True (--force) to overwrite it")
    if drive is None:
        test_run(rig, drive_log, excitation="prbs", duration=DRIVE_DURATION, umax=umax,
                 force=force, assess=False, realtime=realtime, max_overruns=max_overruns,
                 progress=progress)
    nonlinearity_test_run(rig, log, umax=umax, force=force, realtime=realtime,
                          max_overruns=max_overruns, progress=progress)
    res = identify_rig_nonlinearities(log)
    if drive is None:
        try:
            drive = identify_rig_drive(drive_log)
        except IdentificationError as exc:
            # The nonlinearities stand on their own run; the drive's physics is for the
            # controllers that need it. Measured: on a loaded host the wall-clock drive run
            # can come out with a non-physical fit (b1 < 0) while the nonlinearity run is fine.
            res.model.save(out, force=force)
            return dataclasses.replace(res, drive_error=str(exc))
    meta = {**res.model.meta, RIG_DRIVE_KEY: _drive_meta(drive, drive_log)}
    pulley = _pulley_from_log(log, res.nonlinearities.backlash, drive.parameters)
    if pulley is not None and pulley[1] <= PULLEY_MAX_RSE * pulley[0]:
        entry = dict(meta["rig_nonlinearities"])
        entry["pulley_inertia"] = pulley[0]
        entry["uncertainty"] = {**entry.get("uncertainty", {}), "pulley_inertia": pulley[1]}
        entry["units"] = {**entry.get("units", {}), "pulley_inertia": "kg m^2"}
        meta["rig_nonlinearities"] = entry
    model = res.model.replace(meta=meta)
    model.save(out, force=force)
    return dataclasses.replace(res, model=model, drive=drive, pulley_inertia=pulley)


#: The minimum-time bound is searched up to this many samples (10 s at 5 ms); a move that
#: needs longer has no bound reported.
MAX_BOUND_STEPS = 2048


def linear_bound_steps(rig: Rig, model, displacement: Sequence[float], umax: float
                       ) -> tuple[int | None, str]:
    """The minimum time of a rest-to-rest move on the rig's linear model at ``umax``, samples.

    The rig's own linear model when it has one (a :class:`SimRig`: the
    configuration's rigid gear mesh, no friction, no backlash), else the design
    ``model`` (counts); the exact structured search of the saturating controller
    (:class:`~deadbeat.synthesis.SaturatingDual`, equal to the LP's minimum time).

    Returns
    -------
    (int or None, str)
        The bound (None: no linear model, or beyond :data:`MAX_BOUND_STEPS`) and
        which model it is of (``"rig"``, ``"model"`` or ``"none"``).

    Examples
    --------
    >>> from deadbeat.hardware import SimRig
    >>> from deadbeat.hardware import linear_bound_steps
    >>> with SimRig() as rig:
    ...     linear_bound_steps(rig, None, [3000, 1000], 1300.0)
    (28, 'rig')
    """
    from ..synthesis import SaturatingDual

    d = np.asarray(displacement, dtype=float).reshape(-1)
    config = getattr(rig, "config", None)
    if config is not None and hasattr(config, "linear_model"):
        from ..models import ContinuousModel

        Ac, Bc = config.linear_model()
        dm = ContinuousModel(Ac, Bc).discretize(rig.info().dt)
        scale = config.encoder_sign * config.counts_per_rev / (2.0 * math.pi)
        A, B = dm.A, dm.B
        x0 = np.array([-d[0] / scale, 0.0, -d[1] / scale, 0.0])
        source = "rig"
    elif model is not None:
        A, B = model.A, model.B
        x0 = np.concatenate([-d, np.zeros(A.shape[0] - d.size)])
        source = "model"
    else:
        return None, "none"
    if not np.any(x0):
        return 0, source
    H = 64
    while H <= MAX_BOUND_STEPS:
        dual = SaturatingDual(A, B, [float(umax)], qp_horizon=H, index=A.shape[0])
        found = dual.search(dual.targets(x0 / dual.x_scale), budget=10 * H)
        if found.horizon is not None:
            return int(found.horizon), source
        H *= 2
    return None, source
