"""Symbolic Euler-Lagrange dynamics: energies, M, C, G (paper eqs. 7-10, corrected: docs/MODEL.md).

``M(q) qdd + C(q, qd) qd + G(q) + D qd = tau - J(q)^T F_e``.

Arc-length integrals use Gauss-Legendre quadrature with ``n_quad`` points per
section.  ``M`` is assembled as a sum of ``J_k^T J_k`` products at the quadrature
points and disks (leaner than differentiating the kinetic energy twice); the
kinetic energy is built separately from point velocities, so that the tests can
check ``M = d^2 KE / d qd^2`` against an independent expression.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from . import kinematics as kin
from .parameters import N_BACKBONES, SymbolicParams


@dataclass(frozen=True)
class ArcSamples:
    """Where the dynamics sample each section: quadrature points and disks.

    Attributes
    ----------
    quad_s : tuple of ndarray
        Per section, quadrature nodes as fractions of the section length.
    quad_w : tuple of ndarray
        Per section, quadrature weights as fractions of the section length.
    disk_s : tuple of ndarray
        Per section, disk positions ``k / m_i``, ``k = 1..m_i``, as fractions.
    """

    quad_s: tuple[np.ndarray, ...]
    quad_w: tuple[np.ndarray, ...]
    disk_s: tuple[np.ndarray, ...]

    @classmethod
    def build(cls, disks: tuple[int, ...], n_quad: int) -> "ArcSamples":
        """Gauss-Legendre nodes on [0, 1] and disk fractions for each section."""
        xi, w = np.polynomial.legendre.leggauss(n_quad)
        s, ws = 0.5 * (xi + 1.0), 0.5 * w
        return cls(quad_s=(s,) * len(disks), quad_w=(ws,) * len(disks),
                   disk_s=tuple(np.arange(1, m + 1) / m if m else np.zeros(0) for m in disks))


def _point(q: ca.SX, pv: SymbolicParams, frames, i: int, frac: float) -> ca.SX:
    return kin.point_on_section(q, pv, i, frac * pv.section(i).length, frames)


@dataclass(frozen=True)
class LumpedInertia:
    """The robot's inertia as weighted points plus constant joint inertias.

    The kinetic energy is ``1/2 sum_k w_k |y_k'|^2 + 1/2 qd^T diag(r) qd`` where
    each ``y_k(q)`` is a point (a quadrature node or a disk, 3-vector) or a
    secondary-backbone length (scalar), and ``r`` holds the rotational terms
    whose coefficients do not depend on ``q``.  For such a system the
    Christoffel symbols reduce to ``C = sum_k w_k J_k^T Jdot_k`` (a standard
    identity; the test compares it with the Christoffel sum of dM/dq), which
    is far leaner than differentiating ``M``.

    Attributes
    ----------
    points : list of (SX, SX)
        ``(w_k, y_k)``: weight [kg] and point [m] or length [m].
    gravity_points : list of (SX, SX)
        ``(m_k, y_k)``: the masses gravity acts on [kg] and their positions [m].
    joint_inertia : SX (2n,)
        The constant diagonal ``r`` [kg m^2].
    section_points : tuple of tuples of (SX, SX)
        The mass points ``(m_k, x_k)`` of each section (quadrature nodes and disks).
    tendons : tuple of (SX, SX)
        ``(w, L_ij)``: the sliding secondary backbones.
    frames : list of (SX, SX)
        ``(R, o)`` at the base and at the end of every section.
    """

    points: tuple
    gravity_points: tuple
    joint_inertia: ca.SX
    section_points: tuple = ()
    tendons: tuple = ()
    frames: tuple = ()


def lumped_inertia(q: ca.SX, pv: SymbolicParams, samples: ArcSamples) -> LumpedInertia:
    """Quadrature nodes, disks and tendons of every section as a :class:`LumpedInertia`."""
    frames = kin.section_frames(q, pv)
    lengths = kin.tendon_lengths(q, pv)
    pts, grav, rot, per_section, tendons = [], [], [], [], []
    for i in range(pv.n_sections):
        sec = pv.section(i)
        length = sec.length
        rho_a = sec.density * sec.backbone_area
        masses = [(N_BACKBONES * rho_a * w * length, _point(q, pv, frames, i, frac))
                  for frac, w in zip(samples.quad_s[i], samples.quad_w[i])]
        masses += [(sec.disk_mass, _point(q, pv, frames, i, frac)) for frac in samples.disk_s[i]]
        per_section.append(tuple(masses))
        pts += masses
        grav += masses
        # Sliding of the three secondary backbones: 1/2 rho A L sum_j Ldot_ij^2.
        slides = [(rho_a * length, lengths[3 * i + j]) for j in range(3)]
        tendons += slides
        pts += slides
        # Backbone rotation: theta(s) = s theta / L integrates to L/3; phi: polar moment 2 I_a.
        rho_i = sec.density * sec.backbone_second_moment
        rot.append(N_BACKBONES * rho_i * length / 3.0
                   + sec.disk_inertia * float(np.sum(samples.disk_s[i] ** 2)))
        rot.append(N_BACKBONES * rho_i * 2.0 * length)
    return LumpedInertia(points=tuple(pts), gravity_points=tuple(grav),
                         joint_inertia=ca.vertcat(*rot), section_points=tuple(per_section),
                         tendons=tuple(tendons), frames=tuple(frames))


def _vee(m: ca.SX) -> ca.SX:
    """The vector of a skew-symmetric 3x3 matrix."""
    return ca.vertcat(m[2, 1], m[0, 2], m[1, 0])


def joint_twists(q: ca.SX, lumped: LumpedInertia) -> list[tuple[ca.SX, ca.SX]]:
    """World twist ``(v_j, w_j)`` of every joint: the rigid motion, per unit ``qd_j``, of
    everything beyond the joint's section, ``dx/dq_j = v_j + w_j x x``."""
    twists = []
    for j in range(q.numel()):
        rot, org = lumped.frames[j // 2 + 1]
        d_rot = ca.reshape(ca.jacobian(ca.vec(rot), q[j]), 3, 3)
        w = _vee(ca.mtimes(d_rot, rot.T))
        twists.append((ca.jacobian(org, q[j]) - ca.cross(w, org), w))
    return twists


def generalized_forces(q: ca.SX, lumped: LumpedInertia, forces: list[list[ca.SX]]) -> ca.SX:
    """``sum_k J_k^T f_k`` (2n,) for a force ``f_k`` (3,) at every mass point, in O(n).

    ``forces[a][k]`` acts on ``lumped.section_points[a][k]``.  Beyond a joint's own
    section only the resultant ``F = sum f_k`` and moment ``N = sum x_k x f_k`` of
    the distal points matter: ``v_j . F + w_j . N`` (a backward pass, as in the
    recursive Newton-Euler algorithm).
    """
    n = len(lumped.section_points)
    twists = joint_twists(q, lumped)
    out = [ca.SX(0)] * q.numel()
    force, moment = ca.SX.zeros(3), ca.SX.zeros(3)  # of the points beyond section a
    for a in reversed(range(n)):
        pts = lumped.section_points[a]
        for j in (2 * a, 2 * a + 1):
            v, w = twists[j]
            own = sum((ca.dot(ca.jacobian(x, q[j]), f) for (_, x), f in zip(pts, forces[a])),
                      ca.SX(0))
            out[j] = own + ca.dot(v, force) + ca.dot(w, moment)
        for (_, x), f in zip(pts, forces[a]):
            force, moment = force + f, moment + ca.cross(x, f)
    return ca.vertcat(*out)


def mass_matrix_composite(q: ca.SX, lumped: LumpedInertia) -> ca.SX:
    """Generalised inertia ``M(q) = sum_k w_k J_k^T J_k + diag(r)`` (2n, 2n), in O(n^2).

    Summing ``J_k^T J_k`` point by point costs O(n^3): a point of section i has
    2i nonzero Jacobian columns.  Instead, as in the composite-rigid-body
    algorithm: everything beyond section a moves rigidly with the frame at its
    end when a joint of section a or before moves, with the world twist
    ``(v_j, w_j)`` of that joint, ``dx/dq_j = v_j + w_j x x``.  So the distal
    points enter only through their moments ``m = sum w``, ``c = sum w x`` and
    ``S = sum w x x^T``, accumulated from the tip; a section's own points
    through ``sum w dx/dq_j`` and ``sum w x x dx/dq_j`` for its two joints.
    The tests check the result against the point sum and ``d^2 KE / d qd^2``.
    """
    n = len(lumped.section_points)
    nq = q.numel()
    twists = joint_twists(q, lumped)
    moments = [None] * n  # of everything beyond section a
    m_c, c_c, s_c = ca.SX(0), ca.SX.zeros(3), ca.SX.zeros(3, 3)
    for a in reversed(range(n)):
        moments[a] = (m_c, c_c, ca.trace(s_c) * ca.SX.eye(3) - s_c)
        for w, x in lumped.section_points[a]:
            m_c, c_c, s_c = m_c + w, c_c + w * x, s_c + w * ca.mtimes(x, x.T)

    def rigid(j: int, l: int, a: int) -> ca.SX:
        """sum over points beyond section a of w (v_j + w_j x x) . (v_l + w_l x x)."""
        m, c, inertia = moments[a]
        (vj, wj), (vl, wl) = twists[j], twists[l]
        return m * ca.dot(vj, vl) + ca.dot(vj, ca.cross(wl, c)) + ca.dot(vl, ca.cross(wj, c)) \
            + ca.mtimes([wj.T, inertia, wl])

    mass = ca.SX.zeros(nq, nq)
    for a in range(n):
        pts = lumped.section_points[a]
        own = (2 * a, 2 * a + 1)
        d = [[ca.jacobian(x, q[j]) for j in own] for _, x in pts]
        for jj, j in enumerate(own):
            lin = sum((w * d[k][jj] for k, (w, _) in enumerate(pts)), ca.SX.zeros(3))
            ang = sum((w * ca.cross(x, d[k][jj]) for k, (w, x) in enumerate(pts)), ca.SX.zeros(3))
            for l in range(j + 1):
                if l >= 2 * a:  # both joints in this section
                    ll = l - 2 * a
                    val = sum((w * ca.dot(d[k][jj], d[k][ll]) for k, (w, _) in enumerate(pts)),
                              ca.SX(0))
                else:  # l before it: it moves this section's points rigidly
                    vl, wl = twists[l]
                    val = ca.dot(lin, vl) + ca.dot(wl, ang)
                val = val + rigid(j, l, a)
                mass[j, l] = val
                mass[l, j] = val
    for w, length in lumped.tendons:
        g = ca.jacobian(length, q)
        mass += w * ca.mtimes(g.T, g)
    return mass + ca.diag(lumped.joint_inertia)


def mass_matrix_pointwise(q: ca.SX, lumped: LumpedInertia) -> ca.SX:
    """``sum_k w_k J_k^T J_k + diag(r)`` point by point (O(n^3)): the reference for tests."""
    m = ca.diag(lumped.joint_inertia)
    for w, y in lumped.points:
        jac = ca.jacobian(y, q)
        m += w * ca.mtimes(jac.T, jac)
    return m


def coriolis_matrix(q: ca.SX, qd: ca.SX, lumped: LumpedInertia) -> ca.SX:
    """Christoffel Coriolis matrix ``C(q, qd) = sum_k w_k J_k^T Jdot_k`` (2n, 2n)."""
    c = ca.SX.zeros(q.numel(), q.numel())
    for w, y in lumped.points:
        jac = ca.jacobian(y, q)
        c += w * ca.mtimes(jac.T, ca.jtimes(jac, q, qd))
    return c


def _velocity_product(y: ca.SX, q: ca.SX, qd: ca.SX) -> ca.SX:
    """``Jdot qd`` of ``y(q)``: its acceleration when ``qdd = 0``."""
    return ca.jtimes(ca.jtimes(y, q, qd), q, qd)


def coriolis_vector_composite(q: ca.SX, qd: ca.SX, lumped: LumpedInertia) -> ca.SX:
    """``C(q, qd) qd = sum_k w_k J_k^T (Jdot_k qd)`` (2n,), without forming ``C`` or the J_k."""
    forces = [[w * _velocity_product(x, q, qd) for w, x in pts] for pts in lumped.section_points]
    v = generalized_forces(q, lumped, forces)
    for w, length in lumped.tendons:
        v += w * ca.jacobian(length, q).T * _velocity_product(length, q, qd)
    return v


def gravity_vector_composite(q: ca.SX, pv: SymbolicParams, lumped: LumpedInertia) -> ca.SX:
    """``G(q) = dPE/dq`` (2n,) [N m]: backbone bending plus ``-sum_k m_k J_k^T g``, in O(n)."""
    forces = [[-w * pv.gravity for w, _ in pts] for pts in lumped.section_points]
    g = generalized_forces(q, lumped, forces)
    for i in range(pv.n_sections):
        sec = pv.section(i)
        g[2 * i] += N_BACKBONES * sec.youngs_modulus * sec.backbone_second_moment \
            * q[2 * i] / sec.length
    return g


def coriolis_vector_pointwise(q: ca.SX, qd: ca.SX, lumped: LumpedInertia) -> ca.SX:
    """``sum_k w_k J_k^T (Jdot_k qd)`` point by point (O(n^2) with a larger constant)."""
    v = ca.SX.zeros(q.numel())
    for w, y in lumped.points:
        v += w * ca.mtimes(ca.jacobian(y, q).T, _velocity_product(y, q, qd))
    return v


def gravity_vector_pointwise(q: ca.SX, pv: SymbolicParams, lumped: LumpedInertia) -> ca.SX:
    """``G(q)`` point by point: bending plus ``-sum_k m_k J_k^T g``."""
    g = ca.SX.zeros(q.numel())
    for i in range(pv.n_sections):
        sec = pv.section(i)
        g[2 * i] += N_BACKBONES * sec.youngs_modulus * sec.backbone_second_moment \
            * q[2 * i] / sec.length
    for m_k, y in lumped.gravity_points:
        g -= m_k * ca.mtimes(ca.jacobian(y, q).T, pv.gravity)
    return g


#: From this many sections on, M, C qd and G use the composite (distal-moment)
#: formulation; below it the point-by-point sums, whose shared point Jacobians
#: suit short chains.  Measured side by side on the forward dynamics in C: the
#: composite one is 5-15 % slower at two sections, 13 % faster at three and
#: 4.7x faster at eight.
COMPOSITE_FROM = 3


def mass_matrix(q: ca.SX, lumped: LumpedInertia) -> ca.SX:
    """Generalised inertia ``M(q)`` (2n, 2n): :func:`mass_matrix_composite` or pointwise."""
    if len(lumped.section_points) >= COMPOSITE_FROM:
        return mass_matrix_composite(q, lumped)
    return mass_matrix_pointwise(q, lumped)


def coriolis_vector(q: ca.SX, qd: ca.SX, lumped: LumpedInertia) -> ca.SX:
    """``C(q, qd) qd`` (2n,) without forming ``C``."""
    if len(lumped.section_points) >= COMPOSITE_FROM:
        return coriolis_vector_composite(q, qd, lumped)
    return coriolis_vector_pointwise(q, qd, lumped)


def gravity_vector(q: ca.SX, pv: SymbolicParams, lumped: LumpedInertia) -> ca.SX:
    """``G(q) = dPE/dq`` (2n,) [N m]: gravity and backbone bending."""
    if len(lumped.section_points) >= COMPOSITE_FROM:
        return gravity_vector_composite(q, pv, lumped)
    return gravity_vector_pointwise(q, pv, lumped)


def kinetic_energy(q: ca.SX, qd: ca.SX, pv: SymbolicParams, samples: ArcSamples) -> ca.SX:
    """Kinetic energy (scalar) [J], from point velocities as in paper eq. 9, corrected."""
    n = pv.n_sections
    frames = kin.section_frames(q, pv)
    ldot = ca.jtimes(kin.tendon_lengths(q, pv), q, qd)
    ke = ca.SX(0)
    for i in range(n):
        sec = pv.section(i)
        length = sec.length
        rho_a = sec.density * sec.backbone_area
        rho_i = sec.density * sec.backbone_second_moment
        thd, phd = qd[2 * i], qd[2 * i + 1]
        for frac, w in zip(samples.quad_s[i], samples.quad_w[i]):
            v = ca.jtimes(_point(q, pv, frames, i, frac), q, qd)
            th_s = frac * thd
            ke += 0.5 * N_BACKBONES * w * length * (
                rho_a * ca.dot(v, v) + rho_i * th_s ** 2 + 2.0 * rho_i * phd ** 2)
        for frac in samples.disk_s[i]:
            v = ca.jtimes(_point(q, pv, frames, i, frac), q, qd)
            ke += 0.5 * (sec.disk_mass * ca.dot(v, v) + sec.disk_inertia * (frac * thd) ** 2)
        ld = ldot[3 * i:3 * i + 3]
        ke += 0.5 * rho_a * length * ca.dot(ld, ld)
    return ke


def potential_energy(q: ca.SX, pv: SymbolicParams, samples: ArcSamples) -> ca.SX:
    """Potential energy (scalar) [J]: bending of all backbones and gravity (paper eq. 10)."""
    frames = kin.section_frames(q, pv)
    g = pv.gravity
    pe = ca.SX(0)
    for i in range(pv.n_sections):
        sec = pv.section(i)
        length = sec.length
        pe += N_BACKBONES * sec.youngs_modulus * sec.backbone_second_moment \
            * q[2 * i] ** 2 / (2.0 * length)
        for frac, w in zip(samples.quad_s[i], samples.quad_w[i]):
            pe -= N_BACKBONES * sec.density * sec.backbone_area * w * length \
                * ca.dot(g, _point(q, pv, frames, i, frac))
        for frac in samples.disk_s[i]:
            pe -= sec.disk_mass * ca.dot(g, _point(q, pv, frames, i, frac))
    return pe


def damping_matrix(pv: SymbolicParams) -> ca.SX:
    """Diagonal joint viscous damping ``D`` (2n, 2n) [N m s/rad]."""
    d = []
    for i in range(pv.n_sections):
        sec = pv.section(i)
        d += [sec.damping_bend, sec.damping_plane]
    return ca.diag(ca.vertcat(*d))


def cholesky_solve(a: ca.SX, b: ca.SX) -> ca.SX:
    """Solve ``a x = b`` for a symmetric positive definite ``a`` by an unrolled Cholesky.

    About n^3/6 operations, fewer than CasADi's generic symbolic QR ``solve``.
    """
    n = a.shape[0]
    low = [[ca.SX(0)] * n for _ in range(n)]
    for j in range(n):
        d = a[j, j] - sum((low[j][k] ** 2 for k in range(j)), ca.SX(0))
        low[j][j] = ca.sqrt(d)
        for i in range(j + 1, n):
            low[i][j] = (a[i, j] - sum((low[i][k] * low[j][k] for k in range(j)), ca.SX(0))) \
                / low[j][j]
    y = [ca.SX(0)] * n
    for i in range(n):
        y[i] = (b[i] - sum((low[i][k] * y[k] for k in range(i)), ca.SX(0))) / low[i][i]
    x = [ca.SX(0)] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum((low[k][i] * x[k] for k in range(i + 1, n)), ca.SX(0))) / low[i][i]
    return ca.vertcat(*x)
