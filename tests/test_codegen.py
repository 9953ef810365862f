"""Generated C against its symbolic original; the build cache; the C client."""
import json
import multiprocessing
import os
import re
import shutil
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from tolerances import EXACT, assert_close

from contirobot_casadi import RobotParams, build_model, codegen
from c_examples import build_examples

EXPORTED = ["fk", "jacobian", "jacobian_dot", "ik", "tendon_lengths", "tendon_jacobian",
            "tendon_to_tau", "mass_matrix",
            "coriolis_matrix", "gravity", "forward_dynamics", "inverse_dynamics",
            "default_params"]


def test_header_documents_every_function(compiled2):
    header = compiled2.build.header.read_text()
    for name in EXPORTED:
        assert re.search(rf"/\* contirobot_{name}: .*\n \*   inputs: .*\n \*   outputs: ", header), name
        assert f"int contirobot_{name}(const casadi_real** arg" in header
    assert "q [4x1]" in header and f"p [{compiled2.np}x1]" in header and "M [4x4]" in header
    manifest = json.loads((compiled2.build.out_dir / "manifest.json").read_text())
    assert manifest["functions"]["forward_dynamics"]["inputs"][0] == ["q", [4, 1]]


def test_layout_and_names(compiled2):
    out = compiled2.build.out_dir
    assert (out / "include" / "contirobot.h").is_file()
    assert (out / "lib" / "libcontirobot.so").is_file()
    assert {p.name for p in (out / "src").glob("*.c")} >= {f"contirobot_{n}.c" for n in EXPORTED}
    nm = subprocess.run(["nm", "-D", "--defined-only", str(out / "lib" / "libcontirobot.so")],
                        capture_output=True, text=True).stdout
    for name in EXPORTED:
        assert re.search(rf"\bT contirobot_{name}$", nm, re.M), name


def test_generate_is_pure_and_deterministic(model2):
    a = codegen.generate_model(model2)
    b = codegen.generate_model(build_model(model2.robot))
    assert a.digest == b.digest and a.sources == b.sources
    c = codegen.generate_model(build_model(RobotParams.uniform(3)))
    assert c.digest != a.digest
    with pytest.raises(ValueError, match="C identifier"):
        codegen.generate(model2.functions, "not-an-identifier")


def _build_in(args):
    out, n = args
    code = codegen.generate_model(build_model(RobotParams.uniform(n)), "concurrent")
    return str(codegen.build(code, out).library)


def test_build_cache_stale_broken_and_concurrent(tmp_path):
    code = codegen.generate_model(build_model(RobotParams.uniform(1)), "cachetest")
    first = codegen.build(code, tmp_path / "b")
    again = codegen.build(code, tmp_path / "b")
    assert not first.cached and again.cached and again.seconds < 0.5
    print(f"\nbuild n=1: fresh {first.seconds:.2f} s, cached {again.seconds * 1e3:.1f} ms")
    # broken: a truncated library is detected by its checksum and rebuilt
    first.library.write_bytes(first.library.read_bytes()[:100])
    fixed = codegen.build(code, tmp_path / "b")
    assert not fixed.cached and compile_check(fixed.library)
    # stale: other flags are another key
    other = codegen.build(code, tmp_path / "b", cflags=("-O0", "-fPIC"))
    assert not other.cached and other.key != first.key
    # two processes building the same folder at once both get a loadable library
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        libs = pool.map(_build_in, [(str(tmp_path / "c"), 1)] * 2)
    assert libs[0] == libs[1] and compile_check(Path(libs[0]))
    assert not list((tmp_path / "c").glob(".build-*"))  # no temporary leftovers


def compile_check(lib: Path) -> bool:
    import ctypes

    ctypes.CDLL(str(lib))
    return True


def test_fresh_build_time_default_robot(model2, tmp_path):
    code = codegen.generate_model(model2)  # the compile is timed, not the derivation
    fresh = codegen.build(code, tmp_path / "fresh")
    cached = codegen.build(code, tmp_path / "fresh")
    print(f"\ndefault robot build: fresh {fresh.seconds:.2f} s, cached {cached.seconds * 1e3:.1f} ms"
          f" on {os.cpu_count()} cores")
    assert fresh.seconds < 60 and cached.cached


def test_compile_errors_are_reported(model2, tmp_path):
    code = codegen.generate_model(model2)
    broken = codegen.GeneratedCode(name=code.name, header=code.header,
                                   signatures=code.signatures, digest="broken",
                                   sources={**code.sources, "contirobot_fk.c": "syntax error;"})
    with pytest.raises(RuntimeError, match="compiling contirobot_fk.c failed"):
        codegen.build(broken, tmp_path / "broken")


