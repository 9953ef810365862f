"""Symbolic PCC kinematics: section transforms, forward and inverse kinematics, the paper's rods.

All functions take and return CasADi ``SX`` expressions; :mod:`contirobot_casadi.model`
wraps them into named ``casadi.Function`` objects.

Conventions (docs/MODEL.md): ``q = [theta_1, phi_1, ..., theta_n, phi_n]``; the transform of
section ``i`` is ``[Rz(phi_i) 0; 0 1] [Ry(theta_i) P_i; 0 1]`` with
``P_i = L_i [(1 - cos theta_i)/theta_i, 0, sin theta_i / theta_i]``.

These are the paper's frames: a change of ``phi_i`` spins them about their own axis.
The *physical* (non-twisting) frame at the end of section ``i`` differs from the paper's
by ``Rz(Phi_i)``, ``Phi_i = sum_{k<=i} phi_k``: relative to the previous physical frame it
is ``Rz(Phi_i) Ry(theta_i) Rz(-Phi_i)``, a rotation by ``theta_i`` about
``(-sin Phi_i, cos Phi_i, 0)``.  Positions are the same in both descriptions.

The *regular* coordinates ``xi = [xi_1; ...; xi_n]``, ``xi_i = theta_i (cos Phi_i,
sin Phi_i)`` (Della Santina et al., RA-L 2020), describe the same shapes without the
singularity of ``(theta, phi)`` at a straight section: every ``*_xi`` function below is
an analytic function of ``xi`` (of ``theta^2``, never of ``sqrt``).
"""

from __future__ import annotations

import itertools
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


#: Below this ``u`` the even factors of the regular coordinates (:func:`even_family`) are
#: Taylor series in ``u^2``.  Above it their higher members come from the recursion
#: ``c_{k+2} = (1/k! - c_k)/u^2``, which loses about (k+2)!/(k! u^2) per step: at 0.3 the
#: members up to c_6 (second derivatives of sinc and f) stay at the 1e-12 level.
FAMILY_THRESHOLD = 0.3
#: Terms of those series: the first neglected one at u = 0.3 is below 0.09^7/15! ~ 4e-20.
_FAMILY_TERMS = 7
#: From this member on one term fewer does: its first neglected term at u = 0.3,
#: 0.09^6/18! ~ 8e-23, is 6e-20 of c_6, and its second derivative in u^2 (what the
#: integrators' Jacobians of the dynamics reach) 6e-13 of c_6's.
_FAMILY_SHORT_FROM = 6


def even_family(t2: ca.SX, sigma: float = 1.0, count: int = 3) -> list[ca.SX]:
    """``c_1 .. c_count`` at ``u = sigma theta``: ``c_k(u) = sum_j (-1)^j u^(2j) / (2j + k)!``.

    ``c_1 = sin(u)/u``, ``c_2 = (1 - cos u)/u^2``, ``c_3 = (u - sin u)/u^3``, and
    ``c_{k+2} = (1/k! - c_k)/u^2``; every ``c_k`` is even in ``u``, an analytic function of
    ``t2 = theta^2 >= 0`` (no square root at ``theta = 0``), with
    ``d c_k / d(u^2) = (k c_{k+2} - c_{k+1}) / 2``, so that derivatives of any order are
    members of the family.  Below :data:`FAMILY_THRESHOLD` they are Taylor series in
    ``u^2 = sigma^2 t2``.  The closed forms get a safe argument (CasADi's ``if_else``
    evaluates both branches): ``theta`` is ``sqrt(t2)`` only where
    ``t2 >= FAMILY_THRESHOLD^2``, which holds wherever ``u >= FAMILY_THRESHOLD`` since
    ``sigma <= 1``, and it is the same expression for every ``sigma`` (one square root
    per section).  Where the series is used the closed forms are evaluated at ``u = 1``
    instead (at small u their upward recursion grows by 1/u^2 per step), so that they stay
    of the size of the series and finite, and the choice is
    ``closed + small (series - closed)`` with ``small`` 0 or 1: exactly the closed form
    where it is used, the series to a rounding of its own size where that is, in three
    operations where CasADi's ``if_else`` takes four and, in C, two branches (measured:
    -3 % instructions of the forward dynamics).

    One ``sigma`` of :func:`even_families`, whose sine and cosine of ``u/2`` are the same
    expressions, so that a common-subexpression pass merges them with that function's.
    """
    return even_families(t2, (sigma,), count)[0]


