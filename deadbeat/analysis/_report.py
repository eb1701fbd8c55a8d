"""Reports: sections of text, tables and figures, written as Markdown and self-contained HTML.

``Report`` collects what a study found; ``write(out_dir)`` renders two Jinja2
templates (``deadbeat/analysis/templates``): ``report.md`` (figures as PNG
files beside it) and ``report.html`` (the same figures embedded as base64, so
the page opens without a server, each linked to its PNG). Text is Markdown
inline markup (`` `code` ``, ``*emphasis*``), rendered by markdown-it with raw
HTML off; a code span that names a file or folder beside the report becomes a
link to it.

Every report ends with the files beside it (linked, each described; a model
file's stability is checked, and an unstable model is flagged in the warnings
at the top) and its provenance: the deadbeat version, the date, the command
line and the inputs the study recorded (:meth:`Report.input`).
"""

from __future__ import annotations

import base64
import datetime as _dt
import io
import json
import os
import re
import sys
import urllib.parse
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._files import prepare_output_dir, write_atomic

__all__ = ["Report", "ReportTable", "ReportFigure", "prepare_output_dir", "PAPER_NOTES",
           "UNSTABLE_MARGIN"]

#: Where the readings of the paper's garbled equations live, as the reports cite it.
PAPER_NOTES = "docs/paper-notes.md in the deadbeat source"
#: A model beside a report is flagged unstable when its spectral radius exceeds 1 by more
#: than this: an imposed rigid-body eigenvalue of exactly 1 reads back as 1 +- 1e-12.
UNSTABLE_MARGIN = 1e-9
#: Largest file opened to describe it in the report's file list (a model is a few kB).
_DESCRIBE_BYTES = 4 * 2**20


@dataclass(frozen=True)
class ReportTable:
    """A table: ``header`` and ``rows`` of already formatted cells."""

    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    caption: str = ""
    kind: str = field(default="table", repr=False)


@dataclass(frozen=True)
class ReportFigure:
    """A figure as PNG bytes, with the file name it gets beside the report.

    ``problems`` lists what the figure lacks by the house style
    (``deadbeat._plotting.figure_problems``: labels, title, a legend over data).
    """

    filename: str
    png: bytes = field(repr=False)
    caption: str = ""
    problems: tuple[str, ...] = ()
    kind: str = field(default="figure", repr=False)


@dataclass(frozen=True)
class _Paragraph:
    text: str
    kind: str = "text"


@dataclass
class _Section:
    title: str
    blocks: list[Any] = field(default_factory=list)


def _cell(value: Any) -> str:
    if isinstance(value, (float, np.floating)):
        return f"{float(value):.6g}"
    return str(value)


def _size(n: int) -> str:
    for unit in ("bytes", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.3g} {unit}"
        n /= 1000
    return f"{n} bytes"  # pragma: no cover


def _describe(path: Path) -> tuple[str, str | None]:
    """What a file beside a report is, and a warning when it is an unstable model."""
    if path.is_dir():
        count = sum(1 for p in path.rglob("*") if p.is_file())
        return f"folder, {count} file{'s' if count != 1 else ''}", None
    suffix = path.suffix.lower()
    if suffix == ".png":
        return "figure (PNG)", None
    if suffix == ".csv":
        return "samples (CSV)", None
    if suffix == ".json" and path.stat().st_size <= _DESCRIBE_BYTES:
        from ..models import DiscreteModel

        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return "JSON", None
        if isinstance(data, dict) and str(data.get("format", "")).startswith(
                "deadbeat.discrete-model/"):
            try:
                model = DiscreteModel.from_dict(data, source=str(path))
            except ValueError:
                return "discrete model (unreadable)", None
            rho = float(np.max(np.abs(model.eigenvalues())))
            note = (f"discrete model '{model.name}': {model.n} states, {model.m} input(s), "
                    f"dt {model.dt:g} {model.time_unit}, spectral radius {rho:.6g}")
            if rho > 1 + UNSTABLE_MARGIN:
                worst = model.eigenvalues()[np.argmax(np.abs(model.eigenvalues()))]
                return note + " (UNSTABLE)", (
                    f"The model in `{path.name}` is unstable: its eigenvalue {worst:.6g} lies "
                    f"outside the unit circle (|z| = {rho:.6g}), so its free run grows and "
                    "an open-loop plan from it drifts; a feedback law designed on it may "
                    "still work, but check the identification (a longer or richer test run)")
            return note + " (stable)", None
        return "JSON", None
    return {".md": "Markdown", ".html": "HTML page", ".c": "C source", ".h": "C header",
            ".mat": "MATLAB data"}.get(suffix, "file"), None


