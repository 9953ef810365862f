import dataclasses

import casadi as ca
import numpy as np
import pytest
from sampling import random_configs
from tolerances import (ENERGY_DRIFT, EXACT, FD, FD_STEP, QUADRATURE, QUADRATURE_CONVERGED,
                        assert_close)

from contirobot_casadi import RobotParams, SectionParams, build_model
from contirobot_casadi import analytic
from contirobot_casadi.model import DEFAULT_N_QUAD


def test_mass_matrix_symmetric_positive_definite(model_n, rng):
    # Positive definite in xi everywhere, the straight pose included; in (theta, phi) it is
    # singular exactly where a section is straight: turning its bending plane there (phi_i
    # up, phi_{i+1} down, every physical frame fixed) moves nothing.
    nq = model_n.nq
    for q in random_configs(rng, model_n.n_sections):
        m = model_n.mass_matrix(q)
        assert_close(m, m.T, EXACT, "M - M^T")
        xi = np.array(model_n.functions["xi_from_q"](q, np.zeros(nq), model_n.p)[0]).ravel()
        m_xi = np.array(model_n.functions["mass_matrix_xi"](xi, model_n.p))
        assert_close(m_xi, m_xi.T, EXACT, "M_xi - M_xi^T")
        assert np.linalg.eigvalsh(m_xi).min() > 0
        straight = [i for i in range(model_n.n_sections) if q[2 * i] == 0.0]
        if not straight:
            assert np.linalg.eigvalsh(m).min() > 0
        for i in straight:
            turn = np.zeros(nq)
            turn[2 * i + 1] = 1.0
            if 2 * i + 3 < nq:
                turn[2 * i + 3] = -1.0
            assert np.abs(m @ turn).max() <= EXACT * np.abs(m).max()


def test_mass_matrix_is_hessian_of_kinetic_energy(model_n, rng):
    # KE is quadratic in qd, so polarisation gives M exactly:
    # M_ij = KE(e_i + e_j) - KE(e_i) - KE(e_j) (the model builds KE from point velocities).
    nq = model_n.nq
    eye = np.eye(nq)
    for q in random_configs(rng, model_n.n_sections, count=3):
        ke = lambda v: model_n.kinetic_energy(q, v)  # noqa: E731
        hess = np.array([[ke(eye[i] + eye[j]) - ke(eye[i]) - ke(eye[j]) if i != j
                          else 2 * ke(eye[i]) for j in range(nq)] for i in range(nq)])
        assert_close(model_n.mass_matrix(q), hess, 1e-10, "M vs d2KE/dqd2")


def _dm_dq(model, q):
    out = []
    for k in range(model.nq):
        e = np.zeros(model.nq)
        e[k] = FD_STEP
        out.append((model.mass_matrix(q + e) - model.mass_matrix(q - e)) / (2 * FD_STEP))
    return np.array(out)  # [k, i, j] = dM_ij / dq_k


def test_coriolis_is_christoffel_and_mdot_minus_2c_skew(model_n, rng):
    for q in random_configs(rng, model_n.n_sections, count=3):
        qd = rng.normal(size=model_n.nq)
        dm = _dm_dq(model_n, q)
        christoffel = 0.5 * (np.einsum("kij,k->ij", dm, qd) + np.einsum("jik,k->ij", dm, qd)
                             - np.einsum("ijk,k->ij", dm, qd))
        c = model_n.coriolis_matrix(q, qd)
        # Scale: |M| |qd| / rad, the size of C where its own entries vanish (theta = 0).
        scale = max(np.abs(christoffel).max(), np.abs(model_n.mass_matrix(q)).max()
                    * np.abs(qd).max())
        assert_close(c, christoffel, FD, "C vs Christoffel sum of FD dM/dq", scale=scale)
        mdot = np.einsum("kij,k->ij", dm, qd)
        skew = mdot - 2 * c
        assert np.abs(skew + skew.T).max() <= FD * scale
        cqd = np.array(model_n.functions["coriolis"](q, qd, model_n.p)).ravel()
        assert_close(cqd, c @ qd, EXACT, "C qd vs C @ qd", scale=scale * np.abs(qd).max())


def test_gravity_is_gradient_of_potential(model_n, rng):
    for q in random_configs(rng, model_n.n_sections):
        fd = np.array([(model_n.potential_energy(q + e) - model_n.potential_energy(q - e))
                       / (2 * FD_STEP) for e in FD_STEP * np.eye(model_n.nq)])
        assert_close(model_n.gravity(q), fd, FD, "G vs dPE/dq")


