"""Names and numbers made safe for generated C: identifiers, comments, literals.

Everything a user or a model file supplies reaches the generated C only
through these functions. An identifier keeps only ``[A-Za-z0-9_]``; comment
text keeps a small printable allow-list (no ``*/``, no backslash, no ``?``, so
neither a comment end nor a trigraph can appear); numbers are printed so that
a C99 compiler reads back the very same double.
"""

from __future__ import annotations

import math
import re

from ..errors import ExportError

__all__ = [
    "MAX_PREFIX_LENGTH",
    "c_identifier",
    "c_prefix",
    "c_comment_text",
    "c_number",
    "c_array",
]

#: Longest prefix accepted. C99 guarantees 31 significant characters for an external
#: identifier; the longest generated name is the prefix plus ``_rig_set_aim`` (12), so
#: a prefix of at most 19 characters stays portable even to the strictest linker. Modern
#: toolchains have no such limit, so the prefix may be longer, up to this bound, which only
#: keeps file names and symbols readable.
MAX_PREFIX_LENGTH = 48

_C_KEYWORDS = frozenset(
    """auto break case char const continue default do double else enum extern float for goto
    if inline int long register restrict return short signed sizeof static struct switch
    typedef union unsigned void volatile while _Bool _Complex _Imaginary""".split()
)

# C99 standard headers: a prefix with one of these names would make a NAME.h that shadows
# the system header in a build that adds the export folder to the include path.
_STANDARD_HEADERS = frozenset(
    """assert complex ctype errno fenv float inttypes iso646 limits locale math setjmp signal
    stdarg stdbool stddef stdint stdio stdlib string tgmath time wchar wctype""".split()
)

# Files every export writes besides NAME.c and NAME.h, and the makefile names make reads (a
# NAME.c next to them would let make's implicit rules rebuild the makefile from it): a
# prefix must not collide with them, in any letter case (case-insensitive file systems).
_RESERVED_STEMS = frozenset({"example_main", "makefile", "gnumakefile", "readme"})

# casadi's generated code defines its own macros in this namespace (casadi_real, casadi_int,
# casadi_f0, casadi_s0, casadi_fmax, ... and CASADI_PREFIX, CASADI_CAST, ...): every name an
# export defines begins with the prefix, so a prefix inside it could be replaced by them.
_CASADI_NAMESPACE = "casadi"

# Names Windows reserves for devices: NAME.c cannot be created there, with any extension.
_DEVICE_NAMES = frozenset(
    ["con", "prn", "aux", "nul"] + [f"com{i}" for i in range(1, 10)]
    + [f"lpt{i}" for i in range(1, 10)]
)

_COMMENT_SAFE = re.compile(r"[^A-Za-z0-9 _.,:;=+()\[\]<>'#%&|^~!@$-]")


def c_identifier(name: object, *, what: str) -> str:
    """``name`` as a C identifier: runs of other characters become one ``_``.

    Parameters
    ----------
    name : str
        A prefix, or a model, state or input name.
    what : str
        What the name is, for the error message (``"prefix"``, ``"state name"``).

    Returns
    -------
    str
        ``[A-Za-z][A-Za-z0-9_]*`` with no two underscores in a row: no leading
        underscore (reserved in C), and ``m_`` before a leading digit or a keyword.

    Raises
    ------
    ExportError
        ``name`` is not a string, has no ASCII letter or digit to keep, or is longer
        than :data:`MAX_PREFIX_LENGTH` after sanitizing.

    Examples
    --------
    >>> c_identifier('x; system("rm -rf /")', what="model name")
    'x_system_rm_rf'
    """
    if not isinstance(name, str):
        raise ExportError(f"{what} must be a string, got {type(name).__name__}")
    ident = re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_")
    if not ident:
        raise ExportError(
            f"{what} {name!r} has no ASCII letter or digit to make a C identifier from"
        )
    if ident[0].isdigit() or ident in _C_KEYWORDS:
        ident = "m_" + ident
    if len(ident) > MAX_PREFIX_LENGTH:
        raise ExportError(
            f"{what} {name!r} is {len(ident)} characters as a C identifier; "
            f"expected at most {MAX_PREFIX_LENGTH}"
        )
    return ident


def c_prefix(name: object) -> str:
    """The export prefix: a sanitized identifier that collides with no generated or library name.

    Raises
    ------
    ExportError
        As :func:`c_identifier`; or the prefix would write a file that shadows a C
        standard header, a generated file or a makefile, or a Windows device name; or
        its identifiers would enter casadi's namespace (``casadi_*``, ``CASADI_*``).

    Examples
    --------
    >>> c_prefix("arm ctl")
    'arm_ctl'
    """
    ident = c_identifier(name, what="prefix")
    stem = ident.lower()
    clash = None
    if stem in _STANDARD_HEADERS:
        clash = "the C standard header"
    elif stem in _RESERVED_STEMS:
        clash = "a generated file or the Makefile"
    elif stem in _DEVICE_NAMES:
        clash = "a Windows device name"
    if clash:
        raise ExportError(
            f"prefix {name!r} would write {ident}.h and {ident}.c, which clashes with {clash}; "
            "choose another prefix"
        )
    if stem == _CASADI_NAMESPACE or stem.startswith(_CASADI_NAMESPACE + "_"):
        raise ExportError(
            f"prefix {name!r} would name identifiers {ident}_step, {ident}_NX, ... inside "
            "casadi's namespace (casadi_* and CASADI_* are the generated code's own macros); "
            "choose another prefix"
        )
    return ident


def c_comment_text(text: object, *, limit: int = 120) -> str:
    """Text safe inside a C block comment: an allow-list of printable characters."""
    clean = _COMMENT_SAFE.sub("_", str(text))
    if len(clean) > limit:
        clean = clean[: limit - 3] + "..."
    return clean


def c_number(value: float, *, use_float: bool = False) -> str:
    """A C literal that reads back as exactly ``value`` (shortest round-trip form).

    Raises
    ------
    ExportError
        ``value`` is not finite.
    """
    value = float(value)
    if not math.isfinite(value):
        raise ExportError(f"cannot write the non-finite number {value} as a C constant")
    text = repr(value)
    if "e" not in text and "." not in text:
        text += ".0"
    return text + ("f" if use_float else "")


def c_array(values, *, use_float: bool = False, per_line: int = 4, indent: str = "    ") -> str:
    """The body of a C array initializer, ``per_line`` numbers a line."""
    items = [c_number(v, use_float=use_float) for v in values]
    lines = [
        indent + ", ".join(items[i : i + per_line]) for i in range(0, len(items), per_line)
    ]
    return ",\n".join(lines)
