import math

import numpy as np
import pytest

from deadbeat.errors import IdentificationError
from deadbeat.models import LOG_FORMAT, LogWriter, TestLog, read_log

META = {"dt": 0.005, "inputs": ["dac"], "positions": ["motor", "load"], "target": [9000, 3000]}


def test_writer_reader_round_trip_exact(tmp_path):
    rng = np.random.default_rng(1)
    data = np.c_[np.zeros(5), rng.normal(size=(5, 2)) * 1e4, np.arange(5) - 2.0]
    path = tmp_path / "run.csv"
    with LogWriter(path, ["run", "motor", "load", "dac"], META) as log:
        for row in data:
            log.append(row)
    assert log.rows == 5
    back = read_log(path)
    assert back.columns == ("run", "motor", "load", "dac")
    np.testing.assert_array_equal(back.data, data)  # shortest repr round-trips bit for bit
    assert back.meta == META
    assert back.source == str(path)
    text = path.read_text().splitlines()
    assert text[0] == f"# {LOG_FORMAT}"
    assert text[5] == "run,motor,load,dac"
    assert text[6].startswith("0,") and text[6].endswith(",-2")  # whole numbers stay whole


def test_each_row_is_on_disk_before_the_next(tmp_path):
    path = tmp_path / "run.csv"
    with LogWriter(path, ["x", "u"], {"dt": 0.01}) as log:
        log.append([1, 2])
        assert read_log(path).data.tolist() == [[1.0, 2.0]]  # flushed, readable mid-run
        log.append([3, 4])
        assert read_log(path).rows == 2


def test_crash_keeps_samples(tmp_path):
    path = tmp_path / "run.csv"
    with pytest.raises(RuntimeError, match="rig failed"):
        with LogWriter(path, ["x", "u"], {"dt": 0.01}) as log:
            log.append([1, 2])
            log.append([3, 4])
            raise RuntimeError("rig failed")
    assert read_log(path).data.tolist() == [[1, 2], [3, 4]]


def test_incomplete_last_row_dropped_with_warning(tmp_path):
    path = tmp_path / "run.csv"
    path.write_text(f"# {LOG_FORMAT}\nx,u\n1,2\n3,4\n5,6")  # cut while writing row 2
    with pytest.warns(UserWarning, match="incomplete last row"):
        log = read_log(path)
    assert log.data.tolist() == [[1, 2], [3, 4]]


def test_plain_csv_without_metadata_and_final_newline(tmp_path):
    path = tmp_path / "plain.csv"
    path.write_text("a, b\n1,2\n3,4")
    log = read_log(path)
    assert log.columns == ("a", "b") and log.meta == {}
    assert log.data.tolist() == [[1, 2], [3, 4]]


def test_empty_cell_and_nan_read_as_nan(tmp_path):
    path = tmp_path / "gaps.csv"
    path.write_text("x,u\n1,\nnan,2\ninf,3\n")
    log = read_log(path)
    assert math.isnan(log.data[0, 1]) and math.isnan(log.data[1, 0]) and log.data[2, 0] == np.inf


def test_never_overwrites_without_force(tmp_path):
    path = tmp_path / "run.csv"
    path.write_text("keep me")
    with pytest.raises(FileExistsError, match="--force"):
        with LogWriter(path, ["x"], {}):
            pass
    assert path.read_text() == "keep me"
    with LogWriter(path, ["x"], {}, force=True) as log:
        log.append([7])
    assert read_log(path).data.tolist() == [[7]]


def test_testlog_write_round_trip(tmp_path):
    log = TestLog(["x", "u"], [[0.1, 1], [0.2, -1]], {"dt": 0.5, "states": ["x"]})
    back = read_log(log.write(tmp_path / "a.csv"))
    np.testing.assert_array_equal(back.data, log.data)
    assert back.meta == log.meta
    with pytest.raises(FileExistsError):
        log.write(tmp_path / "a.csv")
    assert log.select(["u", "x"]).tolist() == [[1, 0.1], [-1, 0.2]]


@pytest.mark.parametrize(
    "text, match",
    [
        ("# deadbeat-log/2\nx\n1\n", r"line 1: expected the format 'deadbeat-log/1'"),
        ("# deadbeat-log/1\n# dt 0.1\nx\n1\n", r"line 2: expected a metadata line"),
        ("# deadbeat-log/1\n# dt: [0.1\nx\n1\n", r"line 2: field 'dt': expected a JSON value"),
        ("# deadbeat-log/1\n# dt: -1\nx\n1\n", r"field 'dt': expected a positive number"),
        ("# deadbeat-log/1\n# inputs: \"u\"x\nx\n", r"field 'inputs': expected a JSON value"),
        ("# deadbeat-log/1\n# inputs: [\"v\"]\nx,u\n1,2\n", r"field 'inputs': no column named v"),
        ("# deadbeat-log/1\n# states: [1]\nx,u\n1,2\n", r"field 'states': expected a non-empty"),
        ("# deadbeat-log/1\n", r"expected a header row"),
        ("x,,u\n1,2,3\n", r"header row has an empty column name"),
        ("x,x\n1,2\n", r"column names must be distinct"),
        ("x,u\n1,2\n3\n5,6\n", r"data row 1 \(line 3\): expected 2 fields \(x, u\), got 1"),
        ("x,u\n1,2\n3,abc\n", r"data row 1 \(line 3\), column 'u': expected a number, got 'abc'"),
    ],
)
def test_bad_files_name_file_row_and_field(tmp_path, text, match):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(IdentificationError, match=match) as info:
        read_log(path)
    assert str(path) in str(info.value)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(IdentificationError, match=r"nope\.csv: cannot read the log"):
        read_log(tmp_path / "nope.csv")


def test_writer_rejects_bad_rows_names_and_keys(tmp_path):
    with pytest.raises(IdentificationError, match="expected 2 values"):
        with LogWriter(tmp_path / "a.csv", ["x", "u"], {}) as log:
            log.append([1.0])
    with pytest.raises(IdentificationError, match="expected numbers"):
        with LogWriter(tmp_path / "b.csv", ["x", "u"], {}) as log:
            log.append([1.0, "fast"])
    with pytest.raises(IdentificationError, match="column name 'a,b'"):
        LogWriter(tmp_path / "c.csv", ["a,b"], {})
    with pytest.raises(IdentificationError, match="metadata key 'bad key'"):
        LogWriter(tmp_path / "d.csv", ["x"], {"bad key": 1})
    with pytest.raises(IdentificationError, match="field 'positions': no column named y"):
        LogWriter(tmp_path / "e.csv", ["x"], {"positions": ["y"]})
    with pytest.raises(RuntimeError, match="not open"):
        LogWriter(tmp_path / "f.csv", ["x"], {}).append([1])


def test_testlog_checks_shape_and_columns():
    with pytest.raises(IdentificationError, match=r"data must have 2 column\(s\)"):
        TestLog(["x", "u"], [[1, 2, 3]])
    log = TestLog(["x", "u"], [[1, 2]], source="r.csv")
    with pytest.raises(IdentificationError, match=r"r\.csv: no column named 'y' \(columns: x, u\)"):
        log.column("y")
    with pytest.raises(ValueError):
        log.data[0, 0] = 5  # read-only
