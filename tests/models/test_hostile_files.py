"""Hostile and degenerate model files: one clear sentence naming the file and the field.

Each class of issue 13 ("Model files (energy TOML)", "Model JSON, logs") is generated
here in variants: complex or undefined values, overflow and runaway evaluation,
nested powers, Unicode look-alikes, long sums, deep nesting, messages that lost
the file or field, model JSON types and sizes, deep or undecodable JSON and log
metadata.
"""

from __future__ import annotations

import json
import math
import textwrap
import unicodedata

import numpy as np
import pytest
import sympy
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from deadbeat.errors import IdentificationError, ModelFileError
from deadbeat.models import (
    MAX_JSON_DEPTH,
    MAX_MODEL_INPUTS,
    MAX_MODEL_STATES,
    DiscreteModel,
    MechanicalModel,
    load_energy_model,
    read_log,
)
from deadbeat.models._expr import MAX_EXPONENT, MAX_NESTING, parse_expression

SPRING = """
name = "spring"
coordinates = ["x"]
inputs = ["F"]
[parameters]
m = 2.0
k = 8.0
[energy]
kinetic = "1/2*m*x_dot**2"
potential = "1/2*k*x**2"
[forces]
x = "F"
[discretization]
dt = 0.1
"""


def spring(text: str = SPRING, **kw) -> MechanicalModel:
    return MechanicalModel.from_toml(textwrap.dedent(text), source="hostile.toml", **kw)


def refused(text: str, field: str | None, *match: str) -> str:
    """The message of the ModelFileError ``text`` raises: one line, file and field named."""
    with pytest.raises(ModelFileError) as info:
        spring(text).to_discrete()
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith("hostile.toml")
    if field is not None:
        assert info.value.field == field, msg
        assert f"field '{field}'" in msg
    for m in match:
        assert m in msg, msg
    return msg


# ------------------------------------------------------------- complex, undefined
UNDEFINED = ["sqrt(-1)", "log(0)", "acos(2)", "asin(-3)", "log(-2)", "tan(pi/2)",
             "(-8)**(1/3)", "atan2(0, 0)", "1/(1 - 1)", "0**-1", "sqrt(-k)"]


@pytest.mark.parametrize("value", UNDEFINED)
@pytest.mark.parametrize(
    ("place", "field"),
    [
        (lambda v: SPRING + f'[endpoint]\nx = "{v}"\n', "endpoint.x"),
        (lambda v: SPRING + f'[limits]\nF = "{v}"\n', "limits.F"),
        (lambda v: SPRING + f'[scaling]\ntime = "{v}"\n', "scaling.time"),
        (lambda v: SPRING + f'[scaling]\ninputs = {{ F = "{v}" }}\n', "scaling.inputs.F"),
        (lambda v: SPRING.replace('x = "F"', f'x = "F*{v}"'), "forces.x"),
        (lambda v: SPRING.replace("1/2*m*x_dot**2", f"1/2*m*x_dot**2*{v}"), "energy.kinetic"),
        (lambda v: SPRING.replace("1/2*k*x**2", f"1/2*k*x**2 + {v}"), "energy.potential"),
        (lambda v: SPRING.replace("k = 8.0", f'k = 8.0\np = "{v}"'), "parameters.p"),
    ],
)
def test_complex_or_undefined_values_are_one_sentence_naming_file_key_and_value(
        value, place, field):
    msg = refused(place(value), field)
    assert "finite real number" in msg or "division by zero" in msg or "divides by zero" in msg
    shown = value.replace(" ", "")
    assert any(part in msg.replace(" ", "") for part in (shown, shown.split("/")[0])), msg


_FUNCTIONS_1 = {"sin": math.sin, "cos": math.cos, "tan": math.tan, "exp": math.exp,
                "log": math.log, "sqrt": math.sqrt, "sinh": math.sinh, "cosh": math.cosh,
                "tanh": math.tanh, "asin": math.asin, "acos": math.acos, "atan": math.atan}


