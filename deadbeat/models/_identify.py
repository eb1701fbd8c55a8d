"""Identification from test runs: the paper's least squares (eq. 3), done stably and robustly.

The paper fits ``[A B] = X1 [X0; U]^+`` to the samples of one test run. Here:

* the data (``_identify_data``): column names and sample time from the log's
  metadata; the inputs clipped at the actuator limit when one is known (the
  log's ``umax``: the plant received the limit, not the logged command); states
  are the measured positions plus their differences ``p(k) - p(k-1)`` (the
  experiment's ``x3 = x1(k) - x1(k-1)``), or every state as a column; any number
  of runs stacked without pairing samples across a run boundary;
* the fit (``_identify_lsq``): column-scaled stacked data, the Gram/Cholesky
  fast path or one Householder QR; the difference rows of ``[A B]`` exact by
  construction (``row(p_diff) = row(p) - e_p``); the covariance of the fit;
* bad data are named: too short, not finite (with the row numbers), constant
  columns, and the input that a feedback law drove throughout (the paper's
  excitation failure, with its remedy);
* a robust mode (``_identify_robust``) finds spurious samples from a
  high-breakdown start, reports them by row and column, and repairs them;
* the rigid-body eigenvalue at +1 can be imposed exactly (``A v = v``);
* every result says where the model is not physical or not supported by the
  data (``_identify_checks``), as sentences in ``warnings``.
"""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg

from .. import _linear
from ..errors import IdentificationError
from ._identify_checks import (
    IdentificationWarning,
    ModeEstimate,
    eigen_sensitivity,
    excitation_warnings,
    mode_estimates,
    physical_warnings,
)
from ._identify_data import _Data, _prepare, _repaired, _row_list
from ._identify_lsq import (
    _assemble,
    _derive_eigenvector,
    _excitation,
    _Fit,
    _qr_fit,
    _Regression,
    _sorted_eigs,
    _stack,
    _theta_covariance,
    _unit_eigen_fit,
)
from ._identify_robust import robust_fit
from ._types import DiscreteModel

__all__ = ["IdentificationResult", "SpuriousSample", "identify"]

#: An input whose variation is explained by an affine function of the states
#: (``u = G x + c``) to within this fraction of its own variation carries no
#: information of its own: the regressor is then rank deficient up to the
#: measurement noise. A quantized PD law that ran throughout leaves ~3e-4 on the
#: paper's run; six override steps out of forty leave ~0.7. 1% separates them
#: with a wide margin on both sides. (Above it, whether the rest is enough is judged
#: by what the fit resolves: ``EXCITATION_RSE_WARN``.)
EXCITATION_TOL = 1e-2

#: Above this condition number (of the column-scaled regressor) the estimate is
#: dominated by noise in some direction; identification warns. 1/sqrt(eps):
#: half the digits of double precision are gone.
CONDITION_WARN = 1.0 / np.sqrt(np.finfo(float).eps)

_REMEDY = (
    "override the controller with an input unrelated to the state for a few steps of the test "
    "run (for example the paper's +448 counts for 6 steps: deadbeat.models.step_override, or "
    "a PRBS: deadbeat.models.prbs)"
)


@dataclass(frozen=True)
class SpuriousSample:
    """A sample the robust mode found wrong: data ``row``, ``column`` and the estimated
    ``error`` (how far the logged value is off, in the column's units)."""

    row: int
    column: str
    error: float


