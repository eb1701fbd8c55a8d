"""Allow-list expression parser for model files.

An expression in a model file is cut into tokens by :mod:`tokenize`, its sums
and products are split here, and each remaining piece (a factor: a name, a
number, a call, a power, a unary sign) is parsed with :mod:`ast` and walked
node by node. Nothing is evaluated as Python and no string reaches
``sympify``: a node that is not on the allow-list is rejected with the file,
the key and the offending text.

Allowed: numbers, declared names, ``+ - * / **``, unary ``+ -``, parentheses,
and calls of the functions in :data:`FUNCTIONS`; the constant ``pi``.

Every expression is bounded before sympy does any work on it:

- at most :data:`MAX_EXPRESSION_LENGTH` characters and :data:`MAX_NESTING`
  levels of nesting (a sum or a product of many terms is one level, so long
  sums are fine);
- only ASCII: a Unicode look-alike (a full-width ``ｐｉ``, a ligature ``ﬁ``)
  is refused by name, because Python's own parser would silently fold it
  (NFKC) into another name;
- every sub-expression made of numbers and parameters has a value that is a
  finite real double, computed in double precision as the tree is built (so
  ``exp(exp(10**100))`` is refused at ``exp(10**100)`` before anything big is
  formed, ``sqrt(-1)`` and ``tan(pi/2)`` are refused by name);
- exponents are numbers of magnitude at most :data:`MAX_EXPONENT`, where the
  exponents of nested powers multiply (``((x**2)**10)**10`` is ``x**200``);
- exact numbers stay exact while their numerator and denominator have at most
  :data:`MAX_EXACT_DIGITS` digits; a number that would grow beyond is carried
  in double precision instead (the precision every numeric result uses), so
  no sum or power of exact fractions can grow without bound.
"""

from __future__ import annotations

import ast
import difflib
import io
import keyword
import math
import re
import tokenize
import unicodedata
from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple

import sympy

from ..errors import ModelFileError

__all__ = [
    "FUNCTIONS",
    "CONSTANTS",
    "MAX_EXPONENT",
    "MAX_NESTING",
    "MAX_EXPRESSION_LENGTH",
    "MAX_EXACT_DIGITS",
    "MAX_LISTED_NAMES",
    "RESERVED",
    "parse_expression",
    "parse_real",
    "name_problem",
    "clip",
]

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

#: The same functions in double precision, for the values of numeric sub-expressions.
_DOUBLE_FUNCTIONS: dict[str, Callable[..., float]] = {
    "sin": math.sin, "cos": math.cos, "tan": math.tan, "exp": math.exp, "log": math.log,
    "sqrt": math.sqrt, "sinh": math.sinh, "cosh": math.cosh, "tanh": math.tanh,
    "asin": math.asin, "acos": math.acos, "atan": math.atan, "atan2": math.atan2, "Abs": abs,
}

#: Named constants.
CONSTANTS: dict[str, sympy.Expr] = {"pi": sympy.pi}

#: Names a model file may not declare (functions and constants).
RESERVED = frozenset(FUNCTIONS) | frozenset(CONSTANTS)

#: Largest magnitude of an exponent, once the exponents of nested powers are
#: multiplied out (``((x**2)**10)**10`` has the exponent 200). Mechanical
#: energies need squares and small powers; ``9**9**9`` (an exponent of
#: 387 420 489) is refused before anything is computed.
MAX_EXPONENT = 100

#: Longest expression, in characters. A ten-link chain's kinetic energy
#: written out term by term has 7 942 terms (775 000 characters, parsed in
#: about 3 s); the worst case, a sum of distinct numeric function calls, runs at
#: 25 000 to 55 000 characters a second (a loaded to an idle machine,
#: ``benchmarks/parse_expressions.py``), so one expression takes under a minute.
MAX_EXPRESSION_LENGTH = 1_000_000

#: Deepest nesting: each parenthesized group, call, power and unary sign is a
#: level; a sum or product of any number of terms is one. Energies nest a few
#: levels (``1/2*m*(l*cos(q1 + q2))**2`` has five); 50 leaves ample room and
#: keeps the recursive walk far inside Python's recursion limit.
MAX_NESTING = 50

#: Most digits an exact number (numerator or denominator) may have. Exact
#: decimals of a model file have a few dozen digits at most; beyond 100,
#: sympy's exact roots take milliseconds each and exact sums of fractions grow
#: without bound, so a number that would pass this size is rounded to double
#: precision (the precision of every numeric result) instead.
MAX_EXACT_DIGITS = 100

#: Most digits of an exact number whose roots stay exact. sympy's exact root
#: extraction (perfect powers, trial division by the primes below 2**15) costs
#: about a millisecond per distinct number of 17 digits, in every product the
#: root enters; a fractional power of a longer exact number is taken in double
#: precision.
_ROOT_DIGITS = 12

