import itertools
import math

import numpy as np
import pytest
from sampling import central_diff, random_configs
from tolerances import EXACT, FD, FD_STEP, assert_close

from contirobot_casadi import RobotParams, SectionParams, build_model
from contirobot_casadi.analytic import single_section_fk


def test_single_section_closed_form():
    m = build_model(RobotParams(sections=(SectionParams(length=0.08),)))
    for th, ph in [(0.3, 0.0), (1.2, 0.7), (-0.9, 2.5), (3.0, -1.0)]:
        assert np.allclose(m.fk([th, ph]), single_section_fk(0.08, th, ph), rtol=EXACT, atol=1e-16)
    # Straight: the end point is on the z axis, whatever phi.
    assert np.allclose(m.fk([0.0, 1.3]), [0, 0, 0.08], atol=1e-16)
    # Half circle in the xz plane: tip at (2r, 0, 0), r = L/pi.
    assert np.allclose(m.fk([math.pi, 0.0]), [2 * 0.08 / math.pi, 0, 0], atol=1e-16)


def test_paper_points(model2):
    # Experiment B: x_d = X(20, 0, 40, 0 deg) = [0.0086, 0, 0.0490, 0.0401, 0, 0.0865] m.
    x = model2.fk(np.radians([20, 0, 40, 0]))
    assert np.allclose(x, [0.0086, 0, 0.0490, 0.0401, 0, 0.0865], atol=5e-5)
    # Experiment A, first wall (paper, in cm: [0.69, 0.69, 4.86, 2.51, 3.43, 8.5]).
    # The paper truncates to 0.01 cm (3.4390 is printed 3.43); 0.69 against our 0.7001
    # is its one entry off by more than that.
    x = model2.fk(np.radians([23, 45, 40, 23])) * 100
    assert np.all((x - [0.69, 0.69, 4.86, 2.51, 3.43, 8.5] >= 0)
                  & (x - [0.69, 0.69, 4.86, 2.51, 3.43, 8.5] < 0.011))


def test_two_sections_hand_worked():
    # Section 1 bent 90 deg in the xz plane ends at (r, 0, r) pointing along +x;
    # a straight section 2 continues along +x.
    length = 0.05
    m = build_model(RobotParams.uniform(2, SectionParams(length=length)))
    r = length / (math.pi / 2)
    assert np.allclose(m.fk([math.pi / 2, 0, 0, 0]), [r, 0, r, r + length, 0, r], atol=1e-16)
    # Section 1 straight, section 2 bent 90 deg with phi = 90 deg: bends toward +y.
    assert np.allclose(m.fk([0, 0, math.pi / 2, math.pi / 2]),
                       [0, 0, length, 0, r, length + r], atol=1e-16)


def test_jacobian_and_jdot_finite_differences(model_n, rng):
    m = model_n
    for q in random_configs(rng, m.n_sections):
        jac = m.jacobian(q)
        assert np.all(np.isfinite(jac))
        assert_close(jac, central_diff(m.fk, q), FD, 'J')
        qd = rng.normal(size=m.nq)
        fd = (m.jacobian(q + FD_STEP * qd) - m.jacobian(q - FD_STEP * qd)) / (2 * FD_STEP)
        assert_close(m.jacobian_dot(q, qd), fd, FD, 'Jdot')


def test_exact_zero_is_smooth(model2):
    # At theta = 0 every function equals the mean of its values at theta = +-h, to O(h^2):
    # no kink, no jump, no NaN where the series branch takes over.
    h = 1e-5
    q0 = np.array([0.0, 0.4, 0.0, -0.3])
    qd = np.array([0.3, -0.2, 0.5, 0.1])
    funcs = {"fk": model2.fk, "J": model2.jacobian, "M": model2.mass_matrix,
             "G": model2.gravity, "Jdot": lambda q: model2.jacobian_dot(q, qd),
             "C": lambda q: model2.coriolis_matrix(q, qd)}
    for k in (0, 2):
        e = np.zeros(4)
        e[k] = h
        for name, f in funcs.items():
            assert_close(f(q0), 0.5 * (f(q0 + e) + f(q0 - e)), 1e-8, name)


