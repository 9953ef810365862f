"""The paper's two experiments, runnable with any controller and overrides.

>>> from contirobot_casadi.experiments import run_experiment
>>> res = run_experiment("B", "admittance", duration=2.0)      # doctest: +SKIP
>>> res.metrics["final_force_N"]                               # doctest: +SKIP

``A``  compliant behaviour: the robot follows a path into two walls that move at
       t = 50 s; compliance vs impedance, t in [0, 100] s.
``B``  force tracking: press the tip against a wall at x = 0.0301 m with 0.5 N;
       explicit impedance force control vs admittance, t in [0, 20] s.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Mapping

import numpy as np

from .allocation import TensionAllocation
from .controllers import CONTROLLERS, Admittance, Compliance, Controller, Impedance, \
    ImpedanceForce, PositionControl
from .environment import Environment, Wall
from .integrators import REUSABLE
from .loop import controller_gains, memoised, value_key
from .metrics import compute_metrics
from .model import Model, build_model
from .parameters import RobotParams, param_names
from .simulation import (RATE_BOUND, ClosedLoop, Reference, SimOptions, SimResult,
                         _check_bound, _check_outputs, build_loop, compile_loop, simulate)

_D = math.radians


@dataclass(frozen=True)
class Experiment:
    """One of the paper's scenarios.

    Attributes
    ----------
    name : str
    description : str
    duration : float
        [s]
    q0 : tuple
        Initial configuration [rad] (at rest).
    reference : Reference
    walls : tuple of Wall
    controllers : Mapping[str, Controller]
        The paper's controllers with the paper's gains.
    force_component : int
        The component whose force the metrics follow.
    force_target : float or None
        Desired force [N] (B), or None (A).
    phases : tuple of float
        Times [s] splitting the run into phases for the path-error metric.
    options : SimOptions
        Default integration settings (they reproduce a CVODES 1e-10 run within
        1e-4 m and 1e-3 N: tests/test_experiments.py).
    paper : Mapping
        The figures the paper reports, for comparison.
    """

    name: str
    description: str
    duration: float
    q0: tuple[float, ...]
    reference: Reference
    walls: tuple[Wall, ...]
    controllers: Mapping[str, Controller]
    force_component: int
    force_target: float | None
    phases: tuple[float, ...] = ()
    options: SimOptions = SimOptions()
    paper: Mapping[str, Mapping[str, float]] = field(default_factory=dict)


@lru_cache(maxsize=None)
def default_model() -> Model:
    """The default two-section robot's symbolic model (built once per process)."""
    return build_model(RobotParams.paper())


#: Experiments by (name, id of the model's functions, its p): what :func:`_experiment`
#: reads of a model; the functions are the entry's owner (:func:`loop.memoised`).
_EXPERIMENTS: dict = {}


def experiment(name: str, model: Model | None = None) -> Experiment:
    """The paper's experiment ``"A"`` or ``"B"`` on ``model`` (default: the paper's robot).

    Memoised (experiment A evaluates the model's kinematics): each call returns a new
    :class:`Experiment` with its own ``controllers`` and ``paper`` dicts; the rest of it is
    frozen dataclasses and tuples, shared.
    """
    model = default_model() if model is None else model
    if type(name) is not str or not isinstance(model, Model):
        return _experiment(name, model)
    fns = model.functions
    key = (name, id(fns), model.n_sections, model.p.tobytes())
    return _own_dicts(memoised(_EXPERIMENTS, key, lambda: _experiment(name, model), owner=fns))


def _own_dicts(exp: Experiment) -> Experiment:
    """``exp`` with its own ``controllers`` and ``paper`` dicts (a memo's entry is shared;
    the rest of it is frozen dataclasses and tuples)."""
    return dataclasses.replace(exp, controllers=dict(exp.controllers),
                               paper={k: dict(v) for k, v in exp.paper.items()})