#: Most names an "unknown name" error lists (a file may declare thousands).
MAX_LISTED_NAMES = 20

#: Longest text quoted in an error message; longer text is cut with its length.
_MAX_QUOTE = 120

#: Largest decimal order of magnitude of a double.
_MAX_DIGITS = 308

_ALLOWED_TEXT = (
    "numbers, declared names, + - * / **, parentheses and the functions "
    + " ".join(FUNCTIONS)
    + " and the constant pi"
)

_NOT_FINITE = (sympy.zoo, sympy.nan, sympy.oo, -sympy.oo)
_OPEN = {"(": ")", "[": "]", "{": "}"}
_CLOSE = {")", "]", "}"}
_WORD = re.compile(r"\w+")


def clip(text: str, limit: int = _MAX_QUOTE) -> str:
    """``text`` for an error message: cut to ``limit`` characters, with its length said.

    Examples
    --------
    >>> from deadbeat.models._expr import clip
    >>> clip("x" * 300)[-22:]
    '...(300 characters)'
    """
    text = str(text)
    if len(text) <= limit:
        return text
    return f"{text[: limit - 30]}...({len(text)} characters)"


def name_problem(text: str) -> str | None:
    """Why ``text`` may not stand in a model file (non-ASCII characters), or None.

    Python reads identifiers after Unicode NFKC normalization, so a full-width
    ``ｐｉ`` would mean ``pi`` and a ligature ``ﬁ`` would mean ``fi``: a model
    file must mean what its author sees, so any non-ASCII character is refused,
    and the message says what normalization would have made of the name.

    Examples
    --------
    >>> from deadbeat.models._expr import name_problem
    >>> name_problem("k*x**2") is None
    True
    >>> name_problem("\\uff50\\uff49*x")
    "identifier 'ｐｉ' is not ASCII (Unicode normalization would read it as 'pi'); ..."
    """
    if text.isascii():
        return None
    pos = next(i for i, ch in enumerate(text) if not ch.isascii())
    word = next((m for m in _WORD.finditer(text) if m.start() <= pos < m.end()), None)
    advice = "write names with ASCII letters, digits and _"
    if word is not None:
        name = word.group()
        folded = unicodedata.normalize("NFKC", name)
        if folded != name and folded.isascii():
            return (f"identifier '{name}' is not ASCII (Unicode normalization would read it as "
                    f"'{folded}'); {advice}")
        return f"identifier '{name}' is not ASCII; {advice}"
    ch = text[pos]
    uname = unicodedata.name(ch, "unnamed")
    return (f"character '{ch}' (U+{ord(ch):04X} {uname}) at column {pos + 1} is not ASCII; "
            "expressions are written in ASCII")


class _Node(NamedTuple):
    """A parsed sub-expression: sympy, its double value (None if it depends on a
    coordinate, velocity or input) and its effective exponent."""

    expr: sympy.Expr
    value: float | None
    power: float


class _Tok(NamedTuple):
    kind: int
    text: str
    start: int
    end: int


def _log10_size(r: sympy.Rational) -> float:
    """Digits of the larger of numerator and denominator (log10)."""
    p, q = abs(int(r.p)), int(r.q)
    return max(math.log10(p) if p > 1 else 0.0, math.log10(q) if q > 1 else 0.0)


def _coeff_size(expr: sympy.Expr) -> float:
    """Digits that multiply out when ``expr`` is a factor of a product (or raised to a power)."""
    if expr.is_Rational:
        return _log10_size(expr)
    if expr.is_Pow and expr.base.is_Rational and expr.exp.is_Rational:
        return _log10_size(expr.base) * abs(float(expr.exp))
    if expr.is_Mul:
        return sum(_coeff_size(a) for a in expr.args)
    return 0.0


def _floated(expr: sympy.Expr) -> sympy.Expr:
    """``expr`` with its exact numeric coefficients rounded to double precision."""
    if expr.is_Rational:
        return sympy.Float(expr, precision=53)
    if expr.is_Pow and expr.base.is_Rational:
        return sympy.Pow(sympy.Float(expr.base, precision=53), expr.exp)
    if expr.is_Mul:
        return sympy.Mul(*(_floated(a) for a in expr.args))
    return expr


def _pow(base: sympy.Expr, exponent: sympy.Expr) -> sympy.Expr:
    """``base**exponent``; a fractional power of a long exact number in double precision."""
    if exponent.is_Rational and not exponent.is_Integer and _coeff_size(base) > _ROOT_DIGITS:
        base = _floated(base)
    return sympy.Pow(base, exponent)


def _number_value(expr: sympy.Expr) -> float:
    """The double of a sympy number (``p / q`` is correctly rounded; may overflow)."""
    if expr.is_Rational:
        return int(expr.p) / int(expr.q)
    return float(expr)


