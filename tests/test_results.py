"""Saving results: nothing half-written, a manifest that marks a finished run, CSV headers."""
import csv
import json

import numpy as np
import pytest

from contirobot_casadi.results import OutputFolder, SimResult, csv_columns, read_manifest


def _result(n_sections=2, n=5, controller="admittance", n_z=2):
    rng = np.random.default_rng(0)
    nq, nx = 2 * n_sections, 3 * n_sections
    return SimResult(t=np.linspace(0, 1, n), q=rng.random((n, nq)), qd=rng.random((n, nq)),
                     z=rng.random((n, n_z)), x=rng.random((n, nx)), x_d=rng.random((n, nx)),
                     f_ext=rng.random((n, nx)), tau=rng.random((n, nq)),
                     metrics={"peak_force_N": 0.5}, meta={"controller": controller})


class _Interrupt:
    """An array-like whose conversion is interrupted, as Ctrl-C would mid-save."""

    def __array__(self, *a, **k):  # noqa: ANN002, ANN003
        raise KeyboardInterrupt


def test_interrupted_npz_save_leaves_the_previous_file_intact(tmp_path):
    path = tmp_path / "r.npz"
    good = _result()
    good.save_npz(path)
    before = path.read_bytes()
    bad = _result()
    bad.x = _Interrupt()  # t, q, qd, z are written first, then the save is interrupted
    with pytest.raises(KeyboardInterrupt):
        bad.save_npz(path)
    assert path.read_bytes() == before
    back = SimResult.load_npz(path)
    assert np.array_equal(back.x, good.x)
    assert [p.name for p in tmp_path.iterdir()] == ["r.npz"]  # no temporary left behind


def test_interrupted_csv_save_leaves_no_file(tmp_path):
    bad = _result()
    bad.tau = _Interrupt()
    with pytest.raises(KeyboardInterrupt):
        bad.save_csv(tmp_path / "r.csv")
    assert list(tmp_path.iterdir()) == []


def test_saved_files_follow_the_umask(tmp_path):
    import os

    old = os.umask(0o022)
    try:
        p = _result().save_npz(tmp_path / "r.npz")
    finally:
        os.umask(old)
    assert p.stat().st_mode & 0o777 == 0o644  # as open() would make it, not mkstemp's 0600


def test_csv_columns_name_section_end_points_with_units(tmp_path):
    res = _result(n_sections=2)
    with open(res.save_csv(tmp_path / "r.csv"), newline="") as fh:
        rows = list(csv.reader(fh))
    head = rows[0]
    assert head[0] == "t [s]"
    # the figures call the section end points x_1, y_1, z_1, x_2, ...
    i = head.index("x_1 [m]")
    assert head[i:i + 6] == ["x_1 [m]", "y_1 [m]", "z_1 [m]", "x_2 [m]", "y_2 [m]", "z_2 [m]"]
    assert "x_2_desired [m]" in head and "F_x_2 [N]" in head and "theta_2 [rad]" in head
    assert "phi_1_dot [rad/s]" in head and "tau_phi_2 [N m]" in head
    assert all("[" in h and h.endswith("]") for h in head)  # every column has a unit
    assert len(head) == 1 + 4 + 4 + 2 + 6 + 6 + 6 + 4 and len(rows) == 6
    # values land under their names
    assert float(rows[1][head.index("x_2 [m]")]) == res.x[0, 3]
    assert float(rows[3][head.index("F_y_1 [N]")]) == res.f_ext[2, 1]


def test_manifest_is_written_last_and_lists_the_run(tmp_path):
    folder = OutputFolder(tmp_path)
    with folder.path("a.npz") as p:
        _result().save_npz(p)
    folder.write_text("m.json", json.dumps({"x": 1}))
    assert not (tmp_path / "manifest.json").exists()  # not finished yet
    with pytest.raises(ValueError, match="did not finish"):
        read_manifest(tmp_path)
    folder.finish("complete")
    info = read_manifest(tmp_path)
    assert info["status"] == "complete" and set(info["files"]) == {"a.npz", "m.json"}
    (tmp_path / "m.json").write_text("{}")  # changed after the run
    with pytest.raises(ValueError, match="changed"):
        read_manifest(tmp_path)


def test_a_new_run_unmarks_the_previous_one_until_it_finishes(tmp_path):
    first = OutputFolder(tmp_path)
    first.write_text("old.txt", "old")
    first.finish()
    second = OutputFolder(tmp_path)  # starts: the old manifest goes at once
    assert not (tmp_path / "manifest.json").exists()
    second.write_text("new.txt", "new")
    second.finish()
    assert set(read_manifest(tmp_path)["files"]) == {"new.txt"}  # old.txt is not this run's


def test_save_npz_writes_the_path_it_is_given(tmp_path):
    res = _result()
    path = res.save_npz(tmp_path / "result")  # no suffix: numpy would append ".npz"
    assert path == tmp_path / "result" and [p.name for p in tmp_path.iterdir()] == ["result"]
    assert np.array_equal(SimResult.load_npz(path).q, res.q)


def test_tendon_series_round_trip_and_name_their_csv_columns(tmp_path):
    res = _result(n_sections=2)
    rng = np.random.default_rng(1)
    res.tensions, res.tau_command = rng.random((5, 6)), rng.random((5, 4))
    back = SimResult.load_npz(res.save_npz(tmp_path / "r.npz"))
    assert np.array_equal(back.tensions, res.tensions)
    assert np.array_equal(back.tau_command, res.tau_command)
    plain = SimResult.load_npz(_result().save_npz(tmp_path / "p.npz"))
    assert plain.tensions is None and plain.tau_command is None
    with open(res.save_csv(tmp_path / "r.csv"), newline="") as fh:
        rows = list(csv.reader(fh))
    head = rows[0]
    assert head[-10:] == [f"f_{k} [N]" for k in range(1, 7)] + [
        "tau_c_theta_1 [N m]", "tau_c_phi_1 [N m]", "tau_c_theta_2 [N m]", "tau_c_phi_2 [N m]"]
    assert float(rows[2][head.index("f_4 [N]")]) == res.tensions[1, 3]


def test_a_result_without_tau_round_trips_and_has_no_tau_columns(tmp_path):
    # simulate(..., outputs="task") leaves tau None: saved and read back as None, and the
    # CSV has exactly the other columns.
    res = _result(n_sections=2)
    full_head = csv_columns(2, res.z.shape[1], "admittance")
    res.tau = None
    back = SimResult.load_npz(res.save_npz(tmp_path / "r.npz"))
    assert back.tau is None and np.array_equal(back.f_ext, res.f_ext)
    with open(res.save_csv(tmp_path / "r.csv"), newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == [c for c in full_head if not c.startswith("tau_")]
    assert len(rows[1]) == len(rows[0]) == len(full_head) - 4
    assert float(rows[1][rows[0].index("F_z_2 [N]")]) == res.f_ext[0, 5]