def _experiment(name: str, model: Model) -> Experiment:
    """Build experiment ``name`` on ``model`` (:func:`experiment`, without the memo)."""
    if model.n_sections != 2:
        raise ValueError(f"the paper's experiments are defined for two sections, the model "
                         f"has {model.n_sections}")
    if name == "A":
        # docs/MODEL.md, correction 4: phi_1 = 45 deg, theta_2 = 40 deg for both path and walls;
        # correction 5: the walls are computed from the angles.
        x1 = model.fk([_D(23), _D(45), _D(40), _D(23)])
        x2 = model.fk([_D(72), _D(45), _D(40), _D(72)])
        walls = tuple(Wall(component=c, positions=(float(x1[c]), float(x2[c])),
                           switch_times=(50.0,), stiffness=1e4) for c in (0, 3))
        return Experiment(
            name="A", description="compliant behaviour: path into walls that move at 50 s",
            duration=100.0, q0=(_D(1), 0.0, _D(2), 0.0),
            reference=Reference(q_start=(0.0, _D(45), _D(40), 0.0),
                                q_rate=(_D(90) / 100, 0.0, 0.0, _D(90) / 100)),
            walls=walls,
            controllers={"compliance": Compliance(Kp=40.0, Kv=100.0),
                         "impedance": Impedance(Kd=50.0, Dd=150.0, Md=10.0),
                         "position": PositionControl()},
            force_component=3, force_target=None, phases=(50.0,),
            # The two-stage L-stable SDIRK2 on the inverse-dynamics residual, one Newton
            # iteration per stage, its Newton matrix kept over 8 steps (and refreshed at
            # contacts): the four paper runs within a quarter of the accuracy limits
            # (1e-4 m, 1e-3 N) at two residuals a step where SDIRK3 takes three, 1.4x
            # faster than sdirk3_id (BENCHMARKS.md, "Where the step's time goes").
            options=SimOptions(dt=5e-3, method="sdirk2_id", newton_iters=1, newton_reuse=8,
                               log_dt=0.05),
            paper={"compliance": {"note": "lower force, no spike; smaller error before 50 s"},
                   "impedance": {"note": "force spike; smaller error after 50 s"}})
    if name == "B":
        kd = (0.2, 0.2, 0.2, 100.0, 0.2, 0.2)
        return Experiment(
            name="B", description="force tracking: 0.5 N on a wall at x = 0.0301 m",
            duration=20.0, q0=(_D(1), 0.0, _D(2), 0.0),
            reference=Reference(q_start=(_D(20), 0.0, _D(40), 0.0)),
            walls=(Wall(component=3, positions=(0.0301,), stiffness=1e4),),
            controllers={"impedance_force": ImpedanceForce(Kd=kd, Dd=50.0, Md=0.1, force=0.5,
                                                           component=3),
                         "admittance": Admittance(k_ap=0.9, k_ai=0.2, k_ad=1e-5, force=0.5,
                                                  component=3,
                                                  inner=Compliance(Kp=1.0, Kv=8.0)),
                         "position": PositionControl()},
            force_component=3, force_target=0.5,
            options=SimOptions(dt=5e-4, method="sdirk2_id", newton_iters=1, newton_reuse=8,
                               log_dt=0.01),
            paper={"impedance_force": {"overshoot_pct": 0.0, "settling_time_s": 1.1244},
                   "admittance": {"overshoot_pct": 5.3, "settling_time_s": 7.2339}})
    raise ValueError(f"unknown experiment {name!r}; choose 'A' or 'B'")


#: The controllers each experiment compares (the paper's pairs).
PAPER_RUNS = {"A": ("compliance", "impedance"), "B": ("impedance_force", "admittance")}

_OPTION_KEYS = {f.name for f in dataclasses.fields(SimOptions)}
#: Settings of a run that are neither gains nor integrator options.
RUN_SETTINGS = ("duration", "q0", "compiled", "progress", "build_dir", "rate_bound",
                "outputs")
#: Tension bounds of tendon actuation [N]: fields of the run's TensionAllocation.
TENSION_KEYS = ("f_min", "f_max")
#: What ``wall.<field>`` and ``walls[i].<field>`` may set.
WALL_FIELDS = ("stiffness", "position", "positions")
_WALL = re.compile(r"^(wall|walls\[(\d+)\])\.(\w+)$")


def _names_help(ctrl: Controller) -> str:
    fields = sorted(f.name for f in dataclasses.fields(ctrl))
    inner = getattr(ctrl, "inner", None)
    inner_txt = "" if inner is None else \
        f", inner.<{'|'.join(sorted(f.name for f in dataclasses.fields(inner)))}>"
    return (f"gains of {type(ctrl).__name__} are {fields}{inner_txt}; options are "
            f"{sorted(_OPTION_KEYS)} (tension bounds: {list(TENSION_KEYS)}); run settings "
            f"are {list(RUN_SETTINGS)}; walls: "
            f"wall.<{'|'.join(WALL_FIELDS)}> or walls[i].<...>; robot: robot=RobotParams "
            "or sections[i].<field>, gravity[k]")


