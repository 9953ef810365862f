"""Tendon routing: where the tendons (and push-pull rods) run, and how long they are.

Built in the regular coordinates ``xi`` (:mod:`contirobot_casadi.kinematics`) on the
*physical* disk frames, which do not twist along the backbone: relative to the
frame at the start of section ``i``, the disk at arc fraction ``sigma`` has the
rotation ``Rz(Phi_i) Ry(sigma theta_i) Rz(-Phi_i)``
(:func:`kinematics.xi_section_transform`), and at the base the disk frame is the
base frame.  A tendon's hole on a disk of section ``i`` is at the disk frame's
origin plus ``R r (cos a, sin a, 0)``, ``a`` its angle, ``r`` its radius
(:meth:`TendonParams.radius_in`).  Two paths (docs/MODEL.md, "Tendon routing"):

- ``"straight"``: from the hole in the plate at the start of ``start_section``
  (``s = 0``) through the hole of every disk up to the last disk of
  ``end_section``, straight in between; its length is the sum of the segments.  A
  tendon that ends in a distal section therefore also depends on (and bends) every
  proximal section it passes.
- ``"arc"``: parallel to the backbone at distance ``r``; per section it spans,
  ``L_i - r (xi_x cos a + xi_y sin a) = L_i - r theta_i cos(Phi_i - a)`` (the
  paper's eq. 6), linear in ``xi``.

The paper's built-in rods (:func:`parameters.paper_rods`, when the robot's tendons
are exactly those) take their angles ``-j beta`` from the runtime
``tendon_spacing`` as eq. 6 does; every other tendon's angle is structural.
The functions of ``q`` are compositions with ``xi(q)`` (:func:`kinematics.xi_from_q`).
"""

from __future__ import annotations

import math

import casadi as ca

from . import kinematics as kin
from .parameters import N_TENDONS, RobotParams, SymbolicParams, TendonParams


def _hole_angle(robot: RobotParams, k: int, pv: SymbolicParams, paper: bool
                ) -> tuple[ca.SX, ca.SX]:
    """``(cos a, sin a)`` of tendon ``k``'s hole angle ``a`` (``paper``: the paper's rods)."""
    tendon = robot.tendons[k]  # type: ignore[index]
    if paper:
        # Rod j of section i: a = -j beta, beta the runtime tendon_spacing.
        i, j = divmod(k, N_TENDONS)
        a = -j * pv.section(i).tendon_spacing
        return ca.cos(a), ca.sin(a)
    a = tendon.angle
    return ca.SX(math.cos(a)), ca.SX(math.sin(a))


def _radius(tendon: TendonParams, pv: SymbolicParams, i: int) -> ca.SX:
    """Hole radius [m] of ``tendon`` in section ``i`` (0-based): its own, or the pitch radius."""
    return pv.section(i).pitch_radius if tendon.radius is None else ca.SX(tendon.radius)


def _arc_length(tendon: TendonParams, xi: ca.SX, pv: SymbolicParams, ca_: ca.SX,
                sa: ca.SX) -> ca.SX:
    """Length [m] of an arc tendon: ``sum_i L_i - r_i (xi_x cos a + xi_y sin a)``."""
    total = ca.SX(0)
    for i in tendon.section_indices:
        sec = pv.section(i)
        x, y = xi[2 * i], xi[2 * i + 1]
        total = total + (sec.length - _radius(tendon, pv, i) * (x * ca_ + y * sa))
    return total


def disk_frames(xi: ca.SX, pv: SymbolicParams, disks: tuple[int, ...]
                ) -> list[list[tuple[ca.SX, ca.SX]]]:
    """Physical frames ``(R, o)`` in the base frame of every disk, per section.

    Entry ``i`` lists, for section ``i`` (0-based), the plate at its start
    (``s = 0``) and then its ``m_i`` disks at ``s = k L_i / m_i``.
    """
    frames = kin.xi_frames(xi, pv)
    out = []
    for i, m in enumerate(disks):
        r_prev, o_prev = frames[i]
        per = [(r_prev, o_prev)]
        for d in range(1, m + 1):
            r_loc, p_loc = kin.xi_section_transform(xi[2 * i:2 * i + 2], pv.section(i).length,
                                                    d / m)
            per.append((ca.mtimes(r_prev, r_loc), o_prev + ca.mtimes(r_prev, p_loc)))
        out.append(per)
    return out


