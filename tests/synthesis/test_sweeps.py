"""The paper's desaturation studies on the flexible arm (library file)."""

from __future__ import annotations

import numpy as np
import pytest

import deadbeat.synthesis
from deadbeat.errors import InfeasibleError, ModelError
from deadbeat.models import ContinuousModel, continuous_model, load_model
from deadbeat.synthesis import (
    bang_bang_torque,
    deadbeat_sequence,
    dt_sweep,
    steps_sweep,
    switch_on_sweep,
)

ARM = "flexible-arm"
ARM_X0 = [-0.0389, 1.08, 0.0, 0.0]
#: Table 2's initial condition (after the 0..1 bang-bang manoeuvre).
TABLE2_X0 = [0.0014, 0.00015, -0.00013, -0.000014]
PERIOD = 1 / 7  # normalized time
MU = 0.009 / 0.099  # M R^2 / (I + M R^2)


@pytest.fixture(scope="module")
def sweep():
    # 0.01 .. 0.139 in steps of 0.001, and 0.98 of the period (= 0.14)
    dts = np.concatenate([np.round(np.arange(0.010, 0.1395, 0.001), 6), [0.98 * PERIOD]])
    return dt_sweep(ARM, ARM_X0, dts)


def test_dt_sweep_redicretizes_the_model_file():
    s = dt_sweep(ARM, ARM_X0, [0.05, 0.12])
    for dt, seq in zip(s.dts, s.sequences, strict=True):
        direct = deadbeat_sequence(load_model(ARM, dt=dt), ARM_X0)
        np.testing.assert_allclose(seq.U, direct.U, rtol=1e-10)
        assert seq.dt == dt
    assert s.steps == 4
    assert s.periods == pytest.approx((PERIOD,), rel=1e-12)


def test_dt_sweep_minimum_lies_between_0_4_and_0_75_of_the_period(sweep):
    ratio = sweep.best_dt / PERIOD
    assert 0.4 <= ratio <= 0.75
    assert sweep.min_peak < 10  # 8.2 at dt = 0.09


def test_dt_sweep_rises_steeply_toward_the_period(sweep):
    assert sweep.peaks[-1] > 100 * sweep.min_peak  # at 0.98 of the period
    late = sweep.dts > sweep.best_dt
    assert np.all(np.diff(sweep.peaks[late][-20:]) > 0)  # monotone over the last 20 samples


def test_dt_sweep_falls_steeply_much_faster_than_halving(sweep):
    # The paper: "for very small sample times doubling T halves the peak". On this model the
    # 4-step deadbeat peak falls at least like dt^-4 there: each doubling of dt below 0.02
    # (a seventh of the period) divides it by more than 2^4, not by 2.
    small = dt_sweep(ARM, ARM_X0, [0.0025, 0.005, 0.01, 0.02])
    ratios = small.peaks[:-1] / small.peaks[1:]
    assert np.all(ratios > 16)
    # and from 0.01 to 0.05 it falls all along (sampled every 0.005; on a finer grid the
    # peak has small bumps where the largest entry of U changes), by more than 200 in all
    coarse = np.isin(np.round(sweep.dts, 6), np.round(np.arange(0.01, 0.0505, 0.005), 6))
    assert coarse.sum() == 9
    assert np.all(np.diff(sweep.peaks[coarse]) < 0)
    assert sweep.peaks[coarse][0] / sweep.peaks[coarse][-1] > 200


def test_steps_sweep_total_time_nearly_invariant():
    s = steps_sweep(ARM, TABLE2_X0, range(4, 10), level=2.0, dt_range=(0.004, 0.06), grid=80)
    np.testing.assert_allclose(s.peaks, 2.0, rtol=1e-9)
    assert s.steps.tolist() == list(range(4, 10))
    assert np.all(np.diff(s.dts) < 0)  # more steps, shorter steps
    np.testing.assert_allclose(s.totals, s.steps * s.dts)
    assert s.spread < 0.15
    for seq in s.sequences:
        assert seq.final_error_norm < 1e-12


def test_steps_sweep_errors():
    with pytest.raises(InfeasibleError, match="stays above level 1e-06.*raise the level"):
        steps_sweep(ARM, TABLE2_X0, [4], level=1e-6, dt_range=(0.004, 0.06), grid=10)
    with pytest.raises(InfeasibleError, match="already .* <= level.*lower dt_range"):
        steps_sweep(ARM, TABLE2_X0, [4], level=1e6, dt_range=(0.004, 0.06), grid=10)
    with pytest.raises(ModelError, match="dt_range must be two sample times"):
        steps_sweep(ARM, TABLE2_X0, [4], level=2, dt_range=(0.06, 0.004))
    with pytest.raises(ModelError, match="level must be a positive"):
        steps_sweep(ARM, TABLE2_X0, [4], level=-2, dt_range=(0.004, 0.06))


