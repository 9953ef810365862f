"""The closed loop as an embeddable C library: controllers, the loop step, a chunk driver.

For a robot, a controller and an environment this module generates

``<name>_controller_<kind>(t, q, qd, z, f_meas, x_d, gains, T, p) -> (tau, z_next)``
    The discrete controller a robot runs, one per controller kind: the torque
    for the measured state and force and the desired position, and the
    controller's own state one sample period ``T`` later (forward Euler).
    ``q``, ``qd`` and ``tau`` are in the paper's ``(theta, phi)`` coordinates
    (what a constant-curvature state estimator gives); the law is evaluated in
    the regular coordinates ``xi``, as the closed loop runs it, and its torque
    mapped back, ``tau = (dxi/dq)^T tau_xi``.
``<name>_loop_step(t, s, P, h) -> (t_next, s_next)``
    One fixed step of the closed loop (plant, controller, walls) with the
    integrator of :class:`~contirobot_casadi.simulation.SimOptions`.
``<name>_loop_outputs(t, s, P) -> (x, x_d, f_ext, tau)``
    Section end points (the tip is the last three), the reference, the force
    on the environment and the torque; ``<name>_loop_task_outputs`` the first
    three only (without the controller's law, the one costly output).
``<name>_loop_run(...)``
    A hand-written C driver (``runtime/loop_run.c``) calling the step in a
    loop with run-time step size and counts; :func:`~contirobot_casadi.simulation.simulate`
    runs it (through :mod:`contirobot_casadi.drivers`), so the code a C caller embeds is
    the code the Python results come from.  ``<name>_loop_outputs_log`` evaluates
    either outputs at many logged samples after a run of states only.

With sampled-data control the library has ``loop_control(t, s, P) -> (tau, zdot)``
and ``plant_step(t, s_plant, tau, P, h)`` instead of ``loop_step``.  Every
function is re-entrant given separate work arrays, allocates nothing and has no
global mutable state; the generated header says so, documents the layout of
``P`` and the gains, and shows the calling sequence.
"""

from __future__ import annotations

import dataclasses
import re
from importlib import resources
from typing import Mapping, Sequence

import casadi as ca
import numpy as np

from . import codegen
from .controllers import CONTROLLERS, ControlContext, Controller
from .drivers import ADAPTIVE_OPTS, ADAPTIVE_STATS, AdaptiveSettings
from .integrators import ADAPTIVE, ESDIRK3, split_step_functions, step_function
from .loop import ClosedLoop

#: What each closed-loop function computes, for the generated header.
DESCRIPTIONS = {
    "loop_step": "one fixed step of the closed loop: (t, s) -> (t_next, s_next) for step h [s]",
    "loop_newton": "the inverse Newton matrix of one fixed step from (t, s) (dense, "
                   "column-major), kept over steps by loop_run_reuse, and the contact code "
                   "at (t, s): sum of 2^i over the unilateral walls i touched",
    "loop_stages": "one fixed step's stages with a given inverse Newton matrix w_inv: "
                   "(t, s) -> (t_next, s_next), and the contact code at (t_next, s_next)",
    "plant_newton": "the inverse Newton matrix of one plant step from (t, [xi; xid]) with tau "
                    "held (dense, column-major), kept over sub-steps by loop_run_reuse, and "
                    "the contact code there",
    "plant_stages": "one plant step's stages with tau held and a given inverse Newton matrix "
                    "w_inv: (t, [xi; xid]) -> (t_next, [xi; xid]_next), and the contact code "
                    "there",
    "loop_outputs": "x: section end points [m] (tip = last 3), x_d: reference [m], "
                    "f_ext: force on the environment [N], tau: generalised force of xi [N m]",
    "loop_task_outputs": "the task-space outputs of loop_outputs without the controller's "
                         "torque: x [m], x_d [m], f_ext [N]",
    "loop_control": "the controller of the loop, held between ticks: tau (of xi) [N m] and "
                    "zdot",
    "plant_step": "one fixed plant step with tau (of xi) held: (t, [xi; xid]) -> "
                  "(t_next, [xi; xid]_next)",
    "loop_rhs": "the closed loop's right-hand side: (t, s) -> ds/dt",
    "loop_jacobian": "the right-hand side and its Jacobian J = d sdot / ds (dense ns x ns, "
                     "column-major)",
}

#: The controllers generated as ``controller_<kind>`` (the four force controllers
#: and the position baseline).
CONTROLLER_KINDS = tuple(CONTROLLERS)


def _runtime_source(file: str = "loop_run.c") -> str:
    return resources.files(__package__).joinpath("runtime", file).read_text()


def _tableau_defines() -> str:
    """ESDIRK3's numbers for ``esdirk_run.c`` (integrators.ESDIRK3 is their one source)."""
    t = ESDIRK3
    vals = {"G": t.gamma, "C3": t.c[2], "A31": t.A[2][0], "A32": t.A[2][1],
            **{f"B{i + 1}": v for i, v in enumerate(t.b[:3])},
            **{f"BH{i + 1}": v for i, v in enumerate(t.bhat)}}
    return "".join(f"#define CR_ESD_{k} ({v!r})\n" for k, v in vals.items())


