"""compile_loop's library index: a process finds a cached loop library without generating C.

Every test runs in a private cache holding a copy of one small loop library (built once,
through the ordinary cache), so breaking a build here never touches the shared cache.
The results are checked against CasADi's virtual machine running the same loop, an
evaluation that involves neither the generated C nor the index.
"""
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from tolerances import EXACT, assert_close

from contirobot_casadi import RobotParams, SectionParams, build_model, codegen, compiled_loop
from contirobot_casadi import embedded
from contirobot_casadi.controllers import Compliance
from contirobot_casadi.environment import Environment
from contirobot_casadi.simulation import Reference, SimOptions, build_loop, compile_loop, simulate

DURATION = 0.4  # [s]: 40 log samples of the small loop
#: The small loop of these tests, as a script: also what the second process runs.
SETUP = """
from contirobot_casadi import RobotParams, SectionParams, build_model
from contirobot_casadi.controllers import Compliance
from contirobot_casadi.environment import Environment
from contirobot_casadi.simulation import Reference, SimOptions, build_loop
model = build_model(RobotParams(sections=(SectionParams(n_disks=1),)))
loop = build_loop(model, Compliance(Kp=40.0, Kv=100.0), Environment(),
                  Reference(q_start=(0.3, 0.1)))
opt = SimOptions(dt=1e-3, log_dt=0.01, chunk=5)
s0 = loop.initial_state([0.1, 0.0])
"""


def _small_loop():
    model = build_model(RobotParams(sections=(SectionParams(n_disks=1),)))
    loop = build_loop(model, Compliance(Kp=40.0, Kv=100.0), Environment(),
                      Reference(q_start=(0.3, 0.1)))
    return loop, SimOptions(dt=1e-3, log_dt=0.01, chunk=5), loop.initial_state([0.1, 0.0])


@pytest.fixture(scope="module")
def small():
    """``(loop, options, s0, build folder in the shared cache, VM result q)``."""
    loop, opt, s0 = _small_loop()
    built = compile_loop(loop, opt)  # compiled once, then cached across sessions
    assert built.build is not None, "these tests need a C compiler"
    vm = simulate(compile_loop(loop, opt, compiled=False), DURATION, s0)
    return loop, opt, s0, built.build.out_dir, vm.q


class Cache:
    """A private cache holding a copy of the small loop's build, and no index yet."""

    def __init__(self, root: Path, small, monkeypatch):
        self.root, self.monkeypatch = root, monkeypatch
        self.loop, self.opt, self.s0, shared, self.vm_q = small
        self.build = root / shared.name
        shutil.copytree(shared, self.build, ignore=shutil.ignore_patterns(".lock", ".build-*"))
        monkeypatch.setenv("CONTIROBOT_CACHE", str(root))
        self.generated = 0
        real = embedded.generate

        def counting(*a, **kw):
            self.generated += 1
            return real(*a, **kw)

        monkeypatch.setattr(embedded, "generate", counting)
        self.new_process()

    def new_process(self):
        """Forget the libraries this process compiled (what a fresh process knows)."""
        self.monkeypatch.setattr(compiled_loop, "_LIBRARIES", {})

    def index_files(self) -> list[Path]:
        return sorted((self.root / compiled_loop.INDEX_DIR).glob("*.json"))

    def run(self, **kw):
        """``(CompiledLoop, result)`` of the small loop compiled afresh in this process."""
        self.new_process()
        cl = compile_loop(self.loop, self.opt, **kw)
        return cl, simulate(cl, DURATION, self.s0)


@pytest.fixture
def cache(tmp_path, small, monkeypatch):
    """A :class:`Cache` after one process found the build (generating C) and indexed it."""
    c = Cache(tmp_path / "cache", small, monkeypatch)
    cl, first = c.run()
    assert c.generated == 1 and cl.build.cached  # the copied build: nothing compiled
    assert len(c.index_files()) == 1
    c.first = first
    return c


def _no_generate(monkeypatch):
    def refuse(*a, **kw):
        raise AssertionError("embedded.generate called on a warm cache")

    monkeypatch.setattr(embedded, "generate", refuse)