@pytest.mark.parametrize("n_disks", [0, 1, 4])
def test_single_section_closed_forms(n_disks):
    sec = SectionParams(n_disks=n_disks, pitch_radius=4e-3)
    robot = RobotParams(sections=(sec,), gravity=(3.0, -2.0, -9.0))
    exact = build_model(robot, n_quad=16)  # converged to round-off
    default = build_model(robot)
    for th, ph in [(0.3, 0.0), (1.1, 0.8), (-1.5, -2.0), (2.0, 2.5)]:
        m_ref = analytic.single_section_mass_matrix(sec, th, ph)
        g_ref = analytic.single_section_gravity(sec, robot.gravity, th, ph)
        assert_close(exact.mass_matrix([th, ph]), m_ref, 1e-11, "M closed form")
        assert_close(default.mass_matrix([th, ph]), m_ref, QUADRATURE, "M default order")
        assert_close(exact.gravity([th, ph]), g_ref, EXACT, "G closed form")
    for ph in (0.0, 1.0):
        assert_close(exact.mass_matrix([0.0, ph]), analytic.straight_section_mass_matrix(sec),
                     EXACT, "M straight")


def test_lumped_tip_mass():
    # A heavy tip disk dominates: M ~ m J^T J at the tip, G ~ -m J^T g.
    sec = SectionParams(n_disks=1, disk_mass=0.5, disk_inertia=0.0, density=1e-3)
    robot = RobotParams(sections=(sec,), gravity=(0.0, 0.0, -9.81))
    model = build_model(robot)
    for q in ([0.8, 0.3], [1.5, -1.0]):
        jac = model.jacobian(q)
        assert_close(model.mass_matrix(q), 0.5 * jac.T @ jac, 1e-6, "tip-mass M")
        g_expect = -0.5 * jac.T @ np.array(robot.gravity) \
            + [sec.bending_stiffness * q[0], 0.0]
        assert_close(model.gravity(q), g_expect, 1e-6, "tip-mass G")


def test_default_quadrature_is_converged(rng):
    robot = RobotParams.paper()
    lo, hi = build_model(robot, DEFAULT_N_QUAD), build_model(robot, DEFAULT_N_QUAD + 1)
    for q in [rng.uniform(-2.0, 2.0, 4) for _ in range(8)] + [np.radians([90, 45, 40, 90])]:
        for f in ("mass_matrix", "gravity"):
            a, b = getattr(lo, f)(q), getattr(hi, f)(q)
            assert np.linalg.norm(a - b) / np.linalg.norm(b) < QUADRATURE_CONVERGED, f
    # and the order below is not (so the default is the smallest that passes)
    below = build_model(robot, DEFAULT_N_QUAD - 1)
    q = np.array([2.0, 0.5, -2.0, 1.0])
    a, b = below.mass_matrix(q), hi.mass_matrix(q)
    assert np.linalg.norm(a - b) / np.linalg.norm(b) > QUADRATURE_CONVERGED


def test_forward_and_inverse_dynamics_agree(model_n, rng):
    robot = dataclasses.replace(model_n.robot, sections=tuple(
        dataclasses.replace(s, damping_bend=1e-4, damping_plane=2e-4)
        for s in model_n.robot.sections))
    model = build_model(robot)
    # Away from the straight pose, where M(q) is invertible (it is tested there below).
    for q in random_configs(rng, model.n_sections, count=3, with_zero=False):
        qd = rng.normal(size=model.nq)
        tau = rng.normal(size=model.nq) * 1e-3
        f = rng.normal(size=model.nx) * 0.1
        qdd = model.forward_dynamics(q, qd, tau, f)
        assert_close(model.inverse_dynamics(q, qd, qdd, f), tau, 1e-9, "ID(FD(tau))")


