"""The rig reports' figures in the house style: labels with units, a title, no legend over data."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from deadbeat._plotting import figure_problems
from deadbeat.hardware._demo import _plot_greybox_fit
from deadbeat.hardware._session import _plot_fit
from deadbeat.models import load_model


def _test_run_log(path, model, samples=60):
    """A rig-format log of ``model``'s positions under a +-448 pulse."""
    u = np.where(np.arange(samples) < 6, 448.0, -448.0 * (np.arange(samples) < 12))
    X = model.simulate(np.zeros(model.n), u[:-1].reshape(-1, 1))
    lines = ["# deadbeat-log/1", "# dt: 0.005", '# inputs: ["dac"]',
             '# positions: ["motor", "load"]', "motor,load,dac"]
    lines += [f"{float(x[0])!r},{float(x[1])!r},{float(v)!r}" for x, v in zip(X, u, strict=True)]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_session_fit_plot_is_labelled_with_units(tmp_path):
    m = load_model("experiment")
    B = m.B.copy()
    B[2:] = B[:2]  # differences of positions exactly, so that the log holds the model's states
    m = m.replace(B=B)
    fig = _plot_fit(_test_run_log(tmp_path / "run.csv", m), m)
    assert figure_problems(fig) == []
    assert fig.axes[0].get_ylabel() == "motor (encoder counts)"
    assert fig.axes[-1].get_xlabel() == "sample k"
    # the model's free run from the log's second sample reproduces its own data
    data, model_line = fig.axes[1].lines[:2]
    np.testing.assert_allclose(model_line.get_ydata(), data.get_ydata(), atol=1e-6)


def test_demo_fit_plot_is_labelled_with_units():
    m = load_model("experiment")
    runs = [(np.cumsum(np.ones((40, 2)), axis=0), np.cumsum(np.ones((40, 2)), axis=0) + 0.1)
            for _ in range(2)]
    gb = SimpleNamespace(outputs=("motor", "load"), free_runs=runs, model=m)
    fig = _plot_greybox_fit(gb)
    assert figure_problems(fig) == []
    assert [ax.get_ylabel() for ax in fig.axes] == ["motor (encoder counts)",
                                                    "load (encoder counts)"]
    legend = fig.axes[0].get_legend()
    assert [t.get_text() for t in legend.get_texts()] == ["data", "grey-box model"]  # once
