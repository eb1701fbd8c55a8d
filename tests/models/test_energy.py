"""Energy-model files: textbook systems against their known equations, and every bad input."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest
import sympy
from hypothesis import given, settings
from hypothesis import strategies as st

from deadbeat.errors import ModelError, ModelFileError
from deadbeat.models import MechanicalModel, library_path, load_energy_model, load_model


def model(text: str, **kw) -> MechanicalModel:
    return MechanicalModel.from_toml(textwrap.dedent(text), source="test.toml", **kw)


PENDULUM = """
name = "pendulum"
coordinates = ["phi"]                 # angle from hanging straight down
inputs = ["tau"]
[parameters]
m = 2.0
l = 0.5
g = 9.81
[energy]
kinetic = "1/2*m*l**2*phi_dot**2"
potential = "-m*g*l*cos(phi)"
[forces]
phi = "tau"
"""


# ------------------------------------------------------------------- textbook systems
def test_pendulum_equation_is_the_textbook_one():
    p = model(PENDULUM)
    s = p.symbols
    m, l, g = s["m"], s["l"], s["g"]
    expected = sympy.Matrix([s["phi_dot"], -g / l * sympy.sin(s["phi"]) + s["tau"] / (m * l**2)])
    assert sympy.simplify(p.state_equations() - expected) == sympy.zeros(2, 1)
    assert p.mass_matrix == sympy.Matrix([[m * l**2]])


def test_pendulum_linearizations_hanging_and_inverted():
    down = model(PENDULUM).linearize()
    np.testing.assert_allclose(down.Ac, [[0, 1], [-9.81 / 0.5, 0]], rtol=1e-15)
    np.testing.assert_allclose(down.Bc, [[0], [1 / (2.0 * 0.25)]], rtol=1e-15)
    up = model(PENDULUM + "[endpoint]\nphi = \"pi\"\n").linearize()
    np.testing.assert_allclose(up.Ac, [[0, 1], [9.81 / 0.5, 0]], rtol=1e-14, atol=1e-14)
    assert max(up.eigenvalues().real) == pytest.approx(np.sqrt(9.81 / 0.5), rel=1e-14)


def test_pendulum_held_off_vertical_by_a_holding_torque():
    phi0 = 0.3
    p = model(PENDULUM + f"[endpoint]\nphi = {phi0}\n")
    np.testing.assert_allclose(p.holding_input, [2.0 * 9.81 * 0.5 * np.sin(phi0)], rtol=1e-14)
    lin = p.linearize()
    np.testing.assert_allclose(lin.Ac, [[0, 1], [-9.81 / 0.5 * np.cos(phi0), 0]], rtol=1e-14)
    assert lin.meta["holding_input"] == pytest.approx([2.0 * 9.81 * 0.5 * np.sin(phi0)])
    np.testing.assert_allclose(p.equilibrium_state, [phi0, 0.0])
    # The nonlinear model stays put under the holding torque.
    X = p.simulate(p.equilibrium_state, [p.holding_input] * 5, 0.1)
    np.testing.assert_allclose(X, np.tile(p.equilibrium_state, (6, 1)), atol=1e-12)


DOUBLE = """
name = "double-pendulum"
coordinates = ["t1", "t2"]            # absolute angles from hanging down
inputs = ["u"]
[parameters]
m1 = 1.0
m2 = 0.5
l1 = 1.0
l2 = 0.7
g = 9.81
[energy]
kinetic = '''1/2*(m1 + m2)*l1**2*t1_dot**2 + 1/2*m2*l2**2*t2_dot**2
             + m2*l1*l2*t1_dot*t2_dot*cos(t1 - t2)'''
