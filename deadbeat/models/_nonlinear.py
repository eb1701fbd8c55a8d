"""sympy expressions to casadi, and the one-sample integrator under a held input."""

from __future__ import annotations

from collections.abc import Mapping

import casadi as ca
import sympy

from ..errors import ModelError

__all__ = ["to_casadi", "lagrange_casadi"]

_FUNCS = {
    sympy.sin: ca.sin,
    sympy.cos: ca.cos,
    sympy.tan: ca.tan,
    sympy.exp: ca.exp,
    sympy.log: ca.log,
    sympy.sinh: ca.sinh,
    sympy.cosh: ca.cosh,
    sympy.tanh: ca.tanh,
    sympy.asin: ca.asin,
    sympy.acos: ca.acos,
    sympy.atan: ca.atan,
    sympy.Abs: ca.fabs,
    sympy.sign: ca.sign,
}


def to_casadi(expr: sympy.Expr, symbols: Mapping[sympy.Symbol, ca.SX], _memo=None) -> ca.SX:
    """Translate a sympy expression (of the allow-listed functions) to casadi ``SX``.

    Parameters
    ----------
    expr : sympy.Expr
        Free symbols must all be keys of ``symbols``.
    symbols : mapping of sympy.Symbol to casadi.SX

    Raises
    ------
    ModelError
        A symbol or function that has no casadi counterpart, or a number that is
        not a finite real double. Numbers are converted without ``evalf``: a
        composite number (``sqrt(2)``, ``sin(1/10)``) is translated node by
        node like any other expression.

    Examples
    --------
    >>> import casadi as ca, sympy
    >>> from deadbeat.models._nonlinear import to_casadi
    >>> x = sympy.Symbol("x")
    >>> X = ca.SX.sym("x")
    >>> ca.Function("f", [X], [to_casadi(sympy.sin(x)**2 + x/2, {x: X})])(1.0)
    DM(1.20807)
    """
    memo: dict = {} if _memo is None else _memo
    if expr in memo:
        return memo[expr]
    if expr.is_Symbol:
        if expr not in symbols:
            raise ModelError(f"symbol '{expr}' has no value in the casadi model")
        out = symbols[expr]
    elif expr.is_Number or expr.is_NumberSymbol:
        if not expr.is_extended_real or not expr.is_finite:
            raise ModelError(f"'{expr}' is not a finite real number")
        # A fraction as p / q in integers: the correctly rounded double, never evalf.
        try:
            out = ca.SX(int(expr.p) / int(expr.q) if expr.is_Rational else float(expr))
        except OverflowError:
            raise ModelError(f"'{expr}' overflows a double") from None
    elif expr is sympy.I:
        raise ModelError("the imaginary unit has no place in a real model")
    elif expr.is_Add:
        out = ca.SX(0)
        for a in expr.args:
            out = out + to_casadi(a, symbols, memo)
    elif expr.is_Mul:
        out = ca.SX(1)
        for a in expr.args:
            out = out * to_casadi(a, symbols, memo)
    elif expr.is_Pow:
        base, exponent = expr.args
        b = to_casadi(base, symbols, memo)
        if exponent.is_Integer:
            k = int(exponent)
            out = b**k if k >= 0 else 1 / b ** (-k)
        elif exponent == sympy.S.Half:
            out = ca.sqrt(b)
        else:
            out = b ** to_casadi(exponent, symbols, memo)
    elif expr.func is sympy.atan2:
        y, x = (to_casadi(a, symbols, memo) for a in expr.args)
        out = ca.atan2(y, x)
    elif expr.func in _FUNCS:
        out = _FUNCS[expr.func](to_casadi(expr.args[0], symbols, memo))
    else:
        raise ModelError(f"'{expr.func.__name__}' in '{expr}' has no casadi counterpart")
    memo[expr] = out
    return out


def lagrange_casadi(T: ca.SX, V: ca.SX, D: ca.SX, Q: ca.SX, q: ca.SX, qd: ca.SX
                    ) -> tuple[ca.SX, ca.SX]:
    """``M`` and ``f`` of ``M q'' = f`` by casadi's algorithmic differentiation.

    The same formula as :func:`deadbeat.models._lagrange.lagrange_equations`
    (``f = Q - C q' + dT/dq - dV/dq - dD/dq'``, ``C = d2T/dq' dq``), on casadi
    expressions: the fast route to numbers.

    Examples
    --------
    >>> import casadi as ca
    >>> from deadbeat.models._nonlinear import lagrange_casadi
    >>> x, v, F = ca.SX.sym("x"), ca.SX.sym("v"), ca.SX.sym("F")
    >>> M, f = lagrange_casadi(v**2, 4 * x**2, ca.SX(0), F, x, v)
    >>> ca.Function("g", [x, F], [M, f])(1.0, 0.0)
    (DM(2), DM(-8))
    """
    dT_dqd = ca.gradient(T, qd)
    M = ca.jacobian(dT_dqd, qd)
    C = ca.jacobian(dT_dqd, q)
    f = Q - ca.mtimes(C, qd) + ca.gradient(T, q) - ca.gradient(V, q) - ca.gradient(D, qd)
    return M, f
