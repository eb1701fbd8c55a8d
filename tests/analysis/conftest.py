"""Fixtures shared by the analysis tests."""

import pytest

from deadbeat.models import load_model
from deadbeat.synthesis import deadbeat_gain


@pytest.fixture(scope="session")
def experiment():
    """The paper's identified model and its deadbeat gain ``G`` (``u = G e``)."""
    m = load_model("experiment")
    return m, deadbeat_gain(m.A, m.B).G
