"""The compiled fixed-step loop against CVODES, divergence, options, results."""
import dataclasses
import functools
import warnings

import numpy as np
import pytest
from tolerances import EXACT, SIM_FORCE, SIM_POSITION, assert_close

from contirobot_casadi.experiments import PAPER_RUNS, run_experiment, setup
from contirobot_casadi.results import result_from_log
from contirobot_casadi.simulation import (MAX_STEPS, SimOptions, SimResult, SimulationDiverged,
                                          compile_loop, reference_solution, simulate)

ALL_RUNS = [(e, c) for e, cs in PAPER_RUNS.items() for c in cs]


@pytest.mark.slow
@pytest.mark.parametrize("exp,ctrl", ALL_RUNS)
def test_default_settings_match_tight_cvodes(exp, ctrl):
    res = run_experiment(exp, ctrl)
    e, loop, opt, _ = setup(exp, ctrl)
    ref = reference_solution(loop, e.duration, loop.initial_state(e.q0), opt.log_dt, tol=1e-10)
    assert ref.t.shape == res.t.shape and np.allclose(ref.t, res.t, atol=1e-9)
    dx = np.abs(ref.x - res.x).max()
    df = np.abs(ref.f_ext - res.f_ext).max()
    print(f"\n{exp} {ctrl}: max |dx| = {dx:.2e} m, max |dF| = {df:.2e} N "
          f"({res.meta['method']}, dt = {res.meta['dt']})")
    assert dx < SIM_POSITION and df < SIM_FORCE


def test_diverging_run_reports_time_state_and_keeps_partial_result():
    with pytest.raises(SimulationDiverged) as info:
        run_experiment("A", "compliance", method="rk4", dt=1e-3, duration=5.0, log_dt=0.01)
    err = info.value
    assert "diverged after t =" in str(err) and "rk4" in str(err)
    assert np.isfinite(err.state).all() and err.time < 5.0
    part = err.partial
    assert isinstance(part, SimResult) and part.t[-1] == pytest.approx(err.time)
    assert np.isfinite(part.q).all() and len(part.t) >= 1
    # The state is the paper's [q; qd; z] (the loop integrates xi; it once reported xi).
    assert np.array_equal(err.state, np.concatenate([part.q[-1], part.qd[-1], part.z[-1]]))
    assert np.array2string(part.q[-1], precision=4) in str(err)


def test_rk4_below_its_stability_limit_agrees_with_sdirk3():
    a = run_experiment("B", "impedance_force", method="rk4", dt=2e-5, duration=0.3)
    b = run_experiment("B", "impedance_force", duration=0.3)
    assert np.abs(a.x - b.x).max() < 1e-6


def test_compiled_and_virtual_machine_agree():
    a = run_experiment("B", "admittance", duration=0.3)
    b = run_experiment("B", "admittance", duration=0.3, compiled=False)
    assert not b.meta["compiled"] and a.meta["compiled"]
    assert np.allclose(a.x, b.x, rtol=1e-10, atol=1e-14)
    assert np.allclose(a.z, b.z, rtol=1e-10, atol=1e-14)


def test_sampled_data_control():
    # Zero-order hold at 5 kHz stays close to continuous-time control; at 1 kHz the
    # hold destabilises the inner compliance loop, whose fastest closed-loop mode is
    # a few thousand 1/s on this robot (the bending-plane inertia is tiny near the
    # straight pose).  Both are what a real digital controller would see.
    kw = dict(duration=1.0, dt=1e-4)
    cont = run_experiment("B", "admittance", **kw)
    fast = run_experiment("B", "admittance", control_rate=5000.0, **kw)
    assert fast.meta["control_rate"] == 5000.0
    assert np.abs(fast.f_ext[:, 3] - cont.f_ext[:, 3]).max() < 1e-3
    assert 0 < np.abs(fast.x - cont.x).max() < 1e-4
    with pytest.raises(SimulationDiverged, match="admittance") as info:
        run_experiment("B", "admittance", control_rate=1000.0, **kw)
    # Its last state is the paper's [q; qd; z] (phi != 0 here, so xi would differ).
    part = info.value.partial
    assert np.array_equal(info.value.state,
                          np.concatenate([part.q[-1], part.qd[-1], part.z[-1]]))


def test_result_files_roundtrip(tmp_path):
    res = run_experiment("B", "impedance_force", duration=0.2)
    back = SimResult.load_npz(res.save_npz(tmp_path / "r.npz"))
    for k in SimResult.SERIES + SimResult.OPTIONAL:
        if getattr(res, k) is None:
            assert getattr(back, k) is None
        else:
            assert np.array_equal(getattr(back, k), getattr(res, k))
    assert back.tau is not None
    assert back.metrics == res.metrics and back.meta["controller"] == "impedance_force"
    lines = res.save_csv(tmp_path / "r.csv").read_text().splitlines()
    assert lines[0].startswith("t [s],theta_1 [rad],phi_1 [rad],theta_2 [rad],phi_2 [rad],"
                               "theta_1_dot [rad/s]") and len(lines) == len(res.t) + 1
    fig = res.plot()
    assert fig.axes[0].get_ylabel() == "position [mm]"
    assert fig.axes[1].get_ylabel() == "contact force [N]"


