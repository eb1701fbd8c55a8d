"""The board firmware on this machine: the host build's sample period, the interrupt's
compute time, and an on-board move against the Python closed loop on the same plant.

1. **Period.** ``board-host`` (``export-c experiment --controller deadbeat --board``,
   wall-clock mode) at 5 ms and 1 ms while a host exchanges with it at every tick
   (``SampleLoop``, command 0); ``board-host --timing`` records each timer interrupt's
   wake time; the error ``|period - dt|`` over N periods (default 10,000): median, 99th
   percentile, max, and the periods lost (the timer thread held up past a whole period);
   with board-host's default (sleep to 150 us before the tick, poll the clock for the
   rest) and with ``--spin-us 0`` (sleep only). Baseline, same process, same periods: a
   bare C loop of
   ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` on the same schedule with nothing
   else running in it (the machine's own timer jitter), built here.
2. **Compute time.** The interrupt's own time (``dbfw_timer_isr``: counters, watchdog,
   the controller's ``NAME_rig_step``, the SAMPLE frame) during an on-board 3000/1000
   move on ``experiment`` at 5 ms, for the deadbeat and the saturating controller:
   median and worst after sample 0, and sample 0 (the saturating controller's cold
   start). Baseline: the Python counterpart's step (``CountsController.step``) on the
   same counts.
3. **Settle.** The same move in lock-step (``--origin 3000,1000 --start 0,0``: the
   plant's error coordinates are the controller's, x0 = [-3000, -1000, 0, 0] as in
   ``deadbeat saturate experiment --x0 -3000,-1000,0,0``): on-board (the C controller
   in the interrupt) and the Python closed loop of the same controller through
   EXCHANGE on the same plant; settled sample of each (``settling``, tol 25 counts,
   rate 2), and the first sample where the two runs differ.

Run: ``python benchmarks/board.py [--periods N] [--no-saturating]``. On a shared
machine the tails measure the machine's load as much as the code (``uptime`` is
printed).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from deadbeat.hardware import SampleLoop, SerialRig, board_controller, move, settling
from deadbeat.models import load_model
from deadbeat.synthesis import CountsController, export_c

TARGET = (3000, 1000)
#: board-host --spin-us measured beside the plain sleep: the last stretch before a tick polled.
SPIN_US = 150
#: The on-board move's length, s.
MOVE_SECONDS = 3.0

_BARE = r"""
#define _POSIX_C_SOURCE 200809L
#include <pthread.h>
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
int main(int argc, char **argv) {
    long n = atol(argv[1]), period = atol(argv[2]), k;
    struct timespec t, now;
    struct sched_param sp;
    sp.sched_priority = sched_get_priority_min(SCHED_FIFO) + 10;
    pthread_setschedparam(pthread_self(), SCHED_FIFO, &sp);
    clock_gettime(CLOCK_MONOTONIC, &t);
    for (k = 0; k <= n; ++k) {
        t.tv_nsec += period;
        while (t.tv_nsec >= 1000000000L) { t.tv_nsec -= 1000000000L; ++t.tv_sec; }
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &t, NULL);
        clock_gettime(CLOCK_MONOTONIC, &now);
        printf("%lld\n", (long long)now.tv_sec * 1000000000LL + now.tv_nsec);
    }
    return 0;
}
"""


def build(out: Path, controller: str, **kw):
    from deadbeat.hardware import write_board

    model = load_model("experiment")
    r = export_c(model, controller=controller, out_dir=out, rig=True, **kw)
    write_board(r, model)
    subprocess.run(["make", "-s", "-C", str(out), "board-host"], check=True,
                   capture_output=True)
    return out / "board-host"


def start(program: Path, *args: str):
    proc = subprocess.Popen([str(program), "--listen", "127.0.0.1:0", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    m = re.search(r"127\.0\.0\.1:(\d+)", line)
    if not m:
        raise RuntimeError(f"board-host said {line!r}: {proc.stderr.read()}")
    return proc, f"socket://127.0.0.1:{m.group(1)}", line.strip()


def stop(proc) -> str:
    proc.send_signal(2)  # SIGINT: the board writes its timing and exits with the DAC at 0
    _, err = proc.communicate(timeout=30)
    return err.strip()


def read_timing(path: Path):
    rows = np.loadtxt(path, comments="#", dtype=np.int64, ndmin=2)
    return rows[:, 0], rows[:, 1], rows[:, 2].astype(bool)


def errors(wake_ns: np.ndarray, dt: float, n: int) -> np.ndarray:
    periods = np.diff(wake_ns[-(n + 1):]) * 1e-9
    return np.abs(periods - dt)


def stats(err: np.ndarray) -> str:
    return (f"median {np.median(err) * 1e6:7.1f} us, p99 {np.percentile(err, 99) * 1e6:7.1f} "
            f"us, max {err.max() * 1e6:8.1f} us")


def bench_period(program: Path, dt: float, n: int, bare: Path, tmp: Path, spin_us: int):
    timing = tmp / f"timing-{dt * 1e3:g}ms-{spin_us}.txt"
    proc, url, banner = start(program, "--timing", str(timing), "--spin-us", str(spin_us))
    try:
        with SerialRig(url, dt=dt, watchdog=5.0, timeout=0.5) as rig:
            SampleLoop(rig, max_overruns=10**9, handle_sigint=False).run(lambda k, x: 0,
                                                                       steps=n + 20)
    finally:
        tail = stop(proc)
    wake, _, _ = read_timing(timing)
    missed = re.search(r"\((\d+) missed\)", tail)
    err = errors(wake, dt, n)
    out = subprocess.run([str(bare), str(n), str(round(dt * 1e9))], capture_output=True,
                         text=True, check=True).stdout.split()
    base = errors(np.array(out, dtype=np.int64), dt, n)
    return err, base, (missed.group(1) if missed else "?"), banner


def on_board_move(program: Path, controller: str, *, lockstep: bool, tmp: Path):
    """An on-board 3000/1000 move on experiment; the result and the board's timing."""
    timing = tmp / f"timing-{controller}-{'lockstep' if lockstep else 'clocked'}.txt"
    args = ["--origin", "3000,1000", "--start", "0,0", "--timing", str(timing)]
    if lockstep:
        args += ["--lockstep", "--reset-on-connect"]
    proc, url, _ = start(program, *args)
    model = load_model("experiment")
    try:
        with SerialRig(url, watchdog=5.0, timeout=2.0) as rig:
            res = move(rig, model, target=TARGET, controller=controller, on_board=True,
                       from_rest=False, duration=MOVE_SECONDS, travel=None)
        if lockstep:
            ref = python_closed_loop(url, model, controller)
        else:
            ref = None
    finally:
        stop(proc)
    return res, ref, read_timing(timing), url


