"""docs/paper-notes.md: the readings it states hold, and every test it cites exists."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np
import pytest

from deadbeat.models import load_model
from deadbeat.synthesis import deadbeat_gain

ROOT = Path(__file__).resolve().parent.parent
NOTES = ROOT / "docs" / "paper-notes.md"
PRINTED_G = np.array([-104.7, 8942.0, -184.5, 12760.4])


def test_every_cited_test_exists():
    cited = re.findall(r"`(tests/[a-z0-9_/]+\.py)::(\w+)`", NOTES.read_text())
    assert len(cited) >= 20
    for path, name in cited:
        tree = ast.parse((ROOT / path).read_text())
        names = {n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}
        assert name in names, f"{path}::{name}"


def test_printed_eq5_form_is_not_deadbeat():
    m = load_model("experiment")
    A, B = m.A, m.B

    def radius(F):
        g = np.linalg.solve(F.T, -np.eye(4)[:, 0])
        return max(abs(np.linalg.eigvals(A + np.outer(B, g)))), g

    printed = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(4)])
    inverse = np.hstack([np.linalg.matrix_power(np.linalg.inv(A), k + 1) @ B for k in range(4)])
    rho_printed, _ = radius(printed)
    rho_read, g = radius(inverse)
    assert rho_printed == pytest.approx(1.68, abs=0.01)  # the loop grows
    assert rho_read < 1e-3  # nilpotent up to the rounding of a 4-fold eigenvalue
    np.testing.assert_allclose(g, deadbeat_gain(m).G.ravel(), rtol=1e-9)


def test_experiment_state_structure_and_eigenvalues():
    m = load_model("experiment")
    A = m.A
    np.testing.assert_allclose(A[2], A[0] - np.eye(4)[0], atol=1e-15)  # x3 = x1(k) - x1(k-1)
    np.testing.assert_allclose(A[3], A[1] - np.eye(4)[1], atol=1e-15)  # x4 = x2(k) - x2(k-1)
    assert A[3, 0] == A[1, 0] == 0.0018  # not the printed .0081
    z = np.sort_complex(m.eigenvalues())
    pair = z[np.argmax(z.imag)]
    assert pair == pytest.approx(0.90401 + 0.26839j, abs=1e-5)
    assert sorted(z[abs(z.imag) < 1e-12].real) == pytest.approx([0.96684, 1.01843], abs=1e-5)
    period = 2 * np.pi / np.angle(pair) * m.dt
    assert m.dt == 0.005 and period == pytest.approx(0.10886, abs=1e-5)  # 5 ms, not 0.5 ms


def test_printed_gain_makes_the_reconstructed_b_deadbeat():
    m = load_model("experiment")
    assert np.round(deadbeat_gain(m).G.ravel(), 1).tolist() == PRINTED_G.tolist()
    # the printed (rounded) gain: a 4-fold zero eigenvalue moved by the rounding, about
    # (relative rounding 5e-6)^(1/4) = 0.05, against the open loop's 1.018
    closed = m.A + m.B @ PRINTED_G.reshape(1, -1)
    assert max(abs(np.linalg.eigvals(closed))) < 0.1
    assert m.B[2, 0] == pytest.approx(m.B[0, 0], rel=0.015)  # b3 = b1 up to A's rounding


# ------------------------------------------------------------- the numbers the notes state
def _stated(text: str) -> None:
    """``text`` is in the notes (line breaks read as spaces)."""
    assert text in " ".join(NOTES.read_text().split()), f"docs/paper-notes.md does not say {text!r}"


def test_belt_drive_entries_as_stated():
    from deadbeat.models import library_path, load_energy_model

    b = load_model("belt-drive", dt=0.01471)
    _stated(f"| A[1,4] | 0.02411 | {b.A[0, 3]:.6g} |")
    _stated(f"| A[4,1] | -16.237 | {b.A[3, 0]:+.6g} |")
    _stated(f"| B[2] | 0.01305 | {b.B[1, 0]:.6g} |")
    _stated(f"derived {b.B[2, 0] * 1e6:.3f}e-6")
    osc = [s for s in load_energy_model(library_path("belt-drive")).linearize().eigenvalues()
           if abs(s.imag) > 1]
    _stated(f"damping ratio **{-osc[0].real / abs(osc[0]):.4f}**")


def test_table1_rows_as_stated():
    from deadbeat.synthesis import deadbeat_sequence

    for T in (0.08, 0.1, 0.1169, 0.1358, 0.13697):
        U = deadbeat_sequence(load_model("flexible-arm", dt=T), [-0.0389, 1.08, 0, 0]).U
        _stated(" ".join(f"{u:.3f}" for u in U.ravel()) + " |")


def test_equation_values_as_stated():
    from deadbeat.analysis import describing_function

    _stated(f"`describing_function(2.0, 1.0)` prints {describing_function(2.0, 1.0)!r}")
    _stated(f"`DF(2 S) = {describing_function(2.0, 1.0):.6f}`")
    m = load_model("experiment")
    g = deadbeat_gain(m).G.ravel()
    _stated("`g = [" + ", ".join(f"{v:.8g}" for v in g) + "]`")
    closed = m.A + m.B @ g.reshape(1, -1)
    residual = np.linalg.norm(np.linalg.matrix_power(closed, 4)) / np.linalg.norm(closed) ** 4
    _stated(f"= {residual:.2g} in the Frobenius norm")
    printed = np.hstack([np.linalg.matrix_power(m.A, k) @ m.B for k in range(4)])
    rho = max(abs(np.linalg.eigvals(m.A + m.B @ np.linalg.solve(printed.T, -np.eye(4)[:, :1]).T)))
    _stated(f"spectral radius **{rho:.3g}**")


def test_experiment_numbers_as_stated():
    m = load_model("experiment")
    z = m.eigenvalues()
    pair = z[np.argmax(z.imag)]
    real = sorted((w.real for w in z if abs(w.imag) < 1e-12), reverse=True)
    _stated(f"eigenvalues are {pair.real:.5f} +- {pair.imag:.5f}i (period "
            f"{2 * np.pi / np.angle(pair) * m.dt:.5f} s), {real[0]:.5f} and {real[1]:.5f}")
    _stated(f"is {round(2 * np.pi / np.angle(pair))} samples of 5 ms (the eigenvalue pair "
            f"{pair.real:.3f} +- {pair.imag:.3f}i turns by {np.angle(pair):.4f} rad per sample)")
    _stated("`B = [" + ", ".join(f"{b:.8f}" for b in m.B.ravel()) + "]^T`")
    _stated(f"the {1 - m.B[2, 0] / m.B[0, 0]:.1%} gap")
    closed = m.A + m.B @ PRINTED_G.reshape(1, -1)
    _stated(f"a spectral radius of {max(abs(np.linalg.eigvals(closed))):.2g}")


def _settling(states: np.ndarray, threshold: float, columns: slice) -> int:
    """The first step from which every error in ``columns`` stays within ``threshold``."""
    over = np.flatnonzero(np.max(np.abs(states[:, columns]), axis=1) > threshold)
    return 0 if over.size == 0 else int(over[-1]) + 1


def test_saturation_study_numbers_as_stated():
    from deadbeat.analysis import find_onset, saturated_deadbeat

    m = load_model("experiment")
    G = deadbeat_gain(m)
    e0 = np.array([-30.0, -10.0, 0.0, 0.0])
    exact = saturated_deadbeat(m, G, e0)
    rounded = saturated_deadbeat(m, PRINTED_G.reshape(1, -1), e0)
    _stated(f"| unsaturated peak command | 241,001 | {exact.peak_command:,.1f} (the printed, "
            f"rounded `g`: {rounded.peak_command:,.1f}) |")
    _stated(f"| steps to settle, unsaturated | 4 | {exact.settled_step} |")
    _stated(f"{exact.peak_command / rounded.peak_command - 1:.4%} more")
    _stated(f"an error of {np.max(np.abs(rounded.states[4])):.3g} counts after step 4")
    assert np.max(np.abs(exact.states[4])) < 1e-6  # the exact gain: zero

    levels = (240_000, 230_000, 200_000, 190_000, 184_000)
    runs = {S: saturated_deadbeat(m, G, e0, umax=S) for S in levels}
    steps = [runs[S].settled_step for S in levels]
    _stated(f"| S = 240,000 / 230,000 | 5 / 5 | {steps[0]} / {steps[1]} |")
    _stated(f"| S = 200,000 / 190,000 / 184,000 | 7 / 9 / 14 | {steps[2]} / {steps[3]} / "
            f"{steps[4]} |")
    lc = [saturated_deadbeat(m, G, e0, umax=S) for S in (183_550, 150_000)]
    _stated(f"limit cycle (period {lc[0].period_samples:.2f}, {lc[1].period_samples:.2f} "
            "samples)")
    _stated(f"| {find_onset(m, G, e0).onset:,.2f} |")

    hi, lo = runs[240_000], runs[230_000]
    u0, u1 = hi.commands[0, 0], exact.commands[1, 0]
    assert abs(u0) < 230_000 < 240_000 < abs(u1)  # the second command is the clipped one
    _stated(f"the first command, {u0:,.0f}, is within both limits, the second, {u1:,.1f}, "
            "is clipped")
    _stated(f"the largest error is {np.max(np.abs(hi.states[5])):.2f} counts (S = 240,000; "
            f"its motor position is off by {abs(hi.states[5, 0]):.2f} counts")
    _stated(f"and {np.max(np.abs(lo.states[5])):.2f} counts (S = 230,000)")

    # every threshold at which a count changes: the error magnitudes themselves
    paper = (5, 5, 7, 9, 14)
    for columns in (slice(None), slice(0, 2)):
        cuts = np.unique(np.concatenate([np.max(np.abs(r.states[:, columns]), axis=1)
                                         for r in runs.values()]))
        counts = {t: tuple(_settling(runs[S].states, t, columns) for S in levels)
                  for t in cuts}
        assert paper not in counts.values()
        five_five = [t for t, c in counts.items() if c[:2] == (5, 5)]
        if columns == slice(None):
            assert not five_five  # all errors: never 5 at both levels
        else:  # a count holds from one cut up to (not including) the next
            up = cuts[np.searchsorted(cuts, max(five_five), side="right")]
            _stated(f"thresholds from {min(five_five):.2f} up to {up:.2f} counts do")
            near = [t for t, c in counts.items() if c == (5, 5, 6, 7, 12)]
            up = cuts[np.searchsorted(cuts, max(near), side="right")]
            _stated(f"5 / 5 / 6 / 7 / 12 (thresholds from {min(near):.2f} up to {up:.2f} "
                    "counts)")


def test_describing_function_and_minimum_time_numbers_as_stated():
    from deadbeat.analysis import limit_cycle_candidates, loop_transfer, saturated_deadbeat
    from deadbeat.synthesis import min_time_sequence, minimax_sequence

    m = load_model("experiment")
    G = deadbeat_gain(m)
    run = saturated_deadbeat(m, G, [-30, -10, 0, 0], umax=150_000)
    _stated(f"period of {run.period_samples:.2f} samples ({run.period_s:.3f} s) and `g^T x` "
            f"swings to **{run.command_amplitude[0] / 150_000:.1f}** times S")
    low, high = limit_cycle_candidates(m, G)
    _stated(f"{low.omega:.2f} rad/s (period {low.period_s:.4f} s, {low.period_samples:.2f} "
            f"samples, `L = {low.re_L:.2f}`, `M/S = {low.amplitude_ratio:.1f}`)")
    _stated(f"{high.omega:.1f} rad/s (period {high.period_samples:.2f} samples, "
            f"`L = {high.re_L:.4f}`, `M/S = {high.amplitude_ratio:.3f}`), unstable")
    assert low.stable and low.attracting and not high.stable
    _stated(f"has `L = {loop_transfer(m, G)(-1.0).real:.3f} < 1`")
    e0 = np.array([-30.0, -10.0, 0.0, 0.0])
    _stated(f"exactly to zero is **{min_time_sequence(m, e0, umax=1300).steps}**; for "
            f"3000/1000 counts it is **{min_time_sequence(m, 100 * e0, umax=1300).steps}**")
    peaks = [np.max(np.abs(minimax_sequence(m, x0, steps=N).U))
             for x0, N in ((e0, 12), (e0, 13), (100 * e0, 54), (100 * e0, 55))]
    _stated(f"{peaks[0]:.1f} at N = 12, {peaks[1]:.1f} at 13; {peaks[2]:.1f} at 54, "
            f"{peaks[3]:.1f} at 55")
