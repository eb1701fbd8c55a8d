"""``python -m deadbeat.hardware emulate ...``: the emulator without the full command line.

The same options as ``deadbeat rig emulate``, for a board-side process that should
start fast (it loads only the hardware layer).
"""

from __future__ import annotations

import argparse
import sys

from ..errors import DeadbeatError
from ._emulator import run_emulator
from ._protocol import PROTOCOL_VERSION


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deadbeat.hardware",
                                     description="Serve the simulated rig over TCP.")
    sub = parser.add_subparsers(dest="command", required=True)
    emu = sub.add_parser("emulate", help="Serve the simulated rig (see 'deadbeat rig emulate').")
    emu.add_argument("--listen", default="127.0.0.1:5555", help="HOST:PORT; port 0: a free one.")
    emu.add_argument("--config", help="Simulated rig TOML (keys of simrig.toml).")
    emu.add_argument("--lockstep", action="store_true", help="One sample per exchange.")
    emu.add_argument("--allow-remote", action="store_true", help="Allow a non-loopback address.")
    emu.add_argument("--fault", action="append", default=[], help="KIND:AT[:COUNT] (tests).")
    emu.add_argument("--events", help="Append one JSON line per event to this file.")
    emu.add_argument("--reset-on-connect", action="store_true",
                     help="A fresh rig for every connection (tests).")
    emu.add_argument("--protocol", type=int, default=PROTOCOL_VERSION,
                     help="Newest protocol version spoken (1: an older board, raw 12-bit "
                     "counters on the wire; 2: no on-board move).")
    emu.add_argument("--model", help="Model (built-in name or JSON) of the on-board "
                     "controller (protocol 3's on-board move).")
    emu.add_argument("--controller", help="On-board controller: deadbeat or saturating.")
    emu.add_argument("--umax", type=float, help="Its command limit, DAC counts (default: the "
                     "model's recorded limit, as export-c).")
    emu.add_argument("--mode", default="robust", help="The saturating controller's mode.")
    args = parser.parse_args(argv)
    try:
        run_emulator(args.listen, config=args.config, lockstep=args.lockstep,
                     allow_remote=args.allow_remote, faults=args.fault, events=args.events,
                     reset_on_connect=args.reset_on_connect, protocol=args.protocol,
                     model=args.model, controller=args.controller, umax=args.umax,
                     mode=args.mode)
    except (ValueError, FileNotFoundError) as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    except (DeadbeatError, OSError) as exc:
        sys.stderr.write(f"failed: {exc}\n")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
