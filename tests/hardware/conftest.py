"""Boards started as separate processes on loopback (free ports, bounded waits, cleanup).

Two kinds of board speak the rig protocol here: the Python emulator (``python -m
deadbeat.hardware emulate``: the simulated rig's physics) and ``board-host``, the
generated C firmware's POSIX host build (``export-c --board``, ``make board-host``:
the exported plant step as the hardware). The ``emulators`` fixture is parametrized
over both, so that every protocol and fault test runs against each; a test that
needs the physics of one says so through the backend's attributes.
"""

from __future__ import annotations

import ctypes
import json
import re
import selectors
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

#: Longest wait for an emulator to say where it listens (imports are slow on a loaded CI box).
READY_TIMEOUT = 90.0
#: Longest wait for an emulator to exit when asked.
EXIT_TIMEOUT = 10.0

# name -> extra arguments of 'deadbeat rig emulate'; all but the wall-clock one run through the
# light entry point (python -m deadbeat.hardware), which starts in a fraction of the time.
FULL_CLI = {"wallclock"}
EMULATORS = {
    "lockstep": ["--lockstep", "--reset-on-connect"],
    "wallclock": [],
    "drop1": ["--lockstep", "--reset-on-connect", "--fault", "drop:30"],
    "drop": ["--lockstep", "--reset-on-connect", "--fault", "drop:30:3"],
    "crc": ["--lockstep", "--reset-on-connect", "--fault", "crc:30:3"],
    "close": ["--lockstep", "--reset-on-connect", "--fault", "close:30"],
    # an older board: protocol version 1 only (raw 12-bit counters on the wire)
    "v1": ["--lockstep", "--reset-on-connect", "--protocol", "1"],
    "v1wall": ["--protocol", "1"],
    # for the idle-client tests, which hold connections open
    "idle": ["--lockstep", "--reset-on-connect"],
}


