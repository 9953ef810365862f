"""The symbolic closed loop: integration in the regular coordinates, conversions at its edges,
and runs of every controller from the straight pose."""
import math

import numpy as np
import pytest
from tolerances import EXACT, assert_close

from contirobot_casadi.experiments import run_experiment, setup


@pytest.fixture(scope="module")
def loop_b():
    return setup("B", "admittance")[1]


def test_initial_state_is_regular(loop_b):
    # s0 = [xi0; xid0; z0]: xi_i = theta_i (cos Phi_i, sin Phi_i), xid = A qd0.
    q0 = np.array([0.3, 0.4, 0.5, -0.2])
    qd0 = np.array([0.1, -0.2, 0.3, 0.4])
    s0 = loop_b.initial_state(q0, qd0)
    big_phi = np.cumsum(q0[1::2])
    assert_close(s0[:4], [0.3 * math.cos(0.4), 0.3 * math.sin(0.4),
                          0.5 * math.cos(0.2), 0.5 * math.sin(0.2)], EXACT, "xi0")
    # xid by hand: thetad e_r + theta Phid e_t
    big_phid = np.cumsum(qd0[1::2])
    xid = np.ravel([[qd0[2 * i] * math.cos(big_phi[i])
                     - q0[2 * i] * big_phid[i] * math.sin(big_phi[i]),
                     qd0[2 * i] * math.sin(big_phi[i])
                     + q0[2 * i] * big_phid[i] * math.cos(big_phi[i])] for i in range(2)])
    assert_close(s0[4:8], xid, EXACT, "xid0")
    assert np.array_equal(s0[8:], loop_b.controller.initial_state())
    back, _ = loop_b.to_paper(s0[None, :])
    assert_close(back[0, :4], q0, EXACT, "q back")
    assert_close(back[0, 4:8], qd0, 1e-12, "qd back")


def test_to_paper_is_continuous_through_straight(loop_b):
    # One section swings through straight in a fixed plane (the line at 0.7 rad) while the
    # other stays straight: it starts bent toward 0.7 - pi with theta > 0, then theta
    # changes sign, phi stays put, nothing jumps.
    t = np.linspace(-1.0, 1.0, 21)  # t = 0 is exactly straight
    nz = loop_b.controller.n_states
    s = np.zeros((t.size, 8 + nz))
    s[:, 0], s[:, 1] = 0.3 * t * math.cos(0.7), 0.3 * t * math.sin(0.7)
    s[:, 4], s[:, 5] = 0.3 * math.cos(0.7), 0.3 * math.sin(0.7)
    tau_xi = np.array([1e-3, 2e-3, -1e-3, 5e-4])
    y = np.zeros((t.size, 3 * 6 + 4))
    y[:, 18:] = tau_xi
    q, y2 = loop_b.to_paper(s, y)
    assert q[0, 0] > 0 and q[-1, 0] < 0  # theta >= 0 on the first row, then continuous
    assert_close(q[:, 0], -0.3 * t, EXACT, "theta_1")
    assert_close(q[:, 1], np.full(t.size, 0.7 - math.pi), EXACT, "phi_1")
    assert_close(q[:, 4], np.full(t.size, -0.3), EXACT, "thetad_1")
    assert np.abs(q[:, 2:4]).max() < 1e-15 and np.abs(q[:, 5]).max() < 1e-14
    assert np.all(np.abs(q[:, 6:8]) < 1e-15)  # the straight section 2 turns with section 1
    # tau_q = A(q)^T tau_xi, A = dxi/dq from the model at each q
    f = loop_b.model.functions
    for k in (0, 10, 20):
        a = np.array(f["xi_jacobian"](q[k, :4], loop_b.model.p))
        assert_close(y2[k, 18:], a.T @ tau_xi, EXACT, f"tau row {k}")


@pytest.mark.slow
@pytest.mark.parametrize("experiment,controller", [
    ("A", "compliance"), ("A", "impedance"), ("B", "impedance_force"), ("B", "admittance")])
