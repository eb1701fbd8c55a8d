"""A saturation-aware terminal controller: the paper's open problem, in feedback form.

The paper's deadbeat loop ``u = sat(G e)`` limit-cycles once the actuator
saturates. :class:`SaturatingController` never asks for more than ``umax``
and brings the error to zero in minimum or near-minimum time:

- **far from the endpoint**, a receding-horizon minimum-time step. At each
  sample it finds the shortest horizon ``N`` for which a sequence with
  ``|u_i| <= umax_i`` reaches ``e = 0`` (proven both ways: the sequence for
  ``N``, an infeasibility certificate for ``N - 1``), and applies the first
  control of the minimum-norm such sequence;
- **near the endpoint**, once a linear terminal law ``u = G e`` stays within
  the bounds along the whole path it will follow from the current error (on
  the design model), it switches to that law: the deadbeat gain in
  ``mode="time-optimal"``, or, in ``mode="robust"`` (the default), the
  receding minimum-norm law over a longer horizon ``H`` (``terminal_horizon``),
  a linear gain that is much less aggressive and tolerates model error.

Every step is solved exactly on the problem's own structure
(:class:`~deadbeat.synthesis.SaturatingDual`): the minimum-norm bounded
sequence is ``clip(M_N' mu)`` for the ``n`` multipliers ``mu`` of its dual,
found by semismooth Newton in a few iterations of ``O(N m n)`` work; a
direction along which the dual falls without bound proves a horizon
unreachable, and the same direction answers for every shorter horizon. The
previous step's multiplier and certificate are the warm start (exact on the
design model). The work per step has a hard cap
(:data:`~deadbeat.synthesis._dual.STEP_ITERATIONS`), no allocation beyond a few
small arrays, and the generated C runs the same algorithm. Failures never
raise mid-run: the step falls back and says so in ``status`` (:data:`STATUSES`).
"""

from __future__ import annotations

import numpy as np

from .. import _linear
from .._checks import as_count, as_limits, one_of, renamed
from ..errors import ArgumentError, ModelError
from ._controller import saturate
from ._dual import NEWTON_ITERATIONS, SaturatingDual

__all__ = [
    "SaturatingController",
    "MODES",
    "STATUSES",
    "minimum_norm_gain",
    "robust_terminal_gain",
    "admissibility_rows",
]

#: The presets between time-optimal and robust.
MODES = ("robust", "time-optimal")