def _double(fn, x):
    try:
        v = fn(x)
    except (ValueError, OverflowError):
        return None
    return v if math.isfinite(v) else None


@settings(max_examples=80, deadline=None)
@given(st.sampled_from(sorted(_FUNCTIONS_1)),
       st.one_of(st.floats(-1000, 1000), st.sampled_from([0.0, -1.0, 1.0, 2.0, 710.0, -0.5]),
                 st.floats(allow_nan=False, allow_infinity=False)))
def test_a_parameter_is_accepted_exactly_when_its_double_value_is_finite_and_real(name, c):
    expected = _double(_FUNCTIONS_1[name], c)
    text = SPRING.replace("k = 8.0", f'k = 8.0\np = "{name}({c!r})"')
    if expected is None:
        refused(text, "parameters.p", "finite real number", f"{name}(")
    else:
        assert spring(text).parameters["p"] == pytest.approx(expected, rel=1e-12, abs=1e-300)


@settings(max_examples=80, deadline=None)
@given(st.integers(1, 9), st.integers(0, 10**6), st.integers(-420, 420))
def test_numeric_literals_are_accepted_exactly_when_a_double_holds_them(lead, digits, exponent):
    literal = f"{lead}.{digits}e{exponent}"
    value = float(literal)
    text = SPRING.replace("m = 2.0", f'm = "{literal}"')
    if math.isinf(value):
        refused(text, "parameters.m", f"'{literal}' is not finite")
    elif value == 0.0:
        refused(text, "parameters.m", f"'{literal}' is too small for a double")
    else:
        assert spring(text).parameters["m"] == value


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 6), st.floats(-5.0, 800.0))
def test_nested_exponentials_are_refused_at_the_first_overflow(depth, c):
    text = "exp(" * depth + repr(c) + ")" * depth
    value = c
    overflow_at = None
    for level in range(1, depth + 1):
        try:
            value = math.exp(value)
        except OverflowError:
            overflow_at = level
            break
    energy = SPRING.replace("1/2*k*x**2", f"1/2*k*x**2*{text}")
    if overflow_at is None:
        model = spring(energy)  # parsed (the model itself may be too stiff to discretize)
        coef = model.potential.coeff(model.q[0] ** 2).xreplace(model.param_values)
        assert float(coef) == pytest.approx(4 * value, rel=1e-12)
    else:
        inner = "exp(" * overflow_at + repr(c) + ")" * overflow_at
        refused(energy, "energy.potential", f"'{inner}' is not a finite real number",
                "overflows a double")


@pytest.mark.parametrize("text", ["exp(exp(exp(exp(10))))", "exp(exp(10**100))",
                                  "cosh(10**300)", "10**300*10**300", "(10**200)**2",
                                  "sinh(exp(800))"])
def test_overflow_and_runaway_evaluation_are_refused_before_sympy_runs(text):
    refused(SPRING.replace("1/2*k*x**2", f"1/2*k*x**2*{text}"), "energy.potential",
            "hostile.toml")


# ------------------------------------------------------------- nested powers
@settings(max_examples=80, deadline=None)
@given(st.lists(st.integers(-12, 12).filter(bool), min_size=1, max_size=4))
def test_the_exponent_cap_applies_to_the_effective_exponent_of_nested_powers(exponents):
    x = sympy.Symbol("x", real=True)
    text = "x"
    for e in exponents:
        text = f"({text})**{e}" if text != "x" else f"x**{e}"
    effective = math.prod(abs(e) for e in exponents)
    if effective > MAX_EXPONENT:
        with pytest.raises(ModelFileError, match=rf"at most {MAX_EXPONENT}"):
            parse_expression(text, {"x": x}, path="p.toml", field="energy.potential")
    else:
        got = parse_expression(text, {"x": x}, path="p.toml", field="energy.potential")
        assert got == x ** math.prod(exponents)


