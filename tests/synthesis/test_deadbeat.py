"""Deadbeat gains: the paper's printed gain, Ackermann, nilpotency on random pairs, errors."""

from __future__ import annotations

import control
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from deadbeat.errors import ModelError, NotControllableError, SolverError
from deadbeat.models import load_model
from deadbeat.synthesis import DeadbeatGain, controllability_staircase, deadbeat_gain

METHODS = ("default", "paper")

#: The paper's printed gain on the experiment (eq. 20), one decimal printed.
PAPER_G = [-104.7, 8942.0, -184.5, 12760.4]


@pytest.fixture(scope="module")
def experiment():
    return load_model("experiment")


@pytest.mark.parametrize("method", METHODS)
def test_experiment_reproduces_printed_gain_to_every_digit(experiment, method):
    dg = deadbeat_gain(experiment.A, experiment.B, method=method)
    assert isinstance(dg, DeadbeatGain)
    assert dg.G.shape == (1, 4)
    assert np.round(dg.G.ravel(), 1).tolist() == PAPER_G
    assert dg.index == 4
    assert dg.controllability_indices == (4,)
    assert dg.method == method
    assert dg.nilpotency_residual < 1e-9
    np.testing.assert_array_equal(dg.K, -dg.G)
    law = dg.controller(umax=1300)
    assert law.make_step([-30, -10, 0, 0]).tolist() == [-1300.0]  # G e = -86279 saturates


@pytest.mark.parametrize("method", METHODS)
def test_experiment_equals_acker(experiment, method):
    K = control.acker(experiment.A, experiment.B, np.zeros(4))
    G = deadbeat_gain(experiment.A, experiment.B, method=method).G
    assert np.linalg.norm(G + K) <= 1e-9 * np.linalg.norm(K)


def _ctrb_cond(A, B):
    return np.linalg.cond(control.ctrb(A, B))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 6))
def test_single_input_equals_acker(seed, n):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    B = rng.normal(size=(n, 1))
    # acker itself inverts the controllability matrix: keep it accurate to ~1e-12
    assume(_ctrb_cond(A, B) < 1e4)
    K = control.acker(A, B, np.zeros(n))
    G = deadbeat_gain(A, B).G
    assert np.linalg.norm(G + K) <= 1e-9 * np.linalg.norm(K)
    if np.linalg.cond(A) < 10:
        # the paper's inverse powers amplify errors by up to cond(A)^n: only where that is
        # benign does it keep nine digits (measured: 4e-4 relative at cond(A) = 1.5e3, n = 6)
        G = deadbeat_gain(A, B, method="paper").G
        assert np.linalg.norm(G + K) <= 1e-9 * np.linalg.norm(K)


