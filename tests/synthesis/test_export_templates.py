"""The export's templates: one engine, a missing value is an error, every file is packaged."""

from __future__ import annotations

import fnmatch
import re
import sys
from importlib import resources
from pathlib import Path

import jinja2
import pytest

from deadbeat.synthesis._export_templates import render

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    tomllib = pytest.importorskip("tomli")

ROOT = Path(__file__).resolve().parents[2]
TEMPLATES = resources.files("deadbeat.synthesis") / "templates"


def test_a_value_the_template_names_and_the_caller_did_not_give_is_an_error():
    with pytest.raises(jinja2.UndefinedError, match="TOOL"):
        render("Makefile.in", P="arm", CFLAGS="-O2")
    text = render("Makefile.in", P="arm", TOOL="9.9", CFLAGS="-O2 -g")
    assert "CFLAGS ?= -O2 -g\n" in text and "libarm.a: $(LIB_OBJS)\n\t$(AR)" in text
    assert text.endswith(".PHONY: all run clean\n")  # the file's last newline is kept


def test_block_tags_take_their_whole_line():
    # The plant header with and without the nonlinear endpoint: no line is left where
    # a tag stood, and nothing of the other branch shows.
    base = dict(P="arm", TOOL="1", CASADI="3", MODEL="m", GUARD="ARM_H", REAL="double")
    linear = render("plant.h.in", NONLINEAR=False, X_STAR=None, U_STAR=None, **base)
    nonlinear = render("plant.h.in", NONLINEAR=True, X_STAR="1.0, 2.0", U_STAR="3.0", **base)
    assert "{%" not in linear + nonlinear and "X_STAR" not in linear
    assert "arm_X_STAR[arm_NX] = {1.0, 2.0};" in nonlinear
    # the nonlinear header has the endpoint block (a blank line, a comment, x*, u*) more
    assert len(nonlinear.splitlines()) == len(linear.splitlines()) + 4
    assert "\n\n\n" not in linear + nonlinear


def test_every_template_is_package_data():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    patterns = config["tool"]["setuptools"]["package-data"]["deadbeat.synthesis"]
    names = [p.name for p in TEMPLATES.iterdir() if p.is_file()]
    assert names
    for name in names:
        assert any(fnmatch.fnmatch(f"templates/{name}", pat) for pat in patterns), name


def test_every_template_the_export_renders_exists():
    used = set()
    for module in ("_export_templates.py", "_export_saturating.py"):
        text = (ROOT / "deadbeat" / "synthesis" / module).read_text(encoding="utf-8")
        used |= set(re.findall(r'render\(\s*"([^"]+)"', text))
    assert used >= {"controller.h.in", "controller.c.in", "README.md.in", "Makefile.in",
                    "saturating_step.c.in"}
    for name in used:
        assert (TEMPLATES / name).is_file(), name
