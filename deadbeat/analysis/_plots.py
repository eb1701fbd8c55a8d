"""The paper's saturation figures and the identification fit, drawn with matplotlib (Agg).

- :func:`plot_describing_function`: ``DF`` against ``M/S`` (Fig. 15);
- :func:`plot_crossing_function`: ``F(w_N)`` with every real crossing marked (Fig. 16);
- :func:`plot_saturation_run`: errors and command of a saturated run against
  time (Figs. 11-14), in the model's units;
- :func:`plot_model_against_data`: measured states against the model's free
  run from the same start and inputs, against the sample index (Figs. 4-7).

Each returns the ``matplotlib.figure.Figure`` (no window is opened; save it
with ``fig.savefig(path)``). Every figure has axis labels with units (from the
model's ``meta['units']``), a title, and its legend outside the axes
(``deadbeat._plotting``).
"""

from __future__ import annotations

import numpy as np

from .._plotting import axis_label, new_figure, style_axes, time_label, unit_of
from ._describing import LoopTransfer, describing_function, real_crossings

__all__ = ["plot_describing_function", "plot_crossing_function", "plot_saturation_run",
           "plot_model_against_data"]


def _figure(ax, size=(6.4, 4.0)):
    if ax is not None:
        return ax.figure, ax
    fig, (ax,) = new_figure(size, rows=1)
    return fig, ax


def plot_describing_function(*, ratio_max: float = 10.0, points: int = 400, ax=None):
    """Fig. 15: the describing function of a unit-slope saturation against ``M/S``.

    Examples
    --------
    >>> from deadbeat.analysis import plot_describing_function
    >>> fig = plot_describing_function()
    >>> fig.axes[0].get_xlabel()
    'M / S (input amplitude over saturation level)'
    """
    fig, ax = _figure(ax)
    r = np.linspace(0.0, ratio_max, points)
    ax.plot(r, describing_function(r, 1.0), color="C0", label="DF(M)")
    ax.set_ylim(0, 1.05)
    style_axes(ax, xlabel="M / S (input amplitude over saturation level)",
               ylabel="DF (equivalent gain)",
               title="Describing function of saturation (Fig. 15)")
    return fig


def plot_crossing_function(
    loop: LoopTransfer, *, span: tuple[float, float] = (1e-3, 1e3), points: int = 2000, ax=None
):
    """Fig. 16: ``sign(F) log10(1 + |F|)`` over ``w_N`` (log axis), real crossings marked.

    ``F`` spans many decades, so it is drawn on a signed-log scale; the
    crossings (``F = 0``) are marked and labelled with ``L`` there.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import deadbeat_gain
    >>> from deadbeat.analysis import loop_transfer, plot_crossing_function
    >>> m = load_model("experiment")
    >>> fig = plot_crossing_function(loop_transfer(m, deadbeat_gain(m.A, m.B).G))
    >>> len(fig.axes[0].collections) >= 1
    True
    """
    fig, ax = _figure(ax)
    wn = np.geomspace(span[0], span[1], points)
    F = loop.F(wn)
    ax.semilogx(wn, np.sign(F) * np.log10(1 + np.abs(F)), color="C0", label="F(w_N)")
    ax.axhline(0.0, color="k", lw=0.6)
    found = [c for c in real_crossings(loop) if not c.nyquist and span[0] <= c.omega_N <= span[1]]
    if found:
        ax.scatter([c.omega_N for c in found], [0.0] * len(found), color="C3", zorder=3,
                   label="real crossings")
        for i, c in enumerate(found):  # alternate above and below, so labels never overlap
            ax.annotate(f"w={c.omega:.1f} rad/s\nL={c.re_L:.4g}", (c.omega_N, 0.0),
                        textcoords="offset points", xytext=(4, 8 if i % 2 == 0 else -30),
                        fontsize=8)
    style_axes(ax, xlabel="w_N = tan(w T / 2) (dimensionless)",
               ylabel="sign(F) log10(1 + |F|)",
               title="Limit-cycle frequency condition F(w_N) = 0 (Fig. 16)", legend=True,
               log=True)
    return fig


