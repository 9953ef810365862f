"""The paper reproduced: run both experiments, write metrics, a comparison table and figures.

``contirobot paper --out DIR`` calls :func:`run_paper`.  The findings in
``metrics.md`` are evaluated from the numbers of this run, not written by hand.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable

import numpy as np

from .experiments import PAPER_RUNS, experiment, run_experiment
from .simulation import SimResult


def _fmt(v: object, unit: str = "", none: str = "–") -> str:
    """``v`` to 4 significant digits with ``unit``; ``none`` (no unit) for an undefined metric."""
    if v is None:
        return none
    if isinstance(v, float):
        return f"{v:.4g}{unit}"
    return f"{v}{unit}"


#: Settling time of a run that ends outside the 2 % band.
_UNSETTLED = "not settled"


def findings(metrics: dict) -> list[tuple[str, bool, str]]:
    """The paper's qualitative findings, each ``(claim, reproduced, our numbers)``."""
    a, b = metrics["A"], metrics["B"]
    c, i = a["compliance"], a["impedance"]
    f, ad = b["impedance_force"], b["admittance"]
    out = []
    pre_c = c["first_contact_s"] is not None and i["first_contact_s"] is not None
    out.append(("A: both controllers follow the path until contact, then comply with the walls "
                "(finite force, no penetration beyond a millimetre)",
                pre_c and max(c["peak_force_N"], i["peak_force_N"]) < 1e4 * 1e-3,
                f"first contact at {_fmt(c['first_contact_s'], ' s', 'none')} (compliance) and "
                f"{_fmt(i['first_contact_s'], ' s', 'none')} (impedance); peak forces "
                f"{_fmt(c['peak_force_N'])} N and {_fmt(i['peak_force_N'])} N, i.e. "
                f"{_fmt(1e3 * max(c['peak_force_N'], i['peak_force_N']) / 1e4)} mm into the wall"))
    out.append(("A: compliance acts on the environment with the lower force",
                c["peak_force_N"] < i["peak_force_N"],
                f"peak tip force {_fmt(c['peak_force_N'])} N (compliance) vs "
                f"{_fmt(i['peak_force_N'])} N (impedance)"))
    out.append(("A: impedance shows a force spike at contact, compliance does not",
                (i["contact_spike_N"] or 0) > 5 * (c["contact_spike_N"] or 0)
                and (i["contact_spike_N"] or 0) > 0.01,
                f"rise above the force 1 s after contact: "
                f"{_fmt(i['contact_spike_N'], ' N', 'no contact')} (impedance) vs "
                f"{_fmt(c['contact_spike_N'], ' N', 'no contact')} (compliance)"))
    out.append(("A: compliance has the smaller tracking error before 50 s",
                c["rms_path_error_phase1_m"] < i["rms_path_error_phase1_m"],
                f"RMS ‖x − x_d‖ for t < 50 s: {_fmt(1e3 * c['rms_path_error_phase1_m'])} mm "
                f"(compliance) vs {_fmt(1e3 * i['rms_path_error_phase1_m'])} mm (impedance)"))
    out.append(("A: impedance has the smaller tracking error after 50 s",
                i["rms_path_error_phase2_m"] < c["rms_path_error_phase2_m"],
                f"RMS ‖x − x_d‖ for t ≥ 50 s: {_fmt(1e3 * i['rms_path_error_phase2_m'])} mm "
                "(impedance) "
                f"vs {_fmt(1e3 * c['rms_path_error_phase2_m'])} mm (compliance)"))
    out.append(("B: explicit impedance force control barely overshoots and settles in about "
                "1.12 s",
                f["overshoot_pct"] < 1.0 and f["settling_time_s"] is not None
                and abs(f["settling_time_s"] - 1.1244) < 0.25,
                f"overshoot {_fmt(f['overshoot_pct'], ' %')}, 2 % settling "
                f"{_fmt(f['settling_time_s'], ' s', _UNSETTLED)} (paper: 1.1244 s)"))
    out.append(("B: admittance overshoots by 5.3 % and settles in 7.23 s",
                ad["overshoot_pct"] is not None and abs(ad["overshoot_pct"] - 5.3) < 2.0
                and ad["settling_time_s"] is not None and abs(ad["settling_time_s"] - 7.2339) < 2,
                f"overshoot {_fmt(ad['overshoot_pct'], ' %')}, 2 % settling "
                f"{_fmt(ad['settling_time_s'], ' s', _UNSETTLED + ' in 20 s')}, force at 20 s "
                f"{_fmt(ad['final_force_N'], ' N')}"))
    out.append(("B: explicit impedance force control performs better than admittance "
                "(faster, smaller overshoot)",
                (f["settling_time_s"] or np.inf) < (ad["settling_time_s"] or np.inf)
                and f["overshoot_pct"] <= (ad["overshoot_pct"] or 0) + 1.0,
                f"settling {_fmt(f['settling_time_s'], ' s', _UNSETTLED)} (impedance_force) vs "
                f"{_fmt(ad['settling_time_s'], ' s', _UNSETTLED + ' in 20 s')} (admittance); "
                f"overshoot {_fmt(f['overshoot_pct'], ' %')} vs {_fmt(ad['overshoot_pct'], ' %')}"))
    return out


