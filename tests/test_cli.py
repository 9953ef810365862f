import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from contirobot_casadi import experiments
from contirobot_casadi.cli import controllers_markdown, main
from contirobot_casadi.controllers import CONTROLLERS, Controller
from contirobot_casadi.results import SimResult, read_manifest

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11: the package depends on tomli there
    import tomli as tomllib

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
    assert '"peak_force_N"' in out and \
        f"steps of {experiments.experiment('B').options.method}" in out
    for suffix in (".npz", ".csv", "_metrics.json", ".png", "_manifest.json"):
        assert (tmp_path / f"B_impedance_force{suffix}").is_file()


@pytest.mark.parametrize("argv,msg", [
    (["simulate", "-c", "pid"], "--controller 'pid': unknown controller"),
    (["simulate", "--dt", "0"], "--dt must be > 0 and finite"),
    (["simulate", "-g", "Kd"], "--gain expects NAME=VALUE"),
    (["simulate", "-g", "Kd=abc"], "is not a number"),
    (["simulate", "-g", "Zz=1"], "--gain Zz: not a gain of impedance_force"),
])
def test_bad_arguments_are_clear_errors(argv, msg, capsys):
    assert main(argv) == 2
    assert msg in capsys.readouterr().err


def test_diverging_run_exit_code(capsys):
    assert main(["simulate", "-e", "A", "-c", "compliance", "--integrator", "rk4",
                 "--dt", "1e-3", "--duration", "2"]) == 3
    assert "diverged after t =" in capsys.readouterr().err


@pytest.mark.parametrize("integrator", [[], ["--integrator", "sdirk3_id"],
                                        ["--integrator", "sdirk3"]])
def test_diverging_run_saves_its_partial_result(integrator, tmp_path, capsys):
    # sampled control at 1 kHz drives admittance unstable (test_simulation); the default
    # sdirk2_id damps the runaway below the state bound, not below the bound on the
    # bending rates
    assert main(["simulate", "-e", "B", "-c", "admittance", "--dt", "1e-4", "--duration", "1",
                 "--control-rate", "1000", "--out", str(tmp_path), *integrator]) == 3
    err = capsys.readouterr().err
    assert "rate_bound" in err and "rad/s" in err
    t_div = float(err.split("diverged after t = ")[1].split(" s")[0])
    res = SimResult.load_npz(tmp_path / "B_admittance.npz")
    assert res.meta["status"] == "diverged" and res.t[-1] == pytest.approx(t_div, abs=1e-12)
    assert np.isfinite(res.q).all() and len(res.t) > 1
    info = read_manifest(tmp_path, "B_admittance_manifest.json")
    assert info["status"] == "diverged"
    assert set(info["files"]) == {"B_admittance.npz", "B_admittance.csv",
                                  "B_admittance_metrics.json", "B_admittance.png"}


def test_simulate_writes_a_manifest_last(tmp_path, capsys):
    assert main(["simulate", "-e", "B", "--duration", "0.1", "--out", str(tmp_path)]) == 0
    info = read_manifest(tmp_path, "B_impedance_force_manifest.json")
    assert info["status"] == "complete" and len(info["files"]) == 4
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporaries


@pytest.fixture
def no_simulation(monkeypatch):
    """Bad input must be refused before any simulation starts."""
    def refuse(*a, **k):  # noqa: ANN002, ANN003
        raise AssertionError("simulated although the input is invalid")
    monkeypatch.setattr(experiments, "run_experiment", refuse)