def test_every_controller_starts_at_the_straight_pose(experiment, controller):
    # Issue 9: from exactly straight the (theta, phi) model was singular (experiment A's
    # compliance diverged at t = 0).  In xi the run is finite, and its tip path is the
    # one from theta = 1e-6 to 1e-6 m.
    straight = run_experiment(experiment, controller, q0=(0.0, 0.0, 0.0, 0.0), duration=1.5)
    near = run_experiment(experiment, controller, q0=(1e-6, 0.0, 1e-6, 0.0), duration=1.5)
    for res in (straight, near):
        assert np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.q))
        assert np.all(np.isfinite(res.tau))
    assert np.ptp(straight.x[:, 3]) > 1e-3  # it really moves
    assert np.abs(straight.x[:, 3:] - near.x[:, 3:]).max() <= 1e-6
    assert np.array_equal(straight.q[0], np.zeros(4))


def test_tendon_actuation_adds_bounds_to_p_and_tensions_to_the_outputs(loop_b):
    # The allocation's bounds are the last 2 nt entries of P (runtime, no rebuild); the
    # outputs gain f (nt) and tau_c; the plant's held input is f.
    from contirobot_casadi.allocation import TensionAllocation
    from contirobot_casadi.embedded import param_layout
    from contirobot_casadi.loop import build_loop

    alloc = TensionAllocation(f_min=-2.0, f_max=(1.0, 2.0, 3.0, 4.0, 5.0, 6.0))
    lt = build_loop(loop_b.model, loop_b.controller, loop_b.environment, loop_b.reference,
                    alloc)
    assert lt.actuation == "tendons" and loop_b.actuation == "torque"
    p0, p1 = loop_b.param_vector(), lt.param_vector()
    assert np.array_equal(p1[:p0.size], p0)
    assert p1[p0.size:].tolist() == [-2.0] * 6 + [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    assert param_layout(lt)[-2][0] == "tensions.f_min" and param_layout(lt)[-1][2] == 6
    assert lt.structure_digest() != loop_b.structure_digest()
    f = lt.functions
    assert f["plant"].size1_in(2) == 6 and f["control"].name_out(0) == "f"
    assert lt.n_outputs == 3 * 6 + 4 + 6 + 4
    assert sum(f["outputs"].size1_out(i) for i in range(f["outputs"].n_out())) == lt.n_outputs
    # the bounds bind at run time: at a pose where the controller pulls hard, the applied
    # tau is B clip(f), and a wider f_max gives the command back
    s = lt.initial_state([0.5, 0.3, 0.8, -0.2])
    out = [np.array(o).ravel() for o in f["outputs"](0.0, s, p1)]
    tau, tens, tau_c = out[3], out[4], out[5]
    assert np.all(tens <= p1[-6:] + 1e-12) and np.all(tens >= -2.0 - 1e-12)
    wide = p1.copy()
    wide[-12:] = np.concatenate([np.full(6, -np.inf), np.full(6, np.inf)])
    out_w = [np.array(o).ravel() for o in f["outputs"](0.0, s, wide)]
    assert_close(out_w[3], out_w[5], EXACT, "unbounded rods realise the command")
    assert_close(out_w[5], tau_c, EXACT, "the command does not depend on the bounds")


@pytest.mark.parametrize("experiment,controller", [
    ("A", "compliance"), ("A", "impedance"), ("B", "impedance_force"), ("B", "admittance")])
def test_implicit_residual_vanishes_at_the_forward_dynamics(experiment, controller):
    # The loop's second-order residual r(a) = M a + bias - tau (in whichever form
    # build_loop found shorter) is zero at the right-hand side's acceleration M^-1 (tau -
    # bias), at a bent, moving, pressing state; and r is affine in a with slope M.
    _, loop, _, run = setup(experiment, controller)
    f, nq = loop.functions, loop.model.nq
    rng = np.random.default_rng(3)
    s = loop.initial_state(rng.uniform(-0.6, 0.6, nq), rng.normal(size=nq) * 0.5)
    s[2 * nq:] = rng.normal(size=s.size - 2 * nq) * 1e-2
    prm, t = run["params"], 3.0
    sdot = np.array(f["rhs"](t, s, 0.0, prm)).ravel()
    r = np.array(f["implicit"](t, s, 0.0, prm, sdot[nq:2 * nq])).ravel()
    r0 = np.array(f["implicit"](t, s, 0.0, prm, np.zeros(nq))).ravel()
    assert_close(r[:nq], np.zeros(nq), EXACT, "r(M^-1 (tau - bias))", scale=np.abs(r0[:nq]).max())
    if s.size > 2 * nq:  # the controller's rows are its zdot
        assert_close(r[nq:], sdot[2 * nq:], EXACT, "controller rows: zdot")
    m = np.array(loop.model.functions["mass_matrix_xi"](s[:nq], prm[:loop.model.np]))
    e = np.eye(nq)[1]
    r1 = np.array(f["implicit"](t, s, 0.0, prm, e)).ravel()
    assert_close(r1[:nq] - r0[:nq], m @ e, EXACT, "dr/da = M")


@pytest.mark.parametrize("experiment,controller,tendons", [
    ("A", "impedance", False), ("B", "impedance_force", False), ("B", "impedance_force", True)])
def test_computed_torque_loops_equal_their_mass_matrix_form(experiment, controller, tendons,
                                                            monkeypatch):
    # build_loop writes a computed-torque law's M gamma + C xid + G without M, and with
    # torque actuation cancels C xid + G against the plant's in rhs and implicit.  Every
    # loop function against the loop built with the law's M gamma + C_qd + G as written
    # in the paper (ControlContext.inverse_dynamics replaced, the loop cache emptied), at
    # random bent, moving states, near straight and straight; none is longer.
    from contirobot_casadi import loop as loop_mod
    from contirobot_casadi.allocation import TensionAllocation
    from contirobot_casadi.controllers import ControlContext

    _, base, _, run = setup(experiment, controller)
    alloc = TensionAllocation(f_min=0.0, f_max=3.0) if tendons else None
    new = loop_mod.build_loop(base.model, base.controller, base.environment, base.reference,
                              alloc)
    monkeypatch.setattr(loop_mod, "_LOOPS", {})
    monkeypatch.setattr(ControlContext, "inverse_dynamics",
                        lambda ctx, a: ctx.M @ a + ctx.C_qd + ctx.G)
    ref = loop_mod.build_loop(base.model, base.controller, base.environment, base.reference,
                              alloc)
    prm, nq = new.param_vector(), new.model.nq
    prm[:run["params"].size] = run["params"]
    rng = np.random.default_rng(8)
    poses = [rng.uniform(-0.8, 0.8, nq) for _ in range(5)] + [np.full(nq, 1e-6), np.zeros(nq)]
    for name in ("rhs", "implicit", "control", "outputs"):
        f_new, f_ref = new.functions[name], ref.functions[name]
        assert f_new.n_instructions() <= f_ref.n_instructions(), name
        for q in poses:
            s = new.initial_state(q, rng.normal(size=nq))
            t = rng.uniform(0.0, 6.0)
            args = {"t": t, "s": s, "u": 0.0, "P": prm, "a": rng.normal(size=nq) * 10}
            call = [args[f_new.name_in(i)] for i in range(f_new.n_in())]
            got = np.concatenate([np.array(o).ravel() for o in f_new.call(call)])
            want = np.concatenate([np.array(o).ravel() for o in f_ref.call(call)])
            assert_close(got, want, 1e-10, f"{name} at q = {q}")
    if not tendons:  # C xid + G cancel: rhs and implicit lose a third of their length
        for name in ("rhs", "implicit"):
            assert new.functions[name].n_instructions() < \
                0.8 * ref.functions[name].n_instructions(), name
