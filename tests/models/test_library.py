"""The paper's models from the library files: paper-notes.md's numbers are the targets."""

from __future__ import annotations

import numpy as np
import pytest
import sympy
from sympy.physics.mechanics import LagrangesMethod, ReferenceFrame, dynamicsymbols

from deadbeat.models import (
    ContinuousModel,
    DiscreteModel,
    MechanicalModel,
    library_path,
    list_library,
    load_energy_model,
    load_model,
)

# --------------------------------------------------------------------------- belt drive
# paper-notes.md: the printed A and B of eq. (17), with its three misprints read as corrected
# there (A[1,4] 0.002411, A[4,1] +16.246, B[2] 0.013505; 1-based indices).
BELT_A = np.array([
    [0.8958, 0.01350, 0.2084, 0.002411],
    [-12.194, 0.8184, 24.388, 0.3612],
    [0.1387, 0.001605, 0.7226, 0.01150],
    [16.246, 0.2418, -32.47, 0.5164],
])
BELT_B = np.array([0.000103, 0.013505, 7.37e-6, 0.001605])
BELT_RTOL = 0.005  # paper-notes.md: every entry within 0.5%


def test_belt_drive_matches_the_papers_table_entry_by_entry():
    model = load_model("belt-drive", dt=0.01471)
    assert model.states == ("theta3", "theta3_dot", "theta4", "theta4_dot")
    np.testing.assert_allclose(model.A, BELT_A, rtol=BELT_RTOL, atol=0)
    np.testing.assert_allclose(model.B.ravel(), BELT_B, rtol=BELT_RTOL, atol=0)
    # B[3] is printed with one digit: 0.000007.
    assert round(model.B[2, 0], 6) == 0.000007


def test_belt_drive_defaults_limit_and_damping():
    model = load_model("belt-drive")
    assert model.dt == 0.01471
    assert model.meta["umax"] == [20.0]
    lin = load_energy_model(library_path("belt-drive")).linearize()
    osc = [s for s in lin.eigenvalues() if abs(s.imag) > 1]
    zeta = -osc[0].real / abs(osc[0])
    assert zeta == pytest.approx(0.209, abs=0.0005)  # paper-notes.md: 0.209, not the quoted 0.3


# ------------------------------------------------------------------------- flexible arm
@pytest.fixture(scope="module")
def arm() -> MechanicalModel:
    return load_energy_model(library_path("flexible-arm"))


def test_flexible_arm_equations_equal_the_closed_form_in_physical_time(arm):
    s = arm.symbols
    I, M, R, K = s["I"], s["M"], s["R"], s["K"]
    psi, u = s["psi"], s["u"]
    w2 = K * (I + M * R**2) / (M * I)
    closed = sympy.Matrix([
        s["theta_dot"],
        u / I + w2 * (M * R**2 / (I + M * R**2)) * psi,
        s["psi_dot"],
        -w2 * psi - u / I,
    ])
    derived = arm.state_equations(scaled=False)
    assert sympy.simplify(derived - closed) == sympy.zeros(4, 1)


def test_flexible_arm_equations_equal_the_closed_form_in_normalized_time(arm):
    s = arm.symbols
    psi, u = s["psi"], s["u"]  # u: the normalized control tf^2 u / I
    # omega = 2 pi 7 / 0.5 s, so in tau = t / 0.5 the frequency is 14 pi (period 1/7).
    w2 = (14 * sympy.pi) ** 2
    ratio = sympy.Rational(1, 10) * sympy.Rational(9, 100) / (
        sympy.Rational(9, 100) + sympy.Rational(1, 10) * sympy.Rational(9, 100)
    )  # M R^2 / (I + M R^2) = 0.009 / 0.099
    closed = sympy.Matrix([s["theta_dot"], u + w2 * ratio * psi, s["psi_dot"], -w2 * psi - u])
    derived = arm.state_equations(numeric=True)
    assert sympy.simplify(derived - closed) == sympy.zeros(4, 1)


def test_flexible_arm_period_is_one_seventh(arm):
    freqs = sorted(abs(arm.linearize().eigenvalues().imag))
    assert freqs[-1] == pytest.approx(14 * np.pi, rel=1e-12)
    assert arm.time_scale == 0.5
    assert arm.input_scale[0] == pytest.approx(0.09 / 0.25, rel=1e-15)


