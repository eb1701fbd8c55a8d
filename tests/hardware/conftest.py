"""Emulators started as separate processes on loopback (free ports, bounded waits, cleanup)."""

from __future__ import annotations

import json
import re
import selectors
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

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


def start_emulators(specs: dict[str, list[str]], tmp: Path) -> dict[str, Emulator]:
    """Start every emulator at once (port 0: the OS picks a free port) and wait for all."""
    procs = {}
    try:
        for name, extra in specs.items():
            events = tmp / f"{name}-events.jsonl"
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


@pytest.fixture(scope="session")
def emulators(tmp_path_factory):
    emus = start_emulators(EMULATORS, tmp_path_factory.mktemp("emulators"))
    yield emus
    stop_all(e.proc for e in emus.values())
