"""Test-suite settings shared by every layer."""

import os

from hypothesis import settings

# CI runs the property tests derandomized, so that a submission's result does not depend on
# the examples one run happened to draw; developers' runs keep exploring new examples (and a
# failure found that way becomes a regression case, as in tests/synthesis/test_sequences.py).
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")
