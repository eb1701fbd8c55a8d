"""The rig controller (FrictionBacklashController): its settings, its plan, and its C.

The plan's properties hold on any rig model (the library's ``experiment`` and models
identified on the simulated rig): the shaped reference ends exactly at the target and at
rest, never asks for more than the plan's bound, and its motor speed rises and falls once.
The C is compiled with the strict flags and fed the same inputs as Python, on the linear
model and on a move logged on the simulated rig (counts in, DAC counts out, bit for bit).
"""

from __future__ import annotations

import os
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path
from string import Template

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deadbeat.errors import ExportError, ModelError
from deadbeat.models import DiscreteModel, load_model, read_log
from deadbeat.synthesis import (
    FRICTION_STATUSES,
    RIG_NONLINEARITIES_KEY,
    CountsController,
    FrictionBacklashController,
    RigNonlinearities,
    check_export,
    export_c,
)
from deadbeat.synthesis import _friction as fr

STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2"]


def nonlinearities(n=4, coulomb=(320.0, 320.0)):
    return RigNonlinearities(coulomb, (350.0, 350.0), 120.0, np.zeros(n))


@pytest.fixture(scope="module")
def experiment():
    return load_model("experiment")


# ----------------------------------------------------------------------------- settings
def test_nonlinearities_round_trip_through_the_model_file(tmp_path, experiment):
    nl = RigNonlinearities((310.0, 305.0), (390.0, 395.0), 121.5, [0.1, 0.0, 0.1, 0.0],
                           uncertainty={"backlash": 0.5}, source="nl.csv")
    m = experiment.replace(meta={**experiment.meta, RIG_NONLINEARITIES_KEY: nl.to_meta()})
    back = RigNonlinearities.from_meta(load_model(str(m.save(tmp_path / "m.json"))).meta, 4)
    assert back.coulomb == (310.0, 305.0) and back.static == (390.0, 395.0)
    assert back.backlash == 121.5 and back.source == "nl.csv"
    np.testing.assert_array_equal(back.delayed_input, [0.1, 0.0, 0.1, 0.0])
    assert back.level(+1) == 310.0 and back.level(-1) == 305.0 and back.breakaway(-1) == 395.0


def test_a_model_without_nonlinearities_says_how_to_get_them(experiment):
    with pytest.raises(ModelError, match=r"no meta\['rig_nonlinearities'\].*deadbeat rig identify"):
        FrictionBacklashController(experiment, umax=1300)


@pytest.mark.parametrize("change, match", [
    ({"coulomb": {"increasing": 300}}, r"'coulomb' must be two numbers"),
    ({"coulomb": [300, 300]}, r"\['coulomb'\] must be an object"),
    ({"static": {"increasing": -1, "decreasing": 3}}, r"'static' must be two non-negative"),
    ({"backlash": "wide"}, r"'backlash' must be a number"),
    ({"backlash": float("inf")}, r"'backlash' must be a non-negative finite"),
    ({"delayed_input": [1, 2]}, r"'delayed_input'\] must be 4 numbers, got 2"),
    ({"uncertainty": [1]}, r"'uncertainty'\] must be an object"),
])
def test_malformed_nonlinearities_are_named(experiment, change, match):
    entry = {**nonlinearities().to_meta(), **change}
    with pytest.raises(ModelError, match=match):
        RigNonlinearities.from_meta({RIG_NONLINEARITIES_KEY: entry}, 4)


def test_bad_models_and_limits_are_refused(experiment):
    nl = nonlinearities()
    with pytest.raises(ModelError, match="4-state, 1-input"):
        FrictionBacklashController(DiscreteModel(np.eye(2), np.ones((2, 1)), 0.005),
                                   nonlinearities=nl, umax=1300)
    with pytest.raises(ModelError, match="leaves no room for a plan"):
        FrictionBacklashController(experiment, umax=500, nonlinearities=nl)
    with pytest.raises(ModelError, match="positive number of DAC counts"):
        FrictionBacklashController(experiment, umax=-1, nonlinearities=nl)
    no_belt = DiscreteModel(np.diag([1.0, 0.5, 0.4, 0.3]), np.ones((4, 1)), 0.005)
    with pytest.raises(ModelError, match="no lightly damped"):
        FrictionBacklashController(no_belt, umax=1300, nonlinearities=nl)
    c = FrictionBacklashController(experiment, umax=1300, nonlinearities=nl)
    with pytest.raises(ModelError, match="4 entries"):
        c.make_step([1.0, 2.0])
    assert c.make_step([np.nan, 0, 0, 0]).tolist() == [0.0] and c.status == "solver-failed"


