"""Where a compiled closed-loop step's time goes: callgrind instruction counts per step.

    python benchmarks/step_cost.py [--out DIR] [--steps N] [--time [--rounds R]]
                                   [--newton-reuse 1,2,4,8]
    python benchmarks/step_cost.py --sx

For experiment B (impedance_force, dt = 5e-4 s) and A (compliance, dt = 5e-3 s) at
their default settings (the experiments' integrator and Newton iterations), builds the library
``contirobot build`` builds (embedded.library_code), compiles ``step_profile.c`` and runs
it under callgrind for N and 2N steps from the experiment's initial state.  The
difference of the two runs, divided by N, is the cost per step without start-up; every
function of the library is reported with its calls per step and its inclusive
instructions per call and per step.  Instruction counts are repeatable on a loaded
machine.  The model library's ``forward_dynamics`` is measured the same way (callgrind,
``codegen/examples/bench.c``), and each step's instructions are also given in
forward-dynamics calls.  --time also prints the wall-clock median per step (9 runs of 4000
steps) alternated, round by round (--rounds), with the median of ``forward_dynamics`` called
from C in a loop (bench.c, 9 batches of 100000 calls), and the step in forward-dynamics
calls: the ratio of the two, side by side in one run.
One log sample every 20 steps in B and every 10 in A (log_dt / dt of the experiments).
--sx: instead, the SX instructions (``Function.n_instructions``) of the four paper loops'
rhs, implicit, outputs and control, and of the sdirk2_id/sdirk3_id Newton function
(``rhs_newton_id``: the residual and W^-1), with torque and with tendon actuation.
--newton-reuse K,...: each K in turn (SimOptions.newton_reuse), K > 1 through the library
with the split step (built once) and its loop_run_reuse; "1s" is K = 1 through it.
"""
from __future__ import annotations

import argparse
import collections
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # this checkout's package, not an installed one
CASES = {"B": ("impedance_force", 5e-4, 20), "A": ("compliance", 5e-3, 10)}


def callgrind_profile(out_file: Path) -> tuple[dict[str, int], dict[str, int], dict[str, int]]:
    """(self Ir, inclusive Ir, calls) per function name from a callgrind output file."""
    names: dict[str, str] = {}
    self_ir: dict[str, int] = collections.Counter()
    incl: dict[str, int] = collections.Counter()
    calls: dict[str, int] = collections.Counter()

    def name(spec: str) -> str:
        m = re.match(r"\((\d+)\)(?: (.*))?", spec)
        if not m:
            return spec
        if m.group(2):
            names[m.group(1)] = m.group(2)
        return names[m.group(1)]

    fn = cfn = None
    pending_call = False
    for line in out_file.read_text().splitlines():
        if line.startswith("fn="):
            fn = name(line[3:])
        elif line.startswith("cfn="):
            cfn = name(line[4:])
        elif line.startswith("calls="):
            calls[cfn] += int(line[6:].split()[0])
            pending_call = True
        elif line and (line[0].isdigit() or line[0] in "+-*"):
            parts = line.split()
            if len(parts) >= 2 and fn is not None:
                ir = int(parts[1])
                if pending_call:  # the inclusive cost of the call just named
                    incl[cfn] += ir
                    pending_call = False
                else:
                    self_ir[fn] += ir
    for f, v in self_ir.items():  # a function's inclusive cost when nobody profiled calls it
        incl.setdefault(f, v)
    return self_ir, incl, calls


def run(exe: Path, lib: Path, h: float, steps: int, per_log: int, tmp: Path, tag: str,
        reuse: int | None = None):
    out = tmp / f"cg_{tag}.out"
    subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", str(exe),
                    str(lib), "contirobot", repr(h), str(steps), "1", str(per_log)]
                   + ([] if reuse is None else [str(reuse)]), check=True, capture_output=True)
    return callgrind_profile(out)


