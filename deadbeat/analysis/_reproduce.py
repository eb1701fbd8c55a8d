"""The paper's results regenerated, each beside the printed value and its deviation.

``reproduce(out_dir)`` rebuilds the paper's matrices, tables and figures from
the library models and writes a report. Where a printed value is a misprint,
the comparison cites the reading of ``docs/paper-notes.md`` it is held to, and
every comparison says whether it is within its tolerance.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._linear import settled_step, simulate
from .._plotting import new_figure, style_axes
from .._repr import short_repr
from ..models import (
    continuous_model,
    identify,
    library_path,
    load_energy_model,
    load_model,
    prbs,
)
from ..synthesis import (
    bang_bang_torque,
    deadbeat_gain,
    deadbeat_sequence,
    dt_sweep,
    min_time_sequence,
    steps_sweep,
)
from ._certified import certified_region
from ._describing import describing_function_table, limit_cycle_candidates, loop_transfer
from ._onset import find_onset
from ._plots import plot_crossing_function, plot_describing_function, plot_saturation_run
from ._report import Report, prepare_output_dir
from ._robustness import robustness_study
from ._saturation import saturated_deadbeat

__all__ = ["Comparison", "Reproduction", "reproduce", "PAPER"]


@dataclass(frozen=True)
class Comparison:
    """One reproduced number beside the paper's.

    Attributes
    ----------
    item : str
        What it is (``"belt-drive A[1,4]"``).
    paper : float or None
        As printed (None where the paper prints none).
    target : float
        The value the reproduction is held to (the printed value, or the
        ``docs/paper-notes.md`` reading where the print is a misprint).
    derived : float
        What the toolkit computes.
    rtol : float
        Relative tolerance on ``|derived - target| / |target|`` (``atol`` where
        ``target`` is 0).
    note : str
        Where the target comes from when it is not the printed value.
    kind : str
        ``"equal"``: within ``rtol`` of ``target``; ``"at most"``: ``target`` is an
        upper bound (``rtol`` unused).
    """

    item: str
    paper: float | None
    target: float
    derived: float
    rtol: float
    note: str = ""
    kind: str = "equal"

    @property
    def deviation(self) -> float:
        """Relative deviation of ``derived`` from ``target``."""
        scale = abs(self.target) if self.target != 0 else 1.0
        return abs(self.derived - self.target) / scale

    @property
    def ok(self) -> bool:
        """Whether the deviation is within ``rtol`` (or the bound holds, for ``"at most"``)."""
        if self.kind == "at most":
            return bool(self.derived <= self.target)
        return bool(self.deviation <= self.rtol)


@dataclass(frozen=True)
class Reproduction:
    """What :func:`reproduce` produced: the comparisons, the report and where it went."""

    comparisons: tuple[Comparison, ...]
    report: Report
    path: Path | None

    def __repr__(self) -> str:
        return short_repr(self)

    @property
    def all_ok(self) -> bool:
        """Whether every comparison is within its tolerance."""
        return all(c.ok for c in self.comparisons)

    def failed(self) -> list[Comparison]:
        """The comparisons outside their tolerance."""
        return [c for c in self.comparisons if not c.ok]


#: The paper's printed numbers used below (misprints as printed; see paper-notes.md).
PAPER = {
    "belt_A": [[0.8958, 0.01350, 0.2084, 0.02411],
               [-12.194, 0.8184, 24.388, 0.3612],
               [0.1387, 0.001605, 0.7226, 0.01150],
               [-16.237, 0.2418, -32.47, 0.5164]],
    "belt_B": [0.000103, 0.01305, 0.000007, 0.001605],
    # Table 1, flexible arm: sample time -> 4-step deadbeat sequence
    "table1": {0.08: [-7.89, -10.63, -0.39, 4.03], 0.1: [-9.75, -0.823, -6.53, 5.2],
               0.1169: [-29.79, 41.9, -44.0, 17.0], 0.1358: [-290.9, 721.5, -610.3, 167.9]},
    "experiment_g": [-104.7, 8942.0, -184.5, 12760.4],
    "experiment_peak": 241_001.0,
    # saturation level -> settling steps printed (None: never settles)
    "saturation_series": {240_000: 5, 230_000: 5, 200_000: 7, 190_000: 9, 184_000: 14,
                          183_550: None, 150_000: None},
}

#: paper-notes.md's corrected readings of the belt-drive misprints: (row, col) -> value (0-based).
BELT_ERRATA = {("A", 0, 3): 0.002411, ("A", 3, 0): 16.246, ("B", 1, 0): 0.013505,
               ("B", 2, 0): 7.37e-6}
#: paper-notes.md's derived Table 1 rows the reproduction holds within 1%.
TABLE1_DERIVED = {0.08: [-7.887, -10.627, -0.376, 4.039], 0.1: [-9.71, -0.829, -6.513, 5.172]}
#: paper-notes.md: the printed row 4 is reproduced at this sample time.
TABLE1_ROW4_DT = 0.13697
#: Fig. 2: the deadbeat law has reached the endpoint once every state is within this
#: fraction of the move (rounding far below the figure's resolution).
REACHED_RTOL = 1e-9
EXPERIMENT_X0 = np.array([-30.0, -10.0, 0.0, 0.0])
EXPERIMENT_DAC_LIMIT = 1300.0


def _fmt(v) -> str:
    return "never" if v is None else f"{v:.6g}" if isinstance(v, float) else str(v)


def _comparison_rows(rows: list[Comparison]) -> list[list[str]]:
    return [[c.item, "-" if c.paper is None else _fmt(c.paper),
             ("at most " if c.kind == "at most" else "") + _fmt(c.target), f"{c.derived:.6g}",
             "-" if c.kind == "at most" else f"{100 * c.deviation:.3g}%",
             "-" if c.kind == "at most" else f"{100 * c.rtol:.3g}%",
             "yes" if c.ok else "NO", c.note]
            for c in rows]


_HEADER = ["item", "paper", "target", "derived", "deviation", "tolerance", "ok", "note"]


# --------------------------------------------------------------------- sections
def _belt_drive(report: Report) -> list[Comparison]:
    report.section("Single-link belt drive: A and B at T = 0.01471 s (eq. 16-17)")
    m = load_model("belt-drive", dt=0.01471)
    rows = []
    for name, M, printed in (("A", m.A, PAPER["belt_A"]), ("B", m.B, PAPER["belt_B"])):
        printed = np.array(printed, dtype=float).reshape(M.shape)
        for (i, j), p in np.ndenumerate(printed):
            key = (name, i, j)
            target, note = p, ""
            if key in BELT_ERRATA:
                target = BELT_ERRATA[key]
                note = ("printed with one digit; paper-notes.md" if key == ("B", 2, 0)
                        else "misprint; paper-notes.md reading")
            label = f"{name}[{i + 1},{j + 1}]" if name == "A" else f"B[{i + 1}]"
            rows.append(Comparison(f"belt-drive {label}", float(p), float(target),
                                   float(M[i, j]), 0.005, note))
    report.text("Derived from the energies (16) with the exact zero-order hold; the paper's "
                "matrices are compared entry by entry (tolerance 0.5%).")
    report.table(_HEADER, _comparison_rows(rows))
    z = m.eigenvalues()
    pair = z[np.argmax(z.imag)]
    s = np.log(pair) / m.dt
    report.text(f"Belt mode: {abs(s) / (2 * np.pi):.3f} Hz, damping ratio "
                f"{-s.real / abs(s):.3f} (paper-notes.md: 0.209, not the 0.3 quoted for Fig. 2).")
    return rows


def _table1(report: Report) -> list[Comparison]:
    report.section("Table 1: flexible arm, 4-step deadbeat sequence against sample time")
    x0 = np.array([-0.0389, 1.08, 0.0, 0.0])
    rows, table = [], []
    for dt, printed in PAPER["table1"].items():
        U = deadbeat_sequence(load_model("flexible-arm", dt=dt), x0).U.ravel()
        table.append([f"{dt:g}", " ".join(f"{p:g}" for p in printed),
                      " ".join(f"{u:.4g}" for u in U)])
        if dt in TABLE1_DERIVED:
            for k, (p, t, u) in enumerate(zip(printed, TABLE1_DERIVED[dt], U, strict=True)):
                rows.append(Comparison(f"Table 1, T={dt:g}, u({k})", p, t, float(u), 0.01,
                                       "paper-notes.md derived value"))
    U4 = deadbeat_sequence(load_model("flexible-arm", dt=TABLE1_ROW4_DT), x0).U.ravel()
    table.append([f"{TABLE1_ROW4_DT:g} (paper notes)", " ".join(f"{p:g}" for p in
                  PAPER["table1"][0.1358]), " ".join(f"{u:.4g}" for u in U4)])
    report.text("Normalized time (t / 0.5 s) and control (tf^2 u / I), x0 = [-0.0389, 1.08, 0, "
                "0]. Rows 1-2 are held within 1%; near the period the sequence is hypersensitive "
                "to T, and the printed row 4 is reproduced at T = 0.13697 (paper-notes.md).")
    report.table(["sample time", "paper", "derived"], table)
    report.table(_HEADER, _comparison_rows(rows))
    return rows


def _new_axes(rows: int = 1, size=(7.0, 4.0)):
    return new_figure((size[0], size[1] * rows), rows=rows)


def _desaturation(report: Report) -> list[Comparison]:
    report.section("Desaturation by sample time and by number of steps (Tables 1-2)")
    period = 1 / 7
    dts = np.concatenate([np.round(np.arange(0.010, 0.1405, 0.002), 6), [0.98 * period]])
    arm = dt_sweep("flexible-arm", [-0.0389, 1.08, 0.0, 0.0], dts)
    small = dt_sweep("flexible-arm", [-0.0389, 1.08, 0.0, 0.0], [0.005, 0.01, 0.02])
    halving = small.peaks[:-1] / small.peaks[1:]
    report.text(
        f"Flexible arm: the peak of the 4-step deadbeat sequence has its minimum "
        f"{arm.min_peak:.3g} at T = {arm.best_dt:.3g} ({arm.best_dt / period:.2f} of the period), "
        f"and at 0.98 of the period it is {arm.peaks[-1] / arm.min_peak:.3g} times that minimum: "
        "the paper's 'minimum near half the period, then a steep rise'. For small T the paper "
        "says doubling T halves the peak; on this model each doubling from 0.005 to 0.02 "
        f"divides it by {', '.join(f'{r:.3g}' for r in halving)} (faster than T^-4), so that "
        "claim holds only as 'falls steeply'.")
    fig, (ax,) = _new_axes()
    ax.semilogy(arm.dts / period, arm.peaks, "o-", ms=3)
    style_axes(ax, xlabel="sample time / belt period (dimensionless)",
               ylabel="peak |u| (normalized control tf^2 u / I)",
               title="Flexible arm: peak of the 4-step deadbeat control against sample time",
               log=True)
    report.figure(fig, "table1_dt_sweep.png", caption="Table 1's trend on the flexible arm")

    x0_two = [-2.18e-3, 3.49e-4, 1.79e-3, -1.24e-3, -1.12e-4, -4.11e-4, 8.86e-4, -3.13e-3]
    two = dt_sweep("two-link-belt", x0_two, np.linspace(0.005, 0.11, 106))
    report.text(
        "Two-link belt drive (Table 1, lower half; the printed rows do not reproduce, see "
        "paper-notes.md): from the printed switch-on error the peak falls steeply with T, rises "
        "sharply near the periods of the belt modes ("
        + ", ".join(f"{p:.4g} s" for p in two.periods if p < 1) + "), and is smallest at "
        f"T = {two.best_dt:.3g} s (peak {two.min_peak:.3g} N m), between the two periods.")
    fig, (ax,) = _new_axes()
    ax.semilogy(two.dts, two.peaks, "o-", ms=3, label="peak torque")
    for i, p in enumerate(p for p in two.periods if p < 0.11):
        ax.axvline(p, color="C3", lw=0.8, ls="--", label="belt-mode period" if i == 0 else None)
    style_axes(ax, xlabel="sample time (s)", ylabel="peak |u| (N m)",
               title="Two-link belt drive: peak deadbeat torque against sample time", log=True)
    report.figure(fig, "table1_two_link.png", caption="Table 1's two-link trend; dashed: "
                                                      "belt-mode periods")

    table2 = steps_sweep("flexible-arm", [0.0014, 0.00015, -0.00013, -0.000014], range(4, 10),
                         level=2.0, dt_range=(0.004, 0.06), grid=80)
    report.text("Table 2's claim: N-step minimum-norm sequences tuned (by the sample time) to "
                "the same peak control take nearly the same total time N T "
                f"(spread {100 * table2.spread:.3g}% over N = 4..9).")
    report.table(["N", "sample time", "total time N T", "peak"],
                 [[int(n), f"{dt:.5g}", f"{t:.4g}", f"{p:.4g}"] for n, dt, t, p in
                  zip(table2.steps, table2.dts, table2.totals, table2.peaks, strict=True)])
    return [Comparison("Table 2: spread of N T over N = 4..9", None, 0.15, table2.spread, 0.0,
                       "paper: 'nearly invariant'", kind="at most")]


def _fig2(report: Report) -> list[Comparison]:
    report.section("Fig. 2: single-link belt drive, bang-bang move then deadbeat")
    cm = continuous_model("belt-drive")
    dt, T, d4 = 0.01471, 0.5, 0.4
    r3, r4 = 0.04, 0.08
    inertia = 1.0 + (r3 / r4) ** 2 * (0.7 + 1.25 * 0.8**2)  # rigid body, motor side
    bb = bang_bang_torque((r4 / r3) * d4, T, inertia=inertia)
    h = T / 500
    fine = cm.discretize(h)
    target = np.array([(r4 / r3) * d4, 0.0, d4, 0.0])
    U_bb = np.array([[bb.torque(k * h + h / 2)] for k in range(500)])
    X_bb = simulate(fine.A, fine.B, np.zeros(4), U_bb)
    t_hist, x_hist = list(np.arange(501) * h), list(X_bb)
    u_hist = [bb.level] + list(U_bb[:, 0])
    x_switch = x = X_bb[-1].copy()
    d = cm.discretize(dt)
    G = deadbeat_gain(d.A, d.B).G
    sub = cm.discretize(dt / 15)
    errors, peak = [x - target], 0.0
    for k in range(12):
        u = float((G @ (x - target))[0])
        peak = max(peak, abs(u))
        Xs = simulate(sub.A, sub.B, x, np.full((15, 1), u))
        t_hist += list(T + k * dt + np.arange(1, 16) * dt / 15)
        x_hist += list(Xs[1:])
        u_hist += [u] * 15
        x = Xs[-1]
        errors.append(x - target)
    settled_at = settled_step(np.array(errors), REACHED_RTOL * d4)
    free_steps = 12 * 15 + int(0.4 / (dt / 15))
    x_free = simulate(sub.A, sub.B, x_switch, np.zeros((free_steps, 1)))
    t_free = T + np.arange(free_steps + 1) * dt / 15
    X, XF = np.array(x_hist), x_free
    fig, (ax1, ax2) = _new_axes(2, size=(7.0, 3.0))
    ax1.plot(t_hist, u_hist, color="C0", label="motor torque")
    style_axes(ax1, xlabel="time (s)", ylabel="torque (N m)", legend=True,
               title="Fig. 2: bang-bang to t = 0.5 s, then deadbeat (T = 0.01471 s)")
    ax2.plot(t_hist, (r3 / r4) * X[:, 0] - X[:, 2], color="C0", label="deadbeat from 0.5 s")
    ax2.plot(t_free, (r3 / r4) * XF[:, 0] - XF[:, 2], "--", color="C1", label="free decay")
    style_axes(ax2, xlabel="time (s)", ylabel="belt stretch (r3/r4) theta3 - theta4 (rad)",
               title="Belt stretch: deadbeat against the free vibration")
    ax1.set_xlim(ax2.get_xlim())
    report.figure(fig, "fig2.png", caption="Fig. 2: belt stretch, deadbeat against free decay")
    report.text(f"A load move of {d4} rad in 0.5 s (bang-bang {bb.level:.3g} N m, within the "
                f"20 N m limit). At 0.5 s the belt is still vibrating; the deadbeat law, peak "
                f"{peak:.3g} N m, brings every state to the endpoint after {settled_at} steps "
                f"({settled_at * dt:.3f} s; the paper: 4 steps, about 0.06 s), while the free "
                "vibration decays at the belt's damping ratio of 0.209.")
    return [Comparison("Fig. 2: deadbeat steps to kill the vibration", 4.0, 4.0,
                       float(settled_at if settled_at is not None else np.inf), 0.0)]


#: Fig. 3: the manoeuvre ends and the terminal controller starts at this time (s).
FIG3_SWITCH_ON = 0.499


def _fig3(report: Report) -> list[Comparison]:
    import scipy.optimize

    report.section("Fig. 3: two-link nonlinear robot, identified model, deadbeat")
    mech = load_energy_model(library_path("two-link-belt"))
    xstar = np.asarray(mech.equilibrium_state, dtype=float)
    dt, h = mech.default_dt, 0.001
    steps = int(round(FIG3_SWITCH_ON / h))
    edges = np.arange(steps + 1) * h

    def torque(level: float, switch: float) -> np.ndarray:
        # +level before the switch, -level after: the step holding the switch gets the mean
        before = np.clip(np.minimum(edges[1:], switch) - edges[:-1], 0.0, h)
        return level * (2 * before - h) / h

    def manoeuvre(p) -> tuple[np.ndarray, np.ndarray]:
        U = np.c_[torque(p[0], p[2]), torque(p[1], p[3])]
        return mech.simulate(np.zeros(mech.n), U, h), U

    def miss(p) -> np.ndarray:
        # the links' angles and rates at switch-on (rad, and rad/s scaled to rad over 0.1 s)
        e = manoeuvre(p)[0][-1] - xstar
        return e[[2, 3, 6, 7]] * np.array([1.0, 0.1, 1.0, 0.1])

    # The paper: both motors at their maxima (20, 16 N m) to 0.24 s, reversed to 0.499 s. On
    # this model that stops short of the endpoint; solve for the levels and switch times
    # that bring both links to the endpoint at rest, as a rigid-body design would.
    sol = scipy.optimize.least_squares(miss, [20.0, 16.0, 0.24, 0.24],
                                       x_scale=[10.0, 10.0, 0.1, 0.1], xtol=1e-12, ftol=1e-12)
    X_move, U_move = manoeuvre(sol.x)
    e_on = X_move[-1] - xstar

    # identification test run at the endpoint: a PD law holding the motors, plus a PRBS
    # override on both torques (the paper's remedy for a feedback-driven input)
    kp, kd, test_steps = 30.0, 5.0, 120
    sig = prbs(test_steps, amplitude=[1.0, 0.8], inputs=2)
    step = mech.step_function(dt)
    x, X_test, U_test = xstar.copy(), [xstar.copy()], []
    for k in range(test_steps):
        e = x - xstar
        u = -kp * e[[0, 4]] - kd * e[[1, 5]] + sig.values[k]
        x = np.asarray(step(x, u)).ravel()
        X_test.append(x)
        U_test.append(u)
    fit = identify((np.array(X_test), np.array(U_test)), states=list(mech.state_names), dt=dt)
    lin = mech.to_discrete(dt)
    G = deadbeat_gain(fit.model.A, fit.model.B).G
    rho = float(max(abs(np.linalg.eigvals(lin.A + lin.B @ G))))

    # the deadbeat law from the identified model, on the nonlinear robot
    sub = 20
    x = X_move[-1].copy()
    t_hist = list(np.arange(steps + 1) * h)
    X_hist, U_hist = list(X_move), list(U_move) + [U_move[-1]]
    peak = np.zeros(2)
    err = [float(np.max(np.abs(e_on)))]
    for k in range(10):
        u = G @ (x - xstar)
        peak = np.maximum(peak, np.abs(u))
        Xs = mech.simulate(x, np.tile(u, (sub, 1)), dt / sub)
        t_hist += list(FIG3_SWITCH_ON + k * dt + np.arange(1, sub + 1) * dt / sub)
        X_hist += list(Xs[1:])
        U_hist[-1] = u
        U_hist += [u] * sub
        x = Xs[-1]
        err.append(float(np.max(np.abs(x - xstar))))
    X_hist, U_hist = np.array(X_hist), np.array(U_hist)
    r = {k: float(mech.parameters[k]) for k in ("r1", "r2", "r3", "r4")}
    fig, axes = _new_axes(4, size=(7.0, 2.2))
    for j, (ax_u, ax_v, num, den, qa, qb) in enumerate(
            ((axes[0], axes[1], "r1", "r2", 0, 2), (axes[2], axes[3], "r3", "r4", 4, 6))):
        ax_u.step(t_hist, U_hist[:, j], where="post", color="C0", label=f"tau{j + 1}")
        ax_v.plot(t_hist, r[num] / r[den] * X_hist[:, qa] - X_hist[:, qb], color="C1",
                  label="belt stretch")
        for ax in (ax_u, ax_v):
            ax.axvline(FIG3_SWITCH_ON, color="k", lw=0.6, ls="--", label="switch-on")
        style_axes(ax_u, xlabel="", ylabel=f"tau{j + 1} (N m)", legend=True,
                   title=("Fig. 3a: inner link" if j == 0 else "Fig. 3b: outer link")
                   + ", bang-bang then deadbeat from the identified model")
        style_axes(ax_v, xlabel="time (s)" if j == 1 else "",
                   ylabel=f"({num}/{den})th{qa // 2 + 1} - th{qb // 2 + 1} (rad)",
                   legend=True)
    report.figure(fig, "fig3.png", caption="Fig. 3: belt vibrations of both links, killed by "
                                           "deadbeat from the model identified on the nonlinear "
                                           "simulation")
    ev_fit = np.sort_complex(fit.model.eigenvalues())
    ev_lin = np.sort_complex(lin.eigenvalues())
    report.text(
        f"Manoeuvre: {sol.x[0]:.4g} and {sol.x[1]:.4g} N m, reversed at {sol.x[2]:.4g} and "
        f"{sol.x[3]:.4g} s (the paper: the maxima 20 and 16 N m, reversed at 0.24 s, which on "
        "this model stops short of the endpoint). Error at switch-on: "
        + ", ".join(f"{v:.3g}" for v in e_on) + ". Identification from a 120-sample test run "
        f"at the endpoint (PD hold plus PRBS): condition {fit.condition:.3g}, belt-mode "
        "eigenvalues " + ", ".join(f"{z:.4f}" for z in ev_fit[:4:2]) + " against the analytic "
        "linearization's " + ", ".join(f"{z:.4f}" for z in ev_lin[:4:2]) + ". The gain from the "
        f"identified model leaves the true linear loop a spectral radius of {rho:.3g} (0 would "
        "be exact deadbeat). On the nonlinear robot the largest state error falls from "
        f"{err[0]:.3g} to {err[4]:.3g} after 4 steps and {err[-1]:.3g} after 10, with peak "
        f"torques {peak[0]:.3g} and {peak[1]:.3g} N m (limits 20 and 16).")
    return [Comparison("Fig. 3: error after 10 steps relative to switch-on", None, 0.01,
                       err[-1] / err[0], 0.0, "the paper: oscillations killed", kind="at most")]


def _robustness(report: Report) -> list[Comparison]:
    report.section("Robustness: 10% model error")
    x0_two = [-2.18e-3, 3.49e-4, 1.79e-3, -1.24e-3, -1.12e-4, -4.11e-4, 8.86e-4, -3.13e-3]
    cases = (("belt-drive", [0.01, 0.0, 0.0, 0.0]), ("two-link-belt", x0_two))
    rows = []
    for name, x0 in cases:
        m = load_model(name)
        G = deadbeat_gain(m.A, m.B).G
        for design in ("perturbed", "nominal"):
            for frac in (1e-3, 5e-2):
                tol = frac * float(np.max(np.abs(x0)))
                r = robustness_study(m, G, x0, perturb=0.1, draws=400, seed=1, tol=tol,
                                     design=design)
                ex = r.extra_steps
                rows.append([name, design, f"{frac:g}", r.nominal_settled_step,
                             f"{np.median(ex):.0f}" if ex.size else "-",
                             f"{np.percentile(ex, 90):.0f}" if ex.size else "-",
                             f"{100 * r.failed_fraction:.1f}%"])
    report.text("Every entry of A and B scaled by 1 + 0.1 u, u uniform in [-1, 1] (400 seeded "
                "draws). 'perturbed': the paper's reading, the gain computed from the wrong "
                "matrices drives the true model; 'nominal': the true gain drives the perturbed "
                "plants. Extra steps to settle (against the nominal 4) for two settling "
                "tolerances, fractions of the largest initial error. The paper reports 'in some "
                "cases an extra 6 steps'; on the two-link model with a 5% tolerance the median "
                "is about that, but the distribution has a long tail and a few percent of the "
                "perturbed loops never settle: element-wise 10% errors move eigenvalues near 1 "
                "by up to 0.1 per step. The saturation-aware controller's robust mode is built "
                "to tolerate model error.")
    report.table(["model", "design", "tolerance (of max |x0|)", "nominal steps", "median extra",
                  "90th pct extra", "never settle"], rows)
    return []


def _experiment(report: Report) -> list[Comparison]:
    m = load_model("experiment")
    gain = deadbeat_gain(m.A, m.B)
    G = gain.G
    rows = []
    report.section("The experiment: deadbeat gain of the identified model (eq. 19-20)")
    for k, (p, g) in enumerate(zip(PAPER["experiment_g"], G.ravel(), strict=True)):
        # printed with one decimal: agreement to all printed digits is half a unit there
        rows.append(Comparison(f"g[{k + 1}]", p, p, float(g), 0.05 / abs(p),
                               "to all printed digits"))
    report.table(_HEADER, _comparison_rows(rows))
    report.text("Closed-loop eigenvalues: " + ", ".join(
        f"{z.real:.2e}{z.imag:+.2e}i" for z in gain.closed_loop_eigenvalues)
        + f"; nilpotency residual {gain.nilpotency_residual:.2e}.")

    report.section("Saturation series (Figs. 11-14)")
    free = saturated_deadbeat(m, G, EXPERIMENT_X0)
    rows_sat = [Comparison("unsaturated peak command", PAPER["experiment_peak"], 240_979.0,
                           free.peak_command, 0.001, "paper-notes.md (paper 241,001)")]
    table = []
    runs = {}
    for level, printed in PAPER["saturation_series"].items():
        run = saturated_deadbeat(m, G, EXPERIMENT_X0, umax=level)
        runs[level] = run
        table.append([f"{level:,}", _fmt(printed), _fmt(run.settled_step),
                      "yes" if run.limit_cycle else "no",
                      _fmt(None if run.period_samples is None else float(run.period_samples))])
    report.table(["limit S", "paper: steps", "settled step", "limit cycle", "period (samples)"],
                 table, caption=f"from error {EXPERIMENT_X0.tolist()}, tolerance "
                                f"{free.tol:g} counts; step counts depend on that threshold")
    onset = find_onset(m, G, EXPERIMENT_X0)
    report.text(f"Onset of sustained oscillation: {onset.onset:,.0f} (bracket {onset.lower:,.0f}"
                f" .. {onset.upper:,.0f}); the paper: between 184,000 and 183,550.")
    rows_sat.append(Comparison("onset inside the paper's bracket", None, 183_775.0,
                               float(onset.onset), 225.0 / 183_775.0,
                               "paper: between 183,550 and 184,000"))
    report.table(_HEADER, _comparison_rows(rows_sat))
    for level, fig_no in ((None, 11), (184_000, 12), (183_550, 13), (150_000, 14)):
        run = free if level is None else runs[level]
        title = (f"Fig. {fig_no}: " + ("no saturation" if level is None
                                       else f"saturation at {level:,} counts"))
        report.figure(plot_saturation_run(run, states=list(m.states), title=title),
                      f"fig{fig_no}.png", caption=title)

    report.section("Describing-function prediction (Figs. 15-16)")
    cands = limit_cycle_candidates(m, G)
    cyc = runs[150_000]
    report.table(*describing_function_table(m, G, candidates=cands),
                 caption="every real crossing of Im L = 0: the candidates (L >= 1) and the "
                         "crossings no saturation level can make a limit cycle")
    report.text(f"The simulation at S = 150,000 oscillates with a period of "
                f"{cyc.period_samples:.3g} samples ({cyc.period_s:.3f} s). The paper found its "
                "prediction 'significantly shorter' than the simulated period: that is the "
                "high-frequency crossing; the low-frequency one, which Loeb's criterion judges "
                "stable, matches the simulation.")
    report.figure(plot_describing_function(), "fig15.png",
                  caption="Fig. 15: describing function of saturation")
    report.figure(plot_crossing_function(loop_transfer(m, G)), "fig16.png",
                  caption="Fig. 16: F(w_N), the limit-cycle frequency condition")
    return rows + rows_sat


def _beyond(report: Report) -> list[Comparison]:
    report.section("Beyond the paper: minimum-time bounds and a certified region")
    m = load_model("experiment")
    rows, table = [], []
    for x0, target_steps in ((EXPERIMENT_X0, 13), (100 * EXPERIMENT_X0, 55)):
        seq = min_time_sequence(m, x0, umax=EXPERIMENT_DAC_LIMIT)
        table.append([str(x0.tolist()), seq.steps, f"{seq.peak:.5g}",
                      f"{seq.steps * m.dt:.3f}"])
        rows.append(Comparison(f"minimum time from {x0[:2].tolist()} at |u| <= 1300", None,
                               float(target_steps), float(seq.steps), 0.0, "paper-notes.md"))
    report.table(["error", "minimum steps", "minimax peak", "time (s)"], table,
                 caption="the physical limit with the real DAC limit of 1300 counts")
    G = deadbeat_gain(m.A, m.B).G
    level = 150_000.0
    region = certified_region(m, G, EXPERIMENT_X0, umax=level)
    onset = find_onset(m, G, EXPERIMENT_X0)
    # the simulated largest safe scale at this level: onset scales linearly with the error
    sim_alpha = level / onset.upper
    report.text(f"At S = {level:,.0f} the Hu-Lin certificate guarantees convergence for every "
                f"error alpha * [-30, -10, 0, 0] with alpha <= {region.alpha:.4g}; simulation "
                f"settles up to alpha = {sim_alpha:.4g} (ratio {region.alpha / sim_alpha:.3g}).")
    report.table(_HEADER, _comparison_rows(rows))
    return rows


_SECTIONS: tuple[Callable[[Report], list[Comparison]], ...] = (
    _belt_drive, _table1, _desaturation, _fig2, _fig3, _robustness, _experiment, _beyond,
)
#: How many times :func:`reproduce` calls its ``progress`` (once per section, then "report").
SECTION_COUNT = len(_SECTIONS) + 1


def reproduce(out_dir: str | os.PathLike | None = None, *, force: bool = False,
              write: bool = True, progress: Callable[[str], None] | None = None) -> Reproduction:
    """Regenerate the paper's results and write ``report.md`` / ``report.html``.

    Parameters
    ----------
    out_dir : path-like, optional
        Where the report goes (default: a new ``deadbeat-reproduce`` folder in the
        current directory). An existing non-empty folder needs ``force``.
    force : bool
        Write into an existing folder, replacing files.
    write : bool
        False: build the comparisons and the report without writing anything.
    progress : callable, optional
        Called with each section's name as it starts.

    Returns
    -------
    Reproduction
    """
    report = Report("deadbeat: the paper reproduced",
                    intro="Each value is computed by the toolkit from the library models and "
                          "held to the paper's printed value, or to the reading of "
                          "`docs/paper-notes.md` where the print is a misprint.",
                    inputs={"paper": "A Study of Deadbeat Terminal Control for High Speed Low "
                                     "Vibration Robots (the printed values in PAPER)",
                            "models": "the library models belt-drive, flexible-arm, "
                                      "two-link-belt (energy models) and experiment (eq. 19-20)"})
    rows: list[Comparison] = []
    for section in _SECTIONS:
        if progress is not None:
            progress(section.__name__.strip("_").replace("_", " "))
        rows += section(report)
    report.section("Summary")
    bad = [c for c in rows if not c.ok]
    report.text(f"{len(rows) - len(bad)} of {len(rows)} reproduced values are within tolerance.")
    if bad:
        report.table(_HEADER, _comparison_rows(bad), caption="outside tolerance")
    path = None
    if progress is not None:
        progress("report")
    if write:
        out = prepare_output_dir(out_dir, default_stem="deadbeat-reproduce", force=force)
        path = report.write(out, force=True)
    return Reproduction(tuple(rows), report, path)
