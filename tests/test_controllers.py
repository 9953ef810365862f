"""Each controller against what its theory predicts."""
import numpy as np
import pytest
from tolerances import assert_close

from contirobot_casadi.analytic import compliance_steady_state
from contirobot_casadi.controllers import (Admittance, Compliance, Impedance, ImpedanceForce,
                                           PositionControl)
from contirobot_casadi.environment import Environment, Wall
from contirobot_casadi.experiments import default_model, run_experiment
from contirobot_casadi.simulation import (Reference, SimOptions, build_loop, compile_loop,
                                          simulate)


def _run(controller, env, ref, q0, t_final, options=SimOptions(dt=2e-3, log_dt=0.05)):
    loop = build_loop(default_model(), controller, env, ref)
    return simulate(compile_loop(loop, options), t_final, loop.initial_state(q0))


def test_compliance_rest_against_a_wall_matches_eqs_13_14():
    # Build a set-point whose equilibrium is exact: at q_ss the desired point sits
    # F/k_p behind the tip along x and the wall F/k_e in front of it, so that
    # k_p (x_d - x) = F_e componentwise; then the paper's x_ss and F_ss (eqs. 13-14) must hold.
    model = default_model()
    q_ss = np.radians([25.0, 30.0, 35.0, 20.0])
    x_ss = model.fk(q_ss)
    k_p, k_e, force, c = 40.0, 1e4, 0.2, 3
    offset = np.zeros(6)
    offset[c] = force / k_p
    x_e = x_ss[c] - force / k_e
    env = Environment((Wall(c, (x_e,), stiffness=k_e),))
    ref = Reference(q_start=q_ss, offset=offset)
    res = _run(Compliance(Kp=k_p, Kv=20.0), env, ref, q_ss + [0.02, -0.02, 0.01, 0.02], 15.0)
    x_pred, f_pred = compliance_steady_state(k_p, k_e, x_ss[c] + offset[c], x_e)
    assert abs(res.qd[-1]).max() < 1e-6  # at rest
    assert res.x[-1, c] == pytest.approx(x_pred, abs=1e-9)
    assert res.f_ext[-1, c] == pytest.approx(f_pred, rel=1e-5)
    assert_close(res.x[-1], x_ss, 1e-6, "x at rest")


def test_impedance_tracks_in_free_motion():
    target = np.radians([30.0, 20.0, 40.0, -30.0])
    res = _run(Impedance(Kd=50.0, Dd=150.0, Md=10.0), Environment(),
               Reference(q_start=target), np.radians([10.0, 0.0, 20.0, 0.0]), 30.0)
    x_d = default_model().fk(target)
    err = np.linalg.norm(res.x - x_d, axis=1)
    assert err[0] > 1e-2 and err[-1] < 1e-5  # from 3 cm away to the target
    # In free motion the task error obeys the target impedance M_d e'' + D_d e' + K_d e = 0:
    # its slow pole, (-D_d + sqrt(D_d^2 - 4 M_d K_d)) / (2 M_d), sets the late decay rate.
    slow = (-150.0 + np.sqrt(150.0 ** 2 - 4 * 10.0 * 50.0)) / (2 * 10.0)
    i20, i30 = np.searchsorted(res.t, 20.0), np.searchsorted(res.t, 30.0)
    rate = np.log(err[i30] / err[i20]) / (res.t[i30] - res.t[i20])
    assert rate == pytest.approx(slow, rel=0.02)
    assert np.all(res.f_ext == 0)


def test_position_control_tracks_in_free_motion():
    target = np.radians([40.0, 10.0, 30.0, 60.0])
    res = _run(PositionControl(Kp=100.0, Kv=20.0), Environment(), Reference(q_start=target),
               np.radians([20.0, 0.0, 20.0, 0.0]), 5.0)
    assert np.linalg.norm(res.x[-1] - default_model().fk(target)) < 1e-8


def test_explicit_impedance_force_settles_on_the_desired_force():
    res = run_experiment("B", "impedance_force")
    assert res.f_ext[-1, 3] == pytest.approx(0.5, rel=0.02)  # in the 2 % band, no integrator
    assert res.metrics["settling_time_s"] < 2.0