def driver_source(name: str, ns: int, nq: int, nz: int, nx: int, nt: int = 0,
                  sampled: bool = False, adaptive: bool = False, newton_size: int = 0) -> str:
    """The C driver (``loop_run.c``, or ``esdirk_run.c`` if ``adaptive``) with its defines.

    ``newton_size`` > 0: the library has the split step (``loop_newton`` /
    ``loop_stages``, or ``plant_*``) with a Newton matrix of that many entries, and
    ``loop_reuse.c`` follows ``loop_run.c``: ``loop_step`` (``plant_step``) from the pair
    and ``loop_run_reuse``, the driver keeping the matrix over steps.  The adaptive
    driver calls ``<name>_loop_rhs``, ``<name>_loop_jacobian`` and
    ``<name>_loop_outputs`` (``y = [x (nx); x_d (nx); f_ext (nx); tau (nq)]``, plus
    ``f (nt); tau_c (nq)`` if ``nt``); any functions of those signatures will do.
    """
    defines = (f"#define CR_PREFIX {name}\n#define CR_NS {ns}\n#define CR_NQ {nq}\n"
               f"#define CR_NZ {nz}\n#define CR_NX {nx}\n#define CR_NT {nt}\n"
               f"#define CR_SAMPLED {int(bool(sampled))}\n")
    prelude = _runtime_source("driver_prelude.c")  # what both drivers share
    if adaptive:
        return defines + _tableau_defines() + prelude + _runtime_source("esdirk_run.c")
    if newton_size:
        return (defines + f"#define CR_NW {int(newton_size)}\n" + prelude + _runtime_source()
                + _runtime_source("loop_reuse.c"))
    return defines + prelude + _runtime_source()


# --------------------------------------------------------------------------- layouts
def param_layout(loop: ClosedLoop) -> list[tuple[str, int, int, np.ndarray]]:
    """The entries of the loop's parameter vector ``P``: ``(name, offset, size, value)``.

    ``P = [p, environment, reference, gains]``: the robot's runtime parameters
    (:meth:`RobotParams.param_names`), per wall its stiffness [N/m], positions
    [m] and switch times [s], the reference ``q_start`` [rad], ``q_rate``
    [rad/s] and ``offset`` [m], then the controller's gains in
    :meth:`Controller.gains` order; with tendon actuation the tension bounds
    ``f_min``, ``f_max`` [N] (nt each) last.
    """
    model, env, ref = loop.model, loop.environment, loop.reference
    entries: list[tuple[str, np.ndarray]] = [("p", np.asarray(model.p, dtype=float))]
    for w in env.walls:
        c = w.component
        entries += [(f"wall[{c}].stiffness", np.array([w.stiffness])),
                    (f"wall[{c}].positions", np.array(w.positions))]
        if w.switch_times:
            entries.append((f"wall[{c}].switch_times", np.array(w.switch_times)))
    entries += [("reference.q_start", np.array(ref.q_start)),
                ("reference.q_rate", np.array(ref.q_rate)),
                ("reference.offset", np.array(ref.offset))]
    entries += list(loop.controller.gains(model.nx).items())
    if loop.allocation is not None:
        lo, hi = loop.allocation.bounds(model)
        entries += [("tensions.f_min", lo), ("tensions.f_max", hi)]
    out, off = [], 0
    for name, val in entries:
        out.append((name, off, int(val.size), val))
        off += int(val.size)
    assert off == loop.param_vector().size, "param_layout is out of step with param_vector"
    return out


# --------------------------------------------------------------------------- controllers
@dataclasses.dataclass(frozen=True)
class ControllerFunction:
    """A generated discrete controller and the layout of its ``gains`` input.

    Attributes
    ----------
    function : casadi.Function
        ``(t, q, qd, z, f_meas, x_d, gains, T, p) -> (tau, z_next)``.
    gains : list of (name, offset, size, value)
        The entries of ``gains`` at the controller's default values;
        ``wall_stiffness`` [N/m] and ``wall_position`` [m] are the controller's
        model of the contact (explicit impedance force control needs them).
    """

    function: ca.Function
    gains: list[tuple[str, int, int, np.ndarray]]


def controller_function(model, controller: Controller) -> ControllerFunction:  # noqa: ANN001
    """The controller as a sampled-data law a robot runs every period ``T``.

    Inputs: ``t`` [s], ``q`` (2n,) [rad], ``qd`` (2n,) [rad/s], ``z`` (the
    controller state), ``f_meas`` (3n,) measured force on the environment
    [N], ``x_d`` (3n,) desired position [m], ``gains``, ``T`` the sample
    period [s], ``p`` the robot's parameter vector.  Outputs: ``tau`` (2n,)
    [N m] and ``z_next = z + T zdot``.  The reference velocity and
    acceleration are zero, as in every controller here.

    ``q = (theta_1, phi_1, ...)``, ``qd`` and ``tau`` are the paper's
    coordinates, what a constant-curvature state estimator measures and a
    tendon map takes.  The law itself is the closed loop's: evaluated in the
    regular coordinates ``xi, xid = xi_from_q(q, qd)`` (docs/MODEL.md), so a
    robot running it runs what the loop simulates, with
    ``tau = A^T tau_xi``, ``A = dxi/dq`` (``Model.functions["xi_jacobian"]``).
    It is finite at a straight section (``theta_i = 0``), where ``A^T`` gives
    ``tau`` no component along ``phi_i``.
    """
    if not isinstance(controller, Controller):
        raise ValueError(f"controller must be a Controller, got {controller!r}")
    nq, nx, nz = model.nq, model.nx, controller.n_states
    t, q, qd, z = ca.SX.sym("t"), ca.SX.sym("q", nq), ca.SX.sym("qd", nq), ca.SX.sym("z", nz)
    f_meas, x_d = ca.SX.sym("f_meas", nx), ca.SX.sym("x_d", nx)
    period, p = ca.SX.sym("T"), ca.SX.sym("p", model.np)
    defaults = dict(controller.gains(nx))
    k_e, x_e = ca.SX.sym("wall_stiffness"), ca.SX.sym("wall_position")
    comp = getattr(controller, "component", None)
    if comp is not None and not 0 <= comp < nx:
        raise ValueError(f"{type(controller).__name__}.component = {comp}, but the task "
                         f"space has {nx} components (0..{nx - 1})")
    walls = [] if comp is None else [(comp, k_e, x_e, True)]

    # The closed loop's law runs in xi (its J^+ and M are those of xi, not of q).
    xi, xid = model.functions["xi_from_q"](q, qd, p)

    def law(g_sym: Mapping[str, ca.SX]) -> tuple[ca.SX, ca.SX]:
        ctx = ControlContext(model=model, t=t, q=xi, qd=xid, z=z, p=p, f_ext=f_meas,
                             walls=walls, x_d=x_d, coordinates="regular")
        return controller.law(ctx, g_sym, x_d)

    g_syms = {k: ca.SX.sym(k, v.size) for k, v in defaults.items()}
    tau_xi, zdot = law(g_syms)
    tau = ca.mtimes(model.functions["xi_jacobian"](q, p).T, tau_xi)
    names = list(defaults)
    both = ca.vertcat(tau, zdot)
    if comp is not None and (ca.depends_on(both, k_e) or ca.depends_on(both, x_e)):
        g_syms.update(wall_stiffness=k_e, wall_position=x_e)
        names += ["wall_stiffness", "wall_position"]
        defaults.update(wall_stiffness=np.array([1e4]), wall_position=np.array([0.0]))
    gains_vec = ca.vertcat(*[g_syms[k] for k in names])
    layout, off = [], 0
    for k in names:
        layout.append((k, off, int(defaults[k].size), defaults[k]))
        off += int(defaults[k].size)
    fn = ca.Function(f"controller_{controller.kind}",
                     [t, q, qd, z, f_meas, x_d, gains_vec, period, p],
                     [ca.cse(tau), ca.cse(z + period * zdot)],
                     ["t", "q", "qd", "z", "f_meas", "x_d", "gains", "T", "p"],
                     ["tau", "z_next"])
    return ControllerFunction(fn, layout)


