"""Tendon routing against closed forms, finite differences and the subdivided robot.

The closed forms come from the geometry of a circular arc, not from the code: a section
bent by theta in the plane at Phi has its centre of curvature at distance L/theta in the
direction (cos Phi, sin Phi) of its start frame, and the disk frames do not twist, so a
hole at angle a and radius r is at distance L/theta - r cos(Phi - a) from that centre on
every disk, plus a constant offset r sin(Phi - a) out of the bending plane.  An arc
tendon is the arc of that radius over the angle theta; a straight one the chords between
consecutive disks, 2 R sin(theta / 2m) each.
"""
import math

import numpy as np
import pytest
from sampling import central_diff
from tolerances import EXACT, FD, assert_close

from contirobot_casadi import RobotParams, SectionParams, build_model
from contirobot_casadi.parameters import TendonParams
from contirobot_casadi.robot_files import load_robot


def arc_form(length, r, theta, big_phi, a):
    """An arc tendon over one section: theta (L/theta - r cos(Phi - a))."""
    return length - r * theta * math.cos(big_phi - a)


def straight_form(length, m, r, theta, big_phi, a):
    """A straight tendon over one section of m disks: m chords of a circle."""
    if theta == 0.0:
        return length
    return 2 * m * (length / theta - r * math.cos(big_phi - a)) * math.sin(theta / (2 * m))


#: One section, one backbone; a straight tendon, an arc tendon with its own radius, a rod.
ONE = RobotParams(
    sections=(SectionParams(length=0.1, n_disks=4, pitch_radius=5e-3, backbone_count=1),),
    gravity=(0.0, 0.0, -9.81),
    tendons=(TendonParams(angle_deg=30.0, end_section=1),
             TendonParams(angle_deg=30.0, end_section=1, path="arc", radius=4e-3),
             TendonParams(angle_deg=200.0, end_section=1, kind="rod")))

#: Two sections (4 and 2 disks); tendons through both, through one, from section 2 on.
#: (One pitch radius: where it changed, a straight tendon would cross over diagonally.)
TWO = RobotParams(
    sections=(SectionParams(length=0.1, n_disks=4, pitch_radius=5e-3, backbone_count=1),
              SectionParams(length=0.08, n_disks=2, pitch_radius=5e-3, backbone_count=2)),
    gravity=(0.0, 0.0, -9.81),
    tendons=(TendonParams(angle_deg=60.0, end_section=2),
             TendonParams(angle_deg=60.0, end_section=2, path="arc"),
             TendonParams(angle_deg=-45.0, end_section=1),
             TendonParams(angle_deg=100.0, start_section=2, end_section=2, radius=3e-3),
             TendonParams(angle_deg=150.0, end_section=2, kind="rod")))


@pytest.fixture(scope="module")
def one():
    return build_model(ONE)


@pytest.fixture(scope="module")
def two():
    return build_model(TWO)


def test_one_section_closed_forms(one):
    sec = ONE.sections[0]
    for theta, big_phi in [(0.7, 0.2), (1.4, -2.0), (-0.5, 1.0), (2.5, 3.0)]:
        got = one.tendon_lengths([theta, big_phi])
        a1, a2 = math.radians(30.0), math.radians(200.0)
        want = [straight_form(sec.length, 4, 5e-3, theta, big_phi, a1),
                arc_form(sec.length, 4e-3, theta, big_phi, a1),
                arc_form(sec.length, 5e-3, theta, big_phi, a2)]
        assert_close(got, want, EXACT, f"lengths at {theta, big_phi}")
    # The tendon on the inside of the bend is the shorter one.
    assert one.tendon_lengths([0.5, math.radians(30.0)])[0] < sec.length
    assert one.tendon_lengths([0.5, math.radians(30.0) + math.pi])[0] > sec.length


def test_straight_pose_is_the_spanned_length(two):
    assert_close(two.tendon_lengths(np.zeros(4)), [0.18, 0.18, 0.1, 0.08, 0.18], EXACT,
                 "straight pose")
    assert_close(np.array(two.functions["tendon_lengths_xi"](np.zeros(4), two.p)).ravel(),
                 [0.18, 0.18, 0.1, 0.08, 0.18], EXACT, "straight pose in xi")