def test_ik_inverts_fk(model_n, rng):
    m = model_n
    for _ in range(20):
        q = np.empty(m.nq)
        q[0::2] = rng.uniform(0.05, 3.0, m.n_sections)
        q[1::2] = rng.uniform(-3.0, 3.0, m.n_sections)
        assert np.allclose(m.ik(m.fk(q)), q, rtol=0, atol=1e-9)
    for q in random_configs(rng, m.n_sections):  # negative and zero theta: another q, same x
        x = m.fk(q)
        assert np.allclose(m.fk(m.ik(x)), x, rtol=0, atol=1e-13)


def test_ik_straight_returns_phi_zero(model2):
    q = model2.ik(model2.fk([0.0, 0.0, 0.0, 0.0]))
    assert np.array_equal(q, np.zeros(4))


def test_ik_unreachable_is_an_error(model2):
    # docs/MODEL.md, correction 5: the paper's second wall vector is not reachable.
    x = np.array([1.93, 1.93, 3.79, 4.6, 2.7, 4.74]) * 1e-2
    q, res = model2.ik_residual(x)
    assert abs(res[1]) > 1e-2  # section 2: a 2.9 cm chord where 4.9 cm is needed
    with pytest.raises(ValueError, match="not reachable: section 0"):  # printed to 0.1 mm
        model2.ik(x)
    with pytest.raises(ValueError, match="not reachable: section 0"):
        model2.ik([0.0, 0.0, 0.06, 0.0, 0.0, 0.1])  # longer than the section


def test_tendon_lengths(model_n, rng):
    m = model_n
    for q in random_configs(rng, m.n_sections):
        lengths = m.tendon_lengths(q).reshape(m.n_sections, 3)
        for i, sec in enumerate(m.robot.sections):
            assert np.allclose(lengths[i].mean(), sec.length, rtol=EXACT)
        f = rng.uniform(0, 5, 3 * m.n_sections)
        dl = central_diff(m.tendon_lengths, q)
        assert_close(m.tendon_to_tau(q, f), -dl.T @ f, FD, 'tau from tendons')


def test_tendon_lengths_closed_form(model2):
    th1, ph1, th2, ph2 = 0.4, 0.3, 0.7, -0.5
    lengths = model2.tendon_lengths([th1, ph1, th2, ph2])
    rd, beta = 3e-3, 2 * math.pi / 3
    expect = [0.05 - rd * th1 * math.cos(ph1 + j * beta) for j in range(3)] + \
             [0.05 - rd * th2 * math.cos(ph1 + ph2 + j * beta) for j in range(3)]
    assert np.allclose(lengths, expect, rtol=EXACT)


def test_backbone_points(model2):
    q = np.radians([30, 10, 50, 80])
    pts = model2.backbone_points(q, 11)
    assert pts.shape == (21, 3)
    assert np.allclose(pts[0], 0) and np.allclose(pts[10], model2.fk(q)[:3])
    assert np.allclose(pts[-1], model2.fk(q)[3:])
    # Inextensible: the polyline is a little shorter than the arc, and close to it.
    arc = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
    assert 0.0999 < arc <= 0.1
    with pytest.raises(ValueError, match="n_points"):
        model2.backbone_points(q, 1)


@pytest.mark.parametrize("bad,msg", [
    ([0.1, 0.2, 0.3], r"q must have shape \(4,\)"),
    ([0.1, float("nan"), 0.3, 0.4], r"q\[1\] is not finite"),
    ("abcd", "q must be a vector"),
    (np.zeros((2, 2)), r"q must have shape \(4,\)"),
])
def test_bad_inputs(model2, bad, msg):
    with pytest.raises(ValueError, match=msg):
        model2.fk(bad)
    with pytest.raises(ValueError, match=msg):
        model2.mass_matrix(bad)


