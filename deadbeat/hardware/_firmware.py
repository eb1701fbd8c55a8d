"""The board firmware, generated with an exported controller (``export-c ... --board``).

:func:`write_board` adds to an export folder (``deadbeat.synthesis.export_c``) the
portable C99 core that speaks ``docs/rig-protocol.md`` and runs the exported
controller's rig step in the sample interrupt, its hardware-abstraction interface,
the POSIX host port and a Makefile fragment, so that::

    make -C DIR board-host
    DIR/board-host --listen 127.0.0.1:PORT

serves a board whose hardware is the exported plant step. The C lives in
``deadbeat/hardware/firmware/``: the core, the interface and the POSIX port are the
same for every export; four small files (``*.in``) are rendered by one function,
:func:`render`, from what the export wrote. The binding calls only the controller's
public rig API (``NAME_rig_set_aim``, ``NAME_rig_reset``, ``NAME_rig_step``), so any
controller with a rig step fits.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from string import Template

import numpy as np

from .._files import write_atomic
from ..errors import ExportError
from ._onboard import BOARD_CONTROLLERS, controller_description, controller_fingerprint

__all__ = [
    "BoardFirmware",
    "write_board",
    "check_board_target",
    "render",
    "BOARD_FILES",
    "BOARD_CFLAGS",
    "POSIX_CFLAGS",
]

#: The flags the portable core (and the controller binding) compile warning-free under.
BOARD_CFLAGS = "-std=c99 -Wall -Wextra -Werror -pedantic -O2"
#: What the POSIX host port adds (sockets, threads, clock_nanosleep; lock-step and faults).
POSIX_CFLAGS = "-D_POSIX_C_SOURCE=200809L -DDBFW_LOCKSTEP=1 -DDBFW_FAULTS=1"
#: Files copied as they are (folder ``board/`` of the export).
_STATIC = ("dbfw_core.c", "dbfw_core.h", "dbfw_hal.h", "dbfw_controller.h", "host_plant.h",
           "port_posix.c")
#: Files rendered from ``NAME.in``.
_RENDERED = ("dbfw_config.h", "dbfw_controller.c", "host_plant.c", "board.mk")
#: Every file the board adds, relative to the export folder (and the Makefile it extends).
BOARD_FILES = tuple(f"board/{name}" for name in (*_STATIC, *_RENDERED, "README.md"))
#: The line that makes the export's Makefile build the board.
MAKE_INCLUDE = "include board/board.mk"
#: The paper's rig (docs/rig-protocol.md): 12-bit counters, 86,400 counts per revolution,
#: 10 V over 4096 DAC counts, sample periods 0.5 to 50 ms.
DEFAULT_HARDWARE = {"counter_bits": 12, "counts_per_rev": 86400,
                    "volts_per_count": 10.0 / 4096, "dt_min": 0.0005, "dt_max": 0.05}
#: Characters a C string literal and a HELLO reply's name keep (others become '?').
_NAME_SAFE = re.compile(r"[^A-Za-z0-9 _.,:;+\-=()/|<>]")


class _Template(Template):
    """``@{NAME}`` placeholders: C and make use ``$`` themselves, never ``@``."""

    delimiter = "@"


@dataclass(frozen=True)
class BoardFirmware:
    """What :func:`write_board` added to an export folder.

    Attributes
    ----------
    out_dir : Path
    files : tuple of Path
        The board's files (``board/...``) and the Makefile it extended.
    controller_hash : int
        The 64-bit hash of the exported parameters the board sends in HELLO (protocol
        version 3); a host refuses a board whose hash is not the one it expects.
    description : str
        The controller in words (as the board's name says it).
    name : str
        The board's name in its HELLO reply.
    dt : float
        The controller's sample period, s (the only one an on-board move runs at).
    build_command : str
        ``make -C DIR board-host``.
    run_command : str
        ``DIR/board-host --listen 127.0.0.1:5555``.
    """

    out_dir: Path
    files: tuple[Path, ...]
    controller_hash: int
    description: str
    name: str
    dt: float
    build_command: str
    run_command: str


def render(name: str, **values: object) -> str:
    """The text of the firmware file ``name``: as stored, or rendered from ``name.in``.

    Raises
    ------
    ExportError
        No such file, or a placeholder without a value.
    """
    base = resources.files("deadbeat.hardware") / "firmware"
    static = base / name
    if static.is_file():
        return static.read_text(encoding="utf-8")
    template = base / f"{name}.in"
    if not template.is_file():
        raise ExportError(f"the board firmware has no file {name}")
    try:
        return _Template(template.read_text(encoding="utf-8")).substitute(
            {k: str(v) for k, v in values.items()})
    except KeyError as exc:
        raise ExportError(f"firmware template {name}.in needs a value for {exc}") from None


def _c_string(text: str, limit: int = 100) -> str:
    return _NAME_SAFE.sub("?", text)[:limit]


def _c_array(values) -> str:
    return ", ".join(repr(float(v)) for v in values)


def check_board_target(out_dir: str | os.PathLike, *, force: bool = False) -> None:
    """Refuse before anything is written when the board's files exist and ``force`` is false.

    Raises
    ------
    FileExistsError
        A board file is already in ``out_dir``.
    """
    out = Path(out_dir)
    existing = [name for name in BOARD_FILES if (out / name).exists()]
    if existing and not force:
        raise FileExistsError(f"{out} already has {', '.join(existing)}; pass --force to "
                              "overwrite")


def write_board(result, model, *, mode: str = "robust", force: bool = False,
                counter_bits: int = DEFAULT_HARDWARE["counter_bits"],
                counts_per_rev: int = DEFAULT_HARDWARE["counts_per_rev"],
                volts_per_count: float = DEFAULT_HARDWARE["volts_per_count"],
                dt_min: float = DEFAULT_HARDWARE["dt_min"],
                dt_max: float = DEFAULT_HARDWARE["dt_max"]) -> BoardFirmware:
    """Add the board firmware to the folder an export wrote.

    Parameters
    ----------
    result : ExportResult
        What ``deadbeat.synthesis.export_c`` returned; its controller needs a rig step
        (``NAME_rig_step``: a model in encoder counts and their differences).
    model : DiscreteModel
        The model it was exported from (its A, B, dt enter the controller's hash).
    mode : {"robust", "time-optimal"}, optional
        The saturating controller's mode the export used.
    force : bool, optional
        Overwrite board files already there.
    counter_bits, counts_per_rev, volts_per_count, dt_min, dt_max : optional
        The board's hardware as its HELLO reply describes it (default: the paper's rig);
        a port may override them with build flags too.

    Returns
    -------
    BoardFirmware

    Raises
    ------
    ExportError
        A controller without a rig step, an open-loop sequence, a sample period or
        hardware the protocol cannot carry.
    FileExistsError
        A board file exists and ``force`` is false (nothing is written).

    Examples
    --------
    >>> import tempfile
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import export_c
    >>> from deadbeat.hardware import write_board
    >>> m = load_model("experiment")
    >>> out = tempfile.mkdtemp()
    >>> fw = write_board(export_c(m, out_dir=out), m)
    >>> fw.build_command == f"make -C {out} board-host", f"{fw.controller_hash:016x}"[:4] != ""
    (True, True)
    """
    if result.controller not in BOARD_CONTROLLERS:
        raise ExportError(
            f"--board runs a feedback controller in the sample interrupt ("
            f"{' or '.join(BOARD_CONTROLLERS)}); '{result.controller}' is open-loop tables "
            "for one initial error")
    if not result.rig:
        raise ExportError(
            "--board needs the controller's rig step (NAME_rig_step: encoder counts in, DAC "
            "counts out), which needs a model whose states are encoder positions in counts "
            f"then their one-sample differences (such as experiment); model '{model.name}' has "
            f"states {list(model.states)}")
    n_pos = result.nx // 2
    if not 1 <= n_pos <= 16 or not 1 <= result.nu <= 16:
        raise ExportError(f"the board carries 1..16 counters and D/A channels, got {n_pos} and "
                          f"{result.nu}")
    if not 4 <= counter_bits <= 16:
        raise ExportError(f"counter_bits must be in 4..16 (raw counters are u16), got "
                          f"{counter_bits}")
    dt_us = round(result.dt * 1e6)
    if abs(dt_us - result.dt * 1e6) > 1e-6 * max(1.0, dt_us) or dt_us < 1:
        raise ExportError(f"the protocol carries the sample period in whole microseconds; "
                          f"the controller's is {result.dt:g} s")
    lo_us, hi_us = round(dt_min * 1e6), round(dt_max * 1e6)
    if not 1 <= lo_us <= dt_us <= hi_us < 2**32:
        raise ExportError(f"the controller's sample period {result.dt * 1e3:g} ms must lie in "
                          f"the board's {dt_min * 1e3:g}..{dt_max * 1e3:g} ms")
    lo, hi = result.dac_range
    if not -32768 <= lo < 0 < hi <= 32767:
        raise ExportError(f"the protocol carries DAC commands as i16; the range is {lo}..{hi}")
    check_board_target(result.out_dir, force=force)

    umax = None if result.umax is None else np.asarray(result.umax, dtype=float)
    kind_mode = mode if result.controller == "saturating" else None
    digest = controller_fingerprint(model, controller=result.controller, umax=umax,
                                    mode=kind_mode, dac_range=(lo, hi))
    description = controller_description(model, controller=result.controller, umax=umax,
                                         mode=kind_mode)
    P = result.prefix
    name = _c_string(f"{P}: {description}")
    aim = np.zeros(n_pos) if result.target is None else np.asarray(result.target, dtype=float)
    states = list(model.states)
    plant_kind = result.plant
    endpoint = np.zeros(result.nx)
    holding = np.zeros(result.nu)
    if plant_kind == "nonlinear":
        endpoint, holding = _nonlinear_reference(result)
    values = {
        "P": P,
        "TOOL": _tool_version(),
        "DESCRIPTION": _c_string(description, 160),
        "HASH": f"{digest:016x}",
        "NPOS": n_pos,
        "NU": result.nu,
        "POSITIONS": _c_string(", ".join(states[:n_pos]), 80),
        "INPUTS": _c_string(", ".join(model.inputs), 80),
        "DT_US": dt_us,
        "DAC_MIN": lo,
        "DAC_MAX": hi,
        "NAME": name,
        "COUNTER_BITS": counter_bits,
        "COUNTS_PER_REV": int(counts_per_rev),
        "VOLTS_PER_COUNT_UV": round(volts_per_count * 1e6),
        "DT_MIN_US": lo_us,
        "DT_MAX_US": hi_us,
        "REAL": "float" if result.use_float else "double",
        "KIND": plant_kind,
        "ENDPOINT": _c_array(endpoint),
        "HOLDING": _c_array(holding),
        "ORIGIN": _c_array(aim),
    }
    out = Path(result.out_dir)
    texts = {f"board/{n}": render(n) for n in _STATIC}
    texts.update({f"board/{n}": render(n, **values) for n in _RENDERED})
    texts["board/README.md"] = _readme(values, description, result)
    for rel, text in texts.items():
        write_atomic(out / rel, text, force=True)  # (checked above: new, or force)
    makefile = out / "Makefile"
    make_text = makefile.read_text(encoding="utf-8")
    if MAKE_INCLUDE not in make_text.splitlines():
        write_atomic(makefile, make_text.rstrip("\n") + f"\n\n# the board firmware\n"
                     f"{MAKE_INCLUDE}\n", force=True)
    return BoardFirmware(
        out_dir=out, files=(*(out / rel for rel in texts), makefile), controller_hash=digest,
        description=description, name=name, dt=result.dt,
        build_command=f"make -C {out} board-host",
        run_command=f"{out / 'board-host'} --listen 127.0.0.1:5555",
    )


def _nonlinear_reference(result) -> tuple[np.ndarray, np.ndarray]:
    """x* and u* of a nonlinear plant step, read back from the header the export wrote."""
    text = (Path(result.out_dir) / f"{result.prefix}_plant.h").read_text(encoding="utf-8")
    out = []
    for key, size in (("X_STAR", result.nx), ("U_STAR", result.nu)):
        m = re.search(rf"{result.prefix}_{key}\[[^\]]*\]\s*=\s*\{{([^}}]*)\}}", text)
        if m is None:
            raise ExportError(f"the nonlinear plant header has no {result.prefix}_{key}")
        nums = [float(v.rstrip("fF")) for v in m.group(1).split(",") if v.strip()]
        if len(nums) != size or not all(math.isfinite(v) for v in nums):
            raise ExportError(f"{result.prefix}_{key} must hold {size} finite numbers")
        out.append(np.asarray(nums))
    return out[0], out[1]


def _tool_version() -> str:
    from .. import __version__

    return __version__


def _readme(values: dict, description: str, result) -> str:
    P = values["P"]
    return "\n".join([
        f"# The board firmware for {P}",
        "",
        f"Generated by deadbeat {values['TOOL']} with the controller ({description}); "
        f"controller hash `{values['HASH']}` (sent in HELLO, protocol version 3).",
        "",
        "```",
        "make board-host                                 # the POSIX host build",
        "./board-host --listen 127.0.0.1:5555 [--lockstep]",
        "deadbeat rig move --port socket://127.0.0.1:5555 --target 3000,1000 --on-board \\",
        "    --model MODEL --controller " + result.controller,
        "```",
        "",
        "Files:",
        "",
        "- `dbfw_core.c`, `dbfw_core.h`: the portable core (protocol versions 1-3, retry cache,",
        "  watchdog, counter extension, DAC limiting, the on-board move).",
        "- `dbfw_hal.h`: the interface a port implements (read counters, write DAC, start the",
        "  periodic timer, serial bytes out, critical section, events).",
        "- `dbfw_config.h`: this board's constants; `dbfw_controller.c`: the binding to",
        f"  `{P}_rig_step` (generated).",
        "- `port_posix.c`, `host_plant.c`: the POSIX host port (TCP link, clock_nanosleep",
        f"  timer, `{P}_plant_step` as the hardware with {values['COUNTER_BITS']}-bit counters).",
        "",
        "To port: implement `dbfw_hal.h` in one file; call `dbfw_init` at power-up,",
        "`dbfw_serial_rx` with received bytes and `dbfw_poll` from the main loop, and",
        "`dbfw_timer_isr` from the timer interrupt. Compile `dbfw_core.c`, `dbfw_controller.c`",
        f"and `{P}.c` (with the controller's own sources) under `{BOARD_CFLAGS}`.",
        "The POSIX port adds `" + POSIX_CFLAGS + "`.",
        "",
    ])
