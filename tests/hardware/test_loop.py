"""The sample loop: safety on every way out, the log as it is taken, timing."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from deadbeat.errors import RigError
from deadbeat.hardware import LOG_COLUMNS, SampleLoop, SimRig, timing_stats
from deadbeat.models import LogWriter, read_log

META = {"dt": 0.005, "inputs": ["dac"], "positions": ["motor", "load"]}


def test_loop_logs_every_sample_and_ends_at_zero(tmp_path):
    path = tmp_path / "log.csv"
    with SimRig() as rig, LogWriter(path, LOG_COLUMNS, META) as log:
        res = SampleLoop(rig, log=log).run(lambda k, x: 700 if k < 20 else -700, steps=40)
        assert rig.command.tolist() == [0]
    assert res.reason == "done" and res.samples == 40
    log = read_log(path)
    assert log.rows == 41  # x(0)..x(40); the last row records the 0 left on the DAC
    np.testing.assert_array_equal(log.column("dac"), [700] * 20 + [-700] * 20 + [0])
    np.testing.assert_array_equal(np.column_stack([log.column("motor"), log.column("load")]),
                                  res.counts)
    assert np.isnan(log.column("period")[0]) and np.all(log.column("period")[1:] >= 0)


def test_exception_in_the_policy_commands_zero_and_keeps_the_log(tmp_path):
    path = tmp_path / "log.csv"

    def policy(k, x):
        if k == 12:
            raise ZeroDivisionError("controller blew up")
        return -900

    with SimRig() as rig, LogWriter(path, LOG_COLUMNS, META) as log:
        with pytest.raises(ZeroDivisionError, match="controller blew up"):
            SampleLoop(rig, log=log).run(policy, steps=40)
        assert rig.command.tolist() == [0]
        assert log.rows == 12  # samples 0..11 logged as taken
    assert read_log(path).rows == 12


def test_ctrl_c_commands_zero_and_ends_the_run(tmp_path):
    path = tmp_path / "log.csv"

    def policy(k, x):
        if k == 10:
            signal.raise_signal(signal.SIGINT)
        return 800

    # whatever handler the process had (a background job inherits SIGINT ignored)
    before = signal.getsignal(signal.SIGINT)
    with SimRig() as rig, LogWriter(path, LOG_COLUMNS, META) as log:
        res = SampleLoop(rig, log=log).run(policy, steps=100)
        assert rig.command.tolist() == [0]
    assert res.reason == "interrupted" and res.samples == 11
    assert read_log(path).column("dac")[-1] == 0
    # the handler is restored afterwards
    assert signal.getsignal(signal.SIGINT) is before


def test_soft_travel_limit_stops_the_loop():
    with SimRig() as rig:
        res = SampleLoop(rig, travel_limit=[(-2000, 2000), (-1e9, 1e9)]).run(
            lambda k, x: -1500, steps=400)
        assert rig.command.tolist() == [0]
    assert res.reason == "travel-limit"
    assert "counter 'motor' at" in res.message and "left the soft travel limit -2000..2000" in (
        res.message)
    assert res.counts[-1, 0] > 2000 and np.all(res.counts[:-1, 0] <= 2000)


def test_consecutive_overruns_stop_the_loop():
    with SimRig(dt=0.001) as rig:
        def slow(k, x):
            if k >= 5:
                time.sleep(0.004)  # four periods of work per 1 ms sample
            return 600

        res = SampleLoop(rig, realtime=True, max_overruns=3).run(slow, steps=200)
        assert rig.command.tolist() == [0]
    assert res.reason == "overrun"
    assert "3 overruns in a row" in res.message
    assert res.timing.max_consecutive_overruns >= 3
    assert res.samples < 20


def test_paced_loop_keeps_its_period():
    with SimRig(dt=0.005) as rig:
        t0 = time.perf_counter()
        res = SampleLoop(rig, realtime=True).run(lambda k, x: 0, steps=40)
        elapsed = time.perf_counter() - t0
    assert res.timing.paced and elapsed >= 40 * 0.005
    assert res.timing.mean_period == pytest.approx(0.005, rel=0.5)


def test_loop_rejects_bad_settings():
    with SimRig() as rig:
        with pytest.raises(RigError, match="max_overruns must be at least 1"):
            SampleLoop(rig, max_overruns=0)
        with pytest.raises(RigError, match=r"one \(low, high\) per counter"):
            SampleLoop(rig, travel_limit=[(0, 1)])
        with pytest.raises(RigError, match="steps must be 0 or more"):
            SampleLoop(rig).run(lambda k, x: 0, steps=-1)


def test_rig_failure_mid_loop_commands_zero_and_reraises(tmp_path):
    class FlakyRig(SimRig):
        calls = 0

        def exchange(self, dac):
            self.calls += 1
            if self.calls == 11:
                raise RigError("link lost (test)")
            return super().exchange(dac)

    path = tmp_path / "log.csv"
    with FlakyRig() as rig, LogWriter(path, LOG_COLUMNS, META) as log:
        with pytest.raises(RigError, match="link lost"):
            SampleLoop(rig, log=log).run(lambda k, x: 500, steps=40)
        assert rig.command.tolist() == [0]
    assert read_log(path).rows == 11  # samples 0..10; the 11th exchange (sample 10) failed


def test_timing_stats():
    p = np.array([np.nan, 0.005, 0.006, 0.004, 0.0051])
    s = timing_stats(p, np.array([0, 0, 1, 0, 0], bool), 0.005)
    assert s.samples == 4 and s.overruns == 1 and s.max_consecutive_overruns == 1
    assert s.max_error == pytest.approx(0.001)
    assert s.median_error == pytest.approx(0.00055)
    u = timing_stats(p, np.zeros(5, bool), 0.005, paced=False)
    assert not u.paced and np.isnan(u.median_error)


def test_a_policy_command_that_is_not_whole_counts_is_an_error():
    with SimRig() as rig:
        with pytest.raises(RigError, match=r"whole DAC counts, got \[12\.7\]"):
            SampleLoop(rig).run(lambda k, x: 12.7, steps=5)
        with pytest.raises(RigError, match=r"must lie in -2048\.\.2047"):
            SampleLoop(rig).run(lambda k, x: 5000, steps=5)
        assert rig.command.tolist() == [0]


def test_sigint_guards_nest_so_that_no_ctrl_c_falls_between_them():
    import signal

    from deadbeat.hardware._loop import _SigintGuard

    before = signal.getsignal(signal.SIGINT)
    with _SigintGuard() as outer:
        with _SigintGuard() as inner:
            signal.raise_signal(signal.SIGINT)
        assert inner.hits == 1 and outer.hits == 1  # counted by the enclosing guard too
        signal.raise_signal(signal.SIGINT)  # between two inner guards: the outer counts it
        assert outer.hits == 2
        with _SigintGuard() as later:
            assert later.hit  # a loop started after a Ctrl-C stops at once
    assert signal.getsignal(signal.SIGINT) is before
    with _SigintGuard() as fresh:
        assert not fresh.hit
