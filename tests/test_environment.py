import casadi as ca
import numpy as np
import pytest

from contirobot_casadi.environment import Environment, Wall


def test_force_symbolic_matches_numeric():
    env = Environment((Wall(0, (0.01, 0.02), (5.0,), stiffness=2e3),
                       Wall(3, (0.03,), stiffness=1e4, unilateral=False)))
    x, t = ca.SX.sym("x", 6), ca.SX.sym("t")
    f = ca.Function("f", [x, t], [env.force(x, t, ca.DM(env.param_vector()))])
    rng = np.random.default_rng(0)
    for tt in (0.0, 4.999, 5.0, 7.0):
        for _ in range(5):
            xv = rng.uniform(0.0, 0.04, 6)
            assert np.allclose(np.array(f(xv, tt)).ravel(), env.force_numeric(xv, tt), rtol=1e-15)


def test_unilateral_pushes_only_and_switches():
    w = Wall(3, (0.03, 0.05), (50.0,), stiffness=1e4)
    env = Environment((w,))
    x = np.zeros(6)
    x[3] = 0.031
    assert np.isclose(env.force_numeric(x, 10.0)[3], 10.0)  # 1 mm in: 10 N
    assert env.force_numeric(x, 50.0)[3] == 0.0  # the wall has moved to 0.05 m
    x[3] = 0.02
    assert env.force_numeric(x, 10.0)[3] == 0.0
    assert w.position_at(49.999) == 0.03 and w.position_at(50.0) == 0.05


@pytest.mark.parametrize("kw,msg", [
    ({"component": -1, "positions": (0.0,)}, "component must be an integer >= 0"),
    ({"component": 0, "positions": ()}, "positions is empty"),
    ({"component": 0, "positions": (0.0, 1.0)}, "switch_times must have"),
    ({"component": 0, "positions": (0, 1, 2), "switch_times": (2.0, 1.0)}, "increasing"),
    ({"component": 0, "positions": (0.0,), "stiffness": 0.0}, "stiffness must be > 0"),
    ({"component": 0, "positions": (float("nan"),)}, r"positions\[0\] must be finite"),
])
def test_wall_validation(kw, msg):
    with pytest.raises(ValueError, match=msg):
        Wall(**kw)


def test_environment_validation():
    with pytest.raises(ValueError, match="two walls on one component"):
        Environment((Wall(3, (0.0,)), Wall(3, (0.1,))))
    with pytest.raises(ValueError, match="wall on component 6, but the task space has 6"):
        Environment((Wall(6, (0.0,)),)).check(6)
    with pytest.raises(ValueError, match="no wall on component 2"):
        Environment((Wall(3, (0.0,)),)).wall_on(2)
