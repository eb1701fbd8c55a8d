"""The shared linear numerics against independent references (scipy, python-control, numpy)."""

import math

import control
import numpy as np
import pytest
import scipy.linalg
import scipy.signal
from hypothesis import given, settings
from hypothesis import strategies as st

from deadbeat import _linear as lin
from deadbeat.errors import ArgumentError, ModelError
from deadbeat.models import load_model


def _system(seed, n, m, radius=1.0):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    A *= radius / max(np.abs(np.linalg.eigvals(A)).max(), 1e-12)
    return A, rng.standard_normal((n, m)), rng


def _dlsim(A, B, x0, U):
    n, m = B.shape
    sys = (A, B, np.eye(n), np.zeros((n, m)), 1.0)
    U = np.vstack([U, np.zeros((1, m))])  # dlsim reports x(0..N-1) for N inputs
    _, _, x = scipy.signal.dlsim(sys, U, x0=x0)
    return x


# ----------------------------------------------------------------------------- runs
@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.integers(1, 5), m=st.integers(1, 3),
       N=st.integers(0, 40))
def test_simulate_matches_scipy_dlsim(seed, n, m, N):
    A, B, rng = _system(seed, n, m, radius=0.98)
    x0 = rng.standard_normal(n)
    U = rng.standard_normal((N, m))
    ref = _dlsim(A, B, x0, U)
    np.testing.assert_allclose(lin.simulate(A, B, x0, U, method="loop"), ref,
                               rtol=1e-12, atol=1e-12)


def test_simulate_batch_is_each_run_alone():
    A, B, rng = _system(3, 4, 2, radius=0.99)
    X0 = rng.standard_normal((5, 4))
    U = rng.standard_normal((5, 30, 2))
    X = lin.simulate(A, B, X0, U)
    assert X.shape == (5, 31, 4)
    for p in range(5):
        np.testing.assert_allclose(X[p], _dlsim(A, B, X0[p], U[p]), rtol=1e-12, atol=1e-12)


def test_simulate_modal_matches_the_loop_on_a_long_run():
    m = load_model("experiment")  # lightly damped belt mode, stable
    rng = np.random.default_rng(1)
    A = m.A * 0.999  # no eigenvalue at 1: the eigenvector basis is well conditioned
    U = rng.standard_normal((3000, 1)) * 100
    x0 = np.array([1.0, -2.0, 0.5, 0.0])
    ref = _dlsim(A, m.B, x0, U)
    fast = lin.simulate(A, m.B, x0, U)  # auto: modal for 3000 steps
    np.testing.assert_allclose(fast, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def test_simulate_refuses_shapes_that_do_not_fit():
    with pytest.raises(ArgumentError, match="x0 must have 2 entries"):
        lin.simulate(np.eye(2), np.ones((2, 1)), [1.0, 2.0, 3.0], np.zeros((3, 1)))
    with pytest.raises(ModelError, match="U must be"):  # ArgumentError is a ModelError
        lin.simulate(np.eye(2), np.ones((2, 1)), [1.0, 2.0], np.zeros((3, 2)))
    with pytest.raises(ArgumentError, match="method must be one of"):
        lin.simulate(np.eye(2), np.ones((2, 1)), [1.0, 2.0], np.zeros((3, 1)), method="fast")


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.integers(1, 5), m=st.integers(1, 3))
def test_run_feedback_of_a_linear_law_is_the_closed_loop(seed, n, m):
    A, B, rng = _system(seed, n, m)
    G = rng.standard_normal((m, n)) * 0.1
    x0 = rng.standard_normal(n)
    X, U = lin.run_feedback(A, B, lambda e: G @ e, x0, 25)
    ref = _dlsim(A + B @ G, np.zeros((n, 1)), x0, np.zeros((25, 1)))
    np.testing.assert_allclose(X, ref, rtol=1e-10, atol=1e-10 * max(1.0, np.abs(ref).max()))
    np.testing.assert_allclose(U, X[:-1] @ G.T, rtol=1e-12, atol=1e-12)


def test_run_feedback_refuses_a_law_of_the_wrong_size():
    with pytest.raises(ArgumentError, match="returned 2 command"):
        lin.run_feedback(np.eye(2), np.ones((2, 1)), lambda e: np.zeros(2), [1.0, 0.0], 3)
    with pytest.raises(ArgumentError, match="non-finite"):
        lin.run_feedback(np.eye(2), np.ones((2, 1)), lambda e: [np.nan], [1.0, 0.0], 3)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.integers(1, 4), m=st.integers(1, 2),
       level=st.floats(0.05, 5.0))
