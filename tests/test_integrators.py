import casadi as ca
import numpy as np
import pytest

from contirobot_casadi.integrators import (ADAPTIVE, METHODS, REUSABLE, SECOND_ORDER,
                                          householder_inverse, multistep, split_step_functions,
                                          stability_limit_rk4, step_function)


def _scalar_rhs(lam):
    t, s, u, p = ca.SX.sym("t"), ca.SX.sym("s"), ca.SX.sym("u"), ca.SX.sym("P")
    return ca.Function("rhs", [t, s, u, p], [lam * (s - ca.cos(t)) - ca.sin(t)])


def _run(step, s0, h, n):
    ts = np.array([0.0, s0])
    for _ in range(n):
        ts = np.array(step(ts, 0.0, 0.0, h)).ravel()
    return ts


# sdirk3_id and sdirk2_id need `implicit` (below); the adaptive methods have no fixed step
# (test_drivers.py)
@pytest.mark.parametrize("method", sorted(set(METHODS) - SECOND_ORDER - ADAPTIVE))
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
    with pytest.raises(ValueError, match="'sdirk3_id' needs the loop's implicit function"):
        step_function(rhs, "sdirk3_id")


def _mechanical(linear: bool = False):
    """A 2-dof mechanical loop with a controller state, as rhs and in second-order form.

    ``M(q) a + D v + K q + k3 q^3 = tau = -kz z + sin t``, ``zdot = q_1 - 3 z``, with
    ``M(q) = [[2 + cos q_2, 0.3], [0.3, 1]]`` (constant when ``linear``).
    """
    t, s, u, p = ca.SX.sym("t"), ca.SX.sym("s", 5), ca.SX.sym("u"), ca.SX.sym("P")
    a = ca.SX.sym("a", 2)
    q, v, z = s[:2], s[2:4], s[4]
    m = ca.vertcat(ca.horzcat(2 + (0 if linear else ca.cos(q[1])), 0.3), ca.horzcat(0.3, 1.0))
    d = ca.DM([[30.0, -5.0], [-5.0, 8.0]])
    k = ca.DM([[4e3, 0.0], [0.0, 900.0]])
    force = ca.mtimes(d, v) + ca.mtimes(k, q) + (0 if linear else 50 * q ** 3)
    tau = ca.vertcat(-40 * z + ca.sin(t), ca.cos(2 * t))
    zdot = q[0] - 3 * z
    rhs = ca.Function("rhs", [t, s, u, p], [ca.vertcat(v, ca.solve(m, tau - force), zdot)])
    implicit = ca.Function("implicit", [t, s, u, p, a],
                           [ca.vertcat(ca.mtimes(m, a) + force - tau, zdot)])
    return rhs, implicit


@pytest.mark.parametrize("h", [1e-3, 2e-2])
def test_second_order_form_solves_the_same_stages(h):
    # Converged, the second-order form's stages are those of sdirk3 on the first-order rhs
    # (a different unknown, residual and Newton matrix for the same stage equations).
    rhs, implicit = _mechanical()
    ts0 = np.array([0.2, 0.3, -0.5, 2.0, -4.0, 0.1])
    first = np.array(step_function(rhs, "sdirk3", 12)(ts0, 0.0, 0.0, h)).ravel()
    second = np.array(step_function(rhs, "sdirk3_id", 12, implicit=implicit)(
        ts0, 0.0, 0.0, h)).ravel()
    assert np.allclose(first, second, rtol=1e-12, atol=1e-12), first - second


@pytest.mark.parametrize("method", sorted(SECOND_ORDER))
def test_order_of_accuracy_second_order_form(method):
    # The nonlinear mechanical loop, converged stages (12 iterations), against the same
    # method at a 16x finer step: the error falls by 2^order per halving of h.
    rhs, implicit = _mechanical()
    ts0 = np.array([0.0, 0.3, -0.5, 2.0, -4.0, 0.1])

    def run(n, t_end=0.1):
        step = step_function(rhs, method, 12, implicit=implicit)
        ts = ts0
        for _ in range(n):
            ts = np.array(step(ts, 0.0, 0.0, t_end / n)).ravel()
        return ts[1:]

    ref = run(640)
    errs = [np.abs(run(n) - ref).max() for n in (20, 40)]
    order = np.log2(errs[0] / errs[1])
    assert abs(order - METHODS[method]) < 0.35, (method, order, errs)


