"""Grey-box identification: the parameters of an energy model fitted to a test run.

A black-box ``[A B]`` of the rig has 20 free numbers; the physics has about five
(inertias, belt stiffness and damping, viscous friction). Here the named
parameters of an energy-model file are fitted to a log by nonlinear least
squares on the *simulated response* (output error) of the model linearized at
its endpoint and discretized at the log's sample time (exact zero-order hold):

* the parameters enter the energies as casadi symbols (parameters derived from
  a free one follow it), casadi's algorithmic differentiation gives the
  Lagrange equations and the derivatives of ``Ac, Bc`` with respect to every
  free parameter; the Frechet derivative of the matrix exponential
  (``scipy.linalg.expm_frechet``) carries them through the discretization, and
  a sensitivity recursion through the simulation: the Jacobian is exact;
* the unknown initial state of every run, the origin of each measured column
  (counters are zeroed wherever a run starts: a belt stretched then is a state)
  and, with ``offset``, a constant input offset per run (the Coulomb friction of
  a one-directional run) are fitted with the parameters;
* an output-error fit started from a wrong frequency slips cycles over a long
  run (a local minimum per cycle), so the parameters are first fitted on pieces
  of about one period of the file's model, each with its own initial state,
  then on the whole runs;
* a wrong sample spoils one residual of an output-error fit, not three; with
  ``robust`` the samples the black-box robust mode finds spurious are left out
  (weight 0) and its repaired inputs used;
* each parameter comes with its standard error and the correlation matrix
  (``sigma^2 (J^T J)^-1`` with the noise scale of each measured column from the
  residuals), the fitted discrete model, and the black-box fit of the same data
  beside it.

The log's position columns are the file's coordinates and its input columns
the file's inputs, by name; ``scale`` gives the factor from a log column to the
file's unit (a file written in encoder and DAC counts needs none).
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg

from ..errors import IdentificationError, ModelFileError, SolverError
from ._energy import MechanicalModel, load_energy_model
from ._identify import IdentificationResult, identify
from ._identify_checks import (
    IdentificationWarning,
    ModeEstimate,
    eigen_sensitivity,
    mode_estimates,
    physical_warnings,
)
from ._identify_data import _prepare
from ._types import ContinuousModel, DiscreteModel

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

__all__ = ["GreyBoxResult", "identify_greybox"]

#: A free parameter the log cannot determine: the column-scaled Jacobian of the residuals
#: (nuisance initial states and offsets projected out) has a singular value below this
#: fraction of the largest. 1e-8: half the digits of double precision; the parameter then
#: moves by more than its own size for a change of the fit in the 8th digit.
RANK_RCOND = 1e-8

#: Nonlinear least squares: iteration cap and tolerances (scipy ``least_squares``,
#: trust-region reflective). Relative changes below 1e-12 are rounding of the simulation.
NLS_MAX_NFEV = 200
NLS_TOL = 1e-12

#: Passes of (fit, re-estimate each measured column's noise scale from its residuals). The
#: scales weight the columns against each other; two passes settle them (the second
#: changes the estimate by a small fraction of its standard error).
NOISE_PASSES = 2

#: The segments of the first fit have at least this many measured values per unknown.
SEGMENT_MIN_SHARE = 3.0

#: The fitted model must balance at its endpoint: the equations' residual there, relative
#: to the forces, below this (as for energy-model files: ``EQUILIBRIUM_RTOL`` in _energy).
EQUILIBRIUM_RTOL = 1e-9


@dataclass(frozen=True, eq=False)
class GreyBoxResult:
    """Energy-model parameters fitted to a test run, with their uncertainty.

    Attributes
    ----------
    free : tuple of str
        The fitted parameters, in the order of every array below.
    estimates, standard_errors : (p,) ndarray
        Their fitted values and standard errors (file units).
    initial : (p,) ndarray
        The file's values (the start of the fit).
    correlation : (p, p) ndarray
        Correlation matrix of the estimates.
    parameters : dict of str to float
        Every parameter of the file after the fit (derived ones recomputed).
    physical : DiscreteModel
        The fitted model linearized at the file's endpoint and discretized at
        the log's sample time (exact zero-order hold): the file's states
        ``[q1, q1_dot, ...]`` in the file's units, deviations from the endpoint.
    model : DiscreteModel
        The same model in the log's coordinates (the measured positions and
        their differences, log units), as ``identify`` returns them: the least
        squares model of that form for the fitted model's own noise-free
        response to the log's inputs. Gains for the rig's differencing
        controllers come from this one.
    blackbox : IdentificationResult
        The least-squares fit of the same data, for comparison.
    residual_rms : (r,) ndarray
        Output-error RMS per measured column (log units): the fitted model run
        from its fitted initial state under the logged inputs, against the data.
    blackbox_residual_rms : (r,) ndarray
        The same for the black-box model (from the run's second sample).
    modes : tuple of ModeEstimate
        Oscillatory modes of ``physical`` with standard errors from the
        parameters' covariance.
    warnings : tuple of str
        As for ``identify``: where the fitted model is not physical.
    offsets : (runs, m) ndarray or None
        With ``offset``: the fitted constant input offset of each run (file units).
    iterations : int
        Function evaluations of the last pass.
    source : str
        The log.
    free_runs : tuple of (data, simulated)
        Per run, the measured columns and the fitted model's response to the
        logged inputs from its fitted initial state (log units), as the fit saw
        them (spurious samples of the robust mode included in ``data``).
    """

    free: tuple[str, ...]
    estimates: np.ndarray
    standard_errors: np.ndarray
    initial: np.ndarray
    correlation: np.ndarray
    parameters: dict[str, float]
    physical: DiscreteModel
    model: DiscreteModel
    blackbox: IdentificationResult
    residual_rms: np.ndarray
    blackbox_residual_rms: np.ndarray
    outputs: tuple[str, ...]
    modes: tuple[ModeEstimate, ...] = ()
    warnings: tuple[str, ...] = ()
    offsets: np.ndarray | None = None
    iterations: int = 0
    source: str = ""
    covariance: np.ndarray | None = field(default=None, repr=False)
    free_runs: tuple = field(default=(), repr=False)

    def summary(self) -> dict[str, Any]:
        """The numbers a report shows (JSON-ready apart from numpy arrays)."""
        bb = self.blackbox
        return {
            "free": list(self.free),
            "parameters": {n: {"value": float(v), "se": float(s), "initial": float(i)}
                           for n, v, s, i in zip(self.free, self.estimates,
                                                 self.standard_errors, self.initial,
                                                 strict=True)},
            "correlation": self.correlation,
            "all_parameters": dict(self.parameters),
            "physical": {"states": list(self.physical.states), "A": self.physical.A,
                         "B": self.physical.B, "dt": self.physical.dt},
            "states": list(self.model.states),
            "inputs": list(self.model.inputs),
            "dt": self.model.dt,
            "A": self.model.A,
            "B": self.model.B,
            "eigenvalues": np.linalg.eigvals(self.physical.A),
            "modes": [m.as_dict() for m in self.modes],
            "outputs": list(self.outputs),
            "residual_rms": self.residual_rms,
            "offsets": None if self.offsets is None else self.offsets,
            "warnings": list(self.warnings),
            "iterations": self.iterations,
            "blackbox": {
                "A": bb.A, "B": bb.B, "eigenvalues": bb.eigenvalues,
                "modes": [m.as_dict() for m in bb.modes],
                "residual_rms": self.blackbox_residual_rms,
                "warnings": list(bb.warnings),
                "outliers": list(bb.outliers),
            },
        }


# ------------------------------------------------------------------ the parametric model
def _number_text(value: Any) -> str:
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise TypeError(value)
    return value if isinstance(value, str) else repr(value)


def _parameter_expressions(mech: MechanicalModel, free: Sequence[str]):
    """Every parameter as a sympy expression of the free parameters' symbols.

    The file's ``[parameters]`` (with the model's option choices merged, key by key) are
    parsed again in order, each name standing for its own expression, so that a parameter
    derived from a free one follows it. Checked against the model's own values."""
    import sympy

    from ._expr import parse_expression

    source = mech.source
    try:
        with open(source, "rb") as fh:
            data = tomllib.load(fh)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ModelFileError(f"cannot re-read the model file for a grey-box fit ({exc})",
                             path=str(source)) from None
    table = dict(data.get("parameters", {}))
    for name, pick in mech.options.items():
        choice = data.get("options", {}).get(name, {}).get("choices", {}).get(pick, {})
        table.update(choice.get("parameters", {}))
    symbols = {n: sympy.Symbol(n, real=True) for n in free}
    exprs: dict[str, Any] = {}
    plain: dict[str, Any] = {}  # each parameter as its own symbol: which ones a value uses
    for name, value in table.items():
        used = parse_expression(_number_text(value), plain, path=str(source),
                                field=f"parameters.{name}").free_symbols
        plain[name] = sympy.Symbol(name, real=True)
        if name in symbols:
            if used:
                # freed, it would stop following the parameters it is written in, and the
                # fit's parameters would no longer satisfy the file's own equation
                raise IdentificationError(
                    f"{source}: parameter {name} is derived ({name} = {value}): free the "
                    f"parameter(s) it is written in ({', '.join(sorted(map(str, used)))}) "
                    "instead")
            exprs[name] = symbols[name]
            continue
        exprs[name] = parse_expression(_number_text(value), exprs, path=str(source),
                                       field=f"parameters.{name}")
    for name, value in mech.parameters.items():
        e = exprs.get(name)
        if e is None:
            raise ModelFileError("a grey-box fit could not find this parameter in the file",
                                 path=str(source), field=f"parameters.{name}")
        got = float(e.xreplace({symbols[n]: mech.params[n] for n in free}).xreplace(
            mech.param_values))
        if not math.isclose(got, value, rel_tol=1e-12, abs_tol=1e-300):
            raise ModelFileError(f"a grey-box fit re-reads {got!r}, the model holds {value!r}",
                                 path=str(source), field=f"parameters.{name}")
    return exprs, symbols


