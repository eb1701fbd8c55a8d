"""``deadbeat derive`` (energy model to discrete model) and ``deadbeat library``."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from ..errors import ModelFileError
from ..models import DiscreteModel, MechanicalModel, library_path, list_library, load_energy_model
from .common import (
    DT_OPTION,
    FORCE_OPTION,
    JSON_OPTION,
    BadInput,
    cli_errors,
    emit,
    matrix_table,
    save_model,
)

__all__ = ["register"]


def _energy_file(spec: str) -> Path:
    path = Path(spec)
    if not path.exists():
        if path.suffix in (".json", ".toml") or "/" in spec:
            raise ModelFileError("no such file", path=spec)
        path = library_path(spec)
    if path.suffix != ".toml":
        raise ModelFileError(
            "is a discrete model; derive needs an energy model (a .toml file or a built-in "
            "energy model such as belt-drive)", path=str(spec),
        )
    return path


def _options(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip() or not value.strip():
            raise BadInput(f"--option must be NAME=CHOICE (for example motor3=base), got '{item}'")
        out[name.strip()] = value.strip()
    return out


def _summary(mech: MechanicalModel, model: DiscreteModel, out: Path | None):
    def human(console: Console) -> None:
        console.print(f"[bold]{mech.name}[/bold]: {mech.description}")
        console.print(f"states {', '.join(model.states)}; inputs {', '.join(model.inputs)}; "
                      f"dt {model.dt:g}" + (f" (time unit {mech.time_scale:g} s)"
                                            if mech.time_scale != 1 else " s"))
        end = ", ".join(f"{k} = {v:g}" for k, v in mech.endpoint.items())
        hold = ", ".join(f"{n} = {v:.6g}" for n, v in zip(model.inputs, mech.holding_input,
                                                             strict=True))
        console.print(f"endpoint {end}; holding input {hold}")
        if mech.options:
            console.print("options " + ", ".join(f"{k} = {v}" for k, v in mech.options.items()))
        console.print(matrix_table("A", model.A, model.states, model.states))
        console.print(matrix_table("B", model.B, model.states, model.inputs))
        # A double integrator's pair at 1 splits by rounding (1e-8 j): show it as real.
        eig = ", ".join(f"{z.real:.4g}{z.imag:+.4g}j" if abs(z.imag) > 1e-6 * abs(z)
                        else f"{z.real:.4g}" for z in model.eigenvalues())
        console.print(f"eigenvalues of A: {eig}")
        if out is not None:
            console.print(f"wrote {out}")

    return human


_MODEL_ARGUMENT = typer.Argument(
    ..., help="Energy model: a .toml file or a built-in name (belt-drive, flexible-arm, "
    "two-link-belt)."
)
_OUTPUT_OPTION = typer.Option(None, "-o", "--output",
                              help="Write the discrete model to this file: JSON, or MATLAB "
                              "A, B, dt when it ends in .mat.")
_MODEL_OPTION = typer.Option(
    [], "--option", help="Choose a model option, NAME=CHOICE (repeatable), e.g. motor3=base."
)


@cli_errors
def derive(
    model: str = _MODEL_ARGUMENT,
    dt: float = DT_OPTION,
    output: Path = _OUTPUT_OPTION,
    force: bool = FORCE_OPTION,
    option: list[str] = _MODEL_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Derive the linear discrete model of an energy model at its endpoint (exact ZOH)."""
    mech = load_energy_model(_energy_file(model), options=_options(option))
    lin = mech.linearize()
    disc = mech.to_discrete(dt)  # errors name the file (and discretization.dt when it is its)
    written = save_model(disc, output, force=force) if output is not None else None
    data = {
        "name": mech.name,
        "states": list(disc.states),
        "inputs": list(disc.inputs),
        "dt": disc.dt,
        "A": disc.A,
        "B": disc.B,
        "Ac": lin.Ac,
        "Bc": lin.Bc,
        "equilibrium_state": mech.equilibrium_state,
        "holding_input": mech.holding_input,
        "time_scale": mech.time_scale,
        "input_scale": mech.input_scale,
        "umax": None if mech.limits is None else mech.limits,
        "options": mech.options,
        "eigenvalues": disc.eigenvalues(),
        "output": written,
    }
    emit(data, _summary(mech, disc, written), as_json)


@cli_errors
def library(as_json: bool = JSON_OPTION) -> None:
    """List the built-in models (use a name wherever a model is asked for)."""
    rows = []
    for entry in list_library():
        if entry.kind == "energy":
            mech = load_energy_model(entry.path)
            rows.append({"name": entry.name, "kind": entry.kind, "path": entry.path,
                         "description": mech.description, "states": list(mech.state_names),
                         "inputs": list(mech.inputs), "dt": mech.default_dt,
                         "options": {k: list(v) for k, v in mech.option_choices.items()},
                         "option_defaults": dict(mech.options)})
        else:
            disc = DiscreteModel.load(entry.path)
            rows.append({"name": entry.name, "kind": entry.kind, "path": entry.path,
                         "description": str(disc.meta.get("description", "")),
                         "states": list(disc.states), "inputs": list(disc.inputs),
                         "dt": disc.dt, "options": {}, "option_defaults": {}})

    def human(console: Console) -> None:
        for r in rows:
            dt_text = f"{r['dt']:g}" if r["dt"] else "-"
            console.print(f"{r['name']:<14} {r['kind']:<9} dt {dt_text:<8} "
                          f"{len(r['states'])} states, {len(r['inputs'])} input(s)",
                          markup=False, highlight=False)
            console.print(f"    {r['description']}", markup=False, highlight=False)
            for k, v in r["options"].items():
                default = r["option_defaults"][k]
                console.print(f"    option {k}: {' | '.join(v)} (default {default})",
                              markup=False, highlight=False)

    emit({"models": rows}, human, as_json)


def register(app: typer.Typer) -> None:
    """Add ``derive`` and ``library`` to the ``deadbeat`` command."""
    app.command("derive")(derive)
    app.command("library")(library)
