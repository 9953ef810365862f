"""Statics against closed forms: exact arcs, the virtual-work equation of a straight tendon,
Euler-Bernoulli's cantilever and the Ritz error of piecewise constant curvature."""
import dataclasses
import math

import casadi as ca
import numpy as np
import pytest
from tolerances import EXACT, assert_close

from contirobot_casadi import RobotParams, SectionParams, build_model
from contirobot_casadi.parameters import BackboneParams, TendonParams
from contirobot_casadi.statics import StaticsNotConverged, solve_statics, statics_functions

#: Relative precision of a Newton solution against a closed form: the balance is solved
#: to RESIDUAL_TOLERANCE (1e-9) of its largest term, and Newton's last steps are
#: quadratic, so the solutions agree to round-off of the conditioning (~1e-14).
SOLVED = 1e-12


def section(length=0.2, n_disks=10, diameter=1.4e-3, youngs_modulus=54e9, pitch_radius=0.01):
    """A single-backbone NiTi section without disk masses (Rao et al. 2021's values)."""
    bb = BackboneParams.round(diameter, count=1, youngs_modulus=youngs_modulus,
                              density=6450.0)
    return SectionParams.with_backbone(bb, length=length, n_disks=n_disks,
                                       pitch_radius=pitch_radius, disk_mass=0.0,
                                       disk_inertia=0.0)


def robot(sections, tendons=()):
    return RobotParams(sections=tuple(sections), gravity=(0.0, 0.0, 0.0), tendons=tuple(tendons))


def ei(sec):
    return sec.backbone.flexural_rigidity


def plane(alpha):
    """The unit bending axis (-sin a, cos a, 0) of a bend toward the angle a."""
    return np.array([-math.sin(alpha), math.cos(alpha), 0.0])


def thetas_and_planes(model, q):
    """Per section, theta_i and the absolute bending plane Phi_i (wrapped)."""
    q = np.asarray(q)
    big_phi = np.cumsum(q[1::2])
    return q[0::2], np.angle(np.exp(1j * big_phi))


@pytest.fixture(scope="module")
def one_arc_tendon():
    alpha = math.radians(30.0)
    rb = robot([section()], [TendonParams(angle_deg=30.0, end_section=1, path="arc")])
    return build_model(rb), alpha


def test_pure_tip_moment_bends_an_exact_arc():
    """A moment m about (-sin a, cos a, 0) bends every section into one arc: theta_i =
    m L_i / (n_b E I)_i in the plane a (the internal moment is m everywhere)."""
    secs = [section(length=0.2), section(length=0.15, diameter=1.0e-3)]
    alpha, m = math.radians(-40.0), 0.004
    for n in (1, 2):
        model = build_model(robot(secs[:n]))
        q = model.statics([], tip_moment=m * plane(alpha))
        theta, big_phi = thetas_and_planes(model, q)
        assert_close(theta, [m * s.length / ei(s) for s in secs[:n]], SOLVED, f"theta n={n}")
        assert_close(big_phi, [alpha] * n, SOLVED, f"plane n={n}")


def test_backbone_count_multiplies_the_stiffness():
    """Four backbones (the paper's robot): theta = m L / (4 E I_a)."""
    sec = SectionParams()
    model = build_model(RobotParams(sections=(sec,), gravity=(0.0, 0.0, 0.0)))
    q = model.statics([0.0, 0.0, 0.0], tip_moment=(0.0, 1e-3, 0.0))
    expected = 1e-3 * sec.length / (4 * sec.youngs_modulus * sec.backbone_second_moment)
    assert_close(q, [expected, 0.0], SOLVED, "paper section")


def test_one_arc_tendon_bends_an_exact_arc(one_arc_tendon):
    """An arc tendon shortens by r theta cos(Phi - a): the balance EI theta / L = f r."""
    model, alpha = one_arc_tendon
    sec = model.robot.sections[0]
    for f in (0.5, 4.0):
        q = model.statics([f])
        theta, big_phi = thetas_and_planes(model, q)
        assert_close(theta, [f * sec.pitch_radius * sec.length / ei(sec)], SOLVED, "theta")
        assert_close(big_phi, [alpha], SOLVED, "plane")