class _Undefined(Exception):
    """A numeric sub-expression is not a finite real double; ``reason`` says why."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def _double(expr: sympy.Expr, values: Mapping[sympy.Symbol, float],
            memo: dict) -> float | None:
    """The double value of a sympy tree (None if it has a symbol without a value).

    Used where sympy formed a number the walk did not see coming (``x - x``):
    bounded by the size of the tree, each node one double operation.
    """
    if expr in memo:
        return memo[expr]
    if expr.is_Symbol:
        out = values.get(expr)
    elif expr in _NOT_FINITE:
        raise _Undefined(f"it is {expr} (not finite)")
    elif expr is sympy.I:
        raise _Undefined("it is imaginary")
    elif expr.is_Number:
        out = _number_value(expr)
    elif expr.is_NumberSymbol:
        out = float(expr)
    else:
        args = [_double(a, values, memo) for a in expr.args]
        if any(a is None for a in args):
            out = None
        else:
            try:
                if expr.is_Add:
                    out = math.fsum(args)
                elif expr.is_Mul:
                    out = math.prod(args)
                elif expr.is_Pow:
                    out = math.pow(args[0], args[1])
                elif expr.func is sympy.exp:
                    out = math.exp(args[0])
                elif expr.func.__name__ in _DOUBLE_FUNCTIONS:
                    out = _DOUBLE_FUNCTIONS[expr.func.__name__](*args)
                else:
                    out = None  # no double counterpart: translation to casadi says so
            except (ValueError, ZeroDivisionError):
                raise _Undefined("it is undefined in real numbers") from None
            except OverflowError:
                raise _Undefined("it overflows a double") from None
    if out is not None and not math.isfinite(out):
        raise _Undefined("it overflows a double")
    memo[expr] = out
    return out


class _Parser:
    """One expression: its tokens, the groups parsed on their own, the checks."""

    def __init__(self, text: str, names: Mapping[str, sympy.Expr],
                 values: Mapping[str, float], powers: Mapping[str, float],
                 path: str | None, field: str | None, hint: str | None) -> None:
        self.text = text
        self.names = names
        self.values = values
        self.powers = powers
        self.path = path
        self.field = field
        self.hint = hint
        self.placeholders: dict[str, tuple[int, int]] = {}
        tag = "__group"
        while tag in text:
            tag += "_"
        self.tag = tag
        self.toks, self.match = self._tokenize(text)
        self._symbol_values: dict[sympy.Symbol, float] | None = None
        self._memo: dict = {}
        # Spans already parsed, by their text: an exported energy repeats the same
        # sub-expressions (cos(q1 - q2)) thousands of times. Reused only where the
        # nesting check that passed for it still holds (no deeper than where it was).
        self._spans: dict[str, tuple[_Node, int]] = {}

    # ---------------------------------------------------------------- errors
    def fail(self, message: str) -> ModelFileError:
        return ModelFileError(message, path=self.path, field=self.field)

    def quoted(self) -> str:
        return clip(self.text)

    def source(self, lo: int, hi: int) -> str:
        """The original text of tokens ``lo .. hi - 1``."""
        if hi <= lo:
            return ""
        return self.text[self.toks[lo].start:self.toks[hi - 1].end]

    def restore(self, text: str) -> str:
        """A piece's text with its placeholders replaced by what they stand for."""
        if self.tag not in text:
            return text
        return re.sub(re.escape(self.tag) + r"\d+__",
                      lambda m: self.source(*self.placeholders[m.group()]), text)

    # ------------------------------------------------------------- tokens
    def _tokenize(self, text: str) -> tuple[list[_Tok], dict[int, int]]:
        toks: list[_Tok] = []
        skip = {tokenize.NEWLINE, tokenize.NL, tokenize.ENDMARKER, tokenize.INDENT,
                tokenize.DEDENT}
        try:
            for t in tokenize.generate_tokens(io.StringIO(text).readline):
                if t.type in skip:
                    continue
                if t.type == tokenize.ERRORTOKEN:
                    if t.string.isspace():
                        continue
                    raise self.fail(f"not a valid expression at column {t.start[1] + 1}: "
                                    f"'{self.quoted()}' (unexpected character '{t.string}')")
                toks.append(_Tok(t.type, t.string, t.start[1], t.end[1]))
        except tokenize.TokenError:
            pass  # unbalanced brackets: the scan below says where
        match: dict[int, int] = {}
        stack: list[int] = []
        for i, t in enumerate(toks):
            if t.text in _OPEN:
                stack.append(i)
                if len(stack) > MAX_NESTING:
                    raise self.fail(f"expression nested too deeply (more than {MAX_NESTING} "
                                    f"levels of brackets) in '{self.quoted()}'")
            elif t.text in _CLOSE:
                if not stack or _OPEN[toks[stack[-1]].text] != t.text:
                    raise self.fail(f"not a valid expression: '{self.quoted()}' (unmatched "
                                    f"'{t.text}' at column {t.start + 1})")
                match[stack.pop()] = i
        if stack:
            t = toks[stack[-1]]
            raise self.fail(f"not a valid expression: '{self.quoted()}' ('{t.text}' at column "
                            f"{t.start + 1} is never closed)")
        return toks, match

    @staticmethod
    def _ends_operand(t: _Tok) -> bool:
        """Whether a ``+``/``-`` after ``t`` is binary (``t`` ends an operand)."""
        return t.kind in (tokenize.NAME, tokenize.NUMBER, tokenize.STRING) or t.text in _CLOSE

    def _split(self, lo: int, hi: int, ops: str) -> list[tuple[str, int, int]]:
        """Split tokens ``lo .. hi`` at top-level binary operators in ``ops``."""
        parts = []
        start, op = lo, None
        i = lo
        while i < hi:
            t = self.toks[i]
            if t.text in _OPEN:
                i = self.match[i] + 1
                continue
            if (t.kind == tokenize.OP and t.text in ops and i > start
                    and (ops == "*/" or self._ends_operand(self.toks[i - 1]))):
                parts.append((op, start, i))
                start, op = i + 1, t.text
            i += 1
        parts.append((op, start, hi))
        return parts

    # --------------------------------------------------------------- grammar
    def parse(self) -> _Node:
        if not self.toks:
            raise self.fail("expected an expression, got an empty string")
        return self.span(0, len(self.toks), 0)

    def span(self, lo: int, hi: int, depth: int) -> _Node:
        """A sum of terms."""
        if depth > MAX_NESTING:
            raise self.fail(f"expression nested too deeply (more than {MAX_NESTING} levels) in "
                            f"'{self.quoted()}'")
        key = self.source(lo, hi)
        seen = self._spans.get(key)
        if seen is not None and depth <= seen[1]:
            return seen[0]
        node = self._sum(lo, hi, depth)
        self._spans[key] = (node, depth)
        return node

    def _sum(self, lo: int, hi: int, depth: int) -> _Node:
        terms = self._split(lo, hi, "+-")
        if len(terms) == 1:
            return self.term(lo, hi, depth)
        nodes = []
        for op, a, b in terms:
            if a >= b:
                raise self.fail(f"not a valid expression: '{self.quoted()}' ('{op or '+'}' "
                                "has no operand after it)")
            node = self.term(a, b, depth + 1)
            nodes.append(self.negate(node) if op == "-" else node)
        return self.add(nodes, lambda: self.source(lo, hi))

    def term(self, lo: int, hi: int, depth: int) -> _Node:
        """A product of factors."""
        factors = self._split(lo, hi, "*/")
        if len(factors) == 1:
            return self.factor(lo, hi, depth)
        nodes = []
        for op, a, b in factors:
            if a >= b:
                raise self.fail(f"not a valid expression: '{self.quoted()}' ('{op}' has no "
                                "operand after it)")
            node = self.factor(a, b, depth + 1)
            if op == "/":
                if node.expr == 0 or node.value == 0.0:
                    raise self.fail(f"division by zero in '{clip(self.source(lo, hi))}'")
                node = self.power(node, _Node(sympy.S.NegativeOne, -1.0, 1.0),
                                  lambda: self.source(lo, hi))
            nodes.append(node)
        return self.mul(nodes, lambda: self.source(lo, hi))

    def factor(self, lo: int, hi: int, depth: int) -> _Node:
        """A piece without top-level sums or products, parsed by :mod:`ast`."""
        toks = self.toks
        if hi - lo == 1 and toks[lo].kind == tokenize.NAME and toks[lo].text.isidentifier() \
                and not keyword.iskeyword(toks[lo].text) and toks[lo].text not in self.placeholders:
            # a bare name, the common case: what the ast walk would do, without the ast
            return self.name(toks[lo].text, lambda: toks[lo].text)
        piece = self._piece(lo, hi)
        try:
            tree = ast.parse(piece, mode="eval")
        except (RecursionError, MemoryError):
            raise self.fail(f"expression nested too deeply (more than {MAX_NESTING} levels) in "
                            f"'{self.quoted()}'") from None
        except SyntaxError as exc:
            text = self.source(lo, hi)
            raise self.fail(f"not a valid expression: '{clip(text)}' ({exc.msg})") from None
        self._check_depth(tree.body, depth)
        return _PieceWalker(self, piece).walk(tree.body, depth)

    def _piece(self, lo: int, hi: int) -> str:
        """The factor's text, each bracket argument with operators in it as a placeholder."""
        out: list[str] = []
        pos = self.toks[lo].start
        i = lo
        while i < hi:
            t = self.toks[i]
            if t.text in _OPEN:
                close = self.match[i]
                args_lo = i + 1
                j = args_lo
                level = 0
                bounds = []
                while j < close:
                    tj = self.toks[j]
                    if tj.text in _OPEN:
                        j = self.match[j] + 1
                        continue
                    if tj.text == "," and level == 0:
                        bounds.append((args_lo, j))
                        args_lo = j + 1
                    j += 1
                bounds.append((args_lo, close))
                for a, b in bounds:
                    if a < b and self._needs_own_parse(a, b):
                        out.append(self.text[pos:self.toks[a].start])
                        name = f"{self.tag}{len(self.placeholders)}__"
                        self.placeholders[name] = (a, b)
                        out.append(name)
                        pos = self.toks[b - 1].end
                i = close + 1
                continue
            i += 1
        out.append(self.text[pos:self.toks[hi - 1].end])
        return "".join(out)

    def _needs_own_parse(self, lo: int, hi: int) -> bool:
        """An argument with a top-level binary operator or a bracket of its own."""
        for i in range(lo, hi):
            t = self.toks[i]
            if t.text in _OPEN:
                return True
            if t.kind == tokenize.OP and i > lo and (
                t.text in "*/" or (t.text in "+-" and self._ends_operand(self.toks[i - 1]))
            ):
                return True
        return False

    def _check_depth(self, root: ast.AST, depth: int) -> None:
        stack = [(root, depth)]
        while stack:
            node, d = stack.pop()
            if d > MAX_NESTING:
                raise self.fail(f"expression nested too deeply (more than {MAX_NESTING} levels) "
                                f"in '{self.quoted()}'")
            stack.extend((child, d + 1) for child in ast.iter_child_nodes(node)
                         if isinstance(child, ast.expr))

    # --------------------------------------------------------------- checks
    def symbol_values(self) -> dict[sympy.Symbol, float]:
        if self._symbol_values is None:
            self._symbol_values = {
                self.names[n]: v for n, v in self.values.items()
                if n in self.names and isinstance(self.names[n], sympy.Symbol)
            }
        return self._symbol_values

    def checked(self, expr: sympy.Expr, value: float | None, power: float,
                where: Callable[[], str]) -> _Node:
        """The node after sympy formed it: its value must be a finite real double."""
        if value is not None and not math.isfinite(value):
            raise self.not_real(where(), "it overflows a double (beyond 1.8e308 in magnitude)")
        if expr in _NOT_FINITE:
            raise self.not_real(where(), f"it is {expr} (not finite)")
        if value is None and expr.is_number:
            try:
                value = _double(expr, self.symbol_values(), self._memo)
            except _Undefined as exc:
                raise self.not_real(where(), exc.reason) from None
        if value is not None and expr.has(sympy.I, *_NOT_FINITE):
            raise self.not_real(where(), f"sympy evaluates it to {clip(expr, 60)}")
        return _Node(expr, value, power)

    def not_real(self, text: str, reason: str) -> ModelFileError:
        return self.fail(f"'{clip(text)}' is not a finite real number: {reason}")

    # --------------------------------------------------------------- operations
    def negate(self, node: _Node) -> _Node:
        value = None if node.value is None else -node.value
        return _Node(-node.expr, value, node.power)

    def add(self, nodes: Sequence[_Node], where: Callable[[], str]) -> _Node:
        value = None
        if all(n.value is not None for n in nodes):
            value = math.fsum(n.value for n in nodes)
        terms: list[sympy.Expr] = []
        for n in nodes:
            terms.extend(n.expr.args if n.expr.is_Add else (n.expr,))
        terms = self._exact_sum(terms)
        return self.checked(sympy.Add(*terms), value, max(n.power for n in nodes), where)

    def _exact_sum(self, terms: list[sympy.Expr]) -> list[sympy.Expr]:
        """Terms whose like-term coefficients would add up past MAX_EXACT_DIGITS, floated."""
        groups: dict[tuple, list[int]] = {}
        for i, t in enumerate(terms):
            if t.is_Rational:
                key: tuple = ()
            elif t.is_Mul and t.args[0].is_Rational:
                key = t.args[1:]
            else:
                continue  # coefficient 1 (or a float): adds nothing to a denominator
            groups.setdefault(key, []).append(i)
        over = []
        for key, members in groups.items():
            if len(members) < 2:
                continue
            lcm, total = 1, 0.0
            for i in members:
                c = terms[i] if not key else terms[i].args[0]
                lcm = math.lcm(lcm, int(c.q))
                total += abs(_number_value(c)) if _log10_size(c) < _MAX_DIGITS else math.inf
                size = math.log10(lcm) + (math.log10(total) if 1 < total < math.inf else 0.0)
                if size > MAX_EXACT_DIGITS or total == math.inf:
                    over.extend(members)
                    break
        for i in over:
            terms[i] = _floated(terms[i])
        return terms

    def mul(self, nodes: Sequence[_Node], where: Callable[[], str]) -> _Node:
        value = None
        if all(n.value is not None for n in nodes):
            value = math.prod(n.value for n in nodes)
        factors = [n.expr for n in nodes]
        size = sum(_coeff_size(f) for f in factors)
        if len(factors) == 2:  # sympy distributes a number over a sum: c*(a + b) = c*a + c*b
            num, other = sorted(factors, key=lambda f: not f.is_Rational)
            if num.is_Rational and other.is_Add:
                size = _coeff_size(num) + max(_coeff_size(a) for a in other.args)
        if size > MAX_EXACT_DIGITS:
            factors = [_floated(f) for f in factors]
        return self.checked(sympy.Mul(*factors), value, max(n.power for n in nodes), where)

    def power(self, base: _Node, exponent: _Node, where: Callable[[], str]) -> _Node:
        if exponent.value is None:
            raise self.fail(
                f"exponent in '{clip(where())}' must be a number or an expression of "
                f"parameters, got '{clip(exponent.expr, 60)}'"
            )
        e = exponent.value
        if abs(e) > MAX_EXPONENT:
            shown = exponent.expr if exponent.expr.is_Integer else f"{e:g}"
            raise self.fail(f"exponent {clip(shown, 40)} in '{clip(where())}' is too large "
                            f"(at most {MAX_EXPONENT} in magnitude)")
        value = None
        if base.value is not None:
            b = base.value
            if b == 0 and e < 0:
                raise self.fail(f"'{clip(where())}' divides by zero")
            if b != 0 and abs(e * math.log10(abs(b))) > _MAX_DIGITS:
                digits = e * math.log10(abs(b))
                raise self.fail(f"'{clip(where())}' would overflow a double (about "
                                f"10^{digits:.0f})")
            try:
                value = math.pow(b, e)
            except ValueError:
                raise self.not_real(where(), f"{b:g} to the power {e:g} is not a real "
                                    "number") from None
            except OverflowError:
                raise self.not_real(where(), "it overflows a double") from None
        effective = abs(e) * max(1.0, base.power)
        if effective > MAX_EXPONENT:
            raise self.fail(
                f"exponent in '{clip(where())}' is too large: nested powers multiply their "
                f"exponents to {effective:g} (at most {MAX_EXPONENT} in magnitude)"
            )
        b_expr = base.expr
        if exponent.expr.is_Rational and abs(e) * _coeff_size(b_expr) > MAX_EXACT_DIGITS:
            b_expr = _floated(b_expr)
        return self.checked(_pow(b_expr, exponent.expr), value, effective, where)

    def call(self, name: str, args: Sequence[_Node], where: Callable[[], str]) -> _Node:
        fn = FUNCTIONS[name][0]
        value = None
        if all(a.value is not None for a in args):
            try:
                value = _DOUBLE_FUNCTIONS[name](*(a.value for a in args))
            except ValueError:
                shown = ", ".join(f"{a.value:g}" for a in args)
                raise self.not_real(where(), f"{name} is not defined at {shown} in real "
                                    "numbers") from None
            except OverflowError:
                raise self.not_real(where(), "it overflows a double") from None
        exprs = [a.expr for a in args]
        if name == "sqrt":  # a power of 1/2 to the exponent and size rules
            power = 0.5 * max(1.0, args[0].power)
            return self.checked(_pow(exprs[0], sympy.S.Half), value, power, where)
        return self.checked(fn(*exprs), value, 1.0, where)  # type: ignore[operator]

    # ---------------------------------------------------------------- names
    def name(self, name: str, where: Callable[[], str]) -> _Node:
        if name.startswith("__") or name.endswith("__"):
            raise self.fail(f"dunder name '{name}' not allowed in '{self.quoted()}'")
        if name in self.names:
            expr = self.names[name]
            value = self.values.get(name)
            if value is None and expr.is_Number:
                value = _number_value(expr)
            return _Node(expr, value, self.powers.get(name, 1.0))
        if name in CONSTANTS:
            return _Node(CONSTANTS[name], float(CONSTANTS[name]), 1.0)
        if name in FUNCTIONS:
            raise self.fail(f"function '{name}' must be called, got '{self.quoted()}'")
        raise self.fail(self._unknown(name))

    def _unknown(self, name: str) -> str:
        known = sorted(self.names)
        hint = f" ({self.hint})" if self.hint else ""
        if not known:
            listed = "none"
        elif len(known) <= MAX_LISTED_NAMES:
            listed = ", ".join(known)
        else:
            listed = (", ".join(known[:MAX_LISTED_NAMES])
                      + f", ... ({len(known)} in all)")
        close = difflib.get_close_matches(name, known, n=3) if known else []
        maybe = f"; did you mean {' or '.join(close)}?" if close else ""
        return (f"unknown name '{name}' in '{self.quoted()}'{hint}; known names: "
                f"{listed}{maybe}")


