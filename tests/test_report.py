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


def _markdown(metrics):
    full = copy.deepcopy(metrics)
    for runs in full.values():
        for m in runs.values():
            m.setdefault("peak_force_N", 0.4)
    meta = {e: {c: {"method": "sdirk3", "dt": 1e-3, "steps": 10, "wall_time_s": 0.1,
                    "compiled": True} for c in runs} for e, runs in full.items()}
    return metrics_markdown(full, meta)


def _tables(md):
    """Each markdown table as a list of rows of stripped cells (header first)."""
    tables, cur = [], None
    for line in md.splitlines():
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if set("".join(cells)) <= set("-"):
                continue
            if cur is None:
                cur = []
                tables.append(cur)
            cur.append(cells)
        else:
            cur = None
    return tables


def test_markdown_tables_are_well_formed():
    md = _markdown(BASE)
    for table in _tables(md):
        assert all(len(row) == len(table[0]) for row in table), table[0]  # no stray pipes
    assert "**no**" in md and "1.1244" in md
    assert "– s" not in md and "- s" not in md  # an undefined time is said in words


def test_paper_column_quotes_the_paper_per_controller():
    """The paper's statements (Section VII) land in the column of the controller they are about."""
    tables = _tables(_markdown(BASE))
    a, b = tables[0], tables[1]

    def cell(table, metric_prefix, column):
        row = next(r for r in table if r[0].startswith(metric_prefix))
        return row[table[0].index(column)]

    assert cell(b, "overshoot", "admittance (paper)") == "5.3"
    assert cell(b, "2 % settling", "admittance (paper)") == "7.2339"
    assert cell(b, "2 % settling", "impedance_force (paper)") == "1.1244"
    assert "very small" in cell(b, "overshoot", "impedance_force (paper)")
    assert cell(b, "2 % settling", "admittance (ours)") == "not settled"  # BASE: None
    assert "lower" in cell(a, "peak force", "compliance (paper)")
    assert "spike" in cell(a, "contact spike", "impedance (paper)")
    assert "smaller" in cell(a, "RMS path error, t < 50", "compliance (paper)")
    assert "smaller" in cell(a, "RMS path error, t >= 50", "impedance (paper)")
    assert cell(b, "final force", "impedance_force (paper)") == "not stated"


def test_figures_are_named_with_the_paper_figure_they_reproduce():
    figs = {r[0].strip("`"): r[2] for r in _tables(_markdown(BASE))[2][1:]}
    assert figs["fig_A_position.png"] == "paper Fig. 3" and figs["fig_A_force.png"] == "paper Fig. 4"
    assert figs["fig_B_position.png"] == "paper Fig. 5" and figs["fig_B_force.png"] == "paper Fig. 6"
    assert {"fig_robot_3d.png", "overview.png"} <= set(figs)
