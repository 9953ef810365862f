"""The adaptive ESDIRK3 method: its tableau, its C driver on linear systems with closed-form
solutions, and the paper's loops against the tight CVODES reference."""
import dataclasses

import casadi as ca
import numpy as np
import pytest
from tolerances import EXACT, SIM_POSITION

from contirobot_casadi import codegen
from contirobot_casadi.compiled import load_build
from contirobot_casadi.drivers import AdaptiveRunner, AdaptiveSettings, OutputsRunner
from contirobot_casadi.embedded import driver_source
from contirobot_casadi.integrators import ESDIRK3, METHODS

scipy_linalg = pytest.importorskip("scipy.linalg")

NS = 3  # harness: s = [q (1); qd (1); z (1)], outputs y = [s0; s1; s2; t]


# --------------------------------------------------------------------------- tableau
def test_tableau_order_conditions_from_the_published_numbers():
    A, b, bh, c = (np.array(x, dtype=float) for x in (ESDIRK3.A, ESDIRK3.b, ESDIRK3.bhat,
                                                      ESDIRK3.c))
    assert np.allclose(A.sum(axis=1), c, atol=EXACT, rtol=0)       # row sums
    assert np.allclose(A[-1], b, atol=0, rtol=0)                     # stiffly accurate
    assert np.all(A[0] == 0) and np.all(np.triu(A, 1) == 0)          # explicit first, DIRK
    assert np.allclose(np.diag(A)[1:], ESDIRK3.gamma, atol=0, rtol=0)
    for w, conds in ((b, [(np.ones(4), 1), (c, 1 / 2), (c ** 2, 1 / 3), (A @ c, 1 / 6)]),
                     (bh, [(np.ones(4), 1), (c, 1 / 2)])):
        for v, want in conds:
            assert abs(w @ v - want) < EXACT
    assert abs(bh @ c ** 2 - 1 / 3) > 1e-3, "the embedded method must be of order 2 only"
    # R(z) = det(I - z A + z 1 b^T) / det(I - z A): polynomials of degree <= 4 (the
    # denominator (1 - z gamma)^3, degree 3), their coefficients from 5 exact-enough
    # samples.  L-stability, R(inf) = 0: the numerator's degree is below 3.
    zs = np.arange(-2.0, 3.0)
    num = [np.linalg.det(np.eye(4) - z * A + z * np.outer(np.ones(4), b)) for z in zs]
    den = [np.linalg.det(np.eye(4) - z * A) for z in zs]
    pn, pd = np.polyfit(zs, num, 4), np.polyfit(zs, den, 4)  # highest power first
    assert abs(pd[1] + ESDIRK3.gamma ** 3) < EXACT * 1e3     # -gamma^3 z^3
    assert abs(pn[0]) < EXACT * 1e3 and abs(pn[1]) < EXACT * 1e3, pn
    # and A-stable along the imaginary axis: |R(iy)| <= 1
    for y in np.logspace(-2, 4, 60):
        z = 1j * y
        r = 1 + z * b @ np.linalg.solve(np.eye(4) - z * A, np.ones(4))
        assert abs(r) <= 1 + 1e-12
    assert abs(METHODS["esdirk3"] - ESDIRK3.order) == 0


# --------------------------------------------------------------------------- harness
def _symbols():
    """``t``, ``s`` (NS) and ``P`` (NS^2 + NS + 1) of the hand-made systems."""
    return ca.SX.sym("t"), ca.SX.sym("s", NS), ca.SX.sym("P", NS * NS + NS + 1)


def _driver_library(name, t, s, p, f, tmp_path_factory):
    """The adaptive C driver compiled with ``loop_rhs = f(t, s, P)``, its Jacobian and
    ``loop_outputs = (s0, s1, s2, t)``, as a runner."""
    return AdaptiveRunner(_driver_build(name, t, s, p, f, tmp_path_factory), name, NS, 4)


def _driver_build(name, t, s, p, f, tmp_path_factory):
    """The loaded library of :func:`_driver_library` (``loop_task_outputs = (s0, s1, s2)``)."""
    fns = {"loop_rhs": ca.Function("loop_rhs", [t, s, p], [f]),
           "loop_jacobian": ca.Function("loop_jacobian", [t, s, p],
                                        [f, ca.densify(ca.jacobian(f, s))]),
           "loop_outputs": ca.Function("loop_outputs", [t, s, p], [s[0], s[1], s[2], t]),
           "loop_task_outputs": ca.Function("loop_task_outputs", [t, s, p], [s[0], s[1], s[2]])}
    code = codegen.generate(fns, name)
    sources = dict(code.sources)
    sources[f"{name}_loop_run_adaptive.c"] = driver_source(name, NS, 1, 1, 1, adaptive=True)
    code = dataclasses.replace(code, sources=sources,
                               digest=codegen.code_digest(code.header, sources, code.digest))
    res = codegen.build(code, tmp_path_factory.mktemp(name))
    return load_build(res)[1]