def _four_step_deadbeat(model: DiscreteModel, x0: np.ndarray) -> np.ndarray:
    """U with x(4) = 0: solve sum A^(3-k) B u(k) = -A^4 x0 (least squares, square here)."""
    A, B = model.A, model.B
    F = np.hstack([np.linalg.matrix_power(A, 3 - k) @ B for k in range(4)])
    U, *_ = np.linalg.lstsq(F, -np.linalg.matrix_power(A, 4) @ x0, rcond=None)
    assert np.allclose(model.simulate(x0, U.reshape(-1, 1))[-1], 0, atol=1e-9)
    return U


ARM_X0 = np.array([-0.0389, 1.08, 0.0, 0.0])


@pytest.mark.parametrize(
    ("dt", "expected", "decimals"),
    [
        # paper-notes.md's derived rows, each entry to the digits printed there.
        (0.08, [-7.887, -10.627, -0.376, 4.039], [3, 3, 3, 3]),
        (0.1, [-9.71, -0.829, -6.513, 5.172], [2, 3, 3, 3]),
        (0.1169, [-19.07, 26.25, -27.71, 10.37], [2, 2, 2, 2]),
        (0.1358, [-204.6, 502.6, -419.8, 113.0], [1, 1, 1, 1]),
    ],
)
def test_flexible_arm_table1_deadbeat_sequences(dt, expected, decimals):
    model = load_model("flexible-arm", dt=dt)
    assert model.states == ("theta", "theta_dot", "psi", "psi_dot")
    U = _four_step_deadbeat(model, ARM_X0)
    for got, want, dec in zip(U, expected, decimals, strict=True):
        assert abs(got - want) <= 0.5 * 10.0**-dec, (dt, U)


def test_flexible_arm_printed_row4_is_reproduced_near_t_0_13697():
    # paper-notes.md: the printed row 4 (-290.9 723.3 -601.9 160.9) comes out at T = 0.13697.
    # Near the period dU/dT is about 1e5, so the printed digits of T matter: every entry
    # of the printed row lies between the sequences at T = 0.13697 -+ 5e-6 (T's rounding).
    printed = np.array([-290.9, 723.3, -601.9, 160.9])
    lo = _four_step_deadbeat(load_model("flexible-arm", dt=0.13697 - 5e-6), ARM_X0)
    hi = _four_step_deadbeat(load_model("flexible-arm", dt=0.13697 + 5e-6), ARM_X0)
    assert np.all((np.minimum(lo, hi) <= printed) & (printed <= np.maximum(lo, hi))), (lo, hi)


def test_flexible_arm_peak_control_has_a_minimum_near_half_the_period():
    period = 1 / 7
    dts = np.linspace(0.2, 0.95, 16) * period
    peaks = [np.abs(_four_step_deadbeat(load_model("flexible-arm", dt=dt), ARM_X0)).max()
             for dt in dts]
    k = int(np.argmin(peaks))
    assert 0.35 * period < dts[k] < 0.75 * period
    assert peaks[0] > 2 * peaks[k] and peaks[-1] > 10 * peaks[k]


# -------------------------------------------------------------------------- two-link
TWO_LINK = dict(I1=0.8, I2=0.5, I3=0.6, I4=0.4, m=2, l24=0.6, l4c=0.35, K1=3.9e5, K2=3.9e5,
                r1=0.04, r2=0.08, r3=0.04, r4=0.08, c1=3800, c2=3100)
TWO_LINK_END = (0.46, 0.23, 1.006, 0.503)
LM_RTOL = 1e-9  # the target