@dataclass
class Emulator:
    name: str
    proc: subprocess.Popen
    port: int
    events: Path

    @property
    def url(self) -> str:
        return f"socket://127.0.0.1:{self.port}"

    def read_events(self) -> list[dict]:
        if not self.events.exists():
            return []
        return [json.loads(line) for line in self.events.read_text().splitlines() if line]

    def wait_event(self, predicate, timeout: float = 5.0) -> dict:
        """The first event matching ``predicate``, waiting at most ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while True:
            for e in self.read_events():
                if predicate(e):
                    return e
            if time.monotonic() > deadline:
                raise AssertionError(f"no such event from {self.name}: {self.read_events()}")
            time.sleep(0.02)


def start_emulators(specs: dict[str, list[str]], tmp: Path,
                    board_host: Path | None = None) -> dict[str, Emulator]:
    """Start every emulator at once (port 0: the OS picks a free port) and wait for all.

    With ``board_host`` (the built program), start that instead of the Python emulator,
    with the same options.
    """
    procs = {}
    try:
        for name, extra in specs.items():
            events = tmp / f"{name}-events.jsonl"
            if board_host is not None:
                cmd = [str(board_host), "--listen", "127.0.0.1:0", "--events", str(events),
                       *extra]
            else:
                entry = ["deadbeat.cli", "rig"] if name in FULL_CLI else ["deadbeat.hardware"]
                cmd = [sys.executable, "-m", *entry, "emulate", "--listen", "127.0.0.1:0",
                       "--events", str(events), *extra]
            procs[name] = (subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                            text=True), events)
        out = {}
        sel = selectors.DefaultSelector()
        for name, (proc, _) in procs.items():
            sel.register(proc.stdout, selectors.EVENT_READ, name)
        deadline = time.monotonic() + READY_TIMEOUT
        while len(out) < len(procs):
            left = deadline - time.monotonic()
            if left <= 0:
                raise RuntimeError(f"emulators not ready within {READY_TIMEOUT} s: "
                                   f"{sorted(set(procs) - set(out))}")
            for key, _ in sel.select(timeout=left):
                name = key.data
                proc, events = procs[name]
                line = proc.stdout.readline()
                m = re.search(r"listening on 127\.0\.0\.1:(\d+)", line)
                if not m:
                    raise RuntimeError(f"emulator {name} said {line!r}; stderr: "
                                       f"{proc.stderr.read() if proc.poll() is not None else ''}")
                sel.unregister(proc.stdout)
                out[name] = Emulator(name, proc, int(m.group(1)), events)
        return out
    except BaseException:
        stop_all(p for p, _ in procs.values())
        raise


def stop_all(procs) -> None:
    procs = list(procs)
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=EXIT_TIMEOUT)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=EXIT_TIMEOUT)
        for stream in (p.stdout, p.stderr):
            if stream is not None:
                stream.close()


# The board-host build -----------------------------------------------------------------


def rig_like_model():
    """A linear rig in encoder counts, for board-host's hardware: the paper's rig in shape.

    States ``[motor, load, motor_diff, load_diff]`` (counts, and counts per 5 ms sample),
    input DAC counts. The belt couples the motor and load pulleys through their stretch
    ``motor - 3 load`` (the 3:1 pulleys), so the model is invariant along the rigid-body
    direction ``[3, 1, 0, 0]`` (a rig at rest anywhere stays there) and comes to rest
    under command 0; viscous damping 0.95 a sample, a belt mode of 22.3 samples (the
    paper's 0.11 s) with damping ratio 0.3, and a top speed of 614 motor counts a sample
    at full command (the simulated rig's is about 670), B < 0 as on the paper's rig. The
    experiment model is none of these (an eigenvalue 1.018, not translation invariant): a
    linear plant built from it drifts away from its endpoint, so that procedures which
    hold a rig at rest (a test run's pre-move, a wait for rest) cannot run on it.
    """
    from deadbeat.models import DiscreteModel

    a, k1, b, c = 0.95, 0.04, -0.03, 1.5
    k2 = k1 / 3.0
    D = np.array([[a - c * k1, 3 * c * k1], [c * k2, a - 3 * c * k2]])
    K = np.array([[-k1, 3 * k1], [k2, -3 * k2]])
    A = np.block([[np.eye(2) + K, D], [K, D]])
    B = np.array([[b], [0.0], [b], [0.0]])
    meta = {"name": "rig-like", "units": {"states": "encoder counts", "inputs": "DAC counts"},
            "differences": {"motor_diff": "motor", "load_diff": "load"}, "dac_limit": 1300}
    return DiscreteModel(A, B, 0.005, ("motor", "load", "motor_diff", "load_diff"), ("dac",),
                         meta)


#: Why a board-host test cannot run (None when it can).
NO_COMPILER = (None if shutil.which("make") and (shutil.which("cc") or shutil.which("gcc"))
               else "no C compiler (cc) or make on this machine: the board-host tests build "
               "the generated firmware with them")


@dataclass
class BoardBuild:
    """An export with the board firmware, built: the program, its model, its plant in-process."""

    out_dir: Path
    program: Path
    model: object
    prefix: str
    controller: str
    plant: object  # ctypes function NAME_plant_step
    name: str  # the board's name in its HELLO reply
    controller_hash: int

    def plant_step(self, x, u) -> np.ndarray:
        xs = (ctypes.c_double * len(x))(*[float(v) for v in x])
        us = (ctypes.c_double * len(u))(*[float(v) for v in u])
        out = (ctypes.c_double * len(x))()
        assert self.plant(xs, us, out) == 0
        return np.array(out[:])


def build_board(out_dir: Path, model, *, controller: str = "deadbeat", **export) -> BoardBuild:
    """export-c with --board, make board-host, and the plant step as a shared library."""
    from deadbeat.hardware import write_board
    from deadbeat.synthesis import export_c

    r = export_c(model, controller=controller, out_dir=out_dir, rig=True, **export)
    fw = write_board(r, model, mode=export.get("mode", "robust"))
    run = subprocess.run(["make", "-s", "-C", str(out_dir), "board-host"], capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "warning" not in run.stderr.lower(), run.stderr
    lib = out_dir / "libplant.so"
    cc = shutil.which("cc") or shutil.which("gcc")
    subprocess.run([cc, "-std=c99", "-O2", "-shared", "-fPIC", "-I", str(out_dir),
                    str(out_dir / f"{r.prefix}_plant.c"), "-o", str(lib), "-lm"], check=True,
                   timeout=300)
    step = getattr(ctypes.CDLL(str(lib)), f"{r.prefix}_plant_step")
    step.restype = ctypes.c_int
    return BoardBuild(out_dir, out_dir / "board-host", model, r.prefix, controller, step,
                      fw.name, fw.controller_hash)


def round_half_away(v: float) -> int:
    """C99 llround: the nearest whole count, ties away from zero (board-host's counters)."""
    from deadbeat.synthesis import round_half_away as rha

    return int(rha(v))


class Backend(dict):
    """The boards of one kind, by name (``emulators["lockstep"]``), and what tests need of it.

    Attributes
    ----------
    kind : {"emulator", "board-host"}
    rig_name : str
        The name its HELLO reply gives.
    """

    def __init__(self, kind: str, boards: dict, *, rig_name: str, build: BoardBuild | None):
        super().__init__(boards)
        self.kind = kind
        self.rig_name = rig_name
        self.build = build

    def reference(self, commands, dt: float = 0.005) -> np.ndarray:
        """The counts a fresh lock-step board answers to ``commands`` (x(1) .. x(N))."""
        if self.build is None:
            from deadbeat.hardware import SimRig

            with SimRig(dt=dt) as rig:
                return np.array([rig.exchange(u) for u in commands])
        x = np.zeros(4)
        out = []
        for u in commands:
            x = self.build.plant_step(x, [u])
            out.append([round_half_away(v) for v in x[:2]])
        return np.array(out, dtype=np.int64)


@pytest.fixture(scope="session")
def board_build(tmp_path_factory):
    """The rig-like model's deadbeat export with the board firmware, built once."""
    if NO_COMPILER:
        pytest.skip(NO_COMPILER)
    return build_board(tmp_path_factory.mktemp("board") / "rig_like", rig_like_model(),
                       prefix="rig_like")


@pytest.fixture(scope="session")
def _python_emulators(tmp_path_factory):
    emus = start_emulators(EMULATORS, tmp_path_factory.mktemp("emulators"))
    yield emus
    stop_all(e.proc for e in emus.values())


@pytest.fixture(scope="session")
def _board_hosts(tmp_path_factory, board_build):
    boards = start_emulators(EMULATORS, tmp_path_factory.mktemp("board-hosts"),
                             board_host=board_build.program)
    yield boards
    stop_all(e.proc for e in boards.values())


@pytest.fixture(params=["emulator", "board-host"])
def emulators(request):
    """Every board of EMULATORS, of one kind: the Python emulator, then board-host."""
    if request.param == "emulator":
        return Backend("emulator", request.getfixturevalue("_python_emulators"),
                       rig_name="simrig", build=None)
    build = request.getfixturevalue("board_build")
    boards = request.getfixturevalue("_board_hosts")
    return Backend("board-host", boards, rig_name=build.name, build=build)