def test_bang_bang_moves_a_rigid_body_to_rest():
    bb = bang_bang_torque(0.6313, 1.0, inertia=1.1)
    assert bb.level == pytest.approx(2.778, abs=1e-3)  # the paper's 2.78
    assert bb.switch_time == 0.5
    pos, vel = bb.rigid_state(1.0)
    assert pos == pytest.approx(0.6313, rel=1e-14) and vel == pytest.approx(0, abs=1e-14)
    np.testing.assert_array_equal(bb.torque([-0.1, 0.2, 0.5, 0.99, 1.0, 3.0]),
                                  [0, bb.level, -bb.level, -bb.level, 0, 0])
    back = bang_bang_torque(-1.0, 2.0)
    assert back.level == -1.0 and back.rigid_state(2.0)[0] == pytest.approx(-1.0)


def test_switch_on_rigid_body_exactly_at_rest_at_the_end():
    # a rigid body: switched on at the end of the manoeuvre, nothing is left to do
    rigid = ContinuousModel([[0, 1], [0, 0]], [[0], [1 / 2.0]])
    bb = bang_bang_torque(0.8, 1.0, inertia=2.0)
    s = switch_on_sweep(rigid, bb, [0.25, 0.75, 1.0], dt=0.1)
    for t, e in zip(s.times, s.errors, strict=True):
        pos, vel = bb.rigid_state(t)
        np.testing.assert_allclose(e, [pos - 0.8, vel], atol=1e-14)
    assert s.peaks[-1] < 1e-12
    assert s.peaks[0] > s.peaks[1] > s.peaks[2]


def test_switch_on_flexible_arm_rigid_mode_arrives():
    # the bang-bang is designed for the rigid mode phi = theta + mu psi: at the end only the
    # vibration is left, and the peak depends on its phase when the controller starts
    bb = bang_bang_torque(0.6313, 1.0, inertia=1 / (1 - MU))
    times = np.linspace(0.9, 1.2, 13)
    s = switch_on_sweep(ARM, bb, times, dt=0.09)
    after = s.times >= 1.0
    rigid_pos = s.errors[:, 0] + MU * s.errors[:, 2]
    rigid_vel = s.errors[:, 1] + MU * s.errors[:, 3]
    np.testing.assert_allclose(rigid_pos[after], 0, atol=1e-12)
    np.testing.assert_allclose(rigid_vel[after], 0, atol=1e-12)
    assert np.all(np.abs(rigid_pos[~after]) > 1e-4)
    # coasting with a free vibration: the peak is periodic with the period
    s2 = switch_on_sweep(ARM, bb, [1.05, 1.05 + PERIOD], dt=0.09)
    assert s2.peaks[0] == pytest.approx(s2.peaks[1], rel=1e-8)
    assert s.peaks.max() > 1.2 * s.peaks[after].min()


def test_sweep_needs_a_continuous_model():
    with pytest.raises(ModelError, match="'experiment' is a discrete model without"):
        dt_sweep("experiment", [1, 0, 0, 0], [0.005])
    with pytest.raises(ModelError, match="dts must be positive"):
        dt_sweep(ARM, ARM_X0, [0.1, -0.1])
    assert continuous_model(load_model(ARM)).n == 4


def test_synthesis_continuous_model_is_a_deprecated_alias_of_the_models_resolver():
    with pytest.warns(DeprecationWarning, match="use deadbeat.models.continuous_model"):
        cm = deadbeat.synthesis.continuous_model(ARM)
    np.testing.assert_array_equal(cm.Ac, continuous_model(ARM).Ac)


def test_bang_bang_errors():
    with pytest.raises(ModelError, match="duration and inertia must be positive"):
        bang_bang_torque(1.0, 0.0)
    with pytest.raises(ModelError, match=r"switch_time must lie in \[0, duration"):
        bang_bang_torque(1.0, 1.0, switch_time=1.5)
    with pytest.raises(ModelError, match="times must be switch-on times"):
        switch_on_sweep(ARM, bang_bang_torque(1.0, 1.0), [-1.0], dt=0.1)


def test_energy_file_without_a_sample_time_can_be_swept(tmp_path):
    # a sweep chooses the sample times itself: the file needs no [discretization] dt
    path = tmp_path / "mass.toml"
    path.write_text('name = "mass"\ncoordinates = ["q"]\ninputs = ["u"]\n'
                    '[energy]\nkinetic = "q_dot**2/2"\n[forces]\nq = "u"\n')
    cm = continuous_model(str(path))
    np.testing.assert_array_equal(cm.Ac, [[0.0, 1.0], [0.0, 0.0]])
    s = dt_sweep(str(path), [1.0, 0.0], [0.1, 0.2])
    # double integrator, deadbeat from rest at 1: u = -1/dt^2, +1/dt^2
    np.testing.assert_allclose([r["peak"] for r in s.rows()], [100.0, 25.0], rtol=1e-9)