def test_second_order_form_one_iteration_exact_when_linear():
    # With M constant and the loop linear in (q, v, z), R(a, z) is affine and W its exact
    # derivative: one Newton iteration solves each stage.
    rhs, implicit = _mechanical(linear=True)
    ts0 = np.array([0.2, 0.3, -0.5, 2.0, -4.0, 0.1])
    for h in (1e-3, 0.05):
        one = np.array(step_function(rhs, "sdirk3_id", 1, implicit=implicit)(
            ts0, 0.0, 0.0, h)).ravel()
        ref = np.array(step_function(rhs, "sdirk3", 1)(ts0, 0.0, 0.0, h)).ravel()
        assert np.allclose(one, ref, rtol=1e-11, atol=1e-12), (h, one - ref)


# ----------------------------------------------------------------- the split step
@pytest.mark.parametrize("method", sorted(REUSABLE))
def test_split_step_with_a_fresh_matrix_is_the_step(method):
    # W^-1 from the Newton function, then the stages: the one-function step up to
    # round-off (it shares the first residual with W; the split stages evaluate it).
    rhs, implicit = _mechanical()
    newton, stages = split_step_functions(rhs, method, 1, implicit=implicit)
    step = step_function(rhs, method, 1, implicit=implicit)
    for h in (1e-3, 2e-2):
        ts = np.array([0.2, 0.3, -0.5, 2.0, -4.0, 0.1])
        for _ in range(3):
            want = np.array(step(ts, 0.0, 0.0, h)).ravel()
            ts = np.array(stages(ts, 0.0, 0.0, h, newton(ts, 0.0, 0.0, h))).ravel()
            assert np.allclose(ts, want, rtol=1e-13, atol=1e-13), (h, ts - want)


@pytest.mark.parametrize("method", sorted(REUSABLE))
def test_split_stages_with_a_stale_matrix_converge_to_the_same_steps(method):
    # Simplified Newton: on a nonlinear system a W^-1 five steps old still solves the
    # stage equations, only more slowly.  With 30 iterations both it and the one-function
    # step (fresh W every step) are converged, so they agree to round-off; with one
    # iteration the stale matrix is visibly not the fresh one (the test can fail).
    # Fails if the split stages solve other equations than the step's.
    rhs, implicit = _mechanical()
    h = 2e-2
    ts0 = np.array([0.2, 0.3, -0.5, 2.0, -4.0, 0.1])
    for iters, same in ((30, True), (1, False)):
        step = step_function(rhs, method, iters, implicit=implicit)
        newton, stages = split_step_functions(rhs, method, iters, implicit=implicit)
        w_inv = newton(ts0, 0.0, 0.0, h)
        a = b = ts0
        for _ in range(5):
            a = np.array(step(a, 0.0, 0.0, h)).ravel()
            b = np.array(stages(b, 0.0, 0.0, h, w_inv)).ravel()
        close = np.allclose(a, b, rtol=1e-12, atol=1e-12)
        assert close == same, (method, iters, a - b)
        assert a[0] == b[0] == pytest.approx(ts0[0] + 5 * h, abs=1e-15)


def test_split_step_bad_arguments():
    rhs, implicit = _mechanical()
    for method in ("rk4", "esdirk3"):
        with pytest.raises(ValueError, match="has no Newton matrix to keep"):
            split_step_functions(rhs, method, 1)
    with pytest.raises(ValueError, match="newton_iters must be an integer >= 1"):
        split_step_functions(rhs, "sdirk3", 0)
    with pytest.raises(ValueError, match="needs the loop's implicit function"):
        split_step_functions(rhs, "sdirk3_id", 1)


def _linear_rhs(h_stiff):
    # s' = A s + g(t): a coupled, non-normal, stiff linear system with time forcing.
    t, s, u, p = ca.SX.sym("t"), ca.SX.sym("s", 3), ca.SX.sym("u"), ca.SX.sym("P")
    a = ca.DM([[-h_stiff, 40.0, 0.0], [0.0, -3.0, 7.0], [1.0, 0.0, -0.5]])
    g = ca.vertcat(ca.sin(3 * t), ca.cos(t), t ** 2)
    return ca.Function("rhs", [t, s, u, p], [ca.mtimes(a, s) + g])


