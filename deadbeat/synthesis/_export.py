"""Export a controller as generated C for the robot's controller board.

``export_c`` writes a self-contained folder: ``NAME.c`` and ``NAME.h`` (the
controller, the fixed API below), ``NAME_plant.c``/``.h`` (the model's one-sample
step, for simulation and hardware-in-the-loop tests), ``example_main.c``, a
``Makefile`` and a ``README.md``::

    #define NAME_NX 4          /* states */
    #define NAME_NU 1          /* inputs */
    #define NAME_DT 0.005      /* sample time, s */
    int NAME_step(const double x[NAME_NX], double u[NAME_NU]);  /* 0 = ok */

casadi generates the feedback law and the plant step; the saturating
controller's exact structured solver is transcribed from a C template
(``_export_saturating``), with no third-party solver sources. Every name reaches
the C only after sanitizing (``_export_names``); every number is printed so that
the compiler reads back the same double. Every command the folder documents (the
``Makefile``'s targets, the README's commands, :attr:`ExportResult.build_command`)
builds it as printed.
"""

from __future__ import annotations

import os
import shlex
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._files import write_atomic
from ..errors import DeadbeatError, ExportError, ModelError
from . import _export_casadi as cgen
from . import _export_templates as tpl
from ._controller import saturate
from ._export_names import c_comment_text, c_prefix
from ._export_settings import SEQUENCE_METHODS, ExportSettings, with_export_options

__all__ = [
    "ExportResult",
    "ExportSettings",
    "export_c",
    "CONTROLLERS",
    "MAX_STATES",
    "MAX_INPUTS",
    "MAX_SEQUENCE_STEPS",
]

#: The controllers ``export_c`` writes.
CONTROLLERS = ("deadbeat", "saturating", "sequence", "rig")

#: Largest model exported. A terminal controller serves a few links, two states per
#: vibration mode; 64 states is far beyond that, and the unrolled law costs n*m
#: multiply-adds per sample, which an interrupt routine must afford.
MAX_STATES = 64
#: Largest number of inputs (actuators) exported, for the same reason.
MAX_INPUTS = 16
#: Longest open-loop table: 10^4 samples is 50 s at 5 ms, far past any terminal move,
#: and keeps the const table (steps * m numbers) within a small board's flash.
MAX_SEQUENCE_STEPS = 10_000



@dataclass(frozen=True, eq=False)
class ExportResult:
    """What ``export_c`` wrote and what the C computes.

    Attributes
    ----------
    out_dir : Path
        The folder.
    files : tuple of Path
        Every file written (sources first).
    prefix : str
        The C prefix ``NAME`` after sanitizing (``NAME_step``, ``NAME.h``, ...).
    controller : str
        ``"deadbeat"``, ``"saturating"`` or ``"sequence"``.
    nx, nu : int
        ``NAME_NX``, ``NAME_NU``.
    dt : float
        ``NAME_DT``, seconds.
    umax : (nu,) ndarray or None
        The command limits the step applies (``None``: not limited).
    use_float : bool
        ``float`` instead of ``double`` throughout.
    functions : tuple of str
        The C functions of ``NAME.h``.
    gain : (nu, nx) ndarray or None
        The feedback gain in the law (deadbeat), paper convention ``u = G x``.
    table : (steps, nu) ndarray or None
        The open-loop commands (sequence), already within ``umax``.
    x0 : (nx,) ndarray
        The initial error of the example (and of the sequence).
    rig : bool
        Whether ``NAME_rig_step`` (counts in, DAC counts out) is there.
    target : (npos,) ndarray or None
        Default target of the rig step, in counts (``aim``: its deprecated name).
    dac_range : (int, int)
        The DAC's integer range the rig step clamps to.
    plant : str
        ``"linear"`` (``x+ = A x + B u``) or ``"nonlinear"`` (the mechanical model).
    build_command : str
        A compiler command that builds the example from the folder.
    details : dict
        Controller-specific facts (the saturating controller's horizons, solver).
    """

    out_dir: Path
    files: tuple[Path, ...]
    prefix: str
    controller: str
    nx: int
    nu: int
    dt: float
    umax: np.ndarray | None
    use_float: bool
    functions: tuple[str, ...]
    gain: np.ndarray | None
    table: np.ndarray | None
    x0: np.ndarray
    rig: bool
    target: np.ndarray | None
    dac_range: tuple[int, int]
    plant: str
    build_command: str
    details: Mapping[str, Any] = field(default_factory=dict)

    @property
    def aim(self) -> np.ndarray | None:
        """Deprecated name of :attr:`target`."""
        warnings.warn("ExportResult.aim is deprecated: use target", DeprecationWarning,
                      stacklevel=2)
        return self.target

    @property
    def header(self) -> Path:
        """``NAME.h``."""
        return self.out_dir / f"{self.prefix}.h"

    @property
    def source(self) -> Path:
        """``NAME.c``."""
        return self.out_dir / f"{self.prefix}.c"


