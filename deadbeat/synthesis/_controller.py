"""The feedback-controller protocol every closed-loop tool runs (analysis, export, rig).

A controller maps the error ``e = x - x_target`` to a command ``u`` that is
already limited to the actuator's levels. Controllers with state (warm starts,
horizons) are reset before each run. The pattern is do-mpc's: build, then
``make_step(e) -> u``.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from .._checks import as_limits, as_matrix

__all__ = ["Controller", "LinearFeedback", "saturate"]


@runtime_checkable
class Controller(Protocol):
    """What a closed-loop run needs of a controller.

    Attributes
    ----------
    umax : (m,) ndarray or None
        Per-input command limits the controller respects (``None``: unlimited).
    status : str
        The last step's status, ``"ok"`` or a short word the caller can act on
        (``"fallback"``, ``"infeasible"``, ...).
    """

    umax: np.ndarray | None
    status: str

    def reset(self) -> None:
        """Forget internal state before a new run."""

    def make_step(self, e: np.ndarray) -> np.ndarray:
        """The command ``u`` (shape ``(m,)``) for the error ``e`` (shape ``(n,)``)."""


def saturate(u: np.ndarray, umax: np.ndarray | None) -> np.ndarray:
    """Clip each input to ``[-umax_i, umax_i]`` (no limit where ``umax`` is None)."""
    if umax is None:
        return np.asarray(u, dtype=float)
    return np.clip(u, -umax, umax)


class LinearFeedback:
    """Saturated linear state feedback ``u = sat(G e)``, the paper's loop (eq. 21).

    Parameters
    ----------
    G : (m, n) array_like
        Gain in the paper's sign convention (``u = G e``; python-control's ``K = -G``).
    umax : float or (m,) array_like, optional
        Saturation levels per input.

    Examples
    --------
    >>> from deadbeat.synthesis import LinearFeedback
    >>> c = LinearFeedback([[2.0, 0.0]], umax=1.0)
    >>> c.make_step([3.0, 0.0]).tolist()
    [1.0]
    """

    def __init__(self, G, *, umax=None):
        G = as_matrix(np.atleast_2d(np.asarray(G, dtype=float)), "G")
        self.G = G
        self.umax = as_limits(umax, G.shape[0], "umax", infinite="channel")
        self.status = "ok"

    def reset(self) -> None:
        self.status = "ok"

    def make_step(self, e) -> np.ndarray:
        return saturate(self.G @ np.asarray(e, dtype=float), self.umax)