def _inline_renderer():
    from markdown_it import MarkdownIt

    md = MarkdownIt("commonmark", {"html": False, "linkify": False, "typographer": False})
    return md


_CODE_SPAN = re.compile(r"`([^`\n]+)`")


class Report:
    """A report under construction.

    Parameters
    ----------
    title : str
    intro : str, optional
        A first paragraph (Markdown inline markup).
    inputs : mapping of str to str, optional
        What the study read or assumed, for the provenance table (more with
        :meth:`input`).

    Examples
    --------
    >>> from deadbeat.analysis import Report
    >>> r = Report("Study")
    >>> r.section("Numbers")
    >>> _ = r.table(["what", "value"], [["peak", 240979.0]])
    >>> "| peak | 240979 |" in r.markdown()
    True
    >>> "<code>peak</code>" in Report("T", intro="the `peak`").html()
    True
    """

    def __init__(self, title: str, *, intro: str = "",
                 inputs: dict[str, str] | None = None) -> None:
        self.title = title
        self.intro = intro
        self._sections: list[_Section] = []
        self._warnings: list[str] = []
        self._inputs: list[tuple[str, str]] = [(str(k), str(v)) for k, v in
                                               (inputs or {}).items()]
        self.files: dict[str, bytes | str] = {}
        self.created = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0)

    # ------------------------------------------------------------ building
    def section(self, title: str) -> None:
        """Start a new section; later text, tables and figures go into it."""
        self._sections.append(_Section(title))

    def _current(self) -> _Section:
        if not self._sections:
            self.section("Results")
        return self._sections[-1]

    def text(self, paragraph: str) -> None:
        """A paragraph (Markdown inline markup: `` `code` ``, ``*emphasis*``)."""
        self._current().blocks.append(_Paragraph(str(paragraph)))

    def warning(self, sentence: str) -> None:
        """A warning: shown where it is written, flagged, and listed again at the top."""
        self._current().blocks.append(_Paragraph(str(sentence), "warning"))
        self._warnings.append(str(sentence))

    def input(self, name: str, value: Any) -> None:
        """Record one input of the study (a file, a model, an option) for the provenance."""
        self._inputs.append((str(name), str(value)))

    def table(self, header: Sequence[str], rows: Sequence[Sequence[Any]], *,
              caption: str = "") -> ReportTable:
        """A table; numbers are formatted with 6 significant digits."""
        t = ReportTable(tuple(map(str, header)),
                        tuple(tuple(_cell(c) for c in row) for row in rows), caption)
        self._current().blocks.append(t)
        return t

    def figure(self, fig: Any, filename: str, *, caption: str = "") -> ReportFigure:
        """A matplotlib figure, saved as PNG (and closed); its style problems are recorded."""
        import matplotlib.pyplot as plt

        from .._plotting import figure_problems

        problems = tuple(figure_problems(fig))
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        f = ReportFigure(filename, buf.getvalue(), caption, problems)
        self._current().blocks.append(f)
        return f

    def attach(self, filename: str, content: bytes | str) -> None:
        """A file written beside the report (a model, a gain, a log)."""
        self.files[filename] = content

    @property
    def section_titles(self) -> list[str]:
        """The titles of the sections so far."""
        return [s.title for s in self._sections]

    @property
    def warnings(self) -> list[str]:
        """The warnings so far (those :meth:`write` finds in the files beside it included)."""
        return list(self._warnings)

    # ------------------------------------------------------------ rendering
    def _provenance(self) -> dict[str, Any]:
        import scipy

        from .. import __version__

        argv = [os.path.basename(sys.argv[0])] + sys.argv[1:] if sys.argv and sys.argv[0] \
            else []
        command = " ".join(argv) if argv and argv[0] in ("deadbeat", "__main__.py") else ""
        if command.startswith("__main__.py"):
            command = "deadbeat" + command[len("__main__.py"):]
        return {"version": __version__, "date": self.created.isoformat(),
                "python": sys.version.split()[0], "numpy": np.__version__,
                "scipy": scipy.__version__, "command": command,
                "inputs": list(self._inputs), "paper_notes": PAPER_NOTES}

    def _files_beside(self, out: Path | None) -> tuple[list[dict[str, str]], list[str]]:
        if out is None:
            return [], []
        rows, warnings = [], []
        for path in sorted(out.iterdir()):
            if path.name in ("report.md", "report.html") or path.name.startswith("."):
                continue
            note, warning = _describe(path)
            if warning is not None:
                warnings.append(warning)
            size = (_size(sum(p.stat().st_size for p in path.rglob("*") if p.is_file()))
                    if path.is_dir() else _size(path.stat().st_size))
            name = path.name + ("/" if path.is_dir() else "")
            rows.append({"name": name, "href": urllib.parse.quote(name), "size": size,
                         "note": note})
        return rows, warnings

    def _context(self, out: Path | None) -> dict[str, Any]:
        files, found = self._files_beside(out)
        warnings = self._warnings + [w for w in found if w not in self._warnings]
        used: set[str] = set()
        sections = []
        for sec in self._sections:
            anchor = re.sub(r"[^a-z0-9]+", "-", sec.title.lower()).strip("-") or "section"
            while anchor in used:
                anchor += "-"
            used.add(anchor)
            sections.append({"title": sec.title, "anchor": anchor, "blocks": sec.blocks})
        return {"title": self.title, "intro": self.intro, "sections": sections,
                "warnings": warnings, "files": files, "provenance": self._provenance()}

    def _environment(self, html: bool, out: Path | None):
        import jinja2
        from markupsafe import Markup, escape

        env = jinja2.Environment(
            loader=jinja2.PackageLoader("deadbeat.analysis", "templates"),
            autoescape=html, undefined=jinja2.StrictUndefined, keep_trailing_newline=True,
            trim_blocks=False, lstrip_blocks=False,
        )
        beside = set()
        if out is not None:
            beside = {p.name for p in out.iterdir()} | {f"{p.name}/" for p in out.iterdir()
                                                       if p.is_dir()}
        beside |= set(self.files) | {f.filename for f in self.figures()}
        renderer = _inline_renderer()

        def link_files(text: str) -> str:
            def sub(m: re.Match) -> str:
                name = m.group(1)
                return f"[`{name}`](<{name}>)" if name in beside else m.group(0)
            return _CODE_SPAN.sub(sub, text)

        def inline(text: Any) -> Any:
            if not html:
                return str(text)
            return Markup(renderer.renderInline(link_files(str(text))))

        env.filters["inline"] = inline
        env.filters["b64"] = lambda data: base64.b64encode(data).decode("ascii")
        env.filters["cell"] = lambda c: str(c).replace("|", "\\|")
        env.globals["escape"] = escape
        return env

    def markdown(self, out_dir: str | os.PathLike | None = None) -> str:
        """The report as Markdown; figures referenced by file name."""
        out = Path(out_dir) if out_dir is not None else None
        text = self._environment(False, out).get_template("report.md.j2").render(
            **self._context(out))
        return re.sub(r"\n{3,}", "\n\n", text).strip() + "\n"

    def html(self, out_dir: str | os.PathLike | None = None) -> str:
        """The report as one self-contained HTML page (images embedded as base64)."""
        out = Path(out_dir) if out_dir is not None else None
        return self._environment(True, out).get_template("report.html.j2").render(
            **self._context(out))

    def figures(self) -> list[ReportFigure]:
        """Every figure, in order."""
        return [b for s in self._sections for b in s.blocks if isinstance(b, ReportFigure)]

    def write(self, out_dir: str | os.PathLike, *, force: bool = False) -> Path:
        """Write ``report.md``, ``report.html``, the PNG figures and the attached files."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        for f in self.figures():
            write_atomic(out / f.filename, f.png, force=force)
        for name, content in self.files.items():
            write_atomic(out / name, content, force=force)
        write_atomic(out / "report.md", self.markdown(out), force=force)
        write_atomic(out / "report.html", self.html(out), force=force)
        return out / "report.html"
