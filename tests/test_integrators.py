import casadi as ca
import numpy as np
import pytest

from contirobot_casadi.integrators import METHODS, multistep, stability_limit_rk4, step_function


def _scalar_rhs(lam):
    t, s, u, p = ca.SX.sym("t"), ca.SX.sym("s"), ca.SX.sym("u"), ca.SX.sym("P")
    return ca.Function("rhs", [t, s, u, p], [lam * (s - ca.cos(t)) - ca.sin(t)])


def _run(step, s0, h, n):
    ts = np.array([0.0, s0])
    for _ in range(n):
        ts = np.array(step(ts, 0.0, 0.0, h)).ravel()
    return ts


@pytest.mark.parametrize("method", sorted(METHODS))
def test_order_of_accuracy(method):
    # s' = lam (s - cos t) - sin t has the solution s = cos t for s(0) = 1.
    step = step_function(_scalar_rhs(-2.0), method, newton_iters=1)  # linear: Newton is exact
    errs = []
    for n in (20, 40, 80):
        ts = _run(step, 1.0, 1.0 / n, n)
        errs.append(abs(ts[1] - np.cos(ts[0])))
    order = np.log2(errs[1] / errs[2])
    assert abs(order - METHODS[method]) < 0.3, (method, order, errs)


def test_stiff_decay_l_stability():
    lam = -3.6e4  # the fastest mode of the paper's compliance loop (docs/MODEL.md)
    h = 1e-2
    for method in ("sdirk3", "euler"):
        ts = _run(step_function(_scalar_rhs(lam), method, 1), 3.0, h, 20)
        assert abs(ts[1] - np.cos(ts[0])) < 1e-4  # the stiff transient is gone
    rk4 = _run(step_function(_scalar_rhs(lam), "rk4"), 3.0, h, 20)
    assert not abs(rk4[1]) < 1e3  # explicit RK4 is far past its limit
    assert stability_limit_rk4(lam) == pytest.approx(7.7e-5, rel=0.01)


def test_time_stays_on_the_grid():
    step = step_function(_scalar_rhs(-1.0), "rk4")
    ts = np.array([0.0, 1.0])
    fold = multistep(step, 50000)
    ts = np.array(fold(ts, 0.0, 0.0, 1e-3)).ravel()
    assert ts[0] == 50.0


def test_multistep_equals_repeated_steps():
    step = step_function(_scalar_rhs(-5.0), "sdirk3", 2)
    many = multistep(step, 7)
    a = np.array(many([0.0, 0.3], 0.0, 0.0, 0.01)).ravel()
    b = _run(step, 0.3, 0.01, 7)
    assert np.allclose(a, b, rtol=1e-14, atol=0)


def test_bad_arguments():
    rhs = _scalar_rhs(-1.0)
    with pytest.raises(ValueError, match="unknown integrator 'rk5'"):
        step_function(rhs, "rk5")
    with pytest.raises(ValueError, match="newton_iters must be an integer >= 1"):
        step_function(rhs, "sdirk3", 0)
    with pytest.raises(ValueError, match="n_steps must be an integer >= 1"):
        multistep(step_function(rhs), 0)
