"""Synthesis: deadbeat gains, N-step control sequences, saturation-aware feedback, C export.

All gains follow the paper's sign convention ``u = G e`` with the error
``e = x - x_target`` (python-control's ``K = -G``).
"""

from ._controller import Controller, LinearFeedback, saturate
from ._counts import CountsController, round_half_away
from ._deadbeat import DeadbeatGain, Staircase, controllability_staircase, deadbeat_gain
from ._dual import DualSolution, HorizonSearch, SaturatingDual
from ._export import CONTROLLERS as EXPORT_CONTROLLERS
from ._export import MAX_SEQUENCE_STEPS, ExportResult, ExportSettings, export_c
from ._export_check import ExportCheck, check_export, find_c_compiler
from ._export_settings import SEQUENCE_METHODS
from ._friction import (
    FRICTION_STATUSES,
    RIG_NONLINEARITIES_KEY,
    FrictionBacklashController,
    RigNonlinearities,
)
from ._min_time import DEFAULT_MAX_HORIZON
from ._minimax import CvxpyMinimaxLP, HighsMinimaxLP
from ._release import RIG_DRIVE_KEY, CoastFilter, ReleaseController, ReleasePlan
from ._release_plan import HybridDrive
from ._saturating import (
    MODES,
    STATUSES,
    SaturatingController,
    admissibility_rows,
    minimum_norm_gain,
    robust_terminal_gain,
)
from ._sequences import (
    ControlSequence,
    MinimaxProblem,
    MinimumTimeSearch,
    bounded_min_norm_sequence,
    deadbeat_sequence,
    min_norm_sequence,
    min_time_sequence,
    minimax_sequence,
    reachability_matrix,
)
from ._shaping import (
    SHAPER_KINDS,
    ShapedMove,
    Shaper,
    VibrationMode,
    input_shaper,
    lightly_damped_modes,
    residual_vibration,
    rigid_body_part,
    shaped_move,
)
from ._sweeps import (
    BangBang,
    DtSweep,
    StepsSweep,
    SwitchOnSweep,
    bang_bang_torque,
    continuous_model,
    dt_sweep,
    steps_sweep,
    switch_on_sweep,
)

__all__ = [
    "Controller",
    "LinearFeedback",
    "saturate",
    # deadbeat gains
    "DeadbeatGain",
    "Staircase",
    "controllability_staircase",
    "deadbeat_gain",
    # open-loop sequences
    "ControlSequence",
    "MinimaxProblem",
    "MinimumTimeSearch",
    "bounded_min_norm_sequence",
    "deadbeat_sequence",
    "min_norm_sequence",
    "min_time_sequence",
    "minimax_sequence",
    "reachability_matrix",
    # desaturation studies
    "BangBang",
    "DtSweep",
    "StepsSweep",
    "SwitchOnSweep",
    "bang_bang_torque",
    "continuous_model",
    "dt_sweep",
    "steps_sweep",
    "switch_on_sweep",
    # C export
    "CountsController",
    "ExportResult",
    "ExportSettings",
    "ExportCheck",
    "check_export",
    "find_c_compiler",
    "export_c",
    "MAX_SEQUENCE_STEPS",
    "EXPORT_CONTROLLERS",
    "SEQUENCE_METHODS",
    "DEFAULT_MAX_HORIZON",
    "CvxpyMinimaxLP",
    "HighsMinimaxLP",
    # saturation-aware control
    "MODES",
    "STATUSES",
    "SaturatingController",
    "SaturatingDual",
    "DualSolution",
    "HorizonSearch",
    "admissibility_rows",
    "minimum_norm_gain",
    "robust_terminal_gain",
    # the rig's terminal controller: friction and backlash
    "FRICTION_STATUSES",
    "RIG_NONLINEARITIES_KEY",
    "FrictionBacklashController",
    "RigNonlinearities",
    # the rig's move that stops dead: a plan to a release into a free coast
    "RIG_DRIVE_KEY",
    "ReleaseController",
    "ReleasePlan",
    "CoastFilter",
    "HybridDrive",
    # input shaping
    "SHAPER_KINDS",
    "ShapedMove",
    "Shaper",
    "VibrationMode",
    "input_shaper",
    "lightly_damped_modes",
    "residual_vibration",
    "rigid_body_part",
    "shaped_move",
    "round_half_away",
]