class _PieceWalker:
    """The ast of one factor, walked node by node from the allow-list."""

    def __init__(self, parser: _Parser, piece: str) -> None:
        self.p = parser
        self.piece = piece

    def segment(self, node: ast.AST) -> str:
        seg = ast.get_source_segment(self.piece, node)
        return self.p.restore(seg if seg is not None else self.piece)

    def where(self, node: ast.AST) -> Callable[[], str]:
        return lambda: self.segment(node)

    def walk(self, node: ast.AST, depth: int) -> _Node:
        method = getattr(self, f"visit_{type(node).__name__}", None)
        if method is None:
            raise self.p.fail(self._not_allowed(node))
        return method(node, depth)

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
        return (f"{what} not allowed: '{clip(self.segment(node))}' "
                f"(expected {_ALLOWED_TEXT})")

    # ---------------------------------------------------------------- leaves
    def visit_Constant(self, node: ast.Constant, depth: int) -> _Node:
        value = node.value
        p = self.p
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise p.fail(f"constant {clip(repr(value), 60)} not allowed in '{p.quoted()}' "
                         "(expected a real number)")
        literal = self.segment(node)
        if isinstance(value, int):
            try:
                fvalue = float(value)
            except OverflowError:
                raise p.not_real(literal, "it overflows a double") from None
            if math.log10(abs(value) or 1) > MAX_EXACT_DIGITS:
                return _Node(sympy.Float(value, precision=53), fvalue, 1.0)
            return _Node(sympy.Integer(value), fvalue, 1.0)
        if not math.isfinite(value):
            raise p.fail(f"number '{literal}' is not finite")
        if value == 0 and re.search(r"[1-9]", literal.lower().split("e")[0]):
            raise p.fail(f"number '{literal}' is too small for a double (it would read as 0)")
        # The shortest repr of a float is its decimal literal: keep it exact.
        return _Node(sympy.Rational(repr(value)), value, 1.0)

    def visit_Name(self, node: ast.Name, depth: int) -> _Node:
        if node.id in self.p.placeholders:
            lo, hi = self.p.placeholders[node.id]
            return self.p.span(lo, hi, depth)  # the bracket's level is its operator's
        return self.p.name(node.id, self.where(node))

    # ---------------------------------------------------------------- operators
    def visit_UnaryOp(self, node: ast.UnaryOp, depth: int) -> _Node:
        if isinstance(node.op, ast.USub):
            return self.p.negate(self.walk(node.operand, depth + 1))
        if isinstance(node.op, ast.UAdd):
            return self.walk(node.operand, depth + 1)
        raise self.p.fail(f"operator not allowed: '{clip(self.segment(node))}' "
                          f"(expected {_ALLOWED_TEXT})")

    def visit_BinOp(self, node: ast.BinOp, depth: int) -> _Node:
        p = self.p
        op = type(node.op)
        if op not in (ast.Add, ast.Sub, ast.Mult, ast.Div, ast.Pow):
            raise p.fail(f"operator not allowed: '{clip(self.segment(node))}' "
                         f"(expected {_ALLOWED_TEXT})")
        left = self.walk(node.left, depth + 1)
        right = self.walk(node.right, depth + 1)
        where = self.where(node)
        if op is ast.Add:
            return p.add([left, right], where)
        if op is ast.Sub:
            return p.add([left, p.negate(right)], where)
        if op is ast.Mult:
            return p.mul([left, right], where)
        if op is ast.Div:
            if right.expr == 0 or right.value == 0.0:
                raise p.fail(f"division by zero in '{clip(where())}'")
            return p.mul([left, p.power(right, _Node(sympy.S.NegativeOne, -1.0, 1.0), where)],
                         where)
        return p.power(left, right, where)

    def visit_Call(self, node: ast.Call, depth: int) -> _Node:
        p = self.p
        func = node.func
        if isinstance(func, (ast.Attribute, ast.Subscript, ast.Lambda)):
            raise p.fail(self._not_allowed(func))
        if isinstance(func, ast.Name) and func.id in p.placeholders:
            self.walk(func, depth + 1)  # a bad callee (a lambda) says what it is
        if not isinstance(func, ast.Name) or func.id in p.placeholders:
            raise p.fail(f"calls of '{clip(self.segment(func))}' not allowed in "
                         f"'{p.quoted()}' (allowed functions: {' '.join(FUNCTIONS)})")
        name = func.id
        if name.startswith("__") or name.endswith("__"):
            raise p.fail(f"dunder name '{name}' not allowed in '{p.quoted()}'")
        if name not in FUNCTIONS:
            raise p.fail(f"calls of '{name}' not allowed in '{p.quoted()}' "
                         f"(allowed functions: {' '.join(FUNCTIONS)})")
        if node.keywords:
            raise p.fail(f"keyword arguments not allowed: '{clip(self.segment(node))}'")
        nargs = FUNCTIONS[name][1]
        if len(node.args) != nargs:
            raise p.fail(
                f"{name}() takes {nargs} argument{'s' if nargs > 1 else ''}, "
                f"got {len(node.args)} in '{clip(self.segment(node))}'"
            )
        args = [self.walk(a, depth + 1) for a in node.args]
        return p.call(name, args, self.where(node))


