#!/usr/bin/env python3
"""Run the full benchmark suite and write BENCHMARKS.md from its JSON results.

    python benchmarks/run.py            # full run, slow benchmarks included; writes BENCHMARKS.md
    python benchmarks/run.py --report   # only rewrite BENCHMARKS.md from benchmarks/results.json

Every comparison in a generated table is taken side by side in the same run; medians and
ratios are reported, never an absolute time from another run.  The hand-written parts
(measurements outside the suite, and the prose on a generated table) live in the
benchmarks/*.md files listed in HAND_SECTIONS and are copied in verbatim, each after the
generated section it follows: edit those files, not BENCHMARKS.md.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results.json"
#: Hand-written parts of BENCHMARKS.md, copied in verbatim: (generated section it follows,
#: file under benchmarks/), in the report's order.  Measurements taken outside the pytest
#: suite (callgrind, alternated scripts) and the prose that discusses a generated table; edit
#: these files, never BENCHMARKS.md, which run.py rewrites.  Every benchmarks/*.md must be
#: listed here (report() refuses otherwise, so that no hand text is dropped silently).
HAND_SECTIONS = (
    ("3", "end_to_end.md"),      # after §3's table: its second pass and target 1
    ("3b", "sampled.md"),        # after §3b's table: target 3, the subset run
    ("3b", "step_scaling.md"),   # §3c per-step cost against the number of sections
    ("3b", "paper_time.md"),     # §3d `contirobot paper` from a warm cache
    ("3b", "adaptive.md"),       # §3e adaptive ESDIRK: its sweep, levers, contact events
    ("4", "fd_cost.md"),         # forward dynamics cost after the rotary-inertia fix
    ("4", "step_cost.md"),       # where the step's time goes: fourth, third, second, first pass
    ("4", "notes.md"),           # ## Notes, last
)
#: The methods of §3's table, in its order; the ours_* rows get a ratio to cvodes_jit.
END_TO_END = ("ours_sdirk3", "ours_esdirk3_run_experiment", "ours_esdirk3_run_experiment_task",
              "ours_esdirk3", "ours_esdirk3_task", "ours_esdirk3_states", "cvodes", "cvodes_jit",
              "solve_ivp_BDF", "solve_ivp_Radau", "solve_ivp_LSODA", "python_loop_sdirk3")
#: extra_info keys shown in the settings columns, in this order.
SETTINGS = ("dt", "newton_iters", "newton_reuse", "rtol", "atol", "tol")


def run_suite() -> None:
    cmd = [sys.executable, "-m", "pytest", str(HERE), "-q", "-p", "no:cacheprovider",
           "-o", "addopts=", "--benchmark-enable", "--benchmark-min-rounds=5",
           "--benchmark-max-time=0.5", f"--benchmark-json={RESULTS}"]
    print(" ".join(cmd))
    subprocess.run(cmd, check=True, cwd=ROOT)


def _us(s: float) -> str:
    return f"{s * 1e6:.2f} µs"


def _ms(s: float) -> str:
    return f"{s * 1e3:.1f} ms"


def _ratio(r: float) -> str:
    """A ratio with two significant digits below 10 (0.44×, 1.8×), one decimal above."""
    return f"{r:.2f}×" if r < 1 else f"{r:.1f}×"


def _settings(e: dict) -> str:
    """The settings column: the keys of SETTINGS in extra_info (newton_reuse only if > 1)."""
    return ", ".join(f"{k} = {e[k]}" for k in SETTINGS
                     if k in e and not (k == "newton_reuse" and e[k] == 1))


def _missing(heading: str) -> list[str]:
    """A generated section whose results are not in this run: its heading and a line."""
    return ["", heading, "", "*Not in this run's results (`benchmarks/results.json`).*"]


def hand_sections(key: str) -> list[str]:
    """The hand-written files that follow generated section ``key``, each after a blank line."""
    out = []
    for after, name in HAND_SECTIONS:
        if after == key:
            out += ["", (HERE / name).read_text().strip()]
    return out


def check_hand_sections() -> None:
    """Every listed file exists and every benchmarks/*.md is listed (else ValueError)."""
    listed = {name for _, name in HAND_SECTIONS}
    for name in sorted(listed):
        if not (HERE / name).is_file():
            raise ValueError(f"HAND_SECTIONS: benchmarks/{name} does not exist")
    extra = sorted(p.name for p in HERE.glob("*.md") if p.name not in listed)
    if extra:
        raise ValueError(f"benchmarks/{extra[0]} is not in run.py's HAND_SECTIONS, so the "
                         "report would drop it")


def report(data: dict) -> str:
    """BENCHMARKS.md from pytest-benchmark's JSON ``data``: the generated sections, each
    followed by its hand-written files (HAND_SECTIONS)."""
    check_hand_sections()
    bench = data["benchmarks"]

    def find(**kw):
        for b in bench:
            if all(b["extra_info"].get(k) == v for k, v in kw.items()):
                return b
        return None

    mach = data.get("machine_info", {})
    lines = ["# Benchmarks", "",
             "Written by `python benchmarks/run.py` from one run of the suite "
             f"(`benchmarks/`, pytest-benchmark {data.get('version', '')}); all figures of a table "
             "were taken side by side in that run. Times are medians. The parts kept in "
             "`benchmarks/*.md` (`run.py`'s HAND_SECTIONS) are copied in as written: each "
             "says how it was measured.", "",
             f"Machine: {mach.get('cpu', {}).get('brand_raw', platform.processor())}, "
             f"{os.cpu_count()} cores, Python {mach.get('python_version', '')}; "
             f"commit {data.get('commit_info', {}).get('id', '')[:10]}.", ""]

    # 1. functions
    head = "## 1. Per-function cost (default two-section robot)"
    rows = []
    for fn in ["fk", "jacobian", "jacobian_dot", "mass_matrix", "coriolis_matrix", "gravity",
               "forward_dynamics", "inverse_dynamics"]:
        row = {p: find(function=fn, path=p) for p in
               ("casadi_vm", "casadi_external", "ctypes", "ctypes_unchecked", "c_harness")}
        if not all(row.values()):
            continue
        c_s = row["c_harness"]["extra_info"]["c_ns_per_call"] * 1e-9
        m = {p: row[p]["stats"]["median"] for p in row if p != "c_harness"}
        rows.append(f"| {fn} | {row['ctypes']['extra_info']['sx_instructions']} | {_us(c_s)} | "
                    f"{_us(m['ctypes'])} | {_us(m['ctypes_unchecked'])} | "
                    f"{_us(m['casadi_external'])} | {_us(m['casadi_vm'])} | "
                    f"{m['casadi_vm'] / m['ctypes']:.1f}× | {_us(m['ctypes_unchecked'] - c_s)} |")
    if rows:
        lines += [head, "",
                  "| function | SX instr. | C loop | ctypes direct | ctypes unchecked | "
                  "casadi.external | CasADi VM | VM / direct | direct − C |",
                  "|---|---|---|---|---|---|---|---|---|"] + rows
    else:
        lines += _missing(head)[1:]
    fd_c = find(function="forward_dynamics", path="c_harness")
    fd_u = find(function="forward_dynamics", path="ctypes_unchecked")
    if fd_c and fd_u:
        c_us = fd_c["extra_info"]["c_ns_per_call"] / 1e3
        add = fd_u["stats"]["median"] * 1e6 - c_us
        add_min = fd_u["stats"]["min"] * 1e6 - c_us
        lines += ["", f"Targets: forward dynamics ≤ 1.5 µs in the C loop — **{c_us:.2f} µs**"
                  f" ({'met' if c_us <= 1.5 else f'missed by {c_us / 1.5:.1f}×'}); the direct "
                  f"Python path adds ≤ 2 µs — **{add:.2f} µs** at the median "
                  f"({'met' if add <= 2 else 'missed'}; {add_min:.2f} µs at the fastest round; "
                  "unchecked path — the checked one also validates sizes and finiteness). "
                  "The C loop and the Python paths are separate measurements, so their "
                  "difference carries the machine's noise."]
    lines += hand_sections("1")
    # 2. scaling
    head = "## 2. Scaling with the number of sections"
    rows = sorted((b for b in bench if b["extra_info"].get("sections")),
                  key=lambda b: b["extra_info"]["sections"])
    if rows:
        # derive_generate_s: build_model and generate_model (the model derives its functions
        # on first use); results before it recorded symbolic_s, build_model alone
        key = ("derive_generate_s" if all("derive_generate_s" in b["extra_info"] for b in rows)
               else "symbolic_s")
        lines += ["", head, "",
                  "| sections | FD SX instr. | FD C loop | M C loop | "
                  f"{'derive + generate C' if key == 'derive_generate_s' else 'symbolic build'} | "
                  "compile | generated C |", "|---|---|---|---|---|---|---|"]
        for b in rows:
            e = b["extra_info"]
            lines.append(f"| {e['sections']} | {e['fd_instructions']} | {e['fd_ns'] / 1e3:.2f} µs"
                         f" | {e['m_ns'] / 1e3:.2f} µs | {e[key]:.2f} s | "
                         f"{e['build_s']:.1f} s | {e['code_bytes'] / 1e6:.2f} MB |")
        if len(rows) >= 2:
            import math
            a, z = rows[0]["extra_info"], rows[-1]["extra_info"]
            slope = math.log(z["fd_ns"] / a["fd_ns"]) / math.log(z["sections"] / a["sections"])
            lines += ["", f"Per-call cost of the forward dynamics grows as n^{slope:.2f} from "
                      f"{a['sections']} to {z['sections']} sections (target: no faster than n²)."]
    else:
        lines += _missing(head)
    lines += hand_sections("2")
    # 3. experiments
    lines += end_to_end_table(bench, find)
    lines += hand_sections("3")
    # 3b. sampled-data control
    lines += sampled_table(bench)
    lines += hand_sections("3b")
    # 4. build
    head = "## 4. Building the default robot's library"
    fresh, cached = find(kind="fresh"), find(kind="cached")
    if fresh and cached:
        files = f"{fresh['extra_info']['files']} " if "files" in fresh["extra_info"] else ""
        lines += ["", head, "",
                  "| build | median |", "|---|---|",
                  f"| fresh: compile the {files}generated files in parallel on "
                  f"{os.cpu_count()} cores, "
                  f"link (generation not included) | "
                  f"{fresh['stats']['median']:.2f} s |",
                  f"| cached | {_ms(cached['stats']['median'])} |"]
    else:
        lines += _missing(head)
    lines += hand_sections("4")
    return "\n".join(lines) + "\n"


def end_to_end_table(bench: list, find) -> list[str]:  # noqa: ANN001
    """§3: every method of END_TO_END per experiment, its ratio to ours_sdirk3 and, for
    ours, cvodes_jit's median over its own (issue #12's target 1: at least 2)."""
    head = "## 3. End-to-end experiments at 1e-4 m tip accuracy"
    lines = ["", head, "",
             "Accuracy: max tip-position error over the run against CVODES at 1e-10, "
             "asserted by each benchmark. CVODES uses the loosest tolerance decade that reaches "
             "it; scipy's solve_ivp gets the compiled right-hand side and Jacobian through "
             "ctypes. ours_esdirk3 is the adaptive compiled loop through `simulate()` (the "
             "whole `SimResult`, outputs at every log sample, as ours_sdirk3); "
             "ours_esdirk3_task the same with `outputs=\"task\"` (x, x_d, f_ext: every "
             "metric, no tau); ours_esdirk3_states is its C driver returning the states "
             "alone, as the CVODES rows do; ours_esdirk3_run_experiment[_task] is "
             "`run_experiment` end to end (set-up, run, metrics) at the same settings.", "",
             "Ratio to ours: the method's median over ours_sdirk3's (above 1: ours_sdirk3 is "
             "faster). cvodes_jit / row: cvodes_jit's median over the row's, for our rows "
             "(target 1 of issue #12: at least 2 at the same accuracy).", "",
             "| experiment | method | settings | tip error | median | ratio to ours | "
             "cvodes_jit / row |", "|---|---|---|---|---|---|---|"]
    target, n_rows = [], 0
    for exp in ("A", "B"):
        ours, jit = find(experiment=exp, method="ours_sdirk3"), find(experiment=exp,
                                                                     method="cvodes_jit")
        got = []
        for meth in END_TO_END:
            b = find(experiment=exp, method=meth)
            if not b or b["extra_info"].get("sampled"):
                continue
            e, med = b["extra_info"], b["stats"]["median"]
            to_ours = _ratio(med / ours["stats"]["median"]) if ours else ""
            to_jit = ""
            if jit and meth.startswith("ours"):
                to_jit = _ratio(jit["stats"]["median"] / med)
                got.append(f"{meth} {to_jit}")
            lines.append(f"| {exp} | {meth} | {_settings(e)} | {e['tip_error_m']:.1e} m | "
                         f"{_ms(med)} | {to_ours} | {to_jit} |")
            n_rows += 1
        if got:
            target.append(f"{exp}: " + ", ".join(got))
    if not n_rows:
        return _missing(head)
    if target:
        lines += ["", "Target 1 (cvodes_jit's median over ours at least 2×), in this run: "
                  + "; ".join(target) + "."]
    return lines


def sampled_table(bench: list) -> list[str]:
    """Target 3: our sampled-data loop against CVODES restarted at every control tick."""
    head = ("## 3b. Sampled-data control at 1 kHz (zero-order hold), 1e-4 m tip accuracy "
            "(issue #12, target 3)")
    rows = [b for b in bench if b["extra_info"].get("sampled")]
    if not rows:
        return _missing(head)
    lines = ["", head, "",
             "`python -m pytest benchmarks/test_bench_sampled.py -m slow -o addopts= "
             "--benchmark-enable`", "(one run; ours: median of 3 rounds, CVODES: one round "
             "each). The", "controller runs every 1 ms, its torque held and its state advanced "
             "by forward Euler at the", "ticks (`SimOptions.control_rate`). CVODES with `jit` "
             "is restarted at every tick from the", "held torque (a discrete controller with a "
             "variable-step solver), the ticks folded into one", "CasADi function per 0.1 s so "
             "that no Python runs between them. Accuracy: max tip error", "against the same "
             "sampled-data loop with CVODES at 1e-9, asserted by each benchmark.", "",
             "| experiment | controller | method | settings | tip error | median | "
             "ratio to ours |", "|---|---|---|---|---|---|---|"]
    keys = sorted({(b["extra_info"]["experiment"], b["extra_info"]["controller"]) for b in rows})
    target = []
    for exp, ctrl in keys:
        mine = [b for b in rows if b["extra_info"]["experiment"] == exp
                and b["extra_info"]["controller"] == ctrl]
        ours = next((b for b in mine if b["extra_info"]["method"] == "ours_sdirk3"), None)
        for b in sorted(mine, key=lambda b: (not b["extra_info"]["method"].startswith("ours"),
                                             -b["extra_info"].get("tol", 0))):
            e = b["extra_info"]
            ratio = _ratio(b["stats"]["median"] / ours["stats"]["median"]) if ours else ""
            lines.append(f"| {exp} | {ctrl} | {e['method']} | {_settings(e)} | "
                         f"{e['tip_error_m']:.1e} m | {b['stats']['median']:.2f} s | {ratio} |")
        # target 3: the faster of the restarted CVODES rows over each of ours
        cv = [b["stats"]["median"] for b in mine
              if not b["extra_info"]["method"].startswith("ours")]
        if cv:
            got = [f"{b['extra_info']['method']}"
                   + (f" (newton_reuse = {b['extra_info']['newton_reuse']})"
                      if b["extra_info"].get("newton_reuse", 1) != 1 else "")
                   + f" {_ratio(min(cv) / b['stats']['median'])}"
                   for b in mine if b["extra_info"]["method"].startswith("ours")]
            target.append(f"{exp} {ctrl}: " + ", ".join(got))
    if target:
        lines += ["", "Target 3 (the faster restarted CVODES's median over ours at least 10×), "
                  "in this run: " + "; ".join(target) + "."]
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--report", action="store_true", help="only rewrite BENCHMARKS.md")
    args = ap.parse_args()
    if not args.report:
        run_suite()
    (ROOT / "BENCHMARKS.md").write_text(report(json.loads(RESULTS.read_text())))
    print(f"wrote {ROOT / 'BENCHMARKS.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