def test_run_saturated_is_the_clipped_feedback_loop(seed, n, m, level):
    A, B, rng = _system(seed, n, m, radius=1.05)
    G = rng.standard_normal((m, n))
    X0 = rng.standard_normal((3, n))
    X, V = lin.run_saturated(A, B, G, X0, np.full((3, m), level), 30)
    for p in range(3):
        # step by step: each state is the clipped feedback step of the one before (a whole-run
        # comparison would measure how the loop amplifies rounding, not the step)
        np.testing.assert_array_equal(X[p, 0], X0[p])
        for k in range(30):
            x = X[p, k]
            step, _ = lin.run_feedback(A, B, lambda e: np.clip(G @ e, -level, level), x, 1)
            scale = max(1.0, np.abs(x).max())
            np.testing.assert_allclose(X[p, k + 1], step[1], rtol=1e-12, atol=1e-12 * scale)
        np.testing.assert_allclose(V[p], X[p, :-1] @ G.T, rtol=1e-12,
                                   atol=1e-12 * max(1.0, np.abs(X[p]).max()))


def test_run_saturated_batched_plants_are_each_plant_alone():
    rng = np.random.default_rng(5)
    As = rng.standard_normal((4, 3, 3)) * 0.4
    Bs = rng.standard_normal((4, 3, 1))
    G = rng.standard_normal((1, 3)) * 0.3
    X0 = rng.standard_normal((4, 3))
    X, _ = lin.run_saturated(As, Bs, G, X0, np.array([[0.2]] * 4), 20)
    for p in range(4):
        ref, _ = lin.run_saturated(As[p], Bs[p], G, X0[p:p + 1], [[0.2]], 20)
        np.testing.assert_allclose(X[p], ref[0], rtol=1e-12, atol=1e-14)


# ----------------------------------------------------------------------------- reachability
@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.integers(1, 5), m=st.integers(1, 3),
       N=st.integers(1, 8))
def test_reachability_matrix_is_ctrb_reversed_and_reaches_x_N(seed, n, m, N):
    A, B, rng = _system(seed, n, m)
    C, AN = lin.reachability_matrix(A, B, N)
    blocks = [np.linalg.matrix_power(A, k) @ B for k in range(N)]  # [B, AB, ...] as ctrb
    np.testing.assert_allclose(C, np.hstack(blocks[::-1]), rtol=1e-10, atol=1e-12)
    if N >= n:
        last = [C[:, (N - 1 - k) * m:(N - k) * m] for k in range(n)]  # B, A B, ...
        np.testing.assert_allclose(np.hstack(last), np.asarray(control.ctrb(A, B)),
                                   rtol=1e-10, atol=1e-12)
    x0 = rng.standard_normal(n)
    U = rng.standard_normal((N, m))
    np.testing.assert_allclose(AN @ x0 + C @ U.reshape(-1), _dlsim(A, B, x0, U)[-1],
                               rtol=1e-9, atol=1e-9)


def test_matrix_powers_are_numpy_matrix_power():
    A, _, _ = _system(2, 4, 1)
    P = lin.matrix_powers(A, 5)
    for k in range(6):
        np.testing.assert_allclose(P[k], np.linalg.matrix_power(A, k), rtol=1e-12, atol=1e-14)


def _index_by_rank(A, B):
    n = A.shape[0]
    for N in range(1, n + 1):
        if np.linalg.matrix_rank(lin.reachability_matrix(A, B, N)[0]) == n:
            return N
    return None


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.integers(1, 6), m=st.integers(1, 3),
       deficient=st.booleans())
def test_controllability_index_is_the_first_full_rank_horizon(seed, n, m, deficient):
    A, B, _ = _system(seed, n, m)
    if deficient and n > 1:
        # an uncontrollable mode: a block-triangular pair with B zero below the block
        A[n - 1, : n - 1] = 0.0
        B[n - 1] = 0.0
    assert lin.controllability_index(A, B) == _index_by_rank(A, B)
    idx = lin.controllability_indices(A, B)
    assert sum(idx) == np.linalg.matrix_rank(np.asarray(control.ctrb(A, B)))


