"""Bad options to the rig procedures are ArgumentError (a ValueError: exit 2), never RigError
(an OSError: exit 1, for a rig that failed), and are refused before the rig moves."""

from __future__ import annotations

import numpy as np
import pytest

from deadbeat.errors import ArgumentError, RigError
from deadbeat.hardware import SimRig, move, session, test_run
from deadbeat.models import DiscreteModel, load_model

EXPERIMENT = load_model("experiment")  # the paper's rig model, 5 ms


@pytest.mark.parametrize("options, message", [
    ({"controller": "lqr"}, "controller must be one of pd, deadbeat, saturating, shaped"),
    ({"controller": "deadbeat", "model": None}, "the deadbeat controller needs a model"),
    ({"controller": "deadbeat", "model": load_model("two-link-belt", dt=0.005)},
     "need a 4-state, 1-input model"),
    ({"controller": "deadbeat", "model": DiscreteModel(EXPERIMENT.A, EXPERIMENT.B, 0.01)},
     "sample time 0.01 s differs from the rig's 0.005 s"),
    ({"target": [3000]}, "target must have 2 entries"),
    ({"target": [3000, float("nan")]}, "target must be finite"),
    ({"duration": 0}, "duration must be a positive number"),
    ({"tol": -1}, "tol must be a positive number"),
    ({"rate_tol": 0}, "rate_tol must be a positive number"),
    ({"settle_time": -0.1}, "settle_time must be in"),
    ({"travel": -5}, "travel must be a positive number"),
    ({"mode": "fast"}, "mode must be one of robust, time-optimal"),
    ({"shaper": "xx"}, "shaper must be one of zv, zvd, ei"),
    ({"horizon": 0}, "horizon must be at least 1"),
    ({"umax": -1300}, "umax must be a positive number"),
    ({"gains": [0.5]}, "gains must have 2 entries"),
    ({"on_board": True, "controller": "pd"}, "an on-board move runs the board's own"),
    ({"on_board": True, "controller": "deadbeat", "target": [3000.5, 1000]},
     "target must be whole counts"),
])
def test_a_bad_move_option_is_an_argument_error_before_the_rig_moves(options, message):
    kw = {"model": EXPERIMENT, "target": [3000, 1000], "duration": 0.5, **options}
    model = kw.pop("model")
    with SimRig() as rig:
        with pytest.raises(ArgumentError, match=message) as err:
            move(rig, model, **kw)
        assert not isinstance(err.value, RigError)
        assert rig.read().tolist() == [0, 0] and rig.command.tolist() == [0]


@pytest.mark.parametrize("options, message", [
    ({"excitation": "noise"}, "excitation must be one of override, prbs, chirp"),
    ({"samples": 1}, "samples must be at least 2"),
    ({"override_steps": -1}, "override_steps must be at least 0"),
    ({"premove_time": -1.0}, "premove_time must be in"),
    ({"umax": 0}, "umax must be a positive number"),
    ({"travel": 0}, "travel must be a positive number"),
    ({"duration": -2.0}, "duration must be a positive number"),
    ({"target": [9000]}, "target must have 2 entries"),
    ({"premove": 5000}, "premove must lie in -2048..2047"),
    ({"override": 1500}, "override 1500 is beyond the rig's torque limit 1300"),
    ({"gains": [1, 2, 3]}, "gains must have 2 entries"),
])
def test_a_bad_test_run_option_is_an_argument_error_and_writes_nothing(tmp_path, options,
                                                                      message):
    path = tmp_path / "t.csv"
    with SimRig() as rig:
        with pytest.raises(ArgumentError, match=message):
            test_run(rig, path, assess=False, **options)
        assert rig.read().tolist() == [0, 0]
    assert not path.exists()


@pytest.mark.parametrize("options, message", [
    ({"duration": 0}, "duration must be a positive number"),
    ({"umax": -5}, "umax must be a positive number"),
    ({"target": [1, 2, 3]}, "target must have 2 entries"),
])
def test_a_bad_session_option_is_refused_before_the_test_run(tmp_path, options, message):
    out = tmp_path / "s"
    with SimRig() as rig:
        with pytest.raises(ArgumentError, match=message):
            session(rig, out, **options)
        assert rig.read().tolist() == [0, 0]
    assert not out.exists() or not any(out.iterdir())


def test_argument_errors_are_value_errors_for_the_command_line():
    # the CLI maps ValueError to exit 2 and OSError to exit 1
    assert issubclass(ArgumentError, ValueError) and not issubclass(ArgumentError, OSError)
    assert np.isclose(EXPERIMENT.dt, 0.005)


def test_settings_and_the_old_keywords_run_the_same_move():
    from deadbeat.hardware import MoveSettings

    with SimRig() as rig:
        by_keyword = move(rig, EXPERIMENT, target=[3000, 1000], controller="deadbeat",
                          duration=0.5, tol=30.0)
    with SimRig() as rig:
        by_settings = move(rig, EXPERIMENT, target=[3000, 1000],
                           settings=MoveSettings(controller="deadbeat", duration=0.5, tol=30.0))
    assert np.array_equal(by_keyword.counts, by_settings.counts)
    assert np.array_equal(by_keyword.commands, by_settings.commands)
    assert by_settings.tol == 30.0 and by_settings.meta["settle"]["tol"] == 30.0
    # a keyword replaces the settings' field
    with SimRig() as rig:
        mixed = move(rig, EXPERIMENT, target=[3000, 1000], settings=MoveSettings(duration=0.5),
                     controller="deadbeat", tol=30.0)
    assert np.array_equal(mixed.commands, by_settings.commands)


def test_an_unknown_keyword_is_a_type_error_naming_the_fields():
    with SimRig() as rig:
        with pytest.raises(TypeError, match="unexpected keyword argument 'tolerance'"):
            move(rig, None, target=[3000, 1000], tolerance=5)
        with pytest.raises(TypeError, match="settings must be a TestRunSettings"):
            test_run(rig, "never.csv", {"samples": 41})


def test_the_settings_defaults_are_the_papers_procedure():
    from deadbeat.hardware import TestRunSettings
    from deadbeat.hardware._excitation import EXCITATIONS
    from deadbeat.hardware._settings import TEST_RUN_EXCITATIONS

    s = TestRunSettings()
    # EXPERIMENTS, "The Identification Step": -448 held, then +448 for six of 41 samples,
    # the PD law (0.5 on motor position error, 3 on the motor difference) aimed at 9000/3000
    assert (s.premove, s.override, s.override_steps, s.samples) == (-448, 448, 6, 41)
    assert s.gains == (0.5, 3.0) and s.target == (9000.0, 3000.0)
    assert TEST_RUN_EXCITATIONS == EXCITATIONS


def test_the_command_line_takes_its_defaults_from_the_settings():
    import inspect

    from deadbeat._cli.hardware import move_cmd, test_run_cmd
    from deadbeat.hardware import MoveSettings, TestRunSettings

    def default(fn, name):
        return inspect.signature(fn).parameters[name].default.default

    m, t = MoveSettings(), TestRunSettings()
    assert default(move_cmd, "tol") == m.tol and default(move_cmd, "travel") == m.travel
    assert default(move_cmd, "duration") == m.duration
    assert [float(g) for g in default(move_cmd, "gains").split(",")] == list(m.gains)
    assert default(test_run_cmd, "samples") == t.samples
    assert [float(v) for v in default(test_run_cmd, "target").split(",")] == list(t.target)