def test_distal_arc_tendon_bends_every_section_it_passes():
    """From the base to the tip of section 2: each section sees the same tension at its
    own radius, theta_i = f r_i L_i / EI_i, all in the tendon's plane."""
    secs = [section(length=0.2, pitch_radius=0.01),
            section(length=0.12, diameter=1.1e-3, pitch_radius=0.008)]
    model = build_model(robot(secs, [TendonParams(angle_deg=210.0, end_section=2,
                                                  path="arc")]))
    q = model.statics([3.0])
    theta, big_phi = thetas_and_planes(model, q)
    assert_close(theta, [3.0 * s.pitch_radius * s.length / ei(s) for s in secs], SOLVED,
                 "theta")
    assert_close(np.angle(np.exp(1j * (big_phi - math.radians(210.0)))), [0.0, 0.0],
                 SOLVED, "plane", scale=1.0)
    # A tendon that starts in section 2 leaves section 1 straight.
    model = build_model(robot(secs, [TendonParams(angle_deg=0.0, start_section=2,
                                                  end_section=2, path="arc")]))
    theta, _ = thetas_and_planes(model, model.statics([3.0]))
    assert_close(theta, [0.0, 3.0 * secs[1].pitch_radius * secs[1].length / ei(secs[1])],
                 SOLVED, "proximal section of a distal tendon")


def straight_tendon_theta(f, ei_, length, r, m):
    """Solve EI theta / L = -f dl/dtheta, l = 2 m (L/theta - r) sin(theta / 2m), by Newton.

    The tendon runs straight between the holes of the base plate and the m disks, each
    chord spanning theta/m of an arc of radius L/theta - r (the holes on the inside).
    """
    def g(t):
        h = t / (2 * m)
        dl = 2 * m * (-length / t ** 2 * math.sin(h) + (length / t - r) * math.cos(h) / (2 * m))
        return ei_ * t / length + f * dl

    t = f * r * length / ei_  # the arc tendon's answer is close
    for _ in range(50):
        d = 1e-7 * t
        step = g(t) / ((g(t + d) - g(t - d)) / (2 * d))
        t -= step
        if abs(step) < 1e-15 * t:
            break
    return t


@pytest.mark.parametrize("m", [1, 3, 10])
def test_straight_tendon_matches_the_virtual_work_equation(m):
    sec = section(n_disks=m)
    model = build_model(robot([sec], [TendonParams(angle_deg=90.0, end_section=1)]))
    # Loads below the tension at which the straight pose loses its stiffness
    # (m = 1: EI/L - f L/12 < 0 at 5 N, where Newton from straight may find the unstable
    # branch bent away from the tendon).
    for f in (1.0, 2.5):
        q = model.statics([f])
        theta, big_phi = thetas_and_planes(model, q)
        expected = straight_tendon_theta(f, ei(sec), sec.length, sec.pitch_radius, m)
        # The scalar Newton's central differences leave ~1e-10 in its root.
        assert_close(theta, [expected], 1e-9, f"theta m={m} f={f}")
        assert_close(big_phi, [math.pi / 2], SOLVED, "plane")


@pytest.mark.parametrize("n", [1, 2, 4, 8])
def test_cantilever_tip_error_is_the_ritz_error_of_pcc(n):
    """A small tip load F on a cantilever of n constant-curvature sections of L/n.

    Linearised, section i (midpoint s_i) turns the tip by theta_i and moves it sideways by
    theta_i (L - s_i); minimising sum EI theta_i^2 / (2 l) - F sum theta_i (L - s_i) gives
    theta_i / l = F (L - s_i) / EI: each section's curvature is the segment average of the
    exact (linear) moment, and the tip deflection is the midpoint rule of
    (F/EI) int (L - s)^2 ds = F L^3 / (3 EI) = delta, whose error is -sum l^3 g''/24 with
    g'' = 2: delta_n = delta (1 - 1 / (4 n^2)).  (So the error is delta / (4 n^2), not the
    delta / (3 n^2) the issue text gives: n = 1 already shows 3/4 of delta.)
    The load keeps the bend ~1e-6 rad, where the geometric nonlinearity is ~1e-12.
    """
    length = 0.3
    sec = section(length=length / n, n_disks=0, pitch_radius=1e-3)
    model = build_model(robot([sec] * n))
    force = 1e-6 * ei(sec) / length ** 2
    solution = solve_statics(model, [], tip_force=(force, 0.0, 0.0))
    delta = force * length ** 3 / (3 * ei(sec))
    err = (solution.tip[0] - delta) / delta
    assert abs(err - (-1.0 / (4 * n * n))) < 1e-9, (n, err)
    assert solution.tip[1] == pytest.approx(0.0, abs=1e-18)


def test_a_tip_force_that_carries_the_weight_leaves_it_straight():
    """Gravity is in V: a tip force that carries the weight of the one disk (at the tip) of
    a robot with a nearly massless backbone leaves it straight; without it, it sags."""
    sec = SectionParams.with_backbone(
        BackboneParams.round(1.4e-3, count=1, youngs_modulus=54e9, density=1e-9),
        length=0.2, n_disks=1, pitch_radius=0.01, disk_mass=0.05, disk_inertia=0.0)
    g = np.array([0.0, 9.81, 0.0])
    rb = RobotParams(sections=(sec,), gravity=tuple(g), tendons=())
    model = build_model(rb)
    sol = solve_statics(model, [], tip_force=-0.05 * g)
    # The backbone's own weight (density 1e-9) bends it by ~1e-14 rad.
    assert abs(sol.q[0]) < 1e-12
    sol = solve_statics(model, [])
    assert sol.tip[1] > 0  # it sags along gravity


