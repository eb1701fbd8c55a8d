"""Core model types: a continuous linear model and its exact discretization."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg

from .._files import write_atomic
from ..errors import ModelError, ModelFileError

__all__ = ["ContinuousModel", "DiscreteModel", "DISCRETE_MODEL_FORMAT"]

#: The ``format`` tag of a discrete-model JSON file.
DISCRETE_MODEL_FORMAT = "deadbeat.discrete-model/1"


def _matrix(name: str, value: Any, rows: int | None = None, cols: int | None = None) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ModelError(f"{name} must be a matrix of numbers (a list of equal-length rows), "
                         f"got {value!r:.80}") from None
    if arr.ndim == 1 and cols == 1:
        arr = arr.reshape(-1, 1)
    if arr.ndim != 2:
        raise ModelError(f"{name} must be a matrix (a list of rows), got {arr.ndim} dimension(s)")
    if rows is not None and arr.shape[0] != rows:
        raise ModelError(f"{name} must have {rows} rows, got {arr.shape[0]}")
    if cols is not None and arr.shape[1] != cols:
        raise ModelError(f"{name} must have {cols} columns, got {arr.shape[1]}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ModelError(f"{name} must be finite, got {arr[tuple(bad)]} at [{bad[0]}, {bad[1]}]")
    arr.setflags(write=False)
    return arr


def _names(kind: str, names: Sequence[str] | None, count: int, prefix: str) -> tuple[str, ...]:
    if names is None:
        return tuple(f"{prefix}{i + 1}" for i in range(count))
    names = tuple(str(n) for n in names)
    if len(names) != count:
        raise ModelError(f"{kind} must name {count} entries, got {len(names)}: {list(names)}")
    if len(set(names)) != len(names):
        raise ModelError(f"{kind} must be distinct, got {list(names)}")
    return names


def _check_square(A: np.ndarray, name: str) -> int:
    if A.shape[0] != A.shape[1]:
        raise ModelError(f"{name} must be square, got {A.shape[0]}x{A.shape[1]}")
    if A.shape[0] == 0:
        raise ModelError(f"{name} must have at least one state")
    return A.shape[0]


@dataclass(frozen=True, eq=False)
class ContinuousModel:
    """A linear continuous-time model ``dx/dt = Ac x + Bc u``.

    Usually the linearization of a :class:`MechanicalModel` at its endpoint, in
    deviation coordinates ``x - x*``, ``u - u*`` (``meta`` records ``x*`` and
    ``u*`` where they are not zero).

    Parameters
    ----------
    Ac : (n, n) array_like
    Bc : (n, m) array_like
    states, inputs : sequence of str, optional
        Names; default ``x1..xn`` and ``u1..um``.
    meta : mapping, optional
        Free-form provenance (model name, endpoint, units, time scale).

    Examples
    --------
    >>> from deadbeat.models import ContinuousModel
    >>> m = ContinuousModel([[0, 1], [0, 0]], [[0], [1]])   # double integrator
    >>> d = m.discretize(0.1)
    >>> d.B.ravel().round(6).tolist()
    [0.005, 0.1]
    """

    Ac: np.ndarray
    Bc: np.ndarray
    states: tuple[str, ...] = ()
    inputs: tuple[str, ...] = ()
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        Ac = _matrix("Ac", self.Ac)
        n = _check_square(Ac, "Ac")
        Bc = _matrix("Bc", self.Bc, rows=n, cols=None if np.ndim(self.Bc) == 2 else 1)
        object.__setattr__(self, "Ac", Ac)
        object.__setattr__(self, "Bc", Bc)
        object.__setattr__(self, "states", _names("states", self.states or None, n, "x"))
        object.__setattr__(self, "inputs", _names("inputs", self.inputs or None, Bc.shape[1], "u"))
        object.__setattr__(self, "meta", dict(self.meta))

    @property
    def n(self) -> int:
        """Number of states."""
        return self.Ac.shape[0]

    @property
    def m(self) -> int:
        """Number of inputs."""
        return self.Bc.shape[1]

    def eigenvalues(self) -> np.ndarray:
        """Eigenvalues of ``Ac``."""
        return np.linalg.eigvals(self.Ac)

    def discretize(self, dt: float) -> DiscreteModel:
        """Exact zero-order-hold discretization at sample time ``dt``.

        ``expm([[Ac, Bc], [0, 0]] dt) = [[A, B], [0, I]]``: the input is held
        constant over each sample, and no series is truncated.

        Raises
        ------
        ModelError
            ``dt`` is not a positive finite number.
        """
        dt = _check_dt(dt)
        n, m = self.n, self.m
        aug = np.zeros((n + m, n + m))
        aug[:n, :n] = self.Ac
        aug[:n, n:] = self.Bc
        phi = scipy.linalg.expm(aug * dt)
        meta = dict(self.meta)
        meta["continuous"] = {"Ac": self.Ac.tolist(), "Bc": self.Bc.tolist()}
        meta["discretization"] = "zero-order hold (matrix exponential)"
        return DiscreteModel(phi[:n, :n], phi[:n, n:], dt, self.states, self.inputs, meta)


def _check_dt(dt: Any) -> float:
    try:
        value = float(dt)
    except (TypeError, ValueError):
        raise ModelError(f"dt must be a number of seconds, got {dt!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise ModelError(f"dt must be a positive number of seconds, got {dt!r}")
    return value


@dataclass(frozen=True, eq=False)
class DiscreteModel:
    """A linear discrete-time model ``x(k+1) = A x(k) + B u(k)`` with sample time ``dt``.

    Parameters
    ----------
    A : (n, n) array_like
    B : (n, m) array_like
    dt : float
        Sample time in seconds (in the model's time unit where it is normalized).
    states, inputs : sequence of str, optional
        Names; default ``x1..xn`` and ``u1..um``.
    meta : mapping, optional
        Provenance: name, description, units, continuous matrices.

    Examples
    --------
    >>> from deadbeat.models import DiscreteModel
    >>> m = DiscreteModel([[1, 1], [0, 1]], [[0.5], [1]], 1.0)
    >>> m.simulate([0, 0], [[1], [-1]])[-1].tolist()
    [1.0, 0.0]
    """

    A: np.ndarray
    B: np.ndarray
    dt: float
    states: tuple[str, ...] = ()
    inputs: tuple[str, ...] = ()
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        A = _matrix("A", self.A)
        n = _check_square(A, "A")
        B = _matrix("B", self.B, rows=n, cols=None if np.ndim(self.B) == 2 else 1)
        if B.shape[1] == 0:
            raise ModelError("B must have at least one input column")
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "dt", _check_dt(self.dt))
        object.__setattr__(self, "states", _names("states", self.states or None, n, "x"))
        object.__setattr__(self, "inputs", _names("inputs", self.inputs or None, B.shape[1], "u"))
        object.__setattr__(self, "meta", dict(self.meta))

    @property
    def n(self) -> int:
        """Number of states."""
        return self.A.shape[0]

    @property
    def m(self) -> int:
        """Number of inputs."""
        return self.B.shape[1]

    @property
    def name(self) -> str:
        """The model's name (``meta['name']``), or ``'model'``."""
        return str(self.meta.get("name", "model"))

    def eigenvalues(self) -> np.ndarray:
        """Eigenvalues of ``A``."""
        return np.linalg.eigvals(self.A)

    def recorded_limits(self) -> np.ndarray | None:
        """The input limits the model records, one per input, or None.

        ``meta['umax']`` (an energy model's ``[limits]``: one number or one per
        input), else ``meta['dac_limit']`` (a rig's command limit, as in
        ``experiment``).

        Raises
        ------
        ModelError
            The recorded value is not one positive number or one per input.

        Examples
        --------
        >>> from deadbeat.models import load_model
        >>> load_model("experiment").recorded_limits().tolist()
        [1300.0]
        """
        for key in ("umax", "dac_limit"):
            value = self.meta.get(key)
            if value is None:
                continue
            try:
                arr = np.broadcast_to(np.asarray(value, dtype=float), (self.m,)).copy()
            except (TypeError, ValueError):
                arr = None
            if arr is None or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
                raise ModelError(f"model '{self.name}': meta['{key}'] must be positive and "
                                 f"finite, one number or {self.m} (one per input), got {value!r}")
            return arr
        return None

    def replace(self, **changes: Any) -> DiscreteModel:
        """A copy with some fields changed (``A``, ``B``, ``dt``, ``meta``, ...)."""
        fields = {k: getattr(self, k) for k in ("A", "B", "dt", "states", "inputs", "meta")}
        unknown = set(changes) - set(fields)
        if unknown:
            raise TypeError(f"replace() got unknown field(s) {sorted(unknown)}")
        fields.update(changes)
        return DiscreteModel(**fields)

    def simulate(self, x0: Sequence[float], U: Any) -> np.ndarray:
        """States ``x(0) .. x(N)`` under the inputs ``U`` (N rows of m).

        Parameters
        ----------
        x0 : (n,) array_like
        U : (N, m) array_like
            One row per step; a 1-D array is N steps of a single input (m = 1),
            or one step (m > 1).

        Returns
        -------
        (N+1, n) ndarray
        """
        x = np.asarray(x0, dtype=float).reshape(-1)
        if x.size != self.n:
            raise ModelError(f"x0 must have {self.n} entries, got {x.size}")
        U = np.asarray(U, dtype=float)
        if U.ndim == 1:
            U = U.reshape(-1, 1) if self.m == 1 else U.reshape(1, -1)
        if U.ndim != 2 or U.shape[1] != self.m:
            raise ModelError(f"U must have {self.m} column(s), got shape {U.shape}")
        X = np.empty((U.shape[0] + 1, self.n))
        X[0] = x
        for k in range(U.shape[0]):
            X[k + 1] = self.A @ X[k] + self.B @ U[k]
        return X

    def to_control(self):
        """The model as a python-control ``StateSpace`` with ``dt`` (outputs: every state).

        python-control writes state feedback as ``u = -K x``; deadbeat's gains
        are ``u = G x``, so ``K = -G``.
        """
        import control

        return control.ss(
            self.A, self.B, np.eye(self.n), np.zeros((self.n, self.m)), self.dt,
            states=list(self.states), inputs=list(self.inputs), outputs=list(self.states),
            name=self.name,
        )

    # ---------------------------------------------------------------- files
    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready form (``format`` ``deadbeat.discrete-model/1``)."""
        return {
            "format": DISCRETE_MODEL_FORMAT,
            "name": self.name,
            "states": list(self.states),
            "inputs": list(self.inputs),
            "dt": self.dt,
            "A": self.A.tolist(),
            "B": self.B.tolist(),
            "meta": _jsonable(self.meta),
        }

    def save(self, path: str | os.PathLike, *, force: bool = False) -> Path:
        """Write the model as JSON, atomically; an existing file needs ``force``."""
        return write_atomic(path, json.dumps(self.to_dict(), indent=2) + "\n", force=force)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, source: str = "<dict>") -> DiscreteModel:
        """Read the JSON form; errors name ``source`` and the field."""
        if not isinstance(data, Mapping):
            raise ModelFileError("expected a JSON object", path=source)
        fmt = data.get("format")
        if fmt != DISCRETE_MODEL_FORMAT:
            raise ModelFileError(
                f"expected \"{DISCRETE_MODEL_FORMAT}\", got {fmt!r}", path=source, field="format"
            )
        for key in ("A", "B", "dt"):
            if key not in data:
                raise ModelFileError("missing", path=source, field=key)
        meta = data.get("meta") or {}
        if not isinstance(meta, Mapping):
            raise ModelFileError(f"expected a JSON object, got {meta!r:.80}", path=source,
                                 field="meta")
        meta = dict(meta)
        for key in ("states", "inputs"):
            names = data.get(key)
            if names is not None and (not isinstance(names, list)
                                      or not all(isinstance(v, str) for v in names)):
                raise ModelFileError(f"expected a list of names, got {names!r:.80}",
                                     path=source, field=key)
        if "name" in data:
            meta.setdefault("name", data["name"])
        try:
            return cls(data["A"], data["B"], data["dt"], data.get("states") or (),
                       data.get("inputs") or (), meta)
        except ModelError as exc:
            text = str(exc)
            fieldname = text.split(" ", 1)[0]
            raise ModelFileError(text, path=source, field=fieldname) from None

    @classmethod
    def load(cls, path: str | os.PathLike) -> DiscreteModel:
        """Read a model JSON file."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise ModelFileError(f"cannot read: {exc.strerror}", path=str(path)) from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ModelFileError(
                f"not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})", path=str(path)
            ) from None
        return cls.from_dict(data, source=str(path))


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (complex, np.complexfloating)):
        return [float(value.real), float(value.imag)]
    if isinstance(value, np.generic):
        return value.item()
    return value
