"""``deadbeat rig ...``: the emulator, the test run, verification moves, the whole session.

``--port sim`` (or no ``--port``) is the in-process simulated rig; any other value
is a pyserial URL: ``socket://127.0.0.1:PORT`` reaches ``deadbeat rig emulate``,
``/dev/ttyUSB0`` a board.
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import math
import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import typer

from ..hardware import MAX_RUN_SAMPLES, MoveSettings, TestRunSettings
from ..hardware._run import RIG_UMAX
from ..hardware._session import SESSION_MOVE_DURATION, SESSION_TARGET
from ..synthesis import MAX_SEQUENCE_STEPS
from .common import (
    FORCE_OPTION,
    JSON_OPTION,
    BadInput,
    at_most,
    cli_errors,
    emit,
    err_console,
    parse_vector,
    progress,
    resolve_model,
    trajectory_json,
    write_trajectory_csv,
)

__all__ = ["register", "rig_app", "open_rig"]

#: The procedures' defaults, which the options take.
_TEST_RUN = TestRunSettings()
_MOVE = MoveSettings()


def _csv(values) -> str:
    """``(0.5, 3.0)`` -> ``"0.5,3"``: a default vector as the option's text."""
    return ",".join(f"{v:g}" for v in values)


rig_app = typer.Typer(
    name="rig",
    help="Drive the rig (or its simulation): emulator, test run, verification moves, session.",
    no_args_is_help=True,
)

PORT_OPTION = typer.Option(
    None, "--port",
    help="Rig URL: sim (default, in-process simulated rig), socket://127.0.0.1:PORT (the "
    "emulator) or a serial device such as /dev/ttyUSB0.",
)
CONFIG_OPTION = typer.Option(
    None, "--config", help="Simulated rig TOML (keys of simrig.toml); default: the paper's rig."
)
RIG_DT_OPTION = typer.Option(0.005, "--dt", help="Sample period in s (0.0005 to 0.05).")
#: Longest wait for a reply beyond one period: a board answers in microseconds, a
#: TCP link on a busy machine in milliseconds; a reply later than this is lost.
MAX_REPLY_TIMEOUT = 10.0
#: Most retries of a lost or garbled reply before the link counts as failed.
MAX_RETRIES = 100

TIMEOUT_OPTION = typer.Option(0.1, "--timeout", help="Wait for a reply beyond one period, s "
                              f"(at most {MAX_REPLY_TIMEOUT:g}).")
RETRIES_OPTION = typer.Option(2, "--retries", help="Retries of a lost or garbled reply (at "
                              f"most {MAX_RETRIES}).")
OVERRUNS_OPTION = typer.Option(
    5, "--max-overruns", help="Stop (command 0) after this many missed deadlines in a row."
)
WATCHDOG_OPTION = typer.Option(
    None, "--watchdog",
    help="Ask the board to command 0 after this many s without a frame (default: the "
    "board's, 0.1 s on the emulator); longer on a host that is not real-time.",
)
TOP_SPEED_OPTION = typer.Option(
    None, "--top-speed",
    help="The fastest the rig's counters change, counts/s: with an older board (protocol 1, "
    "raw 12-bit counters) a late sample is unwrapped within it instead of refused.",
)
#: The longest watchdog HELLO can ask for: watchdog_ms is a u16.
MAX_WATCHDOG = 65.535
REALTIME_OPTION = typer.Option(
    False, "--realtime", help="Pace the in-process simulated rig on the wall clock."
)
INTERRUPTED_EXIT = 130
MOVE_CSV_OPTION = typer.Option(
    None, "--csv", help="Write the move's trajectory (step, time, motor, load, DAC command per "
    "sample; the writer of saturate --csv) to this CSV file when the move ends."
)
MOVE_TRAJECTORY_OPTION = typer.Option(
    False, "--trajectory", help="With --json: include the move's trajectory (counts and "
    "commands per sample, as --csv)."
)