def default_controllers(model) -> list[Controller]:  # noqa: ANN001
    """Every controller kind at its default gains, in contact along the tip's x.

    A default gain given per component for the paper's two sections is
    mapped onto ``model``'s task space: its contact entry on the tip's x, its
    first entry elsewhere.
    """
    out = []
    for cls in CONTROLLERS.values():
        c = cls()
        old = getattr(c, "component", None)
        if old is not None:
            new = model.nx - 3
            changes: dict = {"component": new}
            for g in c.GAINS:
                v = np.asarray(getattr(c, g), dtype=float)
                if v.ndim == 1 and v.size != model.nx:
                    w = np.full(model.nx, v[0])
                    w[new] = v[old]
                    changes[g] = tuple(w.tolist())
            c = dataclasses.replace(c, **changes)
        out.append(c)
    return out


# --------------------------------------------------------------------------- the loop
def loop_functions(loop: ClosedLoop, method: str = "sdirk3", newton_iters: int = 2,
                   sampled: bool = False, split: bool = False) -> dict[str, ca.Function]:
    """The loop's C functions: ``loop_step`` (or ``loop_control`` and ``plant_step``) and
    ``loop_outputs``, built from ``loop.functions``.

    ``split`` (``SimOptions.newton_reuse > 1``): instead of the one-function step, its
    Newton matrix and stages (:func:`~contirobot_casadi.integrators.split_step_functions`),
    ``loop_newton(t, s, P, h) -> w_inv`` and ``loop_stages(t, s, P, h, w_inv) -> (t_next,
    s_next)`` (sampled: ``plant_newton`` / ``plant_stages`` with the held input after
    ``s_plant``), so that the C driver can keep ``w_inv`` over several steps.
    """
    fns = loop.functions
    ns, nq = loop.ns, loop.model.nq
    t, prm, h = ca.MX.sym("t"), ca.MX.sym("P", fns["rhs"].sparsity_in(3)), ca.MX.sym("h")
    out: dict[str, ca.Function] = {}
    if method in ADAPTIVE:
        if sampled:
            raise ValueError(f"method {method!r} runs continuous control only (no "
                             "control_rate)")
        out.update(adaptive_functions(loop))
    elif split:
        out.update(_split_functions(loop, method, newton_iters, sampled))
    elif sampled:
        plant = step_function(fns["plant"], method, newton_iters, "plant_hold",
                              implicit=fns["plant_implicit"])
        # the held input: tau (nq), or the tensions f (nt) of a tendon-actuated loop
        u_name = fns["control"].name_out(0)
        sp, tau = ca.MX.sym("s_plant", 2 * nq), ca.MX.sym(u_name, fns["plant"].sparsity_in(2))
        nxt = plant(ca.vertcat(t, sp), tau, prm, h)
        out["plant_step"] = ca.Function("plant_step", [t, sp, tau, prm, h], [nxt[0], nxt[1:]],
                                        ["t", "s_plant", u_name, "P", "h"],
                                        ["t_next", "s_plant_next"])
        out["loop_control"] = fns["control"]  # generated under the name of its key
    else:
        s = ca.MX.sym("s", ns)
        step = step_function(fns["rhs"], method, newton_iters, implicit=fns["implicit"])
        nxt = step(ca.vertcat(t, s), ca.MX(0.0), prm, h)
        out["loop_step"] = ca.Function("loop_step", [t, s, prm, h], [nxt[0], nxt[1:]],
                                       ["t", "s", "P", "h"], ["t_next", "s_next"])
    out["loop_outputs"] = fns["outputs"]
    out["loop_task_outputs"] = task_outputs(loop)
    return out