#: Longest chain of angle additions behind one derived sine/cosine (:func:`half_angle_plan`).
MAX_ADDITION_DEPTH = 2
#: Largest estimated relative error of a derived sine, in units of a called one's
#: (:func:`half_angle_plan`): the closed forms' upward recursion multiplies an error of
#: sin(u/2) by ~1e5 in c_6 at u = FAMILY_THRESHOLD (its note), so a derived node costs
#: about this factor there (measured over u in [0.3, 1.2] at the default samples: c_6 at
#: most 2.7e-11 relative, against 1.3e-11 with one sincos per fraction).
MAX_ADDITION_ERROR = 3.5
#: Two arc fractions are the same angle for the additions if they differ by less than this
#: (the Gauss-Legendre nodes are mirror pairs to the last bit or so).
_SIGMA_MATCH = 4e-16


def half_angle_plan(sigmas) -> list[tuple]:
    """How to get ``sin, cos`` of ``sigma theta/2`` for every ``sigma`` from few ``sincos``.

    Parameters
    ----------
    sigmas : iterable of float
        Arc fractions of one section, in (0, 1].

    Returns
    -------
    list of tuple
        In evaluation order, ``(sigma, op, a, b, depth, err)``: ``op`` is ``"call"`` (a sine
        and a cosine of ``sigma theta/2``; ``a = b = None``, depth 0, err 1) or ``"sum"`` /
        ``"diff"`` (the angle ``a + b`` / ``a - b`` of two fractions earlier in the list, by
        the addition theorems; ``a = b`` doubles).  ``err`` estimates the sine's relative
        error in units of a called one's: the operands' errors, scaled by
        ``(a + b) / sigma`` (a difference cancels, a sum does not, as the sines of angles
        up to ``pi/2`` add), plus one for the products' rounding.

    The section end ``sigma = 1`` comes first (wherever it is asked for), then the others
    in increasing order, so that a node ``s > 1/2`` whose mirror ``1 - s`` was asked for
    can be ``1 - (1 - s)``, the smaller angle subtracted.  A fraction is derived where an
    addition of depth at most :data:`MAX_ADDITION_DEPTH` and error at most
    :data:`MAX_ADDITION_ERROR` gives it (the most accurate one), else called.
    """
    want = sorted({float(s) for s in sigmas})
    order = ([1.0] if 1.0 in want else []) + [s for s in want if s != 1.0]
    plan: list[tuple] = []
    known: dict[float, tuple[int, float]] = {}  # sigma -> (depth, err)
    for s in order:
        best = (s, "call", None, None, 0, 1.0)
        for (a, (da, ea)), (b, (db, eb)) in itertools.product(known.items(), repeat=2):
            if abs(a + b - s) < _SIGMA_MATCH and a >= b:
                op = "sum"
            elif abs(a - b - s) < _SIGMA_MATCH and a > b:
                op = "diff"
            else:
                continue
            depth, err = max(da, db) + 1, (a * ea + b * eb) / s + 1.0
            if depth <= MAX_ADDITION_DEPTH and err <= MAX_ADDITION_ERROR \
                    and (best[1] == "call" or err < best[-1]):
                best = (s, op, a, b, depth, err)
        plan.append(best)
        known[s] = (best[4], best[5])
    return plan