@pytest.mark.parametrize("how", [
    {},                                                                  # fixed step, C
    {"integrator": "esdirk3", "rtol": 1e-3, "atol": 1e-5, "log_dt": 0.02},  # adaptive, C
    {"compiled": False, "duration": 0.2},                                # virtual machine
], ids=["fixed", "adaptive", "vm"])
def test_task_outputs_are_the_outputs_without_tau(how):
    # outputs="task" logs the states only in the driver and evaluates x, x_d, f_ext after:
    # every series and metric as the full run's, to the bit; only tau is missing.
    kw = {"duration": 2.0, **how}
    full = run_experiment("B", "impedance_force", **kw)
    task = run_experiment("B", "impedance_force", outputs="task", **kw)
    for k in ("t", "q", "qd", "z", "x", "x_d", "f_ext"):
        assert np.array_equal(getattr(task, k), getattr(full, k)), k
    assert task.tau is None and full.tau is not None and full.tau.shape == (len(full.t), 4)
    assert task.metrics.keys() == full.metrics.keys()
    for k, v in full.metrics.items():  # (nan where a phase is empty)
        assert v == task.metrics[k] or (v != v and task.metrics[k] != task.metrics[k]), k
    assert task.meta["outputs"] == "task" and full.meta["outputs"] == "all"
    if kw["duration"] > 1.2:  # the run reaches the wall (~1.1 s): f_ext is not trivially 0
        assert full.f_ext[:, 3].max() > 0.05


def test_task_outputs_of_a_diverging_run_keep_the_partial_result():
    # the same divergence, at the same sample, as with every output
    err = {}
    for outputs in ("all", "task"):
        with pytest.raises(SimulationDiverged) as info:
            run_experiment("B", "admittance", control_rate=1000.0, duration=1.0, dt=1e-4,
                           outputs=outputs)
        err[outputs] = info.value
    part, full = err["task"].partial, err["all"].partial
    assert part.tau is None and len(part.t) > 1 and err["task"].time == err["all"].time
    assert np.array_equal(part.x, full.x) and np.array_equal(part.q, full.q)
    assert str(err["task"]) == str(err["all"])


def test_simulate_checks_its_inputs():
    e, loop, opt, _ = setup("B", "impedance_force")
    cl = compile_loop(loop, opt)
    with pytest.raises(ValueError, match=r"s0 must have shape \(8,\)"):
        simulate(cl, 0.1, np.zeros(5))
    with pytest.raises(ValueError, match="params must have"):
        simulate(cl, 0.1, loop.initial_state(e.q0), np.zeros(3))
    # A huge but finite duration is refused up front (it overflowed the step count before).
    for t_final in (1e308, 1e300, 1.01 * MAX_STEPS * opt.dt):
        with pytest.raises(ValueError, match="steps a run may take"):
            simulate(cl, t_final, loop.initial_state(e.q0))
    for bad in (0.0, -1.0, np.nan, -np.inf, "1e3", None, True):
        with pytest.raises(ValueError, match="rate_bound must be a number > 0"):
            simulate(cl, 0.1, loop.initial_state(e.q0), rate_bound=bad)
    # a run setting of the experiments, checked before anything is built or run
    with pytest.raises(ValueError, match="rate_bound must be a number > 0"):
        setup("B", "admittance", rate_bound=-1.0)
    for bad in ("tau", None, True):
        with pytest.raises(ValueError, match="outputs must be one of 'all', 'task'"):
            simulate(cl, 0.1, loop.initial_state(e.q0), outputs=bad)
        with pytest.raises(ValueError, match="run setting outputs must be one of 'all', 'task'"):
            setup("B", "admittance", outputs=bad)


def test_loop_construction_errors():
    from contirobot_casadi.controllers import Compliance
    from contirobot_casadi.environment import Environment, Wall
    from contirobot_casadi.experiments import default_model
    from contirobot_casadi.simulation import Reference, build_loop

    model = default_model()
    with pytest.raises(ValueError, match="wall on component 6, but the task space has 6"):
        build_loop(model, Compliance(), Environment((Wall(6, (0.01,)),)),
                   Reference(q_start=np.zeros(4)))
    with pytest.raises(ValueError, match="Reference.q_start must have 4 entries"):
        build_loop(model, Compliance(), Environment(), Reference(q_start=np.zeros(6)))
    with pytest.raises(ValueError, match="controller must be a Controller"):
        build_loop(model, "compliance", Environment(), Reference(q_start=np.zeros(4)))
    with pytest.raises(ValueError, match="Reference.q_rate must have 4 entries"):
        Reference(q_start=np.zeros(4), q_rate=np.zeros(3))
    with pytest.raises(ValueError, match="Reference.offset must have 6 entries"):
        Reference(q_start=np.zeros(4), offset=np.zeros(4))
    with pytest.raises(ValueError, match="must be finite"):
        Reference(q_start=[0.0, np.nan, 0.0, 0.0])


def test_one_compiled_loop_shared_by_four_threads():
    # The driver works in arrays of its own per call: concurrent runs of one
    # CompiledLoop with different gains equal their sequential runs bitwise.
    from concurrent.futures import ThreadPoolExecutor

    e, loop, opt, _ = setup("B", "impedance_force")
    cl = compile_loop(loop, opt)
    s0, base = loop.initial_state(e.q0), loop.param_vector()
    from contirobot_casadi.embedded import param_layout

    force = {name: off for name, off, _, _ in param_layout(loop)}["force"]
    params = [base.copy() for _ in range(4)]
    for i, prm in enumerate(params):
        prm[force] = 0.3 + 0.1 * i  # a different force set-point per thread
    seq = [simulate(cl, 0.3, s0, prm) for prm in params]
    with ThreadPoolExecutor(4) as pool:
        par = list(pool.map(lambda prm: simulate(cl, 0.3, s0, prm), params))
    for a, b in zip(seq, par):
        assert np.array_equal(a.x, b.x) and np.array_equal(a.f_ext, b.f_ext)
    assert len({float(r.x[-1, 3]) for r in par}) == 4