@lru_cache(maxsize=None)
def _param_names(n_sections: int) -> frozenset[str]:
    """The robot parameter names of ``n_sections`` sections, as overrides name them."""
    return frozenset(param_names(n_sections))


def _split_overrides(ctrl: Controller, overrides: Mapping[str, object], n_sections: int = 2
                     ) -> tuple[Controller, dict, dict, dict, dict]:
    """Sort overrides into gains, integrator options, run settings, wall and robot fields.

    Returns ``(controller, options, run, walls, robot)``: the controller with its
    gains replaced (and validated), keyword arguments of :class:`SimOptions`, run
    settings, ``{(index or None, field): value}`` for the walls, and
    ``{"sections[i].field" or "gravity[k]": value}`` (plus ``"robot"``) for the
    robot parameter vector ``p``.
    """
    gains: dict = {}
    opts, run, walls, robot = {}, {}, {}, {}
    fields = {f.name for f in dataclasses.fields(ctrl)}
    p_names = _param_names(n_sections)
    inner = getattr(ctrl, "inner", None)
    for k, v in overrides.items():
        if not isinstance(k, str):
            raise ValueError(f"override names must be strings, got {k!r}")
        wall = _WALL.match(k)
        if k in _OPTION_KEYS or k in TENSION_KEYS:
            opts[k] = v
        elif k == "integrator":
            opts["method"] = v
        elif k in RUN_SETTINGS:
            run[k] = v
        elif k in fields:
            gains[k] = v
        elif k.startswith("inner."):
            sub = k[len("inner."):]
            if inner is None:
                raise ValueError(f"override {k!r}: {type(ctrl).__name__} has no inner "
                                 "controller")
            if sub in _OPTION_KEYS or sub in RUN_SETTINGS or sub == "integrator":
                raise ValueError(f"override {k!r}: {sub!r} is a setting of the run, not a "
                                 f"gain of the inner controller; give {sub}=... instead")
            inner_fields = sorted(f.name for f in dataclasses.fields(inner))
            if sub not in inner_fields:
                raise ValueError(f"override {k!r}: the inner {type(inner).__name__} has no "
                                 f"gain {sub!r}; its gains are {inner_fields}")
            gains.setdefault("inner", {})[sub] = v
        elif wall is not None:
            index = None if wall.group(2) is None else int(wall.group(2))
            if wall.group(3) not in WALL_FIELDS:
                raise ValueError(f"override {k!r}: a wall has no field {wall.group(3)!r}; "
                                 f"choose one of {list(WALL_FIELDS)}")
            walls[(index, wall.group(3))] = v
        elif k in p_names or k == "robot":
            robot[k] = v
        elif re.match(r"^sections\[\d+\]\.n_disks$", k):
            raise ValueError(f"override {k!r}: the number of disks is structure, not a "
                             "runtime parameter; build a model for that robot "
                             "(model=build_model(robot))")
        else:
            raise ValueError(f"unknown override {k!r}: {_names_help(ctrl)}")
    if isinstance(gains.get("inner"), dict):
        try:
            gains["inner"] = dataclasses.replace(inner, **gains["inner"])  # type: ignore
        except (TypeError, ValueError) as exc:
            raise ValueError(f"inner gains {gains['inner']}: {exc}") from None
    elif "inner" in gains and not isinstance(gains["inner"], Controller):
        raise ValueError(f"override 'inner' must be a Controller (e.g. Compliance(Kp=1, "
                         f"Kv=8)), got {gains['inner']!r}; for one gain give inner.<name>=")
    try:
        # (no gains given: an immutable controller is its own copy)
        new = ctrl if not gains and value_key(ctrl) is not None else \
            dataclasses.replace(ctrl, **gains)
        controller_gains(new, 3 * n_sections)  # validate every gain now, naming it
    except (TypeError, ValueError) as exc:
        raise ValueError(f"overrides {sorted(gains)} of {type(ctrl).__name__}: {exc}") from None
    return new, opts, run, walls, robot