def test_distal_tendons_sum_the_sections_they_pass(two):
    (s1, s2) = TWO.sections
    a = [math.radians(t.angle_deg) for t in TWO.tendons]
    # Both sections in one plane: phi_2 = 0, Phi_1 = Phi_2 = Phi.
    for th1, th2, big_phi in [(0.6, 0.9, 0.4), (1.2, -0.4, -2.2), (0.0, 1.0, 1.0)]:
        got = two.tendon_lengths([th1, big_phi, th2, 0.0])
        want = [straight_form(s1.length, 4, 5e-3, th1, big_phi, a[0])
                + straight_form(s2.length, 2, 5e-3, th2, big_phi, a[0]),
                arc_form(s1.length, 5e-3, th1, big_phi, a[1])
                + arc_form(s2.length, 5e-3, th2, big_phi, a[1]),
                straight_form(s1.length, 4, 5e-3, th1, big_phi, a[2]),
                straight_form(s2.length, 2, 3e-3, th2, big_phi, a[3]),
                arc_form(s1.length, 5e-3, th1, big_phi, a[4])
                + arc_form(s2.length, 5e-3, th2, big_phi, a[4])]
        assert_close(got, want, EXACT, f"two sections at {th1, th2, big_phi}")
    # Arc tendons add per section in any planes: Phi_2 = phi_1 + phi_2.
    q = [0.8, 0.3, 1.1, -1.7]
    want = arc_form(s1.length, 5e-3, 0.8, 0.3, a[1]) + arc_form(s2.length, 5e-3, 1.1, -1.4, a[1])
    assert_close(two.tendon_lengths(q)[1], want, EXACT, "arc in two planes")


def test_a_distal_tendon_bends_the_proximal_section(two):
    """Tension on the tendon that ends in section 2 loads section 1's joints too."""
    tau = two.tendon_to_tau([0.3, 0.2, 0.4, 0.1], [1.0, 0.0, 0.0, 0.0, 0.0])
    assert abs(tau[0]) > 1e-3
    # The one that starts at section 2 does no work on section 1's bending (tau_phi_1 is
    # not zero: phi_1 turns section 2's plane, Phi_2 = phi_1 + phi_2); in xi nothing.
    tau = two.tendon_to_tau([0.3, 0.2, 0.4, 0.1], [0.0, 0.0, 0.0, 1.0, 0.0])
    assert abs(tau[0]) < 1e-15 and abs(tau[1] - tau[3]) < 1e-15
    tau_xi = np.array(two.functions["tendon_to_tau_xi"]([0.3, 0.2, 0.4, 0.1],
                                                        [0.0, 0.0, 0.0, 1.0, 0.0], two.p))
    assert np.all(np.abs(tau_xi[:2]) < 1e-15)


def test_jacobian_and_tau_against_finite_differences(two, rng):
    xi_of_q = two.functions["xi_from_q"]
    for _ in range(4):
        q = rng.uniform([0.1, -3.0] * 2, [1.5, 3.0] * 2)
        f = rng.uniform(0.0, 5.0, two.n_tendons)
        jac = two.tendon_jacobian(q)
        assert_close(jac, central_diff(two.tendon_lengths, q), FD, "dL/dq")
        assert_close(two.tendon_to_tau(q, f), -jac.T @ f, EXACT, "tau = -J^T f")
        xi = np.array(xi_of_q(q, np.zeros(4), two.p)[0]).ravel()
        l_xi = lambda v: np.array(two.functions["tendon_lengths_xi"](v, two.p)).ravel()  # noqa
        j_xi = np.array(two.functions["tendon_jacobian_xi"](xi, two.p))
        assert_close(j_xi, central_diff(l_xi, xi), FD, "dL/dxi")
        assert_close(np.array(two.functions["tendon_to_tau_xi"](xi, f, two.p)).ravel(),
                     -j_xi.T @ f, EXACT, "tau_xi")
        a = np.array(two.functions["xi_jacobian"](q, two.p))
        assert_close(jac, j_xi @ a, EXACT, "dL/dq = dL/dxi A")
    # At the straight pose, where xi is regular: finite in xi, and a straight tendon
    # at the base pulls section 1 toward its hole direction.
    j0 = np.array(two.functions["tendon_jacobian_xi"](np.zeros(4), two.p))
    assert np.all(np.isfinite(j0))
    a0 = math.radians(60.0)
    assert_close(j0[0, :2], -5e-3 * np.array([math.cos(a0), math.sin(a0)]), 1e-9, "J_xi at 0")


