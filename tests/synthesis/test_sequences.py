"""Open-loop sequences: Table 1 rows, the experiment's minimum times, LP cross-checks."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from deadbeat.errors import InfeasibleError, ModelError
from deadbeat.models import DiscreteModel, load_model
from deadbeat.synthesis import (
    ControlSequence,
    HighsMinimaxLP,
    MinimaxProblem,
    MinimumTimeSearch,
    bounded_min_norm_sequence,
    controllability_staircase,
    deadbeat_sequence,
    min_norm_sequence,
    min_time_sequence,
    minimax_sequence,
    reachability_matrix,
)

ARM_X0 = [-0.0389, 1.08, 0.0, 0.0]
#: paper-notes.md, Table 1 upper half, "derived" column (rows held to 1%).
ARM_ROWS = {
    0.08: [-7.887, -10.627, -0.376, 4.039],
    0.1: [-9.71, -0.829, -6.513, 5.172],
}
SMALL = [-30.0, -10.0, 0.0, 0.0]
LARGE = [-3000.0, -1000.0, 0.0, 0.0]
DAC = 1300.0


@pytest.fixture(scope="module")
def experiment():
    return load_model("experiment")


# ----------------------------------------------------------------------------- paper targets
@pytest.mark.parametrize("dt", sorted(ARM_ROWS))
def test_flexible_arm_four_step_deadbeat_matches_table_1(dt):
    model = load_model("flexible-arm", dt=dt)
    seq = deadbeat_sequence(model, ARM_X0)
    assert isinstance(seq, ControlSequence)
    assert seq.steps == 4 and seq.method == "deadbeat" and seq.status == "ok"
    np.testing.assert_allclose(seq.U.ravel(), ARM_ROWS[dt], rtol=0.01)
    assert seq.final_error_norm < 1e-12
    assert seq.dt == dt


@pytest.mark.parametrize(
    ("dt", "row"),
    [
        (0.1169, [-19.07, 26.25, -27.71, 10.37]),
        (0.1358, [-204.6, 502.6, -419.8, 113.0]),
        (0.13697, [-290.9, 723.3, -601.9, 160.9]),  # where the printed row 4 comes from
    ],
)
def test_flexible_arm_rows_near_the_period_match_errata_derivation(dt, row):
    # paper-notes.md: the printed rows 3-4 are at rounded sample times; its derived values hold
    seq = deadbeat_sequence(load_model("flexible-arm", dt=dt), ARM_X0)
    np.testing.assert_allclose(seq.U.ravel(), row, rtol=0.01)


@pytest.mark.parametrize("backend", ["highs", "cvxpy"])
def test_experiment_minimum_times(experiment, backend):
    small = min_time_sequence(experiment, SMALL, umax=DAC, backend=backend)
    large = min_time_sequence(experiment, LARGE, umax=DAC, backend=backend)
    assert small.steps == 13
    assert large.steps == 55
    for seq in (small, large):
        assert seq.method == "min-time" and seq.status == "ok"
        assert seq.peak <= DAC * (1 + 1e-9)
        assert seq.final_error_norm < 1e-9 * np.linalg.norm(LARGE)


@pytest.mark.parametrize(
    ("x0", "steps", "peak", "status"),
    [
        (SMALL, 12, 1438, "exceeds-umax"),
        (SMALL, 13, 1005, "ok"),
        (LARGE, 54, 1311, "exceeds-umax"),
        (LARGE, 55, 1272, "ok"),
    ],
)
def test_experiment_minimax_peaks(experiment, x0, steps, peak, status):
    seq = minimax_sequence(experiment, x0, steps=steps, umax=DAC)
    assert round(seq.peak) == peak
    assert seq.status == status
    assert seq.peak_ratio == pytest.approx(seq.peak / DAC, rel=1e-12)
    assert seq.final_error_norm < 1e-9 * np.linalg.norm(x0)


def _linprog_minimax(model, x0, steps, umax):
    """An independent LP: raw units, scipy's HiGHS, variables [u(0..N-1), t]."""
    C, AN = reachability_matrix(model.A, model.B, steps)
    nu = C.shape[1]
    c = np.zeros(nu + 1)
    c[-1] = 1.0
    A_eq = np.hstack([C, np.zeros((model.n, 1))])
    b_eq = -AN @ np.asarray(x0, float)
    w = np.tile(np.broadcast_to(umax, (model.m,)), steps)
    A_ub = np.vstack([np.hstack([np.eye(nu), -w[:, None]]), np.hstack([-np.eye(nu), -w[:, None]])])
    res = scipy.optimize.linprog(c, A_ub=A_ub, b_ub=np.zeros(2 * nu), A_eq=A_eq, b_eq=b_eq,
                                 bounds=[(None, None)] * (nu + 1), method="highs")
    assert res.status == 0
    return res.x[-1]


