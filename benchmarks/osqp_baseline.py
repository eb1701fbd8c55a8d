"""The saturating controller as it was before issue 12: the benchmarks' named baseline.

Until the structured solver (``deadbeat.synthesis.SaturatingDual``) replaced it,
every minimum-time step of ``SaturatingController`` solved one QP of fixed
structure per horizon tried (321 variables and 833 rows on ``experiment``) with
OSQP, warm-started from the previous plan shifted by one sample, and the C export
generated that QP with OSQP's code generator (embedded mode 2) next to a
transcription of the controller's logic. Both are kept here, verbatim but for
their names, so that ``benchmarks/saturating.py`` and ``benchmarks/export_c.py``
measure the new path against the old one in the same process:

- :class:`OsqpSaturatingController` (and :class:`SaturatingQP`), the old Python
  controller; the gains, modes and terminal law are the package's own;
- :func:`write_osqp_export`, the old generated C (controller, plant step and
  OSQP's sources in ``osqp/``), built by :func:`build_osqp_example`.

Not part of the package: nothing in ``deadbeat`` imports it.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from string import Template

import numpy as np
import scipy.sparse as sp

from deadbeat.errors import ModelError
from deadbeat.synthesis._controller import saturate
from deadbeat.synthesis._saturating import (
    BOUND_RTOL,
    DEFAULT_UNCERTAINTY,
    MIN_MAX_HORIZON,
    MODES,
    ROBUST_HORIZON_FACTOR,
    _horizon,
    _umax,
    _uncertainty,
    minimum_norm_gain,
    robust_terminal_gain,
)

__all__ = ["OsqpSaturatingController", "SaturatingQP", "write_osqp_export",
           "build_osqp_example", "OSQP_WARNING_FLAGS"]

#: A horizon is feasible when the QP's terminal slack (the largest terminal error, in scaled
#: state units, see ``SaturatingQP.x_scale``) is below this. It is 100x the solver's absolute
#: tolerance so that solver noise never reads as infeasible; in counts on ``experiment`` it is
#: about 1e-3 of a count.
FEASIBILITY_TOL = 1e-4

#: Weight of the terminal slack (scaled units) against the input energy ``sum (u/umax)^2``.
#: An exact penalty: it exceeds the terminal constraint's multiplier for every horizon that
#: is not at the very edge of reachability, so a reachable target gives zero slack.
SLACK_WEIGHT = 1e3

#: OSQP settings (tolerances in the scaled units of :class:`SaturatingQP`).
OSQP_SETTINGS = {
    "eps_abs": 1e-5,
    "eps_rel": 1e-5,
    "eps_prim_inf": 1e-7,
    "eps_dual_inf": 1e-7,
    "max_iter": 4000,
    "polishing": True,
    "warm_starting": True,
    "verbose": False,
}

#: OSQP iterations between two tries of an infeasibility certificate (the solve continues,
#: warm, up to ``max_iter`` in all). Feasible warm-started steps need about 25.
PROBE_ITERATIONS = 200

#: The terminal law's predicted path is followed until its scaled error is below this
#: fraction of the starting one (a stable linear law converges geometrically).
PATH_DECAY = 1e-6

#: Relative margin of an infeasibility certificate over rounding of the sums it compares.
CERTIFICATE_RTOL = 1e-9



@dataclass(frozen=True, eq=False)
class SaturatingQP:
    """The fixed-structure QP of one controller step (what code generation needs).

    In scaled units ``v = u / umax`` and ``w = x / x_scale``, with horizon
    ``H = max_horizon`` and the decision vector
    ``z = [v(0) .. v(H-1), w(1) .. w(H), s]`` (``H m + H n + 1`` entries)::

        minimize    1/2 z' P z + q' z  =  1/2 sum |v(k)|^2 + SLACK_WEIGHT s
        subject to  l <= Acon z <= u

    Constraint rows, in order:

    - ``H n`` dynamics rows ``w(k+1) - As w(k) - Bs v(k) = 0`` with
      ``w(0) = e / x_scale`` moved to the right-hand side of the first block
      (``l = u = As e / x_scale`` there, zero elsewhere);
    - ``H m`` input rows ``v(k)``: bounds ``[-1, 1]`` for ``k < N``, ``[0, 0]``
      for ``k >= N`` (this is how the horizon ``N`` enters);
    - ``H n`` rows ``w(k) - s <= 0`` and ``H n`` rows ``w(k) + s >= 0``: active
      only for ``k = N`` (bounds ``0``), free (``+-inf``) for the others, so
      ``s >= |w(N)|_inf``;
    - one row ``s >= 0``.

    Only ``l`` and ``u`` change between steps (:meth:`bounds`); ``P``, ``q``
    and ``Acon`` never do. The problem is always feasible: ``s`` is the
    largest terminal error that the bounds allow, so ``s = 0`` (below
    ``FEASIBILITY_TOL``) certifies that ``N`` steps suffice, and at ``N = H``
    an ``s > 0`` solution is the best reduction of the error within bounds.

    Attributes
    ----------
    P, Acon : scipy.sparse.csc_matrix
    q : ndarray
    horizon : int
        ``H``.
    n, m : int
    x_scale : (n,) ndarray
        State scaling (``w = x / x_scale``): per state, the largest change the
        full command makes over one controllability index.
    umax : (m,) ndarray
    As, Bs : ndarray
        The scaled model.
    settings : dict
        OSQP settings.
    """

    P: sp.csc_matrix
    q: np.ndarray
    Acon: sp.csc_matrix
    horizon: int
    n: int
    m: int
    x_scale: np.ndarray
    umax: np.ndarray
    As: np.ndarray
    Bs: np.ndarray
    settings: dict = field(default_factory=dict)

    @property
    def n_variables(self) -> int:
        """Length of ``z``."""
        return self.horizon * (self.m + self.n) + 1

    @property
    def n_constraints(self) -> int:
        """Rows of ``Acon``."""
        return self.horizon * (3 * self.n + self.m) + 1

    def bounds(self, e: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """The bound vectors ``l, u`` for the error ``e`` and horizon ``steps`` (1..H)."""
        H, n, m = self.horizon, self.n, self.m
        dyn = np.zeros(H * n)
        dyn[:n] = self.As @ (np.asarray(e, dtype=float) / self.x_scale)
        vb = np.zeros(H * m)
        vb[: steps * m] = 1.0
        upper_free = np.full(H * n, np.inf)
        lower_free = np.full(H * n, -np.inf)
        rows = slice((steps - 1) * n, steps * n)
        upper_free[rows] = 0.0
        lower_free[rows] = 0.0
        lo = np.concatenate([dyn, -vb, np.full(H * n, -np.inf), lower_free, [0.0]])
        hi = np.concatenate([dyn, vb, upper_free, np.full(H * n, np.inf), [np.inf]])
        return lo, hi

    def infeasibility_certificate(self, y: np.ndarray, e: np.ndarray, steps: int) -> bool:
        """Whether the duals ``y`` prove that no bounded sequence reaches 0 from ``e`` in ``steps``.

        The terminal rows' multipliers give a direction ``c``; the target is
        unreachable when ``|c' As^N w0| > sum_j |c' As^j Bs|_1`` (``w0 = e /
        x_scale``): the support function of the ``N``-step reachable set in
        direction ``c`` is smaller than the free response. Exact arithmetic on
        the model, not the solver's tolerance, decides.
        """
        H, n, m = self.horizon, self.n, self.m
        rows = slice((steps - 1) * n, steps * n)
        o = H * n + H * m
        c = y[o: o + H * n][rows] + y[o + H * n: o + 2 * H * n][rows]
        if not np.any(c):
            return False
        g = np.einsum("i,kij->kj", c, self._powers[: steps + 1])  # c' As^k, k = 0..N
        free = abs(float(g[steps] @ (np.asarray(e, dtype=float) / self.x_scale)))
        reach = float(np.abs(g[:steps] @ self.Bs).sum())
        return free > reach * (1 + CERTIFICATE_RTOL) + CERTIFICATE_RTOL * free

    @property
    def _powers(self) -> np.ndarray:
        cache = self.__dict__.get("_powers_cache")
        if cache is None:
            cache = np.empty((self.horizon + 1, self.n, self.n))
            cache[0] = np.eye(self.n)
            for k in range(self.horizon):
                cache[k + 1] = cache[k] @ self.As
            object.__setattr__(self, "_powers_cache", cache)
        return cache

    def shift(self, z: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Primal and dual solutions moved one sample ahead (the receding warm start)."""
        H, n, m = self.horizon, self.n, self.m
        z = z.copy()
        y = y.copy()
        nu = H * m
        z[: nu - m] = z[m:nu]
        z[nu - m: nu] = 0.0
        z[nu: nu + (H - 1) * n] = z[nu + n: nu + H * n]
        z[nu + (H - 1) * n: nu + H * n] = 0.0
        o = 0
        for width in (n, m, n, n):
            y[o: o + (H - 1) * width] = y[o + width: o + H * width]
            y[o + (H - 1) * width: o + H * width] = 0.0
            o += H * width
        return z, y