# ----------------------------------------------------------------------------- the plan
def _reference(c, e0):
    """The plan of the first step from ``e0`` and the reference states it implies."""
    c.reset()
    c.make_step(e0)
    u = c._u_ref
    x = np.concatenate([np.asarray(e0, float), [0.0]])
    X = [c.Er @ (c.Tr @ x)]
    for uk in u:
        X.append(c.A @ X[-1] + c.B * uk)
    return u, np.array(X)


@settings(max_examples=25, deadline=None)
@given(motor=st.floats(200.0, 12000.0), sign=st.sampled_from([-1.0, 1.0]))
def test_the_plan_ends_at_the_target_within_the_bound_rising_and_falling_once(
        rig_model, motor, sign):
    # (on a rig model: a rigid body has an eigenvalue at 1; the library's 'experiment' has
    # 1.018 and 0.967, on which no plan of a rigid move rises and falls once)
    c = FrictionBacklashController(rig_model, umax=1300)
    e0 = sign * np.array([-motor, -motor / 3.0, 0.0, 0.0])
    u, X = _reference(c, e0)
    assert c.plan_steps < fr.MAX_PLAN_STEPS  # found, not the clipped fallback
    assert np.abs(u).max() <= c.plan_limit + 1e-9
    # the shaped command's end point is corrected in closed form: the reference's rigid part
    # ends at the target and at rest (the belt's residue of the ZV shaper is left)
    end = c.Tr @ X[-1]
    assert np.abs(end).max() <= 1e-6 * motor
    v = np.diff(X[:, 0]) * c._direction
    top = int(np.argmax(v))
    tol = fr.UNIMODAL_TOLERANCE * v.max() + 1e-9
    assert (np.maximum.accumulate(v[: top + 1]) - v[: top + 1]).max() <= tol
    assert v.min() >= -fr.REVERSE_TOLERANCE
    # and it is the shortest such horizon: one sample less breaks the bound or the shape
    if c.plan_steps > fr.MIN_PLAN_STEPS:
        z0 = c.Tr @ (c.Er @ (c.Tr @ np.concatenate([e0, [0.0]])))
        shorter = c._plan_for(z0, c.plan_steps - 1)
        assert not c._acceptable(shorter, c.Er @ z0)


def test_longer_moves_take_longer_plans(rig_model):
    c = FrictionBacklashController(rig_model, umax=1300)
    lengths = []
    for motor in (1000.0, 3000.0, 9000.0):
        _reference(c, [-motor, -motor / 3, 0, 0])
        lengths.append(c.reference_length)
    assert lengths == sorted(lengths) and lengths[0] < lengths[-1]


def test_friction_is_compensated_in_the_direction_of_motion(experiment):
    nl = nonlinearities(coulomb=(300.0, 200.0))
    c = FrictionBacklashController(experiment, umax=1300, nonlinearities=nl)
    # experiment's positive command turns the counts down (B < 0): an error below the target
    # needs counts up, friction compensation of the 'increasing' direction, a negative command
    assert c.gain_sign < 0
    u0 = c.make_step([-3000.0, -1000.0, 0.0, 0.0])[0]
    assert u0 < -nl.breakaway(+1) + fr.FEEDBACK_LIMIT  # the breakaway level before motion
    c.reset()
    c.make_step([3000.0, 1000.0, 0.0, 0.0])
    assert c._direction == -1.0


def test_the_mesh_reversal_is_predicted_and_the_feedback_never_pushes_after_it(rig_model):
    c = FrictionBacklashController(rig_model, umax=1300)
    e = np.array([-3000.0, -1000.0, 0.0, 0.0])
    c.make_step(e)
    kr, transit = c.reversal, c.transit_steps
    assert kr is not None and 0 < kr < c.reference_length and 1 <= transit <= fr.MAX_TRANSIT_STEPS
    # the plant runs ahead of the reference everywhere (the feedback wants to push back)
    statuses = []
    s = c._direction * c.gain_sign
    for _ in range(c.reference_length - 1):
        x = np.concatenate([c._x_ref[:4], [c._u_prev]])
        x[0] -= 40.0 * c._direction  # 40 counts behind: the feedback would push
        x[2] -= 2.0 * c._direction
        level = c.nonlinearities.level(c._direction) + c.friction_correction
        k = c._k
        u = c.make_step(x[:4])[0]
        statuses.append(c.status)
        u_ref = c._u_ref[k]
        if c.status == "brake":
            # net of friction, no more push than the plan's own braking leaves (none)
            assert s * (u - s * level) <= max(0.0, s * u_ref) + 1e-9
    assert statuses.index("transit") < statuses.index("brake")
    assert set(statuses) <= set(FRICTION_STATUSES)


