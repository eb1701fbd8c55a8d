"""``deadbeat identify`` against the command-line contract."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from deadbeat.cli import app
from deadbeat.models import DiscreteModel, LogWriter, identify, load_model, read_log, step_override

runner = CliRunner()
KEYS = "states inputs dt A B residual_rms rank condition outliers eigenvalues".split()


def run(*args: str):
    return runner.invoke(app, list(args))


def write_paper_run(path, *, override=True, meta=True, glitches=()):
    """The paper's identification run on the experiment model (see tests/models), logged
    sample by sample with LogWriter as the rig does."""
    model = load_model("experiment")
    A, B = model.A, model.B.ravel()
    pd = np.array([0.5, 0.0, 3.0, 0.0])
    signal = step_override(41)
    x = np.array([0.0, 0.0, 20.0, 6.7])
    prev = np.round(x[:2] - x[2:])
    info = {"dt": 0.005, "inputs": ["dac"], "positions": ["motor", "load"],
            "target": [9000, 3000]} if meta else {}
    with LogWriter(path, ["motor", "load", "dac"], info) as log:
        for k in range(41):
            meas = np.round(x[:2])
            u = np.round(pd @ (np.r_[meas, meas - prev] - [9000, 3000, 0, 0]))
            if override:
                u = signal.apply(k, [u])[0]
            row = [meas[0], meas[1], u]
            for r, c, dv in glitches:
                if r == k:
                    row[c] += dv
            log.append(row)
            prev = meas
            x = A @ x + B * u
    return path


@pytest.fixture()
def paper_log(tmp_path):
    return write_paper_run(tmp_path / "run.csv")


def test_json_has_the_contract_keys_and_the_fit(paper_log):
    res = run("identify", str(paper_log), "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert set(KEYS) <= set(data)
    ref = identify(paper_log)
    np.testing.assert_array_equal(data["A"], ref.A)
    np.testing.assert_array_equal(data["B"], ref.B)
    assert data["states"] == ["motor", "load", "motor_diff", "load_diff"]
    assert data["inputs"] == ["dac"] and data["dt"] == 0.005
    assert data["rank"] == 5 and data["outliers"] == []
    assert data["condition"] == pytest.approx(ref.condition)
    assert all(len(z) == 2 for z in data["eigenvalues"])  # complex as [re, im]
    pair = max(data["eigenvalues"], key=lambda z: z[1])
    assert pair == pytest.approx([0.904, 0.268], abs=0.005)


def test_summary_is_readable(paper_log):
    res = run("identify", str(paper_log))
    assert res.exit_code == 0, res.output
    for text in ("39 transitions", "motor_diff = motor(k) - motor(k-1)", "eigenvalues of A",
                 "period 0.10", "one-step residual RMS", "condition"):
        assert text in res.stdout


def test_output_file_needs_force(paper_log, tmp_path):
    out = tmp_path / "model.json"
    res = run("identify", str(paper_log), "-o", str(out))
    assert res.exit_code == 0, res.output
    model = DiscreteModel.load(out)
    np.testing.assert_array_equal(model.A, identify(paper_log).A)
    assert model.meta["identification"]["samples"] == 39
    before = out.read_text()
    res = run("identify", str(paper_log), "-o", str(out))
    assert res.exit_code == 2 and "--force" in res.stderr
    assert out.read_text() == before
    res = run("identify", str(paper_log), "-o", str(out), "--force", "--robust")
    assert res.exit_code == 0, res.output
    # the written model goes straight into the next command, with the fit's deadbeat gain
    res = run("gains", str(out), "--json")
    assert res.exit_code == 0, res.output
    from deadbeat.synthesis import deadbeat_gain

    np.testing.assert_allclose(json.loads(res.stdout)["G"],
                               deadbeat_gain(model.A, model.B).G, rtol=1e-6)


def test_columns_named_on_the_command_line(tmp_path):
    path = write_paper_run(tmp_path / "bare.csv", meta=False)
    assert read_log(path).meta == {}
    res = run("identify", str(path), "--json")
    assert res.exit_code == 2 and "which columns are the inputs" in res.stderr
    res = run("identify", str(path), "--inputs", "dac", "--positions", "motor,load", "--json")
    assert res.exit_code == 2 and "sample time is not known" in res.stderr
    res = run("identify", str(path), "--inputs", "dac", "--positions", "motor,load",
              "--dt", "0.005", "--json")
    assert res.exit_code == 0, res.output
    ref = identify(tmp_path / "bare.csv", inputs=["dac"], positions=["motor", "load"], dt=0.005)
    np.testing.assert_array_equal(json.loads(res.stdout)["A"], ref.A)
    res = run("identify", str(path), "--inputs", "dac", "--states", "motor,load", "--dt",
              "0.005", "--json")
    assert res.exit_code == 0  # two states, no differences
    assert json.loads(res.stdout)["states"] == ["motor", "load"]


def test_robust_reports_the_spurious_rows(tmp_path):
    path = write_paper_run(tmp_path / "glitch.csv", glitches=[(12, 1, 700), (25, 0, -3000)])
    res = run("identify", str(path), "--robust", "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["outliers"] == [12, 25]
    assert [(s["row"], s["column"]) for s in data["spurious"]] == [(12, "load"), (25, "motor")]
    summary = run("identify", str(path), "--robust")
    assert "row 12 (load off by 70" in summary.stdout
    plain = json.loads(run("identify", str(path), "--json").stdout)
    assert plain["outliers"] == []


def test_unit_eigenvalue(paper_log):
    res = run("identify", str(paper_log), "--unit-eigenvalue", "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    A = np.array(data["A"])
    assert np.min(np.abs(np.linalg.eigvals(A) - 1)) < 1e-12
    ratio = np.array(data["residual_rms"]) / np.array(data["unconstrained"]["residual_rms"])
    assert np.all(ratio <= 1.05) and np.all(ratio >= 1 - 1e-12)
    v = np.array(data["eigenvector"])
    np.testing.assert_allclose(A @ v, v, atol=1e-12)
    given = run("identify", str(paper_log), "--eigenvector", "3,1,0,0", "--json")
    assert given.exit_code == 0, given.output
    A2 = np.array(json.loads(given.stdout)["A"])
    np.testing.assert_allclose(A2 @ [3, 1, 0, 0], [3, 1, 0, 0], atol=1e-12)


def test_target_error_coordinates(paper_log):
    a = json.loads(run("identify", str(paper_log), "--target", "log", "--json").stdout)
    b = json.loads(run("identify", str(paper_log), "--target", "9000,3000", "--json").stdout)
    assert a["A"] == b["A"] and a["coordinates"] == "error"
    assert a["target"] == [9000, 3000, 0, 0]
    res = run("identify", str(paper_log), "--target", "9000,x")
    assert res.exit_code == 2 and "--target must be comma-separated numbers" in res.stderr


def test_run_column(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "runs.csv"
    with LogWriter(path, ["run", "x", "u"], {"dt": 0.1, "inputs": ["u"],
                                             "states": ["x"]}) as log:
        for r in range(2):
            x = 10.0 * r
            for _ in range(8):
                u = rng.normal()
                log.append([r, x, u])
                x = 0.7 * x + 0.3 * u
    res = run("identify", str(path), "--run-column", "run", "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["A"] == [[pytest.approx(0.7, abs=1e-12)]] and data["runs"] == 2
    crossed = json.loads(run("identify", str(path), "--json").stdout)
    assert abs(crossed["A"][0][0] - 0.7) > 1e-3  # the boundary pair is not a transition


@pytest.mark.parametrize(
    "args, code, text",
    [
        (["--json"], 2, "not enough excitation"),
        ([], 2, "override the controller"),
    ],
)
def test_pd_only_log_is_a_bad_input(tmp_path, args, code, text):
    path = write_paper_run(tmp_path / "pd.csv", override=False)
    res = run("identify", str(path), *args)
    assert res.exit_code == code
    assert text in res.stderr and res.stdout == ""
    assert res.stderr.count("\n") == 1  # one sentence


def test_missing_and_malformed_logs(tmp_path):
    res = run("identify", str(tmp_path / "none.csv"))
    assert res.exit_code == 2 and "none.csv: cannot read the log" in res.stderr
    bad = tmp_path / "bad.csv"
    bad.write_text("# deadbeat-log/1\n# dt: 0.1\nx,u\n1,2\n3,oops\n")
    res = run("identify", str(bad), "--states", "x", "--inputs", "u")
    assert res.exit_code == 2
    assert "bad.csv, data row 1 (line 5), column 'u': expected a number" in res.stderr


# ---------------------------------------------------------------- issue 18: grey box, limits
@pytest.fixture(scope="module")
def rig_log(tmp_path_factory):
    """The simulated rig's default test run, as the operator records it."""
    from deadbeat.hardware import SimRig, test_run

    path = tmp_path_factory.mktemp("rig") / "test-run.csv"
    with SimRig() as rig:
        test_run(rig, path, assess=False)
    return path