# ------------------------------------------------------------------ regular coordinates
def _xi(model, q, qd=None):
    qd = np.zeros(model.nq) if qd is None else qd
    xi, xid = model.functions["xi_from_q"](q, qd, model.p)
    return np.array(xi).ravel(), np.array(xid).ravel()


def test_even_factors_match_closed_forms():
    # Series below the threshold and closed forms above agree with numpy's closed forms in
    # long double (without cancellation: 2 sin^2(u/2) for 1 - cos u; u - sin u only
    # where long double still resolves it) on both sides of the switch.
    import casadi as ca

    from contirobot_casadi.kinematics import SERIES_THRESHOLD, even_factors

    t2 = ca.SX.sym("t2")
    fns = {sig: ca.Function("f", [t2], list(even_factors(t2, sig))) for sig in (1.0, 0.3)}
    for u, sig in itertools.product([1e-4, 0.05, 0.9 * SERIES_THRESHOLD, 1.1 * SERIES_THRESHOLD,
                                     0.7, 2.0, 3.0], (1.0, 0.3)):
        fn = lambda v: fns[sig]((v / sig) ** 2)  # noqa: E731
        ul = np.longdouble(u)
        expect = [np.sin(ul) / ul, 2 * np.sin(ul / 2) ** 2 / ul ** 2,
                  (ul - np.sin(ul)) / ul ** 3, np.cos(ul)]
        got = [float(v) for v in fn(u)]
        keep = slice(None) if u >= 0.05 else [0, 1, 3]
        assert np.allclose(np.array(got)[keep], np.array([float(e) for e in expect])[keep],
                           rtol=1e-13, atol=0), u
    assert [float(v) for v in fns[1.0](0.0)] == [1.0, 0.5, 1 / 6, 1.0]


def test_regular_positions_equal_paper_positions(model_n, rng):
    # Positions do not depend on the description: X(xi(q)) = X(q), and so do the
    # backbone points and the tendon lengths (linear in xi).
    import casadi as ca

    from contirobot_casadi import kinematics as kin
    from contirobot_casadi.parameters import SymbolicParams

    m = model_n
    n = m.n_sections
    xi_s = ca.SX.sym("xi", 2 * n)
    pv = SymbolicParams(ca.DM(m.p), n)
    pts = ca.Function("pts", [xi_s], [ca.vertcat(*[
        kin.xi_point_on_section(xi_s, pv, i, sig) for i in range(n) for sig in (0.3, 0.8)])])
    for q in random_configs(rng, n):
        xi, _ = _xi(m, q)
        assert_close(np.array(m.functions["fk_xi"](xi, m.p)).ravel(), m.fk(q), EXACT, "fk")
        assert_close(np.array(m.functions["tendon_lengths_xi"](xi, m.p)).ravel(),
                     m.tendon_lengths(q), EXACT, "tendons")
        ref = np.concatenate([np.array(m.functions["backbone"](q, np.full(n, s), m.p))
                              .reshape(n, 3) for s in (0.3, 0.8)], axis=1).reshape(-1)
        assert_close(np.array(pts(xi)).ravel(), ref, EXACT, "backbone points")


