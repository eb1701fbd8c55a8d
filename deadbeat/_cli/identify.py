"""``deadbeat identify LOG.csv``: the least-squares model of a test run."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import typer
from rich.console import Console

from ..models import IdentificationResult, identify
from .common import (
    FORCE_OPTION,
    JSON_OPTION,
    BadInput,
    cli_errors,
    emit,
    matrix_table,
    number_table,
    parse_vector,
    save_model,
)

__all__ = ["register"]


def _names(text: str | None, option: str) -> list[str] | None:
    if text is None:
        return None
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise BadInput(f"{option} must name columns, comma-separated, got '{text}'")
    return names


def _target(text: str | None):
    if text is None:
        return None
    if text.strip() == "log":
        return "log"
    return parse_vector(text, "--target")


def _eig_text(z: complex, dt: float) -> str:
    if abs(z.imag) <= 1e-9 * max(abs(z), 1e-300):
        return f"{z.real:.6g}"
    text = f"{z.real:.6g}{z.imag:+.6g}j"
    if z.imag > 0:
        period = 2 * math.pi * dt / abs(np.angle(z))
        text += f" (|z| {abs(z):.4g}, period {period:.4g} s)"
    return text


def _summary(log: str, res: IdentificationResult, out: Path | None):
    model = res.model

    def human(console: Console) -> None:
        console.print(f"[bold]identified[/bold] from {log}: {res.samples} transitions in "
                      f"{res.runs} run(s), dt {model.dt:g} s, "
                      f"{'error' if res.target is not None else 'absolute'} coordinates",
                      highlight=False, soft_wrap=True)
        if "state_definition" in model.meta:
            console.print(f"states: {model.meta['state_definition']}", markup=False,
                          highlight=False, soft_wrap=True)
        console.print(matrix_table("A", model.A, model.states, model.states))
        console.print(matrix_table("B", model.B, model.states, model.inputs))
        eig = [_eig_text(complex(z), model.dt) for z in res.eigenvalues if z.imag >= 0]
        console.print("eigenvalues of A: " + ", ".join(eig), highlight=False, soft_wrap=True)
        console.print(number_table(
            ["state", "one-step residual RMS", "free-run NRMS error"],
            [[name, r, f] for name, r, f in zip(model.states, res.residual_rms, res.fit,
                                                strict=True)]))
        exc = ", ".join(f"{n} {100 * e:.3g}%" for n, e in zip(model.inputs, res.excitation,
                                                              strict=True))
        console.print(f"regressor rank {res.rank} of {len(res.singular_values)}, condition "
                      f"{res.condition:.4g} column-scaled ({res.condition_unscaled:.4g} raw); "
                      f"input variation not explained by the state: {exc}", highlight=False,
                      soft_wrap=True)
        if res.outliers:
            items = ", ".join(f"row {c.row} ({c.column} off by {c.error:.4g})"
                              for c in res.spurious)
            console.print(f"spurious samples skipped: {items}", markup=False, highlight=False,
                          soft_wrap=True)
        if res.unconstrained is not None:
            ratio = np.max(res.residual_rms / res.unconstrained_residual_rms)
            ev = ", ".join(_eig_text(complex(z), model.dt)
                           for z in res.unconstrained.eigenvalues() if z.imag >= 0)
            console.print(
                "A v = v imposed with v = " + ", ".join(f"{x:.6g}" for x in res.eigenvector)
                + f"; residual at most {ratio:.4f} x the unconstrained fit "
                f"(unconstrained eigenvalues: {ev})", markup=False, highlight=False, soft_wrap=True)
        if out is not None:
            console.print(f"wrote {out}", markup=False, highlight=False, soft_wrap=True)

    return human


_LOG = typer.Argument(..., help="Test-run log (CSV; docs/log-format.md).")
_INPUTS = typer.Option(None, "--inputs", help="Input columns, comma-separated (default: the "
                       "log's 'inputs' metadata).")
_POSITIONS = typer.Option(None, "--positions", help="Position columns, comma-separated: the "
                          "states are these and their differences p(k) - p(k-1) (default: the "
                          "log's metadata).")
_STATES = typer.Option(None, "--states", help="Or every state as a column, comma-separated.")
_ROBUST = typer.Option(False, "--robust", help="Find spurious samples, report their rows and "
                       "skip them.")
_RUN_COLUMN = typer.Option(None, "--run-column", help="Column numbering the runs stacked in "
                           "the log; no transition crosses a run boundary.")
_UNIT = typer.Option(False, "--unit-eigenvalue", help="Impose the rigid-body eigenvalue: A v = "
                     "v exactly, v derived from the plain fit (constant positions).")
_EIGVEC = typer.Option(None, "--eigenvector", help="The v of A v = v, comma-separated (implies "
                       "--unit-eigenvalue).")
_TARGET = typer.Option(None, "--target", help="Aim point subtracted before identifying (error "
                       "coordinates): numbers per position or per state, or 'log' for the "
                       "log's target.")
_DT = typer.Option(None, "--dt", help="Sample time in s (default: the log's 'dt').")
_OUTPUT = typer.Option(None, "-o", "--output", help="Write the model to this file: JSON, or "
                       "MATLAB A, B, dt when it ends in .mat.")


@cli_errors
def identify_command(
    log: Path = _LOG,
    inputs: str = _INPUTS,
    positions: str = _POSITIONS,
    states: str = _STATES,
    robust: bool = _ROBUST,
    run_column: str = _RUN_COLUMN,
    unit_eigenvalue: bool = _UNIT,
    eigenvector: str = _EIGVEC,
    target: str = _TARGET,
    dt: float = _DT,
    output: Path = _OUTPUT,
    force: bool = FORCE_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Identify x(k+1) = A x(k) + B u(k) from a test run by least squares (paper eq. 3)."""
    if output is not None and Path(output).exists() and not force:
        raise FileExistsError(f"{output} exists; pass --force to overwrite it")
    unit: bool | np.ndarray = unit_eigenvalue
    if eigenvector is not None:
        unit = parse_vector(eigenvector, "--eigenvector")
    res = identify(
        log,
        inputs=_names(inputs, "--inputs"),
        positions=_names(positions, "--positions"),
        states=_names(states, "--states"),
        dt=dt,
        run_column=run_column,
        target=_target(target),
        robust=robust,
        unit_eigenvalue=unit,
    )
    written = save_model(res.model, output, force=force) if output is not None else None
    data = res.summary()
    data["output"] = written
    emit(data, _summary(str(log), res, written), as_json)


def register(app: typer.Typer) -> None:
    """Add ``identify`` to the ``deadbeat`` command."""
    app.command("identify")(identify_command)