#: Every rig command's options of the link to the rig, by parameter: its type and option.
#: ``port``, ``config`` and ``dt`` stand where the command's ``link`` parameter is; the
#: loop's options just before ``--force``, so that every command lists them alike.
_LINK_OPTIONS = {
    "port": (str, PORT_OPTION),
    "config": (Path, CONFIG_OPTION),
    "dt": (float, RIG_DT_OPTION),
}
_LOOP_OPTIONS = {
    "realtime": (bool, REALTIME_OPTION),
    "max_overruns": (int, OVERRUNS_OPTION),
    "timeout": (float, TIMEOUT_OPTION),
    "retries": (int, RETRIES_OPTION),
    "watchdog": (float, WATCHDOG_OPTION),
    "top_speed": (float, TOP_SPEED_OPTION),
}


@dataclass(frozen=True)
class RigLink:
    """The options every rig command shares: which rig, and how its link and loop run."""

    port: str | None
    config: Path | None
    dt: float
    realtime: bool
    timeout: float
    retries: int
    watchdog: float | None
    top_speed: float | None
    max_overruns: int = OVERRUNS_OPTION.default

    def opened(self) -> contextlib.AbstractContextManager:
        """The rig, open for one procedure (:func:`_on_rig`: Ctrl-C exits 130)."""
        return _on_rig(lambda: open_rig(
            self.port, config=self.config, dt=self.dt, timeout=self.timeout,
            retries=self.retries, max_overruns=self.max_overruns, watchdog=self.watchdog,
            top_speed=self.top_speed))


@dataclass(frozen=True)
class _LinkOptionsHere:
    """The default of a command's ``link: RigLink`` parameter: the rig options stand there."""

    overruns: bool = True  # whether the command has --max-overruns


#: ``link: RigLink = RIG_LINK``: the command takes the rig options; ``RIG_LINK_NO_OVERRUNS``
#: without ``--max-overruns`` (a session sets its runs' own).
RIG_LINK = _LinkOptionsHere()
RIG_LINK_NO_OVERRUNS = _LinkOptionsHere(overruns=False)


def with_rig_link(fn: Callable) -> Callable:
    """A rig command whose ``link`` parameter stands for the rig options and receives them.

    typer sees the options themselves (``--port``, ``--config``, ``--dt`` where ``link`` is,
    ``--realtime`` ... ``--top-speed`` just before ``--force``); the command gets one
    :class:`RigLink`.
    """
    sig = inspect.signature(fn, eval_str=True)
    marker = sig.parameters["link"].default
    loop = {k: v for k, v in _LOOP_OPTIONS.items() if marker.overruns or k != "max_overruns"}

    def expanded(group):
        return [inspect.Parameter(name, inspect.Parameter.POSITIONAL_OR_KEYWORD,
                                  default=option, annotation=kind)
                for name, (kind, option) in group.items()]

    params = []
    for name, param in sig.parameters.items():
        if name == "force":
            params += expanded(loop)
        params += expanded(_LINK_OPTIONS) if name == "link" else [param]
    names = [*_LINK_OPTIONS, *loop]

    @functools.wraps(fn)
    def command(**kwargs):
        link = RigLink(**{name: kwargs.pop(name) for name in names})
        return fn(link=link, **kwargs)

    command.__signature__ = sig.replace(parameters=params)
    command.__annotations__ = {p.name: p.annotation for p in params}
    return command


def _reporter(bar):
    """A procedure's ``progress(done, total, what)`` drawing on ``bar``; None if none is shown
    (piped, ``--json``), so that the sample loop pays nothing.

    The rig commands' bars redraw only from these calls (``auto_refresh=False``): the
    sample loop makes them in the slack after a sample's exchange, at most every
    ``PROGRESS_INTERVAL``, so that no redraw lands inside a sample.
    """
    if not bar.shown:
        return None
    return lambda done, total, what: bar.update(done=done, total=total, description=what)