@pytest.mark.parametrize(("x0", "steps"), [(SMALL, range(12, 17)), (LARGE, range(52, 58))])
def test_minimax_peak_falls_monotonically_with_n(experiment, x0, steps):
    peaks = [MinimaxProblem(experiment, N, umax=DAC, backend="highs").value(x0) for N in steps]
    assert np.all(np.diff(peaks) < 0)


def test_minimax_at_13_equals_independent_highs_lp(experiment):
    seq = minimax_sequence(experiment, SMALL, steps=13, umax=DAC)
    t = _linprog_minimax(experiment, SMALL, 13, DAC)
    assert seq.peak_ratio == pytest.approx(t, rel=1e-6)


def test_minimum_time_is_tight_by_independent_lp(experiment):
    # 55 is feasible and 54 is not, checked outside the package's own LP
    assert _linprog_minimax(experiment, LARGE, 55, DAC) <= 1.0
    assert _linprog_minimax(experiment, LARGE, 54, DAC) > 1.0


def test_minimum_time_search_is_not_a_linear_scan(experiment):
    search = MinimumTimeSearch(experiment, umax=DAC)
    assert search.min_steps(LARGE) == 55
    assert len(search.tried) <= 2 * int(np.ceil(np.log2(55))) + 1
    assert len(set(search.tried)) == len(search.tried)
    # a receding-horizon caller passes last step's answer: two LPs confirm it
    assert search.min_steps(LARGE, hint=55) == 55
    assert search.tried == [55, 54]
    assert search.min_steps(LARGE, hint=60) == 55
    assert search.min_steps(LARGE, hint=40) == 55


@pytest.mark.parametrize("name", ["experiment", "belt-drive", "two-link-belt"])
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), magnitude=st.floats(-1.0, 2.3))
def test_min_time_on_the_structure_equals_the_lp_search(name, seed, magnitude):
    # min_time_sequence finds N on the dual's structure; the LP search is the reference
    # (including the horizons beyond the first 64, where the structure is rebuilt larger)
    model = _library(name)
    umax = model.recorded_limits()
    rng = np.random.default_rng(seed)
    x0 = rng.normal(size=model.n) * 10.0**magnitude * np.abs(model.B).max(axis=1).clip(1e-3)
    try:
        lp = MinimumTimeSearch(model, umax, max_horizon=200).min_steps(x0)
    except InfeasibleError:
        with pytest.raises(InfeasibleError, match="within max_horizon = 200"):
            min_time_sequence(model, x0, umax=umax, max_horizon=200)
        return
    seq = min_time_sequence(model, x0, umax=umax, max_horizon=200)
    assert seq.steps == lp
    assert seq.peak_ratio <= 1 + 1e-9 and seq.final_error_norm < 1e-8 * max(
        1.0, np.linalg.norm(x0))


_MODELS: dict = {}


def _library(name):
    if name not in _MODELS:
        _MODELS[name] = load_model(name)
    return _MODELS[name]


def test_min_time_solves_one_lp_where_the_structure_decides(experiment, monkeypatch):
    # the structured search proves 55 reachable and 54 not; the LP runs once, for the
    # minimax sequence at 55 (the LP search solved 12 LPs)
    calls = []
    solve = HighsMinimaxLP.solve

    def counted(self, rhs):
        calls.append(self.columns)  # one per step: experiment has one input
        return solve(self, rhs)

    monkeypatch.setattr(HighsMinimaxLP, "solve", counted)
    seq = min_time_sequence(experiment, LARGE, umax=DAC)
    assert seq.steps == 55 and calls == [55]
    # a target the model does not hold with zero command goes to the LP scan
    calls.clear()
    seq = min_time_sequence(experiment, [0, 0, 0, 0], umax=DAC, target=[0.0, 0.0, 5.0, 0.0],
                            max_horizon=40)
    assert calls == list(range(1, seq.steps + 1))  # (the last LP's solution is reused)


