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
