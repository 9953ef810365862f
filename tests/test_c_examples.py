"""The C client in codegen/examples: labelled output, and bad arguments refused."""
import os
import subprocess

import pytest
from c_examples import build_examples



@pytest.fixture(scope="module")
def demo(compiled2, tmp_path_factory):
    work = build_examples(tmp_path_factory.mktemp("examples"), compiled2.build.out_dir,
                          "forward_dynamics_demo")
    return work / "forward_dynamics_demo"


def _run(exe, *args):
    return subprocess.run([str(exe), *args], capture_output=True, text=True,
                          env={"PATH": os.environ.get("PATH", "")})


def test_output_says_what_each_line_is(demo):
    r = _run(demo, "0.4", "-0.2", "0.7", "1.1")
    assert r.returncode == 0
    names = [ln.split()[0] for ln in r.stdout.splitlines()]
    legend = r.stderr
    for name in names:  # every stdout line is explained on stderr
        assert f"#   {name} " in legend, name
    assert "fk [m]" in legend and "x_1 y_1 z_1" in legend and "q [rad]" in legend


@pytest.mark.parametrize("args,msg", [
    (["0.4", "abc", "0.7", "1"], "argument 2 ('abc', q_2) is not a finite number"),
    (["0.4", "0.1x", "0.7", "1"], "argument 2 ('0.1x', q_2) is not a finite number"),
    (["nan", "0", "0", "0"], "argument 1 ('nan', q_1) is not a finite number"),
    (["1", "2"], "expected 4 joint values, got 2 arguments"),
    (["--bench", "ten"], "--bench 'ten' is not a whole number >= 1"),
])
def test_bad_arguments_are_refused(demo, args, msg):
    r = _run(demo, *args)
    assert r.returncode == 2 and r.stdout == ""
    assert msg in r.stderr and "usage:" in r.stderr
