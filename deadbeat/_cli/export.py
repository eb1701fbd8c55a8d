"""``deadbeat export-c``: a controller as generated C for the robot's controller board."""

from __future__ import annotations

import math
import shlex

import typer

from ..synthesis import EXPORT_CONTROLLERS, MODES, SEQUENCE_METHODS, ExportSettings
from .common import (
    DT_OPTION,
    FORCE_OPTION,
    JSON_OPTION,
    BadInput,
    choice,
    cli_errors,
    emit,
    parse_vector,
    renamed_option,
    resolve_model,
)

__all__ = ["register"]

#: export_c's defaults (``deadbeat export-c`` takes its option defaults from them).
_EXPORT = ExportSettings()
_PLANTS = ("linear", "nonlinear")


def _umax(text: str | None, m: int):
    if text is None:
        return None
    if text.strip().lower() in ("none", "inf"):
        return math.inf
    values = parse_vector(text, "--umax")
    if values.size not in (1, m):
        raise BadInput(f"--umax must be one number or {m} (one per input), got {values.size}")
    if any(not math.isfinite(v) or v <= 0 for v in values):
        raise BadInput(f"--umax must be positive numbers, got '{text}'")
    return values if values.size > 1 else float(values[0])


def _mechanical(spec: str, plant: str):
    """The energy model behind ``spec`` for ``--plant nonlinear``."""
    from pathlib import Path

    from ..models import library_path, load_energy_model

    path = Path(spec)
    if not path.exists():
        try:
            path = library_path(spec)
        except ValueError:
            path = Path(spec)
    if path.suffix != ".toml":
        raise BadInput(
            f"--plant {plant} needs an energy model (.toml or a built-in energy model such as "
            f"belt-drive); '{spec}' is a discrete model"
        )
    return load_energy_model(path)


