"""Model-error study: seeded perturbations, the nominal gain on perturbed plants."""

from __future__ import annotations

import numpy as np
import pytest

from deadbeat.analysis import (
    perturbed_models,
    robustness_study,
    saturated_deadbeat,
    simulate_closed_loop,
)
from deadbeat.errors import ModelError
from deadbeat.models import load_model
from deadbeat.synthesis import LinearFeedback, deadbeat_gain

E0 = np.array([-30.0, -10.0, 0.0, 0.0])


def test_perturbations_are_seeded_relative_and_bounded(experiment):
    m, _ = experiment
    A1, B1 = perturbed_models(m, perturb=0.1, draws=50, seed=5)
    A2, B2 = perturbed_models(m, perturb=0.1, draws=50, seed=5)
    A3, _ = perturbed_models(m, perturb=0.1, draws=50, seed=6)
    np.testing.assert_array_equal(A1, A2)
    np.testing.assert_array_equal(B1, B2)
    assert not np.array_equal(A1, A3)
    ratio = A1 / m.A
    assert np.all(np.abs(ratio - 1) <= 0.1) and np.max(np.abs(ratio - 1)) > 0.09
    assert np.all(np.abs(B1 / m.B - 1) <= 0.1)


def test_zero_perturbation_changes_nothing(experiment):
    m, G = experiment
    r = robustness_study(m, G, E0, perturb=0.0, draws=5)
    assert r.failed_fraction == 0.0
    assert r.nominal_settled_step == 4
    assert r.extra_steps.tolist() == [0] * 5


def test_vectorized_study_matches_one_run_per_plant(experiment):
    m, G = experiment
    r = robustness_study(m, G, E0, perturb=0.02, draws=8, seed=11, umax=200_000, steps=600)
    A, B = perturbed_models(m, perturb=0.02, draws=8, seed=11)
    for i in range(8):
        plant = m.replace(A=A[i], B=B[i])
        run = simulate_closed_loop(m, LinearFeedback(G, umax=200_000), E0, plant=plant, steps=600)
        assert r.settled_steps[i] == (run.settled_step if run.settled else -1)
        fast = saturated_deadbeat(m, G, E0, umax=200_000, plant=plant, steps=600)
        assert fast.settled_step == run.settled_step
    ok = r.settled_steps >= 0
    assert r.failed_fraction == pytest.approx(1 - ok.mean())
    np.testing.assert_array_equal(r.extra_steps, r.settled_steps[ok] - r.nominal_settled_step)


def test_spectral_radius_explains_failures(experiment):
    m, G = experiment
    r = robustness_study(m, G, E0, perturb=0.05, draws=200, seed=1)
    # An unstable perturbed loop (radius > 1, no saturation) can never settle.
    assert np.all(r.settled_steps[r.spectral_radius > 1.0 + 1e-9] == -1)
    assert r.histogram() and sum(r.histogram().values()) == r.extra_steps.size


def test_belt_drive_tolerates_ten_percent():
    # The paper's claim (A and B changed by 10%, still settles, a few extra steps),
    # on the simulated belt drive the paper ran it on.
    m = load_model("belt-drive")
    G = deadbeat_gain(m.A, m.B).G
    r = robustness_study(m, G, [0.1, 0.0, 0.0, 0.0], perturb=0.1, draws=300, seed=0)
    assert r.nominal_settled_step == 4
    assert r.failed_fraction < 0.05
    assert r.extra_steps.min() >= 1  # model error costs steps


def test_paper_reading_gain_designed_on_the_wrong_model(experiment):
    m, G = experiment
    r0 = robustness_study(m, G, E0, perturb=0.0, draws=3, design="perturbed")
    assert r0.extra_steps.tolist() == [0, 0, 0]
    r = robustness_study(m, G, E0, perturb=0.01, draws=6, seed=2, design="perturbed", steps=500)
    A, B = perturbed_models(m, perturb=0.01, draws=6, seed=2)
    for i in range(6):
        Gi = deadbeat_gain(A[i], B[i]).G  # designed on the incorrect model, run on the true one
        run = saturated_deadbeat(m, Gi, E0, steps=500)
        assert r.settled_steps[i] == (run.settled_step if run.settled else -1)
        assert r.spectral_radius[i] == pytest.approx(
            np.max(np.abs(np.linalg.eigvals(m.A + m.B @ Gi))))


def test_flexible_arm_extra_steps_as_in_the_paper():
    # "A and B changed by 10% ... in some cases took an extra 6 steps": all settle, and
    # 90% within 6 extra steps when "killed" means within 1% of the initial error.
    m = load_model("flexible-arm")
    x0 = [-0.0389, 1.08, 0.0, 0.0]
    for design in ("nominal", "perturbed"):
        r = robustness_study(m, deadbeat_gain(m.A, m.B).G, x0, perturb=0.1, draws=500,
                             seed=0, tol=0.01 * 1.08, design=design)
        assert r.failed_fraction == 0.0
        assert np.percentile(r.extra_steps, 90) <= 6


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"perturb": 1.5, "draws": 3}, r"perturb must be in \[0, 1\)"),
        ({"perturb": 0.1, "draws": 0}, "draws must be at least 1"),
        ({"perturb": 0.1, "draws": 3, "umax": 0.0}, "umax must be positive"),
        ({"perturb": 0.1, "draws": 3, "design": "both"}, "design must be one of nominal, perturb"),
    ],
)
def test_bad_input(experiment, kwargs, match):
    m, G = experiment
    with pytest.raises(ModelError, match=match):
        robustness_study(m, G, E0, **kwargs)


def test_limit_is_the_deprecated_name_of_umax(experiment):
    m, G = experiment
    new = robustness_study(m, G, E0, perturb=0.05, draws=4, umax=200_000, steps=300)
    with pytest.warns(DeprecationWarning, match="limit= is deprecated: use umax="):
        old = robustness_study(m, G, E0, perturb=0.05, draws=4, limit=200_000, steps=300)
    np.testing.assert_array_equal(old.settled_steps, new.settled_steps)
