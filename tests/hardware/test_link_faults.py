"""The rig link fails honestly: the cause first, no hang, no silent wrong count (issue 13).

Each class of the audit has its test here, and each keeps the good properties
under it: the DAC at 0 after every fault (the board confirms over STATUS), logs
whole and in order, nothing overwritten without --force.
"""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from deadbeat.cli import app
from deadbeat.errors import RigError
from deadbeat.hardware import (
    CounterUnwrapper,
    MoveAborted,
    SampleLoop,
    SerialRig,
    SimRig,
    move,
    test_run,
    wait_for_rest,
)
from deadbeat.hardware import _protocol as P
from deadbeat.hardware._emulator import HELLO_TIMEOUT, IDLE_TIMEOUT
from deadbeat.models import LogWriter, read_log

runner = CliRunner()
#: host silences that surely do not / surely do trip a 0.1 s watchdog, s: the board measures
#: from a frame's arrival, the host from its reply, a fraction of a millisecond apart; and the
#: emulator process, on a loaded machine, may notice late (tens of milliseconds)
WATCHDOG_EDGE = (0.095, 0.2)
#: hypothesis settings for tests that talk to an emulator process (slow, shared fixture)
LINK = settings(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _board_command(url: str) -> tuple[int, ...]:
    """The command the board holds, as it says itself."""
    with SerialRig(url) as rig:
        return rig.status().command


def _check_log(path, rows_at_least: int = 1):
    """A log that reads back whole: samples 0..N-1 in order, finite, ending at command 0."""
    log = read_log(path)
    assert log.rows >= rows_at_least
    np.testing.assert_array_equal(log.column("sample"), np.arange(log.rows))
    assert np.all(np.isfinite(log.column("motor"))) and np.all(np.isfinite(log.column("load")))
    return log


# The cause first --------------------------------------------------------------------------


def test_a_link_lost_mid_move_reports_the_fault_then_the_shutdown(emulators, tmp_path):
    emu = emulators["close"]  # closes the connection at its 30th EXCHANGE
    log = tmp_path / "move.csv"
    r = runner.invoke(app, ["rig", "move", "--port", emu.url, "--target", "3000,1000",
                            "--timeout", "0.05", "-o", str(log)])
    assert r.exit_code == 1, r.output
    err = r.stderr.strip()
    # one sentence: the move and the original fault first, then what the shutdown did
    assert err.startswith("failed: the pd move aborted at sample ")
    assert "waiting for the reply to EXCHANGE" in err and "the connection closed" in err
    assert err.index("the connection closed") < err.index("commanding 0 failed too")
    assert "so the board's watchdog stops the motor (it commands 0 after 0.1 s" in err
    assert err.endswith(f"log: {log}") and "\n" not in err
    emu.wait_event(lambda e: e["event"] == "dac-zero" and e["reason"] == "connection closed")
    _check_log(log)
    assert _board_command(emu.url) == (0,)


def test_a_link_lost_in_a_test_run_names_the_stage_and_the_fault(emulators, tmp_path):
    path = tmp_path / "test.csv"
    with SerialRig(emulators["close"].url, timeout=0.05) as rig:
        with pytest.raises(RigError) as err:
            test_run(rig, path)
    message = str(err.value)
    assert message.startswith("the test run's pre-move aborted at sample 29: lost the rig at ")
    assert "sending SAFE" not in message.split(";")[0]  # not the shutdown's own error first
    assert "the board's watchdog stops the motor" in message
    assert read_log(path).rows == 0  # the pre-move is not logged; the header is whole
    assert _board_command(emulators["close"].url) == (0,)


def test_a_fault_with_the_link_alive_says_the_dac_is_at_0(emulators, tmp_path):
    with SerialRig(emulators["drop"].url, timeout=0.05) as rig:
        with pytest.raises(RigError, match=r"^the pd move aborted at sample \d+: no valid reply "
                           r".* after 3 attempts: .*; DAC at 0$"):
            move(rig, None, target=(3000, 1000), controller="pd")
        assert rig.status().command == (0,)


# One idle client must not block the emulator ----------------------------------------------


def _hello(sock, seq=1):
    sock.sendall(P.encode_frame(P.MsgType.HELLO, seq, P.Hello(2, 5000, 0).pack()))
    dec = P.FrameDecoder()
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        for f in dec.feed(sock.recv(4096)):
            return f
    raise AssertionError("no HELLO reply")


def test_a_connection_that_sends_nothing_blocks_no_one(emulators):
    emu = emulators["idle"]
    with socket.create_connection(("127.0.0.1", emu.port), timeout=5.0) as idle:
        time.sleep(0.05)
        t0 = time.monotonic()
        with SerialRig(emu.url) as rig:  # served at once, beside the silent connection
            np.testing.assert_array_equal(rig.exchange(0), [0, 0])
        assert time.monotonic() - t0 < 0.5 * HELLO_TIMEOUT
        # and the silent one is closed once its time to say HELLO is up
        idle.settimeout(HELLO_TIMEOUT + 3.0)
        assert idle.recv(1) == b""
    emu.wait_event(lambda e: e["event"] == "disconnect" and e["why"].startswith("no HELLO"))


def test_a_host_that_only_said_hello_is_displaced_by_the_next(emulators):
    emu = emulators["idle"]
    with socket.create_connection(("127.0.0.1", emu.port), timeout=5.0) as idle:
        assert _hello(idle).type == P.MsgType.HELLO | P.MsgType.REPLY  # it holds the board
        t0 = time.monotonic()
        with SerialRig(emu.url) as rig:  # busy, then served once the holder is idle too long
            np.testing.assert_array_equal(rig.exchange(0), [0, 0])
        assert time.monotonic() - t0 < IDLE_TIMEOUT + 1.0
        idle.settimeout(2.0)
        assert idle.recv(4096) == b""  # the idle holder was closed
    emu.wait_event(lambda e: e["event"] == "disconnect" and "another host asked" in e["why"])


def test_an_active_host_keeps_the_board_and_another_is_told_it_is_busy(emulators):
    emu = emulators["idle"]
    stop = threading.Event()
    failures: list[BaseException] = []
    with SerialRig(emu.url) as active:
        def keep_busy():
            try:
                while not stop.is_set():
                    active.exchange(0)
                    time.sleep(0.005)
            except BaseException as exc:  # noqa: BLE001 (reported by the test)
                failures.append(exc)

        thread = threading.Thread(target=keep_busy)
        thread.start()
        try:
            with pytest.raises(RigError, match="busy error: another host holds the board"):
                SerialRig(emu.url, busy_wait=IDLE_TIMEOUT + 0.5)
        finally:
            stop.set()
            thread.join()
        assert not failures
        assert active.status().command == (0,)


# Resynchronization after a bad frame ------------------------------------------------------

#: a frame: (type, seq, payload)
_frames = st.lists(st.tuples(st.integers(0, 255), st.integers(0, 255), st.binary(max_size=30)),
                   min_size=1, max_size=6)
#: line noise: random bytes and false headers (A5 5A, type, seq, any length, some bytes)
_noise_piece = st.one_of(
    st.binary(max_size=12),
    st.builds(lambda t, s, n, tail: P.SYNC + bytes([t, s, n]) + tail, st.integers(0, 255),
              st.integers(0, 255), st.integers(0, 255), st.binary(max_size=20)),
)
_noise = st.lists(_noise_piece, max_size=3).map(b"".join)


def _wire(frames, noises):
    """The byte stream and where each real frame starts."""
    wire, starts = b"", []
    for (t, s, payload), noise in zip(frames, noises, strict=False):
        wire += noise
        starts.append(len(wire))
        wire += P.encode_frame(t, s, payload)
    return wire + noises[-1], starts


def _only_real_frames_are_valid(wire: bytes, starts) -> bool:
    """No false header in the noise happens to carry a valid CRC (2**-16 odds each)."""
    i = wire.find(P.SYNC)
    while i >= 0:
        if i not in starts and len(wire) - i >= P.MIN_FRAME:
            end = i + 7 + wire[i + 4]
            if end <= len(wire) and P.crc16(wire[i + 2 : end - 2]) == int.from_bytes(
                    wire[end - 2 : end], "big"):
                return False
        i = wire.find(P.SYNC, i + 1)
    return True


@settings(max_examples=300, deadline=None)
@given(frames=_frames, noise=st.lists(_noise, min_size=7, max_size=7),
       cuts=st.lists(st.integers(1, 40), max_size=20))
@example(frames=[(P.MsgType.READ, i, b"") for i in range(15)],
         noise=[b"\xa5\x5a\x02\x09\xff"] + [b""] * 6, cuts=[])  # the audit's case
def test_decoder_resynchronizes_after_any_false_header(frames, noise, cuts):
    from hypothesis import assume

    wire, starts = _wire(frames, noise + [b""] * max(0, len(frames) + 1 - len(noise)))
    assume(_only_real_frames_are_valid(wire, starts))
    d = P.FrameDecoder()
    got, at = [], 0
    for c in [*cuts, len(wire)]:
        got += d.feed(wire[at : at + c])
        at += c
    got += d.feed(wire[at:])
    valid = [(f.type, f.seq, f.payload) for f in got if f.crc_ok]
    assert valid == [tuple(f) for f in frames]
    # and a reader that reads what needed() says never waits past a frame's end
    d = P.FrameDecoder()
    got, at = [], 0
    while at < len(wire):
        n = d.needed()
        got += d.feed(wire[at : at + n])
        at += n
    assert [(f.type, f.seq, f.payload) for f in got if f.crc_ok] == [tuple(f) for f in frames]


def test_a_false_header_claiming_255_bytes_holds_nothing_back():
    frames = [P.encode_frame(P.MsgType.READ, i) for i in range(15)]
    d = P.FrameDecoder()
    got = d.feed(b"\x13\xa5\x5a\x02\x09\xff" + b"".join(frames))
    assert [f.seq for f in got] == list(range(15)) and all(f.crc_ok for f in got)
    assert d.false_headers == 1
    # a complete false frame: its CRC fails, the next byte is scanned again
    bogus = b"\xa5\x5a\x02\x09\x03" + frames[0][:5]  # claims 3 payload bytes + CRC: into a frame
    got = P.FrameDecoder().feed(bogus + b"".join(frames[1:]))
    assert [f.crc_ok for f in got][0] is False
    assert [f.seq for f in got if f.crc_ok] == list(range(1, 15))


def test_a_reader_expecting_a_reply_reads_its_frame_whole():
    reply = P.encode_frame(0x82, 9, P.CountsReply.pack_values(1, 0, [5, 6], 32))  # 20 bytes
    expect = (frozenset({0x82, P.MsgType.ERROR}), 9)
    d = P.FrameDecoder()
    assert d.needed(expect) == P.MIN_FRAME and d.feed(reply[:7]) == []
    assert d.needed(expect) == 13  # the rest at once: two reads a reply
    assert d.needed() == P.MIN_FRAME  # without the hint: no more than a frame that may start
    assert d.needed((frozenset({0x83}), 9)) == P.MIN_FRAME  # another reply: not trusted
    (f,) = d.feed(reply[7:])
    assert f.crc_ok and f.seq == 9


@settings(LINK, max_examples=12)
@given(noise=st.lists(_noise, min_size=16, max_size=16), kinds=st.lists(
    st.sampled_from([P.MsgType.READ, P.MsgType.STATUS, P.MsgType.EXCHANGE]), min_size=15,
    max_size=15))
@example(noise=[b"\xa5\x5a\x02\x09\xff"] + [b""] * 15, kinds=[P.MsgType.READ] * 15)
def test_the_board_answers_every_frame_among_line_noise(emulators, noise, kinds):
    from hypothesis import assume

    frames = [(k, 10 + i, P.pack_command([0]) if k == P.MsgType.EXCHANGE else b"")
              for i, k in enumerate(kinds)]
    wire, starts = _wire(frames, noise)
    assume(_only_real_frames_are_valid(wire, starts))
    with socket.create_connection(("127.0.0.1", emulators["lockstep"].port), timeout=2.0) as s:
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        assert _hello(s).type == P.MsgType.HELLO | P.MsgType.REPLY
        s.sendall(wire)
        dec, seqs = P.FrameDecoder(), []
        s.settimeout(0.5)
        try:
            while len(seqs) < len(frames):
                seqs += [f.seq for f in dec.feed(s.recv(4096)) if f.crc_ok]
        except TimeoutError:
            pass
    assert seqs == [seq for _, seq, _ in frames]  # every one answered, in order


# Late samples never turn into a wrong count ------------------------------------------------


@settings(max_examples=400, deadline=None)
@given(bits=st.integers(4, 16), data=st.data())
def test_late_reads_are_unwrapped_exactly_or_refused(bits, data):
    span = 1 << bits
    top = data.draw(st.integers(1, span // 2 - 1), label="top speed, counts a period")
    n = data.draw(st.integers(1, 150))
    speeds = data.draw(st.lists(st.integers(-top, top), min_size=n, max_size=n))
    truth = np.cumsum([data.draw(st.integers(-10**6, 10**6)), *speeds])
    gaps = data.draw(st.lists(st.integers(1, 16), min_size=1, max_size=40), label="read gaps")
    u = CounterUnwrapper(bits, ["c"], max_step=top)
    offset = int(u.update([int(truth[0]) % span])[0]) - int(truth[0])
    t = 0
    for gap in gaps:
        t += gap
        if t > n:
            break
        try:
            got = int(u.update([int(truth[t]) % span], periods=gap)[0])
        except RigError as exc:
            # refused only when a wrap cannot be told apart within the top speed
            assert 2 * top * gap >= span, exc
            assert "position is lost" in str(exc)
            break
        assert got - offset == truth[t]  # never a wrong count


def _full_speed_then_rest(rig, pauses, steps=80):
    """Zero, drive at -2047 with the host pausing at some samples, then come to rest."""
    wait_for_rest(rig)
    rig.zero()

    def policy(k, x):
        if k in pauses:
            time.sleep(pauses[k])  # the host is late (descheduled, a busy machine)
        return -2047

    SampleLoop(rig, max_overruns=steps).run(policy, steps=steps)
    wait_for_rest(rig)
    return rig.read()


#: the simulated rig's counters change by at most ~192,000 counts/s (backlash bounces at full
#: command, measured at 1 ms); a top speed above that is a true bound
SIMRIG_TOP_SPEED = 2.0e5
#: after "at rest" (0.1 s unchanged at command 0) the motor pulley may still drift within the
#: gearhead's backlash (120 counts) as the belt relaxes: counts either way
REST_CREEP = 130


@pytest.mark.parametrize("protocol, top_speed", [(1, None), (1, SIMRIG_TOP_SPEED), (2, None)])
@settings(LINK, max_examples=1)
@given(pauses=st.dictionaries(st.integers(30, 78), st.floats(0.0, 0.05), max_size=3))
@example(pauses={70: 0.035})  # 7 ticks at top speed: the old rule folded 4690 counts into 594
@example(pauses={70: 0.008})  # 2 ticks: within a wrap's reach only with the top speed known
def test_random_late_samples_never_mis_unwrap(emulators, protocol, top_speed, pauses):
    # version 1 carries the raw 12-bit counters (an older board, as the host sees it); the
    # truth is the board's own 32-bit count since the ZERO, read over version 2 afterwards
    emu = emulators["wallclock"]
    try:
        with SerialRig(emu.url, protocol=protocol, top_speed=top_speed) as rig:
            host = _full_speed_then_rest(rig, pauses)
    except RigError as exc:
        # read too late to tell a wrap: the run stops, says why, with the DAC at 0
        assert protocol == 1 and "position is lost" in str(exc), exc
        assert str(exc).endswith("DAC at 0")
        assert _board_command(emu.url) == (0,)
        return
    with SerialRig(emu.url, protocol=2) as rig:
        board = rig.read()
    # equal but for the creep after the host's last read (the pulleys settle within the
    # gearhead's backlash); a wrong unwrap is off by a whole 4096-count range
    assert np.all(np.abs(host - board) <= REST_CREEP), (host, board)


def test_an_old_board_read_too_late_at_speed_stops_with_the_dac_at_0(emulators):
    emu = emulators["v1wall"]
    with SerialRig(emu.url, top_speed=SIMRIG_TOP_SPEED) as rig, pytest.raises(RigError) as err:
        assert rig.protocol == 1
        _full_speed_then_rest(rig, {70: 0.05})  # 10 ticks at ~670 counts a tick
    message = str(err.value)
    # (at sample 70, unless the loaded machine stalled the host long enough before)
    assert re.match(r"at sample \d+: counter '(motor|load)' jumped from raw \d+ to \d+ in \d+ "
                    r"sample periods: at up to 1000 counts a period it may have moved ", message)
    assert "which a 12-bit counter cannot tell apart, so its position is lost" in message
    assert message.endswith("; DAC at 0")
    assert _board_command(emu.url) == (0,)


def test_a_top_speed_that_aliases_at_the_sample_period_is_refused(emulators):
    with pytest.raises(RigError, match=r"at a top speed of 500000 counts/s the rig's 12-bit "
                       r"counters move 2500 counts in a 5 ms period"):
        SerialRig(emulators["v1"].url, top_speed=5e5)


# Ctrl-C twice, and a host paused past the watchdog -----------------------------------------


def _rig_move_process(url, log, *extra):
    cmd = [sys.executable, "-m", "deadbeat.cli", "rig", "move", "--port", url, "--target",
           "3000,1000", "--controller", "pd", "--duration", "60", "-o", str(log), *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_rows(proc, log, rows, timeout=90.0, *, may_end=False) -> bool:
    """Wait until the log has ``rows`` lines; False if the process ended first (``may_end``)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if log.exists() and log.read_text().count("\n") > rows:
            return True
        time.sleep(0.01)
    if may_end and proc.poll() is not None:
        return False
    out, err = proc.communicate(timeout=10)
    raise AssertionError(f"the move ended before {rows} rows: {err}")


@pytest.mark.parametrize("gap", [0.003, 0.008, 0.03])  # the audit lost the message at 3-10 ms
def test_a_second_ctrl_c_exits_130_with_the_first_ones_message(emulators, tmp_path, gap):
    emu = emulators["wallclock"]
    log = tmp_path / "move.csv"
    # a long watchdog: on a shared machine the host may stall past the default 0.1 s, and this
    # test is about Ctrl-C (a stall past the watchdog is the test further down)
    proc = _rig_move_process(emu.url, log, "--watchdog", "2")
    try:
        _wait_rows(proc, log, 60)
        proc.send_signal(signal.SIGINT)
        time.sleep(gap)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert err.startswith("interrupted: the pd move was interrupted by Ctrl-C after ")
    assert "DAC at 0" in err
    _check_log(log, 40)
    assert _board_command(emu.url) == (0,)


def test_a_ctrl_c_while_the_rig_closes_keeps_the_first_message(monkeypatch):
    # deterministic: the first Ctrl-C mid-move, the second as the rig is closed afterwards
    calls = {"n": 0}
    real_exchange = SimRig.exchange

    def exchange(self, dac):
        calls["n"] += 1
        if calls["n"] == 40:
            signal.raise_signal(signal.SIGINT)
        return real_exchange(self, dac)

    def close(self):
        self.safe()
        signal.raise_signal(signal.SIGINT)

    monkeypatch.setattr(SimRig, "exchange", exchange)
    monkeypatch.setattr(SimRig, "close", close)
    before = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        r = runner.invoke(app, ["rig", "move", "--target", "3000,1000", "--duration", "5"])
    finally:
        signal.signal(signal.SIGINT, before)
    assert r.exit_code == 130
    assert r.stderr.startswith("interrupted: the pd move was interrupted by Ctrl-C after ")


def test_an_old_board_without_a_top_speed_says_how_to_read_it_late(emulators):
    with SerialRig(emulators["v1wall"].url) as rig:
        rig.read()
        time.sleep(0.03)  # 6 ticks: the old contract (1536 counts a tick) cannot tell a wrap
        with pytest.raises(RigError, match=r"position is lost; read it more often \(this board "
                           r"speaks protocol 1 \(raw counters\): the rig's top speed"):
            rig.read()


def test_emulator_protocol_option_is_checked():
    r = runner.invoke(app, ["rig", "emulate", "--protocol", "4"])
    assert r.exit_code == 2 and "--protocol must be one of 1, 2, 3, got 4" in r.stderr
    with pytest.raises(RigError, match=r"watchdog must be in 0\.\.65\.535 s"):
        SerialRig("socket://127.0.0.1:1", watchdog=70.0)


@pytest.mark.parametrize("args, message", [
    (["--top-speed", "-5"], "--top-speed must be a positive number of counts per second"),
    (["--top-speed", "1e5"], "--top-speed applies to a board or the emulator"),
    (["--watchdog", "0"], "--watchdog must be a number of seconds in 0.001..65.535, got 0"),
    (["--watchdog", "100"], "--watchdog must be a number of seconds in 0.001..65.535"),
    (["--watchdog", "1"], "--watchdog applies to a board or the emulator (--port URL)"),
])
def test_watchdog_option_bad_input_exits_2(args, message):
    r = runner.invoke(app, ["rig", "move", "--target", "1,2", *args])
    assert r.exit_code == 2, r.output
    assert message in r.stderr


def test_the_watchdog_asked_for_is_the_one_armed(emulators):
    with SerialRig(emulators["lockstep"].url, watchdog=0.75) as rig:
        assert rig.info().watchdog == 0.75
    emulators["lockstep"].wait_event(lambda e: e["event"] == "hello" and e["watchdog"] == 0.75)


def test_a_ctrl_c_outside_a_sample_loop_exits_130_saying_so(monkeypatch):
    from deadbeat.hardware import _move

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(_move, "wait_for_rest", interrupted)
    r = runner.invoke(app, ["rig", "move", "--target", "3000,1000"])
    assert r.exit_code == 130
    assert r.stderr.startswith("interrupted: interrupted by Ctrl-C (the rig was told to command 0")


class _PausingRig:
    """A SerialRig whose host falls silent for ``pause`` s before its ``at``-th exchange.

    ``gaps[i]`` is how long the host was silent before exchange ``i + 1`` (from the end
    of the one before), whatever the cause: the pause, or a stall of a loaded machine.
    """

    def __init__(self, rig, at, pause):
        self._rig, self._at, self._pause, self._n = rig, at, pause, 0
        self.gaps: list[float] = []
        self._last = None

    def exchange(self, dac):
        self._n += 1
        if self._n == self._at:
            time.sleep(self._pause)
        now = time.perf_counter()
        self.gaps.append(0.0 if self._last is None else now - self._last)
        try:
            return self._rig.exchange(dac)
        finally:
            self._last = time.perf_counter()

    def __getattr__(self, name):
        return getattr(self._rig, name)


@settings(LINK, max_examples=5)
@given(pause=st.floats(0.02, 0.4))
@example(pause=0.05)
@example(pause=0.25)
def test_a_pause_near_the_watchdog_is_reported_exactly_when_the_board_tripped(emulators, pause):
    with SerialRig(emulators["lockstep"].url, watchdog=0.1) as rig:
        trips = rig.status().watchdog_trips
        host = _PausingRig(rig, 21, pause)
        res = SampleLoop(host).run(lambda k, x: 800, steps=40)
        status = rig.status()
    tripped = status.watchdog_trips > trips  # the board's own account
    assert (res.reason == "watchdog") is tripped, (pause, res.message)
    long = [i + 1 for i, g in enumerate(host.gaps) if g > WATCHDOG_EDGE[1]]
    if long:  # silent well past the watchdog: the board must have tripped
        assert tripped, host.gaps
    if tripped:  # stopped at the reply after the first silence near the watchdog or longer
        near = [i + 1 for i, g in enumerate(host.gaps) if g > WATCHDOG_EDGE[0]]
        assert near, host.gaps  # the board trips only when the host was silent
        first = near[0]
        assert res.samples == first, (first, host.gaps)
        assert f"the board's watchdog commanded 0 before sample {first}" in res.message
        assert "longer than its 0.1 s watchdog" in res.message
    assert status.command == (0,)


def test_a_move_that_tripped_the_watchdog_is_not_judged_settled(emulators, tmp_path):
    log = tmp_path / "move.csv"
    with SerialRig(emulators["lockstep"].url) as rig:
        with pytest.raises(RigError, match=r"^the pd move aborted at sample \d+: the board's "
                           r"watchdog commanded 0 before sample \d+: the host was silent for up "
                           r"to 0\.\d+ s, longer than its 0\.1 s watchdog .* not the one "
                           r"asked for; DAC at 0; log: ") as err:
            move(_PausingRig(rig, 60, 0.3), None, target=(3000, 1000), controller="pd", log=log)
        assert rig.status().command == (0,)
    assert "settled" not in str(err.value)
    _check_log(log)


def test_a_client_paused_past_the_watchdog_exits_1_saying_so(emulators, tmp_path):
    emu = emulators["wallclock"]
    log = tmp_path / "move.csv"
    proc = _rig_move_process(emu.url, log)
    try:
        # (on a loaded machine the host may stall past the watchdog on its own first: the same)
        if _wait_rows(proc, log, 80, may_end=True):
            proc.send_signal(signal.SIGSTOP)
            time.sleep(0.4)  # four times the board's 0.1 s watchdog
            proc.send_signal(signal.SIGCONT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 1, (out, err)
    assert err.startswith("failed: the pd move aborted at sample ")
    assert "the board's watchdog commanded 0" in err and "longer than its 0.1 s watchdog" in err
    assert "overruns" not in out  # no summary judging the move
    log_data = _check_log(log, 2)
    assert log_data.column("dac")[-1] == 0
    emu.wait_event(lambda e: e["event"] == "dac-zero" and e["reason"].startswith("watchdog"))
    assert _board_command(emu.url) == (0,)


# A move that aborts makes session and demo exit non-zero ----------------------------------


def _slow_saturating(monkeypatch, seconds=0.02):
    """The saturating controller takes ``seconds`` a step, its move paced on the wall clock:
    too slow for the 5 ms loop, as the OSQP step was on a loaded machine (issue 12)."""
    from deadbeat.hardware import _session
    from deadbeat.synthesis import (
        CountsController,
        FrictionBacklashController,
        SaturatingController,
    )

    real_step, real_move = CountsController.step, _session.move

    def step(self, x):
        # the saturating move runs the rig controller on a rig model (its nonlinearities
        # identified), the linear saturating controller otherwise: either is slowed
        if isinstance(self.controller, (SaturatingController, FrictionBacklashController)):
            time.sleep(seconds)
        return real_step(self, x)

    def paced_move(rig, model, *, controller, **kw):
        if controller == "saturating":
            kw["realtime"] = True
        return real_move(rig, model, controller=controller, **kw)

    monkeypatch.setattr(CountsController, "step", step)
    monkeypatch.setattr(_session, "move", paced_move)


def test_session_exits_1_naming_the_aborted_move_after_its_report(monkeypatch, tmp_path):
    _slow_saturating(monkeypatch)
    out = tmp_path / "s"
    r = runner.invoke(app, ["rig", "session", "-o", str(out), "--duration", "1", "--json"])
    assert r.exit_code == 1, r.output
    err = r.stderr.strip()
    assert err.startswith("failed: the saturating move aborted at sample 5: 5 overruns in a row "
                          "(last period ")
    assert f"DAC at 0; log: {out / 'move-saturating.csv'}" in err
    assert err.endswith(f"the other moves and the report are in {out}")
    data = json.loads(r.stdout)  # the summary is still printed, the move left out of it
    assert set(data["moves"]) == {"pd", "deadbeat", "shaped"}
    assert set(data["aborted"]) == {"saturating"}
    assert (out / "report.html").is_file()
    log = _check_log(out / "move-saturating.csv", 6)  # the partial log is kept
    assert log.column("dac")[-1] == 0
    # the folder is not overwritten without --force
    r = runner.invoke(app, ["rig", "session", "-o", str(out)])
    assert r.exit_code == 2 and "not empty" in r.stderr


def test_demo_exits_1_naming_the_aborted_move(monkeypatch, tmp_path):
    from deadbeat.hardware import _demo

    real_move = _demo.move

    def aborting(rig, model, *, controller, log, **kw):
        if controller != "saturating":
            return real_move(rig, model, controller=controller, log=log, **kw)
        with LogWriter(log, ("sample",), {}, force=True) as w:  # a partial log
            w.append([0])
        raise RigError(f"the saturating move aborted at sample 7: 5 overruns in a row (last "
                       f"period 14.90 ms for 5 ms); DAC at 0; log: {log}")

    monkeypatch.setattr(_demo, "move", aborting)
    out = tmp_path / "demo"
    r = runner.invoke(app, ["demo", "-o", str(out), "--no-export"])
    assert r.exit_code == 1, r.output
    assert r.stderr.strip().startswith("failed: the saturating move aborted at sample 7: 5 "
                                       "overruns in a row")
    assert "the rest of the demo and its report are in" in r.stderr
    assert (out / "report.html").is_file() and (out / "move-saturating.csv").is_file()
    assert "saturating move aborted" in (out / "report.md").read_text()


def test_session_library_call_raises_with_the_result(monkeypatch, tmp_path):
    from deadbeat.hardware import session

    _slow_saturating(monkeypatch)
    with SimRig() as rig:
        with pytest.raises(MoveAborted, match="^the saturating move aborted at sample 5: ") as err:
            session(rig, tmp_path / "s", duration=1.0)
        assert rig.command.tolist() == [0]
    assert set(err.value.moves) == {"saturating"}
    assert set(err.value.result.moves) == {"pd", "deadbeat", "shaped"}
    assert err.value.result.report.is_file()
