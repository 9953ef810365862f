"""CompiledModel: the library behind Model's methods, against the symbolic original."""
import dataclasses
import threading

import casadi as ca
import numpy as np
import pytest
from tolerances import EXACT, assert_close

from contirobot_casadi import RobotParams, SectionParams, build_model, codegen
from contirobot_casadi.compiled import CompiledFunction, CompiledModel, compile_model, load_build


def _random_inputs(model, f, rng):
    """Random inputs for Function f of model, by input name; x is a reachable FK point."""
    out = []
    for i in range(f.n_in()):
        name, size = f.name_in(i), f.numel_in(i)
        if name == "p":
            out.append(model.p * rng.uniform(0.8, 1.2, size))
        elif name == "x":
            out.append(model.fk(rng.uniform(0.1, 1.5, model.nq)))
        elif name == "sigma":
            out.append(rng.uniform(0, 1, size))
        else:
            v = rng.uniform(-1.5, 1.5, size)
            if name == "q" and rng.uniform() < 0.3:
                v[0::2] = 0.0  # the straight pose is an ordinary input
            out.append(v)
    return out


def test_every_compiled_function_equals_its_symbolic_original(model_n, compiled_n, rng):
    for name, f_sym in model_n.functions.items():
        f_c = compiled_n._direct[name]
        for _ in range(25):
            args = _random_inputs(model_n, f_sym, rng)
            want = f_sym.call(args)
            got = f_c(*args)
            for w, g in zip(want, got):
                assert_close(g, np.array(w), EXACT, f"{name} compiled vs symbolic")
        # and through casadi.external too
        args = _random_inputs(model_n, f_sym, rng)
        ext = compiled_n.functions[name].call(args)
        ref = f_sym.call(args)
        for w, g in zip(ref, ext):
            assert_close(np.array(g), np.array(w), EXACT, f"{name} external")


def test_compiled_model_methods_match(model2, compiled2, rng):
    assert isinstance(compiled2, CompiledModel) and compiled2.library.is_file()
    q, qd = rng.uniform(-1, 1, 4), rng.uniform(-1, 1, 4)
    for meth, args in [("fk", (q,)), ("jacobian", (q,)), ("jacobian_dot", (q, qd)),
                       ("mass_matrix", (q,)), ("coriolis_matrix", (q, qd)), ("gravity", (q,)),
                       ("forward_dynamics", (q, qd, np.zeros(4))),
                       ("inverse_dynamics", (q, qd, np.ones(4))),
                       ("tendon_lengths", (q,)), ("backbone_points", (q, 7))]:
        assert_close(getattr(compiled2, meth)(*args), getattr(model2, meth)(*args), EXACT, meth)
    assert np.array_equal(compiled2.default_params(), model2.p)
    assert_close(compiled2.ik(model2.fk(q * [1, 1, 1, 1] + [2, 0, 2, 0])),
                 model2.ik(model2.fk(q + [2, 0, 2, 0])), EXACT, "ik")


def test_parameters_change_without_rebuild(model2, compiled2):
    heavier = RobotParams(sections=tuple(
        s.__class__(**{**s.__dict__, "length": 0.07, "disk_mass": 5e-3})
        for s in model2.robot.sections))
    other = compiled2.with_robot(heavier)
    assert other.library == compiled2.library  # the same library
    q = np.array([0.4, 0.1, 0.6, -0.3])
    assert_close(other.mass_matrix(q), build_model(heavier).mass_matrix(q), EXACT, "M")
    assert not np.allclose(other.mass_matrix(q), compiled2.mass_matrix(q))
    with pytest.raises(ValueError, match="structure"):
        compiled2.with_robot(RobotParams.uniform(3))


def test_no_compiler_falls_back_with_warning(model2, monkeypatch):
    monkeypatch.setenv("CC", "no-such-compiler-anywhere")
    with pytest.raises(codegen.CompilerNotFound, match="no C compiler found"):
        codegen.find_compiler()
    with pytest.warns(RuntimeWarning, match="virtual machine"):
        vm = compile_model(model2)
    assert vm.library is None
    q = np.array([0.3, 0.1, 0.2, 0.4])
    assert np.array_equal(vm.mass_matrix(q), model2.mass_matrix(q))


