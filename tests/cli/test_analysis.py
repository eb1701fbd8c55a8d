"""``deadbeat saturate``, ``robustness`` and ``limit-cycle``: the command-line contract."""

from __future__ import annotations

import json
import re

import pytest
from typer.testing import CliRunner

import deadbeat.synthesis
from deadbeat.cli import app

runner = CliRunner()
X0 = "--x0=-30,-10,0,0"


def run(*args):
    return runner.invoke(app, list(args))


def run_json(*args):
    res = run(*args, "--json")
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def test_saturate_json_keys_and_paper_values():
    d = run_json("saturate", "experiment", X0, "--umax", "150000")
    for key in ("settled_step", "limit_cycle", "period_samples", "period_s", "amplitude",
                "peak_command", "statuses"):
        assert key in d
    assert d["limit_cycle"] is True and d["settled_step"] is None
    assert 29 <= d["period_samples"] <= 33
    assert d["period_s"] == pytest.approx(d["period_samples"] * 0.005)
    assert len(d["amplitude"]) == 4 and len(d["statuses"]) == 1000
    d = run_json("saturate", "experiment", X0, "--umax", "240000", "--steps", "50")
    assert d["settled_step"] <= 6 and d["limit_cycle"] is False
    assert d["peak_command"] == pytest.approx(240_979, rel=1e-3)
    assert len(d["statuses"]) == 50


def test_saturate_tol_and_plant(tmp_path):
    from deadbeat.models import load_model

    m = load_model("experiment")
    plant = m.replace(B=m.B * 1.02)
    path = tmp_path / "plant.json"
    plant.save(path)
    loose = run_json("saturate", "experiment", X0, "--umax", "1e9", "--plant", str(path),
                     "--tol", "1")
    tight = run_json("saturate", "experiment", X0, "--umax", "1e9", "--plant", str(path),
                     "--tol", "1e-6")
    assert tight["settled_step"] > loose["settled_step"]
    assert loose["tol"] == 1.0


def test_saturate_summary_is_readable():
    res = run("saturate", "experiment", X0, "--umax", "150000")
    assert res.exit_code == 0
    assert "limit cycle: period" in res.stdout
    res = run("saturate", "experiment", X0, "--umax", "184000")
    assert "settled at step" in res.stdout


def test_certify_never_contradicts_the_run():
    d = run_json("saturate", "experiment", X0, "--umax", "150000", "--certify")
    assert d["limit_cycle"] and not d["certified"]
    assert 0 < d["certified_alpha"] < 150_000 / 183_929  # below the simulated onset scale
    d = run_json("saturate", "experiment", "--x0=-3,-1,0,0", "--umax", "150000", "--certify")
    assert d["settled_step"] is not None and d["certified"]


def test_limit_defaults_to_the_model_record():
    d = run_json("saturate", "experiment", X0, "--steps", "200")
    assert d["umax"] == [1300.0]  # the rig's DAC limit (meta dac_limit)
    d = run_json("saturate", "two-link-belt", "--x0=0.01,0,0,0,0,0,0,0", "--steps", "200")
    assert d["umax"] == [20.0, 16.0]


def test_find_onset():
    d = run_json("saturate", "experiment", X0, "--find-onset")
    assert 183_550 < d["onset"] < 184_000
    assert d["lower"] < d["onset"] < d["upper"]


def test_robustness_keys():
    d = run_json("robustness", "experiment", X0, "--perturb", "0.01", "--draws", "20",
                 "--seed", "3")
    assert set(d) >= {"extra_steps", "failed_fraction"}
    again = run_json("robustness", "experiment", X0, "--perturb", "0.01", "--draws", "20",
                     "--seed", "3")
    assert again == d
    assert 0.0 <= d["failed_fraction"] <= 1.0
    assert len(d["extra_steps"]) == round(20 * (1 - d["failed_fraction"]))
    p = run_json("robustness", "experiment", X0, "--perturb", "0.01", "--draws", "20",
                 "--seed", "3", "--design", "perturbed")
    assert p["design"] == "perturbed" and p["extra_steps"] != d["extra_steps"]


def test_limit_cycle_keys_and_match():
    d = run_json("limit-cycle", "experiment", "--umax", "150000", X0)
    cands = d["candidates"]
    assert len(cands) == 2
    for c in cands:
        assert set(c) >= {"omega_N", "omega", "period_s", "DF", "amplitude_ratio", "stable"}
    assert cands[0]["omega"] == pytest.approx(40.4, rel=0.01) and cands[0]["stable"]
    assert cands[1]["omega"] == pytest.approx(307, rel=0.01) and not cands[1]["stable"]
    assert d["simulation"]["matches"] == 0
    res = run("limit-cycle", "experiment")
    assert res.exit_code == 0 and "stable (Loeb)" in res.stdout


# ------------------------------------------------------------------ saturating controller wiring
class FakeSaturating:
    calls: list = []

    def __init__(self, model, *, umax, mode, terminal_horizon):
        FakeSaturating.calls.append((model.name, umax, mode, terminal_horizon))
        from deadbeat.synthesis import LinearFeedback, deadbeat_gain

        self._inner = LinearFeedback(deadbeat_gain(model.A, model.B).G, umax=umax)
        self.umax = self._inner.umax
        self.status = "ok"

    def reset(self):
        self.status = "ok"

    def make_step(self, e):
        self.status = "fake"
        return self._inner.make_step(e)


