"""Designed test runs on the simulated rig (issue 18, items 3 and 5)."""

from __future__ import annotations

import math
import warnings
from dataclasses import replace

import numpy as np
import pytest

from deadbeat.errors import ArgumentError
from deadbeat.hardware import SimRig, design_excitation, load_simrig_config, test_run
from deadbeat.models import (
    ContinuousModel,
    IdentificationWarning,
    identify,
    identify_greybox,
    read_log,
)
from deadbeat.synthesis import deadbeat_gain

RIG = load_simrig_config()
FREE = ("k", "c", "J2", "b1", "b2")


def designed(tmp_path, kind, cfg=RIG, **kw):
    with SimRig(cfg) as rig:
        return test_run(rig, tmp_path / f"{kind}.csv", excitation=kind, force=True, **kw)


def greybox(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        return identify_greybox(path, "rig-joint", free=FREE, robust=True, offset=True)


@pytest.fixture(scope="module")
def prbs_run(tmp_path_factory):
    return designed(tmp_path_factory.mktemp("prbs"), "prbs")


@pytest.fixture(scope="module")
def chirp_run(tmp_path_factory):
    return designed(tmp_path_factory.mktemp("chirp"), "chirp")


def test_the_design_from_the_limits_alone():
    d = design_excitation("prbs", dt=0.005, duration=2.0, umax=1300, travel=86400)
    assert d.samples == 401 and d.premove_samples == 80
    # the pre-move's half and the logged run at the cruise speed use 85% of the travel
    assert d.cruise_speed * (d.samples + d.premove_samples / 2) == pytest.approx(0.85 * 86400)
    assert design_excitation("override", dt=0.005, duration=0.2, umax=1300,
                             travel=1).cruise_speed == 0
    with pytest.raises(ArgumentError, match="excitation must be one of override, prbs, chirp"):
        design_excitation("sweep", dt=0.005, duration=2, umax=1300, travel=1)
    with pytest.raises(ArgumentError, match="duration must be a positive number"):
        design_excitation("prbs", dt=0.005, duration=-1, umax=1300, travel=1)


@pytest.mark.parametrize("kind", ["prbs", "chirp"])
def test_a_designed_run_stays_within_the_rigs_limits_and_one_direction(kind, request):
    run = request.getfixturevalue(f"{kind}_run")
    log = read_log(run.path)
    assert (log.rows - 1) * log.meta["dt"] <= 2.0  # at most 2 s logged
    dac = log.column("dac")
    assert np.abs(dac).max() <= RIG.torque_limit_counts  # 1300, not the DAC's 2048
    assert log.meta["umax"] == [RIG.torque_limit_counts] and log.meta["offset"] is True
    motor = log.column("motor")
    assert np.abs(motor).max() <= 86400 and np.abs(log.column("load")).max() <= 86400
    steps = np.diff(motor)
    assert np.all(steps < 0) or np.all(steps > 0)  # never reverses: Coulomb friction constant
    # the motor is always pushed the same way, the backlash stays closed (the last row's
    # command is never used: the loop ends with 0)
    assert dac[:-1].min() > 0
    assert log.meta["excitation"]["kind"] == kind


def test_the_run_reports_how_well_it_knows_the_belt_mode(prbs_run):
    belt = prbs_run.belt_mode
    assert belt is not None
    assert 0 < belt.period_se < 0.05 * belt.period and 0 < belt.damping_se < 0.5
    assert prbs_run.warnings == ()


def test_black_box_of_a_designed_run_within_two_percent(prbs_run):
    true_period = RIG.belt_mode()[0]
    res = identify(prbs_run.path, robust=True)
    assert abs(res.modes[0].period / true_period - 1) < 0.02
    assert prbs_run.belt_mode.period == pytest.approx(res.modes[0].period, rel=1e-12)


@pytest.mark.parametrize("kind", ["prbs", "chirp"])
def test_grey_box_of_a_designed_run_within_one_percent(kind, request):
    run = request.getfixturevalue(f"{kind}_run")
    period, damping = RIG.belt_mode()
    res = greybox(run.path)
    assert abs(res.modes[0].period / period - 1) < 0.01
    assert abs(res.modes[0].damping - damping) < 0.05
    assert res.warnings == ()


def _counts_to_rig(model):
    """The rig's linear model (rad, DAC counts) discretized, and the map from the energy
    file's counts coordinates to it."""
    Ac, Bc = RIG.linear_model()
    rig = ContinuousModel(Ac, Bc).discretize(model.dt)
    rad = RIG.encoder_sign * 2 * math.pi / RIG.counts_per_rev  # rad per count, signed
    return rig, rad


def test_the_rigs_differencing_controller_needs_the_input_memory(prbs_run):
    """The grey-box deadbeat gain settles the rig's linear model in the model's own states
    (tests/models/test_identify.py::test_experiment_fit_gain_settles_true_model); the rig's
    controllers use
    the counter differences, and a differenced-state model misses the zero-order hold's
    term in the previous input. Even from the grey-box model, the deadbeat gain of its
    differenced form destabilizes the rig's linear model; the same deadbeat law fed by the
    state rebuilt from p(k), p(k-1) and u(k-1) settles it."""
    res = greybox(prbs_run.path)
    rig, rad = _counts_to_rig(res.physical)
    C = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]]) / rad  # rad -> counts
    # the differencing controller u = G [p, p - p_prev] on the true plant: state [xi, p_prev]
    G = deadbeat_gain(res.model.A, res.model.B).G
    Gp, Gd = G[:, :2], G[:, 2:]
    M = np.zeros((6, 6))
    M[:4, :4] = rig.A + rig.B @ ((Gp + Gd) @ C)
    M[:4, 4:] = -rig.B @ Gd
    M[4:, :4] = C
    assert max(abs(np.linalg.eigvals(M))) > 1.5
    # the state rebuilt from positions and the previous command: state [xi, p_prev, u_prev]
    Ad, Bd = res.physical.A, res.physical.B
    K = deadbeat_gain(Ad, Bd).G
    Cc = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    Ai = np.linalg.inv(Ad)
    L = K @ np.linalg.inv(np.r_[Cc, Cc @ Ai])
    E = Cc @ Ai @ Bd  # p(k-1) = C Ad^-1 xi(k) - E u(k-1)
    Lp, Lq = L[:, :2], L[:, 2:]
    N = np.zeros((7, 7))
    N[:4, :4] = rig.A + rig.B @ (Lp @ C)
    N[:4, 4:6] = rig.B @ Lq
    N[:4, 6:] = rig.B @ (Lq @ E)
    N[4:6, :4] = C
    N[6, :4], N[6, 4:6], N[6, 6:] = (Lp @ C)[0], Lq[0], (Lq @ E)[0]
    assert max(abs(np.linalg.eigvals(N))) < 0.5