class _Parametric:
    """``Ac(p), Bc(p)`` of the model linearized at its endpoint, and their derivatives with
    respect to the free parameters ``p`` (physical units, casadi AD)."""

    def __init__(self, mech: MechanicalModel, free: Sequence[str]) -> None:
        import casadi as ca

        from ._nonlinear import lagrange_casadi, to_casadi

        exprs, symbols = _parameter_expressions(mech, free)
        n, m = len(mech.q), len(mech.u)
        q, qd, u = ca.SX.sym("q", n), ca.SX.sym("qd", n), ca.SX.sym("u", m)
        p = ca.SX.sym("p", len(free))
        psym = {symbols[name]: p[i] for i, name in enumerate(free)}
        memo: dict = {}
        table = {s: to_casadi(exprs[name], psym, memo) for name, s in mech.params.items()}
        table.update({s: q[i] for i, s in enumerate(mech.q)})
        table.update({s: qd[i] for i, s in enumerate(mech.qd)})
        table.update({s: u[j] for j, s in enumerate(mech.u)})
        memo2: dict = {}
        T, V, D = (to_casadi(e, table, memo2) for e in (mech.kinetic, mech.potential,
                                                         mech.dissipation))
        Q = ca.vertcat(*[to_casadi(e, table, memo2) for e in mech.forces])
        M, f = lagrange_casadi(T, V, D, Q, q, qd)
        q0 = ca.DM(mech.equilibrium_state[0::2])
        zero_v, zero_u = ca.DM.zeros(n), ca.DM.zeros(m)
        at0 = {"q": q0, "qd": zero_v, "u": zero_u}
        sub = ca.Function("s", [q, qd, u, p], [f, ca.jacobian(f, u)])
        f0, fu0 = sub(at0["q"], at0["qd"], at0["u"], p)
        # holding input: least squares on f(q*, 0, u*) = 0 (exact for forces affine in u)
        u_star = -ca.solve(ca.mtimes(fu0.T, fu0), ca.mtimes(fu0.T, f0))
        fq, fqd, fu = ca.jacobian(f, q), ca.jacobian(f, qd), ca.jacobian(f, u)
        lin = ca.Function("lin", [q, qd, u, p], [M, f, fq, fqd, fu])
        M1, f1, fq1, fqd1, fu1 = lin(q0, zero_v, u_star, p)
        A21 = ca.solve(M1, fq1)
        A22 = ca.solve(M1, fqd1)
        B2 = ca.solve(M1, fu1)
        Ac = ca.SX.zeros(2 * n, 2 * n)
        Bc = ca.SX.zeros(2 * n, m)
        for i in range(n):
            Ac[2 * i, 2 * i + 1] = 1
            for j in range(n):
                Ac[2 * i + 1, 2 * j] = A21[i, j]
                Ac[2 * i + 1, 2 * j + 1] = A22[i, j]
            for j in range(m):
                Bc[2 * i + 1, j] = B2[i, j]
        vecAB = ca.vertcat(ca.vec(Ac), ca.vec(Bc))
        scale = ca.norm_1(fu1) + ca.norm_1(fq1) + 1
        self._fun = ca.Function("greybox", [p], [Ac, Bc, ca.jacobian(vecAB, p), u_star,
                                                 ca.jacobian(u_star, p),
                                                 ca.norm_inf(f1) / scale])
        self.n, self.m, self.k = 2 * n, m, len(free)
        self.q0 = mech.equilibrium_state.copy()

    def __call__(self, p: np.ndarray):
        Ac, Bc, J, u_star, du, residual = self._fun(p)
        n, m, k = self.n, self.m, self.k
        Ac, Bc = np.array(Ac, dtype=float), np.array(Bc, dtype=float)
        J = np.array(J, dtype=float)
        dAc = J[: n * n].T.reshape(k, n, n).transpose(0, 2, 1)  # casadi vec is column-major
        dBc = J[n * n :].T.reshape(k, m, n).transpose(0, 2, 1)
        return (Ac, Bc, dAc, dBc, np.array(u_star, dtype=float).ravel(),
                np.array(du, dtype=float).reshape(m, k), float(residual))


