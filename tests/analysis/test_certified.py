"""The Hu-Lin certified region: a proof that never contradicts the simulation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deadbeat.analysis import certified_region, find_onset, saturated_deadbeat
from deadbeat.errors import ModelError
from deadbeat.models import DiscreteModel

E0 = np.array([-30.0, -10.0, 0.0, 0.0])
LEVEL = 150_000.0


@pytest.fixture(scope="module")
def region(experiment):
    m, G = experiment
    return certified_region(m, G, E0, umax=LEVEL)


def _contraction(P, AD):
    """||C^T A_D C^-T||_2 with P = C C^T: below 1 iff A_D^T P A_D < P."""
    C = np.linalg.cholesky(P)
    return np.linalg.norm(C.T @ AD @ np.linalg.inv(C.T), 2)


def test_certificate_holds_independently(experiment, region):
    m, G = experiment
    P, H = region.P, region.H
    assert np.all(np.linalg.eigvalsh(P) > 0)
    # Linear region of H contains the ellipsoid: max over E of |h x| = sqrt(h P^-1 h^T) <= S.
    assert np.sqrt(H[0] @ np.linalg.solve(P, H[0])) <= LEVEL * (1 + 1e-9)
    for AD in (m.A + m.B @ G, m.A + m.B @ H):  # the two vertices (D = 1, D = 0)
        assert _contraction(P, AD) < 1.0
    assert region.contains(region.alpha * E0)
    assert not region.contains(1.001 * region.alpha * E0)


def test_never_beyond_simulated_onset_and_close_to_it(experiment, region):
    m, G = experiment
    onset = find_onset(m, G, E0)
    alpha_sim = LEVEL / onset.upper  # homogeneity: alpha x0 at S is x0 at S / alpha
    assert region.alpha <= alpha_sim
    assert region.simulated_ratio(alpha_sim) > 0.5  # measured: about 0.8
    assert saturated_deadbeat(m, G, region.alpha * E0, umax=LEVEL).settled


def test_scale_invariance(experiment, region):
    # sat_S(G x) = S sat_1(G x / S): the certified alpha scales with S.
    m, G = experiment
    small = certified_region(m, G, E0, umax=1.0)
    assert small.alpha * LEVEL == pytest.approx(region.alpha, rel=0.05)


@settings(max_examples=12, deadline=None)
@given(
    st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
        lambda v: np.linalg.norm(v) > 0.1
    ),
    st.integers(0, 2**31 - 1),
)
def test_certified_region_consistent_with_simulation(experiment, direction, seed):
    m, G = experiment
    d = np.array(direction) * np.array([30.0, 10.0, 3.0, 1.0])
    level = 1000.0
    r = certified_region(m, G, d, umax=level)
    onset = find_onset(m, G, d, rtol=1e-4)
    if onset.upper is not None and onset.lower is not None:
        assert r.alpha <= level / onset.lower  # never certifies beyond a failing scale
    assert saturated_deadbeat(m, G, r.alpha * d, umax=level).settled
    # Points on the ellipsoid's boundary in random directions converge too.
    rng = np.random.default_rng(seed)
    L = np.linalg.cholesky(np.linalg.inv(r.P))
    for u in rng.normal(size=(5, 4)):
        x = 0.999 * L @ (u / np.linalg.norm(u))
        assert r.contains(x)
        assert saturated_deadbeat(m, G, x, umax=level).settled


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"x0": np.zeros(4)}, "x0 must not be zero"),
        ({"umax": np.inf}, "umax must be finite"),
        ({"umax": -1.0}, "umax must be positive"),
        ({"solver": "MOSEK"}, "solver must be one of CLARABEL, SCS"),
        ({"margin": 2.0}, r"margin must be in \(0, 1\)"),
    ],
)
def test_bad_input(experiment, kwargs, match):
    m, G = experiment
    args = {"x0": E0, "umax": LEVEL, **kwargs}
    x0 = args.pop("x0")
    with pytest.raises(ModelError, match=match):
        certified_region(m, G, x0, **args)


def test_unstable_closed_loop_rejected():
    m = DiscreteModel([[1.5]], [[1.0]], 0.1)
    with pytest.raises(ModelError, match="must be Schur stable"):
        certified_region(m, [[0.0]], [1.0], umax=1.0)


def test_limit_is_the_deprecated_name_of_umax(region):
    np.testing.assert_array_equal(region.umax, [LEVEL])
    with pytest.warns(DeprecationWarning, match="use CertifiedRegion.umax"):
        np.testing.assert_array_equal(region.limit, region.umax)
