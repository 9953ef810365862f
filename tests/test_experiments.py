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


def test_wall_override_reaches_the_simulation():
    """The sensed force is k_e max(0, x - x_e) with the overridden wall (from the logged x)."""
    res = run_experiment("B", "impedance_force", duration=2.0,
                         **{"wall.stiffness": 3e3, "wall.position": 0.0300})
    f_expected = 3e3 * np.maximum(res.x[:, 3] - 0.0300, 0.0)
    assert res.f_ext[:, 3].max() > 0.1  # it touched the wall
    np.testing.assert_allclose(res.f_ext[:, 3], f_expected, rtol=1e-12, atol=1e-15)
    e, *_ = setup("B", "impedance_force", **{"wall.stiffness": 3e3, "wall.position": 0.0300})
    assert e.walls[0].stiffness == 3e3 and e.walls[0].positions == (0.03,)


def test_robot_override_equals_a_model_of_that_robot():
    """``sections[1].disk_mass`` through p equals a model whose own robot has that mass."""
    import dataclasses

    from contirobot_casadi.experiments import default_model

    base = default_model()
    secs = list(base.robot.sections)
    secs[1] = dataclasses.replace(secs[1], disk_mass=6e-3)
    other = dataclasses.replace(base, robot=dataclasses.replace(base.robot, sections=tuple(secs)))
    a = run_experiment("B", "compliance", duration=0.5, **{"sections[1].disk_mass": 6e-3})
    b = run_experiment("B", "compliance", duration=0.5, model=other)
    c = run_experiment("B", "compliance", duration=0.5)
    np.testing.assert_array_equal(a.x, b.x)
    assert np.abs(a.x - c.x).max() > 1e-6  # the heavier tip moves differently


@pytest.mark.parametrize("kw,msg", [
    ({"inner": 1}, "'inner' must be a Controller"),
    ({"inner.dt": 1e-4}, "'dt' is a setting of the run, not a gain"),
    ({"inner.Kz": 1.0}, "the inner Compliance has no gain 'Kz'"),
    ({"wall.stiff": 1.0}, "a wall has no field 'stiff'"),
    ({"wall.stiffness": -1.0}, "Wall.stiffness must be > 0"),
    ({"walls[2].stiffness": 1.0}, "experiment B has 1 wall"),
    ({"wall.position": (0.03, 0.04)}, "must be one number"),
    ({"sections[1].youngs_modulus": -1.0}, "youngs_modulus must be >= 0"),
    ({"sections[5].length": 0.1}, "unknown override 'sections\\[5\\].length'"),
    ({"sections[1].n_disks": 3}, "the number of disks is structure"),
    ({"k_ai": "abc"}, "overrides \\['k_ai'\\] of Admittance"),
    ({"control_rate": "fast"}, "option control_rate = 'fast'"),
    ({"newton_iters": 2.5}, "option newton_iters = 2.5: expected an integer"),
])
def test_bad_overrides_name_the_input(kw, msg):
    with pytest.raises(ValueError, match=msg):
        setup("B", "admittance", **kw)


def test_a_has_two_walls():
    with pytest.raises(ValueError, match="experiment A has 2 walls"):
        setup("A", "compliance", **{"wall.position": 0.01})
    e, *_ = setup("A", "compliance", **{"wall.stiffness": 1e5, "walls[1].positions": (0.1, 0.2)})
    assert [w.stiffness for w in e.walls] == [1e5, 1e5] and e.walls[1].positions == (0.1, 0.2)


def test_each_experiment_call_owns_its_dicts_and_follows_the_robot():
    import dataclasses

    from contirobot_casadi.experiments import default_model, experiment
    from contirobot_casadi.parameters import RobotParams

    a = experiment("A")
    a.controllers["compliance"] = None
    a.paper["compliance"]["note"] = "changed"
    b = experiment("A")
    assert b.controllers["compliance"] is not None and b.paper["compliance"]["note"] != "changed"
    # A's walls are placed with the robot's kinematics: another robot, other walls (the
    # model's own fk at the paper's angles), and the paper's robot's walls again after it
    base = default_model()
    secs = list(RobotParams.paper().sections)
    secs[1] = dataclasses.replace(secs[1], length=secs[1].length * 1.1)
    other = dataclasses.replace(base, robot=RobotParams(sections=tuple(secs),
                                                        gravity=RobotParams.paper().gravity))
    x1 = other.fk([np.radians(23), np.radians(45), np.radians(40), np.radians(23)])
    assert experiment("A", other).walls[1].positions[0] == float(x1[3])
    assert experiment("A", other).walls[1].positions[0] != b.walls[1].positions[0]
    assert experiment("A").walls == b.walls


def test_bad_gains_are_refused_on_every_run():
    for _ in range(2):  # (gains are memoised: a failure must not be)
        with pytest.raises(ValueError, match="Kp"):
            setup("A", "compliance", Kp=-1.0)


def test_setup_memo_hands_out_fresh_mutables_and_keys_every_value():
    # A memoised set-up is what an unmemoised one builds, for every override value; what a
    # caller may change (the experiment's dicts, run, its params) is its own each call.
    import dataclasses

    from contirobot_casadi.experiments import _setup
    from contirobot_casadi.model import build_model
    from contirobot_casadi.parameters import RobotParams

    def same(a, b):
        ea, la, oa, ra = a
        eb, lb, ob, rb = b
        assert ea == eb and oa == ob and la.controller == lb.controller
        assert la.environment == lb.environment and la.reference == lb.reference
        assert ra.keys() == rb.keys() and np.array_equal(ra["params"], rb["params"])

    kw = dict(integrator="esdirk3", rtol=1e-3, outputs="task")
    a, b = setup("B", "impedance_force", **kw), setup("B", "impedance_force", **kw)
    same(a, b)
    same(a, _setup("B", "impedance_force", **kw))
    assert a[0].controllers is not b[0].controllers and a[3] is not b[3]
    a[3]["params"][:] = 0.0  # a caller's change does not reach the next call
    a[0].controllers.clear()
    same(setup("B", "impedance_force", **kw), _setup("B", "impedance_force", **kw))
    for over in ({"Dd": 40.0}, {"Dd": 41.0}, {"wall.stiffness": 5e3}, {"gravity[2]": -9.0},
                 {"q0": (0.1, 0.0, 0.2, 0.0)}, {"q0": [0.1, 0.0, 0.2, 0.0]},
                 {"force": np.float64(0.4)}, {"atol": 1e-6}):
        same(setup("B", "impedance_force", **kw, **over),
             _setup("B", "impedance_force", **kw, **over))
    stiff = setup("B", "impedance_force", **{"wall.stiffness": 5e3})
    assert stiff[0].walls[0].stiffness == 5e3
    assert setup("B", "impedance_force")[0].walls[0].stiffness == 1e4
    # another model (another object, another robot): its own set-up
    other = build_model(dataclasses.replace(RobotParams.paper(), gravity=(0.0, 0.0, -1.0)))
    assert not np.array_equal(setup("B", "admittance", model=other)[3]["params"],
                              setup("B", "admittance")[3]["params"])
    for _ in range(2):  # refused every time
        with pytest.raises(ValueError, match="unknown override"):
            setup("B", "impedance_force", nonsense=1.0)
