"""Fixtures of the synthesis tests."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def rig_model(tmp_path_factory):
    """A model identified on the simulated rig by the dedicated test runs (``identify_rig``:
    the nonlinearities and the drive's parameters)."""
    from deadbeat.hardware import SimRig, identify_rig
    from deadbeat.models import load_model

    path = tmp_path_factory.mktemp("rig") / "rig.json"
    with SimRig() as rig:
        identify_rig(rig, path)
    return load_model(str(path))
