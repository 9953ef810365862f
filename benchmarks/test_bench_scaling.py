"""2. Scaling with the number of sections: per-call cost, build time, generated code size."""
import time

import pytest

from benchsupport import c_ns_per_call
from contirobot_casadi import RobotParams, build_model, codegen

SECTIONS = [1, 2, 4, 8]


@pytest.mark.parametrize("n", [pytest.param(n, marks=pytest.mark.slow) if n >= 4 else n
                               for n in SECTIONS])  # 4 and 8 sections: minutes to derive and compile
def test_scaling(benchmark, c_bench, tmp_path, n):
    info = {}

    def run():
        t0 = time.perf_counter()
        model = build_model(RobotParams.uniform(n))
        # the model derives its functions on first use, so generating the C is what derives
        # them: timed together (build_model alone takes milliseconds)
        code = codegen.generate_model(model)
        t1 = time.perf_counter()
        # A timed run compiles afresh (build_s is a figure); with --benchmark-disable (the
        # test suite) the compile cache serves, so a run after the first compiles nothing.
        fresh = not benchmark.disabled
        res = codegen.build(code, tmp_path / f"n{n}" if fresh else None, force=fresh)
        info.update(derive_generate_s=t1 - t0, build_s=res.seconds,
                    code_bytes=sum(len(s) for s in code.sources.values()),
                    fd_instructions=model.functions["forward_dynamics"].n_instructions(),
                    fd_ns=c_ns_per_call(c_bench, res.library, "forward_dynamics", 20000),
                    m_ns=c_ns_per_call(c_bench, res.library, "mass_matrix", 20000))

    benchmark.pedantic(run, rounds=1, iterations=1)
    benchmark.group = "scaling"
    benchmark.extra_info.update(sections=n, **info)
    assert info["fd_ns"] > 0
