"""The rig's nonlinearities, identified by the dedicated test run, and the moves that use them.

The simulated rig's configuration is read here only to check the estimates (the
controller never reads it): Coulomb friction, breakaway and backlash on the default rig
and on rigs with other friction and backlash, each within what the test run can resolve.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from deadbeat.errors import IdentificationError
from deadbeat.hardware import (
    SimRig,
    identify_rig,
    identify_rig_nonlinearities,
    linear_bound_steps,
    load_simrig_config,
    move,
    nonlinearity_test_run,
    oscillation_period,
)
from deadbeat.models import ContinuousModel, TestLog, read_log
from deadbeat.synthesis import FrictionBacklashController, min_time_sequence

CFG = load_simrig_config()
#: Coulomb friction is read from the regression to a few percent of the level (the fit's
#: jackknife standard error is ~3 %; the direction's residual mean adds a little).
COULOMB_RTOL = 0.08
#: The coast's travel to the impact is the gap to a count or two (the impact's sample, the
#: mesh's compression); averaged over the coasts.
BACKLASH_RTOL = 0.05


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("nl") / "nl.csv"
    with SimRig() as rig:
        run = nonlinearity_test_run(rig, path)
        assert rig.command.tolist() == [0]
    return run, identify_rig_nonlinearities(path)


def test_the_test_run_logs_what_identify_reads_and_its_segments(default_run):
    run, _ = default_run
    log = read_log(run.path)
    assert log.meta["procedure"] == "nonlinearity-test-run" and log.meta["inputs"] == ["dac"]
    assert np.abs(log.column("dac")).max() <= log.meta["umax"]  # the drive got what is logged
    kinds = [s["kind"] for s in run.segments]
    assert kinds[:2] == ["ramp", "sine"]
    assert kinds.count("coast") == 5 and kinds.count("hold") == 5
    assert {s["direction"] for s in run.segments if s["kind"] == "coast"} == {-1, 1}
    side = json.loads(run.path.with_name(run.path.name + ".segments.json").read_text())
    assert [s["kind"] for s in side] == kinds
    assert run.rows == log.rows < 3000  # a short test: under 15 s at 5 ms


def test_friction_backlash_and_model_of_the_default_rig(default_run):
    _, res = default_run
    nl = res.nonlinearities
    for level in nl.coulomb:
        assert level == pytest.approx(CFG.kinetic_friction_counts, rel=COULOMB_RTOL)
    assert nl.backlash == pytest.approx(CFG.backlash_counts, rel=BACKLASH_RTOL)
    assert len(res.flights) >= 3
    # the breakaway level: at least the Coulomb level, and the command at which the motion
    # persisted, so not far above the rig's (350): one ramp step per sample of detection
    for level, coulomb in zip(nl.static, nl.coulomb, strict=True):
        assert coulomb <= level <= CFG.static_friction_counts + 60
    for key in ("coulomb", "static", "backlash"):
        assert key in nl.uncertainty
    assert all(0 < e < 0.1 * c for e, c in zip(nl.uncertainty["coulomb"], nl.coulomb,
                                                  strict=True))
    # the linear model: a rigid body (eigenvalue 1 exactly) and the belt mode of the rig
    m = res.model
    assert np.min(np.abs(m.eigenvalues() - 1.0)) < 1e-9
    Ac, _ = CFG.linear_model()
    period = CFG.belt_mode()[0]
    assert oscillation_period(m) == pytest.approx(period, rel=0.05)
    assert m.meta["rig_nonlinearities"]["backlash"] == nl.backlash
    assert m.recorded_limits().tolist() == [1300.0]
    FrictionBacklashController(m)  # the controller builds from the file alone


@pytest.mark.parametrize("name, changes", [
    ("friction -30%", {"kinetic_friction_counts": 224.0, "static_friction_counts": 245.0}),
    ("friction +30%", {"kinetic_friction_counts": 416.0, "static_friction_counts": 455.0}),
    ("backlash 1 deg", {"backlash_deg": 1.0}),
])
def test_other_rigs_are_measured_as_they_are(tmp_path, name, changes):
    cfg = replace(CFG, **changes)
    with SimRig(cfg) as rig:
        nonlinearity_test_run(rig, tmp_path / "nl.csv")
    nl = identify_rig_nonlinearities(tmp_path / "nl.csv").nonlinearities
    for level in nl.coulomb:
        assert level == pytest.approx(cfg.kinetic_friction_counts, rel=COULOMB_RTOL)
    assert nl.backlash == pytest.approx(cfg.backlash_counts, rel=BACKLASH_RTOL)


def test_a_log_without_its_segments_is_named(default_run, tmp_path):
    run, _ = default_run
    bare = tmp_path / "bare.csv"
    bare.write_bytes(run.path.read_bytes())
    with pytest.raises(IdentificationError, match=r"bare\.csv: no segment list beside it"):
        identify_rig_nonlinearities(bare)
    side = bare.with_name("bare.csv.segments.json")
    side.write_text("{}")
    with pytest.raises(IdentificationError, match="expected a list of segments"):
        identify_rig_nonlinearities(bare)


def test_identify_rig_writes_the_model_and_refuses_to_overwrite(tmp_path):
    out = tmp_path / "rig.json"
    with SimRig() as rig:
        identify_rig(rig, out)
        assert out.is_file() and (tmp_path / "rig.test.csv").is_file()
        with pytest.raises(FileExistsError, match="exists"):
            identify_rig(rig, out)


@pytest.mark.parametrize("target", [(3000, 1000), (9000, 3000), (300, 100), (-1500, -500)])
def test_the_bound_is_the_rigs_own_linear_minimum_time(target):
    # the exact structured search against the LP (min_time_sequence), on the rig's own model
    with SimRig() as rig:
        bound, source = linear_bound_steps(rig, None, target, 1300.0)
    Ac, Bc = CFG.linear_model()
    dm = ContinuousModel(Ac, Bc).discretize(CFG.dt)
    s = CFG.encoder_sign * CFG.counts_per_rev / (2 * math.pi)
    x0 = [-target[0] / s, 0.0, -target[1] / s, 0.0]
    assert source == "rig"
    assert bound == min_time_sequence(dm, x0, umax=1300.0, max_horizon=400).steps


def test_the_bound_of_a_model_without_a_rig_config(default_run):
    _, res = default_run

    class Board:  # a rig that does not know its physics
        pass

    bound, source = linear_bound_steps(Board(), res.model, (3000, 1000), 1300.0)
    assert source == "model" and 15 < bound < 60
    assert linear_bound_steps(Board(), None, (3000, 1000), 1300.0) == (None, "none")


def test_a_saturating_move_on_a_rig_model_runs_the_rig_controller(default_run, tmp_path):
    _, res = default_run
    with SimRig() as rig:
        mv = move(rig, res.model, target=(3000, 1000), controller="saturating", duration=3.0,
                  log=tmp_path / "m.csv")
    assert mv.meta["rig_controller"] == "friction-backlash"
    assert mv.meta["coulomb"] == list(res.nonlinearities.coulomb)
    assert mv.peak_command <= 1300 and not mv.limit_cycle
    assert mv.bound_steps == 28 and mv.bound_source == "rig"
    data = mv.summary()
    for key in ("settled_step", "final_error", "peak_command", "limit_cycle", "settle_time",
                "bound_steps"):
        assert key in data
    if mv.settled_step is not None:
        assert data["settle_time"] == pytest.approx(mv.settled_step * CFG.dt)
        assert mv.times_bound == pytest.approx(mv.settled_step / 28)
    # once at rest after the plan the command is held: the last samples command 0
    if mv.reason == "stopped":
        assert np.all(mv.commands[-5:] == 0)


def test_a_model_without_nonlinearities_keeps_the_linear_saturating_controller(tmp_path):
    from deadbeat.models import load_model

    with SimRig() as rig:
        mv = move(rig, load_model("experiment"), target=(300, 100), controller="saturating",
                  duration=0.5)
    assert mv.meta["rig_controller"] == "linear" and "terminal_horizon" in mv.meta


class _LateSimRig(SimRig):
    """A simulated rig whose host misses the tick on chosen exchanges: the previous command
    is held one period longer before the new one (what a clocked board does then)."""

    def __init__(self, late_exchanges):
        super().__init__()
        self._late = set(late_exchanges)
        self._calls = 0

    def exchange(self, dac):
        if self._calls in self._late:
            self.plant.advance(self.info().dt)
        self._calls += 1
        return super().exchange(dac)


def test_a_sine_segment_with_late_samples_is_refused_not_fitted(tmp_path):
    path = tmp_path / "late.csv"
    with SimRig() as rig:
        sine = next(s for s in nonlinearity_test_run(rig, tmp_path / "on-time.csv").segments
                    if s["kind"] == "sine")
    exchanges = range(sine["start"] + 5, sine["end"] - 1, 25)  # one late sample in 25
    with _LateSimRig(exchanges) as rig:
        nonlinearity_test_run(rig, path)
    log = read_log(path)
    rows = np.array(log.select(list(log.columns)), dtype=float)
    rows[[k + 1 for k in exchanges], list(log.columns).index("late")] = 1  # as the loop flags
    TestLog(list(log.columns), rows, log.meta).write(path, force=True)
    with pytest.raises(IdentificationError, match=r"late .*the first at row "
                       rf"{sine['start'] + 6}\b.*held longer than one period"):
        identify_rig_nonlinearities(path)

