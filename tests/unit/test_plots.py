"""Run and reference figures: every overlaid curve stays visible."""
import numpy as np

from orchestrator.results import plots


def _capture(monkeypatch):
    figs = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: figs.append(fig))
    return figs


def test_coinciding_curves_get_distinct_styles_and_a_difference_panel(monkeypatch):
    figs = _capture(monkeypatch)
    t = np.linspace(0, 10, 201)
    y = np.sin(t)
    plots.plot_series("unused.png", t, {"exact": y, "implicit midpoint": y + 1e-4 * np.cos(3 * t)}, "y", "title")
    fig = figs[-1]
    ax, diff = fig.axes
    lines = ax.get_lines()
    assert len(lines) == 2
    a, b = lines
    assert (a.get_color(), a.get_linestyle()) != (b.get_color(), b.get_linestyle())
    assert a.get_linewidth() > 2 * b.get_linewidth() and b.get_zorder() > a.get_zorder()   # band under a thin line
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels[0] == "exact" and "max |difference| 1.0e-04" in labels[1]
    np.testing.assert_allclose(diff.get_lines()[0].get_ydata(), 1e-4 * np.cos(3 * t))
    plots.plt.close("all")


def test_distinct_curves_share_one_axis(monkeypatch):
    figs = _capture(monkeypatch)
    t = np.linspace(0, 10, 201)
    plots.plot_series("unused.png", t, {"open loop": np.sin(t), "closed loop": 0.2 * np.sin(t)}, "y", "title")
    assert len(figs[-1].axes) == 1 and len(figs[-1].axes[0].get_lines()) == 2
    plots.plt.close("all")
