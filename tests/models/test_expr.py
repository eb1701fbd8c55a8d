"""The allow-list expression parser: what it accepts, what it refuses, that it evaluates nothing."""

from __future__ import annotations

import pytest
import sympy
from hypothesis import given, settings
from hypothesis import strategies as st

from deadbeat.errors import ModelFileError
from deadbeat.models._expr import FUNCTIONS, MAX_EXPONENT, parse_expression

x, y, k = sympy.symbols("x y k", real=True)
NAMES = {"x": x, "y": y, "k": k}


def parse(text: str, **kw) -> sympy.Expr:
    return parse_expression(text, NAMES, path="m.toml", field="energy.kinetic", **kw)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("1/2*k*x**2", k * x**2 / 2),
        ("-x + +y", -x + y),
        ("(x - y)**2", (x - y) ** 2),
        ("0.1*x", sympy.Rational(1, 10) * x),  # decimals stay exact
        ("3.7e5", sympy.Integer(370000)),
        ("2*pi", 2 * sympy.pi),
        ("x**-2", x**-2),
        ("k**(1/2)", sympy.sqrt(k)),
        ("sqrt(k)*atan2(y, x) + Abs(x)", sympy.sqrt(k) * sympy.atan2(y, x) + sympy.Abs(x)),
        ("sin(x) + cos(x) + tan(x) + exp(x) + log(k)",
         sympy.sin(x) + sympy.cos(x) + sympy.tan(x) + sympy.exp(x) + sympy.log(k)),
        ("sinh(x) + cosh(x) + tanh(x) + asin(x) + acos(x) + atan(x)",
         sympy.sinh(x) + sympy.cosh(x) + sympy.tanh(x) + sympy.asin(x) + sympy.acos(x)
         + sympy.atan(x)),
        ("1/2*k\n   *x**2\n", k * x**2 / 2),  # TOML multi-line strings
        ("2**10*x", 1024 * x),
    ],
)
def test_allowed_expressions(text, expected):
    assert parse(text) == expected


def test_every_listed_function_is_callable():
    for name, (fn, nargs) in FUNCTIONS.items():
        args = ", ".join(["x", "y"][:nargs])
        assert parse(f"{name}({args})") == fn(*[x, y][:nargs])


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("x.real", r"attribute access not allowed: 'x.real'"),
        ("().__class__", r"attribute access not allowed"),
        ("__import__('os').system('true')", r"attribute access not allowed|dunder"),
        ("__import__('os')", r"dunder name '__import__' not allowed"),
        ("__builtins__", r"dunder name '__builtins__'"),
        ("eval('1')", r"calls of 'eval' not allowed in 'eval\('1'\)'"),
        ("sympify('x')", r"calls of 'sympify' not allowed"),
        ("x[0]", r"subscripts not allowed: 'x\[0\]'"),
        ("lambda: x", r"lambdas not allowed: 'lambda: x'"),
        ("(lambda t: t)(x)", r"lambdas not allowed"),
        ("z*x", r"unknown name 'z' in 'z\*x'.*known names: k, x, y"),
        ("sin", r"function 'sin' must be called"),
        ("sin(x, y)", r"sin\(\) takes 1 argument, got 2"),
        ("atan2(x)", r"atan2\(\) takes 2 arguments, got 1"),
        ("sin(x=1)", r"keyword arguments not allowed"),
        ("9**9**9", r"exponent 387420489 in '9\*\*9\*\*9' is too large \(at most 100"),
        ("x**1000", r"exponent 1000 in 'x\*\*1000' is too large"),
        ("(10**100)**10", r"'\(10\*\*100\)\*\*10' would overflow a double"),
        ("x**y", r"exponent in 'x\*\*y' must be a number or an expression of parameters"),
        ("x // 2", r"operator not allowed: 'x // 2'"),
        ("x % 2", r"operator not allowed"),
        ("x ^ 2", r"operator not allowed"),
        ("~x", r"operator not allowed"),
        ("x < y", r"comparisons not allowed"),
        ("x and y", r"boolean operators not allowed"),
        ("x if y else k", r"conditional expressions not allowed"),
        ("'text'", r"constant 'text' not allowed"),
        ("True", r"constant True not allowed"),
        ("1j", r"constant 1j not allowed"),
        ("[x]", r"'List' syntax not allowed"),
        ("(x, y)", r"'Tuple' syntax not allowed"),
        ("{x}", r"'Set' syntax not allowed"),
        ("(y := 2)", r"assignment expressions not allowed"),
        ("x/0", r"division by zero in 'x/0'"),
        ("0**-1", r"divides by zero"),
        ("x +", r"not a valid expression"),
        ("x = 1", r"not a valid expression"),
        ("x # comment", r"'#' not allowed"),
        ("", r"expected an expression, got an empty string"),
        ("-" * 200_000 + "x", r"nested too deeply"),
    ],
)
def test_refused_with_file_key_and_text(text, match):
    with pytest.raises(ModelFileError, match=r"m\.toml, field 'energy\.kinetic': .*" + match):
        parse(text)