def _build_qp(A: np.ndarray, B: np.ndarray, umax: np.ndarray, horizon: int,
              index: int) -> SaturatingQP:
    n, m = B.shape
    # x_scale: the largest change of each state under the full command over one index
    reach = np.zeros(n)
    Ak = np.eye(n)
    for _ in range(max(index, 1)):
        reach = np.maximum(reach, np.max(np.abs(Ak @ B * umax), axis=1))
        Ak = A @ Ak
    # states the full command never moves keep unit scale (they cannot be reached anyway)
    floor = max(float(reach.max()), 1.0) * 1e-9
    x_scale = np.where(reach > floor, reach, 1.0)
    As = A * x_scale[None, :] / x_scale[:, None]
    Bs = B * umax[None, :] / x_scale[:, None]
    H = horizon
    nu, nx = H * m, H * n
    nz = nu + nx + 1
    eye_H = sp.eye(H, format="csc")
    sub_H = sp.eye(H, k=-1, format="csc")
    dyn = sp.hstack([
        -sp.kron(eye_H, sp.csc_matrix(Bs)),
        sp.kron(eye_H, sp.eye(n)) - sp.kron(sub_H, sp.csc_matrix(As)),
        sp.csc_matrix((nx, 1)),
    ])
    inputs = sp.hstack([sp.eye(nu), sp.csc_matrix((nu, nx + 1))])
    states = sp.hstack([sp.csc_matrix((nx, nu)), sp.eye(nx), sp.csc_matrix((nx, 1))])
    slack = sp.hstack([sp.csc_matrix((nx, nu + nx)), sp.csc_matrix(np.ones((nx, 1)))])
    last = sp.csc_matrix(([1.0], ([0], [nz - 1])), shape=(1, nz))
    Acon = sp.vstack([dyn, inputs, states - slack, states + slack, last], format="csc")
    P = sp.diags(np.concatenate([np.ones(nu), np.zeros(nx + 1)]), format="csc")
    q = np.zeros(nz)
    q[-1] = SLACK_WEIGHT
    return SaturatingQP(P=P, q=q, Acon=Acon, horizon=H, n=n, m=m, x_scale=x_scale, umax=umax,
                        As=As, Bs=Bs, settings=dict(OSQP_SETTINGS))