def test_nested_powers_through_parameters_and_functions_count_too():
    refused(SPRING.replace("k = 8.0", 'k = 8.0\na = "2**10"\nb = "a**11"'), "parameters.b",
            f"at most {MAX_EXPONENT}")
    refused(SPRING.replace("1/2*k*x**2", "sqrt(x**100)**100"), "energy.potential",
            f"at most {MAX_EXPONENT}")
    refused(SPRING.replace("1/2*k*x**2", "((x**2)**10)**10"), "energy.potential",
            "200")
    spring(SPRING.replace("1/2*k*x**2", "1/2*k*(x**2)**2 + 1/2*k*x**2")).to_discrete()


def test_exact_numbers_stay_bounded_in_size():
    # Powers of long decimals and sums of fractions with ever new denominators would grow
    # without bound if kept exact; past MAX_EXACT_DIGITS they are carried as doubles.
    x = sympy.Symbol("x", real=True)
    rng = np.random.default_rng(3)
    coefs = [float(c) for c in rng.uniform(0.1, 1.0, 3000)]
    text = " + ".join(f"x/{c!r}" for c in coefs)
    got = parse_expression(text, {"x": x})
    c = got.coeff(x)
    assert float(c) == pytest.approx(float(np.sum(1 / np.array(coefs))), rel=1e-12)
    p = parse_expression("0.1234567890123457**100*x", {"x": x})
    assert float(p.coeff(x)) == pytest.approx(0.1234567890123457**100, rel=1e-12)
    chain = SPRING.replace("k = 8.0", "k = 8.0\n" + "\n".join(
        ["p0 = 0.1234567890123457"] + [f'p{i} = "p{i - 1}*p{i - 1}*1.5"' for i in range(1, 40)]))
    model = spring(chain)
    assert model.parameters["p39"] == 0.0 or math.isfinite(model.parameters["p39"])


# ------------------------------------------------------------- Unicode look-alikes
_VARIANTS = {  # ASCII lower-case letter -> look-alikes that NFKC folds back to it
    c: [chr(0xFF41 + i), chr(0x1D41A + i), chr(0x1D5BA + i), chr(0x1D68A + i)]
    for i, c in enumerate("abcdefghijklmnopqrstuvwxyz")
}


@st.composite
def _look_alike(draw):
    name = draw(st.sampled_from(["pi", "k", "m", "fi", "x", "x_dot"]))
    chars = []
    for ch in name:
        options = [ch] + _VARIANTS.get(ch, [])
        chars.append(draw(st.sampled_from(options)))
    text = "".join(chars)
    if name == "fi" and draw(st.booleans()):
        text = "\ufb01"  # the ligature
    assume(not text.isascii())
    assert unicodedata.normalize("NFKC", text) == name
    return name, text


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.filter_too_much])
@given(_look_alike(), st.sampled_from(["energy.kinetic", "energy.potential", "forces.x",
                                       "parameters.q"]))
def test_unicode_look_alikes_are_refused_naming_them(case, field):
    name, text = case
    base = SPRING.replace("k = 8.0", "k = 8.0\nfi = 3.0")
    if field == "energy.kinetic":
        toml = base.replace("1/2*m*x_dot**2", f"1/2*m*x_dot**2 + {text}*x_dot**2")
    elif field == "energy.potential":
        if name == "x_dot":
            return  # a velocity has no place in the potential: another error
        toml = base.replace("1/2*k*x**2", f"1/2*k*x**2 + {text}*x**2")
    elif field == "forces.x":
        toml = base.replace('x = "F"', f'x = "F + 0*{text}"')
    else:
        if name in ("x", "x_dot"):
            return
        toml = base.replace("fi = 3.0", f'fi = 3.0\nq = "2*{text}"')
    msg = refused(toml, field, f"'{text}'", "not ASCII")
    assert f"would read it as '{name}'" in msg


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (("k = 8.0", '"\uff50\uff49" = 8.0'), "parameters.\uff50\uff49"),
        (('coordinates = ["x"]', 'coordinates = ["\uff58"]'), "coordinates"),
        (('inputs = ["F"]', 'inputs = ["\U0001d405"]'), "inputs"),
    ],
)
def test_declared_names_must_be_ascii(change, field):
    msg = refused(SPRING.replace(*change), field, "not ASCII")
    assert "would read it as" in msg