def half_angle_sincos(half: ca.SX, sigmas) -> dict[float, tuple[ca.SX, ca.SX]]:
    """``(sin, cos)`` of ``sigma half`` for every ``sigma``, by :func:`half_angle_plan`.

    A called node's argument is ``sigma * half`` (``half`` itself at ``sigma = 1``), which is
    bit for bit ``(sigma theta)/2`` when ``half = theta/2``.  The derived ones differ from
    a direct ``sincos`` by a few ulp.
    """
    out: dict[float, tuple[ca.SX, ca.SX]] = {}
    for s, op, a, b, _, _ in half_angle_plan(sigmas):
        if op == "call":
            arg = half if s == 1.0 else s * half
            out[s] = (ca.sin(arg), ca.cos(arg))
            continue
        (sa, ca_), (sb, cb) = out[a], out[b]
        if a == b:  # 1 - 2 sin^2: no cancellation while the half angle is small
            out[s] = (2.0 * sa * ca_, 1.0 - 2.0 * sa * sa)
        elif op == "sum":
            out[s] = (sa * cb + ca_ * sb, ca_ * cb - sa * sb)
        else:
            out[s] = (sa * cb - ca_ * sb, ca_ * cb + sa * sb)
    return out


#: sin and cos of 1/2: the closed forms' half angle where the series is used (u = 1).
_SIN_HALF, _COS_HALF = math.sin(0.5), math.cos(0.5)


def even_families(t2: ca.SX, sigmas, count: int = 3) -> list[list[ca.SX]]:
    """:func:`even_family` of one section at several arc fractions, sharing the trigonometry.

    Parameters
    ----------
    t2 : SX
        ``theta^2`` of the section [rad^2].
    sigmas : sequence of float or SX
        Arc fractions in [0, 1]; numeric ones get their ``sin, cos (u/2)`` from as few
        ``sincos`` as :func:`half_angle_plan` finds (the disks at ``k/m`` and the mirror
        pairs of Gauss-Legendre nodes by the addition theorems), symbolic ones a call each.
    count : int
        Members ``c_1 .. c_count`` per fraction.

    Returns
    -------
    list of list of SX
        Per fraction, ``[c_1, ..., c_count]``.

    The additions run on the closed forms' own argument ``theta = sqrt(t2)`` (1 where
    ``t2 < FAMILY_THRESHOLD^2``), every fraction at its true ``sigma theta``; where a
    fraction's ``u`` is below the threshold its closed forms are then moved to ``u = 1``
    by ``x + small (value at 1 - x)``, the same choice as for ``u`` itself, so that the
    series switch, the values and the finiteness of every derivative are those of one
    ``sincos`` per fraction.
    """
    theta = ca.sqrt(ca.if_else(t2 < FAMILY_THRESHOLD ** 2, 1.0, t2))
    numeric = [float(s) for s in sigmas if isinstance(s, (int, float))]
    trig = half_angle_sincos(0.5 * theta, numeric) if numeric else {}
    out = []
    for sigma in sigmas:
        if isinstance(sigma, (int, float)):
            sh, ch = trig[float(sigma)]
        else:
            sh, ch = ca.sin(0.5 * (sigma * theta)), ca.cos(0.5 * (sigma * theta))
        out.append(_family(t2, sigma, count, theta, sh, ch))
    return out


