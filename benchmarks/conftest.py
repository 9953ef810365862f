"""Fixtures of the benchmark suite.

Run quickly (each benchmark once, as CI does): ``python -m pytest benchmarks``.
Full run and BENCHMARKS.md: ``python benchmarks/run.py``.
"""
import pytest
from benchsupport import Scenario
from c_examples import build_examples

from contirobot_casadi.compiled import compile_model
from contirobot_casadi.experiments import default_model


@pytest.fixture(scope="session")
def model2():
    """The paper's robot: the model ``run_experiment`` uses (its functions derived once)."""
    return default_model()


@pytest.fixture(scope="session")
def compiled2(model2):
    return compile_model(model2)


@pytest.fixture(scope="session")
def c_bench(tmp_path_factory, compiled2):
    """The C timing harness, built with the examples' Makefile."""
    work = build_examples(tmp_path_factory.mktemp("examples"), compiled2.build.out_dir, "bench")
    return work / "bench"


@pytest.fixture(scope="session", params=["A", "B"])
def scenario(request):
    return Scenario(request.param)
