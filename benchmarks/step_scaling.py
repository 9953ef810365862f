"""Per-step cost of the compiled closed loop against the number of sections (issue #12, target 2).

    python benchmarks/step_scaling.py [N ...] [reuse=K] [method=M]    (default 1 2 3 4)

For n uniform sections: the compliance loop (default gains, no wall, a fixed target at
20 deg per section), the experiments' integrator (``method=``, default experiment A's:
sdirk2_id, one Newton iteration) at
dt = 5e-3 s, built without the model's other functions; callgrind on ``step_profile.c``
(difference of 400 and 200 steps, one log sample per 10 steps) gives instructions per
step, and ``step_profile`` alone the wall-clock median per step (4000 steps, 5 repeats).
``reuse=K``: the split step with its Newton matrix kept over K steps
(SimOptions.newton_reuse), through ``loop_run_reuse``.
"""
from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

import numpy as np  # noqa: E402

from step_cost import callgrind_profile  # noqa: E402


def main(argv: list[str]) -> int:
    from contirobot_casadi import RobotParams, build_model, codegen, embedded
    from contirobot_casadi.controllers import Compliance
    from contirobot_casadi.environment import Environment
    from contirobot_casadi.loop import Reference, build_loop

    from contirobot_casadi.experiments import experiment

    reuse = [int(a.split("=")[1]) for a in argv if a.startswith("reuse=")]
    k = reuse[0] if reuse else None
    methods = [a.split("=")[1] for a in argv if a.startswith("method=")]
    method = methods[0] if methods else experiment("A").options.method
    sections = [int(a) for a in argv if "=" not in a] or [1, 2, 3, 4]
    extra = [] if k is None else [str(k)]
    tmp = Path(tempfile.mkdtemp(prefix="step_scaling_"))
    exe = tmp / "step_profile"
    subprocess.run(["cc", "-O2", "-std=c99", str(HERE / "step_profile.c"), "-o", str(exe),
                    "-ldl"], check=True)
    print(f"{method}, newton_reuse = {k or 1}\nsections  Ir/step  us/step  Newton-function Ir")
    for n in sections:
        model = build_model(RobotParams.uniform(n))
        q0 = np.zeros(2 * n)
        q0[0::2] = np.radians(20.0)
        loop = build_loop(model, Compliance(), Environment(), Reference(q_start=tuple(q0)))
        s0 = loop.initial_state(np.radians(1.0) * np.ones(2 * n))
        code = embedded.generate("contirobot", loop=loop, method=method, newton_iters=1,
                                 initial_state=s0, split=k is not None)
        lib = codegen.build(code).library
        prof = []
        for steps in (200, 400):
            out = tmp / f"cg_{n}_{steps}.out"
            subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}",
                            str(exe), str(lib), "contirobot", "0.005", str(steps), "1", "10",
                            *extra],
                           check=True, capture_output=True)
            prof.append(callgrind_profile(out))
        f = "contirobot_loop_run" + ("" if k is None else "_reuse")
        per = (prof[1][1][f] - prof[0][1][f]) / 200
        newton = [g for g in prof[1][1] if g.endswith("loop_step_f2" if k is None
                                                      else "contirobot_loop_newton")]
        nf = (prof[1][1][newton[0]] - prof[0][1][newton[0]]) / 200 if newton else float("nan")
        t = subprocess.run([str(exe), str(lib), "contirobot", "0.005", "4000", "5", "10", *extra],
                           capture_output=True, text=True, check=True).stdout
        print(f"{n:8d} {per / 1e3:7.1f}k {float(t.split()[1]) / 1e3:8.2f} {nf / 1e3:8.1f}k",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
