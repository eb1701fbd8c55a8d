"""What a ``progress`` callback costs the sample loop.

Per-sample time of ``SampleLoop.run`` on a null rig (answers at once, no transport, not
paced: the loop's own overhead, the part a callback could add to) in four variants, each
the median of ``--repeats`` runs of ``--samples`` samples, the variants in turn:

- baseline: the loop as it was before progress callbacks (``_loop.py`` at git revision
  ``--baseline REV``, default ``main``, loaded in this process beside this tree's);
- ``progress=None`` (the default: one comparison per sample);
- a no-op callback (the time throttle alone: :data:`PROGRESS_INTERVAL`);
- the command line's rich bar (``deadbeat._cli.common.progress``) drawing to a terminal
  console that writes nowhere (what ``rig move`` on a terminal pays).

Then host-paced runs at 5 ms without a bar, with the bar redrawn by rich's thread (10 Hz,
at any moment) and redrawn from the callback (in the slack after a sample, as the rig
commands do): the period error each keeps.

Run: ``python benchmarks/loop_progress.py [--samples N] [--repeats R]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import io
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console

from deadbeat._cli import common
from deadbeat.hardware import RigInfo, SampleLoop
from deadbeat.hardware._loop import PROGRESS_INTERVAL


class NullRig:
    """Answers at once with zero counts: the loop's own cost, no transport."""

    def __init__(self, dt=0.005):
        self._info = RigInfo("null", ("dac",), ("motor", "load"), 12, 86400, -2048, 2047,
                             10 / 4096, dt, 0.0005, 0.05, clocked=False)
        self._zero = np.zeros(2, dtype=np.int64)

    def info(self):
        return self._info

    def read(self):
        return self._zero

    def exchange(self, dac):
        return self._zero

    def zero(self):
        pass

    def safe(self):
        pass

    def close(self):
        pass


def load_baseline(rev: str):
    """``SampleLoop`` of ``deadbeat/hardware/_loop.py`` at git revision ``rev``, or None."""
    res = subprocess.run(["git", "show", f"{rev}:deadbeat/hardware/_loop.py"],
                         capture_output=True, text=True, cwd=Path(__file__).parent)
    if res.returncode != 0:
        return None
    path = Path(tempfile.mkdtemp()) / "_loop_baseline.py"
    path.write_text(res.stdout)
    name = "deadbeat.hardware._loop_baseline"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod.SampleLoop


def per_sample(variants: dict, samples: int, repeats: int) -> dict[str, float]:
    """Median time per sample of each variant, the variants taken in turn in every repeat
    (so that a drift of the machine's load falls on all of them alike)."""
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(repeats):
        for name, fn in variants.items():
            t = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t) / samples)
    return {name: statistics.median(v) for name, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--paced", type=int, default=2000, help="Samples of each paced run.")
    ap.add_argument("--baseline", default="main", help="Git revision of the baseline loop.")
    args = ap.parse_args()
    n, r = args.samples, args.repeats
    rig = NullRig()
    policy = lambda k, x: 0  # noqa: E731
    # a terminal console that writes nowhere: the bar is drawn as on a user's terminal
    common.err_console = Console(file=io.StringIO(), force_terminal=True, width=100)
    calls = []

    variants = {}
    Base = load_baseline(args.baseline)
    if Base is not None:
        variants["baseline (loop before callbacks)"] = lambda: Base(
            rig, handle_sigint=False).run(policy, steps=n)
    variants["progress=None"] = lambda: SampleLoop(rig, handle_sigint=False).run(
        policy, steps=n)
    variants["no-op callback"] = lambda: SampleLoop(rig, handle_sigint=False).run(
        policy, steps=n, progress=lambda d, t: calls.append(d))

    def rich_bar():
        with common.progress("bench", quiet=False) as bar:
            assert bar.shown
            SampleLoop(rig, handle_sigint=False).run(
                policy, steps=n, progress=lambda d, t: bar.update(done=d, total=t))

    variants["rich bar callback"] = rich_bar
    results = per_sample(variants, n, r)
    ref_name = next(iter(results))
    ref = results[ref_name]
    print(f"SampleLoop per-sample time, null rig, unpaced, {n} samples, median of {r} runs "
          f"(PROGRESS_INTERVAL {PROGRESS_INTERVAL:g} s)")
    for name, t in results.items():
        print(f"  {name:<34} {t * 1e6:7.2f} us   ratio {t / ref:5.3f}   "
              f"(+{(t - ref) * 1e6:5.2f} us = {(t - ref) / 0.005 * 100:.4f} % of 5 ms)")
    print(f"  ratio baseline: {ref_name}; no-op callback called {len(calls) / r:.0f} times a "
          "run")

    steps = args.paced
    print(f"host-paced {rig.info().dt * 1e3:g} ms, {steps} samples: period error |actual - dt|")
    for label, bar_kind in (("no bar", None), ("rich bar, redrawn by its thread", True),
                            ("rich bar, redrawn in the slack", False)):
        loop = SampleLoop(rig, realtime=True, handle_sigint=False)
        if bar_kind is None:
            t = loop.run(policy, steps=steps).timing
        else:
            with common.progress("bench", quiet=False, auto_refresh=bar_kind) as bar:
                t = loop.run(policy, steps=steps,
                             progress=lambda d, n: bar.update(done=d, total=n)).timing
        print(f"  {label:<34} median {t.median_error * 1e6:6.1f} us, p99 "
              f"{t.p99_error * 1e6:7.1f} us, max {t.max_error * 1e6:7.1f} us, overruns "
              f"{t.overruns}")

if __name__ == "__main__":
    main()
