"""Figures carry units on every axis, and show what the paper's reader looks for."""
import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from contirobot_casadi.environment import Wall  # noqa: E402
from contirobot_casadi.experiments import experiment, run_experiment  # noqa: E402
from contirobot_casadi.plotting import component_label, plot_comparison, plot_robot  # noqa: E402
from contirobot_casadi.report import overview_figure  # noqa: E402


@pytest.fixture(scope="module")
def runs_b():
    return {c: run_experiment("B", c, duration=2.0) for c in ("impedance_force", "admittance")}


def test_comparison_and_robot_figures_have_units(model2, runs_b):
    exp = experiment("B")
    for what, unit in (("position", "[mm]"), ("force", "[N]")):
        fig = plot_comparison(runs_b, exp, what)
        for ax in fig.axes:
            assert unit in ax.get_ylabel()
        assert fig.axes[-1].get_xlabel() == "time [s]"
        # the title speaks the axes' units: the wall at 0.0301 m is "30.1 mm"
        assert "30.1 mm" in fig.axes[0].get_title() and "0.0301" not in fig.axes[0].get_title()
    fig = plot_robot(model2, [np.radians([30, 0, 40, 90])], walls=[Wall(3, (0.03,))],
                     labels=["q"])
    ax = fig.axes[0]
    assert ax.get_xlabel() == "x [mm]" and ax.get_zlabel() == "z [mm]"
    assert component_label(3) == "x_2" and component_label(2) == "z_1"


def test_force_figure_of_b_zooms_on_the_target(runs_b):
    """A panel whose force range is a few per cent of F_d around it: overshoot and band visible."""
    exp = experiment("B")
    fig = plot_comparison(runs_b, exp, "force")
    fd = exp.force_target
    zooms = [ax for ax in fig.axes if np.ptp(ax.get_ylim()) < 0.25 * fd]
    assert len(zooms) == 1
    lo, hi = zooms[0].get_ylim()
    assert lo < 0.98 * fd and hi > 1.02 * fd  # the whole 2 % band is inside
    peak = runs_b["impedance_force"].f_ext[:, exp.force_component].max()
    assert fd < peak < hi  # the overshoot is drawn inside the panel, not clipped
    labels = zooms[0].get_legend_handles_labels()[1]
    assert any("2 % band" in lab for lab in labels)
    assert any(lab.startswith("impedance_force settles at") for lab in labels)


def _lines(fig, label):
    return [ln for ax in fig.axes for ln in ax.get_lines() if ln.get_label() == label]


def test_curves_that_coincide_stay_distinguishable():
    """A's compliance and impedance nearly coincide: different style, impedance drawn over it."""
    res = {c: run_experiment("A", c, duration=1.0) for c in ("compliance", "impedance")}
    fig = plot_comparison(res, experiment("A"), "position")
    for c_line, i_line in zip(_lines(fig, "compliance"), _lines(fig, "impedance")):
        assert (c_line.get_linestyle(), c_line.get_linewidth()) != \
            (i_line.get_linestyle(), i_line.get_linewidth())
        assert c_line.get_linewidth() > i_line.get_linewidth()  # the narrower one on top
        assert i_line.get_zorder() > c_line.get_zorder()


def test_one_spelling_of_each_controller_in_every_figure(runs_b):
    res_a = {c: run_experiment("A", c, duration=1.0) for c in ("compliance", "impedance")}
    figs = [overview_figure({"A": res_a, "B": runs_b}),
            plot_comparison(runs_b, experiment("B"), "force")]
    labels = {lab for fig in figs for ax in fig.axes for lab in ax.get_legend_handles_labels()[1]}
    assert {"impedance_force", "admittance", "compliance", "impedance"} <= labels
    assert not any("impedance force" in lab for lab in labels)


def test_robot_view_walls_differ_and_x_ticks_do_not_crowd(model2):
    exp = experiment("A")
    fig = plot_robot(model2, [np.radians([20, 45, 40, 20])],
                     walls=[(w, 10.0) for w in exp.walls], labels=["q"])
    ax = fig.axes[0]
    colors = [tuple(np.round(c.get_facecolor().ravel()[:3], 3)) for c in ax.collections
              if c.__class__.__name__ == "Poly3DCollection"]
    assert len(colors) == 2 and colors[0] != colors[1]
    legend = [t.get_text() for leg in fig.legends for t in leg.get_texts()]
    assert any(t.startswith("wall on x_1") for t in legend)
    assert any(t.startswith("wall on x_2") for t in legend)
    fig.canvas.draw()
    lo, hi = ax.get_xlim()
    ticks = [t for t in ax.get_xticks() if lo <= t <= hi]
    # at most one tick per 8 mm of a narrow axis: labels like "-5" and "10" do not touch
    assert len(ticks) <= max(2, (hi - lo) / 8 + 1)
