import base64
import re

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import pytest

from deadbeat.analysis import Report, prepare_output_dir


def _report():
    r = Report("T", intro="intro <b>")
    r.section("Numbers")
    r.table(["what", "value"], [["peak", 240979.0], ["steps", 4]], caption="cap")
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    r.figure(fig, "line.png", caption="a line")
    r.attach("model.json", "{}\n")
    return r


def test_markdown_and_html_hold_every_block(tmp_path):
    r = _report()
    md = r.markdown()
    assert "## Numbers" in md and "| peak | 240979 |" in md and "![a line](line.png)" in md
    r.write(tmp_path)
    page = (tmp_path / "report.html").read_text()
    assert "intro &lt;b&gt;" in page  # escaped, not markup
    images = re.findall(r"src='data:image/png;base64,([^']+)'", page)
    assert len(images) == 1
    assert base64.b64decode(images[0])[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "line.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "model.json").read_text() == "{}\n"


def test_write_refuses_to_overwrite_without_force(tmp_path):
    _report().write(tmp_path)
    with pytest.raises(FileExistsError, match="--force"):
        _report().write(tmp_path)
    _report().write(tmp_path, force=True)


def test_prepare_output_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    a = prepare_output_dir(None, default_stem="demo")
    b = prepare_output_dir(None, default_stem="demo")
    assert a.name == "demo" and b.name == "demo-2"
    (a / "x").write_text("1")
    with pytest.raises(FileExistsError, match="not empty"):
        prepare_output_dir(a, default_stem="demo")
    assert prepare_output_dir(a, default_stem="demo", force=True) == a
