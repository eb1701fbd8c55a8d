"""``deadbeat rig ...``: the emulator, the test run, verification moves, the whole session."""

from __future__ import annotations

import signal
import sys
from pathlib import Path

import typer

from ..hardware import load_simrig_config
from .common import BadInput, cli_errors

__all__ = ["register", "rig_app"]

rig_app = typer.Typer(
    name="rig",
    help="Drive the rig (or its simulation): emulator, test run, verification moves, session.",
    no_args_is_help=True,
)


@rig_app.command("emulate")
@cli_errors
def emulate(
    listen: str = typer.Option("127.0.0.1:5555", "--listen",
                               help="HOST:PORT to listen on; port 0 picks a free one."),
    config: Path = typer.Option(None, "--config",
                                help="Rig TOML (simrig.toml keys); default: the paper's rig."),
    lockstep: bool = typer.Option(False, "--lockstep",
                                  help="Advance one sample per exchange (else real time)."),
    allow_remote: bool = typer.Option(False, "--allow-remote",
                                      help="Allow an address other than loopback."),
    fault: list[str] = typer.Option([], "--fault",
                                    help="Inject KIND:AT[:COUNT], KIND drop, crc or close "
                                    "(AT counts EXCHANGE frames from 1; for tests)."),
    events: Path = typer.Option(None, "--events",
                                help="Append one JSON line per event (commands of 0, faults)."),
) -> None:
    """Serve the simulated rig over TCP with the rig wire protocol (docs/rig-protocol.md)."""
    from ..hardware._emulator import parse_fault, parse_listen, serve

    try:
        address = parse_listen(listen, allow_remote=allow_remote)
        faults = [parse_fault(f) for f in fault]
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    cfg = load_simrig_config(config)
    stop = {"flag": False}

    def on_signal(signum, frame):  # noqa: ARG001
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_signal)

    def ready(bound):
        mode = "lock-step" if lockstep else "wall-clock"
        sys.stdout.write(f"listening on {bound[0]}:{bound[1]} ({mode}, dt {cfg.dt * 1e3:g} ms)\n")
        sys.stdout.flush()

    try:
        serve(address, cfg, lockstep=lockstep, faults=faults, events=events, on_ready=ready,
              should_stop=lambda: stop["flag"])
    except KeyboardInterrupt:
        pass


def register(app: typer.Typer) -> None:
    """Add ``rig`` to the ``deadbeat`` command."""
    app.add_typer(rig_app, name="rig")
