"""Real time: ``rig move --controller saturating`` and ``rig session`` on the wall-clock emulator.

The emulator runs in its own process (``deadbeat rig emulate --listen``, no
``--lockstep``: its board clock paces the 5 ms loop), and the operator's commands
run as a user runs them, each in its own process. A sample is late when the loop
misses the board's tick; the loop stops a run after five in a row, and a session whose
run stopped exits 1. The controller must never be the cause: its own time for every
sample, measured by replaying the logged counts through the same controller (which must
reproduce every logged DAC command), stays far below the period. A run stopped by late
samples (or by the board's watchdog, a host that was silent too long) is run again only
when its partial log shows that every late sample came after a controller step well
within its share: then the machine, not the controller, made it late.

Both saturation-aware controllers are covered: the linear one (a model identified from
the paper's test run) and the rig controller (a model from ``deadbeat rig identify``, with
the rig's friction, backlash and drive: the release controller, whose plan is made before
the loop and whose braking samples each solve a re-plan).
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from deadbeat.models import load_model, read_log
from deadbeat.synthesis import (
    CountsController,
    FrictionBacklashController,
    ReleaseController,
    SaturatingController,
)

DT = 0.005
#: The controller's share of the period at most, per sample: a sample is late when the work
#: between two ticks (the controller, the link's exchange, the loop's own bookkeeping) outlasts
#: the period; the controller must leave 2 ms of the 5 ms for the rest, 16 times the round trip
#: the rig_loop benchmark measures (0.12 ms), so that it alone never makes a sample late.
CONTROLLER_SHARE = 0.6
#: The replay is timed this many times, per sample the fastest: the controller's own cost,
#: not the moments the shared machine gave its core to another process.
REPLAYS = 5
READY_TIMEOUT = 90.0
COMMAND_TIMEOUT = 900.0
#: ``rig move`` runs with this many late samples in a row allowed (the default stops at 5), so
#: that the shared machine cannot stop it and every sample is attributed to its cause.
MACHINE_OVERRUNS = 1000
#: The board's watchdog asked for, s: a loaded shared machine can pause a process for more
#: than the emulator's default 0.1 s (the README's limitation); a trip is still attributed.
WATCHDOG = 1.0
#: A run stopped by the machine (and only by it) is run again, at most this many times in all.
ATTEMPTS = 3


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


def deadbeat(*args: str) -> tuple[int, dict | None, str]:
    """Run ``deadbeat ARGS --json`` in its own process: exit code, its JSON (if any), stderr."""
    proc = subprocess.run([sys.executable, "-m", "deadbeat.cli", *args, "--json"],
                          capture_output=True, text=True, timeout=COMMAND_TIMEOUT)
    data = json.loads(proc.stdout) if proc.stdout.strip().startswith("{") else None
    return proc.returncode, data, proc.stderr


def _controller_for(log_meta: dict, model_path: Path):
    """The move's saturating controller, rebuilt from its log and the model it ran."""
    model = load_model(str(model_path))
    if log_meta.get("rig_controller") == "release":
        ctrl = ReleaseController(model, umax=log_meta["umax"], horizon=log_meta["horizon"])
        assert list(ctrl.nonlinearities.coulomb) == log_meta["coulomb"]
        return ctrl
    if log_meta.get("rig_controller") == "friction-backlash":
        ctrl = FrictionBacklashController(model, umax=log_meta["umax"],
                                          feedback_horizon=log_meta["feedback_horizon"])
        assert list(ctrl.nonlinearities.coulomb) == log_meta["coulomb"]
        return ctrl
    ctrl = SaturatingController(model, umax=log_meta["umax"], mode=log_meta["mode"],
                                terminal_horizon=log_meta["terminal_horizon"], uncertainty=None)
    np.testing.assert_allclose(ctrl.terminal_gain, log_meta["terminal_gain"], rtol=1e-12)
    return ctrl


