"""`reproduce` end to end: every section, every figure, every value within its tolerance."""

import base64
import re

import pytest

from deadbeat.analysis import reproduce
from deadbeat.analysis._reproduce import Comparison

SECTIONS = [
    "Single-link belt drive",
    "Table 1: flexible arm",
    "Desaturation by sample time",
    "Fig. 2",
    "Fig. 3",
    "Robustness",
    "The experiment: deadbeat gain",
    "Saturation series (Figs. 11-14)",
    "Describing-function prediction (Figs. 15-16)",
    "Beyond the paper",
]


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    return reproduce(tmp_path_factory.mktemp("reproduce"))


def test_every_reproduced_value_within_tolerance(result):
    assert result.failed() == []
    items = {c.item for c in result.comparisons}
    # the paper-notes.md targets are all there
    for must in ("belt-drive A[1,4]", "belt-drive A[4,1]", "belt-drive B[2]",
                 "Table 1, T=0.08, u(0)", "Table 1, T=0.1, u(3)", "g[4]",
                 "unsaturated peak command", "onset inside the paper's bracket"):
        assert must in items


def test_every_section_and_figure_is_in_the_report(result):
    titles = result.report.section_titles
    for s in SECTIONS:
        assert any(t.startswith(s) for t in titles), s
    page = result.path.read_text()
    images = re.findall(r"src='data:image/png;base64,([^']+)'", page)
    names = [f.filename for f in result.report.figures()]
    assert {"fig2.png", "fig3.png", "fig11.png", "fig12.png", "fig13.png", "fig14.png", "fig15.png",
            "fig16.png"} <= set(names)
    assert len(images) == len(names)
    for data in images:
        assert base64.b64decode(data)[:8] == b"\x89PNG\r\n\x1a\n"
    for name in names:
        assert (result.path.parent / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (result.path.parent / "report.md").read_text()
    assert "paper-notes.md" in md


def test_comparison_deviation_and_verdict():
    c = Comparison("x", 1.0, 2.0, 2.01, 0.01)
    assert c.deviation == pytest.approx(0.005) and c.ok
    assert not Comparison("x", None, 0.0, 0.2, 0.15).ok
    assert Comparison("x", None, 0.15, 0.1, 0.0, kind="at most").ok
    assert not Comparison("x", None, 0.15, 0.2, 0.0, kind="at most").ok
