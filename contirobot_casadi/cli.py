"""The ``contirobot`` command line.

``contirobot build``     generate and compile the model's C library
``contirobot paper``     run the paper's two experiments with all four controllers
``contirobot simulate``  run one experiment and controller with overrides
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Sequence

from . import codegen, study, sweep
from .model import DEFAULT_N_QUAD, build_model
from .parameters import RobotParams
from .simulation import SimulationDiverged


def _robot(args: argparse.Namespace) -> RobotParams:
    return RobotParams.paper() if args.sections == 2 else RobotParams.uniform(args.sections)


def cmd_build(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    model = build_model(_robot(args), n_quad=args.n_quad)
    t1 = time.perf_counter()
    code = codegen.generate_model(model, args.name)
    t2 = time.perf_counter()
    res = codegen.build(code, args.out, force=args.force)
    print(f"model {model.structure_id}: symbolic {t1 - t0:.2f} s, generate {t2 - t1:.2f} s, "
          f"{'cached' if res.cached else 'compile'} {res.seconds:.2f} s")
    print(f"  header   {res.header}")
    print(f"  library  {res.library}")
    print(f"  sources  {res.out_dir / 'src'} ({len(code.sources)} files)")
    return 0


def _add_build(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("build", help="generate C for every model function and compile "
                       "lib<name>.so (cached)",
                       description="Generate C for every function of the model and compile a "
                       "shared library: OUT/include/<name>.h, OUT/lib/lib<name>.so, OUT/src/. "
                       "Physical parameters are runtime inputs (p); the structure "
                       "(sections, disks, quadrature) is part of the build.")
    p.add_argument("--out", type=Path, default=Path("build/contirobot"),
                   help="output folder (default: %(default)s)")
    p.add_argument("--sections", type=int, default=2,
                   help="number of sections of default robot sections (default: 2, the paper's)")
    p.add_argument("--n-quad", type=int, default=DEFAULT_N_QUAD,
                   help="Gauss-Legendre points per section (default: %(default)s)")
    p.add_argument("--name", default="contirobot", help="library and symbol prefix")
    p.add_argument("--force", action="store_true", help="rebuild even if up to date")
    p.set_defaults(func=cmd_build)


def cmd_paper(args: argparse.Namespace) -> int:
    from .report import run_paper

    metrics = run_paper(args.out, progress=not args.quiet)
    for name, runs in metrics.items():
        for ctrl, m in runs.items():
            st = m["settling_time_s"]
            print(f"  {name} {ctrl:<16} peak {m['peak_force_N']:.4f} N  final "
                  f"{m['final_force_N']:.4f} N  settling "
                  f"{'-' if st is None else f'{st:.3f} s'}  RMS path error "
                  f"{1e3 * m['rms_path_error_m']:.3f} mm")
    print(f"see {args.out / 'metrics.md'}")
    return 0


def _parse_gain(text: str) -> tuple[str, object]:
    if "=" not in text:
        raise ValueError(f"--gain expects NAME=VALUE, got {text!r}")
    name, value = text.split("=", 1)
    try:
        vals = [float(v) for v in value.split(",")]
    except ValueError:
        raise ValueError(f"--gain {name}: {value!r} is not a number or a comma-separated "
                         "list of numbers") from None
    return name.strip(), vals[0] if len(vals) == 1 else vals


def cmd_simulate(args: argparse.Namespace) -> int:
    import json

    import matplotlib

    matplotlib.use("Agg")
    from .experiments import run_experiment

    overrides: dict = dict(_parse_gain(g) for g in args.gain)
    for key in ("dt", "duration", "newton_iters", "control_rate", "log_dt"):
        v = getattr(args, key)
        if v is not None:
            overrides[key] = v
    if args.integrator:
        overrides["method"] = args.integrator
    res = run_experiment(args.experiment, args.controller, compiled=not args.no_compile,
                         progress=f"{args.experiment} {args.controller}", **overrides)
    print(json.dumps(res.metrics, indent=2))
    print(f"{res.meta['steps']} steps of {res.meta['method']} (dt = {res.meta['dt']:g} s) in "
          f"{res.meta['wall_time_s']:.2f} s")
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        stem = f"{args.experiment}_{args.controller}"
        res.save_npz(args.out / f"{stem}.npz")
        res.save_csv(args.out / f"{stem}.csv")
        (args.out / f"{stem}_metrics.json").write_text(json.dumps(res.metrics, indent=2))
        res.plot(title=f"Experiment {args.experiment}, {args.controller}").savefig(
            args.out / f"{stem}.png", dpi=110)
        print(f"wrote {args.out}/{stem}.npz, .csv, _metrics.json, .png")
    return 0


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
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

Experiments: A (compliance vs impedance, walls that move at 50 s, 100 s) and
B (explicit impedance force vs admittance, 0.5 N on a wall, 20 s).
Controllers: compliance, impedance, impedance_force, admittance, position.
Units: SI (m, rad, s, N); 'contirobot <command> --help' for each command.""")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("paper", help="run both experiments with all four controllers and "
                       "write metrics.json, metrics.md and figures",
                       description="Reproduce the paper: experiment A (compliance vs impedance,"
                       " walls that move at 50 s) and B (explicit impedance force control vs "
                       "admittance, 0.5 N) on the default two-section robot, compiled.")
    p.add_argument("--out", type=Path, default=Path("out/paper"),
                   help="output folder (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_paper)

    p = sub.add_parser("simulate", help="run one experiment with one controller, with overrides",
                       description="Run experiment A or B with one controller. Gains, the "
                       "integrator and its step can be overridden; gains need no recompilation.")
    p.add_argument("--experiment", "-e", choices=["A", "B"], default="B")
    p.add_argument("--controller", "-c", default="impedance_force",
                   help="compliance, impedance, impedance_force, admittance or position "
                   "(default: %(default)s)")
    p.add_argument("--gain", "-g", action="append", default=[], metavar="NAME=VALUE",
                   help="override a gain, e.g. -g Kp=60, -g Kd=0.2,0.2,0.2,100,0.2,0.2, "
                   "-g force=0.8, -g inner.Kv=10 (repeatable)")
    p.add_argument("--dt", type=float, help="integrator step [s]")
    p.add_argument("--integrator", choices=["sdirk3", "rk4", "euler"])
    p.add_argument("--newton-iters", dest="newton_iters", type=int)
    p.add_argument("--duration", type=float, help="simulated time [s]")
    p.add_argument("--control-rate", dest="control_rate", type=float,
                   help="sampled-data control at this rate [Hz] (default: continuous)")
    p.add_argument("--log-dt", dest="log_dt", type=float, help="output sampling interval [s]")
    p.add_argument("--no-compile", action="store_true",
                   help="run on CasADi's virtual machine instead of compiled C")
    p.add_argument("--out", type=Path, help="write .npz, .csv, metrics and a figure here")
    p.set_defaults(func=cmd_simulate)
    _add_build(sub)
    sweep.add_parser(sub)
    study.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``contirobot`` console script."""
    parser = make_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, codegen.CompilerNotFound) as exc:
        print(f"contirobot: error: {exc}", file=sys.stderr)
        return 2
    except SimulationDiverged as exc:
        print(f"contirobot: {exc}", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
