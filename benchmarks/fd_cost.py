"""Machine instructions per call of the compiled dynamics, by callgrind.

    python benchmarks/fd_cost.py [--sections 2,3] [--functions forward_dynamics,...]

For each number of sections (2: the default robot, else ``RobotParams.uniform``), generates
the listed functions, builds them with the flags users get (``codegen.default_cflags``),
and runs ``codegen/examples/bench.c`` under callgrind for 900 and 2700 calls; the
difference per call is the cost without start-up.  The package is imported from
``PYTHONPATH`` if set, else from this checkout, so an older tree (``git archive REV``
unpacked into DIR) is measured with ``PYTHONPATH=DIR`` by the same script and compiler.
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
if not os.environ.get("PYTHONPATH"):
    sys.path.insert(0, str(HERE.parent))  # this checkout's package, not an installed one

from contirobot_casadi import RobotParams, build_model, codegen  # noqa: E402

FUNCTIONS = "forward_dynamics,forward_dynamics_xi,mass_matrix,coriolis"
CALLS = (900, 2700)


def _calls(n: int) -> int:
    """Calls bench.c makes for ``n`` requested: 9 batches and a tenth of one to warm up."""
    per = n // 9
    return 9 * per + per // 10 + 1


def _instructions(bench: Path, lib: Path, function: str, calls: int) -> int:
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "callgrind.out"
        subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}",
                        str(bench), str(lib), "contirobot", function, str(calls)],
                       check=True, capture_output=True)
        return int(re.search(r"^(?:summary|totals): (\d+)", out.read_text(), re.M).group(1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sections", default="2,3")
    ap.add_argument("--functions", default=FUNCTIONS)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        bench = Path(tmp) / "bench"
        subprocess.run(["cc", "-O2", "-std=c99", str(HERE.parent / "codegen/examples/bench.c"),
                        "-o", str(bench), "-ldl"], check=True)
        for n in (int(s) for s in args.sections.split(",")):
            model = build_model(RobotParams.paper() if n == 2 else RobotParams.uniform(n))
            names = [f for f in args.functions.split(",") if f in model.functions]
            code = codegen.generate({f: model.functions[f] for f in names + ["default_params"]},
                                    "contirobot")
            lib = codegen.build(code, Path(tmp) / f"n{n}", force=True).library
            for f in names:
                a, b = (_instructions(bench, lib, f, c) for c in CALLS)
                print(f"n = {n}  {f:22s} SX {model.functions[f].n_instructions():6d}  "
                      f"Ir/call {(b - a) / (_calls(CALLS[1]) - _calls(CALLS[0])):8.0f}",
                      flush=True)


if __name__ == "__main__":
    main()
