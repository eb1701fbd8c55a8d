"""Synthesis: deadbeat gains, N-step control sequences, saturation-aware feedback, C export.

All gains follow the paper's sign convention ``u = G e`` with the error
``e = x - x_target`` (python-control's ``K = -G``).
"""

from ._controller import Controller, LinearFeedback, saturate
from ._deadbeat import DeadbeatGain, Staircase, controllability_staircase, deadbeat_gain

__all__ = [
    "Controller",
    "LinearFeedback",
    "saturate",
    # deadbeat gains (issue 4)
    "DeadbeatGain",
    "Staircase",
    "controllability_staircase",
    "deadbeat_gain",
]
