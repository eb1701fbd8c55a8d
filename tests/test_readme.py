"""The README's promises: the Quick start is two commands, the tour runs as written."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _blocks(section: str) -> list[list[str]]:
    m = re.search(rf"^#+\s*{section}.*?$(.*?)(?=^#+\s|\Z)", README, re.S | re.M | re.I)
    assert m, f"README has no '{section}' section"
    return [[line for line in b.splitlines() if line.strip() and not line.startswith("#")]
            for b in re.findall(r"```bash\n(.*?)```", m.group(1), re.S)]


def test_quick_start_is_two_commands_install_demo_and_tests():
    cmds = _blocks("Quick start")[0]
    assert len(cmds) == 2
    assert cmds[0].startswith("pip install .") and cmds[0].endswith("deadbeat demo")
    assert "pytest" in cmds[1] and "[test]" in cmds[1]


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    assert "cmds[1]" in ci and "Quick start" in ci


def test_readme_under_300_lines():
    assert len(README.splitlines()) < 300


@pytest.mark.slow
def test_tour_runs_as_written(tmp_path):
    commands = _blocks("A tour")[0]
    assert len(commands) >= 10
    env = dict(os.environ, PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"],
               MPLBACKEND="Agg")
    for cmd in commands:
        argv = shlex.split(cmd)
        assert argv[0] == "deadbeat"
        proc = subprocess.run([sys.executable, "-m", "deadbeat", *argv[1:]], cwd=tmp_path,
                              env=env, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, f"{cmd}\n{proc.stdout}\n{proc.stderr}"
        assert proc.stdout.strip(), cmd


def test_tour_shows_the_limit_cycle_claim_with_its_flags():
    """The README says what `limit-cycle` shows, and the tour runs it with the flags it needs."""
    import json

    cmd = "deadbeat limit-cycle experiment --umax 150000 --x0 -30,-10,0,0"
    assert cmd in _blocks("A tour")[0]
    proc = subprocess.run([sys.executable, "-m", "deadbeat", *shlex.split(cmd)[1:], "--json"],
                          capture_output=True, text=True, timeout=300,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    low, high = sorted(data["candidates"], key=lambda c: c["omega"])
    assert low["stable"] and low["attracting"] and not high["stable"]  # "judges ... stable"
    sim = data["simulation"]
    assert sim["limit_cycle"] and data["candidates"][sim["matches"]] is not high
    assert data["candidates"][sim["matches"]]["omega"] == low["omega"]  # "with that period"
    assert abs(sim["period_samples"] - low["period_samples"]) < 1  # "period 31 samples"
