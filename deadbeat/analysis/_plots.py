"""The paper's saturation figures, drawn with matplotlib on the Agg back end.

- :func:`plot_describing_function`: ``DF`` against ``M/S`` (Fig. 15);
- :func:`plot_crossing_function`: ``F(w_N)`` with every real crossing marked (Fig. 16);
- :func:`plot_saturation_run`: errors and command of a saturated run (Figs. 11-14).

Each returns the ``matplotlib.figure.Figure`` (no window is opened; save it
with ``fig.savefig(path)``).
"""

from __future__ import annotations

import numpy as np

from ._describing import LoopTransfer, describing_function, real_crossings

__all__ = ["plot_describing_function", "plot_crossing_function", "plot_saturation_run"]


def _new_figure(size):
    """A figure on its own Agg canvas: no pyplot, no global back-end switch."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size)
    FigureCanvasAgg(fig)
    return fig


def _figure(ax, size=(6.4, 4.0)):
    if ax is not None:
        return ax.figure, ax
    fig = _new_figure(size)
    return fig, fig.add_subplot(1, 1, 1)


def plot_describing_function(*, ratio_max: float = 10.0, points: int = 400, ax=None):
    """Fig. 15: the describing function of a unit-slope saturation against ``M/S``.

    Examples
    --------
    >>> from deadbeat.analysis import plot_describing_function
    >>> fig = plot_describing_function()
    >>> fig.axes[0].get_xlabel()
    'M / S'
    """
    fig, ax = _figure(ax)
    r = np.linspace(0.0, ratio_max, points)
    ax.plot(r, describing_function(r, 1.0), color="C0", label="DF(M)")
    ax.set_xlabel("M / S")
    ax.set_ylabel("DF")
    ax.set_ylim(0, 1.05)
    ax.set_title("Describing function of saturation (Fig. 15)")
    ax.grid(True, alpha=0.3)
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
        for c in found:
            ax.annotate(f"w={c.omega:.1f} rad/s\nL={c.re_L:.4g}", (c.omega_N, 0.0),
                        textcoords="offset points", xytext=(4, 8), fontsize=8)
    ax.set_xlabel("w_N")
    ax.set_ylabel("sign(F) log10(1 + |F|)")
    ax.set_title("Limit-cycle frequency condition F(w_N) = 0 (Fig. 16)")
    ax.legend(loc="best", fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    return fig


def plot_saturation_run(run, *, states=None, title: str | None = None):
    """Figs. 11-14: the errors (top) and the command with its limits (bottom) of a run.

    Parameters
    ----------
    run : SaturationRun
    states : sequence of str, optional
        Names for the legend (default ``e1..en``).
    title : str, optional

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import deadbeat_gain
    >>> from deadbeat.analysis import plot_saturation_run, saturated_deadbeat
    >>> m = load_model("experiment")
    >>> run = saturated_deadbeat(m, deadbeat_gain(m.A, m.B).G, [-30, -10, 0, 0], limit=184_000)
    >>> len(plot_saturation_run(run).axes)
    2
    """
    fig = _new_figure((6.4, 5.6))
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    K = run.commands.shape[0]
    t = np.arange(K + 1) * run.dt
    n = run.states.shape[1]
    names = list(states) if states is not None else [f"e{i + 1}" for i in range(n)]
    for i, name in enumerate(names):
        ax1.plot(t, run.states[:, i], label=name)
    ax1.set_ylabel("error")
    ax1.legend(loc="best", fontsize=8)
    ax1.grid(True, alpha=0.3)
    for j in range(run.commands.shape[1]):
        ax2.step(t[:-1], run.commands[:, j], where="post", label=f"u{j + 1}")
        if run.limit is not None and np.isfinite(run.limit[j]):
            ax2.axhline(run.limit[j], color="k", ls="--", lw=0.7)
            ax2.axhline(-run.limit[j], color="k", ls="--", lw=0.7)
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel("command")
    ax2.grid(True, alpha=0.3)
    if title is None:
        level = "no limit" if run.limit is None else f"limit {run.limit.max():,.0f}"
        what = (
            f"settled at step {run.settled_step}" if run.settled
            else f"limit cycle, period {run.period_samples:.1f} samples" if run.limit_cycle
            else run.outcome
        )
        title = f"Saturated deadbeat ({level}): {what}"
    fig.suptitle(title, fontsize=10)
    return fig