class OsqpSaturatingController:
    """Saturation-aware terminal feedback ``u = k(e)``, ``|u_i| <= umax_i``, no limit cycle.

    Far from the endpoint, a receding-horizon minimum-time step; near it, a
    linear terminal law once that law stays unsaturated along its predicted
    path (see the module docstring). One QP of fixed structure per solve
    (:class:`SaturatingQP`, OSQP, warm-started from the previous plan shifted
    by one sample).

    Parameters
    ----------
    model : DiscreteModel
        The design model (error coordinates ``e = x - x_target``).
    umax : float or (m,) array_like, optional
        Per-input limits; default the model's recorded limits
        (``meta["umax"]`` or ``meta["dac_limit"]``).
    mode : {"robust", "time-optimal"}
        ``"time-optimal"``: the deadbeat gain as terminal law, the minimum time
        on an exact model. ``"robust"`` (default): a linear law that tolerates
        model error at the cost of a few extra steps: the receding
        minimum-norm law over ``terminal_horizon`` steps, tuned for the
        fastest worst-case decay over ``uncertainty``
        (:func:`robust_terminal_gain`).
    terminal_horizon : int, optional
        Horizon ``H`` of the terminal minimum-norm law. Default: the deadbeat
        gain in ``"time-optimal"`` mode, ``ROBUST_HORIZON_FACTOR`` times the
        controllability index in ``"robust"`` mode. Given in
        ``"time-optimal"`` mode it replaces the deadbeat gain.
    max_horizon : int, optional
        Largest horizon of the minimum-time search (the QP's size). Default:
        ``max(MIN_MAX_HORIZON, 4 * terminal horizon)``.
    uncertainty : (float, float) or None
        Robust mode: relative frequency and decay-rate uncertainty of the
        lightly damped modes the terminal gain is designed for (default
        ``DEFAULT_UNCERTAINTY``); ``None``: the plain minimum-norm law.
        Ignored in ``"time-optimal"`` mode.

    Attributes
    ----------
    umax : (m,) ndarray
    status : str
        The last step's status, one of :data:`STATUSES`.
    horizon : int or None
        The last minimum-time horizon (``None`` in the terminal phase).
    terminal_gain : (m, n) ndarray
        The terminal law ``u = K e``.
    qp : SaturatingQP
        The fixed-structure problem.
    solves : int
        QP solves in the last step.

    Raises
    ------
    ModelError
        Unknown ``mode``, bad horizons, ``uncertainty`` or ``umax``.
    NotControllableError
        The model is not controllable.

    Notes
    -----
    The robust preset is designed for *linear* model error in the lightly
    damped modes (the belt mode's frequency and decay). Against nonlinear
    error (gearhead backlash, stiction) a gentler terminal law settles better:
    a longer ``terminal_horizon`` (about one belt period) with
    ``uncertainty=None``, which is what the hardware layer's rig procedures use.

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat.models import load_model
    >>> model = load_model("experiment")
    >>> c = OsqpSaturatingController(model, umax=1300, mode="time-optimal")
    >>> e = np.array([-30.0, -10.0, 0.0, 0.0])
    >>> for k in range(14):
    ...     e = model.A @ e + model.B @ c.make_step(e)
    >>> bool(np.abs(e).max() < 0.5)
    True
    """

    def __init__(self, model, *, umax=None, mode: str = "robust",
                 terminal_horizon: int | None = None, max_horizon: int | None = None,
                 uncertainty=DEFAULT_UNCERTAINTY):
        import osqp

        if mode not in MODES:
            raise ModelError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        self.model = model
        self.mode = mode
        self.umax = _umax(model, umax)
        A, B = model.A, model.B
        from deadbeat.synthesis import deadbeat_gain

        dbg = deadbeat_gain(A, B)  # raises NotControllableError
        self.index = int(dbg.index)
        self.uncertainty = (None if mode == "time-optimal" or uncertainty is None
                            else _uncertainty(uncertainty))
        if terminal_horizon is None and mode == "time-optimal":
            self.terminal_horizon = self.index
            self.terminal_gain = np.array(dbg.G, dtype=float)
        else:
            if terminal_horizon is None:
                self.terminal_horizon = ROBUST_HORIZON_FACTOR * self.index
            else:
                self.terminal_horizon = _horizon(terminal_horizon, "terminal_horizon",
                                                 self.index)
            if self.uncertainty is None:
                self.terminal_gain = minimum_norm_gain(A, B, self.terminal_horizon,
                                                       umax=self.umax)
            else:
                self.terminal_gain = robust_terminal_gain(
                    model, terminal_horizon=self.terminal_horizon,
                    uncertainty=self.uncertainty,
                    umax=self.umax)
        if max_horizon is None:
            max_horizon = max(MIN_MAX_HORIZON, 4 * self.terminal_horizon)
        self.max_horizon = _horizon(max_horizon, "max_horizon", self.index)
        self._closed = A + B @ self.terminal_gain
        self._nilpotent = bool(
            np.abs(np.linalg.matrix_power(self._closed, self.n)).max()
            <= 1e-9 * max(1.0, np.abs(A).max()) ** self.n
        )
        self.qp = _build_qp(A, B, self.umax, self.max_horizon, self.index)
        self._solver = osqp.OSQP()
        lo, hi = self.qp.bounds(np.zeros(self.n), self.max_horizon)
        settings = dict(self.qp.settings)
        settings["max_iter"] = PROBE_ITERATIONS
        self._solver.setup(self.qp.P, self.qp.q, self.qp.Acon, lo, hi, **settings)
        self._solved = {osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE}
        self._max_iter = osqp.SolverStatus.OSQP_MAX_ITER_REACHED
        self.reset()

    # ------------------------------------------------------------------ state
    @property
    def n(self) -> int:
        """Number of states."""
        return self.model.n

    @property
    def m(self) -> int:
        """Number of inputs."""
        return self.model.m

    def reset(self) -> None:
        """Forget the horizon, the plan and the phase (before a new run)."""
        self.status = "ok"
        self.horizon: int | None = None
        self.solves = 0
        self._terminal = False
        self._plan: np.ndarray | None = None  # scaled inputs v(0..H-1) of the last plan
        self._warm: tuple[np.ndarray, np.ndarray] | None = None

    def __repr__(self) -> str:
        return (f"OsqpSaturatingController(model={self.model.name!r}, umax={self.umax.tolist()}, "
                f"mode={self.mode!r}, terminal_horizon={self.terminal_horizon}, "
                f"max_horizon={self.max_horizon})")

    # ------------------------------------------------------------ the law
    def terminal_admissible(self, e) -> bool:
        """Whether the terminal law stays within ``umax`` along its whole predicted path from ``e``.

        The path is the design model's closed loop ``e(k+1) = (A + B K) e(k)``,
        followed until it reaches zero (a nilpotent law) or its scaled size
        has decayed by ``PATH_DECAY``.
        """
        x = np.asarray(e, dtype=float) / self.qp.x_scale
        Ks = self.terminal_gain * self.qp.x_scale[None, :] / self.umax[:, None]
        Acl = self._closed * self.qp.x_scale[None, :] / self.qp.x_scale[:, None]
        start = np.abs(x).max()
        if start == 0.0:
            return True
        limit = self.n if self._nilpotent else 100 * self.terminal_horizon * self.n
        for _ in range(limit):
            if np.abs(Ks @ x).max() > 1.0 + BOUND_RTOL:
                return False
            x = Acl @ x
            if np.abs(x).max() <= PATH_DECAY * start:
                return True
        return self._nilpotent

    def make_step(self, e) -> np.ndarray:
        """The command for the error ``e``: ``|u_i| <= umax_i``, never an exception mid-run.

        ``status`` tells what the step did (:data:`STATUSES`).
        """
        e = np.asarray(e, dtype=float).reshape(-1)
        if e.size != self.n:
            raise ModelError(f"e must have {self.n} entries, got {e.size}")
        self.solves = 0
        if not np.all(np.isfinite(e)):
            self.status = "solver-failed"
            return np.zeros(self.m)
        u_lin = self.terminal_gain @ e
        if self._terminal and np.all(np.abs(u_lin) <= self.umax * (1 + BOUND_RTOL)):
            self.status = "terminal"
            return saturate(u_lin, self.umax)
        if self.terminal_admissible(e):
            self._terminal = True
            self.horizon = None
            self._plan = None
            self.status = "terminal"
            return saturate(u_lin, self.umax)
        self._terminal = False
        return self._min_time_step(e, u_lin)

    # ------------------------------------------------------------ the QP
    def _solve(self, e: np.ndarray, steps: int):
        """One horizon: ``(result, ok, feasible)``; OSQP in chunks, stopped by a certificate.

        Strongly infeasible horizons converge slowly (the slack's exact penalty makes the
        optimum a degenerate vertex), yet the search only needs "no". Every
        ``PROBE_ITERATIONS`` iterations the terminal rows' multipliers are tried as a
        separating direction (:meth:`SaturatingQP.infeasibility_certificate`): when one
        proves the target unreachable in ``steps`` steps, the solve stops there.
        """
        lo, hi = self.qp.bounds(e, steps)
        self._solver.update(l=lo, u=hi)
        self.solves += 1
        total = 0
        budget = int(self.qp.settings["max_iter"])
        while True:
            res = self._solver.solve(raise_error=False)
            total += int(res.info.iter)
            finite = bool(np.all(np.isfinite(res.x))) and bool(np.all(np.isfinite(res.y)))
            if not finite:
                return res, False, False
            if res.info.status_val in self._solved:
                return res, True, float(res.x[-1]) <= FEASIBILITY_TOL
            if self.qp.infeasibility_certificate(res.y, e, steps):
                return res, True, False
            if res.info.status_val != self._max_iter or total >= budget:
                break
        if res.info.status_val == self._max_iter and res.x[-1] > FEASIBILITY_TOL:
            # an unconverged iterate still far from zero slack: treat as "no" (the search then
            # takes a longer horizon, never an unreachable one)
            return res, True, False
        return res, False, False

    def _min_time_step(self, e: np.ndarray, u_lin: np.ndarray) -> np.ndarray:
        H = self.max_horizon
        if self._warm is not None:
            self._solver.warm_start(x=self._warm[0], y=self._warm[1])
        best = None  # (steps, res) of the shortest feasible horizon found
        failed = False

        def attempt(steps: int) -> bool:
            nonlocal best, failed
            res, ok, feasible = self._solve(e, steps)
            if not ok:
                failed = True
                return False
            if feasible:
                if best is None or steps < best[0]:
                    best = (steps, res)
                return True
            return False

        lo, hi = 1, H  # the answer lies in [lo, hi] once hi is known feasible
        if self.horizon is not None:
            # the previous horizon minus one: the answer whenever the model is exact (a
            # shorter one would have made the previous horizon shorter too); under model error
            # gallop upward from it (N, N+1, N+3, ...) and bisect
            probe, stride = max(self.horizon - 1, 1), 1
            lo = probe
            while probe < H:
                if attempt(probe):
                    hi = probe
                    break
                lo = probe + 1
                probe = min(lo + stride, H)
                stride *= 2
        if best is None:
            if not attempt(H):
                return self._fallback(e, u_lin, failed)
            hi = H
        while lo < hi:
            mid = (lo + hi) // 2
            if attempt(mid):
                hi = mid
            else:
                lo = mid + 1
        steps, res = best
        self.horizon = steps
        self._store(res)
        self.status = "min-time"
        return saturate(res.x[: self.m] * self.umax, self.umax)

    def _store(self, res) -> None:
        self._plan = res.x[: self.max_horizon * self.m].copy()
        self._warm = self.qp.shift(res.x, res.y)

    def _fallback(self, e: np.ndarray, u_lin: np.ndarray, failed: bool) -> np.ndarray:
        if not failed:
            # the horizon-H solution: bounded, smallest error left at H (best reduction)
            res, ok, _ = self._solve(e, self.max_horizon)
            if ok:
                self.horizon = self.max_horizon
                self._store(res)
                self.status = "infeasible"
                return saturate(res.x[: self.m] * self.umax, self.umax)
        self.status = "solver-failed"
        self.horizon = None
        self._warm = None
        if self._plan is not None and np.any(self._plan[self.m:]):
            v = self._plan[self.m: 2 * self.m].copy()
            self._plan = np.concatenate([self._plan[self.m:], np.zeros(self.m)])
            return saturate(v * self.umax, self.umax)
        self._plan = None
        return saturate(u_lin, self.umax)