BAD_INPUTS = [
    (["simulate", "-g", "inner.Kx=1"], "--gain inner.Kx: not a gain of impedance_force"),
    (["simulate", "-c", "admittance", "-g", "inner.Kx=1"], "inner.Kp, inner.Kv"),
    (["simulate", "-g", "compiled=0"], "--gain compiled: not a gain"),
    (["simulate", "-g", "progress=0"], "--gain progress: not a gain"),
    (["simulate", "-g", "model=1"], "--gain model: not a gain"),
    (["simulate", "-c", "admittance", "-g", "inner=1"], "--gain inner: not a gain of admittance"),
    (["simulate", "-g", "chunk=100"], "chunk is a run option, not a gain"),
    (["simulate", "-g", "dt=1e-3"], "use --dt"),
    (["simulate", "-g", "force=1,2"], "force is one number, got 2 values"),
    (["simulate", "--dt", "-1e-3"], "--dt must be > 0 and finite, got -0.001"),
    (["simulate", "--dt", "nan"], "--dt must be > 0 and finite"),
    (["simulate", "--dt", "3e-3"], "--log-dt 0.01 s must be a whole multiple of --dt 0.003 s"),
    (["simulate", "--duration", "-5"], "--duration -5.0: the simulated time t_final"),
    (["simulate", "--duration", "1e308"], "more than the 1e+08 steps"),
    (["simulate", "--duration", "1e300"], "more than the 1e+08 steps"),
    (["simulate", "--duration", "inf"], "--duration inf"),
    (["simulate", "--duration", "1e-300"], "shorter than one output sample (--log-dt 0.01 s)"),
    (["simulate", "--newton-iters", "100000"], "--newton-iters must be a whole number from 1 to 20"),
    (["simulate", "--newton-reuse", "0"], "--newton-reuse must be a whole number >= 1, got 0"),
    (["simulate", "--integrator", "rk4", "--newton-reuse", "2"],
     "--newton-reuse 2: method 'rk4' has no Newton matrix to keep"),
    (["simulate", "--integrator", "esdirk3", "--newton-reuse", "3"],
     "--newton-reuse 3: method 'esdirk3' has no Newton matrix to keep"),
    (["simulate", "--newton-reuse", "1.5"], "argument --newton-reuse: invalid int value"),
    (["simulate", "--control-rate", "3000", "--dt", "1e-4"], "--control-rate"),
    (["build", "--sections", "100000"], "--sections 100000: choose 1 to 10"),
    (["build", "--sections", "0"], "--sections 0: choose 1 to 10"),
    (["build", "--n-quad", "100000"], "--n-quad 100000: choose 2 to 32"),
    (["simulate", "-g", "Kd=1,2,3"], "--gain Kd: gain Kd must be a scalar, a vector of 6"),
    (["simulate", "-c", "admittance", "-g", "inner.Kp=-1"], "--gain inner.Kp: gain Kp must be"),
    (["simulate", "--dt", "abc"], "argument --dt: invalid float value: 'abc'"),
    (["simulate", "-e", "C"], "argument --experiment/-e: invalid choice: 'C'"),
    (["simulate", "--actuation", "cables"], "argument --actuation: invalid choice: 'cables'"),
    (["simulate", "--f-max", "5"], "--f-max set tension bounds: give --actuation tendons"),
    (["simulate", "--actuation", "tendons", "--f-min", "2", "--f-max", "1"],
     "--f-min = 2 N is above --f-max = 1 N"),
    (["simulate", "--actuation", "tendons", "--f-min", "nan"], "must not be NaN"),
    (["simulate", "--actuation", "tendons", "--f-max", "1,2"],
     "--f-max must have one entry per tendon (6), got 2"),
    (["simulate", "--actuation", "tendons", "--f-max", "abc"], "--f-max 'abc': expected a"),
    (["simulate", "--actuation", "tendons", "--f-max", "-inf"], "--f-max must be > -inf"),
    (["simulate", "--actuation", "tendons", "--f-min", "-1,0,0,0,0,0", "--f-max", "-2"],
     "--f-min[0] = -1 N is above --f-max[0] = -2 N (tendon 1)"),
]


@pytest.mark.parametrize("argv,msg", BAD_INPUTS, ids=lambda v: " ".join(v) if isinstance(v, list)
                         else None)
def test_bad_input_is_one_line_naming_it(argv, msg, capsys, no_simulation, tmp_path):
    try:
        code = main(argv + (["--out", str(tmp_path / "b")] if argv[0] == "build" else []))
    except SystemExit as e:  # argparse's own checks exit from parse_args
        code = e.code
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("contirobot: error: ") and err.count("\n") == 1, err
    assert msg in err
    assert not (tmp_path / "b").exists()  # refused before anything was written


