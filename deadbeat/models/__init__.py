"""Models: energy expressions to linear discrete models, and models from test runs.

    energy model (TOML) --load_energy_model--> MechanicalModel
        --linearize()--> ContinuousModel --discretize(dt)--> DiscreteModel
    test-run log (CSV) --identify--> DiscreteModel
    test-run log + energy model --identify_greybox--> fitted parameters, DiscreteModel

``load_model`` resolves any model argument (a JSON file, a TOML file, or a
built-in name such as ``experiment``).
"""

from ._energy import MechanicalModel, load_energy_model
from ._greybox import GreyBoxResult, identify_greybox
from ._identify import IdentificationResult, SpuriousSample, identify
from ._identify_checks import IdentificationWarning, ModeEstimate
from ._library import LibraryEntry, continuous_model, library_path, list_library, load_model
from ._log import LOG_FORMAT, MAX_LOG_FILE_BYTES, LogWriter, TestLog, read_log
from ._test_signals import TestSignal, prbs, step_override
from ._types import (
    DISCRETE_MODEL_FORMAT,
    MAX_JSON_DEPTH,
    MAX_MODEL_FILE_BYTES,
    MAX_MODEL_INPUTS,
    MAX_MODEL_STATES,
    ContinuousModel,
    DiscreteModel,
)

__all__ = [
    "ContinuousModel",
    "DiscreteModel",
    "DISCRETE_MODEL_FORMAT",
    "LibraryEntry",
    "library_path",
    "list_library",
    "load_model",
    "continuous_model",
    "load_energy_model",
    "MechanicalModel",
    "LOG_FORMAT",
    "LogWriter",
    "TestLog",
    "read_log",
    "IdentificationResult",
    "IdentificationWarning",
    "identify",
    "identify_greybox",
    "GreyBoxResult",
    "ModeEstimate",
    "SpuriousSample",
    "TestSignal",
    "prbs",
    "step_override",
    # limits of what is read
    "MAX_MODEL_STATES",
    "MAX_MODEL_INPUTS",
    "MAX_MODEL_FILE_BYTES",
    "MAX_JSON_DEPTH",
    "MAX_LOG_FILE_BYTES",
]
