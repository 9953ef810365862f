import numpy as np
import pytest

from contirobot_casadi import RobotParams, SectionParams, build_model


@pytest.hookimpl(tryfirst=True)
def pytest_cmdline_main(config):
    """Run the suite on every core (pytest-xdist), unless told otherwise.

    Here rather than ``-n`` in addopts, so that ``-p no:xdist`` and an install
    without xdist run serially instead of failing on an unknown option; ``-n 0``
    is serial too, and ``--pdb`` is never distributed.  Without ``--dist`` the
    tests are balanced one by one (``loadgroup``), except modules marked
    ``xdist_group``, whose costly module fixtures are then built on one worker
    only.  This runs before xdist's own hook (a conftest registers later).
    """
    opt = config.option
    if hasattr(config, "workerinput") or not hasattr(opt, "numprocesses"):
        return  # an xdist worker, or xdist not loaded
    if opt.numprocesses is None and not opt.usepdb:
        opt.numprocesses = "logical"  # every core the system gives (auto counts physical ones)
    if opt.numprocesses and opt.dist == "no":
        opt.dist = "loadgroup"


def pytest_collection_modifyitems(config, items):
    """Slow tests first, then the benchmarks, then the rest (each in collection order).

    Spread over workers, a long test dispatched last runs alone while the other
    workers idle; started first, the many short tests fill in around it.
    """
    def key(item):
        return (item.get_closest_marker("slow") is None,
                item.path.parent.name != "benchmarks")

    items.sort(key=key)  # stable: the same order in every worker


@pytest.fixture(scope="session")
def model2():
    """The default two-section robot (the paper's).

    The very model ``run_experiment`` uses (``default_model()``), so that the
    symbolic functions of this robot are derived once per process, not twice.
    """
    from contirobot_casadi.experiments import default_model

    return default_model()


@pytest.fixture(scope="session", params=[1, 2, 3], ids=lambda n: f"n{n}")
def model_n(request):
    """One, two and three sections; the third with different section lengths and disks."""
    n = request.param
    secs = [SectionParams(), SectionParams(length=0.04, n_disks=3, pitch_radius=2.5e-3),
            SectionParams(length=0.03, n_disks=4, disk_mass=1e-3)][:n]
    return build_model(RobotParams(sections=tuple(secs), gravity=(9.81, 1.0, -2.0)))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def compiled2(model2):
    """The default robot's compiled library (built once, cached across sessions)."""
    from contirobot_casadi.compiled import compile_model

    return compile_model(model2)


@pytest.fixture(scope="session")
def compiled_n(model_n):
    from contirobot_casadi.compiled import compile_model

    return compile_model(model_n)
