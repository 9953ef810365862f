"""The ``contirobot`` command line.

``contirobot paper``        run the paper's two experiments with all four controllers
``contirobot simulate``     run one experiment and controller with overrides
``contirobot build``        generate and compile the model's C library
``contirobot statics``      the static equilibrium under tendon tensions and a tip wrench
``contirobot controllers``  every controller with its gains, defaults, units and meaning
``contirobot cache``        where the compile cache is, its size; ``--clear`` empties it

Every error is one line ``contirobot: error: ...`` on stderr naming the input,
exit status 2; a diverged simulation exits 3 (and ``--out`` keeps the partial
result), Ctrl-C exits 130.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import math
import os
import re
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Sequence

from . import __version__, codegen, experiments, fmu, study, sweep
from .integrators import METHODS, REUSABLE
from .controllers import CONTROLLERS, Controller
from .model import DEFAULT_N_QUAD
from .parameters import RobotParams
from .simulation import MAX_STEPS, SimOptions, SimulationDiverged  # MAX_STEPS: simulate()'s bound

#: Most sections ``contirobot build`` accepts.  The generated C grows as n^1.7
#: (1.2 MB at 2 sections, 12 MB at 8, 26 MB at 12) and the compile faster: 8
#: sections compile in 36 s (BENCHMARKS.md); at 12 the Coriolis matrix alone
#: kept one compiler process busy for over a minute at over 3 GB of memory.
#: 10 keeps a build within minutes and a few GB.
MAX_SECTIONS = 10
#: Most Gauss-Legendre points per section ``contirobot build`` accepts (the
#: default converges to 1e-9; more only makes the code larger).
MAX_N_QUAD = 32

#: Exit status of a diverged simulation and of an interrupted command.
EXIT_DIVERGED = 3
EXIT_INTERRUPTED = 130

# ----------------------------------------------------------------------- helpers
def _experiment_default(option: str) -> str:
    """The experiments' default of a SimOptions field, as the help text quotes it."""
    vals = {name: getattr(experiments.experiment(name).options, option) for name in ("A", "B")}
    if len(set(vals.values())) == 1:
        return str(vals["A"])
    return ", ".join(f"{k} {v}" for k, v in vals.items())


#: SimOptions fields and the flags that set them (error messages name the flag).
_OPTION_FLAGS = {"dt": "--dt", "log_dt": "--log-dt", "newton_iters": "--newton-iters",
                 "newton_reuse": "--newton-reuse",
                 "control_rate": "--control-rate", "method": "--integrator",
                 "actuation": "--actuation", "rtol": "--rtol", "atol": "--atol"}
#: Options that take a number, so that ``--dt -1e-3`` reaches our check (argparse
#: would read ``-1e-3`` as an option).
_NUMERIC_FLAGS = {"--dt", "--duration", "--log-dt", "--control-rate", "--newton-iters",
                  "--newton-reuse",
                  "--rtol", "--atol",
                  "--sections", "--n-quad", "--subdivisions",
                  "--f-min", "--f-max"}


#: Options that take comma-separated numbers (``--tip-force -1,0,0``).
_VECTOR_FLAGS = {"--tensions", "--tip-force", "--tip-moment", "--q0"}


def _numbers_as_values(argv: Sequence[str]) -> list[str]:
    """``--dt -1e-3`` -> ``--dt=-1e-3``: argparse only knows plain negative numbers."""
    out: list[str] = []
    it = iter(argv)
    for a in it:
        if a in _NUMERIC_FLAGS or a in _VECTOR_FLAGS:
            nxt = next(it, None)
            if nxt is not None and nxt.startswith("-") and all(
                    _is_number(v) for v in nxt.split(",")):
                out.append(f"{a}={nxt}")
                continue
            out.append(a)
            if nxt is not None:
                out.append(nxt)
        else:
            out.append(a)
    return out


def _tension_bound(flag: str, text: str) -> float | list[float]:
    """``--f-min 0.5`` or ``--f-max 5,5,5,inf,inf,inf``: one bound [N] or one per tendon."""
    parts = [p.strip() for p in text.split(",")]
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"{flag} {text!r}: expected a tension [N] or a comma-separated list "
                         "of one per tendon (inf for no limit)") from None
    if any(math.isnan(v) for v in vals):
        raise ValueError(f"{flag} {text!r}: a tension bound must not be NaN")
    return vals[0] if len(vals) == 1 else vals


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _flags(message: str) -> str:
    """``SimOptions.log_dt`` -> ``--log-dt`` in an option's error message."""
    return re.sub(r"SimOptions\.(\w+)( =)?", lambda m: _OPTION_FLAGS.get(m[1], m[0]), message)


