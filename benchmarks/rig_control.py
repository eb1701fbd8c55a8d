"""The rig controller on the simulated rig: every move of issue 14, beside the minimum-time bound.

For each move (3000/1000, 9000/3000, 300/100 and five more start states, two of them with
the rig moving when the move starts) on the default simulated rig, in-process and through
the wall-clock emulator (a separate process, 5 ms loop), and on the robustness
configurations (Coulomb and breakaway friction +-30 %, backlash 0.25 and 1.0 degree, belt
stiffness +-10 %, all run with the model identified once on the default rig): the settle
step (both positions within FINAL_TOL counts and at rest), the minimum-time bound of the
rig's own linear model at 1300 DAC counts and the ratio, the final error of both
encoders, whether the command stays constant (to +-1 DAC count) after the settled step,
and whether the move limit-cycled.

Baseline (same process, same rig, same moves): the linear saturating controller the rig
used before (the paper's test-run model, the plain minimum-norm terminal law over 1.1
belt periods); ratios of settle time and final error against it.

Run: ``python benchmarks/rig_control.py [--no-emulator] [--markdown]``.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from deadbeat.hardware import (
    SampleLoop,
    SerialRig,
    SimRig,
    identify_rig,
    load_simrig_config,
    move,
    settling,
    test_run,
)
from deadbeat.models import identify

#: The issue's final error, counts, both encoders; and the robustness runs' tolerance.
FINAL_TOL = 5.0
ROBUST_TOL = 10.0
#: Settled: positions within the tolerance and the per-sample changes within this.
RATE_TOL = 2.0
#: The command counts as constant after settling when it moves by at most this.
COMMAND_TOL = 1
UMAX = 1300.0
DURATION = 3.0
#: The settle time allowed, in multiples of the linear model's minimum time.
TIMES_BOUND = 2.5

#: (name, target motor/load, pre-move command, pre-move samples): a pre-move leaves the rig
#: moving when the move starts (the move does not wait for rest).
MOVES = [
    ("3000/1000", (3000, 1000), 0, 0),
    ("9000/3000", (9000, 3000), 0, 0),
    ("300/100", (300, 100), 0, 0),
    ("-3000/-1000", (-3000, -1000), 0, 0),
    ("6000/2000", (6000, 2000), 0, 0),
    ("1500/500", (1500, 500), 0, 0),
    ("3000/1000 moving toward", (3000, 1000), -600, 20),
    ("3000/1000 moving away", (3000, 1000), 600, 20),
]


def configs():
    base = load_simrig_config()
    f, s = base.kinetic_friction_counts, base.static_friction_counts
    k = base.belt_stiffness
    return {
        "friction +30%": replace(base, kinetic_friction_counts=1.3 * f,
                                 static_friction_counts=1.3 * s),
        "friction -30%": replace(base, kinetic_friction_counts=0.7 * f,
                                 static_friction_counts=0.7 * s),
        "backlash 0.25 deg": replace(base, backlash_deg=0.25),
        "backlash 1.0 deg": replace(base, backlash_deg=1.0),
        "belt stiffness +10%": replace(base, belt_stiffness=1.1 * k),
        "belt stiffness -10%": replace(base, belt_stiffness=0.9 * k),
    }


@dataclass
class Row:
    config: str
    move: str
    path: str
    settled: int | None
    bound: int | None
    final: tuple[float, float]
    constant: bool
    limit_cycle: bool
    seconds: float

    @property
    def times_bound(self):
        return None if self.settled is None or not self.bound else self.settled / self.bound


def run_move(rig, model, name, target, pre_u, pre_n, *, controller="saturating", realtime=None):
    if pre_n:
        SampleLoop(rig, realtime=realtime).run(lambda k, x: int(pre_u), steps=pre_n)
    t0 = time.perf_counter()
    res = move(rig, model, target=target, controller=controller, duration=DURATION,
               umax=UMAX, from_rest=pre_n == 0, stop_when_settled=False, realtime=realtime,
               tol=FINAL_TOL, max_overruns=1000)
    seconds = time.perf_counter() - t0
    settled = settling(res.counts, target, tol=FINAL_TOL, rate_tol=RATE_TOL)
    constant = settled is not None and (
        res.commands[settled:].size == 0 or int(np.ptp(res.commands[settled:])) <= 2 * COMMAND_TOL)
    return res, settled, constant, seconds


def table(rows, tol, title):
    out = [f"### {title}", "",
           "| configuration | move | path | settled (samples) | bound | x bound | final error "
           "motor / load | command constant | limit cycle |",
           "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        xb = "-" if r.times_bound is None else f"{r.times_bound:.2f}"
        out.append(f"| {r.config} | {r.move} | {r.path} | "
                   f"{'-' if r.settled is None else r.settled} | {r.bound} | {xb} | "
                   f"{r.final[0]:+.0f} / {r.final[1]:+.0f} | {'yes' if r.constant else 'no'} | "
                   f"{'yes' if r.limit_cycle else 'no'} |")
    return "\n".join(out)


def start_emulator():
    proc = subprocess.Popen([sys.executable, "-m", "deadbeat.hardware", "emulate", "--listen",
                             "127.0.0.1:0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        m = re.search(r"listening on 127\.0\.0\.1:(\d+)", line)
        if m:
            return proc, f"socket://127.0.0.1:{m.group(1)}"
    proc.kill()
    raise RuntimeError("the emulator did not start")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--no-emulator", action="store_true")
    ap.add_argument("--markdown", action="store_true", help="print the tables as markdown")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="rig-control-"))
    with SimRig() as rig:
        rid = identify_rig(rig, work / "rig-model.json")
        tr = test_run(rig, work / "test-run.csv")
    model = rid.model
    paper = identify(tr.path, robust=True).model
    nl = rid.nonlinearities
    print(f"identified: Coulomb {nl.coulomb[0]:.1f} / {nl.coulomb[1]:.1f} DAC counts, "
          f"breakaway {nl.static[0]:.0f} / {nl.static[1]:.0f}, backlash {nl.backlash:.1f} "
          f"counts (sim: 320 / 350 / 120)")

    rows, base_rows = [], []
    for name, target, pre_u, pre_n in MOVES:
        with SimRig() as rig:
            res, settled, constant, sec = run_move(rig, model, name, target, pre_u, pre_n)
        rows.append(Row("default", name, "in-process", settled, res.bound_steps,
                        tuple(res.final_error), constant, res.limit_cycle, sec))
        with SimRig() as rig:
            res, settled, constant, sec = run_move(rig, paper, name, target, pre_u, pre_n)
        base_rows.append(Row("default", name, "baseline", settled, res.bound_steps,
                             tuple(res.final_error), constant, res.limit_cycle, sec))
    if not args.no_emulator:
        proc, url = start_emulator()
        try:
            for name, target, pre_u, pre_n in MOVES:
                with SerialRig(url) as rig:
                    res, settled, constant, sec = run_move(rig, model, name, target, pre_u, pre_n)
                # the bound of the rig's own linear model (the emulator serves the default rig)
                bound = next(r.bound for r in rows if r.move == name)
                rows.append(Row("default", name, "emulator 5 ms", settled, bound,
                                tuple(res.final_error), constant, res.limit_cycle, sec))
        finally:
            proc.terminate()
            proc.wait(timeout=10)
    robust = []
    for cname, cfg in configs().items():
        for name, target, pre_u, pre_n in MOVES:
            with SimRig(cfg) as rig:
                res, _, constant, sec = run_move(rig, model, name, target, pre_u, pre_n)
            settled = settling(res.counts, target, tol=ROBUST_TOL, rate_tol=RATE_TOL)
            robust.append(Row(cname, name, "in-process", settled, res.bound_steps,
                              tuple(res.final_error), constant, res.limit_cycle, sec))

    def verdict(r, tol):
        return (r.settled is not None and max(abs(e) for e in r.final) <= tol
                and r.constant and not r.limit_cycle)

    print(table(rows + base_rows, FINAL_TOL, f"default rig (settled: within {FINAL_TOL:g} "
                                             "counts and at rest)"))
    print()
    print(table(robust, ROBUST_TOL, f"robustness (settled: within {ROBUST_TOL:g} counts)"))
    print()
    ours = [r for r in rows if r.path == "in-process"]
    meets = sum(verdict(r, FINAL_TOL) and r.times_bound is not None
                and r.times_bound <= TIMES_BOUND for r in ours)
    print(f"default rig, in-process: {meets} of {len(ours)} moves settle within "
          f"{TIMES_BOUND} x bound, {FINAL_TOL:g} counts, command constant")
    emu = [r for r in rows if r.path.startswith("emulator")]
    if emu:
        meets = sum(verdict(r, FINAL_TOL) and r.times_bound is not None
                    and r.times_bound <= TIMES_BOUND for r in emu)
        print(f"default rig, emulator: {meets} of {len(emu)}")
    print(f"robustness: {sum(verdict(r, ROBUST_TOL) for r in robust)} of {len(robust)} moves "
          f"settle and stop within {ROBUST_TOL:g} counts")
    # ratios against the baseline (in-process, default rig)
    for r, b in zip(ours, base_rows, strict=True):
        st = "-" if r.settled is None or b.settled is None else f"{r.settled / b.settled:.2f}"
        er = max(abs(e) for e in r.final) / max(1.0, max(abs(e) for e in b.final))
        print(f"  {r.move:<24} settle time ratio (rig controller / baseline) {st:>5}, "
              f"final error ratio {er:.2f}")


if __name__ == "__main__":
    main()
