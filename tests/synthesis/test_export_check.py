"""check_export: builds with the folder's Makefile and catches a C law that differs."""

import re

import numpy as np
import pytest

from deadbeat.errors import ExportError
from deadbeat.models import load_model
from deadbeat.synthesis import _export_check as ec
from deadbeat.synthesis import check_export, export_c, find_c_compiler

pytestmark = pytest.mark.skipif(find_c_compiler() is None, reason="no C compiler on this machine")


@pytest.fixture(scope="module")
def model():
    return load_model("experiment")


def test_deadbeat_export_matches_python(model, tmp_path):
    r = export_c(model, controller="deadbeat", umax=1e9, out_dir=tmp_path / "c")
    check = check_export(r, model, x0=[-30, -10, 0, 0])
    assert check.compiled and check.ok, check.reason
    assert check.steps == 80 and check.max_command_error < 1e-12
    assert check.settled_step == 4
    assert "match Python" in check.summary
    assert not (tmp_path / "c" / "example_main").exists()  # built in a scratch copy


def test_a_changed_gain_in_the_c_is_caught(model, tmp_path):
    r = export_c(model, controller="deadbeat", umax=1e9, out_dir=tmp_path / "c")
    src = r.source.read_text()
    # the law's constant for g2 = 8942.0039 (casadi writes it as 8.94200388...e+03)
    literal = re.search(r"=\s*(8\.9420038\d*e\+03)", src).group(1)
    r.source.write_text(src.replace(literal, "8.9430038e+03", 1))
    check = check_export(r, model, x0=[-30, -10, 0, 0])
    assert check.compiled and not check.ok
    assert re.search(r"commands differ by [0-9.e+-]+ of the command scale", check.reason)


def test_no_compiler_is_said_not_hidden(model, tmp_path, monkeypatch):
    r = export_c(model, controller="deadbeat", umax=1300, out_dir=tmp_path / "c")
    monkeypatch.setattr(ec, "find_c_compiler", lambda: None)
    check = check_export(r, model)
    assert not check.compiled and not check.ok
    assert check.summary.startswith("not compiled: no C compiler")


def test_open_loop_and_missing_reference_are_refused(model, tmp_path):
    seq = export_c(model, controller="sequence", umax=1300, x0=[-30, -10, 0, 0],
                   out_dir=tmp_path / "s")
    with pytest.raises(ExportError, match="open loop"):
        check_export(seq, model)
    r = export_c(model, controller="deadbeat", umax=1300, out_dir=tmp_path / "c")
    object.__setattr__(r, "gain", None)
    with pytest.raises(ExportError, match="needs its Python controller"):
        check_export(r, model)
    np.testing.assert_array_equal(r.x0.shape, (4,))


def test_saturating_export_matches_python_on_the_experiment(model, tmp_path):
    from deadbeat.synthesis import SaturatingController

    x0 = [-3000, -1000, 0, 0]
    r = export_c(model, controller="saturating", mode="time-optimal", umax=1300, x0=x0,
                 out_dir=tmp_path / "c")
    check = check_export(r, model, x0=x0,
                         reference=SaturatingController(model, umax=1300, mode="time-optimal"))
    assert check.ok, check.reason
    assert check.settled_step == 55  # the minimum time, in C as in Python
    assert check.max_command_error <= 1e-9  # the same exact solver: agreement to rounding


def test_the_check_never_overwrites_an_exported_file(model, tmp_path):
    # its harness is check-harness.c: no prefix can name that file (a hyphen is not kept)
    r = export_c(model, controller="deadbeat", umax=1e9, out_dir=tmp_path / "c",
                 prefix="check_harness")
    check = check_export(r, model, x0=[-30, -10, 0, 0])
    assert check.ok, check.reason
