"""The symbolic closed loop: integration in the regular coordinates, conversions at its edges,
and runs of every controller from the straight pose."""
import dataclasses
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
    new.functions["rhs"]  # built at first use: now, before the patch
    monkeypatch.setattr(loop_mod, "_LOOPS", {})
    monkeypatch.setattr(ControlContext, "inverse_dynamics",
                        lambda ctx, a: ctx.M @ a + ctx.C_qd + ctx.G)
    ref = loop_mod.build_loop(base.model, base.controller, base.environment, base.reference,
                              alloc)
    ref.functions["rhs"]  # and this one with it
    _assert_loops_equal(new, ref, run["params"], np.random.default_rng(8))
    if not tendons:  # C xid + G cancel: rhs and implicit lose a third of their length
        for name in ("rhs", "implicit"):
            assert new.functions[name].n_instructions() < \
                0.8 * ref.functions[name].n_instructions(), name


def _assert_loops_equal(new, ref, params, rng, rtol=1e-10):
    """Every function of loop ``new`` equals ``ref``'s to ``rtol`` relative at random bent,
    moving states (the controller's state too), near straight and straight, and none of
    ``new``'s is longer."""
    prm, nq = new.param_vector(), new.model.nq
    prm[:params.size] = params
    poses = [rng.uniform(-0.8, 0.8, nq) for _ in range(5)] + [np.full(nq, 1e-6), np.zeros(nq)]
    for name in ("rhs", "implicit", "control", "outputs"):
        f_new, f_ref = new.functions[name], ref.functions[name]
        assert f_new.n_instructions() <= f_ref.n_instructions(), name
        for q in poses:
            s = new.initial_state(q, rng.normal(size=nq))
            s[2 * nq:] += rng.normal(size=s.size - 2 * nq) * 1e-2
            t = rng.uniform(0.0, 6.0)
            args = {"t": t, "s": s, "u": 0.0, "P": prm, "a": rng.normal(size=nq) * 10}
            call = [args[f_new.name_in(i)] for i in range(f_new.n_in())]
            got = np.concatenate([np.array(o).ravel() for o in f_new.call(call)])
            want = np.concatenate([np.array(o).ravel() for o in f_ref.call(call)])
            assert_close(got, want, rtol, f"{name} at q = {q}")


def _no_split_loop(base, alloc, monkeypatch):
    """``base``'s loop built without any cancellation (loop._split_law refusing), from an
    empty loop cache; the cache is emptied again for what follows."""
    from contirobot_casadi import loop as loop_mod

    with monkeypatch.context() as mp:
        mp.setattr(loop_mod, "_LOOPS", {})
        mp.setattr(loop_mod, "_split_law", lambda *args: None)
        ref = loop_mod.build_loop(base.model, base.controller, base.environment,
                                  base.reference, alloc)
        ref.functions["rhs"]  # built at first use: now, while _split_law refuses
    monkeypatch.setattr(loop_mod, "_LOOPS", {})
    return ref


@pytest.mark.parametrize("experiment,controller,tendons", [
    ("A", "compliance", False), ("B", "admittance", False), ("A", "compliance", True),
    ("B", "admittance", True)])
def test_compliance_loops_equal_their_form_with_g(experiment, controller, tendons,
                                                  monkeypatch):
    # A compliance law's tau = J^T F + G (admittance: around it) meets the plant's G: with
    # torque actuation build_loop cancels it in rhs and implicit.  Every loop function
    # against the loop built without the cancellation (rhs the forward dynamics of the
    # full tau, implicit M a + bias - tau), at random bent, moving states, near straight
    # and straight; none is longer, and with torque actuation rhs and implicit are shorter.
    # With tendon actuation nothing cancels (tau is clipped on its way to the plant).
    from contirobot_casadi import loop as loop_mod
    from contirobot_casadi.allocation import TensionAllocation

    _, base, _, run = setup(experiment, controller)
    alloc = TensionAllocation(f_min=0.0, f_max=3.0) if tendons else None
    ref = _no_split_loop(base, alloc, monkeypatch)
    new = loop_mod.build_loop(base.model, base.controller, base.environment, base.reference,
                              alloc)
    _assert_loops_equal(new, ref, run["params"], np.random.default_rng(9))
    for name in ("rhs", "implicit"):
        n_new, n_ref = new.functions[name].n_instructions(), \
            ref.functions[name].n_instructions()
        assert n_new == n_ref if tendons else n_new < 0.97 * n_ref, (name, n_new, n_ref)


