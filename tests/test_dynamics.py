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
    for q in random_configs(rng, model_n.n_sections):
        m = model_n.mass_matrix(q)
        assert_close(m, m.T, EXACT, "M - M^T")
        assert np.linalg.eigvalsh(m).min() > 0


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
    for q in random_configs(rng, model.n_sections, count=3):
        qd = rng.normal(size=model.nq)
        tau = rng.normal(size=model.nq) * 1e-3
        f = rng.normal(size=model.nx) * 0.1
        qdd = model.forward_dynamics(q, qd, tau, f)
        assert_close(model.inverse_dynamics(q, qd, qdd, f), tau, 1e-9, "ID(FD(tau))")


def test_power_balance(model2, rng):
    # d(KE + PE)/dt = qd^T (tau - D qd - J^T f): M, C, G, J and FD consistent together.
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
    d = np.diag([1e-4, 3e-5, 1e-4, 3e-5])
    power = qd @ (tau - d @ qd - model.jacobian(q).T @ f)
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
