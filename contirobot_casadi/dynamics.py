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
    """

    points: tuple
    gravity_points: tuple
    joint_inertia: ca.SX


def lumped_inertia(q: ca.SX, pv: SymbolicParams, samples: ArcSamples) -> LumpedInertia:
    """Quadrature nodes, disks and tendons of every section as a :class:`LumpedInertia`."""
    frames = kin.section_frames(q, pv)
    lengths = kin.tendon_lengths(q, pv)
    pts, grav, rot = [], [], []
    for i in range(pv.n_sections):
        sec = pv.section(i)
        length = sec.length
        rho_a = sec.density * sec.backbone_area
        for frac, w in zip(samples.quad_s[i], samples.quad_w[i]):
            item = (N_BACKBONES * rho_a * w * length, _point(q, pv, frames, i, frac))
            pts.append(item)
            grav.append(item)
        for frac in samples.disk_s[i]:
            item = (sec.disk_mass, _point(q, pv, frames, i, frac))
            pts.append(item)
            grav.append(item)
        # Sliding of the three secondary backbones: 1/2 rho A L sum_j Ldot_ij^2.
        pts += [(rho_a * length, lengths[3 * i + j]) for j in range(3)]
        # Backbone rotation: theta(s) = s theta / L integrates to L/3; phi: polar moment 2 I_a.
        rho_i = sec.density * sec.backbone_second_moment
        rot.append(N_BACKBONES * rho_i * length / 3.0
                   + sec.disk_inertia * float(np.sum(samples.disk_s[i] ** 2)))
        rot.append(N_BACKBONES * rho_i * 2.0 * length)
    return LumpedInertia(points=tuple(pts), gravity_points=tuple(grav),
                         joint_inertia=ca.vertcat(*rot))


def mass_matrix(q: ca.SX, lumped: LumpedInertia) -> ca.SX:
    """Generalised inertia ``M(q) = sum_k w_k J_k^T J_k + diag(r)`` (2n, 2n)."""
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


def coriolis_vector(q: ca.SX, qd: ca.SX, lumped: LumpedInertia) -> ca.SX:
    """``C(q, qd) qd = sum_k w_k J_k^T (Jdot_k qd)`` (2n,), without forming ``C``."""
    v = ca.SX.zeros(q.numel())
    for w, y in lumped.points:
        vel = ca.jtimes(y, q, qd)
        v += w * ca.mtimes(ca.jacobian(y, q).T, ca.jtimes(vel, q, qd))
    return v


def gravity_vector(q: ca.SX, pv: SymbolicParams, lumped: LumpedInertia) -> ca.SX:
    """``G(q) = dPE/dq`` (2n,) [N m]: backbone bending plus ``-sum_k m_k J_k^T g``."""
    g = ca.SX.zeros(q.numel())
    for i in range(pv.n_sections):
        sec = pv.section(i)
        g[2 * i] += N_BACKBONES * sec.youngs_modulus * sec.backbone_second_moment \
            * q[2 * i] / sec.length
    for m_k, y in lumped.gravity_points:
        g -= m_k * ca.mtimes(ca.jacobian(y, q).T, pv.gravity)
    return g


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