# ----------------------------------------------------------------------------- the old C
#: Flags for OSQP's generated sources (third-party code): the same strict set as the
#: controller's own files, minus the five warnings OSQP 1.x's embedded sources trigger
#: (unused static helpers and debug parameters, a missing ``owned`` field initializer in
#: the workspace, two style warnings). Not ``-Werror``: a future OSQP may add others.
OSQP_WARNING_FLAGS = (
    "-std=c99", "-O2", "-Wall", "-Wextra", "-Wno-unused-function", "-Wno-unused-parameter",
    "-Wno-missing-field-initializers", "-Wno-parentheses", "-Wno-empty-body",
)

#: ADMM tolerances of the generated solver: the Python controller's (``OSQP_SETTINGS``) in
#: double precision, so that both run the same iterations to the same feasibility decisions;
#: in single precision ADMM cannot resolve residuals much below a few float epsilons.
C_EPS_FLOAT = 3e-2
#: Settings of the generated solver that differ from the Python controller's (none: the C
#: changes only when termination is checked, see :data:`WARM_CHECKED_ITERATIONS`).
C_OSQP_OVERRIDES: dict = {}
#: A warm-started solve checks termination at each of its first this many iterations (a
#: warm step converges in a few), then at the Python solver's interval: about 4x faster
#: steps on the board, while a long solve does not pay a check per iteration.
WARM_CHECKED_ITERATIONS = 25
#: Newton iterations of the exact polish at most (each fixes the active set further; the
#: ADMM solution's active set is usually right, so one or two are the rule).
POLISH_ITERS = 20
#: An entry of the ADMM solution within this of a bound starts the polish bounded.
POLISH_BOUND_TOL = 1e-6
#: The polished sequence is kept when it meets the terminal condition to this, relative to
#: ``max(1, |r|)`` (scaled units; the QP's feasibility tolerance is 1e-4), and every bound;
#: otherwise the ADMM solution is. In single precision: a few hundred float epsilons.
POLISH_RESIDUAL_TOL = 1e-9
POLISH_RESIDUAL_TOL_FLOAT = 1e-4




def _osqp_code(qp, prefix: str, use_float: bool) -> dict[str, bytes]:
    """OSQP's generated folder for ``qp`` (embedded mode 2), as relative path -> bytes."""
    import sys

    import osqp

    sat = sys.modules[__name__]
    settings = dict(qp.settings)
    settings.update(
        polishing=False,  # not in OSQP's embedded code: the exact polish below instead
        max_iter=int(sat.PROBE_ITERATIONS),  # a chunk; the C loops up to the budget
        verbose=False,
    )
    settings.update(C_OSQP_OVERRIDES)
    if use_float:
        settings.update(eps_abs=max(settings.get("eps_abs", C_EPS_FLOAT), C_EPS_FLOAT),
                        eps_rel=max(settings.get("eps_rel", C_EPS_FLOAT), C_EPS_FLOAT))
    solver = osqp.OSQP()
    lo, hi = qp.bounds(np.zeros(qp.n), qp.horizon)
    solver.setup(qp.P, qp.q, qp.Acon, lo, hi, **settings)
    files: dict[str, bytes] = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "osqp"
        solver.codegen(str(folder), parameters="matrices", extension_name=None,
                       prefix=f"{prefix}_qp_", use_float=use_float, force_rewrite=True)
        for path in sorted(folder.rglob("*")):
            if not path.is_file():
                continue
            rel = path.relative_to(folder).as_posix()
            if rel in ("Makefile", "emosqp.c") or not rel.endswith((".c", ".h")):
                continue
            files[f"osqp/{rel}"] = path.read_bytes()
    if f"osqp/{prefix}_qp_workspace.c" not in files:
        raise RuntimeError("OSQP code generation did not write the workspace")
    return files


_HEADER = """
/* The saturating controller's status after each ${P}_step (${P}_status). */
#define ${P}_HAS_STATUS 1
#define ${P}_STATUS_OK 0            /* reset, no step yet */
#define ${P}_STATUS_MIN_TIME 1      /* receding-horizon minimum-time step (QP) */
#define ${P}_STATUS_TERMINAL 2      /* the linear terminal law, unsaturated on its path */
#define ${P}_STATUS_INFEASIBLE 3    /* fallback: target beyond ${P}_MAX_HORIZON, best reduction */
#define ${P}_STATUS_SOLVER_FAILED 4 /* fallback: QP failed; shifted plan or saturated law */
#define ${P}_MAX_HORIZON $H
int ${P}_status(void);
int ${P}_horizon(void); /* the last minimum-time horizon N (0 in the terminal phase) */
int ${P}_solves(void);  /* QP solves in the last step */
"""