def task_outputs(loop: ClosedLoop) -> ca.Function:
    """``loop_task_outputs(t, s, P) -> (x, x_d, f_ext)``: ``outputs`` without ``tau``.

    The task-space outputs (what the metrics read) cost a few hundred instructions; the
    torque is the controller's law again, as costly as a right-hand side.  Built from
    the loop's ``outputs``, so the two agree to the last bit.
    """
    outputs = loop.functions["outputs"]
    ins = outputs.sx_in()
    return ca.Function("loop_task_outputs", ins, outputs(*ins)[:3], outputs.name_in(),
                       outputs.name_out()[:3])


def contact_code(loop: ClosedLoop) -> ca.Function:
    """``contact(t, xi, P) -> c``: which unilateral walls the robot touches, as a number.

    ``c = sum_i 2^i [x_i > x_e,i(t)]`` over the loop's unilateral walls ``i`` (the task
    coordinate against the wall's position at ``t``; 0 without such walls).  A contact
    made or broken changes the loop's Jacobian by the wall's stiffness, so the driver
    that keeps a Newton matrix (``newton_reuse``) refreshes it when ``c`` changes.
    """
    model, env = loop.model, loop.environment
    t, xi = ca.SX.sym("t"), ca.SX.sym("xi", model.nq)
    prm = ca.SX.sym("P", loop.functions["rhs"].sparsity_in(3))
    p, env_p = prm[:model.np], prm[model.np:model.np + env.n_params]
    x = model.functions["fk_xi"](xi, p)
    code = ca.SX(0.0)
    for i, (comp, _, x_e, uni) in enumerate(env.symbolic(env_p, t)):
        if uni:
            code = code + 2.0 ** i * ca.if_else(x[comp] > x_e, 1.0, 0.0)
    return ca.Function("contact", [t, xi, prm], [ca.cse(code)], ["t", "xi", "P"], ["c"])


def _split_functions(loop: ClosedLoop, method: str, newton_iters: int,
                     sampled: bool) -> dict[str, ca.Function]:
    """``loop_newton`` / ``loop_stages`` (or ``plant_newton`` / ``plant_stages`` and
    ``loop_control``): see :func:`loop_functions`.  Each also returns the contact code
    (:func:`contact_code`) of its state: the newton function's at the step's start, the
    stages' at its end."""
    fns = loop.functions
    ns, nq = loop.ns, loop.model.nq
    rhs, implicit = (fns["plant"], fns["plant_implicit"]) if sampled else \
        (fns["rhs"], fns["implicit"])
    newton, stages = split_step_functions(rhs, method, newton_iters, "plant" if sampled
                                          else "loop", implicit=implicit)
    contact = contact_code(loop)
    n = 2 * nq if sampled else ns
    # the Newton matrix: SX throughout (the residual beside W^-1 is dead code)
    t_x, s_x, p_x, h_x = (ca.SX.sym("t"), ca.SX.sym("s", n), ca.SX.sym("P", rhs.sparsity_in(3)),
                          ca.SX.sym("h"))
    t, s, prm, h = (ca.MX.sym("t"), ca.MX.sym("s", n), ca.MX.sym("P", rhs.sparsity_in(3)),
                    ca.MX.sym("h"))
    w_inv = ca.MX.sym("w_inv", newton.sparsity_out(0))
    c_x = contact(t_x, s_x[:nq], p_x)
    out: dict[str, ca.Function] = {}
    if sampled:
        u_name = fns["control"].name_out(0)
        u_x, u = ca.SX.sym(u_name, rhs.sparsity_in(2)), ca.MX.sym(u_name, rhs.sparsity_in(2))
        out["plant_newton"] = ca.Function(
            "plant_newton", [t_x, s_x, u_x, p_x, h_x],
            [newton(ca.vertcat(t_x, s_x), u_x, p_x, h_x), c_x],
            ["t", "s_plant", u_name, "P", "h"], ["w_inv", "contact"])
        nxt = stages(ca.vertcat(t, s), u, prm, h, w_inv)
        out["plant_stages"] = ca.Function(
            "plant_stages", [t, s, u, prm, h, w_inv],
            [nxt[0], nxt[1:], contact(nxt[0], nxt[1:1 + nq], prm)],
            ["t", "s_plant", u_name, "P", "h", "w_inv"], ["t_next", "s_plant_next", "contact"])
        out["loop_control"] = fns["control"]
    else:
        out["loop_newton"] = ca.Function(
            "loop_newton", [t_x, s_x, p_x, h_x],
            [newton(ca.vertcat(t_x, s_x), 0.0, p_x, h_x), c_x],
            ["t", "s", "P", "h"], ["w_inv", "contact"])
        nxt = stages(ca.vertcat(t, s), ca.MX(0.0), prm, h, w_inv)
        out["loop_stages"] = ca.Function(
            "loop_stages", [t, s, prm, h, w_inv],
            [nxt[0], nxt[1:], contact(nxt[0], nxt[1:1 + nq], prm)],
            ["t", "s", "P", "h", "w_inv"], ["t_next", "s_next", "contact"])
    return out


def adaptive_functions(loop: ClosedLoop) -> dict[str, ca.Function]:
    """``loop_rhs(t, s, P) -> sdot`` and ``loop_jacobian(t, s, P) -> (sdot, J)`` (SX).

    The loop's ``rhs`` with its unused input ``u = 0``; ``J = d sdot / ds`` dense, so
    the C driver reads it as a column-major ``ns x ns`` array.  One function gives
    both: the Jacobian's code already evaluates the right-hand side's subexpressions.
    """
    rhs = loop.functions["rhs"]
    t, s, prm = ca.SX.sym("t"), ca.SX.sym("s", loop.ns), ca.SX.sym("P", rhs.sparsity_in(3))
    f = rhs(t, s, 0.0, prm)
    jac = ca.densify(ca.jacobian(f, s))
    return {"loop_rhs": ca.Function("loop_rhs", [t, s, prm], [ca.cse(f)], ["t", "s", "P"],
                                    ["sdot"]),
            "loop_jacobian": ca.Function("loop_jacobian", [t, s, prm], ca.cse([f, jac]),
                                         ["t", "s", "P"], ["sdot", "J"])}


