"""Energy-model files: TOML to a :class:`MechanicalModel`, its endpoint and linearization.

The file format is documented in ``docs/model-format.md``. Expressions are
parsed from an allow-list (:mod:`deadbeat.models._expr`), never evaluated.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import sympy

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from ..errors import ModelError, ModelFileError
from ._expr import RESERVED, clip, name_problem, parse_expression, parse_real
from ._lagrange import lagrange_equations
from ._types import (
    MAX_MODEL_INPUTS,
    MAX_MODEL_STATES,
    ContinuousModel,
    DiscreteModel,
    _check_dt,
    read_text_file,
)

if TYPE_CHECKING:
    import casadi

__all__ = ["MechanicalModel", "load_energy_model", "ENERGY_MODEL_KEYS"]

#: Top-level keys of an energy-model file.
ENERGY_MODEL_KEYS = (
    "name", "description", "coordinates", "inputs", "parameters", "energy", "forces",
    "endpoint", "discretization", "limits", "scaling", "options",
)
_ENERGY_KEYS = ("kinetic", "potential", "dissipation")
_OPTION_TABLES = ("parameters", "energy", "forces", "endpoint", "limits")

#: Relative size of the equation residual at the endpoint that still counts as
#: an equilibrium. Residuals of an exact equilibrium are rounding, about 1e-16
#: of the forces involved; hand-typed endpoint decimals (0.46 = 2 * 0.23) stay
#: far below 1e-9, a real imbalance (a forgotten holding torque) far above.
EQUILIBRIUM_RTOL = 1e-9

#: Mass-matrix singular values below this fraction of the largest count as zero
#: (a coordinate with no inertia), far above double rounding (1e-16).
MASS_RCOND = 1e-12

#: Gauss-Newton steps solving ``f(q*, 0, u) = 0`` for the holding input. Forces
#: affine in the inputs take one; a smooth nonlinear force converges
#: quadratically in a handful. Not converged after this many, the forces have
#: no root at the endpoint (``exp(u)`` runs off towards minus infinity).
HOLDING_ITERATIONS = 30

#: A Gauss-Newton step below this fraction of ``1 + |u|`` counts as converged
#: (a hundred times double rounding).
HOLDING_STEP_RTOL = 1e-14


def _fail(message: str, source: str, field: str | None = None) -> ModelFileError:
    return ModelFileError(message, path=source, field=field)


def _identifier(name: Any, source: str, field: str) -> str:
    if isinstance(name, str) and (problem := name_problem(name)) is not None:
        raise _fail(problem, source, field)
    if not isinstance(name, str) or not name.isidentifier():
        raise _fail(f"expected a name (letters, digits, _), got {clip(repr(name), 60)}",
                    source, field)
    if name.startswith("__") or name.endswith("__"):
        raise _fail(f"dunder name '{name}' not allowed", source, field)
    if name in RESERVED:
        raise _fail(f"'{name}' is a function or constant name, not allowed here", source, field)
    return name


def _table(data: Mapping[str, Any], key: str, source: str, *, required: bool = False) -> dict:
    if key not in data:
        if required:
            raise _fail("missing (expected a table)", source, key)
        return {}
    value = data[key]
    if not isinstance(value, Mapping):
        raise _fail(f"expected a table, got {type(value).__name__} {value!r}", source, key)
    return dict(value)


def _number_text(value: Any, source: str, field: str) -> str:
    """A TOML value for an expression: a string as written, or a number as its literal."""
    if isinstance(value, bool):
        raise _fail(f"expected a number or an expression, got {value!r}", source, field)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise _fail(f"expected a finite number, got {value!r}", source, field)
        return repr(value)
    if isinstance(value, str):
        return value
    raise _fail(
        f"expected a number or an expression (a string), got {type(value).__name__} {value!r}",
        source, field,
    )


class MechanicalModel:
    """A mechanical model from energies: ``M(q, q') q'' = f(q, q', u)`` and its endpoint.

    Built by :func:`load_energy_model` (or :meth:`from_toml`). The sympy
    equations (``mass_matrix``, ``forcing``, ``state_equations``) are formed
    only when asked for; the route to ``A, B`` hands the energies to casadi,
    whose algorithmic differentiation forms the Lagrange equations and their
    Jacobians, evaluated at the endpoint (no ``simplify``).

    Everything numeric (``linearize``, ``to_discrete``, the casadi functions,
    ``simulate``, ``equilibrium_state``, ``holding_input``, ``default_dt``) is
    in the model's own units: normalized time and inputs when the file has a
    ``[scaling]`` table, physical otherwise. ``mass_matrix`` and ``forcing``
    are always physical.

    Attributes
    ----------
    name, description : str
    coordinates, inputs : tuple of str
    state_names : tuple of str
        ``(q1, q1_dot, q2, q2_dot, ...)``: the paper's ordering.
    default_dt : float or None
        ``[discretization] dt``.
    time_scale : float
        Seconds per model time unit (1 unless normalized).
    input_scale : (m,) ndarray
        Physical input per model input unit.
    limits : (m,) ndarray or None
        Input limits in model input units (``[limits]``).
    options : dict
        The chosen value of each model option.
    option_choices : dict
        Each option's possible values.
    source : str
        The file (or ``<string>``).
    endpoint : dict of str to float
        The endpoint coordinates ``q*``.
    parameters : dict of str to float
        Parameter values; ``param_values`` maps their symbols to exact values.
    q, qd, u : list of sympy.Symbol
        Coordinates, velocities and inputs (real symbols); ``symbols`` has them by name.
    kinetic, potential, dissipation : sympy.Expr
        ``T``, ``V`` and ``D`` as parsed, parameters as symbols.
    forces : list of sympy.Expr
        The generalized force on each coordinate.
    """

    def __init__(self, data: Mapping[str, Any], *, source: str = "<dict>",
                 options: Mapping[str, str] | None = None) -> None:
        self.source = source
        if not isinstance(data, Mapping):
            raise _fail("expected a table of model keys", source)
        data = dict(data)
        unknown = [k for k in data if k not in ENERGY_MODEL_KEYS]
        if unknown:
            raise _fail(
                f"unknown key '{unknown[0]}' (expected one of {', '.join(ENERGY_MODEL_KEYS)})",
                source, unknown[0],
            )
        data = self._apply_options(data, options or {})
        self._read(data)

    # ------------------------------------------------------------------ reading
    def _apply_options(self, data: dict, chosen: Mapping[str, str]) -> dict:
        source = self.source
        specs = _table(data, "options", source)
        self.option_choices: dict[str, tuple[str, ...]] = {}
        self.option_descriptions: dict[str, str] = {}
        self.options: dict[str, str] = {}
        if not isinstance(chosen, Mapping):
            raise TypeError(f"options must be a mapping of option name to choice, got {chosen!r}")
        for name in chosen:
            if name not in specs:
                known = ", ".join(specs) or "none"
                raise _fail(f"no option named '{name}' (options of this model: {known})",
                            source, "options")
        merged = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in data.items()}
        for name, spec in specs.items():
            field = f"options.{name}"
            _identifier(name, source, field)
            if not isinstance(spec, Mapping):
                raise _fail("expected a table with 'default' and 'choices'", source, field)
            extra = set(spec) - {"description", "default", "choices"}
            if extra:
                raise _fail(f"unknown key '{sorted(extra)[0]}' (expected description, default, "
                            "choices)", source, field)
            choices = spec.get("choices")
            if not isinstance(choices, Mapping) or not choices:
                raise _fail("expected a table 'choices' with at least one choice", source,
                            f"{field}.choices")
            default = spec.get("default", next(iter(choices)))
            if default not in choices:
                raise _fail(f"default {default!r} is not one of the choices "
                            f"({', '.join(choices)})", source, f"{field}.default")
            pick = chosen.get(name, default)
            if pick not in choices:
                raise _fail(f"expected one of {', '.join(choices)}, got {pick!r}", source, field)
            self.option_choices[name] = tuple(choices)
            self.option_descriptions[name] = str(spec.get("description", ""))
            self.options[name] = pick
            for cname, choice in choices.items():  # check every choice, not only the pick
                cfield = f"{field}.choices.{cname}"
                if not isinstance(choice, Mapping):
                    raise _fail("expected a table", source, cfield)
                for key, value in choice.items():
                    if key == "description":
                        continue
                    if key not in _OPTION_TABLES:
                        raise _fail(f"unknown key '{key}' (a choice may set description, "
                                    f"{', '.join(_OPTION_TABLES)})", source, cfield)
                    if not isinstance(value, Mapping):
                        raise _fail("expected a table", source, f"{cfield}.{key}")
            for key, value in choices[pick].items():
                if key == "description":
                    continue
                base = merged.get(key, {})
                if not isinstance(base, Mapping):
                    raise _fail("expected a table", source, key)
                merged[key] = {**base, **value}
        return merged

    def _read(self, data: dict) -> None:
        source = self.source
        name = data.get("name")
        if not isinstance(name, str) or not name.strip():
            raise _fail(f"expected the model's name (a string), got {name!r}", source, "name")
        self.name = name
        desc = data.get("description", "")
        if not isinstance(desc, str):
            raise _fail(f"expected a string, got {desc!r}", source, "description")
        self.description = desc

        self.coordinates = self._names(data, "coordinates", required=True)
        self.inputs = self._names(data, "inputs", required=True)
        taken: dict[str, str] = {}
        for kind, names in (("coordinate", self.coordinates), ("input", self.inputs)):
            for n in names:
                if n in taken:
                    raise _fail(f"'{n}' is both a {taken[n]} and a {kind}", source,
                                "inputs" if kind == "input" else "coordinates")
                taken[n] = kind
        for c in self.coordinates:
            v = f"{c}_dot"
            if v in taken:
                raise _fail(f"'{v}' is the velocity of '{c}', not allowed as a {taken[v]} name",
                            source, "inputs" if taken[v] == "input" else "coordinates")
            taken[v] = "velocity"

        self.q = [sympy.Symbol(c, real=True) for c in self.coordinates]
        self.qd = [sympy.Symbol(f"{c}_dot", real=True) for c in self.coordinates]
        self.u = [sympy.Symbol(n, real=True) for n in self.inputs]
        self.state_names = tuple(
            s for c in self.coordinates for s in (c, f"{c}_dot")
        )

        # Parameters, in order; each may use the earlier ones. Each is parsed with the
        # exact values of the earlier ones (so every size bound applies to the value),
        # and carries its double value and the effective exponent of its definition.
        self.params: dict[str, sympy.Symbol] = {}
        self.param_values: dict[sympy.Symbol, sympy.Expr] = {}
        self.parameters: dict[str, float] = {}
        self._param_powers: dict[str, float] = {}
        exact: dict[str, sympy.Expr] = {}
        for pname, value in _table(data, "parameters", source).items():
            field = f"parameters.{pname}"
            _identifier(pname, source, field)
            if pname in taken:
                raise _fail(f"'{pname}' is already a {taken[pname]} name", source, field)
            if isinstance(value, float) and math.isfinite(value):
                val, fval, power = sympy.Rational(repr(value)), value, 1.0  # exact decimal
            elif isinstance(value, int) and not isinstance(value, bool):
                val, fval, power = sympy.Integer(value), float(value), 1.0
            else:
                val, fval, power = parse_real(
                    _number_text(value, source, field), exact, values=self.parameters,
                    powers=self._param_powers, path=source, field=field,
                    hint="a parameter may use the parameters before it",
                )
            sym = sympy.Symbol(pname, real=True)
            self.params[pname] = sym
            self.param_values[sym] = val
            self.parameters[pname] = fval
            self._param_powers[pname] = power
            exact[pname] = val
            taken[pname] = "parameter"

        coords = dict(zip(self.coordinates, self.q, strict=True))
        vels = {f"{c}_dot": v for c, v in zip(self.coordinates, self.qd, strict=True)}
        ins = dict(zip(self.inputs, self.u, strict=True))

        def parse(text: Any, field: str, names: dict, hint: str) -> sympy.Expr:
            return parse_expression(
                _number_text(text, source, field), {**self.params, **names},
                values=self.parameters, path=source, field=field, hint=hint,
            )

        def number(text: Any, field: str, hint: str) -> tuple[sympy.Expr, float]:
            """The exact value (parameters substituted) and its double."""
            expr, value, _ = parse_real(
                _number_text(text, source, field), exact, values=self.parameters,
                powers=self._param_powers, path=source, field=field, hint=hint,
            )
            return expr, value

        # Energies.
        energy = _table(data, "energy", source, required=True)
        for key in energy:
            if key not in _ENERGY_KEYS:
                raise _fail(f"unknown key '{key}' (expected {', '.join(_ENERGY_KEYS)})",
                            source, f"energy.{key}")
        if "kinetic" not in energy:
            raise _fail("missing (expected the kinetic energy T(q, q_dot))", source,
                        "energy.kinetic")
        self.kinetic = parse(energy["kinetic"], "energy.kinetic", {**coords, **vels},
                             "the kinetic energy may use coordinates, velocities, parameters")
        self.potential = parse(energy.get("potential", 0), "energy.potential", coords,
                               "the potential energy may use coordinates and parameters")
        self.dissipation = parse(
            energy.get("dissipation", 0), "energy.dissipation", {**coords, **vels},
            "the Rayleigh dissipation may use coordinates, velocities, parameters",
        )

        # Generalized forces.
        forces = _table(data, "forces", source)
        self.forces = [sympy.S.Zero] * len(self.q)
        for key, text in forces.items():
            field = f"forces.{key}"
            if key not in coords:
                raise _fail(f"expected a coordinate name ({', '.join(self.coordinates)}), "
                            f"got '{key}'", source, field)
            self.forces[self.coordinates.index(key)] = parse(
                text, field, {**coords, **vels, **ins},
                "a force may use coordinates, velocities, inputs, parameters",
            )
        used = set().union(*(f.free_symbols for f in self.forces))
        for n, s in zip(self.inputs, self.u, strict=True):
            if s not in used:
                raise _fail(f"input '{n}' appears in no force (every input must drive a "
                            "coordinate)", source, "forces")

        # Endpoint.
        endpoint = _table(data, "endpoint", source)
        self.endpoint: dict[str, float] = {}
        q_end = []
        for key in endpoint:
            if key not in coords:
                hint = (" (velocities are 0 at the endpoint)" if key in vels else "")
                raise _fail(f"expected a coordinate name ({', '.join(self.coordinates)}), "
                            f"got '{key}'{hint}", source, f"endpoint.{key}")
        for c in self.coordinates:
            _, val = number(endpoint.get(c, 0), f"endpoint.{c}",
                            "an endpoint value may use parameters")
            q_end.append(val)
            self.endpoint[c] = val
        self._q_end = np.array(q_end)

        # Scaling (normalized time and inputs).
        scaling = _table(data, "scaling", source)
        for key in scaling:
            if key not in ("time", "inputs"):
                raise _fail(f"unknown key '{key}' (expected time, inputs)", source,
                            f"scaling.{key}")
        self.time_scale = self._positive(
            number(scaling.get("time", 1), "scaling.time", "a scale may use parameters"),
            "scaling.time", "seconds per model time unit",
        )
        in_scale = scaling.get("inputs", {})
        if not isinstance(in_scale, Mapping):
            raise _fail("expected a table of input name = physical units per model unit",
                        source, "scaling.inputs")
        for key in in_scale:
            if key not in ins:
                raise _fail(f"expected an input name ({', '.join(self.inputs)}), got '{key}'",
                            source, f"scaling.inputs.{key}")
        self._time_scale_expr = parse(scaling.get("time", 1), "scaling.time", {},
                                      "a scale may use parameters")
        self._input_scale_expr = [
            parse(in_scale.get(n, 1), f"scaling.inputs.{n}", {}, "a scale may use parameters")
            for n in self.inputs
        ]
        scales = [number(in_scale.get(n, 1), f"scaling.inputs.{n}", "a scale may use parameters")
                  for n in self.inputs]
        self.input_scale = np.array([
            self._nonzero(e, f"scaling.inputs.{n}") for e, n in zip(scales, self.inputs,
                                                                   strict=True)
        ])

        # Discretization and limits.
        disc = _table(data, "discretization", source)
        for key in disc:
            if key != "dt":
                raise _fail(f"unknown key '{key}' (expected dt)", source, f"discretization.{key}")
        self.default_dt: float | None = None
        if "dt" in disc:
            dt = disc["dt"]
            if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not (
                math.isfinite(dt) and dt > 0
            ):
                raise _fail(f"expected a positive number (model time units), got {dt!r}",
                            source, "discretization.dt")
            self.default_dt = float(dt)
        limits = _table(data, "limits", source)
        self.limits: np.ndarray | None = None
        if limits:
            for key in limits:
                if key not in ins:
                    raise _fail(f"expected an input name ({', '.join(self.inputs)}), got '{key}'",
                                source, f"limits.{key}")
            missing = [n for n in self.inputs if n not in limits]
            if missing:
                raise _fail(f"expected a limit for every input, missing {', '.join(missing)}",
                            source, "limits")
            vals = []
            for n in self.inputs:
                lim = self._positive(number(limits[n], f"limits.{n}",
                                            "a limit may use parameters"),
                                     f"limits.{n}", "physical input units")
                vals.append(lim / abs(self.input_scale[self.inputs.index(n)]))
            self.limits = np.array(vals)

    def _names(self, data: Mapping[str, Any], key: str, *, required: bool) -> tuple[str, ...]:
        value = data.get(key)
        if value is None:
            raise _fail("missing (expected a list of names)", self.source, key)
        if not isinstance(value, list) or not value:
            raise _fail(f"expected a non-empty list of names, got {value!r}", self.source, key)
        most = MAX_MODEL_STATES // 2 if key == "coordinates" else MAX_MODEL_INPUTS
        if len(value) > most:
            what = (f"{MAX_MODEL_STATES} states (MAX_MODEL_STATES), so at most {most} "
                    "coordinates" if key == "coordinates" else f"at most {most} inputs "
                    "(MAX_MODEL_INPUTS)")
            raise _fail(f"{len(value)} names given; deadbeat handles models of {what}",
                        self.source, key)
        names = tuple(_identifier(v, self.source, key) for v in value)
        seen: set[str] = set()
        for n in names:
            if n in seen:
                raise _fail(f"names must be distinct, '{n}' appears twice", self.source, key)
            seen.add(n)
        return names

    def _positive(self, parsed: tuple[sympy.Expr, float], field: str, what: str) -> float:
        val = parsed[1]
        if not (math.isfinite(val) and val > 0):
            raise _fail(f"expected a positive number ({what}), got {val:g}", self.source, field)
        return val

    def _nonzero(self, parsed: tuple[sympy.Expr, float], field: str) -> float:
        val = parsed[1]
        if not (math.isfinite(val) and val != 0):
            raise _fail(f"expected a finite nonzero factor, got {val:g}", self.source, field)
        return val

    @classmethod
    def from_toml(cls, text: str, *, source: str = "<string>",
                  options: Mapping[str, str] | None = None) -> MechanicalModel:
        """A model from the text of an energy-model file.

        Examples
        --------
        >>> from deadbeat.models import MechanicalModel
        >>> m = MechanicalModel.from_toml('''
        ... name = "mass-spring"
        ... coordinates = ["x"]
        ... inputs = ["F"]
        ... parameters = { m = 2.0, k = 8.0 }
        ... energy = { kinetic = "1/2*m*x_dot**2", potential = "1/2*k*x**2" }
        ... forces = { x = "F" }
        ... ''')
        >>> m.linearize().Ac.tolist()
        [[0.0, 1.0], [-4.0, 0.0]]
        """
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ModelFileError(f"not valid TOML ({exc})", path=source) from None
        except RecursionError:
            raise ModelFileError("not valid TOML: arrays or tables nested deeper than the "
                                 "reader can follow", path=source) from None
        return cls(data, source=source, options=options)

    def __repr__(self) -> str:
        return (f"MechanicalModel(name={self.name!r}, coordinates={list(self.coordinates)}, "
                f"inputs={list(self.inputs)})")

    # ------------------------------------------------------------------ symbols
    @property
    def symbols(self) -> dict[str, sympy.Symbol]:
        """Every name of the model (coordinates, velocities, inputs, parameters) as its symbol."""
        out = {str(s): s for s in (*self.q, *self.qd, *self.u)}
        out.update(self.params)
        return out

    @property
    def n(self) -> int:
        """Number of states (twice the number of coordinates)."""
        return 2 * len(self.q)

    @property
    def m(self) -> int:
        """Number of inputs."""
        return len(self.u)

    # ------------------------------------------------------------ symbolic side
    @cached_property
    def _symbolic(self) -> tuple[sympy.Matrix, sympy.Matrix]:
        return lagrange_equations(self.kinetic, self.potential, self.dissipation, self.forces,
                                  self.q, self.qd)

    @property
    def mass_matrix(self) -> sympy.Matrix:
        """``M(q, q')`` in physical units, parameters as symbols."""
        return self._symbolic[0]

    @property
    def forcing(self) -> sympy.Matrix:
        """``f(q, q', u)`` of ``M q'' = f`` in physical units, parameters as symbols."""
        return self._symbolic[1]

    def state_equations(self, *, scaled: bool = True, numeric: bool = False) -> sympy.Matrix:
        """The first-order equations ``dx/dt = F(x, u)`` as sympy, state ``[q1, q1_dot, ...]``.

        Solves ``M q'' = f`` symbolically (slow for big models; the linear
        model does not need it).

        Parameters
        ----------
        scaled : bool, optional
            In the model's normalized time and inputs (``[scaling]``): the
            velocity symbols then stand for ``dq/dtau`` and the input symbols
            for the normalized inputs. Without scaling in the file it changes
            nothing.
        numeric : bool, optional
            Substitute the parameter values (exact numbers).
        """
        M, f = self._symbolic
        qdd = M.LUsolve(f)
        n = len(self.q)
        if scaled:
            ts = self._time_scale_expr
            sub = {v: v / ts for v in self.qd}
            sub.update({u: s * u for u, s in zip(self.u, self._input_scale_expr, strict=True)})
            qdd = (qdd.xreplace(sub) * ts**2)
        rows = []
        for i in range(n):
            rows += [self.qd[i], qdd[i]]
        out = sympy.Matrix(rows)
        if numeric:
            out = out.xreplace(self.param_values)
        return out

    # ------------------------------------------------------------- numeric side
    @cached_property
    def _numeric(self):
        """casadi ``M, f`` and a Function of them and of the Jacobians of ``f``.

        The energies go to casadi once (parameters as constants); casadi's
        algorithmic differentiation then forms the equations and Jacobians in
        milliseconds, where sympy's ``diff`` takes a good part of a second.
        """
        import casadi as ca

        from ._nonlinear import lagrange_casadi, to_casadi

        n, m = len(self.q), len(self.u)
        q = ca.SX.sym("q", n)
        qd = ca.SX.sym("qd", n)
        u = ca.SX.sym("u", m)
        table = {self.params[k]: ca.SX(v) for k, v in self.parameters.items()}
        table.update({s: q[i] for i, s in enumerate(self.q)})
        table.update({s: qd[i] for i, s in enumerate(self.qd)})
        table.update({s: u[j] for j, s in enumerate(self.u)})
        memo: dict = {}
        T, V, D = (to_casadi(e, table, memo) for e in (self.kinetic, self.potential,
                                                        self.dissipation))
        Q = ca.vertcat(*[to_casadi(e, table, memo) for e in self.forces])
        M, f = lagrange_casadi(T, V, D, Q, q, qd)
        fun = ca.Function("lagrange", [q, qd, u],
                          [M, f, ca.jacobian(f, q), ca.jacobian(f, qd), ca.jacobian(f, u)],
                          ["q", "qd", "u"], ["M", "f", "fq", "fqd", "fu"])
        return ca.Function("Mf", [q, qd, u], [M, f], ["q", "qd", "u"], ["M", "f"]), fun

    def _evaluate(self, q: np.ndarray, qd: np.ndarray, u: np.ndarray):
        fun = self._numeric[1]
        M, f, fq, fqd, fu = (np.array(a, dtype=float) for a in fun(q, qd, u))
        return M, f.reshape(-1), fq, fqd, fu

    def _point_text(self, q: np.ndarray, u: np.ndarray) -> str:
        qs = ", ".join(f"{c} = {v:.6g}" for c, v in zip(self.coordinates, q, strict=True))
        us = ", ".join(f"{n} = {v:.6g}" for n, v in zip(self.inputs, u, strict=True))
        return f"{qs}, velocities 0, {us}"

    def _not_finite(self, q: np.ndarray, qd: np.ndarray, u: np.ndarray) -> ModelFileError:
        """Which field's expression, or its derivatives the equations use, is not finite here."""
        import casadi as ca

        from ._nonlinear import to_casadi

        n, m = len(self.q), len(self.u)
        qs, qds, us = ca.SX.sym("q", n), ca.SX.sym("qd", n), ca.SX.sym("u", m)
        table = {self.params[k]: ca.SX(v) for k, v in self.parameters.items()}
        table.update({s: qs[i] for i, s in enumerate(self.q)})
        table.update({s: qds[i] for i, s in enumerate(self.qd)})
        table.update({s: us[j] for j, s in enumerate(self.u)})
        fields = [("energy.kinetic", self.kinetic, 2), ("energy.potential", self.potential, 1),
                  ("energy.dissipation", self.dissipation, 1)]
        fields += [(f"forces.{c}", e, 1) for c, e in zip(self.coordinates, self.forces,
                                                         strict=True)]
        z = ca.vertcat(qs, qds, us)
        for field, expr, order in fields:
            e = to_casadi(expr, table)
            outs = [e, ca.jacobian(e, z)]
            if order == 2:
                outs.append(ca.hessian(e, z)[0])
            vals = ca.Function("check", [qs, qds, us], outs)(q, qd, u)
            for k, v in enumerate(vals if isinstance(vals, (list, tuple)) else [vals]):
                if not np.all(np.isfinite(np.array(v, dtype=float))):
                    what = ("its value is", "its first derivatives are",
                            "its second derivatives are")[k]
                    return _fail(
                        f"the equations are not finite at the endpoint ({self._point_text(q, u)}): "
                        f"{what} not finite there (a division by zero, a log of 0, or a square "
                        "root or fractional power differentiated at 0?)", self.source, field)
        return _fail(f"the equations are not finite at the endpoint ({self._point_text(q, u)})",
                     self.source, "endpoint")

    def _finite_at(self, q, qd, u, *arrays) -> None:
        if not all(np.all(np.isfinite(a)) for a in arrays):
            raise self._not_finite(q, qd, u)

    @cached_property
    def _endpoint(self) -> tuple[np.ndarray, np.ndarray, tuple]:
        """Physical holding input and the evaluated matrices at the endpoint."""
        source = self.source
        n, m = len(self.q), len(self.u)
        q0 = self._q_end
        qd0 = np.zeros(n)
        u = np.zeros(m)
        with np.errstate(all="ignore"):
            M, f, fq, fqd, fu = self._evaluate(q0, qd0, u)
            self._finite_at(q0, qd0, u, M, f, fq, fqd, fu)
            self._check_mass(M)
            # Gauss-Newton on f(q*, 0, u) = 0: one step when the forces are affine in u.
            converged = False
            for _ in range(HOLDING_ITERATIONS):
                du = np.linalg.lstsq(fu, -f, rcond=None)[0]
                u = u + du
                if not np.all(np.isfinite(u)):
                    raise _fail("no finite holding input at the endpoint (solving for it ran "
                                "off to infinity)", source, "forces")
                M, f, fq, fqd, fu = self._evaluate(q0, qd0, u)
                self._finite_at(q0, qd0, u, M, f, fq, fqd, fu)
                if np.linalg.norm(du) <= HOLDING_STEP_RTOL * (1.0 + np.linalg.norm(u)):
                    converged = True
                    break
            scale = (1.0 + np.abs(fu) @ np.abs(u) + np.abs(fq) @ np.maximum(1.0, np.abs(q0)))
        off = np.abs(f) > EQUILIBRIUM_RTOL * scale
        held = ", ".join(f"{nm} = {ph:.6g}" for nm, ph in zip(self.inputs, u, strict=True))
        if np.any(off):
            i = int(np.argmax(np.abs(f) / scale))
            raise _fail(
                f"the endpoint is not an equilibrium and no constant input holds it: the "
                f"equation of '{self.coordinates[i]}' is off by {f[i]:.6g} (the net generalized "
                f"force on it at rest) even with the best constant input ({held})",
                source, "endpoint",
            )
        if not converged:
            raise _fail(
                f"no constant input holds the endpoint: solving the equations at rest for the "
                f"inputs did not converge in {HOLDING_ITERATIONS} steps (they drifted to "
                f"{held}): the forces have no root at the endpoint",
                source, "forces",
            )
        return u, q0, (M, fq, fqd, fu)

    def _check_mass(self, M: np.ndarray) -> None:
        sv = np.linalg.svd(M, compute_uv=False)
        rank = int(np.sum(sv > MASS_RCOND * max(sv.max(), 1e-300)))
        if rank < M.shape[0]:
            _, _, vt = np.linalg.svd(M)
            null = vt[-1]
            k = int(np.argmax(np.abs(null)))
            raise _fail(
                f"the mass matrix is singular at the endpoint (rank {rank} of {M.shape[0]}): "
                f"the kinetic energy gives no inertia to the motion of "
                f"'{self.coordinates[k]}'" + (" (with others)" if np.sum(
                    np.abs(null) > 1e-8) > 1 else "") + "; every coordinate needs a velocity "
                "term with a positive coefficient",
                self.source, "energy.kinetic",
            )
        if np.min(np.linalg.eigvalsh((M + M.T) / 2)) <= 0:
            raise _fail("the mass matrix is not positive definite at the endpoint (a negative "
                        "kinetic energy term?)", self.source, "energy.kinetic")

    @property
    def equilibrium_state(self) -> np.ndarray:
        """``x*``: the endpoint coordinates, velocities 0 (model units)."""
        x = np.zeros(self.n)
        x[0::2] = self._q_end
        return x

    @property
    def holding_input(self) -> np.ndarray:
        """``u*``: the constant input that holds the endpoint (model units).

        Raises
        ------
        ModelFileError
            The endpoint is not an equilibrium for any constant input; the
            message names the coordinate whose equation is off and by how much.
        """
        return self._endpoint[0] / self.input_scale

    def _scaling(self) -> tuple[np.ndarray, np.ndarray]:
        """State and input scale: ``x_phys = Sx x_model``, ``u_phys = Su u_model``."""
        sx = np.ones(self.n)
        sx[1::2] = 1.0 / self.time_scale
        return sx, self.input_scale

    def linearize(self) -> ContinuousModel:
        """The linear model at the endpoint, deviation coordinates ``x - x*``, ``u - u*``.

        Returns
        -------
        ContinuousModel
            ``Ac``, ``Bc`` in the model's units (normalized time and inputs
            where the file scales them); ``meta`` holds ``equilibrium_state``,
            ``holding_input``, ``time_scale``, ``input_scale`` and the limits.

        Raises
        ------
        ModelFileError
            The endpoint is not an equilibrium, no constant input holds it, the
            equations or their derivatives are not finite there (the message
            names the field), the mass matrix is singular, or the linear model
            overflows a double (field ``parameters``).

        Examples
        --------
        >>> from deadbeat.models import load_energy_model, library_path
        >>> lin = load_energy_model(library_path("belt-drive")).linearize()
        >>> lin.Ac.shape, lin.states[:2]
        ((4, 4), ('theta3', 'theta3_dot'))
        """
        u_star, q0, (M, fq, fqd, fu) = self._endpoint
        n = len(self.q)
        with np.errstate(all="ignore"):
            Minv_fq = np.linalg.solve(M, fq)
            Minv_fqd = np.linalg.solve(M, fqd)
            Minv_fu = np.linalg.solve(M, fu)
        A = np.zeros((2 * n, 2 * n))
        B = np.zeros((2 * n, len(self.u)))
        A[0::2, 1::2] = np.eye(n)
        A[1::2, 0::2] = Minv_fq
        A[1::2, 1::2] = Minv_fqd
        B[1::2, :] = Minv_fu
        sx, su = self._scaling()
        ts = self.time_scale
        with np.errstate(all="ignore"):
            A = ts * (A * sx[None, :]) / sx[:, None]
            B = ts * (B * su[None, :]) / sx[:, None]
        for name, mat, cols in (("Ac", A, self.state_names), ("Bc", B, self.inputs)):
            if not np.all(np.isfinite(mat)):
                i, j = np.argwhere(~np.isfinite(mat))[0]
                raise _fail(
                    f"the linear model overflows a double: {name}[{self.state_names[i]}, "
                    f"{cols[j]}] is {mat[i, j]} ({self._magnitudes()})", self.source,
                    "parameters")
        return ContinuousModel(A, B, self.state_names, self.inputs, self._meta())

    def _magnitudes(self) -> str:
        """The parameters of smallest and largest magnitude, for overflow messages."""
        sized = [(abs(v), k) for k, v in self.parameters.items() if v != 0]
        if not sized:
            return "no parameters"
        lo, hi = min(sized), max(sized)
        return (f"parameters range from {lo[1]} = {self.parameters[lo[1]]:g} to "
                f"{hi[1]} = {self.parameters[hi[1]]:g}")

    def _meta(self) -> dict[str, Any]:
        meta: dict[str, Any] = {
            "name": self.name,
            "description": self.description,
            "source": str(self.source),
            "coordinates": "deviation from the endpoint: x - x*, u - u*",
            "endpoint": dict(self.endpoint),
            "equilibrium_state": self.equilibrium_state.tolist(),
            "holding_input": self.holding_input.tolist(),
            "time_scale": self.time_scale,
            "input_scale": self.input_scale.tolist(),
        }
        if self.time_scale != 1.0 or np.any(self.input_scale != 1.0):
            meta["normalized"] = (
                f"time in units of {self.time_scale:g} s (velocities are d/dtau), "
                "inputs = physical / input_scale"
            )
        if self.limits is not None:
            meta["umax"] = self.limits.tolist()
        if self.options:
            meta["options"] = dict(self.options)
        return meta

    def to_discrete(self, dt: float | None = None) -> DiscreteModel:
        """Linearize at the endpoint and discretize by the exact zero-order hold.

        Parameters
        ----------
        dt : float, optional
            Sample time in model time units; default ``default_dt``.

        Raises
        ------
        ModelFileError
            No ``dt`` given and none in the file; the discrete model overflows a
            double at this ``dt`` (the message names the file, and the field
            ``discretization.dt`` when the sample time is the file's); or as
            :meth:`linearize`.

        Examples
        --------
        >>> from deadbeat.models import load_model
        >>> load_model("belt-drive").A.shape
        (4, 4)
        """
        field = None
        if dt is None:
            if self.default_dt is None:
                raise _fail("no sample time: pass dt (--dt) or set [discretization] dt",
                            self.source, "discretization.dt")
            dt, field = self.default_dt, "discretization.dt"
        lin = self.linearize()
        try:
            return lin.discretize(_check_dt(dt))
        except ModelFileError:
            raise
        except ModelError as exc:
            raise _fail(f"{exc} ({self._magnitudes()})", self.source, field) from None

    # ---------------------------------------------------------------- casadi
    @cached_property
    def _casadi(self):
        import casadi as ca

        Mf = self._numeric[0]
        n, m = len(self.q), len(self.u)
        x = ca.SX.sym("x", 2 * n)
        u = ca.SX.sym("u", m)
        sx, su = self._scaling()
        ts = self.time_scale
        # Model units to physical: q as is, dq/dt = (dq/dtau) / ts, u_phys = su * u.
        M, f = Mf(x[0::2], x[1::2] / ts, u * ca.DM(su))
        qdd = ca.solve(M, f)
        rows = []
        for i in range(n):
            rows += [x[2 * i + 1], ts * ts * qdd[i]]
        xdot = ca.vertcat(*rows)
        return ca.Function("f", [x, u], [xdot], ["x", "u"], ["xdot"])

    def dynamics_function(self) -> casadi.Function:
        """The nonlinear model as a casadi ``Function('f', [x, u], [xdot])``.

        Absolute coordinates (not deviations), model units.

        Examples
        --------
        >>> from deadbeat.models import load_energy_model, library_path
        >>> m = load_energy_model(library_path("belt-drive"))
        >>> f = m.dynamics_function()
        >>> f(m.equilibrium_state, m.holding_input).full().ravel().tolist()
        [0.0, 0.0, 0.0, 0.0]
        """
        return self._casadi

    def step_function(self, dt: float | None = None, *, rtol: float = 1e-12,
                      atol: float = 1e-12) -> casadi.Function:
        """A casadi ``Function('step', [x, u], [xn])`` advancing one sample under a held input.

        Parameters
        ----------
        dt : float, optional
            Sample time (model time units); default ``default_dt``.
        rtol, atol : float, optional
            Tolerances of the CVODES integrator.

        Examples
        --------
        >>> from deadbeat.models import load_energy_model, library_path
        >>> m = load_energy_model(library_path("belt-drive"))
        >>> F = m.step_function(0.01)
        >>> F(m.equilibrium_state, m.holding_input).full().ravel().tolist()
        [0.0, 0.0, 0.0, 0.0]
        """
        import casadi as ca

        dt = self._dt(dt)
        key = (dt, float(rtol), float(atol))
        cache = self.__dict__.setdefault("_steps", {})
        if key in cache:
            return cache[key]
        f = self._casadi
        x = ca.SX.sym("x", self.n)
        u = ca.SX.sym("u", self.m)
        integ = ca.integrator("F", "cvodes", {"x": x, "p": u, "ode": f(x, u)}, 0.0, dt,
                              {"abstol": atol, "reltol": rtol})
        xn = integ(x0=x, p=u)["xf"]
        cache[key] = ca.Function("step", [x, u], [xn], ["x", "u"], ["xn"])
        return cache[key]

    def _dt(self, dt: float | None) -> float:
        if dt is None:
            if self.default_dt is None:
                raise _fail("no sample time: pass dt or set [discretization] dt", self.source,
                            "discretization.dt")
            dt = self.default_dt
        return _check_dt(dt)

    def simulate(self, x0: Sequence[float], U: Any, dt: float | None = None, *,
                 rtol: float = 1e-12, atol: float = 1e-12) -> np.ndarray:
        """Simulate the nonlinear model under inputs held over each sample.

        Parameters
        ----------
        x0 : (n,) array_like
            Initial state, absolute coordinates (model units).
        U : (N, m) array_like
            One row of (absolute) inputs per sample; 1-D is N samples of a single
            input (m = 1), or one sample (m > 1).
        dt : float, optional
            Sample time; default ``default_dt``.
        rtol, atol : float, optional
            Integrator tolerances.

        Returns
        -------
        (N+1, n) ndarray
            ``x(0) .. x(N)``.

        Examples
        --------
        >>> from deadbeat.models import load_energy_model, library_path
        >>> m = load_energy_model(library_path("belt-drive"))
        >>> m.simulate(m.equilibrium_state, [[0.0]] * 3, 0.01).shape
        (4, 4)
        """
        x = np.asarray(x0, dtype=float).reshape(-1)
        if x.size != self.n:
            raise ModelError(f"x0 must have {self.n} entries ({', '.join(self.state_names)}), "
                             f"got {x.size}")
        U = np.asarray(U, dtype=float)
        if U.ndim == 1:
            U = U.reshape(-1, 1) if self.m == 1 else U.reshape(1, -1)
        if U.ndim != 2 or U.shape[1] != self.m:
            raise ModelError(f"U must have {self.m} column(s), got shape {U.shape}")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(U))):
            raise ModelError("x0 and U must be finite")
        step = self.step_function(dt, rtol=rtol, atol=atol)
        X = np.empty((U.shape[0] + 1, self.n))
        X[0] = x
        if U.shape[0]:
            sim = step.mapaccum("sim", U.shape[0])
            X[1:] = np.array(sim(x, U.T)).T
        return X


def load_energy_model(path: str | os.PathLike, *,
                      options: Mapping[str, str] | None = None) -> MechanicalModel:
    """Read an energy-model TOML file.

    Parameters
    ----------
    path : path-like
        The ``.toml`` file (format: ``docs/model-format.md``).
    options : mapping of str to str, optional
        A choice for some of the file's ``[options]`` (default: each option's default).

    Returns
    -------
    MechanicalModel

    Raises
    ------
    ModelFileError
        The file cannot be read, is not TOML, or a key is missing or wrong; the
        message names the file and the key.

    Examples
    --------
    >>> from deadbeat.models import load_energy_model, library_path
    >>> m = load_energy_model(library_path("two-link-belt"), options={"motor3": "base"})
    >>> m.options, m.state_names[:2]
    ({'motor3': 'base'}, ('theta1', 'theta1_dot'))
    """
    path = Path(path)
    text = read_text_file(path, ModelFileError, "model file")
    return MechanicalModel.from_toml(text, source=str(path), options=options)
