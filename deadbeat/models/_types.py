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
from .._linear import simulate
from ..errors import ModelError, ModelFileError

__all__ = [
    "ContinuousModel",
    "DiscreteModel",
    "DISCRETE_MODEL_FORMAT",
    "MAX_MODEL_STATES",
    "MAX_MODEL_INPUTS",
    "MAX_MODEL_FILE_BYTES",
    "MAX_JSON_DEPTH",
    "read_text_file",
    "check_json_depth",
]

#: The ``format`` tag of a discrete-model JSON file.
DISCRETE_MODEL_FORMAT = "deadbeat.discrete-model/1"

#: Most states a model may have. A ten-link arm has 20, a modal model of a
#: flexible structure a few dozen; at 256 the dense steps (the matrix
#: exponential, the deadbeat staircase, a simulation step) take milliseconds
#: and a matrix half a megabyte, where 10^4 states took minutes and 6 GB.
MAX_MODEL_STATES = 256

#: Most inputs a model may have (a robot's actuators: a handful).
MAX_MODEL_INPUTS = 64

#: Largest model file read (JSON or TOML), in bytes. A model at the state limit
#: written with its continuous matrices is about 5 MB; the margin covers
#: free-form metadata. Larger files are refused before they are parsed.
MAX_MODEL_FILE_BYTES = 32 * 2**20

#: Deepest nesting of lists and objects in a model JSON file or a log's
#: metadata. Models nest four levels (meta, continuous, Ac, rows); past this
#: depth a file is refused with its name instead of exhausting Python's stack.
MAX_JSON_DEPTH = 64


def read_text_file(path: Path, error: type[Exception], what: str, *,
                   limit: int = MAX_MODEL_FILE_BYTES) -> str:
    """The UTF-8 text of ``path``; every failure is ``error`` naming the file.

    Parameters
    ----------
    path : Path
    error : exception class
        Raised with the message (``ModelFileError``, ``IdentificationError``).
    what : str
        What the file is, for the message ("model file", "log").
    limit : int, optional
        Largest size read, in bytes.

    Raises
    ------
    error
        The file cannot be read, is larger than ``limit`` or is not UTF-8 text
        (the message gives the offset and line of the first bad byte).

    Examples
    --------
    >>> import tempfile, os
    >>> from pathlib import Path
    >>> from deadbeat.errors import ModelFileError
    >>> from deadbeat.models._types import read_text_file
    >>> p = Path(tempfile.mkdtemp()) / "m.json"
    >>> _ = p.write_bytes(b'{"a": "\\xff"}' + bytes([255]))
    >>> read_text_file(p, ModelFileError, "model file")
    Traceback (most recent call last):
    ...
    deadbeat.errors.ModelFileError: ...m.json: not a UTF-8 text model file (byte 0xff ...)
    """
    def fail(message: str) -> Exception:
        if issubclass(error, ModelFileError):
            return error(message, path=str(path))
        return error(f"{path}: {message}")

    try:
        with open(path, "rb") as fh:
            data = fh.read(limit + 1)
    except OSError as exc:
        raise fail(f"cannot read the {what}: {exc.strerror or exc}") from None
    if len(data) > limit:
        raise fail(f"larger than {limit // 2**20} MiB (the largest {what} read)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise fail(f"not a UTF-8 text {what} (byte 0x{data[exc.start]:02x} at offset "
                   f"{exc.start}, line {line})") from None


def check_json_depth(value: Any, limit: int = MAX_JSON_DEPTH) -> str | None:
    """The path of the first place nested deeper than ``limit`` levels, or None.

    Iterative, so that it runs on values of any depth.

    Examples
    --------
    >>> from deadbeat.models._types import check_json_depth
    >>> check_json_depth({"a": [[1]]}) is None
    True
    >>> check_json_depth({"a": [[1]]}, limit=2)
    "['a'][0]"
    """
    stack: list[tuple[Any, int, str]] = [(value, 0, "")]
    while stack:
        item, depth, where = stack.pop()
        if isinstance(item, Mapping):
            children = [(v, f"{where}[{k!r}]") for k, v in item.items()]
        elif isinstance(item, list):
            children = [(v, f"{where}[{i}]") for i, v in enumerate(item)]
        else:
            continue
        if depth >= limit:
            return where or "the top level"
        stack.extend((v, depth + 1, w) for v, w in children)
    return None


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(
        v, (bool, np.bool_))


def _check_entries(name: str, value: Any, limits: tuple[int | None, int | None]) -> None:
    """A list-of-rows matrix: sizes within the limits and every entry a real number.

    JSON and Python lists are checked entry by entry: numpy would read a
    boolean as 0 or 1 and a numeric string as its number without a word.
    """
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise ModelError(f"{name} must be a matrix of numbers, got an array of "
                             f"{value.dtype}")
        rows = [value] if value.ndim < 2 else value
        shape = value.shape
    elif isinstance(value, (list, tuple)):
        rows, shape = value, (len(value),)
    else:
        return
    max_rows, max_cols = limits
    if max_rows is not None and len(shape) and shape[0] > max_rows:
        raise ModelError(f"{name} has {shape[0]} rows; deadbeat handles models of at most "
                         f"{max_rows} (MAX_MODEL_STATES)")
    if isinstance(value, np.ndarray):
        if max_cols is not None and value.ndim == 2 and value.shape[1] > max_cols:
            raise ModelError(f"{name} has {value.shape[1]} columns; at most {max_cols} are "
                             "allowed")
        return
    for i, row in enumerate(rows):
        entries = row if isinstance(row, (list, tuple)) else [row]
        if max_cols is not None and len(entries) > max_cols:
            raise ModelError(f"{name} has {len(entries)} columns in row {i}; at most "
                             f"{max_cols} are allowed")
        for j, v in enumerate(entries):
            if not _is_number(v):
                where = f"[{i}, {j}]" if isinstance(row, (list, tuple)) else f"[{i}]"
                shown = json.dumps(v) if isinstance(v, (bool, str, type(None))) else repr(v)
                raise ModelError(f"{name} must be a matrix of numbers, got "
                                 f"{shown[:40]} at {where}")


def _matrix(name: str, value: Any, rows: int | None = None, cols: int | None = None,
            limits: tuple[int | None, int | None] = (None, None)) -> np.ndarray:
    _check_entries(name, value, limits)
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError, OverflowError):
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