@pytest.mark.slow
def test_admittance_has_no_steady_state_error():
    res = run_experiment("B", "admittance", duration=150.0, log_dt=0.1)
    assert res.f_ext[-1, 3] == pytest.approx(0.5, abs=1e-4)
    assert res.z[-1, 0] > 0  # the integral carries the force


def test_admittance_composes_any_inner_controller():
    adm = Admittance(inner=PositionControl(Kp=100.0, Kv=20.0))
    assert "inner.Kp" in adm.gains(6) and adm.n_states == 2
    res = run_experiment("B", adm, duration=3.0)
    assert res.metrics["first_contact_s"] is not None and res.f_ext[-1, 3] > 0.1
    with pytest.raises(ValueError, match="stateless"):
        Admittance(inner=Admittance())


@pytest.mark.parametrize("ctrl,msg", [
    (Compliance(Kp=[1.0, 2.0]), "gain Kp must be a scalar, a vector of 6"),
    (Compliance(Kv=-1.0), "gain Kv must be finite and >= 0"),
    (Impedance(Md=0.0), "gain Md must be > 0"),
    (Impedance(Kd=np.ones((6, 6))), "diagonal 6x6"),
    (ImpedanceForce(force=float("nan")), "force must be a finite number"),
    (Admittance(k_ai=-1.0), "Admittance.k_ai must be >= 0, got -1.0"),
    (Admittance(k_ap=-0.5), "Admittance.k_ap must be >= 0"),
    (Impedance(pinv_damping=-1e-6), "Impedance.pinv_damping must be >= 0"),
])
def test_bad_gains(ctrl, msg):
    with pytest.raises(ValueError, match=msg):
        ctrl.gains(6)


def test_force_controller_needs_a_wall_on_its_component():
    with pytest.raises(ValueError, match="needs a wall on component 3"):
        build_loop(default_model(), ImpedanceForce(), Environment((Wall(0, (0.01,)),)),
                   Reference(q_start=np.zeros(4)))
    with pytest.raises(ValueError, match="component = 7, but the task space has 6"):
        build_loop(default_model(), ImpedanceForce(component=7), Environment(),
                   Reference(q_start=np.zeros(4)))


def _law(model, controller, form, coordinates="regular"):
    """The controller's tau as a Function of (q, qd, f_ext, x_ref, wall k_e, x_e, gains, w,
    z), its ControlContext in ``form``; ``w`` is the deferred symbol (the inverse dynamics,
    or G), ``z`` the controller's state."""
    import casadi as ca

    from contirobot_casadi.controllers import ControlContext

    nq, nx = model.nq, model.nx
    q, qd, f, x_ref = (ca.SX.sym(k, m) for k, m in
                       (("q", nq), ("qd", nq), ("f", nx), ("x_ref", nx)))
    k_e, x_e = ca.SX.sym("k_e"), ca.SX.sym("x_e")
    gains = controller.gains(nx)
    g = {k: ca.SX.sym(k, v.size) for k, v in gains.items()}
    comp = getattr(controller, "component", None)
    z = ca.SX.sym("z", controller.n_states)
    ctx = ControlContext(model=model, t=ca.SX.sym("t"), q=q, qd=qd, z=z,
                         p=ca.SX(model.p), f_ext=f, x_d=x_ref, coordinates=coordinates,
                         walls=[] if comp is None else [(comp, k_e, x_e, True)],
                         inverse_dynamics_form=form)
    tau, _ = controller.law(ctx, g, x_ref)
    if form == "deferred":
        assert len(ctx.deferred) == 1
        w = ctx.deferred[0][1]
    else:
        assert ctx.deferred == []
        w = ca.SX.sym("w", nq)
    fun = ca.Function("tau", [q, qd, f, x_ref, k_e, x_e, *g.values(), w, z], [tau])

    def call(xi, xid, f_ext, ref, ke, xe, w_value=np.zeros(nq),  # noqa: B008 - read only
             z_value=np.zeros(controller.n_states)):  # noqa: B008
        return np.array(fun(xi, xid, f_ext, ref, ke, xe, *gains.values(), w_value,
                            z_value)).ravel()
    call.deferred = [k for k, _, _ in ctx.deferred]
    return call


