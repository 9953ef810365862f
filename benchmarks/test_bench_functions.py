"""1. Per-function cost: CasADi's virtual machine, casadi.external, the direct ctypes path,
and a C loop over the library (the machine's own limit for this code)."""
import numpy as np
import pytest

from benchsupport import c_ns_per_call

FUNCTIONS = ["fk", "jacobian", "jacobian_dot", "mass_matrix", "coriolis_matrix", "gravity",
             "forward_dynamics", "inverse_dynamics"]
PATHS = ["casadi_vm", "casadi_external", "ctypes", "ctypes_unchecked"]


def _inputs(model, f):
    rng = np.random.default_rng(0)
    return [model.p if f.name_in(i) == "p" else rng.uniform(0.1, 0.9, f.numel_in(i))
            for i in range(f.n_in())]


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("name", FUNCTIONS)
def test_function_call(benchmark, model2, compiled2, name, path):
    args = _inputs(model2, model2.functions[name])
    call = {"casadi_vm": lambda: model2.functions[name](*args),
            "casadi_external": lambda: compiled2.functions[name](*args),
            "ctypes": lambda: compiled2._direct[name](*args),
            "ctypes_unchecked": lambda: compiled2._direct[name].call_unchecked(*args)}[path]
    ref = model2.functions[name].call(args)
    out = call()
    out = [np.array(o) for o in (out if isinstance(out, (list, tuple)) else [out])]
    assert np.allclose(np.array(out[0]).ravel(), np.array(ref[0]).ravel(), rtol=1e-12, atol=0)
    benchmark.group = f"function {name}"
    benchmark.extra_info.update(function=name, path=path,
                                sx_instructions=model2.functions[name].n_instructions())
    benchmark(call)


@pytest.mark.parametrize("name", FUNCTIONS)
def test_function_c_harness(benchmark, compiled2, c_bench, name):
    """The library called from C in a loop; recorded as ns/call in extra_info."""
    result = {}

    def run():
        result["ns"] = c_ns_per_call(c_bench, compiled2.library, name, 100000)

    benchmark.pedantic(run, rounds=1, iterations=1)
    assert result["ns"] > 0
    benchmark.group = f"function {name}"
    benchmark.extra_info.update(function=name, path="c_harness", c_ns_per_call=result["ns"])
