"""3. End-to-end experiments at a stated accuracy (1e-4 m tip position against CVODES at
1e-10): our compiled fixed-step run, CVODES on the same model, scipy's solve_ivp on the
compiled right-hand side, and a Python loop over compiled step calls."""
import numpy as np
import pytest

from benchsupport import ACCURACY, CVODES_TOL, OURS, OURS_ADAPTIVE, RUNS, SOLVE_IVP_TOL
from contirobot_casadi.drivers import AdaptiveSettings
from contirobot_casadi.experiments import run_experiment
from contirobot_casadi.simulation import (SimOptions, compile_loop, cvodes_integrators,
                                          run_integrators, simulate, switch_segments)


def _record(benchmark, scenario, method, err, **info):
    benchmark.group = f"experiment {scenario.name}"
    benchmark.extra_info.update(experiment=scenario.name, method=method, tip_error_m=err, **info)
    assert err < ACCURACY, f"{method} missed the accuracy: {err:.2e} m"


def test_ours_compiled_fixed_step(benchmark, scenario):
    # sdirk3, not the experiments' sdirk3_id: at these large steps with one Newton
    # iteration the second-order form misses 1e-4 m (BENCHMARKS.md, step cost).
    opt = SimOptions(method="sdirk3", log_dt=scenario.log_dt, chunk=1000, **OURS[scenario.name])
    cl = compile_loop(scenario.loop, opt)
    run = lambda: simulate(cl, scenario.exp.duration, scenario.s0, scenario.params)  # noqa
    res = benchmark(run)
    _record(benchmark, scenario, "ours_sdirk3", scenario.tip_error(res.x[:, 3:]),
            dt=opt.dt, newton_iters=opt.newton_iters)


@pytest.mark.parametrize("outputs", ["all", "task", None], ids=["result", "task", "states"])
def test_ours_adaptive(benchmark, scenario, outputs):
    """esdirk3: step-size control in the compiled loop.  ``result``: simulate(), the whole
    SimResult with loop_outputs at every log sample, as the fixed-step benchmark;
    ``task``: simulate(outputs="task"), the SimResult without tau (what the metrics
    read); ``states``: the C driver's states only, what test_cvodes times."""
    opt = SimOptions(method="esdirk3", dt=scenario.options.dt, log_dt=scenario.log_dt,
                     chunk=100000, **OURS_ADAPTIVE[scenario.name])
    cl = compile_loop(scenario.loop, opt)
    if outputs:
        res = benchmark(simulate, cl, scenario.exp.duration, scenario.s0, scenario.params,
                        outputs=outputs)
        tips, meta = res.x[:, 3:], res.meta
        stats = {k: meta[k] for k in ("steps", "rejected_steps", "newton_failures", "rhs_calls",
                                      "jacobian_calls", "factorizations")}
    else:
        n_log = int(round(scenario.exp.duration / scenario.log_dt))
        breaks = sorted({t for w in scenario.loop.environment.walls for t in w.switch_times
                         if 0 < t < scenario.exp.duration})
        settings = AdaptiveSettings(rtol=opt.rtol, atol=opt.atol)
        ts0 = np.concatenate([[0.0], scenario.s0])
        out = benchmark(cl.adaptive, ts0, scenario.params, scenario.log_dt, 0, n_log, opt.dt,
                        settings, breaks, False)
        assert out[4]["status"] == 0 and out[0].shape[1] == n_log
        tips = scenario.tips(np.vstack([scenario.s0, out[0][1:].T]))
        stats = dict(out[4])
    _record(benchmark, scenario, "ours_esdirk3" + {"all": "", "task": "_task", None: "_states"}[
        outputs], scenario.tip_error(tips), rtol=opt.rtol, atol=opt.atol, **stats)