_BODY = """
/* ---- the saturating controller (deadbeat.synthesis.SaturatingController, $MODE) ---- */
#include "osqp.h"
#include "${P}_qp_workspace.h"

#define ${P}_NZ $NZ              /* QP variables  [v(0..H-1), w(1..H), s] */
#define ${P}_NC $NC              /* QP constraints */
#define ${P}_FEAS_TOL $FEAS      /* terminal slack that certifies reachability */
#define ${P}_PATH_DECAY $DECAY    /* terminal path followed until it decays by this */
#define ${P}_BOUND_RTOL $RTOL    /* slack on |K x| <= umax (rounding) */
#define ${P}_CERT_RTOL $CERT     /* margin of an infeasibility certificate */
#define ${P}_PROBE $PROBE         /* OSQP iterations between two certificate tries */
#define ${P}_BUDGET $BUDGET      /* OSQP iterations per horizon at most */
#define ${P}_CHECK $CHECK_COLD          /* OSQP termination check interval (the Python solver's) */
#define ${P}_WARM_ITERS $WARM     /* first iterations of a warm solve, checked every iteration */
#define ${P}_PATH_LIMIT $LIMIT   /* samples of the terminal path checked at most */
#define ${P}_NILPOTENT $NIL      /* the terminal law reaches zero in NX samples */
#define ${P}_SOLVER (&${P}_qp_solver)

static const $REAL ${P}_umax[${P}_NU] = {
$UMAX
};
static const $REAL ${P}_xscale[${P}_NX] = {
$XSCALE
};

static int ${P}_status_v = ${P}_STATUS_OK;
static int ${P}_horizon_v = 0;     /* 0: none */
static int ${P}_solves_v = 0;
static int ${P}_in_terminal = 0;
static int ${P}_have_plan = 0;
static int ${P}_have_warm = 0;
static int ${P}_have_best = 0;
static int ${P}_best_steps = 0;
static int ${P}_failed = 0;
static OSQPFloat ${P}_plan[${P}_MAX_HORIZON * ${P}_NU];
static OSQPFloat ${P}_warm_x[${P}_NZ];
static OSQPFloat ${P}_warm_y[${P}_NC];
static OSQPFloat ${P}_best_x[${P}_NZ];
static OSQPFloat ${P}_best_y[${P}_NC];
static OSQPFloat ${P}_lo[${P}_NC];
static OSQPFloat ${P}_hi[${P}_NC];
static OSQPFloat ${P}_rhs[${P}_NX]; /* the first dynamics block: As e / x_scale */
static OSQPFloat ${P}_v_new[${P}_MAX_HORIZON * ${P}_NU];
static OSQPFloat ${P}_cand[${P}_NZ]; /* the current solve's (polished) solution */
static OSQPFloat ${P}_w0[${P}_NX];   /* e / x_scale of the current step */

int ${P}_status(void) {
    return ${P}_status_v;
}

int ${P}_horizon(void) {
    return ${P}_horizon_v;
}

int ${P}_solves(void) {
    return ${P}_solves_v;
}

void ${P}_reset(void) {
    ${P}_status_v = ${P}_STATUS_OK;
    ${P}_horizon_v = 0;
    ${P}_solves_v = 0;
    ${P}_in_terminal = 0;
    ${P}_have_plan = 0;
    ${P}_have_warm = 0;
}

/* casadi-generated linear maps, called with stack work arrays */
typedef int (*${P}_cg_fn)(const casadi_real **, casadi_real **, casadi_int *, casadi_real *,
                          int);

static void ${P}_call1(${P}_cg_fn f, const casadi_real *in, casadi_real *out1,
                       casadi_real *out2) {
    const casadi_real *arg[$SZARG];
    casadi_real *res[$SZRES];
    casadi_int iw[$SZIW];
    casadi_real w[$SZW];
    arg[0] = in;
    res[0] = out1;
    res[1] = out2;
    (void)f(arg, res, iw, w, 0);
}

static $REAL ${P}_maxabs(const $REAL *v, int n) {
    $REAL a = 0;
    int i;
    for (i = 0; i < n; ++i) {
        if (fabs(v[i]) > a) {
            a = ($REAL)fabs(v[i]);
        }
    }
    return a;
}

static void ${P}_saturate($REAL u[${P}_NU]) {
    int j;
    for (j = 0; j < ${P}_NU; ++j) {
        if (u[j] > ${P}_umax[j]) {
            u[j] = ${P}_umax[j];
        } else if (u[j] < -${P}_umax[j]) {
            u[j] = -${P}_umax[j];
        }
    }
}

/* Whether the terminal law stays within umax along its predicted path from e. */
static int ${P}_admissible(const $REAL e[${P}_NX]) {
    $REAL x[${P}_NX], kx[${P}_NU], xn[${P}_NX], start;
    int i, k;
    for (i = 0; i < ${P}_NX; ++i) {
        x[i] = e[i] / ${P}_xscale[i];
    }
    start = ${P}_maxabs(x, ${P}_NX);
    if (start == 0) {
        return 1;
    }
    for (k = 0; k < ${P}_PATH_LIMIT; ++k) {
        ${P}_call1(${P}_cg_path, x, kx, xn);
        if (${P}_maxabs(kx, ${P}_NU) > 1 + ${P}_BOUND_RTOL) {
            return 0;
        }
        for (i = 0; i < ${P}_NX; ++i) {
            x[i] = xn[i];
        }
        if (${P}_maxabs(x, ${P}_NX) <= ${P}_PATH_DECAY * start) {
            return 1;
        }
    }
    return ${P}_NILPOTENT;
}

/* The bound vectors for horizon steps (SaturatingQP.bounds). */
static void ${P}_bounds(int steps) {
    const int H = ${P}_MAX_HORIZON, n = ${P}_NX, m = ${P}_NU;
    int i, o;
    for (i = 0; i < H * n; ++i) {
        ${P}_lo[i] = 0;
        ${P}_hi[i] = 0;
    }
    for (i = 0; i < n; ++i) {
        ${P}_lo[i] = ${P}_rhs[i];
        ${P}_hi[i] = ${P}_rhs[i];
    }
    o = H * n;
    for (i = 0; i < H * m; ++i) {
        ${P}_lo[o + i] = i < steps * m ? -1 : 0;
        ${P}_hi[o + i] = i < steps * m ? 1 : 0;
    }
    o += H * m;
    for (i = 0; i < 2 * H * n; ++i) {
        ${P}_lo[o + i] = -OSQP_INFTY;
        ${P}_hi[o + i] = OSQP_INFTY;
    }
    for (i = 0; i < n; ++i) {
        ${P}_hi[o + (steps - 1) * n + i] = 0;          /* w(N) - s <= 0 */
        ${P}_lo[o + H * n + (steps - 1) * n + i] = 0;  /* w(N) + s >= 0 */
    }
    o += 2 * H * n;
    ${P}_lo[o] = 0;
    ${P}_hi[o] = OSQP_INFTY;
}

/* ---- exact polish ----------------------------------------------------------------
 * OSQP's embedded code stops at the ADMM solution. For a feasible horizon N the QP is
 * min 1/2 |v|^2 subject to M v = r, |v| <= 1, with M = [As^(N-1) Bs, ..., Bs] and
 * r = -As^N w(0): its solution is v = clip(M' mu) with n multipliers mu solving
 * M clip(M' mu) = r. Starting from the ADMM solution's active set, Newton steps on mu
 * (each one n x n Cholesky solve) find it exactly; the result replaces the ADMM sequence
 * only when it meets M v = r and the bounds. */
static const OSQPFloat ${P}_As[${P}_NX * ${P}_NX] = {
$AS
};
static const OSQPFloat ${P}_Bs[${P}_NX * ${P}_NU] = {
$BS
};
static OSQPFloat ${P}_M[${P}_NX * ${P}_MAX_HORIZON * ${P}_NU]; /* column c at c * NX */
static signed char ${P}_act[${P}_MAX_HORIZON * ${P}_NU];      /* -1, 0 (free), +1 */
static OSQPFloat ${P}_J[${P}_NX * ${P}_NX];

static int ${P}_cholesky_solve(OSQPFloat *J, OSQPFloat *b) {
    const int n = ${P}_NX;
    int i, j, k;
    OSQPFloat big = 0, d;
    for (i = 0; i < n; ++i) {
        if (J[i * n + i] > big) {
            big = J[i * n + i];
        }
    }
    for (j = 0; j < n; ++j) {
        d = J[j * n + j];
        for (k = 0; k < j; ++k) {
            d -= J[j * n + k] * J[j * n + k];
        }
        if (!(d > $PIVOT * big)) {
            return 0; /* the free columns do not span: keep the ADMM solution */
        }
        d = sqrt(d);
        J[j * n + j] = d;
        for (i = j + 1; i < n; ++i) {
            OSQPFloat t = J[i * n + j];
            for (k = 0; k < j; ++k) {
                t -= J[i * n + k] * J[j * n + k];
            }
            J[i * n + j] = t / d;
        }
    }
    for (i = 0; i < n; ++i) { /* L y = b */
        for (k = 0; k < i; ++k) {
            b[i] -= J[i * n + k] * b[k];
        }
        b[i] /= J[i * n + i];
    }
    for (i = n - 1; i >= 0; --i) { /* L' x = y */
        for (k = i + 1; k < n; ++k) {
            b[i] -= J[k * n + i] * b[k];
        }
        b[i] /= J[i * n + i];
    }
    return 1;
}

static void ${P}_polish(int N, OSQPFloat *x) {
    const int n = ${P}_NX, m = ${P}_NU, H = ${P}_MAX_HORIZON, nv = N * ${P}_NU;
    OSQPFloat T[${P}_NX * ${P}_NU], T2[${P}_NX * ${P}_NU], t[${P}_NX], t2[${P}_NX];
    OSQPFloat r[${P}_NX], b[${P}_NX], w[${P}_NX], wn[${P}_NX], g, res, s, worst;
    int i, j, k, c, it, changed;
    for (i = 0; i < n * m; ++i) {
        T[i] = ${P}_Bs[i];
    }
    for (k = N - 1; k >= 0; --k) { /* column k m + j is As^(N-1-k) Bs e_j */
        for (j = 0; j < m; ++j) {
            for (i = 0; i < n; ++i) {
                ${P}_M[(k * m + j) * n + i] = T[i * m + j];
            }
        }
        for (i = 0; i < n; ++i) {
            for (j = 0; j < m; ++j) {
                OSQPFloat a = 0;
                for (c = 0; c < n; ++c) {
                    a += ${P}_As[i * n + c] * T[c * m + j];
                }
                T2[i * m + j] = a;
            }
        }
        for (i = 0; i < n * m; ++i) {
            T[i] = T2[i];
        }
    }
    for (i = 0; i < n; ++i) {
        t[i] = ${P}_rhs[i]; /* As w(0) */
    }
    for (k = 1; k < N; ++k) {
        for (i = 0; i < n; ++i) {
            OSQPFloat a = 0;
            for (c = 0; c < n; ++c) {
                a += ${P}_As[i * n + c] * t[c];
            }
            t2[i] = a;
        }
        for (i = 0; i < n; ++i) {
            t[i] = t2[i];
        }
    }
    for (i = 0; i < n; ++i) {
        r[i] = -t[i];
    }
    for (c = 0; c < nv; ++c) {
        ${P}_act[c] = x[c] >= 1 - $BTOL ? 1 : (x[c] <= -1 + $BTOL ? -1 : 0);
    }
    for (it = 0; it < $ITERS; ++it) {
        for (i = 0; i < n; ++i) {
            b[i] = r[i];
            for (j = 0; j < n; ++j) {
                ${P}_J[i * n + j] = 0;
            }
        }
        for (c = 0; c < nv; ++c) {
            const OSQPFloat *col = ${P}_M + c * n;
            if (${P}_act[c] != 0) {
                for (i = 0; i < n; ++i) {
                    b[i] -= col[i] * ${P}_act[c];
                }
            } else {
                for (i = 0; i < n; ++i) {
                    for (j = 0; j <= i; ++j) {
                        ${P}_J[i * n + j] += col[i] * col[j];
                    }
                }
            }
        }
        for (i = 0; i < n; ++i) {
            for (j = i + 1; j < n; ++j) {
                ${P}_J[i * n + j] = ${P}_J[j * n + i];
            }
        }
        if (!${P}_cholesky_solve(${P}_J, b)) {
            return;
        }
        changed = 0;
        for (c = 0; c < nv; ++c) {
            const OSQPFloat *col = ${P}_M + c * n;
            signed char a;
            g = 0;
            for (i = 0; i < n; ++i) {
                g += col[i] * b[i];
            }
            a = g > 1 ? 1 : (g < -1 ? -1 : 0);
            if (a != ${P}_act[c]) {
                changed = 1;
                ${P}_act[c] = a;
            }
            ${P}_v_new[c] = a != 0 ? (OSQPFloat)a : g;
        }
        if (!changed) {
            break;
        }
    }
    if (it == $ITERS) {
        return;
    }
    s = 1;
    for (i = 0; i < n; ++i) {
        if (fabs(r[i]) > s) {
            s = (OSQPFloat)fabs(r[i]);
        }
    }
    worst = 0;
    for (i = 0; i < n; ++i) { /* M v = r, checked relative to max(1, |r|) */
        res = -r[i];
        for (c = 0; c < nv; ++c) {
            res += ${P}_M[c * n + i] * ${P}_v_new[c];
        }
        if (!(fabs(res) <= $RESTOL * s)) {
            return;
        }
        if (fabs(res) / s > worst) {
            worst = (OSQPFloat)(fabs(res) / s);
        }
    }
    /* accept: v, then the states it produces and the slack */
    for (c = 0; c < H * m; ++c) {
        x[c] = c < nv ? ${P}_v_new[c] : 0;
    }
    for (i = 0; i < n; ++i) {
        w[i] = ${P}_rhs[i];
        for (j = 0; j < m; ++j) {
            w[i] += ${P}_Bs[i * m + j] * x[j];
        }
        x[H * m + i] = w[i];
    }
    for (k = 1; k < H; ++k) {
        for (i = 0; i < n; ++i) {
            OSQPFloat a = 0;
            for (c = 0; c < n; ++c) {
                a += ${P}_As[i * n + c] * w[c];
            }
            for (j = 0; j < m; ++j) {
                a += ${P}_Bs[i * m + j] * x[k * m + j];
            }
            wn[i] = a;
        }
        for (i = 0; i < n; ++i) {
            w[i] = wn[i];
            x[H * m + k * n + i] = w[i];
        }
    }
    /* the slack: the terminal condition's relative residual (the states above, simulated
     * forward over N samples, carry the rounding of N steps; the residual does not) */
    x[${P}_NZ - 1] = worst;
}

/* The infeasibility certificate (SaturatingQP.infeasibility_certificate): the terminal
 * rows' multipliers c separate the target from the N-step reachable set when
 * |c' As^N w0| > sum_k |c' As^k Bs|_1. */
static int ${P}_certificate(int steps) {
    const int H = ${P}_MAX_HORIZON, n = ${P}_NX, m = ${P}_NU;
    const OSQPFloat *y = ${P}_SOLVER->solution->y;
    const int o = H * n + H * m + (steps - 1) * n;
    OSQPFloat g[${P}_NX], g2[${P}_NX], reach = 0, freeval = 0, a;
    int i, j, k, any = 0;
    for (i = 0; i < n; ++i) {
        g[i] = y[o + i] + y[o + H * n + i];
        if (g[i] != 0) {
            any = 1;
        }
    }
    if (!any) {
        return 0;
    }
    for (k = 0; k < steps; ++k) {
        for (j = 0; j < m; ++j) {
            a = 0;
            for (i = 0; i < n; ++i) {
                a += g[i] * ${P}_Bs[i * m + j];
            }
            reach += (OSQPFloat)fabs(a);
        }
        for (j = 0; j < n; ++j) {
            a = 0;
            for (i = 0; i < n; ++i) {
                a += g[i] * ${P}_As[i * n + j];
            }
            g2[j] = a;
        }
        for (j = 0; j < n; ++j) {
            g[j] = g2[j];
        }
    }
    for (i = 0; i < n; ++i) {
        freeval += g[i] * ${P}_w0[i];
    }
    freeval = (OSQPFloat)fabs(freeval);
    return freeval > reach * (1 + ${P}_CERT_RTOL) + ${P}_CERT_RTOL * freeval;
}

/* One horizon (SaturatingController._solve): OSQP in chunks of ${P}_PROBE iterations, stopped
 * by convergence (then the exact polish), by an infeasibility certificate, or by the budget.
 * Returns 1 when the answer is usable; *feasible says whether N steps reach the target.
 * The solution is left in ${P}_cand. */
static int ${P}_solve(int steps, int *feasible) {
    OSQPInt st;
    long total = 0;
    int i;
    *feasible = 0;
    ${P}_bounds(steps);
    ++${P}_solves_v;
    if (osqp_update_data_vec(${P}_SOLVER, OSQP_NULL, ${P}_lo, ${P}_hi) != 0) {
        return 0;
    }
    for (;;) {
        /* A warm-started solve usually converges within a few iterations: its first
         * ${P}_WARM_ITERS iterations check termination every iteration; after that (and for a
         * cold search) the Python solver's interval, since a check costs about an iteration.
         * Where ADMM stops does not change the polished answer. */
        if (${P}_have_warm && total == 0) {
            ${P}_SOLVER->settings->check_termination = 1;
            ${P}_SOLVER->settings->max_iter = ${P}_WARM_ITERS;
        } else {
            ${P}_SOLVER->settings->check_termination = ${P}_CHECK;
            ${P}_SOLVER->settings->max_iter = ${P}_PROBE;
        }
        osqp_solve(${P}_SOLVER);
        total += (long)${P}_SOLVER->info->iter;
        st = ${P}_SOLVER->info->status_val;
        for (i = 0; i < ${P}_NZ; ++i) {
            if (!isfinite(${P}_SOLVER->solution->x[i])) {
                return 0;
            }
            ${P}_cand[i] = ${P}_SOLVER->solution->x[i];
        }
        for (i = 0; i < ${P}_NC; ++i) {
            if (!isfinite(${P}_SOLVER->solution->y[i])) {
                return 0;
            }
        }
        if (st == OSQP_SOLVED || st == OSQP_SOLVED_INACCURATE) {
            ${P}_polish(steps, ${P}_cand);
            *feasible = ${P}_cand[${P}_NZ - 1] <= ${P}_FEAS_TOL;
            return 1;
        }
        if (${P}_certificate(steps)) {
            return 1;
        }
        if (st != OSQP_MAX_ITER_REACHED || total >= ${P}_BUDGET) {
            break;
        }
    }
    /* an unconverged iterate still far from zero slack reads as "no" */
    return st == OSQP_MAX_ITER_REACHED && ${P}_cand[${P}_NZ - 1] > ${P}_FEAS_TOL;
}

/* attempt(steps) of SaturatingController._min_time_step: keeps the shortest feasible one. */
static int ${P}_attempt(int steps) {
    const OSQPFloat *y = ${P}_SOLVER->solution->y;
    int i, feasible;
    if (!${P}_solve(steps, &feasible)) {
        ${P}_failed = 1;
        return 0;
    }
    if (feasible) {
        if (!${P}_have_best || steps < ${P}_best_steps) {
            ${P}_have_best = 1;
            ${P}_best_steps = steps;
            for (i = 0; i < ${P}_NZ; ++i) {
                ${P}_best_x[i] = ${P}_cand[i];
            }
            for (i = 0; i < ${P}_NC; ++i) {
                ${P}_best_y[i] = y[i];
            }
        }
        return 1;
    }
    return 0;
}

/* Keep the plan and the warm start: the solution shifted one sample (SaturatingQP.shift). */
static void ${P}_store(const OSQPFloat *x, const OSQPFloat *y) {
    const int H = ${P}_MAX_HORIZON, n = ${P}_NX, m = ${P}_NU;
    const int nu = H * m;
    const int widths[4] = {${P}_NX, ${P}_NU, ${P}_NX, ${P}_NX};
    int i, b, o, wd;
    for (i = 0; i < nu; ++i) {
        ${P}_plan[i] = x[i];
    }
    ${P}_have_plan = 1;
    for (i = 0; i < ${P}_NZ; ++i) {
        ${P}_warm_x[i] = x[i];
    }
    for (i = 0; i < ${P}_NC; ++i) {
        ${P}_warm_y[i] = y[i];
    }
    for (i = 0; i < nu - m; ++i) {
        ${P}_warm_x[i] = x[i + m];
    }
    for (i = nu - m; i < nu; ++i) {
        ${P}_warm_x[i] = 0;
    }
    for (i = 0; i < (H - 1) * n; ++i) {
        ${P}_warm_x[nu + i] = x[nu + n + i];
    }
    for (i = nu + (H - 1) * n; i < nu + H * n; ++i) {
        ${P}_warm_x[i] = 0;
    }
    o = 0;
    for (b = 0; b < 4; ++b) {
        wd = widths[b];
        for (i = 0; i < (H - 1) * wd; ++i) {
            ${P}_warm_y[o + i] = y[o + wd + i];
        }
        for (i = (H - 1) * wd; i < H * wd; ++i) {
            ${P}_warm_y[o + i] = 0;
        }
        o += H * wd;
    }
    ${P}_have_warm = 1;
}

static void ${P}_first(const OSQPFloat *x, $REAL u[${P}_NU]) {
    int j;
    for (j = 0; j < ${P}_NU; ++j) {
        u[j] = ($REAL)(x[j] * ${P}_umax[j]);
    }
    ${P}_saturate(u);
}

/* The stated fallbacks: best reduction at the largest horizon, else the shifted plan,
 * else the saturated terminal law. */
static void ${P}_fallback(const $REAL u_lin[${P}_NU], $REAL u[${P}_NU]) {
    const int H = ${P}_MAX_HORIZON, m = ${P}_NU;
    int i, any = 0, feasible;
    if (!${P}_failed && ${P}_solve(H, &feasible)) {
        ${P}_horizon_v = H;
        ${P}_store(${P}_cand, ${P}_SOLVER->solution->y);
        ${P}_status_v = ${P}_STATUS_INFEASIBLE;
        ${P}_first(${P}_cand, u);
        return;
    }
    ${P}_status_v = ${P}_STATUS_SOLVER_FAILED;
    ${P}_horizon_v = 0;
    ${P}_have_warm = 0;
    if (${P}_have_plan) {
        for (i = m; i < H * m; ++i) {
            if (${P}_plan[i] != 0) {
                any = 1;
            }
        }
    }
    if (any) {
        ${P}_first(${P}_plan + m, u);
        for (i = 0; i < (H - 1) * m; ++i) {
            ${P}_plan[i] = ${P}_plan[i + m];
        }
        for (i = (H - 1) * m; i < H * m; ++i) {
            ${P}_plan[i] = 0;
        }
        return;
    }
    ${P}_have_plan = 0;
    for (i = 0; i < m; ++i) {
        u[i] = u_lin[i];
    }
    ${P}_saturate(u);
}

static void ${P}_min_time(const $REAL e[${P}_NX], const $REAL u_lin[${P}_NU], $REAL u[${P}_NU]) {
    const int H = ${P}_MAX_HORIZON;
    int lo = 1, hi = H, probe, stride, mid, i;
    $REAL xs[${P}_NX];
    for (i = 0; i < ${P}_NX; ++i) {
        xs[i] = e[i] / ${P}_xscale[i];
        ${P}_w0[i] = xs[i];
    }
    {
        $REAL r[${P}_NX];
        ${P}_call1(${P}_cg_rhs, xs, r, 0);
        for (i = 0; i < ${P}_NX; ++i) {
            ${P}_rhs[i] = r[i];
        }
    }
    if (${P}_have_warm) {
        osqp_warm_start(${P}_SOLVER, ${P}_warm_x, ${P}_warm_y);
    }

    ${P}_have_best = 0;
    ${P}_failed = 0;
    if (${P}_horizon_v != 0) {
        probe = ${P}_horizon_v - 1 > 1 ? ${P}_horizon_v - 1 : 1;
        stride = 1;
        lo = probe;
        while (probe < H) {
            if (${P}_attempt(probe)) {
                hi = probe;
                break;
            }
            lo = probe + 1;
            probe = lo + stride < H ? lo + stride : H;
            stride *= 2;
        }
    }
    if (!${P}_have_best) {
        if (!${P}_attempt(H)) {
            ${P}_fallback(u_lin, u);
            return;
        }
        hi = H;
    }
    while (lo < hi) {
        mid = (lo + hi) / 2;
        if (${P}_attempt(mid)) {
            hi = mid;
        } else {
            lo = mid + 1;
        }
    }
    ${P}_horizon_v = ${P}_best_steps;
    ${P}_store(${P}_best_x, ${P}_best_y);
    ${P}_status_v = ${P}_STATUS_MIN_TIME;
    ${P}_first(${P}_best_x, u);
}

int ${P}_step(const $REAL x[${P}_NX], $REAL u[${P}_NU]) {
    $REAL u_lin[${P}_NU];
    int j, inside = 1;
    ${P}_solves_v = 0;
    if (!${P}_finite(x)) {
        ${P}_status_v = ${P}_STATUS_SOLVER_FAILED;
        ${P}_zero(u);
        return ${P}_ERR_NONFINITE;
    }
    ${P}_call1(${P}_cg_terminal, x, u_lin, 0);
    for (j = 0; j < ${P}_NU; ++j) {
        if (fabs(u_lin[j]) > ${P}_umax[j] * (1 + ${P}_BOUND_RTOL)) {
            inside = 0;
        }
    }
    if (${P}_in_terminal && inside) {
        ${P}_status_v = ${P}_STATUS_TERMINAL;
        for (j = 0; j < ${P}_NU; ++j) {
            u[j] = u_lin[j];
        }
        ${P}_saturate(u);
        return ${P}_OK;
    }
    if (${P}_admissible(x)) {
        ${P}_in_terminal = 1;
        ${P}_horizon_v = 0;
        ${P}_have_plan = 0;
        ${P}_status_v = ${P}_STATUS_TERMINAL;
        for (j = 0; j < ${P}_NU; ++j) {
            u[j] = u_lin[j];
        }
        ${P}_saturate(u);
        return ${P}_OK;
    }
    ${P}_in_terminal = 0;
    ${P}_min_time(x, u_lin, u);
    return ${P}_OK;
}
"""


