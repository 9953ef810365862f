"""FMUs of a closed loop, for Simulink, Dymola, OpenModelica and any other FMI host.

``kind="cs"`` (default)
    An FMI 2.0 co-simulation FMU: the compiled fixed-step loop (the step
    :func:`~contirobot_casadi.simulation.simulate` runs, with a disturbance
    input added) behind a hand-written FMI wrapper (``runtime/fmi2_cs.c``).
    ``fmi2DoStep`` advances the communication step with the loop's own
    integrator in equal sub-steps of at most ``step_size``, so the host needs
    no stiff solver.  Work arrays are allocated in ``fmi2Instantiate`` through
    the host's callbacks, none on the step; instances are independent.
``kind="me"``
    An FMI 3.0 model-exchange FMU through CasADi's ``DaeBuilder.export_fmu``
    (experimental in CasADi): the continuous closed loop whose states are the
    loop's ``s``; the host integrates it.

Both have tunable parameters named after the controller's gains (``Kd_1`` ...
``Kd_6``, ``force``, ...) and the wall (``wall_stiffness``,
``wall_position``), inputs ``f_dist_x/y/z`` [N] (an external force on the
tip, 0 by default; the controller's force feedback does not see it, as a
sensor between tip and wall would not) and outputs ``tip_x/y/z`` [m],
``force_x/y/z`` [N] (the force on the environment at the tip), ``q_i``
[rad] and ``tau_i`` [N m], with units in ``modelDescription.xml``.

The loop integrates in the regular coordinates ``xi`` (docs/MODEL.md); the
FMUs speak the paper's ``(theta, phi)``: ``q_i`` is ``q_from_xi`` of the state
(``theta_i >= 0``, ``phi_i`` in (-pi, pi], ``phi_i = 0`` at a straight section),
``tau_i`` the generalised force of ``q``, ``tau_q = (dxi/dq)^T tau_xi``, and the
co-simulation FMU's ``q0_i`` parameters are converted by ``xi_from_q``.

>>> from contirobot_casadi.fmu import export_fmu
>>> export_fmu("out/B_impedance_force.fmu", "B", "impedance_force")   # doctest: +SKIP
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import os
import platform
import re
import shutil
import sys
import tempfile
import threading
import uuid
import zipfile
from importlib import resources
from pathlib import Path
from typing import Sequence
from xml.sax.saxutils import quoteattr

import casadi as ca
import numpy as np

from . import codegen
from .embedded import param_layout
from .integrators import SECOND_ORDER, cheapest, step_function
from .loop import ClosedLoop, inverse_dynamics_forms

#: FMU kinds: FMI 2.0 co-simulation and FMI 3.0 model exchange.
KINDS = ("cs", "me")

_XYZ = "xyz"

#: Units of the robot's runtime parameters, by :class:`SectionParams` field.
_ROBOT_UNITS = {"length": "m", "backbone_area": "m2", "backbone_second_moment": "m4",
                "density": "kg/m3", "youngs_modulus": "Pa", "pitch_radius": "m",
                "tendon_spacing": "rad", "disk_mass": "kg", "disk_inertia": "kg.m2",
                "damping_bend": "N.m.s/rad", "damping_plane": "N.m.s/rad"}

#: Units of the controllers' gains, by controller kind and gain.
_GAIN_UNITS = {
    "compliance": {"Kp": "N/m", "Kv": "N.s/m"},
    "impedance": {"Kd": "N/m", "Dd": "N.s/m", "Md": "kg", "pinv_damping": "m"},
    "impedance_force": {"Kd": "N/m", "Dd": "N.s/m", "Md": "kg", "pinv_damping": "m",
                        "force": "N"},
    "position": {"Kp": "1/s2", "Kv": "1/s", "pinv_damping": "m"},
    "admittance": {"k_ap": "m/N", "k_ai": "m/(N.s)", "k_ad": "m.s/N", "force": "N",
                   "filter_time": "s"},
}

#: What each gain is, for the descriptions in modelDescription.xml.
_GAIN_TEXT = {"Kd": "target stiffness", "Dd": "target damping", "Md": "target inertia",
              "Kp": "stiffness (position gain)", "Kv": "damping (velocity gain)",
              "force": "desired contact force F_d", "pinv_damping":
              "damping of the Jacobian's pseudo-inverse", "k_ap": "force-loop proportional gain",
              "k_ai": "force-loop integral gain", "k_ad": "force-loop derivative gain",
              "filter_time": "time constant of the force-derivative filter"}

#: SI base-unit exponents (kg, m, s, rad) of every unit used, for <UnitDefinitions>.
_UNITS = {
    "m": (0, 1, 0, 0), "m2": (0, 2, 0, 0), "m4": (0, 4, 0, 0), "kg": (1, 0, 0, 0),
    "kg/m3": (1, -3, 0, 0), "kg.m2": (1, 2, 0, 0), "Pa": (1, -1, -2, 0), "s": (0, 0, 1, 0),
    "rad": (0, 0, 0, 1), "rad/s": (0, 0, -1, 1), "N": (1, 1, -2, 0), "N/m": (1, 0, -2, 0),
    "N.s/m": (1, 0, -1, 0), "N.m": (1, 2, -2, 0), "N.m.s/rad": (1, 2, -1, -1),
    "m/s2": (0, 1, -2, 0), "1/s": (0, 0, -1, 0), "1/s2": (0, 0, -2, 0),
    "m/N": (-1, 0, 2, 0), "m/(N.s)": (-1, 0, 1, 0), "m.s/N": (-1, 0, 3, 0),
}

# Where a value reference lives (the FMU_T_* codes of runtime/fmi2_cs.c).
_TARGETS = {"P": 0, "Pfixed": 1, "u": 2, "y": 3, "s": 4, "q0": 5, "h": 6}


@dataclasses.dataclass(frozen=True)
class FmuVariable:
    """One scalar variable of the FMU.

    Attributes
    ----------
    name : str
    causality : {"parameter", "input", "output"}
    variability : {"tunable", "fixed", "continuous"}
    target : str
        Where it lives: ``"P"`` / ``"Pfixed"`` (an entry of the loop's
        parameter vector), ``"u"`` (the disturbance), ``"y"`` (the loop's
        outputs ``[x; x_d; f_ext; tau]``), ``"s"`` (the state), ``"q0"``
        (the initial configuration) or ``"h"`` (the step size).
    index : int
        Its index there.
    start : float or None
        Start value (parameters and inputs).
    unit : str
        SI unit ("" for none).
    description : str
    """

    name: str
    causality: str
    variability: str
    target: str
    index: int
    start: float | None
    unit: str
    description: str


# --------------------------------------------------------------------------- the loop
def disturbed_rhs(loop: ClosedLoop) -> ca.Function:
    """The closed loop's right-hand side with a force ``f_dist`` (3,) [N] on the tip.

    ``rhs_dist(t, s, f_dist, P) -> sdot``, ``s = [xi; xid; z]``: the loop's own
    controller, walls and reference (``loop.functions``), and the robot's
    forward dynamics in ``xi`` with the tip loaded by the walls' reaction and
    ``f_dist`` (through ``J_xi^T``).  The controller's force feedback stays
    the walls' force: the disturbance is unmeasured.
    """
    model, fns = loop.model, loop.functions
    nq, nx = model.nq, model.nx
    t, s = ca.SX.sym("t"), ca.SX.sym("s", loop.ns)
    f_dist = ca.SX.sym("f_dist", 3)
    prm = ca.SX.sym("P", fns["rhs"].sparsity_in(3))
    tau, zdot = fns["control"](t, s, prm)
    f_env = fns["outputs"](t, s, prm)[2]
    # forward_dynamics takes the force the robot applies to its surroundings:
    # a force f_dist applied to the tip counts as -f_dist there.
    f_net = f_env - ca.vertcat(ca.SX.zeros(nx - 3), f_dist)
    xidd = model.functions["forward_dynamics_xi"](s[:nq], s[nq:2 * nq], tau, f_net,
                                                  prm[:model.np])
    return ca.Function("rhs_dist", [t, s, f_dist, prm],
                       [ca.cse(ca.vertcat(s[nq:2 * nq], xidd, zdot))],
                       ["t", "s", "u", "P"], ["sdot"])


def disturbed_implicit(loop: ClosedLoop) -> ca.Function:
    """:func:`disturbed_rhs` in second-order form, for ``sdirk3_id``.

    ``implicit_dist(t, s, f_dist, P, a) -> [M a + bias - tau; zdot]`` with the tip loaded
    as in :func:`disturbed_rhs` (``loop.functions["implicit"]`` with ``f_dist``).
    """
    model, fns = loop.model, loop.functions
    nq, nx = model.nq, model.nx
    t, s, a = ca.SX.sym("t"), ca.SX.sym("s", loop.ns), ca.SX.sym("a", nq)
    f_dist = ca.SX.sym("f_dist", 3)
    prm = ca.SX.sym("P", fns["rhs"].sparsity_in(3))
    tau, zdot = fns["control"](t, s, prm)
    f_net = fns["outputs"](t, s, prm)[2] - ca.vertcat(ca.SX.zeros(nx - 3), f_dist)
    return cheapest([ca.Function("implicit_dist", [t, s, f_dist, prm, a],
                                 [ca.cse(ca.vertcat(r - tau, zdot))], ["t", "s", "u", "P", "a"],
                                 ["r"])
                     for r in inverse_dynamics_forms(model, s[:nq], s[nq:2 * nq], a, f_net,
                                                     prm[:model.np])])


def disturbed_step(loop: ClosedLoop, method: str = "sdirk3", newton_iters: int = 2
                   ) -> ca.Function:
    """``loop_step(t, s, f_dist, P, h) -> s_next``: one fixed step of :func:`disturbed_rhs`.

    The integrator is :func:`~contirobot_casadi.integrators.step_function`'s,
    the one :func:`~contirobot_casadi.simulation.simulate` runs; ``f_dist`` is
    held over the step.
    """
    step = step_function(disturbed_rhs(loop), method, newton_iters, "step_dist",
                         implicit=disturbed_implicit(loop) if method in SECOND_ORDER else None)
    t, s = ca.MX.sym("t"), ca.MX.sym("s", loop.ns)
    f_dist, prm, h = ca.MX.sym("f_dist", 3), ca.MX.sym("P", loop.param_vector().size), \
        ca.MX.sym("h")
    nxt = step(ca.vertcat(t, s), f_dist, prm, h)
    return ca.Function("loop_step", [t, s, f_dist, prm, h], [nxt[1:]],
                       ["t", "s", "f_dist", "P", "h"], ["s_next"])


def paper_outputs(loop: ClosedLoop) -> ca.Function:
    """``loop_outputs(t, s, P) -> (x, x_d, f_ext, tau, q)`` in the paper's coordinates.

    The loop's own outputs with ``tau`` (2n,) [N m] the generalised force of
    ``q`` (``tau_q = A^T tau_xi``, ``A = dxi/dq`` at ``q``) and ``q`` (2n,)
    [rad] the state's configuration by ``q_from_xi`` (``theta_i >= 0``,
    ``phi_i`` in (-pi, pi], 0 at a straight section): an FMU has one sample,
    not the history :meth:`ClosedLoop.to_paper` unwraps over.
    """
    model, fns = loop.model, loop.functions
    nq = model.nq
    t, s = ca.SX.sym("t"), ca.SX.sym("s", loop.ns)
    prm = ca.SX.sym("P", fns["rhs"].sparsity_in(3))
    x, x_d, f_ext, tau_xi = fns["outputs"](t, s, prm)
    p = prm[:model.np]
    q, _ = model.functions["q_from_xi"](s[:nq], s[nq:2 * nq], p)
    tau = ca.mtimes(model.functions["xi_jacobian"](q, p).T, tau_xi)
    return ca.Function("loop_outputs", [t, s, prm], [x, x_d, f_ext, ca.cse(tau), q],
                       ["t", "s", "P"], ["x", "x_d", "f_ext", "tau", "q"])


def initial_xi(loop: ClosedLoop) -> ca.Function:
    """``loop_xi0(q0, P) -> xi0``: the regular coordinates of the configuration ``q0`` [rad]."""
    model = loop.model
    q0 = ca.SX.sym("q0", model.nq)
    prm = ca.SX.sym("P", loop.functions["rhs"].sparsity_in(3))
    xi0, _ = model.functions["xi_from_q"](q0, ca.SX.zeros(model.nq), prm[:model.np])
    return ca.Function("loop_xi0", [q0, prm], [xi0], ["q0", "P"], ["xi0"])


# --------------------------------------------------------------------------- variables
def _component(c: int) -> str:
    """``x2`` for component 3: the coordinate and the (1-based) section end point."""
    return f"{_XYZ[c % 3]}{c // 3 + 1}"


def _component_text(c: int, nx: int) -> str:
    """``"x of section 2's end (the tip)"`` for component 3 of a two-section robot."""
    return f"{_XYZ[c % 3]} of section {c // 3 + 1}'s end" + (" (the tip)" if c >= nx - 3 else "")


def _param_name(entry: str, k: int, size: int, loop: ClosedLoop) -> tuple[str, str, str]:
    """FMU name, unit and description of entry ``k`` of the ``P`` block ``entry``."""
    walls = loop.environment.walls
    m = re.fullmatch(r"wall\[(\d+)\]\.(stiffness|positions|switch_times)", entry)
    if m:
        c, what = int(m.group(1)), m.group(2)
        pre = "wall" if len(walls) == 1 else f"wall_{_component(c)}"
        where = f"the wall on {_component_text(c, loop.model.nx)}"
        if what == "stiffness":
            return f"{pre}_stiffness", "N/m", f"stiffness of {where}"
        if what == "positions":
            name = f"{pre}_position" if size == 1 else f"{pre}_position_{k + 1}"
            return name, "m", f"position of {where}" + ("" if size == 1 else
                                                        f" in time segment {k + 1}")
        return f"{pre}_switch_time_{k + 1}", "s", f"time {where} moves to position {k + 2}"
    if entry.startswith("reference."):
        what = entry[len("reference."):]
        unit = {"q_start": "rad", "q_rate": "rad/s", "offset": "m"}[what]
        return (f"ref_{what}_{k + 1}", unit,
                f"reference path x_d(t) = X(q_start + q_rate t) + offset: {what}[{k + 1}]")
    kind = loop.controller.kind
    units = dict(_GAIN_UNITS.get(kind, {}))
    inner = getattr(loop.controller, "inner", None)
    gain = entry
    if entry.startswith("inner.") and inner is not None:
        gain = entry[len("inner."):]
        units = _GAIN_UNITS.get(inner.kind, {})
    base = entry.replace(".", "_")
    name = base if size == 1 else f"{base}_{k + 1}"
    where = "" if size == 1 else f" along {_component_text(k, loop.model.nx)}"
    what = _GAIN_TEXT.get(gain, "gain")
    owner = f"{kind} controller" if gain == entry else f"{kind}'s inner {inner.kind} loop"
    return name, units.get(gain, ""), f"{owner}: {entry}, {what}{where}"


def fmu_variables(loop: ClosedLoop, q0: Sequence[float], step_size: float | None,
                  ) -> list[FmuVariable]:
    """The FMU's variables in value-reference order (value reference = list index).

    Parameters
    ----------
    loop : ClosedLoop
    q0 : array (2n,)
        Initial configuration [rad], the paper's ``(theta, phi)`` (start
        values of ``q0_i``).
    step_size : float or None
        The integrator's step [s] (co-simulation), or None (model exchange:
        no ``step_size`` parameter).
    """
    model = loop.model
    nq, nx = model.nq, model.nx
    out: list[FmuVariable] = []
    robot_names = model.robot.param_names()
    for entry, off, size, val in param_layout(loop):
        for k in range(size):
            if entry == "p":
                pname = robot_names[k]
                m = re.fullmatch(r"sections\[(\d+)\]\.(\w+)", pname)
                if m:
                    name = f"section{int(m.group(1)) + 1}_{m.group(2)}"
                    unit = _ROBOT_UNITS.get(m.group(2), "")
                else:
                    g = re.fullmatch(r"gravity\[(\d)\]", pname)
                    name, unit = (f"gravity_{_XYZ[int(g.group(1))]}", "m/s2") if g else \
                        (re.sub(r"\W+", "_", pname).strip("_"), "")
                out.append(FmuVariable(name, "parameter", "fixed", "Pfixed", off + k,
                                       float(val[k]), unit, f"robot parameter {pname}"))
            else:
                name, unit, desc = _param_name(entry, k, size, loop)
                out.append(FmuVariable(name, "parameter", "tunable", "P", off + k,
                                       float(val[k]), unit, desc))
    q0 = np.asarray(q0, dtype=float).ravel()
    for i in range(nq):
        out.append(FmuVariable(f"q0_{i + 1}", "parameter", "fixed", "q0", i, float(q0[i]),
                               "rad", f"initial configuration q[{i + 1}] (theta, phi per "
                               "section; at rest)"))
    if step_size is not None:
        out.append(FmuVariable("step_size", "parameter", "fixed", "h", 0, float(step_size),
                               "s", "largest integrator step; fmi2DoStep sub-steps by it"))
    for k in range(3):
        out.append(FmuVariable(f"f_dist_{_XYZ[k]}", "input", "continuous", "u", k, 0.0, "N",
                               f"external force on the tip along {_XYZ[k]}, held over a "
                               "communication step"))
    tip = nx - 3
    for k in range(3):
        out.append(FmuVariable(f"tip_{_XYZ[k]}", "output", "continuous", "y", tip + k, None,
                               "m", f"tip position {_XYZ[k]}"))
    for k in range(3):
        out.append(FmuVariable(f"force_{_XYZ[k]}", "output", "continuous", "y",
                               2 * nx + tip + k, None, "N",
                               f"force on the environment at the tip along {_XYZ[k]}"))
    for i in range(nq):
        out.append(FmuVariable(f"q_{i + 1}", "output", "continuous", "y", 3 * nx + nq + i,
                               None, "rad", f"configuration q[{i + 1}] (theta, phi per "
                               "section; theta >= 0, phi in (-pi, pi])"))
    for i in range(nq):
        out.append(FmuVariable(f"tau_{i + 1}", "output", "continuous", "y", 3 * nx + i, None,
                               "N.m", f"controller's generalised force tau[{i + 1}] of q"))
    names = [v.name for v in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise RuntimeError(f"two FMU variables share a name: {dup}")
    return out


def _initial_state_sources(loop: ClosedLoop) -> list[int]:
    """Per controller state, the index into ``P`` it starts from, or -1 (a constant).

    Found by changing each scalar gain by one: a state that moves with it by
    exactly one starts from it (admittance's derivative filter starts at the
    force set-point).
    """
    ctrl = loop.controller
    z0 = ctrl.initial_state()
    src = [-1] * z0.size
    if not z0.size:
        return src
    layout = {name: off for name, off, size, _ in param_layout(loop) if size == 1}
    for name in ctrl.SCALARS:
        if name not in layout:
            continue
        moved = dataclasses.replace(ctrl, **{name: float(getattr(ctrl, name)) + 1.0})
        dz = moved.initial_state() - z0
        for i in np.flatnonzero(dz):
            if abs(dz[i] - 1.0) > 1e-12:
                raise ValueError(f"{type(ctrl).__name__}'s initial state depends on {name} "
                                 "other than by a copy: the FMU cannot start it from P")
            src[int(i)] = layout[name]
    return src


# --------------------------------------------------------------------------- description
def _xml_num(v: float) -> str:
    return repr(float(v))


def _unit_definitions(variables: Sequence[FmuVariable]) -> str:
    used = sorted({v.unit for v in variables if v.unit})
    lines = ["  <UnitDefinitions>"]
    for u in used:
        kg, m, s, rad = _UNITS[u]
        attrs = " ".join(f'{k}="{e}"' for k, e in (("kg", kg), ("m", m), ("s", s),
                                                    ("rad", rad)) if e)
        lines.append(f"    <Unit name={quoteattr(u)}><BaseUnit {attrs}/></Unit>")
    lines.append("  </UnitDefinitions>")
    return "\n".join(lines)


def model_description_cs(variables: Sequence[FmuVariable], identifier: str, guid: str,
                         model_name: str, description: str, sources: Sequence[str],
                         stop_time: float, comm_step: float) -> str:
    """``modelDescription.xml`` of the FMI 2.0 co-simulation FMU."""
    scalars = []
    for vr, v in enumerate(variables):
        attrs = [f"name={quoteattr(v.name)}", f'valueReference="{vr}"',
                 f"causality={quoteattr(v.causality)}", f"variability={quoteattr(v.variability)}",
                 f"description={quoteattr(v.description)}"]
        if v.causality == "parameter":
            attrs.append('initial="exact"')
        real = [f"unit={quoteattr(v.unit)}"] if v.unit else []
        if v.start is not None:
            real.append(f'start="{_xml_num(v.start)}"')
        scalars.append(f"    <!-- {vr} -->\n    <ScalarVariable {' '.join(attrs)}>\n"
                       f"      <Real {' '.join(real)}/>\n    </ScalarVariable>")
    outs = [i + 1 for i, v in enumerate(variables) if v.causality == "output"]
    files = "\n".join(f"        <File name={quoteattr(f)}/>" for f in sources)
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName={quoteattr(model_name)}
  guid={quoteattr(guid)}
  description={quoteattr(description)}
  generationTool="contirobot_casadi (CasADi {ca.__version__})"
  variableNamingConvention="flat"
  numberOfEventIndicators="0">
  <CoSimulation
    modelIdentifier={quoteattr(identifier)}
    needsExecutionTool="false"
    canHandleVariableCommunicationStepSize="true"
    canInterpolateInputs="false"
    maxOutputDerivativeOrder="0"
    canRunAsynchronuously="false"
    canBeInstantiatedOnlyOncePerProcess="false"
    canNotUseMemoryManagementFunctions="false"
    canGetAndSetFMUstate="true"
    canSerializeFMUstate="true"
    providesDirectionalDerivative="false">
    <SourceFiles>
{files}
    </SourceFiles>
  </CoSimulation>
{_unit_definitions(variables)}
  <LogCategories>
    <Category name="logStatusError" description="errors"/>
  </LogCategories>
  <DefaultExperiment startTime="0" stopTime="{_xml_num(stop_time)}" stepSize="{_xml_num(comm_step)}"/>
  <ModelVariables>
{chr(10).join(scalars)}
  </ModelVariables>
  <ModelStructure>
    <Outputs>
{chr(10).join(f'      <Unknown index="{i}"/>' for i in outs)}
    </Outputs>
    <InitialUnknowns>
{chr(10).join(f'      <Unknown index="{i}"/>' for i in outs)}
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
"""


