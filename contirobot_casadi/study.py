"""The force-control map: the four controllers across environments, control rates and gains.

``contirobot study environments --out DIR`` (:func:`run_environments`) runs

* on experiment B's task (press the tip on a wall with 0.5 N, 20 s): compliance,
  impedance, explicit impedance force control and admittance;
* on experiment A's compliant task (a path into two walls that move at 50 s,
  100 s): compliance and impedance;

across wall stiffness 1e2 ... 1e6 N/m (five decades) x control rate (continuous,
5 kHz, 1 kHz, 500 Hz) x two gain sets:

``paper``
    The paper's gains (experiments.py).
``tuned``
    Admittance ``k_ai = 2``, ``k_ap = 0.5`` and explicit impedance force
    ``Dd = 10``, ``Md = 0.02``: the fastest settling with a few per cent of
    overshoot at most in small sweeps of B on the nominal wall (:data:`TUNED`);
    compliance and impedance on B get the set-point
    stiffness with which they come to rest pressing with 0.5 N on the nominal
    1e4 N/m wall (:func:`set_point_stiffness`, a static equilibrium solved by
    Newton's method); with the paper's gains they press with another force.
    A's task has no force target, so
    compliance and impedance run there with the paper's gains only.

Sampled-data runs step the plant with ``dt = 1e-4 s`` (``1/rate`` must be a
multiple of ``dt``); continuous ones use the experiment's own step (A: 5 ms, B:
0.5 ms), which was validated at the paper's 1e4 N/m wall, not at 1e6 N/m: there
a continuous run's contact force may be under-resolved (compliance on A shows a
45 N peak at 1e6 N/m that no sampled run reproduces; not investigated further).

Outputs in ``DIR``: ``results.csv`` (one row per run, resumable, as for
:mod:`contirobot_casadi.sweep`), ``study.md`` (how to read it, the best-choice
tables) and one figure per metric, ``fig_<metric>.png``: the controllers side by
side, a heat map of wall stiffness x control rate per gain set.

Run time: the full study is 200 runs (160 of B, 40 of A), most of the cost in the
sampled-data runs of A (100 s at dt = 1e-4 s: a million plant steps each) and of B
(200 000 each).  Measured with 2 local workers on a shared 2-core machine (load
average 6-9 from other work): 34 min of wall time (10.7 min, interrupted with
Ctrl-C, then 23.5 min resumed; the batches in flight at the interrupt were lost),
with every loop already in the compile cache.  A free machine should need well
under half of that; a cluster divides it by its worker count.  ``--quick``
(B only: stiffness 1e3 and 1e5 N/m, continuous and 1 kHz, 3 s runs, 32 runs) took
about two minutes on the same busy machine once its eight loops were compiled (a
first compile is 10-40 s per loop).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .experiments import default_model, experiment
from .sweep import Job, SweepTable, execute, interrupted, make_jobs

#: Wall stiffnesses [N/m] and control rates [Hz] (None: continuous) of the full study.
STIFFNESS = (1e2, 1e3, 1e4, 1e5, 1e6)
RATES = (None, 5000.0, 1000.0, 500.0)
#: The quick study's grid and run length (B only).
QUICK_STIFFNESS = (1e3, 1e5)
QUICK_RATES = (None, 1000.0)
QUICK_DURATION = 3.0
#: Plant step of the sampled-data runs [s]: 1/rate is a multiple of it for every rate.
SAMPLED_DT = 1e-4
#: The controllers on each task.
TASKS = {"B": ("compliance", "impedance", "impedance_force", "admittance"),
         "A": ("compliance", "impedance")}
#: Tuned gains of the force controllers on B, from two sweeps at k_e = 1e4 N/m, 20 s:
#: ``contirobot sweep -e B -c admittance -p k_ai=0.2,0.5,1,2,4 -p k_ap=0.5,0.9,1.5``
#: (k_ai = 2, k_ap = 0.5: settled in 0.5 s, 2.5 % overshoot; the paper's k_ai = 0.2
#: has not settled at 20 s) and ``-c impedance_force -p Dd=5,10,20,50 -p Md=0.1,0.02``
#: (Dd = 10, Md = 0.02: 0.24 s, 0.15 %; the paper's Dd = 50, Md = 0.1: about 1.1 s).
TUNED = {"admittance": {"k_ai": 2.0, "k_ap": 0.5}, "impedance_force": {"Dd": 10.0, "Md": 0.02}}
#: A run is stable when it did not diverge and its force oscillates by less than this
#: fraction of the target over the last 10 % of the run (``tail_force_osc_N``: the
#: force's range there less its net change, so a slow monotone approach is stable).
STABLE_RIPPLE = 0.05
#: The metrics with a figure each: (column, label, smaller is better).
METRICS = {"B": (("stable", "stable (1) / unstable (0)"),
                 ("abs_ss_force_error_N", "|steady-state force error| [N]"),
                 ("overshoot_pct", "overshoot [%]"),
                 ("settling_time_s", "settling time (2 %) [s]"),
                 ("peak_force_N", "peak force [N]")),
           "A": (("stable", "stable (1) / unstable (0)"),
                 ("peak_force_N", "peak force [N]"),
                 ("contact_spike_N", "contact spike [N]"),
                 ("rms_path_error_m", "RMS path error [m]"))}


def set_point_stiffness(force: float = 0.5, k_e: float = 1e4) -> float:
    """Task stiffness ``K`` [N/m] with which a set-point controller presses with ``force``.

    Compliance and impedance control both come to rest where
    ``J(q)^T (K (x_d - X(q)) - F_e) = 0`` with ``F_e = force`` along the contact
    axis and ``X_c(q) = x_e + force / k_e`` (the wall's spring): five equations in
    ``q`` and ``K``, solved by Newton's method from B's reference pose.
    """
    import casadi as ca

    exp = experiment("B")
    m, c = default_model(), exp.force_component
    x_d = ca.DM(m.fk(exp.reference.q_start))
    x_e = exp.walls[0].positions[0]
    w = ca.MX.sym("w", m.nq + 1)
    q, K = w[:m.nq], w[m.nq]
    p = ca.DM(m.p)
    x = m.functions["fk"](q, p)
    f_e = ca.DM.zeros(m.nx)
    f_e[c] = force
    res = ca.vertcat(ca.mtimes(m.functions["jacobian"](q, p).T, K * (x_d - x) - f_e),
                     x[c] - x_e - force / k_e)
    solve = ca.rootfinder("set_point", "newton", ca.Function("g", [w], [res]))
    # from just off the reference pose (phi = 0 exactly is a removable singularity of J)
    sol = np.array(solve(ca.vertcat(*(np.array(exp.reference.q_start) + 1e-3), 40.0))).ravel()
    if not np.all(np.isfinite(sol)) or sol[-1] <= 0:
        raise ValueError(f"no set-point stiffness presses with {force} N on a {k_e} N/m wall")
    return float(sol[-1])


def gain_sets(task: str, controller: str) -> dict[str, dict]:
    """``{"paper": {}, "tuned": {...}}`` overrides of ``controller`` on ``task``."""
    if task == "A":
        return {"paper": {}}
    tuned = dict(TUNED.get(controller, {}))
    if controller == "compliance":
        tuned["Kp"] = round(set_point_stiffness(), 3)
    elif controller == "impedance":
        tuned["Kd"] = round(set_point_stiffness(), 3)
    return {"paper": {}, "tuned": tuned}


def study_jobs(quick: bool = False) -> tuple[list[Job], dict[str, str]]:
    """The runs of the study and the gain-set label of each (by key)."""
    stiff = QUICK_STIFFNESS if quick else STIFFNESS
    rates = QUICK_RATES if quick else RATES
    tasks = {"B": TASKS["B"]} if quick else TASKS
    jobs, labels = [], {}
    for task, ctrls in tasks.items():
        fixed = {"duration": QUICK_DURATION} if quick else {}
        for ctrl in ctrls:
            for label, gains in gain_sets(task, ctrl).items():
                points = [{**gains, "wall.stiffness": k, "control_rate": r,
                           **({"dt": SAMPLED_DT} if r is not None else {})}
                          for k in stiff for r in rates]
                new = make_jobs(task, ctrl, points, fixed)
                jobs += new
                labels.update({j.key: label for j in new})
    return jobs, labels


def _derived(table: SweepTable, labels: Mapping[str, str]) -> list[dict]:
    """Rows with the gain set, ``stable`` and ``abs_ss_force_error_N`` added."""
    rows = []
    for r in table:
        r = dict(r)
        r["gains"] = labels[r["key"]]
        target = experiment(r["experiment"]).force_target if r["experiment"] == "B" else None
        ripple = r.get("tail_force_osc_N")
        if r["status"] != "ok":
            r["stable"] = 0.0 if r["status"] == "diverged" else None
        else:
            scale = target if target else max(abs(r.get("peak_force_N") or 0.0), 1e-3)
            r["stable"] = float(ripple is not None and ripple <= STABLE_RIPPLE * scale)
        e = r.get("ss_force_error_N")
        r["abs_ss_force_error_N"] = None if e is None or r["status"] != "ok" else abs(e)
        rows.append(r)
    return rows


def best_choice(rows: list[dict], task: str = "B") -> dict[tuple, str]:
    """Per (wall stiffness, control rate): the best controller (and gain set) on ``task``.

    B: among stable runs that settle, the shortest settling time; if none
    settles, the smallest |steady-state force error|.  A (no force target): among
    stable runs, the smallest peak force (the gentlest contact).  "none stable"
    when no run is stable.
    """
    cells: dict[tuple, list] = {}
    for r in rows:
        if r["experiment"] == task:
            cells.setdefault((r["wall.stiffness"], r["control_rate"]), []).append(r)
    out = {}
    for cell, rs in cells.items():
        stable = [r for r in rs if r.get("stable") == 1.0]
        if task == "A":
            if stable:
                b = min(stable, key=lambda r: r["peak_force_N"])
                out[cell] = f"{b['controller']} ({b['gains']}) {b['peak_force_N']:.3f} N"
            else:
                out[cell] = "none stable"
            continue
        settled = [r for r in stable if r.get("settling_time_s") is not None]
        if settled:
            b = min(settled, key=lambda r: r["settling_time_s"])
            out[cell] = f"{b['controller']} ({b['gains']}) {b['settling_time_s']:.2f} s"
        elif stable:
            b = min(stable, key=lambda r: r.get("abs_ss_force_error_N") or np.inf)
            err = b.get("abs_ss_force_error_N")
            out[cell] = f"{b['controller']} ({b['gains']}) unsettled" + (
                "" if err is None else f", error {err:.3f} N")
        else:
            out[cell] = "none stable"
    return out


def _rate_label(r: float | None) -> str:
    return "continuous" if r is None else f"{r / 1000:g} kHz" if r >= 1000 else f"{r:g} Hz"


def plot_metric(rows: list[dict], task: str, metric: str, label: str, path: Path) -> Path:
    """The controllers of ``task`` side by side: stiffness x rate maps, a row per gain set."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rs = [r for r in rows if r["experiment"] == task]
    ctrls = [c for c in TASKS[task] if any(r["controller"] == c for r in rs)]
    sets = list(dict.fromkeys(r["gains"] for r in rs))
    ks = sorted({r["wall.stiffness"] for r in rs})
    rates = sorted({r["control_rate"] for r in rs}, key=lambda v: -np.inf if v is None else -v)
    vals = [r.get(metric) for r in rs if isinstance(r.get(metric), (int, float))]
    vmin, vmax = (min(vals), max(vals)) if vals else (0.0, 1.0)
    if vmax == vmin:
        vmax = vmin + 1.0
    fig, axes = plt.subplots(len(sets), len(ctrls), figsize=(3.1 * len(ctrls) + 1.2,
                                                             2.5 * len(sets) + 0.6),
                             squeeze=False, sharex=True, sharey=True)
    im = None
    for i, s in enumerate(sets):
        for j, c in enumerate(ctrls):
            ax = axes[i, j]
            grid = np.full((len(rates), len(ks)), np.nan)
            status = {}
            for r in rs:
                if r["controller"] == c and r["gains"] == s:
                    a, b = rates.index(r["control_rate"]), ks.index(r["wall.stiffness"])
                    v = r.get(metric)
                    if isinstance(v, (int, float)):
                        grid[a, b] = v
                    status[a, b] = r["status"]
            ax.set_facecolor("0.85")
            im = ax.imshow(grid, origin="upper", aspect="auto", cmap="viridis", vmin=vmin,
                           vmax=vmax)
            for (a, b), st in status.items():
                txt = (f"{grid[a, b]:.3g}" if np.isfinite(grid[a, b]) else
                       "div" if st == "diverged" else "err" if st == "error" else "-")
                light = np.isfinite(grid[a, b]) and (grid[a, b] - vmin) / (vmax - vmin) > 0.6
                ax.text(b, a, txt, ha="center", va="center", fontsize=6.5,
                        color="C3" if not np.isfinite(grid[a, b]) else "k" if light else "w")
            ax.set_xticks(range(len(ks)), [f"{k:.0e}" for k in ks], fontsize=7, rotation=45)
            ax.set_yticks(range(len(rates)), [_rate_label(v) for v in rates], fontsize=7)
            ax.set_title(f"{c}\n{s} gains", fontsize=8)
            if i == len(sets) - 1:
                ax.set_xlabel("wall stiffness [N/m]", fontsize=8)
    fig.suptitle(f"Experiment {task}'s task: {label}  (div: diverged, -: undefined)",
                 fontsize=9)
    fig.tight_layout(rect=(0, 0, 0.92, 1))
    cax = fig.add_axes((0.93, 0.15, 0.015, 0.7))
    fig.colorbar(im, cax=cax)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_environments(out: str | Path, *, quick: bool = False, client: Any = None,
                     scheduler: str | None = None, workers: int = 2, progress: bool = True,
                     timeout: float | None = None) -> list[dict]:
    """Run the force-control map into ``out`` and write ``study.md`` and the figures.

    Returns the rows (:class:`~contirobot_casadi.sweep.SweepTable` rows with
    ``gains``, ``stable`` and ``abs_ss_force_error_N`` added).
    """
    out = Path(out)
    jobs, labels = study_jobs(quick)
    table = execute(jobs, ["wall.stiffness", "control_rate", "dt"], out=out,
                    definition={"study": "environments", "quick": quick}, client=client,
                    scheduler=scheduler, workers=workers, progress=progress, timeout=timeout,
                    batch=2)  # runs of 0.3 s to 20 s: small tasks keep the workers even
    rows = _derived(table, labels)
    figs = []
    for task, metrics in METRICS.items():
        if any(r["experiment"] == task for r in rows):
            for m, label in metrics:
                figs.append(plot_metric(rows, task, m, label, out / f"fig_{task}_{m}.png"))
    _write_report(out, rows, table, figs, quick)
    return rows


def _write_report(out: Path, rows: list[dict], table: SweepTable, figs: list[Path],
                  quick: bool) -> None:
    tm = table.timing
    n_div = sum(r["status"] == "diverged" for r in rows)
    n_err = sum(r["status"] == "error" for r in rows)
    lines = ["# The force-control map" + (" (quick)" if quick else ""), "",
             f"{len(rows)} runs ({n_div} diverged, {n_err} failed); this invocation ran "
             f"{tm.get('points_run', 0)} of them in {tm.get('wall_s', 0):.0f} s on "
             f"{tm.get('workers', 0)} worker(s).", "",
             "Gain sets: `paper` (the paper's), `tuned` ("
             + "; ".join(f"{c}: " + ", ".join(f"{k} = {v:g}" for k, v in
                                              gain_sets("B", c)["tuned"].items())
                         for c in TASKS["B"]) + ").  A run is *stable* when it did not "
             f"diverge and its force varies by less than {100 * STABLE_RIPPLE:g} % of the "
             "target over the last 10 % of the run (a slow monotone approach counts as "
             "stable).", ""]
    rule = {"B": "Among stable runs that settle within 2 % of 0.5 N: the shortest settling "
                 "time; where none settles, the smallest steady-state force error.",
            "A": "Among stable runs: the smallest peak force (the gentlest contact)."}
    for task in ("B", "A"):
        best = best_choice(rows, task)
        if not best:
            continue
        ks = sorted({k for k, _ in best})
        rates = sorted({r for _, r in best}, key=lambda v: -np.inf if v is None else -v)
        lines += [f"## Where each controller is the best choice (experiment {task}'s task)", "",
                  rule[task], "",
                  "| control rate | " + " | ".join(f"k_e = {k:.0e} N/m" for k in ks) + " |",
                  "|---|" + "---|" * len(ks)]
        for r in rates:
            lines.append(f"| {_rate_label(r)} | "
                         + " | ".join(best.get((k, r), "") for k in ks) + " |")
        lines.append("")
    lines += ["## Figures", ""] + [f"![{p.stem}]({p.name})" for p in figs]
    path = out / "study.md"
    tmp = path.with_name(".study.md.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)


def cmd_study(args: argparse.Namespace) -> int:
    if args.workers is not None and args.scheduler is not None:
        raise ValueError("give --workers (a local cluster) or --scheduler, not both")
    try:
        rows = run_environments(args.out, quick=args.quick, scheduler=args.scheduler,
                                workers=args.workers or 2, progress=not args.quiet)
    except KeyboardInterrupt:
        return interrupted(args.out)
    print(f"{len(rows)} runs, {sum(r['status'] == 'diverged' for r in rows)} diverged; "
          f"see {args.out / 'study.md'}")
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Add ``contirobot study environments`` to the command line."""
    p = subparsers.add_parser("study", help="run a study on Dask (environments: the "
                              "force-control map)",
                              description="Studies built on contirobot sweep.")
    sub = p.add_subparsers(dest="study", required=True)
    q = sub.add_parser("environments", help="the four controllers across wall stiffness, "
                       "control rate and two gain sets",
                       description="The force-control map: compliance, impedance, explicit "
                       "impedance force control and admittance on experiment B's task (and "
                       "compliance and impedance on A's) across wall stiffness 1e2-1e6 N/m x "
                       "control rate (continuous, 5 kHz, 1 kHz, 500 Hz) x the paper's and "
                       "tuned gains: OUT/results.csv, OUT/study.md, one figure per metric. "
                       "The full study is 200 runs (34 min measured on two busy cores); --quick "
                       "is 32 short runs.")
    q.add_argument("--out", type=Path, required=True, help="output folder (resumable)")
    q.add_argument("--quick", action="store_true", help="a small grid of short B runs")
    q.add_argument("--workers", type=int, help="local worker processes (default: 2)")
    q.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run on this existing Dask cluster instead")
    q.add_argument("--quiet", action="store_true", help="no progress on stderr")
    q.set_defaults(func=cmd_study)


__all__ = ["STIFFNESS", "RATES", "TUNED", "set_point_stiffness", "gain_sets", "study_jobs",
           "best_choice", "plot_metric", "run_environments", "add_parser"]
