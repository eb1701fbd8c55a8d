"""``deadbeat identify LOG.csv``: the least-squares model of a test run, or (with
``--model MODEL.toml --free ...``) the grey-box fit of an energy model's parameters."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import typer
from rich.console import Console

from .._linear import eigenvalue_period
from ..models import (
    GreyBoxResult,
    IdentificationResult,
    IdentificationWarning,
    identify,
    identify_greybox,
)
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
        period = eigenvalue_period(z, dt)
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
            console.print(f"spurious samples repaired: {items}", markup=False, highlight=False,
                          soft_wrap=True)
        if res.unconstrained is not None:
            ratio = np.max(res.residual_rms / res.unconstrained_residual_rms)
            ev = ", ".join(_eig_text(complex(z), model.dt)
                           for z in res.unconstrained.eigenvalues() if z.imag >= 0)
            console.print(
                "A v = v imposed with v = " + ", ".join(f"{x:.6g}" for x in res.eigenvector)
                + f"; residual at most {ratio:.4f} x the unconstrained fit "
                f"(unconstrained eigenvalues: {ev})", markup=False, highlight=False, soft_wrap=True)
        if res.clipped:
            console.print(f"inputs clipped at the actuator limit +-{_numbers(res.umax)} "
                          f"before the fit: {res.clipped} sample(s)", markup=False,
                          highlight=False, soft_wrap=True)
        if res.offset is not None:
            console.print("fitted offset c of x(k+1) = A x(k) + B u(k) + c: "
                          + ", ".join(f"{v:.4g}" for v in res.offset), markup=False,
                          highlight=False, soft_wrap=True)
        _modes(console, res.modes)
        _warnings(console, res.warnings)
        if out is not None:
            console.print(f"wrote {out}", markup=False, highlight=False, soft_wrap=True)

    return human


def _numbers(values) -> str:
    return ", ".join(f"{float(v):g}" for v in values)


def _modes(console: Console, modes) -> None:
    for m in modes:
        console.print(f"oscillatory mode: period {m.period:.5g} s +- {m.period_se:.2g}, "
                      f"damping ratio {m.damping:.4g} +- {m.damping_se:.2g} (standard errors "
                      "from the fit's covariance)", markup=False, highlight=False,
                      soft_wrap=True)


def _warnings(console: Console, notes) -> None:
    for note in notes:
        console.print(f"warning: {note}", markup=False, highlight=False, soft_wrap=True)


def _greybox_summary(log: str, res: GreyBoxResult, out: Path | None):
    def human(console: Console) -> None:
        bb = res.blackbox
        console.print(f"[bold]grey-box fit[/bold] of {', '.join(res.free)} from {log} "
                      f"({res.iterations} evaluations, output error on "
                      f"{', '.join(res.outputs)})", highlight=False, soft_wrap=True)
        console.print(number_table(
            ["parameter", "estimate", "std. error", "file value"],
            [[name, v, se, v0] for name, v, se, v0 in zip(
                res.free, res.estimates, res.standard_errors, res.initial, strict=True)]))
        console.print(matrix_table("correlation", res.correlation, res.free, res.free))
        model = res.physical
        console.print(matrix_table("A (file's states)", model.A, model.states, model.states))
        console.print(matrix_table("B (file's states)", model.B, model.states, model.inputs))
        _modes(console, res.modes)
        rms = ", ".join(f"{n} {g:.4g} (black box {b:.4g})" for n, g, b in zip(
            res.outputs, res.residual_rms, res.blackbox_residual_rms, strict=True))
        console.print(f"free-run residual RMS: {rms}", markup=False, highlight=False,
                      soft_wrap=True)
        bb_modes = ", ".join(f"{m.period:.5g} s +- {m.period_se:.2g}" for m in bb.modes)
        console.print(f"black-box fit of the same data: oscillatory modes {bb_modes or 'none'}",
                      markup=False, highlight=False, soft_wrap=True)
        if res.offsets is not None:
            console.print("fitted input offsets (file units): " + ", ".join(
                _numbers(o) for o in res.offsets), markup=False, highlight=False,
                soft_wrap=True)
        _warnings(console, res.warnings)
        if out is not None:
            console.print(f"wrote {out} (the fitted model in the log's coordinates)",
                          markup=False, highlight=False, soft_wrap=True)

    return human


def _scale_arg(text: str | None) -> dict[str, float] | None:
    if text is None:
        return None
    out: dict[str, float] = {}
    for part in text.split(","):
        if not part.strip():
            raise BadInput(f"--scale must be COLUMN=FACTOR pairs, comma-separated, got '{text}'")
        name, sep, value = part.partition("=")
        try:
            factor = float(value)
        except ValueError:
            factor = math.nan
        if not sep or not name.strip() or not math.isfinite(factor):
            raise BadInput(f"--scale must be COLUMN=FACTOR pairs with finite factors, got "
                           f"'{part.strip()}'")
        out[name.strip()] = factor
    return out


def _options_arg(values: list[str]) -> dict[str, str]:
    out = {}
    for v in values:
        name, sep, choice = v.partition("=")
        if not sep or not name.strip() or not choice.strip():
            raise BadInput(f"--option must be NAME=CHOICE, got '{v}'")
        out[name.strip()] = choice.strip()
    return out


_LOG = typer.Argument(..., help="Test-run log (CSV; docs/log-format.md).")
_INPUTS = typer.Option(None, "--inputs", help="Input columns, comma-separated (default: the "
                       "log's 'inputs' metadata).")
_POSITIONS = typer.Option(None, "--positions", help="Position columns, comma-separated: the "
                          "states are these and their differences p(k) - p(k-1) (default: the "
                          "log's metadata).")
_STATES = typer.Option(None, "--states", help="Or every state as a column, comma-separated.")
_ROBUST = typer.Option(False, "--robust", help="Find spurious samples (from a high-breakdown "
                       "start), report them by row and column, and repair them (grey box: "
                       "leave them out).")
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
_UMAX = typer.Option(None, "--umax", help="Actuator limit, one number or one per input: the "
                     "logged inputs are clipped at +-UMAX before the fit (default: the log's "
                     "'umax').")
_OFFSET = typer.Option(None, "--offset/--no-offset", help="Fit a constant term in every "
                       "equation (Coulomb friction of a one-directional run; default: the "
                       "log's 'offset').")
_MODEL = typer.Option(None, "--model", help="Energy-model file (.toml, or a built-in name such "
                      "as rig-joint) whose parameters --free names: a grey-box fit.")
_FREE = typer.Option(None, "--free", help="Parameters of --model to fit, comma-separated.")
_SCALE = typer.Option(None, "--scale", help="Grey box: COLUMN=FACTOR per log column, the "
                      "factor to the file's unit (file = FACTOR * log), for a file in radians "
                      "and newton-metres; default 1.")
_OPTION = typer.Option([], "--option", help="Grey box: NAME=CHOICE for the file's [options]. "
                       "Repeatable.")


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
    umax: str = _UMAX,
    offset: bool = _OFFSET,
    model: str = _MODEL,
    free: str = _FREE,
    scale: str = _SCALE,
    option: list[str] = _OPTION,
    output: Path = _OUTPUT,
    force: bool = FORCE_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Identify x(k+1) = A x(k) + B u(k) from a test run by least squares (paper eq. 3), or
    fit the --free parameters of an energy model (--model) to it (grey box)."""
    if output is not None and Path(output).exists() and not force:
        raise FileExistsError(f"{output} exists; pass --force to overwrite it")
    limit = None if umax is None else parse_vector(umax, "--umax")
    if (model is None) != (free is None):
        raise BadInput("--model and --free go together: the energy-model file and the "
                       "parameters of it to fit")
    if model is not None:
        for flag, given in (("--states", states), ("--target", target),
                            ("--unit-eigenvalue", unit_eigenvalue or eigenvector)):
            if given:
                raise BadInput(f"{flag} applies to the black-box fit, not to a grey-box fit "
                               "(--model)")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", IdentificationWarning)  # they are in the summary
            gb = identify_greybox(
                log, model, free=free, scale=_scale_arg(scale), robust=robust,
                offset=offset, umax=limit, positions=_names(positions, "--positions"),
                inputs=_names(inputs, "--inputs"), dt=dt, run_column=run_column,
                options=_options_arg(option) or None,
            )
        meta = dict(gb.model.meta)
        meta["physical"] = {"states": list(gb.physical.states), "A": gb.physical.A.tolist(),
                            "B": gb.physical.B.tolist(), "dt": gb.physical.dt}
        written = (save_model(gb.model.replace(meta=meta), output, force=force) if output
                   else None)
        data = gb.summary()
        data["output"] = written
        emit(data, _greybox_summary(str(log), gb, written), as_json)
        return
    if scale is not None or option:
        raise BadInput("--scale and --option apply to a grey-box fit (--model, --free)")
    unit: bool | np.ndarray = unit_eigenvalue
    if eigenvector is not None:
        unit = parse_vector(eigenvector, "--eigenvector")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)  # they are in the summary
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
            umax=limit,
            offset=offset,
        )
    written = save_model(res.model, output, force=force) if output is not None else None
    data = res.summary()
    data["output"] = written
    emit(data, _summary(str(log), res, written), as_json)


def register(app: typer.Typer) -> None:
    """Add ``identify`` to the ``deadbeat`` command."""
    app.command("identify")(identify_command)