def _prepare(text: object, path: str | None, field: str | None) -> str:
    if not isinstance(text, str):
        raise ModelFileError(f"expected an expression (a string) or a number, got "
                             f"{clip(repr(text), 60)}", path=path, field=field)
    if len(text) > MAX_EXPRESSION_LENGTH:
        raise ModelFileError(f"expression too long: {len(text)} characters (at most "
                             f"{MAX_EXPRESSION_LENGTH})", path=path, field=field)
    flat = text.replace("\r", " ").replace("\n", " ").replace("\t", " ").strip()
    if not flat:
        raise ModelFileError("expected an expression, got an empty string", path=path,
                             field=field)
    problem = name_problem(flat)
    if problem is not None:
        raise ModelFileError(problem, path=path, field=field)
    if "#" in flat:
        raise ModelFileError(f"'#' not allowed in an expression, got '{clip(flat)}'",
                             path=path, field=field)
    return flat


def _values_by_name(names: Mapping[str, sympy.Expr], values) -> dict[str, float]:
    """``values`` keyed by symbol or by name, as doubles keyed by name."""
    if not values:
        return {}
    by_symbol = {s: n for n, s in names.items() if isinstance(s, sympy.Symbol)}
    out = {}
    for key, v in values.items():
        name = key if isinstance(key, str) else by_symbol.get(key, str(key))
        out[name] = float(v)
    return out


