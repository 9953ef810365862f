"""FMUs of the closed loop, run by fmpy (an FMI host nobody here wrote)."""
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
from tolerances import EXACT, SIM_FORCE, SIM_POSITION, STATIC_BALANCE, assert_close

from contirobot_casadi import cli, fmu
from contirobot_casadi.compiled import compile_model
from contirobot_casadi.experiments import default_model, run_experiment

fmpy = pytest.importorskip("fmpy")
from fmpy.fmi1 import FMICallException  # noqa: E402
from fmpy.fmi2 import FMU2Slave  # noqa: E402
from fmpy.validation import validate_fmu  # noqa: E402

needs_cc = pytest.mark.skipif(not any(shutil.which(c) for c in ("cc", "gcc", "clang")),
                              reason="needs a C compiler")
# one worker builds the session's FMUs and runs every test on them (pytest-xdist)
pytestmark = [needs_cc, pytest.mark.xdist_group("fmu")]

DURATION = 2.0
COMM = 0.01  # communication step [s]: run_experiment's log_dt for B
TIP = ["tip_x", "tip_y", "tip_z"]
FORCE = ["force_x", "force_y", "force_z"]
#: Experiment B's contact-axis stiffness, changed in the override tests.
KD_B = (0.2, 0.2, 0.2, 100.0, 0.2, 0.2)


@pytest.fixture(scope="session")
def cs_fmu(tmp_path_factory):
    """Experiment B, explicit impedance force control, co-simulation (built once, cached)."""
    return fmu.export_fmu(tmp_path_factory.mktemp("fmu") / "B_impedance_force.fmu", "B",
                          "impedance_force")


@pytest.fixture(scope="session")
def me_fmu(tmp_path_factory):
    return fmu.export_fmu(tmp_path_factory.mktemp("fmu") / "B_impedance_force_me.fmu", "B",
                          "impedance_force", kind="me")


@pytest.fixture(scope="session")
def reference():
    return run_experiment("B", "impedance_force", duration=DURATION)


def _simulate(path, comm=COMM, outputs=TIP + FORCE, **kw):
    return fmpy.simulate_fmu(str(path), stop_time=DURATION, output_interval=comm,
                             output=list(outputs), **kw)


def _agrees(r, res):
    """Tip within SIM_POSITION and contact force within SIM_FORCE at every common sample time."""
    i = np.searchsorted(res.t, r["time"]).clip(0, res.t.size - 1)
    same = np.abs(res.t[i] - r["time"]) < 1e-9
    assert same.sum() >= 3, "too few common sample times"
    tip = np.column_stack([r[k] for k in TIP])[same]
    force = np.column_stack([r[k] for k in FORCE])[same]
    assert np.abs(tip - res.x[i[same], 3:]).max() <= SIM_POSITION
    assert np.abs(force - res.f_ext[i[same], 3:]).max() <= SIM_FORCE


# --------------------------------------------------------------------------- description
@pytest.mark.parametrize("which", ["cs_fmu", pytest.param("me_fmu", marks=pytest.mark.slow)])
def test_model_description_validates_with_the_issues_names_and_units(which, request):
    path = request.getfixturevalue(which)
    assert validate_fmu(str(path)) == []
    md = fmpy.read_model_description(str(path))
    assert md.fmiVersion == ("2.0" if which == "cs_fmu" else "3.0")
    v = {x.name: x for x in md.modelVariables}
    # The names and units the issue asks for, spelled out here, not taken from fmu.py.
    expected = {**{f"Kd_{i}": ("parameter", "tunable", "N/m") for i in range(1, 7)},
                "wall_stiffness": ("parameter", "tunable", "N/m"),
                "wall_position": ("parameter", "tunable", "m"),
                "force": ("parameter", "tunable", "N"),
                **{f"f_dist_{c}": ("input", "continuous", "N") for c in "xyz"},
                **{f"tip_{c}": ("output", "continuous", "m") for c in "xyz"},
                **{f"force_{c}": ("output", "continuous", "N") for c in "xyz"}}
    for name, (causality, variability, unit) in expected.items():
        assert name in v, name
        assert (v[name].causality, v[name].variability, v[name].unit) == \
            (causality, variability, unit), name
    for c in "xyz":
        assert float(v[f"f_dist_{c}"].start) == 0.0
    assert float(v["Kd_4"].start) == 100.0 and float(v["wall_position"].start) == 0.0301
    # Start values at full precision (CasADi's writer rounds them to 6 digits).
    assert float(v["section1_backbone_area"].start) == default_model().robot.to_vector()[1]