def test_warnings_are_in_the_json_and_the_summary(rig_log):
    data = json.loads(run("identify", str(rig_log), "--json").stdout)
    assert isinstance(data["warnings"], list) and data["warnings"]
    assert any("complex pair" in w for w in data["warnings"])
    assert data["umax"] == [1300.0] and "modes" in data
    text = run("identify", str(rig_log)).stdout
    assert "warning: " in text and "complex pair" in text
    assert "oscillatory mode: period" in text


def test_grey_box_from_the_command_line(rig_log, tmp_path):
    out = tmp_path / "grey.json"
    res = run("identify", str(rig_log), "--model", "rig-joint", "--free", "k,c,J2,b1,b2",
              "-o", str(out), "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["free"] == ["k", "c", "J2", "b1", "b2"]
    assert set(data["parameters"]["k"]) == {"value", "se", "initial"}
    assert np.array(data["correlation"]).shape == (5, 5)
    # no worse than the black box on the same data (the rig's belt period is 0.110 s)
    grey = min(m["period"] for m in data["modes"])
    black = min(m["period"] for m in data["blackbox"]["modes"])
    assert abs(grey - 0.11) <= abs(black - 0.11)
    model = DiscreteModel.load(out)
    assert model.states == ("motor", "load", "motor_diff", "load_diff")
    assert model.meta["physical"]["states"] == ["motor", "motor_dot", "load", "load_dot"]
    text = run("identify", str(rig_log), "--model", "rig-joint", "--free", "k,c").stdout
    assert "std. error" in text and "black-box fit of the same data" in text


@pytest.mark.parametrize("args, code, text", [
    (["--model", "rig-joint", "--free", "k,zeta"], 2, "no parameter named zeta to free"),
    (["--model", "rig-joint", "--free", "k,c,Jm,J2,b1,b2,kt"], 2,
     "cannot determine parameter(s)"),
    (["--model", "rig-joint"], 2, "--model and --free go together"),
    (["--free", "k"], 2, "--model and --free go together"),
    (["--model", "rig-joint", "--free", "k", "--scale", "motor"], 2, "COLUMN=FACTOR"),
    (["--model", "rig-joint", "--free", "k", "--unit-eigenvalue"], 2,
     "--unit-eigenvalue applies to the black-box fit"),
    (["--model", "nowhere.toml", "--free", "k"], 2, "nowhere.toml: no such file"),
])
def test_grey_box_bad_input_is_one_sentence_and_writes_nothing(rig_log, tmp_path, args, code,
                                                               text):
    out = tmp_path / "m.json"
    res = run("identify", str(rig_log), *args, "-o", str(out))
    assert res.exit_code == code, res.output
    assert text in res.stderr and res.stderr.count("\n") == 1
    assert not out.exists()


def test_a_fit_that_does_not_converge_exits_1(rig_log, tmp_path, monkeypatch):
    from deadbeat.models import _greybox

    monkeypatch.setattr(_greybox, "NLS_MAX_NFEV", 1)
    out = tmp_path / "m.json"
    res = run("identify", str(rig_log), "--model", "rig-joint", "--free", "k,c,J2,b1,b2",
              "-o", str(out))
    assert res.exit_code == 1 and "did not converge" in res.stderr
    assert not out.exists()


def test_umax_on_the_command_line(tmp_path):
    path = write_paper_run(tmp_path / "run.csv")
    a = json.loads(run("identify", str(path), "--umax", "1300", "--json").stdout)
    b = json.loads(run("identify", str(path), "--json").stdout)
    assert a["clipped_inputs"] > 0 and b["clipped_inputs"] == 0  # the PD asks -4500
    assert a["A"] != b["A"]
    res = run("identify", str(path), "--umax", "-3")
    assert res.exit_code == 2 and "actuator limit" in res.stderr