def _replace_walls(exp_name: str, walls: tuple[Wall, ...], changes: Mapping) -> tuple[Wall, ...]:
    """The experiment's walls with ``wall.*`` / ``walls[i].*`` overrides applied."""
    out = list(walls)
    for (index, name), value in changes.items():
        if index is not None and not 0 <= index < len(out):
            raise ValueError(f"override walls[{index}].{name}: experiment {exp_name} has "
                             f"{len(out)} wall(s), walls[0..{len(out) - 1}]")
        if index is None and name != "stiffness" and len(out) != 1:
            raise ValueError(f"override wall.{name}: experiment {exp_name} has {len(out)} "
                             f"walls (components {[w.component for w in out]}); give "
                             f"walls[i].{name} for one of them")
        targets = range(len(out)) if index is None else [index]
        for i in targets:
            w = out[i]
            if name == "position":
                if len(w.positions) != 1:
                    raise ValueError(f"override wall.position: the wall on component "
                                     f"{w.component} has {len(w.positions)} positions (it "
                                     "moves); give wall.positions=(...) instead")
                if np.ndim(value) != 0:
                    raise ValueError(f"override wall.position must be one number [m], got "
                                     f"{value!r}; several positions are wall.positions")
                kw = {"positions": (value,)}
            elif name == "positions":
                pos = tuple(value) if np.ndim(value) else (value,)  # type: ignore[arg-type]
                if len(pos) != len(w.positions):
                    raise ValueError(f"override {'wall' if index is None else f'walls[{i}]'}"
                                     f".positions: the wall on component {w.component} has "
                                     f"{len(w.positions)} position(s) (switching at "
                                     f"{list(w.switch_times)} s), got {len(pos)}")
                kw = {"positions": pos}
            else:
                kw = {name: value}
            out[i] = dataclasses.replace(w, **kw)
    return tuple(out)


def _robot_with(base: RobotParams, changes: Mapping[str, object]) -> RobotParams:
    """``base`` (or ``changes["robot"]``) with ``sections[i].<field>`` and ``gravity[k]`` set."""
    robot = changes.get("robot", base)
    if not isinstance(robot, RobotParams):
        raise ValueError(f"override 'robot' must be a RobotParams, got {robot!r}")
    if robot.disks != base.disks:
        raise ValueError(f"override 'robot' has disks {robot.disks}, the model {base.disks}: "
                         "a different structure needs its own model (model=build_model(robot))")
    secs, grav = list(robot.sections), list(robot.gravity)
    for k, v in changes.items():
        if k == "robot":
            continue
        if k.startswith("gravity["):
            grav[int(k[len("gravity["):-1])] = v
            continue
        i, name = int(k[len("sections["):k.index("]")]), k[k.index("].") + 2:]
        secs[i] = dataclasses.replace(secs[i], **{name: v})  # re-validates the section
    return RobotParams(sections=tuple(secs), gravity=tuple(grav))  # type: ignore[arg-type]


#: :func:`setup`'s results by (name, value of the controller, id of the model, value of the
#: overrides), the model the entry's owner (:func:`loop.memoised`).
_SETUPS: dict = {}


def setup(name: str, controller: str | Controller, **overrides: object
          ) -> tuple[Experiment, ClosedLoop, SimOptions, dict]:
    """The experiment, its closed loop and options with overrides applied (no run).

    Returns ``(experiment, loop, options, run)``; the experiment's walls carry the
    wall overrides, and ``run["params"]`` is the runtime parameter vector ``P``
    of the loop with the wall and robot overrides in it (robot parameters are
    runtime inputs: no rebuild).

    Memoised when :func:`loop.value_key` vouches for the controller and every override
    (the model, frozen, by identity): a sweep's or benchmark's repeated set-up is then a
    lookup, where building and validating it was 5-10 % of a short adaptive run.  Each
    call gets its own experiment dicts (as :func:`experiment`), ``run`` dict and
    ``params``; the loop and the options are immutable and shared.  Bad input raises
    every time (failures are not stored).
    """
    model = overrides.get("model")
    base = default_model() if model is None else model
    ov = value_key(tuple((k, v) for k, v in overrides.items() if k != "model"))
    ctrl_key = value_key(controller)
    if type(name) is not str or not isinstance(base, Model) or ov is None or ctrl_key is None:
        return _setup(name, controller, **overrides)
    exp, loop, options, run = memoised(  # type: ignore[misc]
        _SETUPS, (name, ctrl_key, id(base), ov), lambda: _setup(name, controller, **overrides),
        owner=base)
    return _own_dicts(exp), loop, options, {**run, "params": run["params"].copy()}