# --------------------------------------------------------------------------- C
def fmi_headers_dir() -> Path:
    """The folder holding ``fmi2Functions.h`` and ``fmi3Functions.h`` (shipped with fmpy).

    Raises
    ------
    ValueError
        If fmpy is not installed.
    """
    try:
        import fmpy
    except ImportError:
        raise ValueError("exporting an FMU needs the FMI headers that ship with fmpy: "
                         "pip install fmpy (or contirobot_casadi[fmu])") from None
    d = Path(fmpy.__file__).parent / "c-code"
    if not (d / "fmi2Functions.h").is_file():
        raise ValueError(f"fmpy {fmpy.__version__} has no FMI headers in its c-code folder")
    return d


def _c_array(name: str, ctype: str, values: Sequence[float | int]) -> str:
    vals = list(values) or [0]
    body = ", ".join(repr(float(v)) if ctype == "double" else str(int(v)) for v in vals)
    return f"static const {ctype} {name}[{len(vals)}] = {{{body}}};\n"


def _config(identifier: str, guid: str, loop: ClosedLoop, variables: Sequence[FmuVariable],
            q0: Sequence[float], s0: np.ndarray, step_size: float, z0_src: Sequence[int]
            ) -> str:
    n = identifier
    proto = ("int {f}(const casadi_real** arg, casadi_real** res, casadi_int* iw, "
             "casadi_real* w, int mem);\n"
             "int {f}_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, "
             "casadi_int* sz_w);\n")
    return (f"/* fmu_config.h: generated by contirobot_casadi for {loop.controller.kind}; "
            "do not edit. */\n"
            "#ifndef casadi_real\n#define casadi_real double\n#endif\n"
            "#ifndef casadi_int\n#define casadi_int long long int\n#endif\n"
            + proto.format(f=f"{n}_loop_step") + proto.format(f=f"{n}_loop_outputs")
            + proto.format(f=f"{n}_loop_xi0")
            + f"#define FMU_STEP {n}_loop_step\n#define FMU_STEP_WORK {n}_loop_step_work\n"
            f"#define FMU_OUTPUTS {n}_loop_outputs\n"
            f"#define FMU_OUTPUTS_WORK {n}_loop_outputs_work\n"
            f"#define FMU_XI0 {n}_loop_xi0\n#define FMU_XI0_WORK {n}_loop_xi0_work\n"
            f'#define FMU_GUID "{guid}"\n'
            f"#define FMU_NS {loop.ns}\n#define FMU_NP {loop.param_vector().size}\n"
            f"#define FMU_NQ {loop.model.nq}\n#define FMU_NX {loop.model.nx}\n"
            f"#define FMU_NU 3\n#define FMU_NVR {len(variables)}\n"
            + _c_array("fmu_P0", "double", loop.param_vector())
            + _c_array("fmu_q0", "double", np.asarray(q0, dtype=float).ravel())
            + _c_array("fmu_s0", "double", s0)
            + f"static const double fmu_h0 = {float(step_size)!r};\n"
            + _c_array("fmu_z0_src", "int", z0_src)
            + _c_array("fmu_vr_target", "int", [_TARGETS[v.target] for v in variables])
            + _c_array("fmu_vr_index", "int", [v.index for v in variables]))