@pytest.mark.slow
def test_tendon_loop_on_the_virtual_machine_matches_the_compiled_one():
    # The CasADi chunk (fold/mapaccum) and the C driver with its tension outputs (CR_NT)
    # run the same loop: every logged series agrees.
    kw = {"duration": 0.1, "actuation": "tendons", "f_max": 3.0}
    c = run_experiment("B", "impedance_force", **kw)
    v = run_experiment("B", "impedance_force", compiled=False, **kw)
    for name in ("x", "tau", "tensions", "tau_command"):
        assert np.allclose(getattr(c, name), getattr(v, name), rtol=1e-9, atol=1e-12), name
    assert c.tensions.shape == (11, 6)


# ------------------------------------------------------- the Newton matrix kept over steps
def _split_library(exp, ctrl, **over):
    """The compiled split-step loop of a paper run, its runner and the generated pair."""
    from contirobot_casadi import embedded

    e, loop, opt, _ = setup(exp, ctrl, newton_reuse=2, **over)
    cl = compile_loop(loop, opt)
    runner = cl.driver
    assert runner.split
    fns = embedded.loop_functions(cl.loop, opt.method, opt.newton_iters,
                                  opt.control_rate is not None, split=True)
    return e, cl, opt, runner, fns


def test_newton_reuse_driver_refreshes_the_matrix_every_k_steps():
    # The driver's W^-1 schedule against the generated pair called from Python: W at
    # steps 0, K, 2K, ... of the call, the stages every step.  K = 1 through the split
    # pair is also the one-function step of the default library, to round-off.
    e, cl, opt, runner, fns = _split_library("B", "impedance_force")
    s0, prm, h = cl.loop.initial_state(e.q0), cl.loop.param_vector(), opt.dt
    ts0 = np.concatenate([[0.0], s0])

    def emulated(k_reuse, n):
        ts, out = ts0, []
        for i in range(n):
            if i % k_reuse == 0:
                w_inv, _ = fns["loop_newton"](ts[0], ts[1:], prm, h)
            t1, s1, _ = fns["loop_stages"](ts[0], ts[1:], prm, h, w_inv)
            ts = np.concatenate([np.array(t1).ravel(), np.array(s1).ravel()])
            out.append(ts)
        return np.array(out).T

    n = 7  # far from the contact (at ~1.1 s): no refresh by a contact change
    logs = {k: runner(ts0, prm, h, 1, 1, n, np.inf, k)[0] for k in (1, 3)}
    for k in (1, 3):
        assert np.allclose(logs[k], emulated(k, n), rtol=1e-12, atol=1e-15), k
    # K = 3 is K = 1 on the first step (both fresh), not on the second (stale there)
    assert np.array_equal(logs[1][:, 0], logs[3][:, 0])
    assert not np.allclose(logs[1][1:, 1], logs[3][1:, 1], rtol=1e-13, atol=0)
    default = compile_loop(cl.loop, setup("B", "impedance_force", newton_reuse=1)[2])
    assert not default.driver.split  # newton_reuse = 1: the one-function step's library
    # the split library at K = 1: the fused step up to round-off
    ts_s, _ = runner(ts0, prm, h, 1, 20, 10, np.inf, 1)
    ts_f, _ = default.chunk(ts0, prm, h, 10)
    assert np.allclose(ts_s, ts_f, rtol=1e-12, atol=1e-15)


def test_newton_reuse_driver_refreshes_the_matrix_when_a_contact_is_made():
    # From 1.0 s, through the wall contact at ~1.11 s, with a matrix kept "forever": the
    # driver refreshes it only after a step that changed the contact code (the wall's
    # stiffness enters the loop's Jacobian), as the emulation does.
    e, cl, opt, runner, fns = _split_library("B", "impedance_force")
    prm, h = cl.loop.param_vector(), opt.dt
    ts_start = np.concatenate([[0.0], cl.loop.initial_state(e.q0)])
    ts0 = runner(ts_start, prm, h, 1, 2000, 1, np.inf, 1)[0][:, -1]  # t = 1 s, no contact
    assert ts0[0] == pytest.approx(1.0)
    n, big = 400, 10 ** 6
    ts, out, refreshes, c_w, age = ts0, [], [], None, 0
    for i in range(n):
        if age == 0:
            w_inv, c_w = fns["loop_newton"](ts[0], ts[1:], prm, h)
            refreshes.append(i)
        t1, s1, c1 = fns["loop_stages"](ts[0], ts[1:], prm, h, w_inv)
        ts = np.concatenate([np.array(t1).ravel(), np.array(s1).ravel()])
        out.append(ts)
        age = 0 if float(c1) != float(c_w) else (age + 1) % big
    assert len(refreshes) == 2, refreshes  # the call's first step, and the contact's
    got = runner(ts0, prm, h, 1, 1, n, np.inf, big)[0]
    assert np.allclose(got, np.array(out).T, rtol=1e-12, atol=1e-15)


