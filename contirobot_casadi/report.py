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


def _fmt(v: object, unit: str = "") -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.4g}{unit}"
    return f"{v}{unit}"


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
                f"first contact at {_fmt(c['first_contact_s'])} s (compliance) and "
                f"{_fmt(i['first_contact_s'])} s (impedance); peak forces "
                f"{_fmt(c['peak_force_N'])} N and {_fmt(i['peak_force_N'])} N, i.e. "
                f"{_fmt(1e3 * max(c['peak_force_N'], i['peak_force_N']) / 1e4)} mm into the wall"))
    out.append(("A: compliance acts on the environment with the lower force",
                c["peak_force_N"] < i["peak_force_N"],
                f"peak tip force {_fmt(c['peak_force_N'])} N vs {_fmt(i['peak_force_N'])} N"))
    out.append(("A: impedance shows a force spike at contact, compliance does not",
                (i["contact_spike_N"] or 0) > 5 * (c["contact_spike_N"] or 0)
                and (i["contact_spike_N"] or 0) > 0.01,
                f"rise above the force 1 s after contact: {_fmt(i['contact_spike_N'])} N "
                f"(impedance) vs {_fmt(c['contact_spike_N'])} N (compliance)"))
    out.append(("A: compliance has the smaller tracking error before 50 s",
                c["rms_path_error_phase1_m"] < i["rms_path_error_phase1_m"],
                f"RMS ‖x − x_d‖ for t < 50 s: {_fmt(1e3 * c['rms_path_error_phase1_m'])} mm "
                f"vs {_fmt(1e3 * i['rms_path_error_phase1_m'])} mm"))
    out.append(("A: impedance has the smaller tracking error after 50 s",
                i["rms_path_error_phase2_m"] < c["rms_path_error_phase2_m"],
                f"RMS ‖x − x_d‖ for t ≥ 50 s: {_fmt(1e3 * i['rms_path_error_phase2_m'])} mm "
                f"vs {_fmt(1e3 * c['rms_path_error_phase2_m'])} mm (compliance)"))
    out.append(("B: explicit impedance force control barely overshoots and settles in about "
                "1.12 s",
                f["overshoot_pct"] < 1.0 and f["settling_time_s"] is not None
                and abs(f["settling_time_s"] - 1.1244) < 0.25,
                f"overshoot {_fmt(f['overshoot_pct'])} %, 2 % settling {_fmt(f['settling_time_s'])}"
                " s (paper: 1.1244 s)"))
    out.append(("B: admittance overshoots by 5.3 % and settles in 7.23 s",
                ad["overshoot_pct"] is not None and abs(ad["overshoot_pct"] - 5.3) < 2.0
                and ad["settling_time_s"] is not None and abs(ad["settling_time_s"] - 7.2339) < 2,
                f"overshoot {_fmt(ad['overshoot_pct'])} %, 2 % settling "
                f"{_fmt(ad['settling_time_s'])} s, force at 20 s {_fmt(ad['final_force_N'])} N"))
    out.append(("B: explicit impedance force control performs better than admittance "
                "(faster, smaller overshoot)",
                (f["settling_time_s"] or np.inf) < (ad["settling_time_s"] or np.inf)
                and f["overshoot_pct"] <= (ad["overshoot_pct"] or 0) + 1.0,
                f"settling {_fmt(f['settling_time_s'])} s vs {_fmt(ad['settling_time_s'])} s"))
    return out


METRIC_ROWS = [("peak_force_N", "peak force [N]"), ("final_force_N", "final force [N]"),
               ("overshoot_pct", "overshoot [%]"), ("settling_time_s", "2 % settling time [s]"),
               ("ss_force_error_N", "steady-state force error [N]"),
               ("ss_position_error_m", "steady-state position error [m]"),
               ("rms_path_error_m", "RMS path error [m]"),
               ("rms_path_error_phase1_m", "RMS path error, t < 50 s [m]"),
               ("rms_path_error_phase2_m", "RMS path error, t >= 50 s [m]"),
               ("first_contact_s", "first contact [s]"), ("contact_spike_N", "contact spike [N]")]