@pytest.mark.skipif(shutil.which("make") is None, reason="needs make")
def test_c_client_builds_runs_and_matches_python(compiled2, model2, tmp_path):
    out = compiled2.build.out_dir
    # The model-only library serves the model clients; the closed-loop demos need a loop.
    work = build_examples(tmp_path / "examples", out, "forward_dynamics_demo", "bench")
    exe = work / "forward_dynamics_demo"
    q = [0.4, -0.2, 0.7, 1.1]
    run = subprocess.run([str(exe), *map(repr, q)], capture_output=True, text=True, check=True,
                         env={"PATH": os.environ.get("PATH", "")})
    vals = {line.split()[0]: line.split()[1:] for line in run.stdout.splitlines()}
    assert vals["inputs"] == ["q", "qd", "tau", "f_ext", "p"]
    num = {k: np.array(v, dtype=float) for k, v in vals.items() if k != "inputs"}
    assert np.array_equal(num["p"], model2.p)
    assert_close(num["fk"], model2.fk(q), EXACT, "C fk")
    assert_close(num["mass_matrix"].reshape(4, 4, order="F"), model2.mass_matrix(q), EXACT, "C M")
    assert_close(num["forward_dynamics"],
                 model2.forward_dynamics(q, num["qd"], np.zeros(4)), EXACT, "C fd")