def _family(t2: ca.SX, sigma, count: int, theta: ca.SX, sh: ca.SX, ch: ca.SX) -> list[ca.SX]:
    """:func:`even_family` from ``theta`` (safe) and ``sin, cos`` of ``sigma theta / 2``."""
    u2 = sigma * sigma * t2
    small = u2 < FAMILY_THRESHOLD ** 2
    u = sigma * theta
    if not (isinstance(sigma, (int, float)) and sigma == 1.0):
        # (at sigma = 1, small is theta's own switch: u is 1 already)
        u = u + small * (1.0 - u)
        sh = sh + small * (_SIN_HALF - sh)  # sin, cos of u/2 at the substituted u = 1
        ch = ch + small * (_COS_HALF - ch)
    inv_u = 1.0 / u  # one division: the others are products
    inv_uu = inv_u * inv_u
    closed = [2.0 * sh * ch * inv_u, 2.0 * sh * sh * inv_uu]
    while len(closed) < count:
        k = len(closed) - 1  # c_{k+2} from c_k, k = 1, 2, ...
        closed.append((1.0 / math.factorial(k) - closed[k - 1]) * inv_uu)
    # The series of the top two members; below them the downward recursion
    # c_k = 1/k! - u^2 c_{k+2}, which is stable where u is small.
    series = {k: _series_u2(u2, k, _FAMILY_TERMS - (k >= _FAMILY_SHORT_FROM))
              for k in (count - 1, count) if k >= 1}
    for k in range(count - 2, 0, -1):
        series[k] = 1.0 / math.factorial(k) - u2 * series[k + 2]
    return [closed[k] + small * (series[k + 1] - closed[k]) for k in range(count)]


def even_factors(t2: ca.SX, sigma: float = 1.0) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """``sin(u)/u``, ``(1 - cos u)/u^2``, ``(u - sin u)/u^3``, ``cos u`` at ``u = sigma theta``.

    The first three members of :func:`even_family`; ``cos u = 1 - u^2 (1 - cos u)/u^2``.
    """
    c1, c2, c3 = even_family(t2, sigma, 3)
    return c1, c2, c3, 1.0 - sigma * sigma * t2 * c2