def library(model, case: str, ctrl: str, newton_iters: int | None,  # noqa: ANN001
            method: str | None = None, split: bool = False):
    """What ``contirobot build`` compiles for the case, with another integrator (or the
    split Newton step)."""
    from contirobot_casadi import embedded
    from contirobot_casadi.experiments import setup

    if newton_iters is None and method is None and not split:
        return embedded.library_code(model, controller=ctrl, experiment=case)
    over = {k: v for k, v in (("newton_iters", newton_iters), ("method", method)) if v}
    exp, loop, options, _ = setup(case, ctrl, model=model, **over)
    newton_iters = options.newton_iters
    return embedded.generate("contirobot", loop=loop, model=model, method=options.method,
                             newton_iters=newton_iters, split=split,
                             controllers=embedded.default_controllers(model),
                             with_model=True, initial_state=loop.initial_state(exp.q0))


def _step_ns(exe: Path, lib: Path, h: float, per_log: int, reuse: int | None) -> float:
    """Median wall clock of one step [ns]: 9 runs of 4000 steps (step_profile.c)."""
    t = subprocess.run([str(exe), str(lib), "contirobot", repr(h), "4000", "9", str(per_log)]
                       + ([] if reuse is None else [str(reuse)]),
                       capture_output=True, text=True, check=True)
    return float(t.stdout.split()[1])


def _fd_ns(bench: Path, lib: Path) -> float:
    """Median wall clock of one ``forward_dynamics`` call [ns]: 9 batches of 100000 calls
    from C (codegen/examples/bench.c)."""
    t = subprocess.run([str(bench), str(lib), "contirobot", "forward_dynamics", "100000"],
                       capture_output=True, text=True, check=True)
    return float(re.search(r" ([0-9.]+) ns/call", t.stdout).group(1))


def _timing(exe, bench, lib, fd_lib, h, per_log, reuse, rounds):  # noqa: ANN001
    """The step and ``forward_dynamics`` timed in turn, ``rounds`` times: medians and the
    median of the rounds' ratios (each round's two timings minutes, not days, apart)."""
    steps, fds = [], []
    for _ in range(rounds):
        steps.append(_step_ns(exe, lib, h, per_log, reuse))
        fds.append(_fd_ns(bench, fd_lib))
    ratio = statistics.median(s / f for s, f in zip(steps, fds))
    print(f"wall clock, median of {rounds} rounds: step {statistics.median(steps) / 1e3:.2f} us"
          f" (rounds {min(steps) / 1e3:.2f}-{max(steps) / 1e3:.2f}), forward_dynamics "
          f"{statistics.median(fds) / 1e3:.2f} us ({min(fds) / 1e3:.2f}-{max(fds) / 1e3:.2f}): "
          f"step = {ratio:.2f} forward-dynamics calls")


def _profile(exe, lib, case, ctrl, h, per_log, args, tmp, reuse,  # noqa: ANN001
             fd_ir=None, bench=None, fd_lib=None):  # noqa: ANN001
    """One case's table (and, with --time, its wall-clock median per step)."""
    n = args.steps - args.steps % per_log
    a = run(exe, lib, h, n, per_log, tmp, f"{case}1", reuse)
    b = run(exe, lib, h, 2 * n, per_log, tmp, f"{case}2", reuse)
    iters = args.newton_iters or "default"
    print(f"\n{case} {ctrl}, {args.method or 'default method'}, h = {h:g} s, "
          f"newton_iters = {iters}, "
          + ("" if reuse is None else f"newton_reuse = {reuse} (split step), ")
          + f"{n} steps (difference of {2 * n} and {n})")
    print(f"{'function':44s} {'calls/step':>10s} {'Ir/call':>9s} {'Ir/step':>9s}")
    rows = []
    for f in set(b[1]) | set(b[2]):
        if "contirobot" not in f and "sincos" not in f and f not in ("sin", "cos"):
            continue
        d_incl = (b[1].get(f, 0) - a[1].get(f, 0)) / n
        d_calls = (b[2].get(f, 0) - a[2].get(f, 0)) / n
        if d_incl > 50:
            rows.append((d_incl, f, d_calls))
    for d_incl, f, d_calls in sorted(rows, reverse=True):
        short = f.split(":")[-1].split(" ")[0]
        per = d_incl / d_calls if d_calls else float("nan")
        print(f"{short:44s} {d_calls:10.2f} {per:9.0f} {d_incl:9.0f}")
    if fd_ir and rows:  # the first row is the driver (loop_run or loop_run_reuse): the step
        step_ir = max(rows)[0]
        print(f"step {step_ir:.0f} Ir = {step_ir / fd_ir:.2f} forward_dynamics calls "
              f"({fd_ir:.0f} Ir each)")
    if args.time:
        _timing(exe, bench, lib, fd_lib, h, per_log, reuse, args.rounds)


