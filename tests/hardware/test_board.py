"""The board firmware (export-c --board) and the on-board move (protocol version 3, issue 17).

The protocol and fault tests of test_emulator.py and test_link_faults.py run against
board-host as well as the emulator (conftest's ``emulators``); here: the export itself
(files, strict compilation, refusals), what only the C build has (its decoder checked
against the Python one, SIGINT, the loopback rule), and the on-board move against both
boards: armed, streamed, logged and judged as a host-run move, equal sample for sample
to the Python closed loop of the same controller on the same plant, refused when the
board's controller hash is not the host's.
"""

from __future__ import annotations

import json
import platform
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from deadbeat.cli import app
from deadbeat.errors import ArgumentError, RigError
from deadbeat.hardware import (
    LOG_COLUMNS,
    SampleLoop,
    SerialRig,
    board_controller,
    controller_fingerprint,
    move,
    settling,
    wait_for_rest,
)
from deadbeat.hardware import _protocol as P
from deadbeat.hardware._firmware import BOARD_CFLAGS, BOARD_FILES
from deadbeat.models import load_model, read_log
from deadbeat.synthesis import CountsController

from .conftest import NO_COMPILER, rig_like_model, start_emulators, stop_all

runner = CliRunner()
needs_cc = pytest.mark.skipif(NO_COMPILER is not None, reason=NO_COMPILER or "")
#: The move the on-board tests run: 3000 motor, 1000 load counts (the paper's Figs. 8-9).
TARGET = (3000, 1000)
#: Its length, s (the deadbeat law at 1300 DAC counts limit-cycles on the rig-like plant:
#: the comparison covers the whole run, not only up to a settled sample).
DURATION = 1.5


# The export --------------------------------------------------------------------------------


@needs_cc
def test_export_board_writes_the_firmware_and_it_compiles_strictly(tmp_path):
    out = tmp_path / "fw"
    r = runner.invoke(app, ["export-c", "experiment", "--controller", "deadbeat", "--board",
                            "-o", str(out), "--json"])
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    for name in BOARD_FILES:
        assert (out / name).is_file() and str(out / name) in data["files"], name
    assert data["board"]["controller_hash"] == f"{controller_fingerprint(load_model('experiment'), controller='deadbeat', umax=[1300.0]):016x}"  # noqa: E501
    assert data["board"]["build_command"] == f"make -C {out} board-host"
    # the core and the binding alone, under the strict flags with -pedantic
    check = subprocess.run(["make", "-C", str(out), "board-check"], capture_output=True,
                           text=True, timeout=300)
    assert check.returncode == 0, check.stderr
    assert BOARD_CFLAGS in check.stdout and "-pedantic" in BOARD_CFLAGS
    # the host build: the POSIX port says what it needs
    host = subprocess.run(["make", "-C", str(out), "board-host"], capture_output=True,
                          text=True, timeout=300)
    assert host.returncode == 0, host.stderr
    assert "-D_POSIX_C_SOURCE=200809L" in host.stdout and "warning" not in host.stderr.lower()
    assert (out / "board-host").is_file()
    # no floating point, no allocation in the core: it compiles without floating-point
    # registers at all, and calls nothing but the HAL, the controller binding and memcpy
    cc = shutil.which("cc") or shutil.which("gcc")
    obj = tmp_path / "core.o"
    if platform.machine() in ("x86_64", "AMD64", "aarch64", "arm64"):
        nofp = subprocess.run([cc, *BOARD_CFLAGS.split(), "-mgeneral-regs-only",
                               "-DDBFW_LOCKSTEP=1", "-DDBFW_FAULTS=1", "-I", str(out / "board"),
                               "-c", str(out / "board" / "dbfw_core.c"), "-o", str(obj)],
                              capture_output=True, text=True, timeout=120)
        assert nofp.returncode == 0, nofp.stderr
    else:
        subprocess.run([cc, *BOARD_CFLAGS.split(), "-I", str(out / "board"), "-c",
                        str(out / "board" / "dbfw_core.c"), "-o", str(obj)], check=True)
    nm = shutil.which("nm")
    if nm:
        undefined = set(subprocess.run([nm, "-u", str(obj)], capture_output=True, text=True,
                                       check=True).stdout.split()) - {"U"}
        assert all(u.startswith(("dbfw_hal_", "dbfw_ctl_")) or u in (
            "memcpy", "memmove", "memset", "memcmp") for u in undefined), undefined