def test_cs_fmu_holds_sources_and_this_platforms_binary(cs_fmu):
    names = zipfile.ZipFile(cs_fmu).namelist()
    assert "modelDescription.xml" in names
    assert f"binaries/{fmu.platform_folder()}/B_impedance_force.so" in names \
        or any(n.startswith(f"binaries/{fmu.platform_folder()}/") for n in names)
    assert {"sources/fmi2_cs.c", "sources/B_impedance_force_loop_step.c"} <= set(names)


# --------------------------------------------------------------------------- CS agreement
def test_cs_fmu_agrees_with_run_experiment(cs_fmu, reference):
    _agrees(_simulate(cs_fmu), reference)


def test_cs_fmu_sub_steps_a_communication_step_that_is_no_multiple_of_dt(cs_fmu, reference):
    # 0.0102 s = 21 sub-steps of 4.857e-4 s: another integration grid, as accurate; it
    # meets the reference's 0.01 s log at 0.51, 1.02 and 1.53 s.
    r = _simulate(cs_fmu, comm=0.0102)
    assert np.isclose(r["time"], 1.53).any()
    _agrees(r, reference)


def test_cs_fmu_gain_override_matches_run_experiment_with_the_same_override(cs_fmu):
    kd = list(KD_B)
    kd[3] = 40.0
    res = run_experiment("B", "impedance_force", duration=DURATION, Kd=tuple(kd), force=0.8)
    r = _simulate(cs_fmu, start_values={"Kd_4": 40.0, "force": 0.8})
    _agrees(r, res)
    # And the override did something: the contact force heads for 0.8 N, not 0.5 N.
    assert abs(r["force_x"][-1] - 0.8) < 0.01


def test_cs_fmu_force_output_is_the_wall_law_for_a_moved_stiffer_wall(cs_fmu):
    k_e, x_e = 2e4, 0.0295
    r = _simulate(cs_fmu, outputs=TIP + FORCE,
                  start_values={"wall_stiffness": k_e, "wall_position": x_e})
    # F = k_e max(0, x_tip - x_e) on the contact axis, nothing on the others.
    assert np.allclose(r["force_x"], k_e * np.maximum(0.0, r["tip_x"] - x_e), rtol=EXACT,
                       atol=1e-12)
    assert np.all(r["force_y"] == 0) and np.all(r["force_z"] == 0)
    assert r["force_x"][-1] > 0.4  # in contact with the moved wall


def test_cs_fmu_disturbance_enters_as_a_force_on_the_tip(cs_fmu):
    """At rest the controller's tau balances G(q) and J^T (F_wall - f_dist) (static balance)."""
    f_dist = np.array([-0.2, 0.1, 0.05])
    inp = np.array([(0.0, *f_dist)], dtype=[("time", float), ("f_dist_x", float),
                                            ("f_dist_y", float), ("f_dist_z", float)])
    outs = TIP + FORCE + [f"q_{i}" for i in range(1, 5)] + [f"tau_{i}" for i in range(1, 5)]
    r = fmpy.simulate_fmu(str(cs_fmu), stop_time=4.0, output_interval=COMM, output=outs,
                          input=inp)
    last = r[-1]
    q = np.array([last[f"q_{i}"] for i in range(1, 5)])
    tau = np.array([last[f"tau_{i}"] for i in range(1, 5)])
    f_env = np.zeros(6)
    f_env[3:] = [last[k] for k in FORCE]
    on_tip = np.zeros(6)
    on_tip[3:] = f_dist
    model = compile_model(default_model())
    jac, grav = np.asarray(model.jacobian(q)), np.asarray(model.gravity(q)).ravel()
    residual = tau - grav - jac.T @ (f_env - on_tip)
    assert np.abs(residual).max() <= STATIC_BALANCE * np.abs(tau).max()
    # The opposite sign would leave a residual of 2 J^T f_dist: far outside the bound.
    wrong = tau - grav - jac.T @ (f_env + on_tip)
    assert np.abs(wrong).max() > 100 * STATIC_BALANCE * np.abs(tau).max()


