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

from . import codegen
from .model import DEFAULT_N_QUAD, build_model
from .parameters import RobotParams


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


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="contirobot",
        description="Multi-section tendon-driven continuum robots (PCC) in CasADi: compiled "
        "kinematics and dynamics, and the force-control comparison of Mira et al.")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_build(sub)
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


if __name__ == "__main__":
    sys.exit(main())