@pytest.mark.parametrize("changes", [
    {"belt_stiffness": 25000.0, "disk_mass_lb": 7.0},
    {"belt_stiffness": 12000.0, "belt_damping": 260.0},
    {"kinetic_friction_counts": 340.0, "static_friction_counts": 380.0, "load_viscous": 1.2},
], ids=["stiff belt, light load", "soft belt, more damping", "more friction"])
def test_grey_box_finds_other_rigs(tmp_path, changes):
    """The identification never reads the simulated rig's configuration: other belts and
    loads than the file's design values are found from the log alone."""
    cfg = replace(RIG, **changes)
    run = designed(tmp_path, "prbs", cfg)
    period, damping = cfg.belt_mode()
    res = greybox(run.path)
    assert abs(res.modes[0].period / period - 1) < 0.01
    assert abs(res.modes[0].damping - damping) < 0.05


def test_the_paper_run_keeps_its_commands_within_the_torque_limit(tmp_path):
    with SimRig() as rig:
        run = test_run(rig, tmp_path / "p.csv")
    log = read_log(run.path)
    assert np.abs(log.column("dac")).max() == 1300  # the PD law saturates at the limit
    assert run.belt_mode is not None and run.warnings  # a short run: warned
    with SimRig() as rig:
        with pytest.raises(ArgumentError, match="override 1400 is beyond the rig's torque limit"):
            test_run(rig, tmp_path / "q.csv", override=1400)
        with pytest.raises(ArgumentError, match="excitation must be one of"):
            test_run(rig, tmp_path / "r.csv", excitation="steps")
