"""Short ``repr`` for result dataclasses: the numbers a user reads, never a whole trajectory.

A result holds trajectories of thousands of rows; the dataclass ``repr`` would
print them all (47,000 characters for one ``SaturationRun``). :func:`short_repr`
prints small values in full and summarizes large arrays and long sequences by
their shape.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

__all__ = ["short_repr", "MAX_SHOWN_ENTRIES"]

#: Arrays and sequences with at most this many entries are shown in full.
MAX_SHOWN_ENTRIES = 8


def _value(v: Any) -> str:
    if isinstance(v, np.ndarray):
        if v.size <= MAX_SHOWN_ENTRIES:
            return np.array2string(v, precision=6, separator=", ", suppress_small=False,
                                   max_line_width=10_000).replace("\n", "")
        return f"<array {'x'.join(map(str, v.shape))} {v.dtype}>"
    if isinstance(v, (list, tuple)):
        if len(v) <= MAX_SHOWN_ENTRIES and all(not isinstance(x, (np.ndarray, list, tuple))
                                               and not dataclasses.is_dataclass(x) for x in v):
            inner = ", ".join(_value(x) for x in v)
            return f"[{inner}]" if isinstance(v, list) else f"({inner}{',' if len(v) == 1 else ''})"
        kind = type(v[0]).__name__ if len(v) else "item"
        return f"<{len(v)} {kind}{'s' if len(v) != 1 else ''}>"
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.6g}"
    if isinstance(v, (complex, np.complexfloating)):
        return f"{complex(v):.6g}"
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return f"<{type(v).__name__}>"
    if isinstance(v, dict):
        return f"<dict of {len(v)}>" if len(v) > MAX_SHOWN_ENTRIES else repr(v)
    text = repr(v)
    return text if len(text) <= 80 else f"<{type(v).__name__}, {len(text)} characters>"


def short_repr(obj: Any) -> str:
    """``ClassName(field=value, ...)`` with large arrays and sequences summarized.

    Examples
    --------
    >>> import dataclasses, numpy as np
    >>> from deadbeat._repr import short_repr
    >>> @dataclasses.dataclass
    ... class Run:
    ...     states: np.ndarray
    ...     settled_step: int
    >>> short_repr(Run(np.zeros((1001, 4)), 5))
    'Run(states=<array 1001x4 float64>, settled_step=5)'
    """
    parts = [f"{f.name}={_value(getattr(obj, f.name))}"
             for f in dataclasses.fields(obj) if f.repr]
    return f"{type(obj).__name__}({', '.join(parts)})"
