"""What a user meets on the command line: exact tables, one-line errors, data out (issue 15)."""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from deadbeat import __version__
from deadbeat.cli import app
from deadbeat.models import load_model
from deadbeat.synthesis import deadbeat_gain

runner = CliRunner()

#: Characters rich uses where a cell or a line was cut.
ELLIPSES = ("…", "...")


def _deadbeat(*args: str, columns: int | None = None) -> subprocess.CompletedProcess:
    """``deadbeat ARGS`` in a child process, its output piped (not a terminal)."""
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    env.pop("COLUMNS", None)
    if columns is not None:
        env["COLUMNS"] = str(columns)
    return subprocess.run([sys.executable, "-m", "deadbeat", *args], capture_output=True,
                          text=True, env=env, timeout=300)


# ----------------------------------------------------------------------------- 1. tables
@pytest.mark.parametrize("columns", [40, 80])
def test_gains_table_never_cuts_a_number_when_piped_narrow(columns):
    res = _deadbeat("gains", "two-link-belt", columns=columns)
    assert res.returncode == 0, res.stderr
    assert not any(e in res.stdout for e in ELLIPSES), res.stdout
    m = load_model("two-link-belt")
    G = deadbeat_gain(m).G
    for name in m.states + m.inputs:  # every name whole
        assert re.search(rf"(^|\s){re.escape(name)}(:|\s|$)", res.stdout, re.M), name
    printed = [float(v) for v in re.findall(r"-?\d+\.\d+(?:e[-+]\d+)?|-?\d+(?=\s|$)",
                                            res.stdout.split("error gone")[0])]
    for g in G.ravel():  # every gain to at least 6 significant digits
        assert any(abs(p - g) <= 5e-6 * abs(g) for p in printed), g


def test_derive_matrices_whole_when_piped_narrow():
    res = _deadbeat("derive", "two-link-belt", columns=50)
    assert res.returncode == 0, res.stderr
    assert not any(e in res.stdout for e in ELLIPSES)
    A = load_model("two-link-belt").A
    for v in (A[0, 1], A[5, 6], A.min(), A.max()):
        assert f"{v:.6g}" in res.stdout, v


def test_wide_terminal_keeps_the_plain_table():
    res = _deadbeat("gains", "experiment", columns=120)
    lines = res.stdout.splitlines()
    header = next(line for line in lines if "motor_diff" in line)
    assert header.split() == ["motor", "load", "motor_diff", "load_diff"]
    assert next(line for line in lines if line.startswith("dac")).split()[1:] == \
        ["-104.7", "8942", "-184.5", "12760.4"]


def test_json_floats_are_repr_exact():
    data = json.loads(runner.invoke(app, ["gains", "two-link-belt", "--json"]).stdout)
    G = deadbeat_gain(load_model("two-link-belt")).G
    assert np.array_equal(np.array(data["G"]), G)  # the same doubles, not rounded


# ----------------------------------------------------------------------------- 5. errors
@pytest.mark.parametrize("args, said", [
    (["gains", "experiment", "--method", "foo"],
     "--method must be one of default, paper, got 'foo'"),
    (["gains"], "missing argument 'MODEL'"),
    (["gains", "experiment", "--json", "true"], "unexpected extra argument"),
    (["gainz", "experiment"], "no such command 'gainz'"),
    (["saturate", "experiment", "--x0", "1,2,3,4", "--steps", "many"], "--steps"),
    (["sweep", "dt"], "missing argument 'MODEL'"),
])
def test_parser_errors_are_one_sentence(args, said):
    res = _deadbeat(*args)
    assert res.returncode == 2
    assert res.stdout == ""
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr  # no box, no usage block
    assert lines[0].startswith("error: ") and said in lines[0]
    assert "Value error" not in lines[0] and "╭" not in lines[0]
    assert "--help" in lines[0]  # where to look


def test_version():
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.stdout.strip() == f"deadbeat {__version__}"


def test_flags_are_shown_as_flags():
    res = _deadbeat("saturate", "--help", columns=120)
    assert "<bool>" not in res.stdout
    line = next(line for line in res.stdout.splitlines() if "Print one JSON" in line)
    assert re.search(r"--json\s{2,}Print one JSON", line), line


# ----------------------------------------------------------------------------- 6. data out
def _csv_rows(path):
    with open(path) as fh:
        return list(csv.reader(line for line in fh if not line.startswith("#")))


def test_saturate_csv_and_trajectory_agree(tmp_path):
    path = tmp_path / "run.csv"
    args = ["saturate", "experiment", "--x0", "-30,-10,0,0", "--umax", "184000",
            "--steps", "60"]
    data = json.loads(runner.invoke(app, [*args, "--json", "--trajectory", "--csv",
                                          str(path)]).stdout)
    traj = data["trajectory"]
    rows = _csv_rows(path)
    assert rows[0] == ["step", "time", "motor", "load", "motor_diff", "load_diff", "dac",
                       "status"]
    body = rows[1:]
    assert len(body) == 61 == len(traj["states"])
    X = np.array([[float(v) for v in r[2:6]] for r in body])
    U = np.array([[float(r[6])] for r in body[:-1]])
    assert np.array_equal(X, np.array(traj["states"]))  # repr-exact both ways
    assert np.array_equal(U, np.array(traj["commands"]))
    assert body[-1][6] == "" and body[0][7] == "ok"
    assert np.max(np.abs(U)) <= 184000
    assert float(body[1][1]) == 0.005


