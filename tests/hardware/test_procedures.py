"""The paper's experimental findings on the simulated rig, through the operator's procedures."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deadbeat.errors import ArgumentError, RigError
from deadbeat.hardware import MoveAborted, SimRig, move, oscillation_period, session, test_run
from deadbeat.models import DiscreteModel, identify, read_log

#: The paper's identified belt period (EXPERIMENTS, eq. 19), s; the issue's tolerance.
PAPER_BELT_PERIOD = 0.11
BELT_PERIOD_RTOL = 0.10
#: The paper's Figs. 8-9 move: 3000 motor and 1000 load counts from rest.
FIG8_TARGET = (3000, 1000)


@pytest.fixture(scope="module")
def test_run_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("rig") / "test-run.csv"
    with SimRig() as rig:
        run = test_run(rig, path)
        assert rig.command.tolist() == [0]
    return run


@pytest.fixture(scope="module")
def identified(test_run_log):
    # the paper's run, clipped at the torque limit, leaves the rigid-body pole a complex pair
    # (identify warns); imposing it, as the warning says, is the model the rig runs on
    return identify(test_run_log.path, unit_eigenvalue=True)


def test_test_run_log_is_what_identify_reads(test_run_log):
    log = read_log(test_run_log.path)
    assert log.rows == 41 and test_run_log.rows == 41
    assert log.meta["inputs"] == ["dac"] and log.meta["positions"] == ["motor", "load"]
    assert log.meta["dt"] == 0.005 and log.meta["target"] == [9000, 3000]
    assert log.meta["rig"]["counts_per_rev"] == 86400
    dac = log.column("dac")
    np.testing.assert_array_equal(dac[:6], 448)  # the override
    # then the PD law u = 0.5 (x1 - 9000) + 3 (x1(k) - x1(k-1)), rounded, within the rig's
    # torque limit (1300 counts on the simulated rig, not the DAC's 2048), which the log
    # records for identify
    assert log.meta["umax"] == [1300.0]
    x1 = log.column("motor")
    v = 0.5 * (x1[6:40] - 9000) + 3 * (x1[6:40] - x1[5:39])
    pd = np.clip(np.sign(v) * np.floor(np.abs(v) + 0.5), -1300, 1300)  # half away from zero
    np.testing.assert_array_equal(dac[6:40], pd)
    assert dac[-1] == 0
    np.testing.assert_array_equal([log.column("motor")[0], log.column("load")[0]], [0, 0])
    # the pre-move left it moving: the counters change from the first sample
    assert x1[1] != 0


@pytest.mark.parametrize("robust", [False, True])
def test_identification_finds_the_belt_period(test_run_log, robust):
    res = identify(test_run_log.path, robust=robust)
    period = oscillation_period(res.model)
    assert period == pytest.approx(PAPER_BELT_PERIOD, rel=BELT_PERIOD_RTOL)
    assert res.model.B[0, 0] < 0  # a positive command turns the counters down, as on the paper's
    assert res.model.states == ("motor", "load", "motor_diff", "load_diff")


def _first_within(counts, target, frac=0.1):
    e = np.abs(counts[:, 0] - target[0])
    return int(np.argmax(e < frac * abs(target[0])))


def test_pd_move_is_underdamped():
    with SimRig() as rig:
        fig8 = move(rig, None, target=FIG8_TARGET, controller="pd", duration=3.0)
    with SimRig() as rig:
        big = move(rig, None, target=(9000, 3000), controller="pd", duration=3.0)
    assert fig8.overshoot[1] > 0.02  # the load overshoots its 1000 counts
    assert big.overshoot[0] > 0.05  # the test run's PD aim: the motor overshoots too
    assert fig8.peak_command == 1500  # 0.5 x 3000: the PD law's first command


def test_deadbeat_move_is_fast_then_oscillates_without_settling(identified):
    with SimRig() as rig:
        pd = move(rig, None, target=FIG8_TARGET, controller="pd", duration=3.0)
    with SimRig() as rig:
        db = move(rig, identified.model, target=FIG8_TARGET, controller="deadbeat", duration=3.0)
        assert rig.command.tolist() == [0]
    # near the target (within 10 % of the move) much sooner than the PD law (Fig. 9 vs Fig. 8)
    assert _first_within(db.counts, FIG8_TARGET) < 0.6 * _first_within(pd.counts, FIG8_TARGET)
    assert db.settled_step is None and db.limit_cycle
    assert db.peak_command == 2048  # bang-bang at the DAC limits
    # the oscillation does not decay: the last second swings as wide as the one before
    last, before = db.counts[-200:, 0], db.counts[-400:-200, 0]
    assert np.ptp(last) > 0.5 * np.ptp(before) > 200


def test_saturating_move_settles_without_a_limit_cycle(identified):
    from deadbeat.hardware import rig_terminal_horizon
    from deadbeat.hardware._judge import DEFAULT_TOL

    with SimRig() as rig:
        sat = move(rig, identified.model, target=FIG8_TARGET, controller="saturating",
                   duration=3.0)
        assert rig.command.tolist() == [0]
    with SimRig() as rig:
        db = move(rig, identified.model, target=FIG8_TARGET, controller="deadbeat", duration=3.0)
    assert sat.settled_step is not None and not sat.limit_cycle
    assert sat.reason == "stopped"  # settled for the settle time, then the move ended
    # within a few counts: what stiction (350 DAC counts) and backlash (120 counts) allow
    assert np.all(np.abs(sat.final_error) <= DEFAULT_TOL)
    assert sat.peak_command <= 1300  # the rig's real limit, never more
    assert db.limit_cycle and db.peak_command == 2048
    # the load is in the tolerance band within twice the bounded minimum time of the model
    # (35 steps at |u| <= 1300; the rig adds friction, backlash and torque saturation)
    from deadbeat.synthesis import min_time_sequence

    x0 = [-FIG8_TARGET[0], -FIG8_TARGET[1], 0.0, 0.0]
    fastest = min_time_sequence(identified.model, x0, umax=1300.0, max_horizon=200).steps
    in_band = int(np.argmax(np.abs(sat.counts[:, 1] - FIG8_TARGET[1]) <= DEFAULT_TOL))
    assert 0 < in_band <= 2 * fastest
    assert sat.meta["terminal_horizon"] == rig_terminal_horizon(identified.model) == 26


def test_synthesis_default_horizon_chatters_on_the_rig(identified):
    # why the rig picks a longer terminal horizon: the default law is too stiff for the
    # gearhead's backlash and stiction, and chatters between the limits around the target
    with SimRig() as rig:
        # 3 s, as the other verification moves: the last second holds 16 periods of the
        # bang-bang chatter, whose per-period peaks scatter by about 20%, enough for the
        # shared limit-cycle rule's 2%-per-period trend (a 1.5 s run leaves 12 and reads as
        # decaying; from 2 s on it is a limit cycle)
        stiff = move(rig, identified.model, target=FIG8_TARGET, controller="saturating",
                     duration=3.0, horizon=8)
    assert stiff.settled_step is None and stiff.limit_cycle
    assert np.abs(stiff.commands[-100:]).max() == 1300


def test_shaped_move_excites_the_belt_less_than_pd(identified):
    with SimRig() as rig:
        pd = move(rig, None, target=FIG8_TARGET, controller="pd", duration=2.0)
    with SimRig() as rig:
        shaped = move(rig, identified.model, target=FIG8_TARGET, controller="shaped",
                      duration=2.0)
    assert shaped.overshoot[1] < 0.5 * pd.overshoot[1]  # the load swings past much less
    assert shaped.peak_command < pd.peak_command
    assert shaped.meta["shaper"] == "zv" and len(shaped.meta["shaper_times"]) == 2


def test_move_logs_and_summarises(tmp_path, identified):
    path = tmp_path / "move.csv"
    with SimRig() as rig:
        res = move(rig, identified.model, target=FIG8_TARGET, controller="deadbeat",
                   duration=0.5, log=path)
    log = read_log(path)
    assert log.rows == res.counts.shape[0] == 101
    assert log.meta["controller"] == "deadbeat" and len(log.meta["gains"][0]) == 4
    s = res.summary()
    assert {"settled_step", "final_error", "peak_command", "limit_cycle", "timing"} <= set(s)
    json.dumps(s)
    np.testing.assert_array_equal(s["final_error"], res.counts[-1] - np.array(FIG8_TARGET))


def test_move_bad_input(tmp_path, identified):
    path = tmp_path / "exists.csv"
    path.write_text("keep me")
    with SimRig() as rig:
        with pytest.raises(ArgumentError, match="controller must be one of pd, deadbeat, "
                           "saturating, shaped, got 'lqr'"):
            move(rig, identified.model, target=FIG8_TARGET, controller="lqr")
        with pytest.raises(ArgumentError, match="the deadbeat controller needs a model"):
            move(rig, None, target=FIG8_TARGET, controller="deadbeat")
        two = DiscreteModel([[1.0, 0.1], [0.0, 1.0]], [[0.0], [0.1]], 0.005)
        with pytest.raises(ArgumentError, match="need a 4-state, 1-input model"):
            move(rig, two, target=FIG8_TARGET, controller="deadbeat")
        slow = DiscreteModel(identified.model.A, identified.model.B, 0.01)
        with pytest.raises(ArgumentError,
                           match="sample time 0.01 s differs from the rig's 0.005 s"):
            move(rig, slow, target=FIG8_TARGET, controller="deadbeat")
        with pytest.raises(ArgumentError, match="target must have 2 entries"):
            move(rig, None, target=[1.0], controller="pd")
        with pytest.raises(FileExistsError, match="exists"):
            move(rig, None, target=FIG8_TARGET, log=path)
        assert rig.plant.time == 0.0  # nothing moved
    assert path.read_text() == "keep me"


def test_test_run_refuses_to_overwrite_before_moving(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("x")
    with SimRig() as rig:
        with pytest.raises(FileExistsError):
            test_run(rig, path)
        assert rig.plant.time == 0.0
        with pytest.raises(ArgumentError, match=r"premove must lie in -2048\.\.2047"):
            test_run(rig, tmp_path / "u.csv", premove=-3000)


def test_session_runs_the_whole_procedure(tmp_path):
    out = tmp_path / "session"
    with SimRig() as rig:
        res = session(rig, out, duration=3.0)
    for name in ("test-run.csv", "model.json", "move-pd.csv", "move-deadbeat.csv", "report.html",
                 "report.md", "fit.png", "moves.png"):
        assert (out / name).is_file(), name
    assert res.belt_period == pytest.approx(PAPER_BELT_PERIOD, rel=BELT_PERIOD_RTOL)
    assert DiscreteModel.load(out / "model.json").A.shape == (4, 4)
    assert res.moves["deadbeat"].limit_cycle
    assert set(res.moves) == {"pd", "deadbeat", "saturating", "shaped"}
    # after the test run and two other moves (backlash and belt wherever they were left)
    sat = res.moves["saturating"]
    assert sat.settled_step is not None and not sat.limit_cycle
    json.dumps(res.summary())
    with SimRig() as rig, pytest.raises(FileExistsError, match="not empty"):
        session(rig, out)


def test_a_spurious_counter_read_spoils_plain_identification_and_robust_skips_it(tmp_path):
    # The paper's complaint: "occasionally there would appear a totally spurious data point".
    from deadbeat.hardware import load_simrig_config

    cfg = load_simrig_config(spurious_rate=0.03, seed=2)
    with SimRig(cfg) as rig:
        test_run(rig, tmp_path / "glitch.csv")
    with SimRig(load_simrig_config(seed=2)) as rig:
        test_run(rig, tmp_path / "clean.csv")
    glitch, clean = read_log(tmp_path / "glitch.csv"), read_log(tmp_path / "clean.csv")
    diff = np.flatnonzero(np.any(glitch.data[:, 2:4] != clean.data[:, 2:4], axis=1))
    assert diff.tolist() == [11]  # this seed garbles exactly one read
    plain_model = identify(glitch).model
    # one bad point ruins the plain fit: its belt mode (the lightly damped pair) is off by
    # more than the tolerance the robust fit meets, and it grows a real negative eigenvalue,
    # a sign flip every sample that no belt has
    plain = oscillation_period(plain_model)
    assert abs(plain / PAPER_BELT_PERIOD - 1) > BELT_PERIOD_RTOL
    ev = np.linalg.eigvals(plain_model.A)
    assert np.any((np.abs(ev.imag) < 1e-12) & (ev.real < 0))
    robust = identify(glitch, robust=True)
    assert 11 in robust.outliers
    assert oscillation_period(robust.model) == pytest.approx(PAPER_BELT_PERIOD,
                                                             rel=BELT_PERIOD_RTOL)


def test_session_reports_a_failed_move_and_carries_on(tmp_path, monkeypatch):
    from deadbeat.hardware import _session

    real_move = _session.move

    def flaky_move(rig, model, *, controller, **kw):
        if controller == "saturating":
            raise RigError("the saturating move ended early: 5 overruns in a row (test)")
        return real_move(rig, model, controller=controller, **kw)

    monkeypatch.setattr(_session, "move", flaky_move)
    with SimRig() as rig:
        # the other moves run and the report is written, but the session fails, naming the move
        with pytest.raises(MoveAborted, match=r"^the saturating move ended early: 5 overruns in "
                           r"a row \(test\); the other moves and the report are in ") as err:
            session(rig, tmp_path / "s", duration=0.5)
        assert rig.command.tolist() == [0]
    assert set(err.value.moves) == {"saturating"}
    res = err.value.result
    assert set(res.moves) == {"pd", "deadbeat", "shaped"}
    assert any(n.startswith("the saturating move ended early") for n in res.notes)
    assert "Note: the saturating move ended early" in (tmp_path / "s" / "report.md").read_text()