def _compliance_variant(name, law):
    """A Compliance subclass (its own name: its own loop structure) whose law is
    ``law(ctx, force) -> (tau, zdot)``, ``force`` the compliance law's task force."""
    from contirobot_casadi.controllers import Compliance

    def law_method(self, ctx, g, x_ref):
        return law(ctx, g["Kp"] * (x_ref - ctx.x) - g["Kv"] * ctx.xdot)

    return dataclasses.dataclass(frozen=True)(type(name, (Compliance,), {"law": law_method}))()


def test_split_refuses_what_does_not_cancel_exactly(monkeypatch):
    # _split_law accepts tau = G + rest (compliance, admittance around it) and
    # tau = ID(gamma) + rest, and refuses laws where G is scaled, counted twice, feeds the
    # controller state or sits inside rest, and a law using both G and the inverse
    # dynamics.  A refused law's loop is built as before (equal to its no-split build);
    # and a wrong cancellation (G scaled by 1.001 treated as G) is caught by the equality
    # check the tests above use.
    import casadi as ca

    from contirobot_casadi import loop as loop_mod
    from contirobot_casadi.controllers import ControlContext

    _, base, _, run = setup("A", "compliance")
    model = base.model
    jt = lambda ctx, f: ca.mtimes(ctx.J.T, f)  # noqa: E731
    laws = {
        "Scaled": lambda ctx, f: (jt(ctx, f) + 1.001 * ctx.G, ca.SX.zeros(0)),
        "Twice": lambda ctx, f: (jt(ctx, f) + ctx.G + ctx.G, ca.SX.zeros(0)),
        "Inside": lambda ctx, f: (jt(ctx, f) + ctx.G + 1e-3 * ctx.G * ctx.G, ca.SX.zeros(0)),
        "Both": lambda ctx, f: (ctx.inverse_dynamics(ctx.qd) + ctx.G, ca.SX.zeros(0)),
    }
    nq, nx = model.nq, model.nx
    xi, xid, z = ca.SX.sym("xi", nq), ca.SX.sym("xid", nq), ca.SX.sym("z", 1)

    def split(law, zdot_of=None):
        ctx = ControlContext(model=model, t=ca.SX.sym("t"), q=xi, qd=xid, z=z,
                             p=ca.SX(model.p), f_ext=ca.SX.sym("f", nx), walls=[],
                             x_d=ca.SX.sym("x_d", nx), coordinates="regular",
                             inverse_dynamics_form="deferred")
        tau, zdot = law(ctx, ca.SX.sym("F", nx))
        return loop_mod._split_law(tau, zdot if zdot_of is None else zdot_of(ctx), ctx)

    ok = split(lambda ctx, f: (jt(ctx, f) + ctx.G, ca.SX.zeros(0)))
    assert ok is not None and ok[0] == "gravity" and ok[1] is None
    for name, law in laws.items():
        assert split(law) is None, name
    assert split(lambda ctx, f: (jt(ctx, f) + ctx.G, ca.SX.zeros(0)),
                 zdot_of=lambda ctx: ctx.G[0]) is None, "G in zdot"

    scaled = _compliance_variant("ScaledGravityCompliance", laws["Scaled"])
    monkeypatch.setattr(loop_mod, "_LOOPS", {})
    new = loop_mod.build_loop(model, scaled, base.environment, base.reference)
    ref = _no_split_loop(new, None, monkeypatch)
    _assert_loops_equal(new, ref, run["params"], np.random.default_rng(10))
    # Forced through as if it were tau = G + rest, the loop is wrong, and the check sees it.
    real = loop_mod._split_law
    monkeypatch.setattr(loop_mod, "_split_law", lambda tau, zdot, ctx: (
        "gravity", None, ca.substitute(tau, ctx.deferred[0][1], ca.SX.zeros(nq))))
    wrong = loop_mod.build_loop(model, scaled, base.environment, base.reference)
    wrong.functions["rhs"]  # built at first use: now, with the forced split
    monkeypatch.setattr(loop_mod, "_split_law", real)
    with pytest.raises(AssertionError):
        _assert_loops_equal(wrong, ref, run["params"], np.random.default_rng(10))


