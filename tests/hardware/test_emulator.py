"""The wire protocol against a board running as a separate process on loopback.

Every test runs against the Python emulator and against board-host, the generated C
firmware's host build (the ``emulators`` fixture is parametrized over both).
"""

from __future__ import annotations

import re
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from deadbeat.errors import RigError
from deadbeat.hardware import LOG_COLUMNS, SampleLoop, SerialRig, SimRig
from deadbeat.hardware import _protocol as P
from deadbeat.models import LogWriter, read_log

#: A command sequence that moves the rig both ways, through stiction, backlash and saturation.
COMMANDS = [int(v) for v in np.round(1800 * np.sin(np.arange(80) * 0.11)).astype(int)]


def reference(commands, dt=0.005):
    """Counters the in-process SimRig gives for the same commands (x(1) .. x(N))."""
    with SimRig(dt=dt) as rig:
        return np.array([rig.exchange(u) for u in commands])


def test_handshake_reports_the_rig(emulators):
    with SerialRig(emulators["lockstep"].url) as rig:
        info = rig.info()
    sim = SimRig().info()
    assert (info.name, info.counts_per_rev, info.counter_bits) == (emulators.rig_name, 86400, 12)
    assert (info.dac_min, info.dac_max) == (-2048, 2047)
    assert info.counter_channels == sim.counter_channels == ("motor", "load")
    assert info.dt == pytest.approx(0.005, abs=1e-12)
    assert (info.dt_min, info.dt_max) == pytest.approx((0.0005, 0.05), abs=1e-12)
    assert info.volts_per_count == pytest.approx(10 / 4096, rel=1e-3)
    assert info.clocked is False  # lock-step


def test_lockstep_counters_and_commands_round_trip(emulators):
    expected = emulators.reference(COMMANDS)
    with SerialRig(emulators["lockstep"].url) as rig:
        got = np.array([rig.exchange(u) for u in COMMANDS])
        status = rig.status()
        assert rig.retried == 0
    np.testing.assert_array_equal(got, expected)
    assert status.command == (COMMANDS[-1],)
    assert status.tick == len(COMMANDS)
    # the motion wrapped the 12-bit counters: the unwrapped counts cover more than 4096
    assert np.ptp(got[:, 0]) > 4096


def test_zero_and_read(emulators):
    with SerialRig(emulators["lockstep"].url) as rig:
        for _ in range(30):
            moved = rig.exchange(-1500)
        assert moved[0] > 0
        rig.zero()
        np.testing.assert_array_equal(rig.read(), [0, 0])
        assert rig.exchange(0)[0] > 0  # still moving after the zero


def test_watchdog_commands_zero_when_the_host_goes_silent(emulators):
    emu = emulators["lockstep"]
    with SerialRig(emu.url, watchdog=0.1) as rig:
        trips = rig.status().watchdog_trips
        rig.exchange(900)
        assert rig.status().command == (900,)
        time.sleep(0.5)  # silent for 5 watchdog periods
        status = rig.status()
    assert status.command == (0,)
    assert status.watchdog_trips == trips + 1
    assert status.status & P.Status.WATCHDOG
    emu.wait_event(lambda e: e["event"] == "dac-zero" and e["reason"].startswith("watchdog"))


def test_version_mismatch_is_refused(emulators):
    # a host that speaks only version 2, and an older board that speaks only version 1
    with pytest.raises(RigError, match=r"speaks none of this host's protocol versions \(2\): "
                       r"the rig refused HELLO \(seq \d+\): version error: the board speaks "
                       "protocol version 1, the host asked for 2"):
        SerialRig(emulators["v1"].url, protocol=2)
    with SerialRig(emulators["v1"].url) as rig:  # the host falls back to version 1
        assert rig.protocol == 1 and rig.exchange(0).tolist() == [0, 0]
    with SerialRig(emulators["lockstep"].url, protocol=1) as rig:  # an older host is served
        assert rig.protocol == 1 and rig.info().watchdog is None
    with SerialRig(emulators["lockstep"].url) as rig:  # the newest: version 3
        assert rig.protocol == 3 and rig.info().watchdog == pytest.approx(0.1)
    with SerialRig(emulators["lockstep"].url, protocol=2) as rig:  # a version-2 host is served
        assert rig.protocol == 2 and rig.info().watchdog == pytest.approx(0.1)
        assert rig.info().controller_hash is None


def _raw(port):
    s = socket.create_connection(("127.0.0.1", port), timeout=2.0)
    s.settimeout(0.3)
    return s