def test_power_balance(model2, rng):
    # d(KE + PE)/dt = tau . qd - dissipation - f . J qd: M, C, G, D, J and FD consistent
    # together.  Dissipation (docs/MODEL.md): sum_i d_bend thetad_i^2 + d_plane theta_i^2 Phid_i^2.
    robot = dataclasses.replace(model2.robot, sections=tuple(
        dataclasses.replace(s, damping_bend=1e-4, damping_plane=3e-5)
        for s in model2.robot.sections))
    model = build_model(robot)
    q = np.array([0.5, 0.3, -0.7, 1.2])
    qd = np.array([0.4, -0.5, 0.3, 0.2])
    tau = np.array([1e-3, -2e-4, 5e-4, 1e-4])
    f = np.array([0.1, 0.0, -0.05, 0.02, 0.03, 0.0])
    qdd = model.forward_dynamics(q, qd, tau, f)
    energy = lambda q_, qd_: model.kinetic_energy(q_, qd_) + model.potential_energy(q_)  # noqa
    h = 1e-6
    de = (energy(q + h * qd, qd + h * qdd) - energy(q - h * qd, qd - h * qdd)) / (2 * h)
    big_phid = np.cumsum(qd[1::2])
    dissipation = sum(1e-4 * qd[2 * i] ** 2 + 3e-5 * q[2 * i] ** 2 * big_phid[i] ** 2
                      for i in range(2))
    power = qd @ (tau - model.jacobian(q).T @ f) - dissipation
    assert abs(de - power) <= 1e-6 * abs(power)


def _integrate_free(model, q0, t_end):
    x = ca.SX.sym("x", 2 * model.nq)
    q, qd = x[:model.nq], x[model.nq:]
    qdd = model.functions["forward_dynamics"](q, qd, ca.DM.zeros(model.nq),
                                              ca.DM.zeros(model.nx), model.p)
    ts = np.linspace(0, t_end, 41)
    sim = ca.integrator("free", "cvodes", {"x": x, "ode": ca.vertcat(qd, qdd)}, 0.0, ts,
                        {"abstol": 1e-13, "reltol": 1e-12, "max_num_steps": 200000})
    return np.array(sim(x0=np.concatenate([q0, np.zeros(model.nq)]))["xf"])


@pytest.mark.parametrize("n", [1, 2, 3])
def test_energy_conserved_in_free_motion(n):
    robot = RobotParams.uniform(n, gravity=(9.81, 0.0, -4.0))
    model = build_model(robot)
    q0 = np.tile([0.8, 0.4], n)
    xs = _integrate_free(model, q0, 0.2)
    e = [model.kinetic_energy(x[:model.nq], x[model.nq:]) + model.potential_energy(x[:model.nq])
         for x in xs.T]
    swing = np.ptp([model.potential_energy(x[:model.nq]) for x in xs.T])
    assert swing > 1e-5  # it really moves
    assert np.ptp(e) <= ENERGY_DRIFT * swing + 1e-15


def test_bad_dynamics_inputs(model2):
    with pytest.raises(ValueError, match=r"tau must have shape \(4,\)"):
        model2.forward_dynamics(np.zeros(4), np.zeros(4), np.zeros(3))
    with pytest.raises(ValueError, match=r"f_ext must have shape \(6,\)"):
        model2.forward_dynamics(np.zeros(4), np.zeros(4), np.zeros(4), np.zeros(4))
    with pytest.raises(ValueError, match=r"qd\[0\] is not finite"):
        model2.coriolis_matrix(np.zeros(4), [np.inf, 0, 0, 0])
    with pytest.raises(ValueError, match="n_quad"):
        build_model(RobotParams.paper(), n_quad=1)
    with pytest.raises(ValueError, match="robot must be a RobotParams"):
        build_model("paper")


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_composite_and_pointwise_formulations_agree(n, rng):
    # M, C qd and G have two implementations: point by point, and through the moments
    # of the distal points (used from COMPOSITE_FROM sections on).  Both, at every n.
    from contirobot_casadi import dynamics as dyn
    from contirobot_casadi.parameters import SymbolicParams, n_params

    robot = RobotParams.uniform(n, gravity=(3.0, -9.81, 1.0))
    q, qd = ca.SX.sym("q", 2 * n), ca.SX.sym("qd", 2 * n)
    p = ca.SX.sym("p", n_params(n))
    pv = SymbolicParams(p, n)
    lumped = dyn.lumped_inertia(q, pv, dyn.ArcSamples.build(robot.disks, DEFAULT_N_QUAD))
    # (q stands for xi here: both formulations take the regular coordinates)
    pairs = {"M": (dyn.mass_matrix_composite(q, lumped), dyn.mass_matrix_pointwise(q, lumped)),
             "Cqd": (dyn.coriolis_vector_composite(q, qd, lumped),
                     dyn.coriolis_vector_pointwise(q, qd, lumped)),
             "G": (dyn.gravity_vector_composite(q, pv, lumped),
                   dyn.gravity_vector_pointwise(q, pv, lumped))}
    m_fun = ca.Function("m", [q, p], [pairs["M"][1]])
    for name, (a, b) in pairs.items():
        f = ca.Function("f", [q, qd, p], [a, b])
        for qv in random_configs(rng, n, count=3):
            qdv = rng.normal(size=2 * n)
            ra, rb = (np.array(r) for r in f(qv, qdv, robot.to_vector()))
            # C qd vanishes at the straight pose: scale it by |M| |qd|^2 there.
            scale = max(np.abs(rb).max(), np.abs(np.array(m_fun(qv, robot.to_vector()))).max()
                        * np.abs(qdv).max() ** 2) if name == "Cqd" else None
            assert_close(ra, rb, EXACT, name, scale=scale)