# ----------------------------------------------------------------- the cache folder
def _tiny(name="tiny"):
    """A one-function library that compiles in a fraction of a second."""
    x = ca.SX.sym("x", 3)
    return codegen.generate({"f": ca.Function("f", [x], [2 * x + 1])}, name)


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    home = tmp_path / "home"
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.delenv("CONTIROBOT_CACHE", raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    assert codegen.cache_dir() == home / ".cache" / "contirobot_casadi"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert codegen.cache_dir() == tmp_path / "xdg" / "contirobot_casadi"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/xdg")  # the XDG spec: ignore a relative one
    assert codegen.cache_dir() == home / ".cache" / "contirobot_casadi"
    monkeypatch.setenv("CONTIROBOT_CACHE", "~/my cache")
    assert codegen.cache_dir() == home / "my cache"
    assert codegen.cache_dir("~/other") == home / "other"  # an explicit folder wins
    assert codegen.default_cache_dir() == home / "my cache"
    # and build() uses it
    res = codegen.build(_tiny())
    assert res.out_dir.parent == home / "my cache" and res.library.is_file()


def _make_read_only(folder: Path, request) -> None:
    """chmod a-w; as root (who ignores modes) also the immutable flag, else skip."""
    paths = [folder, *folder.rglob("*")]
    for p in paths:
        if not p.is_symlink():
            p.chmod(p.stat().st_mode & ~0o222)
    immutable = []
    if os.geteuid() == 0 and shutil.which("chattr"):
        for p in sorted(paths, key=lambda p: -len(p.parts)):  # contents before their folder
            if not p.is_symlink() and \
                    subprocess.run(["chattr", "+i", str(p)], capture_output=True).returncode == 0:
                immutable.append(p)

    def undo():
        for p in reversed(immutable):
            subprocess.run(["chattr", "-i", str(p)], capture_output=True)
        for p in paths:
            if p.exists() and not p.is_symlink():
                p.chmod(p.stat().st_mode | 0o200)

    request.addfinalizer(undo)
    try:
        (folder / ".probe").touch()
    except OSError:
        return
    (folder / ".probe").unlink()
    pytest.skip("cannot make a folder read-only here")


def test_read_only_cache_holding_the_build_works(tmp_path, request):
    code = _tiny("readonly")
    first = codegen.build(code, tmp_path / "ro")
    # as an older version left it: no library named by its content
    for f in (tmp_path / "ro" / "lib").glob("libreadonly-*.so"):
        f.unlink()
    _make_read_only(tmp_path / "ro", request)
    again = codegen.build(code, tmp_path / "ro")
    assert again.cached and again.sha256 == codegen._sha256_file(first.library)
    from contirobot_casadi.compiled import CompiledFunction, load_build

    path, lib = load_build(again)  # loaded from a private copy named by its content
    assert path.name == again.versioned_library.name and path.parent != first.library.parent
    assert np.array_equal(CompiledFunction(lib, "readonly_f")([1, 2, 3])[0].ravel(), [3, 5, 7])
    # a read-only folder without the build is a clear error, not a traceback from open()
    other = _tiny("readonly2")
    with pytest.raises(codegen.BuildFolderError, match="must be writable"):
        codegen.build(other, tmp_path / "ro")


def test_lock_file_is_not_followed_through_a_symlink(tmp_path):
    victim = tmp_path / "precious.txt"
    victim.write_text("keep me")
    out = tmp_path / "b"
    out.mkdir()
    (out / ".lock").symlink_to(victim)
    try:
        codegen.build(_tiny(), out)
    except Exception as exc:  # noqa: BLE001 - checked below, after the victim
        err = exc
    else:
        err = None
    assert victim.read_text() == "keep me"
    assert isinstance(err, codegen.BuildFolderError) and "symbolic link" in str(err)


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_generated_files_respect_the_umask(tmp_path, umask):
    old = os.umask(umask)
    try:
        res = codegen.build(_tiny(), tmp_path / "u")
    finally:
        os.umask(old)
    for f in [res.header, res.out_dir / "manifest.json", *(res.out_dir / "src").glob("*.c")]:
        assert f.stat().st_mode & 0o777 == 0o666 & ~umask, f.name
    assert res.library.stat().st_mode & 0o777 == 0o777 & ~umask  # as the linker makes it


def test_a_rebuild_in_place_keeps_one_library_named_by_content(tmp_path):
    a = codegen.build(_tiny("same"), tmp_path / "x")
    x = ca.SX.sym("x", 3)
    b = codegen.build(codegen.generate({"f": ca.Function("f", [x], [3 * x])}, "same"),
                      tmp_path / "x")
    assert a.sha256 != b.sha256 and a.library == b.library
    assert sorted(p.name for p in (tmp_path / "x" / "lib").iterdir()) == sorted(
        ["libsame.so", b.versioned_library.name])
    assert codegen._sha256_file(b.versioned_library) == b.sha256 == json.loads(
        (tmp_path / "x" / "manifest.json").read_text())["sha256"]


def _du(folders):
    """Bytes of the regular files under folders, each inode once, as find(1) lists them."""
    out = subprocess.run(["find", *map(str, folders), "-type", "f", "-printf", r"%i %s\n"],
                         capture_output=True, text=True, check=True).stdout.split("\n")
    return sum(int(s) for s in dict(line.split() for line in out if line).values())


@pytest.mark.skipif(shutil.which("find") is None, reason="needs find")
def test_cache_usage_and_clear(tmp_path, monkeypatch):
    import fcntl

    cache = tmp_path / "cache"
    monkeypatch.setenv("CONTIROBOT_CACHE", str(cache))
    assert codegen.cache_usage() == (0, 0) and codegen.clear_cache() == 0  # none yet
    builds = [codegen.build(_tiny(n)).out_dir for n in ("one", "two", "three")]
    assert len({b.parent for b in builds}) == 1 and builds[0].parent == cache
    # what is not a build is neither counted nor removed
    (cache / "notes.txt").write_text("mine")
    (cache / "data-0123456789abcdef").mkdir()  # named like a build, but no manifest
    (cache / "data-0123456789abcdef" / "x.npz").write_bytes(b"0" * 100)
    n, size = codegen.cache_usage()
    assert n == 3 and size == _du(builds) and size > 0
    assert codegen.cache_usage(cache) == (n, size)
    # a build locked by someone building it is skipped
    fd = os.open(builds[2] / ".lock", os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        freed = codegen.clear_cache()
    finally:
        os.close(fd)
    assert freed == size - _du(builds[2:])
    assert not builds[0].exists() and not builds[1].exists() and builds[2].exists()
    assert (cache / "notes.txt").read_text() == "mine"
    assert (cache / "data-0123456789abcdef" / "x.npz").is_file()
    last = _du(builds[2:])
    assert codegen.clear_cache() == last and codegen.cache_usage() == (0, 0)


def test_generated_tendon_functions_equal_their_symbolic_originals(tmp_path):
    """Straight and arc tendons through several sections, compiled, against CasADi."""
    from test_tendons import TWO

    model = build_model(TWO)
    names = ["tendon_lengths", "tendon_jacobian", "tendon_to_tau", "tendon_lengths_xi",
             "tendon_jacobian_xi", "tendon_to_tau_xi"]
    code = codegen.generate({n: model.functions[n] for n in names}, "tdcr")
    lib = codegen.build(code, tmp_path / "tdcr").library
    header = code.header
    rng = np.random.default_rng(7)
    for n in names:
        assert f"/* tdcr_{n}: {codegen.DESCRIPTIONS[n]}" in header
        f_sym, f_c = model.functions[n], ca.external(f"tdcr_{n}", str(lib))
        for k in range(6):
            args = [model.p if f_sym.name_in(i) == "p" else
                    (np.zeros(f_sym.numel_in(i)) if k == 0 else
                     rng.uniform(-1.5, 1.5, f_sym.numel_in(i)))
                    for i in range(f_sym.n_in())]
            for w, g in zip(f_sym.call(args), f_c.call(args)):
                assert_close(np.array(g), np.array(w), EXACT, f"{n} compiled vs symbolic")