def test_physical_frames(model_n, rng):
    # The physical frame at each section end is the paper's frame times Rz(-Phi_i)
    # (docs/MODEL.md): the paper's frame spins with phi, the robot's does not.
    import casadi as ca

    from contirobot_casadi import kinematics as kin
    from contirobot_casadi.parameters import SymbolicParams

    m = model_n
    n = m.n_sections
    q_s, xi_s = ca.SX.sym("q", 2 * n), ca.SX.sym("xi", 2 * n)
    pv = SymbolicParams(ca.DM(m.p), n)
    paper = ca.Function("paper", [q_s], [ca.vertcat(*[r for r, _ in kin.section_frames(q_s, pv)])])
    phys = ca.Function("phys", [xi_s], [ca.vertcat(*[r for r, _ in kin.xi_frames(xi_s, pv)])])
    for q in random_configs(rng, n):
        xi, _ = _xi(m, q)
        rp, rx = np.array(paper(q)), np.array(phys(xi))
        big_phi = np.cumsum(q[1::2])
        for i in range(1, n + 1):
            c, s = math.cos(-big_phi[i - 1]), math.sin(-big_phi[i - 1])
            rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
            assert_close(rx[3 * i:3 * i + 3], rp[3 * i:3 * i + 3] @ rz, EXACT, f"frame {i}")
        # a straight section does not turn anything: the frame after it is the one before
        for i in range(n):
            if q[2 * i] == 0.0:
                assert_close(rx[3 * i + 3:3 * i + 6], rx[3 * i:3 * i + 3], EXACT, "straight")


def test_conversions_between_coordinates(model_n, rng):
    m = model_n
    f, n = m.functions, m.n_sections
    for q in random_configs(rng, n, with_zero=False):
        qd = rng.normal(size=m.nq)
        xi, xid = _xi(m, q, qd)
        # xi_i = theta_i (cos Phi_i, sin Phi_i), by hand
        big_phi = np.cumsum(q[1::2])
        assert_close(xi, np.ravel(np.column_stack([q[0::2] * np.cos(big_phi),
                                                   q[0::2] * np.sin(big_phi)])), EXACT, "xi")
        # its rate is A qd, A = dxi/dq by finite differences
        a = central_diff(lambda v: _xi(m, v)[0], q)
        assert_close(np.array(f["xi_jacobian"](q, m.p)), a, FD, "A")
        assert_close(xid, a @ qd, FD, "xid")
        # back: theta >= 0, phi wrapped to (-pi, pi], the same shape and rates
        q2, qd2 = (np.array(v).ravel() for v in f["q_from_xi"](xi, xid, m.p))
        assert np.all(q2[0::2] >= 0) and np.all(np.abs(q2[1::2]) <= math.pi)
        assert_close(m.fk(q2), m.fk(q), EXACT, "fk(q(xi))")
        assert_close(_xi(m, q2, qd2)[1], xid, 1e-10, "rates back")
        flip = q[0::2] < 0  # theta < 0 is theta > 0 in the opposite plane
        assert np.allclose(q2[0::2], np.abs(q[0::2]), rtol=EXACT)
        assert np.allclose(qd2[0::2], np.where(flip, -qd[0::2], qd[0::2]), rtol=1e-10)


def test_straight_section_conversion_convention(model2):
    # xi_i = 0: phi_i = 0 and phid_i = 0 (Phi_i = Phi_{i-1}); thetad_i is the rate along
    # the previous bending plane.
    f, p = model2.functions, model2.p
    xi = np.array([0.3 * math.cos(0.5), 0.3 * math.sin(0.5), 0.0, 0.0])
    xid = np.array([0.1, -0.2, 0.4 * math.cos(0.5), 0.4 * math.sin(0.5)])
    q, qd = (np.array(v).ravel() for v in f["q_from_xi"](xi, xid, p))
    assert q[3] == 0.0 and qd[3] == 0.0
    assert np.isclose(q[1], 0.5) and np.isclose(qd[2], 0.4)
    q, qd = (np.array(v).ravel() for v in f["q_from_xi"](np.zeros(4), np.zeros(4), p))
    assert np.array_equal(q, np.zeros(4)) and np.array_equal(qd, np.zeros(4))


