"""The whole procedure for an operator who knows no control theory: test runs,
identification, gains, verification moves and a report."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .._checks import as_positive, as_vector
from ..errors import RigError
from ._move import MoveResult, move
from ._move_controllers import oscillation_period
from ._rig import Rig
from ._run import RIG_UMAX, MoveAborted, MoveInterrupted
from ._test_run import TestRunResult, test_run

if TYPE_CHECKING:
    from ..models import DiscreteModel

__all__ = [
    "SessionResult",
    "SESSION_TARGET",
    "SESSION_MOVE_DURATION",
    "session",
    "verification_table",
    "nonlinearity_table",
]


@dataclass(frozen=True)
class SessionResult:
    """The whole procedure's results.

    Attributes
    ----------
    out_dir : Path
    test_run : TestRunResult
    identification : IdentificationResult
    model_path : Path
    belt_period : float
        Period of the identified model's oscillatory mode, s.
    gain : (1, 4) ndarray
        Deadbeat gain on the identified model.
    moves : dict of str to MoveResult
        ``pd``, ``deadbeat``, ``saturating`` and ``shaped``.
    report : Path
        ``report.html`` in ``out_dir``.
    notes : tuple of str
        What the operator should know: spurious test-run rows skipped, a verification
        move that aborted (say, a controller too slow for the sample period) and why.
    rig_identification : RigIdentification or None
        The nonlinearities (Coulomb friction, breakaway, backlash) from the dedicated
        test run (:func:`~deadbeat.hardware.identify_rig`); None if it failed (a note
        says why).
    rig_model_path : Path or None
        ``rig-model.json``: the model with them (the rig controller's model).
    """

    out_dir: Path
    test_run: TestRunResult
    identification: Any
    model_path: Path
    belt_period: float
    gain: np.ndarray
    moves: dict
    report: Path
    notes: tuple[str, ...]
    rig_identification: Any = None
    rig_model_path: Path | None = None

    def summary(self) -> dict[str, Any]:
        ident = self.identification
        rig = self.rig_identification
        return {
            "rig_model": None if self.rig_model_path is None else str(self.rig_model_path),
            "nonlinearities": None if rig is None else rig.summary(),
            "out_dir": str(self.out_dir),
            "test_run_log": str(self.test_run.path),
            "model": str(self.model_path),
            "belt_period": self.belt_period,
            "eigenvalues": [[float(z.real), float(z.imag)] for z in ident.eigenvalues],
            "outliers": list(ident.outliers),
            "residual_rms": np.asarray(ident.residual_rms).tolist(),
            "G": np.asarray(self.gain).tolist(),
            "moves": {k: v.summary() for k, v in self.moves.items()},
            "report": str(self.report),
            "notes": list(self.notes),
        }


def _plot_move(moves: dict, target, dt):
    """Motor and load positions beside each other, and the command, against time."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9.0, 6.0))
    axes = fig.subplots(2, 2, sharex=True)
    (ax_m, ax_l), (ax_u, ax_e) = axes
    for name, mv in moves.items():
        t = np.arange(mv.counts.shape[0]) * dt
        ax_m.plot(t, mv.counts[:, 0], label=name, lw=1)
        ax_l.plot(t, mv.counts[:, 1], label=name, lw=1)
        ax_u.step(np.arange(mv.commands.shape[0]) * dt, mv.commands[:, 0], where="post", lw=1,
                  label=name)
        ax_e.plot(t, mv.counts[:, 1] - target[1], label=name, lw=1)
    ax_m.axhline(target[0], color="k", lw=0.5, ls="--")
    ax_l.axhline(target[1], color="k", lw=0.5, ls="--")
    ax_e.axhline(0.0, color="k", lw=0.5, ls="--")
    ax_e.set_ylim(-50, 50)
    ax_m.set_ylabel("motor position, counts")
    ax_l.set_ylabel("load position, counts")
    ax_u.set_ylabel("command, DAC counts")
    ax_e.set_ylabel("load error, counts (+-50)")
    for ax in axes[1]:
        ax.set_xlabel("time, s")
    ax_m.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return fig


def nonlinearity_table(ident) -> tuple[list[str], list[list]]:
    """The identified nonlinearities with their standard errors (a report table)."""
    nl = ident.nonlinearities
    se = nl.uncertainty
    head = ["quantity", "increasing count", "decreasing count", "unit"]

    def pm(values, errors):
        return [f"{v:.1f} +- {e:.1f}" for v, e in zip(values, errors, strict=True)]

    rows = [["Coulomb friction", *pm(nl.coulomb, se.get("coulomb", (0, 0))), "DAC counts"],
            ["breakaway (at most)", *pm(nl.static, se.get("static", (0, 0))), "DAC counts"],
            ["backlash", f"{nl.backlash:.1f} +- {float(se.get('backlash', 0.0)):.1f}", "",
             "motor encoder counts"]]
    return head, rows


def verification_table(moves: dict, dt: float) -> tuple[list[str], list[list]]:
    """The verification moves side by side: time to settle beside the minimum-time bound.

    Columns: the controller, the time to settle (s), the linear model's minimum time
    at the command limit (samples) and the settle time in multiples of it ("x bound"),
    the final error of the motor and of the load, the peak command and whether the
    move limit-cycled.
    """
    head = ["controller", "time to settle (s)", "bound (samples)", "x bound",
            "final error motor / load (counts)", "peak command", "limit cycle"]
    rows = []
    for k, v in moves.items():
        rows.append([
            k, "-" if v.settle_time is None else f"{v.settle_time:.3f}",
            "-" if v.bound_steps is None else v.bound_steps,
            "-" if v.times_bound is None else f"{v.times_bound:.2f}",
            " / ".join(f"{e:+.0f}" for e in v.final_error), v.peak_command,
            "yes" if v.limit_cycle else "no"])
    return head, rows


def _plot_fit(log_path, model: DiscreteModel):
    from ..analysis import plot_model_against_data
    from ..models import read_log

    log = read_log(log_path)
    p = np.column_stack([log.column("motor"), log.column("load")])
    u = log.column("dac")
    X = np.column_stack([p[1:], p[1:] - p[:-1]])
    U = u[1:-1].reshape(-1, 1)
    # from the state at the second sample, as the paper's Figs. 4-7 (absolute coordinates)
    return plot_model_against_data(model, X, U, start=1)  # house style: labels with units


def _link_alive(rig: Rig) -> bool:
    """Whether the rig still answers (a move that failed for its own reasons, not the link)."""
    try:
        rig.read()
    except RigError:
        return False
    return True


#: The verification moves' aim, counts (the paper's Figs. 8-9: 3000 motor, 1000 load).
SESSION_TARGET = (3000.0, 1000.0)
#: The longest verification move of a session, s: the paper's Figs. 8-9 span 1.5 s, and the
#: slowest controller (PD) settles within about 2 s on the simulated rig.
SESSION_MOVE_DURATION = 3.0


def session(rig: Rig, out_dir: str | os.PathLike, *, target: Sequence[float] = SESSION_TARGET,
            duration: float = SESSION_MOVE_DURATION, umax: float = RIG_UMAX, force: bool = False,
            realtime: bool | None = None, test_run_options: dict | None = None,
            progress=None) -> SessionResult:
    """Test runs, identification, deadbeat gains, verification moves and a report.

    The paper's test run gives the linear model of the verification moves; the
    dedicated test run (:func:`~deadbeat.hardware.identify_rig`) the friction and
    backlash (``rig-model.json``, for the rig controller of ``rig move``).

    Parameters
    ----------
    rig : Rig
    out_dir : path-like
        A new or empty folder (an existing non-empty one only with ``force``).
    target : (float, float), optional
        The verification moves' aim (the paper's Figs. 8-9: 3000 and 1000 counts).
    duration : float, optional
        Longest verification move, s.
    umax : float, optional
        The rig's real command limit (torque saturation), for the saturating controller.
    force : bool, optional
    realtime : bool, optional
    test_run_options : dict, optional
        Keyword arguments of :func:`test_run`.
    progress : callable, optional
        ``progress(done, total, what)``: ``what`` is "session I/N: " and the stage
        (test run, identification, each move, the nonlinearity test run, the
        report); ``done`` of ``total`` counts that stage's samples (1 of 1 for a
        stage without a sample loop). None: no calls.

    Returns
    -------
    SessionResult

    Raises
    ------
    ArgumentError
        A ``target``, ``duration`` or ``umax`` that is not one count per counter or a
        positive number (before the rig moves); a bad entry in ``test_run_options``.
    FileExistsError
        ``out_dir`` is not empty and ``force`` is false.
    MoveAborted
        A verification move aborted (a safety stop, a controller too slow for the
        sample period, a rig fault): the other moves ran, the report is written
        and the exception's ``result`` holds the session; its message names each
        aborted move, its cause and its partial log.
    MoveInterrupted
        Ctrl-C (DAC at 0, the logs intact).
    RigError
        The test run failed, or the link to the rig was lost (the message names the
        move, the cause and what the shutdown did).
    """
    import warnings

    from ..analysis import Report, prepare_output_dir
    from ..models import IdentificationWarning, identify
    from ..synthesis import deadbeat_gain

    # the options first: a bad one is refused before the test run, not after it
    target = as_vector(target, len(rig.info().counter_channels), "target",
                       what="counts, one per counter").tolist()
    duration, umax = as_positive(duration, "duration"), as_positive(umax, "umax")
    out = prepare_output_dir(out_dir, default_stem="rig-session", force=force)
    notes: list[str] = []
    kinds = ("pd", "deadbeat", "saturating", "shaped")
    stages = 4 + len(kinds)  # test run, identification, the moves, nonlinearities, report

    def stage(i: int, name: str):
        """The stage's ``progress(done, total, what)``; announced at once (0 of 1)."""
        if progress is None:
            return None
        label = f"session {i}/{stages}: "
        progress(0, 1, label + name)
        return lambda done, total, what: progress(done, total, label + what)

    run = test_run(rig, out / "test-run.csv", force=force, realtime=realtime,
                   **{"progress": stage(1, "test run"), **(test_run_options or {})})
    stage(2, "identification")
    # the rigid-body eigenvalue imposed: a short run leaves it a complex pair otherwise; the
    # fit's warnings go into the notes (and the report)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        ident = identify(run.path, robust=True, unit_eigenvalue=True, name="rig-identified")
    model = ident.model
    notes += [f"identification: {w}" for w in ident.warnings]
    if ident.outliers:
        notes.append(f"identification repaired spurious test-run rows {list(ident.outliers)}")
    model_path = model.save(out / "model.json", force=force)
    period = oscillation_period(model)
    gain = deadbeat_gain(model.A, model.B)
    moves: dict[str, MoveResult] = {}
    aborted: dict[str, str] = {}
    for i, kind in enumerate(kinds):
        try:
            moves[kind] = move(rig, model, target=target, controller=kind, duration=duration,
                               log=out / f"move-{kind}.csv", force=force, umax=umax,
                               realtime=realtime, progress=stage(3 + i, f"{kind} move"))
        except MoveInterrupted:
            raise
        except RigError as exc:
            # The DAC is at 0 and the partial log kept; the others run while the link answers.
            if not _link_alive(rig):
                raise
            aborted[kind] = str(exc)
            notes.append(str(exc))
    if not moves:
        raise MoveAborted(f"every verification move aborted: {'; '.join(notes)}", moves=aborted)
    # the nonlinearities, from their own short test run, for the rig controller: after the
    # verification moves, so that they start where the paper's procedure leaves the rig
    from ..errors import IdentificationError
    from ._rig_control import identify_rig

    rig_ident = rig_model_path = None
    try:
        rig_ident = identify_rig(rig, out / "rig-model.json", log=out / "rig-test-run.csv",
                                 umax=umax, force=force, realtime=realtime,
                                 progress=stage(stages - 1, "nonlinearity test run"))
        rig_model_path = out / "rig-model.json"
        if rig_ident.drive_error is not None:
            notes.append(f"the drive's physics could not be identified ({rig_ident.drive_error}"
                         "); rig-model.json has the nonlinearities only")
    except IdentificationError as exc:
        notes.append(f"the rig's nonlinearities could not be identified ({exc})")
    stage(stages, "report")
    dt = rig.info().dt
    rep = Report("Rig session", intro=(
        "The paper's operator workflow on this rig: an identification test run, a model by "
        "least squares (spurious samples repaired), the deadbeat gain, and verification moves."))
    rep.section("Identification")
    rep.text(f"Test run: {run.rows} samples at {dt * 1e3:g} ms (`{run.path.name}`). "
             f"Identified oscillatory mode: period {period:.4f} s. Model: `{model_path.name}`.")
    rep.table(["eigenvalue", "|z|", "angle, rad"],
              [[f"{z.real:.4f}{z.imag:+.4f}i", abs(z), float(np.angle(z))]
               for z in ident.eigenvalues])
    rep.figure(_plot_fit(run.path, model), "fit.png",
               caption="Test-run data and the identified model's prediction (Figs. 4-7).")
    if rig_ident is not None:
        rep.section("Friction and backlash")
        rep.text(f"From the dedicated test run (`rig-test-run.csv`, "
                 f"{rig_ident.linear.samples} samples fitted), in `rig-model.json` for the rig "
                 "controller (`deadbeat rig move --controller saturating --model "
                 "rig-model.json`). The saturating move below runs the linear saturating "
                 "controller: the rig controller does not yet stop closer (docs/rig-control.md).")
        rep.table(*nonlinearity_table(rig_ident))
    rep.section("Deadbeat gain")
    rep.table(["g1", "g2", "g3", "g4"], [list(np.asarray(gain.G).ravel())])
    rep.section("Verification moves")
    rep.table(*verification_table(moves, dt))
    rep.figure(_plot_move(moves, target, dt), "moves.png",
               caption="Motor and load positions and the command of each verification move "
                       "(Figs. 8-9), counts against s.")
    for note in notes:
        rep.text(f"Note: {note}.")
    report = rep.write(out, force=True)
    result = SessionResult(out, run, ident, model_path, period, np.asarray(gain.G), moves, report,
                           tuple(notes), rig_ident, rig_model_path)
    if aborted:
        raise MoveAborted(f"{'; '.join(aborted.values())}; the other moves and the report are in "
                          f"{out}", moves=aborted, result=result)
    return result
