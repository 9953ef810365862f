"""Closed-form reference cases to test the model against (cf. PyElastica's analytic systems).

Every function here is derived by hand from the PCC geometry (derivations in the
docstrings), independently of :mod:`contirobot_casadi.kinematics` and
:mod:`contirobot_casadi.dynamics`.  They are valid for ``|theta| >= 1e-3``
(the closed forms cancel catastrophically below), and the straight pose has
its own limit functions.
"""

from __future__ import annotations

import math

import numpy as np

from .parameters import N_BACKBONES, SectionParams


def single_section_fk(length: float, theta: float, phi: float) -> np.ndarray:
    """End point (3,) [m] of one section: ``(L/theta)[cos phi (1-cos theta),
    sin phi (1-cos theta), sin theta]``."""
    r = length / theta
    return np.array([r * math.cos(phi) * (1 - math.cos(theta)),
                     r * math.sin(phi) * (1 - math.cos(theta)), r * math.sin(theta)])


def _dtheta_sq(s: float, length: float, theta: float) -> float:
    """|dX(s)/dtheta|^2 of the point at arc length s:
    (s^4/L^2)(u^2 + 2 - 2 cos u - 2 u sin u)/u^4, u = s theta / L."""
    u = s * theta / length
    return s ** 4 / length ** 2 * (u * u + 2 - 2 * math.cos(u) - 2 * u * math.sin(u)) / u ** 4


def _dphi_sq(s: float, length: float, theta: float) -> float:
    """|dX(s)/dphi|^2: the point circles the z axis at radius s (1 - cos u)/u."""
    u = s * theta / length
    return (s * (1 - math.cos(u)) / u) ** 2


def single_section_mass_matrix(sec: SectionParams, theta: float, phi: float) -> np.ndarray:
    """``M`` (2, 2) of one section with its disks, for ``tendon_spacing = 2 pi / 3``.

    Backbones: ``n_b rho A int_0^L |dX/dq|^2 ds`` with
    ``int |dX/dtheta|^2 ds = (L^3/theta^4)(theta^2/3 + 2 - 4 sin(theta)/theta + 2 cos theta)``
    and ``int |dX/dphi|^2 ds = (L^3/theta^2)(3/2 - 2 sin(theta)/theta + sin(2 theta)/(4 theta))``;
    tendon sliding ``rho A L r_d^2 (3/2, 3 theta^2/2)`` (the sums of cos^2 and sin^2 over
    three tendons 120 deg apart); disks as point masses.

    Rotation: the physical frame at ``u = theta s / L`` is ``Rz(phi) Ry(u) Rz(-phi)``, whose
    angular velocity is ``omega = (s thetad / L) n + phid (e_z - t)`` with
    ``n = (-sin phi, cos phi, 0)`` and the axis ``t = Rz(phi) (sin u, 0, cos u)``
    (differentiate ``R R^T``); so ``|omega|^2 = (s thetad/L)^2 + 2 (1 - cos u) phid^2``,
    ``omega . t = (cos u - 1) phid``, and ``n . (e_z - t) = 0``.  A body of inertia
    ``diag(I, I, I_p)`` has ``1/2 [I (|omega|^2 - (omega.t)^2) + I_p (omega.t)^2]``: a disk
    adds ``I_D (k/m)^2`` on theta and ``I_D sin^2 u + I_p (1 - cos u)^2`` on phi; the
    backbones (``I = rho I_a``, ``I_p = 2 rho I_a`` per unit length) add
    ``n_b rho I_a L / 3`` on theta and
    ``n_b rho I_a L int_0^1 (1 - cos u)(3 - cos u) dsigma
    = n_b rho I_a L (7/2 - 4 sin(theta)/theta + sin(2 theta)/(4 theta))`` on phi.
    The cross terms vanish.
    """
    if abs(sec.tendon_spacing - 2 * math.pi / 3) > 1e-12:
        raise ValueError("single_section_mass_matrix needs tendon_spacing = 2 pi / 3")
    length, t = sec.length, theta
    rho_a = sec.density * sec.backbone_area
    rho_i = sec.density * sec.backbone_second_moment
    i_tt = length ** 3 / t ** 4 * (t * t / 3 + 2 - 4 * math.sin(t) / t + 2 * math.cos(t))
    i_pp = length ** 3 / t ** 2 * (1.5 - 2 * math.sin(t) / t + math.sin(2 * t) / (4 * t))
    m_tt = N_BACKBONES * (rho_a * i_tt + rho_i * length / 3) + rho_a * length * sec.pitch_radius ** 2 * 1.5
    spin = 3.5 - 4 * math.sin(t) / t + math.sin(2 * t) / (4 * t)
    m_pp = N_BACKBONES * (rho_a * i_pp + rho_i * length * spin) \
        + rho_a * length * sec.pitch_radius ** 2 * 1.5 * t * t
    for k in range(1, sec.n_disks + 1):
        s = k * length / sec.n_disks
        u = k * t / sec.n_disks
        m_tt += sec.disk_mass * _dtheta_sq(s, length, t) + sec.disk_inertia * (k / sec.n_disks) ** 2
        m_pp += sec.disk_mass * _dphi_sq(s, length, t) + sec.disk_inertia * math.sin(u) ** 2 \
            + sec.polar_inertia * (1 - math.cos(u)) ** 2
    return np.diag([m_tt, m_pp])