def _linear_library(tmp_path_factory):
    """The C driver on ``ds/dt = M s + g [t >= t_s]``, ``P = [M (column-major); g; t_s]``."""
    t, s, p = _symbols()
    m = ca.reshape(p[:NS * NS], NS, NS)
    g = p[NS * NS:NS * NS + NS]
    f = ca.mtimes(m, s) + ca.if_else(t >= p[-1], 1.0, 0.0) * g
    return _driver_library("ada", t, s, p, f, tmp_path_factory)


@pytest.fixture(scope="module")
def runner(tmp_path_factory):
    return _linear_library(tmp_path_factory)


def test_outputs_log_evaluates_either_outputs_at_many_rows(tmp_path_factory):
    # The harness's outputs are its own inputs: (s0, s1, s2, t), the task ones (s0, s1, s2).
    t, s, p = _symbols()
    out = OutputsRunner(_driver_build("outl", t, s, p, -s, tmp_path_factory), "outl", NS, 4, 1)
    rows = np.random.default_rng(3).normal(size=(7, 1 + NS))
    prm = np.zeros(NS * NS + NS + 1)
    assert np.array_equal(out(rows, prm), np.hstack([rows[:, 1:], rows[:, :1]]))
    assert np.array_equal(out(rows, prm, task=True), rows[:, 1:])
    assert np.array_equal(out(rows[2], prm, task=True), rows[2:3, 1:])  # one row
    assert out(rows[:0], prm).shape == (0, 4)
    with pytest.raises(ValueError, match=r"ts_log must have 4 columns \[t; s\], got 3"):
        out(rows[:, 1:], prm)


def _params(m, g=(0.0, 0.0, 0.0), t_s=1e30):
    return np.concatenate([np.asarray(m, dtype=float).ravel(order="F"), g, [t_s]])


def _run(runner, m, s0, t_end, log_dt, rtol, g=(0, 0, 0), t_s=1e30, breaks=(), h0=1e-3,
         chunk=None, **kw):
    """All samples to t_end, in chunks; returns (t, states (N, ns), stats summed)."""
    n_log = int(round(t_end / log_dt))
    chunk = chunk or n_log
    settings = AdaptiveSettings(rtol=rtol, atol=rtol * 1e-2, **kw)
    ts, h, rows, total = np.concatenate([[0.0], s0]), h0, [], {}
    for k0 in range(0, n_log, chunk):
        n = min(chunk, n_log - k0)
        ts_log, y_log, h, _, st = runner(ts, _params(m, g, t_s), log_dt, k0, n, h, settings,
                                         breaks)
        assert st["status"] == 0 and ts_log.shape[1] == n
        assert np.allclose(y_log[:3], ts_log[1:], rtol=0, atol=0)  # outputs at the sample
        rows.append(ts_log.T)
        ts = ts_log[:, -1]
        for key, v in st.items():
            total[key] = total.get(key, 0) + v
    out = np.vstack(rows)
    return out[:, 0], out[:, 1:], total


def _closed_form(m, s0, times, g=(0, 0, 0), t_s=np.inf):
    m, s0, g = np.asarray(m, float), np.asarray(s0, float), np.asarray(g, float)
    out = []
    for t in times:
        if t < t_s:
            out.append(scipy_linalg.expm(m * t) @ s0)
        else:
            x_s = scipy_linalg.expm(m * t_s) @ s0
            e = scipy_linalg.expm(m * (t - t_s))
            out.append(e @ x_s + np.linalg.solve(m, (e - np.eye(NS)) @ g))
    return np.array(out)


# A stiff system with eigenvalues -1, -1e4 and a lightly damped oscillator (-0.1 +- 5i),
# coupled by a similarity transform so that no state is an eigenvector.
_T = np.array([[1.0, 0.3, -0.2], [0.1, 1.0, 0.4], [-0.3, 0.2, 1.0]])
STIFF = _T @ np.diag([-1.0, -1e4, -30.0]) @ np.linalg.inv(_T)
OSC = _T @ np.array([[-0.1, 5.0, 0.0], [-5.0, -0.1, 0.0], [0.0, 0.0, -2.0]]) @ np.linalg.inv(_T)
S0 = np.array([1.0, -0.5, 0.25])


