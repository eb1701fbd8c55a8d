"""A saturation-aware terminal controller: the paper's open problem, in feedback form.

The paper's deadbeat loop ``u = sat(G e)`` limit-cycles once the actuator
saturates. :class:`SaturatingController` never asks for more than ``umax``
and brings the error to zero in minimum or near-minimum time:

- **far from the endpoint**, a receding-horizon minimum-time step. At each
  sample it finds the shortest horizon ``N`` for which a sequence with
  ``|u_i| <= umax_i`` reaches ``e = 0`` (searching from the previous horizon
  minus one, which is the answer whenever the model is exact), and applies the
  first control of the minimum-norm such sequence;
- **near the endpoint**, once a linear terminal law ``u = K e`` stays within
  the bounds along the whole path it will follow from the current error (on
  the design model), it switches to that law: the deadbeat gain in
  ``mode="time-optimal"``, or, in ``mode="robust"`` (the default), the
  receding minimum-norm law over a longer horizon ``H`` (``terminal_horizon``),
  a linear gain that is much less aggressive and tolerates model error.

Every step solves one quadratic program with a **fixed structure** (OSQP,
warm-started): the horizon ``N`` and the error enter only through the bound
vectors, so the same problem can be generated as C (OSQP code generation) for
the robot's controller board. :class:`SaturatingQP` documents the layout.
A horizon is feasible when the QP's terminal slack is zero; an infeasible one
is recognized early by an exact separating-direction certificate built from
the solver's multipliers (:meth:`SaturatingQP.infeasibility_certificate`).
Failures never raise mid-run: the step falls back and says so in ``status``
(:data:`STATUSES`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ..errors import ModelError
from ._controller import saturate

__all__ = [
    "SaturatingController",
    "SaturatingQP",
    "MODES",
    "STATUSES",
    "minimum_norm_gain",
    "robust_terminal_gain",
]

#: The presets between time-optimal and robust.
MODES = ("robust", "time-optimal")

#: The statuses a step reports (``controller.status``), in words a caller can act on.
STATUSES = {
    "min-time": "receding-horizon minimum-time step: the target is reachable in `horizon` steps",
    "terminal": "the linear terminal law, unsaturated along its predicted path",
    "infeasible": (
        "fallback: the target is not reachable within max_horizon steps; the command is the "
        "bounded sequence that leaves the smallest error at max_horizon (best reduction)"
    ),
    "solver-failed": (
        "fallback: the QP solver did not converge; the command is the previous plan shifted by "
        "one sample, or the saturated terminal law when there is none"
    ),
}

#: Default terminal horizon of the robust preset, in multiples of the controllability index.
#: Two indices (8 steps on ``experiment``) keep the plain law's peak gain near a quarter of the
#: deadbeat gain's while its closed loop still settles within a few belt periods; of 1-5
#: indices it had the smallest worst-case closed-loop spectral radius over belt-mode errors
#: (one index, the deadbeat gain itself, is unstable under a 5% frequency error).
ROBUST_HORIZON_FACTOR = 2

#: Default relative uncertainty (frequency, decay rate) of the lightly damped modes that the
#: robust preset's terminal gain is designed for (:func:`robust_terminal_gain`): what an
#: identified belt mode is typically known to (10% in frequency, 20% in decay rate).
DEFAULT_UNCERTAINTY = (0.10, 0.20)

#: Nelder-Mead iterations of the robust terminal-gain design (it converges in ~1000 on 4 x 1).
ROBUST_GAIN_ITERATIONS = 3000

#: Default largest horizon when ``max_horizon`` is not given: this many controllability
#: indices, at least ``MIN_MAX_HORIZON``. 64 covers the 55-step 3000/1000-count move on
#: ``experiment`` with margin; farther errors get the ``"infeasible"`` fallback (best
#: reduction) until they come within reach.
MIN_MAX_HORIZON = 64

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

#: Relative slack on ``|K x| <= umax`` in the terminal-law admission test (rounding only).
BOUND_RTOL = 1e-9


def _umax(model, umax) -> np.ndarray:
    if umax is None:
        umax = model.recorded_limits()
        if umax is None:
            raise ModelError(
                f"umax is needed: model '{model.name}' records no input limits "
                "(meta 'umax' or 'dac_limit')"
            )
    try:
        arr = np.broadcast_to(np.asarray(umax, dtype=float), (model.m,)).copy()
    except ValueError:
        raise ModelError(
            f"umax must be one number or {model.m} (one per input), got {umax!r}"
        ) from None
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ModelError(f"umax must be positive finite numbers, got {arr.tolist()}")
    return arr


def _horizon(value, name: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ModelError(f"{name} must be an integer number of steps, got {value!r}")
    if value < low:
        raise ModelError(f"{name} must be at least {low} steps, got {value}")
    return int(value)


def _controllability_index(A: np.ndarray, B: np.ndarray) -> int:
    from ._deadbeat import deadbeat_gain

    return deadbeat_gain(A, B).index


def minimum_norm_gain(A, B, horizon: int, *, umax=None) -> np.ndarray:
    """The receding minimum-norm law over ``horizon`` steps, as a gain ``u = K e``.

    At each sample the minimum-norm sequence (in ``u / umax``) that brings
    ``e`` to zero in ``horizon`` steps is computed and its first control
    applied; that map is linear in ``e``. For ``horizon`` equal to the
    controllability index of a single-input system it is the deadbeat gain;
    longer horizons give smaller commands and slower, better-damped closed
    loops (a receding-horizon law with a terminal equality constraint, so the
    closed loop is stable).

    Parameters
    ----------
    A : (n, n) array_like
    B : (n, m) array_like
    horizon : int
        At least the controllability index.
    umax : float or (m,) array_like, optional
        Input scaling of the norm (default 1).

    Returns
    -------
    (m, n) ndarray
        ``K`` in the paper's sign convention (``u = K e``).

    Raises
    ------
    ModelError
        ``horizon`` is not a positive integer, or too short to reach zero.

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat.synthesis import minimum_norm_gain
    >>> A, B = np.array([[1.0, 1.0], [0.0, 1.0]]), np.array([[0.5], [1.0]])
    >>> K = minimum_norm_gain(A, B, 2)   # two steps: the deadbeat gain
    >>> bool(np.abs(np.linalg.matrix_power(A + B @ K, 2)).max() < 1e-12)
    True
    """
    A = np.atleast_2d(np.asarray(A, dtype=float))
    B = np.asarray(B, dtype=float)
    B = B.reshape(-1, 1) if B.ndim == 1 else B
    n, m = B.shape
    horizon = _horizon(horizon, "horizon", 1)
    scale = np.ones(m) if umax is None else np.broadcast_to(np.asarray(umax, float), (m,))
    Bs = B * scale
    # C = [A^(H-1) B, ..., A B, B] (u(0) first), target  C v = -A^H e
    blocks = []
    P = np.eye(n)
    for _ in range(horizon):
        blocks.append(P @ Bs)
        P = A @ P
    C = np.hstack(blocks[::-1])
    if np.linalg.matrix_rank(C) < n:
        raise ModelError(
            f"horizon {horizon} is too short: {horizon} steps do not reach every state "
            f"(reachability rank {np.linalg.matrix_rank(C)} of {n})"
        )
    K = -(np.linalg.pinv(C) @ P)[:m]
    return K * scale[:, None]


def _mode_family(model, frequency: float, decay: float) -> np.ndarray:
    """``A`` with every lightly damped pair's frequency and decay rate scaled, on a 3 x 3 grid.

    ``s = log(lambda) / dt`` of each lightly damped eigenvalue pair gets ``Im s`` times
    ``1 + {-frequency, 0, +frequency}`` and ``Re s`` times ``1 + {-decay, 0, +decay}``; the
    pair's eigenvectors and every other eigenvalue stay (ordered real Schur form and a
    Sylvester equation split the pair off, which also works for a defective rigid body).
    Returns ``(k, n, n)``; ``k = 1`` (the model) when there is no lightly damped mode.
    """
    import scipy.linalg

    from ._shaping import MAX_DAMPING, RIGID_TOL

    A, dt = model.A, model.dt

    def light(re, im):
        lam = complex(re, im)
        if abs(im) < RIGID_TOL or abs(lam - 1) < RIGID_TOL or lam == 0:
            return False
        s = np.log(lam) / dt
        return -s.real / abs(s) < MAX_DAMPING

    T, Z, r = scipy.linalg.schur(A, output="real", sort=lambda re, im: not light(re, im))
    n = A.shape[0]
    if r == n:
        return A[None].copy()
    X = scipy.linalg.solve_sylvester(T[:r, :r], -T[r:, r:], -T[:r, r:])
    S = np.eye(n)
    S[:r, r:] = X
    left = Z @ S
    right = np.linalg.solve(S, Z.T)
    lam, W = np.linalg.eig(T[r:, r:])
    s0 = np.log(lam.astype(complex)) / dt
    family = []
    for f in (-frequency, 0.0, frequency):
        for d in (-decay, 0.0, decay):
            s = s0.real * (1 + d) + 1j * s0.imag * (1 + f)
            D = np.zeros((n, n))
            D[:r, :r] = T[:r, :r]
            D[r:, r:] = (W @ np.diag(np.exp(s * dt)) @ np.linalg.inv(W)).real
            family.append(left @ D @ right)
    return np.array(family)


def _uncertainty(value) -> tuple[float, float]:
    try:
        frequency, decay = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ModelError(
            f"uncertainty must be (frequency, decay) fractions, got {value!r}"
        ) from None
    if not (0 <= frequency < 1 and 0 <= decay < 1):
        raise ModelError(f"uncertainty fractions must be in [0, 1), got {value!r}")
    return frequency, decay


def robust_terminal_gain(model, *, horizon: int, uncertainty=(0.10, 0.20), umax=None
                         ) -> np.ndarray:
    """A terminal gain for the robust preset: fastest worst-case decay over a mode uncertainty.

    Starts from the receding minimum-norm gain over ``horizon``
    (:func:`minimum_norm_gain`) and minimizes, by Nelder-Mead over a
    per-entry scaling of it, the largest closed-loop spectral radius over the
    design model with its lightly damped modes' frequency off by
    ``-+uncertainty[0]`` and decay rate by ``-+uncertainty[1]`` (a 3 x 3 grid,
    nominal included). Never worse than the starting gain on that grid; a
    model without lightly damped modes keeps the minimum-norm gain.

    Parameters
    ----------
    model : DiscreteModel
    horizon : int
        Horizon of the starting minimum-norm law.
    uncertainty : (float, float)
        Relative frequency and decay-rate uncertainty of the lightly damped modes.
    umax : float or (m,) array_like, optional
        Input scaling of the minimum-norm start.

    Returns
    -------
    (m, n) ndarray

    Raises
    ------
    ModelError
        ``uncertainty`` is not two fractions in ``[0, 1)``, or ``horizon`` is not
        a positive integer or too short to reach zero.

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import minimum_norm_gain, robust_terminal_gain
    >>> m = load_model("experiment")
    >>> K = robust_terminal_gain(m, horizon=8)
    >>> bool(np.abs(np.linalg.eigvals(m.A + m.B @ K)).max() < 1)
    True
    """
    import scipy.optimize

    frequency, decay = _uncertainty(uncertainty)
    K0 = minimum_norm_gain(model.A, model.B, horizon, umax=umax)
    family = _mode_family(model, frequency, decay)
    if family.shape[0] == 1 or (frequency == 0 and decay == 0):
        return K0
    B = model.B

    def worst(p: np.ndarray) -> float:
        closed = family + (B @ (p.reshape(K0.shape) * K0))[None]
        return float(np.abs(np.linalg.eigvals(closed)).max())

    start = np.ones(K0.size)
    res = scipy.optimize.minimize(worst, start, method="Nelder-Mead",
                                  options={"maxiter": ROBUST_GAIN_ITERATIONS, "xatol": 1e-6,
                                           "fatol": 1e-9})
    if not np.all(np.isfinite(res.x)) or worst(res.x) >= worst(start):
        return K0
    return res.x.reshape(K0.shape) * K0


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


class SaturatingController:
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
    >>> from deadbeat.synthesis import SaturatingController
    >>> model = load_model("experiment")
    >>> c = SaturatingController(model, umax=1300, mode="time-optimal")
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
        from ._deadbeat import deadbeat_gain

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
                    model, horizon=self.terminal_horizon, uncertainty=self.uncertainty,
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
        return (f"SaturatingController(model={self.model.name!r}, umax={self.umax.tolist()}, "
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