def test_tendon_input_is_validated(two):
    with pytest.raises(ValueError, match=r"f_tendon must have shape \(5,\)"):
        two.tendon_to_tau(np.zeros(4), np.zeros(6))


def test_subdivided_robot_has_the_same_tip_and_tendons(two):
    sub = build_model(TWO, subdivisions=2)
    assert sub.subdivisions == 2 and sub.n_sections == 4 and sub.nq == 8
    assert sub.robot == TWO.subdivided(2) and sub.n_tendons == TWO.n_tendons
    for th1, ph1, th2, ph2 in [(0.6, 0.3, 0.9, -0.8), (1.3, -2.0, 0.2, 2.5)]:
        q = np.array([th1, ph1, th2, ph2])
        q_sub = np.array([th1 / 2, ph1, th1 / 2, 0.0, th2 / 2, ph2, th2 / 2, 0.0])
        assert_close(sub.fk(q_sub)[-3:], two.fk(q)[-3:], EXACT, "tip")
        assert_close(sub.fk(q_sub)[3:6], two.fk(q)[:3], EXACT, "end of section 1")
        assert_close(sub.tendon_lengths(q_sub), two.tendon_lengths(q), EXACT, "tendons")
        # Same bending energy: k sub-sections of stiffness k n_b E I / L bent theta / k.
        assert_close(sub.functions["potential_energy"](q_sub, sub.p),
                     two.functions["potential_energy"](q, two.p), EXACT, "V")


def test_bad_subdivisions_are_one_clear_error():
    with pytest.raises(ValueError, match="subdivisions = 3 does not divide n_disks = 4 of "
                                         "section 1"):
        build_model(TWO, subdivisions=3)
    with pytest.raises(ValueError, match="subdivisions must be an integer >= 1"):
        build_model(TWO, subdivisions=0)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["single_backbone", "rao2021"])
def test_shipped_tendon_robots_build(name):
    robot = load_robot(name)
    model = build_model(robot)
    lengths = model.tendon_lengths(np.zeros(model.nq))
    spans = [sum(robot.sections[i].length for i in t.section_indices) for t in robot.tendons]
    assert_close(lengths, spans, EXACT, "straight pose")
    m_xi = np.array(model.functions["mass_matrix_xi"](np.zeros(model.nq), model.p))
    assert np.linalg.eigvalsh(m_xi).min() > 0
    m_q = model.mass_matrix(np.array([0.5, 0.3, 0.4, -1.0]))
    assert np.linalg.eigvalsh(m_q).min() > 0
    # One backbone: the straight pose's joint stiffness is E I / L.
    sec = robot.sections[0]
    g = model.functions["gravity_xi"](np.array([1e-3, 0, 0, 0]), model.p)
    if robot.gravity == (0.0, 0.0, 0.0):
        assert_close(float(g[0]), 1e-3 * sec.youngs_modulus * sec.backbone_second_moment
                     / sec.length, 1e-9, "stiffness of one backbone")


def test_backbone_count_enters_mass_and_stiffness(one):
    """V of the straight robot under g = -9.81 z is g sum m z; bending is n_b E I theta^2 / 2L."""
    sec = ONE.sections[0]
    n_b, length = sec.backbone_count, sec.length
    line = n_b * sec.density * sec.backbone_area * length
    disks = sum(sec.disk_mass * k * length / 4 for k in range(1, 5))
    assert_close(one.potential_energy([0.0, 0.0]), 9.81 * (line * length / 2 + disks), EXACT, "V")
    ei = sec.youngs_modulus * sec.backbone_second_moment
    p0 = RobotParams(sections=ONE.sections, gravity=(0.0, 0.0, 0.0),
                     tendons=ONE.tendons).to_vector()  # same structure, no gravity
    assert_close(float(one.functions["potential_energy"]([0.6, 1.0], p0)),
                 n_b * ei * 0.36 / (2 * length), EXACT, "bending")


