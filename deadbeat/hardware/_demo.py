"""``deadbeat demo``: the operator's whole workflow on the built-in simulated rig.

1. the identification test runs: the paper's (pre-move, +448 override, PD) and a designed
   one-directional PRBS run, every command within the torque limit;
2. identification: robust least squares of both, and the grey-box fit of the rig joint's
   energy model to the designed run, which the rest of the demo uses (the report says
   why), with the model-against-data plot and every warning;
3. the deadbeat gain and what saturation at the rig's real limit does to it
   (onset, describing-function candidates, the certified region);
4. verification moves: PD, deadbeat, the saturation-aware controller and an
   input-shaped move, side by side, each beside the minimum-time bound;
4b. the rig's friction and backlash from their own short test run
   (:func:`~deadbeat.hardware.identify_rig`), for the rig controller;
5. the controllers exported as C, compiled and checked against Python;
6. a report (``report.html``, self-contained, and ``report.md``) with the model,
   gain and logs beside it.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._files import write_atomic
from .._linear import eigenvalue_period
from ..errors import DeadbeatError, RigError
from ._move import MoveResult, move
from ._move_controllers import oscillation_period, rig_terminal_horizon
from ._rig import Rig
from ._run import MoveAborted, MoveInterrupted
from ._session import _link_alive, _plot_move, nonlinearity_table, verification_table
from ._settings import MOVE_CONTROLLERS
from ._test_run import test_run

__all__ = ["DemoResult", "demo", "DEMO_TARGET", "DEMO_UMAX"]

#: The verification moves' aim, counts (the paper's Figs. 8-9: 3000 motor, 1000 load).
DEMO_TARGET = (3000.0, 1000.0)
#: The rig's real command limit, DAC counts (the paper's Fig. 10: no more speed above it).
DEMO_UMAX = 1300.0
#: Longest verification move, s.
DEMO_MOVE_DURATION = 3.0


@dataclass(frozen=True)
class DemoResult:
    """What the demo found and where it wrote it.

    Attributes
    ----------
    out_dir : Path
    report : Path
        ``report.html``.
    belt_period : float
        Period of the identified belt mode, s.
    gain : (1, 4) ndarray
        The deadbeat gain of the identified model.
    onset : float or None
        Saturation level below which deadbeat no longer settles from the
        verification move's error (on the identified model).
    moves : dict of str to MoveResult
    export_checks : dict of str to str
        Per exported controller, what the compile-and-compare check found.
    timings : dict of str to float
        Seconds per step.
    """

    out_dir: Path
    report: Path
    belt_period: float
    gain: np.ndarray
    onset: float | None
    moves: dict[str, MoveResult]
    export_checks: dict[str, str]
    timings: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """The numbers ``deadbeat demo --json`` prints."""
        return {
            "out_dir": str(self.out_dir),
            "report": str(self.report),
            "belt_period": self.belt_period,
            "G": np.asarray(self.gain).tolist(),
            "onset": self.onset,
            "moves": {k: v.summary() for k, v in self.moves.items()},
            "export_checks": dict(self.export_checks),
            "timings": dict(self.timings),
        }


def _residual_vibration(mv: MoveResult, dt: float, window: float = 0.5) -> float:
    """Half the peak-to-peak of the load's error over the last ``window`` seconds, counts."""
    k = max(2, int(round(window / dt)))
    tail = mv.counts[-k:, 1]
    return 0.5 * float(tail.max() - tail.min())


def _open_rig(port: str | None) -> Rig:
    if port in (None, "", "sim"):
        from ._simrig import SimRig

        return SimRig()
    from ._serial import SerialRig

    return SerialRig(port)