def test_controllability_indices_of_a_known_pair():
    # two chains: input 0 drives a double integrator, input 1 a single one
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    B = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    assert lin.controllability_indices(A, B) == (2, 1)
    assert lin.controllability_index(A, B) == 2


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.integers(1, 5))
def test_ackermann_deadbeat_is_nilpotent_and_a_stable_loop_is_not(seed, n):
    A, B, _ = _system(seed, n, 1)
    if np.linalg.cond(np.asarray(control.ctrb(A, B))) > 1e6:
        return  # Ackermann itself is inaccurate there: no reference
    K = np.asarray(control.acker(A, B, np.zeros(n))).reshape(1, n)  # u = -K x: poles at 0
    Acl = A - B @ K
    assert lin.is_nilpotent(Acl, n)  # relative to ||Acl||^n: the rounding of the power
    assert not lin.is_nilpotent(0.5 * np.eye(n), n)


# ----------------------------------------------------------------------------- settled
def _settled_by_definition(E, tol, hold):
    E = np.abs(np.asarray(E))
    K1 = E.shape[0]
    for k in range(K1):
        if np.all(E[k:] <= tol) and K1 - k >= hold:
            return k
    return None


@settings(max_examples=60, deadline=None)
@given(st.lists(st.lists(st.floats(-3, 3), min_size=2, max_size=2), min_size=1, max_size=30),
       st.floats(0.1, 2.0), st.integers(1, 6))
def test_settled_step_is_its_definition(rows, tol, hold):
    E = np.array(rows)
    assert lin.settled_step(E, tol, hold=hold) == _settled_by_definition(E, tol, hold)


def test_settled_steps_batch_and_per_component_tolerance():
    E = np.zeros((3, 6, 2))
    E[0, :3] = 5.0          # settles at 3
    E[1, -1, 1] = 1.5       # outside at the end in component 1 with tol 1, inside with tol 2
    E[2, :, 0] = np.nan     # never
    assert lin.settled_steps(E, 1.0).tolist() == [3, -1, -1]
    assert lin.settled_steps(E, [1.0, 2.0]).tolist() == [3, 0, -1]
    assert lin.settled_steps(E, [[1.0], [2.0], [1.0]]).tolist() == [3, 0, -1]  # per run
    assert lin.settled_steps(E, 1.0, hold=4).tolist() == [-1, -1, -1]
    with pytest.raises(ArgumentError, match="tol must broadcast"):
        lin.settled_steps(E, [1.0, 2.0, 3.0])


def test_default_settle_tol_is_the_fraction_of_the_largest_error():
    assert lin.default_settle_tol([-30, -10, 0, 0]) == pytest.approx(0.03, rel=1e-15)
    assert lin.default_settle_tol([0, 0]) == lin.SETTLE_FRACTION


# ----------------------------------------------------------------------------- limit cycles
def test_a_sustained_sine_is_a_limit_cycle_with_its_period():
    k = np.arange(601)  # K = 600 steps: the tail is the second half, from step 300
    ring = np.c_[np.sin(2 * np.pi * k / 31.3), 0.5 * np.cos(2 * np.pi * k / 31.3)]
    v = lin.classify_tail(ring, 0.01)
    assert v.outcome == "limit-cycle"
    assert v.period == pytest.approx(31.3, rel=1e-3)
    assert v.tail_start == 300


@pytest.mark.parametrize("rho, outcome", [(0.95, "decaying"), (1.05, "diverging")])
def test_a_ring_that_changes_by_5_percent_per_period_is_not_sustained(rho, outcome):
    k = np.arange(800)
    P = 25.0
    ring = np.c_[np.sin(2 * np.pi * k / P) * rho ** (k / P)]
    assert lin.classify_tail(ring, 1e-9).outcome == outcome


def test_a_ring_that_decays_10_percent_per_period_is_not_a_limit_cycle():
    # the rig rule this replaces (second half of a 1 s window at least half the first)
    # called this one a limit cycle: 0.9^4.5 = 0.62 over half a 9-period window
    dt, P = 0.005, 0.109
    k = np.arange(round(2.0 / dt))
    e = 400 * np.sin(2 * np.pi * k * dt / P) * 0.9 ** (k * dt / P)
    assert not lin.is_limit_cycle(np.round(e)[:, None], 25.0, tail=round(1.0 / dt))


