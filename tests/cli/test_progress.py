"""Long commands show rich progress on a terminal, and nothing with --json or when piped.

Each command runs in a child process whose stderr is a pseudo-terminal (what a
user's terminal is) or a pipe, so that rich decides as it does for a user.
"""

from __future__ import annotations

import json
import os
import pty
import re
import select
import subprocess
import sys
import time

import pytest

#: Longest a child may run (s); the commands below take a few seconds each.
CHILD_TIMEOUT = 300

ROBUSTNESS = ["robustness", "belt-drive", "--x0", "0.01,0,0,0", "--perturb", "0.1",
              "--draws", "20000", "--steps", "200"]
ONSET = ["saturate", "experiment", "--x0", "-30,-10,0,0", "--find-onset"]
SATURATING = ["saturate", "experiment", "--x0", "-30,-10,0,0", "--controller", "saturating",
              "--umax", "1300", "--steps", "60"]
SWEEP = ["sweep", "dt", "flexible-arm", "--x0", "-0.0389,1.08,0,0", "--from", "0.01",
         "--to", "0.13", "--count", "400"]


def _run(args: list[str], *, stderr_tty: bool) -> tuple[int, str, str]:
    """Run ``deadbeat ARGS``; stdout is a pipe, stderr a pty or a pipe. (rc, stdout, stderr)."""
    env = {**os.environ, "TERM": "xterm-256color", "PYTHONPATH": os.getcwd()}
    env.pop("NO_COLOR", None)
    env.pop("COLUMNS", None)
    if not stderr_tty:
        res = subprocess.run([sys.executable, "-m", "deadbeat", *args], capture_output=True,
                             text=True, env=env, timeout=CHILD_TIMEOUT)
        return res.returncode, res.stdout, res.stderr
    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "deadbeat", *args], stdout=subprocess.PIPE,
                            stderr=slave, stdin=subprocess.DEVNULL, env=env)
    os.close(slave)
    chunks: dict[int, list[bytes]] = {master: [], proc.stdout.fileno(): []}
    open_fds = set(chunks)
    deadline = time.monotonic() + CHILD_TIMEOUT
    while open_fds and time.monotonic() < deadline:  # read both, or a full pipe blocks the child
        ready, _, _ = select.select(list(open_fds), [], [], 0.2)
        for fd in ready:
            try:
                data = os.read(fd, 65536)
            except OSError:  # the child closed the pty
                data = b""
            if data:
                chunks[fd].append(data)
            else:
                open_fds.discard(fd)
        if not ready and proc.poll() is not None and master in open_fds:
            open_fds.discard(master)
    proc.wait(timeout=CHILD_TIMEOUT)
    os.close(master)
    out = b"".join(chunks[proc.stdout.fileno()]).decode()
    proc.stdout.close()
    return proc.returncode, out, b"".join(chunks[master]).decode(errors="replace")


@pytest.mark.slow
@pytest.mark.parametrize("args, words", [(ROBUSTNESS, "robustness study"),
                                         (SWEEP, "sweep over dt"),
                                         (ONSET, "onset search"),
                                         (SATURATING, "saturating controller")])
def test_progress_on_a_terminal_only(args, words):
    rc, out, err = _run(args, stderr_tty=True)
    assert rc == 0, err
    assert words in err  # the bar's description, drawn on the terminal
    assert "\x1b[" in err  # drawn live (cursor and colour codes), then cleared
    assert words not in out  # stdout keeps the summary only

    rc, out, err = _run([*args, "--json"], stderr_tty=True)
    assert rc == 0, err
    assert words not in err and "\x1b[" not in err  # quiet in --json, even on a terminal
    json.loads(out)  # one JSON object, nothing else

    rc, out, err = _run(args, stderr_tty=False)
    assert rc == 0, err
    assert err == ""  # quiet when piped


#: ANSI escape sequences (colour, cursor), stripped to read the bar's text.
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")
RIG_MOVE = ["rig", "move", "--port", "sim", "--target", "3000,1000"]


def _bar_text(err: str) -> str:
    return ANSI.sub("", err)


@pytest.mark.slow
def test_rig_move_progress_on_a_terminal_only():
    rc, out, err = _run(RIG_MOVE, stderr_tty=True)
    assert rc == 0, err
    # the bar counts the move's samples of at most 10 s / 5 ms = 2000
    assert re.search(r"pd move[^\r\n]*\d+/2000", _bar_text(err)), _bar_text(err)[-500:]
    assert "\x1b[" in err and "/2000" not in out

    rc, out, err = _run([*RIG_MOVE, "--json"], stderr_tty=True)
    assert rc == 0, err
    assert "pd move" not in err and "\x1b[" not in err
    assert json.loads(out)["samples"] > 0

    rc, out, err = _run(RIG_MOVE, stderr_tty=False)
    assert rc == 0, err
    assert err == ""


@pytest.mark.slow
def test_rig_session_progress_names_its_stages_on_a_terminal_only(tmp_path):
    def session(name, *extra, tty):
        return _run(["rig", "session", "--port", "sim", "-o", str(tmp_path / name), *extra],
                    stderr_tty=tty)

    rc, out, err = session("tty", tty=True)
    assert rc == 0, err
    text = _bar_text(err)
    stages = [int(i) for i in re.findall(r"session (\d)/8: [a-z]", text)]
    assert stages and stages == sorted(stages), text[-800:]  # in order, never backwards
    assert stages[-1] == 8  # the report, last
    # a stage counts its samples: the pre-move of 10 s at 5 ms
    assert re.search(r"session 1/8: test run: pre-move[^\r\n]*\d+/2000", text)
    assert "session 1/8" not in out

    rc, out, err = session("json", "--json", tty=True)
    assert rc == 0, err
    assert "session 1/8" not in err and "\x1b[" not in err
    assert set(json.loads(out)["moves"]) == {"pd", "deadbeat", "saturating", "shaped"}

    rc, out, err = session("piped", tty=False)
    assert rc == 0, err
    assert err == ""  # no bar, and the fits' warnings went to the session's notes
