"""Data in and out: python-control, scipy dlti, MATLAB .mat, pandas and time-stamped logs."""

from __future__ import annotations

import control
import numpy as np
import pytest
import scipy.io
import scipy.signal
from hypothesis import given
from hypothesis import strategies as st

from deadbeat.errors import IdentificationError, ModelError, ModelFileError
from deadbeat.models import DiscreteModel, identify, load_model, read_log


def _random_model(seed: int, n: int, m: int) -> DiscreteModel:
    rng = np.random.default_rng(seed)
    return DiscreteModel(rng.normal(size=(n, n)), rng.normal(size=(n, m)),
                         float(rng.uniform(1e-4, 1.0)),
                         states=[f"s{i}" for i in range(n)], inputs=[f"in{j}" for j in range(m)],
                         meta={"name": "random"})


@given(st.integers(0, 2**32 - 1), st.integers(1, 6), st.integers(1, 3))
def test_control_dlti_and_mat_round_trips_are_exact(seed, n, m):
    model = _random_model(seed, n, m)
    for back in (DiscreteModel.from_control(model.to_control()),
                 DiscreteModel.from_dlti(model.to_dlti(), states=model.states,
                                         inputs=model.inputs)):
        assert np.array_equal(back.A, model.A) and np.array_equal(back.B, model.B)
        assert back.dt == model.dt and back.states == model.states
        assert back.inputs == model.inputs


def test_from_control_takes_a_system_built_there():
    sys = control.ss([[1.0, 0.005], [0.0, 1.0]], [[0.0], [0.005]], np.eye(2), 0, 0.005,
                     states=["x", "v"], inputs=["a"], name="cart")
    m = DiscreteModel.from_control(sys)
    assert m.name == "cart" and m.states == ("x", "v") and m.inputs == ("a",) and m.dt == 0.005
    with pytest.raises(ModelError, match="discrete"):
        DiscreteModel.from_control(control.ss([[0.0]], [[1.0]], [[1.0]], 0))  # continuous
    with pytest.raises(ModelError, match="StateSpace"):
        DiscreteModel.from_control("not a system")


def test_from_dlti_reads_a_transfer_function():
    tf = scipy.signal.dlti([1.0], [1.0, -0.5], dt=0.1)  # 1 / (z - 0.5)
    m = DiscreteModel.from_dlti(tf)
    assert m.n == 1 and m.dt == 0.1
    np.testing.assert_allclose(m.eigenvalues(), [0.5])
    with pytest.raises(ModelError, match="discrete"):
        DiscreteModel.from_dlti(scipy.signal.lti([1.0], [1.0, 1.0]))


def test_mat_file_round_trip_and_matlab_names(tmp_path):
    m = load_model("experiment")
    path = m.save_mat(tmp_path / "experiment.mat")
    raw = scipy.io.loadmat(path)  # what MATLAB's load() sees
    assert np.array_equal(raw["A"], m.A) and np.array_equal(raw["B"], m.B)
    assert float(raw["dt"].squeeze()) == m.dt
    back = DiscreteModel.load_mat(path)
    assert np.array_equal(back.A, m.A) and back.states == m.states and back.name == m.name
    with pytest.raises(FileExistsError, match="--force"):
        m.save_mat(path)
    # a file written by MATLAB names the sample time Ts and carries no names
    scipy.io.savemat(tmp_path / "plain.mat", {"A": m.A, "B": m.B, "Ts": 0.005})
    plain = DiscreteModel.load_mat(tmp_path / "plain.mat")
    assert plain.states == ("x1", "x2", "x3", "x4") and plain.dt == 0.005


@pytest.mark.parametrize("content, field", [
    ({"A": np.eye(2), "dt": 0.1}, "field 'B'"),
    ({"A": np.eye(2), "B": np.ones((2, 1))}, "field 'dt'"),
    ({"A": np.eye(2), "B": np.ones((3, 1)), "dt": 0.1}, "B must have 2 rows"),
    ({"A": np.eye(2), "B": np.ones((2, 1)), "dt": -1.0}, "dt must be a positive"),
])
def test_bad_mat_files_name_the_file_and_variable(tmp_path, content, field):
    path = tmp_path / "bad.mat"
    scipy.io.savemat(path, content)
    with pytest.raises(ModelFileError, match=field) as info:
        DiscreteModel.load_mat(path)
    assert "bad.mat" in str(info.value)
    (tmp_path / "text.mat").write_text("not a mat file")
    with pytest.raises(ModelFileError, match="not a MATLAB"):
        DiscreteModel.load_mat(tmp_path / "text.mat")


def test_units_from_meta():
    m = load_model("experiment")
    assert m.state_units == ("encoder counts", "encoder counts", "encoder counts per sample",
                             "encoder counts per sample")
    assert m.input_units == ("DAC counts",)
    rig_like = m.replace(meta={"units": {"positions": "counts", "inputs": "DAC counts"},
                               "differences": {"motor_diff": "motor", "load_diff": "load"}})
    assert rig_like.state_units == ("counts", "counts", "counts per sample",
                                    "counts per sample")
    assert load_model("belt-drive").state_units == ("",) * 4  # none recorded: none invented
    assert load_model("flexible-arm").time_unit == "units of 0.5 s"


