"""``deadbeat rig ...``: the emulator, the test run, verification moves, the whole session.

``--port sim`` (or no ``--port``) is the in-process simulated rig; any other value
is a pyserial URL: ``socket://127.0.0.1:PORT`` reaches ``deadbeat rig emulate``,
``/dev/ttyUSB0`` a board.
"""

from __future__ import annotations

from pathlib import Path

import typer

from .common import (
    FORCE_OPTION,
    JSON_OPTION,
    BadInput,
    cli_errors,
    emit,
    err_console,
    parse_vector,
    resolve_model,
)

__all__ = ["register", "rig_app", "open_rig"]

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
TIMEOUT_OPTION = typer.Option(0.1, "--timeout", help="Wait for a reply beyond one period, s.")
RETRIES_OPTION = typer.Option(2, "--retries", help="Retries of a lost or garbled reply.")
OVERRUNS_OPTION = typer.Option(
    5, "--max-overruns", help="Stop (command 0) after this many missed deadlines in a row."
)
REALTIME_OPTION = typer.Option(
    False, "--realtime", help="Pace the in-process simulated rig on the wall clock."
)
INTERRUPTED_EXIT = 130


def open_rig(port: str | None, *, config: Path | None, dt: float, timeout: float = 0.1,
             retries: int = 2, max_overruns: int = 5):
    """The rig a command names: the in-process SimRig or a SerialRig on a URL."""
    from ..hardware import SerialRig, SimRig, load_simrig_config

    if max_overruns < 1:
        raise BadInput(f"--max-overruns must be at least 1, got {max_overruns}")
    if retries < 0:
        raise BadInput(f"--retries must be 0 or more, got {retries}")
    if not timeout > 0:
        raise BadInput(f"--timeout must be positive, got {timeout}")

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
    return SerialRig(port, dt=dt, timeout=timeout, retries=retries)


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


def _interrupted(exc: Exception) -> None:
    err_console.print(f"interrupted: {exc}", markup=False, highlight=False, soft_wrap=True)
    raise typer.Exit(INTERRUPTED_EXIT)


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
) -> None:
    """Serve the simulated rig over TCP with the rig wire protocol (docs/rig-protocol.md)."""
    from ..hardware import run_emulator

    run_emulator(listen, config=config, lockstep=lockstep, allow_remote=allow_remote,
                 faults=fault, events=events, reset_on_connect=reset_on_connect)


