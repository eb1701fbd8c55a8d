import json

import numpy as np
import pytest

from deadbeat.errors import ModelError, ModelFileError
from deadbeat.models import ContinuousModel, DiscreteModel, load_model


def test_discretize_double_integrator_exact():
    d = ContinuousModel([[0, 1], [0, 0]], [[0], [1]]).discretize(0.2)
    np.testing.assert_allclose(d.A, [[1, 0.2], [0, 1]], rtol=0, atol=1e-15)
    np.testing.assert_allclose(d.B.ravel(), [0.02, 0.2], rtol=1e-14)


def test_discretize_oscillator_matches_closed_form():
    w, dt = 3.0, 0.1
    d = ContinuousModel([[0, 1], [-w**2, 0]], [[0], [1]]).discretize(dt)
    c, s = np.cos(w * dt), np.sin(w * dt)
    np.testing.assert_allclose(d.A, [[c, s / w], [-w * s, c]], rtol=1e-13)
    np.testing.assert_allclose(d.B.ravel(), [(1 - c) / w**2, s / w], rtol=1e-13)


def test_json_round_trip(tmp_path):
    m = load_model("experiment")
    path = m.save(tmp_path / "m.json")
    back = DiscreteModel.load(path)
    np.testing.assert_array_equal(back.A, m.A)
    np.testing.assert_array_equal(back.B, m.B)
    assert back.dt == m.dt and back.states == m.states and back.name == "experiment"
    with pytest.raises(FileExistsError, match="--force"):
        m.save(path)
    m.save(path, force=True)


def test_experiment_eigenvalues_match_errata():
    ev = load_model("experiment").eigenvalues()
    pair = ev[np.argmax(ev.imag)]
    np.testing.assert_allclose([pair.real, pair.imag], [0.904, 0.268], atol=5e-4)
    real = np.sort(ev[np.abs(ev.imag) < 1e-12].real)
    np.testing.assert_allclose(real, [0.967, 1.018], atol=5e-4)


def test_simulate_and_to_control_agree():
    m = load_model("experiment")
    U = np.linspace(-1, 1, 7).reshape(-1, 1)
    X = m.simulate([1, 2, 3, 4], U)
    import control

    resp = control.forced_response(m.to_control(), T=np.arange(8) * m.dt,
                                   U=np.r_[U.ravel(), 0.0], X0=[1, 2, 3, 4])
    np.testing.assert_allclose(resp.states.T, X, rtol=1e-12)


@pytest.mark.parametrize(
    "data, field",
    [
        ({"format": "other"}, "format"),
        ({"format": "deadbeat.discrete-model/1", "B": [[1]], "dt": 1}, "A"),
        ({"format": "deadbeat.discrete-model/1", "A": [[1, 0]], "B": [[1]], "dt": 1}, "A"),
        ({"format": "deadbeat.discrete-model/1", "A": [[1]], "B": [[1], [2]], "dt": 1}, "B"),
        ({"format": "deadbeat.discrete-model/1", "A": [[1]], "B": [[1]], "dt": -1}, "dt"),
        ({"format": "deadbeat.discrete-model/1", "A": [[float("nan")]], "B": [[1]], "dt": 1}, "A"),
    ],
)
def test_bad_model_files_name_file_and_field(tmp_path, data, field):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ModelFileError, match=rf"bad\.json, field '{field}'") as info:
        DiscreteModel.load(path)
    assert info.value.field == field


_GOOD = {"format": "deadbeat.discrete-model/1", "A": [[1, 0], [0, 1]], "B": [[1], [1]], "dt": 1}


@pytest.mark.parametrize(
    "change, field, message",
    [
        ({"A": [[1, 2], [3]]}, "A", "a matrix of numbers"),
        ({"B": [["a"], [1]]}, "B", "a matrix of numbers"),
        ({"meta": 5}, "meta", "expected a JSON object"),
        ({"states": 5}, "states", "expected a list of names"),
        ({"inputs": [1]}, "inputs", "expected a list of names"),
    ],
)
def test_malformed_fields_are_model_file_errors(tmp_path, change, field, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({**_GOOD, **change}))
    with pytest.raises(ModelFileError, match=rf"bad\.json, field '{field}': .*{message}"):
        DiscreteModel.load(path)

def test_not_json_and_unknown_name(tmp_path):
    path = tmp_path / "x.json"
    path.write_text("{nope")
    with pytest.raises(ModelFileError, match="not valid JSON"):
        DiscreteModel.load(path)
    with pytest.raises(ModelFileError, match="built-in: .*experiment"):
        load_model("no-such-model")


def test_dt_on_discrete_model_is_refused():
    with pytest.raises(ModelFileError, match="needs an energy model"):
        load_model("experiment", dt=0.01)


def test_shapes_validated():
    with pytest.raises(ModelError, match="B must have 2 rows, got 3"):
        DiscreteModel(np.eye(2), np.ones((3, 1)), 0.1)


def test_recorded_limits():
    assert load_model("experiment").recorded_limits().tolist() == [1300.0]
    assert load_model("belt-drive").recorded_limits().tolist() == [20.0]
    assert load_model("two-link-belt").recorded_limits().tolist() == [20.0, 16.0]
    plain = DiscreteModel(np.eye(2), np.ones((2, 2)), 0.1)
    assert plain.recorded_limits() is None
    assert plain.replace(meta={"umax": 3}).recorded_limits().tolist() == [3.0, 3.0]
    for bad in ("fast", [1, 2, 3], -1, [1, float("inf")]):
        with pytest.raises(ModelError,
                           match=r"meta\['umax'\] must be positive and finite, one number or 2"):
            plain.replace(meta={"umax": bad}).recorded_limits()
