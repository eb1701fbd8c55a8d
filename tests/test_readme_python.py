"""The README's Python example runs as written and says what it shows."""

from __future__ import annotations

import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()


def test_from_python_example_runs(tmp_path, monkeypatch):
    section = re.search(r"^## From Python$(.*?)(?=^## )", README, re.S | re.M).group(1)
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    monkeypatch.chdir(tmp_path)
    names: dict = {}
    exec(compile(code, "README.md", "exec"), names)  # noqa: S102 - the project's own README
    assert "outcome='limit-cycle'" in repr(names["run"])
    assert names["seq"].steps == 13  # as the comment says
    assert (tmp_path / "run.png").read_bytes()[:4] == b"\x89PNG"