@needs_cc
def test_export_board_with_float_and_a_prefix_compiles(tmp_path):
    out = tmp_path / "fw"
    r = runner.invoke(app, ["export-c", "experiment", "--controller", "deadbeat", "--board",
                            "--float", "--prefix", "arm_1", "--target", "3000,1000", "-o",
                            str(out)])
    assert r.exit_code == 0, r.output
    run = subprocess.run(["make", "-C", str(out), "board-host", "board-check"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    config = (out / "board" / "dbfw_config.h").read_text()
    assert '#define DBFW_NAME "arm_1: deadbeat on experiment' in config
    assert "3000.0, 1000.0" in (out / "board" / "host_plant.c").read_text()  # the endpoint


@pytest.mark.parametrize("args, message", [
    (["--controller", "sequence", "--x0", "1,0,0,0"], "--board runs a feedback controller"),
    (["--no-rig"], "--board runs the controller's rig step"),
])
def test_export_board_refuses_what_cannot_run_on_a_board(tmp_path, args, message):
    out = tmp_path / "fw"
    r = runner.invoke(app, ["export-c", "experiment", "--board", *args, "-o", str(out)])
    assert r.exit_code == 2, r.output
    assert message in r.stderr
    assert not out.exists()  # nothing written


def test_export_board_does_not_overwrite_without_force(tmp_path):
    out = tmp_path / "fw"
    (out / "board").mkdir(parents=True)
    (out / "board" / "dbfw_core.c").write_text("mine")
    r = runner.invoke(app, ["export-c", "experiment", "--board", "-o", str(out)])
    assert r.exit_code == 2 and "pass --force to overwrite" in r.stderr
    assert (out / "board" / "dbfw_core.c").read_text() == "mine"
    assert not (out / "Makefile").exists()  # refused before the controller was written
    r = runner.invoke(app, ["export-c", "experiment", "--board", "--force", "-o", str(out)])
    assert r.exit_code == 0 and (out / "board" / "dbfw_core.c").read_text() != "mine"


def test_the_fingerprint_changes_with_every_exported_parameter():
    m = load_model("experiment")
    base = {"controller": "deadbeat", "umax": [1300.0], "mode": None,
            "dac_range": (-2048, 2047)}
    h = controller_fingerprint(m, **base)
    assert h == controller_fingerprint(load_model("experiment"), **base) and 0 < h < 2**64
    A = np.array(m.A)
    A[1, 1] = np.nextafter(A[1, 1], 2.0)  # one ulp of one entry
    variants = [
        controller_fingerprint(type(m)(A, m.B, m.dt, m.states, m.inputs, m.meta), **base),
        controller_fingerprint(m, **{**base, "umax": [1299.0]}),
        controller_fingerprint(m, **{**base, "umax": None}),
        controller_fingerprint(m, **{**base, "dac_range": (-2048, 2046)}),
        controller_fingerprint(m, **{**base, "controller": "saturating", "mode": "robust"}),
        controller_fingerprint(m, **{**base, "controller": "saturating",
                                     "mode": "time-optimal"}),
    ]
    assert len({h, *variants}) == len(variants) + 1
    with pytest.raises(ArgumentError,
                       match="an on-board controller is one of deadbeat, saturating"):
        controller_fingerprint(m, controller="pd")


# The C decoder is the Python decoder ---------------------------------------------------------

_DECODER_MAIN = r"""
#include <stdio.h>
#include "dbfw_core.h"
#include "dbfw_controller.h"
#include "dbfw_hal.h"
/* the decoder alone: the rest of the board links against no-op stubs */
void dbfw_hal_read_counters(uint16_t raw[DBFW_N_COUNTERS]) { (void)raw; }
void dbfw_hal_write_dac(const int16_t dac[DBFW_N_DAC]) { (void)dac; }
int dbfw_hal_timer_start(uint32_t period_us) { (void)period_us; return 0; }
int dbfw_hal_serial_write(const uint8_t *data, uint16_t n) { (void)data; (void)n; return 0; }
uint16_t dbfw_hal_serial_room(void) { return 0; }
void dbfw_hal_serial_close(void) {}
void dbfw_hal_enter_critical(void) {}
void dbfw_hal_exit_critical(void) {}
void dbfw_hal_event(uint8_t e, int32_t a, int32_t b, const char *t) {
    (void)e; (void)a; (void)b; (void)t;
}
void dbfw_ctl_begin(const int32_t target[DBFW_N_COUNTERS]) { (void)target; }
int dbfw_ctl_step(const int32_t c[DBFW_N_COUNTERS], int16_t d[DBFW_N_DAC]) {
    (void)c; d[0] = 0; return 0;
}
static void on(void *ctx, const dbfw_frame *f) {
    int i;
    (void)ctx;
    printf("%u %u %u", (unsigned)f->type, (unsigned)f->seq, (unsigned)f->crc_ok);
    if (f->crc_ok) {
        printf(" ");
        for (i = 0; i < f->len; ++i) printf("%02x", f->payload[i]);
    }
    printf("\n");
}
int main(void) {
    dbfw_decoder d;
    int c;
    dbfw_decoder_init(&d);
    while ((c = getchar()) != EOF) dbfw_decoder_push(&d, (uint8_t)c, on, 0);
    return 0;
}
"""


@pytest.fixture(scope="module")
def c_decoder(board_build, tmp_path_factory):
    """A program that feeds stdin to the core's decoder and prints every frame it reports."""
    d = tmp_path_factory.mktemp("decoder")
    (d / "main.c").write_text(_DECODER_MAIN)
    cc = shutil.which("cc") or shutil.which("gcc")
    board = board_build.out_dir / "board"
    subprocess.run([cc, *BOARD_CFLAGS.split(), "-I", str(board), str(d / "main.c"),
                    str(board / "dbfw_core.c"), "-o", str(d / "decode")], check=True,
                   timeout=300)
    return d / "decode"


_frames = st.lists(st.tuples(st.integers(0, 255), st.integers(0, 255), st.binary(max_size=40)),
                   min_size=1, max_size=6)
_noise = st.lists(st.one_of(
    st.binary(max_size=12),
    st.builds(lambda t, s, n, tail: P.SYNC + bytes([t, s, n]) + tail, st.integers(0, 255),
              st.integers(0, 255), st.integers(0, 255), st.binary(max_size=30)),
    st.builds(lambda f, cut: f[:cut], _frames.map(lambda fs: P.encode_frame(*fs[0])),
              st.integers(1, 20)),  # a truncated real frame
), max_size=4).map(b"".join)


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frames=_frames, noise=st.lists(_noise, min_size=7, max_size=7))
def test_the_c_decoder_reports_exactly_the_python_decoders_frames(c_decoder, frames, noise):
    wire = b""
    for f, n in zip(frames, noise, strict=False):
        wire += n + P.encode_frame(*f)
    wire += noise[-1]
    out = subprocess.run([str(c_decoder)], input=wire, capture_output=True, timeout=30,
                         check=True).stdout.decode().splitlines()
    got = []
    for line in out:
        parts = line.split(" ")
        got.append((int(parts[0]), int(parts[1]), int(parts[2]),
                    (parts[3] if len(parts) > 3 else "") if parts[2] == "1" else None))
    # the board reads byte by byte: the Python decoder fed so reports the same frames, bad
    # checksums included (fed in larger chunks it may see a false header whole and report
    # its bad checksum too); the valid frames are the same however the bytes come
    d = P.FrameDecoder()
    one_by_one = [f for i in range(len(wire)) for f in d.feed(wire[i : i + 1])]
    assert got == [(f.type, f.seq, int(f.crc_ok), f.payload.hex() if f.crc_ok else None)
                   for f in one_by_one]
    whole = [(f.type, f.seq, 1, f.payload.hex()) for f in P.FrameDecoder().feed(wire)
             if f.crc_ok]
    assert [g for g in got if g[2]] == whole


# board-host, the program ---------------------------------------------------------------------


def _start(program, *args, tmp_path):
    events = tmp_path / "events.jsonl"
    proc = subprocess.Popen([str(program), "--listen", "127.0.0.1:0", "--events", str(events),
                             *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    port = int(line.split("127.0.0.1:")[1].split(" ")[0])
    return proc, port, events


def test_board_host_sigint_exits_cleanly_with_the_dac_at_0(board_build, tmp_path):
    proc, port, events = _start(board_build.program, tmp_path=tmp_path)
    try:
        rig = SerialRig(f"socket://127.0.0.1:{port}", watchdog=5.0)
        rig.exchange(-1500)
        assert rig.status().command == (-1500,)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "board-host stopped: DAC at 0" in err
    lines = [json.loads(x) for x in events.read_text().splitlines()]
    zero = [e for e in lines if e["event"] == "dac-zero" and e["reason"] == "board stopped"]
    assert zero and lines[-1]["event"] == "stopped" and lines[-1]["dac"] == 0
    with pytest.raises(RigError, match="lost the rig|no valid reply"):
        rig.exchange(0)  # the link went with the program
    rig._closed = True


@pytest.mark.parametrize("args, message", [
    (["--listen", "0.0.0.0:0"], "listens on loopback only"),
    (["--listen", "nonsense"], "--listen must be HOST:PORT"),
    (["--protocol", "4"], "--protocol must be one of 1, 2, 3"),
    (["--fault", "boom:1"], "--fault must be KIND:AT[:COUNT]"),
    (["--origin", "1"], "--origin must be one count per counter"),
    (["--bogus"], "unknown or incomplete option '--bogus'"),
])
def test_board_host_refuses_bad_options_with_exit_2(board_build, args, message):
    run = subprocess.run([str(board_build.program), *args], capture_output=True, text=True,
                         timeout=10)
    assert run.returncode == 2 and message in run.stderr, run.stderr


# The on-board move, against both boards ---------------------------------------------------------

#: names -> extra options, for both kinds of board (the emulator also gets the controller)
ON_BOARD = {"lockstep": ["--lockstep", "--reset-on-connect"], "wallclock": []}


@pytest.fixture(scope="module")
def _on_board_emulators(tmp_path_factory):
    d = tmp_path_factory.mktemp("onboard-emulators")
    path = rig_like_model().save(d / "rig-like.json")
    specs = {k: [*v, "--model", str(path), "--controller", "deadbeat"]
             for k, v in ON_BOARD.items()}
    emus = start_emulators(specs, d)
    yield emus
    stop_all(e.proc for e in emus.values())


@pytest.fixture(scope="module")
def _on_board_hosts(tmp_path_factory, board_build):
    boards = start_emulators(ON_BOARD, tmp_path_factory.mktemp("onboard-hosts"),
                             board_host=board_build.program)
    yield boards
    stop_all(e.proc for e in boards.values())


@pytest.fixture(params=["emulator", "board-host"])
def boards(request):
    """Boards that run the rig-like model's deadbeat controller on-board."""
    name = "_on_board_emulators" if request.param == "emulator" else "_on_board_hosts"
    return request.getfixturevalue(name)


def _python_closed_loop(url, model, *, target, steps, window, tol=25.0, rate_tol=2.0):
    """The exported controller's Python counterpart run by the host, sample by sample."""
    ctrl = CountsController(board_controller(model, controller="deadbeat", umax=[1300.0]),
                            target=target)
    calm = 0

    def policy(k, x):
        nonlocal calm
        u = ctrl.step(x)
        st_ = ctrl.state
        ok = np.max(np.abs(x - np.asarray(target))) <= tol and np.max(np.abs(st_[2:])) <= \
            rate_tol
        calm = calm + 1 if ok else 0
        return None if calm >= window else u

    with SerialRig(url) as rig:
        wait_for_rest(rig)
        rig.zero()
        ctrl.reset()
        return SampleLoop(rig).run(policy, steps=steps)


def test_an_on_board_move_is_the_python_closed_loop_sample_for_sample(boards, tmp_path):
    model = rig_like_model()
    log = tmp_path / "move.csv"
    with SerialRig(boards["lockstep"].url) as rig:
        assert rig.protocol == 3 and rig.info().controller_hash == controller_fingerprint(
            model, controller="deadbeat", umax=[1300.0])
        calls = []  # a progress callback: it reports the streamed samples, changes nothing
        res = move(rig, model, target=TARGET, controller="deadbeat", on_board=True,
                   duration=DURATION, log=log, progress=lambda *c: calls.append(c))
        assert rig.status().command == (0,)
    steps = round(DURATION / 0.005)
    assert calls[-1] == (res.commands.shape[0], steps, "deadbeat move on the board")
    ref = _python_closed_loop(boards["lockstep"].url, model, target=TARGET, steps=steps,
                              window=round(0.25 / 0.005))
    np.testing.assert_array_equal(res.counts, ref.counts)
    np.testing.assert_array_equal(res.commands, ref.commands)
    assert res.reason == ref.reason
    assert res.settled_step == settling(ref.counts, TARGET)
    assert res.peak_command == 1300 and res.meta["on_board"] is True
    # logged exactly as a host-run move: the same columns, a row per sample, 0 at the end
    data = read_log(log)
    assert data.meta["controller"] == "deadbeat" and data.meta["procedure"] == "move"
    assert list(data.columns) == list(LOG_COLUMNS)
    np.testing.assert_array_equal(data.column("sample"), np.arange(data.rows))
    np.testing.assert_array_equal(data.column("motor"), res.counts[:, 0])
    np.testing.assert_array_equal(data.column("dac")[:-1], res.commands[:, 0])
    assert data.column("dac")[-1] == 0
    events = [e["event"] for e in boards["lockstep"].read_events()]
    assert "arm" in events and "move-end" in events


def test_an_on_board_move_that_settles_stops_on_the_board(boards):
    # a move along the rigid-body direction small enough for the limit: the law settles
    model = rig_like_model()
    with SerialRig(boards["lockstep"].url) as rig:
        res = move(rig, model, target=(0, 0), controller="deadbeat", on_board=True,
                   duration=2.0)
    assert res.reason == "stopped" and res.settled_step == 0
    assert res.counts.shape[0] == round(0.25 / 0.005)  # settled 0.25 s (as the host rule), stopped


def test_the_on_board_cli_move_prints_and_logs_like_a_host_run_move(boards, tmp_path):
    path = rig_like_model().save(tmp_path / "rig-like.json")
    log = tmp_path / "move.csv"
    r = runner.invoke(app, ["rig", "move", "--port", boards["lockstep"].url, "--target",
                            "3000,1000", "--on-board", "--model", str(path), "--controller",
                            "deadbeat", "--duration", "0.5", "-o", str(log), "--json"])
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    assert data["on_board"] is True and data["samples"] == 100 and data["reason"] == "done"
    assert read_log(log).rows == 101


def test_a_stale_board_is_refused(boards, tmp_path):
    # the host's model differs from the board's by one parameter: another hash
    model = rig_like_model()
    other = type(model)(model.A, model.B * 1.01, model.dt, model.states, model.inputs,
                        model.meta)
    with SerialRig(boards["lockstep"].url) as rig:
        for m, kw, why in [(other, {}, "B"), (model, {"umax": 1000.0}, "umax")]:
            with pytest.raises(RigError, match=r"runs another controller than this host "
                               r"expects: the board's hash is [0-9a-f]{16} .*re-export") as err:
                move(rig, m, target=TARGET, controller="deadbeat", on_board=True, **kw)
            assert f"{rig.info().controller_hash:016x}" in str(err.value), why
        with pytest.raises(ArgumentError, match="an on-board move runs the board's own controller"):
            move(rig, model, target=TARGET, controller="pd", on_board=True)
        with pytest.raises(ArgumentError, match="must be whole counts"):
            move(rig, model, target=(3000.5, 1000), controller="deadbeat", on_board=True)
        assert rig.status().command == (0,)
    path = other.save(tmp_path / "other.json")
    r = runner.invoke(app, ["rig", "move", "--port", boards["lockstep"].url, "--target",
                            "3000,1000", "--on-board", "--model", str(path), "--controller",
                            "deadbeat"])
    assert r.exit_code == 1 and "runs another controller" in r.stderr


def test_a_board_without_a_controller_or_an_old_host_has_no_on_board_move(emulators):
    model = rig_like_model()
    url = emulators["lockstep"].url
    with SerialRig(url, protocol=2) as rig:  # a version-2 link knows no on-board move
        with pytest.raises(RigError, match="runs no on-board controller"):
            move(rig, model, target=TARGET, controller="deadbeat", on_board=True)
    if emulators.kind == "emulator":  # the plain emulator runs none
        with SerialRig(url) as rig:
            assert rig.protocol == 3 and rig.info().controller_hash is None
            with pytest.raises(RigError, match="runs no on-board controller"):
                rig.arm(TARGET, max_samples=10, tol=25, rate_tol=2, settle_samples=0)


def test_a_lost_sample_is_sent_again_when_the_host_asks(boards):
    with SerialRig(boards["lockstep"].url) as rig:
        rig.zero()
        rig.arm(TARGET, max_samples=40, tol=25, rate_tol=2, settle_samples=0)
        samples = []
        while not samples or not samples[-1].end:
            samples += rig.receive_samples(1.0)
        assert [s.sample for s in samples] == list(range(41)) and samples[-1].end == P.End.DONE
        # ask for the last 20 again, as after a garbled frame: the board still keeps them
        rig._next_sample = 21
        rig._unwrap.reset()
        again, empty = [], 0
        while not again or not again[-1].end:
            got = rig.receive_samples(0.5)  # (an empty wait ends with asking again)
            empty += not got
            assert empty <= 2, "the board did not send the samples again"
            again += got
    assert [s.sample for s in again] == list(range(21, 41))
    np.testing.assert_array_equal([s.command for s in again], [s.command for s in samples[21:]])


def test_ctrl_c_during_an_on_board_move_stops_the_board(boards, tmp_path):
    path = rig_like_model().save(tmp_path / "rig-like.json")
    log = tmp_path / "move.csv"
    board = boards["wallclock"]
    cmd = [sys.executable, "-m", "deadbeat.cli", "rig", "move", "--port", board.url, "--target",
           "3000,1000", "--on-board", "--model", str(path), "--controller", "deadbeat",
           "--duration", "60", "-o", str(log), "--watchdog", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None:
            if log.exists() and log.read_text().count("\n") > 80:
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
    data = read_log(log)
    np.testing.assert_array_equal(data.column("sample"), np.arange(data.rows))
    assert data.column("dac")[-1] == 0
    ends = [e for e in board.read_events() if e["event"] == "move-end"]
    assert ends and ends[-1]["end"] == "host SAFE"
    with SerialRig(board.url) as rig:
        assert rig.status().command == (0,)


def test_a_host_silent_during_an_on_board_move_trips_the_watchdog(boards):
    board = boards["wallclock"]
    with SerialRig(board.url, watchdog=0.1) as rig:
        trips = rig.status().watchdog_trips
        rig.zero()
        rig.arm(TARGET, max_samples=100000, tol=25, rate_tol=2, settle_samples=0)
        got = rig.receive_samples(0.05)
        assert got and not got[-1].end
        acked = rig._acked  # the host has acknowledged the samples before this one
        time.sleep(0.4)  # the host stops acknowledging: the board must stop the move itself
        samples = list(got)
        while not samples[-1].end:
            more = rig.receive_samples(0.5)
            assert more, "no end of the move"
            samples += more
        status = rig.status()
    assert samples[-1].end == P.End.WATCHDOG and samples[-1].command.tolist() == [0]
    assert status.command == (0,) and status.watchdog_trips == trips + 1
    # the silence began after the last acknowledged sample's tick (or the ARM, the tick
    # before sample 0), and lasted 0.1 s
    began = samples[acked - 1].tick if acked else samples[0].tick - 1
    silent = (samples[-1].tick - began) * 0.005
    assert 0.1 - 0.005 <= silent < 0.4, silent



@needs_cc
def test_a_nonlinear_plant_is_board_hosts_hardware_too(tmp_path):
    # the API can pair a counts controller with an energy model's plant step (same sizes):
    # the board's glue then runs the casadi integrator of the mechanical model as hardware
    from deadbeat.hardware import write_board
    from deadbeat.models import library_path, load_energy_model
    from deadbeat.synthesis import export_c

    m = load_model("experiment")
    out = tmp_path / "nl"
    r = export_c(m, out_dir=out, mechanical=load_energy_model(library_path("belt-drive")))
    write_board(r, m)
    subprocess.run(["make", "-s", "-C", str(out), "board-host"], check=True, timeout=600,
                   capture_output=True)
    proc, port, _ = _start(out / "board-host", "--lockstep", tmp_path=tmp_path)
    try:
        with SerialRig(f"socket://127.0.0.1:{port}") as rig:
            # (belt-drive's input is a torque in N m, its positions radians: 20 samples at
            # 2000 N m turn the drive pulley a few radians, a few whole "counts")
            counts = [rig.exchange(2000) for _ in range(20)][-1]
        assert counts[0] > 0
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=10)
    assert 'return "nonlinear";' in (out / "board" / "host_plant.c").read_text()


def test_rig_session_runs_unchanged_against_board_host(_board_hosts, tmp_path):
    # the operator's whole procedure over the wire: test run, identification, four moves
    out = tmp_path / "session"
    r = runner.invoke(app, ["rig", "session", "--port", _board_hosts["lockstep"].url, "-o",
                            str(out), "--json"])
    assert r.exit_code == 0, r.output
    data = json.loads(r.stdout)
    assert set(data["moves"]) == {"pd", "deadbeat", "saturating", "shaped"}
    # the rig-like plant's belt mode is 22.3 samples (0.1115 s): identified from 41 samples
    assert data["belt_period"] == pytest.approx(22.3 * 0.005, rel=0.15)
    assert data["moves"]["saturating"]["settled_step"] is not None
    assert (out / "report.html").is_file() and read_log(out / "test-run.csv").rows == 41
    with SerialRig(_board_hosts["lockstep"].url) as rig:
        assert rig.status().command == (0,)