def demo(out_dir: str | os.PathLike | None = None, *, force: bool = False,
         port: str | None = None, progress: Callable[[str], None] | None = None,
         export: bool = True) -> DemoResult:
    """Run the operator's workflow on the simulated rig (or ``port``) and write a report.

    Parameters
    ----------
    out_dir : path-like, optional
        The report folder: a new one (default ``deadbeat-demo`` in the current
        directory, numbered if taken); an existing non-empty one needs ``force``.
    force : bool
        Write into an existing folder.
    port : str, optional
        ``None`` or ``"sim"``: the in-process simulated rig; otherwise a pyserial
        URL (``socket://127.0.0.1:PORT`` for the emulator, ``/dev/ttyUSB0``).
    progress : callable, optional
        Called with the name of each step as it starts.
    export : bool
        Export, compile and check the C controllers (step 5).

    Returns
    -------
    DemoResult

    Raises
    ------
    FileExistsError
        ``out_dir`` is not empty and ``force`` is false.
    MoveAborted
        A verification move aborted (DAC at 0, its partial log kept): the rest of
        the demo ran and the report is written (the exception's ``result``); the
        message names each aborted move and its cause.
    RigError
        The rig failed otherwise, or the link was lost (the DAC is left at 0, the
        logs hold every sample).
    """
    import matplotlib

    matplotlib.use("Agg")

    from ..analysis import (
        Report,
        certified_region,
        find_onset,
        limit_cycle_candidates,
        loop_transfer,
        plot_crossing_function,
        plot_saturation_run,
        prepare_output_dir,
        saturated_deadbeat,
    )
    from ..synthesis import deadbeat_gain

    say = progress or (lambda _name: None)
    out = prepare_output_dir(out_dir, default_stem="deadbeat-demo", force=force)
    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[name] = now - clock
        clock = now

    report = Report(
        "deadbeat demo: terminal vibration control on the simulated rig",
        intro=("The paper's operator workflow end to end on the built-in simulated rig (a DC "
               "gearmotor with backlash and stiction driving a dumbbell through a belt, 12-bit "
               "counters and DAC): a test run, a model identified from it, the deadbeat gain, "
               "what actuator saturation does to it, verification moves with four controllers, "
               "and the controller as C."))
    with _open_rig(port) as rig:
        info = rig.info()
        dt = info.dt

        # 1-2. test runs and identification
        model, period = _identification(report, rig, out, dt, say, lap)

        # 3. gains and the saturation analysis at the real limit
        say("gains and saturation analysis")
        gain = deadbeat_gain(model.A, model.B)
        G = gain.G
        write_atomic(out / "gains.json", json.dumps({
            "G": G.tolist(), "convention": "u = G (x - x_target); python-control K = -G",
            "states": list(model.states), "index": gain.index,
            "nilpotency_residual": gain.nilpotency_residual}, indent=2) + "\n", force=True)
        e0 = np.array([-DEMO_TARGET[0], -DEMO_TARGET[1], 0.0, 0.0])
        free = saturated_deadbeat(model, G, e0)
        real = saturated_deadbeat(model, G, e0, umax=DEMO_UMAX)
        onset = find_onset(model, G, e0)
        cands = limit_cycle_candidates(model, G)
        region = certified_region(model, G, e0, umax=DEMO_UMAX)
        report.section("3. Deadbeat gain and saturation at the real limit")
        report.text("Gain (u = G e, e = x - x_target): " + ", ".join(f"{g:.6g}" for g in G.ravel())
                    + f"; nilpotency residual {gain.nilpotency_residual:.2e} (`gains.json`).")
        report.text(
            f"On the identified model, from the verification move's error {e0.tolist()}: the "
            f"unsaturated deadbeat commands peak at {free.peak_command:,.0f} DAC counts, "
            f"{free.peak_command / DEMO_UMAX:.0f} times the rig's limit of {DEMO_UMAX:.0f}. "
            + (f"Deadbeat stops settling below a limit of {onset.onset:,.0f}; "
               if onset.onset is not None else "")
            + ("at 1300 it falls into a sustained oscillation"
               + (f" with a period of {real.period_samples:.3g} samples" if real.period_samples
                  else "") + "." if real.limit_cycle else
               f"at 1300 the run {'settles' if real.settled else 'does not settle'} "
               f"(outcome on the model: {real.outcome}).")
            + f" The Hu-Lin certificate proves convergence at 1300 only for errors up to "
            f"{region.alpha:.3g} times this one.")
        report.table(["w (rad/s)", "period (samples)", "Re L", "M/S", "Loeb stable",
                      "simulation settles into it"],
                     [[f"{c.omega:.4g}", f"{c.period_samples:.3g}", f"{c.re_L:.4g}",
                       f"{c.amplitude_ratio:.4g}", "yes" if c.stable else "no",
                       "-" if c.attracting is None else ("yes" if c.attracting else "no")]
                      for c in cands], caption="describing-function limit-cycle candidates")
        report.figure(plot_saturation_run(real, states=list(model.states),
                                          title=f"deadbeat saturated at {DEMO_UMAX:.0f} "
                                                "(identified model)"),
                      "saturated.png", caption="Deadbeat under the real limit, on the model")
        report.figure(plot_crossing_function(loop_transfer(model, G)), "crossings.png",
                      caption="F(w_N): the describing-function frequency condition")
        lap("analysis")

        notes: list[str] = []
        # 4. verification moves
        moves: dict[str, MoveResult] = {}
        aborted: dict[str, str] = {}
        for kind in MOVE_CONTROLLERS:
            say(f"{kind} move")
            try:
                moves[kind] = move(rig, model, target=DEMO_TARGET, controller=kind,
                                   duration=DEMO_MOVE_DURATION, log=out / f"move-{kind}.csv",
                                   force=True, umax=DEMO_UMAX)
            except MoveInterrupted:
                raise
            except RigError as exc:  # aborted: DAC at 0, partial log kept; go on if the link does
                if not _link_alive(rig):
                    raise
                aborted[kind] = str(exc)
                notes.append(str(exc))
            except (ImportError, DeadbeatError) as exc:  # the controller could not be built
                if kind in ("pd", "deadbeat"):
                    raise
                notes.append(f"the {kind} move could not run: {exc}")
            lap(f"move {kind}")
        report.section("4. Verification moves")
        report.text(f"Each move aims at {DEMO_TARGET[0]:.0f} motor and {DEMO_TARGET[1]:.0f} "
                    f"load counts from rest, for at most {DEMO_MOVE_DURATION:g} s; settled "
                    "means every position within 25 counts and at rest for 0.25 s. The "
                    "bound is the minimum time of the rig's own linear model (no friction, "
                    f"no backlash) at {DEMO_UMAX:.0f} DAC counts; x bound is the settle time "
                    "in multiples of it. Residual vibration: half the peak-to-peak of the "
                    "load over the last 0.5 s.")
        head, rows = verification_table(moves, dt)
        report.table(head + ["residual vibration (counts)"],
                     [row + [f"{_residual_vibration(v, dt):.0f}"]
                      for row, v in zip(rows, moves.values(), strict=True)])
        report.figure(_plot_move(moves, DEMO_TARGET, dt), "moves.png",
                      caption="Motor and load positions and the command of each move (the "
                              "paper's Figs. 8-9), counts against s")
        # 4b. the nonlinearities, for the rig controller: after the verification moves, so
        # that they start where the paper's procedure leaves the rig
        say("friction and backlash")
        from ._rig_control import identify_rig

        rig_ident = None
        try:
            rig_ident = identify_rig(rig, out / "rig-model.json", log=out / "rig-test-run.csv",
                                     umax=DEMO_UMAX, force=True)
        except DeadbeatError as exc:
            if isinstance(exc, RigError) and not _link_alive(rig):
                raise
            notes.append(f"the rig's nonlinearities could not be identified ({exc})")
        if rig_ident is not None:
            report.section("4b. Friction and backlash")
            report.text(
                "The linear model cannot see what makes the rig hard to stop. A short "
                "dedicated test run (`rig-test-run.csv`: a slow sine with a dither for the "
                "model, breakaway ramps, velocity holds cut to let the pulley coast across "
                "the gearhead's backlash) measures them; `rig-model.json` holds them for the "
                "rig controller (deadbeat.synthesis.FrictionBacklashController; `deadbeat rig "
                "move --controller saturating --model rig-model.json`). The saturating move "
                "above ran the linear saturating controller: the rig controller does not yet "
                "stop closer (docs/rig-control.md).")
            report.table(*nonlinearity_table(rig_ident))
        lap("nonlinearities")
        for note in notes:
            report.text(f"Note: {note}.")

    # 5. C export
    export_checks: dict[str, str] = {}
    if export:
        say("C export")
        export_checks = _export_section(report, model, out)
        lap("C export")

    report.section("Files")
    report.text("`model.json` (identified model), `gains.json`, `test-run.csv` (the designed "
                "run), `test-run-paper.csv` and `move-*.csv` (every sample as taken), `c-*/` "
                "(generated C), the figures as PNG.")
    path = report.write(out, force=True)
    result = DemoResult(out, path, period, np.asarray(G), onset.onset, moves, export_checks,
                        timings)
    if aborted:
        raise MoveAborted(f"{'; '.join(aborted.values())}; the rest of the demo and its report "
                          f"are in {out}", moves=aborted, result=result)
    return result


