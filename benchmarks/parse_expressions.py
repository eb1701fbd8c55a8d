"""The bounded expression parser against building the same sympy tree directly.

deadbeat: ``parse_expression`` on the text (tokenize, split sums and products,
``ast`` per factor, the allow-list walk, every numeric sub-expression checked in
double precision, effective exponents, the exact-size budget).

Baseline (same process, same expressions): the same sympy tree built directly
from Python objects, no text and no checks (``sympy.Add`` of ``sympy.Mul`` of the
symbols and ``sympy.Rational`` coefficients). The ratio is what parsing and
checking cost on top of sympy's own construction. sympy's cache is cleared
before every run.

Cases: the issue's ten-link chain kinetic energy written out term by term
(7 942 terms, 775 000 characters), and the worst case the documentation quotes
(a sum of distinct numeric function calls up to MAX_EXPRESSION_LENGTH).

Run: ``python benchmarks/parse_expressions.py [--repeat N]``.
"""

from __future__ import annotations

import argparse
import functools
import random
import statistics
import time

import sympy
from sympy.core.cache import clear_cache

from deadbeat.models._expr import MAX_EXPRESSION_LENGTH, parse_expression


def chain_case(links: int = 10):
    """Text, names and a direct builder of a chain's kinetic energy."""
    q = sympy.symbols(f"q1:{links + 1}", real=True)
    qd = sympy.symbols(" ".join(f"q{i}_dot" for i in range(1, links + 1)), real=True)
    m = sympy.symbols(f"m1:{links + 1}", real=True)
    lengths = sympy.symbols(f"l1:{links + 1}", real=True)
    names = {str(s): s for s in (*q, *qd, *m, *lengths)}
    combos = [(i, j, k, a, b) for i in range(1, links + 1) for j in range(1, i + 1)
              for k in range(1, i + 1) for a in range(1, j + 1) for b in range(1, k + 1)]

    def phi_text(j):
        return "(" + " + ".join(f"q{a}" for a in range(1, j + 1)) + ")"

    text = " + ".join(f"0.5*m{i}*l{j}*l{k}*cos({phi_text(j)} - {phi_text(k)})*q{a}_dot*q{b}_dot"
                      for i, j, k, a, b in combos)

    def direct():
        half = sympy.Rational(1, 2)
        phi = [None] + [sympy.Add(*q[:j]) for j in range(1, links + 1)]
        return sympy.Add(*(sympy.Mul(half, m[i - 1], lengths[j - 1], lengths[k - 1],
                                     sympy.cos(phi[j] - phi[k]), qd[a - 1], qd[b - 1])
                           for i, j, k, a, b in combos))

    return "ten-link chain kinetic energy", text, names, direct


def worst_case():
    """A sum of distinct numeric function calls, as long as an expression may be."""
    rng = random.Random(1)
    values, parts, size = [], [], 0
    while True:
        v = round(rng.random(), 6)
        piece = f"sin({v!r})"
        if size + len(piece) + 3 > MAX_EXPRESSION_LENGTH:
            break
        values.append(v)
        parts.append(piece)
        size += len(piece) + 3
    text = " + ".join(parts)

    def direct():
        return sympy.Add(*(sympy.sin(sympy.Rational(repr(v))) for v in values))

    return "worst case: distinct sin(decimal) calls", text, {}, direct


def _time(fn, repeat: int):
    times, out = [], None
    for _ in range(repeat):
        clear_cache()
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3, help="runs of each route (median)")
    args = parser.parse_args()
    for title, text, names, direct in (chain_case(), worst_case()):
        t_parse, got = _time(functools.partial(parse_expression, text, names), args.repeat)
        t_direct, want = _time(direct, args.repeat)
        same = got == want
        print(f"{title}: {len(text):,} characters, median of {args.repeat}")
        print(f"  deadbeat parse_expression (checked):  {t_parse:7.2f} s "
              f"({len(text) / t_parse / 1e3:,.0f} thousand characters/s)")
        print(f"  sympy tree built directly (baseline):  {t_direct:7.2f} s")
        print(f"  ratio parse / direct: {t_parse / t_direct:.2f}; same tree: {same}")


if __name__ == "__main__":
    main()