def _planes_by_rows(s, nq):
    """to_paper's (theta, phi, thetad, phid) by its docstring, one row and section at a time."""
    n = nq // 2
    out = np.empty((len(s), 2 * nq))
    big_prev = [None] * n
    for r, row in enumerate(s):
        big_phi, big_phid = [], []
        for i in range(n):
            x, y, xd, yd = row[2 * i], row[2 * i + 1], row[nq + 2 * i], row[nq + 2 * i + 1]
            straight = x == 0 and y == 0
            if r == 0:  # theta >= 0; straight from the start: the previous section's plane
                ph = math.atan2(y, x) if not straight else (big_phi[i - 1] if i else 0.0)
            elif straight:
                ph = big_prev[i]  # keeps its last plane
            else:  # the plane mod pi closest to the previous row's
                ph = math.atan2(y, x)
                ph += math.pi * round((big_prev[i] - ph) / math.pi)
            big_phi.append(ph)
            theta = math.cos(ph) * x + math.sin(ph) * y
            if straight:  # turns with the previous section
                big_phid.append(big_phid[i - 1] if i else 0.0)
            else:
                big_phid.append((-math.sin(ph) * xd + math.cos(ph) * yd) / theta)
            out[r, 2 * i] = theta
            out[r, nq + 2 * i] = math.cos(ph) * xd + math.sin(ph) * yd
        big_prev = big_phi
        out[r, 1:nq:2] = np.diff(np.r_[0.0, big_phi])
        out[r, nq + 1::2] = np.diff(np.r_[0.0, big_phid])
    return out


@pytest.mark.parametrize("pattern", ["bent", "straight_start", "straight_spans", "all_straight",
                                     "swing"])
def test_to_paper_matches_a_row_by_row_reading_of_its_rules(loop_b, pattern):
    # All sections and rows at once must do what the docstring says one row at a time:
    # random walks of xi (plane changes of up to ~0.5 rad a row, some across the +-pi/2
    # seam of atan2 mod pi) with straight rows at the start, in spans, or everywhere.
    rng = np.random.default_rng(["bent", "straight_start", "straight_spans", "all_straight",
                                 "swing"].index(pattern))
    nq, nz, rows = 4, loop_b.controller.n_states, 400
    s = np.zeros((rows, 2 * nq + nz))
    s[:, :2 * nq] = np.cumsum(rng.normal(scale=0.05, size=(rows, 2 * nq)), axis=0)
    s[:, 2 * nq:] = rng.normal(size=(rows, nz))
    if pattern == "straight_start":
        s[:30, 0:2] = 0.0
        s[:60, 2:4] = 0.0
    elif pattern == "straight_spans":
        s[100:140, 0:2] = 0.0
        s[::7, 2:4] = 0.0
    elif pattern == "all_straight":
        s[:, 0:4] = 0.0
    elif pattern == "swing":  # through straight in one plane, again and again
        u = np.sin(np.linspace(0, 12, rows))
        s[:, 0], s[:, 1] = 0.2 * u * math.cos(2.0), 0.2 * u * math.sin(2.0)
        s[np.abs(u) < 0.05, 0:2] = 0.0
    got, _ = loop_b.to_paper(s)
    want = _planes_by_rows(s, nq)
    assert_close(got[:, :2 * nq], want, EXACT, f"q, qd ({pattern})")
    assert np.array_equal(got[:, 2 * nq:], s[:, 2 * nq:])
    # and q is a configuration of the xi it came from
    big_phi = np.cumsum(got[:, 1:nq:2], axis=1)
    assert_close(got[:, 0:nq:2] * np.cos(big_phi), s[:, 0:nq:2], EXACT, "xi_x")
    assert_close(got[:, 0:nq:2] * np.sin(big_phi), s[:, 1:nq:2], EXACT, "xi_y")


def test_unwrap_pi_is_numpys_value_for_value():
    from contirobot_casadi.loop import _unwrap_pi

    rng = np.random.default_rng(5)
    for trial in range(3000):
        a = rng.normal(size=(rng.integers(1, 4), rng.integers(1, 40)))
        a *= rng.choice([0.1, 1.0, 4.0])
        if trial % 3 == 0:  # steps of exactly +-pi/2 and pi, numpy's boundary cases
            a = np.round(a * 2 / math.pi) * (math.pi / 2)
        if trial % 5 == 0:
            a[rng.random(a.shape) < 0.2] = -0.0
        if trial % 7 == 0:
            a[rng.random(a.shape) < 0.1] = np.nan
        want, got = np.unwrap(a, period=np.pi, axis=1), _unwrap_pi(a)
        assert np.array_equal(want, got, equal_nan=True), trial
        assert np.array_equal(np.signbit(want), np.signbit(got)), trial


