"""Sweeps on Dask: rows equal plain runs, resume, divergence, and grids that fail early."""
import csv
import json
import math

import numpy as np
import pytest

from contirobot_casadi.cli import main
from contirobot_casadi.experiments import run_experiment
from contirobot_casadi.results import SimulationDiverged
from contirobot_casadi.sweep import (Range, SweepTable, grid_points, parse_param, read_csv,
                                     run_sweep)

pytest.importorskip("distributed")
#: One worker starts the module's Dask cluster and runs every test on it (pytest-xdist).
pytestmark = pytest.mark.xdist_group("dask_cluster")

#: Experiment B, short runs (the first second of the force build-up).
FIXED = {"duration": 1.0}
GRID = {"k_ai": [0.2, 2.0], "inner.Kv": [8.0, 12.0], "wall.stiffness": [1e3, 1e4]}


@pytest.fixture(scope="module")
def client():
    """Two local worker processes, started and stopped with bounded timeouts."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                      silence_logs=40, memory_limit=0, timeout=60) as cluster, \
            Client(cluster, timeout=60) as c:
        yield c


@pytest.fixture(scope="module")
def swept(client, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    table = run_sweep("B", "admittance", GRID, fixed=FIXED, client=client, out=out,
                      progress=False, timeout=300)
    return table, out


def _same(a, b):
    """Bitwise equality of metric values (None for undefined ones)."""
    return a is None and b is None or (a == b) or (isinstance(a, float) and math.isnan(a)
                                                  and math.isnan(b))


def test_rows_equal_run_experiment_to_the_last_digit(swept):
    table, out = swept
    assert len(table) == 8 and table.count("ok") == 8
    from_csv = {r["key"]: r for r in read_csv(out / "results.csv")}
    assert len(from_csv) == 8
    seen = set()
    for row in table:
        values = {k: row[k] for k in GRID}
        seen.add(tuple(values.values()))
        plain = run_experiment("B", "admittance", **FIXED, **values).metrics
        for k, v in plain.items():
            assert _same(row[k], v), (values, k, row[k], v)
            assert _same(from_csv[row["key"]][k], v), ("csv", values, k)  # repr round-trips
    assert len(seen) == 8  # every grid point once


def test_resume_skips_finished_points(swept, client):
    table, out = swept
    path = out / "results.csv"
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    dropped = rows.pop(3)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(dropped))
        w.writeheader()
        w.writerows(rows)
    again = run_sweep("B", "admittance", GRID, fixed=FIXED, client=client, out=out,
                      progress=False, timeout=300)
    assert again.timing["points_run"] == 1 and again.timing["skipped"] == 7
    assert [r["key"] for r in again] == [r["key"] for r in table]
    redone = next(r for r in again if r["key"] == dropped["key"])
    assert redone["final_force_N"] == next(r for r in table
                                           if r["key"] == dropped["key"])["final_force_N"]
    third = run_sweep("B", "admittance", GRID, fixed=FIXED, client=client, out=out,
                      progress=False, timeout=300)
    assert third.timing["points_run"] == 0


def test_a_grid_extended_in_the_same_folder_runs_only_new_points(client, tmp_path):
    kw = dict(fixed={"duration": 0.5}, client=client, out=tmp_path, progress=False, timeout=300)
    assert run_sweep("B", "impedance_force", {"Dd": [40.0]}, **kw).timing["points_run"] == 1
    assert run_sweep("B", "impedance_force", {"Dd": [40.0, 60.0]}, **kw).timing[
        "points_run"] == 1
    only = run_sweep("B", "impedance_force", {"Dd": [60.0]}, **kw)
    assert only.timing["points_run"] == 0 and len(only) == 1
    assert sorted(r["Dd"] for r in read_csv(tmp_path / "results.csv")) == [40.0, 60.0]


def test_scheduler_address_connects_to_an_existing_cluster(client, tmp_path):
    """The --scheduler path: a second client on the running cluster, the same rows."""
    table = run_sweep("B", "impedance_force", {"Dd": [45.0]}, fixed={"duration": 0.5},
                      scheduler=client.scheduler.address, out=tmp_path, progress=False,
                      timeout=300)
    plain = run_experiment("B", "impedance_force", duration=0.5, Dd=45.0)
    assert table[0]["final_force_N"] == plain.metrics["final_force_N"]


def test_unreachable_scheduler_is_a_clear_error():
    from contirobot_casadi.sweep import dask_client

    with pytest.raises(ValueError, match="cannot reach the Dask scheduler"):
        with dask_client(scheduler="tcp://127.0.0.1:1", timeout=2):
            pass


def test_another_sweep_in_the_same_folder_is_refused(swept, client):
    _, out = swept
    with pytest.raises(ValueError, match="holds another sweep"):
        run_sweep("B", "admittance", GRID, fixed={"duration": 0.5}, client=client, out=out,
                  progress=False)


def test_summary_and_figures(swept):
    _, out = swept
    md = (out / "summary.md").read_text()
    assert "8 points: 8 ok, 0 diverged, 0 error" in md
    pngs = sorted(p.name for p in out.glob("fig_*.png"))
    assert len(pngs) == 3 + 3  # a line plot per parameter, a heat map per pair
    assert all((out / p).stat().st_size > 5000 for p in pngs)


def test_a_diverging_point_is_a_row(client, tmp_path):
    # RK4 at 5e-2 s blows up in the first step (at 1e-2 s it stays finite for the 1 s run).
    fixed = {**FIXED, "method": "rk4", "log_dt": 5e-2}
    table = run_sweep("B", "admittance", {"dt": [5e-4, 5e-2]}, fixed=fixed,
                      client=client, out=tmp_path, progress=False, timeout=300)
    status = {r["dt"]: r["status"] for r in table}
    assert status == {5e-4: "ok", 5e-2: "diverged"}
    with pytest.raises(SimulationDiverged):  # the plain run diverges too
        run_experiment("B", "admittance", dt=5e-2, **fixed)
    assert "diverged" in next(r for r in table if r["dt"] == 5e-2)["message"]
    assert "1 diverged" in (tmp_path / "summary.md").read_text()


class _NoCluster:
    """A client that fails the test if anything is submitted."""

    def __getattr__(self, name):
        raise AssertionError(f"the sweep reached the cluster ({name})")


@pytest.mark.parametrize("grid,msg", [
    ({"k_aj": [1.0]}, "unknown override 'k_aj'"),
    ({"k_ai": []}, "grid\\['k_ai'\\] is empty"),
    ({"k_ai": 0.5}, "must be a list of values or a Range"),
    ({"inner": [1]}, "'inner' must be a Controller"),
    ({"progress": [True]}, "a setting of the run, not a parameter"),
    ({"inner.Kv": [8.0, -1.0]}, "sweep point 1 .*Kv must be finite and >= 0"),
    ({"control_rate": [1000.0, 3000.0], "dt": [1e-4]}, "must be a whole multiple"),
    ({}, "the grid is empty"),
])
def test_bad_grids_fail_before_submission(grid, msg, tmp_path):
    with pytest.raises(ValueError, match=msg):
        run_sweep("B", "admittance", grid, client=_NoCluster(), out=tmp_path)
    assert not (tmp_path / "results.csv").exists()


def test_parse_param_ranges_and_lists():
    name, r = parse_param("k_ai=0.1:4:8")
    v = np.array(r.values())
    assert name == "k_ai" and len(v) == 8 and v[0] == 0.1 and v[-1] == 4.0
    np.testing.assert_allclose(np.diff(v), (4 - 0.1) / 7, rtol=1e-12)
    _, r = parse_param("wall.stiffness=1e2:1e6:5:log")
    np.testing.assert_allclose(r.values(), [1e2, 1e3, 1e4, 1e5, 1e6], rtol=1e-12)
    assert parse_param("control_rate=none,5000") == ("control_rate", [None, 5000.0])
    assert parse_param("method=sdirk3,rk4") == ("method", ["sdirk3", "rk4"])
    for bad, msg in [("k_ai", "NAME=VALUES"), ("k_ai=1:2", "LO:HI:N"),
                     ("k_ai=4:1:3", "Range is empty"), ("k_ai=1:2:x", "integer N"),
                     ("k_ai=1,,2", "empty entry"), ("x=0:1:3:log", "needs lo > 0")]:
        with pytest.raises(ValueError, match=msg):
            parse_param(bad)


def test_random_points_are_seeded_and_inside_the_ranges():
    grid = {"k_ai": Range(0.1, 4.0, 2), "wall.stiffness": Range(1e2, 1e6, 2, log=True),
            "k_ap": [0.5, 0.9]}
    a = grid_points(grid, "random", n=50, seed=3)
    assert a == grid_points(grid, "random", n=50, seed=3)
    assert a != grid_points(grid, "random", n=50, seed=4)
    k = np.array([p["k_ai"] for p in a])
    ke = np.array([p["wall.stiffness"] for p in a])
    assert len(a) == 50 and k.min() >= 0.1 and k.max() <= 4.0
    assert ke.min() >= 1e2 and ke.max() <= 1e6
    assert np.median(np.log10(ke)) == pytest.approx(4.0, abs=0.7)  # log-uniform, not uniform
    assert {p["k_ap"] for p in a} == {0.5, 0.9}
    assert len(grid_points({"a": [1, 2, 3], "b": Range(0, 1, 4)})) == 12


@pytest.mark.parametrize("argv,msg", [
    (["sweep", "--out", "X", "-p", "k_aj=1"], "unknown override 'k_aj'"),
    (["sweep", "--out", "X", "-p", "k_ai=1:2"], "a range is LO:HI:N"),
    (["sweep", "--out", "X"], "the grid is empty"),
    (["sweep", "--out", "X", "-p", "k_ai=1", "--workers", "2", "--scheduler", "tcp://h:1"],
     "not both"),
])
def test_cli_errors_are_one_line(argv, msg, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert msg in err and err.count("\n") == 1 and err.startswith("contirobot: error:")


def test_cli_sweep_runs(tmp_path, capsys):
    robot = tmp_path / "robot.json"
    robot.write_text(json.dumps({"sections": [{}, {"disk_mass": 3e-3}]}))
    out = tmp_path / "cli"
    assert main(["sweep", "-e", "B", "-c", "impedance_force", "-p", "Dd=40,50",
                 "--duration", "0.5", "--workers", "1", "--robot", str(robot), "--quiet",
                 "--out", str(out)]) == 0
    assert "2 points: 2 ok" in capsys.readouterr().out
    rows = read_csv(out / "results.csv")
    from contirobot_casadi import RobotParams, SectionParams

    heavy = RobotParams(sections=(SectionParams(), SectionParams(disk_mass=3e-3)))
    plain = run_experiment("B", "impedance_force", duration=0.5, Dd=40.0, robot=heavy)
    assert rows[0]["Dd"] == 40.0 and rows[0]["peak_force_N"] == plain.metrics["peak_force_N"]


def test_sweep_table_column():
    t = SweepTable([{"a": 1.0, "status": "ok"}, {"a": None, "status": "diverged"}], ["a"])
    col = t.column("a")
    assert col[0] == 1.0 and col[1] != col[1] and t.count("diverged") == 1


def test_one_sweep_writes_a_folder_at_a_time(tmp_path):
    import os
    import socket
    import subprocess
    import sys

    from contirobot_casadi.sweep import _folder_lock

    lock = tmp_path / ".lock"
    lock.write_text(f"{socket.gethostname()} {os.getpid()}")  # a live writer: this process
    with pytest.raises(ValueError, match="another sweep .* is writing"):
        run_sweep("B", "admittance", {"k_ai": [0.2]}, client=_NoCluster(), out=tmp_path)
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()
    lock.write_text(f"{socket.gethostname()} {gone}")  # its writer has exited: stale
    with _folder_lock(tmp_path):
        assert lock.read_text() == f"{socket.gethostname()} {os.getpid()}"
    assert not lock.exists()
