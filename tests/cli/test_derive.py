"""``deadbeat derive`` and ``deadbeat library`` against the command-line contract."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from deadbeat.cli import app
from deadbeat.models import DiscreteModel, library_path, load_energy_model, load_model

runner = CliRunner()


def run(*args: str):
    return runner.invoke(app, list(args))


def test_derive_json_has_the_contract_keys_and_the_models_numbers():
    res = run("derive", "belt-drive", "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert {"states", "inputs", "dt", "A", "B", "Ac", "Bc"} <= set(data)
    ref = load_model("belt-drive")
    np.testing.assert_array_equal(data["A"], ref.A)
    np.testing.assert_array_equal(data["B"], ref.B)
    assert data["dt"] == 0.01471 and data["states"][1] == "theta3_dot"
    lin = load_energy_model(library_path("belt-drive")).linearize()
    np.testing.assert_array_equal(data["Ac"], lin.Ac)
    assert data["umax"] == [20.0] and data["holding_input"] == [0.0]


def test_derive_toml_file_with_dt_and_option(tmp_path):
    res = run("derive", str(library_path("two-link-belt")), "--dt", "0.02", "--option",
              "motor3=base", "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["dt"] == 0.02 and data["options"] == {"motor3": "base"}
    ref = load_energy_model(library_path("two-link-belt"), options={"motor3": "base"})
    np.testing.assert_allclose(data["B"], ref.to_discrete(0.02).B, rtol=1e-15)
    assert np.array(data["A"]).shape == (8, 8)


def test_derive_writes_the_model_and_never_overwrites_without_force(tmp_path):
    out = tmp_path / "belt.json"
    res = run("derive", "belt-drive", "-o", str(out))
    assert res.exit_code == 0, res.output
    assert "theta3_dot" in res.stdout and f"wrote {out}" in res.stdout.replace("\n", "")
    saved = DiscreteModel.load(out)
    np.testing.assert_array_equal(saved.A, load_model("belt-drive").A)
    before = out.read_text()
    res = run("derive", "belt-drive", "--dt", "0.02", "-o", str(out))
    assert res.exit_code == 2 and "--force" in res.stderr
    assert out.read_text() == before
    res = run("derive", "belt-drive", "--dt", "0.02", "-o", str(out), "--force")
    assert res.exit_code == 0 and DiscreteModel.load(out).dt == 0.02


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (("experiment",), "is a discrete model; derive needs an energy model"),
        (("nope.toml",), "nope.toml: no such file"),
        (("no-such-model",), "no model file or built-in model named 'no-such-model'"),
        (("belt-drive", "--dt", "-1"), "dt must be a positive number"),
        (("belt-drive", "--option", "motor3"), "--option must be NAME=CHOICE"),
        (("two-link-belt", "--option", "motor3=roof"), "expected one of link, base"),
    ],
)
def test_derive_bad_input_exits_2_with_one_sentence(args, match):
    res = run("derive", *args)
    assert res.exit_code == 2
    assert match in res.stderr
    assert res.stderr.startswith("error: ") and res.stderr.count("\n") == 1
    assert res.stdout == ""


def test_derive_bad_model_file_names_file_and_field(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('name = "x"\ncoordinates = ["q"]\ninputs = ["u"]\n'
                    '[energy]\nkinetic = "q_dot.__class__"\n[forces]\nq = "u"\n')
    res = run("derive", str(path))
    assert res.exit_code == 2
    assert f"{path}, field 'energy.kinetic': attribute access not allowed" in res.stderr


def test_library_lists_the_models():
    res = run("library", "--json")
    assert res.exit_code == 0, res.output
    models = {m["name"]: m for m in json.loads(res.stdout)["models"]}
    assert {"belt-drive", "flexible-arm", "two-link-belt", "experiment"} <= set(models)
    assert models["two-link-belt"]["options"] == {"motor3": ["link", "base"]}
    assert models["flexible-arm"]["states"] == ["theta", "theta_dot", "psi", "psi_dot"]
    assert models["experiment"]["kind"] == "discrete" and models["experiment"]["dt"] == 0.005
    text = run("library").stdout
    assert "two-link-belt" in text and "option motor3: link | base (default link)" in text
