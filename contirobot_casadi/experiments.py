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
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Mapping


from .controllers import CONTROLLERS, Admittance, Compliance, Controller, Impedance, \
    ImpedanceForce, PositionControl
from .environment import Environment, Wall
from .metrics import compute_metrics
from .model import Model, build_model
from .parameters import RobotParams
from .simulation import (ClosedLoop, Reference, SimOptions, SimResult,
                         build_loop, compile_loop, simulate)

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


def experiment(name: str, model: Model | None = None) -> Experiment:
    """The paper's experiment ``"A"`` or ``"B"`` on ``model`` (default: the paper's robot)."""
    model = default_model() if model is None else model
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
            options=SimOptions(dt=5e-3, method="sdirk3", newton_iters=2, log_dt=0.05),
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
            options=SimOptions(dt=5e-4, method="sdirk3", newton_iters=2, log_dt=0.01),
            paper={"impedance_force": {"overshoot_pct": 0.0, "settling_time_s": 1.1244},
                   "admittance": {"overshoot_pct": 5.3, "settling_time_s": 7.2339}})
    raise ValueError(f"unknown experiment {name!r}; choose 'A' or 'B'")


#: The controllers each experiment compares (the paper's pairs).
PAPER_RUNS = {"A": ("compliance", "impedance"), "B": ("impedance_force", "admittance")}

_OPTION_KEYS = {f.name for f in dataclasses.fields(SimOptions)}


def _split_overrides(ctrl: Controller, overrides: Mapping[str, object]
                     ) -> tuple[Controller, dict, dict]:
    """Separate controller gains, integrator options and run settings."""
    gains, opts, run = {}, {}, {}
    fields = {f.name for f in dataclasses.fields(ctrl)}
    for k, v in overrides.items():
        if k in _OPTION_KEYS:
            opts[k] = v
        elif k in ("duration", "compiled", "progress", "build_dir", "q0"):
            run[k] = v
        elif k in fields:
            gains[k] = v
        elif k.startswith("inner.") and hasattr(ctrl, "inner"):
            gains.setdefault("inner", {})[k[len("inner."):]] = v
        elif k == "integrator":
            opts["method"] = v
        else:
            raise ValueError(f"unknown override {k!r} for {type(ctrl).__name__}: gains are "
                             f"{sorted(fields)}; options are {sorted(_OPTION_KEYS)}, "
                             "duration, q0, compiled, progress")
    if "inner" in gains and isinstance(gains["inner"], dict):
        gains["inner"] = dataclasses.replace(ctrl.inner, **gains["inner"])  # type: ignore
    return dataclasses.replace(ctrl, **gains), opts, run


def setup(name: str, controller: str | Controller, **overrides: object
          ) -> tuple[Experiment, ClosedLoop, SimOptions, dict]:
    """The experiment, its closed loop and options with overrides applied (no run)."""
    model = overrides.pop("model", None)
    exp = experiment(name, model)  # type: ignore[arg-type]
    if isinstance(controller, Controller):
        ctrl = controller
    elif controller in exp.controllers:
        ctrl = exp.controllers[controller]  # type: ignore[index]
    elif controller in CONTROLLERS:
        ctrl = CONTROLLERS[controller]()  # type: ignore[index]
    else:
        raise ValueError(f"unknown controller {controller!r}; choose one of "
                         f"{sorted(CONTROLLERS)}")
    ctrl, opts, run = _split_overrides(ctrl, overrides)
    options = dataclasses.replace(exp.options, **opts)
    loop = build_loop(default_model() if model is None else model, ctrl,
                      Environment(exp.walls), exp.reference)
    return exp, loop, options, run


_COMPILED: dict = {}


def run_experiment(name: str, controller: str | Controller, **overrides: object) -> SimResult:
    """Run the paper's experiment ``name`` with ``controller``.

    Parameters
    ----------
    name : {"A", "B"}
    controller : str or Controller
        ``"compliance"``, ``"impedance"``, ``"impedance_force"``, ``"admittance"``,
        ``"position"``, or a controller object.
    **overrides
        Controller gains (``Kp=...``, ``force=...``, ``inner.Kp=...``),
        integration options (``dt``, ``method``/``integrator``, ``newton_iters``,
        ``log_dt``, ``control_rate``) and run settings (``duration`` [s],
        ``q0`` [rad], ``compiled``, ``progress``).

    Returns
    -------
    SimResult
        With ``metrics`` (see :func:`contirobot_casadi.metrics.compute_metrics`).
    """
    exp, loop, options, run = setup(name, controller, **overrides)
    duration = float(run.get("duration", exp.duration))  # type: ignore[arg-type]
    q0 = run.get("q0", exp.q0)
    compiled = bool(run.get("compiled", True))
    key = (loop.structure_digest(), options, compiled)
    cl = _COMPILED.get(key)
    if cl is None:  # the same loop structure and options are compiled once per process
        label = f"{loop.controller.kind}/{exp.name}" if run.get("progress") else False
        cl = compile_loop(loop, options, compiled=compiled,  # type: ignore[arg-type]
                          build_dir=run.get("build_dir"), announce=label)
        _COMPILED[key] = cl
    else:
        cl = dataclasses.replace(cl, loop=loop)
    s0 = loop.initial_state(q0)  # type: ignore[arg-type]
    res = simulate(cl, duration, s0, progress=run.get("progress", False))  # type: ignore[arg-type]
    res.metrics = compute_metrics(res, exp)
    res.meta.update({"experiment": exp.name,
                     "gains": {k: v.tolist() for k, v in
                               loop.controller.gains(loop.model.nx).items()}})
    return res