def test_min_time_to_a_held_target_on_the_structure():
    # belt-drive holds any position with zero torque (a rigid body): the target is a fixed
    # point of A, so the structure decides in error coordinates
    model = load_model("belt-drive")
    target = np.array([0.5, 0.0, 0.25, 0.0])
    assert np.allclose(model.A @ target, target)
    seq = min_time_sequence(model, [0.0, 0.0, 0.0, 0.0], umax=20, target=target)
    lp = MinimumTimeSearch(model, 20).min_steps([0.0, 0.0, 0.0, 0.0], target)
    assert seq.steps == lp and np.allclose(seq.states[-1], target, atol=1e-9)


def test_min_time_at_target_is_zero_steps(experiment):
    seq = min_time_sequence(experiment, [0, 0, 0, 0], umax=DAC)
    assert seq.steps == 0 and seq.U.shape == (0, 1) and seq.final_error_norm == 0


def test_min_time_beyond_max_horizon(experiment):
    with pytest.raises(InfeasibleError, match="within max_horizon = 20.*smallest peak is"):
        min_time_sequence(experiment, LARGE, umax=DAC, max_horizon=20)


# ----------------------------------------------------------------------------- parametrized LP
def test_minimax_problem_is_dpp():
    problem = MinimaxProblem(load_model("experiment"), 20, umax=DAC)
    assert problem.lp.problem.is_dcp(dpp=True)
    assert problem.lp.problem.parameters() == [problem.lp.rhs]  # only the rhs changes


@pytest.mark.parametrize("backend", ["cvxpy", "highs"])
def test_minimax_problem_resolves_like_a_fresh_one(experiment, backend):
    problem = MinimaxProblem(experiment, 20, umax=DAC, backend=backend)
    rng = np.random.default_rng(1)
    for _ in range(3):
        x0 = rng.normal(size=4) * [30, 10, 1, 1]
        again = problem.solve(x0)
        fresh = MinimaxProblem(experiment, 20, umax=DAC, backend="cvxpy").solve(x0)
        assert again.peak == pytest.approx(fresh.peak, rel=1e-9)
        assert again.final_error_norm < 1e-9 * np.linalg.norm(x0)
    assert problem.feasible(SMALL) is True
    assert problem.value(SMALL) < 1.0
    assert problem.feasible(LARGE) is False


def test_minimax_with_target(experiment):
    target = [5.0, 2.0, 0.0, 0.0]
    seq = minimax_sequence(experiment, SMALL, steps=16, umax=DAC, target=target)
    np.testing.assert_allclose(seq.states[-1], target, atol=1e-8)
    np.testing.assert_array_equal(seq.target, target)


@pytest.mark.parametrize("backend", ["cvxpy", "highs"])
def test_minimax_backends_agree_with_linprog(experiment, backend):
    for x0, steps in ((SMALL, 12), (SMALL, 13), (LARGE, 54), (LARGE, 55)):
        t = MinimaxProblem(experiment, steps, umax=DAC, backend=backend).value(x0)
        assert t == pytest.approx(_linprog_minimax(experiment, x0, steps, DAC), rel=1e-9)


@pytest.mark.parametrize("backend", ["cvxpy", "highs"])
def test_minimax_value_is_inf_when_unreachable(experiment, backend):
    problem = MinimaxProblem(experiment, 2, umax=DAC, backend=backend)
    assert problem.value(SMALL) == np.inf
    assert problem.feasible(SMALL) is False
    with pytest.raises(InfeasibleError, match="below the controllability index 4"):
        problem.solve(SMALL)