def holes(tendon: TendonParams, pv: SymbolicParams, ca_: ca.SX, sa: ca.SX,
          disks: list[list[tuple[ca.SX, ca.SX]]]) -> list[ca.SX]:
    """Positions (3,) [m] in the base frame of a tendon's holes, base to tip.

    The hole in the plate at the start of ``start_section``, then one per disk of
    every section it spans (sections without disks contribute none); ``disks``
    from :func:`disk_frames`, ``(ca_, sa)`` the cosine and sine of its angle.
    """
    local = ca.vertcat(ca_, sa, 0)
    first = tendon.start_section - 1
    r_0, o_0 = disks[first][0]
    pts = [o_0 + _radius(tendon, pv, first) * ca.mtimes(r_0, local)]
    for i in tendon.section_indices:
        radius = _radius(tendon, pv, i)
        pts += [o + radius * ca.mtimes(rot, local) for rot, o in disks[i][1:]]
    return pts


def _local_disks(xi: ca.SX, pv: SymbolicParams, i: int, m: int
                 ) -> list[tuple[ca.SX, ca.SX]]:
    """Frames ``(R, o)`` of section ``i``'s ``m`` disks in the frame at the section's start."""
    return [kin.xi_section_transform(xi[2 * i:2 * i + 2], pv.section(i).length, d / m)
            for d in range(1, m + 1)]


def _straight_length(tendon: TendonParams, xi: ca.SX, pv: SymbolicParams, ca_: ca.SX,
                     sa: ca.SX, local: dict[int, list]) -> ca.SX:
    """Length [m] of a straight tendon: the segments between consecutive holes, summed.

    Each segment is counted in the section of its distal hole and computed in that
    section's start frame: the proximal sections move both of its ends rigidly, so
    its length is a function of that section's ``xi_i`` alone (and the sum is the
    same as over the holes of :func:`holes`, which the tests check).  This keeps the
    lengths and their Jacobian O(disks) instead of O(sections x disks).
    """
    u = ca.vertcat(ca_, sa, 0)
    prev = _radius(tendon, pv, tendon.start_section - 1) * u  # the start plate's hole
    total = ca.SX(0)
    for i in tendon.section_indices:
        radius = _radius(tendon, pv, i)
        disks = local[i]
        if not disks:
            # No disks: the segment continues into the next section; carry its start
            # over into that section's start frame (then it depends on this xi_i too).
            rot, org = kin.xi_section_transform(xi[2 * i:2 * i + 2], pv.section(i).length)
            prev = ca.mtimes(rot.T, prev - org)
            continue
        pts = [prev] + [o + radius * ca.mtimes(rot, u) for rot, o in disks]
        # Consecutive holes are never at one place (the backbone is inextensible and
        # the disks are apart), so the norms are smooth.
        total = total + sum((ca.norm_2(b - a) for a, b in zip(pts[:-1], pts[1:])), ca.SX(0))
        # The next section's start frame is this section's last disk frame.
        prev = radius * u
    return total


def xi_tendon_lengths(xi: ca.SX, pv: SymbolicParams, robot: RobotParams) -> ca.SX:
    """Lengths (nt,) [m] of every tendon of ``robot`` (input order) from ``xi`` (2n,).

    ``pv`` must describe ``robot``'s structure (its sections); ``robot`` supplies
    the structural data: disks per section and the tendons.
    """
    local: dict[int, list] = {}
    out = []
    paper = robot.has_paper_rods
    for k, tendon in enumerate(robot.tendons):  # type: ignore[arg-type]
        ca_, sa = _hole_angle(robot, k, pv, paper)
        if tendon.path == "arc":
            out.append(_arc_length(tendon, xi, pv, ca_, sa))
            continue
        for i in tendon.section_indices:
            if i not in local:
                local[i] = _local_disks(xi, pv, i, robot.disks[i])
        out.append(_straight_length(tendon, xi, pv, ca_, sa, local))
    return ca.vertcat(*out) if out else ca.SX(0, 1)


