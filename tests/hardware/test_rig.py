"""Counter unwrapping, command checks and the RigInfo helpers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deadbeat.errors import RigError
from deadbeat.hardware import CounterUnwrapper, SimRig, check_command


@settings(max_examples=60, deadline=None)
@given(bits=st.integers(4, 16), steps=st.lists(st.integers(-(2**15), 2**15), min_size=1,
                                                 max_size=60))
def test_unwrap_recovers_any_motion_within_the_trusted_step(bits, steps):
    trusted = (3 << bits) // 8 + 1
    steps = [s % trusted if s >= 0 else -((-s) % trusted) for s in steps]  # |step| <= 3/8
    true = np.cumsum([0, *steps])
    u = CounterUnwrapper(bits, ["c"])
    got = [int(u.update([int(t) % (1 << bits)])[0]) for t in true]
    assert got == true.tolist()


def test_a_jump_near_half_the_range_is_an_error_not_a_silent_wrap():
    u = CounterUnwrapper(12, ["motor", "load"])
    u.update([0, 0])
    u.update([1536, 4095])  # +1536 and -1: trusted
    with pytest.raises(RigError, match=r"counter 'motor' jumped from raw 1536 to 3500: a change of "
                       r"1964 counts or -2132 across a wrap, more than the 1536 a 12-bit counter "
                       r"is trusted to move between reads; read it more often"):
        u.update([3500, 4095])
    with pytest.raises(RigError, match="max_step must be in 1..2047"):
        CounterUnwrapper(12, ["x"], max_step=2048)


def test_unwrapper_rejects_bad_readings():
    u = CounterUnwrapper(12, ["motor", "load"])
    with pytest.raises(RigError, match=r"counter values must lie in 0\.\.4095 for 12-bit "
                       r"counters, got \[4096, 0\]"):
        u.update([4096, 0])
    with pytest.raises(RigError, match="expected 2 counter value"):
        u.update([1])
    with pytest.raises(RigError, match="counter bits must be in 2..32"):
        CounterUnwrapper(1, ["x"])


def test_counter_wrap_at_high_speed_on_the_simulated_rig():
    with SimRig() as rig:
        got = [rig.exchange(-2047) for _ in range(400)]
        exact = rig.plant.encoder_counts()
    speed = got[-1][0] - got[-2][0]
    # full speed wraps the 12-bit counter every few samples; the unwrapped counts are exact
    assert speed > 600
    assert got[-1][0] > 50 * 4096
    np.testing.assert_array_equal(got[-1], exact)


def test_reading_too_rarely_at_high_speed_is_an_error():
    with SimRig() as rig:
        for _ in range(400):
            rig.exchange(-2047)
        rig.advance(0.0125)  # 17.5 ms since the last read at ~670 counts per 5 ms: ~2350 counts
        with pytest.raises(RigError, match="jumped .* read it more often"):
            rig.read()


def test_check_command():
    info = SimRig().info()
    assert check_command(2047, info).tolist() == [2047]
    assert check_command(np.int16(-2048), info).tolist() == [-2048]
    assert check_command(12.0, info).tolist() == [12]
    with pytest.raises(RigError, match=r"must lie in -2048\.\.2047 DAC counts, got \[-2049\]"):
        check_command(-2049, info)
    with pytest.raises(RigError, match=r"whole DAC counts, got \[0\.5\]"):
        check_command(0.5, info)
    with pytest.raises(RigError, match=r"needs 1 value\(s\)"):
        check_command([1, 2], info)
    with pytest.raises(RigError, match="whole DAC counts"):
        check_command(float("nan"), info)


def test_rig_info_units():
    info = SimRig().info()
    assert info.counter_range == 4096
    assert info.radians(86400)[()] == pytest.approx(2 * np.pi)
    assert info.volts(2047)[()] == pytest.approx(5.0 * 2047 / 2048)
    assert info.as_dict()["counts_per_rev"] == 86400