def _fmt(values: np.ndarray) -> str:
    vals = [f"{v:.6g}" for v in np.asarray(values).ravel()]
    return ", ".join(vals) if len(vals) <= 8 else ", ".join(vals[:6]) + ", ..."


def _doc_block(name: str, loop: ClosedLoop | None, method: str, newton_iters: int,
               sampled: bool, controllers: Sequence[ControllerFunction], values: bool,
               split: bool = False) -> str:
    """The header's comment on re-entrancy, layouts and the calling sequence."""
    lines = [
        "/* Embedding: re-entrant, no allocation, no global mutable state.",
        " *",
        f" * Every function of this library (the model's, {name}_controller_<kind>,",
        f" * {name}_loop_*) keeps all its state in the arrays the caller passes: call",
        " * it from any number of threads at once, each with its own arg/res/iw/w",
        " * arrays (sizes from <f>_work, allocated once at set-up, e.g. statically),",
        " * and nothing is allocated on the call path.  Outputs must not alias",
        " * inputs: keep two state buffers and swap them.  mem is always 0.",
    ]
    if controllers:
        lines += [
            " *",
            f" * {name}_controller_<kind>: the discrete controller a robot runs every T [s].",
            " *   inputs  t [s], q [rad], qd [rad/s], z (the controller's state; size 0:",
            " *           pass NULL), f_meas: measured force on the environment [N],",
            " *           x_d: desired task-space position [m], gains (below), T: the",
            f" *           sample period [s], p: the robot's parameters ({name}_default_params)",
            " *   outputs tau [N m], z_next = z + T zdot (forward Euler)",
            " *   q = (theta_1, phi_1, theta_2, phi_2, ...), qd and tau are in the paper's",
            " *   (theta, phi) coordinates; the law runs in the regular coordinates",
            " *   xi_i = theta_i (cos Phi_i, sin Phi_i), Phi_i = phi_1 + ... + phi_i, as the",
            " *   closed loop's does, and tau = (dxi/dq)^T tau_xi (finite when straight).",
            " *   Gains are diagonal task-space gains (one entry per component of X)",
            " *   or scalars; wall_stiffness [N/m] and wall_position [m] are the",
            " *   controller's model of the contact.",
        ]
    for cf in controllers:
        f = cf.function
        lines += [f" * {name}_{f.name()}: gains [{sum(g[2] for g in cf.gains)}]"
                  f" (offset size name = default)"]
        lines += [f" *     {off:3d} {size:2d} {gname} = {_fmt(val)}"
                  for gname, off, size, val in cf.gains]
    if loop is not None:
        nq, nz, ns, nx = loop.model.nq, loop.controller.n_states, loop.ns, loop.model.nx
        nt, ny = loop.n_tendons, loop.n_outputs
        n_p = loop.param_vector().size
        mode = ("sampled-data control: loop_control at each tick, plant_step sub-steps"
                if sampled else "continuous control: loop_step")
        lines += [
            " *",
            f" * The closed loop: {loop.controller.kind} controller, "
            f"{len(loop.environment.walls)} wall(s), {method} with {newton_iters} Newton",
            f" * iteration(s) per stage; {mode}.",
            f" *   s [{ns}] = [xi ({nq}); xid ({nq}); controller state z ({nz})], the",
            " *   regular coordinates xi_i = theta_i (cos Phi_i, sin Phi_i) [rad] of the",
            " *   paper's (theta_i, phi_i), Phi_i = phi_1 + ... + phi_i (xi_from_q converts);",
            " *   tau (of loop_outputs" + ("" if nt else " and loop_control")
            + ") is the generalised force of xi,",
            " *   tau_q = (dxi/dq)^T tau (xi_jacobian).",
            " *   t [s] is the loop's time (the wall switches and the reference use it);",
            " *   the step re-quantises t_next to the grid of h.",
            f" *   outputs: x [{nx}] (tip = x[{nx - 3}..{nx - 1}]) [m], x_d [{nx}] [m],",
            f" *   f_ext [{nx}] force on the environment [N], tau [{nq}] [N m]"
            + (f" (applied: B f),\n *   f [{nt}] tendon tensions [N], tau_c [{nq}] the "
               "controller's command [N m];\n *   loop_control returns (and plant_step holds)"
               " f, not tau." if nt else "."),
            f" *   P [{n_p}] (offset size name" + (" = value at generation" if values else "")
            + "; p is the robot's",
            f" *   parameter vector: {name}_default_params, RobotParams.param_names in Python):",
        ]
        lines += [f" *     {off:3d} {size:2d} {pname}" + (f" = {_fmt(val)}" if values else "")
                  for pname, off, size, val in param_layout(loop)]
        if method in ADAPTIVE:
            lines += _adaptive_doc(name, ns, ny, nt)
        elif not sampled:
            lines += [
                " *",
                " * Calling sequence (C):",
                " *   casadi_int n_arg, n_res, n_iw, n_w;",
                f" *   {name}_loop_step_work(&n_arg, &n_res, &n_iw, &n_w);   (once; then",
                " *   arrays of at least those sizes, e.g. static ones:)",
                " *   const casadi_real* arg[N_ARG]; casadi_real* res[N_RES];",
                " *   casadi_int iw[N_IW]; casadi_real w[N_W];",
                f" *   casadi_real t = 0, t1, s[{ns}], s1[{ns}], P[{n_p}], h = 5e-4;",
                " *   (fill s and P: your own, or from <prefix>_loop_defaults if built with it)",
                " *   for (k = 0; k < n_steps; ++k) {",
                " *     arg[0] = &t; arg[1] = s; arg[2] = P; arg[3] = &h;",
                " *     res[0] = &t1; res[1] = s1;",
                f" *     if ({name}_loop_step(arg, res, iw, w, 0)) error();",
                " *     t = t1; memcpy(s, s1, sizeof s);   (or swap two buffers)",
                " *   }",
            ]
        lines += [] if method in ADAPTIVE else [
            " *",
            f" * {name}_loop_run advances many log samples in one call (what the Python",
            " * simulate() runs); h, the counts and the divergence bound are run-time:",
            f" *   {name}_loop_run_work(&n_arg, &n_res, &n_iw, &n_w);",
            f" *   n = {name}_loop_run(ts0, P, h, substeps, ticks_per_log, n_log, bound,",
            " *                       ts_log, y_log, arg, res, iw, w);",
            f" *   ts0 [1+{ns}] = [t; s]; ts_log [(1+{ns}) x n_log], y_log [{ny} x n_log]"
            " = [x; x_d; f_ext; tau" + ("; f; tau_c]" if nt else "]"),
            " *   (column-major; y_log NULL: states only, loop_outputs not called); a",
            " *   tick is one step h (continuous control) or substeps plant steps",
            " *   (sampled); returns the samples written (< n_log: the last one",
            " *   diverged: non-finite or |s_i| > bound), or < 0 on an error.",
        ]
        lines += [
            " *",
            f" * {name}_loop_outputs_log: the outputs of n logged samples, e.g. after a run",
            " * of states only (y_log NULL):",
            f" *   {name}_loop_outputs_log_work(&n_arg, &n_res, &n_iw, &n_w);",
            f" *   {name}_loop_outputs_log(n, ts_log, P, task, y_log, arg, res, iw, w);",
            f" *   task 0: y_log [{ny} x n] as loop_outputs; task 1: y_log [{3 * nx} x n] =",
            " *   [x; x_d; f_ext] (loop_task_outputs, without the controller's torque).",
            " *   Returns 0, or < 0 on an error (-1 a generated function failed).",
        ]
        if split and method not in ADAPTIVE:
            pre = "plant" if sampled else "loop"
            lines += [
                " *",
                f" * Split Newton (SimOptions.newton_reuse > 1): {name}_{pre}_newton gives the",
                f" * step's inverse Newton matrix w_inv, {name}_{pre}_stages the step with a",
                f" * given one; {name}_{'plant_step' if sampled else 'loop_step'} is the two in "
                "a row (a fresh matrix).",
                f" * {name}_loop_run_reuse is {name}_loop_run with one more argument, after",
                " * the divergence bound: newton_reuse >= 1, the steps (plant sub-steps) one",
                " * matrix serves; it is evaluated on the first step of the call and every",
                " * newton_reuse steps after it, and whenever the contact code changes (a",
                " * contact made or broken: the stiffness in the matrix changes), and kept",
                " * in w in between:",
                f" *   {name}_loop_run_reuse_work(&n_arg, &n_res, &n_iw, &n_w);",
                f" *   n = {name}_loop_run_reuse(ts0, P, h, substeps, ticks_per_log, n_log,",
                " *                             bound, newton_reuse, ts_log, y_log, arg, res,",
                " *                             iw, w);",
                " *   A stale matrix converges to the same stages, more slowly: with few",
                " *   Newton iterations the step's error grows with newton_reuse.",
            ]
    lines.append(" */")
    text = "\n".join(lines) + "\n"
    if text.count("/*") != 1 or text.count("*/") != 1:
        raise RuntimeError("a comment marker inside the header's comment block")
    return text