# ------------------------------------------------------------------ rotary inertia
def _disk_only_robot(n, **kw):
    """Sections whose only inertia is one disk's rotation at the section end."""
    sec = SectionParams(length=0.05, n_disks=1, disk_mass=0.0, disk_inertia=1e-3, density=1e-9,
                        **kw)
    return RobotParams(sections=(sec,) * n, gravity=(0.0, 0.0, 0.0))


def test_issue_closed_form_two_end_disks():
    # Issue 9: in one bending plane the disks turn by theta_1 and theta_1 + theta_2, so
    # KE = I_D/2 (thd_1^2 + (thd_1 + thd_2)^2): the theta block of M / I_D is [[2, 1], [1, 1]].
    model = build_model(_disk_only_robot(2))
    q = [0.3, 0.0, 0.2, 0.0]
    m = model.mass_matrix(q) / 1e-3
    assert_close(m[np.ix_([0, 2], [0, 2])], [[2.0, 1.0], [1.0, 1.0]], 1e-9, "theta block")
    assert abs(model.kinetic_energy(q, [1.0, 0.0, 0.0, 0.0]) - 1e-3) <= 1e-12


@pytest.mark.parametrize("polar", [None, 1.2e-3])
def test_end_disk_chain_closed_form(polar, rng):
    # A disk at the end of every section of a three-section chain, bent in different
    # planes and moved in every phi: analytic.end_disk_chain_mass_matrix composes the
    # hand-derived single-section angular velocity thetad n + Phid (e_z - t).
    model = build_model(_disk_only_robot(3, disk_polar_inertia=polar))
    i_p = 2e-3 if polar is None else polar
    for _ in range(4):
        q = rng.uniform(-1.5, 1.5, 6)
        expect = analytic.end_disk_chain_mass_matrix(q, 1e-3, i_p)
        # the backbones' 1e-9 density and sliding are ~1e-15 of it
        assert_close(model.mass_matrix(q), expect, 1e-9, "end-disk chain M")
        qd = rng.normal(size=6)
        assert abs(model.kinetic_energy(q, qd)
                   - analytic.end_disk_chain_energy(q, qd, 1e-3, i_p)) \
            <= 1e-9 * analytic.end_disk_chain_energy(q, qd, 1e-3, i_p)


def _xi_state(model, q, qd):
    xi, xid = model.functions["xi_from_q"](q, qd, model.p)
    return np.array(xi).ravel(), np.array(xid).ravel()


def test_regular_and_paper_kinetic_energies_agree(model_n, rng):
    # KE_xi (lumped points and the per-section closed form of the rotation) against KE(q)
    # (point velocities and omega = vee(Rdot R^T) of every body): two derivations.  And
    # M_xi against d^2 KE(q) / d qd^2 mapped by A = dxi/dq where A is invertible.
    nq = model_n.nq
    eye = np.eye(nq)
    for q in random_configs(rng, model_n.n_sections, count=4):
        qd = rng.normal(size=nq)
        xi, xid = _xi_state(model_n, q, qd)
        ke_xi = float(model_n.functions["kinetic_energy_xi"](xi, xid, model_n.p))
        assert abs(ke_xi - model_n.kinetic_energy(q, qd)) <= EXACT * ke_xi
        if np.all(np.abs(q[0::2]) > 1e-3):
            ke = lambda v: model_n.kinetic_energy(q, v)  # noqa: E731
            hess = np.array([[ke(eye[i] + eye[j]) - ke(eye[i]) - ke(eye[j]) if i != j
                              else 2 * ke(eye[i]) for j in range(nq)] for i in range(nq)])
            a_inv = np.linalg.inv(np.array(model_n.functions["xi_jacobian"](q, model_n.p)))
            m_xi = np.array(model_n.functions["mass_matrix_xi"](xi, model_n.p))
            assert_close(m_xi, a_inv.T @ hess @ a_inv, 1e-9, "M_xi vs A^-T d2KE/dqd2 A^-1")