def test_sequence_csv_reaches_the_target(tmp_path):
    path = tmp_path / "seq.csv"
    res = runner.invoke(app, ["sequence", "experiment", "--x0", "-30,-10,0,0", "--method",
                              "min-time", "--umax", "1300", "--csv", str(path)])
    assert res.exit_code == 0, res.output
    body = _csv_rows(path)[1:]
    assert len(body) == 14  # 13 steps (the minimum time), 14 states
    assert np.max(np.abs([float(v) for v in body[-1][2:6]])) < 1e-9
    assert max(abs(float(r[6])) for r in body[:-1]) <= 1300 * (1 + 1e-9)


def test_robustness_csv_has_the_nominal_and_the_worst_draw(tmp_path):
    path = tmp_path / "rob.csv"
    res = runner.invoke(app, ["robustness", "belt-drive", "--x0", "0.01,0,0,0", "--perturb",
                              "0.1", "--draws", "50", "--csv", str(path), "--json"])
    assert res.exit_code == 0, res.output
    rows = _csv_rows(path)
    assert rows[0][:3] == ["run", "step", "time"]
    runs = {r[0] for r in rows[1:]}
    assert runs == {"0", "1"}
    data = json.loads(res.stdout)
    nominal = [r for r in rows[1:] if r[0] == "0"]
    # the nominal deadbeat loop settles at the step the study reports
    errors = [max(abs(float(v)) for v in r[3:7]) for r in nominal]
    k = data["nominal_settled_step"]
    assert max(errors[k:]) <= data["tol"] < max(errors[:k])


def test_csv_is_never_overwritten_without_force(tmp_path):
    path = tmp_path / "run.csv"
    path.write_text("mine\n")
    res = runner.invoke(app, ["saturate", "experiment", "--x0", "-30,-10,0,0", "--umax",
                              "184000", "--csv", str(path)])
    assert res.exit_code == 2 and "--force" in res.stderr
    assert path.read_text() == "mine\n"


def test_model_mat_file_in_and_out(tmp_path):
    path = tmp_path / "belt.mat"
    assert runner.invoke(app, ["derive", "belt-drive", "-o", str(path)]).exit_code == 0
    data = json.loads(runner.invoke(app, ["gains", str(path), "--json"]).stdout)
    ref = deadbeat_gain(load_model("belt-drive"))
    np.testing.assert_array_equal(data["G"], ref.G)  # .mat keeps every double
    assert data["states"] == list(load_model("belt-drive").states)


# ----------------------------------------------------------------------------- 8. small lies
def test_onset_printed_with_digits_that_tell_its_bracket_apart():
    # the experiment's onset scales with the error: from 2.57e-5 of the paper's move it is
    # about 4.73, where two decimals print the bracket as "4.73 .. 4.73"
    x0 = np.array([-30.0, -10.0, 0.0, 0.0]) * (4.73 / 183_929.55)
    text = ",".join(repr(float(v)) for v in x0)
    res = runner.invoke(app, ["saturate", "experiment", "--x0", text, "--find-onset"])
    assert res.exit_code == 0, res.output
    m = re.search(r"S = ([\d.,]+) \(settles at ([\d.,]+), not at ([\d.,]+);",
                  " ".join(res.stdout.split()))
    s, upper, lower = (float(v.replace(",", "")) for v in m.groups())
    assert upper != lower and lower < s < upper
    assert abs(s - 4.73) < 1e-3


def test_robustness_says_when_the_nominal_loop_does_not_settle():
    res = runner.invoke(app, ["robustness", "experiment", "--x0", "-30,-10,0,0", "--perturb",
                              "0.01", "--draws", "5", "--umax", "100", "--steps", "40"])
    assert res.exit_code == 0, res.output
    assert "None" not in res.stdout
    assert "the nominal loop does not settle within 40 steps" in " ".join(res.stdout.split())


@pytest.mark.parametrize("command", ["demo", "reproduce"])
def test_report_folder_that_cannot_be_made_is_one_sentence(command):
    res = _deadbeat(command, "-o", "/dev/null/x")
    assert res.returncode == 2 and res.stdout == ""
    assert res.stderr == ("error: cannot write /dev/null/x: /dev/null is a file, not a "
                          "folder\n")


def test_missing_serial_port_is_bad_input_said_once(tmp_path):
    port = str(tmp_path / "ttyNOPE")
    res = _deadbeat("rig", "move", "--port", port, "--target", "1,2", "--timeout", "0.05")
    assert res.returncode == 2 and res.stdout == ""
    assert res.stderr == (f"error: cannot open the rig at {port}: no such port (expected a "
                          "serial device such as /dev/ttyUSB0, or socket://HOST:PORT)\n")
    res = _deadbeat("rig", "move", "--port", str(tmp_path), "--target", "1,2")
    assert res.returncode == 1
    assert res.stderr == f"failed: cannot open the rig at {tmp_path}: is a directory\n"
    assert "Errno" not in res.stderr