def test_bad_inputs_to_compiled_path(compiled2):
    fd = compiled2._direct["forward_dynamics"]
    z4, z6, p = np.zeros(4), np.zeros(6), compiled2.p
    with pytest.raises(ValueError, match=f"input p must have {p.size} entries, got {p.size - 1}"):
        fd(z4, z4, z4, z6, p[:-1])
    with pytest.raises(ValueError, match="input qd has non-finite entries"):
        fd(z4, [0, np.nan, 0, 0], z4, z6, p)
    with pytest.raises(ValueError, match="takes 5 inputs"):
        fd(z4, z4, z4, p)
    with pytest.raises(ValueError, match=r"q must have shape \(4,\)"):
        compiled2.forward_dynamics(np.zeros(5), z4, z4)
    with pytest.raises(ValueError, match=r"tau\[2\] is not finite"):
        compiled2.forward_dynamics(z4, z4, [0, 0, np.inf, 0])


# ----------------------------------------------------------------- threads
def test_one_compiled_model_shared_by_four_threads(compiled2, rng):
    """4 threads x 1e4 calls on one CompiledModel give exactly the single-thread results."""
    n_calls = 10_000
    qs = rng.uniform(-1.5, 1.5, (n_calls, 4))
    qds = rng.uniform(-1.0, 1.0, (n_calls, 4))
    # Single-thread expectations, computed before any thread starts.
    want_m = [compiled2.mass_matrix(q) for q in qs]
    want_fd = [compiled2.forward_dynamics(q, qd, np.zeros(4)) for q, qd in zip(qs, qds)]
    direct = compiled2._direct["gravity"]
    want_g = [direct.call_unchecked(q, compiled2.p)[0].copy() for q in qs]
    ext = compiled2.functions["jacobian"]  # casadi.external on the same library
    want_j = {i: np.array(ext(qs[i], compiled2.p)) for i in range(0, n_calls, 10)}
    mismatches = [0] * 4

    def work(k):
        order = np.roll(np.arange(n_calls), 2500 * k)  # the threads at different inputs
        for i in order:
            # alternate two methods, the unchecked path and (less often: it is slow) the
            # casadi.external function
            if i in want_j:
                ok = np.array_equal(np.array(ext(qs[i], compiled2.p)), want_j[i])
            elif i % 3 == 0:
                ok = np.array_equal(compiled2.mass_matrix(qs[i]), want_m[i])
            elif i % 3 == 1:
                ok = np.array_equal(compiled2.forward_dynamics(qs[i], qds[i], np.zeros(4)),
                                    want_fd[i])
            else:
                ok = np.array_equal(direct.call_unchecked(qs[i], compiled2.p)[0], want_g[i])
            mismatches[k] += not ok

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert mismatches == [0, 0, 0, 0]


