"""``deadbeat gains``, ``deadbeat sequence`` and ``deadbeat sweep dt|steps|switch-on``."""

from __future__ import annotations

from enum import Enum
from pathlib import Path

import numpy as np
import typer
from rich.console import Console

from ..synthesis import (
    DEFAULT_MAX_HORIZON,
    MAX_SEQUENCE_STEPS,
    bang_bang_torque,
    bounded_min_norm_sequence,
    deadbeat_gain,
    deadbeat_sequence,
    dt_sweep,
    min_norm_sequence,
    min_time_sequence,
    minimax_sequence,
    steps_sweep,
    switch_on_sweep,
)
from .common import (
    CSV_OPTION,
    DT_OPTION,
    FORCE_OPTION,
    JSON_OPTION,
    TRAJECTORY_OPTION,
    BadInput,
    at_most,
    cli_errors,
    emit,
    fmt_number,
    number_table,
    parse_vector,
    progress,
    renamed_option,
    resolve_model,
    trajectory_json,
    write_trajectory_csv,
)

__all__ = ["register", "MAX_SWEEP_POINTS"]

#: Most values one sweep evaluates (a figure's worth; each is a sequence solved).
MAX_SWEEP_POINTS = 1000
_SEQ = f"the longest sequence, {MAX_SEQUENCE_STEPS} steps"


class GainMethod(str, Enum):
    default = "default"
    paper = "paper"


class SequenceMethod(str, Enum):
    deadbeat = "deadbeat"
    min_norm = "min-norm"
    minimax = "minimax"
    min_time = "min-time"
    bounded_min_norm = "bounded-min-norm"


_MODEL = typer.Argument(
    ..., help="Model: a discrete-model JSON file, an energy model (.toml) or a built-in name "
    "(experiment, flexible-arm, belt-drive, two-link-belt)."
)
_SWEEP_MODEL = typer.Argument(
    ..., help="A model with continuous dynamics to re-discretize: an energy model (.toml) or a "
    "built-in energy model (flexible-arm, belt-drive, two-link-belt)."
)
_X0 = typer.Option(..., "--x0", help="Initial state (the error x - x_target), comma-separated.")


def _fmt(v: float) -> str:
    return fmt_number(v)


def _vec(values) -> str:
    return " ".join(fmt_number(v) for v in np.ravel(values))


def _eig_text(z: complex) -> str:
    return f"{z.real:.3g}{z.imag:+.3g}j" if abs(z.imag) > 0 else f"{z.real:.3g}"


def _model_umax(model, text: str | None, method: str) -> np.ndarray | None:
    if text is not None:  # its size and sign are checked where it is used (as --umax)
        return parse_vector(text, "--umax")
    recorded = model.recorded_limits()
    if recorded is not None:
        return recorded
    if method in ("min-time", "bounded-min-norm"):
        raise BadInput(f"--umax is required for --method {method} (the model records no "
                       "input limit)")
    return None