def test_even_family_derivative_identities():
    # dc_k/du2 = (k c_{k+2} - c_{k+1}) / 2, which the dynamics use for every derivative of
    # the arc factors, against automatic differentiation of the series and closed forms
    # (both branches: u on either side of the threshold) and against finite differences.
    import casadi as ca

    from contirobot_casadi.kinematics import FAMILY_THRESHOLD, even_family

    t2 = ca.SX.sym("t2")
    fam = ca.vertcat(*even_family(t2, 1.0, 7))
    fn = ca.Function("f", [t2], [fam, ca.jacobian(fam, t2)])
    for u in [0.0, 0.05, 0.9 * FAMILY_THRESHOLD, 1.1 * FAMILY_THRESHOLD, 1.0, 2.5]:
        c, dc = (np.array(v).ravel() for v in fn(u * u))
        for k in (1, 2, 3, 4):  # up to c_6: what the first and second derivatives use
            ident = 0.5 * (k * c[k + 1] - c[k])  # c[k - 1] is c_k
            assert abs(dc[k - 1] - ident) <= 1e-10 * abs(ident) + 1e-15, (u, k)
        if u > 0.1:
            h = 1e-4 * u * u
            fd = (np.array(fn(u * u + h)[0]).ravel() - np.array(fn(u * u - h)[0]).ravel()) / (2 * h)
            assert np.allclose(dc[:3], fd[:3], rtol=1e-6, atol=0), u


@pytest.mark.parametrize("sigma", [1.0, 0.5, 0.0337652429, 1e-3])
def test_even_family_values_against_high_precision(sigma):
    # The members of the family (series, downward recursion, closed forms and the choice
    # between them) against their defining series summed in 50-digit arithmetic, on both
    # sides of the threshold; a small sigma puts u below the threshold while theta is
    # above it.  Below it every member is exact to rounding; above it the upward
    # recursion of the closed forms loses (k+2)!/(k! u^2) per step (FAMILY_THRESHOLD's
    # note): 1e-13 up to c_4, ~5e-12 for c_5 and c_6 at u = 0.3, and c_7 (only in second
    # derivatives of g) is not checked there.
    mpmath = pytest.importorskip("mpmath")
    import casadi as ca

    from contirobot_casadi.kinematics import FAMILY_THRESHOLD, even_family

    mpmath.mp.dps = 50
    t2 = ca.SX.sym("t2")
    fn = ca.Function("f", [t2], [ca.vertcat(*even_family(t2, sigma, 7))])
    thr = FAMILY_THRESHOLD
    for theta in [0.0, 1e-8, 0.1, 0.999 * thr, 1.001 * thr, 0.999 * thr / sigma,
                  1.001 * thr / sigma, 1.0, 3.0, 6.2]:
        c = np.array(fn(theta * theta)).ravel()
        u = mpmath.mpf(sigma) * mpmath.mpf(theta)
        small = sigma * theta < thr
        for k in range(1, 8 if small else 7):
            exact = mpmath.nsum(lambda j: (-1) ** int(j) * u ** (2 * int(j))
                                / mpmath.factorial(2 * int(j) + k), [0, mpmath.inf])
            rel = 1e-13 if small or k <= 4 else 1e-11
            assert abs(c[k - 1] - float(exact)) <= rel * abs(float(exact)), (theta, k)


# ------------------------------------------- shared trigonometry of a section's arc fractions
def _samplings():
    """Arc fractions of one section (with its end) for a few samplings: (n_quad, disks)."""
    from contirobot_casadi.dynamics import ArcSamples

    out = {}
    for n_quad, disks in [(6, 5), (3, 4), (8, 10), (2, 0), (5, 3)]:
        s = ArcSamples.build((disks,), n_quad)
        out[(n_quad, disks)] = sorted({*map(float, s.quad_s[0]), *map(float, s.disk_s[0]), 1.0})
    return out