def _setup(name: str, controller: str | Controller, **overrides: object
           ) -> tuple[Experiment, ClosedLoop, SimOptions, dict]:
    """:func:`setup` without the memo."""
    model = overrides.pop("model", None)
    base = default_model() if model is None else model
    if not isinstance(base, Model):
        raise ValueError(f"override 'model' must be a Model, got {base!r}")
    exp = experiment(name, base)
    if isinstance(controller, Controller):
        ctrl = controller
    elif controller in exp.controllers:
        ctrl = exp.controllers[controller]  # type: ignore[index]
    elif controller in CONTROLLERS:
        ctrl = CONTROLLERS[controller]()  # type: ignore[index]
    else:
        raise ValueError(f"unknown controller {controller!r}; choose one of "
                         f"{sorted(CONTROLLERS)}")
    ctrl, opts, run, wall_changes, robot_changes = _split_overrides(ctrl, overrides,
                                                                    base.n_sections)
    if "rate_bound" in run:  # checked now: a sweep's bad point fails before any run
        run["rate_bound"] = _check_bound("rate_bound", run["rate_bound"])
    if "outputs" in run:
        _check_outputs("run setting outputs", run["outputs"])
    bounds = {k: opts.pop(k) for k in TENSION_KEYS if k in opts}
    if bounds:
        if "allocation" in opts:
            raise ValueError(f"give the tension bounds as allocation=TensionAllocation(...) or "
                             f"as {sorted(bounds)}=..., not both")
        if opts.get("actuation", exp.options.actuation) != "tendons":
            raise ValueError(f"overrides {sorted(bounds)} are tension bounds: they need "
                             "actuation='tendons'")
        opts["allocation"] = TensionAllocation(**bounds)
    for k, v in opts.items():  # SimOptions checks values; the types are checked here
        if k in ("actuation", "allocation"):
            continue  # SimOptions names what it expects
        ok = (isinstance(v, str) if k == "method" else
              isinstance(v, (int, np.integer)) if k in ("newton_iters", "newton_reuse",
                                                        "chunk") else
              v is None or isinstance(v, (int, float, np.number)) if k in ("control_rate",
                                                                          "h_max")
              else isinstance(v, (int, float, np.number)))
        if not ok or isinstance(v, bool):
            raise ValueError(f"option {k} = {v!r}: expected "
                             + {"method": "a method name", "newton_iters": "an integer",
                                "newton_reuse": "an integer",
                                "chunk": "an integer", "control_rate": "a rate [Hz] or None",
                                "h_max": "a step [s] or None", "rtol": "a number",
                                "atol": "a number"}.get(k, "a number [s]"))
    options = override_options(exp.options, opts)
    if robot_changes:
        robot = _robot_with(base.robot, robot_changes)
        # Experiment A's walls are placed with the robot's own kinematics.
        exp = experiment(name, dataclasses.replace(base, robot=robot))
    if wall_changes:
        exp = dataclasses.replace(exp, walls=_replace_walls(exp.name, exp.walls, wall_changes))
    loop = build_loop(base, ctrl, Environment(exp.walls), exp.reference,
                      options.tension_allocation)
    params = loop.param_vector()
    if robot_changes:
        params[:base.np] = robot.to_vector()
    run["params"] = params
    return exp, loop, options, run


_COMPILED: dict = {}

#: Structure digests by (id of the model, value of controller, environment and allocation),
#: the model the entry's owner (:func:`loop.memoised`).
_DIGESTS: dict = {}


def _structure_digest(loop: ClosedLoop) -> str:
    """``loop.structure_digest()``, memoised by what it depends on (a sha256 and the gains)."""
    parts = value_key((loop.controller, loop.environment, loop.allocation))
    if parts is None:
        return loop.structure_digest()
    return memoised(_DIGESTS, (id(loop.model), parts), loop.structure_digest,
                    owner=loop.model)


