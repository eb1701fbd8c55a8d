"""The HTML report as a reader's browser shows it: Debian's chromium, headless.

Skipped, with the reason, where no chromium is installed (``.ci/run`` installs
Debian's ``chromium`` package when it can).
"""

from __future__ import annotations

import html
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from deadbeat import __version__
from deadbeat._plotting import new_figure, style_axes
from deadbeat.analysis import Report
from deadbeat.models import DiscreteModel

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no chromium on this machine "
                                "(Debian: apt-get install chromium)")

#: Flags for a browser on a machine with no network and no display (as root).
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run",
                  "--disable-quic", "--virtual-time-budget=5000"]
#: Longest a browser run may take (s).
BROWSER_TIMEOUT = 120

#: Added to a copy of the page: once loaded, record each image's decoded width.
_PROBE = ("<script>window.addEventListener('load', () => {document.body.dataset.images = "
          "Array.from(document.images).map(i => i.naturalWidth).join(',');});</script>")


def _browser(tmp_path: Path, page: Path, *args: str) -> subprocess.CompletedProcess:
    profile = tmp_path / "chromium-profile"
    profile.mkdir(exist_ok=True)
    return subprocess.run([CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args,
                           page.as_uri()], capture_output=True, text=True,
                          timeout=BROWSER_TIMEOUT)


@pytest.fixture(scope="module", autouse=True)
def _chromium_starts(tmp_path_factory):
    """Skip, with chromium's own words, where the installed browser cannot start headless
    (a broken install, a snap shim without snapd): that is the machine, not the report."""
    blank = tmp_path_factory.mktemp("blank") / "blank.html"
    blank.write_text("<!doctype html><title>t</title><p>ok</p>")
    try:
        res = _browser(blank.parent, blank, "--dump-dom")
    except (OSError, subprocess.TimeoutExpired) as exc:
        pytest.skip(f"chromium at {CHROMIUM} does not start: {exc}")
    if res.returncode != 0 or "<p>ok</p>" not in res.stdout:
        said = (res.stderr.strip().splitlines() or ["no output"])[-1]
        pytest.skip(f"chromium at {CHROMIUM} does not start headless (exit {res.returncode}): "
                    f"{said}")


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """A report like the demo's: inline code, a figure, a table, an unstable model beside it."""
    out = tmp_path_factory.mktemp("report")
    unstable = DiscreteModel([[1.02, 0.1], [0.0, 0.9]], [[0.0], [1.0]], 0.005,
                             meta={"name": "rig-identified"})
    unstable.save(out / "model.json")
    (out / "test-run.csv").write_text("motor,dac\n0,448\n")
    r = Report("A study", intro="From `test-run.csv`: the model is `model.json`.")
    r.input("log", "test-run.csv (41 samples)")
    r.section("Numbers")
    r.text("Gain `G` with *every* digit; see `model.json` and `gains.json`.")
    r.table(["what", "value"], [["peak", 240979.0], ["`steps`", 4]], caption="a `caption`")
    fig, (ax,) = new_figure(rows=1)
    ax.plot([0, 1], [1, 0], label="a")
    ax.plot([0, 1], [0, 1], label="b")
    style_axes(ax, xlabel="time (s)", ylabel="x (m)", title="two lines")
    r.figure(fig, "lines.png", caption="two lines")
    path = r.write(out)
    return out, path


@pytest.fixture(scope="module")
def dom(written, tmp_path_factory):
    out, path = written
    probe = out / "probe.html"
    probe.write_text(path.read_text().replace("</body>", _PROBE + "</body>"))
    res = _browser(tmp_path_factory.mktemp("browser"), probe, "--dump-dom")
    probe.unlink()
    assert res.returncode == 0, res.stderr[-2000:]
    assert "<html" in res.stdout, res.stderr[-2000:]
    return res.stdout


def _visible_text(dom: str) -> str:
    body = re.sub(r"<(script|style)\b.*?</\1>", "", dom, flags=re.S)
    return html.unescape(re.sub(r"<[^>]+>", " ", body))


def test_no_markdown_leaks_into_the_page(dom):
    text = _visible_text(dom)
    assert "`" not in text and "*every*" not in text
    assert "<code>G</code>" in dom and "<em>every</em>" in dom


def test_files_beside_it_are_linked(dom, written):
    out, _ = written
    links = set(re.findall(r'<a href="([^"]+)"', dom))
    assert {"model.json", "test-run.csv", "lines.png"} <= links
    for href in links:  # every link names a file that is there
        assert (out / href).exists(), href
    assert "gains.json" not in links  # named, but not written: no dead link


def test_unstable_model_is_flagged(dom):
    warnings = re.findall(r'<p class="warning">(.*?)</p>', dom, flags=re.S)
    assert warnings and "unstable" in warnings[0] and "1.02" in warnings[0]
    assert "UNSTABLE" in _visible_text(dom)


def test_provenance_and_figure(dom):
    text = " ".join(_visible_text(dom).split())
    assert f"deadbeat {__version__}" in text
    assert re.search(r"date \d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00", text)
    assert "log test-run.csv (41 samples)" in text
    widths = re.search(r'data-images="([^"]*)"', dom).group(1).split(",")
    assert len(widths) == 1 and int(widths[0]) > 100  # the embedded PNG decodes


def test_screenshot_is_not_blank(written, tmp_path):
    _, path = written
    shot = tmp_path / "shot.png"
    res = _browser(tmp_path, path, f"--screenshot={shot}", "--window-size=1000,1400")
    assert res.returncode == 0 and shot.exists(), res.stderr[-2000:]
    import matplotlib.image

    pixels = matplotlib.image.imread(shot)
    assert pixels.shape[0] >= 1000 and float(np.std(pixels[..., :3])) > 0.05