def test_the_command_is_held_at_rest_after_the_plan(experiment):
    c = FrictionBacklashController(experiment, umax=1300, nonlinearities=nonlinearities())
    c.make_step([-300.0, -100.0, 0.0, 0.0])
    for _ in range(c.reference_length - 1):
        c.make_step([-200.0, -60.0, 1.0, 1.0])  # moving: the plan runs on
    at_rest = [c.make_step([-5.0, -2.0, 0.0, 0.0])[0] for _ in range(fr.REST_SAMPLES + 5)]
    assert c.status == "hold" and at_rest[-5:] == [0.0] * 5


def test_first_step_fits_the_sample_on_an_identified_model(rig_model):
    # not a timing test (benchmarks/rig_control.py and tests/cli/test_realtime.py time it): the
    # search is bounded: a gallop and a bisection, about 2 log2(MAX_PLAN_STEPS) evaluations
    c = FrictionBacklashController(rig_model, umax=1300)
    calls = []
    real = c._plan_for

    def counted(*args, **kw):
        calls.append(args[1])
        return real(*args, **kw)

    c._plan_for = counted
    c.make_step([-9000.0, -3000.0, 0.0, 0.0])
    assert len(calls) <= 2 * int(np.ceil(np.log2(fr.MAX_PLAN_STEPS))) + 1


# ----------------------------------------------------------------------------- the C
@pytest.fixture(scope="module")
def cc():
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    pytest.skip("no C compiler on this machine (looked for $CC, cc, gcc, clang)")


_HARNESS = Template(r"""
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "$P.h"
int main(void) {
    static char line[4096];
    while (fgets(line, sizeof line, stdin)) {
        double x[${P}_NX], u[1];
        long c[${P}_NPOS];
        int32_t ci[${P}_NPOS], d[1];
        int i;
        char *t = strtok(line, " \t\r\n");
        if (!t) continue;
        if (t[0] == 'S') {
            for (i = 0; i < ${P}_NX; ++i) x[i] = strtod(strtok(NULL, " "), NULL);
            i = ${P}_step(x, u);
            printf("%d %.17g %d\n", i, u[0], ${P}_status());
        } else if (t[0] == 'R') {
            for (i = 0; i < ${P}_NPOS; ++i) {
                c[i] = strtol(strtok(NULL, " "), NULL, 10);
                ci[i] = (int32_t)c[i];
            }
            i = ${P}_rig_step(ci, d);
            printf("%d %ld %d\n", i, (long)d[0], ${P}_status());
        } else if (t[0] == 'Z') {
            ${P}_reset(); printf("ok\n");
        } else if (t[0] == 'Q') {
            ${P}_rig_reset(); printf("ok\n");
        } else if (t[0] == 'A') {
            double a[${P}_NPOS];
            for (i = 0; i < ${P}_NPOS; ++i) a[i] = strtod(strtok(NULL, " "), NULL);
            ${P}_rig_set_aim(a); printf("ok\n");
        }
        fflush(stdout);
    }
    return 0;
}
""")


def build(result, cc, work: Path) -> Path:
    src = work / "harness.c"
    src.write_text(_HARNESS.substitute(P=result.prefix))
    exe = work / "harness"
    proc = subprocess.run([cc, *STRICT, "-I", str(result.out_dir), str(result.source), str(src),
                           "-o", str(exe), "-lm"], capture_output=True, text=True)
    assert proc.returncode == 0 and not proc.stderr.strip(), proc.stderr
    return exe


def drive(exe: Path, lines: list[str]) -> list[list[str]]:
    proc = subprocess.run([str(exe)], input="\n".join(lines) + "\n", capture_output=True,
                          text=True, check=True, timeout=120)
    return [line.split() for line in proc.stdout.splitlines()]