def _recv_frames(s, decoder):
    try:
        return decoder.feed(s.recv(4096))
    except TimeoutError:
        return []


def test_board_ignores_a_garbled_request_and_refuses_a_bad_command(emulators):
    port = emulators["lockstep"].port
    hello = P.encode_frame(P.MsgType.HELLO, 1, P.Hello(1, 5000, 0).pack())
    dec = P.FrameDecoder()
    with _raw(port) as s:
        s.sendall(hello[:-1] + bytes([hello[-1] ^ 0x55]))  # bad CRC: dropped silently
        assert _recv_frames(s, dec) == []
        s.sendall(b"\x00\x13garbage" + hello)  # resynchronises on the next sync pattern
        (reply,) = _recv_frames(s, dec)
        assert reply.type == P.MsgType.HELLO | P.MsgType.REPLY and reply.seq == 1
        s.sendall(P.encode_frame(P.MsgType.EXCHANGE, 2, P.pack_command([3000])))
        (err,) = _recv_frames(s, dec)
    assert err.type == P.MsgType.ERROR
    code, message = P.unpack_error(err.payload)
    assert code == P.ErrorCode.COMMAND and "outside -2048..2047" in message


def test_request_before_hello_is_refused(emulators):
    dec = P.FrameDecoder()
    with _raw(emulators["lockstep"].port) as s:
        s.sendall(P.encode_frame(P.MsgType.READ, 7))
        (err,) = _recv_frames(s, dec)
    assert err.type == P.MsgType.ERROR and err.seq == 7
    assert P.unpack_error(err.payload) == (P.ErrorCode.NOT_READY, "send HELLO first")


def test_driver_checks_commands_before_sending(emulators):
    with SerialRig(emulators["lockstep"].url) as rig:
        with pytest.raises(RigError, match=r"must lie in -2048\.\.2047 DAC counts, got \[3000\]"):
            rig.exchange(3000)
        with pytest.raises(RigError, match="whole DAC counts"):
            rig.exchange(1.5)
        assert rig.status().exchanges >= 0


# Faults -----------------------------------------------------------------------------------


def _logged_run(rig, path, steps=60):
    """A sample loop over COMMANDS-like commands that logs every sample."""
    meta = {"dt": 0.005, "inputs": ["dac"], "positions": ["motor", "load"]}
    with LogWriter(path, LOG_COLUMNS, meta) as log:
        return SampleLoop(rig, log=log).run(lambda k, x: COMMANDS[k], steps=steps)


def _check_log_prefix(path, rows, backend):
    """The log holds exactly ``rows`` samples, equal to the fault-free run's."""
    log = read_log(path)
    assert log.rows == rows
    expected = np.vstack([[0, 0], backend.reference(COMMANDS[: rows - 1])])
    np.testing.assert_array_equal(log.column("motor"), expected[:, 0])
    np.testing.assert_array_equal(log.column("load"), expected[:, 1])
    np.testing.assert_array_equal(log.column("dac"), COMMANDS[:rows])
    np.testing.assert_array_equal(log.column("sample"), np.arange(rows))


def test_a_single_lost_frame_is_retried_without_executing_twice(emulators, tmp_path):
    with SerialRig(emulators["drop1"].url, timeout=0.05) as rig:
        result = _logged_run(rig, tmp_path / "log.csv")
        assert rig.retried == 1
    assert result.reason == "done"
    # the plant advanced once per sample: the counts are the fault-free run's
    np.testing.assert_array_equal(result.counts[1:], emulators.reference(COMMANDS[:60]))
    emulators["drop1"].wait_event(lambda e: e["event"] == "fault" and e["kind"] == "drop")


@pytest.mark.parametrize(
    "name, retries, ticks, message",
    [
        ("drop1", 0, 29, r"no valid reply from the rig at socket://127\.0\.0\.1:\d+ to EXCHANGE "
                     r"\(seq \d+\) after 1 attempt: no reply within \d+ ms \(frame lost\)"),
        ("drop", 2, 29, r"to EXCHANGE \(seq \d+\) after 3 attempts: no reply within \d+ ms \(frame "
                    r"lost\); no reply"),
        # the board executed the 30th exchange; only its replies were garbled
        ("crc", 2, 30, r"to EXCHANGE \(seq \d+\) after 3 attempts: bad CRC on the reply \(computed "
                   r"0x[0-9a-f]{4}, frame says 0x[0-9a-f]{4}\)"),
    ],
)
def test_faults_raise_rig_error_and_the_loop_commands_zero(emulators, tmp_path, name, retries,
                                                           ticks, message):
    emu = emulators[name]
    path = tmp_path / "log.csv"
    with SerialRig(emu.url, timeout=0.05, retries=retries) as rig:
        with pytest.raises(RigError, match=message):
            _logged_run(rig, path)
        status = rig.status()  # the link still works: the board confirms
    assert status.command == (0,)
    assert status.tick == ticks  # the 30th exchange was the faulty one
    # the loop's SAFE reached the board
    events = emu.read_events()
    fault_at = max(i for i, e in enumerate(events) if e["event"] == "fault")
    assert any(e["event"] == "dac-zero" and e["reason"] == "host SAFE"
               for e in events[fault_at:])
    # sample 29 was logged before its exchange failed; nothing after it
    _check_log_prefix(path, 30, emulators)


