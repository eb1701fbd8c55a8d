"""``deadbeat demo`` and ``deadbeat reproduce``: the main job and the paper's results."""

from __future__ import annotations

from pathlib import Path

import typer

from .common import FORCE_OPTION, JSON_OPTION, cli_errors, emit, err_console, progress

__all__ = ["register"]


def register(app: typer.Typer) -> None:
    """Add ``demo`` and ``reproduce`` to the application."""

    @app.command("demo")
    @cli_errors
    def demo_cmd(
        out: Path = typer.Option(None, "-o", "--out",
                                 help="Report folder (default: a new deadbeat-demo folder in "
                                      "the current directory; never an existing one without "
                                      "--force)."),
        port: str = typer.Option("sim", "--port",
                                 help="Rig: 'sim' for the built-in simulated rig (in-process), "
                                      "or a pyserial URL such as socket://127.0.0.1:5555 (the "
                                      "emulator) or /dev/ttyUSB0."),
        export: bool = typer.Option(True, "--export/--no-export",
                                    help="Export, compile and check the C controllers."),
        force: bool = FORCE_OPTION,
        as_json: bool = JSON_OPTION,
    ) -> None:
        """The whole operator workflow on the simulated rig, with a report.

        Test run, identification (robust), deadbeat gains and the saturation
        analysis at the rig's real limit, verification moves (PD, deadbeat,
        saturating, input-shaped), the C controller exported and checked, and
        report.html / report.md in the output folder.
        """
        from ..hardware import demo

        with progress("demo", quiet=as_json) as bar:
            result = demo(out, force=force, port=port, export=export,
                          progress=lambda name: bar.update(description=f"demo: {name}"))

        def human(con):
            from ..hardware._demo import DEMO_UMAX

            con.print(f"identified belt period {result.belt_period:.4f} s; deadbeat gain "
                      + ", ".join(f"{g:.6g}" for g in result.gain.ravel()))
            if result.onset is not None:
                con.print(f"on the identified model, deadbeat from the verification error "
                          f"stops settling below a saturation level of {result.onset:,.0f} DAC "
                          f"counts; the rig's motor saturates at {DEMO_UMAX:,.0f} (the "
                          "paper's Fig. 10)")
            con.print(f"verification moves (peak commands in DAC counts: the saturating "
                      f"controller is limited to the rig's {DEMO_UMAX:,.0f}, the others only "
                      "by the DAC's range):")
            for name, mv in result.moves.items():
                settled = ("settled in " + f"{mv.settled_step * mv.timing.dt:.3f} s"
                           if mv.settled_step is not None else
                           "limit cycle" if mv.limit_cycle else "not settled")
                con.print(f"  {name:<10} {settled:<22} peak command {mv.peak_command}")
            for name, check in result.export_checks.items():
                con.print(f"  C {name}: {check}")
            con.print(f"report: {result.report}")

        emit(result.summary(), human, as_json)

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
        from ..analysis._reproduce import SECTION_COUNT

        with progress("reproducing the paper", total=SECTION_COUNT, quiet=as_json) as bar:
            seen = []

            def step(name: str) -> None:
                bar.update(done=len(seen), description=f"reproducing: {name}")
                seen.append(name)

            result = reproduce(out, force=force, progress=step)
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
