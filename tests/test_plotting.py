"""Figures carry units on every axis."""
import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402

from contirobot_casadi.environment import Wall  # noqa: E402
from contirobot_casadi.experiments import experiment, run_experiment  # noqa: E402
from contirobot_casadi.plotting import component_label, plot_comparison, plot_robot  # noqa: E402


def test_comparison_and_robot_figures_have_units(model2):
    exp = experiment("B")
    res = {"impedance_force": run_experiment("B", "impedance_force", duration=0.5)}
    for what, unit in (("position", "[mm]"), ("force", "[N]")):
        fig = plot_comparison(res, exp, what)
        for ax in fig.axes:
            assert unit in ax.get_ylabel()
        assert fig.axes[-1].get_xlabel() == "time [s]"
    fig = plot_robot(model2, [np.radians([30, 0, 40, 90])], walls=[Wall(3, (0.03,))],
                     labels=["q"])
    ax = fig.axes[0]
    assert ax.get_xlabel() == "x [mm]" and ax.get_zlabel() == "z [mm]"
    assert component_label(3) == "x_2" and component_label(2) == "z_1"