def _c_num(v: float) -> str:
    return "INFINITY" if np.isinf(v) else f"{v:g}"


def _adaptive_doc(name: str, ns: int, ny: int, nt: int) -> list[str]:
    """The header's lines on the adaptive driver and its calling sequence."""
    return [
        " *",
        f" * {name}_loop_run_adaptive: ESDIRK3(2)4L[2]SA with step-size control (what the",
        " * Python simulate() runs for method esdirk3): many log samples in one call.",
        f" *   casadi_int n_arg, n_res, n_iw, n_w, stats[{len(ADAPTIVE_STATS)}] = {{0}};",
        f" *   {name}_loop_run_adaptive_work(&n_arg, &n_res, &n_iw, &n_w);  (once)",
        f" *   casadi_real opts[{len(ADAPTIVE_OPTS)}] = {{{', '.join(ADAPTIVE_OPTS[:4])},",
        f" *       {', '.join(ADAPTIVE_OPTS[4:8])},",
        f" *       {', '.join(ADAPTIVE_OPTS[8:])}}};  e.g. the Python defaults",
        f" *       {{{', '.join(_c_num(v) for v in AdaptiveSettings().vector()[:6])},",
        f" *        {', '.join(_c_num(v) for v in AdaptiveSettings().vector()[6:])}}}",
        " *   (contirobot_casadi.drivers.AdaptiveSettings documents each entry);",
        " *   casadi_real h_io[2] = {h_first, 0};",
        f" *   n = {name}_loop_run_adaptive(ts0, P, log_dt, k0, n_log, opts, breaks, n_breaks,",
        " *                                h_io, stats, ts_log, y_log, arg, res, iw, w);",
        f" *   ts0 [1+{ns}] = [t; s]; sample k (0..n_log-1) is at t = (k0 + k + 1) log_dt",
        f" *   (> ts0[0]); ts_log [(1+{ns}) x n_log], y_log [{ny} x n_log] = [x; x_d; f_ext;"
        " tau" + ("; f; tau_c]" if nt else "]") + " (column-major;",
        " *   y_log NULL: states only, loop_outputs not called).",
        " *   breaks [n_breaks]: increasing times [s] a step must not cross (the wall",
        " *   switch times): a step ends on each, and the next restarts (fresh f and J).",
        " *   h_io[0]: in, the first step [s]; out, the next step: pass it to the next",
        " *   call, which continues from its last sample; h_io[1]: out, the time reached.",
        " *   stats: accepted, rejected (error test), Newton failures, rhs calls,",
        " *   Jacobian calls, LU factorisations (added to), status (set: 0 done,",
        " *   1 diverged: the last sample written is non-finite or |s_i| > state_bound,",
        " *   2 step size below 1e-12 (|t| + 1) at t = h_io[1], 3 more than max_steps",
        " *   step attempts in this call).",
        " *   Returns the samples written (< n_log: see status), or < 0 on an error",
        " *   (-1 a generated function failed, -2 bad arguments).",
    ]


