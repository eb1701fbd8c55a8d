"""The simulated rig: the paper's apparatus numbers, Fig. 10, backlash, config file errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from deadbeat.errors import ModelFileError, RigError
from deadbeat.hardware import SimRig, load_simrig_config


def steady_speed(command: int, *, samples: int = 600, **overrides) -> int:
    """Counts per sample of the motor pulley after holding ``command`` from rest (Fig. 10)."""
    with SimRig(load_simrig_config(**overrides)) as rig:
        for _ in range(samples):
            before = rig.exchange(-command)
        return int(rig.exchange(-command)[0] - before[0])


def test_apparatus_defaults():
    cfg = load_simrig_config()
    assert (cfg.gear_ratio, cfg.counts_per_rev, cfg.counter_bits, cfg.dac_bits) == (
        5.5, 86400, 12, 12)
    assert cfg.load_radius / cfg.motor_radius == 3.0
    # two 10 lb disks at the ends of a 10 in rod: 2 m (L/2)^2 = 0.14632 kg m^2 (plus the hub)
    assert cfg.load_inertia - cfg.hub_inertia == pytest.approx(
        2 * 10 * 0.45359237 * (5 * 0.0254) ** 2, rel=1e-12)
    # 0.5 degree of backlash at 86,400 counts per revolution: the paper's "about 125 counts"
    assert cfg.backlash_counts == pytest.approx(120.0)
    period, zeta = cfg.belt_mode()
    assert period == pytest.approx(0.11, rel=0.01)
    assert 0.1 < zeta < 0.3
    assert (cfg.dac_min, cfg.dac_max) == (-2048, 2047)


@pytest.mark.parametrize("saturation", ["torque", "voltage"])
def test_fig10_stiction_and_saturation(saturation):
    # no motion below about 350 command units; none more above about 1300
    assert steady_speed(340, saturation=saturation) == 0
    assert steady_speed(360, saturation=saturation) > 0
    v800, v1300 = steady_speed(800, saturation=saturation), steady_speed(1300,
                                                                          saturation=saturation)
    assert 0 < v800 < v1300
    for u in (1500, 2047):
        assert abs(steady_speed(u, saturation=saturation) - v1300) <= 2


def test_positive_command_turns_the_counters_down_and_the_belt_is_3_to_1():
    speed_motor = steady_speed(900)
    with SimRig() as rig:
        for _ in range(600):
            x = rig.exchange(900)
    assert x[0] < 0 and x[1] < 0
    assert x[0] / x[1] == pytest.approx(3.0, rel=0.01)
    assert speed_motor > 0


def test_backlash_lets_the_motor_turn_half_a_degree_before_the_pulley():
    with SimRig() as rig:
        for _ in range(4):  # 20 ms: the motor side crosses its half gap, the pulley barely moves
            rig.exchange(600)
        s = rig.plant.state()
        gap = math.degrees(s["motor"] - s["pulley"])
    assert 0.2 < gap < 0.5 + 0.05  # at most the full gap plus mesh deflection


def test_runs_are_deterministic_and_noise_is_seeded():
    cmds = [800] * 50 + [-800] * 50
    def run(**kw):
        with SimRig(load_simrig_config(**kw)) as rig:
            return np.array([rig.exchange(u) for u in cmds])
    np.testing.assert_array_equal(run(), run())
    a, b = run(angle_counts=2.0, seed=1), run(angle_counts=2.0, seed=1)
    np.testing.assert_array_equal(a, b)
    assert np.any(run(angle_counts=2.0, seed=2) != a)
    assert 0 < np.abs(a - run()).max() <= 12  # jitter of a few counts


def test_spurious_reads_jump_and_come_back():
    with SimRig(load_simrig_config(spurious_rate=0.05, seed=3)) as rig:
        counts = np.array([rig.exchange(700) for _ in range(400)])
    with SimRig() as clean:
        ref = np.array([clean.exchange(700) for _ in range(400)])
    bad = np.flatnonzero(np.any(counts != ref, axis=1))
    assert 5 <= bad.size <= 40  # about 5 % of the reads
    jumps = np.abs(counts - ref)[bad].max(axis=1)
    assert np.all(np.isin(jumps, [256, 512, 1024]))  # one upper counter bit wrong


def test_dt_and_seed_overrides():
    rig = SimRig(dt=0.001, seed=5)
    assert rig.info().dt == 0.001 and rig.config.seed == 5
    with pytest.raises(ModelFileError, match=r"field 'dt': expected a sample time within "
                       r"dt_min\.\.dt_max"):
        SimRig(dt=0.2)


def test_closed_rig_refuses(tmp_path):
    rig = SimRig()
    rig.exchange(500)
    rig.close()
    assert rig.command.tolist() == [0]
    with pytest.raises(RigError, match="closed"):
        rig.exchange(0)


@pytest.mark.parametrize(
    "text, match",
    [
        ("[motor]\ngear_ratio = -2\n", r"field 'motor\.gear_ratio': expected a positive number"),
        ("[motor]\ngearratio = 2\n", r"field 'motor\.gearratio': unknown key \(expected one of"),
        ("[wheels]\nx = 1\n", r"field 'wheels': unknown section"),
        ("[rig]\ncounter_bits = 12.5\n", r"field 'rig\.counter_bits': expected an integer"),
        ("[rig]\nname = 3\n", r"field 'rig\.name': expected a string"),
        ("[motor]\nsaturation = \"current\"\n", r"field 'saturation': expected 'voltage' or"),
        ("[motor]\nkinetic_friction_counts = 400\n", r"kinetic_friction_counts"),
        ("[rig]\ndt = [1]\n", r"field 'rig\.dt': expected a finite number"),
        ("not toml ===", r"not valid TOML"),
    ],
)
def test_config_file_errors_name_file_and_field(tmp_path, text, match):
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(ModelFileError, match=match) as err:
        load_simrig_config(path)
    assert str(path) in str(err.value)


def test_config_file_overrides_defaults(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text("[rig]\ndt = 0.001\n[noise]\nseed = 9\n")
    cfg = load_simrig_config(path)
    assert (cfg.dt, cfg.seed, cfg.gear_ratio) == (0.001, 9, 5.5)
    with pytest.raises(FileNotFoundError, match="no such rig configuration file"):
        load_simrig_config(tmp_path / "missing.toml")
    with pytest.raises(TypeError, match="unknown SimRigConfig field"):
        load_simrig_config(gears=3)
