"""Symbolic Euler-Lagrange dynamics: energies, M, C, G (paper eqs. 7-10, corrected: docs/MODEL.md).

``M(xi) xidd + C(xi, xid) xid + G(xi) + D xid = tau - J(xi)^T F_e`` in the regular
coordinates ``xi`` (:mod:`contirobot_casadi.kinematics`), where every term is analytic at
the straight pose; :mod:`contirobot_casadi.model` maps them to the paper's ``q``.

Arc-length integrals use Gauss-Legendre quadrature with ``n_quad`` points per
section.  The translational part of ``M`` is a sum of ``J_k^T J_k`` products at the
quadrature points, disks and tendons (leaner than differentiating the kinetic energy
twice); the rotational part comes from the absolute angular velocity of the physical
cross-section frames, summed per section in closed form (:func:`rotational_energy`).
The kinetic energy in ``q`` (:func:`kinetic_energy`) is built independently, from
``omega = vee(Rdot R^T)`` of the paper's frames, so that the tests can check
``M = d^2 KE / d qd^2`` against it.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from . import kinematics as kin
from .parameters import SymbolicParams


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


class Chain:
    """Derivatives with respect to ``xi`` of expressions built on a :class:`kin.FactorTable`.

    An expression ``e(xi, F, F1)`` with ``F = F(t2_i)`` the factors of section ``i``
    (``t2_i = |xi_i|^2``) and ``F1 = dF/dt2``, ``F2 = d^2F/dt2^2``: its total derivative
    along ``v`` is ``de/dxi v + de/dF (F1 2 xi_i . v_i) + de/dF1 (F2 2 xi_i . v_i)``.
    That is two derivatives at most (``F2`` is not differentiated again), which is what
    ``M`` (one) and ``C xid`` (two) need; :meth:`finalize` puts the factors' values in,
    after which the expressions are ordinary functions of ``xi`` for any further
    differentiation (the integrators' Jacobians).
    """

    def __init__(self, xi: ca.SX, table: kin.FactorTable) -> None:
        self.xi, self.table = xi, table
        m = len(table.entries)
        self.f0 = ca.vertcat(*[e[2] for e in table.entries]) if m else ca.SX(0, 1)
        self.f1 = ca.SX.sym("arc_d1", 3 * m)
        self.f2 = ca.SX.sym("arc_d2", 3 * m)
        self._args = ca.vertcat(xi, self.f0, self.f1)

    def rates(self, i: int, sigma: float) -> ca.SX:
        """The symbols ``dF/dt2`` (3 scalars) of the factor entry of section ``i`` at ``sigma``."""
        for k, (sec, sig, _, _) in enumerate(self.table.entries):
            if sec == i and sig == float(sigma):
                return self.f1[3 * k], self.f1[3 * k + 1], self.f1[3 * k + 2]
        raise KeyError(f"no factor entry for section {i} at sigma = {sigma}")

    def _t2_rate(self, v: ca.SX) -> ca.SX:
        """``d t2 / dt`` of every factor entry (3 per entry) along ``v``."""
        rates = []
        for i, _, _, _ in self.table.entries:
            rate = 2.0 * ca.dot(self.xi[2 * i:2 * i + 2], v[2 * i:2 * i + 2])
            rates += [rate] * 3
        return ca.vertcat(*rates) if rates else ca.SX(0, 1)

    def jtimes(self, expr: ca.SX, v: ca.SX) -> ca.SX:
        """Total directional derivative of ``expr`` along ``v`` (xi-rate)."""
        rate = self._t2_rate(v)
        return ca.jtimes(expr, self._args, ca.vertcat(v, self.f1 * rate, self.f2 * rate))

    def jacobian(self, expr: ca.SX) -> ca.SX:
        """Total Jacobian ``d expr / d xi``."""
        nq = self.xi.numel()
        cols = [self.jtimes(expr, ca.DM(np.eye(nq)[:, j])) for j in range(nq)]
        return ca.horzcat(*[ca.vec(c) for c in cols])

    def gradient(self, scalar: ca.SX) -> ca.SX:
        """Total gradient (2n,) of a scalar."""
        g = ca.gradient(scalar, self._args)
        nq = self.xi.numel()
        out = g[:nq]
        for k, (i, _, _, _) in enumerate(self.table.entries):
            for c in range(3):
                w = g[nq + 3 * k + c] * self.f1[3 * k + c] \
                    + g[nq + 3 * len(self.table.entries) + 3 * k + c] * self.f2[3 * k + c]
                out[2 * i:2 * i + 2] += 2.0 * w * self.xi[2 * i:2 * i + 2]
        return out

    def finalize(self, expr: ca.SX) -> ca.SX:
        """``expr`` with the factors and their derivatives in terms of ``xi``.

        With ``F = (c_1, c_2, c_3)`` of :func:`kin.even_family` at ``u^2 = sigma^2 t2``:
        ``dc_k/dt2 = sigma^2 (k c_{k+2} - c_{k+1})/2`` and, once more,
        ``d^2c_k/dt2^2 = sigma^4 (k (k+2) c_{k+4} - (2k+1) c_{k+3} + c_{k+2})/4``.
        """
        if not self.table.entries:
            return expr
        vals, d1, d2 = [], [], []
        for (_, sig, _, _), fam in zip(self.table.entries, self.table.families(7)):
            c = [None] + fam  # c[k] = c_k
            s2 = sig * sig
            for k in (1, 2, 3):
                vals.append(c[k])
                d1.append(0.5 * s2 * (k * c[k + 2] - c[k + 1]))
                d2.append(0.25 * s2 * s2 * (k * (k + 2) * c[k + 4] - (2 * k + 1) * c[k + 3]
                                            + c[k + 2]))
        return ca.substitute(expr, ca.vertcat(self.f0, self.f1, self.f2),
                             ca.vertcat(*vals, *d1, *d2))


@dataclass(frozen=True)
class LumpedInertia:
    """The robot's translational inertia as weighted points, in the regular coordinates.

    The translational kinetic energy is ``1/2 sum_k w_k |y_k'|^2`` where each
    ``y_k(xi)`` is a point (a quadrature node or a disk, 3-vector) or a
    secondary-backbone length (scalar).  For such a system the Christoffel
    symbols reduce to ``C = sum_k w_k J_k^T Jdot_k`` (a standard identity; the
    test compares it with the Christoffel sum of dM/dq), which is far leaner
    than differentiating ``M``.  The rotational energy is :func:`rotational_energy`.

    Attributes
    ----------
    points : tuple of (SX, SX)
        ``(w_k, y_k)``: weight [kg] and point [m] or length [m].
    gravity_points : tuple of (SX, SX)
        ``(m_k, y_k)``: the masses gravity acts on [kg] and their positions [m].
    section_points : tuple of tuples of (SX, SX)
        The mass points ``(m_k, x_k)`` of each section (quadrature nodes and disks).
    tendons : tuple of (SX, SX)
        ``(w, L_ij)``: the sliding secondary backbones.
    frames : tuple of (SX, SX)
        Physical frames ``(R, o)`` at the base and at the end of every section.
    chain : Chain
        How to differentiate all of these with respect to ``xi`` (they are built on a
        :class:`kinematics.FactorTable`); every public function here finalizes its result.
    """

    points: tuple
    gravity_points: tuple
    section_points: tuple = ()
    tendons: tuple = ()
    frames: tuple = ()
    chain: Chain | None = None


def paper_slides(xi: ca.SX, pv: SymbolicParams) -> list[tuple[int, ca.SX, ca.SX]]:
    """The paper's sliding rods ``(section, mass, length)``: three per section, eq. 6."""
    lengths = kin.xi_tendon_lengths(xi, pv)
    out = []
    for i in range(pv.n_sections):
        sec = pv.section(i)
        out += [(i, sec.density * sec.backbone_area * sec.length, lengths[3 * i + j])
                for j in range(3)]
    return out


def lumped_inertia(xi: ca.SX, pv: SymbolicParams, samples: ArcSamples,
                   slides: list[tuple[int, ca.SX, ca.SX]] | None = None) -> LumpedInertia:
    """Quadrature nodes, disks and sliding rods of every section as a :class:`LumpedInertia`.

    ``slides`` are the rods ``(index of the section they end in, mass [kg], length(xi)
    [m])`` (:func:`contirobot_casadi.tendons.rod_slides`); default the paper's
    (:func:`paper_slides`).  The backbones' mass is ``pv.section(i).backbone_count`` of them.
    """
    table = kin.FactorTable()
    frames = kin.xi_frames(xi, pv, table)
    slides = paper_slides(xi, pv) if slides is None else slides
    pts, grav, per_section, tendons = [], [], [], []
    for i in range(pv.n_sections):
        sec = pv.section(i)
        length = sec.length
        rho_a = sec.density * sec.backbone_area
        masses = [(sec.backbone_count * rho_a * w * length,
                   kin.xi_point_on_section(xi, pv, i, float(frac), frames, table))
                  for frac, w in zip(samples.quad_s[i], samples.quad_w[i])]
        masses += [(sec.disk_mass,
                    kin.xi_point_on_section(xi, pv, i, float(frac), frames, table))
                   for frac in samples.disk_s[i]]
        per_section.append(tuple(masses))
        pts += masses
        grav += masses
        # Sliding of the rods that end here: 1/2 m Ldot^2 each (paper eq. 9: 1/2 rho A L_i
        # sum_j Ldot_ij^2), in the order the paper's model summed them.
        own = [(m, length_k) for end, m, length_k in slides if end == i]
        tendons += own
        pts += own
    # Every factor the rotational energy needs is one of these (same arc fractions).
    for i in range(pv.n_sections):
        x, y = xi[2 * i], xi[2 * i + 1]
        for sig, _, _ in rotary_samples(pv, samples, i):
            table.factors(i, sig, x * x + y * y)
    return LumpedInertia(points=tuple(pts), gravity_points=tuple(grav),
                         section_points=tuple(per_section), tendons=tuple(tendons),
                         frames=tuple(frames), chain=Chain(xi, table))


def rotary_samples(pv: SymbolicParams, samples: ArcSamples, i: int) -> list[tuple]:
    """``(sigma, a, c)`` of every rotating body of section ``i``: its arc fraction, its
    moment about the bending axes ``a`` and polar minus bending ``c`` [kg m^2].

    A body of inertia ``diag(a, a, a + c)`` in its physical frame has the rotational
    energy ``1/2 (a |omega|^2 + c (omega . t)^2)``, ``t`` its axis.  Backbone
    cross-sections: ``a = c = n_b rho I_a w_k L`` (polar moment ``2 I_a``); disks
    ``a = I_D``, ``c = I_p - I_D``.  (The reference for tests; :func:`_rotary_sums`
    groups the same bodies.)
    """
    sec = pv.section(i)
    a_line = sec.backbone_count * sec.density * sec.backbone_second_moment * sec.length
    out = [(float(frac), a_line * w, a_line * w)
           for frac, w in zip(samples.quad_s[i], samples.quad_w[i])]
    out += [(float(frac), sec.disk_inertia, sec.disk_polar_inertia - sec.disk_inertia)
            for frac in samples.disk_s[i]]
    return out


def _rotary_sums(pv: SymbolicParams, samples: ArcSamples, i: int, t2: ca.SX,
                 table: kin.FactorTable | None, rates=None) -> list[ca.SX]:
    """The 13 per-section sums ``A_0..A_6, B_0..B_5`` of :func:`rotational_energy`.

    The bodies come in two groups of common ``(a, c)`` up to a numeric weight (the
    backbone's Gauss nodes, the disks), so each distinct term is summed once per group
    with numeric weights and scaled once.  With ``rates(sigma)``, the derivatives
    ``(sinc', f', g')`` of a body's factors with respect to ``t2``, the 13 slopes
    ``d/dt2`` follow (by the product rule, per group before the scaling), as a second list.
    """
    sec = pv.section(i)
    a_line = sec.backbone_count * sec.density * sec.backbone_second_moment * sec.length
    groups = [(a_line, a_line, list(zip(samples.quad_s[i], samples.quad_w[i]))),
              (sec.disk_inertia, sec.disk_polar_inertia - sec.disk_inertia,
               [(frac, 1.0) for frac in samples.disk_s[i]])]
    a_sums, b_sums = [ca.SX(0)] * 7, [ca.SX(0)] * 6
    a_slopes, b_slopes = [ca.SX(0)] * 7, [ca.SX(0)] * 6
    for a, c, bodies in groups:
        if not bodies:
            continue
        # inner[j] = sum_k wt_k coef_j(sigma_k) prod_j(body k): eight products of the
        # factors per body, each scaled once by one folded numeric constant (the weight
        # times the power of sigma), so that neither the weight nor sigma costs an
        # operation (nor, in the slopes, its derivative).  inner[5] + t2 inner[11] is
        # the sum of 2 sigma^4 sinc g + sigma^6 t2 g^2.
        inner = [ca.SX(0)] * 12
        inner[0] = ca.SX(float(sum(float(wt) for _, wt in bodies)))
        slope = [ca.SX(0)] * 12
        for sig, wt in bodies:
            sig, wt = float(sig), float(wt)
            sinc_u, f, g, cos_u = kin.even_factors(t2, sig) if table is None \
                else table.factors(i, sig, t2)
            terms = ((1, sig, sinc_u), (2, sig ** 3, g), (3, sig ** 2, f),
                     (4, sig ** 2, sinc_u * sinc_u), (5, 2 * sig ** 4, sinc_u * g),
                     (11, sig ** 6, g * g), (6, sig ** 4, f * f), (7, 1.0, cos_u * cos_u),
                     (8, sig, sinc_u * cos_u), (9, sig ** 2, f * cos_u),
                     (10, sig ** 3, f * sinc_u))
            for j, coef, prod in terms:
                inner[j] = inner[j] + (wt * coef) * prod
            if rates is None:
                continue
            ds, df, dg = rates(sig)
            dc = -sig * sig * (f + t2 * df)  # cos u = 1 - sigma^2 t2 f
            # (coef, d prod / dt2); factors 2 of the squares go into the constant
            dterms = ((1, sig, ds), (2, sig ** 3, dg), (3, sig ** 2, df),
                      (4, 2 * sig ** 2, sinc_u * ds), (5, 2 * sig ** 4, ds * g + sinc_u * dg),
                      (11, 2 * sig ** 6, g * dg), (6, 2 * sig ** 4, f * df),
                      (7, 2.0, cos_u * dc), (8, sig, ds * cos_u + sinc_u * dc),
                      (9, sig ** 2, df * cos_u + f * dc), (10, sig ** 3, df * sinc_u + f * ds))
            for j, coef, dprod in dterms:
                slope[j] = slope[j] + (wt * coef) * dprod
        slope[5] = slope[5] + inner[11] + t2 * slope[11]
        inner[5] = inner[5] + t2 * inner[11]
        a_sums = [acc + a * inner[j] for j, acc in enumerate(a_sums)]
        b_sums = [acc + c * inner[j] for j, acc in zip((7, 8, 4, 9, 10, 6), b_sums)]
        a_slopes = [acc + a * slope[j] for j, acc in enumerate(a_slopes)]
        b_slopes = [acc + c * slope[j] for j, acc in zip((7, 8, 4, 9, 10, 6), b_slopes)]
    if rates is None:
        return a_sums + b_sums
    return a_sums + b_sums, a_slopes + b_slopes


def _rotary_energy(xi: ca.SX, xid: ca.SX, pv: SymbolicParams, sums: list, ends: list
                   ) -> ca.SX:
    """:func:`rotational_energy` from the per-section sums and end factors ``(f, g)``."""
    energy = ca.SX(0)
    omega = ca.SX.zeros(3)  # angular velocity of section i's base frame, in that frame
    for i in range(pv.n_sections):
        x, y = xi[2 * i], xi[2 * i + 1]
        xd, yd = xid[2 * i], xid[2 * i + 1]
        t2 = x * x + y * y
        a0, a1, a2, a3, a4, a5, a6, b0, b1, b2, b3, b4, b5 = sums[i]
        w = ca.vertcat(-yd, xd, 0)
        k = ca.vertcat(-y, x, 0)
        d = x * xd + y * yd
        m = x * yd - y * xd
        om_z = omega[2]
        rho = x * omega[0] + y * omega[1]
        energy += 0.5 * (a0 * ca.dot(omega, omega)
                         + 2.0 * (a1 * ca.dot(omega, w) + a2 * d * ca.dot(omega, k)
                                  + a3 * m * om_z)
                         + a4 * (xd * xd + yd * yd) + a5 * d * d + a6 * m * m
                         + b0 * om_z * om_z + 2.0 * b1 * om_z * rho + b2 * rho * rho
                         - 2.0 * m * (b3 * om_z + b4 * rho) + b5 * m * m)
        if i + 1 < pv.n_sections:
            sinc1, f1, g1 = ends[i]
            fac = (sinc1, f1, g1, 1.0 - t2 * f1)
            rot, _ = kin.xi_section_transform(xi[2 * i:2 * i + 2], pv.section(i).length, 1.0, fac)
            # J_l(k)^T w = w - f k x w + g k x (k x w), k x w = m e_z, k x (k x w) = d k - theta^2 w
            jt_w = (1.0 - g1 * t2) * w + g1 * d * k - f1 * m * ca.vertcat(0, 0, 1)
            omega = ca.mtimes(rot.T, omega) + jt_w
    return energy


def rotational_energy(xi: ca.SX, xid: ca.SX, pv: SymbolicParams, samples: ArcSamples,
                      table: kin.FactorTable | None = None) -> ca.SX:
    """Rotational kinetic energy [J] of every cross-section and disk, from ``(xi, xid)``.

    The cross-section at arc fraction ``sigma`` of section ``i`` turns, relative to the
    section's base frame, by ``Q(sigma k)`` (:func:`kinematics.xi_section_transform`),
    ``k = (-xi_y, xi_x, 0)``; its angular velocity in that frame is
    ``omega' = Omega + sigma J_l(sigma k) w``, ``w = kdot = (-xid_y, xid_x, 0)``,
    ``J_l(v) = I + f [v]x + g [v]x^2`` (the left Jacobian of SO(3);
    ``f = (1 - cos u)/u^2``, ``g = (u - sin u)/u^3``, ``u = sigma theta``), ``Omega`` the
    base frame's own angular velocity.  With ``d = xi . xid`` and
    ``m = xi_x xid_y - xi_y xid_x`` this is
    ``omega' = Omega + sigma (1 - u^2 g) w + sigma^3 g d k + sigma^2 f m e_z``, and the
    axis is ``t = cos u e_z + sigma sinc(u) (xi_x, xi_y, 0)``, so
    ``t . omega' = t . Omega - sigma^2 f m``.  Summed over the section's bodies
    (:func:`rotary_samples`), ``1/2 sum a |omega'|^2 + c (t . omega')^2`` needs only
    per-section sums of even functions of ``theta`` (the ``A``, ``B`` below), not one
    angular velocity per body.  ``Omega`` is carried from section to section:
    ``Omega_{i+1} = Q(k_i)^T Omega_i + J_l(k_i)^T w_i``.
    """
    sums, ends = [], []
    for i in range(pv.n_sections):
        t2 = xi[2 * i] ** 2 + xi[2 * i + 1] ** 2
        sums.append(_rotary_sums(pv, samples, i, t2, table))
        fac = kin.even_factors(t2) if table is None else table.factors(i, 1.0, t2)
        ends.append(fac[:3])
    return _rotary_energy(xi, xid, pv, sums, ends)


def _rotary_lagrangian(xi: ca.SX, xid: ca.SX, pv: SymbolicParams, samples: ArcSamples,
                       lumped: LumpedInertia) -> tuple:
    """The rotational energy's pieces for its Euler-Lagrange terms.

    Returns ``(grad_v, args, tangent, g_xi, sym, values)``: ``dT/dxid`` written on the
    symbols ``sym`` of the per-section sums (``args = [xi; sym]``), the sums' rate along the
    motion ``tangent = d args/dt`` (with ``xid``), the total ``dT/dxi`` and the sums'
    ``values`` to substitute for ``sym``.
    """
    chain = lumped.chain
    n = pv.n_sections
    sym = ca.SX.sym("rot_sums", 16 * n)  # 13 sums and (sinc, f, g) at the end, per section
    sums = [[sym[16 * i + j] for j in range(13)] for i in range(n)]
    ends = [[sym[16 * i + 13 + j] for j in range(3)] for i in range(n)]
    energy = _rotary_energy(xi, xid, pv, sums, ends)
    values, slopes = [], []
    for i in range(n):
        x, y = xi[2 * i], xi[2 * i + 1]
        t2 = x * x + y * y
        own, own_slopes = _rotary_sums(pv, samples, i, t2, chain.table,
                                       lambda sig, i=i: chain.rates(i, sig))
        values.append(ca.vertcat(*own, *chain.table.factors(i, 1.0, t2)[:3]))
        slopes.append(ca.vertcat(*own_slopes, *chain.rates(i, 1.0)))
    values, slopes = ca.vertcat(*values), ca.vertcat(*slopes)
    rate = ca.vertcat(*[ca.repmat(2.0 * ca.dot(xi[2 * i:2 * i + 2], xid[2 * i:2 * i + 2]), 16, 1)
                        for i in range(n)])
    grad_v = ca.gradient(energy, xid)
    args = ca.vertcat(xi, sym)
    g_all = ca.gradient(energy, args)
    g_xi = g_all[:2 * n]
    for i in range(n):
        w = ca.dot(g_all[2 * n + 16 * i:2 * n + 16 * (i + 1)], slopes[16 * i:16 * (i + 1)])
        g_xi[2 * i:2 * i + 2] += 2.0 * w * xi[2 * i:2 * i + 2]
    return grad_v, args, ca.vertcat(xid, slopes * rate), g_xi, sym, values


def rotational_terms(xi: ca.SX, xid: ca.SX, pv: SymbolicParams, samples: ArcSamples,
                     lumped: LumpedInertia | None = None) -> tuple[ca.SX, ca.SX]:
    """``(M_rot, C_rot xid)`` of :func:`rotational_energy`: ``d^2 T/d xid^2`` and
    ``(d^2 T / d xid d xi) xid - dT/dxi`` (the Euler-Lagrange terms).

    By automatic differentiation of the energy written on symbols for the per-section
    sums (functions of ``theta_i^2`` only) and the section-end factors, whose derivatives
    with respect to ``theta^2`` are formed once, by the product rule on the symbols
    ``dF/dt2`` of ``lumped``'s factor table (:meth:`Chain.rates`), which
    :meth:`Chain.finalize` fills in.
    """
    lumped = lumped_inertia(xi, pv, samples) if lumped is None else lumped
    grad_v, args, tangent, g_xi, sym, values = _rotary_lagrangian(xi, xid, pv, samples, lumped)
    m_rot = ca.jacobian(grad_v, xid)
    out = ca.substitute([m_rot, ca.jtimes(grad_v, args, tangent) - g_xi], [sym], [values])
    return lumped.chain.finalize(out[0]), lumped.chain.finalize(out[1])


def rotational_forces(xi: ca.SX, xid: ca.SX, xidd: ca.SX, pv: SymbolicParams,
                      samples: ArcSamples, lumped: LumpedInertia) -> ca.SX:
    """``M_rot xidd + C_rot xid`` (2n,) [N m]: ``d/dt dT/dxid - dT/dxi`` of
    :func:`rotational_energy` along ``(xid, xidd)``, one directional derivative instead
    of ``M_rot``'s ``2n`` (:func:`rotational_terms`)."""
    grad_v, args, tangent, g_xi, sym, values = _rotary_lagrangian(xi, xid, pv, samples, lumped)
    rate = ca.jtimes(grad_v, ca.vertcat(xid, args), ca.vertcat(xidd, tangent))
    return lumped.chain.finalize(ca.substitute(rate - g_xi, sym, values))


def rotational_coriolis_matrix(xi: ca.SX, xid: ca.SX, m_rot: ca.SX) -> ca.SX:
    """Christoffel matrix of ``M_rot(xi)``:
    ``C_ij = 1/2 sum_k (dM_ij/dxi_k + dM_ik/dxi_j - dM_jk/dxi_i) xid_k``."""
    jac = ca.jacobian(ca.mtimes(m_rot, xid), xi)
    return 0.5 * (ca.jtimes(m_rot, xi, xid) + jac - jac.T)


def _vee(m: ca.SX) -> ca.SX:
    """The vector of a skew-symmetric 3x3 matrix."""
    return ca.vertcat(m[2, 1], m[0, 2], m[1, 0])


def joint_twists(q: ca.SX, lumped: LumpedInertia) -> list[tuple[ca.SX, ca.SX]]:
    """World twist ``(v_j, w_j)`` of every joint: the rigid motion, per unit ``qd_j``, of
    everything beyond the joint's section, ``dx/dq_j = v_j + w_j x x``."""
    twists = []
    eye = np.eye(q.numel())
    for j in range(q.numel()):
        rot, org = lumped.frames[j // 2 + 1]
        d_rot = ca.reshape(lumped.chain.jtimes(ca.vec(rot), ca.DM(eye[:, j])), 3, 3)
        w = _vee(ca.mtimes(d_rot, rot.T))
        twists.append((lumped.chain.jtimes(org, ca.DM(eye[:, j])) - ca.cross(w, org), w))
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
    eye = np.eye(q.numel())
    force, moment = ca.SX.zeros(3), ca.SX.zeros(3)  # of the points beyond section a
    for a in reversed(range(n)):
        pts = lumped.section_points[a]
        for j in (2 * a, 2 * a + 1):
            v, w = twists[j]
            own = sum((ca.dot(lumped.chain.jtimes(x, ca.DM(eye[:, j])), f)
                       for (_, x), f in zip(pts, forces[a])), ca.SX(0))
            out[j] = own + ca.dot(v, force) + ca.dot(w, moment)
        for (_, x), f in zip(pts, forces[a]):
            force, moment = force + f, moment + ca.cross(x, f)
    return lumped.chain.finalize(ca.vertcat(*out))


def mass_matrix_composite(q: ca.SX, lumped: LumpedInertia) -> ca.SX:
    """Translational inertia ``M(q) = sum_k w_k J_k^T J_k`` (2n, 2n), in O(n^2).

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
        d = [[lumped.chain.jtimes(x, ca.DM(np.eye(nq)[:, j])) for j in own] for _, x in pts]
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
    return lumped.chain.finalize(mass)


def mass_matrix_pointwise(q: ca.SX, lumped: LumpedInertia) -> ca.SX:
    """``sum_k w_k J_k^T J_k`` point by point (O(n^3)): the reference for tests."""
    m = ca.SX.zeros(q.numel(), q.numel())
    for w, y in lumped.points:
        jac = lumped.chain.jacobian(y)
        m += w * ca.mtimes(jac.T, jac)
    return lumped.chain.finalize(m)


def coriolis_matrix(q: ca.SX, qd: ca.SX, lumped: LumpedInertia) -> ca.SX:
    """Christoffel Coriolis matrix ``C(q, qd) = sum_k w_k J_k^T Jdot_k`` (2n, 2n)."""
    c = ca.SX.zeros(q.numel(), q.numel())
    for w, y in lumped.points:
        jac = lumped.chain.jacobian(y)
        c += w * ca.mtimes(jac.T, lumped.chain.jtimes(jac, qd))
    return lumped.chain.finalize(c)


def _velocity_product(y: ca.SX, q: ca.SX, qd: ca.SX) -> ca.SX:
    """``Jdot qd`` of ``y(q)``: its acceleration when ``qdd = 0``."""
    return ca.jtimes(ca.jtimes(y, q, qd), q, qd)


def coriolis_vector_composite(q: ca.SX, qd: ca.SX, lumped: LumpedInertia) -> ca.SX:
    """``C(q, qd) qd = sum_k w_k J_k^T (Jdot_k qd)`` (2n,), without forming ``C`` or the J_k."""
    ch = lumped.chain
    forces = [[w * ch.jtimes(ch.jtimes(x, qd), qd) for w, x in pts]
              for pts in lumped.section_points]
    v = generalized_forces(q, lumped, forces)
    for w, length in lumped.tendons:
        v += w * ca.jacobian(length, q).T * _velocity_product(length, q, qd)
    return ch.finalize(v)


def gravity_vector_composite(q: ca.SX, pv: SymbolicParams, lumped: LumpedInertia) -> ca.SX:
    """``G(q) = dPE/dq`` (2n,) [N m]: backbone bending plus ``-sum_k m_k J_k^T g``, in O(n)."""
    forces = [[-w * pv.gravity for w, _ in pts] for pts in lumped.section_points]
    return generalized_forces(q, lumped, forces) + bending_forces(q, pv)


def bending_forces(xi: ca.SX, pv: SymbolicParams) -> ca.SX:
    """``dV_bend/dxi`` (2n,) [N m]: ``V_bend = sum_i n_b E I_a |xi_i|^2 / (2 L_i)``
    (``|xi_i| = theta_i``)."""
    out = []
    for i in range(pv.n_sections):
        sec = pv.section(i)
        k = sec.backbone_count * sec.youngs_modulus * sec.backbone_second_moment / sec.length
        out += [k * xi[2 * i], k * xi[2 * i + 1]]
    return ca.vertcat(*out)


def coriolis_vector_pointwise(q: ca.SX, qd: ca.SX, lumped: LumpedInertia) -> ca.SX:
    """``sum_k w_k J_k^T (Jdot_k qd)`` point by point (O(n^2) with a larger constant)."""
    v = ca.SX.zeros(q.numel())
    ch = lumped.chain
    for w, y in lumped.points:
        v += w * ca.mtimes(ch.jacobian(y).T, ch.jtimes(ch.jtimes(y, qd), qd))
    return ch.finalize(v)


def gravity_vector_pointwise(q: ca.SX, pv: SymbolicParams, lumped: LumpedInertia) -> ca.SX:
    """``G(q)`` point by point: bending plus ``-sum_k m_k J_k^T g``."""
    g = bending_forces(q, pv)
    for m_k, y in lumped.gravity_points:
        g -= m_k * ca.mtimes(lumped.chain.jacobian(y).T, pv.gravity)
    return lumped.chain.finalize(g)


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


def euler_lagrange(xi: ca.SX, xid: ca.SX, xidd: ca.SX, pv: SymbolicParams,
                   samples: ArcSamples, lumped: LumpedInertia, potential: bool = True
                   ) -> ca.SX:
    """``M(xi) xidd + C(xi, xid) xid + G(xi)`` (2n,) [N m] without forming ``M``: the
    Euler-Lagrange operator ``d/dt dT/dxid - dT/dxi + dV/dxi`` along ``(xid, xidd)``.

    The translational inertia and gravity are the generalised forces
    (:func:`generalized_forces`, one backward pass) of the point forces
    ``w_k (J_k xidd + Jdot_k xid - g)``, each point's acceleration two directional
    derivatives of its position; the sliding rods' the same in their lengths; the
    rotation :func:`rotational_forces`; bending :func:`bending_forces`.  This is the
    inverse dynamics' O(n) form (the recursive Newton-Euler idea): `M xidd` costs about
    one ``C xid`` more, where forming ``M`` costs ``2n`` Jacobian columns per point and
    their products (BENCHMARKS.md, "the Euler-Lagrange residual").

    ``potential=False``: the kinetic energy's operator alone, ``M xidd + C xid`` (no
    ``-g``, no bending), what remains of the inverse dynamics where a law's ``G`` cancels
    against the plant's (``loop.build_loop``); written so rather than as ``... - G``, which
    would compute ``G`` twice to remove it.
    """
    ch = lumped.chain

    def point_force(w: ca.SX, x: ca.SX) -> ca.SX:
        acc = ch.jtimes(x, xidd) + ch.jtimes(ch.jtimes(x, xid), xid)
        return w * (acc - pv.gravity if potential else acc)

    forces = [[point_force(w, x) for w, x in pts] for pts in lumped.section_points]
    out = generalized_forces(xi, lumped, forces)
    for w, length in lumped.tendons:
        grad = ca.jacobian(length, xi)
        out += w * grad.T * (ca.mtimes(grad, xidd) + _velocity_product(length, xi, xid))
    out = ch.finalize(out)
    rotation = rotational_forces(xi, xid, xidd, pv, samples, lumped)
    return out + bending_forces(xi, pv) + rotation if potential else out + rotation


def kinetic_energy(q: ca.SX, qd: ca.SX, pv: SymbolicParams, samples: ArcSamples,
                   slides: list[tuple[int, ca.SX, ca.SX]] | None = None) -> ca.SX:
    """Kinetic energy (scalar) [J] in the paper's ``(q, qd)``, built independently of ``M``.

    Translation from point velocities of the paper's kinematics; rotation from the
    absolute angular velocity ``omega = vee(Rdot R^T)`` of every cross-section and disk,
    ``1/2 omega^T R I_b R^T omega``, where the physical frame of arc length ``s`` of
    section ``i`` is the paper's frame there times ``Rz(-Phi_i)`` (docs/MODEL.md) and
    ``I_b = diag(I, I, I_polar)``; sliding of the secondary backbones (paper eq. 9,
    corrected), ``slides`` as in :func:`lumped_inertia` but with lengths of ``q``
    (default the paper's rods, :func:`kinematics.tendon_lengths`).  The tests compare
    ``d^2 KE / d qd^2`` with ``M``.
    """
    n = pv.n_sections
    frames = kin.section_frames(q, pv)
    if slides is None:
        paper = kin.tendon_lengths(q, pv)
        slides = [(i, pv.section(i).density * pv.section(i).backbone_area
                   * pv.section(i).length, paper[3 * i + j])
                  for i in range(n) for j in range(3)]
    ke = ca.SX(0)
    big_phi = ca.SX(0)
    for i in range(n):
        sec = pv.section(i)
        length = sec.length
        rho_a = sec.density * sec.backbone_area
        rho_i = sec.density * sec.backbone_second_moment
        big_phi = big_phi + q[2 * i + 1]
        r_prev = frames[i][0]

        def spin(frac: float, bend: ca.SX, polar: ca.SX) -> ca.SX:
            r_loc, _ = kin.section_transform(q[2 * i], q[2 * i + 1], length, frac * length)
            rot = ca.mtimes([r_prev, r_loc, kin.rot_z(-big_phi)])
            omega = _vee(ca.mtimes(ca.reshape(ca.jtimes(ca.vec(rot), q, qd), 3, 3), rot.T))
            body = ca.mtimes(rot.T, omega)
            return 0.5 * (bend * (body[0] ** 2 + body[1] ** 2) + polar * body[2] ** 2)

        n_b = sec.backbone_count
        for frac, w in zip(samples.quad_s[i], samples.quad_w[i]):
            v = ca.jtimes(_point(q, pv, frames, i, frac), q, qd)
            ke += 0.5 * n_b * w * length * rho_a * ca.dot(v, v)
            ke += spin(frac, n_b * w * length * rho_i, n_b * w * length * 2.0 * rho_i)
        for frac in samples.disk_s[i]:
            v = ca.jtimes(_point(q, pv, frames, i, frac), q, qd)
            ke += 0.5 * sec.disk_mass * ca.dot(v, v)
            ke += spin(frac, sec.disk_inertia, sec.disk_polar_inertia)
        for end, mass, rod in slides:
            if end == i:
                ke += 0.5 * mass * ca.jtimes(rod, q, qd) ** 2
    return ke


def kinetic_energy_xi(xi: ca.SX, xid: ca.SX, pv: SymbolicParams, samples: ArcSamples,
                      lumped: LumpedInertia | None = None) -> ca.SX:
    """Kinetic energy [J] in the regular coordinates: ``1/2 sum_k w_k |y_k'|^2`` over the
    points of :func:`lumped_inertia` plus :func:`rotational_energy`."""
    lumped = lumped_inertia(xi, pv, samples) if lumped is None else lumped
    ke = rotational_energy(xi, xid, pv, samples, lumped.chain.table)
    for w, y in lumped.points:
        v = lumped.chain.jtimes(y, xid)
        ke += 0.5 * w * ca.dot(v, v)
    return lumped.chain.finalize(ke)


def potential_energy(q: ca.SX, pv: SymbolicParams, samples: ArcSamples) -> ca.SX:
    """Potential energy (scalar) [J]: bending of all backbones and gravity (paper eq. 10)."""
    frames = kin.section_frames(q, pv)
    g = pv.gravity
    pe = ca.SX(0)
    for i in range(pv.n_sections):
        sec = pv.section(i)
        length = sec.length
        pe += sec.backbone_count * sec.youngs_modulus * sec.backbone_second_moment \
            * q[2 * i] ** 2 / (2.0 * length)
        for frac, w in zip(samples.quad_s[i], samples.quad_w[i]):
            pe -= sec.backbone_count * sec.density * sec.backbone_area * w * length \
                * ca.dot(g, _point(q, pv, frames, i, frac))
        for frac in samples.disk_s[i]:
            pe -= sec.disk_mass * ca.dot(g, _point(q, pv, frames, i, frac))
    return pe


def damping_matrix_xi(xi: ca.SX, pv: SymbolicParams) -> ca.SX:
    """Viscous damping ``D(xi)`` (2n, 2n) [N m s/rad] of the dissipation
    ``1/2 sum_i (d_bend thetad_i^2 + d_plane theta_i^2 Phid_i^2)``.

    Per section ``d_bend e_r e_r^T + d_plane e_t e_t^T`` with ``e_r = xi_i / theta_i``;
    on a straight section, where ``e_r`` is undefined, the mean
    ``(d_bend + d_plane) / 2 I`` (it is continuous there if ``d_bend = d_plane``: an
    isotropic bending damping).
    """
    n = pv.n_sections
    d = ca.SX.zeros(2 * n, 2 * n)
    for i in range(n):
        sec = pv.section(i)
        x, y = xi[2 * i], xi[2 * i + 1]
        t2 = x * x + y * y
        straight = t2 == 0
        t2s = ca.if_else(straight, 1.0, t2)
        rr = ca.if_else(straight, 0.5 * ca.SX.eye(2),
                        ca.vertcat(ca.horzcat(x * x, x * y), ca.horzcat(x * y, y * y)) / t2s)
        d[2 * i:2 * i + 2, 2 * i:2 * i + 2] = sec.damping_plane * ca.SX.eye(2) \
            + (sec.damping_bend - sec.damping_plane) * rr
    return d


def damping_matrix(q: ca.SX, pv: SymbolicParams) -> ca.SX:
    """The same damping in the paper's coordinates, ``T^T diag(d_bend, d_plane theta^2) T``
    (2n, 2n), ``T = d(theta, Phi)/dq`` (smooth in ``q``)."""
    n = pv.n_sections
    d = ca.SX.zeros(2 * n, 2 * n)
    for i in range(n):
        sec = pv.section(i)
        d[2 * i, 2 * i] = sec.damping_bend
        # Phi_i = sum_{k<=i} phi_k: d(Phid_i^2) couples every phi_k, k <= i.
        for j in range(i + 1):
            for k in range(i + 1):
                d[2 * j + 1, 2 * k + 1] += sec.damping_plane * q[2 * i] ** 2
    return d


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
