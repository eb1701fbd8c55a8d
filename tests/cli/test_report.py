"""`deadbeat demo` and `deadbeat reproduce` end to end through the command line."""

import base64
import json
import re

import pytest
from typer.testing import CliRunner

from deadbeat.cli import app

runner = CliRunner()

DEMO_SECTIONS = ["1-2. Test run and identification", "3. Deadbeat gain and saturation",
                 "4. Verification moves", "5. The controller as C", "Files"]


def _pngs_ok(out):
    page = (out / "report.html").read_text()
    images = re.findall(r"src='data:image/png;base64,([^']+)'", page)
    assert images
    for data in images:
        assert base64.b64decode(data)[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "report.md").read_text()
    for name in re.findall(r"\]\(([^)]+\.png)\)", md):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    return md


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "report"
    result = runner.invoke(app, ["demo", "-o", str(out), "--json"])
    assert result.exit_code == 0, result.output
    return out, json.loads(result.stdout)


def test_demo_writes_every_section_and_file(demo_run):
    out, data = demo_run
    md = _pngs_ok(out)
    for section in DEMO_SECTIONS:
        assert f"## {section}" in md, section
    for name in ("model.json", "gains.json", "test-run.csv", "move-pd.csv", "move-deadbeat.csv",
                 "move-saturating.csv", "move-shaped.csv", "c-deadbeat/Makefile",
                 "c-saturating/Makefile"):
        assert (out / name).exists(), name
    assert set(data["moves"]) == {"pd", "deadbeat", "saturating", "shaped"}


def test_demo_shows_the_papers_findings_on_the_rig(demo_run):
    _, data = demo_run
    assert abs(data["belt_period"] - 0.11) / 0.11 < 0.10
    moves = data["moves"]
    assert moves["deadbeat"]["limit_cycle"] and moves["deadbeat"]["settled_step"] is None
    # The saturating move: within the rig's limit and without deadbeat's limit cycle. Where
    # it stops is stiction's: the linear controller stops 20-35 counts off depending on where
    # the gear mesh starts in its backlash (docs/rig-control.md), so the demo's 25-count
    # "settled" is not a property of the controller; stopping closer than the PD and shaped
    # baselines on both encoders is (their gains leave the motor stuck 60-250 counts off).
    sat = moves["saturating"]
    assert not sat["limit_cycle"]
    assert sat["peak_command"] <= 1300
    for other in ("pd", "shaped"):
        pairs = zip(sat["final_error"], moves[other]["final_error"], strict=True)
        assert all(abs(a) < abs(b) for a, b in pairs), other
    for name, check in data["export_checks"].items():
        assert check.startswith("compiled with") or check.startswith("not compiled: no C"), name


def test_demo_files_share_one_mode_and_the_report_says_what_it_holds(demo_run):
    out, _ = demo_run
    # report, PNG and C files get the mode the logs get (the user's umask), not 0600
    expected = (out / "test-run.csv").stat().st_mode & 0o777
    for name in ("report.html", "report.md", "fit.png", "model.json", "gains.json",
                 "c-deadbeat/Makefile", "c-saturating/Makefile"):
        assert (out / name).stat().st_mode & 0o777 == expected, name
    md = (out / "report.md").read_text()
    page = (out / "report.html").read_text()
    assert "## Provenance" in md and "deadbeat 0.1.0" in md
    # whose limit: the deadbeat peak beside the rig's limit, each named
    text = " ".join(md.split())
    assert re.search(r"the unsaturated deadbeat commands peak at [\d,]+ DAC counts, \d+ times "
                     r"the rig's limit of 1300", text), text[:2000]
    for name in ("model.json", "test-run.csv", "move-pd.csv", "c-deadbeat/"):
        assert f'<a href="{name}"' in page, name  # the files beside it, linked
    assert "`" not in re.sub(r"<(style|code)\b.*?</\1>", "", page, flags=re.S)
    from deadbeat.models import DiscreteModel

    rho = max(abs(DiscreteModel.load(out / "model.json").eigenvalues()))
    assert ("is unstable" in md) == (rho > 1 + 1e-9)


def test_demo_never_overwrites_without_force(demo_run):
    out, _ = demo_run
    result = runner.invoke(app, ["demo", "-o", str(out), "--no-export"])
    assert result.exit_code == 2
    assert "not empty" in result.output and "--force" in result.output


def test_reproduce_command(tmp_path):
    out = tmp_path / "repro"
    result = runner.invoke(app, ["reproduce", "-o", str(out), "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["all_ok"] and len(data["comparisons"]) > 30
    _pngs_ok(out)
