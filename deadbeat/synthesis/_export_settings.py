"""How ``export_c`` writes a controller: every option that is not the model, the controller
or the folder, one field each.

:class:`ExportSettings` is to :func:`~deadbeat.synthesis.export_c` what
:class:`~deadbeat.hardware.MoveSettings` is to a move: its defaults are those of
``deadbeat export-c``, which takes its option defaults from it, and it checks what
it can without the model when made (:class:`~deadbeat.errors.ExportError`, export's
error for a bad argument); what depends on the model (the sizes of ``umax``, ``x0``,
``target`` and ``gain``) is checked by ``export_c``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from .._checks import as_count, one_of, renamed
from ..errors import ArgumentError, ExportError
from ._export_names import c_prefix
from ._saturating import MODES

__all__ = ["ExportSettings", "SEQUENCE_METHODS", "DEFAULT_DAC_RANGE", "with_export_options"]

#: How ``export_c`` computes an open-loop sequence (``ExportSettings.method``).
SEQUENCE_METHODS = ("deadbeat", "min-norm", "minimax", "min-time")
#: A 12-bit DAC, as on the paper's rig.
DEFAULT_DAC_RANGE = (-2048, 2047)
#: The longest example run: 10^7 samples is hours at any sample time, and keeps the
#: example's loop counter far inside a C ``long``.
MAX_EXAMPLE_STEPS = 10**7
#: Keywords ``export_c`` still takes under their old names (the new one's field).
_RENAMED = {"aim": "target"}


@dataclass(frozen=True, eq=False)
class ExportSettings:
    """What :func:`~deadbeat.synthesis.export_c` writes, besides the model and the controller.

    Examples
    --------
    >>> from deadbeat.synthesis import ExportSettings
    >>> s = ExportSettings(prefix="arm", use_float=True)
    >>> s.prefix, s.mode, s.dac_range, s.example_steps
    ('arm', 'robust', (-2048, 2047), 60)
    >>> ExportSettings(mode="fastest")
    Traceback (most recent call last):
    ...
    deadbeat.errors.ExportError: mode must be one of robust, time-optimal, got 'fastest'
    """

    prefix: str = "deadbeat_controller"
    """The C name ``NAME`` (``NAME_step``, ``NAME.h``); sanitized into a C identifier
    (:attr:`ExportResult.prefix`), refused when nothing of it can be one."""
    umax: Any = None
    """Command limits, one number or one per input; None: the model's recorded limits
    (``meta['umax']`` or ``meta['dac_limit']``), else none. ``math.inf`` asks for no
    limit (deadbeat, sequence; the rig step still clamps to the DAC range)."""
    x0: Any = None
    """Initial error, one number per state: the sequence's, and the example's (None:
    ``[1, 0, ...]``; the sequence controller needs it)."""
    use_float: bool = False
    """``float`` instead of ``double`` everywhere (boards without a double FPU)."""
    force: bool = False
    """Overwrite files already in the folder (without it nothing is written when one
    exists)."""
    gain: Any = None
    """A feedback gain ``(m, n)`` to export instead of the deadbeat one (paper
    convention ``u = G e``)."""
    sequence: Any = None
    """A :class:`ControlSequence` to export (its ``x0`` must be ``x0``); None: computed
    by ``method``."""
    method: str | None = None
    """How the sequence is computed, one of :data:`SEQUENCE_METHODS`; None:
    ``"min-time"`` with a command limit, else ``"deadbeat"``."""
    steps: int | None = None
    """Horizon N of a min-norm or minimax sequence, samples."""
    rig: bool | None = None
    """Write ``NAME_rig_step`` (encoder counts in, DAC counts out); None: when the
    model's states are counts, positions then their one-sample differences, as in
    ``experiment``."""
    target: Any = None
    """The rig step's default target in counts, one per encoder position (None: zeros;
    settable at run time with ``NAME_rig_set_aim``)."""
    dac_range: tuple[int, int] = DEFAULT_DAC_RANGE
    """The DAC's integer range ``(low, high)``, two int32 values around 0."""
    mechanical: Any = None
    """The nonlinear :class:`~deadbeat.models.MechanicalModel` for ``NAME_plant_step``
    (hardware-in-the-loop tests); None: the linear ``x+ = A x + B u``."""
    example_steps: int = 60
    """Samples ``example_main`` runs, 0 to :data:`MAX_EXAMPLE_STEPS` (None: 60)."""
    mode: str = "robust"
    """The saturating controller's preset, one of ``SaturatingController``'s
    :data:`~deadbeat.synthesis.MODES`."""
    saturating: Any = None
    """A controller already built, whose settings are exported: a
    :class:`SaturatingController` for ``"saturating"``, a
    :class:`FrictionBacklashController` for ``"rig"``."""

    def __post_init__(self):
        c_prefix(self.prefix)  # refuses a name that cannot become a C identifier
        if self.method is not None:
            one_of(self.method, SEQUENCE_METHODS, "method", error=ExportError)
        if self.steps is not None:
            object.__setattr__(self, "steps", as_count(self.steps, "steps", error=ExportError))
        one_of(self.mode, MODES, "mode", error=ExportError)
        if self.example_steps is None:
            object.__setattr__(self, "example_steps", ExportSettings.example_steps)
        object.__setattr__(self, "example_steps", as_count(
            self.example_steps, "example_steps", minimum=0, maximum=MAX_EXAMPLE_STEPS,
            error=ExportError))
        try:
            lo, hi = (int(v) for v in self.dac_range)
        except (TypeError, ValueError):
            lo = hi = 0
        if not lo < 0 < hi or lo < -(2**31) or hi > 2**31 - 1:
            raise ExportError(f"dac_range must be two int32 values around 0, got "
                              f"{self.dac_range}")
        object.__setattr__(self, "dac_range", (lo, hi))


def with_export_options(settings: ExportSettings | None, options: Mapping[str, Any]
                        ) -> ExportSettings:
    """``settings`` (default ``ExportSettings()``) with the keywords ``options`` in place of
    its fields: ``export_c``'s keyword form. A renamed keyword works and warns.

    Raises
    ------
    ArgumentError
        ``settings`` is not an :class:`ExportSettings`, a keyword is not one of its fields,
        or a field is given under its new and its old name.
    ExportError
        A field's value is wrong (:class:`ExportSettings`).
    """
    base = ExportSettings() if settings is None else settings
    if not isinstance(base, ExportSettings):
        raise ArgumentError(f"settings must be an ExportSettings, got {type(settings).__name__}")
    given = dict(options)
    for old, new in _RENAMED.items():
        if old in given:
            given[new] = renamed(given.get(new), given.pop(old), new, old, stacklevel=4)
    names = {f.name for f in dataclasses.fields(ExportSettings)}
    unknown = sorted(set(given) - names)
    if unknown:
        exc = ArgumentError(
            f"export_c got unknown keyword argument{'s' if len(unknown) > 1 else ''} "
            f"{', '.join(repr(u) for u in unknown)} (the ExportSettings fields are "
            f"{', '.join(sorted(names))})")
        exc.argument = unknown[0]
        raise exc
    return dataclasses.replace(base, **given) if given else base