@pytest.mark.parametrize("m", [STIFF, OSC], ids=["stiff", "oscillator"])
def test_error_within_a_small_multiple_of_tol_and_proportional(runner, m):
    errs, steps = [], []
    for rtol in (1e-4, 1e-5, 1e-6, 1e-7):
        t, states, st = _run(runner, m, S0, 4.0, 0.05, rtol)
        exact = _closed_form(m, S0, t)
        errs.append(np.abs(states - exact).max() / np.abs(exact).max())
        steps.append(st["accepted"])
        assert st["rejected"] < st["accepted"]
        assert errs[-1] < 20 * rtol, f"rtol {rtol:g}: error {errs[-1]:.2e}"
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    # Tolerance proportionality: each decade of rtol buys about a decade of error
    # (order 3 with control on the order-2 estimate: between 10^(2/3) and 10^1.5).
    assert np.all(ratios > 3) and np.all(ratios < 40), ratios
    assert steps[0] < steps[-1]


def test_fixed_steps_converge_at_order_three(runner):
    """Steps forced to h (h_max = h, a tolerance that accepts every step): the C driver's
    global error falls as h^3, the tableau's order, on the oscillator."""
    errs = []
    for n in (10, 20, 40):
        h = 1.0 / n
        settings = AdaptiveSettings(rtol=0.5, atol=1e6, h_max=h, max_growth=5.0)
        ts_log, _, _, _, st = runner(np.concatenate([[0.0], S0]), _params(OSC), h, 0, n, h,
                                     settings)
        assert st["accepted"] == n and st["rejected"] == 0
        errs.append(np.abs(ts_log[1:, -1] - _closed_form(OSC, S0, [1.0])[0]).max())
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(np.abs(orders - ESDIRK3.order) < 0.3), (orders, errs)


def test_stiff_system_takes_steps_far_beyond_explicit_stability(runner):
    _, _, st = _run(runner, STIFF, S0, 4.0, 0.05, 1e-4)
    # an explicit method needs h < 2.8e-4 s here: > 14 000 steps
    assert st["accepted"] < 400, st


def test_breakpoint_is_hit_exactly(runner):
    """ds/dt = g [t >= t_s]: the solution is piecewise linear, which every step of an
    order-3 method reproduces to round-off if, and only if, the steps end on t_s and the
    step before it sees the right-hand side before the jump."""
    g, t_s = np.array([2.0, -1.0, 0.5]), 1.2345678
    zero = np.zeros((NS, NS))
    # between samples, on a sample (1.25 = 25 log_dt), with every sample a step's end too
    for when, log_stops in ((t_s, 0), (1.25, 0), (t_s, 1), (1.25, 1)):
        t, states, st = _run(runner, zero, S0, 3.0, 0.05, 1e-6, g=g, t_s=when, breaks=[when],
                             log_stops=log_stops)
        exact = S0 + np.maximum(t - when, 0)[:, None] * g
        assert np.abs(states - exact).max() < 1e-13, (when, log_stops)
    t, states, st = _run(runner, zero, S0, 3.0, 0.05, 1e-6, g=g, t_s=t_s, breaks=[t_s])
    # without the breakpoint a step crosses the jump: an error of the tolerance's size
    t2, states2, st2 = _run(runner, zero, S0, 3.0, 0.05, 1e-6, g=g, t_s=t_s)
    assert np.abs(states2 - exact).max() > 1e-9
    assert st2["rejected"] > st["rejected"]
    # and on a system with dynamics, against the piecewise closed form
    t, states, _ = _run(runner, OSC, S0, 3.0, 0.05, 1e-7, g=g, t_s=t_s, breaks=[t_s])
    exact = _closed_form(OSC, S0, t, g, t_s)
    assert np.abs(states - exact).max() < 20 * 1e-7 * np.abs(exact).max()


