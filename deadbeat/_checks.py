"""The argument checks every layer shares: one check, many callers.

Each function takes what a user passed, returns it in the form the code
needs (a float array of the right shape, an ``int``, a choice) and raises one
:class:`~deadbeat.errors.ArgumentError` that names the argument, says what
was expected and what came. A layer that documents its own error for bad
arguments (``ExportError`` in export, ``IdentificationError`` in
identification) passes it as ``error``; it must be a ``ValueError``, so that
the command line exits 2.

Examples
--------
>>> from deadbeat._checks import as_count, as_limits, as_vector, one_of
>>> as_vector([-30, -10, 0, 0], 4, "x0").tolist()
[-30.0, -10.0, 0.0, 0.0]
>>> as_limits(1300, 2).tolist()
[1300.0, 1300.0]
>>> as_count(8, "terminal_horizon", minimum=4)
8
>>> one_of("robust", ("robust", "time-optimal"), "mode")
'robust'
"""

from __future__ import annotations

import math
import operator
import warnings
from collections.abc import Sequence

import numpy as np

from .errors import ArgumentError

__all__ = [
    "as_vector",
    "as_matrix",
    "as_gain",
    "as_limits",
    "as_count",
    "as_number",
    "as_positive",
    "as_positive_vector",
    "as_fraction",
    "one_of",
    "renamed",
    "INFINITE_LIMITS",
]

#: What :func:`as_limits` does with ``inf``: refuse it, take it as one linear (unlimited)
#: channel, or take ``inf`` on every input as "no limit at all" (returns None).
INFINITE_LIMITS = ("refuse", "channel", "all")


def _bad(error: type[Exception], name: str, message: str) -> Exception:
    """``error(message)`` that knows which argument it is about (``exc.argument``).

    The command line shows the option a user typed in its place (``steps`` -> ``--steps``).
    """
    exc = error(message)
    exc.argument = name
    return exc


def _floats(value, name: str, what: str, error: type[Exception]) -> np.ndarray:
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise _bad(error, name, f"{name} must be {what}, got {value!r}") from None