METRIC_ROWS = [("peak_force_N", "peak force [N]"), ("final_force_N", "final force [N]"),
               ("overshoot_pct", "overshoot [%]"), ("settling_time_s", "2 % settling time [s]"),
               ("ss_force_error_N", "steady-state force error [N]"),
               ("ss_position_error_m", "steady-state position error [m]"),
               ("rms_path_error_m", "RMS path error [m]"),
               ("rms_path_error_phase1_m", "RMS path error, t < 50 s [m]"),
               ("rms_path_error_phase2_m", "RMS path error, t >= 50 s [m]"),
               ("first_contact_s", "first contact [s]"), ("contact_spike_N", "contact spike [N]")]

#: What the paper states about each metric, per experiment and controller, in its
#: own words or numbers (Section VII, A and B).  A metric it says nothing about
#: has no entry; the table then says "not stated".
PAPER_STATEMENTS: dict[str, dict[str, dict[str, str]]] = {
    "A": {
        "peak_force_N": {"compliance": "lower (“acts on the environment with lower force”)",
                         "impedance": "higher"},
        "contact_spike_N": {"compliance": "none (“no sudden spike”)",
                            "impedance": "a sudden spike"},
        "ss_position_error_m": {"compliance": "small until contact",
                                "impedance": "small until contact"},
        "rms_path_error_phase1_m": {"compliance": "smaller (“less steady state error at first”)",
                                    "impedance": "larger"},
        "rms_path_error_phase2_m": {"compliance": "larger",
                                    "impedance": "smaller (“less error in the second part”)"},
        "first_contact_s": {"compliance": "tracks the path until it hits the wall",
                            "impedance": "tracks the path until it hits the wall"},
    },
    "B": {
        "peak_force_N": {"admittance": "“a sudden force rise”"},
        "overshoot_pct": {"impedance_force": "“very small”", "admittance": "5.3"},
        "settling_time_s": {"impedance_force": "1.1244", "admittance": "7.2339"},
    },
}

#: The figures ``contirobot paper`` writes and what each shows (the paper's figure, if any).
FIGURES = [("fig_A_position.png", "experiment A, x of both section ends", "Fig. 3"),
           ("fig_A_force.png", "experiment A, wall force on both section ends", "Fig. 4"),
           ("fig_B_position.png", "experiment B, x of the tip", "Fig. 5"),
           ("fig_B_force.png", "experiment B, tip force, with a zoom on F_d", "Fig. 6"),
           ("fig_robot_3d.png", "experiment A, the robot and its walls in 3-D", "none"),
           ("overview.png", "tip force in A and B side by side (the README's figure)", "none")]


def metrics_markdown(metrics: dict, meta: dict) -> str:
    """``metrics.md``: per experiment our metrics beside what the paper states, per controller."""
    lines = ["# The paper's comparison, reproduced", "",
             "Generated by `contirobot paper`; every number in the \"ours\" columns comes from "
             "this run, the \"paper\" columns quote Mira et al., Section VII (\"not stated\": the "
             "paper says nothing about that metric).",
             "Robot: the project's default two-section robot (the paper gives no physical "
             "parameters, so ours are documented in docs/MODEL.md). Force metrics follow the "
             "tip's x component (`x_2`); \"–\" marks a metric that does not apply (no desired "
             "force in A) or an event that did not happen (never settled).", ""]
    for name, runs in PAPER_RUNS.items():
        exp = experiment(name)
        said = PAPER_STATEMENTS.get(name, {})
        lines += [f"## Experiment {name}: {exp.description}", "",
                  "| metric | " + " | ".join(f"{r} (ours)" for r in runs) + " | "
                  + " | ".join(f"{r} (paper)" for r in runs) + " |",
                  "|---|" + "---|" * (2 * len(runs))]
        for key, label in METRIC_ROWS:
            if not any(key in metrics[name][r] for r in runs):
                continue
            ours = [_fmt(metrics[name][r].get(key),
                         none=_UNSETTLED if key == "settling_time_s" and
                         exp.force_target is not None else "–") for r in runs]
            paper = [said.get(key, {}).get(r, "not stated") for r in runs]
            lines.append(f"| {label} | " + " | ".join(ours + paper) + " |")
        lines.append("")
        for r in runs:
            m = meta[name][r]
            lines.append(f"- {r}: {m['method']}, dt = {m['dt']:g} s, {m['steps']} steps, "
                         f"{m['wall_time_s']:.2f} s wall time (compiled: {m['compiled']})")
        lines.append("")
    lines += ["## Figures", "", "| file | shows | reproduces |", "|---|---|---|"]
    lines += [f"| `{f}` | {what} | {'paper ' + fig if fig != 'none' else '(not in the paper)'} |"
              for f, what, fig in FIGURES]
    lines += ["", "## The paper's findings", "",
              "| finding | reproduced | our numbers |", "|---|---|---|"]
    for claim, ok, nums in findings(metrics):
        lines.append(f"| {claim} | {'yes' if ok else '**no**'} | {nums} |")
    lines += ["", "Where a finding is not reproduced, the numbers say by how much. The "
              "admittance gains are our reading of the paper's text (docs/MODEL.md); with an inner "
              "compliance loop of K_p = 1 N/m the force loop's time constant is about "
              "(1 + k_ap K_p)/(k_ai K_p) ~ 9.5 s, so it cannot settle in 7 s, whatever the "
              "integrator.", ""]
    return "\n".join(lines)