def _casadi_functions(P: str, ctrl, qp):
    import casadi as ca

    n = qp.n
    K = np.asarray(ctrl.terminal_gain, dtype=float)
    closed = ctrl.model.A + ctrl.model.B @ K
    Ks = K * qp.x_scale[None, :] / qp.umax[:, None]
    Acl = closed * qp.x_scale[None, :] / qp.x_scale[:, None]
    e = ca.SX.sym("e", n)
    terminal = ca.Function(f"{P}_cg_terminal", [e], [ca.mtimes(ca.DM(K), e)], ["e"], ["u"])
    x = ca.SX.sym("x", n)
    path = ca.Function(f"{P}_cg_path", [x], [ca.mtimes(ca.DM(Ks), x), ca.mtimes(ca.DM(Acl), x)],
                       ["x"], ["kx", "xnext"])
    rhs = ca.Function(f"{P}_cg_rhs", [x], [ca.mtimes(ca.DM(qp.As), x)], ["x"], ["r"])
    return (terminal, path, rhs)


def _body(ctrl, P: str, use_float: bool):
    """The old NAME.c body and the casadi functions it calls."""
    import sys

    from deadbeat.synthesis._export_names import c_array, c_number

    sat = sys.modules[__name__]
    qp = ctrl.qp
    real = "float" if use_float else "double"
    funcs = _casadi_functions(P, ctrl, qp)
    sizes = [f.sz_arg() for f in funcs], [f.sz_res() for f in funcs], \
        [f.sz_iw() for f in funcs], [f.sz_w() for f in funcs]
    nil = bool(getattr(ctrl, "_nilpotent", False))
    limit = ctrl.n if nil else 100 * ctrl.terminal_horizon * ctrl.n
    body = Template(_BODY).substitute(
        P=P,
        REAL=real,
        MODE=ctrl.mode,
        NZ=qp.n_variables,
        NC=qp.n_constraints,
        H=qp.horizon,
        FEAS=c_number(sat.FEASIBILITY_TOL),
        DECAY=c_number(sat.PATH_DECAY),
        RTOL=c_number(sat.BOUND_RTOL),
        CERT=c_number(sat.CERTIFICATE_RTOL),
        PROBE=int(sat.PROBE_ITERATIONS),
        BUDGET=int(qp.settings["max_iter"]),
        CHECK_COLD=int(qp.settings.get("check_termination", 25)),
        WARM=WARM_CHECKED_ITERATIONS,
        LIMIT=limit,
        NIL=int(nil),
        UMAX=c_array(qp.umax, use_float=use_float),
        XSCALE=c_array(qp.x_scale, use_float=use_float),
        AS=c_array(np.asarray(qp.As).ravel(), use_float=use_float),
        BS=c_array(np.asarray(qp.Bs).ravel(), use_float=use_float),
        PIVOT=c_number(1e-12 if not use_float else 1e-7, use_float=use_float),
        BTOL=c_number(POLISH_BOUND_TOL, use_float=use_float),
        ITERS=POLISH_ITERS,
        RESTOL=c_number(POLISH_RESIDUAL_TOL_FLOAT if use_float else POLISH_RESIDUAL_TOL,
                        use_float=use_float),
        SZARG=max(1, *sizes[0]),
        SZRES=max(2, *sizes[1]),
        SZIW=max(1, *sizes[2]),
        SZW=max(1, *sizes[3]),
    )
    return body, funcs


