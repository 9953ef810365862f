"""The force-control map: its tuning, its verdicts, and the quick study end to end."""
from pathlib import Path

import pytest

from contirobot_casadi.cli import main
from contirobot_casadi.experiments import run_experiment
from contirobot_casadi.study import (QUICK_RATES, QUICK_STIFFNESS, STABLE_RIPPLE, TASKS,
                                     best_choice, gain_sets, run_environments,
                                     set_point_stiffness, study_jobs)

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "07_force_control_map.ipynb"


@pytest.mark.parametrize("controller,gain", [("compliance", "Kp"), ("impedance", "Kd")])
def test_set_point_stiffness_presses_with_the_target_force(controller, gain):
    """The static solution, checked by simulating to rest: 0.5 N on the 1e4 N/m wall."""
    k = set_point_stiffness(0.5, 1e4)
    res = run_experiment("B", controller, duration=15.0, **{gain: k})
    assert res.metrics["final_force_N"] == pytest.approx(0.5, abs=1e-3)
    paper = run_experiment("B", controller, duration=15.0)  # the paper's gains: another force
    assert abs(paper.metrics["final_force_N"] - 0.5) > 0.01


def test_study_grid():
    jobs, labels = study_jobs()
    per_task = {t: sum(j.experiment == t for j in jobs) for t in TASKS}
    assert per_task == {"B": 4 * 2 * 5 * 4, "A": 2 * 1 * 5 * 4}
    assert len({j.key for j in jobs}) == len(jobs) == 200
    for j in jobs:  # sampled-data runs on a plant step that divides every control period
        rate = j.values["control_rate"]
        if rate is not None:
            assert abs(round(1 / rate / j.values["dt"]) * j.values["dt"] - 1 / rate) < 1e-12
    quick, _ = study_jobs(quick=True)
    assert len(quick) == 4 * 2 * len(QUICK_STIFFNESS) * len(QUICK_RATES)
    assert set(labels.values()) == {"paper", "tuned"}
    assert gain_sets("A", "compliance") == {"paper": {}}


def _row(ctrl, gains, k, rate, status="ok", settle=None, err=0.1, stable=1.0):
    return {"experiment": "B", "controller": ctrl, "gains": gains, "wall.stiffness": k,
            "control_rate": rate, "status": status, "settling_time_s": settle,
            "abs_ss_force_error_N": err, "stable": stable}


def test_best_choice_rules():
    rows = [_row("admittance", "paper", 1e3, None, settle=2.0),
            _row("impedance_force", "tuned", 1e3, None, settle=0.3),
            _row("compliance", "paper", 1e3, None, settle=0.1, stable=0.0),  # unstable: out
            _row("admittance", "paper", 1e4, None, err=0.02),
            _row("compliance", "tuned", 1e4, None, err=0.01),
            _row("admittance", "tuned", 1e5, None, status="diverged", stable=0.0)]
    best = best_choice(rows)
    assert best[(1e3, None)].startswith("impedance_force (tuned) 0.30 s")
    assert best[(1e4, None)].startswith("compliance (tuned) unsettled")
    assert best[(1e5, None)] == "none stable"


@pytest.mark.slow
def test_quick_study_end_to_end(tmp_path):
    """Runs, figures and table; a row equals the plain run; a rerun skips everything."""
    rows = run_environments(tmp_path, quick=True, progress=False, timeout=900)
    assert len(rows) == 32 and not any(r["status"] == "error" for r in rows)
    for r in rows:
        assert r["stable"] in (0.0, 1.0)
        if r["status"] == "diverged":
            assert r["stable"] == 0.0
        elif r["stable"] == 1.0:
            assert r["tail_force_osc_N"] <= STABLE_RIPPLE * 0.5
    r = next(r for r in rows if r["controller"] == "admittance" and r["gains"] == "tuned"
             and r["control_rate"] is None and r["wall.stiffness"] == 1e5)
    plain = run_experiment("B", "admittance", duration=3.0, k_ai=2.0, k_ap=0.5,
                           **{"wall.stiffness": 1e5})
    assert r["settling_time_s"] == plain.metrics["settling_time_s"]
    assert r["peak_force_N"] == plain.metrics["peak_force_N"]
    md = (tmp_path / "study.md").read_text()
    assert "Where each controller is the best choice" in md and "| 1 kHz |" in md
    for m in ("stable", "abs_ss_force_error_N", "overshoot_pct", "settling_time_s",
              "peak_force_N"):
        assert (tmp_path / f"fig_B_{m}.png").stat().st_size > 10000
    again = run_environments(tmp_path, quick=True, progress=False, timeout=120)
    assert [a["key"] for a in again] == [b["key"] for b in rows]


def test_cli_study_errors(capsys, tmp_path):
    assert main(["study", "environments", "--out", str(tmp_path), "--workers", "2",
                 "--scheduler", "tcp://localhost:1"]) == 2
    assert "not both" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["study", "environments"])
    assert e.value.code == 2


def test_notebook_is_picked_up_by_the_notebook_tests():
    from test_notebooks import NOTEBOOKS

    assert NOTEBOOK in NOTEBOOKS



def test_best_choice_on_a_is_the_gentlest_stable_contact():
    rows = [{**_row("compliance", "paper", 1e4, None), "experiment": "A", "peak_force_N": 0.4},
            {**_row("impedance", "paper", 1e4, None), "experiment": "A", "peak_force_N": 0.3},
            {**_row("impedance", "paper", 1e5, None, stable=0.0), "experiment": "A",
             "peak_force_N": 0.1},
            {**_row("compliance", "paper", 1e5, None), "experiment": "A", "peak_force_N": 0.5}]
    best = best_choice(rows, "A")
    assert best[(1e4, None)] == "impedance (paper) 0.300 N"
    assert best[(1e5, None)] == "compliance (paper) 0.500 N"
