"""Results a user meets in Python: short reprs, .plot(), labelled figures, the top-level API."""

from __future__ import annotations

import os

import numpy as np
import pytest

import deadbeat
from deadbeat._files import write_atomic
from deadbeat._plotting import figure_problems
from deadbeat.analysis import (
    Report,
    describing_function_table,
    limit_cycle_candidates,
    loop_transfer,
    plot_crossing_function,
    plot_describing_function,
    plot_model_against_data,
    reproduce,
    robustness_study,
    saturated_deadbeat,
)
from deadbeat.synthesis import deadbeat_gain, dt_sweep, min_time_sequence

E0 = [-30.0, -10.0, 0.0, 0.0]
#: A repr is for reading at a prompt: a few lines at most.
MAX_REPR_CHARS = 1000


def test_top_level_names_and_a_model_wherever_a_model_is_meant():
    for name in ("DiscreteModel", "load_model", "deadbeat_gain", "min_time_sequence",
                 "saturated_deadbeat", "find_onset", "SaturatingController", "Report",
                 "ModelError", "identify", "reproduce"):
        assert name in deadbeat.__all__ and callable(getattr(deadbeat, name)), name
    m = deadbeat.load_model("experiment")
    by_model, by_matrices = deadbeat.deadbeat_gain(m), deadbeat.deadbeat_gain(m.A, m.B)
    assert np.array_equal(by_model.G, by_matrices.G)
    assert np.array_equal(deadbeat.deadbeat_gain(m.to_control()).G, by_model.G)
    # the gain result itself where a gain is meant
    a = deadbeat.saturated_deadbeat(m, by_model, E0, umax=184_000)
    b = deadbeat.saturated_deadbeat(m, by_model.G, E0, umax=184_000)
    assert np.array_equal(a.states, b.states)
    with pytest.raises(deadbeat.ModelError, match="a model alone"):
        deadbeat.deadbeat_gain(m, m.B)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        deadbeat.nope  # noqa: B018


def test_reprs_are_short_and_say_the_outcome(experiment):
    m, G = experiment
    run = saturated_deadbeat(m, G, E0, umax=150_000)
    results = [run, deadbeat_gain(m), min_time_sequence(m, E0, umax=1300),
               robustness_study(m, G, E0, perturb=0.1, draws=500),
               dt_sweep("flexible-arm", [-0.0389, 1.08, 0, 0], np.linspace(0.02, 0.13, 60))]
    for r in results:
        text = repr(r)
        assert len(text) < MAX_REPR_CHARS, (type(r).__name__, len(text))
        assert text.startswith(type(r).__name__ + "(")
    text = repr(run)
    assert "outcome='limit-cycle'" in text and "period_samples=31.2116" in text
    assert "states=<array 1001x4 float64>" in text


def test_run_plot_is_labelled_in_the_models_units(experiment):
    m, G = experiment
    fig = saturated_deadbeat(m, G, E0, umax=184_000).plot()
    top, bottom = fig.axes
    assert bottom.get_ylabel() == "command (DAC counts)"
    assert bottom.get_xlabel() == "time (s)"
    labels = [t.get_text() for t in top.get_legend().get_texts()]
    assert labels == ["motor (encoder counts)", "load (encoder counts)",
                      "motor_diff (encoder counts per sample)",
                      "load_diff (encoder counts per sample)"]
    assert figure_problems(fig) == []


def test_every_figure_is_labelled_titled_and_its_legend_covers_no_data(experiment):
    m, G = experiment
    U = np.full((30, 1), 448.0)
    figures = [plot_describing_function(), plot_crossing_function(loop_transfer(m, G)),
               plot_model_against_data(m, m.simulate(np.zeros(4), U), U),
               saturated_deadbeat(m, G, E0, umax=150_000).plot(),
               min_time_sequence(m, E0, umax=1300).plot(),
               robustness_study(m, G, E0, perturb=0.05, draws=200).plot(),
               dt_sweep("flexible-arm", [-0.0389, 1.08, 0, 0], np.linspace(0.02, 0.16, 30)).plot()]
    for fig in figures:
        assert figure_problems(fig) == [], fig
    # and every figure of the paper's reproduction
    for f in reproduce(write=False).report.figures():
        assert f.problems == (), f.filename


def test_figure_problems_finds_what_is_missing():
    from deadbeat._plotting import new_figure

    fig, (ax,) = new_figure(rows=1)
    ax.plot(np.arange(10), np.arange(10), label="a")
    ax.plot(np.arange(10), np.arange(10)[::-1], label="b")
    ax.legend(loc="center")  # over the data
    found = figure_problems(fig)
    assert "axes 0: the legend lies over the plotting area" in found
    assert "no title" in found and "axes 0: no y label" in found


def test_every_describing_function_crossing_is_listed(experiment):
    m, G = experiment
    cands = limit_cycle_candidates(m, G)
    header, rows = describing_function_table(m, G, candidates=cands)
    assert len(cands) == 2 and len(rows) == 3  # two candidates and the Nyquist point
    assert [r[header.index("limit cycle possible")].split(":")[0] for r in rows] == \
        ["yes", "yes", "no"]
    assert float(rows[0][header.index("period (samples)")]) == pytest.approx(31.08, abs=0.01)


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_files_take_the_users_umask(tmp_path, mask):
    old = os.umask(mask)
    try:
        csv_like = tmp_path / "a.csv"
        with open(csv_like, "w") as fh:  # what open() gives a new file
            fh.write("x\n")
        written = write_atomic(tmp_path / "b.png", b"\x89PNG")
        r = Report("T")
        r.text("x")
        r.write(tmp_path / "rep")
    finally:
        os.umask(old)
    expected = 0o666 & ~mask
    assert csv_like.stat().st_mode & 0o777 == expected
    assert written.stat().st_mode & 0o777 == expected
    for name in ("report.md", "report.html"):
        assert (tmp_path / "rep" / name).stat().st_mode & 0o777 == expected