@pytest.mark.parametrize("m", [STIFF, OSC], ids=["stiff", "oscillator"])
def test_a_step_after_a_breakpoint_starts_afresh(runner, m):
    """At rest until the jump at t_s, so the steps before it grow long; the transient after
    it must then be as accurate as the same transient from a fresh start (the jump at
    t = 0), both against the closed form.  A step as long as the last one before the
    jump can pass the W^-1-filtered error test with the transient wrong: at rtol 1e-2
    that gave 8x (oscillator) and 60x (stiff) the fresh start's error."""
    g, t_s, zero = np.array([2.0, -1.0, 0.5]), 20.0, np.zeros(NS)
    # chunk 400: the jump on the last sample of a call, the next call starts on it
    for rtol, chunk in ((1e-2, None), (1e-3, None), (1e-4, None), (1e-2, 400), (1e-3, 200)):
        t, after, st = _run(runner, m, zero, t_s + 10.0, 0.05, rtol, g=g, t_s=t_s,
                            breaks=[t_s], chunk=chunk)
        exact = _closed_form(m, zero, t, g, t_s)
        err = np.abs(after - exact).max() / np.abs(exact).max()
        t0, fresh, _ = _run(runner, m, zero, 10.0, 0.05, rtol, g=g, t_s=0.0)
        exact0 = _closed_form(m, zero, t0, g, 0.0)
        err0 = np.abs(fresh - exact0).max() / np.abs(exact0).max()
        assert err < 1.2 * err0, (f"rtol {rtol:g}, chunk {chunk}: {err:.2e} after the jump, "
                                  f"{err0:.2e} fresh")
        assert st["rejected"] < st["accepted"]


def test_chunks_continue_the_same_trajectory(runner):
    t1, one, _ = _run(runner, OSC, S0, 4.0, 0.05, 1e-6)
    t2, many, _ = _run(runner, OSC, S0, 4.0, 0.05, 1e-6, chunk=7)
    exact = _closed_form(OSC, S0, t1)
    assert np.array_equal(t1, t2)
    assert np.abs(many - exact).max() < 20 * 1e-6 * np.abs(exact).max()


def test_hermite_output_is_exact_for_a_cubic(tmp_path_factory):
    """s = (t^3, 3 t^2, 6 t) solves s' = (s1, s2, 6): a cubic, which order-3 steps and the
    cubic Hermite samples between them reproduce to round-off, however long the steps."""
    t, s, p = _symbols()
    f = ca.vertcat(s[1], s[2], 6.0 + 0 * p[0])
    run = _driver_library("cub", t, s, p, f, tmp_path_factory)
    ts_log, _, _, _, st = run(np.zeros(1 + NS), np.zeros(NS * NS + NS + 1), 0.01, 0, 200, 0.3,
                              AdaptiveSettings(rtol=1e-3, atol=1e-3))
    tt = ts_log[0]
    exact = np.vstack([tt ** 3, 3 * tt ** 2, 6 * tt])
    assert st["accepted"] < 20  # long steps: most samples are interpolated
    assert np.abs(ts_log[1:] - exact).max() < 1e-12 * np.abs(exact).max()


def test_step_attempts_are_bounded(runner):
    settings = AdaptiveSettings(rtol=1e-6, atol=1e-8, max_steps=5)
    ts_log, _, _, t_reached, st = runner(np.concatenate([[0.0], S0]), _params(OSC), 1.0, 0, 4,
                                         1e-3, settings)
    assert st["status"] == 3 and st["accepted"] + st["rejected"] <= 5
    assert 0 < t_reached < 1 and ts_log.shape[1] == 0


def test_bad_driver_arguments_are_refused(runner):
    ts0 = np.concatenate([[0.0], S0])
    for settings, k0, h in ((AdaptiveSettings(rtol=0.0), 0, 1e-3),
                            (AdaptiveSettings(predictor=3), 0, 1e-3),
                            (AdaptiveSettings(), 0, 0.0),
                            (AdaptiveSettings(), -1, 1e-3)):  # first sample not after t0
        with pytest.raises(RuntimeError, match=r"returned an error \(-2\)"):
            runner(ts0, _params(OSC), 0.1, k0, 3, h, settings)


def test_step_size_too_small_is_reported(runner):
    # a finite escape: s0' = s0^2 is not linear, so make M blow up instead: eigenvalue +1e6
    m = np.diag([1e6, -1.0, -1.0])
    settings = AdaptiveSettings(rtol=1e-6, atol=1e-8)
    ts_log, _, _, t_reached, st = runner(np.concatenate([[0.0], S0]), _params(m), 0.1, 0, 10,
                                         1e-3, settings)
    assert st["status"] in (1, 2)


# --------------------------------------------------------------------------- the paper's loops
#: The rtol each paper loop is run at here, atol = rtol / 100 (benchmarks/benchsupport.py
#: OURS_ADAPTIVE: per experiment, the loosest decade reaching 1e-4 m in both its loops).
PAPER_RTOL = {"A": 1e-3, "B": 1e-2}


