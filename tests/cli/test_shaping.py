"""``deadbeat shaper`` against the command-line contract."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from deadbeat.cli import app
from deadbeat.models import load_model
from deadbeat.synthesis import input_shaper

runner = CliRunner()


def run(*args: str):
    return runner.invoke(app, list(args))


@pytest.mark.parametrize("kind", ["zv", "zvd", "ei"])
def test_shaper_json(kind):
    res = run("shaper", "experiment", "--type", kind, "--json")
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert {"times", "amplitudes", "modes", "duration", "insensitivity_5pct"} <= set(data)
    ref = input_shaper(load_model("experiment"), kind=kind)
    np.testing.assert_allclose(data["times"], ref.times, rtol=1e-12)
    np.testing.assert_allclose(data["amplitudes"], ref.amplitudes, rtol=1e-12)
    assert sum(data["amplitudes"]) == pytest.approx(1)
    assert data["modes"][0]["period"] == pytest.approx(0.109, abs=5e-4)
    lo, hi = data["insensitivity_5pct"]
    assert lo < 1 < hi


def test_shaper_sensitivity_curve():
    res = run("shaper", "experiment", "--type", "zv", "--curve", "--json")
    curve = json.loads(res.stdout)["sensitivity"]
    ref = input_shaper(load_model("experiment"), kind="zv")
    np.testing.assert_allclose(curve["vibration"],
                               ref.residual_vibration(np.array(curve["ratios"])
                                                      * ref.modes[0].frequency), rtol=1e-12)
    assert min(curve["vibration"]) < 1e-9  # zero at the design frequency (ratio 1)
    assert "residual vibration" in run("shaper", "experiment", "--curve").stdout


def test_shaper_summary_and_move():
    res = run("shaper", "belt-drive", "--type", "zvd", "--x0", "-1,0,-0.5,0")
    assert res.exit_code == 0, res.output
    assert "ZVD shaper for belt-drive" in res.stdout
    assert "shaped move: settles at step" in res.stdout
    res = run("shaper", "belt-drive", "--x0", "-1,0,-0.5,0", "--umax", "10", "--json")
    move = json.loads(res.stdout)["move"]
    assert move["peak_command"] <= 10 and move["settled_step"] is not None


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["experiment", "--type", "zvx"], "--type must be one of zv, zvd, ei, got 'zvx'"),
        (["experiment", "--x0", "1,2"], "--x0 must have 4 numbers"),
        (["experiment", "--x0", "1,2,3,4", "--umax", "-3"], "--umax must be positive"),
        (["no-such-model"], "no model file or built-in model named 'no-such-model'"),
        (["experiment", "--type", "ei", "--tolerance", "2"], r"tolerance must be in \(0, 1\)"),
    ],
)
def test_shaper_bad_input(args, match):
    res = run("shaper", *args)
    assert res.exit_code == 2
    assert re.search(match, " ".join(res.output.split()))


def test_shaper_umax_without_x0_exits_2():
    res = run("shaper", "experiment", "--umax", "1300")
    assert res.exit_code == 2
    assert "--umax is the command limit of the shaped move: it needs --x0" in res.stderr