def sx_counts() -> None:
    """The --sx table: SX instructions of the paper loops' functions."""
    from contirobot_casadi.experiments import PAPER_RUNS, default_model, setup
    from contirobot_casadi.integrators import _id_newton

    model = default_model()
    names = ("rhs", "implicit", "outputs", "control")
    print(f"{'loop':28s} " + " ".join(f"{k:>8s}" for k in names + ("newton",)))
    for exp, ctrls in PAPER_RUNS.items():
        for ctrl in ctrls:
            for act in ("torque", "tendons"):
                loop = setup(exp, ctrl, model=model, actuation=act)[1]
                f = loop.functions
                counts = [f[k].n_instructions() for k in names] \
                    + [_id_newton(f["implicit"], loop.ns).n_instructions()]
                print(f"{exp + ' ' + ctrl + ', ' + act:28s} "
                      + " ".join(f"{c:8d}" for c in counts), flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    ap.add_argument("--out", help="build folder for the libraries (default: a temporary one)")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--time", action="store_true")
    ap.add_argument("--rounds", type=int, default=5,
                    help="with --time: step and forward_dynamics timings, in turn (default 5)")
    ap.add_argument("--cases", default="BA")
    ap.add_argument("--newton-iters", type=int, default=None,
                    help="Newton iterations per stage (default: the experiment's)")
    ap.add_argument("--method", default=None, help="integrator (default: the experiment's)")
    ap.add_argument("--newton-reuse", default=None,
                    help="comma-separated steps per Newton matrix (1s: 1 via the split step)")
    ap.add_argument("--sx", action="store_true",
                    help="only the SX instruction counts of the paper loops' functions")
    args = ap.parse_args(argv)
    if args.sx:
        sx_counts()
        return 0
    import contirobot_casadi
    from contirobot_casadi import codegen, embedded

    print(f"package: {Path(contirobot_casadi.__file__).parent.parent.name}")
    from contirobot_casadi.experiments import default_model

    model = default_model()
    tmp = Path(args.out or tempfile.mkdtemp(prefix="step_cost_"))
    tmp.mkdir(parents=True, exist_ok=True)
    exe = tmp / "step_profile"
    subprocess.run(["cc", "-O2", "-std=c99", str(HERE / "step_profile.c"), "-o", str(exe),
                    "-ldl"], check=True)
    bench = tmp / "bench"
    subprocess.run(["cc", "-O2", "-std=c99", str(HERE.parent / "codegen/examples/bench.c"),
                    "-o", str(bench), "-ldl"], check=True)
    # The model library's forward dynamics (the library `contirobot build` builds).
    fd_lib = codegen.build(embedded.library_code(model, controller="impedance_force",
                                                 experiment="B")).library
    subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={tmp}/fd.out",
                    str(bench), str(fd_lib), "contirobot", "forward_dynamics", "9000"],
                   capture_output=True, check=True)
    _, incl, calls = callgrind_profile(tmp / "fd.out")
    f = "contirobot_forward_dynamics"
    fd_ir = incl[f] / calls[f]
    print(f"forward_dynamics: {fd_ir:.0f} Ir per call")
    reuses = [None] if args.newton_reuse is None else args.newton_reuse.split(",")
    for case in args.cases:
        ctrl, h, per_log = CASES[case]
        libs = {}
        for kr in reuses:
            split = kr not in (None, "1")
            k = None if kr in (None, "1") else int(kr.rstrip("s"))
            if split not in libs:
                libs[split] = codegen.build(library(model, case, ctrl, args.newton_iters,
                                                    args.method, split)).library
            _profile(exe, libs[split], case, ctrl, h, per_log, args, tmp, k, fd_ir, bench,
                     fd_lib)
    return 0


if __name__ == "__main__":
    sys.exit(main())