@pytest.mark.parametrize("outputs", ["all", "task"])
def test_run_experiment_adaptive(benchmark, scenario, outputs):
    """Issue #12's target 1 as its user meets it: ``run_experiment`` end to end (set-up of
    the loop from the experiment, the compiled loop looked up, the run, the metrics) at
    the adaptive settings of test_ours_adaptive; ``task``: its ``outputs="task"`` run
    setting, every metric without logging tau."""
    name = scenario.name
    kw = dict(integrator="esdirk3", log_dt=scenario.log_dt, outputs=outputs,
              **OURS_ADAPTIVE[name])
    run_experiment(name, RUNS[name], **kw)  # compiled once, outside the timing
    res = benchmark(run_experiment, name, RUNS[name], **kw)
    assert res.metrics["peak_force_N"] > 0  # a whole run, to the wall
    _record(benchmark, scenario, "ours_esdirk3_run_experiment" + ("_task" if outputs == "task"
                                                                  else ""),
            scenario.tip_error(res.x[:, 3:]), rtol=kw["rtol"], atol=kw["atol"])


@pytest.mark.parametrize("jit", [False, True], ids=["vm", "jit"])
def test_cvodes(benchmark, scenario, jit):
    """CasADi's CVODES on the same closed loop, built once (not timed), restarted at the
    wall switch; ``jit`` compiles its right-hand side and Jacobian to C first."""
    tol = CVODES_TOL[scenario.name]
    _, integrators = cvodes_integrators(scenario.loop, scenario.exp.duration, scenario.log_dt,
                                        tol, jit=jit)
    states = benchmark(run_integrators, integrators, scenario.s0, scenario.params)
    tips = scenario.tips(states)
    _record(benchmark, scenario, "cvodes_jit" if jit else "cvodes", scenario.tip_error(tips),
            tol=tol)


@pytest.mark.parametrize("method", ["BDF", "Radau", "LSODA"])
def test_scipy_solve_ivp(benchmark, scenario, method):
    scipy = pytest.importorskip("scipy.integrate")
    fns = scenario.compiled_functions()
    rhs, jac, prm = fns["rhs"], fns["rhs_jac"], scenario.params
    tol = SOLVE_IVP_TOL[scenario.name]

    zero = np.zeros(1)

    def f(t, s):  # the unchecked path reads arrays in place and returns reused buffers
        return rhs.call_unchecked(np.array([t]), s, zero, prm)[0][:, 0].copy()

    def j(t, s):
        return jac.call_unchecked(np.array([t]), s, zero, prm)[0].copy()

    def run():
        _, segs = switch_segments(scenario.loop, scenario.exp.duration, scenario.log_dt)
        states, y = [scenario.s0], scenario.s0
        for a, b, ts in segs:
            sol = scipy.solve_ivp(f, (a, b), y, method=method, t_eval=ts, rtol=tol,
                                  atol=tol * 1e-2, jac=j)
            states.extend(sol.y.T)
            y = sol.y[:, -1]
        return np.array(states)

    states = benchmark.pedantic(run, rounds=2, iterations=1)
    tips = scenario.tips(states)
    _record(benchmark, scenario, f"solve_ivp_{method}", scenario.tip_error(tips), tol=tol)


def test_python_loop_over_compiled_steps(benchmark, scenario):
    step = scenario.compiled_functions()["step"]
    dt = OURS[scenario.name]["dt"]
    per_log = int(round(scenario.log_dt / dt))
    n_logs = int(round(scenario.exp.duration / scenario.log_dt))
    prm = scenario.params

    zero, h = np.zeros(1), np.array([dt])

    def run():
        ts = np.concatenate([[0.0], scenario.s0])
        out = [ts]
        for _ in range(n_logs):
            for _ in range(per_log):
                # copy: the output buffer must not be the next call's input
                ts = step.call_unchecked(ts, zero, prm, h)[0][:, 0].copy()
            out.append(ts)
        return np.array(out)

    states = benchmark.pedantic(run, rounds=2, iterations=1)
    tips = scenario.tips(np.asarray(states)[:, 1:])  # drop the time column
    _record(benchmark, scenario, "python_loop_sdirk3", scenario.tip_error(tips), dt=dt)
