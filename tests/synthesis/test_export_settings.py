"""ExportSettings: export_c's options as one object, the keyword form kept beside it."""

from __future__ import annotations

import dataclasses
import inspect

import pytest
from hypothesis import given
from hypothesis import strategies as st

from deadbeat.errors import ArgumentError, ExportError
from deadbeat.models import load_model
from deadbeat.synthesis import SEQUENCE_METHODS, ExportSettings, export_c

INT32 = (-(2**31), 2**31 - 1)


@pytest.fixture(scope="module")
def experiment():
    return load_model("experiment")


def _folder(result) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in result.files}


def test_settings_and_keywords_write_the_same_folder(experiment, tmp_path):
    options = dict(prefix="arm", use_float=True, x0=[40.0, 10.0, 0.0, 0.0], example_steps=9,
                   dac_range=(-1000, 1000), target=[5.0, -5.0])
    by_keyword = export_c(experiment, controller="sequence", out_dir=tmp_path / "k", **options)
    by_settings = export_c(experiment, controller="sequence", out_dir=tmp_path / "s",
                           settings=ExportSettings(**options))
    assert _folder(by_keyword) == _folder(by_settings)
    assert by_settings.prefix == "arm" and by_settings.use_float
    assert by_settings.dac_range == (-1000, 1000) and by_settings.table is not None


def test_a_keyword_replaces_the_settings_field(experiment, tmp_path):
    settings = ExportSettings(prefix="first", example_steps=5)
    r = export_c(experiment, out_dir=tmp_path / "o", settings=settings, prefix="second")
    assert r.prefix == "second" and r.header.name == "second.h"
    assert "long steps = 5;" in (r.out_dir / "example_main.c").read_text()
    assert settings.prefix == "first"  # the caller's settings are not changed


def test_an_unknown_keyword_is_named_and_nothing_is_written(experiment, tmp_path):
    with pytest.raises(ArgumentError, match="unknown keyword argument 'umaxx'") as caught:
        export_c(experiment, out_dir=tmp_path / "o", umaxx=3.0)
    assert caught.value.argument == "umaxx"
    with pytest.raises(ArgumentError, match="settings must be an ExportSettings, got dict"):
        export_c(experiment, out_dir=tmp_path / "o", settings={"prefix": "arm"})
    assert not (tmp_path / "o").exists()


def test_the_fields_are_checked_when_made():
    with pytest.raises(ExportError, match="method must be one of deadbeat, min-norm"):
        ExportSettings(method="fastest")
    with pytest.raises(ExportError, match="mode must be one of robust, time-optimal"):
        ExportSettings(mode="fast")
    with pytest.raises(ExportError, match="example_steps"):
        ExportSettings(example_steps=2.5)
    with pytest.raises(ExportError, match="example_steps"):
        ExportSettings(example_steps=-1)
    with pytest.raises(ExportError, match="steps"):
        ExportSettings(steps=0)
    with pytest.raises(ExportError, match="dac_range must be two int32 values"):
        ExportSettings(dac_range="12 bits")
    with pytest.raises(ExportError):
        ExportSettings(prefix="!!!")
    assert ExportSettings(example_steps=None).example_steps == ExportSettings().example_steps
    assert set(SEQUENCE_METHODS) >= {"deadbeat", "min-time"}


@given(lo=st.integers(*INT32), hi=st.integers(*INT32))
def test_a_dac_range_is_two_int32_values_around_zero(lo, hi):
    if lo < 0 < hi:
        assert ExportSettings(dac_range=(lo, hi)).dac_range == (lo, hi)
    else:
        with pytest.raises(ExportError, match="dac_range"):
            ExportSettings(dac_range=(lo, hi))


def test_every_field_is_documented_and_export_c_is_narrow():
    import ast

    source = inspect.getsource(ExportSettings)
    body = ast.parse(source).body[0].body
    documented = {
        node.target.id for node, after in zip(body, body[1:], strict=False)
        if isinstance(node, ast.AnnAssign) and isinstance(after, ast.Expr)
        and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)
    }
    assert documented == {f.name for f in dataclasses.fields(ExportSettings)}
    named = [p for p in inspect.signature(export_c).parameters.values()
             if p.kind is not inspect.Parameter.VAR_KEYWORD]
    assert [p.name for p in named] == ["model", "controller", "out_dir", "settings"]


def test_the_command_line_takes_its_defaults_from_the_settings():
    from deadbeat._cli.export import export_c_command

    defaults = {name: p.default.default
                for name, p in inspect.signature(export_c_command).parameters.items()}
    base = ExportSettings()
    for name in ("prefix", "use_float", "mode"):
        assert defaults[name] == getattr(base, name), name


def test_the_old_aim_keyword_warns_and_exports_the_same_target(experiment, tmp_path):
    new = export_c(experiment, out_dir=tmp_path / "n", target=[3000.0, 1000.0])
    with pytest.warns(DeprecationWarning, match="aim= is deprecated: use target="):
        old = export_c(experiment, out_dir=tmp_path / "o", aim=[3000.0, 1000.0])
    assert _folder(old) == _folder(new)
    assert new.target.tolist() == [3000.0, 1000.0]
    with pytest.warns(DeprecationWarning, match="ExportResult.aim is deprecated"):
        assert old.aim.tolist() == new.target.tolist()
    with pytest.raises(ArgumentError, match="give target= only"):
        export_c(experiment, out_dir=tmp_path / "b", target=[1.0, 2.0], aim=[3.0, 4.0])


def test_the_old_aim_keyword_of_counts_controller_warns_and_steps_the_same():
    import numpy as np

    from deadbeat.synthesis import CountsController, LinearFeedback

    law = LinearFeedback([[-0.5, 0.0, -3.0, 0.0]], umax=1300)
    new = CountsController(law, target=[3000, 1000])
    with pytest.warns(DeprecationWarning, match="aim= is deprecated: use target="):
        old = CountsController(law, aim=[3000, 1000])
    counts = [[0, 0], [40, 10], [130, 45], [260, 99]]
    np.testing.assert_array_equal([old.step(c) for c in counts], [new.step(c) for c in counts])
    with pytest.warns(DeprecationWarning, match="CountsController.aim is deprecated"):
        old.aim = [10.0, 0.0]
    np.testing.assert_array_equal(old.target, [10.0, 0.0])
    with pytest.raises(ArgumentError, match="target .* is required"):
        CountsController(law)