@pytest.mark.parametrize("command", ["simulate", "paper"])
@pytest.mark.parametrize("target", ["file", "under_file"])
def test_out_is_checked_before_simulating(tmp_path, capsys, no_simulation, target, command,
                                          monkeypatch):
    from contirobot_casadi import report

    monkeypatch.setattr(report, "run_experiment", experiments.run_experiment)  # refuses
    afile = tmp_path / "afile"
    afile.write_text("keep me")
    out = afile if target == "file" else afile / "sub"
    assert main([command, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"contirobot: error: --out {out}") and err.count("\n") == 1
    assert afile.read_text() == "keep me"


def test_a_failing_compiler_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CC", "/bin/false")
    assert main(["build", "--sections", "1", "--out", str(tmp_path / "b")]) == 2
    # The one informational line "compiling ... (once; cached in ...)" may come first.
    lines = capsys.readouterr().err.splitlines()
    assert [ln for ln in lines if not ln.startswith("compiling ")] == lines[-1:]
    assert lines[-1].startswith("contirobot: error: compiling ") and "CC=/bin/false" in lines[-1]


def test_ctrl_c_exits_130_with_one_line(tmp_path):
    # on CasADi's virtual machine 60 s of experiment B take longer than the 6 s we wait
    # (its 20 s took under 6 s once the set-up got faster: the run ended first), and end
    # well within the timeout: a Ctrl-C that lands in CasADi's own bare `except:`
    # (DM_from_array) is lost there and only stops the command at the end of its run
    proc = subprocess.Popen([sys.executable, "-m", "contirobot_casadi.cli", "simulate", "-e",
                             "B", "--no-compile", "--duration", "60", "--out", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT)
    time.sleep(6.0)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.strip().splitlines() == ["contirobot: interrupted (no half-written files left)"]
    assert not list(tmp_path.iterdir())  # nothing was half-written


def test_ctrl_c_swallowed_by_a_finalizer_still_stops_before_writing(tmp_path, monkeypatch,
                                                                     capsys):
    # Python "ignores" an exception raised in __del__ (it prints it and runs on); a Ctrl-C
    # landing in one of the many finalizers a run executes was lost: the run went on and
    # wrote its files with exit 0.
    real = experiments.run_experiment

    class Finalizer:
        def __del__(self):
            raise KeyboardInterrupt

    def run(*args, **kwargs):
        Finalizer()  # dropped at once: the interrupt goes to sys.unraisablehook
        return real(*args, **kwargs)

    monkeypatch.setattr(experiments, "run_experiment", run)
    hook = sys.unraisablehook
    assert main(["simulate", "-e", "B", "--duration", "0.05", "--out", str(tmp_path)]) == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == \
        "contirobot: interrupted (no half-written files left)"
    assert not list(tmp_path.iterdir())
    assert sys.unraisablehook is hook  # the command's own hook is gone


def test_version_is_the_package_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert capsys.readouterr().out.strip() == f"contirobot {version}"


def _gain_fields(cls: type) -> set[str]:
    """Numeric fields of a controller dataclass (component is an index, inner a controller)."""
    return {f.name for f in dataclasses.fields(cls) if f.name not in ("component", "inner")}


def test_controllers_lists_every_gain_with_default_unit_and_meaning(capsys):
    assert main(["controllers"]) == 0
    out = capsys.readouterr().out
    blocks = {b.split(":")[0]: b for b in out.split("\n\n")}
    assert set(CONTROLLERS) <= set(blocks)
    for kind, cls in CONTROLLERS.items():
        inst = cls()
        names = set(_gain_fields(cls))
        inner = getattr(inst, "inner", None)
        if isinstance(inner, Controller):
            names |= {f"inner.{n}" for n in _gain_fields(type(inner))}
        rows = {ln.split()[0]: ln for ln in blocks[kind].splitlines()[1:]}
        assert set(rows) == names, kind
        for name, line in rows.items():
            obj, attr = (inner, name[6:]) if name.startswith("inner.") else (inst, name)
            default = np.atleast_1d(getattr(obj, attr)).astype(float)
            shown = np.array([float(v) for v in line.split(" = ", 1)[1].split(" [")[0]
                              .split(",")])
            assert np.allclose(shown, default), (kind, name)
    assert main(["controllers", "--markdown"]) == 0
    md = capsys.readouterr().out
    for line in md.splitlines()[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert len(cells) == 5 and all(cells), line  # a unit and a meaning for every gain
    assert "| `impedance_force` | `Kd` | 0.2, 0.2, 0.2, 100, 0.2, 0.2 | N/m |" in md


def test_model_md_carries_the_generated_controller_table():
    assert controllers_markdown() in (ROOT / "docs" / "MODEL.md").read_text()


def test_cache_command_shows_and_clears(tmp_path, capsys):
    cache = tmp_path / "cache"
    build = cache / "contirobot-0123456789abcdef"
    (build / "lib").mkdir(parents=True)
    (build / "manifest.json").write_text("{}")
    (build / "lib" / "libx.so").write_bytes(b"\0" * 250_000)
    assert main(["cache", "--cache", str(cache)]) == 0
    out = capsys.readouterr().out
    assert f"{cache}: 1 build, 0.3 MB" in out
    assert main(["cache", "--cache", str(cache), "--clear"]) == 0
    out = capsys.readouterr().out
    assert "0.3 MB freed" in out and f"{cache}: 0 builds, 0.0 MB" in out
    assert not build.exists()
    assert os.environ.get("CONTIROBOT_CACHE") != str(cache)  # --cache was for that command only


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


@pytest.mark.slow
def test_cache_option_compiles_into_the_given_folder(tmp_path, capsys):
    cache = tmp_path / "my cache"
    # a fresh process: this one may hold the loop compiled already (from another cache)
    r = subprocess.run([sys.executable, "-m", "contirobot_casadi.cli", "simulate", "-e", "B",
                        "--duration", "0.05", "--cache", str(cache)], capture_output=True,
                       text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    builds = [d for d in cache.iterdir() if (d / "manifest.json").is_file()]
    assert len(builds) == 1 and any(builds[0].rglob("*.so"))
    capsys.readouterr()
    assert main(["cache", "--cache", str(cache)]) == 0
    assert f"{cache}: 1 build" in capsys.readouterr().out


def test_readme_gives_the_quick_test_command_and_how_to_open_the_notebooks():
    readme = (ROOT / "README.md").read_text()
    assert 'python -m pytest -m "not slow"' in readme
    assert "jupyter lab notebooks/" in readme


@pytest.mark.skipif(not (ROOT / ".git").exists(), reason="not a git checkout")
def test_virtual_environments_are_ignored_by_git():
    r = subprocess.run(["git", "check-ignore", "-q", ".venv/bin/python"], cwd=ROOT)
    assert r.returncode == 0


def test_help_states_the_experiments_defaults():
    """The defaults --help quotes are the experiments' own."""
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), pytest.raises(SystemExit):
        main(["simulate", "--help"])
    text = " ".join(buf.getvalue().split())
    a, b = experiments.experiment("A"), experiments.experiment("B")
    assert "default: the experiment's, A 5e-3, B 5e-4" in text
    assert (a.options.dt, b.options.dt) == (5e-3, 5e-4)
    assert (a.duration, b.duration) == (100.0, 20.0) and "(default: A 100, B 20)" in text
    assert (a.options.log_dt, b.options.log_dt) == (0.05, 0.01) and "A 0.05, B 0.01" in text
    assert a.options.newton_iters == b.options.newton_iters == 1 \
        and "(default: the experiment's, 1)" in text
    assert a.options.method == b.options.method == "sdirk2_id" \
        and "(default: the experiment's, sdirk2_id)" in text


# ----------------------------------------------------------------------- statics
_ONE_TENDON = """name = "one_tendon"
gravity = [0.0, 0.0, 0.0]
[[sections]]
length = 0.2
n_disks = 4
disk_mass = 0.0
disk_inertia = 0.0
pitch_radius = 0.01
backbone = {{ count = 1, diameter = 1.4e-3, youngs_modulus = {E}, density = 6450.0 }}
[[tendons]]
angle_deg = 0.0
end_section = 1
path = "arc"
"""


@pytest.fixture(scope="module")
def one_tendon_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("robots") / "one_tendon.toml"
    path.write_text(_ONE_TENDON.format(E=54e9))
    return path


def test_statics_prints_tip_q_and_tendon_lengths(one_tendon_file, capsys):
    """One arc tendon at 0 deg: the exact arc theta = f r L / EI in the x-z plane."""
    ei = 54e9 * np.pi * 1.4e-3 ** 4 / 64
    theta = 2.0 * 0.01 * 0.2 / ei
    assert main(["statics", "--robot", str(one_tendon_file), "--tensions", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"tip", "q", "tendon_lengths"}
    np.testing.assert_allclose(out["q"], [theta, 0.0], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(out["tip"], [0.2 * (1 - np.cos(theta)) / theta, 0.0,
                                            0.2 * np.sin(theta) / theta], rtol=1e-12,
                               atol=1e-15)
    np.testing.assert_allclose(out["tendon_lengths"], [0.2 - 0.01 * theta], rtol=1e-13)
    assert main(["statics", "--robot", str(one_tendon_file), "--tensions", "2",
                 "--tip-force", "-0.01,0,0"]) == 0
    text = capsys.readouterr().out
    assert "tip [m]" in text and "q [rad]" in text and "tendon lengths [m]" in text


@pytest.mark.parametrize("extra,msg", [
    (["--tensions", "1,2"], "--tensions '1,2': expected 1 comma-separated numbers, got 2"),
    (["--tensions", "one"], "--tensions 'one': 'one' is not a number"),
    (["--tensions", "-1"], "--tensions[0] is -1 N: tendon 1 can only pull"),
    (["--tip-force", "1,0"], "--tip-force '1,0': expected 3 comma-separated numbers"),
    (["--tip-moment", "0,nan,0"], "--tip-moment '0,nan,0': 'nan' is not a finite number"),
    (["--q0", "0,0,0"], "--q0 '0,0,0': expected 2 comma-separated numbers, got 3"),
    (["--subdivisions", "0"], "--subdivisions 0: give an integer >= 1"),
    (["--subdivisions", "3"], "subdivisions = 3 does not divide n_disks = 4"),
])
def test_statics_bad_input_is_one_line(one_tendon_file, extra, msg, capsys):
    assert main(["statics", "--robot", str(one_tendon_file), *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("contirobot: error: ") and err.count("\n") == 1, err
    assert msg in err


def test_statics_without_equilibrium_is_one_line_with_the_residual(tmp_path, capsys):
    limp = tmp_path / "limp.toml"
    limp.write_text(_ONE_TENDON.format(E=0.0))
    assert main(["statics", "--robot", str(limp), "--tensions", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("contirobot: error: statics did not converge: residual norm "
                          "1.000e-02 N m") and err.count("\n") == 1, err


@pytest.mark.parametrize("argv", [["statics"], ["simulate"], ["paper"], ["build"],
                                  ["export-fmu", "--out", "x.fmu"]])
def test_robot_option_on_every_command_that_builds_a_model(argv, tmp_path, capsys):
    missing = tmp_path / "missing.toml"
    assert main(argv + ["--robot", str(missing)]) == 2
    err = capsys.readouterr().err
    assert err == f"contirobot: error: {missing}: no such robot file\n" or \
        (err.startswith("contirobot: error: ") and str(missing) in err
         and err.count("\n") == 1), err


def test_build_takes_a_robot_or_sections_not_both(capsys, tmp_path):
    assert main(["build", "--robot", "paper", "--sections", "2",
                 "--out", str(tmp_path / "b")]) == 2
    assert "give --robot or --sections, not both" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()


@pytest.mark.slow
def test_simulate_with_tendon_actuation_logs_tensions(tmp_path, capsys):
    code = main(["simulate", "-e", "B", "-c", "impedance_force", "--duration", "0.5",
                 "--actuation", "tendons", "--f-max", "2", "--out", str(tmp_path)])
    assert code == 0
    metrics = json.loads((tmp_path / "B_impedance_force_metrics.json").read_text())
    assert metrics["peak_tension_N"] <= 2.0 + 1e-12 and metrics["time_saturated_s"] > 0
    res = SimResult.load_npz(tmp_path / "B_impedance_force.npz")
    assert res.tensions.shape == (51, 6) and res.meta["f_max"] == [2.0] * 6
    assert metrics["peak_tension_N"] == np.max(res.tensions)
    head = (tmp_path / "B_impedance_force.csv").read_text().splitlines()[0]
    assert "f_6 [N]" in head and "tau_c_phi_2 [N m]" in head


def test_ctrl_c_swallowed_by_a_bare_except_still_stops_before_writing(tmp_path, monkeypatch,
                                                                     capsys):
    # CasADi's DM_from_array wraps a numpy call in a bare `except:`: a Ctrl-C landing there
    # was swallowed outright, and the command wrote its files and exited 0.
    real = experiments.run_experiment

    def run(*args, **kwargs):
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.5)  # the handler runs here, and the exception is swallowed
        except:  # noqa: E722 - the library's bare except, on purpose
            pass
        return real(*args, **kwargs)

    monkeypatch.setattr(experiments, "run_experiment", run)
    handler = signal.getsignal(signal.SIGINT)
    assert main(["simulate", "-e", "B", "--duration", "0.05", "--out", str(tmp_path)]) == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == \
        "contirobot: interrupted (no half-written files left)"
    assert not list(tmp_path.iterdir())
    assert signal.getsignal(signal.SIGINT) is handler  # the command's own handler is gone
