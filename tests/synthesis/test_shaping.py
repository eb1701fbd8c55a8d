"""Input shapers: closed-form amplitudes, insensitivity bands, the model's modes, shaped moves."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.optimize

from deadbeat.errors import ModelError
from deadbeat.models import DiscreteModel, load_model
from deadbeat.synthesis import (
    VibrationMode,
    input_shaper,
    lightly_damped_modes,
    min_time_sequence,
    residual_vibration,
    rigid_body_part,
    shaped_move,
)

W = 2 * math.pi  # 1 Hz
V = 0.05


def _K(z: float) -> float:
    return math.exp(-z * math.pi / math.sqrt(1 - z * z))


@pytest.mark.parametrize("z", [0.0, 0.05, 0.2])
def test_zv_closed_form(z):
    s = input_shaper((W, z), kind="zv")
    K = _K(z)
    Td = 2 * math.pi / (W * math.sqrt(1 - z * z))
    np.testing.assert_allclose(s.amplitudes, [1 / (1 + K), K / (1 + K)], rtol=1e-14)
    np.testing.assert_allclose(s.times, [0, Td / 2], rtol=1e-14)
    assert s.residual_vibration(W) < 1e-14


@pytest.mark.parametrize("z", [0.0, 0.05, 0.2])
def test_zvd_closed_form(z):
    s = input_shaper((W, z), kind="zvd")
    K = _K(z)
    np.testing.assert_allclose(s.amplitudes, np.array([1, 2 * K, K * K]) / (1 + K) ** 2,
                               rtol=1e-14)
    assert s.residual_vibration(W) < 1e-14
    h = 1e-5 * W  # zero slope too
    assert abs(s.residual_vibration(W + h) - s.residual_vibration(W - h)) / (2 * h) < 1e-8


def test_ei_undamped_closed_form():
    s = input_shaper((W, 0.0), kind="ei")
    np.testing.assert_allclose(s.amplitudes, [(1 + V) / 4, (1 - V) / 2, (1 + V) / 4], rtol=1e-14)
    np.testing.assert_allclose(s.times, [0, 0.5, 1.0], rtol=1e-14)
    assert s.residual_vibration(W) == pytest.approx(V, rel=1e-12)


def test_ei_damped_meets_its_definition_and_singhose_fit():
    z = 0.2
    s = input_shaper((W, z), kind="ei")
    assert s.amplitudes.sum() == pytest.approx(1, abs=1e-14)
    assert s.residual_vibration(W) == pytest.approx(V, abs=1e-10)
    h = 1e-5 * W
    slope = (s.residual_vibration(W + h) - s.residual_vibration(W - h)) / (2 * h)
    assert abs(slope) * W < 1e-6
    for bracket in ((0.6, 0.99), (1.01, 1.5)):  # a zero below and one above the design
        res = scipy.optimize.minimize_scalar(lambda r: float(s.residual_vibration(r * W)),
                                             bounds=bracket, method="bounded",
                                             options={"xatol": 1e-12})
        assert res.fun < 1e-8
    # Singhose, Seering and Singer's curve fit (for Vtol 5%) of A1 and A3 over the damping
    a1 = 0.24968 + 0.24961 * V + 0.80008 * z + 1.23328 * V * z + 0.49599 * z**2 \
        + 3.17316 * V * z**2
    a3 = 0.25149 + 0.21474 * V - 0.83249 * z + 1.41498 * V * z + 0.85181 * z**2 \
        - 4.90094 * V * z**2
    assert s.amplitudes[0] == pytest.approx(a1, abs=2e-3)
    assert s.amplitudes[2] == pytest.approx(a3, abs=2e-3)


@pytest.mark.parametrize(
    ("kind", "half_width", "about"),
    [
        ("zv", 2 * math.asin(V) / math.pi, 0.03),  # |cos(pi r / 2)| <= V
        ("zvd", 2 * math.asin(math.sqrt(V)) / math.pi, 0.14),  # cos^2(pi r / 2) <= V
        # |(1 - V)/2 + (1 + V)/2 cos(pi r)| <= V: cos(pi r) >= (3V - 1)/(1 + V)
        ("ei", 1 - math.acos((3 * V - 1) / (1 + V)) / math.pi, 0.20),
    ],
)
def test_five_percent_insensitivity_bands_undamped(kind, half_width, about):
    s = input_shaper((W, 0.0), kind=kind)
    lo, hi = s.insensitivity(0.05)
    assert lo == pytest.approx(1 - half_width, abs=1e-9)
    assert hi == pytest.approx(1 + half_width, abs=1e-9)
    assert half_width == pytest.approx(about, abs=0.006)


def test_insensitivity_grows_zv_zvd_ei():
    widths = [np.subtract(*input_shaper((W, 0.2), kind=k).insensitivity()[::-1])
              for k in ("zv", "zvd", "ei")]
    assert widths[0] < widths[1] < widths[2]


def test_modes_from_the_discrete_eigenvalues():
    (belt,) = lightly_damped_modes(load_model("experiment"))
    assert belt.period == pytest.approx(0.109, abs=0.0005)  # paper-notes.md: period 0.109 s
    (belt,) = lightly_damped_modes(load_model("belt-drive"))
    assert belt.damping == pytest.approx(0.209, abs=0.0005)  # paper-notes.md: derived 0.209
    assert lightly_damped_modes(load_model("belt-drive"), max_damping=0.2) == ()


def test_two_modes_convolve():
    A = np.diag([1.0, 1.0, 1.0, 1.0])
    # two undamped oscillators at 1 and 3 Hz, discretized exactly (rotation blocks)
    dt = 0.01
    blocks = []
    for f in (1.0, 3.0):
        c, s = math.cos(2 * math.pi * f * dt), math.sin(2 * math.pi * f * dt)
        blocks.append([[c, s], [-s, c]])
    A[:2, :2], A[2:, 2:] = blocks
    model = DiscreteModel(A, [[0], [1], [0], [1]], dt)
    sh = input_shaper(model, kind="zv")
    assert [m.frequency for m in sh.modes] == pytest.approx([2 * math.pi, 6 * math.pi])
    assert len(sh.times) == 4 and sh.amplitudes.sum() == pytest.approx(1)
    for mode in sh.modes:
        assert sh.residual_vibration(mode.frequency, 0.0) < 1e-12


def test_sampled_shaper_and_shape():
    s = input_shaper((W, 0.0), kind="zvd")
    w = s.sampled(0.25)  # impulses at 0, 0.5, 1.0 s: on the grid
    np.testing.assert_allclose(w, [0.25, 0, 0.5, 0, 0.25])
    w = s.sampled(0.3)  # 0.5 s lies 2/3 of the way from 0.3 to 0.6
    assert w.sum() == pytest.approx(1)
    assert w[1] == pytest.approx(0.5 / 3) and w[2] == pytest.approx(0.5 * 2 / 3)
    assert w[3] == pytest.approx(0.25 * 2 / 3) and w[4] == pytest.approx(0.25 / 3)
    U = s.shape(np.ones(4), 0.25)
    assert U.shape == (8, 1) and U.max() <= 1 + 1e-12 and U.sum() == pytest.approx(4)


def test_rigid_body_part_is_exact():
    model = load_model("belt-drive")
    reduced, T = rigid_body_part(model)
    assert reduced.n == 2
    np.testing.assert_allclose(np.linalg.eigvals(reduced.A), [1, 1], atol=1e-7)
    np.testing.assert_allclose(T @ model.A, reduced.A @ T, atol=1e-12)
    np.testing.assert_allclose(T @ model.B, reduced.B, atol=1e-15)


def test_shaped_move_on_the_belt_drive():
    model = load_model("belt-drive")
    e0 = [-1.0, 0.0, -0.5, 0.0]
    reduced, T = rigid_body_part(model)
    bang = min_time_sequence(reduced, T @ np.array(e0), umax=20).U
    X = model.simulate(e0, np.vstack([bang, np.zeros((100, 1))]))
    unshaped_residual = np.abs(X[bang.shape[0]:]).max()
    for kind in ("zv", "zvd", "ei"):
        mv = shaped_move(model, e0, umax=20, kind=kind)
        assert mv.holds_start
        assert mv.peak_command <= 20
        assert mv.settled_step is not None
        assert mv.residual < unshaped_residual / 3  # the shaper removes most of the vibration
        # the shaped move is longer than the rigid-body bang-bang by about the shaper
        assert mv.commands.shape[0] == pytest.approx(
            bang.shape[0] + mv.shaper.duration / model.dt, abs=2)


def test_shaped_move_drifts_where_the_model_does_not_hold_the_start():
    # the identified experiment has non-vibrating eigenvalues 1.018 and 0.967, not a rigid body
    mv = shaped_move(load_model("experiment"), [-30.0, -10.0, 0.0, 0.0], umax=1300, kind="zv")
    assert not mv.holds_start and mv.settled_step is None and mv.peak_command <= 1300


def test_residual_vibration_normalization():
    assert residual_vibration([0.0], [1.0], np.array([1.0, 5.0]), 0.1) == pytest.approx([1, 1])


@pytest.mark.parametrize(
    ("arg", "kwargs", "error", "match"),
    [
        ((W, 0.0), {"kind": "zvdd"}, ValueError, "kind must be one of zv, zvd, ei"),
        ((W, 1.2), {}, ModelError, r"damping ratio must be in \[0, 1\)"),
        ((-1.0, 0.1), {}, ModelError, "frequency must be a positive"),
        ((W, 0.0), {"kind": "ei", "tolerance": 0}, ValueError, r"tolerance must be in \(0, 1\)"),
        ("belt-drive", {}, TypeError, "model_or_mode must be a DiscreteModel"),
    ],
)
def test_bad_input(arg, kwargs, error, match):
    with pytest.raises(error, match=match):
        input_shaper(arg, **kwargs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"kind": "zvdd"}, "kind must be one of"),
     ({"kind": "ei", "tolerance": 0}, r"tolerance must be in \(0, 1\)")],
)
def test_bad_kind_and_tolerance_are_model_errors(kwargs, match):
    with pytest.raises(ModelError, match=match):
        input_shaper((W, 0.0), **kwargs)

def test_model_without_modes():
    m = DiscreteModel([[1, 1], [0, 1]], [[0.5], [1]], 1.0, meta={"name": "rigid"})
    with pytest.raises(ModelError, match="model 'rigid' has no lightly damped mode"):
        input_shaper(m)
    assert input_shaper(VibrationMode(W, 0.0)).times.tolist() == [0.0, 0.5]
