"""casadi side: exact ZOH against fine integration, nonlinear against linear for small moves."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import sympy

from deadbeat.errors import ModelError
from deadbeat.models import MechanicalModel, library_path, load_energy_model

ZOH_RTOL = 1e-8  # the target: exact ZOH against a fine integration of the linear model


@pytest.fixture(scope="module")
def two_link() -> MechanicalModel:
    return load_energy_model(library_path("two-link-belt"))


def _integrate_linear(Ac: np.ndarray, Bc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """A and B column by column from CVODES at tight tolerances on dx/dt = Ac x + Bc u."""
    n, m = Bc.shape
    x = ca.SX.sym("x", n)
    u = ca.SX.sym("u", m)
    F = ca.integrator("F", "cvodes", {"x": x, "p": u, "ode": ca.DM(Ac) @ x + ca.DM(Bc) @ u},
                      0.0, dt, {"abstol": 1e-13, "reltol": 1e-13})
    X0 = np.hstack([np.eye(n), np.zeros((n, m))])
    P = np.hstack([np.zeros((m, n)), np.eye(m)])
    out = np.array(F.map(n + m)(x0=X0, p=P)["xf"])
    return out[:, :n], out[:, n:]


@pytest.mark.parametrize(("name", "dt"), [("two-link-belt", 0.03608), ("belt-drive", 0.01471),
                                          ("flexible-arm", 0.1)])
def test_exact_zoh_equals_a_fine_integration(name, dt):
    lin = load_energy_model(library_path(name)).linearize()
    d = lin.discretize(dt)
    A, B = _integrate_linear(lin.Ac, lin.Bc, dt)
    np.testing.assert_allclose(d.A, A, rtol=ZOH_RTOL, atol=ZOH_RTOL * np.abs(A).max())
    np.testing.assert_allclose(d.B, B, rtol=ZOH_RTOL, atol=ZOH_RTOL * np.abs(B).max())


def test_casadi_dynamics_equal_the_sympy_equations(two_link):
    f = two_link.dynamics_function()
    exprs = two_link.state_equations(numeric=True)
    args = [sympy.Symbol(s, real=True) for s in two_link.state_names] + list(two_link.u)
    ref = sympy.lambdify(args, exprs, "numpy")
    rng = np.random.default_rng(1)
    for _ in range(5):
        x = rng.normal(size=8)
        u = rng.normal(size=2) * 10
        np.testing.assert_allclose(np.array(f(x, u)).ravel(), np.array(ref(*x, *u)).ravel(),
                                   rtol=1e-10, atol=1e-9)
    # At the endpoint with the holding input, nothing moves.
    assert float(ca.norm_inf(f(two_link.equilibrium_state, two_link.holding_input))) < 1e-9


def _nonlinear_vs_linear(model: MechanicalModel, eps: float, dt: float, steps: int) -> float:
    rng = np.random.default_rng(7)
    dx = rng.normal(size=model.n)
    du = rng.normal(size=(steps, model.m))
    d = model.to_discrete(dt)
    lin = d.simulate(eps * dx, eps * du)
    nl = model.simulate(model.equilibrium_state + eps * dx, model.holding_input + eps * du, dt)
    return float(np.abs(nl - model.equilibrium_state - lin).max())


def test_nonlinear_simulation_approaches_the_linear_one_quadratically(two_link):
    errors = [_nonlinear_vs_linear(two_link, eps, 0.03608, 6) for eps in (1e-2, 5e-3, 2.5e-3)]
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    # Second order: halving the deviation quarters the error (3.5..4.5 leaves room for the
    # cubic terms at these sizes).
    assert all(3.5 < r < 4.5 for r in ratios), (errors, ratios)


def test_pendulum_off_vertical_nonlinear_vs_linear_is_quadratic():
    p = MechanicalModel.from_toml("""
name = "pendulum"
coordinates = ["phi"]
inputs = ["tau"]
parameters = { m = 1.0, l = 1.0, g = 9.81 }
energy = { kinetic = "1/2*m*l**2*phi_dot**2", potential = "-m*g*l*cos(phi)" }
forces = { phi = "tau" }
endpoint = { phi = 0.4 }
""")
    errors = [_nonlinear_vs_linear(p, eps, 0.05, 10) for eps in (1e-2, 5e-3)]
    assert 3.5 < errors[0] / errors[1] < 4.5, errors


def test_normalized_linear_model_simulates_exactly():
    # The flexible arm is linear: the normalized casadi model equals its exact ZOH.
    arm = load_energy_model(library_path("flexible-arm"))
    x0 = arm.equilibrium_state + np.array([-0.0389, 1.08, 0.0, 0.0])
    U = np.array([[-9.71], [-0.829], [-6.513], [5.172]])
    nl = arm.simulate(x0, U, 0.1)
    lin = arm.to_discrete(0.1).simulate(x0 - arm.equilibrium_state, U)
    np.testing.assert_allclose(nl - arm.equilibrium_state, lin, rtol=0, atol=ZOH_RTOL)
    assert np.abs(nl[-1] - arm.equilibrium_state).max() < 2e-3  # Table 1 row 2 stops it


def test_step_function_is_a_named_casadi_function(two_link):
    step = two_link.step_function(0.01)
    assert step.name() == "step"
    assert [step.name_in(i) for i in range(2)] == ["x", "u"]
    assert step.name_out(0) == "xn"
    X = two_link.simulate(two_link.equilibrium_state, np.zeros((2, 2)))  # default dt
    np.testing.assert_allclose(X, np.tile(two_link.equilibrium_state, (3, 1)), atol=1e-12)


def test_fig3_manoeuvre_runs(two_link):
    # The manoeuvre of Fig. 3: both torques at their limits for 0 <= t <= 0.24, reversed
    # until 0.499. Symmetric bang-bang from rest moves the arm forward and ends near rest.
    dt = 0.001
    t = np.arange(0, 0.499, dt)
    U = np.where(t[:, None] < 0.24, [20.0, 16.0], [-20.0, -16.0])
    X = two_link.simulate(np.zeros(8), U, dt)
    assert X.shape == (len(t) + 1, 8)
    assert X[-1, 0] > 0 and X[-1, 4] > 0  # both motors moved forward
    assert abs(X[-1, 1]) < 0.2 * np.abs(X[:, 1]).max()  # motor 1 nearly stopped


def test_simulate_checks_its_arguments(two_link):
    with pytest.raises(ModelError, match="x0 must have 8 entries"):
        two_link.simulate(np.zeros(3), np.zeros((1, 2)), 0.01)
    with pytest.raises(ModelError, match=r"U must have 2 column\(s\)"):
        two_link.simulate(np.zeros(8), np.zeros((1, 3)), 0.01)
    with pytest.raises(ModelError, match="must be finite"):
        two_link.simulate(np.full(8, np.nan), np.zeros((1, 2)), 0.01)
    with pytest.raises(ModelError, match="dt must be a positive number"):
        two_link.step_function(0.0)