def test_initial_state_from_threads_is_the_casadi_call(loop_b):
    # The buffered call (one buffer per thread) gives the virtual machine's own numbers,
    # also with eight threads converting different configurations at once.
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(2)
    qs = rng.normal(size=(400, 4))
    qs[::5, 0::2] = 0.0
    qds = rng.normal(size=(400, 4))
    f, p = loop_b.model.functions["xi_from_q"], loop_b.model.p
    want = [np.concatenate([np.array(v).ravel() for v in f(q, qd, p)]) for q, qd in zip(qs, qds)]
    with ThreadPoolExecutor(8) as pool:
        got = list(pool.map(lambda k: loop_b.initial_state(qs[k], qds[k]), range(400)))
    for g, w in zip(got, want):
        assert np.array_equal(g[:8], w) and np.array_equal(g[8:], loop_b.controller.initial_state())


def test_value_key_tells_apart_what_could_change_a_result():
    from contirobot_casadi.controllers import Compliance, ImpedanceForce
    from contirobot_casadi.loop import value_key

    assert value_key(Compliance(Kp=40.0)) == value_key(Compliance(Kp=40.0))
    assert value_key(Compliance(Kp=40.0)) != value_key(Compliance(Kp=40))  # int vs float
    assert value_key(Compliance(Kp=0.0)) != value_key(Compliance(Kp=-0.0))
    assert value_key(ImpedanceForce(Kd=(1.0, 2.0))) != value_key(ImpedanceForce(Kd=(1.0, 2.5)))
    assert value_key((1.0, True)) != value_key((1.0, 1))
    for loose in ([1.0], np.ones(2), np.float64(1.0), Compliance(Kp=[40.0]),
                  Compliance(Kp=np.full(6, 40.0)), {"a": 1}):
        assert value_key(loose) is None, loose

    @dataclasses.dataclass(frozen=True)
    class Outside:  # not this package's: its gains may depend on anything
        a: float = 1.0

    assert value_key(Outside()) is None


def test_memoised_gains_are_the_controllers_and_read_only():
    from contirobot_casadi.controllers import Admittance, Compliance
    from contirobot_casadi.loop import controller_gains

    ctrl = Admittance(k_ap=0.7, component=3, inner=Compliance(Kp=2.0, Kv=9.0))
    want = ctrl.gains(6)
    for _ in range(2):  # computed, then from the memo
        got = controller_gains(ctrl, 6)
        assert list(got) == list(want)
        assert all(np.array_equal(got[k], want[k]) for k in want)
        with pytest.raises(ValueError):
            got["inner.Kp"][0] = 1.0
        with pytest.raises(TypeError):
            got["k_ap"] = np.ones(1)  # type: ignore[index]
    bad = Compliance(Kp=-1.0)
    for _ in range(2):  # a failure is raised every time, never stored
        with pytest.raises(ValueError, match="Kp"):
            controller_gains(bad, 6)


# --------------------------------------------------------------------------- lazy functions
def _fresh_small_model():
    from contirobot_casadi import RobotParams, SectionParams, build_model

    return build_model(RobotParams(sections=(SectionParams(n_disks=1),)))