def _ndim(value: Any) -> int:
    """``np.ndim`` of ``value``, 2 for a ragged list (``_matrix`` then says what is wrong)."""
    try:
        return np.ndim(value)
    except ValueError:
        return 2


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
        Ac = _matrix("Ac", self.Ac, limits=(MAX_MODEL_STATES, MAX_MODEL_STATES))
        n = _check_square(Ac, "Ac")
        Bc = _matrix("Bc", self.Bc, rows=n, cols=None if _ndim(self.Bc) == 2 else 1,
                     limits=(MAX_MODEL_STATES, MAX_MODEL_INPUTS))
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
            ``dt`` is not a positive finite number, or the matrix exponential
            overflows a double (a mode far too fast for ``dt``).
        """
        dt = _check_dt(dt)
        n, m = self.n, self.m
        aug = np.zeros((n + m, n + m))
        aug[:n, :n] = self.Ac
        aug[:n, n:] = self.Bc
        with np.errstate(all="ignore"):
            phi = scipy.linalg.expm(aug * dt)
        if not np.all(np.isfinite(phi)):
            fastest = float(np.max(np.abs(np.linalg.eigvals(self.Ac)))) if np.all(
                np.isfinite(self.Ac)) else math.inf
            raise ModelError(
                f"the zero-order hold at dt = {dt:g} overflows a double: the fastest mode of "
                f"Ac has |eigenvalue| {fastest:.3g}, so exp(Ac dt) spans {fastest * dt:.3g} "
                "e-folds or turns per sample; a smaller dt or parameters of realistic "
                "magnitude give a finite model"
            )
        meta = dict(self.meta)
        meta["continuous"] = {"Ac": self.Ac.tolist(), "Bc": self.Bc.tolist()}
        meta["discretization"] = "zero-order hold (matrix exponential)"
        return DiscreteModel(phi[:n, :n], phi[:n, n:], dt, self.states, self.inputs, meta)


def _check_dt(dt: Any) -> float:
    if isinstance(dt, (bool, np.bool_, str, bytes)):
        shown = json.dumps(dt) if isinstance(dt, (bool, str)) else repr(dt)
        raise ModelError(f"dt must be a number of seconds, got {shown[:40]}")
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
        A = _matrix("A", self.A, limits=(MAX_MODEL_STATES, MAX_MODEL_STATES))
        n = _check_square(A, "A")
        B = _matrix("B", self.B, rows=n, cols=None if _ndim(self.B) == 2 else 1,
                    limits=(MAX_MODEL_STATES, MAX_MODEL_INPUTS))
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
            entries = value if isinstance(value, (list, tuple, np.ndarray)) else [value]
            try:
                arr = np.broadcast_to(np.asarray(value, dtype=float), (self.m,)).copy()
            except (TypeError, ValueError):
                arr = None
            if not all(_is_number(v) for v in np.ravel(np.asarray(entries, dtype=object))):
                arr = None  # a boolean or a numeric string is not a limit
            if arr is None or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
                raise ModelError(f"model '{self.name}': meta['{key}'] must be positive and "
                                 f"finite, one number or {self.m} (one per input), got {value!r}")
            return arr
        return None

    # ---------------------------------------------------------------- units
    def _unit_table(self) -> Mapping[str, Any]:
        units = self.meta.get("units")
        return units if isinstance(units, Mapping) else {}

    @property
    def state_units(self) -> tuple[str, ...]:
        """The unit of each state, from ``meta['units']`` ("" where none is recorded).

        ``meta['units']`` may give ``states`` (one unit for all, a list, or a
        mapping by name), a unit per state name, or ``positions`` (a rig log's:
        the positions' unit; their differences, named in ``meta['differences']``,
        are that unit per sample).

        Examples
        --------
        >>> from deadbeat.models import load_model
        >>> load_model("experiment").state_units[::2]
        ('encoder counts', 'encoder counts per sample')
        """
        return self._units("states", self.states, positions=True)

    @property
    def input_units(self) -> tuple[str, ...]:
        """The unit of each input, from ``meta['units']`` ("" where none is recorded).

        Examples
        --------
        >>> from deadbeat.models import load_model
        >>> load_model("experiment").input_units
        ('DAC counts',)
        """
        return self._units("inputs", self.inputs)

    @property
    def time_unit(self) -> str:
        """The unit of ``dt``: ``"s"``, or ``"units of T s"`` for a model in normalized time."""
        scale = self.meta.get("time_scale", 1.0)
        if _is_number(scale) and float(scale) != 1.0:
            return f"units of {float(scale):g} s"
        return "s"

    def _units(self, kind: str, names: Sequence[str], positions: bool = False) -> tuple[str, ...]:
        table = self._unit_table()
        given = table.get(kind)
        out = []
        diffs = self.meta.get("differences") if isinstance(self.meta.get("differences"),
                                                             Mapping) else {}
        for i, name in enumerate(names):
            unit: Any = None
            if isinstance(given, str):
                unit = given
            elif isinstance(given, (list, tuple)) and i < len(given):
                unit = given[i]
            elif isinstance(given, Mapping):
                unit = given.get(name)
            if unit is None:
                unit = table.get(name)
            if unit is None and positions and isinstance(table.get("positions"), str):
                unit = (f"{table['positions']} per sample" if name in diffs
                        else table["positions"])
            out.append(unit if isinstance(unit, str) else "")
        return tuple(out)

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
        return simulate(self.A, self.B, x, U, method="loop")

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

    @classmethod
    def from_control(cls, sys: Any, *, name: str | None = None,
                     meta: Mapping[str, Any] | None = None) -> DiscreteModel:
        """The model of a discrete python-control ``StateSpace`` (its ``A``, ``B``, ``dt``).

        The inverse of :meth:`to_control`: the state and input names come from
        the system's labels; its ``C`` and ``D`` are not part of a deadbeat
        model and are dropped.

        Parameters
        ----------
        sys : control.StateSpace
            Discrete time (``dt`` a positive number: ``True``, "unspecified",
            is refused, as is a continuous system).
        name : str, optional
            Default the system's name.
        meta : mapping, optional

        Raises
        ------
        ModelError
            ``sys`` is not a state-space system, is continuous, or has no
            numeric sample time.

        Examples
        --------
        >>> import control
        >>> from deadbeat.models import DiscreteModel, load_model
        >>> m = load_model("experiment")
        >>> back = DiscreteModel.from_control(m.to_control())
        >>> bool((back.A == m.A).all()), back.states == m.states, back.dt
        (True, True, 0.005)
        """
        for attr in ("A", "B", "dt"):
            if not hasattr(sys, attr):
                raise ModelError(f"expected a python-control StateSpace (with A, B and dt), "
                                 f"got {type(sys).__name__}")
        dt = sys.dt
        if dt is None or dt is True or isinstance(dt, bool) or not _is_number(dt) or dt <= 0:
            raise ModelError(f"the system must be discrete with a sample time in seconds, got "
                             f"dt = {dt!r} (discretize a continuous one first: "
                             "control.sample_system(sys, T))")
        states = tuple(getattr(sys, "state_labels", ()) or ())
        inputs = tuple(getattr(sys, "input_labels", ()) or ())
        info = dict(meta or {})
        sys_name = getattr(sys, "name", None)
        info.setdefault("name", name or (sys_name if isinstance(sys_name, str) else "model"))
        info.setdefault("source", "python-control StateSpace")
        return cls(np.asarray(sys.A), np.asarray(sys.B), float(dt), states, inputs, info)

    def to_dlti(self):
        """The model as a ``scipy.signal.dlti`` state space (``C = I``, ``D = 0``, ``dt``).

        Examples
        --------
        >>> from deadbeat.models import load_model
        >>> sys = load_model("experiment").to_dlti()
        >>> sys.dt, sys.A.shape
        (0.005, (4, 4))
        """
        import scipy.signal

        return scipy.signal.dlti(self.A, self.B, np.eye(self.n), np.zeros((self.n, self.m)),
                                 dt=self.dt)

    @classmethod
    def from_dlti(cls, sys: Any, *, states: Sequence[str] | None = None,
                  inputs: Sequence[str] | None = None, name: str | None = None,
                  meta: Mapping[str, Any] | None = None) -> DiscreteModel:
        """The model of a ``scipy.signal.dlti`` (state space, or converted to it).

        Raises
        ------
        ModelError
            ``sys`` is not a discrete LTI system with a numeric sample time.

        Examples
        --------
        >>> from deadbeat.models import DiscreteModel, load_model
        >>> m = load_model("experiment")
        >>> bool((DiscreteModel.from_dlti(m.to_dlti()).B == m.B).all())
        True
        """
        if not hasattr(sys, "to_ss") or not hasattr(sys, "dt"):
            raise ModelError(f"expected a scipy.signal.dlti, got {type(sys).__name__}")
        dt = sys.dt
        if dt is None or isinstance(dt, bool) or not _is_number(dt) or dt <= 0:
            raise ModelError(f"the system must be discrete with a sample time in seconds, got "
                             f"dt = {dt!r}")
        ss = sys.to_ss()
        info = dict(meta or {})
        info.setdefault("name", name or "model")
        info.setdefault("source", "scipy.signal.dlti")
        return cls(np.asarray(ss.A), np.asarray(ss.B), float(dt), states or (), inputs or (),
                   info)

    def save_mat(self, path: str | os.PathLike, *, force: bool = False) -> Path:
        """Write ``A``, ``B``, ``dt`` (and the names) as a MATLAB ``.mat`` file (scipy.io).

        MATLAB reads it with ``load('model.mat')``; ``ss(A, B, eye(n), 0, dt)``
        is the model there. Written atomically; an existing file needs ``force``.

        Raises
        ------
        FileExistsError, OutputPathError
            As for every output file.

        Examples
        --------
        >>> import os, tempfile
        >>> from deadbeat.models import DiscreteModel, load_model
        >>> path = os.path.join(tempfile.mkdtemp(), "experiment.mat")
        >>> m = load_model("experiment")
        >>> back = DiscreteModel.load_mat(m.save_mat(path))
        >>> bool((back.A == m.A).all()), back.states, back.dt
        (True, ('motor', 'load', 'motor_diff', 'load_diff'), 0.005)
        """
        import io as _io

        import scipy.io

        buf = _io.BytesIO()
        scipy.io.savemat(buf, {
            "A": self.A, "B": self.B, "dt": self.dt, "name": self.name,
            "states": np.array(self.states, dtype=object),
            "inputs": np.array(self.inputs, dtype=object),
        }, do_compression=True, oned_as="column")
        return write_atomic(path, buf.getvalue(), force=force)

    @classmethod
    def load_mat(cls, path: str | os.PathLike) -> DiscreteModel:
        """Read ``A``, ``B`` and ``dt`` (``Ts`` also accepted) from a MATLAB ``.mat`` file.

        ``states`` and ``inputs`` (cell arrays of names) and ``name`` are read
        when present.

        Raises
        ------
        ModelFileError
            The file cannot be read as a ``.mat`` file, or ``A``, ``B`` or the
            sample time is missing or wrong (the message names the file and the
            variable).
        """
        import scipy.io

        path = Path(path)
        try:
            size = path.stat().st_size
        except OSError as exc:
            raise ModelFileError(f"cannot read the MATLAB file: {exc.strerror or exc}",
                                 path=str(path)) from None
        if size > MAX_MODEL_FILE_BYTES:
            raise ModelFileError(f"larger than {MAX_MODEL_FILE_BYTES // 2**20} MiB (the largest "
                                 "model file read)", path=str(path))
        from scipy.io.matlab import MatReadError

        try:
            data = scipy.io.loadmat(path, squeeze_me=True, chars_as_strings=True)
        except (MatReadError, ValueError, TypeError, OSError, NotImplementedError) as exc:
            raise ModelFileError(f"not a MATLAB .mat file scipy.io can read ({exc})",
                                 path=str(path)) from None
        for key in ("A", "B"):
            if key not in data:
                raise ModelFileError("missing (the file must hold variables A, B and dt)",
                                     path=str(path), field=key)
        dt_key = "dt" if "dt" in data else "Ts" if "Ts" in data else None
        if dt_key is None:
            raise ModelFileError("missing: the sample time, as dt or Ts", path=str(path),
                                 field="dt")

        def names(key: str) -> tuple[str, ...]:
            v = data.get(key)
            if v is None:
                return ()
            items = [v] if isinstance(v, str) else list(np.ravel(v))
            if not all(isinstance(x, str) for x in items):
                raise ModelFileError("expected a cell array of names", path=str(path),
                                     field=key)
            return tuple(items)

        name = data.get("name")
        meta = {"name": name if isinstance(name, str) else path.stem, "source": str(path)}
        try:
            A = np.atleast_2d(np.asarray(data["A"], dtype=float))
            B = np.asarray(data["B"], dtype=float)
            B = B.reshape(-1, 1) if B.ndim < 2 else B  # squeezed: a single input column
            dt = float(np.asarray(data[dt_key], dtype=float).reshape(-1)[0])
            return cls(A, B, dt, names("states"), names("inputs"), meta)
        except (TypeError, ValueError, IndexError) as exc:
            text = str(exc)
            raise ModelFileError(text, path=str(path), field=text.split(" ", 1)[0]) from None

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
            if not isinstance(data["name"], str):
                raise ModelFileError(f"expected the model's name (a string), got "
                                     f"{json.dumps(data['name'])[:80]}", path=source, field="name")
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
        """Read a model JSON file.

        Raises
        ------
        ModelFileError
            The file cannot be read, is larger than :data:`MAX_MODEL_FILE_BYTES`,
            is not UTF-8 JSON, nests deeper than :data:`MAX_JSON_DEPTH`, or a
            field is wrong (the message names the file and the field).
        """
        path = Path(path)
        text = read_text_file(path, ModelFileError, "model file")
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ModelFileError(
                f"not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})", path=str(path)
            ) from None
        except RecursionError:
            raise ModelFileError(f"not a model file: JSON nested deeper than Python can read "
                                 f"(at most {MAX_JSON_DEPTH} levels are accepted)",
                                 path=str(path)) from None
        deep = check_json_depth(data)
        if deep is not None:
            raise ModelFileError(f"JSON nested deeper than {MAX_JSON_DEPTH} levels at {deep[:80]}",
                                 path=str(path))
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
