"""Every docstring example in the package runs and prints what it says."""

import doctest
import importlib
import pkgutil

import matplotlib
import pytest

import deadbeat

matplotlib.use("Agg")

MODULES = sorted(
    name for _, name, _ in pkgutil.walk_packages(deadbeat.__path__, "deadbeat.")
    if not name.endswith("__main__")
)


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE,
                             verbose=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples failed in {name}"
