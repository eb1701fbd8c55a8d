"""Figures 11-16: what is drawn is what was computed."""

from __future__ import annotations

import numpy as np
import pytest

from deadbeat.analysis import (
    describing_function,
    loop_transfer,
    plot_crossing_function,
    plot_describing_function,
    plot_saturation_run,
    real_crossings,
    saturated_deadbeat,
)

E0 = np.array([-30.0, -10.0, 0.0, 0.0])


def test_fig15_is_the_describing_function(tmp_path):
    fig = plot_describing_function(ratio_max=8.0)
    (line,) = fig.axes[0].get_lines()
    x, y = line.get_data()
    assert x[-1] == pytest.approx(8.0)
    np.testing.assert_allclose(y, describing_function(x), rtol=1e-15)
    path = tmp_path / "fig15.png"
    fig.savefig(path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_fig16_marks_every_crossing(experiment, tmp_path):
    m, G = experiment
    L = loop_transfer(m, G)
    fig = plot_crossing_function(L)
    ax = fig.axes[0]
    assert ax.get_xscale() == "log"
    marks = ax.collections[0].get_offsets()
    expected = [c.omega_N for c in real_crossings(L) if not c.nyquist]
    np.testing.assert_allclose(np.asarray(marks)[:, 0], expected)
    x, y = ax.get_lines()[0].get_data()
    F = L.F(x)
    np.testing.assert_allclose(y, np.sign(F) * np.log10(1 + np.abs(F)))
    fig.savefig(tmp_path / "fig16.png")


@pytest.mark.parametrize("level", [None, 184_000, 183_500, 150_000])
def test_figs11_to_14_show_the_run(experiment, level, tmp_path):
    m, G = experiment
    run = saturated_deadbeat(m, G, E0, umax=level, steps=200)
    fig = plot_saturation_run(run, states=m.states)
    top, bottom = fig.axes
    assert [ln.get_label() for ln in top.get_lines()] == list(m.states)
    np.testing.assert_allclose(top.get_lines()[0].get_ydata(), run.states[:, 0])
    cmd = bottom.get_lines()[0]
    np.testing.assert_allclose(cmd.get_ydata(), run.commands[:, 0])
    limits = sorted(ln.get_ydata()[0] for ln in bottom.get_lines()[1:])
    assert limits == ([] if level is None else [-level, level])
    if level == 150_000:
        assert "limit cycle" in fig.get_suptitle()
    fig.savefig(tmp_path / "run.png")
    assert (tmp_path / "run.png").stat().st_size > 1000


def test_draws_into_given_axes():
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure()
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    assert plot_describing_function(ax=ax) is fig
    assert len(ax.get_lines()) == 1