def open_rig(port: str | None, *, config: Path | None, dt: float, timeout: float = 0.1,
             retries: int = 2, max_overruns: int = 5, watchdog: float | None = None,
             top_speed: float | None = None):
    """The rig a command names: the in-process SimRig or a SerialRig on a URL."""
    from ..hardware import SerialRig, SimRig, load_simrig_config

    if top_speed is not None and not (0 < top_speed < float("inf")):
        raise BadInput(f"--top-speed must be a positive number of counts per second, got "
                       f"{top_speed}")

    if watchdog is not None and not 0.001 <= watchdog <= MAX_WATCHDOG:
        raise BadInput(f"--watchdog must be a number of seconds in 0.001..{MAX_WATCHDOG:g}, got "
                       f"{watchdog}")

    if max_overruns < 1:
        raise BadInput(f"--max-overruns must be at least 1, got {max_overruns}")
    if retries < 0:
        raise BadInput(f"--retries must be 0 or more, got {retries}")
    at_most(retries, "--retries", MAX_RETRIES, "MAX_RETRIES")
    if not timeout > 0:
        raise BadInput(f"--timeout must be positive, got {timeout}")
    at_most(timeout, "--timeout", MAX_REPLY_TIMEOUT, "MAX_REPLY_TIMEOUT, s")

    if watchdog is not None and port in (None, "", "sim"):
        raise BadInput("--watchdog applies to a board or the emulator (--port URL); the "
                       "in-process simulated rig has none")
    if top_speed is not None and port in (None, "", "sim"):
        raise BadInput("--top-speed applies to a board or the emulator (--port URL)")
    if dt is not None and not dt > 0:
        raise BadInput(f"--dt must be a positive number of seconds, got {dt}")
    if port in (None, "", "sim"):
        cfg = load_simrig_config(config)
        if not cfg.dt_min <= dt <= cfg.dt_max:
            raise BadInput(f"--dt must lie in {cfg.dt_min:g}..{cfg.dt_max:g} s for this rig, "
                           f"got {dt:g}")
        return SimRig(cfg, dt=dt)
    if config is not None:
        raise BadInput("--config applies to the simulated rig (--port sim) only; give it to "
                       "'deadbeat rig emulate' instead")
    return SerialRig(port, dt=dt, timeout=timeout, retries=retries, watchdog=watchdog,
                     top_speed=top_speed)


def _run_samples(seconds: float, dt: float, name: str) -> int:
    """The samples ``seconds`` take at ``dt``; BadInput past MAX_RUN_SAMPLES."""
    samples = math.ceil(seconds / dt - 1e-9) if dt > 0 else 0
    if samples > MAX_RUN_SAMPLES:
        raise BadInput(f"{name} {seconds:g} s is {samples:.3g} samples at --dt {dt:g} s; a run "
                       f"takes at most {MAX_RUN_SAMPLES} samples ({MAX_RUN_SAMPLES * dt:g} s "
                       "at this dt, MAX_RUN_SAMPLES)")
    return samples


#: The procedures' parameters that are options of ``rig test-run`` and ``rig move``: their
#: ArgumentError names the option.
TEST_RUN_OPTIONS = {name: "--" + name.replace("_", "-") for name in (
    "excitation", "samples", "duration", "umax", "travel", "override_steps", "premove_time",
    "premove", "override", "target", "gains")}
MOVE_OPTIONS = {name: "--" + name.replace("_", "-") for name in (
    "controller", "duration", "tol", "travel", "mode", "shaper", "horizon", "umax", "target",
    "gains")}


@contextmanager
def _options_named(options: dict[str, str]):
    """A procedure's ArgumentError about one of its parameters, naming the command's option
    instead (``tol must be ...`` -> ``--tol must be ...``); exit 2 either way."""
    from ..errors import ArgumentError

    try:
        yield
    except ArgumentError as exc:
        word, sep, rest = str(exc).partition(" ")
        if sep and word in options:
            raise ArgumentError(f"{options[word]} {rest}") from exc
        raise


def _parse_target(text: str) -> list[float]:
    v = parse_vector(text, "--target")
    if v is None or v.size != 2:
        raise BadInput(f"--target must be two counts 'motor,load' (for example 3000,1000), "
                       f"got '{text}'")
    return v.tolist()


def _parse_gains(text: str) -> tuple[float, float]:
    v = parse_vector(text, "--gains")
    if v is None or v.size != 2:
        raise BadInput(f"--gains must be two numbers 'position,difference' (the paper's 0.5,3), "
                       f"got '{text}'")
    return float(v[0]), float(v[1])


def _interrupted(message: str) -> None:
    """Say why the command stopped and exit 130; a further Ctrl-C cannot cut the message."""
    try:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread
        previous = None
    try:
        err_console.print(f"interrupted: {message}", markup=False, highlight=False,
                          soft_wrap=True)
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    raise typer.Exit(INTERRUPTED_EXIT)


def _first_interruption(exc: BaseException):
    """The MoveInterrupted a later Ctrl-C cut short, if any (the chain of exceptions)."""
    from ..hardware import MoveInterrupted

    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, MoveInterrupted):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