# --------------------------------------------------------------------------- hits
def test_a_warm_process_loads_the_library_without_generating(cache, monkeypatch, capfd):
    _no_generate(monkeypatch)
    capfd.readouterr()
    cl, again = cache.run(announce="small")
    assert capfd.readouterr().err == ""  # nothing compiled, nothing announced
    assert cl.build.cached and cl.build.out_dir == cache.build
    assert cl.build.sha256 == json.loads((cache.build / "manifest.json").read_text())["sha256"]
    assert np.array_equal(again.q, cache.first.q) and np.array_equal(again.t, cache.first.t)
    assert_close(again.q, cache.vm_q, EXACT, "q, indexed library vs virtual machine")


def test_a_second_process_finds_the_library_without_generating(cache):
    script = SETUP + textwrap.dedent("""
        import sys
        import numpy as np
        from contirobot_casadi import embedded
        from contirobot_casadi.simulation import compile_loop, simulate
        def refuse(*a, **kw):
            raise AssertionError("embedded.generate called on a warm cache")
        embedded.generate = refuse
        cl = compile_loop(loop, opt)
        assert cl.build.cached
        np.save(sys.argv[1], simulate(cl, %r, s0).q)
        # nor any symbolic function of the loop, nor the model's dynamics (built at
        # their first use, which a run on an indexed library never makes)
        assert loop.functions.built_groups() == [], loop.functions.built_groups()
        assert "dynamics" not in model.functions.built_groups()
        """ % DURATION)
    out = cache.root.parent / "q.npy"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(Path(compiled_loop.__file__).parents[1]), os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-c", script, str(out)], env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert np.array_equal(np.load(out), cache.first.q)  # the very library, bit for bit


# --------------------------------------------------------------------------- misses
def test_another_package_source_misses_and_generates(cache, monkeypatch):
    monkeypatch.setattr(codegen, "package_source_digest", lambda: "an edited package")
    cl, res = cache.run()
    assert cache.generated == 2  # generated again (the same code: the build is reused)
    assert cl.build.cached and len(cache.index_files()) == 2
    assert_close(res.q, cache.vm_q, EXACT, "q after a package-source miss")


def _break_library(c):
    lib = c.build / "lib" / f"lib{compiled_loop.LIBRARY_NAME}.so"
    lib.unlink()  # a new file: never write through a link to another copy
    lib.write_bytes(b"\x7fELF not a library")


def _garbage_index(c):
    c.index_files()[0].write_bytes(b"{\"version\": 1, \"key\": \x00\xff")


def _foreign_folder(c):
    """The entry names an intact build outside the cache: never followed there."""
    shutil.copytree(c.build, c.root.parent / "outside" / c.build.name)
    f = c.index_files()[0]
    entry = json.loads(f.read_text())
    f.write_text(json.dumps(dict(entry, folder=f"../outside/{entry['folder']}")))


@pytest.mark.parametrize("damage,compiles", [
    (_break_library, True),
    (lambda c: (c.build / "manifest.json").unlink(), True),
    (_garbage_index, False),
    (lambda c: c.index_files()[0].write_text("[]"), False),
    (_foreign_folder, False),
], ids=["library", "manifest", "garbage-index", "list-index", "folder-outside"])
def test_a_damaged_build_or_index_falls_back_and_rebuilds(cache, capfd, damage, compiles):
    damage(cache)
    capfd.readouterr()
    cl, res = cache.run(announce="small")
    err = capfd.readouterr().err
    assert cache.generated == 2 and cl.build.cached is not compiles
    assert ("compiling the closed loop for small" in err) is compiles  # only a real compile
    assert_close(res.q, cache.vm_q, EXACT, "q after the fallback")
    # The entry is whole again: the next process loads without generating.
    cl2, again = cache.run()
    assert cache.generated == 2 and np.array_equal(again.q, res.q)


