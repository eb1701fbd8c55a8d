"""Grey-box identification of energy-model parameters (issue 18, item 3)."""

import math
import re
import warnings

import numpy as np
import pytest

from deadbeat.errors import IdentificationError, ModelFileError, SolverError
from deadbeat.models import (
    IdentificationWarning,
    identify_greybox,
    library_path,
    load_energy_model,
    prbs,
)

FREE = ("k", "c", "J2", "b1", "b2")
FILE = library_path("rig-joint")
BASE = load_energy_model(FILE)
TEXT = FILE.read_text()


def joint_with(tmp_path, values, name="joint.toml", text=TEXT):
    """The rig-joint file with some parameter values replaced."""
    for n, v in values.items():
        text, count = re.subn(rf"^{n} = [^#\n]+", f"{n} = {v!r}", text, count=1, flags=re.M)
        assert count == 1, n
    path = tmp_path / name
    path.write_text(text)
    return path


def simulated(mech, rng, *, T=80, amplitude=600.0, hold=2, noise=0.5):
    """Whole-count positions of the energy model itself under a PRBS, from a moving start."""
    U = amplitude * prbs(T - 1, hold=hold, seed=int(rng.integers(1, 1000))).values
    x0 = np.array([0.0, rng.uniform(-2e4, 2e4), 0.0, 0.0])
    x0[3] = x0[1] / 3
    X = mech.to_discrete(0.005).simulate(x0, U)
    P = np.round(X[:, [0, 2]] + noise * rng.normal(size=(T, 2)))
    return P, U


def fit(data, model=FILE, **kw):
    kw.setdefault("positions", "motor,load")
    kw.setdefault("inputs", "dac")
    kw.setdefault("dt", 0.005)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        return identify_greybox(data, model, **kw)


def test_the_rig_joint_file_is_the_simulated_rigs_linear_model():
    """The library file holds the rig's design values (written from simrig.toml's physics,
    never read from it at run time): its belt mode is the rig's."""
    from deadbeat.hardware import load_simrig_config

    lin = BASE.to_discrete(0.005)
    z = np.linalg.eigvals(lin.A)
    z = z[np.argmax(z.imag)]
    period = 2 * math.pi * 0.005 / np.angle(z)
    assert period == pytest.approx(load_simrig_config().belt_mode()[0], rel=1e-3)
    assert lin.meta["umax"] == [1300.0]


def test_noise_free_data_give_the_true_parameters(tmp_path):
    truth = {"k": 41000.0, "c": 150.0, "J2": 0.13, "b1": 0.05, "b2": 0.7}
    mech = load_energy_model(joint_with(tmp_path, truth))
    P, U = simulated(mech, np.random.default_rng(1), noise=0.0)
    P = mech.to_discrete(0.005).simulate([0, 3e3, 0, 1e3], U)[:, [0, 2]]  # not even rounded
    res = fit((P, U), free=FREE)
    np.testing.assert_allclose(res.estimates, [truth[n] for n in FREE], rtol=1e-6)
    assert res.initial.tolist() == [BASE.parameters[n] for n in FREE]  # it started elsewhere
    assert res.parameters["k"] == pytest.approx(truth["k"], rel=1e-6)
    np.testing.assert_allclose(res.physical.A, mech.to_discrete(0.005).A, rtol=1e-5, atol=1e-9)
    assert res.model.states == ("motor", "load", "motor_diff", "load_diff")
    assert np.all(res.residual_rms < 1e-3)


