"""Analysis: saturated closed loops, limit cycles, the describing function, robustness, reports."""

from ._certified import CertifiedRegion, certified_region
from ._describing import (
    Crossing,
    LimitCycleCandidate,
    LoopTransfer,
    describing_function,
    describing_function_table,
    faddeev_leverrier,
    inverse_describing_function,
    limit_cycle_candidates,
    loop_transfer,
    matching_candidate,
    real_crossings,
)
from ._onset import DEFAULT_ONSET_RTOL, OnsetResult, bisect_onset, find_onset
from ._plots import (
    plot_crossing_function,
    plot_describing_function,
    plot_model_against_data,
    plot_saturation_run,
)
from ._report import Report, ReportFigure, ReportTable, prepare_output_dir
from ._reproduce import Comparison, Reproduction, reproduce
from ._robustness import (
    MAX_DRAWS,
    MAX_STUDY_STEPS,
    RobustnessResult,
    perturbed_models,
    robustness_study,
)
from ._saturation import (
    DEFAULT_STEPS,
    DEFAULT_TOL_FRACTION,
    MAX_STEPS,
    MAX_TRAJECTORY_BYTES,
    SaturationRun,
    saturated_deadbeat,
    simulate_closed_loop,
)

__all__: list[str] = [
    "Report",
    "ReportFigure",
    "ReportTable",
    "prepare_output_dir",
    "Comparison",
    "Reproduction",
    "reproduce",
    # saturation, limit cycles, describing function
    "SaturationRun",
    "simulate_closed_loop",
    "saturated_deadbeat",
    "DEFAULT_STEPS",
    "DEFAULT_TOL_FRACTION",
    "MAX_STEPS",
    "MAX_TRAJECTORY_BYTES",
    "MAX_DRAWS",
    "MAX_STUDY_STEPS",
    "describing_function",
    "describing_function_table",
    "inverse_describing_function",
    "faddeev_leverrier",
    "LoopTransfer",
    "loop_transfer",
    "Crossing",
    "real_crossings",
    "LimitCycleCandidate",
    "limit_cycle_candidates",
    "matching_candidate",
    "OnsetResult",
    "find_onset",
    "bisect_onset",
    "DEFAULT_ONSET_RTOL",
    "RobustnessResult",
    "robustness_study",
    "perturbed_models",
    "CertifiedRegion",
    "certified_region",
    "plot_describing_function",
    "plot_crossing_function",
    "plot_saturation_run",
    "plot_model_against_data",
]
