"""4. Fresh and cached build of the default robot's library."""
import itertools

from contirobot_casadi import codegen

_count = itertools.count()


def test_build_fresh(benchmark, model2, tmp_path):
    code = codegen.generate_model(model2)

    def setup():
        return (code, tmp_path / f"fresh{next(_count)}"), {}

    res = benchmark.pedantic(codegen.build, setup=setup, rounds=2, iterations=1)
    benchmark.group = "build"
    benchmark.extra_info.update(kind="fresh", files=len(code.sources))
    assert res is None or not res.cached


def test_build_cached(benchmark, model2, tmp_path):
    code = codegen.generate_model(model2)
    codegen.build(code, tmp_path / "cached")
    res = benchmark(codegen.build, code, tmp_path / "cached")
    benchmark.group = "build"
    benchmark.extra_info.update(kind="cached")
    assert res.cached