def test_straight_lengths_are_the_polylines_through_the_holes(rng):
    """The section-local sum of segments against the holes placed in the base frame.

    Three sections, the middle one without disks and with another pitch radius (the
    segments across it and across the change of radius are diagonal).
    """
    import casadi as ca

    from contirobot_casadi import tendons as tdn
    from contirobot_casadi.parameters import SymbolicParams

    robot = RobotParams(
        sections=(SectionParams(length=0.1, n_disks=3, pitch_radius=5e-3, backbone_count=1),
                  SectionParams(length=0.05, n_disks=0, pitch_radius=4e-3, backbone_count=1),
                  SectionParams(length=0.08, n_disks=2, pitch_radius=6e-3, backbone_count=1)),
        tendons=(TendonParams(angle_deg=40.0, end_section=3),
                 TendonParams(angle_deg=-100.0, start_section=2, end_section=3),
                 TendonParams(angle_deg=10.0, end_section=1, radius=2e-3)))
    n = robot.n_sections
    xi = ca.SX.sym("xi", 2 * n)
    pv = SymbolicParams(ca.DM(robot.to_vector()), n, robot.backbone_counts)
    lengths = ca.Function("l", [xi], [tdn.xi_tendon_lengths(xi, pv, robot)])
    frames = tdn.disk_frames(xi, pv, robot.disks)
    polylines = []
    for t in robot.tendons:
        a = math.radians(t.angle_deg)
        pts = tdn.holes(t, pv, ca.SX(math.cos(a)), ca.SX(math.sin(a)), frames)
        polylines.append(sum((ca.norm_2(b - c) for c, b in zip(pts[:-1], pts[1:])), ca.SX(0)))
    poly = ca.Function("poly", [xi], [ca.vertcat(*polylines)])
    for x in [np.zeros(2 * n)] + [rng.uniform(-1.2, 1.2, 2 * n) for _ in range(4)]:
        assert_close(np.array(lengths(x)).ravel(), np.array(poly(x)).ravel(), EXACT,
                     "local sums vs base-frame holes")
    # Straight: the diagonal segments across the disk-less section and the radius change.
    diag = math.hypot(0.05 + 0.08 / 2, 6e-3 - 5e-3)
    assert_close(float(lengths(np.zeros(2 * n))[0]), 0.1 + diag + 0.04, EXACT, "straight")


def test_rod_sliding_and_backbone_count_in_the_mass_matrix(one):
    """M (built from lumped points in xi) against the kinetic energy built in q.

    KE is quadratic in qd, so M_ij = KE(e_i + e_j) - KE(e_i) - KE(e_j) exactly; the
    rod's sliding ``1/2 rho A L Ldot^2`` is in both, the massless tendons in neither.
    """
    q = np.array([0.7, 0.4])
    eye = np.eye(2)
    ke = [[one.kinetic_energy(q, eye[i] + eye[j]) - one.kinetic_energy(q, eye[i])
           - one.kinetic_energy(q, eye[j]) for j in range(2)] for i in range(2)]
    m = one.mass_matrix(q)
    assert_close(m, ke, 1e-9, "M vs KE")
    # The same robot with the rod made a (massless) tendon lacks exactly the rod's sliding.
    sec = ONE.sections[0]
    rod = one.tendon_jacobian(q)[2]
    slide = sec.density * sec.backbone_area * sec.length * np.outer(rod, rod)
    cable = ONE.tendons[2].__class__(angle_deg=200.0, end_section=1, path="arc")
    massless = build_model(RobotParams(sections=ONE.sections, gravity=ONE.gravity,
                                       tendons=ONE.tendons[:2] + (cable,)))
    assert_close(m - massless.mass_matrix(q), slide, EXACT, "rod sliding", scale=np.abs(m).max())
    assert np.abs(slide).max() > 1e-6 * np.abs(m).max()
