"""The procedures' ``progress(done, total, what)`` callbacks and the sample loop's own.

They report the samples a stage has taken of the most it may take, throttled to
``PROGRESS_INTERVAL``; they never change what the rig does.
"""

from __future__ import annotations

import re
import time

import numpy as np

from deadbeat.hardware import SampleLoop, SimRig, identify_rig, move, session, test_run
from deadbeat.hardware._loop import PROGRESS_INTERVAL
from deadbeat.models import read_log


def _recorder():
    calls: list[tuple] = []
    return calls, lambda *args: calls.append(args)


def test_loop_reports_throttled_and_last_at_the_end_without_changing_the_run():
    policy = lambda k, x: 600 if k < 300 else -600  # noqa: E731
    with SimRig() as rig:
        plain = SampleLoop(rig).run(policy, steps=3000)
    calls, record = _recorder()
    with SimRig() as rig:
        t = time.perf_counter()
        res = SampleLoop(rig).run(policy, steps=3000, progress=record)
        elapsed = time.perf_counter() - t
    assert np.array_equal(res.counts, plain.counts)  # the same run, sample for sample
    assert np.array_equal(res.commands, plain.commands)
    assert calls[0] == (1, 3000) and calls[-1] == (res.samples, 3000) == (3000, 3000)
    done = [d for d, _ in calls]
    assert done == sorted(done)
    # at most one call per PROGRESS_INTERVAL of the run, plus the first and the last
    assert len(calls) <= 2 + elapsed / PROGRESS_INTERVAL


def test_loop_reports_the_samples_taken_when_the_policy_stops():
    calls, record = _recorder()
    with SimRig() as rig:
        res = SampleLoop(rig).run(lambda k, x: None if k == 7 else 0, steps=100,
                                  progress=record)
    assert res.reason == "stopped" and calls[-1] == (7, 100)


def test_move_reports_its_wait_for_rest_then_its_samples():
    calls, record = _recorder()
    with SimRig() as rig:
        res = move(rig, None, target=[3000, 1000], controller="pd", duration=2.0,
                   progress=record)
    whats = [w for _, _, w in calls]
    assert set(whats) == {"pd move: waiting for rest", "pd move"}
    assert whats.index("pd move") > max(i for i, w in enumerate(whats) if "rest" in w)
    assert calls[-1] == (res.commands.shape[0], 400, "pd move")  # 2 s at 5 ms


def test_test_run_reports_its_pre_move_then_its_logged_samples(tmp_path):
    calls, record = _recorder()
    with SimRig() as rig:
        run = test_run(rig, tmp_path / "t.csv", assess=False, progress=record)
    stages = {w: t for _, t, w in calls}
    assert stages == {"test run: pre-move": 2000, "test run": 40}  # 10 s at 5 ms; 41 rows
    assert calls[-1] == (run.rows - 1, 40, "test run")


def test_identify_rig_reports_the_nonlinearity_test_run(tmp_path):
    calls, record = _recorder()
    with SimRig() as rig:
        identify_rig(rig, tmp_path / "rig.json", progress=record)
    log = read_log(tmp_path / "rig.test.csv")
    assert calls[-1][2] == "nonlinearity test run"
    assert calls[-1][0] == len(log.column("dac")) - 1  # every command issued


def test_session_reports_its_stages_in_order(tmp_path):
    calls, record = _recorder()
    with SimRig() as rig:
        res = session(rig, tmp_path / "s", progress=record)
    stages = [int(re.match(r"session (\d)/8: ", w).group(1)) for _, _, w in calls]
    assert stages == sorted(stages) and set(stages) == set(range(1, 9))
    for name, mv in res.moves.items():
        last = [c for c in calls if c[2] == f"session {3 + list(res.moves).index(name)}/8: "
                f"{name} move"][-1]
        assert last[:2] == (mv.commands.shape[0], 600)  # 3 s at 5 ms
    assert calls[-1] == (0, 1, "session 8/8: report")
