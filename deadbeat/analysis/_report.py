"""Reports: sections of text, tables and figures, written as Markdown and self-contained HTML.

``Report`` collects what a study found; ``write(out_dir)`` writes ``report.md``
(figures as PNG files beside it) and ``report.html`` (the same figures embedded
as base64, so the page opens without a server and without the folder).
"""

from __future__ import annotations

import base64
import html
import io
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .._files import write_atomic

__all__ = ["Report", "ReportTable", "ReportFigure", "prepare_output_dir"]


@dataclass(frozen=True)
class ReportTable:
    """A table: ``header`` and ``rows`` of already formatted cells."""

    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    caption: str = ""


@dataclass(frozen=True)
class ReportFigure:
    """A figure as PNG bytes, with the file name it gets beside the report."""

    filename: str
    png: bytes
    caption: str = ""


@dataclass
class _Section:
    title: str
    blocks: list[Any] = field(default_factory=list)


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def prepare_output_dir(path: str | os.PathLike | None, *, default_stem: str,
                       force: bool = False) -> Path:
    """The folder a report goes into: a new one, or an existing one only with ``force``.

    With ``path`` None, a new folder ``default_stem`` (or ``default_stem-2``, ...) in the
    current directory.

    Raises
    ------
    FileExistsError
        ``path`` exists, is not empty, and ``force`` is false.
    OutputPathError
        The folder cannot be made there (the message names it).
    """
    from .._files import output_error

    if path is None:
        base = Path.cwd() / default_stem
        candidate, k = base, 1
        while candidate.exists():
            k += 1
            candidate = base.with_name(f"{default_stem}-{k}")
        try:
            candidate.mkdir(parents=True)
        except OSError as exc:
            raise output_error(candidate, exc) from None
        return candidate
    out = Path(path)
    if out.exists():
        if not out.is_dir():
            raise FileExistsError(f"{out} exists and is not a folder")
        if any(out.iterdir()) and not force:
            raise FileExistsError(f"{out} exists and is not empty; pass --force to write into it")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise output_error(out, exc) from None
    return out


class Report:
    """A report under construction.

    Examples
    --------
    >>> from deadbeat.analysis import Report
    >>> r = Report("Study")
    >>> r.section("Numbers")
    >>> _ = r.table(["what", "value"], [["peak", 240979.0]])
    >>> "| peak | 240979 |" in r.markdown()
    True
    """

    def __init__(self, title: str, *, intro: str = "") -> None:
        self.title = title
        self.intro = intro
        self._sections: list[_Section] = []
        self.files: dict[str, bytes | str] = {}

    # ------------------------------------------------------------ building
    def section(self, title: str) -> None:
        """Start a new section; later text, tables and figures go into it."""
        self._sections.append(_Section(title))

    def _current(self) -> _Section:
        if not self._sections:
            self.section("Results")
        return self._sections[-1]

    def text(self, paragraph: str) -> None:
        """A paragraph (Markdown inline markup is kept as is)."""
        self._current().blocks.append(str(paragraph))

    def table(self, header: Sequence[str], rows: Sequence[Sequence[Any]], *,
              caption: str = "") -> ReportTable:
        """A table; numbers are formatted with 6 significant digits."""
        t = ReportTable(tuple(map(str, header)),
                        tuple(tuple(_cell(c) for c in row) for row in rows), caption)
        self._current().blocks.append(t)
        return t

    def figure(self, fig: Any, filename: str, *, caption: str = "") -> ReportFigure:
        """A matplotlib figure, saved as PNG (and closed)."""
        import matplotlib.pyplot as plt

        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        f = ReportFigure(filename, buf.getvalue(), caption)
        self._current().blocks.append(f)
        return f

    def attach(self, filename: str, content: bytes | str) -> None:
        """A file written beside the report (a model, a gain, a log)."""
        self.files[filename] = content

    @property
    def section_titles(self) -> list[str]:
        """The titles of the sections so far."""
        return [s.title for s in self._sections]

    # ------------------------------------------------------------ rendering
    def markdown(self) -> str:
        """The report as Markdown; figures referenced by file name."""
        out = [f"# {self.title}", ""]
        if self.intro:
            out += [self.intro, ""]
        for sec in self._sections:
            out += [f"## {sec.title}", ""]
            for b in sec.blocks:
                if isinstance(b, ReportTable):
                    if b.caption:
                        out += [f"*{b.caption}*", ""]
                    out.append("| " + " | ".join(b.header) + " |")
                    out.append("|" + "|".join("---" for _ in b.header) + "|")
                    out += ["| " + " | ".join(r) + " |" for r in b.rows]
                    out.append("")
                elif isinstance(b, ReportFigure):
                    out += [f"![{b.caption or b.filename}]({b.filename})", ""]
                    if b.caption:
                        out += [f"*{b.caption}*", ""]
                else:
                    out += [b, ""]
        return "\n".join(out)

    def html(self) -> str:
        """The report as one self-contained HTML page (images embedded as base64)."""
        esc = html.escape
        out = [
            "<!DOCTYPE html>",
            "<html lang='en'><head><meta charset='utf-8'>",
            f"<title>{esc(self.title)}</title>",
            "<style>body{font-family:system-ui,sans-serif;max-width:60em;margin:2em auto;"
            "padding:0 1em;line-height:1.45}table{border-collapse:collapse;margin:1em 0}"
            "td,th{border:1px solid #bbb;padding:.25em .6em;text-align:right}"
            "th{background:#eee}img{max-width:100%}figcaption,caption{font-style:italic}"
            "</style></head><body>",
            f"<h1>{esc(self.title)}</h1>",
        ]
        if self.intro:
            out.append(f"<p>{esc(self.intro)}</p>")
        for sec in self._sections:
            out.append(f"<h2>{esc(sec.title)}</h2>")
            for b in sec.blocks:
                if isinstance(b, ReportTable):
                    out.append("<table>")
                    if b.caption:
                        out.append(f"<caption>{esc(b.caption)}</caption>")
                    out.append("<tr>" + "".join(f"<th>{esc(h)}</th>" for h in b.header) + "</tr>")
                    for r in b.rows:
                        out.append("<tr>" + "".join(f"<td>{esc(c)}</td>" for c in r) + "</tr>")
                    out.append("</table>")
                elif isinstance(b, ReportFigure):
                    data = base64.b64encode(b.png).decode("ascii")
                    out.append(f"<figure><img alt='{esc(b.caption or b.filename)}' "
                               f"src='data:image/png;base64,{data}'>")
                    if b.caption:
                        out.append(f"<figcaption>{esc(b.caption)}</figcaption>")
                    out.append("</figure>")
                else:
                    out.append(f"<p>{esc(b)}</p>")
        out.append("</body></html>")
        return "\n".join(out)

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
        write_atomic(out / "report.md", self.markdown() + "\n", force=force)
        write_atomic(out / "report.html", self.html() + "\n", force=force)
        return out / "report.html"