def _discretize(Ac, Bc, dAc, dBc, dt):
    """Exact ZOH ``Ad, Bd`` and their derivatives, from one matrix exponential.

    With ``M = [[Ac, Bc], [0, 0]] dt`` and ``E_i`` its derivative along parameter ``i``,
    the exponential of the block matrix with ``M`` on the diagonal and ``E_1 .. E_k`` in
    its first block row holds ``expm(M)`` and every Frechet derivative ``L(M, E_i)`` in
    that row (Van Loan 1978)."""
    n, m = Bc.shape
    s = n + m
    k = dAc.shape[0]
    big = np.zeros(((k + 1) * s, (k + 1) * s))
    for i in range(k + 1):
        big[i * s: i * s + n, i * s: i * s + n] = Ac * dt
        big[i * s: i * s + n, i * s + n: (i + 1) * s] = Bc * dt
    # L is linear in E: each E_i scaled to the size of M, so that none of them sets the
    # exponential's scaling (and so its accuracy) for the others
    size = max(np.abs(big[:s, :s]).max(), 1e-300)
    gain = np.empty(k)
    for i in range(k):
        e = max(np.abs(dAc[i]).max(), np.abs(dBc[i]).max()) * dt
        gain[i] = size / e if e > 0 else 1.0
        big[:n, (i + 1) * s: (i + 1) * s + n] = dAc[i] * dt * gain[i]
        big[:n, (i + 1) * s + n: (i + 2) * s] = dBc[i] * dt * gain[i]
    phi = scipy.linalg.expm(big)
    L = phi[:n, s:].reshape(n, k, s).transpose(1, 0, 2) / gain[:, None, None]  # (k, n, s)
    return phi[:n, :n], phi[:n, n:s], L[:, :, :n].copy(), L[:, :, n:].copy()