def test_not_a_string():
    with pytest.raises(ModelFileError, match="expected an expression"):
        parse_expression(["x"], NAMES, path="m.toml", field="forces.x")


def test_exponent_limit_sees_parameter_values():
    p = sympy.Symbol("p", real=True)
    names = {**NAMES, "p": p}
    assert parse_expression("x**p", names, values={p: sympy.Integer(3)}) == x**p
    with pytest.raises(ModelFileError, match=f"at most {MAX_EXPONENT}"):
        parse_expression("x**p", names, values={p: sympy.Integer(10**6)})


def test_nothing_is_evaluated(monkeypatch):
    # A name that would run code if it reached eval/sympify is refused before anything runs.
    import builtins

    called = []
    monkeypatch.setattr(builtins, "eval", lambda *a, **k: called.append(a))
    monkeypatch.setattr(sympy, "sympify", lambda *a, **k: called.append(a))
    assert parse("k*x**2 + sin(y)") == k * x**2 + sympy.sin(y)
    with pytest.raises(ModelFileError):
        parse("__import__('os').getcwd()")
    assert called == []


# A small grammar of allowed expressions: the parse equals the tree built directly. Each case
# carries (text, tree, whether some step of building the tree met a constant that is not a
# finite real double); sympy folds such a step away later (zoo**0 is 1), so the flag is kept
# as the tree is built, not read back from the finished tree.
_leaf = st.sampled_from([("x", x, False), ("y", y, False), ("k", k, False),
                         ("2", sympy.Integer(2), False),
                         ("0.5", sympy.Rational(1, 2), False), ("pi", sympy.pi, False)])


def _node(text, tree, *children):
    return text, tree, any(c[2] for c in children) or _has_nonfinite_constant(tree)


def _combine(children):
    binop = st.tuples(children, st.sampled_from(["+", "-", "*"]), children).map(
        lambda t: _node(f"({t[0][0]}) {t[1]} ({t[2][0]})",
                        {"+": t[0][1] + t[2][1], "-": t[0][1] - t[2][1],
                         "*": t[0][1] * t[2][1]}[t[1]], t[0], t[2]))
    power = st.tuples(children, st.integers(-3, 4)).map(
        lambda t: _node(f"({t[0][0]})**{t[1]}", t[0][1] ** t[1], t[0]))
    func = st.tuples(st.sampled_from(["sin", "cos", "exp"]), children).map(
        lambda t: _node(f"{t[0]}({t[1][0]})", FUNCTIONS[t[0]][0](t[1][1]), t[1]))
    return binop | power | func


@settings(max_examples=60, deadline=None)
@given(st.recursive(_leaf, _combine, max_leaves=8))
def test_parse_equals_the_directly_built_tree(case):
    text, expected, met_nonfinite = case
    try:
        got = parse(text)
    except ModelFileError as exc:
        # only a value that is not a finite real double may be refused (0**negative, an
        # overflow), and then building the tree directly really met one
        assert "not a finite real number" in str(exc) or "divides by zero" in str(exc)
        assert met_nonfinite, (text, expected)
        return
    assert sympy.simplify(got - expected) == 0


@pytest.mark.parametrize("text", ["(((x) - (x))**-1)**0", "((x) - (x))**-2"])
def test_a_division_by_zero_folded_away_later_is_still_refused(text):
    # sympy would fold zoo**0 to 1; the file still divides by zero, and says so
    with pytest.raises(ModelFileError, match="divides by zero|not a finite real number"):
        parse(text)


def _has_nonfinite_constant(expr) -> bool:
    """Whether a constant sub-expression of ``expr`` is not a finite real double."""
    for sub in sympy.preorder_traversal(expr):
        if sub.free_symbols:
            continue
        if sub.has(sympy.zoo, sympy.nan, sympy.oo, -sympy.oo):
            return True
        value = complex(sub.evalf(30))
        if not (abs(value.real) <= 1.7976931348623157e308 and value.imag == 0):
            return True
    return False