def _energy_euler_lagrange(model, potential=True):
    """``el(xi, xid, a, p) = d/dt dT/dxid - dT/dxi + dV/dxi`` along ``(xid, a)``, by automatic
    differentiation of the model's scalar energies ``T_xi`` and ``V_xi`` (without the
    ``dV/dxi`` term if not ``potential``)."""
    f, nq = model.functions, model.nq
    xi, xid, acc = (ca.SX.sym(k, nq) for k in ("xi", "xid", "a"))
    ps = ca.SX.sym("p", model.np)
    ke = f["kinetic_energy_xi"](xi, xid, ps)
    mom = ca.gradient(ke, xid)
    lagrange = ca.jtimes(mom, xid, acc) + ca.jtimes(mom, xi, xid) - ca.gradient(ke, xi)
    if potential:
        lagrange += ca.gradient(f["potential_energy_xi"](xi, ps), xi)
    return ca.Function("el", [xi, xid, acc, ps], [lagrange])


def test_inverse_dynamics_is_the_euler_lagrange_operator_of_the_energies(model_n, rng):
    # inverse_dynamics_xi never forms M (dynamics.euler_lagrange: point forces through one
    # backward pass).  Against d/dt dT/dxid - dT/dxi + dV/dxi + J^T f by automatic
    # differentiation of the scalar energies T_xi and V_xi (T_xi is checked against the
    # absolute-angular-velocity KE(q) above), without damping; at random states and at
    # the straight pose.  Then with damping: against M_xi a + bias_xi, which is what
    # forward_dynamics_xi inverts.
    f, nq, nx, p = model_n.functions, model_n.nq, model_n.nx, model_n.p
    el = _energy_euler_lagrange(model_n)
    robot = model_n.robot
    undamped = dataclasses.replace(robot, sections=tuple(
        dataclasses.replace(s, damping_bend=0.0, damping_plane=0.0) for s in robot.sections))
    p0 = undamped.to_vector()
    for q in random_configs(rng, model_n.n_sections, count=3):
        x, _ = _xi_state(model_n, q, np.zeros(nq))
        v, a, fe = rng.normal(size=nq), rng.normal(size=nq), rng.normal(size=nx) * 0.1
        jt_f = np.array(f["jacobian_xi"](x, p0)).T @ fe
        tau = np.array(f["inverse_dynamics_xi"](x, v, a, fe, p0)).ravel()
        expect = np.array(el(x, v, a, p0)).ravel() + jt_f
        assert_close(tau, expect, EXACT, "ID_xi vs Euler-Lagrange of T_xi, V_xi")
    damped = dataclasses.replace(robot, sections=tuple(
        dataclasses.replace(s, damping_bend=1e-4, damping_plane=2e-4) for s in robot.sections))
    p1 = damped.to_vector()
    for q in random_configs(rng, model_n.n_sections, count=3):
        x, _ = _xi_state(model_n, q, np.zeros(nq))
        v, a, fe = rng.normal(size=nq), rng.normal(size=nq), rng.normal(size=nx) * 0.1
        m_a = np.array(f["mass_matrix_xi"](x, p1)) @ a
        expect = m_a + np.array(f["bias_xi"](x, v, fe, p1)).ravel()
        tau = np.array(f["inverse_dynamics_xi"](x, v, a, fe, p1)).ravel()
        assert_close(tau, expect, EXACT, "ID_xi vs M_xi a + bias_xi")
        acc_fd = np.array(f["forward_dynamics_xi"](x, v, tau, fe, p1)).ravel()
        assert_close(acc_fd, a, 1e-9, "FD_xi(ID_xi(a)) vs a")