#: The energy-model file of the rig's joint and the parameters the demo fits to the designed
#: run: belt stiffness and damping, load inertia, the viscous frictions (the motor side's
#: inertia and the torque constant are the data sheet's: with all seven free the fit is
#: rank deficient, a common scale of inertias, stiffness, damping and torque).
DEMO_MODEL_FILE = "rig-joint"
DEMO_FREE = ("k", "c", "J2", "b1", "b2")


def _identification(report, rig: Rig, out: Path, dt: float, say, lap):
    """The paper's test run and a designed one; the black-box fit of each and the grey-box
    fit of the designed run, which the rest of the demo uses (the report says why)."""
    import warnings

    from ..models import IdentificationWarning, identify, identify_greybox

    say("test run")
    paper = test_run(rig, out / "test-run-paper.csv", force=True, assess=False)
    designed = test_run(rig, out / "test-run.csv", force=True, excitation="prbs",
                        assess=False)
    lap("test run")
    say("identification")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)  # they go in the report
        bb_paper = identify(paper.path, robust=True, name="rig-identified (paper's run)")
        bb = identify(designed.path, robust=True, name="rig-identified (black box)")
        gb = identify_greybox(designed.path, DEMO_MODEL_FILE, free=DEMO_FREE, robust=True,
                              offset=True, name="rig-identified")
    model = gb.model
    model.save(out / "model.json", force=True)
    period = oscillation_period(model)

    def mode(res) -> str:
        if not res.modes:
            return "none"
        m = res.modes[0]
        return f"{m.period:.4f} s +- {m.period_se:.2g}, damping {m.damping:.3f} +- " \
               f"{m.damping_se:.2g}"

    report.section("1-2. Test run and identification")
    report.text(
        f"Two test runs at {dt * 1e3:g} ms, every command within the rig's torque limit "
        f"({paper.meta['umax'][0]:g} DAC counts). The paper's (`test-run-paper.csv`, "
        f"{paper.rows} samples): a pre-move at -448, +448 for six samples, then the PD law. "
        f"A designed one (`test-run.csv`, {designed.rows} samples, "
        f"{(designed.rows - 1) * dt:g} s): a slow speed loop holds the motor at "
        f"{designed.meta['excitation']['cruise_speed']:.0f} counts per sample in one "
        "direction and a PRBS of a third of its command rides on it, so Coulomb friction is "
        "a constant and the gearhead backlash stays closed on one side.")
    report.table(["fit", "run", "belt mode (period, damping, standard errors)", "warnings"], [
        ["least squares (robust)", "paper's", mode(bb_paper), len(bb_paper.warnings)],
        ["least squares (robust, offset)", "designed", mode(bb), len(bb.warnings)],
        ["grey box: " + ", ".join(gb.free), "designed", mode(gb), len(gb.warnings)],
    ], caption="the simulated rig's linear model has its belt mode at 0.110 s, damping 0.20")
    report.text(
        "The demo uses the grey-box fit of the designed run (`model.json`, in the log's "
        "coordinates: positions and their differences): the energy model of the joint "
        f"(`{DEMO_MODEL_FILE}`) has five free physical parameters where the black box has 20 "
        "free numbers, the one-directional run keeps the rig's friction and backlash from "
        "biasing it, and its output-error fit is what the samples resolve best (the smallest "
        "standard error of the belt period above).")
    report.table(["parameter", "estimate", "standard error", "file value"],
                 [[n, f"{v:.5g}", f"{e:.2g}", f"{v0:.5g}"] for n, v, e, v0 in zip(
                     gb.free, gb.estimates, gb.standard_errors, gb.initial, strict=True)])
    for label, res in (("the paper's run", bb_paper), ("the designed run, black box", bb),
                       ("the designed run, grey box", gb)):
        for note in res.warnings:
            report.text(f"Warning ({label}): {note}")
    if bb.outliers or bb_paper.outliers:
        report.text(f"Spurious samples repaired: paper's run {list(bb_paper.outliers)}, "
                    f"designed run {list(bb.outliers)}.")
    report.table(["eigenvalue", "|z|", "period (s)"],
                 [[f"{z.real:.4f}{z.imag:+.4f}i", f"{abs(z):.4f}",
                   "-" if abs(z.imag) < 1e-12 else f"{eigenvalue_period(z, dt):.4f}"]
                  for z in model.eigenvalues()], caption="the model's eigenvalues")
    report.figure(_plot_greybox_fit(gb), "fit.png",
                  caption="Designed test run against the grey-box model's free run")
    lap("identification")
    return model, period