def _impedance_tau(model, controller, xi, xid, f, x_ref, k_e, x_e):
    """Paper eqs. 15-17 in xi with numpy: a, gamma = J^+ (a - Jdot xid) by damped least
    squares, tau = M gamma + C xid + G + J^T f (no J^T f for position control)."""
    fn, p, nx = model.functions, model.p, model.nx
    g = controller.gains(nx)
    x = np.array(fn["fk_xi"](xi, p)).ravel()
    jac = np.array(fn["jacobian_xi"](xi, p))
    jdot_qd = np.array(fn["jacobian_dot_xi"](xi, xid, p)) @ xid
    if isinstance(controller, PositionControl):
        a, jt_f = g["Kp"] * (x_ref - x) - g["Kv"] * (jac @ xid), 0.0
    else:
        ref = x_ref.copy()
        if isinstance(controller, ImpedanceForce):
            c, k_d = controller.component, g["Kd"][controller.component]
            ref[c] = x_e + g["force"][0] / (k_d * k_e / (k_d + k_e))
        a = (-g["Dd"] * (jac @ xid) + g["Kd"] * (ref - x) - f) / g["Md"]
        jt_f = jac.T @ f
    lam = g["pinv_damping"][0]
    gamma = np.linalg.solve(jac.T @ jac + lam ** 2 * np.eye(model.nq), jac.T @ (a - jdot_qd))
    return (np.array(fn["mass_matrix_xi"](xi, p)) @ gamma
            + np.array(fn["coriolis_xi"](xi, xid, p)).ravel()
            + np.array(fn["gravity_xi"](xi, p)).ravel() + jt_f)


@pytest.mark.parametrize("controller", [Impedance(), ImpedanceForce(),
                                        PositionControl(Kp=100.0, Kv=20.0)],
                         ids=["impedance", "impedance_force", "position"])
def test_inverse_dynamics_laws_in_every_form(controller):
    # The computed-torque laws' M gamma + C xid + G written without M (euler_lagrange_xi)
    # and with it give the tau of the paper's equations evaluated with numpy from M, C xid,
    # G, J, Jdot; the deferred form is a symbol w with tau = w + J^T f.  Random bent moving
    # pressing states, and near and at the straight pose.
    model = default_model()
    nq, nx = model.nq, model.nx
    forms = {k: _law(model, controller, k) for k in ("euler_lagrange", "mass_matrix",
                                                     "deferred")}
    rng = np.random.default_rng(11)
    poses = [rng.uniform(-1.2, 1.2, nq) for _ in range(4)] + [np.full(nq, 1e-7), np.zeros(nq)]
    for xi in poses:
        xid, f = rng.normal(size=nq), rng.normal(size=nx) * 0.2
        x_ref = model.fk(rng.uniform(-0.5, 0.5, nq))
        k_e, x_e = 1e3, 0.01
        expect = _impedance_tau(model, controller, xi, xid, f, x_ref, k_e, x_e)
        for form in ("euler_lagrange", "mass_matrix"):
            assert_close(forms[form](xi, xid, f, x_ref, k_e, x_e), expect, 1e-10,
                         f"{form} tau vs numpy at xi = {xi}")
        w = rng.normal(size=nq)
        jt_f = 0.0 if isinstance(controller, PositionControl) else \
            np.array(model.functions["jacobian_xi"](xi, model.p)).T @ f
        assert_close(forms["deferred"](xi, xid, f, x_ref, k_e, x_e, w), w + jt_f, 1e-12,
                     "deferred tau = w + rest")


def _compliance_tau(model, controller, xi, xid, f, x_ref, z):
    """Paper eqs. 12 and 18 in xi with numpy: ``(tau, J^T F)``, ``tau = J^T F + G`` with
    ``F = K_p (x_r - x) - K_v J xid``; for admittance ``x_r`` is the reference moved by the
    force PID along its component, and the gains are the inner compliance's."""
    fn, p, nx = model.functions, model.p, model.nx
    g = controller.gains(nx)
    ref = x_ref.copy()
    if isinstance(controller, Admittance):
        c = controller.component
        e = g["force"][0] - f[c]
        de = (e - z[1]) / g["filter_time"][0]
        ref[c] += g["k_ap"][0] * e + g["k_ai"][0] * z[0] + g["k_ad"][0] * de
        g = controller.inner.gains(nx)
    x = np.array(fn["fk_xi"](xi, p)).ravel()
    jac = np.array(fn["jacobian_xi"](xi, p))
    jt_force = jac.T @ (g["Kp"] * (ref - x) - g["Kv"] * (jac @ xid))
    return jt_force + np.array(fn["gravity_xi"](xi, p)).ravel(), jt_force


