"""The release controller (ReleaseController): its physics, its programs, and its moves.

The coast endpoint is checked against the drive's own free dynamics (it must not move while
the mesh carries no torque, and the free coast must end on it), the kick against the motor
side's closed-form motion, the plan's programs against an independent cvxpy formulation of
the same problem (Clarabel behind a different modelling layer), and the controller on the
simulated rig through ``deadbeat.hardware.move`` with a model identified there.
"""

from __future__ import annotations

import math
from dataclasses import replace

import cvxpy as cp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deadbeat.errors import ArgumentError, ModelError
from deadbeat.synthesis import HybridDrive, ReleaseController
from deadbeat.synthesis import _release as rl
from deadbeat.synthesis import _release_plan as rp


@pytest.fixture(scope="module")
def drive(rig_model):
    nl = ReleaseController(rig_model).nonlinearities
    return HybridDrive.from_meta(rig_model.meta["rig_drive"]["parameters"],
                                 coulomb=nl.coulomb[0], backlash_counts=nl.backlash,
                                 dt=rig_model.dt)


def paper_drive(**changes) -> HybridDrive:
    p = dict(J1=5.5e-3, Jp=1e-3, J2=0.151, k=35400.0, c=187.0, b1=0.03, b2=0.81, kt=1.2e-3,
             r3=0.02, r4=0.06, coulomb=320.0, half_gap=0.5 * math.radians(0.5), dt=0.005)
    p.update(changes)
    return HybridDrive(**p)


drives = st.builds(
    paper_drive,
    J2=st.floats(0.05, 0.5), k=st.floats(1e4, 1e5), c=st.floats(20.0, 400.0),
    b2=st.floats(0.2, 3.0), Jp=st.floats(2e-4, 3e-3), r4=st.floats(0.03, 0.1))


@settings(max_examples=40, deadline=None)
@given(d=drives, seed=st.integers(0, 2**31 - 1))
def test_the_coast_endpoint_is_frozen_in_the_free_coast_and_is_where_it_ends(d, seed):
    rng = np.random.default_rng(seed)
    # pulley and load moving, the belt stretched, the motor side out of the way
    x = np.array([0.0, 0.0, 0.0, rng.normal(0, 2.0), rng.normal(0, 1e-3), rng.normal(0, 0.5)])
    A = d.A["free"].copy()
    A[:2] = 0.0  # the motor side plays no part: no mesh torque on the pulley
    e0 = float(d.endpoint_row @ x)
    scale = abs(e0) + float(np.abs(x).max())
    for _ in range(50):
        x = A @ x
        assert d.endpoint_row @ x == pytest.approx(e0, abs=1e-9 * scale)
    # on until the belt's ringing and the drag's decay are both over (5 s per product)
    chunk = np.linalg.matrix_power(A, 1024)
    for _ in range(10_000):
        x = chunk @ x
        if abs(x[3]) + abs(x[5]) <= 1e-10 * scale:  # the coast left: tau times this
            break
    # at rest, where E said (pulley angle: rho times the load's)
    assert x[2] == pytest.approx(e0, abs=1e-6 * scale)
    assert d.rho * x[4] == pytest.approx(e0, abs=1e-6 * scale)


@settings(max_examples=60, deadline=None)
@given(v0=st.floats(0.0, 0.5), gap=st.floats(0.02, 0.05), coast=st.floats(0.0, 0.02))
def test_the_kick_parks_the_motor_side_between_the_flanks_after_the_coast(v0, gap, coast):
    d = paper_drive(half_gap=gap)
    end = 0.0
    x = np.array([-coast - gap, v0, -coast, 0.2, -coast / d.rho, 0.2 / d.rho])
    u = rl.kick(d, x, end)
    fc = d.coulomb * d.kt
    a1 = (d.kt * u - fc) / d.Jm
    v1 = v0 + a1 * d.dt
    assert v1 > 0
    stop = x[0] + v0 * d.dt + 0.5 * a1 * d.dt**2 + v1**2 / (2 * fc / d.Jm)
    t_stop = d.dt + v1 / (fc / d.Jm)
    pulley = end - (end - x[2]) * math.exp(-t_stop / d.coast_tau)
    # the aim: half-way between the pulley's place at the stop and the coast's end
    assert stop == pytest.approx(0.5 * (pulley + end), abs=1e-9)
    assert stop < pulley + gap and stop > end - gap