def override_options(base: SimOptions, opts: Mapping[str, object]) -> SimOptions:
    """``base`` (an experiment's options) with the fields in ``opts`` replaced.

    The experiment's ``newton_reuse`` goes with its own method and continuous control:
    given another method without a Newton matrix (rk4, esdirk3) or a ``control_rate``
    and no ``newton_reuse``, the run takes 1.  Under sampled-data control one Newton
    iteration with a kept matrix misses fast dynamics: B admittance at 1 kHz and dt =
    1e-4 s diverges at 0.02 s with a fresh matrix (as at dt = 1e-5 s); with
    newton_reuse = 4 or 8 it stays below the state bound and is reported by the rate
    bound only (BENCHMARKS.md, third pass).  Asked for, it is used.
    """
    opts = dict(opts)
    if "newton_reuse" not in opts and (
            opts.get("method", base.method) not in REUSABLE
            or opts.get("control_rate", base.control_rate) is not None):
        opts["newton_reuse"] = 1
    return dataclasses.replace(base, **opts)


def run_experiment(name: str, controller: str | Controller, **overrides: object) -> SimResult:
    """Run the paper's experiment ``name`` with ``controller``.

    Parameters
    ----------
    name : {"A", "B"}
    controller : str or Controller
        ``"compliance"``, ``"impedance"``, ``"impedance_force"``, ``"admittance"``,
        ``"position"``, or a controller object.
    **overrides
        Controller gains (``Kp=...``, ``force=...``, ``inner.Kp=...``, ``inner=Compliance()``),
        integration options (``dt``, ``method``/``integrator``, ``newton_iters``, ``newton_reuse``,
        ``log_dt``, ``control_rate``, and for ``integrator="esdirk3"`` ``rtol``, ``atol``,
        ``h_max``; ``actuation="tendons"`` with the tension bounds
        ``f_min``, ``f_max`` [N], one number or one per tendon, or
        ``allocation=TensionAllocation(...)``), run settings (``duration`` [s],
        ``q0`` [rad], ``compiled``, ``progress``, ``rate_bound`` [rad/s]: :func:`simulate`'s
        divergence bound on the bending rates, ``outputs``: ``"all"`` (default) or
        ``"task"``, :func:`simulate`'s, the torque not logged: every metric but the
        tension ones in a fraction of the time), walls (``wall.stiffness`` [N/m]
        sets every wall's; ``wall.position`` [m] or ``wall.positions`` for an
        experiment with one wall; ``walls[i].<field>`` for wall ``i``), and the
        robot's runtime parameters (``sections[i].<field>``, ``gravity[k]``, or a
        whole ``robot=RobotParams`` of the same structure), which enter the
        parameter vector ``p``: none of them needs a rebuild.  ``model=`` runs on
        another model.  Anything else is a ``ValueError`` naming it.

    Returns
    -------
    SimResult
        With ``metrics`` (see :func:`contirobot_casadi.metrics.compute_metrics`).
    """
    exp, loop, options, run = setup(name, controller, **overrides)
    duration = float(run.get("duration", exp.duration))  # type: ignore[arg-type]
    q0 = run.get("q0", exp.q0)
    compiled = bool(run.get("compiled", True))
    key = (_structure_digest(loop), options, compiled)
    cl = _COMPILED.get(key)
    if cl is None:  # the same loop structure and options are compiled once per process
        label = f"{loop.controller.kind}/{exp.name}" if run.get("progress") else False
        cl = compile_loop(loop, options, compiled=compiled,  # type: ignore[arg-type]
                          build_dir=run.get("build_dir"), announce=label)
        _COMPILED[key] = cl
    elif cl.loop is not loop:  # (a memoised set-up hands out the same loop)
        cl = dataclasses.replace(cl, loop=loop)
    s0 = loop.initial_state(q0)  # type: ignore[arg-type]
    res = simulate(cl, duration, s0, run["params"],  # type: ignore[arg-type]
                   progress=run.get("progress", False),  # type: ignore[arg-type]
                   rate_bound=run.get("rate_bound", RATE_BOUND),  # type: ignore[arg-type]
                   outputs=run.get("outputs", "all"))  # type: ignore[arg-type]
    res.metrics = compute_metrics(res, exp)
    res.meta.update({"experiment": exp.name,
                     "gains": {k: v.tolist() for k, v in
                               controller_gains(loop.controller, loop.model.nx).items()}})
    return res
