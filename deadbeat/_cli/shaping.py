"""``deadbeat shaper``: the input-shaping baseline (ZV, ZVD, EI) for a model's vibration modes."""

from __future__ import annotations

from enum import Enum

import numpy as np
import typer
from rich.console import Console

from ..synthesis import input_shaper, shaped_move
from .common import (
    DT_OPTION,
    JSON_OPTION,
    BadInput,
    cli_errors,
    emit,
    number_table,
    parse_vector,
    resolve_model,
)

__all__ = ["register"]

#: Residual-vibration level of the reported insensitivity band (the usual 5%).
BAND_LEVEL = 0.05


class ShaperKind(str, Enum):
    zv = "zv"
    zvd = "zvd"
    ei = "ei"


@cli_errors
def shaper(
    model: str = typer.Argument(
        ..., help="Model: a discrete-model JSON file, an energy model (.toml) or a built-in name."
    ),
    kind: ShaperKind = typer.Option(ShaperKind.zvd, "--type", help="Shaper: zv, zvd or ei."),
    tolerance: float = typer.Option(
        0.05, "--tolerance", help="EI only: residual vibration allowed at the design frequency."
    ),
    x0: str = typer.Option(
        None, "--x0", help="Also run a shaped rigid-body move from this error (comma-separated)."
    ),
    umax: str = typer.Option(
        None, "--umax", help="Command limit of the move (default: the model's recorded limit)."
    ),
    curve: bool = typer.Option(
        False, "--curve", help="Also give the sensitivity curve: residual vibration against "
        "frequency ratio 0.5 to 1.5 (JSON keys sensitivity.ratios, sensitivity.vibration)."
    ),
    dt: float = DT_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Impulse times and amplitudes of a ZV, ZVD or EI shaper for the model's vibration modes."""
    if umax is not None and x0 is None:
        raise BadInput("--umax is the command limit of the shaped move: it needs --x0")
    m = resolve_model(model, dt)
    s = input_shaper(m, kind=kind.value, tolerance=tolerance)
    at_design = float(s.residual_vibration(s.modes[0].frequency))
    band = s.insensitivity(BAND_LEVEL) if at_design <= BAND_LEVEL + 1e-9 else None
    data = {
        "kind": s.kind,
        "times": s.times,
        "amplitudes": s.amplitudes,
        "duration": s.duration,
        "modes": [
            {"frequency": md.frequency, "damping": md.damping, "period": md.period}
            for md in s.modes
        ],
        "insensitivity_5pct": None if band is None else list(band),
    }
    if curve:
        ratios, vibration = s.sensitivity(np.linspace(0.5, 1.5, 101))
        data["sensitivity"] = {"ratios": ratios, "vibration": vibration}
    move = None
    if x0 is not None:
        e0 = parse_vector(x0, "--x0", m.n)
        if umax is not None:  # its size and sign: shaped_move checks them (as --umax)
            limit = parse_vector(umax, "--umax")
        else:
            limit = m.recorded_limits()
            if limit is None:
                raise BadInput("--umax is required with --x0: the model records no input limit")
        move = shaped_move(m, e0, umax=limit, kind=kind.value)
        data["move"] = {
            "settled_step": move.settled_step,
            "settle_time": move.settle_time,
            "peak_command": move.peak_command,
            "residual": move.residual,
            "unshaped_steps": move.unshaped.shape[0],
            "commands": move.commands,
            "tol": move.tol,
            "holds_start": move.holds_start,
        }

    def human(console: Console) -> None:
        console.print(f"{s.kind.upper()} shaper for {m.name}: duration {s.duration:.6g} s")
        for md in s.modes:
            console.print(f"  mode {md.frequency:.6g} rad/s, damping {md.damping:.4g}, "
                          f"period {md.period:.6g} s")
        console.print(number_table(["impulse", "time (s)", "amplitude"],
                                   [[str(i), t, a] for i, (t, a) in
                                    enumerate(zip(s.times, s.amplitudes, strict=True))]))
        if curve:
            console.print(number_table(["w / w_design", "residual vibration"],
                                       [[r, v] for r, v in zip(ratios[::10], vibration[::10],
                                                               strict=True)]))
        if band is not None:
            console.print(f"  5% insensitivity: {band[0]:.4f} to {band[1]:.4f} of the frequency")
        if move is not None:
            st = ("never settles" if move.settled_step is None
                  else f"settles at step {move.settled_step}")
            console.print(f"  shaped move: {st} (tol {move.tol:.3g}), peak command "
                          f"{move.peak_command:.6g}, residual {move.residual:.3g}")
            if not move.holds_start:
                console.print("  (open loop: the model without its vibration modes does not "
                              "hold the start state, so the move drifts)")

    emit(data, human, as_json)


def register(app: typer.Typer) -> None:
    """Add ``shaper`` to the ``deadbeat`` command."""
    app.command("shaper")(shaper)