def test_newton_reuse_sampled_counts_plant_substeps_across_ticks():
    # Sampled data: the matrix is refreshed every K plant sub-steps, the count running on
    # over control ticks (K = 3, 2 sub-steps a tick: refreshes at sub-steps 0, 3, 6, ...).
    e, cl, opt, runner, fns = _split_library("B", "impedance_force", control_rate=1000.0,
                                             dt=5e-4)
    loop = cl.loop
    nq, subs = loop.model.nq, opt.substeps
    assert subs == 2
    s0, prm, h = loop.initial_state(e.q0), loop.param_vector(), opt.dt
    ts0 = np.concatenate([[0.0], s0])
    control = loop.functions["control"]
    k_reuse, n_ticks = 3, 5
    ts, out, age, c_w = ts0, [], 0, None
    for _ in range(n_ticks):
        tau, zdot = (np.array(v).ravel() for v in control(ts[0], ts[1:], prm))
        sp = ts[:1 + 2 * nq]
        for _ in range(subs):
            if age == 0:
                w_inv, c_w = fns["plant_newton"](sp[0], sp[1:], tau, prm, h)
            t1, s1, c1 = fns["plant_stages"](sp[0], sp[1:], tau, prm, h, w_inv)
            age = 0 if float(c1) != float(c_w) else (age + 1) % k_reuse
            sp = np.concatenate([np.array(t1).ravel(), np.array(s1).ravel()])
        ts = np.concatenate([sp, ts[1 + 2 * nq:] + subs * h * zdot])
        out.append(ts)
    got = runner(ts0, prm, h, subs, 1, n_ticks, np.inf, k_reuse)[0]
    assert np.allclose(got, np.array(out).T, rtol=1e-12, atol=1e-15)
    assert not np.allclose(got, runner(ts0, prm, h, subs, 1, n_ticks, np.inf, 1)[0],
                           rtol=1e-13, atol=0)


def test_newton_reuse_needs_a_newton_matrix():
    from contirobot_casadi.simulation import SimOptions

    for method in ("rk4", "esdirk3"):
        with pytest.raises(ValueError, match=f"SimOptions.newton_reuse = 2: method "
                                             f"'{method}' has no Newton matrix to keep"):
            SimOptions(method=method, newton_reuse=2)
    assert SimOptions(method="rk4", newton_reuse=1).newton_reuse == 1
    # the value is a run-time input: one library for every K > 1, another for K = 1
    from contirobot_casadi.simulation import library_key

    _, loop, opt, _ = setup("B", "impedance_force")
    keys = {k: library_key(loop, dataclasses.replace(opt, newton_reuse=k)) for k in (1, 2, 8)}
    assert keys[2] == keys[8] != keys[1]
    with pytest.raises(ValueError, match="option newton_reuse = 2.0: expected an integer"):
        setup("B", "impedance_force", newton_reuse=2.0)


@pytest.mark.parametrize("kw", [{}, {"control_rate": 1000.0, "dt": 5e-4}],
                         ids=["continuous", "sampled"])
def test_newton_reuse_on_the_virtual_machine_matches_the_driver(kw):
    # The virtual machine's chunk carries W^-1 and its age as the C driver does; the
    # run differs from K = 1 (the matrix really is kept).
    a = run_experiment("B", "impedance_force", duration=0.1, newton_reuse=3, **kw)
    b = run_experiment("B", "impedance_force", duration=0.1, newton_reuse=3, compiled=False,
                       **kw)
    one = run_experiment("B", "impedance_force", duration=0.1, newton_reuse=1, **kw)
    assert not b.meta["compiled"] and a.meta["newton_reuse"] == 3
    assert np.allclose(a.x, b.x, rtol=1e-10, atol=1e-14)
    assert np.allclose(a.f_ext, b.f_ext, rtol=1e-10, atol=1e-12)
    assert np.abs(a.x - one.x).max() > 1e-12


def test_the_experiments_keep_the_newton_matrix_in_continuous_control_only():
    # The paper's runs keep it over 8 steps; another method without a matrix, or sampled
    # control, steps with a fresh one unless newton_reuse is given (experiments.py says
    # why); the CLI takes the same rule.
    from contirobot_casadi.experiments import experiment, override_options

    for name in ("A", "B"):
        base = experiment(name).options
        assert base.newton_reuse == 8 and setup(name, "compliance")[2].newton_reuse == 8
        assert override_options(base, {"method": "rk4"}).newton_reuse == 1
        assert override_options(base, {"method": "esdirk3"}).newton_reuse == 1
        assert override_options(base, {"control_rate": 100.0}).newton_reuse == 1
        assert override_options(base, {"control_rate": 100.0,
                                       "newton_reuse": 4}).newton_reuse == 4
        assert override_options(base, {"method": "sdirk3"}).newton_reuse == 8


def test_a_run_diverging_with_a_fresh_matrix_too_says_so():
    # (a state bound below the initial state's: "diverged" on the first sample, whatever
    # the matrix)
    e, loop, opt, _ = setup("B", "impedance_force")
    assert opt.newton_reuse == 8
    cl = compile_loop(loop, opt)
    with pytest.warns(RuntimeWarning, match="newton_reuse = 8 diverged"), \
            pytest.raises(SimulationDiverged, match=r"the fresh-matrix retry \(newton_reuse = 1 "
                          r"from t = 0 s, after newton_reuse = 8 diverged\) also diverged: not "
                          "the kept matrix; try a smaller dt") as info:
        simulate(cl, 0.1, loop.initial_state(e.q0), state_bound=1e-9)
    assert info.value.partial.meta["newton_reuse_fallback_s"] == 0.0


@functools.lru_cache(maxsize=None)
def _compliance_loop(n: int):  # noqa: ANN202
    """The compliance loop of ``n`` uniform sections as benchmarks/step_scaling.py builds it
    (default gains, no wall, a fixed target at 20 deg per section, from 1 deg): its loop
    and initial state."""
    from contirobot_casadi import RobotParams, build_model
    from contirobot_casadi.controllers import Compliance
    from contirobot_casadi.environment import Environment
    from contirobot_casadi.loop import Reference, build_loop

    q0 = np.zeros(2 * n)
    q0[0::2] = np.radians(20.0)
    loop = build_loop(build_model(RobotParams.uniform(n)), Compliance(), Environment(),
                      Reference(q_start=tuple(q0)))
    return loop, loop.initial_state(np.radians(1.0) * np.ones(2 * n))


