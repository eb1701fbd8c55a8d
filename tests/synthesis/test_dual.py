"""The saturating controller's structured solver against independent references.

The horizon a step uses is checked against the minimum-time LP (HiGHS, through
``MinimumTimeSearch`` and ``MinimaxProblem``), the command against the bounded
minimum-norm QP solved by OSQP to 1e-12 and polished, the best-reduction
fallback against a bounded least-squares problem solved by cvxpy, and the
terminal law's admission test against the simulated closed-loop path. The
errors are drawn at random (hypothesis, derandomized in CI) on ``experiment``,
``belt-drive`` and ``two-link-belt`` (two inputs, separate limits).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from deadbeat.models import load_model
from deadbeat.synthesis import (
    MinimaxProblem,
    MinimumTimeSearch,
    SaturatingController,
    SaturatingDual,
    admissibility_rows,
)
from deadbeat.synthesis._dual import (
    CERTIFICATE_RTOL,
    FEASIBILITY_TOL,
    STEP_ITERATIONS,
    _exact_line_search,
    _floored_cholesky_solve,
)

MODELS = ("experiment", "belt-drive", "two-link-belt")
#: The command must equal the reference QP solution to this fraction of umax (the issue).
COMMAND_ATOL = 1e-7
#: The LP decides "reachable" at a minimax value up to 1 + this (its own rounding margin).
LP_RTOL = 1e-9


@pytest.fixture(scope="module")
def setups():
    """Per model: the time-optimal controller and an LP minimum-time search to its horizon."""
    out = {}
    for name in MODELS:
        model = load_model(name)
        c = SaturatingController(model, mode="time-optimal")
        out[name] = (model, c, MinimumTimeSearch(model, c.umax, max_horizon=c.max_horizon))
    return out


def reference_qp(dual: SaturatingDual, w0: np.ndarray, steps: int) -> np.ndarray | None:
    """``min 1/2 |v|^2  s.t.  M_N v = r_N, |v| <= 1`` by OSQP (polished), else by Clarabel.

    ``v`` in the dual's order (last command first, as ``dual.rows``). Rows of the
    equality are normalized. OSQP's answer is taken when its polish solved the active
    set exactly, or its residuals are below 1e-10 (the objective is 1-strongly convex,
    so ``v`` is then off by no more than about that); otherwise the interior-point
    solver Clarabel (through cvxpy, tolerances 1e-12) answers. An answer counts only
    when it meets the terminal condition to ``FEASIBILITY_TOL`` itself (on
    ill-conditioned problems ADMM's small residuals still leave ``v`` off by 1e-6).
    ``None`` when neither solves it so (it happens on the two-input model's flattest
    reachable sets, Gram condition numbers near 1e9: OSQP may then even report a
    reachable target infeasible).
    """
    import cvxpy as cp
    import osqp

    M = dual.rows[: steps * dual.m].T
    r = -dual.powers[steps] @ w0
    scale = 1.0 / np.linalg.norm(M, axis=1)
    Ms, rs = M * scale[:, None], r * scale
    nv = M.shape[1]
    A = sp.vstack([sp.csc_matrix(Ms), sp.identity(nv)], format="csc")
    lo = np.concatenate([rs, -np.ones(nv)])
    hi = np.concatenate([rs, np.ones(nv)])
    solver = osqp.OSQP()
    solver.setup(sp.identity(nv, format="csc"), np.zeros(nv), A, lo, hi, eps_abs=1e-11,
                 eps_rel=1e-11, polishing=True, max_iter=1_000_000, verbose=False)
    res = solver.solve(raise_error=False)
    tol = FEASIBILITY_TOL * max(1.0, float(np.abs(r).max()))

    def accurate(v) -> bool:
        return bool(np.abs(M @ v - r).max() <= tol and np.abs(v).max() <= 1 + 1e-12)

    if str(res.info.status).lower() == "solved" and (
            res.info.status_polish == 1 or max(res.info.prim_res, res.info.dual_res) < 1e-10):
        if accurate(res.x):
            return np.asarray(res.x, dtype=float)
    v = cp.Variable(nv)
    problem = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(v)), [Ms @ v == rs, cp.abs(v) <= 1])
    try:
        problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12,
                      max_iter=500)
    except cp.error.SolverError:
        return None
    if problem.status != "optimal" or not accurate(v.value):
        return None
    return np.asarray(v.value, dtype=float)


def assert_kkt(dual: SaturatingDual, w0: np.ndarray, steps: int, mu: np.ndarray) -> None:
    """The optimality conditions of the bounded minimum-norm QP, in extended precision.

    ``v`` is optimal exactly when it meets ``M v = r`` and ``v = clip(M' mu)`` for some
    ``mu`` (the QP's KKT conditions: the free entries are ``M' mu``, the others sit at the
    bound on the side ``M' mu`` points to). Checked from the unscaled powers of ``A``.
    """
    T = dual.rows[: steps * dual.m].astype(np.longdouble)
    c = T @ np.asarray(mu, dtype=np.longdouble)
    v = np.clip(c, -1, 1)
    r = -(dual.powers[steps].astype(np.longdouble) @ np.asarray(w0, dtype=np.longdouble))
    scale = max(1.0, float(np.abs(r).max()))
    assert float(np.abs(v @ T - r).max()) <= 1e-9 * scale * 1.01


def assert_plan_reaches(model, c, e, plan) -> None:
    """A scaled plan is within its bounds and meets ``x(N) = 0`` to ``FEASIBILITY_TOL``."""
    assert np.all(np.abs(plan) <= 1)
    A = model.A.astype(np.longdouble)
    B = (model.B * c.umax).astype(np.longdouble)
    x = e.astype(np.longdouble)
    for v in plan:
        x = A @ x + B @ v.astype(np.longdouble)
    steps = plan.shape[0]
    r = -(c.dual.powers[steps] @ (e / c.dual.x_scale))
    assert np.abs(np.asarray(x / c.dual.x_scale, float)).max() <= (
        FEASIBILITY_TOL * max(1.0, float(np.abs(r).max())) * 1.01)


def lp_reachable(model, umax, e, steps) -> bool:
    return MinimaxProblem(model, steps, umax, backend="highs").value(e) <= 1 + LP_RTOL


def _draw_error(model, c, seed: int, magnitude: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.normal(size=model.n) * c.dual.x_scale * 10.0**magnitude


@pytest.mark.parametrize("name", MODELS)
@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.filter_too_much])
@given(seed=st.integers(0, 2**32 - 1), magnitude=st.floats(-0.3, 1.6))
def test_first_step_uses_the_lp_minimum_time_and_the_exact_command(setups, name, seed,
                                                                   magnitude):
    model, c, search = setups[name]
    e = _draw_error(model, c, seed, magnitude)
    assume(not c.terminal_admissible(e))
    try:
        lp_steps = search.min_steps(e)
    except ValueError:  # beyond max_horizon: the fallback's own test covers it
        assume(False)
    c.reset()
    u = c.make_step(e)
    assert c.status == "min-time"
    assert c.horizon == lp_steps
    # the plan is optimal (its KKT conditions, in extended precision), and the command and
    # the whole plan are the OSQP / cvxpy reference's to 1e-7 of umax wherever one of them
    # solves the problem
    w0 = e / c.dual.x_scale
    assert np.all(np.abs(u) <= c.umax)
    assert_kkt(c.dual, w0, lp_steps, c.plan_multiplier)
    ref = reference_qp(c.dual, w0, lp_steps)
    assume(ref is not None)
    ref = ref.reshape(lp_steps, model.m)[::-1]  # time order
    np.testing.assert_allclose(u / c.umax, ref[0], rtol=0, atol=COMMAND_ATOL)
    np.testing.assert_allclose(c.plan / c.umax, ref, rtol=0, atol=COMMAND_ATOL)


@pytest.mark.parametrize("name", MODELS)
@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.filter_too_much])
@given(seed=st.integers(0, 2**32 - 1), magnitude=st.floats(-0.3, 1.6))
def test_every_horizon_decision_is_proven(setups, name, seed, magnitude):
    # the search's verdicts, checked one by one: its horizon is reachable by the LP, the
    # horizon its certificate refutes is not, and the certificate itself holds when the
    # support function is recomputed from the unscaled model in extended precision
    model, c, search = setups[name]
    e = _draw_error(model, c, seed, magnitude)
    dual = c.dual
    R = dual.targets(e / dual.x_scale)
    found = dual.search(R)
    if found.horizon is None:
        assert found.lower > dual.qp_horizon
        assert not lp_reachable(model, c.umax, e, dual.qp_horizon)
        return
    assert found.proven_minimal
    assert lp_reachable(model, c.umax, e, found.horizon)
    if found.horizon > 1:
        assert not lp_reachable(model, c.umax, e, found.horizon - 1)
        k = found.certified
        d = np.asarray(found.certificate, dtype=np.longdouble) / dual.x_scale  # unscaled
        A = model.A.astype(np.longdouble)
        B = (model.B * c.umax).astype(np.longdouble)
        g, sigma = d.copy(), np.longdouble(0)
        for _ in range(k):
            sigma += np.abs(g @ B).sum()
            g = g @ A
        assert -(g @ e.astype(np.longdouble)) > sigma  # r_k' d > sigma_k(d): no sequence exists


@pytest.mark.parametrize("name", MODELS)
@settings(max_examples=30, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1), steps=st.integers(8, 60),
       log_gap=st.floats(-13.0, -2.0), inside=st.booleans())
def test_the_edge_of_the_reachable_set(setups, name, seed, steps, log_gap, inside):
    # an error put a relative distance 10^log_gap inside or outside the boundary of the
    # steps-sample reachable set (by the LP's minimax value): a horizon is never reported
    # reachable when it is not (beyond FEASIBILITY_TOL), never unreachable when it is, and
    # the verdict comes within the iteration cap outside a band of 1e-8 on the single-input
    # models, 1e-6 on the two-input one (flat reachable sets, Gram condition ~1e9)
    model, c, _ = setups[name]
    e = _draw_error(model, c, seed, 0.0)
    t = MinimaxProblem(model, steps, c.umax, backend="highs").value(e)
    assume(math.isfinite(t) and t > 0)
    gap = 10.0**log_gap
    e = e / t * ((1 - gap) if inside else (1 + gap))
    dual = c.dual
    R = dual.targets(e / dual.x_scale)
    sol = dual.solve(R[steps], steps)
    if sol.status == "reachable":
        # the claim is a bounded plan that meets the terminal condition to the tolerance:
        # recomputed from the unscaled model in extended precision
        assert_plan_reaches(model, c, e, dual.plan(sol.mu, steps))
        assert inside or gap <= 1e-6  # beyond the band, an outside target is never reachable
    if sol.status == "unreachable":
        assert not inside
    if gap > (1e-8 if model.m == 1 else 1e-6):
        assert sol.status == ("reachable" if inside else "unreachable")
    found = dual.search(R)
    if found.horizon is not None:
        assert_plan_reaches(model, c, e, dual.plan(found.mu, found.horizon))


@pytest.mark.parametrize("name", MODELS)
def test_receding_steps_keep_the_minimum_time_under_model_error(setups, name):
    # the robust controller on a plant whose belt mode is 10 % off: every step's horizon is
    # the LP minimum time from that step's error (the warm start is no longer exact)
    from deadbeat.synthesis._saturating import _mode_family

    model, _, _ = setups[name]
    c = SaturatingController(model)
    search = MinimumTimeSearch(model, c.umax, max_horizon=c.max_horizon)
    plant = model.replace(A=_mode_family(model, 0.10, 0.0)[-1])  # belt frequency +10 %
    rng = np.random.default_rng(5)
    e = rng.normal(size=model.n) * c.dual.x_scale * 8.0
    checked = 0
    for _ in range(80):
        u = c.make_step(e)
        if c.status == "min-time":
            assert c.horizon == search.min_steps(e)
            assert c.iterations <= STEP_ITERATIONS
            checked += 1
        e = plant.A @ e + plant.B @ u
    assert checked >= 10


def test_best_reduction_is_the_bounded_least_squares_sequence():
    # beyond max_horizon the command is the first of the bounded sequence that leaves the
    # smallest terminal error, here against cvxpy (Clarabel) on the same scaled problem
    import cvxpy as cp

    model = load_model("experiment")
    c = SaturatingController(model, umax=1300, mode="time-optimal", max_horizon=30)
    e = np.array([-3000.0, -1000.0, 0.0, 0.0])
    c.make_step(e)
    assert c.status == "infeasible" and c.horizon == 30
    dual = c.dual
    M = dual.rows[: 30 * dual.m].T
    r = -dual.powers[30] @ (e / dual.x_scale)
    v = cp.Variable(M.shape[1])
    cp.Problem(cp.Minimize(cp.sum_squares(M @ v - r)), [cp.abs(v) <= 1]).solve(
        solver=cp.CLARABEL)
    best = float(np.linalg.norm(M @ v.value - r))
    ours = (c.plan / c.umax)[::-1].reshape(-1)  # the dual's order, last command first
    mine = float(np.linalg.norm(M @ ours - r))
    assert mine <= best * (1 + 1e-6) + 1e-9
    assert np.abs(c.plan).max() <= 1300
    # and the next step knows from its certificate alone that 30 steps are still too few
    e1 = model.A @ e + model.B @ c.plan[0]
    c.make_step(e1)
    assert c.status == "infeasible" and c.solves == 1


@pytest.mark.parametrize("mode", ["time-optimal", "robust"])
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), magnitude=st.floats(-2.0, 1.0))
def test_terminal_admission_is_exact_along_the_whole_path(mode, seed, magnitude):
    model = load_model("experiment")
    c = _controller("experiment", mode)
    e = _draw_error(model, c, seed, magnitude)
    A_cl = model.A + model.B @ c.terminal_gain
    x, worst = e.copy(), 0.0
    for _ in range(3000):  # far past any decay of these stable loops
        worst = max(worst, float(np.max(np.abs(c.terminal_gain @ x) / c.umax)))
        x = A_cl @ x
    if abs(worst - 1) > 1e-9:
        assert c.terminal_admissible(e) == (worst <= 1)


_CONTROLLERS: dict = {}


def _controller(name, mode):
    if (name, mode) not in _CONTROLLERS:
        _CONTROLLERS[name, mode] = SaturatingController(load_model(name), mode=mode)
    return _CONTROLLERS[name, mode]


def test_admissibility_rows_of_a_nilpotent_law_are_n():
    c = _controller("experiment", "time-optimal")
    assert c.admissibility.shape == (4, 4)
    # a law that does not decay is checked over the whole cap, not admitted after n samples
    Y = admissibility_rows(np.array([[0.1, 0.0]]), np.array([[1.0, 0.0], [0.0, 0.5]]),
                           limit=50)
    assert Y.shape == (50, 2)


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), size=st.integers(1, 40),
       kappa=st.sampled_from([0.0, 1e-3, 1.0]))
def test_exact_line_search_finds_the_minimizer_along_the_ray(seed, size, kappa):
    rng = np.random.default_rng(seed)
    c = rng.normal(size=size) * 2.0
    q = rng.normal(size=size)
    q[rng.random(size) < 0.2] = 0.0
    a0 = rng.normal() - 2.0 * np.abs(q).sum() * rng.random()

    def dphi(s):
        return a0 + q @ np.clip(c + s * q, -1, 1) + kappa * s

    d0 = dphi(0.0)
    assume(d0 < -1e-6)
    s = _exact_line_search(c, q, d0, a0, kappa)
    if s == math.inf:
        assert kappa == 0 and a0 + np.abs(q).sum() < 0  # falls without bound along the ray
    else:
        assert s > 0
        scale = abs(a0) + np.abs(q).sum() + kappa * s
        assert abs(dphi(s)) <= 1e-10 * scale


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 8), rank=st.integers(0, 8))
def test_floored_cholesky_is_a_descent_solve(seed, n, rank):
    rng = np.random.default_rng(seed)
    F = rng.normal(size=(min(rank, n), n))
    Hm = F.T @ F
    g = rng.normal(size=n)
    floor = np.full(n, 1e-12 * max(1.0, float(np.trace(Hm))))
    p = _floored_cholesky_solve(Hm, g, floor)
    assert np.all(np.isfinite(p))
    assert g @ p > 0  # -p is a descent direction for the gradient g
    if rank >= n:
        np.testing.assert_allclose(Hm @ p, g, rtol=1e-6, atol=1e-9 * np.abs(g).max())


def test_certificate_margin_is_far_above_rounding():
    assert 1e-13 < CERTIFICATE_RTOL < 1e-6


def test_bad_arguments_are_model_errors():
    from deadbeat.errors import ModelError

    A, B = np.eye(2), np.ones((2, 1))
    with pytest.raises(ModelError, match="A must be 3x3"):
        SaturatingDual(A, np.ones((3, 1)), [1.0], qp_horizon=4)
    with pytest.raises(ModelError, match="umax must be positive and finite"):
        SaturatingDual(A, B, [0.0], qp_horizon=4)
    with pytest.raises(ModelError, match="umax must be one number or 1"):
        SaturatingDual(A, B, [1.0, 2.0], qp_horizon=4)
    with pytest.raises(ModelError, match="horizon must be a positive whole number"):
        SaturatingDual(A, B, 1.0, qp_horizon=0)


def test_the_old_horizon_keyword_warns_and_builds_the_same_problem():
    from deadbeat.errors import ArgumentError

    m = load_model("experiment")
    new = SaturatingDual(m.A, m.B, [1300.0], qp_horizon=24, index=4)
    with pytest.warns(DeprecationWarning, match="horizon= is deprecated: use qp_horizon="):
        old = SaturatingDual(m.A, m.B, [1300.0], horizon=24, index=4)
    assert old.qp_horizon == new.qp_horizon == 24
    np.testing.assert_array_equal(old.rows, new.rows)
    np.testing.assert_array_equal(old.pivot_floor, new.pivot_floor)
    R = new.targets(np.array([-30.0, -10.0, 0.0, 0.0]) / new.x_scale)
    assert old.search(R).horizon == new.search(R).horizon
    with pytest.warns(DeprecationWarning, match="use qp_horizon"):
        assert new.horizon == 24
    with pytest.raises(ArgumentError, match="give qp_horizon= only"):
        SaturatingDual(m.A, m.B, [1300.0], qp_horizon=24, horizon=12)
    with pytest.raises(ArgumentError, match="qp_horizon .* is required"):
        SaturatingDual(m.A, m.B, [1300.0])