def _macro(*parts: str) -> str:
    return "_".join(re.sub(r"[^A-Za-z0-9]+", "_", p).strip("_").upper() for p in parts)


def _defines(name: str, loop: ClosedLoop | None,
             controllers: Sequence[ControllerFunction]) -> str:
    """Offsets into P and into each controller's gains, and the loop's sizes, as macros."""
    out = []
    for cf in controllers:
        kind = cf.function.name()[len("controller_"):]
        out += [f"#define {_macro(name, 'gain', kind, g)} {off}" for g, off, _, _ in cf.gains]
        out.append(f"#define {_macro(name, 'gain', kind, 'count')} "
                   f"{sum(g[2] for g in cf.gains)}")
    if loop is not None:
        out += [f"#define {_macro(name, 'loop', 'ns')} {loop.ns}",
                f"#define {_macro(name, 'loop', 'np')} {loop.param_vector().size}"]
        out += [f"#define {_macro(name, 'p', entry)} {off}"
                for entry, off, _, _ in param_layout(loop)]
    title = "/* Offsets (entries) into P and into the controllers' gains; the loop's sizes. */\n"
    return (title + "\n".join(out) + "\n\n") if out else ""


_DRIVER_PROTOTYPES = """int {n}_loop_run_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw,
                       casadi_int* sz_w);
int {n}_loop_run(const casadi_real* ts0, const casadi_real* P, casadi_real h,
                 casadi_int substeps, casadi_int ticks_per_log, casadi_int n_log,
                 casadi_real state_bound, casadi_real* ts_log, casadi_real* y_log,
                 const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w);
"""


_SPLIT_PROTOTYPES = """/* {n}_{step}: one step with a fresh Newton matrix (loop_reuse.c, from the split
 * pair; the calling convention of a generated function, no _n_in/_sparsity helpers) */
int {n}_{step}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w,
    int mem);
int {n}_{step}_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw,
    casadi_int* sz_w);
int {n}_loop_run_reuse_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw,
    casadi_int* sz_w);
int {n}_loop_run_reuse(const casadi_real* ts0, const casadi_real* P, casadi_real h,
    casadi_int substeps, casadi_int ticks_per_log, casadi_int n_log,
    casadi_real state_bound, casadi_int newton_reuse, casadi_real* ts_log,
    casadi_real* y_log, const casadi_real** arg, casadi_real** res, casadi_int* iw,
    casadi_real* w);
"""


_OUTPUTS_LOG_PROTOTYPES = """int {n}_loop_outputs_log_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw,
                              casadi_int* sz_w);
int {n}_loop_outputs_log(casadi_int n, const casadi_real* ts_log, const casadi_real* P,
                         casadi_int task, casadi_real* y_log, const casadi_real** arg,
                         casadi_real** res, casadi_int* iw, casadi_real* w);
"""


_ADAPTIVE_PROTOTYPES = """int {n}_loop_run_adaptive_work(casadi_int* sz_arg, casadi_int* sz_res,
                                casadi_int* sz_iw, casadi_int* sz_w);
int {n}_loop_run_adaptive(const casadi_real* ts0, const casadi_real* P, casadi_real log_dt,
                          casadi_int k0, casadi_int n_log, const casadi_real* opts,
                          const casadi_real* breaks, casadi_int n_breaks, casadi_real* h_io,
                          casadi_int* stats, casadi_real* ts_log, casadi_real* y_log,
                          const casadi_real** arg, casadi_real** res, casadi_int* iw,
                          casadi_real* w);
"""