@dataclass(frozen=True, eq=False)
class IdentificationResult:
    """A model identified from test runs, with the numbers that say how far to trust it.

    Attributes
    ----------
    model : DiscreteModel
        The identified ``x(k+1) = A x(k) + B u(k)``. With differenced states
        the state is ``[positions, their differences]`` (``motor``, ...,
        ``motor_diff``, ...). ``meta`` records the source, the coordinates,
        the target, the state definition, the actuator limit (``umax``) and
        these diagnostics.
    residual_rms : (n,) ndarray
        One-step prediction residual, RMS per state, in data units.
    rank : int
        Numerical rank of the column-scaled regressor ``[x(k) u(k)]``
        (full rank is ``n + m``).
    condition : float
        Its condition number (column-scaled: each column divided by its RMS).
    condition_unscaled : float
        The condition number of the raw regressor, for comparison.
    singular_values : (n + m,) ndarray
        Singular values of the column-scaled regressor.
    column_scale : (n + m,) ndarray
        The RMS of each regressor column (the scaling used).
    excitation : (m,) ndarray
        Per input, the fraction of its variation that no affine function of
        the states (and the other inputs) explains; below
        ``EXCITATION_TOL`` identification refuses.
    input_rse : (m,) ndarray
        Per input, the relative standard error of its column of ``B`` (how well
        the data resolve the input's own effect); above
        ``EXCITATION_RSE_WARN`` a warning says the run is not exciting enough.
    outliers : tuple of int
        Data-row numbers of the samples found spurious by the robust mode
        (empty otherwise).
    spurious : tuple of SpuriousSample
        The same, per sample: row, column and estimated error. The fit uses
        every equation, with these samples repaired.
    eigenvalues : (n,) complex ndarray
        Eigenvalues of ``A``, largest modulus first (with ``unit_eigenvalue``
        the imposed 1 is deflated exactly).
    modes : tuple of ModeEstimate
        The oscillatory modes (complex pairs), shortest period first, each with
        the standard errors of its period and damping ratio.
    warnings : tuple of str
        Sentences: where the model is not physical or the data do not support
        it (an unstable eigenvalue beyond its uncertainty, a complex pair where
        the rigid-body eigenvalue should be, a mode outside the sampled band,
        an input not excited enough, samples repeated while moving, a badly
        conditioned regressor).
    covariance : ndarray
        Covariance of the fitted coefficients ``theta`` (the fitted rows of
        ``[A B]``: ``Y = Z theta``), stacked column by column of ``theta``.
    clipped : int
        Input samples clipped at the actuator limit ``umax`` before the fit.
    umax : (m,) ndarray or None
        That limit (from the log's ``umax`` or the argument), or None.
    duplicates : tuple of int
        Rows that repeat the row before exactly while the plant moved.
    late : tuple of int
        Rows the log marks late (its ``late`` column): left out, their runs split there.
    offset : (n,) ndarray or None
        With ``offset``: the fitted constant term ``c`` of every equation.
    fit : (n,) ndarray
        Per state, the free run's normalized RMS error against the data (0
        is perfect), as in the paper's Figs. 4-7; computed on first use
        (:meth:`free_run` gives the trajectories).
    samples : int
        Number of equations (transitions ``k -> k+1``) the fit used.
    runs : int
        Number of runs.
    target : (n,) ndarray or None
        The aim point subtracted before identifying (error coordinates), or
        None (absolute coordinates: apply ``u = G (x - x_target)``).
    unconstrained : DiscreteModel or None
        With ``unit_eigenvalue``: the plain fit, for comparison.
    unconstrained_residual_rms : (n,) ndarray or None
        Its one-step residual.
    eigenvector : (n,) ndarray or None
        With ``unit_eigenvalue``: the ``v`` of ``A v = v``.
    """

    model: DiscreteModel
    residual_rms: np.ndarray
    rank: int
    condition: float
    condition_unscaled: float
    singular_values: np.ndarray
    column_scale: np.ndarray
    excitation: np.ndarray
    outliers: tuple[int, ...]
    eigenvalues: np.ndarray
    samples: int
    runs: int
    target: np.ndarray | None = None
    unconstrained: DiscreteModel | None = None
    unconstrained_residual_rms: np.ndarray | None = None
    eigenvector: np.ndarray | None = None
    spurious: tuple[SpuriousSample, ...] = ()
    input_rse: np.ndarray = field(default_factory=lambda: np.zeros(0))
    modes: tuple[ModeEstimate, ...] = ()
    warnings: tuple[str, ...] = ()
    covariance: np.ndarray | None = field(default=None, repr=False)
    clipped: int = 0
    umax: np.ndarray | None = None
    duplicates: tuple[int, ...] = ()
    late: tuple[int, ...] = ()
    offset: np.ndarray | None = None
    _data: _Data | None = field(default=None, repr=False)
    _repairs: tuple = field(default=(), repr=False)

    @functools.cached_property
    def _fitted_data(self) -> _Data | None:
        """The runs as fitted: the spurious samples repaired."""
        if self._data is None or not self._repairs:
            return self._data
        return _repaired(self._data, self._repairs)

    @property
    def A(self) -> np.ndarray:
        """The identified ``A``."""
        return self.model.A

    @property
    def B(self) -> np.ndarray:
        """The identified ``B``."""
        return self.model.B

    def free_run(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per run: ``(data, simulated)`` states, the model run free from the run's first state
        (the second sample with differenced states) under the logged inputs (Figs. 4-7),
        with the fitted ``offset`` if any. The data are as fitted: inputs clipped at
        ``umax``, spurious samples repaired."""
        out = []
        model = self.model
        if self.offset is not None:  # the constant term as an input held at 1
            model = model.replace(B=np.c_[model.B, self.offset], inputs=(
                *model.inputs, "offset"))
        data = self._fitted_data
        for run in data.runs if data is not None else ():
            if run.X.shape[0] < 1:
                continue
            U = run.U[:-1]
            if self.offset is not None:
                U = np.c_[U, np.ones(U.shape[0])]
            with np.errstate(over="ignore", invalid="ignore"):  # an unstable model diverges
                # fast for long logs: the modal recursion where it is well conditioned
                sim = _linear.simulate(model.A, model.B, run.X[0], U)
            out.append((run.X, sim))
        return out

    @functools.cached_property
    def fit(self) -> np.ndarray:
        """Per state: normalized RMS error of the free run against the data,
        ``rms(sim - data) / rms(data - mean(data))`` over all runs (0 is a perfect free
        run, 1 is no better than the mean; inf where the free run diverges, as an
        unstable model's does over a long log). Computed on first use."""
        pairs = self.free_run()
        data = np.concatenate([d for d, _ in pairs])
        sim = np.concatenate([s for _, s in pairs])
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            err = np.sqrt(np.mean((sim - data) ** 2, axis=0))
            spread = np.sqrt(np.mean((data - data.mean(axis=0)) ** 2, axis=0))
            fit = err / np.where(spread > 0, spread, 1.0)
        return np.where(np.isfinite(fit) & (spread > 0), fit, np.inf)

    def summary(self) -> dict[str, Any]:
        """The numbers a report shows (JSON-ready apart from numpy arrays)."""
        out = {
            "states": list(self.model.states),
            "inputs": list(self.model.inputs),
            "dt": self.model.dt,
            "A": self.A,
            "B": self.B,
            "residual_rms": self.residual_rms,
            "rank": self.rank,
            "condition": self.condition,
            "condition_unscaled": self.condition_unscaled,
            "singular_values": self.singular_values,
            "excitation": self.excitation,
            "input_rse": self.input_rse,
            "outliers": list(self.outliers),
            "spurious": [{"row": c.row, "column": c.column, "error": c.error}
                         for c in self.spurious],
            "eigenvalues": self.eigenvalues,
            "modes": [mode.as_dict() for mode in self.modes],
            "warnings": list(self.warnings),
            "fit": self.fit,
            "samples": self.samples,
            "runs": self.runs,
            "umax": None if self.umax is None else self.umax.tolist(),
            "clipped_inputs": self.clipped,
            "duplicated_rows": list(self.duplicates),
            "late_rows": list(self.late),
            "offset": None if self.offset is None else self.offset.tolist(),
            "target": self.target,
            "coordinates": "error" if self.target is not None else "absolute",
        }
        if self.unconstrained is not None:
            out["eigenvector"] = self.eigenvector
            out["unconstrained"] = {
                "A": self.unconstrained.A,
                "B": self.unconstrained.B,
                "residual_rms": self.unconstrained_residual_rms,
                "eigenvalues": self.unconstrained.eigenvalues(),
            }
        return out


def identify(
    data: Any,
    *,
    inputs: Sequence[str] | str | None = None,
    positions: Sequence[str] | str | None = None,
    states: Sequence[str] | str | None = None,
    dt: float | None = None,
    run_column: str | None = None,
    target: Any = None,
    robust: bool = False,
    unit_eigenvalue: bool | Sequence[float] = False,
    umax: float | Sequence[float] | None = None,
    offset: bool | None = None,
    name: str | None = None,
) -> IdentificationResult:
    """Identify ``x(k+1) = A x(k) + B u(k)`` from test runs by least squares (paper eq. 3).

    Parameters
    ----------
    data : TestLog, path, (X, U) or list of (X, U)
        A log (``docs/log-format.md``) or its file; or arrays: ``X`` (T, n)
        samples of the state (or of the positions, see ``positions``) and ``U``
        (T or T-1, m) inputs, ``U[k]`` held from sample ``k`` to ``k + 1``; a
        list of such pairs is several runs, and row numbers then count the
        rows of all runs one after the other.
    inputs : sequence of str, optional
        Input columns (default: the log's ``inputs``; for arrays, names).
    positions : sequence of str, optional
        Position columns: the states are these and their differences
        ``p(k) - p(k-1)``, the first sample of each run is dropped (it has no
        difference), and the difference rows of ``[A B]`` are exactly
        ``row(p) - e_p`` (they are that in exact arithmetic from such data).
    states : sequence of str, optional
        Or: every state measured, one column each.
    dt : float, optional
        Sample time (default: the log's ``dt``).
    run_column : str, optional
        Column that numbers the runs in one log (default: the log's
        ``run_column``); no equation pairs samples of two runs.
    target : array_like or "log", optional
        Aim point to subtract before identifying (error coordinates: then
        apply ``u = G x``). One number per position (differences aim at 0) or
        per state; ``"log"`` takes the log's ``target``. Default: absolute
        coordinates (then apply ``u = G (x - x_target)``); the log's target is
        kept in ``model.meta['target']``. The paper found both ways equivalent
        in practice; they differ by ``(A - I) x_target`` unless ``A`` has the
        eigenvalue 1 in the target's direction.
    robust : bool, optional
        Find spurious samples (``_identify_robust``): from a high-breakdown
        start (least trimmed squares from random elemental subsets with
        concentration steps), the equations left with residuals beyond
        ``SPURIOUS_Z`` robust standard deviations are explained by the fewest
        samples whose error patterns match them (a wrong position spoils the
        three equations that use it in a known way, a wrong input one); those
        samples are repaired (their errors estimated jointly with ``[A B]``)
        and the test repeated until the set no longer changes. Rows in
        ``outliers``, the samples and their errors in ``spurious``. Clean
        data give exactly the plain fit.
    unit_eigenvalue : bool or array_like, optional
        Impose ``A v = v`` exactly: ``True`` derives ``v`` from the plain fit
        (the direction that ``A - I`` shrinks most; with differenced states
        constant positions, zero differences), an array gives ``v``. The
        plain fit is reported as ``unconstrained``.
    umax : float or sequence of float, optional
        The actuator limit, one number or one per input (default: the log's
        ``umax``): the logged inputs are clipped at ``+-umax`` before the fit,
        since a plant whose torque saturates received the limit, not the
        command. ``math.inf`` clips nothing.
    offset : bool, optional
        Fit a constant term in every equation, ``x(k+1) = A x(k) + B u(k) + c``
        (reported as ``offset``, not part of the model): Coulomb friction in a
        one-directional run, or a belt stretched when the counters were zeroed,
        acts as one. Default: the log's ``offset`` (a designed one-directional
        run sets it), else no offset.
    name : str, optional
        Name of the model (default ``"identified"``).

    Returns
    -------
    IdentificationResult

    Raises
    ------
    IdentificationError
        Columns not named or unknown, no sample time, not finite values (the
        row numbers), too few samples for ``n + m`` unknowns, a constant
        column, an input that a feedback law drove throughout (with the
        remedy: override the controller for a few steps), states that are
        linearly dependent over the data, a bad ``target``, ``umax`` or
        eigenvector, or (robust mode) data of which no linear model fits
        enough samples.

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat.models import DiscreteModel, identify, prbs
    >>> true = DiscreteModel([[1.0, 0.1], [-0.2, 0.9]], [[0.0], [0.1]], 0.1)
    >>> U = prbs(50, amplitude=1.0).values
    >>> X = true.simulate([0.0, 0.0], U)
    >>> res = identify((X, U), dt=0.1)
    >>> bool(np.allclose(res.A, true.A)), res.rank, res.warnings
    (True, 3, ())
    """
    d = _prepare(data, inputs=inputs, positions=positions, states=states, dt=dt,
                 run_column=run_column, target=target, umax=umax)
    n, m = len(d.states), len(d.inputs)
    if offset is None:
        offset = d.meta.get("offset", False)
        if not isinstance(offset, bool):
            raise IdentificationError(f"{d.source}: field 'offset' of the log's metadata: "
                                      f"expected true or false, got {offset!r}")
    reg = _stack(d, offset)
    fit, R01 = _qr_fit(reg)

    sv = np.linalg.svd(fit.R, compute_uv=False)
    N, p = reg.Z.shape
    rank_tol = sv[0] * max(N, p) * np.finfo(float).eps
    rank = int(np.count_nonzero(sv > rank_tol))
    condition = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")

    excitation = _excitation(R01, n, m)
    poor = np.flatnonzero(excitation < EXCITATION_TOL)
    if poor.size:
        which = ", ".join(f"'{d.inputs[j]}' ({100 * excitation[j]:.2g}% of its variation left)"
                          for j in poor)
        raise IdentificationError(
            f"{d.source}: not enough excitation: input {which} is (nearly) an affine function of "
            "the states over the whole run, as when a feedback controller (PD) drove it "
            "throughout; the data then give only A + B G, not A and B. Remedy: " + _REMEDY
        )
    if rank < p:
        raise IdentificationError(
            f"{d.source}: the regressor [x u{' 1' if offset else ''}] has rank {rank} < {p} "
            f"(n + m{' + 1' if offset else ''}): the states are "
            f"linearly dependent over the data (singular values {np.array2string(sv, precision=3)}"
            "); excite every mode in the test run (a longer run, an override input such as a "
            "PRBS) or remove a redundant state column"
        )
    notes: list[str] = []
    if condition > CONDITION_WARN:
        notes.append(
            f"the column-scaled regressor has condition number {condition:.3g}: some "
            "combination of states and inputs is barely excited, and its part of the estimate "
            "is mostly noise"
        )
    sv_raw = np.linalg.svd(fit.R * reg.scale, compute_uv=False)
    condition_unscaled = float(sv_raw[0] / sv_raw[-1]) if sv_raw[-1] > 0 else float("inf")

    spurious: list[SpuriousSample] = []
    fitted_reg, fitted_data = reg, d
    cells: tuple = ()
    if robust:
        outcome = robust_fit(d, reg)
        cells = outcome.cells
        if cells:
            fitted_reg = outcome.repaired
            fitted_data = None  # the runs repaired when first asked for (free_run)
            fit, _ = _qr_fit(fitted_reg)
        names = d.states[: d.npos] if d.npos else d.states
        for row, kind, col, delta in cells:
            column = names[col] if kind == "state" else d.inputs[col]
            spurious.append(SpuriousSample(row, column, delta))
    outliers = sorted({s.row for s in spurious})

    samples = fit.N
    dof = samples - p - len(cells)
    theta, rss = fit.theta, fit.rss
    cov = _theta_covariance(fit, fitted_reg, dof)
    unconstrained = None
    unconstrained_rms = None
    v_used = None
    A, B = _assemble(theta, d.npos, n, m)

    def rms_all(rss_q: np.ndarray) -> np.ndarray:
        r = np.sqrt(rss_q / samples)
        return np.r_[r, r] if d.npos else r  # a difference row's residual is its position's

    base_meta = _model_meta(d, robust, outliers, samples, name)
    if unit_eigenvalue is not False and unit_eigenvalue is not None:
        if unit_eigenvalue is True:
            v = _derive_eigenvector(A, d.npos)
        else:
            v = np.asarray(unit_eigenvalue, dtype=float).reshape(-1)
            if v.size != n or not np.all(np.isfinite(v)) or not np.any(v):
                raise IdentificationError(
                    f"eigenvector v of A v = v (unit_eigenvalue, --eigenvector): expected "
                    f"{n} finite numbers, not all 0, got {v.tolist()}"
                )
            if d.npos and np.any(v[d.npos:] != 0):
                raise IdentificationError(
                    "eigenvector v of A v = v (unit_eigenvalue, --eigenvector): with "
                    "differenced states an eigenvector of eigenvalue 1 has constant positions, "
                    f"so its difference entries must be 0, got {v.tolist()}"
                )
            v = v / np.linalg.norm(v)
        unconstrained = DiscreteModel(A, B, d.dt, d.states, d.inputs,
                                      {**base_meta, "name": (name or "identified") +
                                       " (unconstrained)"})
        unconstrained_rms = rms_all(rss)
        theta, rss = _unit_eigen_fit(fit, fitted_reg, v[:n], d.npos, n)
        cov = _constrained_covariance(cov, fit, fitted_reg, v[:n], theta.shape[1])
        A, B = _assemble(theta, d.npos, n, m)
        v_used = v

    residual_rms = rms_all(rss)
    c_fit = None
    if offset:
        c_fit = np.r_[theta[n + m], theta[n + m]] if d.npos else theta[n + m].copy()
    dA = _coefficient_derivatives(p, theta.shape[1], d.npos, n)
    lam, grad = eigen_sensitivity(A, dA)
    modes = mode_estimates(A, d.dt, grad, cov, lam)
    rse = _input_rse(theta, cov, n, m)
    record = max(run.raw.shape[0] for run in d.runs) * d.dt
    notes += physical_warnings(lam, grad, cov, dt=d.dt, record=record,
                               rigid_body=d.npos > 0 or v_used is not None,
                               imposed_one=v_used is not None)
    notes += excitation_warnings(d.inputs, rse, excitation)
    if d.late:
        notes.append(
            f"data row(s) {_row_list(d.late)} were sampled late (the log's 'late' column: the "
            "host missed the rig's tick, so the command before was held longer than one "
            "period): left out, their runs split there"
        )
    if d.duplicates:
        notes.append(
            f"data row(s) {_row_list(d.duplicates)} repeat the row before them exactly (every "
            "column used) while the plant was moving: samples logged twice? Their transitions "
            "say the plant stood still for one sample; check the logger"
        )
    notes = [f"{d.source}: {s}" for s in notes]
    for sentence in notes:
        warnings.warn(sentence, IdentificationWarning, stacklevel=2)

    meta = dict(base_meta)
    meta["identification"] = {
        **meta["identification"],
        "residual_rms": residual_rms.tolist(),
        "rank": rank,
        "condition": condition,
        "unit_eigenvector": None if v_used is None else v_used.tolist(),
        "clipped_inputs": d.clipped,
        "warnings": list(notes),
        "offset": None if c_fit is None else c_fit.tolist(),
    }
    model = DiscreteModel(A, B, d.dt, d.states, d.inputs, meta)
    return IdentificationResult(
        model=model,
        residual_rms=residual_rms,
        rank=rank,
        condition=condition,
        condition_unscaled=condition_unscaled,
        singular_values=sv,
        column_scale=reg.scale.copy(),
        excitation=excitation,
        outliers=tuple(int(r) for r in outliers),
        eigenvalues=_sorted_eigs(A, v_used),
        samples=samples,
        runs=len(d.runs),
        target=d.target,
        unconstrained=unconstrained,
        unconstrained_residual_rms=unconstrained_rms,
        eigenvector=v_used,
        spurious=tuple(spurious),
        input_rse=rse,
        modes=modes,
        warnings=tuple(notes),
        covariance=cov,
        clipped=d.clipped,
        umax=d.umax,
        duplicates=d.duplicates,
        late=d.late,
        offset=c_fit,
        _data=fitted_data if fitted_data is not None or not cells else d,
        _repairs=tuple(cells),
    )


def _coefficient_derivatives(p: int, q: int, npos: int, n: int) -> np.ndarray:
    """``dA / dtheta_k`` for every fitted coefficient, in the covariance's order (column
    ``j`` of ``theta``, then its row ``c``): a position row's coefficient moves the
    position row and its difference row alike."""
    dA = np.zeros((p * q, n, n))
    for j in range(q):
        for c in range(min(p, n)):
            k = j * p + c
            dA[k, j, c] = 1.0
            if npos:
                dA[k, npos + j, c] = 1.0
    return dA


def _constrained_covariance(cov: np.ndarray, fit: _Fit, reg: _Regression, v: np.ndarray,
                            q: int) -> np.ndarray:
    """The covariance after imposing ``A v = v``: the constrained estimate is the linear map
    ``eta_c = (I - R^-1 w c_s^T / |w|^2) eta_u`` of the unconstrained one (scaled units,
    see ``_unit_eigen_fit``), the same for every fitted row."""
    p = reg.Z.shape[1]
    c = np.zeros(p)
    c[: v.size] = v
    cs = c / reg.scale
    w = scipy.linalg.solve_triangular(fit.R, cs, trans="T")
    corr = scipy.linalg.solve_triangular(fit.R, w)
    P = np.eye(p) - np.outer(corr, cs) / float(w @ w)
    T = P * reg.scale[None, :] / reg.scale[:, None]  # theta = eta * ys / scale
    big = np.kron(np.eye(q), T)
    return big @ cov @ big.T


def _input_rse(theta: np.ndarray, cov: np.ndarray, n: int, m: int) -> np.ndarray:
    """Per input: ``|se(B_j)| / |B_j|`` over the fitted rows."""
    p, q = theta.shape
    out = np.empty(m)
    var = np.diag(cov).reshape(q, p)  # [fitted row, coefficient]
    for j in range(m):
        size = float(np.linalg.norm(theta[n + j]))
        spread = math.sqrt(float(np.sum(var[:, n + j])))
        out[j] = spread / size if size > 0 else math.inf
    return out


def _model_meta(d: _Data, robust: bool, outliers: list[int], samples: int,
                name: str | None) -> dict[str, Any]:
    meta: dict[str, Any] = {"name": name or "identified"}
    meta["source"] = d.source
    if d.npos:
        pos = d.states[: d.npos]
        meta["state_definition"] = ", ".join(f"{p}_diff = {p}(k) - {p}(k-1)" for p in pos)
        meta["differences"] = {f"{p}_diff": p for p in pos}
    if d.target is not None:
        meta["coordinates"] = "error"
        meta["target"] = d.target.tolist()
    else:
        meta["coordinates"] = "absolute"
        if "target" in d.meta:
            meta["target"] = d.meta["target"]
    if d.umax is not None:
        meta["umax"] = d.umax.tolist()
    meta["identification"] = {
        "method": "least squares, Householder QR of the column-scaled regressor"
                  + ("; robust: LTS start, spurious samples repaired" if robust else ""),
        "runs": len(d.runs),
        "samples": samples,
        "robust": robust,
        "outliers": list(outliers),
    }
    if isinstance(d.meta.get("units"), Mapping):
        meta["units"] = d.meta["units"]
    limit = None if d.umax is not None else _log_input_limit(d.meta)
    if limit is not None:  # the rig's command limit, so that --umax need not be given again
        meta["dac_limit"] = limit
    return meta


def _log_input_limit(log_meta: Mapping[str, Any]) -> float | list[float] | None:
    """The command limit a log records without clipping at it: ``dac_limit``, or its rig's
    DAC range (a log's ``umax`` is the actuator limit, kept as the model's ``umax``).

    A rig's DAC spans ``dac_min .. dac_max`` (-2048 .. 2047 for 12 bits): the
    limit is the smaller magnitude, so that ``|u| <= limit`` is always sendable.
    """
    value = log_meta.get("dac_limit")
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0:
        return float(value)
    if isinstance(value, list) and value and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in value):
        return [float(v) for v in value]
    rig = log_meta.get("rig")
    if isinstance(rig, Mapping):
        lo, hi = rig.get("dac_min"), rig.get("dac_max")
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (lo, hi)) \
                and lo < 0 < hi:
            return float(min(-lo, hi))
    return None

