"""Symbolic PCC kinematics: section transforms, forward and inverse kinematics, tendons.

All functions take and return CasADi ``SX`` expressions; :mod:`contirobot_casadi.model`
wraps them into named ``casadi.Function`` objects.

Conventions (docs/MODEL.md): ``q = [theta_1, phi_1, ..., theta_n, phi_n]``; the transform of
section ``i`` is ``[Rz(phi_i) 0; 0 1] [Ry(theta_i) P_i; 0 1]`` with
``P_i = L_i [(1 - cos theta_i)/theta_i, 0, sin theta_i / theta_i]``.
"""

from __future__ import annotations

import math

import casadi as ca

from .parameters import N_TENDONS, SymbolicParams

#: Below this |u| the functions (1 - cos u)/u and sin(u)/u use their Taylor
#: series.  Above it the closed form loses at most ~2e-16 / |u|^(k+1) in its
#: k-th derivative, so up to the third derivative (which the implicit
#: integrator's Jacobian of C reaches) it stays at the 1e-13 level.
SERIES_THRESHOLD = 0.2
#: Terms of the Taylor series: the first neglected term at |u| = 0.2 is
#: 0.2^12 / 13! ~ 7e-19 and its third derivative ~1e-13, so the series is
#: exact to machine precision in value and in the derivatives the dynamics need.
_SERIES_TERMS = 6


def _series(u: ca.SX, first_factorial: int) -> ca.SX:
    """sum_k (-1)^k u^(2k) / (2k + first_factorial)!, in Horner form in u^2."""
    u2 = u * u
    acc = ca.SX(0)
    for k in reversed(range(_SERIES_TERMS)):
        acc = (-1) ** k / math.factorial(2 * k + first_factorial) + u2 * acc
    return acc


def arc_factors(u: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """``(1 - cos u)/u``, ``sin(u)/u``, ``cos u`` and ``sin u``, smooth at u = 0.

    All four come from one sine and one cosine of ``u/2`` (which the compiler
    can fuse into one ``sincos``): ``1 - cos u = 2 sin^2(u/2)`` (no cancellation)
    and ``sin u = 2 sin(u/2) cos(u/2)``.  Below :data:`SERIES_THRESHOLD` the
    two ratios use their Taylor series, and the closed form is fed a safe
    argument so that it never divides by zero (CasADi's ``if_else`` evaluates
    both branches).
    """
    sh, ch = ca.sin(0.5 * u), ca.cos(0.5 * u)
    sin_u, cos_u = 2.0 * sh * ch, 1.0 - 2.0 * sh * sh
    small = ca.fabs(u) < SERIES_THRESHOLD
    u_safe = ca.if_else(small, 1.0, u)
    versine = ca.if_else(small, u * _series(u, 2), 2.0 * sh * sh / u_safe)
    sinc_u = ca.if_else(small, _series(u, 1), sin_u / u_safe)
    return versine, sinc_u, cos_u, sin_u


def versine_over(u: ca.SX) -> ca.SX:
    """(1 - cos u) / u, smooth and exact at u = 0 (where it is 0)."""
    return arc_factors(u)[0]


def sinc(u: ca.SX) -> ca.SX:
    """sin(u) / u, smooth and exact at u = 0 (where it is 1)."""
    return arc_factors(u)[1]


def rot_y(a: ca.SX) -> ca.SX:
    """Rotation matrix about y by ``a`` [rad]."""
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(c, 0, s), ca.horzcat(0, 1, 0), ca.horzcat(-s, 0, c))


def rot_z(a: ca.SX) -> ca.SX:
    """Rotation matrix about z by ``a`` [rad]."""
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))


def section_transform(theta: ca.SX, phi: ca.SX, length: ca.SX, s: ca.SX | float | None = None
                      ) -> tuple[ca.SX, ca.SX]:
    """Rotation and position of arc length ``s`` of a section in the section's base frame.

    Parameters
    ----------
    theta, phi : SX
        Bending angle and bending-plane angle of the section [rad].
    length : SX
        Section length ``L`` [m].
    s : SX or float, optional
        Arc length [m], ``0 <= s <= L`` (default ``L``: the section's end).

    Returns
    -------
    R : SX (3, 3)
        ``Rz(phi) Ry(theta s / L)``.
    P : SX (3,)
        ``Rz(phi) s [(1 - cos u)/u, 0, sin u / u]`` with ``u = theta s / L`` [m].
    """
    s = length if s is None else s
    u = theta * s / length
    rz = rot_z(phi)
    f1, f2, c, sn = arc_factors(u)
    local = ca.vertcat(s * f1, 0, s * f2)
    ry = ca.vertcat(ca.horzcat(c, 0, sn), ca.horzcat(0, 1, 0), ca.horzcat(-sn, 0, c))
    return ca.mtimes(rz, ry), ca.mtimes(rz, local)


