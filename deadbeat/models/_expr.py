"""Allow-list expression parser for model files.

An expression in a model file is parsed with :mod:`ast` into a syntax tree that
is walked here node by node and translated to sympy. Nothing is evaluated as
Python and no string reaches ``sympify``: a node that is not on the allow-list
is rejected with the file, the key and the offending text.

Allowed: numbers, declared names, ``+ - * / **``, unary ``+ -``, parentheses,
and calls of the functions in :data:`FUNCTIONS`; the constant ``pi``.
"""

from __future__ import annotations

import ast
import math
from collections.abc import Mapping

import sympy

from ..errors import ModelFileError

__all__ = ["FUNCTIONS", "CONSTANTS", "MAX_EXPONENT", "RESERVED", "parse_expression"]

#: Functions an expression may call, with their number of arguments.
FUNCTIONS: dict[str, tuple[object, int]] = {
    "sin": (sympy.sin, 1),
    "cos": (sympy.cos, 1),
    "tan": (sympy.tan, 1),
    "exp": (sympy.exp, 1),
    "log": (sympy.log, 1),
    "sqrt": (sympy.sqrt, 1),
    "sinh": (sympy.sinh, 1),
    "cosh": (sympy.cosh, 1),
    "tanh": (sympy.tanh, 1),
    "asin": (sympy.asin, 1),
    "acos": (sympy.acos, 1),
    "atan": (sympy.atan, 1),
    "atan2": (sympy.atan2, 2),
    "Abs": (sympy.Abs, 1),
}

#: Named constants.
CONSTANTS: dict[str, sympy.Expr] = {"pi": sympy.pi}

#: Names a model file may not declare (functions and constants).
RESERVED = frozenset(FUNCTIONS) | frozenset(CONSTANTS)

#: Largest magnitude of a constant exponent. Mechanical energies need squares
#: and small powers; ``9**9**9`` (an exponent of 387 420 489) is refused
#: before anything is computed.
MAX_EXPONENT = 100

#: Largest decimal order of magnitude of a power of a number (double range).
_MAX_DIGITS = 308

_ALLOWED_TEXT = (
    "numbers, declared names, + - * / **, parentheses and the functions "
    + " ".join(FUNCTIONS)
    + " and the constant pi"
)

_BINOPS = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.Pow: "**"}


class _Walker:
    def __init__(
        self,
        text: str,
        names: Mapping[str, sympy.Expr],
        values: Mapping[sympy.Symbol, sympy.Expr],
        path: str | None,
        field: str | None,
        hint: str | None,
    ) -> None:
        self.text = text
        self.names = names
        self.values = values
        self.path = path
        self.field = field
        self.hint = hint

    def fail(self, message: str) -> ModelFileError:
        return ModelFileError(message, path=self.path, field=self.field)

    def segment(self, node: ast.AST) -> str:
        seg = ast.get_source_segment(self.text, node)
        return seg if seg is not None else self.text

    def walk(self, node: ast.AST) -> sympy.Expr:
        method = getattr(self, f"visit_{type(node).__name__}", None)
        if method is None:
            raise self.fail(self._not_allowed(node))
        return method(node)

    def _not_allowed(self, node: ast.AST) -> str:
        what = {
            ast.Attribute: "attribute access",
            ast.Subscript: "subscripts",
            ast.Lambda: "lambdas",
            ast.Compare: "comparisons",
            ast.BoolOp: "boolean operators",
            ast.IfExp: "conditional expressions",
            ast.Starred: "starred arguments",
            ast.NamedExpr: "assignment expressions",
        }.get(type(node))
        if what is None:
            what = f"'{type(node).__name__}' syntax"
        return f"{what} not allowed: '{self.segment(node)}' (expected {_ALLOWED_TEXT})"

    # ---------------------------------------------------------------- leaves
    def visit_Constant(self, node: ast.Constant) -> sympy.Expr:
        value = node.value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(
                f"constant {value!r} not allowed in '{self.text}' (expected a real number)"
            )
        if isinstance(value, int):
            return sympy.Integer(value)
        if not math.isfinite(value):
            raise self.fail(f"number '{self.segment(node)}' is not finite")
        # The shortest repr of a float is its decimal literal: keep it exact.
        return sympy.Rational(repr(value))

    def visit_Name(self, node: ast.Name) -> sympy.Expr:
        name = node.id
        if name.startswith("__") or name.endswith("__"):
            raise self.fail(f"dunder name '{name}' not allowed in '{self.text}'")
        if name in self.names:
            return self.names[name]
        if name in CONSTANTS:
            return CONSTANTS[name]
        if name in FUNCTIONS:
            raise self.fail(f"function '{name}' must be called, got '{self.text}'")
        known = ", ".join(sorted(self.names)) or "none"
        hint = f" ({self.hint})" if self.hint else ""
        raise self.fail(f"unknown name '{name}' in '{self.text}'{hint}; known names: {known}")

    # ---------------------------------------------------------------- operators
    def visit_UnaryOp(self, node: ast.UnaryOp) -> sympy.Expr:
        if isinstance(node.op, ast.USub):
            return -self.walk(node.operand)
        if isinstance(node.op, ast.UAdd):
            return self.walk(node.operand)
        raise self.fail(
            f"operator not allowed: '{self.segment(node)}' (expected {_ALLOWED_TEXT})"
        )

    def visit_BinOp(self, node: ast.BinOp) -> sympy.Expr:
        op = type(node.op)
        if op not in _BINOPS:
            raise self.fail(
                f"operator not allowed: '{self.segment(node)}' (expected {_ALLOWED_TEXT})"
            )
        left = self.walk(node.left)
        right = self.walk(node.right)
        if op is ast.Add:
            return left + right
        if op is ast.Sub:
            return left - right
        if op is ast.Mult:
            return left * right
        if op is ast.Div:
            if right == 0:
                raise self.fail(f"division by zero in '{self.segment(node)}'")
            return left / right
        return self._power(node, left, right)

    def _power(self, node: ast.BinOp, base: sympy.Expr, exponent: sympy.Expr) -> sympy.Expr:
        seg = self.segment(node)
        value = exponent.xreplace(dict(self.values)) if self.values else exponent
        if not value.is_number:
            raise self.fail(
                f"exponent in '{seg}' must be a number or an expression of parameters, "
                f"got '{exponent}'"
            )
        mag = abs(complex(value.evalf(30)))
        if not math.isfinite(mag) or mag > MAX_EXPONENT:
            raise self.fail(
                f"exponent {_short(value)} in '{seg}' is too large "
                f"(at most {MAX_EXPONENT} in magnitude)"
            )
        bval = base.xreplace(dict(self.values)) if self.values else base
        if bval.is_number:
            bmag = abs(complex(bval.evalf(30)))
            if bmag > 0 and mag * abs(math.log10(bmag)) > _MAX_DIGITS:
                digits = mag * abs(math.log10(bmag))
                raise self.fail(f"'{seg}' would overflow a double (about 10^{digits:.0f})")
            if bmag == 0 and complex(value.evalf(30)).real < 0:
                raise self.fail(f"'{seg}' divides by zero")
        return sympy.Pow(base, exponent)

    def visit_Call(self, node: ast.Call) -> sympy.Expr:
        func = node.func
        if isinstance(func, (ast.Attribute, ast.Subscript, ast.Lambda)):
            raise self.fail(self._not_allowed(func))
        if not isinstance(func, ast.Name):
            raise self.fail(
                f"calls of '{self.segment(func)}' not allowed in '{self.text}' "
                f"(allowed functions: {' '.join(FUNCTIONS)})"
            )
        name = func.id
        if name.startswith("__") or name.endswith("__"):
            raise self.fail(f"dunder name '{name}' not allowed in '{self.text}'")
        if name not in FUNCTIONS:
            raise self.fail(
                f"calls of '{name}' not allowed in '{self.text}' "
                f"(allowed functions: {' '.join(FUNCTIONS)})"
            )
        if node.keywords:
            raise self.fail(f"keyword arguments not allowed: '{self.segment(node)}'")
        fn, nargs = FUNCTIONS[name]
        if len(node.args) != nargs:
            raise self.fail(
                f"{name}() takes {nargs} argument{'s' if nargs > 1 else ''}, "
                f"got {len(node.args)} in '{self.segment(node)}'"
            )
        args = [self.walk(a) for a in node.args]
        return fn(*args)  # type: ignore[operator]