def write_osqp_export(model, out_dir, *, umax: float, mode: str, x0, prefix: str = "base",
                      controller=None) -> Path:
    """The old generated folder (controller, plant step, OSQP's sources in ``osqp/``)."""
    import casadi

    from deadbeat import __version__
    from deadbeat.synthesis import _export_casadi as cgen
    from deadbeat.synthesis import _export_templates as tpl
    from deadbeat.synthesis._export_names import c_comment_text

    ctrl = controller or OsqpSaturatingController(model, umax=umax, mode=mode)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    body, funcs = _body(ctrl, prefix, False)
    spec = tpl.CSpec(
        prefix=prefix, controller="saturating", nx=model.n, nu=model.m, dt=model.dt,
        use_float=False, umax=ctrl.umax, model_name=c_comment_text(model.name),
        state_names=tuple(model.states), input_names=tuple(model.inputs), units="",
        state_definition="", x0=np.asarray(x0, float), example_steps=60,
        tool_version=__version__, casadi_version=casadi.__version__,
        extra_header=Template(_HEADER).substitute(P=prefix, H=ctrl.qp.horizon))
    law = cgen.generate(list(funcs), prefix=f"{prefix}_cg", use_float=False)
    plant = cgen.generate([cgen.linear_step_function(f"{prefix}_cg_plant", model.A, model.B)],
                          prefix=f"{prefix}_cgp", use_float=False)
    files = {
        f"{prefix}.h": tpl.header(spec),
        f"{prefix}.c": tpl.source(spec, law, body=body),
        f"{prefix}_plant.h": tpl.plant_header(spec),
        f"{prefix}_plant.c": tpl.plant_source(spec, plant, plant.sizes[f"{prefix}_cg_plant"]),
    }
    for name, text in files.items():
        (out / name).write_text(text)
    for name, data in _osqp_code(ctrl.qp, prefix, False).items():
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_bytes(data)
    return out


def build_osqp_example(folder: Path, main_source: str, exe: Path, *, prefix: str = "base",
                       cc: str = "cc") -> Path:
    """Compile ``main_source`` against the old folder: OSQP's sources with its own flags."""
    folder = Path(folder)
    incs = [f"-I{folder / d}" for d in ("osqp/inc/public", "osqp/inc/private", "osqp")]
    work = Path(tempfile.mkdtemp(prefix="osqp-baseline-"))
    try:
        objs = []
        for i, src in enumerate(sorted((folder / "osqp").rglob("*.c"))):
            obj = work / f"o{i}.o"
            subprocess.run([cc, *OSQP_WARNING_FLAGS, *incs, "-c", str(src), "-o", str(obj)],
                           check=True, capture_output=True)
            objs.append(str(obj))
        main = work / "main.c"
        main.write_text(main_source)
        subprocess.run([cc, "-std=c99", "-O2", f"-I{folder}", *incs, str(folder / f"{prefix}.c"),
                        str(folder / f"{prefix}_plant.c"), str(main), *objs, "-o", str(exe),
                        "-lm"], check=True, capture_output=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return exe
