"""The house style of every figure: labels with units, a title, a legend beside the data.

Every layer draws with these helpers (no pyplot, no global back-end switch):

- :func:`new_figure` makes a figure on its own Agg canvas, laid out so that
  labels and an outside legend fit;
- :func:`style_axes` sets the axis labels (with units), the title and the grid,
  and puts the legend outside the axes, to the right, where it covers no data;
- :func:`axis_label` writes ``"quantity (unit)"``.

The horizontal axis of a run is its time in seconds (``k dt``), or the sample
index ``k`` where the figure says so (the identification fit, as the paper's
Figs. 4-7).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

__all__ = ["new_figure", "style_axes", "axis_label", "time_label", "figure_problems",
           "LEGEND_OUTSIDE"]

#: Where a legend goes: outside the axes, to the right of the top corner, so that it
#: never hides a curve (matplotlib's "best" still covers data on a busy plot).
LEGEND_OUTSIDE = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0), "borderaxespad": 0.0,
                  "fontsize": 8, "frameon": False}


def new_figure(size: tuple[float, float] = (7.0, 4.0), *, rows: int = 0, cols: int = 1,
               sharex: bool = False):
    """A figure on its own Agg canvas with constrained layout; with ``rows``, also its axes.

    Returns
    -------
    Figure, or (Figure, list of Axes) when ``rows`` is given.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    if not rows:
        return fig
    axes = fig.subplots(rows, cols, sharex=sharex, squeeze=False).ravel().tolist()
    return fig, axes


def axis_label(quantity: str, unit: str | None = None) -> str:
    """``"quantity (unit)"``, or the quantity alone without a unit.

    Examples
    --------
    >>> from deadbeat._plotting import axis_label
    >>> axis_label("command", "DAC counts"), axis_label("M / S")
    ('command (DAC counts)', 'M / S')
    """
    return f"{quantity} ({unit})" if unit else quantity


def time_label(time_unit: str = "s") -> str:
    """The label of a time axis: ``time (s)``, or ``time (units of 0.5 s)`` when normalized."""
    return axis_label("time", time_unit)


def style_axes(ax: Any, *, xlabel: str, ylabel: str, title: str | None = None,
               legend: bool | None = None, log: bool = False) -> Any:
    """Label ``ax`` (units in the labels), title it, grid it, and put its legend outside.

    Parameters
    ----------
    ax : matplotlib Axes
    xlabel, ylabel : str
        With units (:func:`axis_label`).
    title : str, optional
    legend : bool, optional
        Draw a legend of the labelled artists (default: when there are two or more).
    log : bool
        Grid the minor ticks too (log axes).

    Returns
    -------
    The legend, or None.

    Examples
    --------
    >>> from deadbeat._plotting import new_figure, style_axes
    >>> fig, (ax,) = new_figure(rows=1)
    >>> _ = ax.plot([0, 1], [0, 1], label="a"); _ = ax.plot([0, 1], [1, 0], label="b")
    >>> leg = style_axes(ax, xlabel="time (s)", ylabel="x (m)", title="t")
    >>> ax.get_xlabel(), leg.get_bbox_to_anchor() is not None
    ('time (s)', True)
    """
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize=10)
    ax.grid(True, which="both" if log else "major", alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    shown = [(h, lab) for h, lab in zip(handles, labels, strict=True)
             if lab and not lab.startswith("_")]
    if legend is None:
        legend = len(shown) >= 2
    if legend and shown:
        return ax.legend(*zip(*shown, strict=True), **LEGEND_OUTSIDE)
    return None


def unit_of(units: Sequence[str] | None, i: int) -> str | None:
    """``units[i]``, or None where no unit is known."""
    if units is None or i >= len(units):
        return None
    return units[i] or None


def figure_problems(fig: Any) -> list[str]:
    """What a figure lacks by the house style (empty: nothing).

    Every axes that shows data needs a y label, the bottom axes of each column
    an x label, the figure a title (its own or each axes'), and a legend must
    lie outside every axes' plotting area (so that it hides no data).

    Examples
    --------
    >>> from deadbeat._plotting import figure_problems, new_figure
    >>> fig, (ax,) = new_figure(rows=1)
    >>> _ = ax.plot([0, 1], label="a"); _ = ax.plot([1, 0], label="b"); _ = ax.legend()
    >>> figure_problems(fig)  # doctest: +NORMALIZE_WHITESPACE
    ['axes 0: no x label', 'axes 0: no y label', 'no title',
     'axes 0: the legend lies over the plotting area']
    """
    if not hasattr(fig.canvas, "get_renderer"):  # a bare Figure: draw it on Agg
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        FigureCanvasAgg(fig)
    fig.canvas.draw()
    problems = []
    shown = [ax for ax in fig.axes if ax.get_visible() and (ax.lines or ax.collections
                                                            or ax.patches or ax.images)]
    titled = bool(getattr(fig, "_suptitle", None) and fig._suptitle.get_text())
    renderer = fig.canvas.get_renderer()
    areas = [ax.get_window_extent(renderer) for ax in shown]
    for i, ax in enumerate(shown):
        col_axes = [a for a in shown if a.get_subplotspec() is not None
                    and ax.get_subplotspec() is not None
                    and a.get_subplotspec().colspan == ax.get_subplotspec().colspan]
        bottom = min(col_axes or [ax], key=lambda a: a.get_position().y0) is ax
        if bottom and not ax.get_xlabel():
            problems.append(f"axes {i}: no x label")
        if not ax.get_ylabel():
            problems.append(f"axes {i}: no y label")
        titled = titled or bool(ax.get_title())
        legend = ax.get_legend()
        if legend is not None and legend.get_visible():
            box = legend.get_window_extent(renderer)
            if any(box.overlaps(area) for area in areas):
                problems.append(f"axes {i}: the legend lies over the plotting area")
    if shown and not titled:
        problems.insert(len([p for p in problems if "label" in p]), "no title")
    return problems