@pytest.mark.parametrize("controller", [Compliance(), Admittance()],
                         ids=["compliance", "admittance"])
def test_compliance_laws_in_every_form(controller):
    # tau = J^T F + G (admittance: its inner compliance law) against the paper's equations
    # with numpy in every form; in the deferred form G is one symbol g, tau = g + J^T F.
    # Random bent moving pressing states, and near and at the straight pose.
    model = default_model()
    nq, nx = model.nq, model.nx
    forms = {k: _law(model, controller, k) for k in ("euler_lagrange", "mass_matrix",
                                                     "deferred")}
    assert forms["deferred"].deferred == ["gravity"]
    rng = np.random.default_rng(12)
    poses = [rng.uniform(-1.2, 1.2, nq) for _ in range(4)] + [np.full(nq, 1e-7), np.zeros(nq)]
    for xi in poses:
        xid, f = rng.normal(size=nq), rng.normal(size=nx) * 0.2
        z = rng.normal(size=controller.n_states) * 0.1
        x_ref = model.fk(rng.uniform(-0.5, 0.5, nq))
        tau, rest = _compliance_tau(model, controller, xi, xid, f, x_ref, z)
        for form in ("euler_lagrange", "mass_matrix"):
            assert_close(forms[form](xi, xid, f, x_ref, 1e3, 0.01, z_value=z), tau, 1e-10,
                         f"{form} tau vs numpy at xi = {xi}")
        w = rng.normal(size=nq)
        assert_close(forms["deferred"](xi, xid, f, x_ref, 1e3, 0.01, w, z), w + rest, 1e-10,
                     "deferred tau = g + J^T F")


def test_inverse_dynamics_in_the_paper_coordinates_forms_m():
    # In (theta, phi) there is no Euler-Lagrange function: M a + C qd + G of the paper's
    # functions, whichever form is asked for (nothing deferred); an unknown form is an
    # error.
    import casadi as ca

    from contirobot_casadi.controllers import ControlContext

    model = default_model()
    q, qd, a = (ca.SX.sym(k, model.nq) for k in ("q", "qd", "a"))
    ctx = ControlContext(model=model, t=ca.SX.sym("t"), q=q, qd=qd, z=ca.SX.sym("z", 0),
                         p=ca.SX(model.p), f_ext=ca.SX.zeros(model.nx), walls=[],
                         x_d=ca.SX.zeros(model.nx), inverse_dynamics_form="euler_lagrange")
    fun = ca.Function("id", [q, qd, a], [ctx.inverse_dynamics(a)])
    assert ctx.used_inverse_dynamics
    rng = np.random.default_rng(2)
    qv, qdv, av = rng.uniform(0.2, 1.0, 4), rng.normal(size=4), rng.normal(size=4)
    expect = model.inverse_dynamics(qv, qdv, av)  # no damping on the default robot
    assert_close(np.array(fun(qv, qdv, av)).ravel(), expect, 1e-12, "paper ID")
    # "deferred" defers nothing there: the inverse dynamics and G are the model's.
    ctx_d = ControlContext(model=model, t=ctx.t, q=q, qd=qd, z=ctx.z, p=ctx.p,
                           f_ext=ctx.f_ext, walls=[], x_d=ctx.x_d,
                           inverse_dynamics_form="deferred")
    fun_d = ca.Function("id", [q, qd, a], [ctx_d.inverse_dynamics(a), ctx_d.G])
    tau_d, g_d = (np.array(v).ravel() for v in fun_d(qv, qdv, av))
    assert ctx_d.deferred == []
    assert_close(tau_d, expect, 1e-12, "paper ID, deferred form")
    assert_close(g_d, model.gravity(qv), 1e-12, "paper G, deferred form")
    with pytest.raises(ValueError, match="inverse_dynamics_form"):
        ControlContext(model=model, t=ctx.t, q=q, qd=qd, z=ctx.z, p=ctx.p, f_ext=ctx.f_ext,
                       walls=[], x_d=ctx.x_d, inverse_dynamics_form="rnea")