@cli_errors
def export_c_command(
    model: str = typer.Argument(..., help="Model JSON, energy model .toml, or a built-in name."),
    out: str = typer.Option(..., "-o", "--out", help="Folder to write the C files into."),
    controller: str = typer.Option(
        "deadbeat", "--controller",
        help="deadbeat (u = sat(G x)), saturating (the saturation-aware controller, its exact "
        "structured solver in plain C99), sequence (open-loop tables for --x0) or rig (the "
        "rig controller: friction and backlash from a 'deadbeat rig identify' model).",
    ),
    umax: str = typer.Option(
        None, "--umax",
        help="Command limit, one number or one per input, or 'none'; default the model's "
        "recorded limit.",
    ),
    x0: str = typer.Option(
        None, "--x0",
        help="Initial error x(0) - x_target, comma-separated: the sequence's and the example's.",
    ),
    prefix: str = typer.Option(
        _EXPORT.prefix, "--prefix",
        help="C name NAME (NAME_step, NAME.h); sanitized into an identifier.",
    ),
    use_float: bool = typer.Option(
        _EXPORT.use_float, "--float",
        help="float instead of double everywhere (no double-precision FPU).",
    ),
    method: str = typer.Option(
        None, "--method",
        help="Sequence: deadbeat, min-norm, minimax or min-time (default min-time with a "
        "limit, else deadbeat).",
    ),
    steps: int = typer.Option(None, "--steps", help="Sequence horizon for min-norm and minimax."),
    mode: str = typer.Option(
        _EXPORT.mode, "--mode", help="Saturating controller preset: robust or time-optimal."
    ),
    rig: bool = typer.Option(
        None, "--rig/--no-rig",
        help="Write NAME_rig_step (encoder counts in, DAC counts out); default when the "
        "model's states are counts.",
    ),
    target: str = typer.Option(
        None, "--target", help="Default target of the rig step, counts, one per position."
    ),
    aim: str = typer.Option(None, "--aim", hidden=True, help="Old name of --target."),
    plant: str = typer.Option(
        "linear", "--plant",
        help="NAME_plant_step: linear (x+ = A x + B u) or nonlinear (the energy model, for "
        "hardware-in-the-loop tests).",
    ),
    example_steps: int = typer.Option(
        None, "--example-steps",
        help=f"Samples example_main runs (default {_EXPORT.example_steps}).",
    ),
    board: bool = typer.Option(
        False, "--board",
        help="Add the board firmware (board/): the portable C core that speaks the rig "
        "protocol and runs the controller's rig step in the sample interrupt, and a POSIX "
        "host build ('make -C DIR board-host').",
    ),
    dt: float = DT_OPTION,
    force: bool = FORCE_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Write the controller as a self-contained folder of C99 (NAME.c, NAME.h, Makefile, ...)."""
    from ..synthesis import export_c

    choice(controller, "--controller", EXPORT_CONTROLLERS)
    choice(method, "--method", SEQUENCE_METHODS)
    choice(mode, "--mode", MODES)
    choice(plant, "--plant", _PLANTS)
    if steps is not None and steps < 1:
        raise BadInput(f"--steps must be a positive integer, got {steps}")
    if method is not None and controller != "sequence":
        raise BadInput("--method applies to --controller sequence")
    m = resolve_model(model, dt)
    e0 = parse_vector(x0, "--x0", m.n)
    if controller == "sequence" and e0 is None:
        raise BadInput("--controller sequence needs --x0 (the initial error the tables are for)")
    target_v = parse_vector(renamed_option(target, aim, "--target", "--aim"), "--target")
    mech = _mechanical(model, plant) if plant == "nonlinear" else None
    if board:
        from ..hardware import check_board_target

        if controller == "sequence":
            raise BadInput("--board runs a feedback controller in the sample interrupt "
                           "(--controller deadbeat or saturating), not open-loop tables")
        if rig is False:
            raise BadInput("--board runs the controller's rig step (encoder counts in, DAC "
                           "counts out): drop --no-rig")
        rig = True  # the board needs NAME_rig_step; export_c refuses a model without one
        check_board_target(out, force=force)  # before anything is written
    r = export_c(
        m, controller=controller, out_dir=out, prefix=prefix, umax=_umax(umax, m.m), x0=e0,
        use_float=use_float, force=force, method=method, steps=steps, mode=mode, rig=rig,
        target=target_v, mechanical=mech, example_steps=example_steps,
    )
    data = {
        "out_dir": r.out_dir,
        "files": [str(p) for p in r.files],
        "prefix": r.prefix,
        "controller": r.controller,
        "nx": r.nx,
        "nu": r.nu,
        "dt": r.dt,
        "umax": r.umax,
        "use_float": r.use_float,
        "functions": list(r.functions),
        "gain": r.gain,
        "table": r.table,
        "x0": r.x0,
        "rig": r.rig,
        "target": r.target,
        "aim": r.target,  # the old name of "target", kept for scripts that read it
        "dac_range": list(r.dac_range),
        "plant": r.plant,
        "build_command": r.build_command,
        "details": dict(r.details),
    }
    fw = None
    if board:
        from ..hardware import write_board

        fw = write_board(r, m, mode=mode, force=force)
        data["files"] += [str(p) for p in fw.files if str(p) not in data["files"]]
        data["board"] = {"controller_hash": f"{fw.controller_hash:016x}", "name": fw.name,
                         "build_command": fw.build_command, "run_command": fw.run_command}

    def human(con):
        real = "float" if r.use_float else "double"
        con.print(f"wrote {r.controller} controller {r.prefix} for {m.name} to {r.out_dir}/",
                  markup=False, highlight=False)
        con.print(f"  {len(r.files)} files: " + ", ".join(p.name for p in r.files),
                  markup=False, highlight=False)
        lim = "not limited" if r.umax is None else "|u| <= " + ", ".join(
            f"{v:g}" for v in r.umax)
        con.print(f"  {r.prefix}_step: {r.nx} states -> {r.nu} input(s), dt = {r.dt:g} s, "
                  f"{real}, {lim}", markup=False, highlight=False)
        if r.table is not None:
            con.print(f"  sequence: {len(r.table)} steps for x0 = {r.x0.tolist()}",
                      markup=False, highlight=False)
        if r.rig:
            con.print(f"  {r.prefix}_rig_step: {r.nx // 2} encoder counts -> DAC counts "
                      f"{r.dac_range[0]}..{r.dac_range[1]}", markup=False, highlight=False)
        if r.controller == "saturating":
            d = r.details
            con.print(f"  saturating ({d['mode']}): horizons up to {d['max_horizon']}, at most "
                      f"{d['step_iterations'] + d['newton_iterations']} Newton iterations a "
                      "step, no solver sources", markup=False, highlight=False)
        if r.prefix != prefix:
            con.print(f"  prefix sanitized from {prefix!r}", markup=False, highlight=False)
        # one line whatever the terminal's width, so that it can be pasted as printed
        con.print(f"  build: cd {shlex.quote(str(r.out_dir))} && make run", markup=False,
                  highlight=False, soft_wrap=True)
        if fw is not None:
            con.print(f"  board: {fw.build_command}, then {fw.run_command} (controller hash "
                      f"{fw.controller_hash:016x})", markup=False, highlight=False)

    emit(data, human, as_json)


def register(app: typer.Typer) -> None:
    """Add ``export-c`` to the ``deadbeat`` application."""
    app.command("export-c")(export_c_command)