def test_python_would_have_folded_the_look_alike_silently():
    # What the check guards against: ast NFKC-normalizes identifiers, so the full-width
    # pi became the constant pi (issue 13, exit 0 with another A).
    import ast

    assert ast.parse("\uff50\uff49", mode="eval").body.id == "pi"
    with pytest.raises(ModelFileError, match="not ASCII"):
        parse_expression("\uff50\uff49*x", {"x": sympy.Symbol("x")})


# ------------------------------------------------------------- long sums, nesting
@settings(max_examples=6, deadline=None)
@given(st.integers(500, 3000), st.integers(0, 2**32 - 1))
def test_long_random_sums_parse_to_the_directly_built_sum(n, seed):
    rng = np.random.default_rng(seed)
    x, y, k = sympy.symbols("x y k", real=True)
    names = {"x": x, "y": y, "k": k}
    terms, parts = [], []
    for _ in range(n):
        c = float(rng.uniform(-10, 10))
        a, b = int(rng.integers(0, 4)), int(rng.integers(0, 4))
        sign = "-" if rng.random() < 0.3 else "+"
        parts.append(f" {sign} {c!r}*x**{a}*y**{b}*k")
        terms.append((-1 if sign == "-" else 1) * sympy.Rational(repr(c)) * x**a * y**b * k)
    text = "".join(parts).lstrip(" +")
    assert parse_expression(text, names) == sympy.Add(*terms)


def _chain_energy(links: int) -> str:
    def phi(j):
        return "(" + " + ".join(f"q{a}" for a in range(1, j + 1)) + ")"

    terms = [f"0.5*m{i}*l{j}*l{k}*cos({phi(j)} - {phi(k)})*q{a}_dot*q{b}_dot"
             for i in range(1, links + 1) for j in range(1, i + 1) for k in range(1, i + 1)
             for a in range(1, j + 1) for b in range(1, k + 1)]
    params = "\n".join(f"m{i} = {1.0 + 0.1 * i}\nl{i} = {0.3 + 0.01 * i}"
                       for i in range(1, links + 1))
    return textwrap.dedent(f'''\
        name = "chain"
        coordinates = [{", ".join(f'"q{i}"' for i in range(1, links + 1))}]
        inputs = [{", ".join(f'"u{i}"' for i in range(1, links + 1))}]
        [parameters]
        ''') + params + textwrap.dedent(f'''
        [energy]
        kinetic = """{" + ".join(terms)}"""
        potential = "{" + ".join(f"{10.0 * i}*q{i}**2" for i in range(1, links + 1))}"
        [forces]
        ''') + "\n".join(f'q{i} = "u{i}"' for i in range(1, links + 1)) + "\n"


def test_a_ten_link_chain_with_thousands_of_terms_parses_and_linearizes_right():
    links = 10
    text = _chain_energy(links)
    assert text.count("*cos(") == 7942  # the kinetic energy written out term by term
    lin = MechanicalModel.from_toml(text, source="chain.toml").linearize()
    m = np.array([1.0 + 0.1 * i for i in range(1, links + 1)])
    lengths = np.array([0.3 + 0.01 * i for i in range(1, links + 1)])
    # Point masses at the link ends, at q = 0: d p_i / d q_a = [0, sum_{j=a..i} l_j].
    M = np.zeros((links, links))
    for i in range(links):
        J = np.array([lengths[a:i + 1].sum() if a <= i else 0.0 for a in range(links)])
        M += m[i] * np.outer(J, J)
    K = np.diag([2 * 10.0 * i for i in range(1, links + 1)])
    expected = -np.linalg.solve(M, K)  # zero entries come out as rounding, 1e-13 of the largest
    np.testing.assert_allclose(lin.Ac[1::2, 0::2], expected, rtol=1e-10,
                               atol=1e-12 * np.abs(expected).max())
    Minv = np.linalg.inv(M)
    np.testing.assert_allclose(lin.Bc[1::2, :], Minv, rtol=1e-10, atol=1e-12 * np.abs(Minv).max())