def cvxpy_plan(d: HybridDrive, N, kr, m, x0, xT, *, umax, u_start=0.0, soft=False):
    """The release program written directly in cvxpy: the reference of ``solve_plan``."""
    u = cp.Variable(N)
    ph = ["contact" if (k < kr or k >= kr + m) else "free" for k in range(N)]
    xs = [x0]
    for k in range(N):
        xs.append(d.A[ph[k]] @ xs[-1] + d.B[ph[k]] * u[k])
    g = []
    for k in range(N):
        x, xn = xs[k], xs[k + 1]
        tg = d.torque_row @ x + d.torque_gain * u[k]
        if ph[k] == "contact":
            if k < kr:
                g.append((rp.TORQUE_MARGIN if k > 0 else 0.0) - tg)
            elif k < N - rl.TAIL:
                g.append(tg + rp.TORQUE_MARGIN)
            else:
                g += [tg, -tg - rl.TAIL_TORQUE]
            if k > kr + m:
                g.append(xs[k + 1][3] - xs[k][3])
        else:
            if k == kr and kr > 0:
                g.append(tg + rp.TORQUE_MARGIN)
            g += [xn[0] - xn[2] - d.half_gap, -d.half_gap - (xn[0] - xn[2])]
        g += [-xn[1], -xn[3]]
    cons = [cp.abs(u + d.coulomb) <= umax]
    if m:
        cons += [xs[kr + m][0] - xs[kr + m][2] + d.half_gap == 0,
                 xs[kr + m][1] - xs[kr + m][3] == 0]
    cons += [xs[N][i] == xT[i] for i in (2, 3, 4, 5)]
    penalty = 0
    if soft:
        s = cp.Variable(len(g), nonneg=True)
        cons += [gi <= s[i] for i, gi in enumerate(g)]
        penalty = rp.SOFT_WEIGHT * cp.sum(s)
    else:
        cons += [gi <= 0 for gi in g]
    jerk = cp.sum_squares(cp.diff(cp.hstack([np.array([u_start]), u]), 3))
    prob = cp.Problem(cp.Minimize(penalty + jerk), cons)
    prob.solve(solver=cp.CLARABEL)
    return u.value if prob.status == "optimal" else None


def test_the_plan_is_the_program_cvxpy_solves(drive, rig_model):
    rad = float(rig_model.meta["rig_drive"]["parameters"]["rad"])
    plan = rl.plan_release(drive, 3000 * rad, umax=1300.0, count=rad)
    assert plan is not None
    ref = cvxpy_plan(drive, plan.steps, plan.reversal, plan.crossing, plan.start, plan.release,
                     umax=1300.0 - rl.PLAN_RESERVE)
    assert ref is not None
    np.testing.assert_allclose(plan.commands, ref, atol=1e-3)  # DAC counts
    # a schedule the search found infeasible is infeasible for cvxpy too
    prob = rp.PlanProblem(drive, plan.steps, plan.steps - 8, 3, 1300.0, rl.TAIL, rl.TAIL_TORQUE)
    assert rp.solve_plan(prob, plan.start, plan.release, end_command=None) is None
    assert cvxpy_plan(drive, plan.steps, plan.steps - 8, 3, plan.start, plan.release,
                      umax=1300.0) is None


def test_a_soft_replan_is_the_program_cvxpy_solves(drive, rig_model):
    rad = float(rig_model.meta["rig_drive"]["parameters"]["rad"])
    plan = rl.plan_release(drive, 3000 * rad, umax=1300.0, count=rad)
    z = plan.release.copy()
    z[2] -= 400 * rad  # 400 counts short, moving 40 counts a sample: a state off the plan
    z[3] = z[1] = 40 * rad / drive.dt
    z[0] = z[2] - drive.half_gap
    z[4] = z[2] / drive.rho + 30 * rad
    prob = rp.PlanProblem(drive, 20, 0, 0, 1300.0, rl.TAIL, rl.TAIL_TORQUE)
    got = rp.solve_plan(prob, z, plan.release, u_start=-200.0, end_command=None, soft=True)
    ref = cvxpy_plan(drive, 20, 0, 0, z, plan.release, umax=1300.0, u_start=-200.0, soft=True)
    np.testing.assert_allclose(got, ref, atol=1e-2)
    # the per-sample re-plan (matrices built once) is the same program
    replan = rp.Replan(prob, plan.release)
    np.testing.assert_allclose(replan.solve(z, -200.0), got, atol=1e-4)
    z2 = z.copy()
    z2[2] += 20 * rad
    z2[0] += 20 * rad
    np.testing.assert_allclose(
        replan.solve(z2, 150.0),
        rp.solve_plan(prob, z2, plan.release, u_start=150.0, end_command=None, soft=True),
        atol=1e-4)