def as_vector(value, n: int, name: str, *, what: str = "one per state",
              error: type[Exception] = ArgumentError) -> np.ndarray:
    """``value`` as ``n`` finite floats (any array shape of ``n`` entries is flattened).

    Raises
    ------
    ArgumentError
        Not numbers, not ``n`` of them, or not finite.

    Examples
    --------
    >>> from deadbeat._checks import as_vector
    >>> as_vector([[1], [2]], 2, "x0").tolist()
    [1.0, 2.0]
    >>> as_vector([1, 2, 3], 2, "x0")
    Traceback (most recent call last):
    ...
    deadbeat.errors.ArgumentError: x0 must have 2 entries (one per state), got 3
    """
    arr = _floats(value, name, f"{n} numbers ({what})", error).reshape(-1)
    if arr.size != n:
        raise _bad(error, name, f"{name} must have {n} entries ({what}), got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise _bad(error, name, f"{name} must be finite, got {arr.tolist()}")
    return arr


def as_matrix(value, name: str, *, shape: tuple[int | None, int | None] | None = None,
              square: bool = False, error: type[Exception] = ArgumentError) -> np.ndarray:
    """``value`` as a finite 2-D float array (python-control's ``_ssmatrix``).

    Parameters
    ----------
    shape : (rows, cols), optional
        Required shape; ``None`` in either place takes any size there.
    square : bool
        Require a square, non-empty matrix.

    Raises
    ------
    ArgumentError
        Not numbers, not 2-D, another shape, not square, or not finite.

    Examples
    --------
    >>> from deadbeat._checks import as_matrix
    >>> as_matrix([[1, 2], [3, 4]], "A", square=True).shape
    (2, 2)
    >>> as_matrix([[1, 2]], "B", shape=(2, None))
    Traceback (most recent call last):
    ...
    deadbeat.errors.ArgumentError: B must have 2 rows, got shape (1, 2)
    """
    arr = _floats(value, name, "a matrix of numbers", error)
    if arr.ndim != 2:
        raise _bad(error, name, f"{name} must be a matrix (2-D), got shape {arr.shape}")
    if square and (arr.shape[0] != arr.shape[1] or arr.shape[0] == 0):
        raise _bad(error, name, f"{name} must be a square matrix, got shape {arr.shape}")
    if shape is not None:
        rows, cols = shape
        if rows is not None and arr.shape[0] != rows:
            raise _bad(error, name, f"{name} must have {rows} rows, got shape {arr.shape}")
        if cols is not None and arr.shape[1] != cols:
            raise _bad(error, name, f"{name} must have {cols} columns, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        i, j = np.argwhere(~np.isfinite(arr))[0]
        raise _bad(error, name, f"{name} must be finite, got {arr[i, j]} at [{i}, {j}]")
    return arr


def as_gain(value, m: int, n: int, name: str = "G", *,
            error: type[Exception] = ArgumentError) -> np.ndarray:
    """A feedback gain ``u = G e``: ``(m, n)`` (inputs x states), finite.

    Raises
    ------
    ArgumentError
        Another shape (a single row is taken for ``m = 1``), or not finite.

    Examples
    --------
    >>> from deadbeat._checks import as_gain
    >>> as_gain([1.0, 2.0], 1, 2).tolist()
    [[1.0, 2.0]]
    >>> as_gain([[1.0, 2.0]], 1, 3)
    Traceback (most recent call last):
    ...
    deadbeat.errors.ArgumentError: G must be 1x3 (inputs x states), got 1x2
    """
    G = np.atleast_2d(_floats(value, name, f"a {m}x{n} matrix", error))
    if G.shape != (m, n):
        raise _bad(error, name, f"{name} must be {m}x{n} (inputs x states), got "
                    f"{'x'.join(map(str, G.shape))}")
    if not np.all(np.isfinite(G)):
        i, j = np.argwhere(~np.isfinite(G))[0]
        raise _bad(error, name, f"{name} must be finite, got {G[i, j]} at [{i}, {j}]")
    return G


def as_limits(value, m: int, name: str = "umax", *, infinite: str = "refuse",
              error: type[Exception] = ArgumentError) -> np.ndarray | None:
    """Per-input limits: one number for every input or ``m`` of them, all positive.

    Parameters
    ----------
    value : float or (m,) array_like or None
        None is returned as None (the caller picks its default).
    infinite : {"refuse", "channel", "all"}
        ``"refuse"``: finite only. ``"channel"``: ``inf`` is an input without a
        limit. ``"all"``: ``inf`` on every input is "no limit" (returns None); a
        mix is refused.

    Raises
    ------
    ArgumentError
        Neither one number nor ``m``, not positive, NaN, or ``inf`` where refused.

    Examples
    --------
    >>> from deadbeat._checks import as_limits
    >>> as_limits([1.0, float("inf")], 2, "limit", infinite="channel").tolist()
    [1.0, inf]
    >>> as_limits(float("inf"), 2, infinite="all") is None
    True
    >>> as_limits(-1, 1)
    Traceback (most recent call last):
    ...
    deadbeat.errors.ArgumentError: umax must be positive and finite, got [-1.0]
    """
    if infinite not in INFINITE_LIMITS:
        raise ArgumentError(f"infinite must be one of {', '.join(INFINITE_LIMITS)}, "
                            f"got {infinite!r}")
    if value is None:
        return None
    arr = _floats(value, name, f"one number or {m} (one per input)", error)
    try:
        arr = np.broadcast_to(arr, (m,)).astype(float)
    except ValueError:
        raise _bad(error, name, f"{name} must be one number or {m} (one per input), "
                                f"got {arr.size}") from None
    if infinite == "all" and np.all(np.isposinf(arr)):
        return None
    if infinite == "channel":
        if np.any(np.isnan(arr)) or np.any(arr <= 0):
            raise _bad(error, name, f"{name} must be positive (inf: no limit on that input), "
                        f"got {arr.tolist()}")
        return arr
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        also = " (or inf for every input: no limit)" if infinite == "all" else ""
        raise _bad(error, name, f"{name} must be positive and finite{also}, got {arr.tolist()}")
    return arr


def as_count(value, name: str, *, minimum: int = 1, maximum: int | None = None,
             what: str = "", why: str = "", error: type[Exception] = ArgumentError) -> int:
    """A whole number in ``[minimum, maximum]`` (steps, horizons, draws, samples).

    ``True``/``False`` and floats (even ``6.0``) are refused: a count is exact.

    Parameters
    ----------
    what : str
        Words after either bound in the message (``"steps"``).
    why : str
        Words after the maximum only: its documented name (``"(MAX_STEPS)"``).

    Raises
    ------
    ArgumentError
        Not a whole number, or out of range.

    Examples
    --------
    >>> from deadbeat._checks import as_count
    >>> import numpy as np
    >>> as_count(np.int64(3), "steps")
    3
    >>> as_count(2.0, "steps")
    Traceback (most recent call last):
    ...
    deadbeat.errors.ArgumentError: steps must be a whole number, got 2.0
    """
    if isinstance(value, (bool, np.bool_)):
        raise _bad(error, name, f"{name} must be a whole number, got {value!r}")
    try:
        v = operator.index(value)
    except TypeError:
        raise _bad(error, name, f"{name} must be a whole number, got {value!r}") from None
    tail = f" {what}" if what else ""
    if v < minimum:
        raise _bad(error, name, f"{name} must be at least {minimum}{tail}, got {v}")
    if maximum is not None and v > maximum:
        why = f" {why}" if why else ""
        raise _bad(error, name, f"{name} must be at most {maximum}{tail}{why}, got {v}")
    return int(v)


def as_number(value, name: str, *, low: float = -math.inf, high: float = math.inf,
              low_open: bool = False, high_open: bool = False, finite: bool = True,
              error: type[Exception] = ArgumentError) -> float:
    """A real number in an interval (closed by default; ``*_open`` excludes the end).

    Raises
    ------
    ArgumentError
        Not a number, NaN, infinite when ``finite``, or outside the interval.

    Examples
    --------
    >>> from deadbeat._checks import as_number
    >>> as_number("0.25", "fraction", low=0, high=1, high_open=True)
    0.25
    """
    lo, hi = ("(" if low_open else "["), (")" if high_open else "]")
    span = f"in {lo}{low:g}, {high:g}{hi}"
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise _bad(error, name, f"{name} must be a number {span}, got {value!r}") from None
    if math.isnan(v) or (finite and math.isinf(v)):
        kind = "finite number" if finite else "number"
        raise _bad(error, name, f"{name} must be a {kind} {span}, got {value!r}")
    if v < low or v > high or (low_open and v == low) or (high_open and v == high):
        raise _bad(error, name, f"{name} must be {span}, got {value!r}")
    return v


def as_positive(value, name: str, *, finite: bool = True,
                error: type[Exception] = ArgumentError) -> float:
    """A positive number (finite unless ``finite=False``).

    Raises
    ------
    ArgumentError
        Not a number, NaN, not positive, or infinite when ``finite``.

    Examples
    --------
    >>> from deadbeat._checks import as_positive
    >>> as_positive(0.005, "dt")
    0.005
    >>> as_positive(0, "tol")
    Traceback (most recent call last):
    ...
    deadbeat.errors.ArgumentError: tol must be a positive number, got 0
    """
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise _bad(error, name, f"{name} must be a positive number, got {value!r}") from None
    if math.isnan(v) or v <= 0 or (finite and math.isinf(v)):
        raise _bad(error, name, f"{name} must be a positive number, got {value!r}")
    return v


def as_positive_vector(value, name: str, *, error: type[Exception] = ArgumentError
                       ) -> np.ndarray:
    """One or more positive finite numbers (sample times, levels), flattened.

    Raises
    ------
    ArgumentError
        Empty, not numbers, not finite, or not positive.

    Examples
    --------
    >>> from deadbeat._checks import as_positive_vector
    >>> as_positive_vector([0.005, 0.01], "dts").tolist()
    [0.005, 0.01]
    """
    arr = _floats(value, name, "positive numbers", error).reshape(-1)
    if arr.size == 0 or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        got = np.asarray(value).tolist()
        raise _bad(error, name, f"{name} must be positive numbers, got {got}")
    return arr


def as_fraction(value, name: str, *, error: type[Exception] = ArgumentError) -> float:
    """A fraction in ``[0, 1)`` (a relative uncertainty, a share).

    Examples
    --------
    >>> from deadbeat._checks import as_fraction
    >>> as_fraction(0.1, "frequency uncertainty")
    0.1
    """
    return as_number(value, name, low=0.0, high=1.0, high_open=True, error=error)


def one_of(value, choices: Sequence, name: str, *,
           error: type[Exception] = ArgumentError):
    """``value`` if it is one of ``choices``; else one error that lists them.

    Examples
    --------
    >>> from deadbeat._checks import one_of
    >>> one_of("zvd", ("zv", "zvd", "ei"), "kind")
    'zvd'
    >>> one_of("pid", ("pd", "deadbeat"), "controller")
    Traceback (most recent call last):
    ...
    deadbeat.errors.ArgumentError: controller must be one of pd, deadbeat, got 'pid'
    """
    try:
        ok = value in choices
    except TypeError:  # unhashable against a set
        ok = False
    if not ok:
        listed = ", ".join(map(str, choices))
        raise _bad(error, name, f"{name} must be one of {listed}, got {value!r}")
    return value


def renamed(new_value, old_value, new: str, old: str, *, default=None, stacklevel: int = 3,
            warn: bool = True):
    """The value of a renamed keyword argument: ``new``'s, or ``old``'s with a warning.

    ``old_value`` is the deprecated keyword's value (``None``: not given); a caller
    that still uses it gets a :class:`DeprecationWarning` naming the new keyword.

    Parameters
    ----------
    default :
        ``new``'s default: giving both keywords is refused unless ``new_value`` is it.
    stacklevel : int
        Where the warning points (3: the caller of the function that renamed).
    warn : bool
        False: accept the old name without a warning yet (a caller inside the
        package that another change is still editing uses it).

    Raises
    ------
    ArgumentError
        Both keywords given.

    Examples
    --------
    >>> import warnings
    >>> from deadbeat._checks import renamed
    >>> renamed(5.0, None, "umax", "limit")
    5.0
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     warnings.simplefilter("always")
    ...     renamed(None, 7.0, "umax", "limit"), str(caught[0].message)
    (7.0, 'limit= is deprecated: use umax=')
    """
    if old_value is None:
        return new_value
    if new_value is not None and (default is None or new_value != default):
        raise ArgumentError(f"give {new}= only ({old}= is its deprecated name), not both")
    if warn:
        warnings.warn(f"{old}= is deprecated: use {new}=", DeprecationWarning,
                      stacklevel=stacklevel)
    return old_value