_WRAPPERS = ["sin({e})", "-({e})", "({e})**2", "(1 + {e})", "2*({e})", "sqrt(2 + ({e})**2)",
             "({e} + " + " + ".join(f"{i}*x" for i in range(1, 200)) + ")"]


def _effective_exponent(wrappers) -> float:
    """The largest effective exponent of x that the wrappers build, by the documented rule
    (exponents of nested powers multiply, a square root halves, a function call or a sum
    starts none: ``sin(x**4)**2`` is 2, ``((x)**2)**2`` is 4)."""
    power = largest = 1.0
    for w in wrappers:
        if "**2" in w:
            power = 2.0 * max(1.0, power)
            largest = max(largest, power)
        if w.startswith("sqrt"):
            power = 0.5 * max(1.0, power)
        elif w.startswith("sin"):
            power = 1.0
    return largest


@settings(max_examples=40, deadline=None)
@given(st.lists(st.sampled_from(_WRAPPERS), min_size=1, max_size=80))
def test_nesting_is_limited_by_depth_not_by_terms(wrappers):
    x = sympy.Symbol("x", real=True)
    text = "x"
    for w in wrappers:
        text = w.format(e=text)
    depth = len(wrappers)
    if depth <= MAX_NESTING - 10:
        if _effective_exponent(wrappers) > MAX_EXPONENT:  # a depth the nesting allows, but
            # seven squares in a row are x**128: the exponent cap refuses it, by name
            with pytest.raises(ModelFileError, match=rf"exponent .*at most {MAX_EXPONENT}"):
                parse_expression(text, {"x": x})
        else:
            got = parse_expression(text, {"x": x})
            assert got.has(x)
    elif depth > MAX_NESTING + 5:
        with pytest.raises(ModelFileError, match="nested too deeply"):
            parse_expression(text, {"x": x}, path="n.toml", field="energy.kinetic")


@pytest.mark.parametrize("text", ["-" * 200_000 + "x", "(" * 5000 + "x" + ")" * 5000,
                                  "x" + "**2" * 3000, "sin(" * 1000 + "x" + ")" * 1000],
                         ids=["unary", "parentheses", "powers", "calls"])
def test_pathological_nesting_is_one_sentence(text):
    with pytest.raises(ModelFileError, match=r"n\.toml, field 'f': expression nested too "
                                             r"deeply") as info:
        parse_expression(text, {"x": sympy.Symbol("x")}, path="n.toml", field="f")
    assert len(str(info.value)) < 400


# ------------------------------------------------------------- messages keep file and field
@pytest.mark.parametrize(
    ("change", "field", "match"),
    [
        (("dt = 0.1", "dt = 1e300"), "discretization.dt", "overflows a double"),
        (("m = 2.0", "m = 1e-300"), "discretization.dt", "m = 1e-300"),
        (("k = 8.0", "k = 1e308"), "discretization.dt", "k = 1e+308"),
        (('x = "F"', 'x = "sqrt(F)"'), "forces.x", "not finite"),
        (('x = "F"', 'x = "exp(F)"'), "forces", "did not converge"),
        (('x = "F"', 'x = "F*x + 1"'), "endpoint", "not an equilibrium"),
        (("m = 2.0", 'm = "1e200*1e200"'), "parameters.m", "overflows a double"),
        (("m = 2.0", 'm = "1e-400"'), "parameters.m", "too small for a double"),
    ],
)
def test_overflow_and_degenerate_models_name_the_file_and_the_field(change, field, match):
    refused(SPRING.replace(*change), field, match)


def test_an_unknown_name_among_100000_parameters_gives_a_short_message():
    params = "\n".join(f"p{i} = {i}.5" for i in range(100_000))
    text = SPRING.replace("k = 8.0", "k = 8.0\n" + params).replace("1/2*m*x_dot", "1/2*mass*x_dot")
    msg = refused(text, "energy.kinetic", "unknown name 'mass'", "100004 in all")
    assert len(msg) < 1000


