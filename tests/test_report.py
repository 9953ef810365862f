"""The report: findings are evaluated from the numbers, and the markdown is well-formed."""
import copy

from contirobot_casadi.report import findings, metrics_markdown

BASE = {
    "A": {"compliance": {"first_contact_s": 28.0, "peak_force_N": 0.36, "contact_spike_N": 0.0,
                         "rms_path_error_phase1_m": 0.006, "rms_path_error_phase2_m": 0.0035},
          "impedance": {"first_contact_s": 28.5, "peak_force_N": 0.45, "contact_spike_N": 0.07,
                        "rms_path_error_phase1_m": 0.0064, "rms_path_error_phase2_m": 0.0039}},
    "B": {"impedance_force": {"overshoot_pct": 0.25, "settling_time_s": 1.13,
                              "final_force_N": 0.5007, "ss_force_error_N": -7e-4},
          "admittance": {"overshoot_pct": 0.0, "settling_time_s": None, "final_force_N": 0.47,
                         "ss_force_error_N": 0.03}},
}


def test_findings_follow_the_numbers():
    v = findings(BASE)
    assert [ok for _, ok, _ in v] == [True, True, True, True, False, True, False, True]
    flipped = copy.deepcopy(BASE)
    flipped["A"]["compliance"]["peak_force_N"] = 0.5  # compliance now presses harder
    flipped["B"]["admittance"].update(overshoot_pct=5.0, settling_time_s=7.5)
    w = findings(flipped)
    assert w[1][1] is False  # "compliance has the lower force" no longer holds
    assert w[6][1] is True  # admittance now matches the paper's 5.3 % / 7.23 s


def test_markdown_tables_are_well_formed():
    full = copy.deepcopy(BASE)
    for runs in full.values():
        for m in runs.values():
            m.setdefault("peak_force_N", 0.4)
    meta = {e: {c: {"method": "sdirk3", "dt": 1e-3, "steps": 10, "wall_time_s": 0.1,
                    "compiled": True} for c in runs} for e, runs in full.items()}
    md = metrics_markdown(full, meta)
    for line in md.splitlines():
        if line.startswith("|"):
            cells = line.strip().strip("|").split("|")
            assert len(cells) in (3, 4), line  # no stray pipes inside a cell
    assert "**no**" in md and "1.1244" in md