def test_coverage_of_the_standard_errors(tmp_path):
    """Data simulated from the energy model itself (whole counts, 0.5 count of noise before
    rounding, 41-100 samples, 60 seeds, true parameters up to 20% from the file's): the
    true values lie within one standard error as often as the normal law says (68.3%) and
    within two as often (95.4%), to the binomial spread of 300 values (2.7% and 1.2%)."""
    within1 = within2 = total = 0
    for seed in range(60):
        rng = np.random.default_rng(seed)
        truth = {n: BASE.parameters[n] * float(np.exp(rng.uniform(-0.2, 0.2))) for n in FREE}
        mech = load_energy_model(joint_with(tmp_path, truth))
        P, U = simulated(mech, rng, T=int(rng.integers(41, 101)), hold=int(rng.integers(1, 4)))
        res = fit((P, U), free=FREE)
        z = (res.estimates - [truth[n] for n in FREE]) / res.standard_errors
        within1 += int(np.sum(np.abs(z) <= 1))
        within2 += int(np.sum(np.abs(z) <= 2))
        total += z.size
    assert 0.683 - 3 * 0.027 <= within1 / total <= 0.683 + 3 * 0.027
    assert 0.954 - 3 * 0.012 <= within2 / total <= 1.0


def test_the_correlation_matrix_and_standard_errors_are_those_of_the_jacobian(tmp_path):
    P, U = simulated(BASE, np.random.default_rng(3))
    res = fit((P, U), free=FREE)
    C = res.correlation
    np.testing.assert_allclose(np.diag(C), 1.0, rtol=1e-12)
    np.testing.assert_allclose(C, C.T, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(C) > 0)
    cov = res.covariance
    np.testing.assert_allclose(res.standard_errors, np.sqrt(np.diag(cov)), rtol=1e-12)
    # a period standard error from the parameters' covariance
    assert 0 < res.modes[0].period_se < 0.01 * res.modes[0].period


def test_a_file_in_si_units_with_per_column_scales(tmp_path):
    """The same joint written in radians and newton-metres: the log in counts maps on with
    --scale (the encoder sign included), and the fit is the same physics."""
    si = TEXT
    si = si.replace('coordinates = ["motor", "load"]', 'coordinates = ["motor", "load"]')
    si = re.sub(r'kinetic = .*', 'kinetic = "1/2*J1*motor_dot**2 + 1/2*J2*load_dot**2"', si)
    si = re.sub(r'potential = .*', 'potential = "1/2*k*(r3*motor - r4*load)**2"', si)
    si = re.sub(r'dissipation = """[^"]*"""', 'dissipation = "1/2*c*(r3*motor_dot - '
                r'r4*load_dot)**2 + 1/2*b1*motor_dot**2 + 1/2*b2*load_dot**2"', si)
    si = si.replace('inputs = ["dac"]                       # DAC counts', 'inputs = ["dac"]')
    si = re.sub(r'motor = "encoder_sign\*rad\*kt\*dac".*', 'motor = "dac"', si)
    si = re.sub(r"dac = 1300 .*", "dac = 1.56", si)
    path = tmp_path / "si.toml"
    path.write_text(si)
    P, U = simulated(BASE, np.random.default_rng(4))
    counts = fit((P, U), free=FREE)
    rad = -2 * math.pi / 86400  # radians per count, and the encoder's sign
    res = fit((P, U), model=path, free=FREE, scale={"motor": rad, "load": rad,
                                                     "dac": 1.2e-3})
    np.testing.assert_allclose(res.estimates, counts.estimates, rtol=1e-5)
    assert res.modes[0].period == pytest.approx(counts.modes[0].period, rel=1e-8)
    np.testing.assert_allclose(res.model.A, counts.model.A, rtol=1e-6, atol=1e-9)
    assert res.physical.states == ("motor", "motor_dot", "load", "load_dot")


def test_a_parameter_derived_from_a_free_one_follows_it(tmp_path):
    text = TEXT.replace("k = 35400                 # belt stiffness, both strands, N/m",
                        'k_strand = 17700\nk = "2*k_strand"')
    path = tmp_path / "strands.toml"
    path.write_text(text)
    P, U = simulated(BASE, np.random.default_rng(5))
    res = fit((P, U), model=path, free=("k_strand", "c", "J2", "b1", "b2"))
    ref = fit((P, U), free=FREE)
    assert 2 * res.estimates[0] == pytest.approx(ref.estimates[0], rel=1e-6)
    assert res.parameters["k"] == pytest.approx(ref.estimates[0], rel=1e-6)
    assert 2 * res.standard_errors[0] == pytest.approx(ref.standard_errors[0], rel=1e-4)