def test_c_matches_python_on_the_model_and_compiles_strictly(rig_model, tmp_path, cc):
    ctrl = FrictionBacklashController(rig_model, umax=1300)
    r = export_c(rig_model, controller="rig", umax=1300, saturating=ctrl,
                 out_dir=tmp_path / "c", x0=[-3000, -1000, 0, 0])
    assert {"deadbeat_controller_status", "deadbeat_controller_rig_step"} <= set(r.functions)
    check = check_export(r, rig_model, reference=FrictionBacklashController(rig_model, umax=1300),
                         x0=[-3000, -1000, 0, 0], steps=150)
    assert check.ok, check.reason
    assert check.max_command_error < 1e-9


def test_c_follows_python_through_a_perturbed_plant_status_by_status(rig_model, tmp_path, cc):
    # the model's belt 8 % stiffer and its friction off by a tenth: the reference is tracked
    # with errors, the observer corrects, the mesh reversal re-plans, the braking clip acts
    A = rig_model.A.copy()
    A[0, 2] *= 1.08
    plant = rig_model.replace(A=A)
    py = FrictionBacklashController(rig_model, umax=1300)
    r = export_c(rig_model, controller="rig", umax=1300, saturating=py, out_dir=tmp_path / "c")
    exe = build(r, cc, tmp_path)
    py.reset()
    x = np.array([-6000.0, -2000.0, 0.0, 0.0])
    X, U, S = [], [], []
    for _ in range(140):
        u = py.make_step(x)
        X.append(x.copy())
        U.append(u[0])
        S.append(py.status)
        x = plant.A @ x + plant.B[:, 0] * (u[0] - 0.1 * 320 * np.sign(u[0]))
    out = drive(exe, ["Z"] + ["S " + " ".join(repr(float(v)) for v in xk) for xk in X])[1:]
    codes = {"ok": 0, "drive": 1, "transit": 2, "brake": 3, "settle": 4, "hold": 5}
    assert [int(o[0]) for o in out] == [0] * len(X)
    np.testing.assert_allclose([float(o[1]) for o in out], U, rtol=0, atol=1e-9 * 1300)
    assert [int(o[2]) for o in out] == [codes[s] for s in S]
    assert {"drive", "transit", "brake"} <= set(S)


def test_c_rig_step_reproduces_a_move_logged_on_the_simulated_rig(rig_model, tmp_path, cc):
    from deadbeat.hardware import SimRig, move

    path = tmp_path / "move.csv"
    # the nonlinearities without the drive's parameters: the saturating move runs this
    # controller (with them, the release controller, which has no C export yet)
    fb_model = replace(rig_model, meta={k: v for k, v in rig_model.meta.items()
                                        if k != "rig_drive"})
    with SimRig(seed=3) as rig:
        res = move(rig, fb_model, target=[3000, 1000], controller="saturating", duration=1.5,
                   log=path, stop_when_settled=False)
    assert res.meta["rig_controller"] == "friction-backlash"
    log = read_log(path)
    counts = log.select(["motor", "load"]).astype(np.int64)[:-1]
    logged = log.column("dac").astype(np.int64)[:-1]
    assert np.max(np.abs(logged)) <= 1300 and len(np.unique(logged)) > 30
    r = export_c(rig_model, controller="rig", umax=1300,
                 saturating=FrictionBacklashController(rig_model, umax=1300),
                 out_dir=tmp_path / "c")
    exe = build(r, cc, tmp_path)
    out = drive(exe, ["A 3000 1000", "Q"] + [f"R {c[0]} {c[1]}" for c in counts])[2:]
    assert all(o[0] == "0" for o in out)
    np.testing.assert_array_equal([int(o[1]) for o in out], logged)  # sample by sample


def test_the_rig_controller_is_double_precision_only(rig_model, tmp_path):
    with pytest.raises(ExportError, match="double precision only"):
        export_c(rig_model, controller="rig", umax=1300, out_dir=tmp_path / "c", use_float=True)
    with pytest.raises(ExportError, match="designed on another model"):
        export_c(rig_model.replace(A=rig_model.A * 0.99), controller="rig", umax=1300,
                 out_dir=tmp_path / "d", saturating=FrictionBacklashController(rig_model,
                                                                               umax=1300))
    with pytest.raises(ExportError, match="no rig controller"):
        export_c(load_model("experiment"), controller="rig", umax=1300, out_dir=tmp_path / "e")


def test_counts_controller_runs_it_from_raw_counts(rig_model):
    c = CountsController(FrictionBacklashController(rig_model, umax=1300), target=[3000, 1000])
    c.reset()
    assert abs(int(c.step([0, 0])[0])) <= 1300
