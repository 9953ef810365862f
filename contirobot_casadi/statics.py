"""Static equilibrium under tendon tensions and a tip wrench.

The robot is at rest where the generalised forces balance, in the regular
coordinates ``xi`` (docs/MODEL.md, "Statics")::

    r(xi) = dV/dxi + (dL/dxi)^T f - J^T F_tip - J_w^T M_tip = 0

``V`` is the model's potential energy (elastic plus gravitational), ``L`` the
tendon lengths (a tension ``f > 0`` shortens its tendon: it does the work
``-f dL``), ``J`` the tip position Jacobian and ``J_w`` the tip's
angular-velocity Jacobian, column ``k`` = ``vee(dR/dxi_k R^T)`` of the tip
frame ``R``.  ``F_tip`` and ``M_tip`` are applied *to* the tip by the
environment, in the base frame.  ``xi`` is regular at the straight pose, so
the straight pose is a good default initial guess (in the paper's
``(theta, phi)`` the equations are singular there).

The solve is CasADi's ``rootfinder`` with the ``fast_newton`` plugin, which
CasADi generates to C (its ``newton`` plugin it does not) (the library's ``<name>_statics``).  Only the potential energy,
the tendon lengths and the kinematics enter, not the dynamics.

>>> from contirobot_casadi import RobotParams, build_model
>>> model = build_model(RobotParams.paper())
>>> q = model.statics([1.0, 0, 0, 0, 0, 0])
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import casadi as ca
import numpy as np

from . import kinematics as kin

#: Newton iterations of one solve (the iteration converges quadratically: a
#: solve that needs more is not converging).
MAX_NEWTON_ITER = 50
#: Newton stops when a step changes no entry of ``xi`` by more than this [rad].
STEP_TOLERANCE = 1e-13
#: An equilibrium is accepted when the residual's largest entry is at most this
#: fraction of the largest generalised force that enters it (elastic, gravity,
#: tendons, tip): the forces balance to this relative precision.
RESIDUAL_TOLERANCE = 1e-9
#: Load steps tried, in turn, when a direct solve fails: the loads are applied in
#: this many equal increments, each solve starting from the previous equilibrium.
CONTINUATION_STEPS = (4, 16, 64)

#: Input names of the symbolic ``statics`` Function, in order.
STATICS_INPUTS = ("f_tendon", "F_tip", "M_tip", "q0", "p")
#: Output names of the symbolic ``statics`` Function, in order.
STATICS_OUTPUTS = ("q", "residual", "scale")


class StaticsNotConverged(ValueError):
    """No equilibrium found for the given loads (the message gives the residual).

    A ``ValueError``: the command line reports it as bad input (exit status 2).
    """

    def __init__(self, message: str, residual_norm: float) -> None:
        super().__init__(message)
        self.residual_norm = residual_norm


@dataclass(frozen=True)
class StaticSolution:
    """One static equilibrium.

    Attributes
    ----------
    q : ndarray (2n,)
        Configuration in the paper's coordinates ``(theta_i, phi_i)`` [rad].
    xi : ndarray (2n,)
        The same in the regular coordinates [rad].
    tip : ndarray (3,)
        Tip position in the base frame [m].
    tendon_lengths : ndarray (n_t,)
        Tendon lengths in the robot's tendon order [m].
    residual : ndarray (2n,)
        The balance ``r(xi)`` at the solution [N m] (generalised force of ``xi``).
    residual_norm : float
        ``max |residual|`` [N m].
    load_steps : int
        Load increments used (1: a direct solve).
    """

    q: np.ndarray
    xi: np.ndarray
    tip: np.ndarray
    tendon_lengths: np.ndarray
    residual: np.ndarray
    residual_norm: float
    load_steps: int

    def as_dict(self) -> dict:
        """``{"tip", "q", "tendon_lengths"}`` as lists (the command line's ``--json``)."""
        return {"tip": self.tip.tolist(), "q": self.q.tolist(),
                "tendon_lengths": self.tendon_lengths.tolist()}


def tip_rotation_xi(xi: ca.SX) -> ca.SX:
    """Rotation (3, 3) of the tip's physical (non-twisting) frame from ``xi`` (2n,).

    Each section turns its frame by ``theta_i`` about ``(-sin Phi_i, cos Phi_i, 0)``
    (:func:`kinematics.xi_section_transform`), independent of its length.
    """
    rot = ca.SX.eye(3)
    for i in range(xi.numel() // 2):
        r_loc, _ = kin.xi_section_transform(xi[2 * i:2 * i + 2], 1.0)
        rot = ca.mtimes(rot, r_loc)
    return rot


def angular_jacobian(rot: ca.SX, xi: ca.SX) -> ca.SX:
    """``J_w`` (3, 2n): column ``k`` is ``vee(dR/dxi_k R^T)``, the frame's angular velocity
    per unit rate of ``xi_k``, in the base frame."""
    d_rot = ca.jacobian(ca.vec(rot), xi)  # (9, 2n), column-major vec of R
    cols = []
    for k in range(xi.numel()):
        s = ca.mtimes(ca.reshape(d_rot[:, k], 3, 3), rot.T)
        # s is skew up to round-off; its skew part's vee is the angular velocity.
        cols.append(0.5 * ca.vertcat(s[2, 1] - s[1, 2], s[0, 2] - s[2, 0], s[1, 0] - s[0, 1]))
    return ca.horzcat(*cols)


def _sizes(model) -> tuple[int, int, int]:  # noqa: ANN001 - Model
    """``(nq, n_tendons, np)`` from the model's own functions (whatever they were built for)."""
    lengths = model.functions["tendon_lengths_xi"]
    return lengths.size1_in(0), lengths.size1_out(0), lengths.size1_in(1)


def _residual_terms(model) -> ca.Function:  # noqa: ANN001 - Model
    """``(xi, f_tendon, F_tip, M_tip, p) -> (residual, scale, tip, l)`` as one SX Function.

    ``scale`` is the largest entry of any of the generalised forces — bending, gravity,
    tendons, tip force, tip moment — the yardstick of :data:`RESIDUAL_TOLERANCE`.  Bending
    and gravity are separate terms: under gravity alone they balance each other, and a
    yardstick of their sum would be the residual itself.  Each term is one reverse sweep (a
    gradient of a scalar) rather than a Jacobian: ``(dL/dxi)^T f = d(f.L)/dxi``,
    ``J^T F = d(F.x_tip)/dxi`` and, for the moment, ``J_w^T M = d/dxi of
    -tr([M]x R(xi) Rbar^T) / 2`` at ``Rbar = R`` held fixed (for a skew
    ``S = [s]x``, ``M.s = -tr([M]x S)/2``, and ``S = dR/dxi_k R^T``); this keeps a
    20-section model's balance a few times the size of its energy.
    """
    nq, nt, n_p = _sizes(model)
    xi = ca.SX.sym("xi", nq)
    f = ca.SX.sym("f_tendon", nt)
    force = ca.SX.sym("F_tip", 3)
    moment = ca.SX.sym("M_tip", 3)
    p = ca.SX.sym("p", n_p)
    v = model.functions["potential_energy_xi"](xi, p)
    # p ends with gravity (parameters.param_names): V without it is the bending energy.
    v_bend = model.functions["potential_energy_xi"](xi, ca.vertcat(p[:-3], ca.SX.zeros(3)))
    lengths = model.functions["tendon_lengths_xi"](xi, p)
    tip = model.functions["fk_xi"](xi, p)[nq // 2 * 3 - 3:]
    rot = tip_rotation_xi(xi)
    rot_bar = ca.SX.sym("rot_bar", 3, 3)
    m_cross = ca.skew(moment)
    work_moment = -0.5 * ca.trace(ca.mtimes([m_cross, rot, rot_bar.T]))
    moment_term = ca.substitute(ca.gradient(work_moment, xi), ca.vec(rot_bar), ca.vec(rot))
    terms = [ca.gradient(v_bend, xi), ca.gradient(v - v_bend, xi),
             ca.gradient(ca.dot(f, lengths), xi),
             -ca.gradient(ca.dot(force, tip), xi), -moment_term]
    residual = sum(terms[1:], terms[0])
    scale = ca.mmax(ca.vertcat(*[ca.fabs(t) for t in terms]))
    return ca.Function("statics_terms", [xi, f, force, moment, p],
                       [residual, scale, tip, lengths],
                       ["xi", "f_tendon", "F_tip", "M_tip", "p"],
                       ["residual", "scale", "tip", "l"])


def _rootfinder(terms: ca.Function, nq: int) -> ca.Function:
    """Newton on ``residual(xi; f, F, M, p) = 0``: ``(x0, p) -> x`` with the loads in ``p``."""
    xi = ca.SX.sym("xi", nq)
    n_other = sum(terms.size1_in(i) for i in range(1, 5))
    rest = ca.SX.sym("loads_p", n_other)
    parts = ca.vertsplit(rest, np.cumsum([0] + [terms.size1_in(i) for i in range(1, 5)])
                         .tolist())
    res = terms(xi, *parts)[0]
    g = ca.Function("statics_balance", [xi, rest], [res], ["xi", "loads_p"], ["r"])
    # "fast_newton" is the rootfinder plugin CasADi generates to C (its sparse QR is
    # inlined); "newton" is not ("Code generation not supported for Newton", CasADi
    # 3.8).  Failure is checked by the caller, with the residual.
    return ca.rootfinder("statics_newton", "fast_newton", g,
                         {"max_iter": MAX_NEWTON_ITER, "abstol": 0.0,
                          "abstolStep": STEP_TOLERANCE, "error_on_fail": False})


class _Statics:
    """The statics of one symbolic model: its residual terms and the exported Function."""

    def __init__(self, model) -> None:  # noqa: ANN001 - Model
        self.nq, self.nt, self.np = _sizes(model)
        terms = _residual_terms(model)
        newton = _rootfinder(terms, self.nq)
        f = ca.MX.sym("f_tendon", self.nt)
        force = ca.MX.sym("F_tip", 3)
        moment = ca.MX.sym("M_tip", 3)
        q0 = ca.MX.sym("q0", self.nq)
        p = ca.MX.sym("p", self.np)
        zero = ca.MX.zeros(self.nq)
        xi0 = model.functions["xi_from_q"](q0, zero, p)[0]
        xi = newton(xi0, ca.vertcat(f, force, moment, p))
        q = model.functions["q_from_xi"](xi, zero, p)[0]
        residual, scale = terms(xi, f, force, moment, p)[:2]
        self.statics = ca.Function("statics", [f, force, moment, q0, p],
                                   [q, residual, scale], list(STATICS_INPUTS),
                                   list(STATICS_OUTPUTS))
        qs = ca.SX.sym("q", self.nq)
        fs, forces, moments = ca.SX.sym("f_tendon", self.nt), ca.SX.sym("F_tip", 3), \
            ca.SX.sym("M_tip", 3)
        ps = ca.SX.sym("p", self.np)
        xis = model.functions["xi_from_q"](qs, ca.SX.zeros(self.nq), ps)[0]
        res_q, scale_q = terms(xis, fs, forces, moments, ps)[:2]
        self.residual = ca.Function("statics_residual", [qs, fs, forces, moments, ps],
                                    [res_q, scale_q],
                                    ["q", "f_tendon", "F_tip", "M_tip", "p"],
                                    ["residual", "scale"])


def statics_functions(model) -> dict[str, ca.Function]:  # noqa: ANN001 - Model
    """The symbolic statics of ``model``: ``{"statics": ..., "statics_residual": ...}``.

    ``statics(f_tendon, F_tip, M_tip, q0, p) -> (q, residual, scale)``: tensions
    (n_t,) [N] in the robot's tendon order, the tip force (3,) [N] and moment (3,)
    [N m] applied to the tip, base frame, the initial guess ``q0`` (2n,) in the
    paper's coordinates (zeros: straight) and ``p``; ``q`` (2n,) [rad], the balance
    ``residual`` (2n,) at ``q`` in ``xi`` [N m] and ``scale`` [N m], the largest
    generalised force entering it.  The generated Newton iteration reports no
    failure: accept ``q`` where ``max |residual| <= RESIDUAL_TOLERANCE * scale``.
    ``statics_residual(q, f_tendon, F_tip, M_tip, p) -> (residual, scale)`` is the
    balance at any ``q``.  Built from the model's ``potential_energy_xi``, ``tendon_lengths_xi``,
    ``fk_xi``, ``xi_from_q`` and ``q_from_xi`` only (not the dynamics).  The model's
    ``statics`` function group calls this once; use ``model.functions["statics"]``.
    """
    st = _Statics(model)
    return {"statics": st.statics, "statics_residual": st.residual}


def _converged(norm: float, scale: float) -> bool:
    return norm == 0.0 or (math.isfinite(norm) and norm <= RESIDUAL_TOLERANCE * scale)


def _check_tensions(model, f: np.ndarray) -> None:  # noqa: ANN001 - Model
    tendons = model.robot.tendons or ()
    for k, t in enumerate(tendons if len(tendons) == f.size else ()):
        if t.kind == "tendon" and f[k] < 0:
            raise ValueError(f"tensions[{k}] is {f[k]:g} N: tendon {k + 1} can only pull "
                             "(give a tension >= 0; rods may push)")


def solve_statics(model, tensions: Sequence[float],  # noqa: ANN001 - Model
                  tip_force: Sequence[float] = (0.0, 0.0, 0.0),
                  tip_moment: Sequence[float] = (0.0, 0.0, 0.0),
                  q0: Sequence[float] | None = None,
                  p: Sequence[float] | None = None) -> StaticSolution:
    """The static equilibrium of ``model`` under tensions and a tip wrench.

    Parameters
    ----------
    model : Model
        A symbolic model, or a compiled one whose library has ``statics``.
    tensions : array (n_t,)
        Tendon tensions [N] in the robot's tendon order (``>= 0`` for tendons;
        rods may push).
    tip_force, tip_moment : array (3,)
        Force [N] and moment [N m] applied *to* the tip by the environment, in
        the base frame.
    q0 : array (2n,), optional
        Initial guess in the paper's coordinates (default: straight).
    p : array, optional
        Runtime parameters (default: the model's robot).

    Returns
    -------
    StaticSolution

    Raises
    ------
    ValueError
        One line naming a malformed input.
    StaticsNotConverged
        (a ``ValueError``) when Newton finds no equilibrium, directly or by load
        continuation (:data:`CONTINUATION_STEPS`); the message gives the residual.
    """
    from .model import as_vector

    fun, residual_at = model.functions["statics"], model.functions["statics_residual"]
    nq, nt, n_p = fun.size1_in(3), fun.size1_in(0), fun.size1_in(4)
    f = as_vector("tensions", tensions, nt)
    _check_tensions(model, f)
    force = as_vector("tip_force", tip_force, 3)
    moment = as_vector("tip_moment", tip_moment, 3)
    q_init = np.zeros(nq) if q0 is None else as_vector("q0", q0, nq)
    pv = model.p if p is None else as_vector("p", p, n_p)

    def solve(q_start: np.ndarray, scale_load: float) -> tuple:
        q, res, scale = fun(scale_load * f, scale_load * force, scale_load * moment,
                            q_start, pv)
        q, res = np.array(q).ravel(), np.array(res).ravel()
        if not np.all(np.isfinite(q)):  # diverged: the balance where it started
            start = residual_at(q_start, scale_load * f, scale_load * force,
                                scale_load * moment, pv)
            return q, np.array(start[0]).ravel(), math.inf, math.nan
        return q, res, float(np.max(np.abs(res), initial=0.0)), float(scale)

    q, res, norm, scale = solve(q_init, 1.0)
    steps = 1
    # The smallest residual norm of a final iterate, at the full load ("where it ended").
    best = norm if math.isfinite(norm) else float(np.max(np.abs(res), initial=0.0))
    if not _converged(norm, scale):
        for steps in CONTINUATION_STEPS:
            q_k, ok = q_init, True
            for j in range(1, steps + 1):
                q_k, res, norm, scale = solve(q_k, j / steps)
                if not _converged(norm, scale):
                    ok = False
                    break
            if ok:
                q = q_k
                break
            if j == steps and math.isfinite(norm):
                best = min(best, norm)
        else:
            raise StaticsNotConverged(
                f"statics did not converge: residual norm {best:.3e} N m, directly and in "
                f"up to {CONTINUATION_STEPS[-1]} load steps from q0 (Newton "
                f"{'diverged' if not math.isfinite(norm) else 'stalled'}); the robot may "
                "have no equilibrium under these loads (no stiffness, buckling), or try "
                "another q0", best)
    tip = np.array(model.functions["fk"](q, pv)).ravel()[-3:]
    lengths = np.array(model.functions["tendon_lengths"](q, pv)).ravel()
    xi = np.array(model.functions["xi_from_q"](q, np.zeros(nq), pv)[0]).ravel()
    return StaticSolution(q=q, xi=xi, tip=tip, tendon_lengths=lengths, residual=res,
                          residual_norm=norm, load_steps=steps)


__all__ = ["CONTINUATION_STEPS", "MAX_NEWTON_ITER", "RESIDUAL_TOLERANCE", "STEP_TOLERANCE",
           "StaticSolution", "StaticsNotConverged", "angular_jacobian", "solve_statics",
           "statics_functions", "tip_rotation_xi"]