#: The statuses a step reports (``controller.status``), in words a caller can act on.
STATUSES = {
    "min-time": ("receding-horizon minimum-time step: the target is reachable in `horizon` "
                 "steps and not in one fewer (proven both ways, unless the step's iteration "
                 "budget ran out first: then the shortest reachable horizon it found)"),
    "terminal": "the linear terminal law, unsaturated along its predicted path",
    "infeasible": (
        "fallback: the target is not reachable within max_horizon steps; the command is the "
        "bounded sequence that leaves the smallest terminal error at max_horizon (best "
        "reduction)"
    ),
    "solver-failed": (
        "fallback: the step's iteration budget ran out before any horizon was proven "
        "reachable or max_horizon unreachable (or the error was not finite); the command is "
        "the previous plan shifted by one sample, or the saturated terminal law when there "
        "is none"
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

#: Relative slack on ``|G x| <= umax`` in the terminal-law admission test (rounding only).
BOUND_RTOL = 1e-9

#: Most samples of the terminal law's path the admission test checks. The test is exact with
#: the number :func:`admissibility_rows` proves enough (3-60 on the library's laws); only a
#: closed loop that is not stable, or decays too slowly to prove it within this many samples,
#: is checked over this many (40 s at 5 ms).
MAX_ADMISSIBILITY_ROWS = 8000


def _umax(model, umax) -> np.ndarray:
    if umax is None:
        umax = model.recorded_limits()
        if umax is None:
            raise ModelError(
                f"umax is needed: model '{model.name}' records no input limits "
                "(meta 'umax' or 'dac_limit')"
            )
    return as_limits(umax, model.m, "umax").copy()


def _horizon(value, name: str, low: int) -> int:
    return as_count(value, name, minimum=low, what="steps")


def _terminal_horizon(value) -> int:
    if value is None:
        raise ArgumentError("terminal_horizon is required (steps of the terminal law)")
    return _horizon(value, "terminal_horizon", 1)


def minimum_norm_gain(A, B, terminal_horizon: int | None = None, *, umax=None,
                      horizon: int | None = None) -> np.ndarray:
    """The receding minimum-norm law over ``terminal_horizon`` steps, as a gain ``u = G e``.

    At each sample the minimum-norm sequence (in ``u / umax``) that brings
    ``e`` to zero in ``terminal_horizon`` steps is computed and its first control
    applied; that map is linear in ``e``. For ``terminal_horizon`` equal to the
    controllability index of a single-input system it is the deadbeat gain;
    longer horizons give smaller commands and slower, better-damped closed
    loops (a receding-horizon law with a terminal equality constraint, so the
    closed loop is stable).

    Parameters
    ----------
    A : (n, n) array_like
    B : (n, m) array_like
    terminal_horizon : int
        At least the controllability index (required).
    umax : float or (m,) array_like, optional
        Input scaling of the norm (default 1).
    horizon : int, optional
        Deprecated name of ``terminal_horizon`` (warns).

    Returns
    -------
    (m, n) ndarray
        ``G`` in the paper's sign convention (``u = G e``).

    Raises
    ------
    ArgumentError
        ``terminal_horizon`` is not given, not a positive integer, or too short to
        reach zero (an ``ArgumentError`` is a ``ModelError``).

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat.synthesis import minimum_norm_gain
    >>> A, B = np.array([[1.0, 1.0], [0.0, 1.0]]), np.array([[0.5], [1.0]])
    >>> G = minimum_norm_gain(A, B, 2)   # two steps: the deadbeat gain
    >>> bool(np.abs(np.linalg.matrix_power(A + B @ G, 2)).max() < 1e-12)
    True
    """
    A = np.atleast_2d(np.asarray(A, dtype=float))
    B = np.asarray(B, dtype=float)
    B = B.reshape(-1, 1) if B.ndim == 1 else B
    n, m = B.shape
    horizon = _terminal_horizon(renamed(terminal_horizon, horizon, "terminal_horizon",
                                        "horizon"))
    scale = np.ones(m) if umax is None else np.broadcast_to(np.asarray(umax, float), (m,))
    Bs = B * scale
    # C = [A^(H-1) B, ..., A B, B] (u(0) first), target  C v = -A^H e
    C, P = _linear.reachability_matrix(A, Bs, horizon)
    if np.linalg.matrix_rank(C) < n:
        raise ArgumentError(
            f"terminal horizon {horizon} is too short: {horizon} steps do not reach every state "
            f"(reachability rank {np.linalg.matrix_rank(C)} of {n})"
        )
    G = -(np.linalg.pinv(C) @ P)[:m]
    return G * scale[:, None]


def _mode_family(model, frequency: float, decay: float) -> np.ndarray:
    """``A`` with every lightly damped pair's frequency and decay rate scaled, on a 3 x 3 grid.

    ``s = log(lambda) / dt`` of each lightly damped eigenvalue pair gets ``Im s`` times
    ``1 + {-frequency, 0, +frequency}`` and ``Re s`` times ``1 + {-decay, 0, +decay}``; the
    pair's eigenvectors and every other eigenvalue stay (ordered real Schur form and a
    Sylvester equation split the pair off, which also works for a defective rigid body).
    Returns ``(k, n, n)``; ``k = 1`` (the model) when there is no lightly damped mode.
    """
    A, dt = model.A, model.dt
    split = _linear.modal_split(A, lambda lam: _linear.is_lightly_damped(lam, dt))
    if split.r == A.shape[0]:
        return A[None].copy()
    lam, W = np.linalg.eig(split.split)
    s0 = np.log(lam.astype(complex)) / dt
    family = []
    for f in (-frequency, 0.0, frequency):
        for d in (-decay, 0.0, decay):
            s = s0.real * (1 + d) + 1j * s0.imag * (1 + f)
            family.append(split.rebuild((W @ np.diag(np.exp(s * dt)) @ np.linalg.inv(W)).real))
    return np.array(family)


def _uncertainty(value) -> tuple[float, float]:
    try:
        frequency, decay = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ArgumentError(
            f"uncertainty must be (frequency, decay) fractions, got {value!r}"
        ) from None
    if not (0 <= frequency < 1 and 0 <= decay < 1):
        raise ArgumentError(f"uncertainty fractions must be in [0, 1), got {value!r}")
    return frequency, decay


def robust_terminal_gain(model, *, terminal_horizon: int | None = None,
                         uncertainty=(0.10, 0.20), umax=None, horizon: int | None = None
                         ) -> np.ndarray:
    """A terminal gain for the robust preset: fastest worst-case decay over a mode uncertainty.

    Starts from the receding minimum-norm gain over ``terminal_horizon``
    (:func:`minimum_norm_gain`) and minimizes, by Nelder-Mead over a
    per-entry scaling of it, the largest closed-loop spectral radius over the
    design model with its lightly damped modes' frequency off by
    ``-+uncertainty[0]`` and decay rate by ``-+uncertainty[1]`` (a 3 x 3 grid,
    nominal included). Never worse than the starting gain on that grid; a
    model without lightly damped modes keeps the minimum-norm gain.

    Parameters
    ----------
    model : DiscreteModel
    terminal_horizon : int
        Horizon of the starting minimum-norm law (required).
    uncertainty : (float, float)
        Relative frequency and decay-rate uncertainty of the lightly damped modes.
    umax : float or (m,) array_like, optional
        Input scaling of the minimum-norm start.
    horizon : int, optional
        Deprecated name of ``terminal_horizon`` (warns).

    Returns
    -------
    (m, n) ndarray

    Raises
    ------
    ArgumentError
        ``uncertainty`` is not two fractions in ``[0, 1)``, or ``terminal_horizon``
        is not given, not a positive integer or too short to reach zero.

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import minimum_norm_gain, robust_terminal_gain
    >>> m = load_model("experiment")
    >>> G = robust_terminal_gain(m, terminal_horizon=8)
    >>> bool(np.abs(np.linalg.eigvals(m.A + m.B @ G)).max() < 1)
    True
    """
    import scipy.optimize

    frequency, decay = _uncertainty(uncertainty)
    terminal_horizon = renamed(terminal_horizon, horizon, "terminal_horizon", "horizon")
    G0 = minimum_norm_gain(model.A, model.B, terminal_horizon, umax=umax)
    family = _mode_family(model, frequency, decay)
    if family.shape[0] == 1 or (frequency == 0 and decay == 0):
        return G0
    B = model.B

    def worst(p: np.ndarray) -> float:
        closed = family + (B @ (p.reshape(G0.shape) * G0))[None]
        return float(np.abs(np.linalg.eigvals(closed)).max())

    start = np.ones(G0.size)
    res = scipy.optimize.minimize(worst, start, method="Nelder-Mead",
                                  options={"maxiter": ROBUST_GAIN_ITERATIONS, "xatol": 1e-6,
                                           "fatol": 1e-9})
    if not np.all(np.isfinite(res.x)) or worst(res.x) >= worst(start):
        return G0
    return res.x.reshape(G0.shape) * G0



def admissibility_rows(Ks: np.ndarray, Acl: np.ndarray, *, limit: int = MAX_ADMISSIBILITY_ROWS
                       ) -> np.ndarray:
    """The rows ``Ks Acl^k``, ``k < L``, of the terminal law's exact admission test.

    ``x`` is admissible when the law's command stays within its bound along the
    whole closed-loop path, ``|Ks Acl^k x|_inf <= 1`` for every ``k >= 0`` (the
    maximal output-admissible set of Gilbert and Tan). ``L`` samples are enough
    when every later row is implied by the first ``n``: with ``O`` those ``n``
    block rows, ``Ks Acl^k x = Ks Acl^k O^+ (O x)``, so row ``k`` is implied once
    ``beta_k = ||Ks Acl^k O^+||_inf <= 1``. A power ``p`` with ``||Acl^p||_inf < 1``
    bounds every later ``beta`` by ``||Ks||_inf max_{r<p} ||Acl^(j+r) O^+||_inf``; ``L``
    is past the last ``k`` with ``beta_k > 1`` before that bound drops below 1 (at
    least ``n``). A nilpotent (deadbeat) law needs ``n``.

    Parameters
    ----------
    Ks : (m, n) ndarray
        The law, scaled (``|Ks x| <= 1`` is the bound).
    Acl : (n, n) ndarray
        Its closed loop, scaled.
    limit : int
        Largest ``L``; a law whose admission cannot be proven within it (an unstable
        or very slowly decaying closed loop) is checked over ``limit`` samples.

    Returns
    -------
    (L m, n) ndarray

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat.synthesis import admissibility_rows
    >>> Y = admissibility_rows(np.array([[-0.5, -1.0]]), np.array([[1.0, 1.0], [-0.5, 0.0]]))
    >>> Y.shape[1], Y.shape[0] >= 2
    (2, True)
    """
    Ks = np.atleast_2d(np.asarray(Ks, dtype=float))
    Acl = np.asarray(Acl, dtype=float)
    m, n = Ks.shape
    blocks = [Ks]
    for _ in range(n - 1):
        blocks.append(blocks[-1] @ Acl)
    pinv = np.linalg.pinv(np.vstack(blocks))
    # p: a power of the closed loop that contracts in the inf-norm
    power, p = Acl.copy(), 1
    while np.abs(power).sum(axis=1).max() >= 1.0 and p < limit:
        power, p = power @ Acl, p + 1
    contracting = np.abs(power).sum(axis=1).max() < 1.0
    k_norm = float(np.abs(Ks).sum(axis=1).max())
    Z = [pinv]  # Acl^j O^+, a window of p of them
    for _ in range(p - 1):
        Z.append(Acl @ Z[-1])
    znorm = [float(np.abs(z).sum(axis=1).max()) for z in Z]
    last_needed = -1
    j = 0
    while j < limit:
        if float(np.abs(Ks @ Z[0]).sum(axis=1).max()) > 1.0:
            last_needed = j
        if contracting and k_norm * max(znorm) <= 1.0:
            break
        Z.append(Acl @ Z[-1])
        znorm.append(float(np.abs(Z[-1]).sum(axis=1).max()))
        Z.pop(0)
        znorm.pop(0)
        j += 1
    rows = max(n, last_needed + 1) if j < limit else limit
    out = np.empty((rows, m, n))
    Y = Ks.copy()
    for k in range(rows):
        out[k] = Y
        Y = Y @ Acl
    return out.reshape(rows * m, n)


class SaturatingController:
    """Saturation-aware terminal feedback ``u = k(e)``, ``|u_i| <= umax_i``, no limit cycle.

    Far from the endpoint, a receding-horizon minimum-time step; near it, a
    linear terminal law once that law stays unsaturated along its predicted
    path (see the module docstring). Each minimum-time step is solved exactly on
    the problem's structure (:class:`SaturatingDual`), warm-started from the
    previous step's multiplier and certificate.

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
        Largest horizon of the minimum-time search. Default:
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
        The terminal law ``u = G e``.
    dual : SaturatingDual
        The structured problem (scaled model, rows of the reachability matrices).
    admissibility : (L m, n) ndarray
        The rows of the terminal law's admission test (:func:`admissibility_rows`),
        scaled: ``e`` is admissible when ``|admissibility @ (e / x_scale)| <= 1``.
    solves : int
        Horizons tried in the last step.
    iterations : int
        Newton iterations in the last step (at most ``STEP_ITERATIONS +
        NEWTON_ITERATIONS``).

    Raises
    ------
    ArgumentError
        Unknown ``mode``, bad horizons, ``uncertainty`` or ``umax`` (a ``ModelError``).
    ModelError
        No ``umax`` given and the model records none.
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
        one_of(mode, MODES, "mode")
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
                    model, terminal_horizon=self.terminal_horizon, uncertainty=self.uncertainty,
                    umax=self.umax)
        if max_horizon is None:
            max_horizon = max(MIN_MAX_HORIZON, 4 * self.terminal_horizon)
        self.max_horizon = _horizon(max_horizon, "max_horizon", self.index)
        self.dual = SaturatingDual(A, B, self.umax, qp_horizon=self.max_horizon, index=self.index)
        xs = self.dual.x_scale
        Ks = self.terminal_gain * xs[None, :] / self.umax[:, None]
        Acl = (A + B @ self.terminal_gain) * xs[None, :] / xs[:, None]
        self.admissibility = admissibility_rows(Ks, Acl)
        self.admissibility.setflags(write=False)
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
        self.iterations = 0
        self._terminal = False
        self._plan: np.ndarray | None = None  # scaled inputs v(0..H-1) of the last plan
        # the receding warm start: (horizon, multiplier or None, certificate or None)
        self._warm: tuple[int, np.ndarray | None, np.ndarray | None] | None = None
        self._penalized: np.ndarray | None = None  # multiplier of the last best reduction

    @property
    def plan(self) -> np.ndarray | None:
        """The last minimum-time step's plan in command units, ``(horizon, m)`` (``None``: none).

        The bounded sequence that brings the error to zero in ``horizon`` steps on the
        design model (``"min-time"``), or the best reduction (``"infeasible"``); the
        step applied its first row.
        """
        if self._plan is None or self.horizon is None:
            return None
        return self._plan.reshape(-1, self.m)[: self.horizon] * self.umax

    @property
    def plan_multiplier(self) -> np.ndarray | None:
        """The dual multiplier ``mu`` of the last minimum-time plan (``None``: none).

        The plan's scaled inputs are ``clip(M' mu, -1, 1)`` (:class:`SaturatingDual`):
        what proves the plan optimal (its KKT conditions).
        """
        if self._warm is None or self.status != "min-time":
            return None
        return self._warm[1]

    def __repr__(self) -> str:
        return (f"SaturatingController(model={self.model.name!r}, umax={self.umax.tolist()}, "
                f"mode={self.mode!r}, terminal_horizon={self.terminal_horizon}, "
                f"max_horizon={self.max_horizon})")

    # ------------------------------------------------------------ the law
    def terminal_admissible(self, e) -> bool:
        """Whether the terminal law stays within ``umax`` along its whole predicted path from ``e``.

        The path is the design model's closed loop ``e(k+1) = (A + B G) e(k)``;
        the test is exact over every sample of it (:func:`admissibility_rows`).
        """
        x = np.asarray(e, dtype=float) / self.dual.x_scale
        return float(np.abs(self.admissibility @ x).max()) <= 1.0 + BOUND_RTOL

    def make_step(self, e) -> np.ndarray:
        """The command for the error ``e``: ``|u_i| <= umax_i``, never an exception mid-run.

        ``status`` tells what the step did (:data:`STATUSES`).
        """
        e = np.asarray(e, dtype=float).reshape(-1)
        if e.size != self.n:
            raise ArgumentError(f"e must have {self.n} entries, got {e.size}")
        self.solves = 0
        self.iterations = 0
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
            self._warm = None
            self.status = "terminal"
            return saturate(u_lin, self.umax)
        self._terminal = False
        return self._min_time_step(e, u_lin)

    # ------------------------------------------------------------ the minimum-time step
    def _min_time_step(self, e: np.ndarray, u_lin: np.ndarray) -> np.ndarray:
        dual = self.dual
        H = self.max_horizon
        R = dual.targets(e / dual.x_scale)
        if self._warm is None:
            found = dual.search(R)
        else:
            steps, mu, cert = self._warm
            found = dual.search(R, mu=mu, probe=max(steps - 1, 1), direction=cert)
        self.solves, self.iterations = found.solves, found.iterations
        if found.horizon is not None:
            steps = found.horizon
            self._keep(found.mu, steps)
            self._warm = (steps, found.mu, found.certificate)
            self.status = "min-time"
            return self._first()
        if found.lower > H:  # H proven unreachable (or undecided: never used as reachable)
            best = dual.solve(R[H], H, self._penalized, iterations=NEWTON_ITERATIONS,
                              penalized=True)
            self.solves += 1
            self.iterations += best.iterations
            if best.status == "reachable":  # converged
                self._keep(best.mu, H)
                self._penalized = best.mu
                self._warm = (H + 1, None, found.certificate)
                self.status = "infeasible"
                return self._first()
        return self._fallback(u_lin)

    def _keep(self, mu: np.ndarray, steps: int) -> None:
        self.horizon = steps
        plan = np.zeros((self.max_horizon, self.m))
        plan[:steps] = self.dual.plan(mu, steps)
        self._plan = plan.reshape(-1)

    def _first(self) -> np.ndarray:
        return saturate(self._plan[: self.m] * self.umax, self.umax)

    def _fallback(self, u_lin: np.ndarray) -> np.ndarray:
        self.status = "solver-failed"
        self.horizon = None
        self._warm = None
        self._penalized = None
        if self._plan is not None and np.any(self._plan[self.m:]):
            v = self._plan[self.m: 2 * self.m].copy()
            self._plan = np.concatenate([self._plan[self.m:], np.zeros(self.m)])
            return saturate(v * self.umax, self.umax)
        self._plan = None
        return saturate(u_lin, self.umax)