def _runtime(name: str) -> str:
    return resources.files(__package__).joinpath("runtime", name).read_text()


def platform_folder() -> str:
    """The FMI 2.0 binaries folder of this machine (``linux64``, ``darwin64``, ``win64``)."""
    bits = "64" if sys.maxsize > 2 ** 32 else "32"
    system = platform.system()
    if system == "Linux":
        return "linux" + bits
    if system == "Darwin":
        return "darwin" + bits
    if system == "Windows":
        return "win" + bits
    raise ValueError(f"no FMI platform folder for {system}")


def _shared_suffix() -> str:
    return {"Darwin": ".dylib", "Windows": ".dll"}.get(platform.system(), ".so")


# --------------------------------------------------------------------------- export
def _check_out(out: str | os.PathLike) -> tuple[Path, str]:
    path = Path(out)
    if path.suffix != ".fmu":
        raise ValueError(f"--out must name a .fmu file, got {str(out)!r}")
    ident = path.stem
    if not ident.isidentifier() or not ident.isascii():
        raise ValueError(f"the FMU's file name {path.name!r} must be a C identifier before "
                         ".fmu (letters, digits, _): it is the FMU's modelIdentifier")
    return path, ident


def _write_zip(path: Path, files: dict[str, bytes]) -> None:
    """The archive written next to ``path`` and moved into place (atomic)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
            for arc, data in files.items():
                zf.writestr(arc, data)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def export_fmu(out: str | os.PathLike, experiment: str = "B", controller: str = "impedance_force",
               *, robot=None, kind: str = "cs", method: str | None = None,  # noqa: ANN001
               step_size: float | None = None, announce: bool = False) -> Path:
    """Export the closed loop of ``experiment`` with ``controller`` as an FMU.

    Parameters
    ----------
    out : path
        ``DIR/NAME.fmu``; ``NAME`` (a C identifier) is the modelIdentifier.
    experiment : {"A", "B"}
        The walls, reference, initial configuration and gains (start values).
    controller : str
        ``compliance``, ``impedance``, ``impedance_force``, ``admittance`` or
        ``position``.
    robot : RobotParams, optional
        Default: the paper's two-section robot.
    kind : {"cs", "me"}
        FMI 2.0 co-simulation (the compiled fixed-step loop) or FMI 3.0
        model exchange (CasADi's DaeBuilder export).
    method : str, optional
        The co-simulation integrator (default: the experiment's).
    step_size : float, optional
        Start value of the ``step_size`` parameter [s] (default: the
        experiment's ``dt``).
    announce : bool
        Say on stderr before a compile runs.

    Returns
    -------
    Path
        The written FMU (written atomically).

    Notes
    -----
    Builds are cached (the compile cache) by what the FMU contains: a second
    export of the same loop under the same name takes seconds.  CasADi's
    ``export_fmu`` writes into the working directory, so ``kind="me"``
    changes it to a temporary folder for the export (under a lock): do not
    rely on the working directory in other threads meanwhile.
    """
    from .experiments import setup
    from .model import build_model

    if kind not in KINDS:
        raise ValueError(f"unknown FMU kind {kind!r}; choose one of {', '.join(KINDS)}")
    if kind == "me" and (method is not None or step_size is not None):
        raise ValueError("the integrator and step_size belong to the co-simulation FMU; "
                         "a model-exchange FMU is integrated by its host")
    path, ident = _check_out(out)
    overrides: dict = {} if robot is None else {"model": build_model(robot)}
    if method is not None:
        overrides["method"] = method
    exp, loop, options, _ = setup(experiment, controller, **overrides)
    if kind == "me":
        return _export_me(path, ident, exp, loop, announce)
    h = options.dt if step_size is None else step_size
    if isinstance(h, bool) or not (isinstance(h, (int, float)) and np.isfinite(h) and h > 0):
        raise ValueError(f"step_size must be > 0, got {h!r}")
    s0 = loop.initial_state(exp.q0)
    variables = fmu_variables(loop, exp.q0, h)
    z0_src = _initial_state_sources(loop)
    fns = {"loop_step": disturbed_step(loop, options.method, options.newton_iters),
           "loop_outputs": paper_outputs(loop), "loop_xi0": initial_xi(loop)}
    title = (f"FMU {ident}: {loop.controller.kind} on experiment {exp.name}, "
             f"{options.method}")
    code = codegen.generate(fns, ident, title)
    # The GUID names exactly this model: the generated code and the variable table.
    digest = hashlib.sha256(code.digest.encode() + repr(variables).encode()
                            + repr(z0_src).encode()).hexdigest()
    guid = "{" + str(uuid.UUID(digest[:32])) + "}"
    wrapper = _runtime("fmi2_cs.c").replace(
        '#include "fmu_config.h"\n',
        _config(ident, guid, loop, variables, exp.q0, s0, h, z0_src), 1)
    if wrapper.count("FMU_GUID \"") != 1:
        raise RuntimeError("runtime/fmi2_cs.c no longer includes fmu_config.h")
    sources = dict(code.sources) | {"fmi2_cs.c": wrapper}
    code = dataclasses.replace(code, sources=sources,
                               digest=hashlib.sha256((code.digest + wrapper).encode()).hexdigest())
    cc = codegen.find_compiler()
    cflags = codegen.default_cflags(cc) + (f"-I{fmi_headers_dir()}",)
    build_dir = codegen.default_cache_dir() / f"fmu_{ident}-{code.digest[:16]}"
    if announce:
        from .simulation import build_announced

        res = build_announced(code, build_dir, f"the FMU {ident} ({loop.controller.kind}/"
                              f"{exp.name})", cflags=cflags)
    else:
        res = codegen.build(code, build_dir, cflags=cflags)
    desc = (f"{loop.controller.kind} force control of a {loop.model.n_sections}-section "
            f"continuum robot on experiment {exp.name} ({exp.description}); "
            f"{options.method} with {options.newton_iters} Newton iteration(s), step_size "
            "sub-steps per communication step")
    xml = model_description_cs(variables, ident, guid,
                               f"contirobot {loop.controller.kind}/{exp.name}", desc,
                               sorted(sources), exp.duration, options.log_dt)
    files = {"modelDescription.xml": xml.encode(),
             f"binaries/{platform_folder()}/{ident}{_shared_suffix()}": res.library.read_bytes()}
    files |= {f"sources/{f}": sources[f].encode() for f in sorted(sources)}
    _write_zip(path, files)
    return path


def _me_variables(loop: ClosedLoop, q0: Sequence[float]) -> list[FmuVariable]:
    """The model-exchange FMU's parameters, inputs and outputs.

    The states ``s = [xi; xid; z]`` replace the co-simulation FMU's ``q0_i``
    parameters: CasADi's export ignores initial equations (CasADi 3.8), so the
    initial state is the states' start values (in ``xi``).
    """
    return [v for v in fmu_variables(loop, q0, None) if v.target not in ("s", "q0")]


def _me_builder(ident: str, exp, loop: ClosedLoop) -> ca.DaeBuilder:  # noqa: ANN001
    """The closed loop with the tip disturbance as a CasADi DaeBuilder (FMI 3.0 variables).

    The states are the loop's ``s``: ``xi_i``, ``xid_i`` (the regular
    coordinates and their rates) and ``z_i``, ``initial="exact"`` at the
    experiment's initial state: set their start values to start elsewhere
    (``xi_from_q`` converts a configuration; a controller state that starts
    from a gain, admittance's ``z_2 = force``, does not follow a changed
    gain).  The outputs ``q_i`` and ``tau_i`` are the paper's, as the
    co-simulation FMU's.
    """
    model = loop.model
    nq, nx = model.nq, model.nx
    variables = _me_variables(loop, exp.q0)
    dae = ca.DaeBuilder(ident)
    t = dae.add("time", "independent")
    p_syms: list = [None] * loop.param_vector().size
    u_syms: list = [None] * 3
    for v in variables:
        if v.causality == "parameter":
            sym = dae.add(v.name, "parameter", v.variability,
                          {"start": v.start, "description": v.description, "unit": v.unit})
            p_syms[v.index] = sym
        elif v.causality == "input":
            u_syms[v.index] = dae.add(v.name, "input", {"start": 0.0, "unit": v.unit,
                                                        "description": v.description})
    s0 = loop.initial_state(exp.q0)
    nz = loop.controller.n_states
    names = [f"xi_{i + 1}" for i in range(nq)] + [f"xid_{i + 1}" for i in range(nq)] + \
        [f"z_{i + 1}" for i in range(nz)]
    units = ["rad"] * nq + ["rad/s"] * nq + [""] * nz
    s_syms = []
    for i, (name, unit) in enumerate(zip(names, units)):
        desc = (f"regular coordinate xi[{i + 1}] = theta (cos Phi, sin Phi) per section"
                if i < nq else f"rate xid[{i + 1 - nq}]" if i < 2 * nq else
                f"controller state z[{i + 1 - 2 * nq}]")
        s_syms.append(dae.add(name, "local", {"start": float(s0[i]), "initial": "exact",
                                              "unit": unit, "description": desc}))
    s, prm, u = ca.vertcat(*s_syms), ca.vertcat(*p_syms), ca.vertcat(*u_syms)
    sdot = disturbed_rhs(loop)(t, s, u, prm)
    for i in range(len(names)):
        dae.eq(dae.der(s_syms[i]), sdot[i])
    x, _, f_ext, tau, q = paper_outputs(loop)(t, s, prm)
    y_all = ca.vertcat(x, ca.MX(nx, 1), f_ext, tau, q)
    for v in variables:
        if v.causality == "output":
            dae.eq(dae.add(v.name, "output", {"description": v.description, "unit": v.unit}),
                   y_all[v.index])
    return dae


def _patch_me_description(xml: str, variables: Sequence[FmuVariable], units: Sequence[str]
                          ) -> str:
    """Repair what CasADi's FMI 3.0 export gets wrong (CasADi 3.8), checked by fmpy's validation.

    - its internal ``__assign__der(x)__`` variables are not legal names under
      the ``structured`` convention it declares: declare ``flat``;
    - it writes ``unit`` attributes without ``<UnitDefinitions>``: add them;
    - it rounds start values to 6 digits (the C code has them exact): write
      ours at full precision;
    - it lists outputs with ``initial="exact"`` (states made outputs) among
      the InitialUnknowns: drop those.
    """
    if 'fmiVersion="3.0"' not in xml or "<ModelExchange" not in xml:
        raise RuntimeError("CasADi's export did not write an FMI 3.0 model-exchange description")
    xml = xml.replace('variableNamingConvention="structured"', 'variableNamingConvention="flat"', 1)
    start = {v.name: v.start for v in variables if v.start is not None}

    def fix_start(m: re.Match) -> str:
        tag = m.group(0)
        name = re.search(r'\sname="([^"]*)"', tag)
        if name and name.group(1) in start:
            tag = re.sub(r'\sstart="[^"]*"', f' start="{_xml_num(start[name.group(1)])}"', tag)
        return tag

    xml = re.sub(r"<Float64\s[^>]*>", fix_start, xml)
    exact = set()
    for m in re.finditer(r"<Float64\s[^>]*>", xml):
        tag = m.group(0)
        if 'initial="exact"' in tag:
            exact.add(re.search(r'valueReference="(\d+)"', tag).group(1))
    xml = re.sub(r'\s*<InitialUnknown [^>]*valueReference="(\d+)"[^>]*/>',
                 lambda m: "" if m.group(1) in exact else m.group(0), xml)
    defs = _unit_definitions([FmuVariable("", "", "", "", 0, None, u, "") for u in units])
    me_end = xml.index(">", xml.index("<ModelExchange")) + 1
    return xml[:me_end] + "\n" + defs.replace("  <", "    <", 1) + xml[me_end:]


#: DaeBuilder.export_fmu writes into the working directory: one export at a time.
_ME_LOCK = threading.Lock()


def _export_me(path: Path, ident: str, exp, loop: ClosedLoop,  # noqa: ANN001
               announce: bool) -> Path:
    """The FMI 3.0 model-exchange FMU through CasADi's DaeBuilder (see module docstring)."""
    dae = _me_builder(ident, exp, loop)
    variables = _me_variables(loop, exp.q0)
    units = sorted({v.unit for v in variables if v.unit} | {"rad", "rad/s"})
    with _ME_LOCK, tempfile.TemporaryDirectory(prefix="contirobot_me_") as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)
        try:
            files = dae.export_fmu({"no_warning": True, "with_serialization": False})
            digest = hashlib.sha256(ca.__version__.encode())
            for local in sorted(files):
                if local.endswith((".c", ".h")):
                    digest.update(local.encode())
                    digest.update(Path(local).read_bytes())
            cache = codegen.default_cache_dir() / f"fmu_me_{ident}-{digest.hexdigest()[:16]}"
            packed = cache / f"{ident}.fmu"
            if not packed.is_file():
                if announce:
                    sys.stderr.write(f"compiling the FMU {ident} ({loop.controller.kind}/"
                                     f"{exp.name}, model exchange; once; cached in {cache})\n")
                    sys.stderr.flush()
                files = dae.compile_fmu(files, {"include_dirs": [str(fmi_headers_dir())]})
                content = {}
                for local, arc in files.items():
                    data = Path(local).read_bytes()
                    if local == "modelDescription.xml":
                        data = _patch_me_description(data.decode(), variables, units).encode()
                    content[arc[2:] if arc.startswith("./") else arc] = data
                _write_zip(packed, content)
        finally:
            os.chdir(cwd)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    shutil.copyfile(packed, tmp_out)
    os.replace(tmp_out, path)
    return path


# --------------------------------------------------------------------------- CLI
def cmd_export_fmu(args: argparse.Namespace) -> int:
    # the command line's --cache and --robot, as its other commands have them
    from .cli import _load_robot, _use_cache

    _use_cache(args)
    path = export_fmu(args.out, args.experiment, args.controller, robot=_load_robot(args),
                      kind=args.kind,
                      method=args.integrator, step_size=args.step_size, announce=True)
    print(f"wrote {path} (FMI {'2.0 co-simulation' if args.kind == 'cs' else '3.0 model exchange'})")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``contirobot export-fmu`` to the command line's subparsers."""
    p = sub.add_parser(
        "export-fmu", help="export a closed loop as an FMU for Simulink, Dymola, OpenModelica",
        description="Write an FMU of one experiment's closed loop: --kind cs (default) an FMI "
        "2.0 co-simulation FMU that steps the compiled fixed-step loop itself (no solver "
        "needed in the host), --kind me an FMI 3.0 model-exchange FMU through CasADi's "
        "DaeBuilder (the host integrates it). Tunable parameters: the gains (Kd_1 ...) and "
        "the wall (wall_stiffness, wall_position); inputs f_dist_x/y/z [N], a force on the "
        "tip; outputs tip_x/y/z [m], force_x/y/z [N], q_i [rad], tau_i [N m].")
    p.add_argument("--experiment", "-e", choices=["A", "B"], default="B")
    p.add_argument("--controller", "-c", default="impedance_force",
                   help="compliance, impedance, impedance_force, admittance or position "
                   "(default: %(default)s)")
    p.add_argument("--robot", help="a robot description file (.toml) or a shipped robot's "
                   "name (default: the paper's two-section robot)")
    p.add_argument("--kind", choices=KINDS, default="cs",
                   help="cs: FMI 2.0 co-simulation (default); me: FMI 3.0 model exchange")
    p.add_argument("--integrator", choices=["sdirk2_id", "sdirk3_id", "sdirk3", "rk4", "euler"],
                   help="co-simulation: the loop's integrator (default: the experiment's)")
    p.add_argument("--step-size", dest="step_size", type=float,
                   help="co-simulation: start value of step_size [s], the largest "
                   "integrator step (default: the experiment's dt)")
    p.add_argument("--out", type=Path, required=True, help="DIR/NAME.fmu")
    from .cli import _add_cache_option  # add_parser is called by cli.make_parser

    _add_cache_option(p)
    p.set_defaults(func=cmd_export_fmu)


__all__ = ["FmuVariable", "KINDS", "add_parser", "disturbed_rhs", "disturbed_step",
           "export_fmu", "fmi_headers_dir", "fmu_variables", "initial_xi",
           "model_description_cs", "paper_outputs", "platform_folder"]