# ----------------------------------------------------------------------------- checks
def _check_model(model) -> None:
    from ..models import DiscreteModel

    if not isinstance(model, DiscreteModel):
        raise ExportError(
            f"model must be a DiscreteModel (load_model(...)), got {type(model).__name__}"
        )
    if model.n > MAX_STATES:
        raise ExportError(
            f"model '{c_comment_text(model.name, limit=60)}' has {model.n} states; "
            f"export_c writes at most {MAX_STATES}"
        )
    if model.m > MAX_INPUTS:
        raise ExportError(
            f"model '{c_comment_text(model.name, limit=60)}' has {model.m} inputs; "
            f"export_c writes at most {MAX_INPUTS}"
        )


def _vector(value, size: int, name: str, what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ExportError(f"{name} must be {size} numbers ({what}), got {value!r}") from None
    if arr.size != size:
        raise ExportError(f"{name} must have {size} numbers ({what}), got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ExportError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def _resolve_umax(model, umax) -> np.ndarray | None:
    """``umax`` as given, else the model's recorded limits (``DiscreteModel.recorded_limits``)."""
    if umax is None:
        try:
            return model.recorded_limits()
        except ModelError as exc:
            raise ExportError(str(exc)) from None
    try:
        arr = np.broadcast_to(np.asarray(umax, dtype=float), (model.m,)).copy()
    except (TypeError, ValueError):
        raise ExportError(
            f"umax must be one number or {model.m} (one per input), got {umax!r}"
        ) from None
    if np.all(np.isposinf(arr)):
        return None  # asked for explicitly: no limit (the rig step still clamps to the DAC)
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ExportError(f"umax must be positive and finite (or inf for every input: no "
                          f"limit), got {arr.tolist()}")
    return arr


def _check_gain(gain, model) -> np.ndarray:
    try:
        G = np.atleast_2d(np.asarray(gain, dtype=float))
    except (TypeError, ValueError):
        raise ExportError(f"gain must be a {model.m}x{model.n} matrix, got {gain!r}") from None
    if G.shape != (model.m, model.n):
        raise ExportError(
            f"gain must be {model.m}x{model.n} (inputs x states), got "
            f"{'x'.join(map(str, G.shape))}"
        )
    if not np.all(np.isfinite(G)):
        i, j = np.argwhere(~np.isfinite(G))[0]
        raise ExportError(f"gain must be finite, got {G[i, j]} at [{i}, {j}]")
    return G


def _is_counts_model(model) -> bool:
    """States are encoder positions then their one-sample differences, in counts.

    Either the identification layer's ``meta['differences']`` says so (``{"motor_diff":
    "motor", ...}`` for the last half of the states, in order), or the units say counts
    (the library's ``experiment``).
    """
    if model.n % 2:
        return False
    diffs = model.meta.get("differences")
    if isinstance(diffs, Mapping):
        half = model.n // 2
        pos, dif = model.states[:half], model.states[half:]
        return all(diffs.get(d) == p for p, d in zip(pos, dif, strict=True))
    units = model.meta.get("units")
    text = units.get("states", "") if isinstance(units, Mapping) else str(units or "")
    return "count" in str(text).lower()


def _units_text(model) -> str:
    units = model.meta.get("units")
    if isinstance(units, Mapping):
        text = units.get("states", "")
    else:
        text = units or ""
    return c_comment_text(text or "units as in the model", limit=160)


# ----------------------------------------------------------------------------- controllers
def _deadbeat_gain(model, gain) -> np.ndarray:
    if gain is not None:
        return _check_gain(gain, model)
    from ._deadbeat import deadbeat_gain

    try:
        G = deadbeat_gain(model.A, model.B).G
    except DeadbeatError as exc:
        raise ExportError(f"no deadbeat gain for this model: {exc}") from exc
    return _check_gain(G, model)


def _sequence_table(model, x0, umax, sequence, method, steps):
    from . import _sequences as seqs

    if sequence is not None:
        U = np.atleast_2d(np.asarray(sequence.U, dtype=float))
        used = getattr(sequence, "method", "given")
        if not np.allclose(np.asarray(sequence.x0, dtype=float), x0, rtol=1e-12, atol=0):
            raise ExportError(
                f"sequence was computed for x0 = {np.asarray(sequence.x0).tolist()}, "
                f"not x0 = {x0.tolist()}"
            )
    else:
        method = method or ("min-time" if umax is not None else "deadbeat")
        if method not in SEQUENCE_METHODS:
            raise ExportError(
                f"method must be one of {', '.join(SEQUENCE_METHODS)}, got {method!r}"
            )
        if method in ("min-norm", "minimax") and steps is None:
            raise ExportError(f"method {method!r} needs steps")
        if method in ("minimax", "min-time") and umax is None:
            raise ExportError(f"method {method!r} needs umax")
        try:
            if method == "deadbeat":
                seq = seqs.deadbeat_sequence(model, x0)
            elif method == "min-norm":
                seq = seqs.min_norm_sequence(model, x0, steps=steps)
            elif method == "minimax":
                seq = seqs.minimax_sequence(model, x0, steps=steps, umax=umax)
            else:
                seq = seqs.min_time_sequence(model, x0, umax=umax)
        except DeadbeatError as exc:
            raise ExportError(f"no {method} sequence for x0 = {x0.tolist()}: {exc}") from exc
        if seq.status != "ok":
            raise ExportError(
                f"the {method} sequence for x0 = {x0.tolist()} has status {seq.status!r} "
                f"(peak {seq.peak:.6g}); it cannot be exported as it would be clipped"
            )
        U, used = np.atleast_2d(seq.U), method
    if U.shape[1] != model.m:
        raise ExportError(f"sequence must have {model.m} column(s), got {U.shape[1]}")
    if U.shape[0] == 0:
        raise ExportError("the sequence is empty (x0 is already the target); nothing to export")
    if U.shape[0] > MAX_SEQUENCE_STEPS:
        raise ExportError(
            f"the sequence has {U.shape[0]} steps; export_c writes at most {MAX_SEQUENCE_STEPS}"
        )
    if not np.all(np.isfinite(U)):
        raise ExportError("the sequence must be finite")
    if umax is not None:
        over = np.max(np.abs(U) / umax)
        # A solver's bounded sequence may sit a few parts in 1e9 outside its box; anything
        # more is a sequence designed for other bounds, which clipping would silently spoil.
        if over > 1 + 1e-6:
            raise ExportError(
                f"the {used} sequence peaks at {over:.6g} x umax; clipping it would not "
                "reach the target (use method 'min-time' for bounded commands)"
            )
        U = saturate(U, umax)
    return U, used


# ----------------------------------------------------------------------------- entry point
def export_c(
    model,
    *,
    controller: str = "deadbeat",
    out_dir: str | os.PathLike,
    settings: ExportSettings | None = None,
    **options,
) -> ExportResult:
    """Write a controller as a self-contained folder of C99.

    Parameters
    ----------
    model : DiscreteModel
        The design model; its states are the error ``x - x_target``.
    controller : {"deadbeat", "saturating", "sequence", "rig"}
        ``"deadbeat"``: ``u = sat(G x)`` with the deadbeat gain (or ``gain``).
        ``"sequence"``: open-loop tables for ``x0``. ``"saturating"``: the
        saturation-aware controller (:class:`SaturatingController`), its exact
        structured solver transcribed to C. ``"rig"``: the rig's terminal
        controller (:class:`FrictionBacklashController`, friction and backlash
        from the model's ``meta['rig_nonlinearities']``), double precision.
    out_dir : path-like
        The folder (created if needed).
    settings : ExportSettings, optional
        Everything else: the C prefix, the limits, the initial error, the precision,
        the sequence, the rig step, the plant step, the example (default:
        :class:`ExportSettings`, whose fields document each).
    **options
        Fields of :class:`ExportSettings` by keyword (``prefix="arm"``,
        ``use_float=True``), replacing those of ``settings``.

    Returns
    -------
    ExportResult

    Raises
    ------
    ArgumentError
        A keyword that is not a field of :class:`ExportSettings`, or ``settings``
        that is not one.
    ExportError
        A name that cannot become a C identifier, a model too large, a non-finite
        gain or limit, a sequence that exceeds ``umax``, a rig step on a model whose
        states are not positions and differences, a ``"rig"`` controller asked for
        in single precision or on a model without its nonlinearities.
    FileExistsError
        A file to be written exists and ``force`` is false (nothing is written).

    Examples
    --------
    >>> import tempfile
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import export_c
    >>> r = export_c(load_model("experiment"), out_dir=tempfile.mkdtemp())
    >>> r.prefix, r.nx, r.nu, r.umax.tolist(), r.rig
    ('deadbeat_controller', 4, 1, [1300.0], True)
    >>> sorted(p.name for p in r.files)[:3]
    ['Makefile', 'README.md', 'deadbeat_controller.c']
    >>> from deadbeat.synthesis import ExportSettings
    >>> export_c(load_model("experiment"), out_dir=tempfile.mkdtemp(),
    ...          settings=ExportSettings(prefix="arm"), use_float=True).functions[0]
    'arm_step'
    """
    opts = with_export_options(settings, options)
    prefix, umax, x0, use_float = opts.prefix, opts.umax, opts.x0, opts.use_float
    gain, sequence, method, steps, rig = (opts.gain, opts.sequence, opts.method, opts.steps,
                                          opts.rig)
    mechanical, mode, saturating, target = (opts.mechanical, opts.mode, opts.saturating,
                                            opts.target)
    if controller not in CONTROLLERS:
        raise ExportError(f"controller must be one of {', '.join(CONTROLLERS)}, got {controller!r}")
    _check_model(model)
    P = c_prefix(prefix)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ExportError(f"out_dir {out} exists and is not a folder")
    n, m = model.n, model.m
    umax_arr = _resolve_umax(model, umax)
    x0_arr = (
        _vector(x0, n, "x0", "the initial error, one per state")
        if x0 is not None
        else np.eye(n)[0]
    )
    if controller == "sequence" and x0 is None:
        raise ExportError("the sequence controller needs x0 (the initial error)")
    lo, hi = opts.dac_range

    # rig step
    if rig is None:
        rig = _is_counts_model(model)
    npos = 0
    target_arr = None
    if rig:
        if n % 2:
            raise ExportError(
                f"the rig step needs states that are positions then their one-sample "
                f"differences (an even count); model has {n} states"
            )
        if isinstance(model.meta.get("differences"), Mapping) and not _is_counts_model(model):
            raise ExportError(
                "the rig step needs states that are positions then their one-sample "
                f"differences in the same order; the model's are {list(model.states)} with "
                f"differences {dict(model.meta['differences'])}"
            )
        npos = n // 2
        target_arr = (
            np.zeros(npos) if target is None
            else _vector(target, npos, "target", "target counts, one per encoder position")
        )
    elif target is not None:
        raise ExportError("target is the rig step's (counts); pass rig=True with it")

    names = dict(
        model_name=c_comment_text(model.name, limit=80),
        state_names=tuple(c_comment_text(s, limit=60) for s in model.states),
        input_names=tuple(c_comment_text(s, limit=60) for s in model.inputs),
        units=_units_text(model),
        state_definition=c_comment_text(model.meta.get("state_definition", ""), limit=200),
    )
    from .. import __version__

    gain_arr = table = None
    seq_method = ""
    details: dict[str, Any] = {}
    casadi_funcs = []
    body = ""
    header_extra = ""
    readme_extra = ""
    if controller == "deadbeat":
        gain_arr = _deadbeat_gain(model, gain)
        casadi_funcs.append(cgen.law_function(f"{P}_cg_law", gain_arr, umax_arr))
    elif controller == "sequence":
        table, seq_method = _sequence_table(model, x0_arr, umax_arr, sequence, method, steps)
    elif controller == "rig":
        from ._export_friction import rig_controller_parts

        if use_float:
            raise ExportError("the rig controller is exported in double precision only (its "
                              "plan solves Gram matrices of condition ~1e17)")
        parts = rig_controller_parts(model, umax_arr, prefix=P, use_float=use_float,
                                     controller=saturating)
        body, header_extra, readme_extra = parts.body, parts.header, parts.readme
        details = dict(parts.details)
    else:
        from ._export_saturating import saturating_parts

        if umax_arr is None:
            raise ExportError("the saturating controller needs umax")
        parts = saturating_parts(
            model, umax_arr, prefix=P, use_float=use_float, mode=mode, controller=saturating
        )
        body, header_extra, readme_extra = parts.body, parts.header, parts.readme
        details = dict(parts.details)

    # the plant step
    plant_kind = "linear"
    x_star = u_star = None
    if mechanical is not None:
        from ._export_casadi import nonlinear_step_function

        plant_fn, x_star, u_star = nonlinear_step_function(f"{P}_cg_plant", mechanical, model)
        plant_kind = "nonlinear"
    else:
        plant_fn = cgen.linear_step_function(f"{P}_cg_plant", model.A, model.B)

    import casadi

    spec = tpl.CSpec(
        prefix=P,
        controller=controller,
        nx=n,
        nu=m,
        dt=model.dt,
        use_float=use_float,
        umax=umax_arr,
        x0=x0_arr,
        example_steps=opts.example_steps,
        tool_version=__version__,
        casadi_version=casadi.__version__,
        gain=gain_arr,
        table=table,
        sequence_method=seq_method,
        rig=bool(rig),
        npos=npos,
        target=target_arr,
        dac_min=lo,
        dac_max=hi,
        plant_kind=plant_kind,
        plant_x_star=x_star,
        plant_u_star=u_star,
        extra_header=header_extra,
        extra_readme=readme_extra,
        **names,
    )
    law_code = law_sizes = None
    if casadi_funcs:
        law_code = cgen.generate(casadi_funcs, prefix=f"{P}_cg", use_float=use_float)
        law_sizes = law_code.sizes[f"{P}_cg_law"]
    plant_code = cgen.generate([plant_fn], prefix=f"{P}_cgp", use_float=use_float)

    regenerate = _regenerate_command(
        model, controller, P, prefix, umax, x0_arr if x0 is not None else None, use_float,
        method=seq_method if controller == "sequence" else None, steps=steps, mode=mode,
    )
    files: dict[str, str | bytes] = {
        f"{P}.h": tpl.header(spec),
        f"{P}.c": tpl.source(spec, law_code, law_sizes=law_sizes, body=body),
        f"{P}_plant.h": tpl.plant_header(spec),
        f"{P}_plant.c": tpl.plant_source(spec, plant_code, plant_code.sizes[f"{P}_cg_plant"]),
        "example_main.c": tpl.example_main(spec),
        "Makefile": tpl.makefile(spec),
        "README.md": tpl.readme(spec, regenerate=regenerate),
    }
    _write_all(out, files, force=opts.force)

    functions = [f"{P}_step", f"{P}_reset"]
    if controller == "sequence":
        functions.append(f"{P}_index")
    if controller == "saturating":
        functions += [f"{P}_status", f"{P}_horizon", f"{P}_solves", f"{P}_iterations"]
    if controller == "rig":
        functions += [f"{P}_status", f"{P}_plan_steps", f"{P}_reversal"]
    if rig:
        functions += [f"{P}_rig_step", f"{P}_rig_set_aim", f"{P}_rig_reset"]
    build = tpl.build_command(spec)
    return ExportResult(
        out_dir=out,
        files=tuple(out / name for name in files),
        prefix=P,
        controller=controller,
        nx=n,
        nu=m,
        dt=model.dt,
        umax=umax_arr,
        use_float=bool(use_float),
        functions=tuple(functions),
        gain=gain_arr,
        table=table,
        x0=x0_arr,
        rig=bool(rig),
        target=target_arr,
        dac_range=(lo, hi),
        plant=plant_kind,
        build_command=build,
        details=details,
    )


def _regenerate_command(model, controller, P, prefix, umax, x0, use_float, *, method, steps,
                        mode) -> str:
    args = ["deadbeat", "export-c", c_comment_text(model.name, limit=60).replace(" ", "_"),
            "--controller", controller]
    if umax is not None:
        values = np.atleast_1d(np.asarray(umax, dtype=float))
        args += ["--umax", "none" if np.all(np.isposinf(values)) else
                 ",".join(repr(float(v)) for v in values)]
    if x0 is not None:
        args += ["--x0", ",".join(repr(float(v)) for v in x0)]
    if method:
        args += ["--method", method]
    if steps is not None:
        args += ["--steps", str(int(steps))]
    if controller == "saturating":
        args += ["--mode", mode]
    if P != ExportSettings.prefix:
        args += ["--prefix", P]
    if use_float:
        args.append("--float")
    args += ["-o", "DIR"]
    return " ".join(shlex.quote(a) for a in args)


def _write_all(out: Path, files: Mapping[str, str | bytes], *, force: bool) -> None:
    """Write every file atomically; without ``force`` refuse before writing any."""
    if not force:
        existing = sorted(name for name in files if (out / name).exists())
        if existing:
            raise FileExistsError(
                f"{out} already has {', '.join(existing)}; pass --force to overwrite"
            )
    for name, data in files.items():
        write_atomic(out / name, data, force=force)
