"""The built-in model library and the functions that resolve a model argument.

:func:`load_model` resolves it to a discrete model; :func:`continuous_model` to the
continuous model behind it (a study that re-discretizes at many sample times needs one).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from ..errors import ModelError, ModelFileError
from ._types import ContinuousModel, DiscreteModel

__all__ = ["LibraryEntry", "list_library", "library_path", "load_model", "continuous_model"]


@dataclass(frozen=True)
class LibraryEntry:
    """One built-in model: ``name`` (what you type), ``path``, ``kind`` (energy or discrete)."""

    name: str
    path: Path
    kind: str


def _library_dir() -> Path:
    return Path(str(resources.files("deadbeat.models") / "library"))


def list_library() -> list[LibraryEntry]:
    """The built-in models, sorted by name (``flexible_arm.toml`` is named ``flexible-arm``)."""
    entries = []
    for path in sorted(_library_dir().iterdir()):
        if path.suffix == ".toml":
            kind = "energy"
        elif path.suffix == ".json":
            kind = "discrete"
        else:
            continue
        entries.append(LibraryEntry(path.stem.replace("_", "-"), path, kind))
    return entries


def library_path(name: str) -> Path:
    """The file of the built-in model ``name``.

    Raises
    ------
    ModelFileError
        No such model; the message lists the ones there are.
    """
    for entry in list_library():
        if entry.name == name or entry.path.stem == name:
            return entry.path
    names = ", ".join(e.name for e in list_library())
    raise ModelFileError(f"no model file or built-in model named '{name}' (built-in: {names})")


def load_model(spec: str | os.PathLike, *, dt: float | None = None) -> DiscreteModel:
    """Resolve a model argument to a :class:`DiscreteModel`.

    Parameters
    ----------
    spec : str or path-like
        A discrete-model JSON file, an energy-model TOML file (derived,
        linearized at its endpoint and discretized on the fly), or the name of
        a built-in model (``experiment``, ``belt-drive``, ...).
    dt : float, optional
        Sample time for an energy model (default: the file's
        ``[discretization] dt``). A discrete model keeps its own ``dt``;
        asking for another is an error.

    Raises
    ------
    ModelFileError
        No such file or built-in name (the message lists the built-in ones), a
        file that is malformed (the message names the file and the field), or
        ``dt`` given for a discrete model.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> load_model("experiment").dt
    0.005
    """
    path = Path(spec)
    if not path.exists():
        if path.suffix in (".json", ".toml") or os.sep in str(spec):
            raise ModelFileError("no such file", path=str(spec))
        path = library_path(str(spec))
    if path.suffix == ".toml":
        from ._energy import load_energy_model

        mech = load_energy_model(path)
        return mech.to_discrete(dt)
    model = DiscreteModel.load(path)
    if dt is not None and abs(float(dt) - model.dt) > 1e-12 * model.dt:
        raise ModelFileError(
            f"is a discrete model with dt = {model.dt}; --dt {dt} needs an energy model (.toml)",
            path=str(path), field="dt",
        )
    return model


def continuous_model(model) -> ContinuousModel:
    """The continuous model behind ``model`` (to re-discretize it at any sample time).

    Parameters
    ----------
    model : ContinuousModel, MechanicalModel, DiscreteModel, str or path
        A discrete model must carry ``meta['continuous']`` (every model derived
        from an energy file does); a string is resolved like any model argument.

    Raises
    ------
    ModelError
        The model is discrete only (identified, like ``experiment``).

    Examples
    --------
    >>> from deadbeat.models import continuous_model
    >>> continuous_model("flexible-arm").n
    4
    """
    from ._energy import load_energy_model

    if isinstance(model, ContinuousModel):
        return model
    if hasattr(model, "linearize"):
        return model.linearize()
    source = None
    if isinstance(model, (str, os.PathLike)):
        source = str(model)
        if Path(model).suffix == ".toml" and Path(model).is_file():
            # an energy model needs no sample time of its own to be swept over them
            return load_energy_model(model).linearize()
        model = load_model(model)
    if isinstance(model, DiscreteModel):
        cont = model.meta.get("continuous")
        if not cont or "Ac" not in cont or "Bc" not in cont:
            name = source or model.name
            raise ModelError(
                f"'{name}' is a discrete model without its continuous matrices: a sweep over "
                "the sample time needs an energy model (.toml) or a continuous model"
            )
        meta = {k: v for k, v in model.meta.items() if k not in ("continuous", "discretization")}
        return ContinuousModel(cont["Ac"], cont["Bc"], model.states, model.inputs, meta)
    raise ModelError(
        f"expected a continuous, mechanical or discrete model or a model file, got "
        f"{type(model).__name__}"
    )
