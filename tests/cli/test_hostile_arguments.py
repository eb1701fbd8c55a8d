"""Hostile command-line arguments: a documented maximum checked before work starts, strict
number lists, non-finite options refused, and output places that cannot be written."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from deadbeat._cli.common import BadInput, parse_vector
from deadbeat._files import write_atomic
from deadbeat.analysis import (
    MAX_DRAWS,
    MAX_STEPS,
    robustness_study,
    saturated_deadbeat,
    simulate_closed_loop,
)
from deadbeat.cli import app
from deadbeat.errors import ModelError, OutputPathError, RigError
from deadbeat.hardware import MAX_RUN_SAMPLES, SampleLoop, SimRig
from deadbeat.models import DiscreteModel, LogWriter, load_model
from deadbeat.synthesis import LinearFeedback, deadbeat_gain

runner = CliRunner()
X0 = "--x0=-30,-10,0,0"


def run(*args: str):
    return runner.invoke(app, [str(a) for a in args])


def bad(*args: str, match: str):
    res = run(*args)
    assert res.exit_code == 2, (res.exit_code, res.output)
    assert match in res.stderr, res.stderr
    assert "Traceback" not in res.output and res.stderr.count("\n") == 1
    return res.stderr


# ------------------------------------------------------------- upper bounds
@pytest.mark.parametrize(
    ("args", "match"),
    [
        (("saturate", "experiment", X0, "--umax", "5", "--steps", "1000000000"),
         f"--steps must be at most {MAX_STEPS}"),
        (("robustness", "experiment", X0, "--perturb", "0.1", "--draws", "10000000"),
         f"--draws must be at most {MAX_DRAWS}"),
        (("robustness", "experiment", X0, "--perturb", "0.1", "--draws", "100000",
          "--steps", "10000"), "MAX_STUDY_STEPS"),
        (("robustness", "experiment", X0, "--perturb", "0.1", "--draws", "3", "--seed", "-1"),
         "--seed must be 0 or more"),
        (("sequence", "experiment", X0, "--method", "min-norm", "--steps", "1000000000"),
         "--steps must be at most 10000"),
        (("sequence", "experiment", X0, "--method", "min-time", "--max-horizon", "100000000"),
         "--max-horizon must be at most 10000"),
        (("sweep", "dt", "flexible-arm", "--x0=1,0,0,0", "--from", "0.01", "--to", "0.1",
          "--count", "1000000"), "--count must be at most 1000"),
        (("saturate", "experiment", X0, "--controller", "saturating", "--umax", "1e5",
          "--terminal-horizon", "100000000"), "--terminal-horizon must be at most 10000"),
        (("rig", "move", "--target", "3000,1000", "--duration", "1e9"),
         f"a run takes at most {MAX_RUN_SAMPLES} samples"),
        (("rig", "session", "-o", "never", "--duration", "1e9"),
         f"a run takes at most {MAX_RUN_SAMPLES} samples"),
        (("rig", "move", "--target", "3000,1000", "--timeout", "1e6"),
         "--timeout must be at most 10"),
        (("rig", "move", "--target", "3000,1000", "--retries", "100000000"),
         "--retries must be at most 100"),
    ],
)
def test_arguments_past_their_documented_maximum_exit_2_before_work_starts(args, match):
    bad(*args, match=match)


def test_test_run_past_its_maximum_writes_nothing(tmp_path):
    log = tmp_path / "run.csv"
    bad("rig", "test-run", "-o", log, "--samples", "1000000000",
        match=f"--samples must be at most {MAX_RUN_SAMPLES}")
    bad("rig", "test-run", "-o", log, "--premove-time", "1e9",
        match=f"a run takes at most {MAX_RUN_SAMPLES} samples")
    assert not log.exists()


def test_a_trajectory_too_big_for_memory_is_refused_with_an_estimate(tmp_path):
    n = 200
    A = np.eye(n, k=-1)  # a shift chain: controllable from the first state, index n
    B = np.zeros((n, 1))
    B[0, 0] = 1.0
    path = tmp_path / "chain.json"
    DiscreteModel(A, B, 0.01).save(path)
    x0 = ",".join(["1"] + ["0"] * (n - 1))
    err = bad("saturate", path, f"--x0={x0}", "--umax", "1", "--steps", str(MAX_STEPS),
              match="GiB for the trajectories")
    assert "ask for at most" in err


# ------------------------------------------------------------- the same bounds in the library
def test_the_library_functions_hold_the_same_bounds():
    m = load_model("experiment")
    G = deadbeat_gain(m.A, m.B).G
    with pytest.raises(ModelError, match=f"at most {MAX_STEPS}"):
        saturated_deadbeat(m, G, [-30, -10, 0, 0], umax=5.0, steps=MAX_STEPS + 1)
    with pytest.raises(ModelError, match=f"at most {MAX_STEPS}"):
        simulate_closed_loop(m, LinearFeedback(G, umax=5.0), [-30, -10, 0, 0],
                             steps=10**9)
    with pytest.raises(ModelError, match=f"at most {MAX_DRAWS}"):
        robustness_study(m, G, [-30, -10, 0, 0], perturb=0.1, draws=10**7)
    with pytest.raises(ModelError, match="MAX_STUDY_STEPS"):
        robustness_study(m, G, [-30, -10, 0, 0], perturb=0.1, draws=MAX_DRAWS, steps=10_000)
    rig = SimRig()
    before = rig.read().copy()
    with pytest.raises(RigError, match=f"at most {MAX_RUN_SAMPLES} samples"):
        SampleLoop(rig).run(lambda k, x: [100], steps=10**9)
    assert np.array_equal(rig.read(), before)  # nothing moved


# ------------------------------------------------------------- number lists
@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=1, max_size=8))
def test_number_lists_read_back_exactly(values):
    text = ",".join(repr(v) for v in values)
    assert parse_vector(text, "--x0").tolist() == values


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(-10**6, 10**6), min_size=1, max_size=8), st.data())
def test_empty_fields_and_underscores_are_refused_naming_the_field(values, data):
    fields = [str(v) for v in values]
    where = data.draw(st.integers(0, len(fields)))
    kind = data.draw(st.sampled_from(["empty", "underscore", "blank", "inf", "nan", "hex"]))
    if kind == "empty":
        fields.insert(where, "")
    elif kind == "blank":
        fields.insert(where, "   ")
    else:
        fields.insert(where, {"underscore": "1_000", "inf": "inf", "nan": "nan",
                              "hex": "0x10"}[kind])
    text = ",".join(fields)
    with pytest.raises(BadInput, match=rf"--x0 must be comma-separated numbers: field "
                                       rf"{where + 1} of"):
        parse_vector(text, "--x0")


@pytest.mark.parametrize("x0", ["-30,,-10,0,0", "-30,-10,0,0,", "-30,1_000,0,0", "-30,-10,0,nan"])
def test_x0_with_empty_fields_or_underscores_exits_2(x0):
    bad("saturate", "experiment", f"--x0={x0}", "--umax", "5",
        match="--x0 must be comma-separated numbers: field")


@pytest.mark.parametrize(
    ("args", "flag"),
    [
        (("saturate", "experiment", X0, "--umax", "nan"), "--umax"),
        (("saturate", "experiment", X0, "--umax", "5", "--tol", "inf"), "--tol"),
        (("rig", "move", "--target", "3000,1000", "--duration", "inf"), "--duration"),
        (("rig", "move", "--target", "3000,1000", "--travel", "inf"), "--travel"),
        (("derive", "belt-drive", "--dt", "nan"), "--dt"),
    ],
)
def test_non_finite_float_options_exit_2(args, flag):
    bad(*args, match=f"{flag} must be a finite number")


# ------------------------------------------------------------- output places
def _unwritable() -> list[Path]:
    places = []
    for root in ("/proc", "/sys"):
        probe = Path(root) / f"deadbeat-probe-{os.getpid()}"
        try:
            probe.write_text("x")
        except OSError:
            places.append(Path(root))
        else:  # pragma: no cover - a writable /proc or /sys: nothing to test there
            probe.unlink()
    return places


UNWRITABLE = _unwritable()


@pytest.mark.skipif(not UNWRITABLE, reason="no unwritable virtual file system here")
@pytest.mark.parametrize("root", UNWRITABLE, ids=str)
@pytest.mark.parametrize(
    "command",
    [
        lambda out: ("derive", "belt-drive", "-o", out),
        lambda out: ("derive", "belt-drive", "-o", Path(out).parent / "sub" / "model.json"),
        lambda out: ("rig", "test-run", "-o", Path(out).with_suffix(".csv")),
    ],
    ids=["derive", "derive-subfolder", "test-run"],
)
def test_an_output_place_that_cannot_be_written_is_exit_2_naming_the_target(root, command):
    target = root / f"deadbeat-{os.getpid()}.json"
    args = command(str(target))
    res = run(*args)
    assert res.exit_code == 2, res.output
    named = str(args[args.index("-o") + 1])
    assert f"cannot write {named}" in res.stderr and ".tmp" not in res.stderr


@pytest.mark.skipif(not UNWRITABLE, reason="no unwritable virtual file system here")
def test_the_library_raises_output_path_error_and_leaves_nothing(tmp_path):
    for root in UNWRITABLE:
        target = root / "model.json"
        with pytest.raises(OutputPathError, match=f"cannot write {target}") as info:
            write_atomic(target, "{}")
        assert isinstance(info.value, OSError) and isinstance(info.value, ValueError)
        with pytest.raises(OutputPathError, match=f"cannot write {root / 'run.csv'}"):
            LogWriter(root / "run.csv", ["x"]).open()
        assert not list(root.glob(".model.json.*"))


def test_a_folder_in_the_way_is_exit_2_and_nothing_is_overwritten(tmp_path):
    folder = tmp_path / "model.json"
    folder.mkdir()
    res = run("derive", "belt-drive", "-o", folder, "--force")
    assert res.exit_code == 2 and f"cannot write {folder}: it is a folder" in res.stderr
    kept = tmp_path / "kept.json"
    kept.write_text("mine")
    res = run("derive", "belt-drive", "-o", kept)
    assert res.exit_code == 2 and "pass --force" in res.stderr
    assert kept.read_text() == "mine"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_hostile_model_files_exit_2_naming_the_file(tmp_path):
    path = tmp_path / "m.json"
    data = {"format": "deadbeat.discrete-model/1", "A": [[1, 0], [0, 1]], "B": [[1], [1]],
            "dt": True}
    path.write_text(json.dumps(data))
    bad("gains", path, match=f"{path}, field 'dt'")
    path.write_text(json.dumps({**data, "dt": 0.1, "A": [[1, "0"], [0, 1]]}))
    bad("gains", path, match=f"{path}, field 'A'")
    deep = "[" * 200 + "]" * 200
    path.write_text(json.dumps({**data, "dt": 0.1})[:-1] + f', "meta": {{"x": {deep}}}}}')
    bad("gains", path, match="nested deeper")
    path.write_bytes(b"\xff" + json.dumps({**data, "dt": 0.1}).encode())
    bad("gains", path, match=f"{path}: not a UTF-8 text model file (byte 0xff at offset 0")
    toml = tmp_path / "m.toml"
    toml.write_text('name = "s"\ncoordinates = ["x"]\ninputs = ["F"]\n[energy]\n'
                    'kinetic = "1/2*x_dot**2*sqrt(-1)"\n[forces]\nx = "F"\n')
    bad("derive", toml, "--dt", "0.1",
        match=f"{toml}, field 'energy.kinetic': 'sqrt(-1)' is not a finite real number")