def replay(log_path: Path, model_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The move's controller on the logged counts: its DAC command and its own time per sample.

    Its time is the fastest of :data:`REPLAYS` replays.
    """
    log = read_log(log_path)
    meta = log.meta
    rig = meta["rig"]
    counts_ctrl = CountsController(_controller_for(meta, model_path), target=meta["target"],
                                   dac_range=(rig["dac_min"], rig["dac_max"]))
    counts = log.select(["motor", "load"]).astype(np.int64)[:-1]  # the last row: the stop
    runs = []
    for _ in range(REPLAYS):
        counts_ctrl.reset()
        prepare = getattr(counts_ctrl.controller, "prepare", None)
        if prepare is not None:  # as the move does, before its loop's clock starts
            prepare(np.r_[counts[0] - np.asarray(meta["target"]), 0.0, 0.0])
        dac, spent = [], []
        for row in counts:
            t0 = time.perf_counter()
            dac.append(int(counts_ctrl.step(row)[0]))
            spent.append(time.perf_counter() - t0)
        runs.append(spent)
    return np.array(dac, dtype=np.int64), np.min(np.array(runs), axis=0)


def late_samples(log_path: Path) -> np.ndarray:
    """The rows of a log taken after the board's tick."""
    if not log_path.is_file():
        return np.zeros(0, dtype=int)
    log = read_log(log_path)
    return np.flatnonzero(log.column("late").astype(bool))


def controller_caused(log_path: Path, model_path: Path | None) -> list[str]:
    """The late samples of a log that a controller step too slow could have caused.

    ``model_path`` None: a run whose policy costs microseconds (the test runs, the PD,
    deadbeat and shaped laws): none. Otherwise the replay must take the move's own
    decisions, its slowest step stay within the controller's share, and every late sample
    follow a step within it.
    """
    if model_path is None:
        return []
    log = read_log(log_path)
    logged = log.column("dac").astype(np.int64)[:-1]
    dac, spent = replay(log_path, model_path)
    np.testing.assert_array_equal(dac, logged)  # the replay took the move's own decisions
    budget = CONTROLLER_SHARE * DT
    problems = []
    if spent.max() >= budget:
        problems.append(f"the controller took {spent.max() * 1e3:.2f} ms at sample "
                        f"{int(spent.argmax())} of {log_path.name}")
    # a sample is late when the work since the previous tick (the previous sample's
    # controller step and the exchange) missed the next one
    for k in late_samples(log_path):
        if k > 0 and k - 1 < spent.size and spent[k - 1] >= budget:
            problems.append(f"sample {k} of {log_path.name} was late after a "
                            f"{spent[k - 1] * 1e3:.2f} ms step")
    return problems


@pytest.fixture(scope="module")
def paper_model(wall_clock_emulator, tmp_path_factory):
    """A model identified from the paper's test run on the emulator, as an operator gets one."""
    work = tmp_path_factory.mktemp("identify")
    for _ in range(ATTEMPTS):
        code, _, err = deadbeat("rig", "test-run", "--port", wall_clock_emulator,
                                "--watchdog", str(WATCHDOG), "-o", str(work / "test.csv"),
                                "--force")
        if code == 0:
            break
        # the test run's policy (the PD law) costs microseconds: only the machine stops it
        assert "overruns in a row" in err or "watchdog" in err, err
    assert code == 0, err
    code, _, err = deadbeat("identify", str(work / "test.csv"), "--robust", "-o",
                            str(work / "model.json"))
    assert code == 0, err
    return work / "model.json"


@pytest.fixture(scope="module")
def rig_model(tmp_path_factory):
    """A model with the rig's friction and backlash: ``deadbeat rig identify`` on the simulated
    rig the emulator runs (its default configuration).

    The identification is this test's input, not its subject: its friction fit refuses a run
    with late samples (a loaded host), which a shared machine makes likely on the wall clock.
    """
    work = tmp_path_factory.mktemp("rig-identify")
    code, data, err = deadbeat("rig", "identify", "--port", "sim", "-o", str(work / "rig.json"),
                               "--force")
    assert code == 0, err
    assert data["backlash"] > 0 and data["coulomb"]["increasing"] > 0
    return work / "rig.json"


def _move(emulator, model_path: Path, log: Path) -> dict:
    for _ in range(ATTEMPTS):
        code, data, err = deadbeat(
            "rig", "move", "--port", emulator, "--model", str(model_path), "--controller",
            "saturating", "--target", "3000,1000", "--duration", "3", "--max-overruns",
            str(MACHINE_OVERRUNS), "--watchdog", str(WATCHDOG), "-o", str(log), "--force")
        if code == 0:
            return data
        # Only the machine may stop it, and the partial log must show that it did (no slow
        # controller step): the watchdog (the host silent for a second), or the soft travel
        # limit after late samples (a late sample holds a full command for more than a
        # period, and the move then overshoots its plan); a travel-limit abort in a run
        # without a late sample is the controller's and fails here.
        machine = "watchdog" in err or ("soft travel limit" in err
                                        and late_samples(log).size > 0)
        assert machine, err
        assert controller_caused(log, model_path) == [], err
    raise AssertionError(f"the move was stopped {ATTEMPTS} times by the machine: {err}")


@pytest.mark.parametrize("which", ["linear", "rig"])
def test_rig_move_saturating_keeps_the_5ms_loop(wall_clock_emulator, paper_model, rig_model,
                                                which, tmp_path):
    model_path = paper_model if which == "linear" else rig_model
    log = tmp_path / "move.csv"
    data = _move(wall_clock_emulator, model_path, log)
    assert data["timing"]["paced"] and data["timing"]["dt"] == DT
    assert data["peak_command"] <= 1300 and data["reason"] in ("stopped", "done")
    assert data["samples"] >= 50  # a whole move, not a few samples
    assert math.isfinite(data["bound_steps"]) and data["bound_source"] == "model"
    assert controller_caused(log, model_path) == []
    meta = read_log(log).meta
    assert meta["rig_controller"] == ("release" if which == "rig" else "linear")


#: What a session's one-sentence failure names, and the log it points to.
_ABORT = re.compile(r"(the (?:nonlinearity )?test run|the (\w+) move)(?:'s [\w ]+)? aborted")


def test_rig_session_finishes_every_move(wall_clock_emulator, tmp_path):
    # the session stops a run after 5 late samples in a row and then exits 1 naming it; when
    # that happens, every late sample of every partial log must be the machine's (the
    # controllers' steps within their share), and the session is run again
    reasons = []
    for attempt in range(ATTEMPTS):
        out = tmp_path / f"session-{attempt}"
        code, data, err = deadbeat("rig", "session", "--port", wall_clock_emulator,
                                   "--watchdog", str(WATCHDOG), "-o", str(out))
        # the session's saturating move runs the linear saturating controller on model.json
        # (the rig controller stops no closer yet: docs/rig-control.md)
        design = out / "model.json"
        problems = []
        if design.is_file() and (out / "move-saturating.csv").is_file():
            problems = controller_caused(out / "move-saturating.csv", design)
        assert problems == [], problems
        if code == 0:
            break
        assert code == 1, err
        assert _ABORT.search(err), err
        assert "overruns in a row" in err or "watchdog" in err, err  # stopped by lateness
        reasons.append(err.strip())
    else:
        raise AssertionError(f"the machine stopped every session: {reasons}")
    assert set(data["moves"]) == {"pd", "deadbeat", "saturating", "shaped"}, data["notes"]
    sat = data["moves"]["saturating"]
    assert sat["peak_command"] <= 1300 and sat["reason"] in ("stopped", "done")
    assert sat["log"] == str(out / "move-saturating.csv")
    if data["rig_model"] is None:
        # the nonlinearity test run came out with late samples (the machine's): the session
        # carries on without the rig model and says why
        assert any("were late" in note for note in data["notes"]), data["notes"]
    else:
        assert data["rig_model"] == str(out / "rig-model.json")
    assert read_log(out / "move-saturating.csv").meta["rig_controller"] == "linear"