@pytest.mark.parametrize("disk_mass", np.linspace(0.048, 0.053, 8))
def test_sagging_under_gravity_alone_converges(disk_mass):
    """Under gravity alone, bending and weight balance: the sum of their generalised forces
    cannot be its own yardstick (it would accept only an exactly zero residual, which
    rounding gives or not depending on the disk's mass).  The equilibrium is checked with
    the dynamics' ``G`` (bending and gravity from the dynamics code, not the statics')."""
    sec = SectionParams.with_backbone(
        BackboneParams.round(1.4e-3, count=1, youngs_modulus=54e9, density=1e-9),
        length=0.2, n_disks=1, pitch_radius=0.01, disk_mass=float(disk_mass),
        disk_inertia=0.0)
    rb = RobotParams(sections=(sec,), gravity=(0.0, 9.81, 0.0), tendons=())
    model = build_model(rb)
    sol = solve_statics(model, [])
    weight_moment = disk_mass * 9.81 * sec.length  # the weight's moment scale [N m]
    g_q = np.array(model.functions["gravity"](sol.q, model.p)).ravel()
    assert np.max(np.abs(g_q)) <= 1e-9 * weight_moment
    assert sol.tip[1] > 0


def test_solution_reports_tip_lengths_and_residual(one_arc_tendon):
    model, alpha = one_arc_tendon
    sol = solve_statics(model, [2.0])
    assert_close(sol.tip, model.fk(sol.q)[-3:], EXACT, "tip")
    assert_close(sol.tendon_lengths, model.tendon_lengths(sol.q), EXACT, "lengths")
    sec = model.robot.sections[0]
    theta = sol.q[0]
    assert sol.tendon_lengths[0] == pytest.approx(sec.length - sec.pitch_radius * theta,
                                                  rel=1e-14)
    assert sol.residual_norm <= 1e-9 * 2.0 * sec.pitch_radius
    assert set(sol.as_dict()) == {"tip", "q", "tendon_lengths"}


def test_non_convergence_raises_with_the_residual():
    """A backbone without stiffness has no equilibrium under a tension."""
    limp = section(youngs_modulus=0.0)
    model = build_model(robot([limp], [TendonParams(angle_deg=0.0, end_section=1,
                                                    path="arc")]))
    with pytest.raises(StaticsNotConverged, match="residual norm 1.000e-02 N m") as info:
        model.statics([1.0])
    assert isinstance(info.value, ValueError) and "\n" not in str(info.value)
    assert info.value.residual_norm == pytest.approx(1.0 * limp.pitch_radius)


@pytest.mark.parametrize("kwargs, match", [
    ({"tensions": [1.0, 2.0]}, r"tensions must have shape \(1,\)"),
    ({"tensions": ["a"]}, "tensions must be a vector of 1 numbers"),
    ({"tensions": [math.nan]}, r"tensions\[0\] is not finite"),
    ({"tensions": [-1.0]}, r"tensions\[0\] is -1 N: tendon 1 can only pull"),
    ({"tensions": [1.0], "tip_force": (1.0, 2.0)}, r"tip_force must have shape \(3,\)"),
    ({"tensions": [1.0], "tip_moment": (0, math.inf, 0)}, r"tip_moment\[1\] is not finite"),
    ({"tensions": [1.0], "q0": (0.0,)}, r"q0 must have shape \(2,\)"),
])
def test_bad_inputs_raise_one_line(one_arc_tendon, kwargs, match):
    model, _ = one_arc_tendon
    with pytest.raises(ValueError, match=match) as info:
        model.statics(**kwargs)
    assert "\n" not in str(info.value)


def test_rods_may_push():
    model = build_model(RobotParams(sections=(SectionParams(),), gravity=(0.0, 0.0, 0.0)))
    q_pull = model.statics([1.0, 0.0, 0.0])
    q_push = model.statics([-1.0, 0.0, 0.0])
    assert q_pull[0] == pytest.approx(q_push[0], rel=1e-12)
    assert abs(abs(q_push[1] - q_pull[1]) - math.pi) < 1e-12  # the opposite plane


def test_initial_guess_reaches_the_same_equilibrium(one_arc_tendon):
    model, _ = one_arc_tendon
    q_straight = model.statics([2.0])
    q_guess = model.statics([2.0], q0=[0.5, 1.0])
    assert_close(q_guess, q_straight, SOLVED, "from a guess")