def test_functions_are_built_at_first_use_once_across_threads(monkeypatch):
    # build_loop builds no function (nor the model's dynamics); the first lookups, from
    # four threads at once, build them once: every thread gets the same objects, equal
    # to a loop built afresh.
    import threading

    from contirobot_casadi import loop as loop_mod
    from contirobot_casadi.controllers import Impedance
    from contirobot_casadi.environment import Environment, Wall

    monkeypatch.setattr(loop_mod, "_LOOPS", {})
    model = _fresh_small_model()
    args = (Impedance(), Environment((Wall(0, (0.01,)),)),
            loop_mod.Reference(q_start=(0.3, 0.1)))
    lp = loop_mod.build_loop(model, *args)
    assert lp.functions.built_groups() == [] and model.functions.built_groups() == []
    got, start = [None] * 4, threading.Barrier(4)

    def first_use(k):
        start.wait()
        got[k] = {name: lp.functions[name] for name in loop_mod.LOOP_FUNCTIONS}

    threads = [threading.Thread(target=first_use, args=(k,)) for k in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert all(g[name] is got[0][name] for g in got for name in loop_mod.LOOP_FUNCTIONS)
    assert sorted(lp.functions) == sorted(loop_mod.LOOP_FUNCTIONS)
    monkeypatch.setattr(loop_mod, "_LOOPS", {})
    again = loop_mod.build_loop(model, *args)
    t, s, prm = 0.3, np.linspace(-0.2, 0.3, lp.ns), lp.param_vector()
    for name in ("rhs", "outputs"):
        f = lp.functions[name]
        call = [t, s, prm] if f.n_in() == 3 else [t, s, 0.0, prm]
        assert np.array_equal(np.concatenate([np.array(o).ravel() for o in f.call(call)]),
                              np.concatenate([np.array(o).ravel()
                                              for o in again.functions[name].call(call)]))


def test_a_bad_law_is_refused_by_build_loop_before_anything_is_built(monkeypatch):
    # The law is checked at once on symbols (loop._probe_law): its own errors are
    # build_loop's, and the model is not built for them.
    import casadi as ca

    from contirobot_casadi import loop as loop_mod
    from contirobot_casadi.environment import Environment

    monkeypatch.setattr(loop_mod, "_LOOPS", {})
    model = _fresh_small_model()
    two_states = _compliance_variant("TwoStateCompliance",
                                     lambda ctx, f: (ca.mtimes(ctx.J.T, f) + ctx.G,
                                                     ca.SX.zeros(2)))
    ref = loop_mod.Reference(q_start=(0.3, 0.1))
    with pytest.raises(ValueError, match="TwoStateCompliance.law returned 2 state "
                                         "derivatives for 0 states"):
        loop_mod.build_loop(model, two_states, Environment(), ref)
    short_tau = _compliance_variant("ShortTauCompliance",
                                    lambda ctx, f: (ctx.G[:1], ca.SX.zeros(0)))
    with pytest.raises(ValueError, match=r"ShortTauCompliance.law returned tau of shape "
                                         r"\(1, 1\), not \(2, 1\)"):
        loop_mod.build_loop(model, short_tau, Environment(), ref)
    assert model.functions.built_groups() == []


def test_a_law_the_probe_cannot_evaluate_is_built_for_real(monkeypatch):
    # A law wrapping ctx.J in a Function of (q, p) fails on the probe's free symbols but
    # is a good law: build_loop then builds it for real, and it is the compliance law.
    import casadi as ca

    from contirobot_casadi import loop as loop_mod
    from contirobot_casadi.controllers import Compliance
    from contirobot_casadi.environment import Environment

    monkeypatch.setattr(loop_mod, "_LOOPS", {})
    model = _fresh_small_model()

    def wrapped(ctx, f):
        jac = ca.Function("jacobian_of_q", [ctx.q, ctx.p], [ctx.J])(ctx.q, ctx.p)
        return ca.mtimes(jac.T, f) + ctx.G, ca.SX.zeros(0)

    ref = loop_mod.Reference(q_start=(0.3, 0.1))
    lp = loop_mod.build_loop(model, _compliance_variant("WrappedJacobianCompliance", wrapped),
                             Environment(), ref)
    assert lp.functions.built_groups() == ["loop"]  # built by build_loop itself
    plain = loop_mod.build_loop(model, Compliance(), Environment(), ref)
    t, s, prm = 0.3, np.linspace(-0.2, 0.3, lp.ns), lp.param_vector()
    assert_close(np.array(lp.functions["rhs"](t, s, 0.0, prm)).ravel(),
                 np.array(plain.functions["rhs"](t, s, 0.0, prm)).ravel(), EXACT,
                 "rhs of the wrapped-Jacobian law vs Compliance")


@pytest.mark.parametrize("experiment,controller,actuation", [
    ("A", "compliance", "torque"), ("A", "impedance", "tendons"),
    ("B", "admittance", "torque"), ("B", "impedance_force", "tendons")])
def test_n_params_is_the_size_of_p_without_building(experiment, controller, actuation):
    from contirobot_casadi.simulation import actuated

    _, base, opt, _ = setup(experiment, controller)
    lp = actuated(base, dataclasses.replace(opt, actuation=actuation))
    assert lp.n_params == lp.param_vector().size
    assert lp.n_params == lp.functions["rhs"].nnz_in(3)  # the functions' own P