def test_connection_closed_mid_move(emulators, tmp_path):
    emu = emulators["close"]
    path = tmp_path / "log.csv"
    with SerialRig(emu.url, timeout=0.05) as rig:
        with pytest.raises(RigError, match=r"lost the rig at socket://127\.0\.0\.1:\d+ waiting "
                           r"for the reply to EXCHANGE \(seq \d+\): the connection closed") as err:
            _logged_run(rig, path)
    # the fault first; then that commanding 0 over the dead link failed, and who stops the motor
    message = str(err.value)
    assert message.startswith("at sample 29: lost the rig")
    assert message.index("the connection closed") < message.index("commanding 0 failed too")
    assert re.search(r"so the board's watchdog stops the motor \(it commands 0 after 0\.1 s "
                     r"without a frame from the host\)$", message)
    events = emu.read_events()
    kinds = [(e["event"], e.get("kind"), e.get("reason")) for e in events]
    i = kinds.index(("fault", "close", None))
    assert ("dac-zero", None, "connection closed") in kinds[i:]
    _check_log_prefix(path, 30, emulators)


def test_wall_clock_board_paces_the_loop(emulators):
    with SerialRig(emulators["wallclock"].url, dt=0.005) as rig:
        assert rig.info().clocked
        t0 = time.perf_counter()
        result = SampleLoop(rig).run(lambda k, x: 0, steps=40)
        elapsed = time.perf_counter() - t0
    assert result.reason == "done"
    # the board's clock paces the exchanges: 40 samples cannot take less than 40 periods
    assert elapsed >= 40 * 0.005 * 0.95
    assert result.timing.paced and result.timing.samples == 40


def test_sigint_during_a_move_commands_zero_and_keeps_the_log(emulators, tmp_path):
    emu = emulators["wallclock"]
    path = tmp_path / "move.csv"
    cmd = [sys.executable, "-m", "deadbeat.cli", "rig", "move", "--port", emu.url, "--target",
           "3000,1000", "--controller", "pd", "--duration", "60", "-o", str(path),
           "--watchdog", "2"]  # a shared machine may stall the host past the default 0.1 s
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None:
            if path.exists() and path.read_text().count("\n") > 60:
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert "interrupted" in err and "DAC at 0" in err
    log = read_log(path)
    assert log.rows >= 40
    np.testing.assert_array_equal(log.column("sample"), np.arange(log.rows))
    assert log.column("dac")[-1] == 0  # the last row records the command left: 0
    assert np.all(np.isfinite(log.column("motor")))
    events = emu.read_events()
    assert any(e["event"] == "dac-zero" and e["reason"] == "host SAFE" for e in events)
    with SerialRig(emu.url) as rig:
        assert rig.status().command == (0,)


def test_missed_ticks_on_a_clocked_board_stop_the_loop(emulators):
    def slow(k, x):
        if k >= 3:
            time.sleep(0.004)  # four 1 ms board ticks of work per sample
        return 0

    with SerialRig(emulators["wallclock"].url, dt=0.001) as rig:
        res = SampleLoop(rig, max_overruns=3).run(slow, steps=200)
        assert rig.ticks_missed >= 3 * 3
        assert rig.status().command == (0,)
    assert res.reason == "overrun" and res.samples < 20
    assert res.late[-3:].all()


def test_listen_address_rules():
    from deadbeat.hardware._emulator import parse_fault, parse_listen

    assert parse_listen("127.0.0.1:0") == ("127.0.0.1", 0)
    assert parse_listen("localhost:5555")[1] == 5555
    assert parse_listen("0.0.0.0:5555", allow_remote=True) == ("0.0.0.0", 5555)
    with pytest.raises(ValueError, match="loopback only"):
        parse_listen("0.0.0.0:5555")
    assert parse_fault("crc:15:3").count == 3 and parse_fault("close:2").kind == "close"