def test_cs_fmu_speaks_the_papers_coordinates_q0_q_and_tau(cs_fmu, reference):
    """The loop runs in xi; q0_i, q_i and tau_i are (theta, phi) as modelDescription says."""
    model = compile_model(default_model())
    q_names, tau_names = [f"q_{i}" for i in range(1, 5)], [f"tau_{i}" for i in range(1, 5)]
    # A configuration out of the bending plane of experiment B: the tip at t = 0 is the
    # paper's forward kinematics of the q0 set, and q reads back what was set.
    q0 = np.array([0.3, 0.4, 0.2, -0.5])
    r = fmpy.simulate_fmu(str(cs_fmu), stop_time=0.02, output_interval=COMM,
                          output=TIP + q_names, start_values={f"q0_{i + 1}": q0[i]
                                                              for i in range(4)})
    assert_close(np.array([r[k][0] for k in TIP]), np.asarray(model.fk(q0)).ravel()[3:],
                 EXACT, "tip at t = 0 from q0")
    assert_close(np.array([r[k][0] for k in q_names]), q0, EXACT, "q at t = 0")
    # Along experiment B: q is the run's (theta, phi) (to_paper's) and the tip is its fk.
    r = _simulate(cs_fmu, outputs=TIP + q_names + tau_names)
    i = np.searchsorted(reference.t, r["time"]).clip(0, reference.t.size - 1)
    same = np.abs(reference.t[i] - r["time"]) < 1e-9
    q = np.column_stack([r[k] for k in q_names])[same]
    tau = np.column_stack([r[k] for k in tau_names])[same]
    assert same.sum() >= 3
    tips = np.array([np.asarray(model.fk(qk)).ravel()[3:] for qk in q])
    assert_close(tips, np.column_stack([r[k] for k in TIP])[same], EXACT, "tip = fk(q)")
    assert np.abs(q - reference.q[i[same]]).max() <= SIM_POSITION
    assert_close(tau, reference.tau[i[same]], SIM_FORCE, "tau of q")


