"""3b. Sampled-data control at 1 kHz (zero-order hold), at 1e-4 m tip accuracy.

The digital controller runs at every 1 ms tick: its torque is held over the tick and its
own state advanced by forward Euler (SimOptions.control_rate; runtime/loop_run.c).  Ours:
the compiled loop's plant steps between ticks.  CVODES with ``jit``: restarted at every
tick from the held torque, as a variable-step solver is at each sample hit of a discrete
controller (Simulink's behaviour); the tick function (controller + integrator call) is a
CasADi function folded over a log interval, so no Python runs between ticks.  Accuracy:
max tip-position error over the log grid against the same sampled-data loop with CVODES
at 1e-9, asserted here.  Slow (the tight references take minutes): ``-m slow``.
"""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from benchsupport import ACCURACY, SAMPLED
from contirobot_casadi.experiments import setup
from contirobot_casadi.simulation import SimOptions, compile_loop, simulate

#: Control rate [Hz] and log interval [s] of the benchmark.
RATE = 1000.0
LOG_DT = 0.1
#: CVODES's tolerance for the reference: far below the 1e-4 m asserted; at 1e-10 the
#: reference of B impedance_force alone took 283 s on this machine.
REFERENCE_TOL = 1e-9


class SampledCase:
    """One controller of A or B under 1 kHz sampled-data control, and its tight reference."""

    def __init__(self, exp: str, ctrl: str) -> None:
        self.name, self.ctrl = exp, ctrl
        self.exp, self.loop, _, _ = setup(exp, ctrl)
        self.s0 = self.loop.initial_state(self.exp.q0)
        self.params = self.loop.param_vector()
        self.duration = SAMPLED[exp]["duration"]
        self.n_logs = int(round(self.duration / LOG_DT))
        self.ticks_per_log = int(round(LOG_DT * RATE))
        self.reference = self.tips(self.cvodes_states(REFERENCE_TOL, jit=True))

    def cvodes_block(self, tol: float, jit: bool) -> ca.Function:
        """``block(ts, P) -> ts`` over one log interval: ticks of controller + CVODES."""
        fns, nq = self.loop.functions, self.loop.model.nq
        period = 1.0 / RATE
        plant = fns["plant"]
        tau_t, sp, tl = ca.SX.sym("t0"), ca.SX.sym("s", 2 * nq), ca.SX.sym("t")
        tau, prm = ca.SX.sym("tau", nq), ca.SX.sym("P", plant.size1_in(3))
        dae = {"x": sp, "t": tl, "p": ca.vertcat(tau_t, tau, prm),
               "ode": plant(tau_t + tl, sp, tau, prm)}
        opts = {"abstol": tol, "reltol": tol, "max_num_steps": 10 ** 6}
        if jit:
            opts.update(jit=True, compiler="shell", jit_options={"flags": ["-O1"]})
        integ = ca.integrator("tick_cvodes", "cvodes", dae, 0.0, period, opts)
        ts, p_mx = ca.MX.sym("ts", 1 + self.loop.ns), ca.MX.sym("P", prm.size1())
        tau_k, zdot = fns["control"](ts[0], ts[1:], p_mx)
        xf = integ(x0=ts[1:1 + 2 * nq], p=ca.vertcat(ts[0], tau_k, p_mx))["xf"]
        # the time re-quantised to the tick grid, as the compiled loop does
        nxt = ca.vertcat(ca.floor(ts[0] / period + 0.5) * period + period, xf,
                         ts[1 + 2 * nq:] + period * zdot)
        return _fold(ca.Function("tick", [ts, p_mx], [nxt]), self.ticks_per_log)

    def cvodes_states(self, tol: float, jit: bool = True) -> np.ndarray:
        return run_blocks(self.cvodes_block(tol, jit), self.s0, self.params, self.n_logs)

    def tips(self, states: np.ndarray) -> np.ndarray:
        """Tip positions (N, 3) [m] of loop states (N, ns), whose first entries are xi."""
        fk, nq, p = self.loop.model.functions["fk_xi"], self.loop.model.nq, self.loop.model.p
        return np.array([np.asarray(fk(s[:nq], p)).ravel()[-3:] for s in states])

    def tip_error(self, tips: np.ndarray) -> float:
        """Max |tip - reference| over the log grid [m]; ``tips`` is (N, 3)."""
        return float(np.abs(np.asarray(tips) - self.reference).max())