def section_frames(q: ca.SX, pv: SymbolicParams) -> list[tuple[ca.SX, ca.SX]]:
    """Frames ``T(0 -> i)`` at the end of every section, ``i = 0..n`` (``i = 0``: base).

    Returns a list of ``(R, x)`` pairs, rotation (3, 3) and origin (3,) in the base frame.
    """
    frames = [(ca.SX.eye(3), ca.SX.zeros(3))]
    for i in range(pv.n_sections):
        r_prev, x_prev = frames[-1]
        r_loc, p_loc = section_transform(q[2 * i], q[2 * i + 1], pv.section(i).length)
        frames.append((ca.mtimes(r_prev, r_loc), x_prev + ca.mtimes(r_prev, p_loc)))
    return frames


def point_on_section(q: ca.SX, pv: SymbolicParams, i: int, s: ca.SX | float,
                     frames: list[tuple[ca.SX, ca.SX]] | None = None) -> ca.SX:
    """Position (3,) in the base frame of arc length ``s`` [m] of section ``i`` (0-based)."""
    frames = section_frames(q, pv) if frames is None else frames
    r_prev, x_prev = frames[i]
    _, p_loc = section_transform(q[2 * i], q[2 * i + 1], pv.section(i).length, s)
    return x_prev + ca.mtimes(r_prev, p_loc)


def forward_kinematics(q: ca.SX, pv: SymbolicParams) -> ca.SX:
    """Task-space vector ``X = [X_1; ...; X_n]`` (3n,): every section's end point [m]."""
    return ca.vertcat(*[x for _, x in section_frames(q, pv)[1:]])


def tendon_lengths(q: ca.SX, pv: SymbolicParams) -> ca.SX:
    """Secondary-backbone lengths (3n,) [m], paper eq. 6.

    ``L_ij = L_i - r_d theta_i cos(sum_{k<=i} phi_k + (j - 1) beta)``.
    """
    out = []
    phi_sum = ca.SX(0)
    for i in range(pv.n_sections):
        sec = pv.section(i)
        phi_sum = phi_sum + q[2 * i + 1]
        for j in range(N_TENDONS):
            out.append(sec.length - sec.pitch_radius * q[2 * i]
                       * ca.cos(phi_sum + j * sec.tendon_spacing))
    return ca.vertcat(*out)


def inverse_kinematics(x: ca.SX, pv: SymbolicParams) -> tuple[ca.SX, ca.SX]:
    """Configuration from section end points, paper eq. 4 (corrected).

    Each end point is expressed in the frame at the end of the previous section,
    then ``phi = atan2(y, x)``, ``theta = 2 atan2(sqrt(x^2 + y^2), z)``
    (``theta`` in ``[0, 2 pi)``; ``phi = 0`` where ``theta = 0``).

    Returns
    -------
    q : SX (2n,)
        The configuration [rad].
    residual : SX (n,)
        Per section, chord length minus the chord ``L sinc(theta/2)`` that an
        inextensible section of bending ``theta`` has [m].  A target is reachable
        only where it is zero.
    """
    n = pv.n_sections
    r_prev, x_prev = ca.SX.eye(3), ca.SX.zeros(3)
    qs, res = [], []
    for i in range(n):
        length = pv.section(i).length
        local = ca.mtimes(r_prev.T, x[3 * i:3 * i + 3] - x_prev)
        lx, ly, lz = local[0], local[1], local[2]
        rho2 = lx * lx + ly * ly
        rho = ca.sqrt(rho2)
        theta = 2.0 * ca.atan2(rho, lz)
        # atan2(0, 0) is 0 in CasADi's C and in C99, which is the convention we want.
        phi = ca.if_else(rho2 > 0, ca.atan2(ly, lx), 0.0)
        chord = ca.sqrt(rho2 + lz * lz)
        res.append(chord - length * sinc(0.5 * theta))
        qs += [theta, phi]
        r_loc, p_loc = section_transform(theta, phi, length)
        x_prev = x_prev + ca.mtimes(r_prev, p_loc)
        r_prev = ca.mtimes(r_prev, r_loc)
    return ca.vertcat(*qs), ca.vertcat(*res)