def test_robust_weights_leave_the_glitches_out(tmp_path):
    P, U = simulated(BASE, np.random.default_rng(6))
    ref = fit((P, U), free=FREE)
    bad = P.copy()
    bad[20, 0] += 700
    bad[51, 1] -= 2000
    res = fit((bad, U), free=FREE, robust=True)
    assert [(s.row, s.column) for s in res.blackbox.spurious] == [(20, "motor"), (51, "load")]
    np.testing.assert_allclose(res.estimates, ref.estimates, rtol=3 * np.max(
        ref.standard_errors / ref.estimates))
    plain = fit((bad, U), free=FREE)
    assert np.max(np.abs(plain.estimates - ref.estimates) / ref.standard_errors) > 10


# ---------------------------------------------------------------- bad input
def test_a_free_parameter_that_is_not_in_the_file():
    P, U = simulated(BASE, np.random.default_rng(7))
    with pytest.raises(IdentificationError, match=r"rig_joint.toml: no parameter named kk to "
                       r"free \(parameters: counts_per_rev, rad, .*\)"):
        fit((P, U), free="k,kk")
    with pytest.raises(IdentificationError, match="free names parameter"):
        fit((P, U), free="k,k")


def test_a_derived_parameter_cannot_be_freed():
    """J1 = Jm + Jp: freed, J1 would leave the file's own equation (the fit's parameters
    would no longer add up); the error names what to free instead. Freeing Jm moves J1."""
    P, U = simulated(BASE, np.random.default_rng(7))
    with pytest.raises(IdentificationError, match=r"rig_joint.toml: parameter J1 is derived "
                       r"\(J1 = Jm \+ Jp\): free the parameter\(s\) it is written in \(Jm, Jp\)"):
        fit((P, U), free="k,J1")
    res = fit((P, U), free="k,Jm")
    assert res.parameters["J1"] == pytest.approx(res.parameters["Jm"] + BASE.parameters["Jp"],
                                                 rel=1e-12)
    assert res.parameters["Jp"] == BASE.parameters["Jp"]


def test_a_parameter_the_log_cannot_determine_is_named():
    """Inertias, stiffness, damping and the torque constant all free: one common scale of
    them leaves the motion unchanged; the Jacobian is rank deficient."""
    P, U = simulated(BASE, np.random.default_rng(8))
    with pytest.raises(IdentificationError, match=r"cannot determine parameter\(s\) .*kt.* "
                       r"separately \(rank-deficient Jacobian"):
        fit((P, U), free=("k", "c", "Jm", "J2", "b1", "b2", "kt"))
    # the pulley radii with the belt's stiffness and damping: only k r^2 and c r^2 matter
    with pytest.raises(IdentificationError, match=r"cannot determine parameter\(s\) .*r3"):
        fit((P, U), free="k,c,r3,r4")


def test_a_fit_that_does_not_converge_is_a_solver_error(monkeypatch):
    from deadbeat.models import _greybox

    monkeypatch.setattr(_greybox, "NLS_MAX_NFEV", 1)
    P, U = simulated(BASE, np.random.default_rng(9))
    with pytest.raises(SolverError, match="did not converge"):
        fit((P, U), free=FREE)


def test_columns_that_are_not_the_files():
    P, U = simulated(BASE, np.random.default_rng(10))
    with pytest.raises(IdentificationError, match=r"position column\(s\) m are not "
                       "coordinates of .*rig_joint.toml"):
        fit((P, U), free=FREE, positions="m,load")
    with pytest.raises(IdentificationError, match=r"the log's inputs \(u\) must be the inputs"):
        fit((P, U), free=FREE, inputs="u")
    with pytest.raises(IdentificationError, match="scale names column 'x'"):
        fit((P, U), free=FREE, scale={"x": 2.0})
    with pytest.raises(IdentificationError, match="scale of column 'dac' must be a finite"):
        fit((P, U), free=FREE, scale={"dac": 0.0})
    with pytest.raises(ModelFileError, match="no such file"):
        fit((P, U), model="nowhere/joint.toml", free=FREE)