@contextmanager
def _on_rig(opener: Callable[[], object]) -> Iterator:
    """Open the rig, run a procedure on it, close it; Ctrl-C exits 130 with one sentence.

    The first Ctrl-C stops the procedure at the next sample (DAC at 0, the log
    kept) and its message is printed; a second one while it shuts down, or while
    the rig closes, still exits 130 with the first one's message.
    """
    from ..hardware import MoveInterrupted

    try:
        with opener() as rig:
            yield rig
    except MoveInterrupted as exc:
        _interrupted(str(exc))
    except KeyboardInterrupt as exc:
        first = _first_interruption(exc)
        _interrupted(str(first) if first is not None else
                     "interrupted by Ctrl-C (the rig was told to command 0 as it closed)")


def _timing_line(t: dict) -> str:
    if not t.get("paced", True):
        return (f"simulated rig, not paced on the wall clock ({t['mean_period'] * 1e6:.0f} us of "
                "computing per sample)")
    return (f"period error median {t['median_error'] * 1e3:.3f} ms, p99 "
            f"{t['p99_error'] * 1e3:.3f} ms, max {t['max_error'] * 1e3:.3f} ms; overruns "
            f"{t['overruns']}")


@rig_app.command("emulate")
@cli_errors
def emulate(
    listen: str = typer.Option("127.0.0.1:5555", "--listen",
                               help="HOST:PORT to listen on; port 0 picks a free one (printed)."),
    config: Path = CONFIG_OPTION,
    lockstep: bool = typer.Option(False, "--lockstep",
                                  help="Advance one sample per exchange (else real time)."),
    allow_remote: bool = typer.Option(False, "--allow-remote",
                                      help="Allow listening on an address other than loopback."),
    fault: list[str] = typer.Option(
        [], "--fault",
        help="Inject KIND:AT[:COUNT] (KIND drop, crc or close; AT counts EXCHANGE frames of a "
        "connection from 1); for tests. Repeatable."),
    events: Path = typer.Option(None, "--events",
                                help="Append one JSON line per event (commands of 0, faults)."),
    reset_on_connect: bool = typer.Option(
        False, "--reset-on-connect",
        help="Give every connection a fresh rig (at rest, counters 0); for tests."),
    protocol: int = typer.Option(
        3, "--protocol",
        help="Newest protocol version spoken: 3 (the on-board move), 2 (32-bit counts) or 1 "
        "(an older board: raw 12-bit counters on the wire)."),
    model: str = typer.Option(
        None, "--model",
        help="With --controller: the model (built-in name or JSON) of the controller the "
        "emulator runs on-board, as a board exported with 'export-c --board' runs it."),
    controller: str = typer.Option(None, "--controller",
                                   help="The on-board controller: deadbeat or saturating."),
    umax: float = typer.Option(
        None, "--umax",
        help="The on-board controller's command limit, DAC counts (default: the model's "
        "recorded limit, as export-c)."),
    mode: str = typer.Option(_MOVE.mode, "--mode",
                             help="The on-board saturating controller's mode."),
) -> None:
    """Serve the simulated rig over TCP with the rig wire protocol (docs/rig-protocol.md)."""
    from ..hardware import run_emulator

    run_emulator(listen, config=config, lockstep=lockstep, allow_remote=allow_remote,
                 faults=fault, events=events, reset_on_connect=reset_on_connect,
                 protocol=protocol, model=model, controller=controller, umax=umax, mode=mode)


