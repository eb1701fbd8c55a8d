"""``deadbeat demo`` and ``deadbeat reproduce``: the main job and the paper's results."""

from __future__ import annotations

from pathlib import Path

import typer

from .common import FORCE_OPTION, JSON_OPTION, cli_errors, console, emit, err_console

__all__ = ["register"]


def register(app: typer.Typer) -> None:
    """Add ``demo`` and ``reproduce`` to the application."""

    @app.command("reproduce")
    @cli_errors
    def reproduce_cmd(
        out: Path = typer.Option(None, "-o", "--out",
                                 help="Report folder (default: a new deadbeat-reproduce folder "
                                      "in the current directory)."),
        force: bool = FORCE_OPTION,
        as_json: bool = JSON_OPTION,
    ) -> None:
        """Regenerate the paper's tables and figures, each beside the printed value.

        Writes report.md and a self-contained report.html with every figure, and
        exits 1 if any reproduced value falls outside its tolerance.
        """
        from ..analysis import reproduce

        with console.status("reproducing the paper") as status:
            result = reproduce(out, force=force,
                               progress=lambda name: status.update(f"reproducing: {name}"))
        data = {
            "report": str(result.path),
            "all_ok": result.all_ok,
            "comparisons": [
                {"item": c.item, "paper": c.paper, "target": c.target, "derived": c.derived,
                 "deviation": c.deviation, "rtol": c.rtol, "ok": c.ok, "note": c.note}
                for c in result.comparisons
            ],
        }

        def human(con):
            ok = sum(c.ok for c in result.comparisons)
            con.print(f"{ok} of {len(result.comparisons)} reproduced values within tolerance")
            for c in result.failed():
                con.print(f"  outside tolerance: {c.item}: {c.derived:.6g} vs {c.target:.6g}")
            con.print(f"report: {result.path}")

        emit(data, human, as_json)
        if not result.all_ok:
            err_console.print("failed: some reproduced values are outside their tolerance")
            raise typer.Exit(1)