def paper_figures(results: dict) -> dict:
    """The figures of :data:`FIGURES` from the runs ``results[exp][controller]``: name -> Figure."""
    from .plotting import plot_comparison

    figs = {}
    for name in PAPER_RUNS:
        exp = experiment(name)
        for what in ("position", "force"):
            figs[f"fig_{name}_{what}.png"] = plot_comparison(results[name], exp, what)
    figs["fig_robot_3d.png"] = _robot_figure(results)
    figs["overview.png"] = overview_figure(results)
    return figs


def run_paper(out_dir: str | Path, progress: bool = True, log: Callable[[str], None] = print,
              **overrides: object) -> dict:
    """Run all four controllers in both experiments and write the report to ``out_dir``.

    Writes one ``<exp>_<controller>.npz`` per run, ``metrics.json``,
    ``metrics.md``, the figures of :data:`FIGURES` and, last,
    ``manifest.json`` listing them all (a folder without it holds an unfinished
    run: the previous manifest is removed first).  Every file is written
    atomically.  Returns the metrics.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .results import OutputFolder

    folder = OutputFolder(out_dir)
    out = folder.folder
    metrics: dict = {}
    meta: dict = {}
    results: dict[str, dict[str, SimResult]] = {}
    t0 = time.perf_counter()
    for name, runs in PAPER_RUNS.items():
        results[name], metrics[name], meta[name] = {}, {}, {}
        for ctrl in runs:
            res = run_experiment(name, ctrl, progress=f"{name} {ctrl:<16}" if progress else False,
                                 **overrides)
            results[name][ctrl] = res
            metrics[name][ctrl] = res.metrics
            meta[name][ctrl] = res.meta
            with folder.path(f"{name}_{ctrl}.npz") as p:
                res.save_npz(p)
    folder.write_text("metrics.json", json.dumps(metrics, indent=2))
    folder.write_text("metrics.md", metrics_markdown(metrics, meta))
    for fname, fig in paper_figures(results).items():
        with folder.path(fname) as p:
            fig.savefig(p, dpi=100 if fname == "overview.png" else 110)
        plt.close(fig)
    folder.finish("complete", command="contirobot paper")
    log(f"wrote {out}/metrics.json, metrics.md, figures and manifest.json in "
        f"{time.perf_counter() - t0:.1f} s")
    return metrics


def _robot_figure(results: dict):  # noqa: ANN001
    from .experiments import default_model
    from .plotting import plot_robot

    exp = experiment("A")
    res = results["A"]["compliance"]
    times = [0.0, 25.0, 45.0]
    idx = [int(np.searchsorted(res.t, t)) for t in times]
    fig = plot_robot(default_model(), [res.q[i] for i in idx],
                     walls=[(w, 40.0) for w in exp.walls],
                     labels=[f"compliance, t = {res.t[i]:.0f} s" for i in idx])
    fig.axes[0].set_title("Experiment A, compliance: the robot and the walls of t < 50 s\n"
                          "(planes x = const. on x_1, the section 1 end, and x_2, the tip)",
                          fontsize=10)
    return fig


def overview_figure(results: dict):  # noqa: ANN001
    """Two panels for the README: the tip force in experiments A and B."""
    import matplotlib.pyplot as plt

    from .plotting import controller_style

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.4))
    for ctrl, res in results["A"].items():
        a.plot(res.t, res.f_ext[:, 3], **controller_style(ctrl))
    a.set_title("A: compliant behaviour (walls move at 50 s)", fontsize=10)
    for ctrl, res in results["B"].items():
        b.plot(res.t, res.f_ext[:, 3], **controller_style(ctrl))
    b.axhline(0.5, ls="--", color="gray", label="desired 0.5 N")
    b.set_title("B: force tracking", fontsize=10)
    for ax in (a, b):
        ax.set_xlabel("time [s]")
        ax.set_ylabel("force on x_2 (tip) [N]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
