import json
import subprocess
import sys
from pathlib import Path

import pytest

from contirobot_casadi.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_help_explains_every_command(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("paper", "simulate", "build"):
        assert cmd in out
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    out = capsys.readouterr().out
    assert "--gain" in out and "--control-rate" in out and "--integrator" in out


def test_simulate_writes_results(tmp_path, capsys):
    code = main(["simulate", "-e", "B", "-c", "impedance_force", "--duration", "0.5",
                 "-g", "Dd=40", "--out", str(tmp_path)])
    assert code == 0
    out = capsys.readouterr().out
    assert '"peak_force_N"' in out and "steps of sdirk3" in out
    for suffix in (".npz", ".csv", "_metrics.json", ".png"):
        assert (tmp_path / f"B_impedance_force{suffix}").is_file()


@pytest.mark.parametrize("argv,msg", [
    (["simulate", "-c", "pid"], "unknown controller 'pid'"),
    (["simulate", "--dt", "0"], "dt must be > 0"),
    (["simulate", "-g", "Kd"], "--gain expects NAME=VALUE"),
    (["simulate", "-g", "Kd=abc"], "is not a number"),
    (["simulate", "-g", "Zz=1"], "unknown override 'Zz'"),
])
def test_bad_arguments_are_clear_errors(argv, msg, capsys):
    assert main(argv) == 2
    assert msg in capsys.readouterr().err


def test_diverging_run_exit_code(capsys):
    assert main(["simulate", "-e", "A", "-c", "compliance", "--integrator", "rk4",
                 "--dt", "1e-3", "--duration", "2"]) == 3
    assert "diverged after t =" in capsys.readouterr().err


def test_build_py_script(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "build.py"), "--out", str(tmp_path / "b"),
                        "--sections", "1"], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "b" / "lib" / "libcontirobot.so").is_file()
    assert (tmp_path / "b" / "include" / "contirobot.h").is_file()
    again = subprocess.run([sys.executable, str(ROOT / "build.py"), "--out",
                            str(tmp_path / "b"), "--sections", "1"], capture_output=True,
                           text=True)
    assert "cached" in again.stdout


@pytest.mark.slow
def test_paper_command(tmp_path):
    """The main job, as a newcomer runs it."""
    out = tmp_path / "paper"
    r = subprocess.run([sys.executable, "-m", "contirobot_casadi.cli", "paper", "--out",
                        str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) == {"A", "B"}
    assert set(metrics["A"]) == {"compliance", "impedance"}
    assert set(metrics["B"]) == {"impedance_force", "admittance"}
    keys = {"peak_force_N", "final_force_N", "overshoot_pct", "settling_time_s",
            "ss_force_error_N", "rms_path_error_m", "first_contact_s"}
    for runs in metrics.values():
        for m in runs.values():
            assert keys <= set(m)
    md = (out / "metrics.md").read_text()
    assert "| finding | reproduced | our numbers |" in md and "1.1244" in md
    for f in ("fig_A_position.png", "fig_A_force.png", "fig_B_position.png", "fig_B_force.png",
              "fig_robot_3d.png", "overview.png"):
        assert (out / f).stat().st_size > 10000