def _chained(cl, ts0, prm, n_chunks, n_log, **kw):  # noqa: ANN001, ANN202
    """``n_chunks`` calls of ``cl.chunk`` of ``n_log`` samples each, chained as simulate
    chains them (each call refreshes the matrix on its first step): ``(ts_log (N, 1 + ns),
    y_log (N, ny))``, the start ``ts0`` not in it."""
    ts, rows, ys = np.asarray(ts0, dtype=float), [], []
    for _ in range(n_chunks):
        # (the virtual machine's chunk is always options.samples_per_call samples long)
        ts_log, y_log = (np.asarray(a).T[:n_log] for a in
                         cl.chunk(ts, prm, cl.options.dt, n_log, np.inf, **kw))
        rows.append(ts_log)
        ys.append(y_log)
        ts = ts_log[-1]
    return np.vstack(rows), np.vstack(ys)


def _assert_same_run(res, rows, loop, chained, rel=None, what=""):  # noqa: ANN001, ANN202
    """The samples ``rows`` (a slice) of ``res`` (SimResult) are the ``chained`` log:
    exactly (``rel`` None: the outputs the log holds as the driver wrote them) or to
    ``rel``.  Not in (theta, phi): phi is ill-conditioned near a straight section (here
    every section bends in one plane, xi's second entries ~1e-26), and its branch is
    chosen from the previous row; the curvature vectors xi are neither."""
    ref = result_from_log(loop, *chained)
    assert np.array_equal(res.t[rows], ref.t), what
    for k in ("x", "x_d", "f_ext"):
        if rel is None:
            assert np.array_equal(getattr(res, k)[rows], getattr(ref, k)), (what, k)
        else:
            assert_close(getattr(res, k)[rows], getattr(ref, k), rel, f"{what} {k}")
    assert_close(_xi(res)[rows], _xi(ref), EXACT if rel is None else rel, f"{what} xi")
    if res.z.size:
        assert_close(res.z[rows], ref.z, EXACT if rel is None else rel, f"{what} z")


def _xi(res):  # noqa: ANN001, ANN202
    """The curvature vectors ``xi_i = theta_i (cos Phi_i, sin Phi_i)``, ``Phi_i = phi_1 +
    ... + phi_i`` (N, nq) of a result (which logs the paper's ``(theta, phi)``)."""
    theta, big_phi = res.q[:, 0::2], np.cumsum(res.q[:, 1::2], axis=1)
    xi = np.empty_like(res.q)
    xi[:, 0::2], xi[:, 1::2] = theta * np.cos(big_phi), theta * np.sin(big_phi)
    return xi


def _max_rate(ts_log: np.ndarray, nq: int) -> np.ndarray:
    """Each row's largest section bending rate ``|xid_i|`` [rad/s] from ``[t; xi; xid; z]``."""
    xid = ts_log[:, 1 + nq:1 + 2 * nq]
    return np.hypot(xid[:, 0::2], xid[:, 1::2]).max(axis=1)


# 4 sections: the cheapest loop found whose step a kept matrix destabilises (2 and 3
# sections ran 2 s at K = 2 ... 1000 and dt = 1e-3 ... 0.3 s; 4 fall at K = 32, dt =
# 1e-2 s).  Six sections at sdirk3_id's K = 8, dt = 5e-3 s (benchmarks/step_scaling.py) fall
# back the same way, but their library takes minutes to compile: not in the suite.
# (building the 4-section model and loop takes ~15 s, the run a few ms: all slow)
DESTABILISED = [pytest.param(4, 1e-2, 32, True, id="4 sections, K = 32", marks=pytest.mark.slow),
                pytest.param(4, 1e-2, 32, False, id="4 sections, K = 32, virtual machine",
                             marks=pytest.mark.slow)]


@pytest.mark.parametrize("n,dt,k,compiled", DESTABILISED)
def test_a_kept_matrix_that_destabilises_the_step_falls_back_to_a_fresh_one(n, dt, k, compiled):
    from contirobot_casadi.simulation import RATE_BOUND

    loop, s0 = _compliance_loop(n)
    opt = SimOptions(dt=dt, method="sdirk3_id", newton_iters=1, newton_reuse=k, log_dt=1e-2)
    cl = compile_loop(loop, opt, compiled=compiled)
    one = compile_loop(loop, dataclasses.replace(opt, newton_reuse=1))
    assert (cl.build is not None) == compiled and not one.driver.split  # K = 1: the fused step
    prm, ts0, t_final = loop.param_vector(), np.concatenate([[0.0], s0]), 1.0
    n_logs = int(round(t_final / opt.log_dt))
    # The kept matrix alone runs away within 0.2 s (the driver called directly) ...
    kept = _chained(cl, ts0, prm, 1, n_logs)[0]
    assert not (np.isfinite(kept).all() and _max_rate(kept, loop.model.nq).max() < RATE_BOUND)
    # ... a fresh one, in the other library, does not
    fresh = simulate(one, t_final, s0)
    assert fresh.meta["newton_reuse_fallback_s"] is None
    with pytest.warns(RuntimeWarning) as caught:
        res = simulate(cl, t_final, s0)
    said = [str(w.message) for w in caught if "newton_reuse" in str(w.message)]
    assert len(said) == 1 and "\n" not in said[0], said
    assert said[0].startswith(f"newton_reuse = {k} diverged (rate_bound) at t = ")
    assert "running on from t = 0 s with a fresh Newton matrix every step" in said[0]
    # The run diverged in its first chunk (250 samples): all of it stepped with a fresh
    # matrix, the split library's W^-1 then the stages, which is the one-function step
    # up to round-off (test_newton_reuse_driver_refreshes_the_matrix_every_k_steps): a
    # stable loop carries that round-off, it does not grow it.
    assert res.meta["newton_reuse_fallback_s"] == 0.0 and res.meta["newton_reuse"] == k
    assert np.array_equal(res.t, fresh.t) and len(res.t) == n_logs + 1
    assert_close(_xi(res), _xi(fresh), EXACT, "xi")
    assert_close(res.x, fresh.x, EXACT, "x")