def straight_section_mass_matrix(sec: SectionParams) -> np.ndarray:
    """The ``theta -> 0`` limit of :func:`single_section_mass_matrix`:
    ``int |dX/dtheta|^2 ds = L^3/20``, and nothing moves with ``phi`` (it is singular)."""
    length = sec.length
    rho_a = sec.density * sec.backbone_area
    rho_i = sec.density * sec.backbone_second_moment
    m_tt = N_BACKBONES * (rho_a * length ** 3 / 20 + rho_i * length / 3) \
        + rho_a * length * sec.pitch_radius ** 2 * 1.5
    for k in range(1, sec.n_disks + 1):
        s = k * length / sec.n_disks
        m_tt += sec.disk_mass * s ** 4 / (4 * length ** 2) + sec.disk_inertia * (k / sec.n_disks) ** 2
    return np.diag([m_tt, 0.0])


def single_section_gravity(sec: SectionParams, gravity: np.ndarray, theta: float,
                           phi: float) -> np.ndarray:
    """``G`` (2,) [N m] of one section: bending ``n_b E I_a theta / L`` plus gravity.

    ``int_0^L X ds = [cos phi a, sin phi a, b]`` with ``a = L^2 (theta - sin theta)/theta^2``,
    ``b = L^2 (1 - cos theta)/theta^2``; disks add ``-m_D g . X(s_k)``.
    """
    gx, gy, gz = (float(v) for v in gravity)
    length, t = sec.length, theta
    mass_line = N_BACKBONES * sec.density * sec.backbone_area
    a = length ** 2 * (t - math.sin(t)) / t ** 2
    da = length ** 2 * ((1 - math.cos(t)) * t - 2 * (t - math.sin(t))) / t ** 3
    db = length ** 2 * (t * math.sin(t) - 2 * (1 - math.cos(t))) / t ** 3
    g_radial = gx * math.cos(phi) + gy * math.sin(phi)
    g_tangent = -gx * math.sin(phi) + gy * math.cos(phi)
    g_t = N_BACKBONES * sec.youngs_modulus * sec.backbone_second_moment * t / length \
        - mass_line * (g_radial * da + gz * db)
    g_p = -mass_line * g_tangent * a
    for k in range(1, sec.n_disks + 1):
        s = k * length / sec.n_disks
        u = s * t / length
        # X(s) = s [cos phi (1-cos u)/u, sin phi (1-cos u)/u, sin u / u], u = s theta / L
        dr = s * s / length * (u * math.sin(u) - (1 - math.cos(u))) / u ** 2
        dz = s * s / length * (u * math.cos(u) - math.sin(u)) / u ** 2
        g_t -= sec.disk_mass * (g_radial * dr + gz * dz)
        g_p -= sec.disk_mass * g_tangent * s * (1 - math.cos(u)) / u
    return np.array([g_t, g_p])


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` about the unit ``axis``:
    ``cos a I + sin a [n]x + (1 - cos a) n n^T``."""
    n = np.asarray(axis, dtype=float)
    nx = np.array([[0, -n[2], n[1]], [n[2], 0, -n[0]], [-n[1], n[0], 0]])
    return math.cos(angle) * np.eye(3) + math.sin(angle) * nx \
        + (1 - math.cos(angle)) * np.outer(n, n)


def end_disk_chain_energy(q: np.ndarray, qd: np.ndarray, disk_inertia: float,
                          polar_inertia: float) -> float:
    """Rotational kinetic energy [J] of one disk at the end of every section of a chain.

    In the frame at its base, section ``i`` turns its end by ``theta_i`` about
    ``n_i = (-sin Phi_i, cos Phi_i, 0)``, ``Phi_i = sum_{k<=i} phi_k`` (the physical
    frame); by the single-section result (:func:`single_section_mass_matrix`) this
    adds ``thetad_i n_i + Phid_i (e_z - t_i)`` to the angular velocity, ``t_i`` the
    turned axis.  Rotated into the base frame and summed, base to tip; each disk
    has ``1/2 omega^T R diag(I_D, I_D, I_p) R^T omega``.
    """
    rot, omega = np.eye(3), np.zeros(3)
    big_phi = big_phid = 0.0
    energy = 0.0
    for i in range(len(q) // 2):
        th, thd = q[2 * i], qd[2 * i]
        big_phi += q[2 * i + 1]
        big_phid += qd[2 * i + 1]
        n = np.array([-math.sin(big_phi), math.cos(big_phi), 0.0])
        t = np.array([math.cos(big_phi) * math.sin(th), math.sin(big_phi) * math.sin(th),
                      math.cos(th)])
        omega = omega + rot @ (thd * n + big_phid * (np.array([0.0, 0.0, 1.0]) - t))
        rot = rot @ _axis_angle(n, th)
        inertia = rot @ np.diag([disk_inertia, disk_inertia, polar_inertia]) @ rot.T
        energy += 0.5 * omega @ inertia @ omega
    return float(energy)


def end_disk_chain_mass_matrix(q: np.ndarray, disk_inertia: float, polar_inertia: float
                               ) -> np.ndarray:
    """``M`` (2n, 2n) of :func:`end_disk_chain_energy`, exactly (the energy is quadratic
    in ``qd``: ``M_ij = T(e_i + e_j) - T(e_i) - T(e_j)``)."""
    nq = len(q)
    eye = np.eye(nq)
    t = [end_disk_chain_energy(q, eye[i], disk_inertia, polar_inertia) for i in range(nq)]
    return np.array([[end_disk_chain_energy(q, eye[i] + eye[j], disk_inertia, polar_inertia)
                      - t[i] - t[j] if i != j else 2 * t[i] for j in range(nq)]
                     for i in range(nq)])


def compliance_steady_state(k_p: float, k_e: float, x_d: float, x_e: float
                            ) -> tuple[float, float]:
    """Compliance control at rest against a wall (paper eqs. 13-14).

    Returns ``(x_ss, F_ss)`` with ``x_ss = (k_p x_d + k_e x_e)/(k_p + k_e)`` [m]
    and ``F_ss = k_p k_e/(k_p + k_e) (x_d - x_e)`` [N].
    """
    return (k_p * x_d + k_e * x_e) / (k_p + k_e), k_p * k_e / (k_p + k_e) * (x_d - x_e)
