"""deadbeat: terminal vibration control of fast, light robots.

The pipeline, one subpackage per layer::

    energy model (TOML) --models--> MechanicalModel --linearize--> ContinuousModel
                                                                   | discretize(dt)
    test-run log (CSV) --models.identify------------------------> DiscreteModel
                                                                   |
                        synthesis: deadbeat gains, N-step sequences, saturating feedback, C
                                                                   |
                        analysis: saturation, limit cycles, describing function, robustness
                                                                   |
    hardware: Rig (simulated | serial/TCP), sample loop, operator procedures --> logs

Each layer uses only the layers above it; ``deadbeat.cli`` is the command line.
The names a user needs first are here at the top level (loaded on first use,
so that ``import deadbeat`` stays quick):

>>> import deadbeat
>>> m = deadbeat.load_model("experiment")
>>> deadbeat.deadbeat_gain(m).G.round(1).tolist()
[[-104.7, 8942.0, -184.5, 12760.4]]
>>> run = deadbeat.saturated_deadbeat(m, deadbeat.deadbeat_gain(m), [-30, -10, 0, 0],
...                                   limit=150_000)
>>> run.outcome, round(run.period_samples)
('limit-cycle', 31)

Models: ``DiscreteModel``, ``ContinuousModel``, ``load_model``,
``load_energy_model``, ``identify``, ``read_log``, ``prbs``. Synthesis:
``deadbeat_gain``, ``deadbeat_sequence``, ``min_norm_sequence``,
``minimax_sequence``, ``bounded_min_norm_sequence``, ``min_time_sequence``,
``LinearFeedback``, ``SaturatingController``, ``input_shaper``, ``shaped_move``,
``export_c``. Analysis: ``saturated_deadbeat``, ``simulate_closed_loop``,
``find_onset``, ``limit_cycle_candidates``, ``certified_region``,
``robustness_study``, ``reproduce``, ``Report``. Errors: ``DeadbeatError`` and
its subclasses. The hardware layer stays in ``deadbeat.hardware``.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

#: Top-level name -> the subpackage that defines it.
_EXPORTS = {
    **dict.fromkeys(("DiscreteModel", "ContinuousModel", "MechanicalModel", "load_model",
                     "load_energy_model", "identify", "IdentificationResult", "read_log",
                     "TestLog", "prbs", "list_library"), "deadbeat.models"),
    **dict.fromkeys(("deadbeat_gain", "DeadbeatGain", "deadbeat_sequence", "min_norm_sequence",
                     "minimax_sequence", "bounded_min_norm_sequence", "min_time_sequence",
                     "ControlSequence", "LinearFeedback", "SaturatingController",
                     "input_shaper", "shaped_move", "export_c", "check_export", "dt_sweep",
                     "steps_sweep", "switch_on_sweep"), "deadbeat.synthesis"),
    **dict.fromkeys(("saturated_deadbeat", "simulate_closed_loop", "SaturationRun",
                     "find_onset", "limit_cycle_candidates", "describing_function",
                     "certified_region", "robustness_study", "reproduce", "Report",
                     "plot_saturation_run"), "deadbeat.analysis"),
    **dict.fromkeys(("DeadbeatError", "ModelError", "ModelFileError", "NotControllableError",
                     "IdentificationError", "InfeasibleError", "SolverError", "ExportError",
                     "RigError", "OutputPathError"), "deadbeat.errors"),
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    """Load a top-level name from its layer on first use (PEP 562)."""
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'deadbeat' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