def _writable_dir(path: Path, what: str = "--out") -> Path:
    """Create ``path`` if needed and check that files can be written in it (before any work)."""
    path = path.expanduser()
    if path.exists() and not path.is_dir():
        raise ValueError(f"{what} {path}: exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise ValueError(f"{what} {path}: cannot write there ({exc.strerror})") from None
    return path


def _use_cache(args: argparse.Namespace) -> None:
    """``--cache DIR``: this process compiles into (and loads from) DIR.

    DIR may be read-only when it already holds the builds a run needs, so only
    its being a folder is checked here.
    """
    if getattr(args, "cache", None) is None:
        return
    path = args.cache.expanduser()
    if path.exists() and not path.is_dir():
        raise ValueError(f"--cache {path}: exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"--cache {path}: cannot create it ({exc.strerror})") from None
    os.environ["CONTIROBOT_CACHE"] = str(path.resolve())


def _cache_dir() -> Path:
    if hasattr(codegen, "cache_dir"):
        return Path(codegen.cache_dir())
    return Path(os.path.expanduser(str(codegen.default_cache_dir())))


def _add_cache_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cache", type=Path, metavar="DIR",
                   help="compile cache folder for this run (default: $CONTIROBOT_CACHE or "
                   "the user's cache folder; 'contirobot cache' shows which)")


# ----------------------------------------------------------------------- robots
def _add_robot_option(p: argparse.ArgumentParser, default: str = "the paper's two-section "
                      "robot") -> None:
    p.add_argument("--robot", metavar="FILE",
                   help=f"a robot description file (.toml, docs/ROBOT_FILES.md) or a shipped "
                   f"robot's name: paper, rao2021, single_backbone (default: {default})")


def _load_robot(args: argparse.Namespace) -> RobotParams | None:
    """The ``--robot`` of the command, or None when it has none."""
    if getattr(args, "robot", None) is None:
        return None
    from .robot_files import load_robot

    return load_robot(args.robot)


def _model_override(args: argparse.Namespace) -> dict:
    """``{"model": build_model(robot)}`` for ``--robot``, else ``{}`` (the default model)."""
    robot = _load_robot(args)
    if robot is None:
        return {}
    from .model import build_model

    return {"model": build_model(robot)}


def _vector(flag: str, text: str | None, size: int | None = None) -> list[float] | None:
    """Comma-separated numbers of ``flag``, ``size`` of them (if given), or None."""
    if text is None:
        return None
    parts = [t.strip() for t in text.split(",")]
    vals = []
    for t in parts:
        try:
            v = float(t)
        except ValueError:
            raise ValueError(f"{flag} {text!r}: {t!r} is not a number (give comma-separated "
                             "numbers, e.g. 1,0,0)") from None
        if not math.isfinite(v):
            raise ValueError(f"{flag} {text!r}: {t!r} is not a finite number")
        vals.append(v)
    if size is not None and len(vals) != size:
        raise ValueError(f"{flag} {text!r}: expected {size} comma-separated numbers, got "
                         f"{len(vals)}")
    return vals


# ----------------------------------------------------------------------- build
def _robot(args: argparse.Namespace) -> RobotParams:
    robot = _load_robot(args)
    if robot is not None:
        if args.sections is not None:
            raise ValueError("give --robot or --sections, not both")
        return robot
    n = 2 if args.sections is None else args.sections
    return RobotParams.paper() if n == 2 else RobotParams.uniform(n)


def cmd_build(args: argparse.Namespace) -> int:
    from .embedded import library_code
    from .model import build_model
    from .simulation import build_announced

    if args.sections is not None and not 1 <= args.sections <= MAX_SECTIONS:
        raise ValueError(f"--sections {args.sections}: choose 1 to {MAX_SECTIONS} (the "
                         "symbolic model and its C grow fast with the number of sections)")
    if not 2 <= args.n_quad <= MAX_N_QUAD:
        raise ValueError(f"--n-quad {args.n_quad}: choose 2 to {MAX_N_QUAD} Gauss-Legendre "
                         f"points per section (default {DEFAULT_N_QUAD})")
    robot = _robot(args)
    if robot.n_sections > MAX_SECTIONS:
        raise ValueError(f"--robot {args.robot}: {robot.n_sections} sections; the library "
                         f"is built for 1 to {MAX_SECTIONS} (the symbolic model and its C "
                         "grow fast with the number of sections)")
    out = _writable_dir(args.out)
    t0 = time.perf_counter()
    model = build_model(robot, n_quad=args.n_quad)
    t1 = time.perf_counter()
    kind = args.controller or ("impedance_force" if model.n_sections == 2 else "none")
    code = library_code(model, args.name, None if kind == "none" else kind, args.experiment,
                        args.integrator)
    t2 = time.perf_counter()
    what = "the C library" + ("" if kind == "none" else
                              f" with the closed loop for {kind}/{args.experiment}")
    res = build_announced(code, out, what, force=args.force)
    print(f"model {model.structure_id}: symbolic {t1 - t0:.2f} s, generate {t2 - t1:.2f} s, "
          f"{'cached' if res.cached else 'compile'} {res.seconds:.2f} s")
    print(f"  header   {res.header}")
    print(f"  library  {res.library}")
    print(f"  sources  {res.out_dir / 'src'} ({len(code.sources)} files)")
    return 0


def _add_build(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("build", help="generate C for the model, the controllers and a closed "
                       "loop, and compile lib<name>.so (cached)",
                       description="Generate C for every function of the model, a discrete "
                       "controller per kind (<name>_controller_<kind>) and one closed loop "
                       "(<name>_loop_step, _loop_outputs, _loop_run: the code simulate runs "
                       "with --newton-reuse 1) "
                       "and compile a shared library: OUT/include/<name>.h, "
                       "OUT/lib/lib<name>.so, OUT/src/. Physical parameters, gains, walls and "
                       "the step size are runtime inputs; the structure (sections, disks, "
                       "quadrature, controller kind, walls, integrator) is part of the build.")
    p.add_argument("--out", type=Path, default=Path("build/contirobot"),
                   help="output folder (default: %(default)s)")
    p.add_argument("--sections", type=int,
                   help=f"number of default sections, 1 to {MAX_SECTIONS} (default: 2, the "
                   "paper's robot)")
    _add_robot_option(p, "the paper's robot; or --sections")
    p.add_argument("--n-quad", type=int, default=DEFAULT_N_QUAD,
                   help=f"Gauss-Legendre points per section, 2 to {MAX_N_QUAD} "
                   "(default: %(default)s)")
    p.add_argument("--name", default="contirobot", help="library and symbol prefix")
    p.add_argument("--controller", "-c",
                   help="the closed loop's controller: compliance, impedance, impedance_force, "
                   "admittance, position, or none for no loop (default: impedance_force for "
                   "two sections, none otherwise: the experiments need two)")
    p.add_argument("--experiment", "-e", choices=["A", "B"], default="B",
                   help="the closed loop's walls, reference and gains (default: %(default)s)")
    p.add_argument("--integrator", choices=sorted(METHODS),
                   help="the loop's integrator (default: the experiment's)")
    p.add_argument("--force", action="store_true", help="rebuild even if up to date")
    p.set_defaults(func=cmd_build)


# ----------------------------------------------------------------------- paper
def cmd_paper(args: argparse.Namespace) -> int:
    from .report import run_paper

    overrides = _model_override(args)
    out = _writable_dir(args.out)
    _use_cache(args)
    metrics = run_paper(out, progress=not args.quiet, **overrides)
    for name, runs in metrics.items():
        for ctrl, m in runs.items():
            st = m["settling_time_s"]
            print(f"  {name} {ctrl:<16} peak {m['peak_force_N']:.4f} N  final "
                  f"{m['final_force_N']:.4f} N  settling "
                  f"{'none' if st is None else f'{st:.3f} s'}  RMS path error "
                  f"{1e3 * m['rms_path_error_m']:.3f} mm")
    print(f"see {out / 'metrics.md'}")
    return 0


# ----------------------------------------------------------------------- gains
def gain_names(ctrl: Controller) -> dict[str, bool]:
    """The gains of ``ctrl`` a run may override: name -> whether it is per component.

    Task-space diagonal gains (``GAINS``) are per component (a scalar or 3n
    values); ``SCALARS`` are one number; an inner controller's gains are
    ``inner.<name>``.
    """
    names = {g: True for g in ctrl.GAINS}
    names.update({s: False for s in ctrl.SCALARS})
    inner = getattr(ctrl, "inner", None)
    if isinstance(inner, Controller):
        names.update({f"inner.{k}": v for k, v in gain_names(inner).items()})
    return names


def _parse_gain(text: str) -> tuple[str, float | list[float]]:
    if "=" not in text:
        raise ValueError(f"--gain expects NAME=VALUE, got {text!r}")
    name, value = text.split("=", 1)
    try:
        vals = [float(v) for v in value.split(",")]
    except ValueError:
        raise ValueError(f"--gain {name}: {value!r} is not a number or a comma-separated "
                         "list of numbers") from None
    return name.strip(), vals[0] if len(vals) == 1 else vals


def _gains(texts: Sequence[str], ctrl: Controller, label: str, n_task: int) -> dict:
    """``-g NAME=VALUE`` arguments checked against the gains of ``ctrl`` (task space ``n_task``)."""
    valid = gain_names(ctrl)
    out: dict = {}
    for text in texts:
        name, value = _parse_gain(text)
        if name not in valid:
            hint = ""
            if name in _OPTION_FLAGS or name in ("duration", "chunk"):
                hint = (f"; {name} is a run option, not a gain"
                        + (f" (use {_OPTION_FLAGS[name]})" if name in _OPTION_FLAGS else
                           " (use --duration)" if name == "duration" else ""))
            raise ValueError(f"--gain {name}: not a gain of {label}; its gains are "
                             f"{', '.join(valid)} ('contirobot controllers' explains them)"
                             f"{hint}")
        if not valid[name] and isinstance(value, list):
            raise ValueError(f"--gain {name}: {label}'s {name} is one number, got "
                             f"{len(value)} values")
        try:  # the controller's own checks (shape, sign), before anything is built
            if name.startswith("inner."):
                inner = dataclasses.replace(getattr(ctrl, "inner"), **{name[6:]: value})
                dataclasses.replace(ctrl, inner=inner).gains(n_task)
            else:
                dataclasses.replace(ctrl, **{name: value}).gains(n_task)
        except ValueError as exc:
            raise ValueError(f"--gain {name}: {exc}") from None
        out[name] = value
    return out


def _controller(exp, name: str) -> Controller:  # noqa: ANN001 - Experiment
    if name in exp.controllers:
        return exp.controllers[name]
    if name in CONTROLLERS:
        return CONTROLLERS[name]()
    raise ValueError(f"--controller {name!r}: unknown controller; choose one of "
                     f"{', '.join(CONTROLLERS)}")


# ----------------------------------------------------------------------- Ctrl-C
#: Set when a Ctrl-C was raised where Python cannot propagate it.
_LOST_INTERRUPT = threading.Event()


def _note_lost_interrupt(unraisable) -> None:  # noqa: ANN001 - sys.UnraisableHookArgs
    """``sys.unraisablehook`` during a command: a KeyboardInterrupt raised inside a
    finalizer (CasADi's objects have many, and a long run creates and drops millions) is
    "ignored" by Python, which prints a traceback and runs on; note it instead, so that the
    command still stops before it writes anything (:func:`_stop_if_interrupted`)."""
    if isinstance(unraisable.exc_value, KeyboardInterrupt):
        _LOST_INTERRUPT.set()
    else:
        sys.__unraisablehook__(unraisable)


def _on_sigint(signum, frame) -> None:  # noqa: ANN001 - signal handler
    """SIGINT during a command: note it, then raise the KeyboardInterrupt as Python's own
    handler does.  A bare ``except:`` in a library can swallow the exception (CasADi's
    ``DM_from_array`` has one, and a Ctrl-C can land in it); the note still stops the
    command before it writes anything (:func:`_stop_if_interrupted`)."""
    _LOST_INTERRUPT.set()
    raise KeyboardInterrupt


def _stop_if_interrupted() -> None:
    """Raise the KeyboardInterrupt a finalizer swallowed, if one did."""
    if _LOST_INTERRUPT.is_set():
        raise KeyboardInterrupt


# ----------------------------------------------------------------------- simulate
def _save(res, out: Path, stem: str, title: str, status: str, **info: object) -> None:  # noqa: ANN001
    """The run's files, each atomic, then ``<stem>_manifest.json`` (last)."""
    import matplotlib.pyplot as plt

    _stop_if_interrupted()  # a Ctrl-C during the run: write nothing

    from .results import OutputFolder

    folder = OutputFolder(out, f"{stem}_manifest.json")
    with folder.path(f"{stem}.npz") as p:
        res.save_npz(p)
    with folder.path(f"{stem}.csv") as p:
        res.save_csv(p)
    folder.write_text(f"{stem}_metrics.json", json.dumps(res.metrics, indent=2))
    fig = res.plot(title=title)
    with folder.path(f"{stem}.png") as p:
        fig.savefig(p, dpi=110)
    plt.close(fig)
    folder.finish(status, **info)
    print(f"wrote {out}/{stem}.npz, .csv, _metrics.json, .png and _manifest.json ({status})")


def cmd_simulate(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    from .experiments import default_model, experiment, override_options, run_experiment
    from .metrics import compute_metrics

    model_override = _model_override(args)
    exp = experiment(args.experiment, model_override.get("model"))
    ctrl = _controller(exp, args.controller)
    overrides: dict = _gains(args.gain, ctrl, args.controller,
                             model_override.get("model", default_model()).nx)
    opts = {k: getattr(args, k) for k in ("dt", "newton_iters", "newton_reuse",
                                          "control_rate", "log_dt", "rtol", "atol")
            if getattr(args, k) is not None}
    if args.integrator:
        opts["method"] = args.integrator
    if args.actuation:
        opts["actuation"] = args.actuation
    bounds = {k: _tension_bound(flag, getattr(args, k))
              for k, flag in (("f_min", "--f-min"), ("f_max", "--f-max"))
              if getattr(args, k) is not None}
    if bounds and args.actuation != "tendons":
        raise ValueError(f"{' and '.join('--' + k.replace('_', '-') for k in bounds)} "
                         "set tension bounds: give --actuation tendons")
    try:
        options = override_options(exp.options, opts)
        if bounds:
            from .allocation import TensionAllocation

            alloc = TensionAllocation(**bounds)
            alloc.bounds(default_model())  # per-tendon checks now, naming the flag
            options = dataclasses.replace(options, allocation=alloc)
    except ValueError as exc:
        raise ValueError(_flags(re.sub(r"TensionAllocation\.f_(min|max)", r"--f-\1",
                                       str(exc)))) from None
    duration = exp.duration if args.duration is None else args.duration
    if not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"--duration {duration!r}: the simulated time t_final must be a "
                         "finite number of seconds > 0")
    if duration < options.log_dt:
        raise ValueError(f"--duration {duration:g} s is shorter than one output sample "
                         f"(--log-dt {options.log_dt:g} s)")
    if not options.adaptive and duration / options.dt > MAX_STEPS:
        raise ValueError(f"--duration {duration:g} s at --dt {options.dt:g} s is more than the "
                         f"{MAX_STEPS:.0e} steps a run may take: at most "
                         f"{MAX_STEPS * options.dt:g} s at this --dt")
    out = _writable_dir(args.out) if args.out else None
    _use_cache(args)
    overrides.update(opts, duration=duration, **model_override)
    if options.allocation is not None:
        overrides["allocation"] = options.allocation
    stem = f"{args.experiment}_{args.controller}"
    title = f"Experiment {args.experiment}, {args.controller}"
    try:
        res = run_experiment(args.experiment, args.controller, compiled=not args.no_compile,
                             progress=f"{args.experiment} {args.controller}", **overrides)
    except SimulationDiverged as exc:
        print(f"contirobot: {exc}", file=sys.stderr)
        if out is not None:
            part = exc.partial
            part.metrics = compute_metrics(part, exp) if len(part.t) > 1 else {}
            part.meta.update(experiment=exp.name, status="diverged", diverged_after_s=exc.time)
            _save(part, out, stem, f"{title} (diverged after t = {exc.time:.4g} s)",
                  "diverged", diverged_after_s=exc.time)
        return EXIT_DIVERGED
    res.meta["status"] = "complete"
    print(json.dumps(res.metrics, indent=2))
    how = (f"rtol = {res.meta['rtol']:g}, atol = {res.meta['atol']:g}, "
           f"{res.meta['rejected_steps']} rejected" if "rtol" in res.meta
           else f"dt = {res.meta['dt']:g} s")
    print(f"{res.meta['steps']} steps of {res.meta['method']} ({how}) in "
          f"{res.meta['wall_time_s']:.2f} s")
    if out is not None:
        _save(res, out, stem, title, "complete")
    return 0


# ----------------------------------------------------------------------- statics
def cmd_statics(args: argparse.Namespace) -> int:
    from .model import build_model
    from .statics import solve_statics

    robot = _load_robot(args) or RobotParams.paper()
    k = args.subdivisions
    if k < 1:
        raise ValueError(f"--subdivisions {k}: give an integer >= 1 (constant-curvature "
                         "pieces per physical section)")
    tensions = _vector("--tensions", args.tensions, robot.n_tendons)
    if tensions is None:
        tensions = [0.0] * robot.n_tendons
    force = _vector("--tip-force", args.tip_force, 3)
    moment = _vector("--tip-moment", args.tip_moment, 3)
    model = build_model(robot, subdivisions=k)
    q0 = _vector("--q0", args.q0, model.nq)
    try:
        sol = solve_statics(model, tensions, force or (0.0, 0.0, 0.0),
                            moment or (0.0, 0.0, 0.0), q0)
    except ValueError as exc:
        text = str(exc)
        for api, flag in (("tensions", "--tensions"), ("tip_force", "--tip-force"),
                          ("tip_moment", "--tip-moment"), ("q0", "--q0")):
            text = re.sub(rf"^{api}\b", flag, text)
        raise ValueError(text) from None
    if args.json:
        print(json.dumps(sol.as_dict()))
        return 0
    name = robot.name or (args.robot or "paper")
    print(f"robot {name}: {robot.n_sections} section(s) x {k} subdivision(s), "
          f"{robot.n_tendons} tendon(s); residual {sol.residual_norm:.1e} N m"
          + (f" ({sol.load_steps} load steps)" if sol.load_steps > 1 else ""))
    print("tip [m]             " + "  ".join(f"{v:+.6f}" for v in sol.tip))
    print("q [rad]             " + "  ".join(f"{v:+.6f}" for v in sol.q))
    print("tendon lengths [m]  " + "  ".join(f"{v:.6f}" for v in sol.tendon_lengths))
    return 0


def _add_statics(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "statics", help="the static equilibrium under tendon tensions and a tip wrench",
        description="Solve the robot's static equilibrium dV/dxi + (dL/dxi)^T f - J^T F_tip "
        "- J_w^T M_tip = 0 (elasticity and gravity in V; docs/MODEL.md, 'Statics') from the "
        "straight pose, and print the tip position [m], q = (theta_i, phi_i) [rad] of every "
        "modelled section and the tendon lengths [m].")
    _add_robot_option(p)
    p.add_argument("--tensions", metavar="F1,F2,...",
                   help="tendon tensions [N], one per tendon in the robot file's order "
                   "(default: all zero); tendons only pull (>= 0), rods may push")
    p.add_argument("--tip-force", dest="tip_force", metavar="FX,FY,FZ",
                   help="force applied to the tip by the environment, base frame [N]")
    p.add_argument("--tip-moment", dest="tip_moment", metavar="MX,MY,MZ",
                   help="moment applied to the tip by the environment, base frame [N m]")
    p.add_argument("--subdivisions", type=int, default=1, metavar="K",
                   help="constant-curvature pieces per physical section (must divide each "
                   "section's disks; default: %(default)s)")
    p.add_argument("--q0", metavar="Q1,Q2,...",
                   help="initial guess, (theta_i, phi_i) of every modelled section [rad] "
                   "(default: straight)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object with keys tip, q, tendon_lengths")
    p.set_defaults(func=cmd_statics)


# ----------------------------------------------------------------------- controllers
def _docstring_parameters(cls: type) -> dict[str, tuple[str, str]]:
    """``name -> (meaning, unit)`` from the numpydoc Parameters of ``cls`` and its bases.

    Each entry's text is ``Meaning [unit]...``: the unit is the first bracket, the
    meaning the first clause without it.
    """
    out: dict[str, tuple[str, str]] = {}
    for klass in reversed(cls.__mro__):
        lines = inspect.cleandoc(klass.__dict__.get("__doc__") or "").splitlines()
        if "Parameters" not in lines:
            continue
        name, body = None, []
        for line in lines[lines.index("Parameters") + 2:] + [""]:
            if line.strip() and line[0].isspace():
                body.append(line.strip())
                continue
            if name is not None:
                text = re.sub(r"``([^`]*)``|:class:`([^`]*)`", r"\1\2", " ".join(body))
                unit = re.search(r"\[([^\]]+)\]", text)
                meaning = re.sub(r"\s*\[[^\]]+\]", "", text).split(";")[0].strip().rstrip(".")
                out[name] = (meaning[:1].lower() + meaning[1:], unit[1] if unit else "")
            if not line.strip():
                break
            name, body = line.split(" : ")[0].strip(), []
    return out


def _fmt_default(value: object) -> str:
    if isinstance(value, (tuple, list)):
        return ", ".join(f"{float(v):g}" for v in value)
    return f"{float(value):g}"  # type: ignore[arg-type]


def controller_table() -> list[dict[str, str]]:
    """Every controller's gains, from the dataclasses and their docstrings.

    One dict per gain: ``controller``, ``gain``, ``shape`` (``"per component"``:
    a scalar or 3n values, or ``"scalar"``), ``default``, ``unit``, ``meaning``.
    """
    rows = []
    for kind, cls in CONTROLLERS.items():
        inst = cls()
        docs = _docstring_parameters(cls)
        inner = getattr(inst, "inner", None)
        inner_docs = _docstring_parameters(type(inner)) if isinstance(inner, Controller) else {}
        for name, per_component in gain_names(inst).items():
            if name.startswith("inner."):
                short = name[len("inner."):]
                meaning, unit = inner_docs.get(short, ("", ""))
                meaning = f"inner {type(inner).__name__.lower()} loop: {meaning}"
                value = getattr(inner, short)
            else:
                meaning, unit = docs.get(name, ("", ""))
                value = getattr(inst, name)
            rows.append({"controller": kind, "gain": name,
                         "shape": "per component" if per_component else "scalar",
                         "default": _fmt_default(value), "unit": unit, "meaning": meaning})
    return rows


def controllers_text() -> str:
    """The table of :func:`controller_table` for a terminal."""
    lines = []
    for kind, cls in CONTROLLERS.items():
        summary = inspect.cleandoc(cls.__doc__ or "").splitlines()[0]
        lines.append(f"{kind}: {summary}")
        for r in (r for r in controller_table() if r["controller"] == kind):
            shape = " (per component)" if r["shape"] == "per component" else ""
            lines.append(f"  {r['gain']} = {r['default']} [{r['unit']}]: {r['meaning']}{shape}")
        lines.append("")
    lines.append("Per-component gains take one value or 3n comma-separated values (x_1, y_1, "
                 "z_1, x_2, ...): -g Kd=0.2,0.2,0.2,100,0.2,0.2.  Gains need no rebuild.")
    return "\n".join(lines)


def controllers_markdown() -> str:
    """The same table as markdown (docs/MODEL.md's "Controllers and their gains")."""
    lines = ["| controller | gain | default | unit | meaning |", "|---|---|---|---|---|"]
    for r in controller_table():
        shape = "" if r["shape"] == "scalar" else " (per component)"
        lines.append(f"| `{r['controller']}` | `{r['gain']}` | {r['default']} | {r['unit']} | "
                     f"{r['meaning']}{shape} |")
    return "\n".join(lines)


def cmd_controllers(args: argparse.Namespace) -> int:
    print(controllers_markdown() if args.markdown else controllers_text())
    return 0


# ----------------------------------------------------------------------- cache
def _usage(root: Path) -> tuple[int, int]:
    if hasattr(codegen, "cache_usage"):
        return codegen.cache_usage()
    builds = [d for d in root.iterdir() if (d / "manifest.json").is_file()] \
        if root.is_dir() else []
    size = sum(f.stat().st_size for f in root.rglob("*") if f.is_file()) if root.is_dir() else 0
    return len(builds), size


def _clear(root: Path) -> int:
    if hasattr(codegen, "clear_cache"):
        return codegen.clear_cache()
    if not root.is_dir():
        return 0
    freed = _usage(root)[1]
    for d in root.iterdir():
        if d.is_dir() and (d / "manifest.json").is_file():
            shutil.rmtree(d, ignore_errors=True)
    return freed - _usage(root)[1]


def cmd_cache(args: argparse.Namespace) -> int:
    _use_cache(args)
    root = _cache_dir()
    if args.clear:
        print(f"cleared {root}: {_clear(root) / 1e6:.1f} MB freed")
    n, size = _usage(root)
    print(f"{root}: {n} build{'s' * (n != 1)}, {size / 1e6:.1f} MB")
    return 0


# ----------------------------------------------------------------------- parser
class _Parser(argparse.ArgumentParser):
    """argparse with our error format: one line, exit status 2 (subcommands inherit it)."""

    def error(self, message: str):  # noqa: ANN201 - NoReturn
        self.exit(2, f"contirobot: error: {message} (see '{self.prog} --help')\n")


def make_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="contirobot",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Multi-section tendon-driven continuum robots (PCC) in CasADi: compiled "
        "kinematics and dynamics, and the force-control comparison of Mira et al.",
        epilog="""examples:
  contirobot paper --out out/paper          both experiments, all four controllers:
                                            metrics.json, metrics.md, figures
  contirobot simulate -e A -c impedance -g Kd=80 --dt 2e-3 --out out/a
  contirobot simulate -e B -c admittance -g k_ai=2 --duration 30
  contirobot simulate -e B -c impedance_force --control-rate 5000 --dt 1e-4
  contirobot build --out build/contirobot   the C library: include/, lib/, src/
  contirobot statics --robot rao2021 --tensions 4,0,0,0,2,0
                                            tip position, q and tendon lengths at rest
  contirobot controllers                    every controller's gains and units

Experiments: A (compliance vs impedance, walls that move at 50 s, 100 s) and
B (explicit impedance force vs admittance, 0.5 N on a wall, 20 s).
Controllers: compliance, impedance, impedance_force, admittance, position.
Units: SI (m, rad, s, N); 'contirobot <command> --help' for each command.
Exit status: 0 done, 2 bad input, 3 simulation diverged, 130 interrupted.""")
    parser.add_argument("--version", action="version", version=f"contirobot {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("paper", help="run both experiments with all four controllers and "
                       "write metrics.json, metrics.md and figures",
                       description="Reproduce the paper: experiment A (compliance vs impedance,"
                       " walls that move at 50 s) and B (explicit impedance force control vs "
                       "admittance, 0.5 N) on the default two-section robot, compiled. "
                       "manifest.json, written last, lists the files of the run.")
    p.add_argument("--out", type=Path, default=Path("out/paper"),
                   help="output folder (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    _add_robot_option(p)
    _add_cache_option(p)
    p.set_defaults(func=cmd_paper)

    p = sub.add_parser("simulate", help="run one experiment with one controller, with overrides",
                       description="Run experiment A or B with one controller. Gains, the "
                       "integrator and its step can be overridden; gains need no recompilation.")
    p.add_argument("--experiment", "-e", choices=["A", "B"], default="B")
    p.add_argument("--controller", "-c", default="impedance_force",
                   help="compliance, impedance, impedance_force, admittance or position "
                   "(default: %(default)s)")
    p.add_argument("--gain", "-g", action="append", default=[], metavar="NAME=VALUE",
                   help="override a gain of the controller, e.g. -g Kp=60, "
                   "-g Kd=0.2,0.2,0.2,100,0.2,0.2, -g force=0.8, -g inner.Kv=10 (repeatable; "
                   "'contirobot controllers' lists them)")
    p.add_argument("--dt", type=float, help="integrator step [s] (default: the experiment's, A 5e-3, B 5e-4)")
    p.add_argument("--integrator", choices=sorted(METHODS),
                   help="the loop's integrator (default: the experiment's, "
                   f"{_experiment_default('method')})")
    p.add_argument("--newton-iters", dest="newton_iters", type=int,
                   help="Newton iterations per implicit stage, 1 to 20 (default: the "
                   f"experiment's, {_experiment_default('newton_iters')})")
    p.add_argument("--newton-reuse", dest="newton_reuse", type=int,
                   help="steps one Newton matrix serves, >= 1, with "
                   f"{', '.join(sorted(REUSABLE))} (a run-time input of the split build; "
                   f"default: the experiment's, {_experiment_default('newton_reuse')}; 1 with "
                   "--control-rate)")
    p.add_argument("--rtol", type=float,
                   help="with --integrator esdirk3 (adaptive; --dt is its first step): relative "
                   "error tolerance per step (default: %s)" % SimOptions.rtol)
    p.add_argument("--atol", type=float,
                   help="with --integrator esdirk3: absolute error tolerance per step, on "
                   "every state entry (default: %s)" % SimOptions.atol)
    p.add_argument("--duration", type=float,
                   help=f"simulated time t_final [s], at least one --log-dt and at most "
                   f"{MAX_STEPS:.0e} steps of --dt (default: A 100, B 20)")
    p.add_argument("--control-rate", dest="control_rate", type=float,
                   help="sampled-data control at this rate [Hz] (default: continuous)")
    p.add_argument("--log-dt", dest="log_dt", type=float,
                   help="output sampling interval [s], a whole multiple of --dt (default: "
                   "A 0.05, B 0.01)")
    p.add_argument("--actuation", choices=["torque", "tendons"],
                   help="torque (default, the paper's setting): the controller's generalised "
                   "force acts on the robot; tendons: it is realised by bounded tendon tensions, "
                   "logged per sample")
    p.add_argument("--f-min", dest="f_min", metavar="N[,N...]",
                   help="with --actuation tendons: lower tension bound [N], one value or one per "
                   "tendon (default: 0.1 N pretension on pull-only tendons, -inf on rods)")
    p.add_argument("--f-max", dest="f_max", metavar="N[,N...]",
                   help="with --actuation tendons: upper tension bound [N], one value or one per "
                   "tendon (default: inf)")
    p.add_argument("--no-compile", action="store_true",
                   help="run on CasADi's virtual machine instead of compiled C")
    p.add_argument("--out", type=Path, help="write .npz, .csv, metrics, a figure and a "
                   "manifest (last) here; a diverged run writes its partial result")
    _add_robot_option(p, "the paper's two-section robot; the experiments need two sections")
    _add_cache_option(p)
    p.set_defaults(func=cmd_simulate)
    _add_build(sub)
    _add_statics(sub)

    p = sub.add_parser("controllers", help="list every controller's gains, defaults, units "
                       "and meaning", description="Every controller and its gains (from the "
                       "controller classes), as set with 'simulate -g NAME=VALUE'.")
    p.add_argument("--markdown", action="store_true", help="as a markdown table")
    p.set_defaults(func=cmd_controllers)

    p = sub.add_parser("cache", help="show the compile cache's location and size; --clear "
                       "empties it", description="The compiled closed loops and models are "
                       "cached by content; clearing only costs a recompile.")
    p.add_argument("--clear", action="store_true", help="remove every cached build")
    _add_cache_option(p)
    p.set_defaults(func=cmd_cache)
    fmu.add_parser(sub)  # contirobot export-fmu
    sweep.add_parser(sub)  # contirobot sweep
    study.add_parser(sub)  # contirobot study environments
    return parser


def _build_failure(exc: BaseException) -> str | None:
    """One line for a failed compile or link (``codegen.build``) or an unusable build
    folder, else None (an unexpected error keeps its traceback)."""
    folder_error = getattr(codegen, "BuildFolderError", None)  # a cache folder we cannot use
    if folder_error is not None and isinstance(exc, folder_error):
        return str(exc).splitlines()[0]
    error = getattr(codegen, "BuildError", None)
    text = str(exc)
    if not ((error is not None and isinstance(exc, error))
            or re.match(r"(compiling|linking) \S+ failed", text)):
        return None
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    cc = os.environ.get("CC")
    said = lines[2:]  # after the failed step and its command line: the compiler's output
    detail = next((ln for ln in said if "error" in ln.lower()), said[-1] if said else
                  "it failed without a message")
    return (f"{lines[0].rstrip(':')} ({'CC=' + cc if cc else 'compiler'}): {detail}; "
            "check the C compiler (unset CC to use cc, gcc or clang)")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``contirobot`` console script."""
    parser = make_parser()
    args = parser.parse_args(_numbers_as_values(sys.argv[1:] if argv is None else argv))
    cache_env = os.environ.get("CONTIROBOT_CACHE")
    hook = sys.unraisablehook
    _LOST_INTERRUPT.clear()
    sys.unraisablehook = _note_lost_interrupt
    # (a handler can only be set from the main thread; main() called elsewhere keeps its own)
    sigint = signal.getsignal(signal.SIGINT) \
        if threading.current_thread() is threading.main_thread() else None
    if sigint is not None:
        signal.signal(signal.SIGINT, _on_sigint)
    try:
        rc = int(args.func(args) or 0)
        _stop_if_interrupted()
        return rc
    except (ValueError, codegen.CompilerNotFound) as exc:
        print(f"contirobot: error: {exc}", file=sys.stderr)
        return 2
    except SimulationDiverged as exc:
        print(f"contirobot: {exc}", file=sys.stderr)
        return EXIT_DIVERGED
    except RuntimeError as exc:
        line = _build_failure(exc)
        if line is None:
            raise
        print(f"contirobot: error: {line}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # (a progress bar may be mid-line on a terminal)
        start = "\n" if sys.stderr.isatty() else ""
        print(f"{start}contirobot: interrupted (no half-written files left)", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:  # --cache applies to this command only, also when main() is called in-process
        sys.unraisablehook = hook
        if sigint is not None:
            signal.signal(signal.SIGINT, sigint)
        if cache_env is None:
            os.environ.pop("CONTIROBOT_CACHE", None)
        else:
            os.environ["CONTIROBOT_CACHE"] = cache_env


if __name__ == "__main__":
    sys.exit(main())
