"""``deadbeat rig ...`` against the command-line contract (in-process simulated rig)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from deadbeat.cli import app
from deadbeat.models import read_log

runner = CliRunner()
MOVE_KEYS = {"settled_step", "final_error", "peak_command", "limit_cycle", "timing"}


def run(*args: str):
    return runner.invoke(app, list(args))


@pytest.fixture(scope="module")
def test_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("rig") / "test.csv"
    r = run("rig", "test-run", "--port", "sim", "-o", str(path), "--json")
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    assert data["rows"] == 41 and data["log"] == str(path)
    return path


def test_identify_reads_the_test_run_log_without_column_options(test_log, tmp_path):
    model = tmp_path / "model.json"
    r = run("identify", str(test_log), "-o", str(model), "--json")
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    assert data["states"] == ["motor", "load", "motor_diff", "load_diff"]
    assert data["inputs"] == ["dac"] and data["dt"] == 0.005
    assert model.is_file()


def test_move_json_keys(test_log, tmp_path):
    model = tmp_path / "model.json"
    assert run("identify", str(test_log), "-o", str(model)).exit_code == 0
    log = tmp_path / "move.csv"
    r = run("rig", "move", "--port", "sim", "--model", str(model), "--controller", "deadbeat",
            "--target", "3000,1000", "-o", str(log), "--duration", "1", "--json")
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    assert MOVE_KEYS <= set(data)
    assert data["limit_cycle"] is True and data["settled_step"] is None
    assert data["peak_command"] == 2048 and len(data["final_error"]) == 2
    assert {"median_error", "p99_error", "max_error", "overruns"} <= set(data["timing"])
    assert read_log(log).rows == 201


def test_move_summary_and_pd_without_model(tmp_path):
    r = run("rig", "move", "--target", "3000,1000", "--duration", "0.5")
    assert r.exit_code == 0, r.output
    assert "pd move to 3000,1000" in r.stdout and "peak command 1500" in r.stdout


@pytest.mark.parametrize(
    "args, message",
    [
        (["--target", "3000"], "--target must be two counts 'motor,load'"),
        (["--target", "1,2", "--controller", "lqr"], "--controller must be one of pd, deadbeat"),
        (["--target", "1,2", "--controller", "deadbeat"], "the deadbeat controller needs a model"),
        (["--target", "1,2", "--duration", "-1"], "--duration must be a positive number"),
        (["--target", "1,2", "--dt", "0.2"], r"--dt must lie in 0.0005..0.05 s"),
        (["--target", "1,2", "--max-overruns", "0"], "--max-overruns must be at least 1"),
        (["--target", "1,2", "--timeout", "0"], "--timeout must be positive"),
        (["--target", "1,2", "--gains", "1"], "--gains must be two numbers"),
        (["--target", "1,2", "--port", "socket://127.0.0.1:9", "--config", "x.toml"],
         "--config applies to the simulated rig"),
    ],
)
def test_move_bad_input_exits_2(args, message):
    r = run("rig", "move", *args)
    assert r.exit_code == 2, r.output
    assert message in r.stderr


@pytest.mark.parametrize(
    "args, message",
    [
        (["rig", "test-run", "--samples", "1"], "--samples must be at least 2"),
        (["rig", "test-run", "--override-steps", "-1"], "--override-steps must be at least 0"),
        (["rig", "test-run", "--premove-time", "-1"], "--premove-time must be in [0, inf]"),
        (["rig", "move", "--target", "1,2", "--tol", "-1"], "--tol must be a positive"),
        (["rig", "move", "--target", "1,2", "--travel", "-1"], "--travel must be a positive"),
        (["rig", "session", "--duration", "0"], "--duration must be a positive number"),
        (["rig", "session", "--umax", "-5"], "--umax must be a positive"),
        (["rig", "move", "--target", "1,2", "--umax", "-5"], "--umax must be a positive"),
        (["rig", "identify", "--umax", "-5"], "--umax must be a positive"),
        (["rig", "move", "--target", "1,2", "--controller", "saturating", "--model",
          "experiment", "--mode", "fast"], "--mode must be one of robust, time-optimal"),
        (["rig", "test-run", "--travel", "0"], "--travel must be a positive"),
        (["rig", "test-run", "--target", "9000,3000", "--override", "1500"],
         "--override 1500 is beyond the rig's torque limit 1300"),
        (["rig", "session", "--target", "1,2", "--duration", "-1"],
         "--duration must be a positive number"),
        (["rig", "move", "--target", "1,2", "--controller", "deadbeat", "--model", "belt-drive"],
         "the model's sample time 0.01471 s differs from the rig's 0.005 s"),
        (["rig", "move", "--target", "1,2", "--controller", "saturating", "--model",
          "two-link-belt"], "the rig's controllers need a 4-state, 1-input model"),
    ],
)
def test_rig_bad_numbers_exit_2(tmp_path, args, message):
    if args[1] != "move":
        args = [*args, "-o", str(tmp_path / "out")]
    r = run(*args)
    assert r.exit_code == 2, r.output
    assert message in r.stderr
    assert not (tmp_path / "out").exists()

def test_existing_log_needs_force(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text("precious")
    r = run("rig", "test-run", "-o", str(path))
    assert r.exit_code == 2 and "pass --force" in r.stderr
    assert path.read_text() == "precious"
    r = run("rig", "test-run", "-o", str(path), "--force", "--premove-time", "0", "--gains",
            "0.4,2", "--samples", "31")
    assert r.exit_code == 0, r.output
    log = read_log(path)
    assert log.rows == 31 and log.meta["gains"] == [[0.4, 0.0, 2.0, 0.0]]


def test_unreachable_rig_exits_1():
    r = run("rig", "move", "--port", "socket://127.0.0.1:1", "--target", "1,2", "--timeout",
            "0.05")
    assert r.exit_code == 1
    assert "cannot open the rig at socket://127.0.0.1:1" in r.stderr


@pytest.mark.parametrize("address", ["0.0.0.0:0", "8.8.8.8:5555"])
def test_emulator_refuses_non_loopback(address):
    r = run("rig", "emulate", "--listen", address)
    assert r.exit_code == 2
    assert "loopback only" in r.stderr and "--allow-remote" in r.stderr


@pytest.mark.parametrize(
    "args, message",
    [
        (["--listen", "localhost"], "--listen must be HOST:PORT"),
        (["--listen", "127.0.0.1:99999"], "port must be a number in 0..65535"),
        (["--fault", "explode:3"], "--fault must be KIND:AT[:COUNT]"),
        (["--fault", "drop:0"], "at least 1"),
    ],
)
def test_emulator_bad_arguments_exit_2(args, message):
    r = run("rig", "emulate", *args)
    assert r.exit_code == 2, r.output
    assert message in r.stderr


def test_session(tmp_path):
    out = tmp_path / "s"
    r = run("rig", "session", "-o", str(out), "--json")  # 3 s moves: time to settle
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    assert (out / "report.html").is_file()
    assert data["belt_period"] == pytest.approx(0.11, rel=0.1)
    assert set(data["moves"]) == {"pd", "deadbeat", "saturating", "shaped"}
    assert data["moves"]["saturating"]["limit_cycle"] is False
    assert np.asarray(data["G"]).shape == (1, 4)


def test_saturating_and_shaped_moves(test_log, tmp_path):
    model = tmp_path / "model.json"
    # the rigid-body eigenvalue imposed, as identify's warning on this short run says
    assert run("identify", str(test_log), "--unit-eigenvalue", "-o", str(model)).exit_code == 0
    r = run("rig", "move", "--model", str(model), "--controller", "saturating", "--target",
            "3000,1000", "--duration", "3", "--json")
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    assert data["settled_step"] is not None and data["limit_cycle"] is False
    assert data["peak_command"] <= 1300
    r = run("rig", "move", "--model", str(model), "--controller", "shaped", "--shaper", "zvd",
            "--target", "3000,1000", "--duration", "1", "--json")
    assert r.exit_code == 0, r.output
    for bad, msg in ((["--mode", "fast"], "--mode must be one of robust, time-optimal"),
                     (["--shaper", "xx"], "--shaper must be one of zv, zvd, ei"),
                     (["--horizon", "0"], "--horizon must be at least 1")):
        r = run("rig", "move", "--model", str(model), "--target", "1,2", *bad)
        assert r.exit_code == 2 and msg in r.stderr


def test_designed_test_run_reports_the_belt_mode(tmp_path):
    path = tmp_path / "designed.csv"
    r = run("rig", "test-run", "-o", str(path), "--excitation", "prbs", "--duration", "1.5",
            "--json")
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    assert data["rows"] == 301 and data["excitation"] == "prbs" and data["umax"] == [1300.0]
    assert data["peak_command"] <= 1300
    belt = data["belt_mode"]
    assert abs(belt["period"] - 0.11) < 0.05 * 0.11 and 0 < belt["period_se"] < 0.01
    assert 0 < belt["damping_se"]
    text = run("rig", "test-run", "-o", str(path), "--excitation", "chirp", "--force").stdout
    assert "belt mode from this run" in text and "+-" in text
    bad = run("rig", "test-run", "-o", str(tmp_path / "x.csv"), "--excitation", "noise")
    assert bad.exit_code == 2 and "--excitation must be one of override, prbs, chirp" in bad.stderr
    bad = run("rig", "test-run", "-o", str(tmp_path / "x.csv"), "--umax", "0")
    assert bad.exit_code == 2 and "--umax must be a positive" in bad.stderr
    assert not (tmp_path / "x.csv").exists()


def _csv_table(path):
    import csv

    with open(path) as fh:
        return list(csv.reader(line for line in fh if not line.startswith("#")))


@pytest.mark.parametrize("controller", ["pd", "saturating"])
def test_move_csv_rows_are_the_logged_samples_and_the_json_trajectory(test_log, tmp_path,
                                                                       controller):
    log, traj = tmp_path / "log.csv", tmp_path / "traj.csv"
    extra = []
    if controller != "pd":  # a move that stops once settled, on an identified model
        model = tmp_path / "model.json"
        assert run("identify", str(test_log), "--unit-eigenvalue", "-o",
                   str(model)).exit_code == 0
        extra = ["--model", str(model)]
    r = run("rig", "move", "--port", "sim", "--target", "3000,1000", "--duration", "2",
            "--controller", controller, *extra, "-o", str(log), "--csv", str(traj), "--json",
            "--trajectory")
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    rows = _csv_table(traj)
    assert rows[0] == ["step", "time", "motor", "load", "dac"]
    body = rows[1:]
    logged = read_log(log)
    n = data["samples"]
    assert len(body) == n + 1 == len(logged.column("motor"))  # x(0) .. x(N)
    X = np.array([[float(v) for v in r[2:4]] for r in body])
    U = np.array([[float(r[4])] for r in body[:-1]])
    # the CSV's rows are the log's samples: counts every row, the command of all but the
    # last (the log's last row is the stop, command 0; the trajectory has none there)
    assert [int(r[0]) for r in body] == logged.column("sample").astype(int).tolist()
    assert np.array_equal(X, np.column_stack([logged.column("motor"), logged.column("load")]))
    assert np.array_equal(U[:, 0], logged.column("dac")[:-1])
    assert body[-1][4] == "" and logged.column("dac")[-1] == 0
    # --trajectory is the CSV, number for number
    tj = data["trajectory"]
    assert np.array_equal(np.array(tj["states"]), X)
    assert np.array_equal(np.array(tj["commands"]), U)
    assert tj["time"] == [float(r[1]) for r in body] and tj["time"][1] == 0.005
    assert data["csv"] == str(traj)


def test_move_csv_is_never_overwritten_without_force(tmp_path):
    traj, log = tmp_path / "traj.csv", tmp_path / "log.csv"
    traj.write_text("mine\n")
    r = run("rig", "move", "--port", "sim", "--target", "3000,1000", "-o", str(log), "--csv",
            str(traj))
    assert r.exit_code == 2 and "--force" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1  # one sentence
    assert traj.read_text() == "mine\n" and not log.exists()  # refused before the rig moved
    r = run("rig", "move", "--port", "sim", "--target", "3000,1000", "--duration", "1",
            "--csv", str(traj), "--force")
    assert r.exit_code == 0, r.output
    assert _csv_table(traj)[0] == ["step", "time", "motor", "load", "dac"]


def test_move_csv_and_log_cannot_be_one_file(tmp_path):
    path = tmp_path / "both.csv"
    r = run("rig", "move", "--port", "sim", "--target", "3000,1000", "-o", str(path), "--csv",
            str(path), "--force")
    assert r.exit_code == 2 and "same file" in r.stderr and not path.exists()
