"""The exceptions of deadbeat, each on the built-in it specializes.

Bad input raises a ``ValueError`` subclass (the command line exits 2), a
computation or device that fails raises a ``RuntimeError`` or ``OSError``
subclass (exit 1). Messages say what was expected and what came.
"""

from __future__ import annotations

__all__ = [
    "DeadbeatError",
    "ModelError",
    "ArgumentError",
    "ModelFileError",
    "NotControllableError",
    "IdentificationError",
    "InfeasibleError",
    "SolverError",
    "ExportError",
    "RigError",
    "OutputPathError",
]


class DeadbeatError(Exception):
    """Base of every error deadbeat raises on purpose."""


class ModelError(DeadbeatError, ValueError):
    """A model is malformed: wrong shapes, non-finite entries, not an equilibrium."""


class ArgumentError(ModelError):
    """An argument is wrong: its shape, type, range or choice (``x0`` of 3 entries for 4 states,
    a negative ``umax``, an unknown ``method``).

    python-control keeps a bad option (``ControlArgument``) apart from a bad system
    (``ControlDimension``); so does deadbeat. It is a ``DeadbeatError`` and a
    ``ValueError`` (the command line exits 2), and a :class:`ModelError`, because
    these checks raised ``ModelError`` before there was an ``ArgumentError``: code
    that catches ``ModelError`` for a bad argument keeps working.

    Attributes
    ----------
    argument : str or None
        The argument's name, where the check knew it (a message starts with it; the
        command line puts the option a user typed in its place).
    """

    argument: str | None = None


class ModelFileError(ModelError):
    """A model file is wrong; the message names the file, the field and what was expected.

    Attributes
    ----------
    path, field : str or None
        Where the problem is, when known.
    """

    def __init__(self, message: str, *, path: str | None = None, field: str | None = None):
        parts = (str(path) if path else None, f"field '{field}'" if field else None)
        where = ", ".join(p for p in parts if p)
        super().__init__(f"{where}: {message}" if where else message)
        self.path = path
        self.field = field


class NotControllableError(DeadbeatError, ValueError):
    """The pair (A, B) is not controllable, so no deadbeat law exists."""


class IdentificationError(DeadbeatError, ValueError):
    """Test-run data cannot give a model (too short, not finite, not exciting)."""


class InfeasibleError(DeadbeatError, ValueError):
    """No control sequence meets the bounds or reaches the target."""


class SolverError(DeadbeatError, RuntimeError):
    """A numerical solver failed on a problem that should have a solution."""


class ExportError(DeadbeatError, ValueError):
    """A controller cannot be exported as C (hostile names, non-finite gains, sizes)."""


class RigError(DeadbeatError, OSError):
    """The rig, its transport or its counters failed."""


class OutputPathError(DeadbeatError, OSError, ValueError):
    """An output file or folder cannot be written there (bad input: the command line exits 2).

    A read-only or virtual file system (``/proc``, ``/sys``), a missing
    permission, a folder where a file is asked for. The message names the
    target the user gave, never a temporary file. It is an ``OSError`` (what
    file trouble raises) and a ``ValueError`` (what bad input raises).
    """
