"""Hardware: drive the rig, a simulated rig and its emulator, the sample loop, procedures.

    Rig (protocol) <- SimRig (in-process) | SerialRig (pyserial: a board, or the
    emulator at socket://127.0.0.1:PORT serving a SimRig)
    SampleLoop: fixed period, timing statistics, safety, every sample logged
    procedures: test_run (identification data: the paper's run or a designed one;
    _test_run), move (verification; _move, its controllers _move_controllers, its
    judgement _judge), session (_session); what their runs share: _run
    board firmware: write_board (the C core, its interface and the POSIX host build,
    generated with an exported controller); run_on_board (the controller on the board)
    rig control: nonlinearity_test_run + identify_rig_nonlinearities, a designed run +
        identify_rig_drive (= identify_rig): Coulomb friction, breakaway, backlash and the
        drive's physical parameters into the model's meta, for the rig controller

The procedures import the models and synthesis layers where they use them, so that the rig
drivers and the emulator start without loading them (scipy.signal, sympy, casadi).
"""

from ._demo import DemoResult, demo
from ._emulator import run_emulator
from ._excitation import EXCITATIONS, ExcitationDesign, OneWayExcitation, design_excitation
from ._firmware import BoardFirmware, check_board_target, write_board
from ._judge import detect_limit_cycle, settling
from ._loop import (
    LOG_COLUMNS,
    MAX_RUN_SAMPLES,
    LoopResult,
    SampleLoop,
    TimingStats,
    timing_stats,
)
from ._move import MoveResult, move
from ._move_controllers import oscillation_period, rig_terminal_horizon
from ._onboard import (
    BOARD_CONTROLLERS,
    OnBoardController,
    OnBoardSample,
    board_controller,
    controller_description,
    controller_fingerprint,
    run_on_board,
)
from ._rig import CounterUnwrapper, Rig, RigInfo, check_command
from ._rig_control import (
    DRIVE_FREE,
    DRIVE_MODEL,
    PULLEY_MAX_RSE,
    RIG_DRIVE_KEY,
    NonlinearityTestRun,
    RigIdentification,
    identify_rig,
    identify_rig_drive,
    identify_rig_nonlinearities,
    linear_bound_steps,
    nonlinearity_test_run,
)
from ._run import DEFAULT_UMAX, MoveAborted, MoveInterrupted, rig_torque_limit, wait_for_rest
from ._serial import SerialRig
from ._session import SessionResult, nonlinearity_table, session, verification_table
from ._settings import CONTROLLERS, MOVE_CONTROLLERS, MoveSettings, TestRunSettings
from ._simrig import DEFAULT_SIMRIG_CONFIG, SimPlant, SimRig, SimRigConfig, load_simrig_config
from ._test_run import TestRunResult, test_run

__all__ = [
    "BOARD_CONTROLLERS",
    "BoardFirmware",
    "OnBoardController",
    "OnBoardSample",
    "board_controller",
    "check_board_target",
    "controller_description",
    "controller_fingerprint",
    "run_on_board",
    "write_board",
    "run_emulator",
    "EXCITATIONS",
    "ExcitationDesign",
    "OneWayExcitation",
    "design_excitation",
    "DEFAULT_UMAX",
    "rig_torque_limit",
    "DemoResult",
    "demo",
    "MOVE_CONTROLLERS",
    "CONTROLLERS",
    "MoveSettings",
    "TestRunSettings",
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
    "NonlinearityTestRun",
    "RigIdentification",
    "identify_rig",
    "identify_rig_drive",
    "RIG_DRIVE_KEY",
    "DRIVE_FREE",
    "DRIVE_MODEL",
    "PULLEY_MAX_RSE",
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