def _plot_greybox_fit(gb):
    from .._plotting import axis_label, new_figure, style_axes, unit_of

    fig, axes = new_figure((7.5, 4.0), rows=1, cols=len(gb.outputs))
    units, states = gb.model.state_units, list(gb.model.states)
    for r, (data, sim) in enumerate(gb.free_runs):
        t = np.arange(data.shape[0])
        for i, ax in enumerate(axes):
            ax.plot(t, data[:, i], ".", ms=2, label="data" if r == 0 else None)
            ax.plot(t, sim[:, i], "-", lw=1, label="grey-box model" if r == 0 else None)
    for i, (ax, name) in enumerate(zip(axes, gb.outputs, strict=True)):
        unit = unit_of(units, states.index(name)) if name in states else None
        style_axes(ax, xlabel="sample k", ylabel=axis_label(name, unit), title=name,
                   legend=(i == 0))
    fig.suptitle("Designed test run against the grey-box model's free run", fontsize=10)
    return fig


def _rig_saturating(model):
    from ..synthesis import SaturatingController

    return SaturatingController(model, umax=DEMO_UMAX, mode="robust", uncertainty=None,
                                terminal_horizon=rig_terminal_horizon(model))


def _export_section(report, model, out: Path, rig_model=None) -> dict[str, str]:
    from ..synthesis import FrictionBacklashController, check_export, export_c

    report.section("5. The controller as C")
    e0 = [-DEMO_TARGET[0], -DEMO_TARGET[1], 0.0, 0.0]
    checks: dict[str, str] = {}
    rows = []
    for controller in ("deadbeat", "saturating"):
        try:
            reference = exported = None
            design, kind = model, controller
            if controller == "saturating" and rig_model is not None:
                # the controller the rig's saturating move ran: the rig controller
                design, kind = rig_model, "rig"
                exported, reference = (FrictionBacklashController(rig_model, umax=DEMO_UMAX)
                                       for _ in range(2))
            elif controller == "saturating":
                # the controller the rig's saturating move ran (see rig_terminal_horizon)
                exported, reference = (_rig_saturating(model) for _ in range(2))
            result = export_c(design, controller=kind, out_dir=out / f"c-{controller}",
                              umax=DEMO_UMAX, force=True, x0=e0, saturating=exported)
            check = check_export(result, design, reference=reference, x0=e0)
        except (ImportError, DeadbeatError) as exc:
            checks[controller] = f"not exported: {exc}"
            rows.append([controller, "-", "-", checks[controller]])
            continue
        checks[controller] = check.summary
        rows.append([controller, f"c-{controller}/", ", ".join(result.functions), check.summary])
    report.text("Each folder holds NAME.c, NAME.h, a Makefile, example_main.c and a README "
                "(sample time, state definition, units, sign convention). The check builds the "
                "example with the folder's Makefile and the system C compiler and compares "
                "every command of a closed-loop run on the identified model with Python.")
    report.table(["controller", "folder", "C functions", "compiled and checked"], rows)
    return checks
