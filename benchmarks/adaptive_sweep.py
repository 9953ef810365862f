"""esdirk3, the adaptive compiled loop, against CVODES with jit end to end on the paper's loops.

    python benchmarks/adaptive_sweep.py [--rounds N] [--loops A/compliance,...]

Per loop: the tip error against CVODES at 1e-10 of esdirk3 at rtol 1e-1 ... 1e-4 (atol =
rtol / 100) and of CVODES with jit at tol 1e-2 ... 1e-5; each one's loosest decade that
reaches ACCURACY (1e-4 m); then, alternating in one process, N rounds of

* ``ours``: simulate() with esdirk3 at its decade (the whole SimResult: loop_outputs at
  every log sample, as the fixed-step benchmark),
* ``ours states``: the C driver alone, states only (what the CVODES timing covers),
* ``driver``: the C driver with loop_outputs at every sample (``ours`` less Python),
* ``cvodes``: run_integrators at its decade (states only, the benchmark's test_cvodes),
* ``cvodes result``: the same, then the SimResult ours returns: ``loop_outputs`` at every
  sample through a jit-compiled CasADi map (the compiler flags of CVODES's jit) and
  ``result_from_log`` (what a CVODES user does to get forces and torques),
* ``fixed``: simulate() with the fixed-step sdirk3 benchmark settings (benchsupport.OURS),
* ``run_experiment``, ``run_experiment task``: issue #12's target 1 as a user meets it,
  ``run_experiment`` end to end (set-up, run, metrics) at ours' decade, with every output
  and with ``outputs="task"`` (x, x_d, f_ext and every metric, no tau),

and prints medians, ratios (CVODES time / ours) and our step statistics as a markdown table.
A machine shared with other jobs makes single times noisy; the ratios are taken within
one round and their median reported.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent), str(HERE)]  # this checkout's package, not an installed one

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

from benchsupport import ACCURACY, LOG_DT, OURS  # noqa: E402
from contirobot_casadi.drivers import AdaptiveSettings  # noqa: E402
from contirobot_casadi.experiments import run_experiment, setup  # noqa: E402
from contirobot_casadi.results import SimulationDiverged, result_from_log  # noqa: E402
from contirobot_casadi.simulation import (SimOptions, compile_loop, cvodes_integrators,  # noqa: E402
                                          reference_solution, run_integrators, simulate)

RTOLS = (1e-1, 1e-2, 1e-3, 1e-4)
CVODES_TOLS = (1e-2, 1e-3, 1e-4, 1e-5)


class Loop:
    def __init__(self, exp_name: str, ctrl: str) -> None:
        self.name = f"{exp_name}/{ctrl}"
        self.exp_name, self.ctrl = exp_name, ctrl
        self.exp, self.loop, self.options, _ = setup(exp_name, ctrl)
        self.s0 = self.loop.initial_state(self.exp.q0)
        self.params = self.loop.param_vector()
        self.log_dt = LOG_DT[exp_name]
        self.n_log = int(round(self.exp.duration / self.log_dt))
        self.breaks = sorted({t for w in self.loop.environment.walls for t in w.switch_times
                              if 0 < t < self.exp.duration})
        self.ref = reference_solution(self.loop, self.exp.duration, self.s0, self.log_dt,
                                      tol=1e-10).x[:, 3:]
        self.fixed = OURS[exp_name]

    def tip_error_states(self, states: np.ndarray) -> float:
        fk, nq, p = self.loop.model.functions["fk_xi"], self.loop.model.nq, self.loop.model.p
        fkm = fk.map(states.shape[0])
        tips = np.array(fkm(states[:, :nq].T, p)).T[:, 3:]
        return float(np.abs(tips - self.ref).max())

    def ours(self, rtol: float) -> tuple:
        opt = SimOptions(method="esdirk3", dt=self.options.dt, log_dt=self.log_dt, chunk=100000,
                         rtol=rtol, atol=rtol / 100)
        return opt, compile_loop(self.loop, opt)

    def run_states(self, cl, opt, outputs: bool = False) -> tuple:  # noqa: ANN001
        ts0 = np.concatenate([[0.0], self.s0])
        return cl.adaptive(ts0, self.params, self.log_dt, 0, self.n_log, opt.dt,
                           AdaptiveSettings(rtol=opt.rtol, atol=opt.atol), self.breaks, outputs)


    def cvodes_result(self, integrators: list) -> "callable":  # noqa: F821
        """CVODES's states, then the outputs and SimResult ours returns (a compiled map)."""
        outs = self.loop.functions["outputs"]
        n = self.n_log + 1
        t, s, p = (ca.MX.sym(outs.name_in(i), outs.sparsity_in(i).size1(), n) for i in range(3))
        omap = ca.Function("outputs_map", [t, s, p], [ca.vertcat(*outs.map(n)(t, s, p))],
                           {"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O1"]}})
        grid = np.arange(n) * self.log_dt
        p_rep = np.tile(self.params[:, None], (1, n))

        def run():  # noqa: ANN202
            sa = run_integrators(integrators, self.s0, self.params)
            y = np.array(omap(grid[None, :], sa.T, p_rep)).T
            return result_from_log(self.loop, np.hstack([grid[:, None], sa]), y)
        return run


