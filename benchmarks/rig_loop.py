"""Sample-loop timing against the emulator in wall-clock mode, and one exchange's round trip.

Loop: ``SampleLoop`` on ``SerialRig("socket://127.0.0.1:PORT")`` against ``python -m
deadbeat.hardware emulate`` (a separate process, wall-clock mode: the emulator keeps the
sample clock), at 5 ms and 1 ms; period error ``|actual period - dt|`` median, 99th
percentile and max. Baseline (same process, same periods): the same ``SampleLoop`` pacing
itself with the host's clock on a null rig that answers at once, i.e. what the host's
own scheduler allows without any transport.

Round trip: one EXCHANGE to the emulator in lock-step mode (frame out, plant advanced
one 5 ms sample, frame back) and one READ; baseline: a bare TCP echo of a frame of the
same size to a thread in this process.

Run: ``python benchmarks/rig_loop.py [--seconds S]``. Prints the numbers and the ratios.
On a shared machine the tails (p99, max) measure the machine's load as much as the code.
Ratios divide by at least 1 us (a busy-waiting baseline can be exact to the microsecond).
"""

from __future__ import annotations

import argparse
import re
import socket
import statistics
import subprocess
import sys
import threading
import time

import numpy as np

from deadbeat.hardware import RigInfo, SampleLoop, SerialRig
from deadbeat.hardware import _protocol as P


class NullRig:
    """Answers at once with zero counts: the host loop's own timing, no transport."""

    def __init__(self, dt):
        self._info = RigInfo("null", ("dac",), ("motor", "load"), 12, 86400, -2048, 2047,
                             10 / 4096, dt, 0.0005, 0.05, clocked=False)

    def info(self):
        return self._info

    def read(self):
        return np.zeros(2, dtype=np.int64)

    def exchange(self, dac):
        return np.zeros(2, dtype=np.int64)

    def zero(self):
        pass

    def safe(self):
        pass

    def close(self):
        pass


def start_emulator(*args):
    cmd = [sys.executable, "-m", "deadbeat.hardware", "emulate", "--listen", "127.0.0.1:0",
           *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    m = re.search(r":(\d+) ", line)
    if not m:
        proc.kill()
        raise SystemExit(f"emulator did not start: {line!r}")
    return proc, int(m.group(1))


def stop(proc):
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()


def fmt(t):
    return (f"median {t.median_error * 1e6:7.1f} us  p99 {t.p99_error * 1e6:8.1f} us  "
            f"max {t.max_error * 1e6:8.1f} us  overruns {t.overruns}")


def echo_server():
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)

    def serve():
        conn, _ = srv.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with conn:
            while data := conn.recv(64):
                conn.sendall(data)

    threading.Thread(target=serve, daemon=True).start()
    return srv.getsockname()[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="Length of each loop run, s.")
    ap.add_argument("--exchanges", type=int, default=2000, help="Round trips timed.")
    args = ap.parse_args()

    wall, wall_port = start_emulator()
    lock, lock_port = start_emulator("--lockstep")
    try:
        print("loop period error (|actual - dt|), wall-clock emulator vs host-paced null rig")
        for dt in (0.005, 0.001):
            steps = int(args.seconds / dt)
            with SerialRig(f"socket://127.0.0.1:{wall_port}", dt=dt) as rig:
                emu = SampleLoop(rig).run(lambda k, x: 0, steps=steps).timing
            base = SampleLoop(NullRig(dt), realtime=True).run(lambda k, x: 0,
                                                             steps=steps).timing
            print(f"  dt {dt * 1e3:g} ms, {steps} samples")
            print(f"    emulator  {fmt(emu)}")
            print(f"    baseline  {fmt(base)}")
            print(f"    ratio     median {emu.median_error / max(base.median_error, 1e-6):.2f}  "
                  f"p99 {emu.p99_error / max(base.p99_error, 1e-6):.2f}  "
                  f"max {emu.max_error / max(base.max_error, 1e-6):.2f}")

        n = args.exchanges
        with SerialRig(f"socket://127.0.0.1:{lock_port}") as rig:
            ex, rd = [], []
            for i in range(n):
                t = time.perf_counter()
                rig.exchange(0 if i % 2 else 300)
                ex.append(time.perf_counter() - t)
                t = time.perf_counter()
                rig.read()
                rd.append(time.perf_counter() - t)
        frame = P.encode_frame(P.MsgType.EXCHANGE, 1, P.pack_command([300]))
        reply_len = len(P.encode_frame(0x82, 1, P.CountsReply.pack_values(1, 0, [0, 0])))
        port = echo_server()
        s = socket.create_connection(("127.0.0.1", port))
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        pad = frame + bytes(reply_len - len(frame))
        raw = []
        for _ in range(n):
            t = time.perf_counter()
            s.sendall(pad)
            got = 0
            while got < len(pad):
                got += len(s.recv(64))
            raw.append(time.perf_counter() - t)
        s.close()
        m_ex, m_rd, m_raw = (statistics.median(v) for v in (ex, rd, raw))
        print(f"round trip (median of {n}), lock-step emulator vs bare TCP echo")
        print(f"  EXCHANGE (plant advanced 5 ms)  {m_ex * 1e6:7.1f} us   ratio {m_ex / m_raw:.1f}")
        print(f"  READ                            {m_rd * 1e6:7.1f} us   ratio {m_rd / m_raw:.1f}")
        print(f"  baseline: TCP echo              {m_raw * 1e6:7.1f} us")
    finally:
        stop(wall)
        stop(lock)


if __name__ == "__main__":
    main()