# ------------------------------------------------------------------ the fit
@dataclass
class _Problem:
    # per run: Y (T, r) measured outputs (file units, deviations from the endpoint),
    # V (T-1, m) inputs (file units, absolute), W (T, r) weights
    runs: list
    C: np.ndarray  # (r, n) output selection
    npar: int
    offset: bool
    n: int
    m: int

    @property
    def per_run(self) -> int:
        """Unknowns of each run: its initial state, its measured columns' origins, and
        with ``offset`` its input offsets."""
        return self.n + self.C.shape[0] + (self.m if self.offset else 0)

    @property
    def size(self) -> int:
        return self.npar + self.per_run * len(self.runs)

    def slots(self, r: int) -> tuple[slice, slice, slice]:
        """Where run ``r``'s initial state, origins and offsets sit in the unknowns."""
        base = self.npar + r * self.per_run
        rr = self.C.shape[0]
        return (slice(base, base + self.n), slice(base + self.n, base + self.n + rr),
                slice(base + self.n + rr, base + self.per_run))


@dataclass(frozen=True)
class _Discrete:
    """The discretized model at some parameters, with derivatives."""

    Ad: np.ndarray
    Bd: np.ndarray
    dAd: np.ndarray  # (k, n, n)
    dBd: np.ndarray  # (k, n, m)
    u_star: np.ndarray  # (m,) holding input
    du_star: np.ndarray  # (m, k)
    balance: float
    Ac: np.ndarray
    Bc: np.ndarray


def _simulate(problem: _Problem, mdl: _Discrete, x: np.ndarray, sigma: np.ndarray,
              jac: bool):
    """Standardized output-error residuals (and their Jacobian) of the unknowns ``x``.

    ``xi(t+1) = Ad xi(t) + Bd (u(t) - u* + d)`` from the fitted initial state, outputs
    ``C xi``; sensitivities ``S(t+1) = Ad S(t) + dAd xi(t) + dBd v(t) - Bd du*``."""
    n, m, k = problem.n, problem.m, problem.npar
    Ad, Bd, dAd, dBd = mdl.Ad, mdl.Bd, mdl.dAd, mdl.dBd
    C = problem.C
    res_parts, jac_parts = [], []
    hold = Bd @ mdl.du_star  # (n, k): the holding input's move with the parameters
    for r, (Y, V, W) in enumerate(problem.runs):
        s_x0, s_b, s_d = problem.slots(r)
        d = x[s_d] if problem.offset else np.zeros(m)
        T = Y.shape[0]
        xi = np.empty((T, n))
        xi[0] = x[s_x0]
        Vd = V - mdl.u_star + d
        for t in range(T - 1):
            xi[t + 1] = Ad @ xi[t] + Bd @ Vd[t]
        R = (xi @ C.T + x[s_b] - Y) * W / sigma
        res_parts.append(R.ravel())
        if not jac:
            continue
        Jr = np.zeros((T, C.shape[0], problem.size))
        S = np.zeros((k, n))  # d xi(t) / d p
        Sx = np.eye(n)  # d xi(t) / d x0 = Ad^t
        Sd = np.zeros((n, m))  # d xi(t) / d offset
        for t in range(T):
            Jr[t, :, :k] = C @ S.T
            Jr[t, :, s_x0] = C @ Sx
            Jr[t, :, s_b] = np.eye(C.shape[0])
            if problem.offset:
                Jr[t, :, s_d] = C @ Sd
            if t < T - 1:
                S = (S @ Ad.T + np.einsum("kij,j->ki", dAd, xi[t])
                     + np.einsum("kij,j->ki", dBd, Vd[t]) - hold.T)
                Sx = Ad @ Sx
                Sd = Ad @ Sd + Bd
        Jr *= (W / sigma)[:, :, None]
        jac_parts.append(Jr.reshape(-1, problem.size))
    res = np.concatenate(res_parts)
    if not jac:
        return res, None
    return res, np.vstack(jac_parts)