def test_euler_lagrange_and_dissipative_parts_of_the_inverse_dynamics(model_n, rng):
    # inverse_dynamics_xi = euler_lagrange_xi + dissipative_xi.  euler_lagrange_xi (what a
    # computed-torque law needs) against the Euler-Lagrange equations of the scalar
    # energies T_xi, V_xi by automatic differentiation, with the robot damped (it has no
    # damping term, so the damping must not show); dissipative_xi against the gradient of
    # the Rayleigh function 1/2 sum (d_bend thetad^2 + d_plane (theta Phid)^2) written here
    # in xi (thetad = e_r . xid, theta Phid = e_t . xid) plus J^T f.  Random states, a
    # section exactly straight and the straight pose.
    f, nq, nx, n = model_n.functions, model_n.nq, model_n.nx, model_n.n_sections
    el = _energy_euler_lagrange(model_n)
    d_bend, d_plane = 3e-4, 1e-4
    damped = dataclasses.replace(model_n.robot, sections=tuple(
        dataclasses.replace(s, damping_bend=d_bend, damping_plane=d_plane)
        for s in model_n.robot.sections))
    p1 = damped.to_vector()
    assert f["euler_lagrange_xi"].name_in() == ["xi", "xid", "xidd", "p"]
    for q in random_configs(rng, n, count=3):
        x, _ = _xi_state(model_n, q, np.zeros(nq))
        v, a, fe = rng.normal(size=nq), rng.normal(size=nq), rng.normal(size=nx) * 0.1
        tau_el = np.array(f["euler_lagrange_xi"](x, v, a, p1)).ravel()
        assert_close(tau_el, np.array(el(x, v, a, p1)).ravel(), EXACT,
                     "EL_xi vs Euler-Lagrange of T_xi, V_xi")
        rayleigh = np.zeros(nq)
        for i in range(n):
            xy, vi = x[2 * i:2 * i + 2], v[2 * i:2 * i + 2]
            theta = np.hypot(*xy)
            if theta == 0.0:  # no bending plane: the mean of the two rates
                rayleigh[2 * i:2 * i + 2] = 0.5 * (d_bend + d_plane) * vi
                continue
            e_r = xy / theta
            e_t = np.array([-e_r[1], e_r[0]])
            rayleigh[2 * i:2 * i + 2] = d_bend * e_r * (e_r @ vi) + d_plane * e_t * (e_t @ vi)
        jt_f = np.array(f["jacobian_xi"](x, p1)).T @ fe
        diss = np.array(f["dissipative_xi"](x, v, fe, p1)).ravel()
        assert_close(diss, rayleigh + jt_f, EXACT, "dissipative_xi vs dR/dxid + J^T f")
        tau = np.array(f["inverse_dynamics_xi"](x, v, a, fe, p1)).ravel()
        assert_close(tau, tau_el + diss, EXACT, "ID_xi = EL_xi + dissipative_xi")


def test_inertial_operator_is_the_kinetic_energys_euler_lagrange_operator(model_n, rng):
    # inertial_xi = M xidd + C xid without forming M (what remains of the plant's inverse
    # dynamics where a compliance law's G cancels): against d/dt dT/dxid - dT/dxi by
    # automatic differentiation of T_xi, with the default gravity and with gravity along
    # another axis (neither, nor the backbones' elasticity, may show), at random states,
    # sections exactly straight and the straight pose.
    f, nq = model_n.functions, model_n.nq
    el_kin = _energy_euler_lagrange(model_n, potential=False)
    robot = model_n.robot
    other = dataclasses.replace(robot, gravity=(2.0, -9.0, 3.0))
    assert f["inertial_xi"].name_in() == ["xi", "xid", "xidd", "p"]
    for p in (model_n.p, other.to_vector()):
        for q in random_configs(rng, model_n.n_sections, count=3):
            x, _ = _xi_state(model_n, q, np.zeros(nq))
            v, a = rng.normal(size=nq), rng.normal(size=nq)
            got = np.array(f["inertial_xi"](x, v, a, p)).ravel()
            assert_close(got, np.array(el_kin(x, v, a, p)).ravel(), EXACT,
                         f"inertial_xi vs Euler-Lagrange of T_xi at q = {q}")


def test_regular_coriolis_gravity(model_n, rng):
    # In xi, at random states and exactly at the straight pose: C_xi is the Christoffel
    # matrix of finite-difference dM_xi/dxi, C_xi xid its product, G_xi = dV_xi/dxi, and
    # V_xi(xi(q)) = V(q) (which is built from the paper's kinematics).
    f = model_n.functions
    nq, p = model_n.nq, model_n.p
    mxi = lambda x: np.array(f["mass_matrix_xi"](x, p))  # noqa: E731
    for q in random_configs(rng, model_n.n_sections, count=3):
        xi, _ = _xi_state(model_n, q, np.zeros(nq))
        xid = rng.normal(size=nq)
        dm = np.array([(mxi(xi + e) - mxi(xi - e)) / (2 * FD_STEP)
                       for e in FD_STEP * np.eye(nq)])
        christoffel = 0.5 * (np.einsum("kij,k->ij", dm, xid) + np.einsum("jik,k->ij", dm, xid)
                             - np.einsum("ijk,k->ij", dm, xid))
        c = np.array(f["coriolis_matrix_xi"](xi, xid, p))
        scale = max(np.abs(christoffel).max(), np.abs(mxi(xi)).max() * np.abs(xid).max())
        assert_close(c, christoffel, FD, "C_xi vs Christoffel", scale=scale)
        cqd = np.array(f["coriolis_xi"](xi, xid, p)).ravel()
        assert_close(cqd, c @ xid, EXACT, "C_xi xid", scale=scale * np.abs(xid).max())
        v = lambda x: float(f["potential_energy_xi"](x, p))  # noqa: E731
        grad = np.array([(v(xi + e) - v(xi - e)) / (2 * FD_STEP) for e in FD_STEP * np.eye(nq)])
        assert_close(np.array(f["gravity_xi"](xi, p)).ravel(), grad, FD, "G_xi vs dV/dxi")
        assert abs(v(xi) - model_n.potential_energy(q)) <= EXACT * max(abs(v(xi)), 1e-12)


