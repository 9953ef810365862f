"""The paper's experiments: their set-up, run_experiment's overrides and errors."""
import numpy as np
import pytest

from contirobot_casadi.experiments import run_experiment, setup
from contirobot_casadi.simulation import compile_loop


def test_walls_of_experiment_a_met_and_left_at_the_right_times():
    res = run_experiment("A", "compliance")
    e, *_ = setup("A", "compliance")
    for w in e.walls:
        c = w.component
        x_e = np.array([w.position_at(t) for t in res.t])
        touching = res.f_ext[:, c] > 0
        assert np.array_equal(touching, res.x[:, c] > x_e)  # force exactly where it presses
        before = (res.t > 45) & (res.t < 50)
        after = (res.t >= 50) & (res.t < 60)
        assert touching[before].all() and not touching[after].any()  # left at 50 s
        assert touching[res.t > 90].all()  # met again by the moved wall
        first = res.t[np.argmax(touching)]
        assert 20 < first < 35


def test_gain_change_needs_no_rebuild():
    a = run_experiment("B", "impedance_force", duration=0.5)
    b = run_experiment("B", "impedance_force", duration=0.5, Dd=20.0)
    assert not np.allclose(a.x, b.x)
    assert b.meta["gains"]["Dd"] == [20.0] * 6
    e, loop, opt, _ = setup("B", "impedance_force", Dd=20.0)
    assert compile_loop(loop, opt).build.cached  # the same library serves both


@pytest.mark.parametrize("kw,msg", [
    ({"dt": 0.0}, "dt must be > 0"),
    ({"dt": -1e-3}, "dt must be > 0"),
    ({"method": "rk45"}, "unknown integrator 'rk45'"),
    ({"log_dt": 1.25e-3}, "log_dt = 0.00125 s must be a whole multiple"),
    ({"control_rate": 3000.0}, "must be a whole multiple"),
    ({"duration": -1.0}, "t_final must be > 0"),
    ({"Kq": 3.0}, "unknown override 'Kq'"),
])
def test_bad_run_arguments(kw, msg):
    with pytest.raises(ValueError, match=msg):
        run_experiment("B", "impedance_force", **kw)


def test_unknown_controller_and_experiment():
    with pytest.raises(ValueError, match="unknown controller 'pid'"):
        run_experiment("B", "pid")
    with pytest.raises(ValueError, match="unknown experiment 'C'"):
        run_experiment("C", "compliance")