def metrics_markdown(metrics: dict, meta: dict) -> str:
    """``metrics.md``: per experiment a table of our metrics beside the paper's figures."""
    lines = ["# The paper's comparison, reproduced", "",
             "Generated by `contirobot paper`; every number below comes from this run.",
             "Robot: the project's default two-section robot (the paper gives no physical "
             "parameters, so ours are documented in docs/MODEL.md). Force metrics follow the tip's x "
             "component (`x_2`).", ""]
    for name, runs in PAPER_RUNS.items():
        exp = experiment(name)
        lines += [f"## Experiment {name}: {exp.description}", "",
                  "| metric | " + " | ".join(runs) + " | paper |",
                  "|---|" + "---|" * (len(runs) + 1)]
        for key, label in METRIC_ROWS:
            if not any(key in metrics[name][r] for r in runs):
                continue
            paper = " / ".join(_fmt(exp.paper.get(r, {}).get(key)) for r in runs) \
                if any(key in exp.paper.get(r, {}) for r in runs) else ""
            lines.append(f"| {label} | " + " | ".join(_fmt(metrics[name][r].get(key))
                                                       for r in runs) + f" | {paper} |")
        for r in runs:
            m = meta[name][r]
            lines.append("")
            lines.append(f"- {r}: {m['method']}, dt = {m['dt']:g} s, {m['steps']} steps, "
                         f"{m['wall_time_s']:.2f} s wall time (compiled: {m['compiled']})")
        lines.append("")
    lines += ["## The paper's findings", "",
              "| finding | reproduced | our numbers |", "|---|---|---|"]
    for claim, ok, nums in findings(metrics):
        lines.append(f"| {claim} | {'yes' if ok else '**no**'} | {nums} |")
    lines += ["", "Where a finding is not reproduced, the numbers say by how much. The "
              "admittance gains are our reading of the paper's text (docs/MODEL.md); with an inner "
              "compliance loop of K_p = 1 N/m the force loop's time constant is about "
              "(1 + k_ap K_p)/(k_ai K_p) ~ 9.5 s, so it cannot settle in 7 s, whatever the "
              "integrator.", ""]
    return "\n".join(lines)


def run_paper(out_dir: str | Path, progress: bool = True, log: Callable[[str], None] = print,
              **overrides: object) -> dict:
    """Run all four controllers in both experiments and write the report to ``out_dir``.

    Writes ``metrics.json``, ``metrics.md``, ``fig_A_position.png``,
    ``fig_A_force.png``, ``fig_B_position.png``, ``fig_B_force.png``,
    ``fig_robot_3d.png``, ``overview.png`` and one ``<exp>_<controller>.npz``
    per run.  Returns the metrics.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .plotting import plot_comparison

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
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
            res.save_npz(out / f"{name}_{ctrl}.npz")
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    (out / "metrics.md").write_text(metrics_markdown(metrics, meta))
    for name in PAPER_RUNS:
        exp = experiment(name)
        for what in ("position", "force"):
            fig = plot_comparison(results[name], exp, what)
            fig.savefig(out / f"fig_{name}_{what}.png", dpi=110)
            plt.close(fig)
    fig = _robot_figure(results)
    fig.savefig(out / "fig_robot_3d.png", dpi=110)
    plt.close(fig)
    fig = overview_figure(results)
    fig.savefig(out / "overview.png", dpi=100)
    plt.close(fig)
    log(f"wrote {out}/metrics.json, metrics.md and figures in {time.perf_counter() - t0:.1f} s")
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
    fig.axes[0].set_title("Experiment A, compliance: robot and the walls of t < 50 s\n"
                          "(x planes: section 1 end and tip)", fontsize=10)
    return fig


def overview_figure(results: dict):  # noqa: ANN001
    """Two panels for the README: the tip force in experiments A and B."""
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.4))
    for ctrl, res in results["A"].items():
        a.plot(res.t, res.f_ext[:, 3], label=ctrl)
    a.set_title("A: compliant behaviour (walls move at 50 s)", fontsize=10)
    for ctrl, res in results["B"].items():
        b.plot(res.t, res.f_ext[:, 3], label=ctrl.replace("_", " "))
    b.axhline(0.5, ls="--", color="gray", label="desired 0.5 N")
    b.set_title("B: force tracking", fontsize=10)
    for ax in (a, b):
        ax.set_xlabel("time [s]")
        ax.set_ylabel("tip contact force [N]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