def test_an_unknown_name_suggests_the_close_ones():
    msg = refused(SPRING.replace("1/2*k*x**2", "1/2*kk*x**2"), "energy.potential",
                  "unknown name 'kk'")
    assert "did you mean k" in msg


@pytest.mark.parametrize(
    ("key", "count", "limit"),
    [("coordinates", MAX_MODEL_STATES // 2 + 1, MAX_MODEL_STATES),
     ("inputs", MAX_MODEL_INPUTS + 1, MAX_MODEL_INPUTS)],
)
def test_energy_models_past_the_size_limits_are_one_sentence(key, count, limit):
    names = ", ".join(f'"{key[0]}{i}"' for i in range(count))
    msg = refused(SPRING.replace(f"{key} = " + ('["x"]' if key == "coordinates" else '["F"]'),
                                 f"{key} = [{names}]"), key, f"{count} names given")
    assert str(limit) in msg


def test_energy_files_that_are_not_utf8_or_nest_too_deep_are_named(tmp_path):
    path = tmp_path / "bad.toml"
    data = SPRING.encode() + b'\ndescription = "\xff"\n'
    path.write_bytes(data)
    line = data[:data.index(b"\xff")].count(b"\n") + 1
    with pytest.raises(ModelFileError, match=rf"bad\.toml: not a UTF-8 text model file "
                                             rf"\(byte 0xff at offset \d+, line {line}\)"):
        load_energy_model(path)
    path.write_text(SPRING + "deep = " + "[" * 100_000 + "]" * 100_000 + "\n")
    with pytest.raises(ModelFileError, match=r"bad\.toml: not valid TOML"):
        load_energy_model(path)


# ------------------------------------------------------------- model JSON
GOOD = {"format": "deadbeat.discrete-model/1", "A": [[1.0, 0.1], [0.0, 1.0]],
        "B": [[0.005], [0.1]], "dt": 0.1}


def _load(tmp_path, data=None, text=None):
    path = tmp_path / "model.json"
    if text is None:
        text = json.dumps(data)
    path.write_text(text) if isinstance(text, str) else path.write_bytes(text)
    return DiscreteModel.load(path)


_NOT_A_NUMBER = st.one_of(st.booleans(), st.none(),
                          st.floats(allow_nan=False).map(repr),
                          st.text(max_size=5), st.lists(st.integers(), max_size=2))


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.sampled_from(["A", "B"]), st.data(), _NOT_A_NUMBER)
def test_json_matrix_entries_must_be_numbers(tmp_path, key, data, bad):
    value = json.loads(json.dumps(GOOD[key]))
    i = data.draw(st.integers(0, len(value) - 1))
    j = data.draw(st.integers(0, len(value[i]) - 1))
    if isinstance(bad, list) and not bad:
        bad = [1, 2]  # a nested list: a ragged or 3-D matrix
    value[i][j] = bad
    with pytest.raises(ModelFileError) as info:
        _load(tmp_path, {**GOOD, key: value})
    assert info.value.field == key and "model.json" in str(info.value)


@pytest.mark.parametrize("dt", [True, False, "0.1", None, [0.1], {"s": 0.1}])
def test_json_dt_must_be_a_number(tmp_path, dt):
    with pytest.raises(ModelFileError, match=r"model\.json, field 'dt'"):
        _load(tmp_path, {**GOOD, "dt": dt})


def test_json_name_and_meta_limits_must_be_typed(tmp_path):
    with pytest.raises(ModelFileError, match=r"field 'name'"):
        _load(tmp_path, {**GOOD, "name": ["x"]})
    m = _load(tmp_path, {**GOOD, "meta": {"umax": "1300"}})
    with pytest.raises(ValueError, match=r"meta\['umax'\]"):
        m.recorded_limits()
    m = _load(tmp_path, {**GOOD, "meta": {"umax": True}})
    with pytest.raises(ValueError, match=r"meta\['umax'\]"):
        m.recorded_limits()