# ----------------------------------------------------------------------------- properties
@st.composite
def _models(draw):
    seed = draw(st.integers(0, 2**32 - 1))
    n = draw(st.integers(2, 6))
    m = draw(st.integers(1, 3))
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n)) / np.sqrt(n)
    B = rng.normal(size=(n, m))
    x0 = rng.normal(size=n)
    steps = draw(st.integers(n, 2 * n + 3))
    return DiscreteModel(A, B, 0.01), x0, steps


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(case=_models())
def test_min_norm_is_pinv_and_minimax_never_exceeds_it(case):
    model, x0, steps = case
    assume(controllability_staircase(model.A, model.B).controllable_dimension == model.n)
    C, AN = reachability_matrix(model.A, model.B, steps)
    assume(np.linalg.cond(C) < 1e8)
    mn = min_norm_sequence(model, x0, steps=steps)
    expected = np.linalg.pinv(C) @ (-AN @ x0)
    np.testing.assert_allclose(mn.U.ravel(), expected, rtol=1e-8,
                               atol=1e-10 * np.linalg.norm(expected))
    mm = minimax_sequence(model, x0, steps=steps)
    assert mm.peak <= mn.peak * (1 + 1e-9)
    assert mm.final_error_norm < 1e-8 * max(1.0, np.linalg.norm(x0))
    # bounded minimum norm, with the bound between the minimax and the min-norm peaks
    umax = 0.5 * (mm.peak + mn.peak) * 1.01
    bmn = bounded_min_norm_sequence(model, x0, steps=steps, umax=umax)
    assert bmn.peak <= umax * (1 + 1e-6)
    assert np.linalg.norm(bmn.U) >= np.linalg.norm(mn.U) * (1 - 1e-9)
    assert np.linalg.norm(bmn.U) <= np.linalg.norm(mm.U) * (1 + 1e-6)
    assert bmn.final_error_norm < 1e-6 * max(1.0, np.linalg.norm(x0))


def test_bounded_min_norm_matches_clarabel(experiment):
    import cvxpy as cp

    steps = 14
    umax = 1100.0
    seq = bounded_min_norm_sequence(experiment, SMALL, steps=steps, umax=umax)
    assert seq.status == "ok" and seq.method == "bounded-min-norm"
    C, AN = reachability_matrix(experiment.A, experiment.B, steps)
    v = cp.Variable(steps)  # independent: in units of umax, CLARABEL interior point
    prob = cp.Problem(cp.Minimize(cp.sum_squares(v)),
                      [C @ (umax * v) == -AN @ np.array(SMALL), cp.abs(v) <= 1])
    prob.solve(solver="CLARABEL")
    np.testing.assert_allclose(seq.U.ravel(), umax * v.value, rtol=1e-5, atol=1e-4)
    assert seq.peak <= umax * (1 + 1e-9)
    assert seq.final_error_norm < 1e-6


def test_bounded_min_norm_returns_min_norm_when_it_fits(experiment):
    mn = min_norm_sequence(experiment, SMALL, steps=20)
    bmn = bounded_min_norm_sequence(experiment, SMALL, steps=20, umax=DAC)
    np.testing.assert_allclose(bmn.U, mn.U, rtol=1e-12)


def test_general_target_min_norm(experiment):
    target = np.array([10.0, 3.0, 0.5, 0.1])
    seq = min_norm_sequence(experiment, SMALL, steps=6, target=target)
    np.testing.assert_allclose(seq.states[-1], target, atol=1e-9)
    np.testing.assert_allclose(seq.final_error, 0, atol=1e-9)


def test_deadbeat_multi_input_uses_the_controllability_index():
    rng = np.random.default_rng(3)
    model = DiscreteModel(rng.normal(size=(6, 6)), rng.normal(size=(6, 3)), 0.1)
    seq = deadbeat_sequence(model, rng.normal(size=6))
    assert seq.steps == 2 and seq.U.shape == (2, 3)
    assert seq.final_error_norm < 1e-10


def test_min_time_to_a_non_equilibrium_target_scans(experiment):
    # x(N) = [0, 0, 5, 0] moves on (x1 keeps growing): feasibility need not be monotone
    search = MinimumTimeSearch(experiment, umax=DAC, max_horizon=40)
    seq = search.solve([0, 0, 0, 0], target=[0.0, 0.0, 5.0, 0.0])
    assert search.tried == list(range(1, seq.steps + 1))
    np.testing.assert_allclose(seq.states[-1], [0, 0, 5, 0], atol=1e-8)


# ----------------------------------------------------------------------------- errors
def test_steps_below_controllability_index(experiment):
    with pytest.raises(InfeasibleError, match="3 step.*below the controllability index 4"):
        min_norm_sequence(experiment, SMALL, steps=3)
    with pytest.raises(InfeasibleError, match="below the controllability index 4"):
        minimax_sequence(experiment, SMALL, steps=3, umax=DAC)