def _fold(tick: ca.Function, n: int) -> ca.Function:
    """``n`` ticks in one function (fold: a loop in CasADi's virtual machine)."""
    ts, prm = ca.MX.sym("ts", tick.size1_in(0)), ca.MX.sym("P", tick.size1_in(1))
    step = ca.Function("acc", [ts, prm], [tick(ts, prm)])
    folded = step.mapaccum("block", n, [0], [0])
    out = folded(ts, ca.repmat(prm, 1, n))
    return ca.Function("block", [ts, prm], [out[:, -1]])


def run_blocks(block: ca.Function, s0: np.ndarray, params: np.ndarray, n_logs: int
               ) -> np.ndarray:
    """States ``s`` on the log grid (n_logs + 1, ns), ``s0`` first."""
    ts = np.concatenate([[0.0], s0])
    rows = [ts]
    for _ in range(n_logs):
        ts = np.array(block(ts, params)).ravel()
        rows.append(ts)
    return np.array(rows)[:, 1:]


_CASES: dict = {}


def case(exp: str, ctrl: str) -> SampledCase:
    if (exp, ctrl) not in _CASES:
        _CASES[exp, ctrl] = SampledCase(exp, ctrl)
    return _CASES[exp, ctrl]


def _record(benchmark, c: SampledCase, method: str, err: float, **info) -> None:  # noqa: ANN001
    benchmark.group = f"sampled {c.name} {c.ctrl}"
    benchmark.extra_info.update(experiment=c.name, controller=c.ctrl, sampled=True,
                                method=method, tip_error_m=err, control_rate=RATE, **info)
    assert err < ACCURACY, f"{method} missed the accuracy: {err:.2e} m"


RUNS = [(e, c) for e in SAMPLED for c in SAMPLED[e]["controllers"]]


@pytest.mark.slow
@pytest.mark.parametrize("exp,ctrl,ours", [(e, c, o) for e, c in RUNS
                                           for o in SAMPLED[e]["ours"]],
                         ids=lambda v: (v["method"] + (f"_reuse{v['newton_reuse']}"
                                                       if "newton_reuse" in v else ""))
                         if isinstance(v, dict) else str(v))
def test_sampled_ours(benchmark, exp, ctrl, ours):
    c = case(exp, ctrl)
    opt = SimOptions(control_rate=RATE, log_dt=LOG_DT, chunk=c.n_logs, **ours)
    cl = compile_loop(c.loop, opt)
    res = benchmark.pedantic(simulate, (cl, c.duration, c.s0, c.params), rounds=3,
                             iterations=1)
    _record(benchmark, c, "ours_" + opt.method, c.tip_error(res.x[:, -3:]), dt=opt.dt,
            newton_iters=opt.newton_iters, newton_reuse=opt.newton_reuse)


@pytest.mark.slow
@pytest.mark.parametrize("exp,ctrl,tol", [(e, c, t) for e, c in RUNS
                                          for t in SAMPLED[e]["cvodes_tol"]])
def test_sampled_cvodes_jit(benchmark, exp, ctrl, tol):
    """One round: a run takes 20-80 s here (at 1e-3 no faster than at 1e-5: at every
    restart CVODES starts again from order 1 and a tiny step)."""
    c = case(exp, ctrl)
    block = c.cvodes_block(tol, jit=True)
    states = benchmark.pedantic(run_blocks, (block, c.s0, c.params, c.n_logs), rounds=1,
                                iterations=1)
    _record(benchmark, c, "cvodes_jit_restarted", c.tip_error(c.tips(states)), tol=tol)