def test_half_angle_plan_relations():
    # Every fraction is planned once, each derived one is a sum or difference of two
    # fractions planned before it (to the bit, up to the nodes' own rounding), and
    # the default sampling (six Gauss nodes, five disks) needs 5 sincos, not 11: the end,
    # the first disk and the three Gauss nodes below 1/2.
    from contirobot_casadi.kinematics import MAX_ADDITION_DEPTH, half_angle_plan

    for key, sigmas in _samplings().items():
        plan = half_angle_plan(sigmas)
        assert sorted(r[0] for r in plan) == sigmas, key
        seen = set()
        for s, op, a, b, depth, _ in plan:
            if op != "call":
                assert a in seen and b in seen and depth <= MAX_ADDITION_DEPTH, (key, s)
                assert abs((a + b if op == "sum" else a - b) - s) < 1e-15, (key, s)
            seen.add(s)
    calls = [r[0] for r in half_angle_plan(_samplings()[(6, 5)]) if r[1] == "call"]
    assert len(calls) == 5 and 1.0 in calls and 0.2 in calls
    assert all(s < 0.5 for s in calls if s not in (1.0, 0.2))


@pytest.mark.parametrize("key", [(6, 5), (8, 10), (5, 3)])
def test_even_families_against_high_precision(key):
    # The families of all of a section's fractions at once (sines and cosines by angle
    # addition) against the defining series in 40-digit arithmetic, and their first and
    # second derivatives in t2 = theta^2 (automatic differentiation, which the Newton
    # matrices of the integrators take) against the identity
    # dc_k/d(u^2) = (k c_{k+2} - c_{k+1})/2 in the same arithmetic.  theta: 0, the
    # section's switch, each fraction's own switch, large bends.  Below a fraction's
    # switch everything is the series, exact to rounding; above it the addition's few ulp
    # are multiplied by the closed forms' recursion (FAMILY_THRESHOLD's note), at most
    # ~2.5 times a direct sincos's error (measured: c_6 2.7e-11 against 1.3e-11).
    mpmath = pytest.importorskip("mpmath")
    import casadi as ca

    from contirobot_casadi.kinematics import FAMILY_THRESHOLD, even_families

    mpmath.mp.dps = 40
    sigmas = _samplings()[key]
    t2 = ca.SX.sym("t2")
    fams = even_families(t2, sigmas, 7)
    low = ca.vertcat(*[ca.vertcat(*f[:3]) for f in fams])
    d1 = ca.jacobian(low, t2)
    fn = ca.Function("f", [t2], [ca.vertcat(*[ca.vertcat(*f) for f in fams]), d1,
                                 ca.jacobian(d1, t2)])

    def exact(u, k):  # c_k(u), its series to far below double precision
        return sum((-1) ** j * u ** (2 * j) / mpmath.factorial(2 * j + k) for j in range(60))

    thr = FAMILY_THRESHOLD
    # relative bounds above a fraction's switch: c_1 .. c_6, d/dt2 and d^2/dt2^2 of c_1 .. c_3
    above = [2e-15, 3e-15, 2e-13, 3e-13, 2e-11, 6e-11]
    above_d1, above_d2 = [2e-13, 5e-13, 5e-11], [2e-10, 2e-10, 3e-8]
    for g, sig in enumerate(sigmas):
        for theta in sorted({0.0, 1e-8, 0.1, 0.999 * thr, 1.001 * thr,
                             min(0.999 * thr / sig, 6.0), min(1.001 * thr / sig, 6.2),
                             1.0, 2.0, math.pi, 6.2}):
            c, dc, ddc = (np.array(v).ravel() for v in fn(theta * theta))
            assert np.all(np.isfinite(c)) and np.all(np.isfinite(dc)) and np.all(np.isfinite(ddc))
            u = mpmath.mpf(sig) * mpmath.mpf(theta)
            ex = [None] + [exact(u, k) for k in range(1, 12)]
            small = sig * theta < thr
            s2 = mpmath.mpf(sig) ** 2
            for k in range(1, 8 if small else 7):
                rel = 2e-15 if small else above[k - 1]
                assert abs(c[7 * g + k - 1] - float(ex[k])) <= rel * abs(float(ex[k])), \
                    (sig, theta, k)
            for k in (1, 2, 3):
                e1 = float(s2 * (k * ex[k + 2] - ex[k + 1]) / 2)
                e2 = float(s2 ** 2 * (k * (k + 2) * ex[k + 4] - (2 * k + 1) * ex[k + 3]
                                      + ex[k + 2]) / 4)
                r1, r2 = (2e-15, 2e-15) if small else (above_d1[k - 1], above_d2[k - 1])
                assert abs(dc[3 * g + k - 1] - e1) <= r1 * abs(e1), (sig, theta, k)
                assert abs(ddc[3 * g + k - 1] - e2) <= r2 * abs(e2), (sig, theta, k)
    # straight: exactly the series' values 1/k!
    c0 = np.array(fn(0.0)[0]).ravel()
    assert list(c0[:3]) == [1.0, 0.5, 1 / 6]