def _timed(fn) -> float:  # noqa: ANN001
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--loops",
                    default="A/compliance,A/impedance,B/impedance_force,B/admittance")
    args = ap.parse_args()
    rows = []
    for spec in args.loops.split(","):
        lp = Loop(*spec.split("/"))
        ours = None
        for rtol in RTOLS:
            opt, cl = lp.ours(rtol)
            res = simulate(cl, lp.exp.duration, lp.s0, lp.params)
            err = float(np.abs(res.x[:, 3:] - lp.ref).max())
            print(f"{lp.name}: esdirk3 rtol {rtol:.0e}: {err:.2e} m, {res.meta['steps']} steps",
                  flush=True)
            if err <= ACCURACY:
                ours = (rtol, opt, cl, err, res.meta)
                break
        cv = None
        for tol in CVODES_TOLS:
            _, integ = cvodes_integrators(lp.loop, lp.exp.duration, lp.log_dt, tol, jit=True)
            err = lp.tip_error_states(run_integrators(integ, lp.s0, lp.params))
            print(f"{lp.name}: cvodes jit tol {tol:.0e}: {err:.2e} m", flush=True)
            if err <= ACCURACY:
                cv = (tol, integ, err)
                break
        fixed_opt = SimOptions(method="sdirk3", log_dt=lp.log_dt, chunk=100000, **lp.fixed)
        fixed_cl = compile_loop(lp.loop, fixed_opt)
        try:  # the fixed step at the suite's loose settings: inaccurate, or diverging
            fixed_res = simulate(fixed_cl, lp.exp.duration, lp.s0, lp.params)
            fixed_err = float(np.abs(fixed_res.x[:, 3:] - lp.ref).max())
        except SimulationDiverged as exc:
            print(f"{lp.name}: fixed sdirk3 {lp.fixed}: {exc}", flush=True)
            fixed_cl, fixed_err = None, float("inf")
        if ours is None or cv is None:
            print(f"{lp.name}: no decade reached {ACCURACY:g} m", flush=True)
            continue
        rtol, opt, cl, err, meta = ours
        out = lp.run_states(cl, opt)
        err_states = lp.tip_error_states(np.vstack([lp.s0, out[0][1:].T]))
        assert err_states <= ACCURACY, err_states
        run_kw = dict(integrator="esdirk3", log_dt=lp.log_dt, rtol=rtol, atol=rtol / 100)
        for o in ("all", "task"):
            r = run_experiment(lp.exp_name, lp.ctrl, outputs=o, **run_kw)
            assert float(np.abs(r.x[:, 3:] - lp.ref).max()) <= ACCURACY, (lp.name, o)
        cv_result = lp.cvodes_result(cv[1])
        cres = cv_result()
        assert float(np.abs(cres.x[:, 3:] - lp.ref).max()) <= ACCURACY
        fns = {"ours": lambda: simulate(cl, lp.exp.duration, lp.s0, lp.params),
               "states": lambda: lp.run_states(cl, opt),
               "driver": lambda: lp.run_states(cl, opt, True),
               "cvodes": lambda: run_integrators(cv[1], lp.s0, lp.params),
               "cvodes_result": cv_result,
               **({} if fixed_cl is None else {
                   "fixed": lambda: simulate(fixed_cl, lp.exp.duration, lp.s0, lp.params)}),
               "run_exp": lambda: run_experiment(lp.exp_name, lp.ctrl, **run_kw),
               "run_exp_task": lambda: run_experiment(lp.exp_name, lp.ctrl, outputs="task",
                                                      **run_kw)}
        times: dict[str, list[float]] = {k: [] for k in fns}
        for _ in range(args.rounds):
            for k, fn in fns.items():
                times[k].append(_timed(fn))
        t = {k: np.array(v) for k, v in times.items()}
        med = {k: float(np.median(v)) for k, v in t.items()}
        rows.append((lp.name, rtol, err, cv[0], cv[2], med,
                     float(np.median(t["cvodes"] / t["ours"])),
                     float(np.median(t["cvodes"] / t["states"])),
                     float(np.median(t["cvodes_result"] / t["ours"])), meta, fixed_err,
                     float(np.median(t["fixed"] / t["ours"])) if "fixed" in t else None,
                     float(np.median(t["cvodes"] / t["run_exp"])),
                     float(np.median(t["cvodes"] / t["run_exp_task"]))))
        print(rows[-1], flush=True)
    print()
    print("| loop | esdirk3 rtol (tip error) | CVODES jit tol (tip error) | ours, result | "
          "C driver with outputs | ours, states | CVODES jit | CVODES jit, result | "
          "CVODES states / ours (result, states) | CVODES result / ours result | "
          "fixed sdirk3 / ours | steps (rejected, Newton failures) | rhs, Jacobian, LU | "
          "run_experiment (all, task) | CVODES states / run_experiment (all, task) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for (name, rtol, err, tol, cerr, med, r_res, r_st, r_eq, m, ferr, r_fix, r_run,
         r_task) in rows:
        print(f"| {name} | {rtol:.0e} ({err:.1e} m) | {tol:.0e} ({cerr:.1e} m) | "
              f"{med['ours'] * 1e3:.2f} ms | {med['driver'] * 1e3:.2f} ms | "
              f"{med['states'] * 1e3:.2f} ms | "
              f"{med['cvodes'] * 1e3:.2f} ms | {med['cvodes_result'] * 1e3:.2f} ms | "
              f"{r_res:.2f}×, {r_st:.2f}× | {r_eq:.2f}× | "
              f"{'diverged' if r_fix is None else f'{r_fix:.1f}× ({ferr:.1e} m)'} | "
              f"{m['steps']} ({m['rejected_steps']}, {m['newton_failures']}) | "
              f"{m['rhs_calls']}, {m['jacobian_calls']}, {m['factorizations']} | "
              f"{med['run_exp'] * 1e3:.2f}, {med['run_exp_task'] * 1e3:.2f} ms | "
              f"{r_run:.2f}×, **{r_task:.2f}×** |")


if __name__ == "__main__":
    main()
