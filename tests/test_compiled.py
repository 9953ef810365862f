"""CompiledModel: the library behind Model's methods, against the symbolic original."""
import numpy as np
import pytest
from tolerances import EXACT, assert_close

from contirobot_casadi import RobotParams, build_model, codegen
from contirobot_casadi.compiled import CompiledModel, compile_model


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
    with pytest.raises(ValueError, match="input p must have 25 entries, got 24"):
        fd(z4, z4, z4, z6, p[:-1])
    with pytest.raises(ValueError, match="input qd has non-finite entries"):
        fd(z4, [0, np.nan, 0, 0], z4, z6, p)
    with pytest.raises(ValueError, match="takes 5 inputs"):
        fd(z4, z4, z4, p)
    with pytest.raises(ValueError, match=r"q must have shape \(4,\)"):
        compiled2.forward_dynamics(np.zeros(5), z4, z4)
    with pytest.raises(ValueError, match=r"tau\[2\] is not finite"):
        compiled2.forward_dynamics(z4, z4, [0, 0, np.inf, 0])