@pytest.mark.parametrize("method", ["sdirk3", "euler"])
def test_one_newton_iteration_solves_linear_stages_exactly(method):
    # With the exact Jacobian (constant here), simplified Newton solves each linear
    # stage equation in one iteration, so further iterations must change nothing.
    # Fails if the first residual, the Jacobian or the Newton matrix's inverse is taken
    # at a different time or state than the stage equation they serve.
    rhs = _linear_rhs(2e3)
    ts0 = np.array([0.37, 0.5, -1.0, 2.0])
    for h in (1e-3, 0.05):  # W = I - h gamma A near I, and far from it
        one = np.array(step_function(rhs, method, 1)(ts0, 0.0, 0.0, h)).ravel()
        three = np.array(step_function(rhs, method, 3)(ts0, 0.0, 0.0, h)).ravel()
        assert np.allclose(one, three, rtol=1e-12, atol=1e-12), (h, one - three)


def test_backward_euler_step_is_the_linear_solve():
    # Backward Euler on s' = A s + g(t): s1 = (I - h A)^-1 (s0 + h g(t0 + h)), solved here
    # by numpy independently of the generated Newton matrix.
    rhs = _linear_rhs(2e3)
    t0, s0, h = 0.37, np.array([0.5, -1.0, 2.0]), 0.05
    a = np.array([[-2e3, 40.0, 0.0], [0.0, -3.0, 7.0], [1.0, 0.0, -0.5]])
    t1 = t0 + h
    g = np.array([np.sin(3 * t1), np.cos(t1), t1 ** 2])
    expected = np.linalg.solve(np.eye(3) - h * a, s0 + h * g)
    got = np.array(step_function(rhs, "euler", 1)(np.r_[t0, s0], 0.0, 0.0, h)).ravel()
    assert np.allclose(got[1:], expected, rtol=1e-12, atol=1e-14)


def test_householder_inverse_matches_numpy():
    # Against LAPACK (numpy's LU with partial pivoting): dense random matrices of
    # growing condition, and a Newton-matrix pattern [[I, -c I], [A, B]] with
    # structural zeros and a negative leading entry.
    rng = np.random.default_rng(7)
    a_sym = ca.SX.sym("a", 6, 6)
    inv_dense = ca.Function("inv", [a_sym], [householder_inverse(a_sym)])
    for cond in (1.0, 1e3, 1e6):
        u, _ = np.linalg.qr(rng.normal(size=(6, 6)))
        v, _ = np.linalg.qr(rng.normal(size=(6, 6)))
        a = u @ np.diag(np.geomspace(1.0, 1.0 / cond, 6)) @ v.T
        got = np.array(inv_dense(a))
        assert np.abs(got @ a - np.eye(6)).max() < 1e-13 * cond, cond
        assert np.allclose(got, np.linalg.inv(a), rtol=0, atol=1e-12 * cond * np.abs(got).max())
    # Nearly upper triangular, positive diagonal: each column is close to +e_k, where a
    # reflection with the other sign would cancel (x0 - |x| ~ 1e-12 of x0).
    a = np.triu(rng.uniform(1.0, 2.0, size=(6, 6))) + 1e-6 * np.tril(rng.normal(size=(6, 6)), -1)
    assert np.allclose(np.array(inv_dense(a)), np.linalg.inv(a), rtol=1e-12, atol=1e-13)
    c, blk = ca.SX.sym("c"), ca.SX.sym("blk", 3, 6)
    w = ca.vertcat(ca.horzcat(ca.SX.eye(3), -c * ca.SX.eye(3)), blk)
    inv_w = ca.Function("inv_w", [c, blk], [householder_inverse(w)])
    blk_v = rng.normal(size=(3, 6))
    blk_v[0, 0] = -5.0
    w_v = np.block([[np.eye(3), -0.3 * np.eye(3)], [blk_v]])
    assert np.allclose(np.array(inv_w(0.3, blk_v)), np.linalg.inv(w_v), rtol=1e-12, atol=1e-13)
    with pytest.raises(ValueError, match="square"):
        householder_inverse(ca.SX.sym("r", 2, 3))