def _short(value: sympy.Expr) -> str:
    text = str(value)
    return text if len(text) <= 40 else f"{text[:20]}...({len(text)} characters)"


def parse_expression(
    text: object,
    names: Mapping[str, sympy.Expr],
    *,
    values: Mapping[sympy.Symbol, sympy.Expr] | None = None,
    path: str | None = None,
    field: str | None = None,
    hint: str | None = None,
) -> sympy.Expr:
    """Parse one model-file expression into sympy, from an allow-list.

    Parameters
    ----------
    text : str
        The expression as written (TOML multi-line strings are fine).
    names : mapping of str to sympy expression
        The names the expression may use (coordinates, velocities, inputs,
        parameters) and what they stand for.
    values : mapping of sympy.Symbol to number, optional
        Numeric values of parameter symbols; used only to check that
        exponents stay small.
    path, field : str, optional
        File and key, for the error message.
    hint : str, optional
        Said after an unknown name (what the field may use).

    Returns
    -------
    sympy.Expr

    Raises
    ------
    ModelFileError
        Syntax errors, anything off the allow-list (attribute access, other
        calls, dunder names, subscripts, lambdas, unknown names), exponents
        larger than :data:`MAX_EXPONENT` in magnitude or powers that would
        overflow a double. The message names the file, the key and the
        offending text.

    Examples
    --------
    >>> import sympy
    >>> from deadbeat.models._expr import parse_expression
    >>> x = sympy.Symbol("x")
    >>> parse_expression("1/2*k*x**2", {"x": x, "k": sympy.Symbol("k")})
    k*x**2/2
    """
    if not isinstance(text, str):
        raise ModelFileError(
            f"expected an expression (a string) or a number, got {text!r}", path=path, field=field
        )
    flat = text.replace("\r", " ").replace("\n", " ").replace("\t", " ").strip()
    if not flat:
        raise ModelFileError("expected an expression, got an empty string", path=path, field=field)
    if "#" in flat:
        raise ModelFileError(
            f"'#' not allowed in an expression, got '{flat}'", path=path, field=field
        )
    try:
        tree = ast.parse(flat, mode="eval")
    except (RecursionError, MemoryError):
        raise ModelFileError(
            f"expression nested too deeply ({len(flat)} characters)", path=path, field=field
        ) from None
    except SyntaxError as exc:
        col = f" at column {exc.offset}" if exc.offset else ""
        raise ModelFileError(
            f"not a valid expression{col}: '{flat}' ({exc.msg})", path=path, field=field
        ) from None
    walker = _Walker(flat, names, values or {}, path, field, hint)
    try:
        return walker.walk(tree.body)
    except RecursionError:
        raise ModelFileError(
            f"expression nested too deeply ({len(flat)} characters)", path=path, field=field
        ) from None