def generate(name: str = "contirobot", *, loop: ClosedLoop | None = None,
             method: str = "sdirk3", newton_iters: int = 2, sampled: bool = False,
             split: bool = False, model=None, controllers: Sequence[Controller] = (),  # noqa: ANN001
             with_model: bool = False, initial_state: Sequence[float] | None = None
             ) -> codegen.GeneratedCode:
    """C sources and header of an embeddable library (pure: nothing is written).

    Parameters
    ----------
    name : str
        Library name and symbol prefix.
    loop : ClosedLoop, optional
        Generate ``loop_step`` (or ``loop_control``/``plant_step``),
        ``loop_outputs`` and the driver ``loop_run`` for it.
    method, newton_iters, sampled
        The integrator (:data:`~contirobot_casadi.integrators.METHODS`) and
        whether control is sampled-data (``SimOptions.control_rate``).
    split : bool
        The step as its Newton matrix and stages (:func:`loop_functions`) and the
        driver ``loop_run_reuse`` that keeps the matrix over ``newton_reuse`` steps
        (``SimOptions.newton_reuse > 1``); one of
        :data:`~contirobot_casadi.integrators.REUSABLE` methods.
    model : Model, optional
        The robot model (default: the loop's).
    controllers : sequence of Controller
        Generate ``controller_<kind>`` for each.
    with_model : bool
        Include every model function (fk, mass_matrix, ...) as well.
    initial_state : array (ns,), optional
        With ``loop``: also generate ``loop_defaults() -> (s0, P)``, this
        initial state and the loop's own parameter vector, for C callers.
    """
    model = loop.model if model is None and loop is not None else model
    if model is None:
        raise ValueError("generate needs a loop or a model")
    fns: dict[str, ca.Function] = dict(model.functions) if with_model else {}
    descriptions = dict(codegen.DESCRIPTIONS) | DESCRIPTIONS
    ctrl_fns = []
    for c in controllers:
        cf = controller_function(model, c)
        fns[cf.function.name()] = cf.function
        descriptions[cf.function.name()] = (f"discrete {c.kind} controller: tau and z_next "
                                            "for sample period T")
        ctrl_fns.append(cf)
    if loop is not None:
        fns.update(loop_functions(loop, method, newton_iters, sampled, split))
        if loop.n_tendons:  # tendon actuation: the held input is the tensions
            descriptions["loop_control"] = ("the controller of the loop and its tension "
                                            "allocation, held between ticks: tendon tensions f "
                                            "[N] and zdot")
            descriptions["plant_step"] = ("one fixed plant step with the tensions f [N] held: "
                                          "(t, [xi; xid]) -> (t_next, [xi; xid]_next)")
            descriptions["plant_newton"] = DESCRIPTIONS["plant_newton"].replace(
                "tau held", "the tensions f [N] held")
            descriptions["plant_stages"] = DESCRIPTIONS["plant_stages"].replace(
                "tau held", "the tensions f [N] held")
            descriptions["loop_outputs"] = (DESCRIPTIONS["loop_outputs"] + " (applied, B f), "
                                            "f: tendon tensions [N], tau_c: the controller's "
                                            "command [N m]")
        if initial_state is not None:
            s0 = np.asarray(initial_state, dtype=float).ravel()
            if s0.size != loop.ns:
                raise ValueError(f"initial_state must have {loop.ns} entries, got {s0.size}")
            fns["loop_defaults"] = ca.Function(
                "loop_defaults", [], [ca.DM(s0), ca.DM(loop.param_vector())], [], ["s0", "P"])
            descriptions["loop_defaults"] = ("the loop's initial state s0 and parameters P at "
                                             "generation (the experiment's)")
    title = (f"contirobot_casadi, {model.n_sections} section(s), disks {list(model.robot.disks)}; "
             f"q is {model.nq}x1, X is {model.nx}x1, p is {model.np}x1"
             + ("" if loop is None else f"; closed loop {loop.controller.kind}, {method}")
             + (", split Newton" if loop is not None and split else ""))
    code = codegen.generate(fns, name, title, descriptions)
    header, sources = code.header, dict(code.sources)
    # Without loop_defaults the library depends on the loop's structure only: runtime
    # values (gains, walls, reference) must not reach the header, or they would key the build.
    doc = _doc_block(name, loop, method, newton_iters, sampled, ctrl_fns,
                     values=initial_state is not None, split=split)
    guard = f"#ifndef {name.upper()}_H"
    tail = "#ifdef __cplusplus\n} /* extern \"C\" */"
    if guard not in header or tail not in header:
        raise RuntimeError("codegen's header layout changed: update embedded.generate")
    header = header.replace(guard, doc + guard, 1)
    header = header.replace(tail, _defines(name, loop, ctrl_fns) + tail, 1)
    if loop is not None:
        adaptive = method in ADAPTIVE
        protos = (_ADAPTIVE_PROTOTYPES if adaptive else _DRIVER_PROTOTYPES) \
            + _OUTPUTS_LOG_PROTOTYPES
        if split:
            protos += _SPLIT_PROTOTYPES.replace("{step}", "plant_step" if sampled else
                                                "loop_step")
        header = header.replace(tail, protos.format(n=name) + tail, 1)
        newton_size = 0
        if split:
            newton_size = fns["plant_newton" if sampled else "loop_newton"].numel_out(0)
        src = driver_source(name, loop.ns, loop.model.nq, loop.controller.n_states,
                            loop.model.nx, loop.n_tendons, sampled, adaptive, newton_size)
        sources[f"{name}_loop_run{'_adaptive' if adaptive else ''}.c"] = src
    return dataclasses.replace(code, header=header, sources=sources,
                               digest=codegen.code_digest(header, sources, code.digest))


def library_code(model, name: str = "contirobot",  # noqa: ANN001 - Model
                 controller: str | None = "impedance_force", experiment: str = "B",
                 method: str | None = None) -> codegen.GeneratedCode:
    """What ``contirobot build`` compiles: the model, every controller and one closed loop.

    Parameters
    ----------
    model : Model
    name : str
        Library name and symbol prefix.
    controller : str or None
        The loop's controller kind on the paper's ``experiment`` (its walls,
        reference, gains and integrator); None: no loop.
    experiment : {"A", "B"}
    method : str, optional
        The loop's integrator (default: the experiment's).
    """
    loop = s0 = None
    opts: dict = {}
    if controller is not None:
        from .experiments import setup  # experiments -> simulation -> embedded

        exp, loop, options, _ = setup(experiment, controller, model=model,
                                      **({} if method is None else {"method": method}))
        s0 = loop.initial_state(exp.q0)
        opts = {"method": options.method, "newton_iters": options.newton_iters}
    return generate(name, loop=loop, model=model, controllers=default_controllers(model),
                    with_model=True, initial_state=s0, **opts)


__all__ = ["CONTROLLER_KINDS", "ControllerFunction", "contact_code", "controller_function",
           "adaptive_functions", "default_controllers", "driver_source", "generate",
           "library_code", "loop_functions", "param_layout", "task_outputs"]