@pytest.mark.slow
@pytest.mark.parametrize("exp_name, ctrl", [("A", "compliance"), ("A", "impedance"),
                                            ("B", "impedance_force"), ("B", "admittance")])
def test_paper_loops_reach_the_accuracy_with_few_steps(exp_name, ctrl):
    from contirobot_casadi.experiments import setup
    from contirobot_casadi.simulation import SimOptions, compile_loop, reference_solution, simulate

    e, loop, opt, _ = setup(exp_name, ctrl)
    log_dt = {"A": 0.1, "B": 0.02}[exp_name]
    s0 = loop.initial_state(e.q0)
    rtol = PAPER_RTOL[exp_name]
    ada = SimOptions(method="esdirk3", dt=opt.dt, log_dt=log_dt, rtol=rtol, atol=rtol / 100)
    cl = compile_loop(loop, ada)
    res = simulate(cl, e.duration, s0)
    ref = reference_solution(loop, e.duration, s0, log_dt, tol=1e-10)
    # the compiled outputs (simulate's first sample) are the loop's
    s_mid, t_mid, prm = np.linspace(-0.3, 0.4, loop.ns), 0.37 * e.duration, loop.param_vector()
    want = np.concatenate([np.array(o).ravel() for o in
                           loop.functions["outputs"](t_mid, s_mid, prm)])
    got = cl.outputs(np.concatenate([[t_mid], s_mid]), prm)[0]
    assert np.allclose(got, want, rtol=EXACT, atol=EXACT)
    assert np.array_equal(res.t, ref.t)
    err = np.abs(res.x[:, 3:] - ref.x[:, 3:]).max()
    assert err <= SIM_POSITION, f"{exp_name}/{ctrl}: tip error {err:.2e} m"
    m = res.meta
    # the fixed-step benchmark settings reaching the same accuracy: 2000 (A) and 1000 (B)
    fixed_steps = e.duration / {"A": 0.05, "B": 0.02}[exp_name]
    assert 0 < m["steps"] < fixed_steps / 4, m
    assert m["rejected_steps"] < m["steps"] and m["newton_failures"] < m["steps"], m
    assert m["jacobian_calls"] <= m["factorizations"] < m["rhs_calls"], m
    if exp_name == "B":
        # chunks of 7 samples: each call restarts f and J but continues with the step
        # size handed back; the same trajectory within the accuracy
        cl7 = compile_loop(loop, dataclasses.replace(ada, chunk=7))
        res7 = simulate(cl7, e.duration, s0)
        assert np.array_equal(res7.t, res.t)
        assert np.abs(res7.x[:, 3:] - ref.x[:, 3:]).max() <= SIM_POSITION
        assert res7.meta["jacobian_calls"] > m["jacobian_calls"]  # the restarts
        # a run that would take more than MAX_STEPS stops with its partial result
        from contirobot_casadi import simulation
        from contirobot_casadi.results import SimulationDiverged

        old = simulation.MAX_STEPS
        simulation.MAX_STEPS = m["steps"] // 2
        try:
            with pytest.raises(SimulationDiverged, match="more than the") as exc:
                simulate(cl7, e.duration, s0)
        finally:
            simulation.MAX_STEPS = old
        assert 0 < exc.value.partial.t[-1] < e.duration


def test_adaptive_needs_the_compiled_loop_and_no_fixed_step():
    from contirobot_casadi.experiments import run_experiment
    from contirobot_casadi.integrators import step_function

    with pytest.raises(ValueError, match="compiled=False"):
        run_experiment("B", "impedance_force", integrator="esdirk3", compiled=False)
    rhs = ca.Function("f", [ca.SX.sym("t"), ca.SX.sym("s", 2), ca.SX.sym("u"), ca.SX.sym("P")],
                      [ca.SX.zeros(2)])
    with pytest.raises(ValueError, match="adaptive"):
        step_function(rhs, "esdirk3")


def test_cli_adaptive_flags(capsys):
    from contirobot_casadi.cli import main

    for argv, msg in ((["--rtol", "0"], "--rtol must be > 0"), (["--atol", "nan"], "--atol"),
                      (["--integrator", "esdirk3", "--control-rate", "100"], "--control-rate")):
        try:
            code = main(["simulate", "-e", "B", "--duration", "0.1", *argv])
        except SystemExit as exc:  # argparse's own errors exit
            code = exc.code
        assert code == 2
        err = capsys.readouterr().err.strip()
        assert msg in err and len(err.splitlines()) == 1, err