# ----------------------------------------------------------------------------- gains
@cli_errors
def gains(
    model: str = _MODEL,
    method: GainMethod = typer.Option(
        GainMethod.default, "--method",
        help="default: controllability staircase (any A); paper: eq. (5)-(6) with inverse "
        "powers of A (needs A invertible).",
    ),
    dt: float = DT_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Deadbeat state feedback u = G e (python-control: K = -G)."""
    m = resolve_model(model, dt)
    dg = deadbeat_gain(m.A, m.B, method=method.value)
    data = {
        "model": m.name,
        "states": list(m.states),
        "inputs": list(m.inputs),
        "dt": m.dt,
        "method": dg.method,
        "G": dg.G,
        "K": dg.K,
        "index": dg.index,
        "controllability_indices": list(dg.controllability_indices),
        "closed_loop_eigenvalues": dg.closed_loop_eigenvalues,
        "nilpotency_residual": dg.nilpotency_residual,
    }

    def human(console: Console) -> None:
        console.print(f"[bold]{m.name}[/bold]: deadbeat gain u = G e ({dg.method} method), "
                      f"dt {m.dt:g}")
        console.print(number_table(["", *m.states],
                                   [[name, *row] for name, row in zip(m.inputs, dg.G,
                                                                      strict=True)]))
        console.print(f"error gone in {dg.index} steps (controllability indices "
                      f"{', '.join(map(str, dg.controllability_indices))}); "
                      f"nilpotency residual {dg.nilpotency_residual:.2e}")
        console.print("closed-loop eigenvalues (ideally 0): "
                      + ", ".join(_eig_text(z) for z in dg.closed_loop_eigenvalues),
                      markup=False, highlight=False)

    emit(data, human, as_json)


# ----------------------------------------------------------------------------- sequence
@cli_errors
def sequence(
    model: str = _MODEL,
    x0: str = _X0,
    method: SequenceMethod = typer.Option(
        ..., "--method", help="deadbeat (fewest steps), min-norm (eq. 9), minimax (LP), "
        "min-time (fewest steps within --umax), bounded-min-norm (QP within --umax).",
    ),
    target: str = typer.Option(None, "--target",
                               help="Required final state x(N), comma-separated (default 0)."),
    steps: int = typer.Option(None, "--steps", help="Number of steps N (min-norm, minimax, "
                              f"bounded-min-norm), at most {MAX_SEQUENCE_STEPS}."),
    umax: str = typer.Option(None, "--umax", help="Input limit(s), one number or one per "
                             "input (default: the model's recorded limit)."),
    max_horizon: int = typer.Option(None, "--max-horizon", help="Largest N min-time tries "
                                    f"(default {DEFAULT_MAX_HORIZON}, at most "
                                    f"{MAX_SEQUENCE_STEPS})."),
    max_steps: int = typer.Option(None, "--max-steps", hidden=True,
                                  help="Old name of --max-horizon."),
    dt: float = DT_OPTION,
    csv: Path = CSV_OPTION,
    trajectory: bool = TRAJECTORY_OPTION,
    force: bool = FORCE_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Open-loop N-step control sequence that takes x0 to the target."""
    if csv is not None and Path(csv).exists() and not force:
        raise FileExistsError(f"{csv} exists; pass --force to overwrite it")
    at_most(steps, "--steps", MAX_SEQUENCE_STEPS, _SEQ)
    max_horizon = renamed_option(max_horizon, max_steps, "--max-horizon", "--max-steps")
    max_horizon = DEFAULT_MAX_HORIZON if max_horizon is None else max_horizon
    at_most(max_horizon, "--max-horizon", MAX_SEQUENCE_STEPS, _SEQ)
    m = resolve_model(model, dt)
    x = parse_vector(x0, "--x0", m.n)
    tgt = parse_vector(target, "--target", m.n)
    name = method.value
    needs_steps = name in ("min-norm", "minimax", "bounded-min-norm")
    if needs_steps and steps is None:
        raise BadInput(f"--method {name} needs --steps N")
    if not needs_steps and steps is not None:
        raise BadInput(f"--steps does not apply to --method {name} (it finds the number of "
                       "steps itself)")
    if name in ("deadbeat", "min-norm") and umax is not None:
        raise BadInput(f"--umax does not apply to --method {name} (it takes no input limit; "
                       "use minimax, min-time or bounded-min-norm)")
    bound = _model_umax(m, umax, name) if name not in ("min-norm", "deadbeat") else None
    if name == "deadbeat":
        seq = deadbeat_sequence(m, x, target=tgt)
    elif name == "min-norm":
        seq = min_norm_sequence(m, x, steps=steps, target=tgt)
    elif name == "minimax":
        seq = minimax_sequence(m, x, steps=steps, umax=bound, target=tgt)
    elif name == "min-time":
        seq = min_time_sequence(m, x, umax=bound, target=tgt, max_horizon=max_horizon)
    else:
        seq = bounded_min_norm_sequence(m, x, steps=steps, umax=bound, target=tgt)
    data = {
        "model": m.name,
        "method": seq.method,
        "status": seq.status,
        "steps": seq.steps,
        "dt": seq.dt,
        "duration": seq.duration,
        "U": seq.U,
        "max_abs_u": seq.max_abs_u,
        "peak": seq.peak,
        "umax": seq.umax,
        "peak_ratio": seq.peak_ratio,
        "final_error": seq.final_error,
        "final_error_norm": seq.final_error_norm,
        "inputs": list(m.inputs),
    }
    if csv is not None or trajectory:
        states = m.simulate(x, seq.U)  # open loop from x0, in error coordinates (x - target)
        if tgt is not None:
            states = states - tgt
        if trajectory:
            data["trajectory"] = trajectory_json(states, seq.U, m.dt)
        if csv is not None:
            data["csv"] = write_trajectory_csv(
                csv, [(states, seq.U)], dt=m.dt, state_names=m.states, input_names=m.inputs,
                force=force, meta={"procedure": "sequence", "model": m.name,
                                   "method": seq.method, "status": seq.status,
                                   "coordinates": "error x - x_target"})

    def human(console: Console) -> None:
        console.print(f"[bold]{m.name}[/bold]: {seq.method} sequence, {seq.steps} steps of "
                      f"{seq.dt:g} ({seq.duration:g} in all)")
        console.print(number_table(["k", *m.inputs],
                                   [[str(k), *row] for k, row in enumerate(seq.U)]))
        peak = f"peak |u| {seq.peak:.6g}"
        if seq.umax is not None:
            peak += f" ({seq.peak_ratio:.4g} x umax {', '.join(_fmt(v) for v in seq.umax)})"
        console.print(peak)
        console.print(f"final error (simulated) {seq.final_error_norm:.3g}")
        if seq.status != "ok":
            console.print(f"[yellow]status {seq.status}[/yellow]: no sequence of {seq.steps} "
                          "steps stays within umax; this is the smallest peak possible")
        if csv is not None:
            console.print(f"trajectory: {data['csv']}", markup=False, highlight=False)

    emit(data, human, as_json)


# ----------------------------------------------------------------------------- sweeps
sweep_app = typer.Typer(
    help="The paper's desaturation studies: peak control against the sample time, the number "
    "of steps, or the controller's switch-on time.",
    no_args_is_help=True,
)


def _values(listed: str | None, start: float | None, stop: float | None, count: int,
            name: str) -> np.ndarray:
    if listed is not None:
        if start is not None or stop is not None:
            raise BadInput(f"give either --{name} or --from/--to, not both")
        values = parse_vector(listed, f"--{name}")
        at_most(values.size, f"the number of --{name}", MAX_SWEEP_POINTS, "MAX_SWEEP_POINTS")
        return values
    if start is None or stop is None:
        raise BadInput(f"give --{name} (comma-separated) or --from and --to")
    if count < 1:
        raise BadInput(f"--count must be at least 1, got {count}")
    at_most(count, "--count", MAX_SWEEP_POINTS, "MAX_SWEEP_POINTS")
    return np.linspace(start, stop, count)


_FROM = typer.Option(None, "--from", help="First value of an evenly spaced range.")
_TO = typer.Option(None, "--to", help="Last value of an evenly spaced range.")
_COUNT = typer.Option(14, "--count", help="Number of values from --from to --to (at most "
                      f"{MAX_SWEEP_POINTS}).")
_STEPS_N = typer.Option(None, "--steps", help="Use N-step minimum-norm sequences instead of "
                        f"the deadbeat sequence (N at most {MAX_SEQUENCE_STEPS}).")


def _table(console: Console, title: str, header: list[str], rows: list[list[str]]) -> None:
    console.print(number_table(header, rows, title=title))


@sweep_app.command("dt")
@cli_errors
def sweep_dt(
    model: str = _SWEEP_MODEL,
    x0: str = _X0,
    dts: str = typer.Option(None, "--dts", help="Sample times, comma-separated (model time "
                            "unit)."),
    start: float = _FROM,
    stop: float = _TO,
    count: int = _COUNT,
    steps: int = _STEPS_N,
    as_json: bool = JSON_OPTION,
) -> None:
    """Peak control of the deadbeat sequence as a function of the sample time."""
    at_most(steps, "--steps", MAX_SEQUENCE_STEPS, _SEQ)
    values = _values(dts, start, stop, count, "dts")
    x = parse_vector(x0, "--x0")
    with progress("sweep over dt", total=values.size, quiet=as_json) as bar:
        s = dt_sweep(model, x, values, steps=steps, progress=bar.callback)
    rows = s.rows()
    data = {"rows": rows, "steps": s.steps, "periods": list(s.periods), "best_dt": s.best_dt,
            "min_peak": s.min_peak}

    def human(console: Console) -> None:
        period = s.periods[0] if s.periods else None
        _table(console, f"{s.steps}-step sequence, peak against dt"
               + (f" (period {period:.4g})" if period else ""),
               ["dt", "dt/period", "peak |u|", "U"],
               [[_fmt(r["dt"]),
                 _fmt(r["dt_over_period"]), _fmt(r["peak"]), _vec(r["U"])]
                for r in rows])
        console.print(f"smallest peak {s.min_peak:.4g} at dt {s.best_dt:.4g}")

    emit(data, human, as_json)


@sweep_app.command("steps")
@cli_errors
def sweep_steps(
    model: str = _SWEEP_MODEL,
    x0: str = _X0,
    steps: str = typer.Option("4,5,6,7,8,9", "--steps", help="Numbers of steps, "
                              "comma-separated."),
    level: float = typer.Option(..., "--level", help="Peak control to tune every N to."),
    dt_min: float = typer.Option(..., "--dt-min", help="Smallest sample time searched (the "
                                 "peak there must exceed --level)."),
    dt_max: float = typer.Option(..., "--dt-max", help="Largest sample time searched."),
    grid: int = typer.Option(200, "--grid", help="Points of the scan before the root find "
                             f"(at most {MAX_SWEEP_POINTS})."),
    as_json: bool = JSON_OPTION,
) -> None:
    """For each N, the sample time at which the N-step minimum-norm peak equals --level."""
    ns = parse_vector(steps, "--steps")
    if np.any(ns != np.round(ns)) or np.any(ns < 1) or np.any(ns > MAX_SEQUENCE_STEPS):
        raise BadInput(f"--steps must be whole numbers of steps in 1..{MAX_SEQUENCE_STEPS} "
                       f"({_SEQ}), got '{steps}'")
    at_most(ns.size, "the number of --steps", MAX_SWEEP_POINTS, "MAX_SWEEP_POINTS")
    at_most(grid, "--grid", MAX_SWEEP_POINTS, "MAX_SWEEP_POINTS")
    x = parse_vector(x0, "--x0")
    with progress("sweep over the number of steps", total=ns.size, quiet=as_json) as bar:
        s = steps_sweep(model, x, [int(n) for n in ns], level=level,
                        dt_range=(dt_min, dt_max), grid=grid, progress=bar.callback)
    rows = s.rows()
    data = {"rows": rows, "level": s.level, "spread": s.spread}

    def human(console: Console) -> None:
        _table(console, f"minimum-norm sequences tuned to peak {level:g}",
               ["N", "dt", "N dt", "peak |u|"],
               [[str(r["steps"]), _fmt(r["dt"]), _fmt(r["total"]), _fmt(r["peak"])]
                for r in rows])
        console.print(f"total time spread {100 * s.spread:.1f}%")

    emit(data, human, as_json)


@sweep_app.command("switch-on")
@cli_errors
def sweep_switch_on(
    model: str = _SWEEP_MODEL,
    distance: float = typer.Option(..., "--distance", help="Rigid-body angle of the "
                                   "bang-bang move (model units)."),
    duration: float = typer.Option(..., "--duration", help="Duration of the bang-bang move "
                                   "(model time unit)."),
    inertia: float = typer.Option(1.0, "--inertia", help="Rigid-body inertia in model units, "
                                  "theta'' = u / inertia (flexible-arm: 1.1)."),
    switch_time: float = typer.Option(None, "--switch-time", help="When the torque reverses "
                                      "(default half the duration)."),
    times: str = typer.Option(None, "--times", help="Switch-on times, comma-separated."),
    start: float = _FROM,
    stop: float = _TO,
    count: int = _COUNT,
    dt: float = typer.Option(..., "--dt", help="Sample time of the terminal controller."),
    x_start: str = typer.Option(None, "--x-start", help="State at time 0 (default at rest "
                                "--distance before the endpoint)."),
    steps: int = _STEPS_N,
    as_json: bool = JSON_OPTION,
) -> None:
    """Peak terminal control as a function of when the terminal controller starts."""
    at_most(steps, "--steps", MAX_SEQUENCE_STEPS, _SEQ)
    values = _values(times, start, stop, count, "times")
    bb = bang_bang_torque(distance, duration, inertia=inertia, switch_time=switch_time)
    xs = parse_vector(x_start, "--x-start")
    with progress("sweep over the switch-on time", total=values.size, quiet=as_json) as bar:
        s = switch_on_sweep(model, bb, values, dt=dt, x_start=xs, steps=steps,
                            progress=bar.callback)
    rows = s.rows()
    data = {"rows": rows, "level": bb.level, "switch_time": bb.switch_time,
            "duration": bb.duration, "dt": s.dt}

    def human(console: Console) -> None:
        console.print(f"bang-bang torque {bb.level:.4g} until {bb.switch_time:g}, "
                      f"{-bb.level:.4g} until {bb.duration:g}, then 0")
        _table(console, "peak terminal control against switch-on time",
               ["t_on", "peak |u|", "error at t_on"],
               [[_fmt(r["t_on"]), _fmt(r["peak"]), _vec(r["error"])]
                for r in rows])

    emit(data, human, as_json)


def register(app: typer.Typer) -> None:
    """Add ``gains``, ``sequence`` and ``sweep`` to the ``deadbeat`` command."""
    app.command("gains")(gains)
    app.command("sequence")(sequence)
    app.add_typer(sweep_app, name="sweep")