def test_json_models_past_the_state_and_input_limits_are_one_sentence(tmp_path):
    n = MAX_MODEL_STATES + 1
    with pytest.raises(ModelFileError, match=rf"field 'A': A has {n} rows.*at most "
                                             rf"{MAX_MODEL_STATES}"):
        _load(tmp_path, {**GOOD, "A": [[0.0]] * n, "B": [[0.0]] * n})
    m = MAX_MODEL_INPUTS + 1
    with pytest.raises(ModelFileError, match=rf"field 'B': B has {m} columns"):
        _load(tmp_path, {**GOOD, "B": [[0.0] * m, [0.0] * m]})
    big = tmp_path / "big.json"
    with open(big, "wb") as fh:
        fh.truncate(33 * 2**20)  # larger than MAX_MODEL_FILE_BYTES: refused unread
    with pytest.raises(ModelFileError, match=r"big\.json: larger than 32 MiB"):
        DiscreteModel.load(big)


@pytest.mark.parametrize("depth", [MAX_JSON_DEPTH + 1, 10_000, 100_000])
def test_json_nested_deep_names_the_file(tmp_path, depth):
    meta = "[" * depth + "]" * depth
    text = json.dumps(GOOD)[:-1] + f', "meta": {{"x": {meta}}}}}'
    with pytest.raises(ModelFileError, match=r"model\.json: .*nested deeper") as info:
        _load(tmp_path, text=text)
    assert len(str(info.value)) < 300


def test_json_that_is_not_utf8_names_the_file_and_the_byte(tmp_path):
    text = json.dumps({**GOOD, "name": "x"}).encode().replace(b'"x"', b'"\xff"')
    with pytest.raises(ModelFileError, match=r"model\.json: not a UTF-8 text model file "
                                             r"\(byte 0xff at offset \d+, line 1\)"):
        _load(tmp_path, text=text)


# ------------------------------------------------------------- log metadata
LOG = "# deadbeat-log/1\n# dt: 0.005\n{meta}motor,load,dac\n0,0,448\n1,0,448\n"


@pytest.mark.parametrize("depth", [MAX_JSON_DEPTH + 1, 100_000])
def test_log_metadata_nested_deep_names_file_line_and_field(tmp_path, depth):
    path = tmp_path / "run.csv"
    path.write_text(LOG.format(meta=f"# rig: {'[' * depth}{']' * depth}\n"))
    with pytest.raises(IdentificationError, match=r"run\.csv, line 3: field 'rig': JSON nested "
                                                  r"deeper"):
        read_log(path)


def test_log_with_a_byte_that_is_not_utf8_names_the_file(tmp_path):
    path = tmp_path / "run.csv"
    path.write_bytes(LOG.format(meta="# rig: \"bench\"\n").encode().replace(b"bench", b"\xff"))
    with pytest.raises(IdentificationError, match=r"run\.csv: not a UTF-8 text log \(byte 0xff "
                                                  r"at offset \d+, line 3\)"):
        read_log(path)


@pytest.mark.parametrize(
    ("meta", "match"),
    [
        ("# positions: [" + ", ".join(f'"p{i}"' for i in range(200)) + "]\n",
         r"field 'positions': 200 columns named"),
        ('# target: ["9000", true]\n', r"field 'target': expected a JSON list of numbers"),
        ("# dt: true\n", r"field 'dt': expected a positive number"),
        ('# run_column: ["run"]\n', r"field 'run_column'"),
    ],
)
def test_log_metadata_types_and_sizes_are_checked(tmp_path, meta, match):
    path = tmp_path / "run.csv"
    path.write_text(LOG.replace("# dt: 0.005\n", "").format(meta=meta))
    with pytest.raises(IdentificationError, match=r"run\.csv: " + match) as info:
        read_log(path)
    assert len(str(info.value)) < 600
