"""Counts in, DAC counts out: the rig's per-sample arithmetic around any controller.

This is the reference that the exported C ``NAME_rig_step`` reproduces sample
by sample, and what a host-side rig loop can run: the state is rebuilt from
encoder positions by differencing, as the paper's experiment did (x3, x4 are
the one-sample differences of x1, x2), the target is subtracted, the
controller gives the command, which is rounded half away from zero (C99
``round``) and clamped to the DAC's integer range and to ``umax``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence

import numpy as np

from .._checks import renamed
from ..errors import ArgumentError, ModelError
from ._controller import Controller

__all__ = ["CountsController", "round_half_away"]


def round_half_away(v: float) -> float:
    """Round to the nearest integer, ties away from zero: C99 ``round``, exactly.

    ``floor(|v| + 0.5)`` is wrong for 0.49999999999999994 (the addition rounds up);
    ``|v| - floor(|v|)`` is exact in binary floating point, so this is not.

    Examples
    --------
    >>> [round_half_away(v) for v in (2.5, -2.5, 0.49999999999999994, -1.4)]
    [3.0, -3.0, 0.0, -1.0]
    """
    a = abs(v)
    r = math.floor(a)
    if a - r >= 0.5:
        r += 1.0
    return math.copysign(r, v)


class CountsController:
    """Raw encoder counts in, DAC counts out, one call per sample.

    Parameters
    ----------
    controller : Controller
        Any controller on the error state ``[positions - target, differences]``
        (``LinearFeedback``, ``SaturatingController``, ...).
    target : sequence of float
        Target counts, one per position (settable: :attr:`target`).
    aim : sequence of float, optional
        Deprecated name of ``target``.
    dac_range : (int, int), optional
        The DAC's integer range (default 12 bits, ``(-2048, 2047)``).

    Notes
    -----
    Per sample, with ``p`` the positions (integers):

    1. on the first call after :meth:`reset`, ``p_prev = p`` (the move starts at rest);
    2. ``x = [p - target, p - p_prev]`` in double precision (exact for counts below 2**53);
    3. ``u = controller.make_step(x)`` (already limited to ``controller.umax``);
    4. each ``u_j`` is rounded half away from zero and clamped to
       ``[max(dac_min, -floor(umax_j)), min(dac_max, floor(umax_j))]``.

    Raises
    ------
    ArgumentError
        No target, or one under both names.
    ModelError
        A target that is not finite, a DAC range without 0.

    Examples
    --------
    >>> from deadbeat.synthesis import CountsController, LinearFeedback
    >>> c = CountsController(LinearFeedback([[-1.0, 0.0, -2.0, 0.0]], umax=1300), target=[100, 0])
    >>> c.step([0, 0]).tolist(), c.step([10, 0]).tolist()
    ([100], [70])
    """

    def __init__(
        self,
        controller: Controller,
        *,
        target: Sequence[float] | None = None,
        dac_range: tuple[int, int] = (-2048, 2047),
        aim: Sequence[float] | None = None,
    ) -> None:
        self.controller = controller
        target = renamed(target, aim, "target", "aim")
        if target is None:
            exc = ArgumentError("target (the target counts, one per position) is required")
            exc.argument = "target"
            raise exc
        self.target = np.asarray(target, dtype=float).reshape(-1)
        if not np.all(np.isfinite(self.target)):
            raise ModelError(f"target must be finite counts, got {self.target.tolist()}")
        lo, hi = (int(v) for v in dac_range)
        if not lo < 0 < hi:
            raise ModelError(f"dac_range must contain 0, got {dac_range}")
        self.dac_range = (lo, hi)
        umax = getattr(controller, "umax", None)
        self._lo: np.ndarray | None = None
        self._hi: np.ndarray | None = None
        if umax is not None:
            limit = np.floor(np.asarray(umax, dtype=float))
            self._lo = np.maximum(lo, -limit)
            self._hi = np.minimum(hi, limit)
        self._prev: np.ndarray | None = None
        self.state: np.ndarray | None = None
        self.command: np.ndarray | None = None

    @property
    def aim(self) -> np.ndarray:
        """Deprecated name of :attr:`target`."""
        warnings.warn("CountsController.aim is deprecated: use target", DeprecationWarning,
                      stacklevel=2)
        return self.target

    @aim.setter
    def aim(self, value) -> None:
        warnings.warn("CountsController.aim is deprecated: use target", DeprecationWarning,
                      stacklevel=2)
        self.target = value

    @property
    def npos(self) -> int:
        """Number of encoder positions."""
        return self.target.size

    def reset(self) -> None:
        """Forget the previous counts (the next call assumes rest) and reset the controller."""
        self._prev = None
        self.state = None
        self.command = None
        self.controller.reset()

    def step(self, counts: Sequence[int]) -> np.ndarray:
        """DAC counts (int64, one per input) for the encoder ``counts`` of this sample."""
        p = np.asarray(counts)
        if p.shape != (self.npos,) or not np.issubdtype(p.dtype, np.integer):
            p = np.asarray(counts, dtype=float).reshape(-1)
            if p.size != self.npos or not np.all(np.isfinite(p)) or np.any(p != np.round(p)):
                raise ModelError(
                    f"counts must be {self.npos} integers, got {np.asarray(counts).tolist()}"
                )
        p = p.astype(np.int64)
        if self._prev is None:
            self._prev = p.copy()
        x = np.concatenate([p.astype(float) - self.target, p.astype(float) - self._prev])
        self._prev = p.copy()
        self.state = x
        u = np.asarray(self.controller.make_step(x), dtype=float).reshape(-1)
        lo, hi = self.dac_range
        dac = np.empty(u.size, dtype=np.int64)
        for j, v in enumerate(u):
            r = round_half_away(float(v)) if math.isfinite(v) else 0.0
            lo_j = lo if self._lo is None else self._lo[j]
            hi_j = hi if self._hi is None else self._hi[j]
            dac[j] = int(min(max(r, lo_j), hi_j))
        self.command = dac
        return dac