def test_a_swing_inside_the_band_is_not_a_limit_cycle():
    # an encoder held off target by stiction, jittering one count: not settled, not a cycle
    k = np.arange(400)
    e = 40.0 + (np.sin(2 * np.pi * k / 7) > 0)
    v = lin.classify_tail(e[:, None], 25.0)
    assert v.outcome == "undecided" and v.period == pytest.approx(7, rel=0.05)
    assert lin.classify_tail(np.full((50, 2), 3.0), 1.0).outcome == "offset"
    assert lin.classify_tail(np.array([[1.0], [np.inf]]), 1.0).outcome == "diverging"


def test_a_quantized_stick_slip_cycle_on_a_rig_is_a_limit_cycle():
    k = np.arange(1000)
    e = np.round(60 * np.sign(np.sin(2 * np.pi * (k + 0.5) / 40)) + np.sin(k))  # counts
    assert lin.is_limit_cycle(e[:, None], 25.0, tail=200)


@pytest.mark.parametrize("level", [100_000, 150_000, 183_000, 185_000, 240_000])
def test_classify_tail_agrees_with_the_paper_runs_of_the_analysis_layer(level):
    from deadbeat.analysis import saturated_deadbeat
    from deadbeat.synthesis import deadbeat_gain

    m = load_model("experiment")
    G = deadbeat_gain(m.A, m.B).G
    run = saturated_deadbeat(m, G, [-30, -10, 0, 0], umax=level, steps=2000)
    v = lin.classify_tail(run.states, run.tol, saturated=run.saturated)
    assert v.outcome == run.outcome
    assert v.settled_step == run.settled_step
    if run.limit_cycle:
        assert v.period == run.period_samples


# ----------------------------------------------------------------------------- modes
@pytest.mark.parametrize("w, z", [(57.6, 0.2), (10.0, 0.02), (300.0, 0.45)])
def test_lightly_damped_modes_recover_the_continuous_mode(w, z):
    dt = 0.005
    Ac = np.array([[0.0, 1.0, 0.0], [-w * w, -2 * z * w, 0.0], [0.0, 0.0, 0.0]])  # + rigid body
    A = scipy.linalg.expm(Ac * dt)
    (mode,) = lin.lightly_damped_modes(A, dt)
    assert mode.frequency == pytest.approx(w, rel=1e-9)
    assert mode.damping == pytest.approx(z, rel=1e-9)
    assert mode.period == pytest.approx(2 * np.pi / (w * math.sqrt(1 - z * z)), rel=1e-9)
    (cont,) = lin.lightly_damped_modes(Ac, discrete=False)
    assert cont.frequency == pytest.approx(w, rel=1e-12)
    assert cont.damping == pytest.approx(z, rel=1e-12)
    assert lin.eigenvalue_period(mode.eigenvalue, dt) == pytest.approx(mode.period, rel=1e-12)


def test_heavy_damping_and_rigid_bodies_are_not_lightly_damped():
    dt = 0.01
    Ac = np.array([[0.0, 1.0], [-100.0, -2 * 0.7 * 10.0]])
    assert lin.lightly_damped_modes(scipy.linalg.expm(Ac * dt), dt) == ()
    double_integrator = scipy.linalg.expm(np.array([[0.0, 1.0], [0.0, 0.0]]) * dt)
    # rounding splits the defective double eigenvalue at 1 by ~sqrt(eps dt): still rigid
    split = double_integrator + 1e-15 * np.array([[0, 1], [-1, 0]])
    assert abs(np.linalg.eigvals(split).imag).max() > 0
    assert lin.lightly_damped_modes(split, dt) == ()


@pytest.mark.parametrize("name", ["experiment", "flexible_arm", "belt_drive"])
def test_modal_split_of_the_library_models(name):
    try:
        m = load_model(name)
    except Exception:
        pytest.skip(f"no library model {name}")
    sp = lin.modal_split(m.A, lambda lam: lin.is_lightly_damped(lam, m.dt))
    np.testing.assert_allclose(sp.rebuild(), m.A, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(sp.left @ sp.right, np.eye(m.n), atol=1e-10)
    # the kept coordinates obey their own recursion exactly
    np.testing.assert_allclose(sp.to_kept @ m.A, sp.kept @ sp.to_kept, atol=1e-10)
    split_eigs = np.sort_complex(np.linalg.eigvals(sp.split))
    want = np.sort_complex(np.array([md.eigenvalue for md in lin.lightly_damped_modes(m.A, m.dt)
                                     for md in (md,)] + [md.eigenvalue.conjugate() for md in
                                                         lin.lightly_damped_modes(m.A, m.dt)]))
    np.testing.assert_allclose(split_eigs, want, rtol=1e-9, atol=1e-12)