def test_shared_trigonometry_changes_dynamics_at_rounding_level(monkeypatch):
    # The dynamics with the shared sines and cosines against the same dynamics with one
    # sincos per fraction (no additions allowed): mass matrix, forward dynamics and its
    # Jacobian (the integrators' Newton matrix) agree to the level a 1-ulp change of the
    # state moves them (measured ~2e-14 of the largest entry), at straight sections,
    # at the switches and at large bends.
    import casadi as ca

    from contirobot_casadi import kinematics as kin
    from contirobot_casadi.kinematics import FAMILY_THRESHOLD as thr

    def functions():
        m = build_model(RobotParams())
        fd = m.functions["forward_dynamics_xi"]
        xi, xid = ca.SX.sym("xi", 4), ca.SX.sym("xid", 4)
        tau, fe = ca.SX.sym("tau", 4), ca.SX.sym("f", 6)
        out = fd(xi, xid, tau, fe, m.p)
        return ca.Function("F", [xi, xid, tau, fe], [
            m.functions["mass_matrix_xi"](xi, m.p), out,
            ca.jacobian(out, ca.vertcat(xi, xid))])

    shared = functions()
    monkeypatch.setattr(kin, "MAX_ADDITION_DEPTH", 0)
    direct = functions()
    assert kin.half_angle_plan([0.2, 0.4, 1.0])[1][1] == "call"  # the patch took
    rng = np.random.default_rng(7)
    for t1, t2 in itertools.product([0.0, 1e-7, thr, 0.3 / 0.8 * 1.001, 0.76, math.pi],
                                    [0.0, 0.5, 1.6, 3.0]):
        a1, a2 = rng.uniform(-math.pi, math.pi, 2)
        args = (np.array([t1 * math.cos(a1), t1 * math.sin(a1), t2 * math.cos(a2),
                          t2 * math.sin(a2)]), rng.normal(size=4), rng.normal(size=4) * 1e-3,
                rng.normal(size=6) * 0.1)
        for name, got, ref in zip(("M", "xidd", "d xidd / d(xi, xid)"), shared(*args),
                                  direct(*args)):
            got, ref = np.array(got), np.array(ref)
            assert np.all(np.isfinite(got)), name
            assert_close(got, ref, 1e-13, name)


def test_trig_calls_in_generated_dynamics(model2, tmp_path, monkeypatch):
    # The generated C of the forward dynamics calls sin and cos 14 times each: 5 per
    # section for the 11 arc fractions (half_angle_plan) and 4 of the tendons' angles,
    # which are parameters.  One sincos per fraction was 26; a regression shows here.
    import re

    monkeypatch.chdir(tmp_path)  # generate writes into the working folder
    model2.functions["forward_dynamics_xi"].generate("fd_trig.c")
    src = (tmp_path / "fd_trig.c").read_text()
    assert len(re.findall(r"\bsin\(", src)) == 14
    assert len(re.findall(r"\bcos\(", src)) == 14