def _in_threads(fn, n):
    """``[fn(0), ..., fn(n - 1)]``, each in its own thread, all started at once."""
    out, errors = [None] * n, []
    barrier = threading.Barrier(n)

    def work(k):
        try:
            barrier.wait()
            out[k] = fn(k)
        except Exception as exc:  # noqa: BLE001 - reported below
            errors.append(repr(exc))

    threads = [threading.Thread(target=work, args=(k,)) for k in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    return out


@pytest.mark.slow
def test_concurrent_experiments_equal_sequential_runs(monkeypatch):
    """Four run_experiment calls at once (different gains) are bitwise the sequential runs;
    before per-thread buffers they crashed or raised a false SimulationDiverged."""
    from contirobot_casadi import experiments, loop

    damping = [30.0, 40.0, 50.0, 60.0]  # Dd [N s/m]: changes the approach to the wall

    def run(k):
        return experiments.run_experiment("B", "impedance_force", duration=0.5, Dd=damping[k])

    seq = [run(k) for k in range(4)]
    for _ in range(3):  # the failure was intermittent
        for got, want in zip(_in_threads(run, 4), seq):
            assert np.array_equal(got.t, want.t) and np.array_equal(got.q, want.q)
            assert np.array_equal(got.f_ext, want.f_ext)
    assert len({float(r.q[-1, 0]) for r in seq}) == 4  # and the gains mattered

    # Loops built and compiled concurrently (empty caches; CasADi's symbolics are
    # thread-safe) equal loops built one at a time.
    jobs = [("admittance", {"k_ap": 0.9}), ("impedance_force", {"Dd": 45.0}),
            ("admittance", {"k_ap": 0.6}), ("impedance_force", {"Dd": 55.0})]

    def fresh(k):
        return experiments.run_experiment("B", jobs[k][0], duration=0.5, **jobs[k][1])

    monkeypatch.setattr(loop, "_LOOPS", {})
    monkeypatch.setattr(experiments, "_COMPILED", {})
    together = _in_threads(fresh, 4)
    monkeypatch.setattr(loop, "_LOOPS", {})
    monkeypatch.setattr(experiments, "_COMPILED", {})
    for k, got in enumerate(together):
        want = fresh(k)
        assert np.array_equal(got.q, want.q) and np.array_equal(got.f_ext, want.f_ext)


# ----------------------------------------------------------------- stale libraries
@pytest.mark.slow  # two fresh builds
def test_rebuild_in_the_same_folder_loads_the_new_library(tmp_path):
    """A 1-disk robot built where a 5-disk one was: its M is the 1-disk model's, not the 5's."""
    five = build_model(RobotParams(sections=(SectionParams(n_disks=5),)))
    one = build_model(RobotParams(sections=(SectionParams(n_disks=1),)))
    q = np.array([0.7, 0.3])
    c5 = compile_model(five, tmp_path / "same")
    assert_close(c5.mass_matrix(q), five.mass_matrix(q), EXACT, "M, 5 disks")
    c1 = compile_model(one, tmp_path / "same")
    assert c1.library == c5.library  # the same file name in the same folder
    assert not np.allclose(five.mass_matrix(q), one.mass_matrix(q), rtol=0.1)
    assert_close(c1.mass_matrix(q), one.mass_matrix(q), EXACT, "M, 1 disk, direct")
    assert_close(np.array(c1.functions["mass_matrix"](q, c1.p)), one.mass_matrix(q), EXACT,
                 "M, 1 disk, casadi.external")
    assert_close(c5.mass_matrix(q), five.mass_matrix(q), EXACT, "the first keeps its library")


@pytest.mark.slow  # two fresh builds
def test_second_loop_in_the_same_build_dir_runs_its_full_duration(tmp_path):
    """Loops with another log_dt built into one folder each run as CasADi's VM runs them."""
    from contirobot_casadi.controllers import Compliance
    from contirobot_casadi.environment import Environment
    from contirobot_casadi.simulation import (Reference, SimOptions, build_loop, compile_loop,
                                              simulate)

    model = build_model(RobotParams(sections=(SectionParams(n_disks=1),)))
    loop = build_loop(model, Compliance(Kp=40.0, Kv=100.0), Environment(),
                      Reference(q_start=(0.3, 0.1)))
    s0 = loop.initial_state([0.1, 0.0])
    for log_dt in (0.01, 0.02):
        opt = SimOptions(dt=1e-3, log_dt=log_dt, chunk=5)
        got = simulate(compile_loop(loop, opt, build_dir=tmp_path / "loop"), 0.4, s0)
        want = simulate(compile_loop(loop, opt, compiled=False), 0.4, s0)
        assert got.t[-1] == pytest.approx(0.4) and len(got.t) == round(0.4 / log_dt) + 1
        assert_close(got.q, want.q, EXACT, f"q, log_dt = {log_dt}")


def test_load_build_checks_the_library_is_the_one_built(tmp_path):
    x = ca.SX.sym("x", 2)
    tiny = codegen.generate({"f": ca.Function("f", [x], [3 * x])}, "tiny")
    res = codegen.build(tiny, tmp_path / "t")
    path, lib = load_build(res)
    assert path == res.versioned_library and path.name.startswith("libtiny-")
    assert load_build(res)[1] is lib  # loaded once
    f = CompiledFunction(lib, "tiny_f")
    assert np.array_equal(f([1.0, -2.0])[0].ravel(), [3.0, -6.0])
    # a build whose library was replaced since is refused, not loaded
    forged = dataclasses.replace(res, sha256="0" * 64)
    with pytest.raises(RuntimeError, match="no longer the library that was built"):
        load_build(forged)


# ----------------------------------------------------------------- argument checks
def test_call_unchecked_rejects_a_wrong_number_of_inputs(compiled2):
    fd = compiled2._direct["forward_dynamics"]
    z4, z6, p = np.zeros(4), np.zeros(6), compiled2.p
    fd.call_unchecked(np.ones(4), z4, z4, z6, p)  # fills the buffers with q = 1
    with pytest.raises(ValueError, match=r"takes 5 inputs \(q, qd, tau, f_ext, p\), got 4"):
        fd.call_unchecked(z4, z4, z6, p)
    with pytest.raises(ValueError, match="takes 5 inputs"):
        fd.call_unchecked(z4, z4, z4, z6, p, p)


def test_huge_finite_inputs_raise_instead_of_returning_nan(compiled2, model2):
    q, z4, z6, p = np.array([0.3, 0.1, 0.5, -0.2]), np.zeros(4), np.zeros(6), compiled2.p
    fd = compiled2._direct["forward_dynamics"]
    huge = np.full(4, 1e300)
    # the symbolic model overflows there too: the inputs are out of the model's range
    assert not np.isfinite(np.array(model2.functions["forward_dynamics"](q, huge, z4, z6, p))).all()
    with pytest.raises(ValueError, match=r"contirobot_forward_dynamics: output qdd is not finite "
                                         r"although every input is .*qd 1e\+300"):
        fd(q, huge, z4, z6, p)
    with pytest.raises(ValueError, match="forward_dynamics: output qdd is not finite"):
        compiled2.forward_dynamics(q, huge, z4)
    # large but representable inputs are computed, as the symbolic model computes them
    big = np.full(4, 1e100)
    assert_close(compiled2.forward_dynamics(q, z4, big), model2.forward_dynamics(q, z4, big),
                 EXACT, "fd at tau = 1e100")
    # the unchecked path leaves non-finite outputs to the caller, as documented
    assert not np.isfinite(fd.call_unchecked(q, huge, z4, z6, p)[0]).all()


@pytest.mark.parametrize("m", ["model2", "compiled2"])
def test_ik_tolerance_is_validated(m, request):
    model = request.getfixturevalue(m)
    unreachable = [0.0, 0.0, 0.06, 0.0, 0.0, 0.1]  # longer than the section
    for tol in [np.nan, 0.0, -1e-9, np.inf, "1e-9", True, None]:
        with pytest.raises(ValueError, match="tol must be a finite number > 0"):
            model.ik(unreachable, tol=tol)
    with pytest.raises(ValueError, match="not reachable"):
        model.ik(unreachable, tol=1e-3)


@pytest.mark.parametrize("m", ["model2", "compiled2"])
def test_ik_of_a_section_bent_beyond_a_full_turn(m, request):
    """theta in [0, 2 pi] comes back; beyond, the error names the turn and the true theta."""
    model = request.getfixturevalue(m)
    for q in ([6.2, 0.3, 0.5, 0.2], [0.4, -2.0, 6.0, 3.1]):
        assert np.allclose(model.ik(model.fk(q)), q, rtol=0, atol=1e-9)
    for q, section, theta in (([7.0, 0.3, 0.5, 0.2], 0, "7 rad"),
                              ([0.5, 0.3, 13.5, 0.2], 1, "13.5 rad")):
        with pytest.raises(ValueError, match=rf"section {section} bent beyond a full turn "
                                             rf"\(theta = {theta} > 2 pi"):
            model.ik(model.fk(q))