@rig_app.command("test-run")
@cli_errors
@with_rig_link
def test_run_cmd(
    output: Path = typer.Option(..., "-o", "--output", help="The log file to write (CSV)."),
    link: RigLink = RIG_LINK,
    excitation: str = typer.Option(
        _TEST_RUN.excitation, "--excitation",
        help="override: the paper's run (pre-move, override steps, PD law); prbs or chirp: a "
        "designed one-directional run (a speed loop and a PRBS or sine sweep on it) within "
        "the torque and travel limits."),
    duration: float = typer.Option(None, "--duration",
                                   help="Logged time, s (prbs, chirp: default 2; override: "
                                   "sets --samples)."),
    umax: float = typer.Option(None, "--umax", help="The rig's torque limit, DAC counts: no "
                               "command beyond it (default: the simulated rig's, else "
                               f"{RIG_UMAX:g})."),
    travel: float = typer.Option(_TEST_RUN.travel, "--travel",
                                 help="Counts either side of the start the counters may move "
                                 "(a designed run's cruise speed is chosen to stay within)."),
    premove: int = typer.Option(_TEST_RUN.premove, "--premove",
                                help="Command held before logging, DAC."),
    premove_time: float = typer.Option(_TEST_RUN.premove_time, "--premove-time",
                                       help="How long, s (0: none)."),
    override: int = typer.Option(_TEST_RUN.override, "--override",
                                 help="Command of the first logged steps."),
    override_steps: int = typer.Option(_TEST_RUN.override_steps, "--override-steps",
                                       help="How many steps."),
    target: str = typer.Option(_csv(_TEST_RUN.target), "--target",
                               help="PD aim point 'motor,load', counts."),
    gains: str = typer.Option(_csv(_TEST_RUN.gains), "--gains",
                              help="PD gains on motor position error and motor difference."),
    samples: int = typer.Option(_TEST_RUN.samples, "--samples",
                                help=f"Logged samples with the override excitation (2 to "
                                f"{MAX_RUN_SAMPLES:,})."),
    force: bool = FORCE_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """An identification test run, the paper's or a designed one; the log feeds 'deadbeat
    identify', and the summary says how well the run knows the belt mode."""
    from ..hardware import test_run

    aim = _parse_target(target)
    pd_gains = _parse_gains(gains)
    # the procedure checks its options (ArgumentError, exit 2, before the rig moves); here
    # only the command line's own bounds
    at_most(samples, "--samples", MAX_RUN_SAMPLES, "MAX_RUN_SAMPLES")
    if duration is not None:
        _run_samples(duration, link.dt, "--duration")
    at_most(override_steps, "--override-steps", MAX_RUN_SAMPLES, "MAX_RUN_SAMPLES")
    _run_samples(premove_time, link.dt, "--premove-time")
    at_most(link.max_overruns, "--max-overruns", MAX_RUN_SAMPLES, "MAX_RUN_SAMPLES")
    if output.exists() and not force:
        raise FileExistsError(f"{output} exists; pass --force to overwrite it")
    with link.opened() as rig, \
            progress("test run", quiet=as_json, auto_refresh=False) as bar, \
            _options_named(TEST_RUN_OPTIONS):
        run = test_run(rig, output, premove=premove, premove_time=premove_time,
                       override=override, override_steps=override_steps, target=aim,
                       gains=pd_gains,
                       samples=samples, force=force, realtime=link.realtime or None,
                       max_overruns=link.max_overruns, excitation=excitation,
                       duration=duration, umax=umax, travel=travel, progress=_reporter(bar))
    belt = run.belt_mode
    data = {"log": str(run.path), "rows": run.rows, "dt": run.meta["dt"],
            "excitation": excitation, "umax": run.meta["umax"],
            "peak_command": int(abs(run.loop.commands).max()) if run.loop.samples else 0,
            "belt_mode": None if belt is None else belt.as_dict(),
            "warnings": list(run.warnings),
            "timing": run.loop.timing.as_dict()}

    def human(con):
        con.print(f"test run ({excitation}): {run.rows} samples at {run.meta['dt'] * 1e3:g} ms "
                  f"logged to {run.path}; peak command {data['peak_command']} (limit "
                  f"{run.meta['umax'][0]:g})", markup=False, highlight=False, soft_wrap=True)
        if belt is not None:
            con.print(f"belt mode from this run (robust least squares): period "
                      f"{belt.period:.5g} s +- {belt.period_se:.2g}, damping ratio "
                      f"{belt.damping:.3g} +- {belt.damping_se:.2g}", markup=False,
                      highlight=False, soft_wrap=True)
        for note in run.warnings:
            con.print(f"warning: {note}", markup=False, highlight=False, soft_wrap=True)
        con.print(f"next: deadbeat identify {run.path}", markup=False, highlight=False,
                  soft_wrap=True)

    emit(data, human, as_json)


@rig_app.command("identify")
@cli_errors
@with_rig_link
def identify_cmd(
    output: Path = typer.Option(..., "-o", "--output",
                                help="The model JSON to write (with its friction, backlash "
                                "and drive)."),
    log: Path = typer.Option(None, "--log", help="The nonlinearity test run's log (default: "
                             "OUTPUT with .test.csv; the drive's test run logs to OUTPUT with "
                             ".drive.csv)."),
    link: RigLink = RIG_LINK,
    umax: float = typer.Option(RIG_UMAX, "--umax", help="The rig's command limit (torque "
                               "saturation), DAC counts: no test command exceeds it."),
    force: bool = FORCE_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """The rig's linear model, friction, backlash and drive parameters from two short test runs.

    A designed one-directional run (0.4 s of pre-move, 2 s logged, about one revolution of
    travel) gives the drive's physical parameters (inertias, belt, viscous friction: a
    grey-box fit of rig-joint, in the model's meta 'rig_drive'); the nonlinearity run (about
    8 s) the linear model, the Coulomb friction, the breakaway, the backlash and (from the
    pulley's flights across the backlash) the pulley's inertia. About 12 s of rig time and
    a few seconds of fitting. The model file feeds 'deadbeat rig move
    --controller saturating', which then runs the release controller (a plan of the
    identified drive to a release into a free coast; a model with the nonlinearities only:
    the friction-backlash controller).
    """
    from ..hardware import identify_rig

    at_most(link.max_overruns, "--max-overruns", MAX_RUN_SAMPLES, "MAX_RUN_SAMPLES")
    log_path = output.with_suffix(".test.csv") if log is None else log
    for path in (output, log_path, output.with_suffix(".drive.csv")):
        if path.exists() and not force:
            raise FileExistsError(f"{path} exists; pass --force to overwrite it")
    with link.opened() as rig, \
            progress("nonlinearity test run", quiet=as_json, auto_refresh=False) as bar, \
            _options_named({"umax": "--umax"}):
        res = identify_rig(rig, output, log=log_path, umax=umax, force=force,
                           realtime=link.realtime or None, max_overruns=link.max_overruns,
                           progress=_reporter(bar))
    data = {"model": str(output), "log": str(log_path), **res.summary()}

    def human(con):
        nl = res.nonlinearities
        se = nl.uncertainty
        con.print(f"rig model: {output} (test run: {log_path})")
        con.print(f"  Coulomb friction {nl.coulomb[0]:.0f} +- {se['coulomb'][0]:.0f} / "
                  f"{nl.coulomb[1]:.0f} +- {se['coulomb'][1]:.0f} DAC counts "
                  "(count increasing / decreasing)")
        con.print(f"  breakaway at most {nl.static[0]:.0f} / {nl.static[1]:.0f} DAC counts")
        con.print(f"  backlash {nl.backlash:.1f} +- {se['backlash']:.1f} counts "
                  f"({len(res.flights)} coasts)")
        if res.drive is not None:
            p = res.drive.parameters
            con.print(f"  drive: J1 {p['J1']:.4g}, J2 {p['J2']:.4g} kg m^2, belt {p['k']:.4g} N/m"
                      f" (grey box of {res.drive.source})")
        if res.pulley_inertia is not None:
            con.print(f"  pulley inertia {res.pulley_inertia[0]:.3g} +- "
                      f"{res.pulley_inertia[1]:.2g} kg m^2 ({res.pulley_inertia[2]} flights)")
        if res.drive_error is not None:
            con.print(f"  the drive's physics could not be identified: {res.drive_error}",
                      markup=False, highlight=False, soft_wrap=True)
        con.print(f"next: deadbeat rig move --controller saturating --model {output} "
                  "--target 3000,1000")

    emit(data, human, as_json)


@rig_app.command("move")
@cli_errors
@with_rig_link
def move_cmd(
    target: str = typer.Option(..., "--target", help="Aim point 'motor,load' in counts from "
                               "the start (counters zeroed first)."),
    output: Path = typer.Option(None, "-o", "--output", help="Log every sample to this CSV."),
    model: str = typer.Option(None, "--model",
                              help="Model JSON (e.g. from 'deadbeat identify') or built-in "
                              "name; needed for all but --controller pd."),
    controller: str = typer.Option(_MOVE.controller, "--controller",
                                   help="pd, deadbeat, saturating or shaped (saturating with a "
                                   "model from 'deadbeat rig identify': the release controller, "
                                   "which plans the move before it starts and ends it in a "
                                   "free coast)."),
    duration: float = typer.Option(_MOVE.duration, "--duration", help="Longest run, s (at most "
                                   f"{MAX_RUN_SAMPLES:,} samples)."),
    link: RigLink = RIG_LINK,
    tol: float = typer.Option(_MOVE.tol, "--tol",
                              help="Settled: position errors within this, counts."),
    umax: float = typer.Option(
        None, "--umax",
        help=f"Saturating controller's command limit, DAC counts (default {RIG_UMAX:g}; with "
        "--on-board: the limit the board was exported with, default the model's recorded one)."),
    on_board: bool = typer.Option(
        False, "--on-board",
        help="Run the board's own controller in its sample interrupt (protocol 3; a board "
        "from 'export-c --board'): --model, --controller, --umax, --mode must be those it was "
        "exported with; the samples stream back, logged and judged as a host-run move."),
    shaper: str = typer.Option(_MOVE.shaper, "--shaper",
                               help="Shaper of --controller shaped: zv, zvd, ei."),
    gains: str = typer.Option(_csv(_MOVE.gains), "--gains",
                              help="PD gains (pd, shaped) on motor position error and difference."),
    horizon: int = typer.Option(None, "--horizon",
                                help="Saturating controller's terminal horizon, samples "
                                "(default: 1.1 belt periods of the model); with a rig model "
                                "(deadbeat rig identify) the release plan's length (default: "
                                "a tenth over the shortest), or the friction-backlash "
                                "controller's tracking horizon (default 0.75 belt periods)."),
    mode: str = typer.Option(_MOVE.mode, "--mode",
                             help="Saturating controller's mode: robust or time-optimal."),
    travel: float = typer.Option(_MOVE.travel, "--travel",
                                 help="Soft travel limit, counts either side of the start."),
    csv: Path = MOVE_CSV_OPTION,
    trajectory: bool = MOVE_TRAJECTORY_OPTION,
    force: bool = FORCE_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """A verification move: runs until the error settles or --duration runs out.

    --csv FILE writes its trajectory (counts and commands per sample), --json
    --trajectory prints it; -o logs every sample with its timing as it is taken.

    --json adds to the settle step and errors the settle time in s and the minimum-time
    bound of the rig's linear model (bound_steps). A move that aborts (a lost link, a
    safety stop, a trip of the board's watchdog) exits 1 with one sentence: the cause
    first, what the shutdown did, the log.
    """
    from ..hardware import move

    aim = _parse_target(target)
    pd_gains = _parse_gains(gains)
    # the procedure checks its options and the model against the rig (ArgumentError, exit
    # 2, before the rig moves); here only the command line's own bounds and files
    _run_samples(duration, link.dt, "--duration")
    at_most(link.max_overruns, "--max-overruns", MAX_RUN_SAMPLES, "MAX_RUN_SAMPLES")
    at_most(horizon, "--horizon", MAX_SEQUENCE_STEPS, "the longest sequence, samples")
    if on_board and (link.port in (None, "", "sim")):
        raise BadInput("--on-board needs a board or the emulator (--port URL)")
    m = resolve_model(model) if model is not None else None
    for path in (output, csv):
        if path is not None and path.exists() and not force:
            raise FileExistsError(f"{path} exists; pass --force to overwrite it")
    if csv is not None and output is not None and csv.resolve() == output.resolve():
        raise BadInput(f"--csv and --output name the same file {csv}; give two files (the "
                       "log has the loop's timing, the CSV the trajectory)")
    with link.opened() as rig, \
            progress(f"{controller} move", quiet=as_json, auto_refresh=False) as bar, \
            _options_named(MOVE_OPTIONS):
        res = move(rig, m, target=aim, controller=controller, duration=duration, log=output,
                   force=force, tol=tol, umax=umax, shaper=shaper, travel=travel,
                   horizon=horizon, mode=mode, gains=pd_gains,
                   realtime=link.realtime or None, max_overruns=link.max_overruns,
                   on_board=on_board, progress=_reporter(bar))
    data = res.summary()
    if trajectory:
        data["trajectory"] = trajectory_json(res.counts, res.commands, res.timing.dt)
    if csv is not None:
        data["csv"] = write_trajectory_csv(
            csv, [(res.counts, res.commands)], dt=res.timing.dt,
            state_names=res.meta["positions"], input_names=res.meta["inputs"], force=force,
            meta={"procedure": "move", "controller": controller, "target": aim,
                  "on_board": on_board, "reason": res.reason,
                  "units": {"positions": "encoder counts", "inputs": "DAC counts",
                            "time": "s"}})

    def human(con):
        if res.settled_step is not None:
            how = f"settled at step {res.settled_step} ({res.settled_step * link.dt:.3f} s)"
        elif res.limit_cycle:
            how = "did not settle: sustained oscillation (limit cycle)"
        else:
            how = "did not settle within the duration"
        err = ", ".join(f"{e:+.0f}" for e in res.final_error)
        bound = "" if res.bound_steps is None else (
            f"; minimum-time bound {res.bound_steps} samples"
            + ("" if res.times_bound is None else f" ({res.times_bound:.2f} x bound)"))
        where = " on the board" if on_board else ""
        con.print(f"{controller} move{where} to {aim[0]:g},{aim[1]:g}: {how}; final error {err} "
                  f"counts; peak command {res.peak_command}{bound}")
        con.print(f"timing: {_timing_line(data['timing'])}")
        if output is not None:
            con.print(f"log: {output}")
        if csv is not None:
            con.print(f"trajectory: {data['csv']}", markup=False, highlight=False)

    emit(data, human, as_json)


@rig_app.command("session")
@cli_errors
@with_rig_link
def session_cmd(
    output: Path = typer.Option(..., "-o", "--output", help="Folder for logs, model, report."),
    link: RigLink = RIG_LINK_NO_OVERRUNS,
    target: str = typer.Option(_csv(SESSION_TARGET), "--target",
                               help="Verification moves' aim 'motor,load', counts."),
    duration: float = typer.Option(SESSION_MOVE_DURATION, "--duration",
                                   help="Longest verification move, s "
                                   f"(at most {MAX_RUN_SAMPLES:,} samples)."),
    umax: float = typer.Option(RIG_UMAX, "--umax", help="The rig's real command limit, DAC."),
    force: bool = FORCE_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """The whole procedure: test run, identification, gains, verification moves, report.

    A verification move that aborts makes it exit 1 with one sentence naming the move
    and the cause, after the summary and the report (its partial log is kept).
    """
    from ..hardware import MoveAborted, session

    aim = _parse_target(target)
    _run_samples(duration, link.dt, "--duration")
    aborted = None
    with link.opened() as rig, \
            progress("session", quiet=as_json, auto_refresh=False) as bar, \
            _options_named({"duration": "--duration", "umax": "--umax", "target": "--target"}):
        try:
            res = session(rig, output, target=aim, duration=duration, umax=umax, force=force,
                          realtime=link.realtime or None, progress=_reporter(bar))
        except MoveAborted as exc:
            if exc.result is None:
                raise
            aborted, res = exc, exc.result
    data = res.summary()
    if aborted is not None:
        data["aborted"] = aborted.moves

    def human(con):
        con.print(f"session in {res.out_dir}: belt period {res.belt_period:.3f} s identified "
                  f"from {res.test_run.rows} samples")
        if res.rig_identification is not None:
            nl = res.rig_identification.nonlinearities
            con.print(f"  friction {nl.coulomb[0]:.0f} / {nl.coulomb[1]:.0f} DAC counts, "
                      f"backlash {nl.backlash:.0f} counts (rig model {res.rig_model_path})")
        for name, mv in res.moves.items():
            s = "settled" if mv.settled_step is not None else (
                "limit cycle" if mv.limit_cycle else "not settled")
            err = ", ".join(f"{e:+.0f}" for e in mv.final_error)
            xb = "" if mv.times_bound is None else f", {mv.times_bound:.1f} x bound"
            con.print(f"  {name:<11} {s:<12} final error {err} counts, peak {mv.peak_command}"
                      f"{xb}")
        for note in res.notes:
            con.print(f"  note: {note}")
        con.print(f"report: {res.report}")

    emit(data, human, as_json)
    if aborted is not None:  # the summary and report are out; the session still failed
        err_console.print(f"failed: {aborted}", markup=False, highlight=False, soft_wrap=True)
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add ``rig`` to the ``deadbeat`` command."""
    app.add_typer(rig_app, name="rig")
