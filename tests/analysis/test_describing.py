"""Describing function, L(z) two ways, every real crossing, candidates and their stability."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deadbeat.analysis import (
    describing_function,
    faddeev_leverrier,
    inverse_describing_function,
    limit_cycle_candidates,
    loop_transfer,
    matching_candidate,
    real_crossings,
    saturated_deadbeat,
)
from deadbeat.errors import ModelError
from deadbeat.models import DiscreteModel, load_model
from deadbeat.synthesis import deadbeat_gain

E0 = np.array([-30.0, -10.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def candidates(experiment):
    m, G = experiment
    return limit_cycle_candidates(m, G)


# ------------------------------------------------------------------ DF
def test_describing_function_values():
    # (2/pi)[asin(1/2) + (1/2) sqrt(3/4)]
    assert describing_function(2.0) == pytest.approx(
        (2 / np.pi) * (np.pi / 6 + 0.5 * np.sqrt(0.75)), rel=1e-15
    )
    assert describing_function(0.3) == 1.0 and describing_function(1.0) == 1.0
    assert describing_function(4.0, S=2.0) == describing_function(2.0)
    # large amplitude: 4 S / (pi M)
    assert describing_function(1e6) == pytest.approx(4 / (np.pi * 1e6), rel=1e-9)
    d = describing_function(np.linspace(1, 50, 200))
    assert np.all(np.diff(d) < 0)


@settings(max_examples=60, deadline=None)
@given(st.floats(1.0 + 1e-9, 1e7), st.floats(1e-3, 1e6))
def test_describing_function_round_trip(ratio, S):
    M = ratio * S
    assert inverse_describing_function(describing_function(M, S), S) == pytest.approx(M, rel=1e-8)


@settings(max_examples=40, deadline=None)
@given(st.floats(1e-6, 1.0 - 1e-9))
def test_inverse_round_trip(df):
    assert describing_function(inverse_describing_function(df)) == pytest.approx(df, rel=1e-12)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: describing_function(1.0, S=0.0), "S must be a positive number"),
        (lambda: describing_function(-1.0), "M must be finite and non-negative"),
        (lambda: inverse_describing_function(1.5), r"DF must be in \(0, 1\]"),
        (lambda: inverse_describing_function(0.0), r"DF must be in \(0, 1\]"),
    ],
)
def test_df_bad_input(call, match):
    with pytest.raises(ModelError, match=match):
        call()


# ------------------------------------------------------------------ L(z)
def test_faddeev_leverrier_matches_characteristic_polynomial_and_adjugate():
    rng = np.random.default_rng(3)
    for n in range(1, 9):
        A = rng.normal(size=(n, n))
        Bk, d = faddeev_leverrier(A)
        np.testing.assert_allclose(d, np.poly(A), rtol=1e-9, atol=1e-9)
        z = 0.3 + 1.1j
        adj = sum(Bk[k] * z ** (n - 1 - k) for k in range(n))
        np.testing.assert_allclose(adj, np.polyval(d, z) * np.linalg.inv(z * np.eye(n) - A),
                                   rtol=1e-9, atol=1e-9)


def _unit_circle():
    th = np.linspace(1e-3, np.pi, 2001)
    return np.exp(1j * th)


def test_loop_transfer_two_ways_agree_on_experiment(experiment):
    m, G = experiment
    L = loop_transfer(m, G)
    z = _unit_circle()
    direct, fl = L(z), L(z, method="faddeev-leverrier")
    assert np.max(np.abs(direct - fl) / np.abs(direct)) < 1e-10


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 6), st.integers(0, 2**31 - 1))
def test_loop_transfer_two_ways_agree_on_random_systems(n, seed):
    rng = np.random.default_rng(seed)
    A = rng.uniform(-1, 1, (n, n)) * 0.9 / n
    m = DiscreteModel(A, rng.normal(size=(n, 1)), 0.01)
    L = loop_transfer(m, rng.normal(size=(1, n)))
    z = _unit_circle()
    direct, fl = L(z), L(z, method="faddeev-leverrier")
    scale = np.maximum(np.abs(direct), 1e-3 * np.max(np.abs(direct)))
    assert np.max(np.abs(direct - fl) / scale) < 1e-10


def test_eq31_N_D_are_L_in_the_w_plane(experiment):
    m, G = experiment
    L = loop_transfer(m, G)
    wn = np.geomspace(1e-3, 1e3, 50)
    z = (1 + 1j * wn) / (1 - 1j * wn)
    np.testing.assert_allclose(L.N(wn) / L.D(wn), L(z), rtol=1e-9)
    np.testing.assert_allclose(L.F(wn) / np.abs(L.D(wn)) ** 2, L(z).imag, rtol=1e-7, atol=1e-12)


# ------------------------------------------------------------------ crossings in closed form
def _chain(g) -> DiscreteModel:
    """x1 <- x2 <- ... <- xk <- u: with gain g, L(z) = sum_j g[j] z^-(k-j)."""
    k = len(g)
    return DiscreteModel(np.eye(k, k, 1), np.eye(k)[:, [k - 1]], 1.0), np.array([g], float)


@pytest.mark.parametrize("k", [2, 3, 4, 5])
def test_pure_delay_crossings(k):
    # L = z^-k is real at theta = j pi / k with L = (-1)^j.
    m, g = _chain([1.0] + [0.0] * (k - 1))
    cs = real_crossings(loop_transfer(m, g))
    inner = [c for c in cs if not c.nyquist]
    theta = np.array([c.omega for c in inner]) * m.dt
    np.testing.assert_allclose(theta, np.arange(1, k) * np.pi / k, rtol=1e-12)
    np.testing.assert_allclose([c.re_L for c in inner], [(-1) ** j for j in range(1, k)],
                               atol=1e-12)
    expected_wn = np.tan(np.arange(1, k) * np.pi / (2 * k))
    np.testing.assert_allclose([c.omega_N for c in inner], expected_wn, rtol=1e-12)
    assert cs[-1].nyquist and cs[-1].re_L == pytest.approx((-1) ** k)


def test_two_tap_crossing():
    # L = c1/z + c2/z^2: Im L = -sin(th) (c1 + 2 c2 cos th) = 0 at cos th = -c1/(2 c2).
    c1, c2 = 0.6, 1.0
    m, g = _chain([c2, c1])
    (c, nyq) = real_crossings(loop_transfer(m, g))
    th = np.arccos(-c1 / (2 * c2))
    assert c.omega == pytest.approx(th, rel=1e-12)
    assert c.re_L == pytest.approx(c1 * np.cos(th) + c2 * np.cos(2 * th), rel=1e-12)
    assert nyq.nyquist and nyq.re_L == pytest.approx(-c1 + c2)


def test_tangent_crossing_is_found():
    # L = 1/z + 1/z^2 + 0.5/z^3: Im L = -sin th (4 b c^2 + 2 a c + 1 - b) with a = 1, b = 0.5,
    # a double root at cos th = -1/2 (theta = 2 pi / 3) where F touches zero without a sign change.
    m, g = _chain([0.5, 1.0, 1.0])
    L = loop_transfer(m, g)
    cs = [c for c in real_crossings(L) if not c.nyquist]
    assert len(cs) == 1
    assert cs[0].omega_N == pytest.approx(np.sqrt(3), rel=1e-6)
    assert cs[0].re_L == pytest.approx(-0.5, rel=1e-9)
    wn = np.geomspace(1e-3, 1e3, 20001)
    assert np.all(L.F(wn) <= 1e-12)  # no sign change anywhere: the grid alone would miss it


# ------------------------------------------------------------------ the paper's loop
def test_experiment_crossings_and_candidates(experiment, candidates):
    m, G = experiment
    cs = real_crossings(loop_transfer(m, G))
    assert cs[-1].nyquist and cs[-1].omega == pytest.approx(np.pi / m.dt)
    assert len(candidates) == 2
    low, high = candidates
    assert low.omega == pytest.approx(40.4, rel=0.01)
    assert low.re_L == pytest.approx(505, rel=0.01)
    assert high.omega == pytest.approx(307, rel=0.01)
    assert high.re_L == pytest.approx(1.30, rel=0.01)
    for c in candidates:
        assert c.DF == pytest.approx(1 / c.re_L)
        assert describing_function(c.amplitude_ratio) == pytest.approx(c.DF, rel=1e-10)
        assert c.period_s == pytest.approx(2 * np.pi / c.omega)
        assert c.period_samples == pytest.approx(c.period_s / m.dt)
    assert low.amplitude_ratio == pytest.approx(640, rel=0.01)
    assert high.amplitude_ratio == pytest.approx(1.5, rel=0.03)


def test_stable_candidate_is_the_low_frequency_one_and_matches_simulation(experiment, candidates):
    m, G = experiment
    low, high = candidates
    assert low.stable and not high.stable  # Loeb
    assert low.attracting and not high.attracting  # simulation started on each
    run = saturated_deadbeat(m, G, E0, umax=150_000)
    assert abs(low.period_samples - run.period_samples) <= 0.10 * run.period_samples
    assert matching_candidate(candidates, run) is low
    # The oscillation started near the unstable high-frequency candidate ends on the low one.
    assert high.simulated_period_samples == pytest.approx(low.period_samples, rel=0.1)


def test_nyquist_candidate_uses_the_exact_period_two_describing_function():
    # x+ = -2x + sat(1.5x): L = 1.5/(z + 2), L(-1) = 1.5; the orbit +-1 has |g x| = 1.5 S.
    m = DiscreteModel([[-2.0]], [[1.0]], 0.01)
    (c,) = limit_cycle_candidates(m, [[1.5]])
    assert c.nyquist and c.period_samples == pytest.approx(2.0)
    assert c.amplitude_ratio == pytest.approx(1.5)
    run = saturated_deadbeat(m, [[1.5]], [1.0], umax=1.0)
    assert run.period_samples == 2.0 and run.command_amplitude[0] == pytest.approx(1.5)
    assert not c.stable  # the orbit's multiplier is 4: unstable, as Loeb says


def test_multi_input_one_channel_saturating():
    rng = np.random.default_rng(7)
    A, B = rng.normal(size=(4, 4)) * 0.5, rng.normal(size=(4, 2))
    m = DiscreteModel(A, B, 0.01)
    G = deadbeat_gain(A, B).G
    L1 = loop_transfer(m, G, channel=1)
    single = DiscreteModel(A + B[:, [0]] @ G[[0]], B[:, [1]], 0.01)
    L_ref = loop_transfer(single, G[[1]])
    z = _unit_circle()
    np.testing.assert_allclose(L1(z), L_ref(z), rtol=1e-9, atol=1e-12)
    with pytest.raises(ModelError, match="channel must be an input index in 0..1"):
        loop_transfer(m, G, channel=2)
    assert {c.channel for c in limit_cycle_candidates(m, G, simulate=False)} <= {0, 1}


def test_gain_shape_checked(experiment):
    m, _ = experiment
    with pytest.raises(ModelError, match="G must be 1x4"):
        loop_transfer(m, np.ones((2, 4)))


# ------------------------------------------------------------------ python-control
def test_python_control_reports_a_different_frequency(experiment, candidates):
    """Documented, not depended on.

    ``control.describing_function_response`` on the same sampled loop finds the
    right amplitudes (the intersections are geometric), but for a discrete-time
    system the "omega" it returns is the imaginary part of the contour point
    ``z = e^{iwT}``, i.e. ``sin(w T)`` (0.201 and 0.999 here instead of 40.4 and
    307 rad/s), and its refinement step evaluates ``H(1j * omega)``, i.e. at
    ``z = i omega``, which moves both frequency and amplitude elsewhere.
    """
    import control

    m, G = experiment
    H = control.ss(m.A, m.B, -G, 0, m.dt)  # negative-feedback form: H = -L, H N = -1
    F = control.saturation_nonlinearity(1)
    amps = np.geomspace(1.01, 2000, 150)
    om = np.geomspace(1, np.pi / m.dt * 0.999, 1500)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        raw = sorted(control.describing_function_response(H, F, amps, omega=om, refine=False)
                     .intersections, key=lambda t: -t[0])
        refined = sorted(control.describing_function_response(H, F, amps, omega=om)
                         .intersections, key=lambda t: -t[0])
    ours = sorted(candidates, key=lambda c: -c.amplitude_ratio)
    for (a, w), c in zip(raw, ours, strict=True):
        assert a == pytest.approx(c.amplitude_ratio, rel=2e-3)  # amplitudes agree
        assert w == pytest.approx(np.sin(c.omega * m.dt), rel=2e-3)  # "omega" is sin(wT)
        assert abs(w - c.omega) > 0.9 * c.omega  # far from the true frequency
    for (_, w), c in zip(refined, ours, strict=True):
        assert abs(w - c.omega) > 0.9 * c.omega


def test_poles_on_the_unit_circle_are_not_crossings():
    # Eigenvalues at z = -1 and at e^{+-i pi/10}: L is infinite there, F vanishes with D.
    th = np.pi / 10
    rot = [[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]
    m = DiscreteModel(np.block([[np.array(rot), np.zeros((2, 1))], [np.zeros((1, 2)), -1.0]]),
                      [[0.0], [1.0], [1.0]], 0.01)
    cs = real_crossings(loop_transfer(m, [[1.0, 0.3, 0.2]]))
    assert not any(c.nyquist for c in cs)
    for c in cs:
        assert abs(c.omega * m.dt - th) > 1e-6
        assert np.isfinite(c.re_L)


@pytest.mark.parametrize("name", ["belt-drive", "two-link-belt", "flexible-arm"])
def test_library_models_crossings_are_verified(name):
    # Regression: rounding-level sign changes of F (rigid-body double pole at z = 1) must
    # neither crash the refinement nor produce unverified crossings.
    m = load_model(name)
    G = deadbeat_gain(m.A, m.B).G
    for ch in range(m.m):
        L = loop_transfer(m, G, channel=ch)
        for c in real_crossings(L):
            z = -1.0 if c.nyquist else (1 + 1j * c.omega_N) / (1 - 1j * c.omega_N)
            Lz = L(z)
            assert abs(Lz.imag) <= 1e-8 * abs(Lz) and Lz.real == pytest.approx(c.re_L)
        # Away from the double pole at z = 1 the two evaluations agree to 1e-10.
        z = np.exp(1j * np.linspace(0.05, np.pi, 2000))
        direct, fl = L(z), L(z, method="faddeev-leverrier")
        assert np.max(np.abs(direct - fl) / np.abs(direct)) < 1e-10