@rig_app.command("test-run")
@cli_errors
def test_run_cmd(
    output: Path = typer.Option(..., "-o", "--output", help="The log file to write (CSV)."),
    port: str = PORT_OPTION,
    config: Path = CONFIG_OPTION,
    dt: float = RIG_DT_OPTION,
    excitation: str = typer.Option(
        "override", "--excitation",
        help="override: the paper's run (pre-move, override steps, PD law); prbs or chirp: a "
        "designed one-directional run (a speed loop and a PRBS or sine sweep on it) within "
        "the torque and travel limits."),
    duration: float = typer.Option(None, "--duration",
                                   help="Logged time, s (prbs, chirp: default 2; override: "
                                   "sets --samples)."),
    umax: float = typer.Option(None, "--umax", help="The rig's torque limit, DAC counts: no "
                               "command beyond it (default: the simulated rig's, else 1300)."),
    travel: float = typer.Option(86400.0, "--travel",
                                 help="Counts either side of the start the counters may move "
                                 "(a designed run's cruise speed is chosen to stay within)."),
    premove: int = typer.Option(-448, "--premove", help="Command held before logging, DAC."),
    premove_time: float = typer.Option(10.0, "--premove-time", help="How long, s (0: none)."),
    override: int = typer.Option(448, "--override", help="Command of the first logged steps."),
    override_steps: int = typer.Option(6, "--override-steps", help="How many steps."),
    target: str = typer.Option("9000,3000", "--target", help="PD aim point 'motor,load', counts."),
    gains: str = typer.Option("0.5,3", "--gains",
                              help="PD gains on motor position error and motor difference."),
    samples: int = typer.Option(41, "--samples", help="Logged samples (override)."),
    realtime: bool = REALTIME_OPTION,
    max_overruns: int = OVERRUNS_OPTION,
    timeout: float = TIMEOUT_OPTION,
    retries: int = RETRIES_OPTION,
    force: bool = FORCE_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """An identification test run, the paper's or a designed one; the log feeds 'deadbeat
    identify', and the summary says how well the run knows the belt mode."""
    from ..hardware import EXCITATIONS, MoveInterrupted, test_run

    aim = _parse_target(target)
    pd_gains = _parse_gains(gains)
    if excitation not in EXCITATIONS:
        raise BadInput(f"--excitation must be one of {', '.join(EXCITATIONS)}, got "
                       f"'{excitation}'")
    if samples < 2:
        raise BadInput(f"--samples must be at least 2, got {samples}")
    if duration is not None and not duration > 0:
        raise BadInput(f"--duration must be a positive number of seconds, got {duration}")
    if umax is not None and not umax > 0:
        raise BadInput(f"--umax must be a positive number of DAC counts, got {umax}")
    if not travel > 0:
        raise BadInput(f"--travel must be a positive number of counts, got {travel}")
    if override_steps < 0:
        raise BadInput(f"--override-steps must be 0 or more, got {override_steps}")
    if not premove_time >= 0:
        raise BadInput(f"--premove-time must be 0 or more seconds, got {premove_time}")
    if output.exists() and not force:
        raise FileExistsError(f"{output} exists; pass --force to overwrite it")
    rig = open_rig(port, config=config, dt=dt, timeout=timeout, retries=retries,
                   max_overruns=max_overruns)
    try:
        with rig:
            run = test_run(rig, output, premove=premove, premove_time=premove_time,
                           override=override, override_steps=override_steps, target=aim,
                           gains=pd_gains,
                           samples=samples, force=force, realtime=realtime or None,
                           max_overruns=max_overruns, excitation=excitation,
                           duration=duration, umax=umax, travel=travel)
    except MoveInterrupted as exc:
        _interrupted(exc)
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


@rig_app.command("move")
@cli_errors
def move_cmd(
    target: str = typer.Option(..., "--target", help="Aim point 'motor,load' in counts from "
                               "the start (counters zeroed first)."),
    output: Path = typer.Option(None, "-o", "--output", help="Log every sample to this CSV."),
    model: str = typer.Option(None, "--model",
                              help="Model JSON (e.g. from 'deadbeat identify') or built-in "
                              "name; needed for all but --controller pd."),
    controller: str = typer.Option("pd", "--controller",
                                   help="pd, deadbeat, saturating or shaped."),
    duration: float = typer.Option(10.0, "--duration", help="Longest run, s."),
    port: str = PORT_OPTION,
    config: Path = CONFIG_OPTION,
    dt: float = RIG_DT_OPTION,
    tol: float = typer.Option(25.0, "--tol", help="Settled: position errors within this, counts."),
    umax: float = typer.Option(1300.0, "--umax",
                               help="Saturating controller's command limit, DAC counts."),
    shaper: str = typer.Option("zv", "--shaper", help="Shaper of --controller shaped: zv, zvd, "
                               "ei."),
    gains: str = typer.Option("0.5,3", "--gains",
                              help="PD gains (pd, shaped) on motor position error and difference."),
    horizon: int = typer.Option(None, "--horizon",
                                help="Saturating controller's terminal horizon, samples "
                                "(default: 1.1 belt periods of the model)."),
    mode: str = typer.Option("robust", "--mode",
                             help="Saturating controller's mode: robust or time-optimal."),
    travel: float = typer.Option(86400.0, "--travel",
                                 help="Soft travel limit, counts either side of the start."),
    realtime: bool = REALTIME_OPTION,
    max_overruns: int = OVERRUNS_OPTION,
    timeout: float = TIMEOUT_OPTION,
    retries: int = RETRIES_OPTION,
    force: bool = FORCE_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """A verification move: runs until the error settles or --duration runs out."""
    from ..hardware import CONTROLLERS, MoveInterrupted, move

    aim = _parse_target(target)
    pd_gains = _parse_gains(gains)
    if controller not in CONTROLLERS:
        raise BadInput(f"--controller must be one of {', '.join(CONTROLLERS)}, got "
                       f"'{controller}'")
    if not duration > 0:
        raise BadInput(f"--duration must be positive, got {duration}")
    if not tol > 0:
        raise BadInput(f"--tol must be a positive number of counts, got {tol}")
    if not travel > 0:
        raise BadInput(f"--travel must be a positive number of counts, got {travel}")
    if mode not in ("robust", "time-optimal"):
        raise BadInput(f"--mode must be robust or time-optimal, got '{mode}'")
    if shaper not in ("zv", "zvd", "ei"):
        raise BadInput(f"--shaper must be zv, zvd or ei, got '{shaper}'")
    if horizon is not None and horizon < 1:
        raise BadInput(f"--horizon must be a positive number of samples, got {horizon}")
    if controller != "pd" and model is None:
        raise BadInput(f"--controller {controller} needs --model (identify one from a test "
                       "run: deadbeat rig test-run, then deadbeat identify)")
    m = resolve_model(model) if model is not None else None
    if m is not None and controller != "pd":
        if (m.n, m.m) != (4, 1):
            raise BadInput(f"--model must have 4 states [motor, load, motor_diff, load_diff] and "
                           f"1 input (DAC), got {m.n} states and {m.m} inputs")
        if abs(m.dt - dt) > 1e-9:
            raise BadInput(f"--model's sample time {m.dt:g} s differs from --dt {dt:g} s")
    if output is not None and output.exists() and not force:
        raise FileExistsError(f"{output} exists; pass --force to overwrite it")
    rig = open_rig(port, config=config, dt=dt, timeout=timeout, retries=retries,
                   max_overruns=max_overruns)
    try:
        with rig:
            res = move(rig, m, target=aim, controller=controller, duration=duration, log=output,
                       force=force, tol=tol, umax=umax, shaper=shaper, travel=travel,
                       horizon=horizon, mode=mode, gains=pd_gains,
                       realtime=realtime or None, max_overruns=max_overruns)
    except MoveInterrupted as exc:
        _interrupted(exc)
    data = res.summary()

    def human(con):
        if res.settled_step is not None:
            how = f"settled at step {res.settled_step} ({res.settled_step * dt:.3f} s)"
        elif res.limit_cycle:
            how = "did not settle: sustained oscillation (limit cycle)"
        else:
            how = "did not settle within the duration"
        err = ", ".join(f"{e:+.0f}" for e in res.final_error)
        con.print(f"{controller} move to {aim[0]:g},{aim[1]:g}: {how}; final error {err} counts; "
                  f"peak command {res.peak_command}")
        con.print(f"timing: {_timing_line(data['timing'])}")
        if output is not None:
            con.print(f"log: {output}")

    emit(data, human, as_json)


@rig_app.command("session")
@cli_errors
def session_cmd(
    output: Path = typer.Option(..., "-o", "--output", help="Folder for logs, model, report."),
    port: str = PORT_OPTION,
    config: Path = CONFIG_OPTION,
    dt: float = RIG_DT_OPTION,
    target: str = typer.Option("3000,1000", "--target",
                               help="Verification moves' aim 'motor,load', counts."),
    duration: float = typer.Option(3.0, "--duration", help="Longest verification move, s."),
    umax: float = typer.Option(1300.0, "--umax", help="The rig's real command limit, DAC."),
    realtime: bool = REALTIME_OPTION,
    timeout: float = TIMEOUT_OPTION,
    retries: int = RETRIES_OPTION,
    force: bool = FORCE_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """The whole procedure: test run, identification, gains, verification moves, report."""
    from ..hardware import MoveInterrupted, session

    aim = _parse_target(target)
    if not duration > 0:
        raise BadInput(f"--duration must be positive, got {duration}")
    if not umax > 0:
        raise BadInput(f"--umax must be a positive number of DAC counts, got {umax}")
    rig = open_rig(port, config=config, dt=dt, timeout=timeout, retries=retries)
    try:
        with rig:
            res = session(rig, output, target=aim, duration=duration, umax=umax, force=force,
                          realtime=realtime or None)
    except MoveInterrupted as exc:
        _interrupted(exc)
    data = res.summary()

    def human(con):
        con.print(f"session in {res.out_dir}: belt period {res.belt_period:.3f} s identified "
                  f"from {res.test_run.rows} samples")
        for name, mv in res.moves.items():
            s = "settled" if mv.settled_step is not None else (
                "limit cycle" if mv.limit_cycle else "not settled")
            err = ", ".join(f"{e:+.0f}" for e in mv.final_error)
            con.print(f"  {name:<11} {s:<12} final error {err} counts, peak {mv.peak_command}")
        for note in res.notes:
            con.print(f"  note: {note}")
        con.print(f"report: {res.report}")

    emit(data, human, as_json)


def register(app: typer.Typer) -> None:
    """Add ``rig`` to the ``deadbeat`` command."""
    app.add_typer(rig_app, name="rig")
