"""``deadbeat gains``, ``sequence`` and ``sweep`` against the command-line contract."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from deadbeat.cli import app
from deadbeat.models import load_model
from deadbeat.synthesis import deadbeat_gain, min_norm_sequence

runner = CliRunner()


def run(*args: str):
    return runner.invoke(app, list(args))


def ok_json(*args: str) -> dict:
    res = run(*args, "--json")
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)  # exactly one JSON object, nothing else on stdout


@pytest.mark.parametrize("method", ["default", "paper"])
def test_gains_json(method):
    data = ok_json("gains", "experiment", "--method", method)
    assert {"G", "index", "closed_loop_eigenvalues", "nilpotency_residual"} <= set(data)
    assert np.round(data["G"], 1).tolist() == [[-104.7, 8942.0, -184.5, 12760.4]]
    assert data["index"] == 4 and data["method"] == method
    assert data["nilpotency_residual"] < 1e-9
    assert len(data["closed_loop_eigenvalues"]) == 4
    assert all(len(z) == 2 for z in data["closed_loop_eigenvalues"])  # [re, im]
    np.testing.assert_array_equal(data["K"], -np.asarray(data["G"]))


def test_gains_summary_and_toml_dt():
    res = run("gains", "flexible-arm", "--dt", "0.08")
    assert res.exit_code == 0, res.output
    assert "error gone in 4 steps" in res.stdout and "flexible-arm" in res.stdout
    data = ok_json("gains", "flexible-arm", "--dt", "0.08")
    ref = deadbeat_gain(*(lambda m: (m.A, m.B))(load_model("flexible-arm", dt=0.08)))
    np.testing.assert_allclose(data["G"], ref.G, rtol=1e-12)


def test_gains_not_controllable_is_bad_input(tmp_path):
    path = tmp_path / "unc.json"
    load_model("experiment").replace(A=np.diag([0.5, 0.6, 0.7, 0.8]),
                                     B=[[1.0], [0.0], [0.0], [0.0]]).save(path)
    res = run("gains", str(path))
    assert res.exit_code == 2
    assert "not controllable" in res.stderr and "dimension 1 of 4" in res.stderr


def test_sequence_min_time_json():
    data = ok_json("sequence", "experiment", "--x0", "-30,-10,0,0", "--method", "min-time",
                   "--umax", "1300")
    assert {"U", "steps", "max_abs_u", "final_error"} <= set(data)
    assert data["steps"] == 13 and round(data["peak"]) == 1005
    assert len(data["U"]) == 13 and len(data["U"][0]) == 1
    assert np.linalg.norm(data["final_error"]) < 1e-9


def test_sequence_uses_the_models_dac_limit():
    data = ok_json("sequence", "experiment", "--x0", "-3000,-1000,0,0", "--method", "min-time")
    assert data["steps"] == 55 and data["umax"] == [1300.0]


def test_sequence_minimax_reports_exceeding_status():
    data = ok_json("sequence", "experiment", "--x0", "-30,-10,0,0", "--method", "minimax",
                   "--steps", "12", "--umax", "1300")
    assert data["status"] == "exceeds-umax" and round(data["peak"]) == 1438
    res = run("sequence", "experiment", "--x0", "-30,-10,0,0", "--method", "minimax",
              "--steps", "12", "--umax", "1300")
    assert "status exceeds-umax" in res.stdout


def test_sequence_min_norm_with_target_matches_the_library():
    data = ok_json("sequence", "experiment", "--x0", "-30,-10,0,0", "--target", "5,1,0,0",
                   "--method", "min-norm", "--steps", "8")
    ref = min_norm_sequence(load_model("experiment"), [-30, -10, 0, 0], steps=8,
                            target=[5, 1, 0, 0])
    np.testing.assert_allclose(data["U"], ref.U, rtol=1e-12)


@pytest.mark.parametrize(("method", "steps"), [("deadbeat", None), ("bounded-min-norm", "20")])
def test_sequence_other_methods(method, steps):
    args = ["sequence", "flexible-arm", "--dt", "0.1", "--x0", "-0.0389,1.08,0,0",
            "--method", method]
    if steps:
        args += ["--steps", steps, "--umax", "5"]
    data = ok_json(*args)
    assert data["method"] == method
    if method == "deadbeat":
        np.testing.assert_allclose(np.ravel(data["U"]), [-9.71, -0.829, -6.513, 5.172],
                                   rtol=0.01)
    else:
        assert data["peak"] <= 5 * (1 + 1e-6)
    assert np.linalg.norm(data["final_error"]) < 1e-6


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--method", "min-norm"], "--method min-norm needs --steps N"),
        (["--method", "deadbeat", "--steps", "4"], "--steps does not apply to --method deadbeat"),
        (["--method", "min-norm", "--steps", "3"], "below the controllability index 4"),
        (["--method", "bounded-min-norm", "--steps", "12", "--umax", "1300"],
         "smallest possible peak is 1.106"),
        (["--method", "minimax", "--steps", "13", "--umax", "-5"], "--umax must be positive"),
        (["--method", "min-time", "--umax", "1,2"],
         "--umax must be one number or 1 (one per input), got 2"),
    ],
)
def test_sequence_bad_input_exits_2(args, message):
    res = run("sequence", "experiment", "--x0", "-30,-10,0,0", *args)
    assert res.exit_code == 2, res.output
    assert message in res.stderr
    assert res.stdout == ""


@pytest.mark.parametrize(
    "args", [["--method", "deadbeat"], ["--method", "min-norm", "--steps", "8"]]
)
def test_sequence_umax_without_a_bounded_method_exits_2(args):
    res = run("sequence", "experiment", "--x0", "-30,-10,0,0", "--umax", "1300", *args)
    assert res.exit_code == 2, res.output
    assert "--umax does not apply to --method" in res.stderr

def test_sequence_bad_x0():
    res = run("sequence", "experiment", "--x0", "1,2", "--method", "deadbeat")
    assert res.exit_code == 2 and "--x0 must have 4 numbers" in res.stderr


def test_sequence_min_time_without_limit(tmp_path):
    path = tmp_path / "m.json"
    load_model("experiment").replace(meta={"name": "nolimit"}).save(path)
    res = run("sequence", str(path), "--x0", "-30,-10,0,0", "--method", "min-time")
    assert res.exit_code == 2 and "--umax is required for --method min-time" in res.stderr


def test_sweep_dt_json_rows():
    data = ok_json("sweep", "dt", "flexible-arm", "--x0", "-0.0389,1.08,0,0", "--dts",
                   "0.08,0.1")
    assert [r["dt"] for r in data["rows"]] == [0.08, 0.1]
    np.testing.assert_allclose(np.ravel(data["rows"][0]["U"]), [-7.887, -10.627, -0.376, 4.039],
                               rtol=0.01)
    assert data["best_dt"] == 0.1 and data["periods"] == pytest.approx([1 / 7])


def test_sweep_dt_range_and_summary():
    res = run("sweep", "dt", "flexible-arm", "--x0", "-0.0389,1.08,0,0", "--from", "0.02",
              "--to", "0.14", "--count", "7")
    assert res.exit_code == 0, res.output
    assert "smallest peak 9.71 at dt 0.1" in res.stdout


def test_sweep_steps_json():
    data = ok_json("sweep", "steps", "flexible-arm", "--x0", "0.0014,0.00015,-0.00013,-0.000014",
                   "--steps", "4,6,9", "--level", "2", "--dt-min", "0.004", "--dt-max", "0.06",
                   "--grid", "40")
    assert [r["steps"] for r in data["rows"]] == [4, 6, 9]
    assert data["spread"] < 0.15
    np.testing.assert_allclose([r["peak"] for r in data["rows"]], 2.0, rtol=1e-9)


def test_sweep_switch_on_json():
    data = ok_json("sweep", "switch-on", "flexible-arm", "--distance", "0.6313", "--duration",
                   "1", "--inertia", "1.1", "--times", "0.95,1.0", "--dt", "0.09")
    assert data["level"] == pytest.approx(2.778, abs=1e-3)
    assert [r["t_on"] for r in data["rows"]] == [0.95, 1.0]
    assert len(data["rows"][1]["error"]) == 4


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["dt", "experiment", "--x0", "1,0,0,0", "--dts", "0.01"],
         "discrete model without its continuous matrices"),
        (["dt", "flexible-arm", "--x0", "1,0,0,0"], "give --dts (comma-separated) or --from"),
        (["dt", "flexible-arm", "--x0", "1,0,0,0", "--dts", "0.1", "--from", "0.1"],
         "either --dts or --from/--to"),
        (["steps", "flexible-arm", "--x0", "1,0,0,0", "--steps", "4.5", "--level", "2",
          "--dt-min", "0.01", "--dt-max", "0.1"], "--steps must be whole numbers"),
        (["switch-on", "flexible-arm", "--distance", "1", "--duration", "0", "--times", "1",
          "--dt", "0.1"], "duration and inertia must be positive"),
    ],
)
def test_sweep_bad_input_exits_2(args, message):
    res = run("sweep", *args)
    assert res.exit_code == 2, res.output
    assert message in res.stderr


def test_json_stdout_is_one_object_in_a_fresh_process():
    # HiGHS prints a banner to the C-level stdout on first use; --json must stay clean
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-m", "deadbeat.cli", "sequence", "experiment", "--x0", "-30,-10,0,0",
         "--method", "min-time", "--json"],
        capture_output=True, text=True, timeout=120, check=False,
    )
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["steps"] == 13


def test_max_steps_is_the_hidden_old_name_of_max_horizon():
    args = ("sequence", "experiment", "--x0=-30,-10,0,0", "--method", "min-time", "--json")
    new = runner.invoke(app, [*args, "--max-horizon", "40"])
    old = runner.invoke(app, [*args, "--max-steps", "40"])
    assert new.exit_code == old.exit_code == 0, old.output
    assert json.loads(new.stdout)["steps"] == json.loads(old.stdout)["steps"] == 13
    assert "--max-steps is now --max-horizon" in old.stderr
    assert "--max-steps" not in runner.invoke(app, ["sequence", "--help"]).output