def _lagranges_method_linearization(motor3: str) -> tuple[np.ndarray, np.ndarray]:
    """An independent derivation: sympy.physics.mechanics, dissipation passed as forces."""
    th = dynamicsymbols("th1:5")
    thd = [sympy.diff(q) for q in th]
    tau1, tau2 = dynamicsymbols("tau1 tau2")
    p = {k: sympy.Symbol(k) for k in TWO_LINK}
    t1, t2, t3, t4 = th
    d1, d2, d3, d4 = thd
    T = (p["I1"] * d1**2 + p["I2"] * d2**2 + p["I3"] * (d2 + d3) ** 2
         + p["I4"] * (d2 + d4) ** 2) / 2 + p["m"] / 2 * (
        p["l24"] ** 2 * d2**2 + p["l4c"] ** 2 * (d2 + d4) ** 2
        + 2 * p["l24"] * p["l4c"] * d2 * (d2 + d4) * sympy.cos(t4))
    V = p["K1"] * (p["r1"] * t1 - p["r2"] * t2) ** 2 + p["K2"] * (p["r3"] * t3 - p["r4"] * t4) ** 2
    D = (p["c1"] * (p["r1"] * d1 - p["r2"] * d2) ** 2
         + p["c2"] * (p["r3"] * d3 - p["r4"] * d4) ** 2) / 2
    Q = [tau1, tau2 if motor3 == "base" else 0, tau2, 0]
    N = ReferenceFrame("N")
    # A frame turning by q_i about N.z has partial angular velocity N.z in q_i' only, so a
    # torque Q_i N.z on it is the generalized force Q_i on q_i.
    forces = [(N.orientnew(f"F{i}", "Axis", [th[i], N.z]), (Q[i] - sympy.diff(D, thd[i])) * N.z)
              for i in range(4)]
    lm = LagrangesMethod(T - V, th, forcelist=forces, frame=N)
    lm.form_lagranges_equations()
    op = dict(zip(th, TWO_LINK_END, strict=True))
    op.update({d: 0 for d in thd})
    op.update({sympy.diff(d): 0 for d in thd})
    op.update({tau1: 0, tau2: 0})
    A, B, inputs = lm.linearize(q_ind=th, qd_ind=thd, A_and_B=True, op_point=op)
    assert list(inputs) == [tau1, tau2]
    values = {p[k]: v for k, v in TWO_LINK.items()}
    A = np.array(A.xreplace(values), dtype=float)
    B = np.array(B.xreplace(values), dtype=float)
    perm = [0, 4, 1, 5, 2, 6, 3, 7]  # [q, q'] to [q1, q1', q2, q2', ...]
    return A[np.ix_(perm, perm)], B[perm]


@pytest.mark.parametrize("motor3", ["link", "base"])
def test_two_link_linearization_equals_lagranges_method(motor3):
    model = load_energy_model(library_path("two-link-belt"), options={"motor3": motor3})
    assert model.endpoint == dict(zip(("theta1", "theta2", "theta3", "theta4"), TWO_LINK_END,
                                      strict=True))
    lin = model.linearize()
    A_ref, B_ref = _lagranges_method_linearization(motor3)
    np.testing.assert_allclose(lin.Ac, A_ref, rtol=LM_RTOL, atol=1e-14 * np.abs(A_ref).max())
    np.testing.assert_allclose(lin.Bc, B_ref, rtol=LM_RTOL, atol=1e-14 * np.abs(B_ref).max())
    np.testing.assert_array_equal(model.holding_input, [0.0, 0.0])


def test_two_link_options_differ_only_in_the_forces():
    link = load_energy_model(library_path("two-link-belt"))
    base = load_energy_model(library_path("two-link-belt"), options={"motor3": "base"})
    assert link.options == {"motor3": "link"}
    assert link.option_choices == {"motor3": ("link", "base")}
    assert link.forces[1] == 0 and base.forces[1] == base.symbols["tau2"]
    np.testing.assert_array_equal(link.linearize().Ac, base.linearize().Ac)
    assert not np.allclose(link.linearize().Bc, base.linearize().Bc)


def test_two_link_discrete_defaults():
    model = load_model("two-link-belt")
    assert model.dt == 0.03608
    assert model.meta["umax"] == [20.0, 16.0]
    assert model.inputs == ("tau1", "tau2")
    assert model.states[::2] == ("theta1", "theta2", "theta3", "theta4")


# ---------------------------------------------------------------------------- library
def test_library_lists_every_model_and_each_loads():
    entries = {e.name: e for e in list_library()}
    assert {"belt-drive", "flexible-arm", "two-link-belt", "experiment"} <= set(entries)
    for name, entry in entries.items():
        model = load_model(name)
        assert isinstance(model, DiscreteModel)
        assert np.all(np.isfinite(model.A))
        if entry.kind == "energy":
            assert model.name == name
            assert isinstance(load_energy_model(entry.path).linearize(), ContinuousModel)
