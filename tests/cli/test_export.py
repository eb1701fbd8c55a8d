"""``deadbeat export-c`` against the command-line contract."""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pytest
from typer.testing import CliRunner

from deadbeat.cli import app
from deadbeat.models import load_model
from deadbeat.synthesis import deadbeat_gain, min_time_sequence

runner = CliRunner()


def run(*args: str):
    return runner.invoke(app, list(args))


def test_export_deadbeat_json_names_the_files_and_the_law(tmp_path):
    out = tmp_path / "c"
    res = run("export-c", "experiment", "-o", str(out), "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    names = sorted(p.rsplit("/", 1)[1] for p in data["files"])
    assert names == sorted(["deadbeat_controller.c", "deadbeat_controller.h", "Makefile",
                            "README.md", "example_main.c", "deadbeat_controller_plant.c",
                            "deadbeat_controller_plant.h"])
    assert all((out / n).exists() for n in names)
    m = load_model("experiment")
    np.testing.assert_array_equal(data["gain"], deadbeat_gain(m.A, m.B).G)
    assert data["umax"] == [1300.0] and data["nx"] == 4 and data["dt"] == 0.005
    assert data["rig"] is True and "deadbeat_controller_rig_step" in data["functions"]


def test_export_summary_and_force(tmp_path):
    out = tmp_path / "c"
    res = run("export-c", "experiment", "-o", str(out), "--prefix", "arm ctl")
    assert res.exit_code == 0, res.output
    assert "arm_ctl" in res.stdout and "sanitized" in res.stdout and "make run" in res.stdout
    again = run("export-c", "experiment", "-o", str(out), "--prefix", "arm ctl")
    assert again.exit_code == 2 and "--force" in again.stderr
    assert run("export-c", "experiment", "-o", str(out), "--prefix", "arm ctl",
               "--force").exit_code == 0


def test_export_sequence_min_time_with_limit(tmp_path):
    res = run("export-c", "experiment", "--controller", "sequence", "--x0", "-30,-10,0,0",
              "--umax", "1300", "--float", "-o", str(tmp_path / "s"), "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    seq = min_time_sequence(load_model("experiment"), [-30, -10, 0, 0], umax=1300)
    np.testing.assert_array_equal(data["table"], seq.U)
    assert data["use_float"] is True and len(data["table"]) == 13
    header = (tmp_path / "s" / "deadbeat_controller.h").read_text()
    assert "#define deadbeat_controller_STEPS 13" in header and "float x[" in header


def test_export_bad_input_exits_2_with_one_sentence(tmp_path):
    cases = [
        (["--controller", "pid"], "--controller must be one of"),
        (["--controller", "sequence"], "needs --x0"),
        (["--prefix", "!!!"], "no ASCII letter or digit"),
        (["--umax", "0"], "--umax must be positive"),
        (["--x0", "1,2"], "--x0 must have 4 numbers"),
        (["--method", "min-time"], "--method applies to --controller sequence"),
        (["--plant", "nonlinear"], "needs an energy model"),
    ]
    for extra, message in cases:
        res = run("export-c", "experiment", "-o", str(tmp_path / "x"), *extra)
        assert res.exit_code == 2, (extra, res.output)
        assert message in res.stderr and res.stderr.count("\n") == 1, res.stderr
    assert not (tmp_path / "x").exists()
    res = run("export-c", "no-such-model", "-o", str(tmp_path / "x"))
    assert res.exit_code == 2 and "no-such-model" in res.stderr


def test_export_nonlinear_plant_for_hardware_in_the_loop(tmp_path):
    res = run("export-c", "belt-drive", "--plant", "nonlinear", "-o", str(tmp_path / "h"),
              "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["plant"] == "nonlinear" and data["umax"] == [20.0] and data["rig"] is False
    assert "RK4" not in res.stdout and (tmp_path / "h" / "deadbeat_controller_plant.c").exists()


def test_export_saturating_json(tmp_path):
    res = run("export-c", "experiment", "--controller", "saturating", "--mode", "time-optimal",
              "-o", str(tmp_path / "s"), "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["umax"] == [1300.0] and data["details"]["mode"] == "time-optimal"
    assert "deadbeat_controller_status" in data["functions"]
    assert len(data["files"]) == 7 and not any("osqp" in f for f in data["files"])
    assert data["details"]["solver"].startswith("structured dual")
    bad = run("export-c", "experiment", "--controller", "saturating", "--umax", "none",
              "-o", str(tmp_path / "t"))
    assert bad.exit_code == 2 and "needs umax" in bad.stderr


@pytest.mark.parametrize("controller", ["deadbeat", "saturating"])
def test_the_printed_build_commands_work_as_printed(tmp_path, controller):
    # the summary's "build:" line and the JSON's build_command, each run by a shell as printed
    if shutil.which("make") is None or shutil.which("cc") is None:
        pytest.skip("no make or no cc on this machine")
    out = tmp_path / "c"
    res = run("export-c", "experiment", "--controller", controller, "-o", str(out))
    assert res.exit_code == 0, res.output
    line = next(ln for ln in res.stdout.splitlines() if ln.strip().startswith("build:"))
    command = line.split("build:", 1)[1].strip()
    assert command == f"cd {out} && make run"
    proc = subprocess.run(command, shell=True, capture_output=True, text=True)
    assert proc.returncode == 0 and "warning" not in proc.stderr, proc.stderr
    rows = [ln for ln in proc.stdout.splitlines() if ln[:1].isdigit()]  # (make echoes too)
    assert len(rows) == 61 and rows[0].split()[1:3] == ["1", "0"]
    data = json.loads(run("export-c", "experiment", "--controller", controller, "-o",
                          str(tmp_path / "j"), "--json").stdout)
    proc = subprocess.run(data["build_command"], shell=True, cwd=data["out_dir"],
                          capture_output=True, text=True)
    assert proc.returncode == 0 and not proc.stderr, proc.stderr
    assert (tmp_path / "j" / "example_main").is_file()


def test_a_prefix_in_casadis_namespace_is_bad_input(tmp_path):
    res = run("export-c", "experiment", "-o", str(tmp_path / "x"), "--prefix", "casadi_real")
    assert res.exit_code == 2 and "casadi's namespace" in res.stderr
    assert res.stderr.count("\n") == 1 and not (tmp_path / "x").exists()


def test_old_aim_flag_still_works_hidden_and_names_target(tmp_path):
    new = run("export-c", "experiment", "-o", str(tmp_path / "n"), "--target", "3000,1000",
              "--json")
    old = run("export-c", "experiment", "-o", str(tmp_path / "o"), "--aim", "3000,1000",
              "--json")
    assert new.exit_code == old.exit_code == 0, old.output
    assert "--aim is now --target" in old.stderr and "--aim" not in new.stderr
    assert json.loads(old.stdout)["target"] == json.loads(new.stdout)["target"] == [3000, 1000]
    assert ((tmp_path / "o" / "deadbeat_controller.c").read_text()
            == (tmp_path / "n" / "deadbeat_controller.c").read_text())
    both = run("export-c", "experiment", "-o", str(tmp_path / "b"), "--aim", "1,2",
               "--target", "1,2")
    assert both.exit_code == 2 and "give --target only" in both.stderr
    helptext = run("export-c", "--help").stdout
    assert "--target" in helptext and "--aim" not in helptext
