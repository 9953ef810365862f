"""The embeddable C library: controllers, the loop step from C and from threads, runtime dt."""
import dataclasses
import os
import re
import shutil
import subprocess

import casadi as ca
import numpy as np
import pytest
from tolerances import EXACT, FD, FD_STEP, assert_close

from contirobot_casadi import codegen, compiled_loop, embedded, simulation
from contirobot_casadi.controllers import Admittance, Compliance, Impedance, ImpedanceForce
from contirobot_casadi.experiments import default_model, experiment, run_experiment, setup
from c_examples import build_examples

needs_make = pytest.mark.skipif(shutil.which("make") is None, reason="needs make")


@pytest.fixture(scope="session")
def library():
    """What ``contirobot build`` compiles by default, built once (the cache keeps it)."""
    code = embedded.library_code(default_model())
    return code, codegen.build(code)


@pytest.fixture(scope="session")
def examples(library, tmp_path_factory):
    """The C examples built with their Makefile against the library (the user's command)."""
    return build_examples(tmp_path_factory.mktemp("examples"), library[1].out_dir,
                          "closed_loop_demo", "loop_threads")


def _lines(stdout):
    return {ln.split()[0]: ln.split()[1:] for ln in stdout.splitlines() if ln.strip()}


# --------------------------------------------------------------------------- from C
def test_c_demo_runs_experiment_b_as_run_experiment_does(examples):
    run = subprocess.run([str(examples / "closed_loop_demo")], capture_output=True, text=True,
                         check=True, env={"PATH": os.environ.get("PATH", "")})
    out = _lines(run.stdout)
    # the demo steps with loop_step, a fresh Newton matrix each step (newton_reuse 1)
    res = run_experiment("B", "impedance_force", newton_reuse=1)
    assert int(out["steps"][0]) == 40000 and float(out["t"][0]) == pytest.approx(20.0, abs=1e-12)
    force = float(out["final_force_N"][0])
    # The same generated step, called from C by hand and by the driver from Python.
    assert_close(np.array([force]), res.f_ext[-1, 3:4], EXACT, "final force")
    assert_close(np.array(out["tip"], dtype=float), res.x[-1, 3:], EXACT, "final tip")
    # Explicit impedance force control settles on its set-point (the paper's 0.5 N).
    assert abs(force - 0.5) < 1e-3


def test_c_demo_gain_is_a_runtime_entry_of_p(examples):
    run = subprocess.run([str(examples / "closed_loop_demo"), "0.5", "5e-4", "60"],
                         capture_output=True, text=True, check=True)
    res = run_experiment("B", "impedance_force", duration=0.5, newton_reuse=1,
                         Kd=(0.2, 0.2, 0.2, 60.0, 0.2, 0.2))
    assert_close(np.array(_lines(run.stdout)["tip"], dtype=float), res.x[-1, 3:], EXACT, "tip")


def test_four_threads_give_the_single_thread_results_bitwise(examples):
    run = subprocess.run([str(examples / "loop_threads"), "4", "2000"], capture_output=True,
                         text=True)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "mismatches 0" in run.stdout
    xi1 = re.findall(r"xi_1 (\S+)", run.stdout)
    assert len(set(xi1)) == 4  # four different set-points: a mix-up could not hide


