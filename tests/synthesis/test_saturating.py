"""The saturation-aware controller against the physical limit (issue 6's acceptance).

On ``experiment`` with the real DAC limit (1300 counts), moves of 30/10 and
3000/1000 counts, settling tolerance 0.5 count: saturated deadbeat limit-cycles;
the saturating controller settles within the minimum time + 1 on the exact
model (time-optimal) and, designed on the nominal model, on plants whose belt
mode is off in frequency and decay rate (robust).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from deadbeat._linear import modal_split
from deadbeat.analysis import simulate_closed_loop
from deadbeat.errors import ModelError
from deadbeat.models import DiscreteModel, load_model
from deadbeat.synthesis import (
    STATUSES,
    LinearFeedback,
    SaturatingController,
    deadbeat_gain,
    min_time_sequence,
    minimum_norm_gain,
    robust_terminal_gain,
)

UMAX = 1300.0
TOL = 0.5  # counts
MOVES = {  # error -> minimum time (paper-notes.md, LP feasibility)
    "30/10": ([-30.0, -10.0, 0.0, 0.0], 13),
    "3000/1000": ([-3000.0, -1000.0, 0.0, 0.0], 55),
}
# the acceptance bounds (issue 6) and what "a plain version" reaches, which we must beat
ROBUST_BOUND = {"30/10": 3.0, "3000/1000": 1.7}
PLAIN = {"30/10": 2.9, "3000/1000": 1.6}
# belt-mode changes of the true plant: frequency -10, -5, +5, +10 %, decay rate -+20 %
PERTURBATIONS = [(-0.10, 0.0), (-0.05, 0.0), (0.05, 0.0), (0.10, 0.0), (0.0, -0.20), (0.0, 0.20)]


@pytest.fixture(scope="module")
def experiment() -> DiscreteModel:
    return load_model("experiment")


@pytest.fixture(scope="module")
def robust(experiment) -> SaturatingController:
    """The default (robust) controller on the nominal model; every run resets it."""
    return SaturatingController(experiment, umax=UMAX)


def belt_mode_changed(model: DiscreteModel, frequency: float, decay: float) -> DiscreteModel:
    """The model with its complex eigenvalue pair's ``s = log(z)/dt`` changed, eigenvectors kept.

    ``Im s`` (the damped frequency) scaled by ``1 + frequency``, ``-Re s`` (the decay
    rate) by ``1 + decay``. The pair is split off by an ordered real Schur form and a
    Sylvester equation (the belt drive's double eigenvalue at 1 is defective, so an
    eigendecomposition of the whole ``A`` would be ill-conditioned); the other block and
    every eigenvector stay as they are.
    """
    split = modal_split(model.A, lambda lam: abs(lam.imag) >= 1e-6)
    lam, W = np.linalg.eig(split.split)
    s = np.log(lam.astype(complex)) / model.dt
    s = s.real * (1 + decay) + 1j * s.imag * (1 + frequency)
    moved = (W @ np.diag(np.exp(s * model.dt)) @ np.linalg.inv(W)).real
    return model.replace(A=split.rebuild(moved))


def test_belt_mode_change_keeps_eigenvectors(experiment):
    p = belt_mode_changed(experiment, 0.10, -0.20)
    lam0 = np.linalg.eigvals(experiment.A)
    lam = np.linalg.eigvals(p.A)
    s0 = np.log(lam0[np.argmax(lam0.imag)]) / experiment.dt
    s = np.log(lam[np.argmax(lam.imag)]) / p.dt
    assert s.imag == pytest.approx(1.10 * s0.imag, rel=1e-9)
    assert -s.real == pytest.approx(0.80 * -s0.real, rel=1e-9)
    np.testing.assert_allclose(np.sort(lam[np.abs(lam.imag) < 1e-9].real),
                               np.sort(lam0[np.abs(lam0.imag) < 1e-9].real), rtol=1e-9)
    # same eigenvectors: the real eigenvectors still are eigenvectors of the new A
    w, V = np.linalg.eig(experiment.A)
    for k in np.nonzero(np.abs(w.imag) < 1e-9)[0]:
        np.testing.assert_allclose(p.A @ V[:, k].real, w[k].real * V[:, k].real, atol=1e-9)


@pytest.mark.parametrize("move", MOVES)
def test_minimum_times_are_the_lp_bound(experiment, move):
    e0, steps = MOVES[move]
    assert min_time_sequence(experiment, e0, umax=UMAX).steps == steps


@pytest.mark.parametrize("move", MOVES)
def test_saturated_deadbeat_limit_cycles(experiment, move):
    e0, _ = MOVES[move]
    G = deadbeat_gain(experiment.A, experiment.B).G
    run = simulate_closed_loop(experiment, LinearFeedback(G, umax=UMAX), e0, steps=1000, tol=TOL)
    assert run.limit_cycle
    assert run.settled_step is None


@pytest.mark.parametrize("move", MOVES)
def test_time_optimal_settles_within_minimum_time_plus_one(experiment, move):
    e0, steps = MOVES[move]
    c = SaturatingController(experiment, umax=UMAX, mode="time-optimal")
    run = simulate_closed_loop(experiment, c, e0, steps=300, tol=TOL)
    assert not run.limit_cycle
    assert run.settled_step is not None
    assert steps <= run.settled_step <= steps + 1  # no controller beats the LP bound
    assert run.peak_command <= UMAX
    assert np.abs(run.states[-1]).max() < 1e-6  # exactly at the endpoint, not only within tol
    assert set(run.statuses) == {"min-time", "terminal"}


@pytest.mark.parametrize("move", MOVES)
@pytest.mark.parametrize(("frequency", "decay"), PERTURBATIONS)
def test_robust_mode_settles_under_belt_mode_error(experiment, robust, move, frequency, decay):
    e0, steps = MOVES[move]
    plant = belt_mode_changed(experiment, frequency, decay)
    c = robust  # robust is the default mode, designed on the nominal model
    assert c.mode == "robust"
    run = simulate_closed_loop(experiment, c, e0, steps=400, tol=TOL, plant=plant)
    assert run.settled_step is not None and not run.limit_cycle
    ratio = run.settled_step / steps
    assert ratio <= ROBUST_BOUND[move]
    assert ratio < PLAIN[move]  # better than the plain version of the design
    assert run.peak_command <= UMAX


# beyond the acceptance list: the corners of the design uncertainty, points off its grid, and
# errors outside it (the terminal gain is designed for +-10 % frequency, +-20 % decay rate)
EXTRA = [(-0.10, -0.20), (-0.10, 0.20), (0.10, -0.20), (0.10, 0.20), (0.075, -0.10),
         (0.15, 0.0)]


@pytest.mark.parametrize("move", MOVES)
def test_robust_mode_beyond_the_listed_errors(experiment, robust, move):
    e0, steps = MOVES[move]
    for frequency, decay in EXTRA:
        plant = belt_mode_changed(experiment, frequency, decay)
        run = simulate_closed_loop(experiment, robust, e0, steps=300, tol=TOL, plant=plant)
        assert run.settled_step is not None and not run.limit_cycle
        assert run.settled_step / steps <= ROBUST_BOUND[move]


@pytest.mark.parametrize("move", MOVES)
def test_plain_minimum_norm_law_meets_the_acceptance_too(experiment, robust, move):
    e0, steps = MOVES[move]
    plain = SaturatingController(experiment, umax=UMAX, uncertainty=None)
    worst = worst_plain = 0.0
    for frequency, decay in PERTURBATIONS:
        plant = belt_mode_changed(experiment, frequency, decay)
        run = simulate_closed_loop(experiment, plain, e0, steps=300, tol=TOL, plant=plant)
        assert run.settled_step is not None and run.settled_step / steps <= ROBUST_BOUND[move]
        worst_plain = max(worst_plain, run.settled_step / steps)
        run = simulate_closed_loop(experiment, robust, e0, steps=300, tol=TOL, plant=plant)
        worst = max(worst, run.settled_step / steps)
    assert worst <= worst_plain  # the robust terminal gain is never worse in the worst case


def test_robust_terminal_gain(experiment):
    A, B = experiment.A, experiment.B
    K = robust_terminal_gain(experiment, terminal_horizon=8)
    K8 = minimum_norm_gain(A, B, 8)

    def worst(G, frequency=0.10, decay=0.20):
        return max(np.abs(np.linalg.eigvals(belt_mode_changed(experiment, f, d).A + B @ G)).max()
                   for f in (-frequency, 0, frequency) for d in (-decay, 0, decay))

    assert worst(K) < worst(K8) - 0.05  # a real improvement of the worst-case decay rate
    assert worst(K, 0.05, 0.1) < 1 and worst(K, 0.15, 0.4) < 1
    np.testing.assert_array_equal(robust_terminal_gain(experiment, terminal_horizon=8,
                                                       uncertainty=(0, 0)), K8)
    rigid = DiscreteModel([[1, 1], [0, 1]], [[0.5], [1]], 1.0)
    np.testing.assert_array_equal(robust_terminal_gain(rigid, terminal_horizon=3),
                                  minimum_norm_gain(rigid.A, rigid.B, 3))
    with pytest.raises(ValueError, match=r"uncertainty fractions must be in \[0, 1\)"):
        robust_terminal_gain(experiment, terminal_horizon=8, uncertainty=(0.1, 1.5))
    with pytest.raises(ValueError, match="uncertainty must be"):
        robust_terminal_gain(experiment, terminal_horizon=8, uncertainty=0.1)


def test_robust_mode_on_the_exact_model(experiment, robust):
    e0, steps = MOVES["3000/1000"]
    run = simulate_closed_loop(experiment, robust, e0, steps=300, tol=TOL)
    assert steps <= run.settled_step <= 1.3 * steps and not run.limit_cycle


def test_belt_drive_comparison():
    model = load_model("belt-drive")
    umax = model.meta["umax"]
    assert umax == [20.0]
    e0 = [-1.0, 0.0, -0.5, 0.0]  # motor 1 rad, load 0.5 rad (r3 / r4 = 1/2), at rest
    tol = 1e-3
    steps = min_time_sequence(model, e0, umax=umax).steps
    G = deadbeat_gain(model.A, model.B).G
    dead = simulate_closed_loop(model, LinearFeedback(G, umax=umax), e0, steps=400, tol=tol)
    fast = simulate_closed_loop(model, SaturatingController(model, umax=umax, mode="time-optimal"),
                                e0, steps=400, tol=tol)
    assert fast.settled_step is not None and steps <= fast.settled_step <= steps + 1
    assert dead.settled_step is None or dead.settled_step > 3 * fast.settled_step
    for frequency, decay in PERTURBATIONS:
        plant = belt_mode_changed(model, frequency, decay)
        run = simulate_closed_loop(model, SaturatingController(model, umax=umax), e0, steps=400,
                                   tol=tol, plant=plant)
        assert run.settled_step is not None and run.settled_step / steps < PLAIN["3000/1000"]
        assert run.peak_command <= 20.0


def test_minimum_norm_gain_is_deadbeat_at_the_index(experiment):
    A, B = experiment.A, experiment.B
    K = minimum_norm_gain(A, B, 4)
    np.testing.assert_allclose(K, deadbeat_gain(A, B).G, rtol=1e-7)
    for H in (6, 8, 12):
        KH = minimum_norm_gain(A, B, H)
        assert np.abs(np.linalg.eigvals(A + B @ KH)).max() < 1  # a stabilizing law
        assert np.abs(KH).max() < np.abs(K).max()  # less aggressive than deadbeat
    with pytest.raises(ValueError, match="horizon 3 is too short"):
        minimum_norm_gain(A, B, 3)


def test_plan_reaches_the_target_in_its_horizon(experiment):
    c = SaturatingController(experiment, umax=UMAX, mode="time-optimal")
    e0 = np.array(MOVES["30/10"][0])
    u0 = c.make_step(e0)
    assert c.status == "min-time" and c.horizon == 13
    # the plan: bounded, its first row applied, and it brings e0 to zero in 13 steps
    plan = c.plan
    assert plan.shape == (13, 1) and np.abs(plan).max() <= UMAX
    np.testing.assert_array_equal(u0, plan[0])
    X = experiment.simulate(e0, plan)
    assert np.abs(X[-1]).max() < 1e-9 * np.abs(e0).max()
    # on the design model the next step needs no Newton iteration: the previous multiplier
    # solves the 12-step problem and the previous certificate proves 11 steps too few
    c.make_step(X[1])
    assert c.horizon == 12 and c.solves == 1 and c.iterations == 1
    np.testing.assert_allclose(c.plan, plan[1:], rtol=0, atol=1e-9 * UMAX)


def test_infeasible_far_error_falls_back_and_recovers(experiment):
    c = SaturatingController(experiment, umax=UMAX, mode="time-optimal", max_horizon=30)
    run = simulate_closed_loop(experiment, c, MOVES["3000/1000"][0], steps=300, tol=TOL)
    assert run.statuses[0] == "infeasible"  # 55 steps needed, 30 allowed
    assert "min-time" in run.statuses and run.statuses[-1] == "terminal"
    assert run.peak_command <= UMAX
    assert run.settled_step is not None and not run.limit_cycle


def test_solver_failure_is_a_status_not_an_exception(experiment, monkeypatch):
    from deadbeat.synthesis import DualSolution, SaturatingDual
    from deadbeat.synthesis._dual import NEWTON_ITERATIONS, STEP_ITERATIONS

    c = SaturatingController(experiment, umax=UMAX, mode="time-optimal")
    e0 = np.array(MOVES["30/10"][0])
    u0 = c.make_step(e0)
    e1 = experiment.A @ e0 + experiment.B @ u0
    plan = c.plan.copy()

    def undecided(self, r, steps, mu=None, *, iterations=NEWTON_ITERATIONS, penalized=False):
        return DualSolution("undecided", steps, np.zeros(self.n), None, iterations)

    monkeypatch.setattr(SaturatingDual, "solve", undecided)
    u1 = c.make_step(e1)
    assert c.status == "solver-failed" and c.horizon is None
    assert c.iterations <= STEP_ITERATIONS + NEWTON_ITERATIONS  # the step's budget held
    assert np.all(np.isfinite(u1)) and np.abs(u1).max() <= UMAX
    # the fallback is the previous plan shifted by one sample
    assert u1[0] == pytest.approx(plan[1, 0], rel=1e-12)
    # and with no plan left, the saturated terminal law
    c.reset()
    u = c.make_step(e0 * 100)
    assert c.status == "solver-failed"
    np.testing.assert_allclose(u, np.clip(c.terminal_gain @ (e0 * 100), -UMAX, UMAX))


def test_nonfinite_error_is_a_status(experiment):
    c = SaturatingController(experiment, umax=UMAX)
    u = c.make_step([np.nan, 0.0, 0.0, 0.0])
    assert c.status == "solver-failed" and u.tolist() == [0.0]


def test_statuses_are_documented(experiment):
    c = SaturatingController(experiment, umax=UMAX)
    run = simulate_closed_loop(experiment, c, MOVES["30/10"][0], steps=60, tol=TOL)
    assert set(run.statuses) <= set(STATUSES)


def test_default_umax_from_the_model(experiment):
    c = SaturatingController(experiment)
    assert c.umax.tolist() == [1300.0]
    assert "time-optimal" in repr(SaturatingController(experiment, mode="time-optimal"))


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"umax": UMAX, "mode": "fast"}, ValueError, "mode must be one of robust, time-optimal"),
        ({"umax": UMAX, "terminal_horizon": 2}, ValueError, "terminal_horizon must be at least 4"),
        ({"umax": UMAX, "terminal_horizon": 8.5}, ValueError, "must be a whole number"),
        ({"umax": UMAX, "max_horizon": 3}, ValueError, "max_horizon must be at least 4"),
        ({"umax": -1.0}, ModelError, "umax must be positive"),
        ({"umax": [1.0, 2.0]}, ModelError, "umax must be one number or 1"),
        ({"umax": UMAX, "uncertainty": 0.1}, ValueError, "uncertainty must be"),
    ],
)
def test_bad_arguments(experiment, kwargs, error, match):
    with pytest.raises(error, match=match):
        SaturatingController(experiment, **kwargs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mode": "fast"}, "mode must be one of"),
        ({"terminal_horizon": 2}, "terminal_horizon must be at least 4"),
        ({"uncertainty": (0.1, 1.5)}, r"uncertainty fractions must be in \[0, 1\)"),
    ],
)
def test_bad_arguments_are_deadbeat_errors(experiment, kwargs, match):
    # ``except DeadbeatError`` (and the CLI's exit 2) catches every bad argument
    with pytest.raises(ModelError, match=match):
        SaturatingController(experiment, umax=UMAX, **kwargs)
    with pytest.raises(ModelError, match="horizon 3 is too short"):
        minimum_norm_gain(experiment.A, experiment.B, 3)

def test_no_limits_recorded():
    m = DiscreteModel([[1, 1], [0, 1]], [[0.5], [1]], 1.0)
    with pytest.raises(ModelError, match="umax is needed"):
        SaturatingController(m)
    c = SaturatingController(m, umax=1.0, mode="time-optimal")
    with pytest.raises(ModelError, match="e must have 2 entries"):
        c.make_step([1.0, 2.0, 3.0])


@settings(max_examples=10, deadline=None)
@given(
    n=st.integers(2, 4),
    m=st.integers(1, 2),
    seed=st.integers(0, 2**31 - 1),
    scale=st.floats(0.1, 100.0),
    mode=st.sampled_from(["robust", "time-optimal"]),
)
def test_random_systems_stay_bounded_and_never_raise(n, m, seed, scale, mode):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n)) / np.sqrt(n) * 1.1
    B = rng.normal(size=(n, m))
    model = DiscreteModel(A, B, 0.01)
    assume(np.linalg.matrix_rank(np.hstack([np.linalg.matrix_power(A, k) @ B
                                            for k in range(n)])) == n)
    assume(np.linalg.cond(np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(n)])) < 1e6)
    umax = rng.uniform(0.5, 2.0, size=m)
    c = SaturatingController(model, umax=umax, mode=mode, max_horizon=24)
    e = rng.normal(size=n) * scale
    statuses = []
    for _ in range(40):
        u = c.make_step(e)
        assert u.shape == (m,) and np.all(np.isfinite(u))
        assert np.all(np.abs(u) <= umax * (1 + 1e-12))
        assert c.status in STATUSES
        statuses.append(c.status)
        e = A @ e + B @ u
    if mode == "time-optimal" and statuses[-n:] == ["terminal"] * n:
        # n steps of the (nilpotent) deadbeat law: the exact model is at the endpoint
        assert np.abs(e).max() <= 1e-6 * scale


def test_linear_feedback_limit_is_keyword_only():
    with pytest.raises(TypeError):
        LinearFeedback([[2.0, 0.0]], 1.0)
    assert LinearFeedback([[2.0, 0.0]], umax=1.0).make_step([3.0, 0.0]).tolist() == [1.0]
    with pytest.raises(ModelError, match="umax must be positive"):
        LinearFeedback([[2.0, 0.0]], umax=0.0)


def test_horizon_is_the_deprecated_name_of_terminal_horizon(experiment):
    A, B = experiment.A, experiment.B
    with pytest.warns(DeprecationWarning, match="horizon= is deprecated: use terminal_horizon="):
        old = minimum_norm_gain(A, B, horizon=8)
    np.testing.assert_array_equal(old, minimum_norm_gain(A, B, terminal_horizon=8))
    with pytest.warns(DeprecationWarning, match="use terminal_horizon="):
        old = robust_terminal_gain(experiment, horizon=8)
    np.testing.assert_array_equal(old, robust_terminal_gain(experiment, terminal_horizon=8))
    with pytest.raises(ModelError, match="terminal_horizon is required"):
        minimum_norm_gain(A, B)