def test_regular_dynamics_smooth_at_straight_pose(model2):
    # Every xi function at xi = 0 is the mean of its values at +-h along each axis, to
    # O(h^2): no kink, no NaN where the series branches take over.
    f, p = model2.functions, model2.p
    h = 1e-5
    xi0 = np.array([0.0, 0.0, 0.3, -0.2])
    xid = np.array([0.3, -0.2, 0.5, 0.1])
    tau = np.array([1e-3, -2e-3, 5e-4, 1e-4])
    funcs = {"M": lambda x: f["mass_matrix_xi"](x, p),
             "Cqd": lambda x: f["coriolis_xi"](x, xid, p),
             "C": lambda x: f["coriolis_matrix_xi"](x, xid, p),
             "G": lambda x: f["gravity_xi"](x, p), "J": lambda x: f["jacobian_xi"](x, p),
             "FD": lambda x: f["forward_dynamics_xi"](x, xid, tau, np.zeros(6), p)}
    for base in (xi0, np.zeros(4)):
        for k in range(4):
            e = np.zeros(4)
            e[k] = h
            for name, fn in funcs.items():
                mid, lo, hi = (np.array(fn(x)) for x in (base, base - e, base + e))
                assert_close(mid, 0.5 * (lo + hi), 1e-8, f"{name} at {base}, axis {k}")


def test_paper_forward_dynamics_at_straight_pose(model2, rng):
    # docs/MODEL.md: at theta_i = 0 the (theta, phi) forward dynamics ignores the torque
    # on the undefined bending plane, sets phidd_i = 0 and returns the theta -> 0 limit of
    # thetadd_i (at fixed Phi_i).  Compare with theta_i = +-1e-7 and a zero plane torque.
    qd = np.array([0.3, 0.4, -0.2, 0.7])
    f = rng.normal(size=6) * 0.05
    for i in (0, 1):
        q = np.array([0.4, 0.3, -0.6, 0.8])
        q[2 * i] = 0.0
        tau = np.array([2e-3, 1e-3, -1e-3, 4e-4])
        qdd = model2.forward_dynamics(q, qd, tau, f)
        assert np.all(np.isfinite(qdd)) and qdd[2 * i + 1] == 0.0
        # tau_phi_j = sum_{i>=j} tau_Phi_i: adding 1 to tau_phi_0..i changes tau_Phi_i
        # alone, which does no work at the straight pose
        tau_plane = tau.copy()
        tau_plane[1:2 * i + 2:2] += 1.0
        assert_close(model2.forward_dynamics(q, qd, tau_plane, f), qdd, EXACT, "plane torque")
        no_plane = tau.copy()  # tau_Phi_i = 0, the other tau_Phi kept
        no_plane[1:2 * i + 2:2] -= tau[2 * i + 1] - (tau[2 * i + 3] if i == 0 else 0.0)
        # The limit: the difference to theta_i = eps shrinks like eps (it is the stiff
        # elastic term, ~1e5 rad/s^2 per rad, so compare rates of convergence).
        others = [k for k in range(4) if k not in (2 * i + 1, 2 * i + 3)]
        for sign in (1.0, -1.0):
            errs = []
            for eps in (1e-6, 1e-7):
                q_eps = q.copy()
                q_eps[2 * i] = sign * eps
                errs.append(np.abs(model2.forward_dynamics(q_eps, qd, no_plane, f)[others]
                                   - qdd[others]).max())
            assert errs[1] <= 0.12 * errs[0] + 1e-12 * np.abs(qdd).max()
            assert errs[1] <= 1e-3 * np.abs(qdd).max()