def test_the_plan_ends_in_the_release_state_with_the_mesh_as_scheduled(drive, rig_model):
    rad = float(rig_model.meta["rig_drive"]["parameters"]["rad"])
    plan = rl.plan_release(drive, 9000 * rad, umax=1300.0, count=rad)
    d, kr, m = drive, plan.reversal, plan.crossing
    x = plan.start.copy()
    for k, u in enumerate(plan.commands):
        phase = "contact" if (k < kr or k >= kr + m) else "free"
        tg = d.mesh_torque(x, u)
        if phase == "contact" and 0 < k < kr:
            assert tg >= rp.TORQUE_MARGIN - 1e-6  # driving flank, definite
        if phase == "contact" and k >= kr + m:
            assert tg <= 1e-6  # braking flank
        assert abs(u + d.coulomb) <= 1300.0 - rl.PLAN_RESERVE + 1e-6
        x = d.A[phase] @ x + d.B[phase] * u
        if phase == "free":
            assert abs(x[0] - x[2]) <= d.half_gap + 1e-9
    np.testing.assert_allclose(x[2:], plan.release[2:], atol=1e-7)
    # the release state's coast ends on the target (0), at the release speed
    assert d.endpoint_row @ plan.release == pytest.approx(0.0, abs=1e-9)
    assert plan.release[3] * d.dt / rad == pytest.approx(rl.RELEASE_SPEED)
    # the horizon: a tenth over the shortest plan, which is longer than the linear bound
    assert plan.steps > 43


def test_models_without_the_drive_are_refused_by_name(rig_model):
    meta = {k: v for k, v in rig_model.meta.items() if k != "rig_drive"}
    with pytest.raises(ModelError, match=r"meta\['rig_drive'\].*rig identify"):
        ReleaseController(replace(rig_model, meta=meta))
    bad = dict(rig_model.meta["rig_drive"])
    bad["parameters"] = {**bad["parameters"], "k": "stiff"}
    with pytest.raises(ModelError, match="must be numbers"):
        ReleaseController(replace(rig_model, meta={**rig_model.meta, "rig_drive": bad}))
    bad["parameters"] = {**bad["parameters"], "k": -1.0}
    with pytest.raises(ModelError, match="positive parameters"):
        ReleaseController(replace(rig_model, meta={**rig_model.meta, "rig_drive": bad}))


def test_a_target_the_rig_cannot_hold_at_rest_is_refused_before_it_moves(rig_model):
    ctrl = ReleaseController(rig_model)
    with pytest.raises(ArgumentError, match="cannot hold it at rest"):
        ctrl.prepare([-3000.0, -900.0, 0.0, 0.0])
    from deadbeat.hardware import SimRig, move

    with SimRig() as rig:
        with pytest.raises(ArgumentError, match="cannot hold it at rest"):
            move(rig, rig_model, target=[3000, 900], controller="saturating", duration=1.0)
        assert rig.read().tolist() == [0, 0] and rig.command.tolist() == [0]


def run_move(model, target, *, start="mid", **options):
    from deadbeat.hardware import SimRig, load_simrig_config, move

    cfg = load_simrig_config()
    with SimRig(cfg) as rig:
        half = 0.5 * math.radians(cfg.backlash_deg)
        forward = math.copysign(1.0, target[0]) * cfg.encoder_sign
        rig.plant.th_m = rig.plant.th_p + {"mid": 0.0, "near": forward * half,
                                           "far": -forward * half}[start]
        return move(rig, model, target=target, controller="saturating", duration=3.0,
                    **options)


@pytest.mark.parametrize("target,start", [((3000, 1000), "mid"), ((-3000, -1000), "near"),
                                          ((9000, 3000), "mid")])
def test_a_rig_move_stops_dead_within_the_bound(rig_model, target, start):
    res = run_move(rig_model, target, start=start)
    assert res.meta["rig_controller"] == "release" and res.meta["plan"]["release"]
    assert res.settled_step is not None and res.settled_step <= 2.5 * res.bound_steps
    # where the coast ended: the pulley and the load within the robustness line's 10 counts
    assert np.all(np.abs(res.final_error) <= 10)
    # the command constant from the settled step on (the coast, 0), no limit cycle
    assert np.ptp(res.commands[res.settled_step:]) == 0 and not res.limit_cycle
    assert res.peak_command <= 1300


def test_a_move_too_short_for_the_release_runs_the_friction_backlash_controller(rig_model):
    res = run_move(rig_model, (300, 100))
    assert res.meta["plan"] == {"release": False, "steps": None, "reversal": None,
                                "crossing": None, "controller": "friction-backlash"}
    assert res.peak_command <= 1300


def test_the_controller_replays_its_move_from_the_counts(rig_model):
    """What a log's replay needs: the same commands from the same counts, after prepare."""
    from deadbeat.synthesis import CountsController

    res = run_move(rig_model, (3000, 1000))
    ctrl = ReleaseController(rig_model, umax=1300)
    cc = CountsController(ctrl, target=[3000, 1000])
    cc.reset()
    ctrl.prepare(np.r_[res.counts[0] - np.array([3000, 1000]), 0.0, 0.0])
    dac = [int(cc.step(row)[0]) for row in res.counts[:-1].astype(np.int64)]
    np.testing.assert_array_equal(dac, res.commands[:len(dac)].reshape(-1))