def test_the_index_file_is_written_through_a_temporary_and_a_rename(tmp_path, small,
                                                                    monkeypatch):
    c = Cache(tmp_path / "cache", small, monkeypatch)
    index = c.root / compiled_loop.INDEX_DIR
    seen = []
    real_replace = os.replace

    def spy(src, dst):
        src, dst = Path(src), Path(dst)
        if dst.parent == index:
            # At the rename the entry is complete, elsewhere, and not yet in place.
            seen.append((src, dst, json.loads(src.read_text()), dst.exists()))
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", spy)
    c.run()
    assert len(seen) == 1
    src, dst, entry, existed = seen[0]
    assert src.parent == dst.parent and src != dst and not existed
    assert dst.name == f"{entry['key']}.json" and entry["folder"] == c.build.name
    assert [p.name for p in index.iterdir()] == [dst.name]  # no temporary left behind


@pytest.mark.slow  # two compiles of the small loop into one folder (a few seconds)
def test_an_explicit_build_dir_rebuilt_for_another_loop_misses(tmp_path, small, monkeypatch):
    """The stale-library guard: the index never names a folder rebuilt since."""
    c = Cache(tmp_path / "cache", small, monkeypatch)
    folder = tmp_path / "explicit"
    cl, first = c.run(build_dir=folder)
    assert c.generated == 1 and (folder / compiled_loop.INDEX_DIR).is_dir()
    c.new_process()
    assert compile_loop(c.loop, c.opt, build_dir=folder).build.cached and c.generated == 1
    other = SimOptions(dt=1e-3, log_dt=0.01, chunk=5, method="sdirk2_id")  # another library
    c.new_process()
    second = simulate(compile_loop(c.loop, other, build_dir=folder), DURATION, c.s0)
    assert c.generated == 2
    cl, res = c.run(build_dir=folder)  # its entry names the folder, now holding the other build
    assert c.generated == 3 and not cl.build.cached
    assert np.array_equal(res.q, first.q) and not np.array_equal(res.q, second.q)
    assert_close(res.q, c.vm_q, EXACT, "q after the folder was rebuilt for another loop")


# ------------------------------------------------------------------ the user's own code
def _user_compliance(gain: float) -> type:
    """A controller class of the user's (defined outside the package), as a notebook
    defines it again after editing its law: the same name, another law (``gain tau``)."""

    class UserCompliance(Compliance):
        def law(self, ctx, g, x_ref):
            tau, zdot = super().law(ctx, g, x_ref)
            return gain * tau, zdot

    return UserCompliance


def test_an_edited_user_law_never_runs_the_old_library(small, monkeypatch):
    """The package's sources identify the package's laws, not the user's: a law edited
    between processes (or a class defined again in one) must run its own code, checked
    against the package's compliance law scaled by the edit's gain."""
    from contirobot_casadi import loop as loop_module

    loop0, opt, s0 = small[0], small[1], small[2]
    indexed, write_index = [], compiled_loop._write_index

    def recording(*a):
        indexed.append(a)
        write_index(*a)

    monkeypatch.setattr(compiled_loop, "_write_index", recording)
    args = (0.3, np.r_[s0[:2] + 0.05, s0[2:] - 0.1], loop0.param_vector())
    tau0 = np.array(loop0.functions["control"](*args)[0]).ravel()
    assert np.abs(tau0).max() > 1e-3 and loop0.package_code

    def run(gain):
        loop = build_loop(loop0.model, _user_compliance(gain)(Kp=40.0, Kv=100.0),
                          Environment(), loop0.reference)
        assert not loop.package_code
        tau = np.array(loop.functions["control"](*args)[0]).ravel()
        assert_close(tau, gain * tau0, EXACT, f"the symbolic loop of the law with gain {gain}")
        return loop

    first = simulate(compile_loop(run(1.0), opt), DURATION, s0)
    # A fresh process (nothing memoised) with the edited law, then the class defined again.
    monkeypatch.setattr(compiled_loop, "_LIBRARIES", {})
    monkeypatch.setattr(loop_module, "_LOOPS", {})
    edited = run(0.5)
    again = simulate(compile_loop(edited, opt), DURATION, s0)
    vm = simulate(compile_loop(edited, opt, compiled=False), DURATION, s0)
    assert_close(again.q, vm.q, EXACT, "the edited law's library vs its virtual machine")
    assert np.abs(again.q - first.q).max() > 1e-4  # the edit shows in the run
    run(0.25)  # defined again in the same process: built again, not the memoised loop
    assert not indexed  # no key names a library built from the user's code