def _integrate_free_xi(model, xi0, xid0, t_end):
    x = ca.SX.sym("x", 2 * model.nq)
    xi, xid = x[:model.nq], x[model.nq:]
    xidd = model.functions["forward_dynamics_xi"](xi, xid, ca.DM.zeros(model.nq),
                                                  ca.DM.zeros(model.nx), model.p)
    ts = np.linspace(0, t_end, 41)
    sim = ca.integrator("free", "cvodes", {"x": x, "ode": ca.vertcat(xid, xidd)}, 0.0, ts,
                        {"abstol": 1e-13, "reltol": 1e-12, "max_num_steps": 200000})
    return np.array(sim(x0=np.concatenate([xi0, xid0]))["xf"])


def test_energy_conserved_through_the_straight_pose():
    # Started exactly straight with an out-of-plane rate, the robot swings through the
    # straight pose in xi: the total energy is conserved there too.
    robot = RobotParams.uniform(2, gravity=(9.81, 0.0, -4.0))
    model = build_model(robot)
    xs = _integrate_free_xi(model, np.zeros(4), np.array([3.0, -2.0, 0.0, 4.0]), 0.2)
    f = model.functions
    e = [float(f["kinetic_energy_xi"](x[:4], x[4:], model.p)
               + f["potential_energy_xi"](x[:4], model.p)) for x in xs.T]
    swing = np.ptp([float(f["potential_energy_xi"](x[:4], model.p)) for x in xs.T])
    assert swing > 1e-5
    assert np.ptp(e) <= ENERGY_DRIFT * swing + 1e-15


def test_disk_polar_inertia_parameter():
    # A runtime parameter: p grows by one entry per section; default 2 I_D; validated.
    sec = SectionParams(disk_inertia=4e-8)
    assert sec.polar_inertia == 8e-8
    robot = RobotParams(sections=(sec, SectionParams(disk_polar_inertia=3e-8)))
    p = robot.to_vector()
    names = robot.param_names()
    assert p[names.index("sections[0].disk_polar_inertia")] == 8e-8
    assert p[names.index("sections[1].disk_polar_inertia")] == 3e-8
    assert robot.with_vector(p) == robot
    with pytest.raises(ValueError, match="disk_polar_inertia .* must be <= 2 disk_inertia"):
        SectionParams(disk_inertia=1e-8, disk_polar_inertia=3e-8)
    with pytest.raises(ValueError, match="disk_polar_inertia must be >= 0"):
        SectionParams(disk_polar_inertia=-1e-9)
    # It changes M through p alone (no rebuild): only the phi entries of a bent section.
    model = build_model(RobotParams.uniform(1))
    q = [0.7, 0.2]
    p2 = model.p.copy()
    p2[model.robot.param_names().index("sections[0].disk_polar_inertia")] = 0.0
    dm = np.array(model.functions["mass_matrix"](q, p2)) - model.mass_matrix(q)
    u = 0.7 * np.arange(1, 6) / 5
    assert_close(dm, np.diag([0.0, -1e-7 * np.sum((1 - np.cos(u)) ** 2)]), 1e-9, "dM/dI_p",
                 scale=1e-7)


def test_rotary_sum_slopes_against_automatic_differentiation():
    # The 13 per-section sums of the rotational energy have their t2-slopes written out by
    # the product rule (what rotational_terms uses); here CasADi differentiates the same
    # sums built on the factors' own expressions, below and above the series threshold.
    from contirobot_casadi import dynamics as dyn
    from contirobot_casadi import kinematics as kin
    from contirobot_casadi.parameters import SymbolicParams

    robot = RobotParams.paper()
    pv = SymbolicParams(ca.DM(robot.to_vector()), robot.n_sections)
    samples = dyn.ArcSamples.build(robot.disks, DEFAULT_N_QUAD)
    t2 = ca.SX.sym("t2")

    def rates(sig):
        return [ca.jacobian(v, t2) for v in kin.even_factors(t2, sig)[:3]]

    for i in range(robot.n_sections):
        sums, slopes = dyn._rotary_sums(pv, samples, i, t2, None, rates)
        auto = ca.jacobian(ca.vertcat(*sums), t2)
        fn = ca.Function("f", [t2], [ca.vertcat(*slopes), auto])
        for theta in [0.0, 0.02, 0.29, 0.31, 1.0, 2.5, 6.0]:
            mine, ref = (np.array(v).ravel() for v in fn(theta * theta))
            assert_close(mine, ref, EXACT, f"section {i} slopes at theta = {theta}")