def identify_greybox(
    data: Any,
    model: str | os.PathLike | MechanicalModel,
    *,
    free: Sequence[str] | str,
    scale: Mapping[str, float] | None = None,
    robust: bool = False,
    offset: bool | None = None,
    umax: float | Sequence[float] | None = None,
    positions: Sequence[str] | str | None = None,
    inputs: Sequence[str] | str | None = None,
    dt: float | None = None,
    run_column: str | None = None,
    options: Mapping[str, str] | None = None,
    name: str | None = None,
) -> GreyBoxResult:
    """Fit the named parameters of an energy-model file to a test run (output error).

    Parameters
    ----------
    data : TestLog, path, or (P, U) arrays
        The test run, as for :func:`identify`; its position columns (or
        ``positions``) must be coordinates of the file (by name), and its input
        columns inputs of the file.
    model : path, built-in name or MechanicalModel
        The energy-model file (``docs/model-format.md``), e.g. ``"rig-joint"``.
    free : sequence of str or comma-separated str
        The parameters to fit; the others keep the file's values, and those
        derived from a free one follow it. A derived parameter (one written in
        others) cannot be freed itself.
    scale : mapping of str to float, optional
        Per log column, the factor to the file's unit: ``file = scale * log``
        (for a file in radians and newton-metres fed a log in counts; the sign
        may be negative). Default 1 for every column.
    robust : bool, optional
        Leave out the samples the black-box robust mode finds spurious.
    offset : bool, optional
        Fit a constant input offset per run and input (file units): Coulomb
        friction during a one-directional run acts as one. Default: the log's
        ``offset`` (a designed one-directional run sets it), else none.
    umax : float or sequence of float, optional
        Actuator limit (log units) at which the logged inputs are clipped
        (default: the log's ``umax``).
    positions, inputs, dt, run_column : optional
        As for :func:`identify`.
    options : mapping of str to str, optional
        Choices for the file's ``[options]``.
    name : str, optional
        Name of the fitted model (default: the file's name, ``" (grey box)"``).

    Returns
    -------
    GreyBoxResult

    Raises
    ------
    IdentificationError
        A free parameter that is not in the file or is derived from others,
        a log column that is not a
        coordinate or input of the file (or an input of the file the log does
        not have), a parameter the log cannot determine (a rank-deficient
        Jacobian; the parameters involved are named), a bad scale; and
        everything :func:`identify` refuses.
    ModelFileError
        The model file is wrong.
    SolverError
        The fit does not converge, or the fitted model does not balance at its
        endpoint.

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat.models import identify_greybox, load_energy_model, library_path, prbs
    >>> mech = load_energy_model(library_path("rig-joint"))
    >>> true = mech.to_discrete(0.005)
    >>> U = 400.0 * prbs(120, hold=2, seed=1).values
    >>> X = true.simulate([0.0, 0.0, 0.0, 0.0], U)
    >>> log = (np.round(X[:, [0, 2]]), U)
    >>> fit = identify_greybox(log, mech, free="k,c", positions="motor,load",
    ...                        inputs="dac", dt=0.005)
    >>> [round(float(v) / mech.parameters[n], 2) for n, v in zip(fit.free, fit.estimates)]
    [1.0, 1.0]
    """
    mech = _load(model, options)
    source_model = mech.source
    free_names = _free_names(free, mech)
    d = _prepare(data, inputs=inputs, positions=positions, states=None, dt=dt,
                 run_column=run_column, target=None, umax=umax)
    if offset is None:
        offset = d.meta.get("offset", False)
        if not isinstance(offset, bool):
            raise IdentificationError(f"{d.source}: field 'offset' of the log's metadata: "
                                      f"expected true or false, got {offset!r}")
    if d.npos == 0:  # pragma: no cover - _prepare with states=None gives positions
        raise IdentificationError(f"{d.source}: a grey-box fit needs position columns")
    out_cols = list(d.states[: d.npos])
    coords = list(mech.coordinates)
    unknown = [c for c in out_cols if c not in coords]
    if unknown:
        raise IdentificationError(
            f"{d.source}: position column(s) {', '.join(unknown)} are not coordinates of "
            f"{source_model} (coordinates: {', '.join(coords)}); the log's columns map onto "
            "the file's coordinates by name"
        )
    missing_in = [u for u in mech.inputs if u not in d.inputs]
    extra_in = [u for u in d.inputs if u not in mech.inputs]
    if missing_in or extra_in:
        raise IdentificationError(
            f"{d.source}: the log's inputs ({', '.join(d.inputs)}) must be the inputs of "
            f"{source_model} ({', '.join(mech.inputs)}), by name"
        )
    factors = _scales(scale, out_cols + list(d.inputs), d.source)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        bb = identify(data, inputs=inputs, positions=positions, dt=dt,
                      run_column=run_column, robust=robust, umax=umax, offset=offset)
    fitted = bb._fitted_data if bb._fitted_data is not None else d
    spurious = {(s.row, s.column) for s in bb.spurious}

    n, m = mech.n, mech.m
    in_order = [d.inputs.index(u) for u in mech.inputs]
    C = np.zeros((len(out_cols), n))
    for i, col in enumerate(out_cols):
        C[i, 2 * coords.index(col)] = 1.0
    q_star = mech.equilibrium_state
    pfun = _Parametric(mech, free_names)
    p0 = np.array([mech.parameters[nm] for nm in free_names], dtype=float)
    ys = np.array([factors[c] for c in out_cols])
    us = np.array([factors[u] for u in d.inputs])[in_order]
    runs = []
    for run in fitted.runs:
        Y = run.raw * ys - (C @ q_star)
        V = run.Uraw[:-1][:, in_order] * us  # absolute, file units
        W = np.ones_like(Y)
        for i, row in enumerate(run.raw_rows):
            for j, col in enumerate(out_cols):
                if (int(row), col) in spurious:
                    W[i, j] = 0.0
        if Y.shape[0] >= 2:
            runs.append((Y, V, W))
    problem = _Problem(runs, C, len(free_names), offset, n, m)
    if sum(Y.shape[0] * Y.shape[1] for Y, _, _ in runs) <= problem.size:
        raise IdentificationError(f"{d.source}: too short for a grey-box fit of "
                                  f"{problem.size} unknowns")

    dt_s = d.dt

    def model_at(p):
        Ac, Bc, dAc, dBc, u_star, du, bal = pfun(p)
        Ad, Bd, dAd, dBd = _discretize(Ac, Bc, dAc, dBc, dt_s)
        return _Discrete(Ad, Bd, dAd, dBd, u_star, du, bal, Ac, Bc)

    # start: positions at the endpoint with the measured first positions as the columns'
    # origins (the counters are zeroed wherever the run starts: a belt stretched then is
    # a state the fit finds), velocities from the first difference; offsets 0
    x = np.zeros(problem.size)
    x[: problem.npar] = p0
    for r, (Y, _, _) in enumerate(runs):
        s_x0, s_b, _ = problem.slots(r)
        x[s_x0] = _initial_state(Y, C, n, dt_s)
        x[s_b] = Y[0]
    sigma = np.array([max(np.std(np.diff(np.concatenate([Y[:, j] for Y, _, _ in runs]))),
                          1e-300) for j in range(C.shape[0])])

    import scipy.optimize

    def solve(prob: _Problem, start: np.ndarray, sig: np.ndarray, final: bool = True):
        def fun(z):
            return _simulate(prob, model_at(z[: prob.npar]), z, sig, jac=False)[0]

        def jac(z):
            return _simulate(prob, model_at(z[: prob.npar]), z, sig, jac=True)[1]

        with np.errstate(over="ignore", invalid="ignore"):
            try:
                xs = np.maximum(np.abs(start), 1.0)
                xs[: prob.npar] = np.maximum(np.abs(p0), 1e-300)
                out = scipy.optimize.least_squares(fun, start, jac=jac, x_scale=xs,
                                                   method="trf", ftol=NLS_TOL, xtol=NLS_TOL,
                                                   gtol=NLS_TOL, max_nfev=NLS_MAX_NFEV)
            except (ValueError, np.linalg.LinAlgError) as exc:
                raise SolverError(f"{d.source}: the grey-box fit of {', '.join(free_names)} "
                                  f"failed ({exc})") from None
        if not np.all(np.isfinite(out.x)) or not np.isfinite(out.cost) or (
                final and out.status <= 0):
            raise SolverError(
                f"{d.source}: the grey-box fit of {', '.join(free_names)} did not converge "
                f"({out.message}; {out.nfev} evaluations); start nearer (edit the file's "
                "values) or free fewer parameters"
            )
        return out

    # Segments first: an output-error fit started from a wrong frequency sees the phase
    # error grow over the run and has a local minimum per cycle slipped. Cut every run into
    # pieces of about one period of the file's model, each with its own initial state,
    # origins and offsets (where a start 50% off in frequency slips at most a quarter
    # cycle), fit the parameters on all of them, then the whole runs from there.
    length = _segment_length(model_at(p0), problem)
    pieces = []
    for Y, V, W in runs:
        for a in range(0, Y.shape[0] - length // 2, length):
            b = min(a + length, Y.shape[0])
            if b - a >= 2:
                pieces.append((Y[a:b], V[a: b - 1], W[a:b]))
    if len(pieces) > len(runs):
        seg = dataclasses.replace(problem, runs=pieces)
        z = np.zeros(seg.size)
        z[: seg.npar] = x[: problem.npar]
        for r, (Y, _, _) in enumerate(pieces):
            z[seg.slots(r)[0]] = _initial_state(Y, C, n, dt_s)
            z[seg.slots(r)[1]] = Y[0]
        x[: problem.npar] = solve(seg, z, sigma, final=False).x[: problem.npar]
    sol = None
    for _ in range(NOISE_PASSES):
        sol = solve(problem, x, sigma)
        x = sol.x
        res_std = _per_output(problem, sol.fun)
        sigma = sigma * np.where(res_std > 0, res_std, 1.0)
    assert sol is not None
    res, J = _simulate(problem, model_at(x[: problem.npar]), x, sigma, jac=True)
    nres = int(np.count_nonzero(np.concatenate([W.ravel() for _, _, W in runs])))
    dof = max(nres - problem.size, 1)
    s2 = float(res @ res) / dof
    cov = s2 * _parameter_information_inverse(J, free_names, problem.npar, d.source)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    corr = cov / np.outer(np.where(se > 0, se, 1), np.where(se > 0, se, 1))
    p_hat = x[: problem.npar]
    fitted_model = model_at(p_hat)
    Ad, Bd, dAd, u_star = fitted_model.Ad, fitted_model.Bd, fitted_model.dAd, fitted_model.u_star
    Ac, Bc, balance = fitted_model.Ac, fitted_model.Bc, fitted_model.balance
    if not balance <= EQUILIBRIUM_RTOL:
        raise SolverError(f"{d.source}: the fitted model does not balance at the endpoint of "
                          f"{source_model} (residual {balance:.3g} of the forces)")

    values = dict(mech.parameters)
    exprs, symbols = _parameter_expressions(mech, free_names)
    sub = {symbols[nm]: float(v) for nm, v in zip(free_names, p_hat, strict=True)}
    for nm, e in exprs.items():
        values[nm] = float(e.xreplace(sub))
    meta = {
        "name": name or f"{mech.name} (grey box)",
        "source": d.source,
        "model_file": str(source_model),
        "coordinates": "deviation from the endpoint: x - x*, u - u*",
        "equilibrium_state": q_star.tolist(),
        "holding_input": u_star.tolist(),
        "greybox": {"free": list(free_names), "estimates": p_hat.tolist(),
                    "standard_errors": se.tolist()},
    }
    if mech.limits is not None:
        meta["umax"] = (mech.limits * np.abs(mech.input_scale)).tolist()
    physical = ContinuousModel(Ac, Bc, mech.state_names, mech.inputs, meta).discretize(dt_s)
    physical = physical.replace(meta={**physical.meta, **meta})

    lam, grad = eigen_sensitivity(Ad, dAd)
    modes = mode_estimates(Ad, dt_s, grad, cov, lam)
    record = max(Y.shape[0] for Y, _, _ in runs) * dt_s
    notes = physical_warnings(lam, grad, cov, dt=dt_s, record=record, rigid_body=False)
    notes = [f"{d.source}: {s}" for s in notes]
    for sentence in notes:
        warnings.warn(sentence, IdentificationWarning, stacklevel=2)

    counts = _counts_model(problem, Ad, Bd, x, C, ys, us, q_star, u_star, d, bb,
                           in_order, name or f"{mech.name} (grey box)", mech)
    rms = _per_output(problem, res) * sigma
    # black-box output error on the same data, for comparison
    bb_rms = _blackbox_output_error(bb, problem, out_cols, d)
    offsets = None
    if offset:
        offsets = np.array([x[problem.slots(r)[2]] for r in range(len(runs))])
    sims = _simulated(problem, fitted_model, x)
    free_runs = tuple(((Y + C @ q_star) / ys, (S + C @ q_star) / ys)
                      for (Y, _, _), S in zip(runs, sims, strict=True))
    return GreyBoxResult(
        free=tuple(free_names), estimates=p_hat.copy(), standard_errors=se,
        initial=p0, correlation=corr, parameters=values, physical=physical, model=counts,
        blackbox=bb, residual_rms=rms / ys, blackbox_residual_rms=bb_rms,
        outputs=tuple(out_cols), modes=modes, warnings=tuple(notes), offsets=offsets,
        iterations=int(sol.nfev), source=d.source, covariance=cov, free_runs=free_runs,
    )


def _simulated(problem: _Problem, mdl: _Discrete, x: np.ndarray) -> list[np.ndarray]:
    """The fitted model's measured columns per run (file units, deviations)."""
    out = []
    for r, (_, V, _) in enumerate(problem.runs):
        s_x0, s_b, s_d = problem.slots(r)
        d = x[s_d] if problem.offset else np.zeros(problem.m)
        xi = x[s_x0].copy()
        sim = [xi]
        for t in range(V.shape[0]):
            xi = mdl.Ad @ xi + mdl.Bd @ (V[t] - mdl.u_star + d)
            sim.append(xi)
        out.append(np.array(sim) @ problem.C.T + x[s_b])
    return out


def _segment_length(mdl: _Discrete, problem: _Problem) -> int:
    """Samples per segment of the first fit: one period of the file's slowest oscillatory
    mode, and at least ``SEGMENT_MIN_SHARE`` measured values per unknown of a segment."""
    periods = [2 * math.pi / abs(np.angle(z)) for z in np.linalg.eigvals(mdl.Ad)
               if z.imag > 0]
    cycle = int(math.ceil(max(periods))) if periods else 0
    per_segment = problem.per_run + problem.npar
    need = int(math.ceil(SEGMENT_MIN_SHARE * per_segment / max(problem.C.shape[0], 1)))
    return max(cycle, need, 4)


def _initial_state(Y: np.ndarray, C: np.ndarray, n: int, dt: float) -> np.ndarray:
    """A start for a run's initial state: positions at the endpoint (the measured ones are
    the origins), velocities from the first difference."""
    x0 = np.zeros(n)
    if Y.shape[0] > 1:
        x0[1::2] = np.linalg.lstsq(C[:, 0::2], (Y[1] - Y[0]) / dt, rcond=None)[0]
    return x0


def _per_output(problem: _Problem, res: np.ndarray) -> np.ndarray:
    r = problem.C.shape[0]
    R = res.reshape(-1, r)
    W = np.concatenate([W for _, _, W in problem.runs])
    cnt = np.maximum(np.count_nonzero(W, axis=0), 1)
    return np.sqrt(np.sum(R * R, axis=0) / cnt)


def _parameter_information_inverse(J: np.ndarray, free: Sequence[str], k: int,
                                   source: str) -> np.ndarray:
    """``(J_p^T P J_p)^-1``: the parameters' block of ``(J^T J)^-1`` with the nuisance
    unknowns (initial states, origins, offsets; among themselves possibly redundant, as a
    rigid-body shift of the initial state is an origin shift) projected out. A parameter
    the log cannot determine is named: the parameters with the largest share of the
    weakest direction of the column-scaled, projected Jacobian."""
    cs = np.linalg.norm(J, axis=0)
    if np.any(cs[:k] == 0):
        dead = [free[i] for i in np.flatnonzero(cs[:k] == 0)]
        raise IdentificationError(f"{source}: the log cannot determine parameter(s) "
                                  f"{', '.join(dead)}: the fit does not depend on them")
    P = J[:, :k] / cs[:k]
    N = J[:, k:] / np.where(cs[k:] > 0, cs[k:], 1.0)
    if N.shape[1]:
        U, sv_n, _ = np.linalg.svd(N, full_matrices=False)
        U = U[:, sv_n > RANK_RCOND * max(sv_n.max(), 1e-300)]
        P = P - U @ (U.T @ P)
    _, sv, vt = np.linalg.svd(P, full_matrices=False)
    if sv[-1] <= RANK_RCOND * sv[0]:
        v = np.abs(vt[-1])
        names = [free[i] for i in np.argsort(-v) if v[i] > 0.1 * v.max()]
        raise IdentificationError(
            f"{source}: the log cannot determine parameter(s) {', '.join(names)} separately "
            f"(rank-deficient Jacobian: singular value ratio {sv[-1] / sv[0]:.2g}); fix "
            "one of them at the file's value (drop it from --free) or record a run that "
            "excites it"
        )
    inv_scaled = (vt.T / sv**2) @ vt
    return inv_scaled / np.outer(cs[:k], cs[:k])


def _counts_model(problem, Ad, Bd, x, C, ys, us, q_star, u_star, d, bb, in_order, name,
                  mech) -> DiscreteModel:
    """The fitted model in the log's coordinates (positions and differences, log units):
    least squares of that form on its own noise-free response to the logged inputs."""
    m = problem.m
    runs = []
    for r, (_, V, _) in enumerate(problem.runs):
        s_x0, s_b, s_d = problem.slots(r)
        xi = x[s_x0].copy()
        d_r = x[s_d] if problem.offset else np.zeros(m)
        P = [C @ xi]
        for t in range(V.shape[0]):
            xi = Ad @ xi + Bd @ (V[t] - u_star + d_r)
            P.append(C @ xi)
        P = (np.array(P) + x[s_b] + C @ q_star) / ys
        U = np.empty((V.shape[0], m))
        U[:, in_order] = V / us  # the logged inputs (the offset is the plant's, not logged)
        runs.append((P, U))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        fit = identify(runs, positions=list(d.states[: d.npos]), inputs=list(d.inputs),
                       dt=d.dt, name=name)
    meta = dict(fit.model.meta)
    meta["source"] = d.source
    meta["greybox"] = {"model_file": str(mech.source),
                       "form": "least squares in the log's coordinates of the fitted "
                               "model's noise-free response to the logged inputs"}
    if bb.model.meta.get("umax") is not None:
        meta["umax"] = bb.model.meta["umax"]
    for key in ("target", "units", "dac_limit"):  # the log's, as the black-box fit keeps them
        if key in bb.model.meta:
            meta[key] = bb.model.meta[key]
    return fit.model.replace(meta=meta)


def _blackbox_output_error(bb: IdentificationResult, problem: _Problem, out_cols, d
                           ) -> np.ndarray:
    pairs = bb.free_run()
    r = len(out_cols)
    err = np.zeros(r)
    cnt = 0
    for data, sim in pairs:
        diff = (sim - data)[:, :r]
        err += np.sum(diff * diff, axis=0)
        cnt += diff.shape[0]
    with np.errstate(invalid="ignore", over="ignore"):
        return np.sqrt(err / max(cnt, 1))


def _load(model: Any, options: Mapping[str, str] | None) -> MechanicalModel:
    if isinstance(model, MechanicalModel):
        if options:
            raise TypeError("options apply to a model file, not to a MechanicalModel")
        return model
    path = Path(model)
    if not path.exists():
        from ._library import library_path

        if path.suffix == ".toml" or os.sep in str(model):
            raise ModelFileError("no such file", path=str(model))
        path = library_path(str(model))
    if path.suffix != ".toml":
        raise ModelFileError("a grey-box fit needs an energy-model file (.toml)",
                             path=str(path))
    return load_energy_model(path, options=options)


def _free_names(free: Sequence[str] | str, mech: MechanicalModel) -> list[str]:
    names = [f.strip() for f in free.split(",")] if isinstance(free, str) else [
        str(f).strip() for f in free]
    names = [nm for nm in names if nm]
    if not names:
        raise IdentificationError("free must name at least one parameter of the model file")
    dup = sorted({nm for nm in names if names.count(nm) > 1})
    if dup:
        raise IdentificationError(f"free names parameter(s) {', '.join(dup)} twice")
    unknown = [nm for nm in names if nm not in mech.parameters]
    if unknown:
        known = ", ".join(mech.parameters) or "none"
        raise IdentificationError(
            f"{mech.source}: no parameter named {', '.join(unknown)} to free (parameters: "
            f"{known})"
        )
    return names


def _scales(scale: Mapping[str, float] | None, columns: Sequence[str], source: str
            ) -> dict[str, float]:
    out = {c: 1.0 for c in columns}
    for key, value in (scale or {}).items():
        if key not in out:
            raise IdentificationError(f"{source}: scale names column '{key}', which is not a "
                                      f"position or input column (columns: "
                                      f"{', '.join(columns)})")
        try:
            v = float(value)
        except (TypeError, ValueError):
            v = math.nan
        if not math.isfinite(v) or v == 0:
            raise IdentificationError(f"{source}: scale of column '{key}' must be a finite "
                                      f"nonzero factor, got {value!r}")
        out[key] = v
    return out