def _random_pair(seed: int, n: int, m: int, kind: str):
    """A random pair: generic, with delay states (singular A), or badly scaled."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    B = rng.normal(size=(n, m))
    if kind == "delay":
        # the inputs act through one-sample delays: x_d(k+1) = u(k), A singular
        core = n - m
        A = np.block([[A[:core, :core], B[:core]], [np.zeros((m, core)), np.zeros((m, m))]])
        B = np.vstack([np.zeros((core, m)), np.eye(m)])
    elif kind == "scaled":
        # states in units six decades apart (counts next to radians): cond(T) up to 1e6
        s = 10.0 ** rng.uniform(-3, 3, size=n)
        A = A / s[None, :] * s[:, None]
        B = B * s[:, None]
    elif kind == "near-singular":
        # a fast mode sampled slowly: one eigenvalue 1e-8, cond(A) ~ 1e8 and more
        V = rng.normal(size=(n, n))
        lam = rng.uniform(0.2, 1.2, size=n)
        lam[0] = 1e-8
        A = V @ np.diag(lam) @ np.linalg.inv(V)
    # Not included: eigenvalues clustered within 1e-3 with one input. The deadbeat gain
    # itself is then ~1e8 and the exact gain, merely rounded to double, already has
    # ||(A + B G)^n|| >> 1: the residual measures the problem there, not the method.
    return A, B


def _controllability_index(A, B):
    n = A.shape[0]
    for k in range(1, n + 1):
        if np.linalg.matrix_rank(control.ctrb(A, B)[:, : k * B.shape[1]]) == n:
            return k
    return None


def _rounding_floor(A, B, G, index):
    """The nilpotency residual that merely rounding ``G`` to double causes.

    A perturbation ``dG`` with ``||dG|| = eps ||G||`` changes ``(A + B G)^index`` by about
    ``index ||A_c||^(index-1) ||B|| eps ||G||``. Divided by the residual's normalization
    ``max(1, ||A||^index)``, this is what even the exact gain, rounded, shows: a method can
    do no better, and a backward-stable one does not do much worse.
    """
    eps = np.finfo(float).eps
    Ac = A + B @ G
    return (index * eps * np.linalg.norm(B, 2) * np.linalg.norm(G, 2)
            * np.linalg.norm(Ac, 2) ** (index - 1) / max(1.0, np.linalg.norm(A, 2) ** index))


#: The default method stays within this factor of the rounding floor (measured: <= 7).
FLOOR_FACTOR = 100.0


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(4, 8),
    m=st.integers(1, 3),
    kind=st.sampled_from(["generic", "delay", "scaled", "near-singular"]),
)
def test_default_method_is_nilpotent_of_the_controllability_index(seed, n, m, kind):
    A, B = _random_pair(seed, n, m, kind)
    assume(controllability_staircase(A, B).controllable_dimension == n)
    dg = deadbeat_gain(A, B)
    floor = _rounding_floor(A, B, dg.G, dg.index)
    # backward-stable: never much above what rounding the exact gain gives
    assert dg.nilpotency_residual <= FLOOR_FACTOR * floor + 1e-300
    if floor <= 1e-10:
        # the acceptance line; where the gain is so large that the rounded exact gain
        # already exceeds it (nearly uncontrollable pairs), no method can meet it
        assert dg.nilpotency_residual < 1e-8
    Ac = A + B @ dg.G
    # the index is the controllability index, and it is tight
    assert dg.index == len(controllability_staircase(A, B).blocks)
    assert sum(dg.controllability_indices) == n
    assert max(dg.controllability_indices) == dg.index
    if kind in ("generic", "delay"):  # well scaled: rank of the Krylov matrix is reliable
        assert dg.index == _controllability_index(A, B)
    if floor <= 1e-10:  # (A + B G)^(index - 1) is clearly not zero
        prev = np.linalg.matrix_power(Ac, dg.index - 1)
        assert np.linalg.norm(prev, 2) > 1e3 * dg.nilpotency_residual * max(
            1.0, np.linalg.norm(A, 2) ** dg.index
        )


def test_most_random_pairs_meet_the_residual_bound():
    # the filter above must not hollow the acceptance line out
    rng = np.random.default_rng(20261213)
    met = total = 0
    for kind in ("generic", "delay", "scaled", "near-singular"):
        for _ in range(25):
            n, m = int(rng.integers(4, 9)), int(rng.integers(1, 4))
            A, B = _random_pair(int(rng.integers(0, 2**31)), n, m, kind)
            if controllability_staircase(A, B).controllable_dimension < n:
                continue
            total += 1
            met += deadbeat_gain(A, B).nilpotency_residual < 1e-8
    assert met >= 0.8 * total


def test_paper_method_needs_invertible_a():
    A, B = _random_pair(3, 6, 2, "delay")
    assert deadbeat_gain(A, B).nilpotency_residual < 1e-12
    with pytest.raises(ModelError, match="needs A invertible.*method='default'"):
        deadbeat_gain(A, B, method="paper")


def test_paper_method_loses_accuracy_when_a_is_nearly_singular():
    # a nearly singular A (a fast mode sampled slowly: eigenvalue 0.01): the paper's
    # inverse powers A^-k grow like 100^k; the staircase never forms them. (At 1e-3 the
    # inverse powers lose the rank altogether: test_paper_method_reports_lost_rank.)
    rng = np.random.default_rng(11)
    n = 6
    V = rng.normal(size=(n, n))
    A = V @ np.diag([1e-2, 0.3, 0.5, 0.9, 1.0, 1.1]) @ np.linalg.inv(V)
    B = rng.normal(size=(n, 1))
    default = deadbeat_gain(A, B)
    paper = deadbeat_gain(A, B, method="paper")
    assert default.nilpotency_residual < 1e-10
    assert paper.nilpotency_residual > 1e-8  # misses the acceptance bound
    assert paper.nilpotency_residual > 1e3 * default.nilpotency_residual


def test_paper_method_reports_lost_rank():
    # eigenvalue 1e-8 and random eigenvectors: the inverse powers align with one direction
    A, B = _random_pair(0, 6, 1, "near-singular")
    assert deadbeat_gain(A, B).index == 6
    with pytest.raises(SolverError, match="lost rank in the inverse powers.*method='default'"):
        deadbeat_gain(A, B, method="paper")


def test_multi_input_index_below_state_count():
    rng = np.random.default_rng(7)
    A = rng.normal(size=(6, 6))
    B = rng.normal(size=(6, 3))
    for method in METHODS:
        dg = deadbeat_gain(A, B, method=method)
        assert dg.index == 2
        assert dg.controllability_indices == (2, 2, 2)
        Ac = A + B @ dg.G
        assert np.linalg.norm(np.linalg.matrix_power(Ac, 2)) < 1e-10
        assert np.linalg.norm(Ac) > 1e-3


def test_dependent_input_column_gets_index_zero():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(4, 4))
    b = rng.normal(size=(4, 1))
    B = np.hstack([b, 2 * b])
    for method in METHODS:
        dg = deadbeat_gain(A, B, method=method)
        assert dg.controllability_indices == (4, 0)
        assert dg.index == 4
        assert dg.nilpotency_residual < 1e-10


def test_staircase_is_an_orthogonal_similarity():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(5, 5))
    B = rng.normal(size=(5, 2))
    s = controllability_staircase(A, B)
    np.testing.assert_allclose(s.Q.T @ s.Q, np.eye(5), atol=1e-14)
    np.testing.assert_allclose(s.Q.T @ A @ s.Q, s.H, atol=1e-13)
    np.testing.assert_allclose(s.Q.T @ B, s.B, atol=1e-13)
    assert s.blocks == (2, 2, 1)
    assert np.all(s.B[2:] == 0)
    assert np.all(s.H[4:, :2] == 0)  # block Hessenberg: block 3 sees only block 2


@pytest.mark.parametrize("method", METHODS)
def test_not_controllable_names_eigenvalue_and_dimension(method):
    A = np.diag([0.5, 0.9, 1.2])
    B = np.array([[1.0], [1.0], [0.0]])
    with pytest.raises(NotControllableError, match=r"dimension 2 of 3.*PBH.*1\.2"):
        deadbeat_gain(A, B, method=method)


def test_not_controllable_repeated_eigenvalue_single_input():
    # a repeated eigenvalue with one input: one copy is always uncontrollable
    A = np.eye(2) * 0.7
    B = np.array([[1.0], [2.0]])
    with pytest.raises(NotControllableError, match=r"dimension 1 of 2.*: 0\.7$"):
        deadbeat_gain(A, B)


def test_not_controllable_complex_pair():
    A = np.zeros((3, 3))
    A[0, 0] = 0.5
    A[1:, 1:] = [[0.8, -0.3], [0.3, 0.8]]
    B = np.array([[1.0], [0.0], [0.0]])
    with pytest.raises(NotControllableError, match=r"dimension 1 of 3.*0\.8\+0\.3j.*0\.8-0\.3j"):
        deadbeat_gain(A, B)


def test_bad_arguments():
    with pytest.raises(ModelError, match="method must be one of"):
        deadbeat_gain(np.eye(2), np.ones((2, 1)), method="fast")
    with pytest.raises(ModelError, match="B must have 2 rows"):
        deadbeat_gain(np.eye(2), np.ones((3, 1)))
    with pytest.raises(ModelError, match="A must be a square matrix"):
        deadbeat_gain(np.ones((2, 3)), np.ones((2, 1)))
    with pytest.raises(ModelError, match="finite"):
        deadbeat_gain([[np.nan, 0], [0, 1]], [[1], [1]])
    with pytest.raises(TypeError):
        deadbeat_gain(np.eye(2), np.ones((2, 1)), "paper")  # options are keyword-only


def test_vector_b_is_one_input():
    dg = deadbeat_gain([[1, 1], [0, 1]], [0.5, 1])
    np.testing.assert_allclose(dg.G, [[-1.0, -1.5]], rtol=1e-12)
    np.testing.assert_allclose(dg.closed_loop_eigenvalues, 0, atol=1e-6)


@pytest.mark.parametrize("module", ["_deadbeat", "_sequences", "_sequence_common", "_minimax",
                                    "_bounded", "_min_time", "_sweeps"])
def test_docstring_examples_run(module):
    import doctest
    import importlib

    mod = importlib.import_module(f"deadbeat.synthesis.{module}")
    result = doctest.testmod(mod, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0