@pytest.mark.skipif(shutil.which("valgrind") is None, reason="needs valgrind")
@pytest.mark.parametrize("tool", ["memcheck", "helgrind"])
def test_threads_under_valgrind(examples, tool):
    # memcheck: no invalid or uninitialised access; helgrind: no data race between threads.
    run = subprocess.run(["valgrind", "-q", f"--tool={tool}", "--error-exitcode=3",
                          str(examples / "loop_threads"), "4", "200"],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "mismatches 0" in run.stdout


# --------------------------------------------------------------------------- the header
def test_header_documents_reentrancy_layout_and_calling_sequence(library):
    code, res = library
    header = res.header.read_text()
    assert "re-entrant, no allocation, no global mutable state" in header
    assert "contirobot_loop_step(arg, res, iw, w, 0)" in header
    for sym in ("loop_step", "loop_outputs", "loop_run", "loop_defaults",
                *(f"controller_{k}" for k in embedded.CONTROLLER_KINDS)):
        assert re.search(rf"\bint contirobot_{sym}\(", header), sym
    macros = {m: int(v) for m, v in re.findall(r"#define (CONTIROBOT_\w+) (\d+)\n", header)}
    # Offsets into P, checked against experiment B's own numbers.
    s0, prm = (np.array(o).ravel() for o in
               ca.external("contirobot_loop_defaults", str(res.library)).call([]))
    exp = experiment("B")
    assert prm.size == macros["CONTIROBOT_LOOP_NP"] and s0.size == macros["CONTIROBOT_LOOP_NS"]
    assert prm[macros["CONTIROBOT_P_FORCE"]] == 0.5
    assert prm[macros["CONTIROBOT_P_WALL_3_POSITIONS"]] == 0.0301
    assert prm[macros["CONTIROBOT_P_WALL_3_STIFFNESS"]] == 1e4
    assert prm[macros["CONTIROBOT_P_KD"] + 3] == 100.0
    _, loop, _, _ = setup("B", "impedance_force")
    assert np.array_equal(s0, loop.initial_state(exp.q0))
    # Gains of the controllers: names and offsets in the comment and as macros.
    assert re.search(r"contirobot_controller_admittance: gains \[17\]", header)
    assert macros["CONTIROBOT_GAIN_IMPEDANCE_FORCE_WALL_POSITION"] == 21
    assert macros["CONTIROBOT_GAIN_ADMITTANCE_INNER_KV"] == 11


def test_generated_code_has_no_mutable_globals(library):
    _assert_no_mutable_globals(library[0])


def test_adaptive_library_has_no_mutable_globals_and_documents_its_driver():
    """The esdirk3 library: its hand-written driver scanned like the rest; no fixed step."""
    _, loop, _, _ = setup("A", "compliance")
    code = embedded.generate("contirobot", loop=loop, method="esdirk3")
    assert "contirobot_loop_run_adaptive.c" in code.sources
    assert not any("loop_step" in f or f.endswith("loop_run.c") for f in code.sources)
    _assert_no_mutable_globals(code)
    header = code.header
    assert "int contirobot_loop_run_adaptive(const casadi_real* ts0" in header
    assert "contirobot_loop_run_adaptive_work(&n_arg, &n_res, &n_iw, &n_w)" in header
    assert "contirobot_loop_jacobian" in header and "contirobot_loop_rhs" in header


def test_split_library_has_no_mutable_globals_and_documents_its_driver():
    """newton_reuse > 1: the split pair and loop_reuse.c, scanned; the header says how to
    call loop_run_reuse; the default library has none of it."""
    _, loop, _, _ = setup("B", "impedance_force")
    for sampled, pre in ((False, "loop"), (True, "plant")):
        code = embedded.generate("contirobot", loop=loop, method="sdirk3_id", newton_iters=1,
                                 sampled=sampled, split=True)
        assert {f"contirobot_{pre}_newton.c", f"contirobot_{pre}_stages.c"} <= set(code.sources)
        assert f"contirobot_{pre}_step.c" not in code.sources
        _assert_no_mutable_globals(code)
        driver = code.sources["contirobot_loop_run.c"]
        assert "#define CR_NW 16\n" in driver and "int CR(loop_run_reuse)(" in driver
        header = code.header
        assert "int contirobot_loop_run_reuse(const casadi_real* ts0" in header
        assert f"int contirobot_{pre}_step(const casadi_real** arg" in header
        assert "bound, newton_reuse, ts_log, y_log, arg, res," in header
    default = embedded.generate("contirobot", loop=loop, method="sdirk3_id", newton_iters=1)
    assert "loop_run_reuse" not in default.header and "CR_NW" not in "".join(default.sources.values())


def _assert_no_mutable_globals(code):
    for fname, src in code.sources.items():
        # File-scope variables: anything declared static that is not const or a function.
        for m in re.finditer(r"^static (?!const\b|inline\b)[^;(]*[;=]", src, re.M):
            pytest.fail(f"{fname}: mutable global {m.group(0)!r}")
        # ... and exported ones (bodies are indented; file scope starts in column 0).
        for m in re.finditer(r"^(?:casadi_real|casadi_int|int|double|long|char)\b[^;(]*[;=]",
                             src, re.M):
            pytest.fail(f"{fname}: global variable {m.group(0)!r}")
        assert "malloc" not in src and "calloc" not in src, fname


# --------------------------------------------------------------------------- controllers
def _ctrl(controller, model=None):
    model = default_model() if model is None else model
    cf = embedded.controller_function(model, controller)
    gains = np.concatenate([np.asarray(v, dtype=float).ravel() for _, _, _, v in cf.gains])
    return cf, gains


Q = np.array([0.35, 0.2, 0.6, -0.3])
QD = np.array([0.1, -0.2, 0.05, 0.3])


def test_compliance_is_a_virtual_spring_plus_gravity():
    model = default_model()
    cf, gains = _ctrl(Compliance(Kp=40.0, Kv=0.0))
    x_d = model.fk(Q) + np.array([0.0, 0.0, 0.0, 0.004, -0.002, 0.003])
    tau, _ = (np.array(o).ravel() for o in
              cf.function(0.0, Q, np.zeros(4), [], np.zeros(6), x_d, gains, 1e-3, model.p))

    def spring_energy(q):
        e = x_d - model.fk(q)
        return 0.5 * 40.0 * e @ e

    # tau - G = -dV/dq of the spring, by central differences of the kinematics.
    grad = np.array([(spring_energy(Q + FD_STEP * e) - spring_energy(Q - FD_STEP * e))
                     / (2 * FD_STEP) for e in np.eye(4)])
    assert_close(tau - model.gravity(Q), -grad, FD, "virtual spring")


def test_impedance_controller_holds_the_robot_at_rest_on_target():
    # x = x_d, qd = 0, no contact: the law must cancel gravity and elasticity exactly,
    # so the robot stays put (qdd = 0 from the model's forward dynamics).
    model = default_model()
    cf, gains = _ctrl(Impedance())
    tau, _ = (np.array(o).ravel() for o in
              cf.function(0.0, Q, np.zeros(4), [], np.zeros(6), model.fk(Q), gains, 1e-3,
                          model.p))
    qdd = model.forward_dynamics(Q, np.zeros(4), tau)
    assert np.abs(qdd).max() < 1e-8 * np.abs(model.gravity(Q)).max()


def test_impedance_force_is_impedance_about_the_contact_reference():
    # Paper eq. 17: the contact component's reference is x_e + F_d / k_eq.
    model = default_model()
    k_e, x_e, f_d, kd = 2e4, 0.031, 0.7, 80.0
    ctrl = ImpedanceForce(Kd=(1.0, 1.0, 1.0, kd, 1.0, 1.0), force=f_d)
    cf, gains = _ctrl(ctrl)
    names = [g[0] for g in cf.gains]
    assert names[-2:] == ["wall_stiffness", "wall_position"]
    gains[-2:] = [k_e, x_e]
    f_meas = np.array([0, 0, 0, 0.3, 0, 0.0])
    x_d = model.fk(Q)
    tau_f, _ = cf.function(0.0, Q, QD, [], f_meas, x_d, gains, 1e-3, model.p)
    imp, g_imp = _ctrl(Impedance(Kd=ctrl.Kd, Dd=ctrl.Dd, Md=ctrl.Md))
    ref = x_d.copy()
    ref[3] = x_e + f_d / (kd * k_e / (kd + k_e))
    tau_i, _ = imp.function(0.0, Q, QD, [], f_meas, ref, g_imp, 1e-3, model.p)
    assert_close(np.array(tau_f).ravel(), np.array(tau_i).ravel(), EXACT, "eq. 17")


def test_admittance_state_update_is_forward_euler_of_its_pid():
    model = default_model()
    ctrl = Admittance(force=0.5, filter_time=0.02)
    cf, gains = _ctrl(ctrl)
    z = np.array([0.12, 0.4])
    f_meas = np.array([0, 0, 0, 0.3, 0, 0.0])
    period = 2e-3
    _, z_next = cf.function(0.0, Q, QD, z, f_meas, model.fk(Q), gains, period, model.p)
    e = 0.5 - 0.3
    expected = z + period * np.array([e, (e - z[1]) / 0.02])
    assert_close(np.array(z_next).ravel(), expected, EXACT, "z_next")


@pytest.mark.parametrize("exp_name,kind", [("B", "impedance_force"), ("B", "admittance"),
                                           ("A", "compliance"), ("A", "impedance")])
def test_controller_equals_the_one_the_loop_simulates(exp_name, kind):
    # Fed the loop's own sensed force and reference, the embeddable controller gives
    # the loop's torque: a robot running it runs what simulate integrates.
    e, loop, _, _ = setup(exp_name, kind)
    model, prm = loop.model, loop.param_vector()
    cf, _ = _ctrl(loop.controller)
    layout = {n: (o, k) for n, o, k, _ in embedded.param_layout(loop)}
    gains = []
    for name, _, size, _ in cf.gains:
        if name.startswith("wall_"):
            c = loop.controller.component
            key = f"wall[{c}].stiffness" if name == "wall_stiffness" else f"wall[{c}].positions"
        else:
            key = name
        o, k = layout[key]
        gains.append(prm[o:o + size])
    t = 3.0
    # The loop integrates in xi; the embeddable controller takes and returns (theta, phi).
    s = loop.initial_state(Q, QD)
    s[8:] += 0.01
    outputs = np.concatenate([np.array(v).ravel() for v in loop.functions["outputs"](t, s, prm)])
    x_d, f_ext = outputs[6:12], outputs[12:18]
    # Back to the paper's coordinates by the loop's own (numpy) conversion, not by the
    # xi_jacobian the controller uses: q, qd and tau_q = A^T tau_xi.
    paper, y_paper = loop.to_paper(s[None, :], outputs[None, :])
    q, qd, z = paper[0, :4], paper[0, 4:8], paper[0, 8:]
    assert_close(q, Q, EXACT, "q round trip")
    assert_close(qd, QD, EXACT, "qd round trip")
    tau, z_next = cf.function(t, q, qd, z, f_ext, x_d, np.concatenate(gains), 1e-3, model.p)
    _, zdot = loop.functions["control"](t, s, prm)
    assert_close(np.array(tau).ravel(), y_paper[0, 18:22], EXACT, f"{kind} tau")
    if z.size:
        assert_close(np.array(z_next).ravel(), z + 1e-3 * np.array(zdot).ravel(), EXACT, "z")


@pytest.mark.parametrize("kind", ["compliance", "impedance", "admittance"])
def test_controller_is_finite_at_a_straight_section(kind):
    # theta_2 = 0: (theta, phi) is singular there, xi is not. The embeddable controller
    # gives the loop's torque, mapped back by the loop's own conversion (to_paper takes
    # phi_2 = 0 for a section straight from the start, so the measured phi_2 is 0 too),
    # and no torque along phi_2: a straight section has no bending plane to turn.
    _, loop, _, _ = setup("A" if kind != "admittance" else "B", kind)
    model, prm = loop.model, loop.param_vector()
    cf, _ = _ctrl(loop.controller)
    layout = {n: (o, k) for n, o, k, _ in embedded.param_layout(loop)}
    gains = np.concatenate([prm[layout[n][0]:layout[n][0] + size] for n, _, size, _ in cf.gains])
    q, qd = np.array([0.35, 0.2, 0.0, 0.0]), np.array([0.1, -0.2, 0.05, 0.0])
    s = loop.initial_state(q, qd)
    assert s[2] == 0.0 and s[3] == 0.0  # straight in xi
    outputs = np.concatenate([np.array(v).ravel() for v in loop.functions["outputs"](1.0, s, prm)])
    _, y_paper = loop.to_paper(s[None, :], outputs[None, :])
    tau, _ = cf.function(1.0, q, qd, s[8:], outputs[12:18], outputs[6:12], gains, 1e-3,
                         model.p)
    tau = np.array(tau).ravel()
    assert np.all(np.isfinite(tau)) and tau[3] == 0.0
    assert_close(tau, y_paper[0, 18:22], EXACT, f"{kind} tau at a straight section")


def test_controller_errors():
    with pytest.raises(ValueError, match="controller must be a Controller"):
        embedded.controller_function(default_model(), "compliance")
    with pytest.raises(ValueError, match="component = 9, but the task space has 6"):
        embedded.controller_function(default_model(), ImpedanceForce(component=9))
    e, loop, _, _ = setup("B", "impedance_force")
    with pytest.raises(ValueError, match="initial_state must have 8 entries"):
        embedded.generate(loop=loop, initial_state=np.zeros(3))


# --------------------------------------------------------------------------- dt at run time
def test_dt_log_dt_and_chunk_are_runtime_inputs(monkeypatch):
    builds = []
    real = codegen.build

    def counting(code, *a, **kw):
        builds.append(code.digest)
        return real(code, *a, **kw)

    monkeypatch.setattr(compiled_loop, "_LIBRARIES", {})  # forget what this process built
    # and what the cache's index says (it would find the library without codegen.build)
    monkeypatch.setattr(compiled_loop, "_indexed_build", lambda *a: None)
    monkeypatch.setattr(codegen, "build", counting)
    e, loop, opt, _ = setup("B", "impedance_force")
    s0 = loop.initial_state(e.q0)
    runs = {}
    for dt, log_dt, chunk in ((5e-4, 1e-2, 250), (1e-3, 2e-2, 7)):
        o = dataclasses.replace(opt, dt=dt, log_dt=log_dt, chunk=chunk)
        cl = simulation.compile_loop(loop, o)
        runs[dt] = (cl.build, simulation.simulate(cl, 0.4, s0))
    assert len(builds) == 1  # one library for both
    (b1, r1), (b2, r2) = runs[5e-4], runs[1e-3]
    assert b1.library == b2.library and b2.cached
    assert r1.meta["steps"] == 800 and r2.meta["steps"] == 400 and len(r2.t) == 21
    # Each ran its own step: close (both accurate) but not the same numbers.
    assert 0 < np.abs(r1.x[::2] - r2.x).max() < 1e-5


def test_only_structure_reaches_the_loop_library():
    # Other gains, walls and reference: the same sources and header, so the same build.
    _, a, opt, _ = setup("B", "impedance_force")
    _, b, _, _ = setup("B", "impedance_force", Kd=7.0, force=0.9)
    b = dataclasses.replace(b, reference=dataclasses.replace(b.reference, q_start=(0.1,) * 4))
    assert not np.array_equal(a.param_vector(), b.param_vector())
    code_a = embedded.generate(loop=a, method=opt.method, newton_iters=opt.newton_iters)
    code_b = embedded.generate(loop=b, method=opt.method, newton_iters=opt.newton_iters)
    assert code_a.digest == code_b.digest
    # The integrator is structure.
    assert embedded.generate(loop=a, method="rk4").digest != code_a.digest


def test_runtime_dt_matches_the_fixed_count_formulation():
    # The C driver (run-time counts) against CasADi's fold/mapaccum (counts fixed at
    # construction), on the virtual machine: continuous and sampled-data control.
    for kw in ({"dt": 1e-3, "log_dt": 5e-3, "chunk": 4},
               {"dt": 1e-4, "control_rate": 5000.0, "log_dt": 2e-3, "chunk": 10}):
        a = run_experiment("B", "admittance", duration=0.04, **kw)
        b = run_experiment("B", "admittance", duration=0.04, compiled=False, **kw)
        assert a.meta["compiled"] and not b.meta["compiled"]
        assert np.allclose(a.x, b.x, rtol=1e-10, atol=1e-14), kw
        assert np.allclose(a.z, b.z, rtol=1e-10, atol=1e-14), kw


# --------------------------------------------------------------------------- saying so
def _tiny_code(name):
    x = ca.SX.sym("x", 2)
    return codegen.generate({"f": ca.Function("f", [x], [ca.sin(x) * x[0]], ["x"], ["y"])},
                            name)


def test_announces_a_compile_only_when_one_runs(tmp_path, capfd):
    code = _tiny_code("announce_test")
    simulation.build_announced(code, tmp_path / "b", "the tiny library")
    err = capfd.readouterr().err
    assert err == f"compiling the tiny library (once; cached in {tmp_path / 'b'})\n"
    again = simulation.build_announced(code, tmp_path / "b", "the tiny library")
    assert again.cached and capfd.readouterr().err == ""


def test_run_experiment_announces_with_progress_only(monkeypatch, capfd):
    # Pretend nothing is built: the library is still found in the cache (no real compile).
    monkeypatch.setattr(compiled_loop, "_LIBRARIES", {})
    monkeypatch.setattr(compiled_loop, "_looks_built", lambda out, name: False)
    import contirobot_casadi.experiments as experiments

    monkeypatch.setattr(experiments, "_COMPILED", {})
    run_experiment("B", "impedance_force", duration=0.02)
    assert "compiling" not in capfd.readouterr().err
    monkeypatch.setattr(compiled_loop, "_LIBRARIES", {})
    monkeypatch.setattr(experiments, "_COMPILED", {})
    run_experiment("B", "impedance_force", duration=0.02, progress=True)
    first = capfd.readouterr().err.splitlines()[0]
    assert re.fullmatch(r"compiling the closed loop for impedance_force/B \(sdirk2_id, "
                        r"split Newton\) "
                        r"\(once; cached in .+\)", first), first


def test_cli_build_announces(tmp_path, capfd):
    from contirobot_casadi.cli import main

    small = ["--sections", "1", "--n-quad", "2"]  # a small library: a short compile
    assert main(["build", "--out", str(tmp_path / "lib"), *small]) == 0
    err = capfd.readouterr().err
    assert err.startswith(f"compiling the C library (once; cached in {tmp_path / 'lib'})\n")
    header = (tmp_path / "lib" / "include" / "contirobot.h").read_text()
    assert "contirobot_controller_impedance_force" in header and "loop_step" not in header
    assert main(["build", "--out", str(tmp_path / "lib"), *small]) == 0
    assert "compiling" not in capfd.readouterr().err


@pytest.mark.parametrize("argv,msg", [
    (["-c", "pid"], "unknown controller 'pid'"),
    (["--sections", "3", "-c", "impedance"], "defined for two sections"),
])
def test_cli_build_errors_are_one_line(tmp_path, capfd, argv, msg):
    from contirobot_casadi.cli import main

    assert main(["build", "--out", str(tmp_path / "x"), *argv]) == 2
    err = capfd.readouterr().err
    assert err.startswith("contirobot: error: ") and msg in err and err.count("\n") == 1
    assert not (tmp_path / "x" / "lib").exists()