def _parse(text, names, values, powers, path, field, hint) -> _Node:
    flat = _prepare(text, path, field)
    parser = _Parser(flat, names, _values_by_name(names, values), powers or {}, path, field,
                     hint)
    try:
        return parser.parse()
    except RecursionError:
        raise ModelFileError(
            f"expression nested too deeply (more than {MAX_NESTING} levels) in '{clip(flat)}'",
            path=path, field=field,
        ) from None


def parse_expression(
    text: object,
    names: Mapping[str, sympy.Expr],
    *,
    values: Mapping[sympy.Symbol | str, float] | None = None,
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
    values : mapping of sympy.Symbol (or name) to number, optional
        Numeric values of parameters: every sub-expression of numbers and
        parameters must then have a finite real value, and exponents may be
        expressions of parameters.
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
        calls, dunder names, subscripts, lambdas, unknown names), non-ASCII
        characters, a numeric sub-expression that is not a finite real number
        (``sqrt(-1)``, ``log(0)``, ``exp(1000)``), exponents larger than
        :data:`MAX_EXPONENT` in magnitude (nested powers multiplied), more than
        :data:`MAX_EXPRESSION_LENGTH` characters or :data:`MAX_NESTING` levels.
        The message names the file, the key and the offending text.

    Examples
    --------
    >>> import sympy
    >>> from deadbeat.models._expr import parse_expression
    >>> x = sympy.Symbol("x")
    >>> parse_expression("1/2*k*x**2", {"x": x, "k": sympy.Symbol("k")})
    k*x**2/2
    """
    return _parse(text, names, values, None, path, field, hint).expr


def parse_real(
    text: object,
    names: Mapping[str, sympy.Expr],
    *,
    values: Mapping[sympy.Symbol | str, float] | None = None,
    powers: Mapping[str, float] | None = None,
    path: str | None = None,
    field: str | None = None,
    hint: str | None = None,
) -> tuple[sympy.Expr, float, float]:
    """Parse an expression of numbers and parameters: its sympy form, value and exponent.

    Like :func:`parse_expression`, for the fields that are numbers
    (parameters, endpoint, limits, scales): every name used must have a value.

    Parameters
    ----------
    powers : mapping of str to float, optional
        The effective exponent each name carries from its own definition
        (a parameter defined as ``a**10`` carries 10), so that powers nested
        through parameters count too.

    Returns
    -------
    expr : sympy.Expr
    value : float
        The value as a double (correctly rounded when ``expr`` is a fraction).
    power : float
        The effective exponent of the expression.

    Raises
    ------
    ModelFileError
        As :func:`parse_expression`; also a name without a value.

    Examples
    --------
    >>> from deadbeat.models._expr import parse_real
    >>> parse_real("2*0.23", {})[:2]
    (23/50, 0.46)
    """
    node = _parse(text, names, values, powers, path, field, hint)
    if node.value is None:
        raise ModelFileError(f"expected a number or an expression of parameters, got "
                             f"'{clip(str(text))}'", path=path, field=field)
    value = _number_value(node.expr) if node.expr.is_Rational else node.value
    return node.expr, value, node.power