@pytest.mark.slow
def test_the_fallback_drops_the_diverged_chunks_samples_and_redoes_it_from_its_start():
    # Chunks of 30 steps, a matrix kept over 64 (so over a whole chunk: each call of the
    # driver starts with a fresh one): the first chunk runs, the kept matrix diverges in
    # the second (at 0.48 s), which is redone from its start with a fresh matrix, as are
    # all after it.
    n, dt, k = 4, 1e-2, 64
    loop, s0 = _compliance_loop(n)
    opt = SimOptions(dt=dt, method="sdirk3_id", newton_iters=1, newton_reuse=k, log_dt=1e-2,
                     chunk=30)
    cl, one = compile_loop(loop, opt), compile_loop(loop, dataclasses.replace(opt, newton_reuse=1))
    prm, ts0, n_logs = loop.param_vector(), np.concatenate([[0.0], s0]), 120
    with pytest.warns(RuntimeWarning, match=f"newton_reuse = {k} diverged"):
        res = simulate(cl, n_logs * opt.log_dt, s0)
    t_fb = res.meta["newton_reuse_fallback_s"]
    j = int(round(t_fb / opt.log_dt))  # the fallback chunk's start sample
    assert t_fb > 0 and j % opt.samples_per_call == 0, t_fb  # on a chunk's start, not at 0
    # every sample once: none of the diverged attempt's kept, none lost
    assert len(res.t) == n_logs + 1
    assert np.allclose(res.t, opt.log_dt * np.arange(n_logs + 1), rtol=0, atol=1e-12)
    # before the fallback: the kept matrix's run, exactly (the chunks chained by hand)
    kept = _chained(cl, ts0, prm, j // opt.samples_per_call, opt.samples_per_call)
    _assert_same_run(res, slice(1, j + 1), loop, kept, what="before the fallback")
    # the next chunk with the kept matrix diverges (what the fallback saw) ...
    start = kept[0][-1]
    nxt = _chained(cl, start, prm, 1, opt.samples_per_call)[0]
    from contirobot_casadi.simulation import RATE_BOUND

    assert not (np.isfinite(nxt).all() and _max_rate(nxt, loop.model.nq).max() < RATE_BOUND)
    # ... and from there on the run is the one-function library's fresh-matrix steps from
    # that chunk's start state, to round-off
    rest = _chained(one, start, prm, (n_logs - j) // opt.samples_per_call, opt.samples_per_call)
    _assert_same_run(res, slice(j + 1, None), loop, rest, EXACT, "after the fallback")


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "virtual machine"])
def test_a_bound_only_the_kept_matrix_crosses_is_a_fallback_not_a_divergence(compiled):
    # The fallback's mechanics on a cheap loop: B impedance_force at the experiments'
    # K = 8 bends a little faster than with a fresh matrix (by ~6e-6 of 2.56 rad/s), so a
    # rate bound between the two maxima is crossed by the kept matrix's run only.  The
    # run falls back in its first chunk and is then the fresh-matrix run throughout:
    # the one-function library's, to round-off (~1e-15 of the rates: far inside the gap).
    e, loop, opt, _ = setup("B", "impedance_force", duration=0.1)
    assert opt.newton_reuse == 8 and opt.control_rate is None
    s0, t_final = loop.initial_state(e.q0), 0.1
    cl = compile_loop(loop, opt, compiled=compiled)
    fresh = simulate(compile_loop(loop, dataclasses.replace(opt, newton_reuse=1)), t_final, s0,
                     rate_bound=np.inf)
    kept = simulate(cl, t_final, s0, rate_bound=np.inf)
    top_fresh, top_kept = (_bending_rates(r).max() for r in (fresh, kept))
    assert top_kept - top_fresh > 1e-9 * top_kept  # a gap far above round-off
    bound = 0.5 * (top_fresh + top_kept)
    with pytest.warns(RuntimeWarning) as caught:
        res = simulate(cl, t_final, s0, rate_bound=bound)
    said = [str(w.message) for w in caught if "newton_reuse" in str(w.message)]
    assert said == [f"newton_reuse = 8 diverged (rate_bound) at t = {kept.t[1]:.6g} s; running "
                    "on from t = 0 s with a fresh Newton matrix every step (newton_reuse = 1)"]
    assert res.meta["newton_reuse_fallback_s"] == 0.0 and len(res.t) == len(fresh.t)
    assert np.array_equal(res.t, fresh.t)
    for what in ("x", "f_ext"):
        assert_close(getattr(res, what), getattr(fresh, what), EXACT, what)
    assert_close(_xi(res), _xi(fresh), EXACT, "xi")
    # the task outputs only: the same fallback (in the first chunk, whose first attempt
    # also gave the first sample's outputs), the same samples
    with pytest.warns(RuntimeWarning, match="newton_reuse = 8 diverged"):
        task = simulate(cl, t_final, s0, rate_bound=bound, outputs="task")
    assert task.meta["newton_reuse_fallback_s"] == 0.0 and task.tau is None
    for what in ("t", "q", "qd", "z", "x", "x_d", "f_ext"):
        assert np.array_equal(getattr(task, what), getattr(res, what)), what


@pytest.mark.parametrize("kw", [{}, {"control_rate": 1000.0, "dt": 5e-4}],
                         ids=["continuous", "sampled"])