def plot_saturation_run(run, *, states=None, title: str | None = None):
    """Figs. 11-14: the errors (top) and the command with its limits (bottom) against time.

    Parameters
    ----------
    run : SaturationRun
        Its ``state_names``, ``state_units``, ``input_names`` and
        ``input_units`` label the curves and axes (the model's).
    states : sequence of str, optional
        Names for the legend, used as given (default: the run's, each with its
        unit where the units differ, else ``e1..en``).
    title : str, optional

    The horizontal axis is the time ``k dt`` in the model's time unit.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import deadbeat_gain
    >>> from deadbeat.analysis import plot_saturation_run, saturated_deadbeat
    >>> m = load_model("experiment")
    >>> run = saturated_deadbeat(m, deadbeat_gain(m.A, m.B).G, [-30, -10, 0, 0], umax=184_000)
    >>> fig = plot_saturation_run(run)
    >>> [ax.get_ylabel() for ax in fig.axes]
    ['error', 'command (DAC counts)']
    >>> fig.axes[0].get_legend().get_texts()[0].get_text()
    'motor (encoder counts)'
    """
    fig, (ax1, ax2) = new_figure((7.0, 5.6), rows=2, sharex=True)
    K = run.commands.shape[0]
    t = np.arange(K + 1) * run.dt
    n = run.states.shape[1]
    names = (list(states) if states is not None else list(run.state_names)
             or [f"e{i + 1}" for i in range(n)])
    common = _common_unit(run.state_units)
    per_curve = states is None and common is None  # the run's own names: "motor (counts)"
    for i, name in enumerate(names):
        unit = unit_of(run.state_units, i) if per_curve else None
        ax1.plot(t, run.states[:, i], label=axis_label(name, unit))
    ylabel = axis_label("error", common)
    distinct = list(dict.fromkeys(u for u in run.state_units if u))
    if not per_curve and common is None and distinct:  # names given: the units on the axis
        ylabel = "error\n(" + ";\n".join(distinct) + ")"
    inputs = list(run.input_names) or [f"u{j + 1}" for j in range(run.commands.shape[1])]
    for j in range(run.commands.shape[1]):
        ax2.step(t[:-1], run.commands[:, j], where="post", label=inputs[j])
        if run.umax is not None and np.isfinite(run.umax[j]):
            ax2.axhline(run.umax[j], color="k", ls="--", lw=0.7,
                        label="limit" if j == 0 else None)
            ax2.axhline(-run.umax[j], color="k", ls="--", lw=0.7)
    style_axes(ax1, xlabel="", ylabel=ylabel, legend=True)
    style_axes(ax2, xlabel=time_label(run.time_unit),
               ylabel=axis_label("command", _common_unit(run.input_units)), legend=True)
    if title is None:
        level = ("no limit" if run.umax is None
                 else f"limit {', '.join(f'{v:,.6g}' for v in run.umax)}")
        what = (
            f"settled at step {run.settled_step}" if run.settled
            else f"limit cycle, period {run.period_samples:.1f} samples" if run.limit_cycle
            else run.outcome
        )
        title = f"Saturated loop ({level}): {what}"
    fig.suptitle(title, fontsize=10)
    return fig


def _common_unit(units) -> str | None:
    """The unit every entry shares, else None (then each curve's label carries its unit).

    ``experiment``'s errors are counts and counts per sample: the axis says
    "error" and the legend "motor (encoder counts)", "motor_diff (encoder counts
    per sample)".
    """
    found = set(units)
    return found.pop() or None if len(found) == 1 else None


def plot_model_against_data(model, states, commands, *, title: str | None = None,
                            start: int = 0):
    """Measured states against the model's free run (Figs. 4-7), one panel per state.

    The model runs from the measured state at sample ``start`` under the
    measured commands, with no correction on the way: the free-run prediction
    the paper compares with its test run.

    Parameters
    ----------
    model : DiscreteModel
        Its ``state_units`` label each panel.
    states : (K+1, n) array_like
        Measured states, one row per sample.
    commands : (K, m) array_like
        The commands applied from each row.
    title : str, optional
    start : int
        Sample index of the first row (the horizontal axis is the sample index).

    Examples
    --------
    >>> import numpy as np
    >>> from deadbeat.models import load_model
    >>> from deadbeat.analysis import plot_model_against_data
    >>> m = load_model("experiment")
    >>> U = np.full((20, 1), 448.0); X = m.simulate(np.zeros(4), U)
    >>> fig = plot_model_against_data(m, X, U)
    >>> fig.axes[0].get_ylabel(), fig.axes[-1].get_xlabel()
    ('motor (encoder counts)', 'sample k')
    """
    X = np.asarray(states, dtype=float)
    U = np.asarray(commands, dtype=float).reshape(X.shape[0] - 1, -1)
    pred = model.simulate(X[0], U)
    n = model.n
    cols = 2 if n > 1 else 1
    rows = -(-n // cols)
    fig, axes = new_figure((7.5, 2.2 * rows + 0.6), rows=rows, cols=cols, sharex=True)
    k = np.arange(X.shape[0]) + int(start)
    units = model.state_units
    for i in range(n):
        ax = axes[i]
        ax.plot(k, X[:, i], "o", ms=3, label="data")
        ax.plot(k, pred[:, i], "-", lw=1, label="model (free run)")
        style_axes(ax, xlabel="sample k" if i >= n - cols else "",
                   ylabel=axis_label(model.states[i], unit_of(units, i)), legend=(i == 0))
    for ax in axes[n:]:
        ax.set_visible(False)
    fig.suptitle(title or f"Test-run data against the free run of {model.name} (Figs. 4-7)",
                 fontsize=10)
    return fig
