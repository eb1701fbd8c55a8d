"""The built-in model library and the one function that resolves a model argument."""

from __future__ import annotations

import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from ..errors import ModelFileError
from ._types import DiscreteModel

__all__ = ["LibraryEntry", "list_library", "library_path", "load_model"]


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
