"""Real time: ``rig move --controller saturating`` and ``rig session`` on the wall-clock emulator.

The emulator runs in its own process (``deadbeat rig emulate --listen``, no
``--lockstep``: its board clock paces the 5 ms loop), and the operator's commands
run as a user runs them, each in its own process. A sample is late when the loop
misses the board's tick; the loop stops a move after five in a row. The
controller must never be the cause: its own time for every sample, measured by
replaying the logged counts through the same controller (which must reproduce
every logged DAC command), stays far below the period, so that a late sample on
this shared machine can only come from the machine.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from deadbeat.models import load_model, read_log
from deadbeat.synthesis import CountsController, SaturatingController

DT = 0.005
#: The controller's share of the period at most, per sample: a sample is late when the work
#: between two ticks (the controller, the link's exchange, the loop's own bookkeeping) outlasts
#: the period; the controller must leave 2 ms of the 5 ms for the rest, 16 times the round trip
#: the rig_loop benchmark measures (0.12 ms), so that it alone never makes a sample late. (The
#: benchmarks hold it to 2 ms a step on the library's moves; here the model is identified
#: from a 41-sample test run on a loaded machine, and the plant differs from it more.)
CONTROLLER_SHARE = 0.6
#: The replay is timed this many times, per sample the fastest: the controller's own cost,
#: not the moments the shared machine gave its core to another process.
REPLAYS = 5
READY_TIMEOUT = 90.0
COMMAND_TIMEOUT = 600.0
#: ``rig move`` runs with this many late samples in a row allowed (the default stops at 5), so
#: that the shared machine cannot stop it and every sample is attributed to its cause.
MACHINE_OVERRUNS = 1000
#: A session whose saturating move the machine (not the controller) stopped is run again, at
#: most this many times in all.
SESSION_ATTEMPTS = 3


@pytest.fixture(scope="module")
def wall_clock_emulator(tmp_path_factory):
    """``deadbeat rig emulate --listen 127.0.0.1:0`` (wall clock) in its own process."""
    events = tmp_path_factory.mktemp("emulator") / "events.jsonl"
    proc = subprocess.Popen([sys.executable, "-m", "deadbeat.cli", "rig", "emulate", "--listen",
                             "127.0.0.1:0", "--events", str(events)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + READY_TIMEOUT
        line = ""
        while time.monotonic() < deadline and proc.poll() is None:
            line = proc.stdout.readline()
            if "listening on" in line:
                break
        match = re.search(r"listening on 127\.0\.0\.1:(\d+)", line)
        assert match, f"the emulator said {line!r}"
        yield f"socket://127.0.0.1:{match.group(1)}"
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
        proc.stdout.close()
        proc.stderr.close()


def deadbeat(*args: str) -> dict:
    """Run ``deadbeat ARGS --json`` in its own process; the JSON it printed."""
    proc = subprocess.run([sys.executable, "-m", "deadbeat.cli", *args, "--json"],
                          capture_output=True, text=True, timeout=COMMAND_TIMEOUT)
    assert proc.returncode == 0, (args, proc.stderr)
    return json.loads(proc.stdout)


def replay(log_path: Path, model) -> tuple[np.ndarray, np.ndarray]:
    """The move's saturating controller, rebuilt from its log, on the logged counts.

    Returns the DAC command it gives for each sample and its own time for each, s
    (the fastest of :data:`REPLAYS` replays).
    """
    log = read_log(log_path)
    meta = log.meta
    ctrl = SaturatingController(model, umax=meta["umax"], mode=meta["mode"],
                                terminal_horizon=meta["terminal_horizon"], uncertainty=None)
    np.testing.assert_allclose(ctrl.terminal_gain, meta["terminal_gain"], rtol=1e-12)
    rig = meta["rig"]
    counts_ctrl = CountsController(ctrl, aim=meta["target"],
                                   dac_range=(rig["dac_min"], rig["dac_max"]))
    counts = log.select(["motor", "load"]).astype(np.int64)[:-1]  # the last row: the stop
    runs = []
    for _ in range(REPLAYS):
        counts_ctrl.reset()
        dac, spent = [], []
        for row in counts:
            t0 = time.perf_counter()
            dac.append(int(counts_ctrl.step(row)[0]))
            spent.append(time.perf_counter() - t0)
        runs.append(spent)
    return np.array(dac), np.min(np.array(runs), axis=0)


def assert_no_overrun_caused_by_the_controller(log_path: Path, model) -> None:
    """Every late sample of the move's log had the controller well within its share."""
    log = read_log(log_path)
    logged = log.column("dac").astype(np.int64)[:-1]
    late = log.column("late").astype(bool)[:-1]
    dac, spent = replay(log_path, model)
    np.testing.assert_array_equal(dac, logged)  # the replay took the move's own decisions
    budget = CONTROLLER_SHARE * DT
    assert spent.max() < budget, (
        f"the controller took {spent.max() * 1e3:.2f} ms at sample {int(spent.argmax())}")
    # a sample is late when the work since the previous tick (the previous sample's
    # controller step and the exchange) missed the next one: where the machine made any,
    # the controller's part was well within its share
    for k in np.flatnonzero(late):
        assert k == 0 or spent[k - 1] < budget, k


@pytest.fixture(scope="module")
def rig_model(wall_clock_emulator, tmp_path_factory):
    """A model identified from a test run on the emulator, as an operator gets one."""
    work = tmp_path_factory.mktemp("identify")
    deadbeat("rig", "test-run", "--port", wall_clock_emulator, "-o", str(work / "test.csv"))
    deadbeat("identify", str(work / "test.csv"), "--robust", "-o", str(work / "model.json"))
    return work / "model.json"


def test_rig_move_saturating_keeps_the_5ms_loop(wall_clock_emulator, rig_model, tmp_path):
    log = tmp_path / "move.csv"
    data = deadbeat("rig", "move", "--port", wall_clock_emulator, "--model", str(rig_model),
                    "--controller", "saturating", "--target", "3000,1000", "--duration", "3",
                    "--max-overruns", str(MACHINE_OVERRUNS), "-o", str(log))
    assert data["timing"]["paced"] and data["timing"]["dt"] == DT
    assert data["peak_command"] <= 1300 and data["reason"] in ("stopped", "done")
    assert data["samples"] >= 100  # a whole move, not a few samples
    assert_no_overrun_caused_by_the_controller(log, load_model(str(rig_model)))


def test_rig_session_finishes_every_move(wall_clock_emulator, tmp_path):
    # the session stops a move after 5 late samples in a row; when that happens to the
    # saturating move, its partial log must show that the machine, not the controller, made
    # them late, and the session is run again
    for attempt in range(SESSION_ATTEMPTS):
        out = tmp_path / f"session-{attempt}"
        data = deadbeat("rig", "session", "--port", wall_clock_emulator, "-o", str(out))
        model = load_model(data["model"])
        log = out / "move-saturating.csv"
        assert_no_overrun_caused_by_the_controller(log, model)
        if "saturating" in data["moves"]:
            break
        assert any("saturating move failed" in n and "overruns in a row" in n
                   for n in data["notes"]), data["notes"]
    assert set(data["moves"]) == {"pd", "deadbeat", "saturating", "shaped"}, data["notes"]
    sat = data["moves"]["saturating"]
    assert sat["peak_command"] <= 1300 and sat["reason"] in ("stopped", "done")
    assert sat["log"] == str(log)