@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "virtual machine"])
def test_a_kept_matrix_loops_chunk_runs_any_newton_reuse_per_call(kw, compiled):
    # The split library (or VM function) takes K per call: K = 1 is the one-function
    # library's step to round-off, no K the built one, exactly.
    e, loop, opt, _ = setup("B", "impedance_force", newton_reuse=8, **kw)
    cl = compile_loop(loop, opt, compiled=compiled)
    one = compile_loop(loop, dataclasses.replace(opt, newton_reuse=1))
    ts0, prm = np.concatenate([[0.0], loop.initial_state(e.q0)]), loop.param_vector()
    n = opt.samples_per_call
    ref = _chained(one, ts0, prm, 1, n)[0]
    assert_close(_chained(cl, ts0, prm, 1, n, newton_reuse=1)[0], ref, EXACT, "K = 1")
    assert np.array_equal(_chained(cl, ts0, prm, 1, n)[0],
                          _chained(cl, ts0, prm, 1, n, newton_reuse=8)[0])
    assert np.abs(_chained(cl, ts0, prm, 1, n, newton_reuse=3)[0] - ref).max() > 1e-12
    with pytest.raises(ValueError, match="newton_reuse must be an integer >= 1, got 0"):
        cl.chunk(ts0, prm, opt.dt, n, np.inf, newton_reuse=0)
    with pytest.raises(ValueError, match="newton_reuse = 2 needs a loop built with the split"):
        compile_loop(loop, dataclasses.replace(opt, newton_reuse=1), compiled=compiled).chunk(
            ts0, prm, opt.dt, n, np.inf, newton_reuse=2)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "virtual machine"])
