"""Generated C against its symbolic original; the build cache; the C client."""
import json
import multiprocessing
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from tolerances import EXACT, assert_close

from contirobot_casadi import RobotParams, build_model, codegen

ROOT = Path(__file__).resolve().parents[1]
EXPORTED = ["fk", "jacobian", "jacobian_dot", "ik", "tendon_lengths", "mass_matrix",
            "coriolis_matrix", "gravity", "forward_dynamics", "inverse_dynamics",
            "default_params"]


def test_header_documents_every_function(compiled2):
    header = compiled2.build.header.read_text()
    for name in EXPORTED:
        assert re.search(rf"/\* contirobot_{name}: .*\n \*   inputs: .*\n \*   outputs: ", header), name
        assert f"int contirobot_{name}(const casadi_real** arg" in header
    assert "q [4x1]" in header and "p [25x1]" in header and "M [4x4]" in header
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


def test_fresh_build_time_default_robot(tmp_path):
    code = codegen.generate_model(build_model(RobotParams.paper()))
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
    # Built from a copy of the examples folder with the user's own command (make BUILD=...).
    work = tmp_path / "examples"
    shutil.copytree(ROOT / "codegen" / "examples", work)
    r = subprocess.run(["make", "-s", "-C", str(work), f"BUILD={out}"], capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr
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