def rod_slides(robot: RobotParams, pv: SymbolicParams, lengths: ca.SX
               ) -> list[tuple[int, ca.SX, ca.SX]]:
    """The sliding rods: ``(end section, mass [kg], length [m])`` per ``kind = "rod"``.

    A rod slides as a whole at ``Ldot`` (paper eq. 9); its mass is one backbone of
    every section it spans, ``sum_i rho_i A_i L_i``.  Tendons are massless.
    ``lengths`` (nt,) are the tendon lengths in the coordinates of the caller.
    """
    out = []
    for k, tendon in enumerate(robot.tendons):  # type: ignore[arg-type]
        if tendon.kind != "rod":
            continue
        mass = None
        for i in tendon.section_indices:
            sec = pv.section(i)
            term = sec.density * sec.backbone_area * sec.length
            mass = term if mass is None else mass + term
        out.append((tendon.end_section - 1, mass, lengths[k]))
    return out


def tendon_functions(robot: RobotParams, pv: SymbolicParams, q: ca.SX, xi: ca.SX, p: ca.SX
                     ) -> list[ca.Function]:
    """The tendon functions of the model, in ``q`` and in ``xi``.

    ``tendon_lengths`` (q, p) -> l (nt,), ``tendon_jacobian`` (q, p) -> dL/dq
    (nt, 2n), ``tendon_to_tau`` (q, f_tendon, p) -> ``-(dL/dq)^T f`` (2n,), and
    their twins ``tendon_lengths_xi``, ``tendon_jacobian_xi``, ``tendon_to_tau_xi``
    in ``xi``.  ``q``, ``xi`` (2n,) and ``p`` are the model's symbols.
    """
    nt = robot.n_tendons
    f_tendon = ca.SX.sym("f_tendon", nt)
    l_xi = xi_tendon_lengths(xi, pv, robot)
    j_xi = ca.jacobian(l_xi, xi)
    xi_q = kin.xi_from_q(q)
    l_q = ca.Function("l_xi", [xi, p], [l_xi])(xi_q, p)
    # dL/dq = dL/dxi A with A = dxi/dq: the chain rule through the sparse A is about
    # three times leaner than differentiating the composition (xi_i holds every phi_k<=i).
    j_q = ca.mtimes(ca.Function("j_xi", [xi, p], [j_xi])(xi_q, p), ca.jacobian(xi_q, q))

    def fn(name: str, inputs: dict, outputs: dict) -> ca.Function:
        # No common-subexpression pass: the disk frames are built once per section and
        # shared already (it saves ~2 % of the instructions of a 20-section robot's
        # lengths and costs more time than everything else here).
        return ca.Function(name, list(inputs.values()), list(outputs.values()), list(inputs),
                           list(outputs))

    return [
        fn("tendon_lengths", {"q": q, "p": p}, {"l": l_q}),
        fn("tendon_jacobian", {"q": q, "p": p}, {"dL_dq": j_q}),
        fn("tendon_to_tau", {"q": q, "f_tendon": f_tendon, "p": p},
           {"tau": -ca.mtimes(j_q.T, f_tendon)}),
        fn("tendon_lengths_xi", {"xi": xi, "p": p}, {"l": l_xi}),
        fn("tendon_jacobian_xi", {"xi": xi, "p": p}, {"dL_dxi": j_xi}),
        fn("tendon_to_tau_xi", {"xi": xi, "f_tendon": f_tendon, "p": p},
           {"tau": -ca.mtimes(j_xi.T, f_tendon)}),
    ]


__all__ = ["disk_frames", "holes", "rod_slides", "tendon_functions", "xi_tendon_lengths"]