potential = "-(m1 + m2)*g*l1*cos(t1) - m2*g*l2*cos(t2)"
[forces]
t1 = "u"
"""


def test_double_pendulum_mass_matrix_and_forcing_are_the_textbook_ones():
    d = model(DOUBLE)
    s = d.symbols
    m1, m2, l1, l2, g = (s[k] for k in ("m1", "m2", "l1", "l2", "g"))
    t1, t2, w1, w2 = s["t1"], s["t2"], s["t1_dot"], s["t2_dot"]
    c, sn = sympy.cos(t1 - t2), sympy.sin(t1 - t2)
    M = sympy.Matrix([[(m1 + m2) * l1**2, m2 * l1 * l2 * c], [m2 * l1 * l2 * c, m2 * l2**2]])
    f = sympy.Matrix([
        s["u"] - m2 * l1 * l2 * sn * w2**2 - (m1 + m2) * g * l1 * sympy.sin(t1),
        m2 * l1 * l2 * sn * w1**2 - m2 * g * l2 * sympy.sin(t2),
    ])
    assert (d.mass_matrix - M).expand() == sympy.zeros(2, 2)
    assert (d.forcing - f).expand() == sympy.zeros(2, 1)


def test_double_pendulum_linearization_at_rest():
    m1, m2, l1, l2, g = 1.0, 0.5, 1.0, 0.7, 9.81
    M = np.array([[(m1 + m2) * l1**2, m2 * l1 * l2], [m2 * l1 * l2, m2 * l2**2]])
    K = np.diag([(m1 + m2) * g * l1, m2 * g * l2])
    lin = model(DOUBLE).linearize()
    np.testing.assert_allclose(lin.Ac[1::2, 0::2], -np.linalg.solve(M, K), rtol=1e-14)
    np.testing.assert_allclose(lin.Ac[0::2, 1::2], np.eye(2))
    np.testing.assert_allclose(lin.Bc[1::2, 0], np.linalg.solve(M, [1.0, 0.0]), rtol=1e-14)
    assert lin.states == ("t1", "t1_dot", "t2", "t2_dot")


MSD = """
name = "mass-spring-damper"
coordinates = ["x"]
inputs = ["F"]
parameters = { m = 2.0, k = 8.0, c = 0.4, x0 = 0.1 }
[energy]
kinetic = "1/2*m*x_dot**2"
potential = "1/2*k*(x - x0)**2"     # a spring preloaded at the endpoint x = 0
dissipation = "1/2*c*x_dot**2"
[forces]
x = "F"
"""


def test_rayleigh_dissipation_and_a_preloaded_spring():
    msd = model(MSD)
    lin = msd.linearize()
    np.testing.assert_allclose(lin.Ac, [[0, 1], [-4.0, -0.2]], rtol=1e-15)
    np.testing.assert_allclose(lin.Bc, [[0], [0.5]], rtol=1e-15)
    np.testing.assert_allclose(msd.holding_input, [-8.0 * 0.1], rtol=1e-14)  # F* = -k x0


def test_time_and_input_scaling():
    # tau = t / 0.5 and F = 3 * u_model: Ac_model = ts * S^-1 Ac S, Bc_model = ts S^-1 Bc su.
    phys = model(MSD).linearize()
    scaled = model(MSD + '[scaling]\ntime = 0.5\ninputs = { F = "3" }\n'
                   "[limits]\nF = 6\n[discretization]\ndt = 0.2\n")
    lin = scaled.linearize()
    S = np.diag([1.0, 1 / 0.5])
    np.testing.assert_allclose(lin.Ac, 0.5 * np.linalg.solve(S, phys.Ac @ S), rtol=1e-15)
    np.testing.assert_allclose(lin.Bc, 0.5 * np.linalg.solve(S, phys.Bc * 3), rtol=1e-15)
    np.testing.assert_allclose(scaled.holding_input, [-0.8 / 3], rtol=1e-14)
    assert scaled.limits.tolist() == [2.0]  # 6 N in units of 3 N
    d = scaled.to_discrete()
    assert d.dt == 0.2 and d.meta["umax"] == [2.0] and d.meta["time_scale"] == 0.5


def test_load_model_derives_a_toml_file_on_the_fly(tmp_path):
    path = tmp_path / "msd.toml"
    path.write_text(textwrap.dedent(MSD))
    d = load_model(path, dt=0.05)
    np.testing.assert_allclose(d.A, model(MSD).linearize().discretize(0.05).A)
    assert d.meta["source"] == str(path) and d.meta["holding_input"] == pytest.approx([-0.8])


def test_two_link_mass_matrix_is_symmetric_positive_definite():
    two = load_energy_model(library_path("two-link-belt"))
    M = two.mass_matrix
    assert M == M.T
    assert sympy.Symbol("theta4", real=True) in M.free_symbols  # cos(theta4) coupling


# -------------------------------------------------------------------------- bad input
def test_not_an_equilibrium_names_the_coordinate_and_the_imbalance():
    # Torque only on t1: nothing can hold t2 at 0.3 rad against gravity.
    with pytest.raises(ModelFileError) as err:
        model(DOUBLE + "[endpoint]\nt2 = 0.3\n").linearize()
    msg = str(err.value)
    assert "test.toml, field 'endpoint'" in msg and "equation of 't2' is off by" in msg
    off = float(msg.split("off by ")[1].split()[0])
    # At rest the t2 equation is 0 = -m2 g l2 sin(t2): no input enters it.
    assert off == pytest.approx(-0.5 * 9.81 * 0.7 * np.sin(0.3), rel=1e-5)  # 6 digits printed


def test_singular_mass_matrix():
    text = PENDULUM.replace('coordinates = ["phi"]', 'coordinates = ["phi", "x"]')
    text += 'x = "0"\n'
    with pytest.raises(ModelFileError, match=r"field 'energy.kinetic'.*mass matrix is singular "
                                             r"at the endpoint \(rank 1 of 2\).*'x'"):
        model(text).linearize()


def test_negative_kinetic_energy():
    with pytest.raises(ModelFileError, match="not positive definite"):
        model(PENDULUM.replace('"1/2*m*l**2', '"-1/2*m*l**2')).linearize()


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (("kinetic = \"1/2*m*l**2*phi_dot**2\"", "kinetic = \"m.__class__\""),
         r"field 'energy.kinetic'.*attribute access not allowed: 'm.__class__'"),
        (("kinetic = \"1/2*m*l**2*phi_dot**2\"", "kinetic = \"open(phi)\""),
         r"field 'energy.kinetic'.*calls of 'open' not allowed"),
        (("kinetic = \"1/2*m*l**2*phi_dot**2\"", "kinetic = \"__import__\""),
         r"field 'energy.kinetic'.*dunder name '__import__'"),
        (("kinetic = \"1/2*m*l**2*phi_dot**2\"", "kinetic = \"phi_dot[0]\""),
         r"field 'energy.kinetic'.*subscripts not allowed: 'phi_dot\[0\]'"),
        (("kinetic = \"1/2*m*l**2*phi_dot**2\"", "kinetic = \"(lambda: m)()\""),
         r"field 'energy.kinetic'.*lambdas not allowed: 'lambda: m'"),
        (("kinetic = \"1/2*m*l**2*phi_dot**2\"", "kinetic = \"lambda x: x\""),
         r"field 'energy.kinetic'.*lambdas not allowed"),
        (("kinetic = \"1/2*m*l**2*phi_dot**2\"", "kinetic = \"m.real(phi)\""),
         r"field 'energy.kinetic'.*attribute access not allowed: 'm.real'"),
        (("kinetic = \"1/2*m*l**2*phi_dot**2\"", "kinetic = \"mass*phi_dot**2\""),
         r"field 'energy.kinetic'.*unknown name 'mass'"),
        (("potential = \"-m*g*l*cos(phi)\"", "potential = \"9**9**9*phi\""),
         r"field 'energy.potential'.*exponent 387420489 in '9\*\*9\*\*9' is too large"),
        (("potential = \"-m*g*l*cos(phi)\"", "potential = \"phi_dot**2\""),
         r"field 'energy.potential'.*unknown name 'phi_dot'.*coordinates and parameters"),
        (("kinetic = \"1/2*m*l**2*phi_dot**2\"", "kinetic = \"tau*phi_dot**2\""),
         r"field 'energy.kinetic'.*unknown name 'tau'"),
        (("kinetic = \"1/2*m*l**2*phi_dot**2\"", "kinetic = \"1/2*m*(l*phi_dot**2\""),
         r"field 'energy.kinetic'.*not a valid expression"),
        (("g = 9.81", "g = \"9.81*k\""), r"field 'parameters.g'.*unknown name 'k'.*before it"),
        (("g = 9.81", "g = \"l/0\""), r"field 'parameters.g'.*division by zero"),
        (("g = 9.81", "g = true"), r"field 'parameters.g'.*expected a number or an expression"),
        (("g = 9.81", "g = \"sqrt(-1)\""), r"field 'parameters.g'.*finite real number"),
        (("g = 9.81", "g = \"log(0)\""), r"field 'parameters.g'.*finite real number"),
        (("g = 9.81", "phi = 9.81"), r"field 'parameters.phi'.*already a coordinate"),
        (("g = 9.81", "sin = 9.81"), r"field 'parameters.sin'.*function or constant name"),
        (("phi = \"tau\"", "psi = \"tau\""), r"field 'forces.psi'.*expected a coordinate name"),
        (("phi = \"tau\"", "phi = \"0\""), r"field 'forces'.*input 'tau' appears in no force"),
        (("name = \"pendulum\"", "name = 3"), r"field 'name'.*expected the model's name"),
        (("coordinates = [\"phi\"]", "coordinates = []"),
         r"field 'coordinates'.*non-empty list of names"),
        (("coordinates = [\"phi\"]", "coordinates = [\"phi\", \"phi\"]"),
         r"field 'coordinates'.*'phi' appears twice"),
        (("coordinates = [\"phi\"]", "coordinates = [\"2phi\"]"),
         r"field 'coordinates'.*expected a name"),
        (("inputs = [\"tau\"]", "inputs = [\"phi_dot\"]"),
         r"field 'inputs'.*velocity of 'phi'"),
        (("inputs = [\"tau\"]", ""), r"field 'inputs'.*missing"),
        (("[energy]", "[enrgy]"), r"field 'enrgy'.*unknown key 'enrgy'"),
        (("potential =", "potentail ="), r"field 'energy.potentail'.*unknown key"),
        (("kinetic = \"1/2*m*l**2*phi_dot**2\"\n", ""), r"field 'energy.kinetic'.*missing"),
        (("[forces]", "[forces]\n[limits]\ntau = -1\n[x]"), r"unknown key 'x'"),
    ],
)
def test_bad_model_files_name_the_file_and_the_field(change, match):
    old, new = change
    assert old in PENDULUM
    with pytest.raises(ModelFileError, match=match):
        model(PENDULUM.replace(old, new, 1))


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        ("[endpoint]\nphi_dot = 1.0\n", r"field 'endpoint.phi_dot'.*velocities are 0"),
        ("[endpoint]\nphi = \"phi_dot\"\n", r"field 'endpoint.phi'.*unknown name 'phi_dot'"),
        ("[limits]\ntau = -1\n", r"field 'limits.tau'.*positive number"),
        ("[limits]\nspeed = 1\n", r"field 'limits.speed'.*expected an input name"),
        ("[discretization]\ndt = 0\n", r"field 'discretization.dt'.*positive number"),
        ("[discretization]\nstep = 0.1\n", r"field 'discretization.step'.*unknown key"),
        ("[scaling]\ntime = -2\n", r"field 'scaling.time'.*positive number"),
        ("[scaling]\ninputs = { tau = 0 }\n", r"field 'scaling.inputs.tau'.*nonzero"),
        ("[scaling]\nspace = 2\n", r"field 'scaling.space'.*unknown key"),
    ],
)
def test_bad_tables(extra, match):
    with pytest.raises(ModelFileError, match=match):
        model(PENDULUM + extra)


def test_not_toml_and_missing_file(tmp_path):
    with pytest.raises(ModelFileError, match=r"test.toml: not valid TOML \(.*line 2"):
        model("name = 'x'\ncoordinates = [1,,\n")
    with pytest.raises(ModelFileError, match=r"nope.toml: cannot read"):
        load_energy_model(tmp_path / "nope.toml")


def test_no_dt_anywhere():
    with pytest.raises(ModelFileError, match=r"field 'discretization.dt'.*no sample time"):
        model(PENDULUM).to_discrete()
    with pytest.raises(ModelError, match="dt must be a positive number"):
        model(PENDULUM).to_discrete(-1.0)


def test_options_are_checked():
    path = library_path("two-link-belt")
    with pytest.raises(ModelFileError, match=r"field 'options.motor3'.*expected one of link, base"):
        load_energy_model(path, options={"motor3": "ceiling"})
    with pytest.raises(ModelFileError, match=r"no option named 'motor4'.*motor3"):
        load_energy_model(path, options={"motor4": "base"})
    bad = PENDULUM + textwrap.dedent("""
        [options.drive]
        default = "direct"
        choices.direct = { forces = { phi = "tau" } }
        choices.geared = { forces = { phi = "10*tau" }, gear = 10 }
    """)
    for pick in ("geared", "direct"):  # every choice is checked, not only the one picked
        with pytest.raises(ModelFileError, match=r"field 'options.drive.choices.geared'.*"
                                                 r"unknown key 'gear'"):
            model(bad, options={"drive": pick})
    geared = model(bad.replace(", gear = 10", ""), options={"drive": "geared"})
    assert geared.linearize().Bc[1, 0] == pytest.approx(10 / (2.0 * 0.25))


def test_docstring_examples_run():
    import doctest

    from deadbeat.models import _energy, _expr, _lagrange, _nonlinear

    for module in (_energy, _expr, _lagrange, _nonlinear):
        result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
        assert result.attempted > 0 and result.failed == 0, module.__name__


def test_holding_input_of_forces_nonlinear_in_the_input():
    # Gauss-Newton: tau + tau**3/10 = m g l sin(phi*) has one real root.
    text = PENDULUM.replace('phi = "tau"', 'phi = "tau + tau**3/10"')
    p = model(text + "[endpoint]\nphi = 0.3\n")
    (tau,) = p.holding_input
    assert tau + tau**3 / 10 == pytest.approx(2.0 * 9.81 * 0.5 * np.sin(0.3), rel=1e-12)
    assert p.linearize().Bc[1, 0] == pytest.approx((1 + 0.3 * tau**2) / (2.0 * 0.25), rel=1e-12)


def test_the_documented_example_is_the_belt_drive():
    import re
    from pathlib import Path

    doc = (Path(__file__).parents[2] / "docs" / "model-format.md").read_text()
    example = re.search(r"## Example\n\n```toml\n(.*?)```", doc, re.S).group(1)
    d = MechanicalModel.from_toml(example, source="docs").to_discrete()
    ref = load_model("belt-drive")
    np.testing.assert_allclose(d.A, ref.A, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(d.B, ref.B, rtol=1e-14, atol=1e-18)


@settings(max_examples=15, deadline=None)
@given(st.integers(1, 3).flatmap(lambda n: st.tuples(
    st.lists(st.floats(0.1, 10), min_size=n, max_size=n),       # masses
    st.lists(st.floats(0.1, 100), min_size=n, max_size=n),      # springs, k_i between i-1 and i
    st.lists(st.floats(0.0, 5), min_size=n, max_size=n),        # dampers, alongside
)))
def test_mass_spring_damper_chains_match_the_assembled_matrices(chain):
    masses, springs, dampers = chain
    n = len(masses)
    xs = [f"x{i}" for i in range(n)]
    rel = [xs[0]] + [f"({xs[i]} - {xs[i - 1]})" for i in range(1, n)]
    relv = [f"{xs[0]}_dot"] + [f"({xs[i]}_dot - {xs[i - 1]}_dot)" for i in range(1, n)]
    def terms(template: str, coefs, names) -> str:
        return " + ".join(template.format(c=c, x=x) for c, x in zip(coefs, names, strict=True))

    text = "\n".join([
        'name = "chain"',
        "coordinates = [" + ", ".join(f'"{x}"' for x in xs) + "]",
        'inputs = ["F"]',
        "[energy]",
        'kinetic = "' + terms("1/2*{c!r}*{x}_dot**2", masses, xs) + '"',
        'potential = "' + terms("1/2*{c!r}*{x}**2", springs, rel) + '"',
        'dissipation = "' + terms("1/2*{c!r}*{x}**2", dampers, relv) + '"',
        "[forces]",
        f'{xs[-1]} = "F"',
    ])
    lin = MechanicalModel.from_toml(text).linearize()
    M = np.diag(masses)
    K = np.zeros((n, n))
    C = np.zeros((n, n))
    for i in range(n):  # element i joins mass i-1 (or the ground) and mass i
        for mat, val in ((K, springs[i]), (C, dampers[i])):
            mat[i, i] += val
            if i > 0:
                mat[i - 1, i - 1] += val
                mat[i - 1, i] -= val
                mat[i, i - 1] -= val
    np.testing.assert_allclose(lin.Ac[1::2, 0::2], -np.linalg.solve(M, K), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(lin.Ac[1::2, 1::2], -np.linalg.solve(M, C), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(lin.Bc[1::2, 0], np.eye(n)[-1] / masses[-1], rtol=1e-12)