def test_saturating_controller_is_built_as_agreed(monkeypatch):
    FakeSaturating.calls.clear()
    monkeypatch.setattr(deadbeat.synthesis, "SaturatingController", FakeSaturating,
                        raising=False)
    d = run_json("saturate", "experiment", X0, "--umax", "150000", "--controller",
                 "saturating", "--mode", "time-optimal", "--terminal-horizon", "13",
                 "--steps", "100")
    assert FakeSaturating.calls == [("experiment", 150000.0, "time-optimal", 13)]
    assert d["statuses"] == ["fake"] * 100 and d["controller"] == "saturating"


def test_saturating_controller_missing_is_a_clear_failure(monkeypatch):
    monkeypatch.delattr(deadbeat.synthesis, "SaturatingController", raising=False)
    res = run("saturate", "experiment", X0, "--umax", "1000", "--controller", "saturating")
    assert res.exit_code == 1
    assert "needs deadbeat.synthesis.SaturatingController" in res.stderr


def test_saturating_onset_uses_bisection(monkeypatch):
    monkeypatch.setattr(deadbeat.synthesis, "SaturatingController", FakeSaturating,
                        raising=False)
    d = run_json("saturate", "experiment", X0, "--find-onset", "--controller", "saturating",
                 "--steps", "300", "--rtol", "1e-3")
    # The fake is the saturated deadbeat loop, so its onset is the deadbeat one.
    assert 183_550 < d["onset"] < 184_000


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    ("args", "match"),
    [
        (("saturate", "experiment", "--x0=-30,-10,0", "--umax", "5"), "--x0 must have 4 numbers"),
        (("saturate", "flexible-arm", "--x0=0.1,0,0,0"), "--umax is required: model"),
        (("saturate", "experiment", X0, "--umax", "-3"), "--umax must be positive"),
        (("saturate", "experiment", X0, "--umax", "5", "--controller", "pid"),
         "--controller must be one of deadbeat, saturating"),
        (("saturate", "experiment", X0, "--umax", "5", "--mode", "fast"),
         "--mode must be one of robust, time-optimal"),
        (("saturate", "experiment", X0, "--umax", "5", "--steps", "0"),
         "--steps must be at least 1"),
        (("saturate", "experiment", X0, "--find-onset", "--rtol", "2"),
         r"--rtol must be in \(0, 1\)"),
        (("saturate", "nosuchmodel", X0, "--umax", "5"), "no model file or built-in model"),
        (("robustness", "experiment", X0, "--perturb", "2", "--draws", "3"),
         r"--perturb must be in \[0, 1\)"),
        (("robustness", "experiment", X0, "--perturb", "0.1", "--draws", "0"),
         "--draws must be at least 1"),
        (("robustness", "experiment", X0, "--perturb", "0.1", "--draws", "3", "--design", "x"),
         "--design must be one of nominal, perturbed"),
        (("robustness", "experiment", X0, "--perturb", "0.1", "--draws", "3", "--tol", "-1"),
         "--tol must be a positive number"),
        (("limit-cycle", "experiment", "--umax", "5"), "--umax and --x0 go together"),
        (("saturate", "experiment", X0, "--umax", "5", "--certify", "--controller",
          "saturating"), "--certify applies to --controller deadbeat"),
        (("limit-cycle", "experiment", "--channel", "3"), "--channel must be an input index"),
    ],
)
def test_bad_input_exits_2_with_one_sentence(args, match):
    res = run(*args)
    assert res.exit_code == 2, res.output
    assert res.stderr.startswith("error: ")
    assert re.search(match, res.stderr), res.stderr


@pytest.mark.parametrize("extra", [("--umax", "5"), ("--certify",)])
def test_find_onset_refuses_options_it_would_ignore(extra):
    res = run("saturate", "experiment", X0, "--find-onset", *extra)
    assert res.exit_code == 2, res.output
    assert "--find-onset searches the level itself" in res.stderr

def test_plant_with_other_shape_is_bad_input(tmp_path):
    from deadbeat.models import DiscreteModel

    path = tmp_path / "small.json"
    DiscreteModel([[1.0]], [[1.0]], 0.005).save(path)
    res = run("saturate", "experiment", X0, "--umax", "5", "--plant", str(path))
    assert res.exit_code == 2 and "plant must have 4 states" in res.stderr


# ------------------------------------------------------------------ renamed options
def test_old_option_names_still_work_hidden_and_name_the_new_one():
    new = run("saturate", "experiment", X0, "--umax", "150000", "--json")
    old = run("saturate", "experiment", X0, "--limit", "150000", "--json")
    assert new.exit_code == old.exit_code == 0, old.output
    assert json.loads(old.stdout) == json.loads(new.stdout)
    assert "--limit is now --umax" in old.stderr and "--limit" not in new.stderr
    both = run("saturate", "experiment", X0, "--umax", "1", "--limit", "1")
    assert both.exit_code == 2 and "give --umax only" in both.stderr
    helptext = run("saturate", "--help").output
    assert "--umax" in helptext and "--limit" not in helptext
    assert "--terminal-horizon" in helptext and "--horizon " not in helptext
    old = run("saturate", "experiment", "--x0=-3000,-1000,0,0", "--umax", "1300",
              "--controller", "saturating", "--horizon", "13", "--steps", "50", "--json")
    assert old.exit_code == 0 and "--horizon is now --terminal-horizon" in old.stderr