# --------------------------------------------------------------------------- CS as an FMI host uses it
def _slave(cs_fmu, unzip, name):
    md = fmpy.read_model_description(str(cs_fmu))
    s = FMU2Slave(guid=md.guid, unzipDirectory=unzip,
                  modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
    s.instantiate()
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    return s, {v.name: v.valueReference for v in md.modelVariables}


def test_cs_fmu_instances_are_independent_and_its_state_restores(cs_fmu, tmp_path):
    unzip = fmpy.extract(str(cs_fmu), str(tmp_path / "unzip"))
    a, vr = _slave(cs_fmu, unzip, "a")
    b, _ = _slave(cs_fmu, unzip, "b")
    b.setReal([vr["Kd_4"]], [40.0])
    for s in (a, b):
        s.exitInitializationMode()
    out = [vr["tip_x"], vr["force_x"]]
    ya, yb = [], []
    for k in range(100):  # interleaved: a, b, a, b, ...
        a.doStep(k * COMM, COMM)
        b.doStep(k * COMM, COMM)
        ya.append(a.getReal(out))
        yb.append(b.getReal(out))
        if k == 49:
            saved = a.getFMUstate()
    # Rewind a to t = 0.5 s and run it again: the same numbers, bit for bit.
    a.setFMUstate(saved)
    again = []
    for k in range(50, 100):
        a.doStep(k * COMM, COMM)
        again.append(a.getReal(out))
    assert np.array_equal(np.array(again), np.array(ya[50:]))
    a.freeFMUstate(saved)
    for s in (a, b):
        s.terminate()
        s.freeInstance()
    # Each instance alone, through simulate_fmu, gives what it gave beside the other.
    ra = _simulate(cs_fmu, outputs=["tip_x", "force_x"])
    rb = _simulate(cs_fmu, outputs=["tip_x", "force_x"], start_values={"Kd_4": 40.0})
    # (fmpy's communication points differ from k * COMM by round-off, so not bit for bit.)
    for mine, alone in ((ya, ra), (yb, rb)):
        assert_close(np.array(mine), np.column_stack([alone["tip_x"], alone["force_x"]])[1:101],
                     1e-9, "instance beside another vs alone")
    assert not np.array_equal(np.array(ya), np.array(yb))


def test_cs_fmu_instances_in_four_threads_give_the_sequential_results(cs_fmu):
    from concurrent.futures import ThreadPoolExecutor

    gains = [100.0, 40.0, 70.0, 150.0]

    def run(kd4):
        r = _simulate(cs_fmu, outputs=["tip_x", "force_x"], start_values={"Kd_4": kd4})
        return np.column_stack([r["tip_x"], r["force_x"]])

    alone = [run(g) for g in gains]
    with ThreadPoolExecutor(4) as pool:  # ctypes releases the GIL: the steps overlap
        together = list(pool.map(run, gains))
    for a, b in zip(alone, together):
        assert np.array_equal(a, b)
    assert not np.array_equal(alone[0], alone[1])


def test_cs_fmu_rejects_a_fixed_parameter_after_initialisation(cs_fmu, tmp_path):
    unzip = fmpy.extract(str(cs_fmu), str(tmp_path / "unzip"))
    s, vr = _slave(cs_fmu, unzip, "c")
    s.exitInitializationMode()
    s.setReal([vr["wall_position"]], [0.03])  # tunable: fine while stepping
    with pytest.raises(FMICallException):
        s.setReal([vr["step_size"]], [1e-3])  # fixed: an error
    s.freeInstance()


@pytest.mark.slow
def test_cs_fmu_of_admittance_starts_its_filter_at_a_changed_force(tmp_path):
    path = fmu.export_fmu(tmp_path / "B_admittance.fmu", "B", "admittance")
    # With k_ad = 1e-3 a filter started at the old 0.5 N kicks the force by ~0.03 N.
    res = run_experiment("B", "admittance", duration=DURATION, force=0.8, k_ad=1e-3)
    _agrees(_simulate(path, start_values={"force": 0.8, "k_ad": 1e-3}), res)


# --------------------------------------------------------------------------- ME
@pytest.mark.slow
def test_me_fmu_integrated_by_fmpy_agrees_with_run_experiment(me_fmu, reference):
    _agrees(_simulate(me_fmu, relative_tolerance=1e-8), reference)


@pytest.mark.slow
def test_me_fmu_gain_override_matches_run_experiment(me_fmu):
    kd = list(KD_B)
    kd[3] = 40.0
    res = run_experiment("B", "impedance_force", duration=DURATION, Kd=tuple(kd), force=0.8)
    _agrees(_simulate(me_fmu, relative_tolerance=1e-8,
                      start_values={"Kd_4": 40.0, "force": 0.8}), res)


# --------------------------------------------------------------------------- errors
@pytest.mark.parametrize("args, message", [
    (["--out", "x.txt"], "must name a .fmu file"),
    (["--out", "my-model.fmu"], "C identifier"),
    (["--kind", "me", "-c", "nosuch", "--out", "a.fmu"], "unknown controller"),
    (["--robot", "nosuch", "--out", "a.fmu"], "unknown robot"),
])
def test_cli_export_fmu_errors_are_one_line_exit_2(args, message, capsys, tmp_path,
                                                   monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["export-fmu", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("contirobot: error:") and message in err[0]


def test_export_fmu_rejects_an_unknown_kind_and_a_bad_step(tmp_path):
    with pytest.raises(ValueError, match="kind"):
        fmu.export_fmu(tmp_path / "a.fmu", kind="xx")
    with pytest.raises(ValueError, match="step_size"):
        fmu.export_fmu(tmp_path / "a.fmu", step_size=-1.0)
    with pytest.raises(ValueError, match="integrated by its host"):
        fmu.export_fmu(tmp_path / "a.fmu", kind="me", method="rk4")


def test_cli_export_fmu_writes_the_file_it_names(cs_fmu, tmp_path, capsys):
    # The CLI's export of the fixture's model is the cached build: seconds, not a compile.
    out = tmp_path / "B_impedance_force.fmu"
    assert cli.main(["export-fmu", "-e", "B", "-c", "impedance_force", "--robot", "paper",
                     "--out", str(out)]) == 0
    assert out.is_file() and validate_fmu(str(out)) == []
    assert "wrote" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("cmake") is None, reason="needs cmake")
def test_cs_fmu_sources_rebuild_with_fmpys_cmake_project(cs_fmu, tmp_path):
    """What a host on another platform does: build the binary from sources/ alone."""
    from fmpy.build import build_platform_binary

    unzip = Path(fmpy.extract(str(cs_fmu), str(tmp_path / "unzip"))).resolve()
    shutil.rmtree(unzip / "binaries")
    (tmp_path / "build").mkdir()
    build_platform_binary(str(unzip), build_dir=str(tmp_path / "build"))
    mine = _simulate(cs_fmu, outputs=["tip_x", "force_x"])
    rebuilt = _simulate(unzip, outputs=["tip_x", "force_x"])
    # Other compiler flags (CMake's Release): the same arithmetic up to rounding.
    assert_close(np.column_stack([rebuilt["tip_x"], rebuilt["force_x"]]),
                 np.column_stack([mine["tip_x"], mine["force_x"]]), 1e-9, "rebuilt binary")


@pytest.fixture(scope="session")
def c_host(tmp_path_factory):
    """tests/c/fmi2_host.c, a minimal FMI host in C, compiled against fmpy's FMI headers."""
    from contirobot_casadi import codegen

    exe = tmp_path_factory.mktemp("host") / "fmi2_host"
    src = Path(__file__).parent / "c" / "fmi2_host.c"
    r = subprocess.run([codegen.find_compiler(), "-O1", "-Wall", "-Wextra", "-Werror",
                        f"-I{fmu.fmi_headers_dir()}", str(src), "-o", str(exe), "-ldl"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return exe


def _host_run(c_host, cs_fmu, tmp_path, valgrind=False):
    unzip = Path(fmpy.extract(str(cs_fmu), str(tmp_path / "unzip")))
    md = fmpy.read_model_description(str(cs_fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    lib = unzip / "binaries" / fmu.platform_folder() / f"{md.coSimulation.modelIdentifier}.so"
    cmd = [str(c_host), str(lib), md.guid, str(vr["tip_x"]), str(vr["force_x"]),
           str(vr["Kd_4"]), "200", repr(COMM)]
    if valgrind:
        cmd = ["valgrind", "-q", "--error-exitcode=3", "--leak-check=full",
               "--errors-for-leak-kinds=definite,indirect"] + cmd
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    return {ln.split()[0]: [float(x) for x in ln.split()[1:]] for ln in r.stdout.splitlines()
            if ln.split()[0] in ("a", "b")}


def test_cs_fmu_from_a_c_host_allocates_only_at_instantiation(c_host, cs_fmu, tmp_path):
    """Two instances side by side from C: no allocation while stepping, no leak, fmpy's numbers."""
    out = _host_run(c_host, cs_fmu, tmp_path)
    for name, start in (("a", {}), ("b", {"Kd_4": 40.0})):
        r = _simulate(cs_fmu, outputs=["tip_x", "force_x"], start_values=start)
        assert_close(np.array(out[name]), np.array([r["tip_x"][-1], r["force_x"][-1]]), 1e-9,
                     f"instance {name}")


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("valgrind") is None, reason="needs valgrind")
def test_cs_fmu_under_valgrind_has_no_memory_errors_or_leaks(c_host, cs_fmu, tmp_path):
    _host_run(c_host, cs_fmu, tmp_path, valgrind=True)