def python_closed_loop(url, model, controller):
    """The exported controller's Python counterpart through EXCHANGE on the same plant."""
    ctrl = CountsController(board_controller(model, controller=controller,
                                             umax=model.recorded_limits()), aim=TARGET)
    window = round(0.25 / model.dt)
    calm = 0
    times = []

    def policy(k, x):
        nonlocal calm
        t0 = time.perf_counter()
        u = ctrl.step(x)
        times.append(time.perf_counter() - t0)
        ok = np.max(np.abs(x - np.asarray(TARGET))) <= 25 and np.max(np.abs(ctrl.state[2:])) <= 2
        calm = calm + 1 if ok else 0
        return None if calm >= window else u

    with SerialRig(url, watchdog=5.0, timeout=2.0) as rig:
        ctrl.reset()
        loop = SampleLoop(rig).run(policy, steps=round(MOVE_SECONDS / model.dt))
    return loop, np.array(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--periods", type=int, default=10_000)
    ap.add_argument("--no-saturating", action="store_true",
                    help="Skip the saturating controller (its export and moves take minutes).")
    args = ap.parse_args()
    if not (shutil.which("cc") and shutil.which("make")):
        print("no C compiler or make: nothing to measure")
        return 1
    print(f"load: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f} "
          f"(1, 5, 15 min), {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        (tmp / "bare.c").write_text(_BARE)
        bare = tmp / "bare"
        subprocess.run(["cc", "-O2", str(tmp / "bare.c"), "-o", str(bare), "-lpthread"],
                       check=True)
        deadbeat_host = build(tmp / "deadbeat", "deadbeat")

        print(f"\n1. the host build's sample period, {args.periods} periods (a host exchanging "
              "at every tick)")
        for dt in (0.005, 0.001):
            for spin in (0, SPIN_US):
                err, base, missed, banner = bench_period(deadbeat_host, dt, args.periods, bare,
                                                         tmp, spin)
                how = "sleep" if not spin else f"sleep + {spin} us polled"
                print(f"   dt {dt * 1e3:g} ms, {how}: board-host {stats(err)}; {missed} "
                      "periods lost")
                print(f"      baseline, bare clock_nanosleep loop:  {stats(base)}")
                ratio = np.percentile(err, 99) / max(np.percentile(base, 99), 1e-6)
                target = " (target < 50 us)" if dt == 0.005 else ""
                print(f"      p99 ratio board-host / bare: {ratio:.2f}x; p99 "
                      f"{np.percentile(err, 99) * 1e6:.1f} us{target}")
        print(f"   ({banner.split('(', 1)[1][:-1]})")

        kinds = ["deadbeat"] + ([] if args.no_saturating else ["saturating"])
        hosts = {"deadbeat": deadbeat_host}
        if not args.no_saturating:
            hosts["saturating"] = build(tmp / "saturating", "saturating")
        print("\n2. the interrupt's own compute time, on-board 3000/1000 move on experiment, "
              "5 ms")
        for kind in kinds:
            res, _, (wake, isr, armed), _ = on_board_move(hosts[kind], kind, lockstep=False,
                                                          tmp=tmp)
            t = isr[armed] * 1e-3
            later = t[1:]
            print(f"   {kind:10s} sample 0 {t[0]:9.1f} us; later median {np.median(later):8.1f} "
                  f"us, worst {later.max():9.1f} us over {later.size} samples; "
                  f"{res.timing.overruns} late samples")
        print("\n3. settle: on-board (C, lock-step) against the Python closed loop on the "
              "same plant")
        for kind in kinds:
            res, (ref, py_times), _, _ = on_board_move(hosts[kind], kind, lockstep=True, tmp=tmp)
            n = min(len(res.counts), len(ref.counts))
            same = np.all(res.counts[:n] == ref.counts[:n], axis=1)
            first = int(np.argmin(same)) if not same.all() else None
            s_py = settling(ref.counts, TARGET)
            print(f"   {kind:10s} on-board settled at sample {res.settled_step}, Python closed "
                  f"loop at {s_py}; runs {'identical' if first is None else 'differ from sample '}"
                  f"{'' if first is None else first} over {n} samples; final error "
                  f"{res.final_error.tolist()} vs {(ref.counts[-1] - TARGET).tolist()}")
            print(f"   {'':10s} Python step median {np.median(py_times) * 1e6:.1f} us, max "
                  f"{py_times.max() * 1e6:.1f} us (baseline of 2.)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
