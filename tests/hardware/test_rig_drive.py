"""The drive's physical parameters, identified for the rig controller (issue 14).

``identify_rig`` runs a designed one-directional test run beside the nonlinearity run and
writes the grey-box fit of the library energy model ``rig-joint`` into the model file's
``meta[RIG_DRIVE_KEY]``. The simulated rig's configuration is read here only to check the
estimates against the rig's true parameters.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from deadbeat.errors import ArgumentError, IdentificationError
from deadbeat.hardware import (
    DRIVE_FREE,
    PULLEY_MAX_RSE,
    RIG_DRIVE_KEY,
    SimRig,
    identify_rig,
    identify_rig_drive,
    identify_rig_nonlinearities,
    load_simrig_config,
    test_run,
)
from deadbeat.models import TestLog, library_path, load_energy_model, read_log

CFG = load_simrig_config()
FILE = load_energy_model(library_path("rig-joint"))
#: The energy model takes the gear mesh rigid; the rig's mesh (2000 N m/rad) is in series
#: with the belt, whose torsional stiffness at the motor pulley is k r3^2 = 14 N m/rad:
#: 0.7% of the mesh's, so a bias of that order on the fitted parameters. 1%: that bias.
MODEL_RTOL = 0.01
#: On top of it, the fit's noise: within this many of its standard errors.
SE_FACTOR = 3.0
#: Every parameter the controller reads.
NAMES = ("Jm", "Jp", "J1", "J2", "k", "c", "b1", "b2", "kt", "r3", "r4", "counts_per_rev",
         "encoder_sign")


def truth(cfg):
    """The simulated rig's true drive, in the energy model's names."""
    return {"J1": cfg.motor_inertia + cfg.motor_pulley_inertia, "J2": cfg.load_inertia,
            "k": cfg.belt_strands * cfg.belt_stiffness, "c": cfg.belt_damping,
            "b1": cfg.motor_viscous, "b2": cfg.load_viscous}


def assert_near_truth(parameters, standard_errors, cfg):
    for name, true in truth(cfg).items():
        se = standard_errors["Jm" if name == "J1" else name]
        tol = MODEL_RTOL * true + SE_FACTOR * se
        assert abs(parameters[name] - true) <= tol, (name, parameters[name], true, tol)


@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    out = tmp_path_factory.mktemp("rig") / "rig.json"
    with SimRig() as rig:
        res = identify_rig(rig, out)
    return out, res


def test_the_model_file_holds_the_drive_beside_the_nonlinearities(identified):
    out, res = identified
    meta = json.loads(out.read_text())["meta"]
    drive = meta[RIG_DRIVE_KEY]
    assert set(drive) == {"model", "parameters", "free", "standard_errors", "source", "units"}
    assert drive["model"] == "rig-joint" and drive["free"] == list(DRIVE_FREE)
    assert set(NAMES) <= set(drive["parameters"])
    assert all(isinstance(v, float) for v in drive["parameters"].values())
    p = drive["parameters"]
    assert p["J1"] == pytest.approx(p["Jm"] + p["Jp"], rel=1e-12)
    for fixed in ("Jp", "kt", "r3", "r4", "counts_per_rev", "encoder_sign"):
        assert p[fixed] == FILE.parameters[fixed]  # not fitted: the file's values
    assert set(drive["standard_errors"]) == set(DRIVE_FREE) | {"J1"}
    assert all(0 < drive["standard_errors"][n] < 0.05 * p[n] for n in DRIVE_FREE)
    assert drive["source"] == str(out.with_suffix(".drive.csv"))
    assert read_log(drive["source"]).meta["offset"] is True  # the designed one-way run
    assert "kg m^2" in drive["units"] and "N/m" in drive["units"]
    # the nonlinearities are those of their own log, their keys unchanged; the pulley's
    # inertia (measured with the drive's belt and load) is added beside them
    alone = identify_rig_nonlinearities(out.with_suffix(".test.csv"))
    entry = json.loads(json.dumps(meta["rig_nonlinearities"]))
    entry.pop("pulley_inertia", None)
    entry["uncertainty"].pop("pulley_inertia", None)
    entry["units"].pop("pulley_inertia", None)
    assert entry == json.loads(json.dumps(alone.model.meta["rig_nonlinearities"]))
    assert res.drive is not None and res.summary()["drive"] == drive


def test_the_fitted_drive_is_the_default_rigs(identified):
    out, _ = identified
    drive = json.loads(out.read_text())["meta"][RIG_DRIVE_KEY]
    assert_near_truth(drive["parameters"], drive["standard_errors"], CFG)


@pytest.mark.parametrize("name, changes", [
    ("friction +30%", {"kinetic_friction_counts": 416.0, "static_friction_counts": 455.0}),
    ("friction -30%", {"kinetic_friction_counts": 224.0, "static_friction_counts": 245.0}),
    ("backlash 0.25 deg", {"backlash_deg": 0.25}),
    ("backlash 1 deg", {"backlash_deg": 1.0}),
    ("belt +10%", {"belt_stiffness": 1.1 * CFG.belt_stiffness}),
    ("belt -10%", {"belt_stiffness": 0.9 * CFG.belt_stiffness}),
    ("rotor x2", {"rotor_inertia": 2.0 * CFG.rotor_inertia}),
    ("garbled reads", {"spurious_rate": 0.005, "seed": 4}),
])
def test_other_rigs_drives_are_measured_as_they_are(tmp_path, name, changes):
    cfg = replace(CFG, **changes)
    with SimRig(cfg) as rig:
        run = test_run(rig, tmp_path / "drive.csv", excitation="prbs", assess=False)
    fit = identify_rig_drive(run.path)
    se = dict(zip(fit.free, fit.standard_errors, strict=True))
    assert_near_truth(fit.parameters, se, cfg)


# ---------------------------------------------------------------- the pulley's inertia
#: What the rig controller's plan needs of the pulley's inertia (issue 14): within 15%.
PULLEY_RTOL = 0.15


def assert_pulley(res, out, cfg):
    """Written only when the flights determine it (relative SE within PULLEY_MAX_RSE), and
    then within three standard errors and 15% of the rig's; else the drawing's stays alone."""
    entry = json.loads(out.read_text())["meta"]["rig_nonlinearities"]
    true = cfg.motor_pulley_inertia
    if "pulley_inertia" not in entry:
        assert res.pulley_inertia is None or res.pulley_inertia[1] > PULLEY_MAX_RSE * \
            res.pulley_inertia[0]
        return False
    value, se = entry["pulley_inertia"], entry["uncertainty"]["pulley_inertia"]
    assert res.pulley_inertia[:2] == (value, se) and entry["units"]["pulley_inertia"] == "kg m^2"
    assert 0 < se <= PULLEY_MAX_RSE * value
    assert abs(value - true) <= 3 * se and abs(value - true) <= PULLEY_RTOL * true
    return True


def test_the_pulleys_inertia_is_measured_on_the_default_rig(identified):
    out, res = identified
    assert assert_pulley(res, out, CFG)  # written: five clean flights on this rig
    drive = json.loads(out.read_text())["meta"][RIG_DRIVE_KEY]
    assert drive["parameters"]["Jp"] == FILE.parameters["Jp"]  # the drive keeps the drawing's


@pytest.mark.parametrize("name, changes", [
    ("lighter pulley", {"motor_pulley_inertia": 0.7e-3}),
    ("heavier pulley", {"motor_pulley_inertia": 1.5e-3}),
    ("backlash 0.25 deg", {"backlash_deg": 0.25}),
])
def test_the_pulleys_inertia_is_the_rigs_not_the_drawings(tmp_path, name, changes):
    cfg = replace(CFG, **changes)
    with SimRig(cfg) as rig:
        res = identify_rig(rig, tmp_path / "rig.json")
    written = assert_pulley(res, tmp_path / "rig.json", cfg)
    if cfg.motor_pulley_inertia != CFG.motor_pulley_inertia:
        assert written  # 30-50% from the drawing: measured, not assumed


# ---------------------------------------------------------------- bad input
@pytest.fixture(scope="module")
def drive_log(identified):
    out, _ = identified
    return out.with_suffix(".drive.csv")


def test_a_missing_or_unreadable_log_is_named(tmp_path):
    with pytest.raises(IdentificationError, match=r"nowhere\.csv: cannot read the log"):
        identify_rig_drive(tmp_path / "nowhere.csv")
    junk = tmp_path / "junk.csv"
    junk.write_text("not a log\n")
    with pytest.raises(IdentificationError, match=r"junk\.csv"):
        identify_rig_drive(junk)


def test_a_run_that_is_not_one_directional_is_named(identified, tmp_path):
    out, _ = identified
    with pytest.raises(IdentificationError, match=r"rig\.test\.csv: not a designed "
                       r"one-directional test run \(procedure 'nonlinearity-test-run'"):
        identify_rig_drive(out.with_suffix(".test.csv"))
    with SimRig() as rig:
        paper = test_run(rig, tmp_path / "paper.csv", assess=False)
    with pytest.raises(IdentificationError, match=r"paper\.csv: not a designed one-directional "
                       r"test run \(excitation 'override'"):
        identify_rig_drive(paper.path)


def _edited(src, dst, edit):
    log = read_log(src)
    rows = np.array(log.select(list(log.columns)), dtype=float)
    edit(rows, list(log.columns))
    TestLog(list(log.columns), rows, log.meta).write(dst, force=True)
    return dst


def test_a_run_that_stops_reverses_or_was_late_is_refused(drive_log, tmp_path):
    def stop(rows, cols):  # the motor stands still from row 200 on: stiction, not Coulomb
        m = cols.index("motor")
        rows[200:, m] = rows[200, m]

    with pytest.raises(IdentificationError, match=r"stopped\.csv: the motor count stops or "
                       r"reverses at row 201"):
        identify_rig_drive(_edited(drive_log, tmp_path / "stopped.csv", stop))

    def flip(rows, cols):  # the command's sign changes for a stretch: the mesh leaves its flank
        rows[150:170, cols.index("dac")] *= -1

    with pytest.raises(IdentificationError, match=r"flipped\.csv: the command is zero or "
                       r"changes sign at row 150"):
        identify_rig_drive(_edited(drive_log, tmp_path / "flipped.csv", flip))

    def late(rows, cols):
        rows[123, cols.index("late")] = 1

    with pytest.raises(IdentificationError, match=r"late\.csv: 1 sample\(s\) were late \(the "
                       r"first at row 123\)"):
        identify_rig_drive(_edited(drive_log, tmp_path / "late.csv", late))


def test_a_fit_that_does_not_converge_is_an_identification_error_naming_the_log(
        drive_log, monkeypatch):
    from deadbeat.models import _greybox

    monkeypatch.setattr(_greybox, "NLS_MAX_NFEV", 1)
    with pytest.raises(IdentificationError, match=rf"{drive_log.name}: the grey-box fit .* "
                       "did not converge"):
        identify_rig_drive(drive_log)


def test_identify_rig_checks_every_file_before_the_rig_moves(tmp_path):
    out = tmp_path / "rig.json"
    out.with_suffix(".drive.csv").write_text("kept\n")
    with SimRig() as rig:
        with pytest.raises(FileExistsError, match=r"rig\.drive\.csv exists"):
            identify_rig(rig, out)
        with pytest.raises(ArgumentError, match="three different files"):
            identify_rig(rig, out, log=tmp_path / "same.csv", drive_log=tmp_path / "same.csv",
                         force=True)
        assert rig.command.tolist() == [0]
    assert out.with_suffix(".drive.csv").read_text() == "kept\n"  # nothing overwritten
    assert not out.exists() and not out.with_suffix(".test.csv").exists()


def test_identify_rig_reuses_an_earlier_drive_fit(identified, tmp_path):
    """A session's designed identification run serves as the drive's: no second run."""
    out, _ = identified
    earlier = identify_rig_drive(out.with_suffix(".drive.csv"))
    with SimRig() as rig:
        res = identify_rig(rig, tmp_path / "again.json", drive=earlier)
        with pytest.raises(ArgumentError, match="drive must be a fit of identify_rig_drive"):
            identify_rig(rig, tmp_path / "other.json", drive=res.linear)
    assert not (tmp_path / "again.drive.csv").exists()
    drive = json.loads((tmp_path / "again.json").read_text())["meta"][RIG_DRIVE_KEY]
    assert drive["source"] == str(out.with_suffix(".drive.csv"))
    assert drive["parameters"] == {n: float(v) for n, v in earlier.parameters.items()}
    assert res.drive is earlier and not (tmp_path / "other.json").exists()


def test_a_refused_drive_fit_leaves_the_nonlinearities_standing(tmp_path, monkeypatch):
    """Measured on a loaded host: the wall-clock drive run came out with b1 < 0 (refused)
    while the nonlinearity run was fine; the rig model must keep what was identified."""
    from deadbeat.hardware import _rig_control

    def refused(path):
        raise IdentificationError(f"{path}: the fit gives b1 = -0.0344, not a physical value")

    monkeypatch.setattr(_rig_control, "identify_rig_drive", refused)
    out = tmp_path / "rig.json"
    with SimRig() as rig:
        res = identify_rig(rig, out)
    assert res.drive is None and res.pulley_inertia is None
    assert "b1 = -0.0344" in res.drive_error and "rig.drive.csv" in res.drive_error
    assert res.summary()["drive_error"] == res.drive_error
    meta = json.loads(out.read_text())["meta"]
    assert RIG_DRIVE_KEY not in meta
    assert meta["rig_nonlinearities"]["backlash"] == pytest.approx(res.nonlinearities.backlash)
