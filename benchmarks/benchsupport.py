"""Settings and helpers of the benchmark suite (fixtures are in conftest.py).

"""
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np

from contirobot_casadi import codegen
from contirobot_casadi.compiled import CompiledFunction, load_build
from contirobot_casadi.experiments import setup
from contirobot_casadi.integrators import step_function
from contirobot_casadi.simulation import reference_solution

ROOT = Path(__file__).resolve().parents[1]

#: The accuracy every end-to-end figure is reached at: max tip-position error
#: against CVODES at 1e-10 over the run [m].
ACCURACY = 1e-4
#: Settings that reach ACCURACY, found by a sweep (each benchmark asserts it).
OURS = {"A": {"dt": 0.05, "newton_iters": 1}, "B": {"dt": 0.02, "newton_iters": 1}}
CVODES_TOL = {"A": 1e-3, "B": 1e-3}   # the loosest decade that reaches ACCURACY
#: esdirk3, the adaptive compiled loop (test_ours_adaptive): the loosest rtol decade that
#: reaches ACCURACY, atol = rtol / 100, from a sweep (adaptive_sweep.py); its first step
#: is the experiment's dt.
#: Per loop the suite runs (RUNS), as CVODES gets its own loosest decade (CVODES_TOL):
#: A compliance 8.4e-5 m at 1e-2, B impedance_force 5.5e-5 m at 1e-1 (BENCHMARKS.md §3e;
#: A impedance, not run here, misses at 1e-2).
OURS_ADAPTIVE = {"A": {"rtol": 1e-2, "atol": 1e-4}, "B": {"rtol": 1e-1, "atol": 1e-3}}
SOLVE_IVP_TOL = {"A": 1e-2, "B": 1e-2}  # likewise (rtol; atol = rtol / 100)
RUNS = {"A": "compliance", "B": "impedance_force"}
LOG_DT = {"A": 0.1, "B": 0.02}
#: Sampled-data control at 1 kHz (test_bench_sampled.py): the controllers run, the
#: simulated time [s], our settings and the CVODES tolerances timed (each must reach
#: ACCURACY, asserted there).  Only B's impedance_force loop stays stable under a 1 kHz
#: zero-order hold: A's compliance loop has a mode at ~3.6e4 1/s (docs/MODEL.md; lambda T
#: = 36 at 1 ms) and diverged within 0.1 s, B's admittance loop diverged within 0.1 s in
#: ours and CVODES at 1e-3 and 1e-5 ended 3.5 and 5 cm from the 1e-9 reference.
SAMPLED = {"B": {"controllers": ("impedance_force",), "duration": 20.0,
                 "ours": ({"dt": 1e-3, "method": "sdirk3", "newton_iters": 1},
                          {"dt": 1e-3, "method": "sdirk3_id", "newton_iters": 1},
                          # the Newton matrix kept over 4 / 8 ticks (SimOptions.newton_reuse)
                          {"dt": 1e-3, "method": "sdirk3_id", "newton_iters": 1,
                           "newton_reuse": 4},
                          {"dt": 1e-3, "method": "sdirk3_id", "newton_iters": 1,
                           "newton_reuse": 8},
                          # two stages instead of three (integrators: sdirk2_id)
                          {"dt": 1e-3, "method": "sdirk2_id", "newton_iters": 1,
                           "newton_reuse": 8}),
                 "cvodes_tol": (1e-3, 1e-5)}}


def c_ns_per_call(exe, library, function, calls=200000, prefix="contirobot"):
    out = subprocess.run([str(exe), str(library), prefix, function, str(calls)],
                         capture_output=True, text=True, check=True).stdout
    return float(out.split()[1])


class Scenario:
    """One end-to-end case: its loop, initial state, log grid and tight reference."""

    def __init__(self, name):
        self.name = name
        self.exp, self.loop, self.options, _ = setup(name, RUNS[name])
        self.s0 = self.loop.initial_state(self.exp.q0)
        self.params = self.loop.param_vector()
        self.log_dt = LOG_DT[name]
        self.reference = reference_solution(self.loop, self.exp.duration, self.s0, self.log_dt,
                                            tol=1e-10)

    def tips(self, states):
        """Tip positions (N, 3) [m] of loop states (N, ns), whose first entries are xi."""
        model = self.loop.model
        fk = model.functions["fk_xi"]
        nq = model.nq
        return np.array([np.asarray(fk(s[:nq], model.p)).ravel()[3:] for s in states])

    def tip_error(self, x_tip):
        """Max |tip position - reference| over the log grid [m]; x_tip is (N, 3)."""
        return float(np.abs(np.asarray(x_tip) - self.reference.x[:, 3:]).max())

    def compiled_functions(self):
        """rhs, its Jacobian and one sdirk3 step as a C library, for scipy and a Python loop."""
        rhs = self.loop.functions["rhs"]
        t, s, u, p = rhs.sx_in()
        jac = ca.Function("rhs_jac", [t, s, u, p], [ca.jacobian(rhs(t, s, u, p), s)])
        step = step_function(rhs, "sdirk3", OURS[self.name]["newton_iters"])
        code = codegen.generate({"rhs": rhs, "rhs_jac": jac, "step": step},
                                f"bench_{self.name.lower()}")
        res = codegen.build(code)
        lib = load_build(res)[1]  # by content: never a stale library of the same name
        return {n: CompiledFunction(lib, f"bench_{self.name.lower()}_{n}")
                for n in ("rhs", "rhs_jac", "step")}