# ----------------------------------------------------------------------------- logs
def _pandas_like(path, index: list, with_time: bool = False, dt: float = 0.005) -> None:
    """What ``DataFrame.to_csv`` writes: the index first, under an empty name."""
    m = load_model("experiment")
    rng = np.random.default_rng(3)
    U = rng.choice([-448.0, 448.0], size=(60, 1))
    X = m.simulate(np.zeros(4), U[:-1])
    cols = ["time"] * with_time + ["motor", "load", "motor_diff", "load_diff", "dac"]
    lines = ["," + ",".join(cols)]
    for k, i in enumerate(index):
        row = ([repr(round(k * dt, 10))] if with_time else []) + [repr(float(v)) for v in X[k]] + \
            [repr(float(U[k, 0]))]
        lines.append(f"{i}," + ",".join(row))
    path.write_text("\n".join(lines) + "\n")


def test_pandas_to_csv_with_a_time_column_identifies(tmp_path):
    path = tmp_path / "df.csv"
    _pandas_like(path, list(range(60)), with_time=True)
    log = read_log(path)
    assert log.columns[0] == "time" and "index" not in log.columns  # row numbers dropped
    assert log.meta["dt"] == pytest.approx(0.005, rel=1e-12)
    ident = identify(path, inputs=["dac"], states=["motor", "load", "motor_diff", "load_diff"])
    assert ident.model.dt == pytest.approx(0.005, rel=1e-12)
    np.testing.assert_allclose(ident.model.A, load_model("experiment").A, atol=1e-8)


def test_pandas_index_that_is_data_is_kept(tmp_path):
    path = tmp_path / "df.csv"
    _pandas_like(path, [10 * k for k in range(60)])
    log = read_log(path)
    assert log.columns[0] == "index" and log.column("index")[3] == 30.0


def test_uneven_time_column_is_refused_by_row(tmp_path):
    path = tmp_path / "t.csv"
    t = [0.0, 0.005, 0.010, 0.0165, 0.020]
    path.write_text("time,motor,dac\n" + "".join(f"{v},{k},0\n" for k, v in enumerate(t)))
    with pytest.raises(IdentificationError, match=r"t\.csv, column 'time'.*data row 3"):
        read_log(path)
    path.write_text("time,motor,dac\n0,0,0\n0.01,1,0\n0.005,2,0\n")
    with pytest.raises(IdentificationError, match="must increase"):
        read_log(path)


def test_dt_metadata_wins_over_the_time_column(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("# dt: 0.01\ntime,motor,dac\n0,0,0\n0.5,1,0\n0.7,2,0\n")
    assert read_log(path).meta["dt"] == 0.01  # metadata is the user's word; not checked


@pytest.mark.parametrize("sep, said", [(";", "semicolons"), ("\t", "tabs")])
def test_other_separators_get_an_error_that_says_so(tmp_path, sep, said):
    path = tmp_path / "excel.csv"
    path.write_text(sep.join(["time", "motor", "dac"]) + "\n" + sep.join(["0,0", "1", "448"])
                    + "\n")
    with pytest.raises(IdentificationError, match=f"separated by {said}") as info:
        read_log(path)
    assert "excel.csv" in str(info.value) and "','" in str(info.value)


def test_identified_model_keeps_the_rigs_limit_and_units(tmp_path):
    from deadbeat.hardware import SimRig, test_run

    with SimRig() as rig:
        run = test_run(rig, tmp_path / "run.csv")
    model = identify(run.path, robust=True).model
    log = read_log(run.path)
    rig = log.meta["rig"]
    # the actuator limit the log records, else the range of the rig's DAC (-2048..2047)
    expected = log.meta.get("umax", min(-rig["dac_min"], rig["dac_max"]))
    assert model.recorded_limits().tolist() == np.atleast_1d(expected).astype(float).tolist()
    assert model.input_units == ("DAC counts",)
    assert model.state_units[0] == "encoder counts"
    assert model.state_units[2] == "encoder counts per sample"


@pytest.mark.parametrize("meta, limit", [
    ('# rig: {"dac_min": -2048, "dac_max": 2047}', 2047.0),  # the DAC's range: |u| <= 2047
    ('# rig: {"dac_min": -1000, "dac_max": 4095}', 1000.0),
    ("# dac_limit: 1300", 1300.0),
])
def test_identified_model_keeps_a_logs_dac_limit_without_umax(tmp_path, meta, limit):
    m = load_model("experiment")
    B = m.B.copy()
    B[2:] = B[:2]  # positions and their differences, exactly
    m = m.replace(B=B)
    rng = np.random.default_rng(7)
    U = rng.uniform(-500, 500, (80, 1))
    X = m.simulate(np.zeros(4), U)
    u = np.append(U[:, 0], 0.0)
    rows = [f"{float(x[0])!r},{float(x[1])!r},{float(v)!r}" for x, v in zip(X, u, strict=True)]
    path = tmp_path / "run.csv"
    path.write_text("\n".join(["# deadbeat-log/1", "# dt: 0.005", '# inputs: ["dac"]',
                               '# positions: ["motor", "load"]', meta, "motor,load,dac",
                               *rows]) + "\n")
    model = identify(path).model
    assert "umax" not in model.meta  # nothing clipped the inputs
    assert model.meta["dac_limit"] == limit
    assert model.recorded_limits().tolist() == [limit]