def test_a_run_that_never_diverges_is_unchanged_by_the_fallback(compiled):
    # B impedance_force at the experiments' K = 8: no warning, no fallback, and the
    # samples are the kept matrix's chunks chained by hand, bit for bit.
    e, loop, opt, _ = setup("B", "impedance_force")
    assert opt.newton_reuse == 8
    cl = compile_loop(loop, opt, compiled=compiled)
    s0 = loop.initial_state(e.q0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = simulate(cl, 0.3, s0)
    assert res.meta["newton_reuse_fallback_s"] is None
    n_logs = len(res.t) - 1
    kept = _chained(cl, np.concatenate([[0.0], s0]), loop.param_vector(), 1, n_logs)
    _assert_same_run(res, slice(1, None), loop, kept)
    fresh = simulate(compile_loop(loop, dataclasses.replace(opt, newton_reuse=1)), 0.3, s0)
    assert np.abs(res.q - fresh.q).max() > 0  # the matrix really was kept


def test_a_truly_unstable_loop_is_still_reported_diverged():
    # B admittance held at 1 kHz (test_a_sampled_runaway_diverges_whatever_the_integrators_
    # damping) with K = 8 asked for: the fallback's fresh matrix diverges too, at the time
    # the fresh-matrix library's run does, with its partial result.
    kw = dict(dt=1e-4, control_rate=1000.0)
    e, loop, opt, _ = setup("B", "admittance", newton_reuse=8, **kw)
    s0 = loop.initial_state(e.q0)
    with pytest.warns(RuntimeWarning, match="newton_reuse = 8 diverged"), \
            pytest.raises(SimulationDiverged, match="the fresh-matrix retry") as info:
        simulate(compile_loop(loop, opt), 0.1, s0)
    with pytest.raises(SimulationDiverged) as fresh:
        simulate(compile_loop(loop, dataclasses.replace(opt, newton_reuse=1)), 0.1, s0)
    assert "fresh-matrix" not in str(fresh.value)
    part, ref = info.value.partial, fresh.value.partial
    assert part.meta["newton_reuse_fallback_s"] == 0.0 and info.value.time <= 0.02
    assert info.value.time == fresh.value.time and np.array_equal(part.t, ref.t)
    assert_close(part.q, ref.q, EXACT, "q")


def _bending_rates(res: SimResult) -> np.ndarray:
    """Each section's ``|xid_i|`` (N, n) [rad/s], from the paper's (theta, phi).

    ``xi_i = theta_i (cos Phi_i, sin Phi_i)`` with ``Phi_i = phi_1 + ... + phi_i``, so
    ``|xid_i| = sqrt(thetad_i^2 + (theta_i Phid_i)^2)``: a second derivation of what
    simulate bounds in the loop's own coordinates.
    """
    big_phid = np.cumsum(res.qd[:, 1::2], axis=1)
    return np.hypot(res.qd[:, 0::2], res.q[:, 0::2] * big_phid)


@pytest.mark.parametrize("path", ["compiled", "virtual machine", "esdirk3"])
def test_the_rate_bound_ends_a_run_before_the_first_sample_past_it(path):
    # logged every step: from rest, the bending rates rise over the first samples (with a
    # fresh matrix: a kept one's run would fall back to it, and no longer be ``full``)
    e, loop, opt, _ = setup("B", "impedance_force", log_dt=5e-4, newton_reuse=1)
    if path == "esdirk3":
        opt = SimOptions(method="esdirk3", dt=opt.dt, log_dt=opt.log_dt, rtol=1e-2, atol=1e-4)
    cl = compile_loop(loop, opt, compiled=path != "virtual machine")
    s0 = loop.initial_state(e.q0)
    full = simulate(cl, 0.02, s0, rate_bound=np.inf)
    rates = _bending_rates(full).max(axis=1)
    bound = 0.5 * rates.max()
    first = int(np.argmax(rates > bound))
    assert rates[0] == 0 and 1 < first < len(rates) - 1
    with pytest.raises(SimulationDiverged, match=r"; rate_bound\): section [12] bent at") as info:
        simulate(cl, 0.02, s0, rate_bound=bound)
    part = info.value.partial
    assert info.value.time == full.t[first - 1] and len(part.t) == first
    assert np.array_equal(part.x, full.x[:first]) and np.array_equal(part.q, full.q[:first])
    assert f"at t = {full.t[first]:.6g} s" in str(info.value)


@pytest.mark.parametrize("method", ["sdirk2_id", "euler"])
def test_a_sampled_runaway_diverges_whatever_the_integrators_damping(method):
    # B admittance held at 1 kHz is a violently unstable sampled loop (the inner
    # compliance loop's fastest mode is a few thousand 1/s).  sdirk2_id and euler damp
    # the runaway enough to keep every state entry below state_bound, but a section
    # bent through more than a full turn within 0.1 s is no physical run.
    e, loop, opt, _ = setup("B", "admittance", method=method, dt=1e-4, control_rate=1000.0)
    cl = compile_loop(loop, opt)
    s0 = loop.initial_state(e.q0)
    unbounded = simulate(cl, 0.1, s0, rate_bound=np.inf)
    assert np.abs(unbounded.q[:, 0::2]).max() > 2 * np.pi
    with pytest.raises(SimulationDiverged, match=r"; rate_bound\): section [12] bent at") as info:
        simulate(cl, 0.1, s0)
    assert info.value.time <= 0.02 and "the closed loop itself is unstable" in str(info.value)
    # the last sample kept is below the bound, the next (the unbounded run's) above it
    from contirobot_casadi.simulation import RATE_BOUND

    n = len(info.value.partial.t)
    assert _bending_rates(info.value.partial).max() <= RATE_BOUND
    assert _bending_rates(unbounded)[n].max() > RATE_BOUND


def _first_bad_row(ts, y, nq, state_bound, rate_bound):
    """The first row failing a bound, read row by row from simulate's docstring, or None."""
    for i in range(len(ts)):
        if not (np.all(np.isfinite(ts[i])) and np.all(np.isfinite(y[i]))):
            return i
        xid = ts[i, 1 + nq:1 + 2 * nq]
        rates = [float(np.hypot(xid[2 * j], xid[2 * j + 1])) for j in range(nq // 2)]
        if np.max(np.abs(ts[i, 1:])) > state_bound or max(rates) > rate_bound:
            return i
    return None


def test_first_divergence_finds_the_first_row_past_a_bound():
    # The whole-chunk test that passes a quiet chunk must never pass one with a bad row:
    # random chunks with one or two planted faults (NaN, inf, a rate or a state just
    # above or just below its bound, in the states or the outputs) against a row-by-row
    # reading of the rules.
    from contirobot_casadi.simulation import _first_divergence

    rng = np.random.default_rng(11)
    nq, ns, ny = 4, 10, 22
    for trial in range(3000):
        n = int(rng.integers(1, 30))
        # (every fifth chunk at times beyond the bounds: the time is not a state)
        ts = np.c_[np.arange(n) * (0.01 if trial % 5 else 1e3), rng.normal(size=(n, ns))]
        y = rng.normal(size=(n, ny))
        sb, rb = [(1e6, 2e3), (3.0, 2.5), (np.inf, 1.0), (2.0, np.inf)][trial % 4]
        for _ in range(int(rng.integers(0, 3))):
            i, kind = int(rng.integers(n)), int(rng.integers(6))
            near = 1.0 + rng.choice([-1e-15, 1e-15, -0.3, 0.3])
            if kind == 0:
                ts[i, int(rng.integers(ns + 1))] = rng.choice([np.nan, np.inf, -np.inf])
            elif kind == 1:
                y[i, int(rng.integers(ny))] = rng.choice([np.nan, np.inf])
            elif kind == 2 and np.isfinite(rb):  # one section's rate near the bound
                j = int(rng.integers(nq // 2))
                ang = rng.uniform(0, 2 * np.pi)
                ts[i, 1 + nq + 2 * j:3 + nq + 2 * j] = rb * near * np.array([np.cos(ang),
                                                                              np.sin(ang)])
            elif kind == 3 and np.isfinite(sb):
                ts[i, 1 + int(rng.integers(ns))] = sb * near * rng.choice([-1, 1])
            elif kind == 4:
                ts[i, 1 + nq:1 + 2 * nq] *= 700.0  # rates of some hundreds to thousands
        want = _first_bad_row(ts, y, nq, sb, rb)
        got = _first_divergence(ts, y, nq, sb, rb)
        assert (got if got is None else got[0]) == want, (trial, got, want)


def test_initial_state_memo_is_the_casadi_call_and_each_callers_own():
    # Tuples of numbers (an experiment's q0) are memoised by value: the virtual machine's
    # own numbers for each, -0.0 and 0.0 told apart, and an array a caller may change.
    _, loop, _, _ = setup("B", "admittance")
    f, p = loop.model.functions["xi_from_q"], loop.model.p
    z0 = loop.controller.initial_state()
    cases = [((0.1, 0.2, 0.3, 0.4), None), ((0.1, 0.2, 0.3, 0.4), (1.0, 0.0, 0.0, 0.5)),
             ((0.0, -0.0, 0.0, 0.0), None), ((0.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, -1.0)),
             ((0, 1, 0, 2), None)]
    for _ in range(2):
        for q0, qd0 in cases:
            got = loop.initial_state(q0, qd0)
            xi, xid = f(q0, (0.0,) * 4 if qd0 is None else qd0, p)
            want = np.concatenate([np.array(xi).ravel(), np.array(xid).ravel(), z0])
            assert np.array_equal(got, want) and np.array_equal(np.signbit(got),
                                                               np.signbit(want)), q0
            got[:] = np.nan  # the caller's own: the next call is not changed
    with pytest.raises(ValueError, match="q0"):
        loop.initial_state((0.1, 0.2, 0.3))