def _series_u2(u2: ca.SX, first_factorial: int, terms: int = _SERIES_TERMS) -> ca.SX:
    """sum_k (-1)^k u2^k / (2k + first_factorial)!, in Horner form (:func:`_series` in u^2)."""
    acc = ca.SX(0)
    for k in reversed(range(terms)):
        acc = (-1) ** k / math.factorial(2 * k + first_factorial) + u2 * acc
    return acc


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
    """The paper's secondary-backbone lengths (3n,) [m], eq. 6.

    ``L_ij = L_i - r_d theta_i cos(sum_{k<=i} phi_k + (j - 1) beta)``: the reference
    the tests hold :mod:`contirobot_casadi.tendons` to (the model's tendon lengths,
    of any robot, are built there).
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


# ----------------------------------------------------------------- regular coordinates
class FactorTable:
    """Symbols that stand for the even factors of every sampled arc, to differentiate cheaply.

    The dynamics differentiate every point twice with respect to ``xi``; through the
    factors' series and closed forms, automatic differentiation would repeat that work
    for each of the ``2n`` directions.  Instead each distinct ``(section, sigma)`` gets
    three symbols ``F = (sinc, f, g)`` (:func:`even_factors`; ``cos u = 1 - u^2 f``), the
    expressions are built on them, and :class:`contirobot_casadi.dynamics.Chain`
    differentiates through ``F(theta^2)`` by the chain rule, with ``dF/dtheta^2`` formed once.
    """

    def __init__(self) -> None:
        self.entries: list[tuple[int, float, ca.SX, ca.SX]] = []  # (i, sigma, symbols, t2)
        self._index: dict[tuple[int, float], int] = {}

    def factors(self, i: int, sigma: float, t2: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
        """``(sinc, f, g, cos)`` of arc fraction ``sigma`` of section ``i`` as symbols."""
        key = (i, float(sigma))
        if key not in self._index:
            self._index[key] = len(self.entries)
            self.entries.append((i, float(sigma), ca.SX.sym(f"arc{i}_{len(self.entries)}", 3),
                                 t2))
        sym = self.entries[self._index[key]][2]
        return sym[0], sym[1], sym[2], 1.0 - sigma * sigma * t2 * sym[1]

    def families(self, count: int) -> list[list[ca.SX]]:
        """``[c_1 .. c_count]`` (:func:`even_family`) of every entry, in entry order.

        The entries of one section share their trigonometry (:func:`even_families`).
        """
        by_section: dict[int, list[int]] = {}
        for k, (i, _, _, _) in enumerate(self.entries):
            by_section.setdefault(i, []).append(k)
        out: list[list[ca.SX]] = [[] for _ in self.entries]
        for ks in by_section.values():
            t2 = self.entries[ks[0]][3]
            for k, fam in zip(ks, even_families(t2, [self.entries[k][1] for k in ks], count)):
                out[k] = fam
        return out


def xi_section_transform(xi_i: ca.SX, length: ca.SX, sigma: ca.SX | float = 1.0,
                         factors: tuple | None = None) -> tuple[ca.SX, ca.SX]:
    """Physical rotation and position of arc fraction ``sigma`` of a section, from ``xi_i``.

    With ``k = (-xi_y, xi_x, 0)`` (``|k| = theta``), ``v = sigma k`` and ``u = sigma theta``:
    ``R = I + sinc(u) [v]x + (1 - cos u)/u^2 [v]x^2`` (Rodrigues; ``Rz(Phi) Ry(u) Rz(-Phi)``)
    and ``P = L sigma [sigma (1 - cos u)/u^2 xi, sinc(u)]``, in the section's base frame.

    Parameters
    ----------
    xi_i : SX (2,)
        The section's regular coordinates [rad].
    length : SX
        Section length [m].
    sigma : SX or float
        Arc fraction ``s / L`` in [0, 1].
    factors : tuple, optional
        ``(sinc, f, g, cos)`` to use (symbols of a :class:`FactorTable`); default
        :func:`even_factors`.

    Returns
    -------
    R : SX (3, 3)
    P : SX (3,) [m]
    """
    x, y = xi_i[0], xi_i[1]
    t2 = x * x + y * y
    sinc_u, vers2, _, cos_u = even_factors(t2, sigma) if factors is None else factors
    # [v]x^2 = v v^T - u^2 I, so R = cos u I + sinc(u) [v]x + f(u) v v^T, entry by entry
    sx, sy = sigma * x, sigma * y
    fxy = -vers2 * sx * sy
    rot = ca.vertcat(ca.horzcat(cos_u + vers2 * sy * sy, fxy, sinc_u * sx),
                     ca.horzcat(fxy, cos_u + vers2 * sx * sx, sinc_u * sy),
                     ca.horzcat(-sinc_u * sx, -sinc_u * sy, cos_u))
    pos = length * sigma * ca.vertcat(sigma * vers2 * x, sigma * vers2 * y, sinc_u)
    return rot, pos


def _table_factors(table: FactorTable | None, xi: ca.SX, i: int, sigma: float):
    if table is None:
        return None
    x, y = xi[2 * i], xi[2 * i + 1]
    return table.factors(i, sigma, x * x + y * y)


def xi_frames(xi: ca.SX, pv: SymbolicParams, table: FactorTable | None = None
              ) -> list[tuple[ca.SX, ca.SX]]:
    """Physical frames ``(R, o)`` at the base and at the end of every section, from ``xi``."""
    frames = [(ca.SX.eye(3), ca.SX.zeros(3))]
    for i in range(pv.n_sections):
        r_prev, x_prev = frames[-1]
        r_loc, p_loc = xi_section_transform(xi[2 * i:2 * i + 2], pv.section(i).length, 1.0,
                                            _table_factors(table, xi, i, 1.0))
        frames.append((ca.mtimes(r_prev, r_loc), x_prev + ca.mtimes(r_prev, p_loc)))
    return frames


def xi_point_on_section(xi: ca.SX, pv: SymbolicParams, i: int, sigma: ca.SX | float,
                        frames: list[tuple[ca.SX, ca.SX]] | None = None,
                        table: FactorTable | None = None) -> ca.SX:
    """Position (3,) [m] in the base frame of arc fraction ``sigma`` of section ``i``."""
    frames = xi_frames(xi, pv, table) if frames is None else frames
    r_prev, x_prev = frames[i]
    _, p_loc = xi_section_transform(xi[2 * i:2 * i + 2], pv.section(i).length, sigma,
                                    _table_factors(table, xi, i, sigma))
    return x_prev + ca.mtimes(r_prev, p_loc)


def xi_forward_kinematics(xi: ca.SX, pv: SymbolicParams) -> ca.SX:
    """Section end points ``X`` (3n,) [m] from the regular coordinates."""
    return ca.vertcat(*[x for _, x in xi_frames(xi, pv)[1:]])


def xi_tendon_lengths(xi: ca.SX, pv: SymbolicParams) -> ca.SX:
    """The paper's secondary-backbone lengths (3n,) [m], linear in ``xi``:
    ``L_ij = L_i - r_d (xi_x cos((j - 1) beta) - xi_y sin((j - 1) beta))`` (its rods'
    sliding inertia; :mod:`contirobot_casadi.tendons` routes the tendons of any robot)."""
    out = []
    for i in range(pv.n_sections):
        sec = pv.section(i)
        x, y = xi[2 * i], xi[2 * i + 1]
        for j in range(N_TENDONS):
            a = j * sec.tendon_spacing
            out.append(sec.length - sec.pitch_radius * (x * ca.cos(a) - y * ca.sin(a)))
    return ca.vertcat(*out)


def xi_from_q(q: ca.SX) -> ca.SX:
    """Regular coordinates ``xi_i = theta_i (cos Phi_i, sin Phi_i)`` (2n,),
    ``Phi_i = sum_{k<=i} phi_k``."""
    out, phi_sum = [], ca.SX(0)
    for i in range(q.numel() // 2):
        phi_sum = phi_sum + q[2 * i + 1]
        out += [q[2 * i] * ca.cos(phi_sum), q[2 * i] * ca.sin(phi_sum)]
    return ca.vertcat(*out)


def q_from_xi(xi: ca.SX, xid: ca.SX) -> tuple[ca.SX, ca.SX]:
    """The paper's ``(q, qd)`` of a regular state ``(xi, xid)``.

    ``theta_i = |xi_i| >= 0``; ``Phi_i = atan2(xi_y, xi_x)`` and
    ``phi_i = Phi_i - Phi_{i-1}`` wrapped to ``(-pi, pi]``; ``thetad_i = e_r . xid_i``,
    ``Phid_i = e_t . xid_i / theta_i``.  On a straight section (``xi_i = 0``) ``phi_i`` is
    undefined: the convention is ``phi_i = 0`` and ``phid_i = 0`` (``Phi_i = Phi_{i-1}``),
    and ``thetad_i`` is the rate along the previous section's bending plane.
    """
    n = xi.numel() // 2
    q, qd = [], []
    big_phi, big_phid = ca.SX(0), ca.SX(0)
    for i in range(n):
        x, y = xi[2 * i], xi[2 * i + 1]
        xd, yd = xid[2 * i], xid[2 * i + 1]
        t2 = x * x + y * y
        straight = t2 == 0
        theta = ca.sqrt(t2)
        t_safe = ca.if_else(straight, 1.0, theta)
        phi_abs = ca.if_else(straight, big_phi, ca.atan2(y, x))
        c = ca.if_else(straight, ca.cos(big_phi), x / t_safe)
        s = ca.if_else(straight, ca.sin(big_phi), y / t_safe)
        thetad = c * xd + s * yd
        phid_abs = ca.if_else(straight, big_phid, (c * yd - s * xd) / t_safe)
        rel = phi_abs - big_phi
        q += [theta, ca.atan2(ca.sin(rel), ca.cos(rel))]
        qd += [thetad, phid_abs - big_phid]
        big_phi, big_phid = phi_abs, phid_abs
    return ca.vertcat(*q), ca.vertcat(*qd)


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