def test_symbolic_statics_function_has_the_documented_signature(one_arc_tendon):
    model, _ = one_arc_tendon
    fns = statics_functions(model)
    f = fns["statics"]
    assert [f.name_in(i) for i in range(f.n_in())] == ["f_tendon", "F_tip", "M_tip", "q0", "p"]
    assert [f.name_out(i) for i in range(f.n_out())] == ["q", "residual", "scale"]
    q, res, scale = f([1.5], [0, 0, 0], [0, 0, 0], [0, 0], model.p)
    assert_close(np.array(q).ravel(), model.statics([1.5]), EXACT, "function vs method")
    r, s = fns["statics_residual"](q, [1.5], [0, 0, 0], [0, 0, 0], model.p)
    assert_close(np.array(r).ravel(), np.array(res).ravel(), EXACT, "residual",
                 scale=float(scale))


def test_generated_c_statics_equals_the_symbolic_function(compiled2, model2):
    """contirobot_statics in the default robot's library against the symbolic Function."""
    header = compiled2.build.header.read_text()
    assert "contirobot_statics: static equilibrium" in header
    assert "int contirobot_statics_residual(const casadi_real** arg" in header
    sym = statics_functions(model2)
    args = ([1.0, 0.0, 0.3, 0.0, 0.0, 2.0], [0.01, -0.02, 0.0], [0.0, 1e-3, 0.0],
            [0.2, 0.1, 0.3, -0.4], model2.p)
    for name in ("statics", "statics_residual"):
        ext = compiled2.functions[name]
        a = args if name == "statics" else ([0.2, 0.1, 0.3, -0.4],) + args[:3] + (model2.p,)
        for out_c, out_s in zip(ext(*a), sym[name](*a)):
            assert_close(np.array(out_c), np.array(out_s), EXACT, f"C {name}")
    # and the compiled model solves through its library
    assert_close(compiled2.statics(args[0], args[1], args[2]),
                 model2.statics(args[0], args[1], args[2]), EXACT, "compiled statics")


def test_balance_terms_against_their_jacobians(rng):
    """The residual's reverse-sweep terms equal the textbook products: G = dV/dxi,
    (dL/dxi)^T f, -J^T F and -J_w^T M, J_w's columns vee(dR/dxi_k R^T) of the tip frame."""
    from contirobot_casadi.robot_files import load_robot
    from contirobot_casadi.statics import angular_jacobian, tip_rotation_xi

    model = build_model(dataclasses.replace(load_robot("rao2021"), gravity=(1.0, -9.81, 2.0)))
    xi_s = ca.SX.sym("xi", model.nq)
    rot = tip_rotation_xi(xi_s)
    jw = ca.Function("jw", [xi_s], [angular_jacobian(rot, xi_s)])
    res = statics_functions(model)["statics_residual"]
    for _ in range(3):
        q = rng.uniform(-1.0, 1.0, model.nq)
        xi = np.array(model.functions["xi_from_q"](q, np.zeros(model.nq), model.p)[0]).ravel()
        f, force, moment = rng.uniform(0, 3, 6), rng.normal(size=3), rng.normal(size=3) * 0.01
        # gravity_xi is dV/dxi of the dynamics, built by its own chain rule.
        expected = (np.array(model.functions["gravity_xi"](xi, model.p)).ravel()
                    + np.array(model.functions["tendon_jacobian_xi"](xi, model.p)).T @ f
                    - np.array(model.functions["jacobian_xi"](xi, model.p))[-3:].T @ force
                    - np.array(jw(xi)).T @ moment)
        got = np.array(res(q, f, force, moment, model.p)[0]).ravel()
        assert_close(got, expected, EXACT, "balance")


def test_subdivisions_leave_a_tension_only_equilibrium_unchanged():
    """With tensions only (no gravity, no tip load) a straight tendon's length is a sum of
    chords, each depending on one inter-disk arc only, so the balance separates per arc
    and equal arcs of a section balance alike: k subdivisions give the same shape as one
    arc per section.  A tip force breaks this (the moment then varies along the section)."""
    from contirobot_casadi.robot_files import load_robot

    rao = load_robot("rao2021")
    coarse, fine = build_model(rao), build_model(rao, subdivisions=2)
    tensions = [3.0, 0.0, 0.5, 0.0, 2.0, 0.0]
    a, b = solve_statics(coarse, tensions), solve_statics(fine, tensions)
    assert_close(b.tip, a.tip, 1e-12, "tip")
    assert_close(b.tendon_lengths, a.tendon_lengths, 1e-12, "lengths")
    a, b = (solve_statics(m, tensions, tip_force=(0.0, 0.0, -0.5)) for m in (coarse, fine))
    assert np.max(np.abs(b.tip - a.tip)) > 1e-4