def test_infeasible_bounds(experiment):
    with pytest.raises(InfeasibleError, match="in 12 steps: the smallest possible peak is 1.106"):
        bounded_min_norm_sequence(experiment, SMALL, steps=12, umax=DAC)


def test_unreachable_target_uncontrollable_model():
    model = DiscreteModel(np.diag([0.5, 0.9]), [[1.0], [0.0]], 1.0)
    with pytest.raises(InfeasibleError, match="not controllable.*dimension 1 of 2"):
        min_norm_sequence(model, [1.0, 1.0], steps=4)
    with pytest.raises(InfeasibleError, match="not controllable"):
        deadbeat_sequence(model, [1.0, 1.0])
    # reachable despite that: the uncontrollable part is already at rest
    assert min_norm_sequence(model, [1.0, 0.0], steps=1).final_error_norm < 1e-15


def test_bad_arguments(experiment):
    with pytest.raises(ModelError, match="x0 must have 4 entries"):
        min_norm_sequence(experiment, [1, 2], steps=5)
    with pytest.raises(ModelError, match="target must have 4 entries"):
        min_norm_sequence(experiment, SMALL, steps=5, target=[1])
    with pytest.raises(ModelError, match="steps must be at least 1"):
        min_norm_sequence(experiment, SMALL, steps=0)
    with pytest.raises(ModelError, match="steps must be a whole number"):
        min_norm_sequence(experiment, SMALL, steps=4.5)
    with pytest.raises(ModelError, match="umax must be positive"):
        minimax_sequence(experiment, SMALL, steps=13, umax=-1)
    with pytest.raises(ModelError, match="umax must be one number or 1"):
        minimax_sequence(experiment, SMALL, steps=13, umax=[1, 2])
    with pytest.raises(ModelError, match="backend must be one of"):
        MinimaxProblem(experiment, 13, umax=DAC, backend="glpk")
    with pytest.raises(TypeError):
        min_norm_sequence(experiment, SMALL, 5)  # options are keyword-only


@pytest.mark.parametrize("seed", [9, 37, 62])
def test_bounded_min_norm_where_osqp_stalls(seed):
    # random 6-state pairs on which OSQP's ADMM reaches its iteration limit (found by the
    # property test above in a fresh environment): the Clarabel fallback still answers
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(6, 6)) / np.sqrt(6)
    B = rng.normal(size=(6, 1))
    x0 = rng.normal(size=6)
    model = DiscreteModel(A, B, 0.01)
    mn = min_norm_sequence(model, x0, steps=8)
    mm = minimax_sequence(model, x0, steps=8)
    umax = 0.5 * (mm.peak + mn.peak) * 1.01
    bmn = bounded_min_norm_sequence(model, x0, steps=8, umax=umax)
    assert bmn.peak <= umax * (1 + 1e-6)
    assert np.linalg.norm(mn.U) * (1 - 1e-9) <= np.linalg.norm(bmn.U)
    assert np.linalg.norm(bmn.U) <= np.linalg.norm(mm.U) * (1 + 1e-6)
    assert bmn.final_error_norm < 1e-6 * max(1.0, np.linalg.norm(x0))


# ----------------------------------------------------------------------------- renamed
def test_max_steps_and_steps_are_deprecated_names(experiment):
    search = MinimumTimeSearch(experiment, DAC, max_horizon=40)
    with pytest.warns(DeprecationWarning, match="use min_steps"):
        assert search.steps(SMALL) == search.min_steps(SMALL) == 13
    with pytest.warns(DeprecationWarning, match="use max_horizon"):
        assert search.max_steps == search.max_horizon == 40
    with pytest.warns(DeprecationWarning, match="max_steps= is deprecated: use max_horizon="):
        old = MinimumTimeSearch(experiment, DAC, max_steps=40)
    assert old.max_horizon == 40
    with pytest.warns(DeprecationWarning, match="use max_horizon="):
        seq = min_time_sequence(experiment, SMALL, umax=DAC, max_steps=40)
    assert seq.steps == 13
    with pytest.raises(ModelError, match="give max_horizon= only"):
        min_time_sequence(experiment, SMALL, umax=DAC, max_horizon=30, max_steps=40)
