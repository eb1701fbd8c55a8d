"""Hardware: drive the rig, a simulated rig and its emulator, the sample loop, procedures.

    Rig (protocol) <- SimRig (in-process) | SerialRig (pyserial: a board, or the
    emulator at socket://127.0.0.1:PORT serving a SimRig)
    SampleLoop: fixed period, timing statistics, safety, every sample logged
    procedures: test_run (identification data), move (verification), session
    rig control: nonlinearity_test_run + identify_rig_nonlinearities (= identify_rig):
        Coulomb friction, breakaway, backlash into the model's meta, for the rig controller
"""

from ._demo import DemoResult, demo
from ._emulator import run_emulator
from ._loop import (
    LOG_COLUMNS,
    MAX_RUN_SAMPLES,
    LoopResult,
    SampleLoop,
    TimingStats,
    timing_stats,
)
from ._procedures import (
    CONTROLLERS,
    MoveAborted,
    MoveInterrupted,
    MoveResult,
    SessionResult,
    TestRunResult,
    detect_limit_cycle,
    move,
    nonlinearity_table,
    oscillation_period,
    rig_terminal_horizon,
    session,
    settling,
    test_run,
    verification_table,
    wait_for_rest,
)
from ._rig import CounterUnwrapper, Rig, RigInfo, check_command
from ._rig_control import (
    NonlinearityTestRun,
    RigIdentification,
    identify_rig,
    identify_rig_nonlinearities,
    linear_bound_steps,
    nonlinearity_test_run,
)
from ._serial import SerialRig
from ._simrig import DEFAULT_SIMRIG_CONFIG, SimPlant, SimRig, SimRigConfig, load_simrig_config

__all__ = [
    "run_emulator",
    "DemoResult",
    "demo",
    "CONTROLLERS",
    "CounterUnwrapper",
    "MoveAborted",
    "MoveInterrupted",
    "MoveResult",
    "SessionResult",
    "oscillation_period",
    "rig_terminal_horizon",
    "session",
    "TestRunResult",
    "detect_limit_cycle",
    "move",
    "settling",
    "test_run",
    "wait_for_rest",
    "verification_table",
    "nonlinearity_table",
    # the rig's nonlinearities and its controller's bound (issue 14)
    "NonlinearityTestRun",
    "RigIdentification",
    "identify_rig",
    "identify_rig_nonlinearities",
    "linear_bound_steps",
    "nonlinearity_test_run",
    "LOG_COLUMNS",
    "MAX_RUN_SAMPLES",
    "LoopResult",
    "SampleLoop",
    "SerialRig",
    "TimingStats",
    "timing_stats",
    "DEFAULT_SIMRIG_CONFIG",
    "Rig",
    "RigInfo",
    "SimPlant",
    "SimRig",
    "SimRigConfig",
    "check_command",
    "load_simrig_config",
]
