#!/usr/bin/env python3
"""Run the full benchmark suite and write BENCHMARKS.md from its JSON results.

    python benchmarks/run.py            # full run (a few minutes), writes BENCHMARKS.md
    python benchmarks/run.py --report   # only rewrite BENCHMARKS.md from benchmarks/results.json

Every comparison is taken side by side in the same run; medians and ratios are
reported, never an absolute time from another run.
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
#: Hand-measured sections (callgrind runs outside the pytest suite), copied into the report.
HAND_SECTIONS = (HERE / "fd_cost.md", HERE / "step_cost.md")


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


def report(data: dict) -> str:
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
             "were taken side by side in that run. Times are medians.", "",
             f"Machine: {mach.get('cpu', {}).get('brand_raw', platform.processor())}, "
             f"{os.cpu_count()} cores, Python {mach.get('python_version', '')}; "
             f"commit {data.get('commit_info', {}).get('id', '')[:10]}.", ""]

    # 1. functions
    lines += ["## 1. Per-function cost (default two-section robot)", "",
              "| function | SX instr. | C loop | ctypes direct | ctypes unchecked | "
              "casadi.external | CasADi VM | VM / direct | direct − C |",
              "|---|---|---|---|---|---|---|---|---|"]
    for fn in ["fk", "jacobian", "jacobian_dot", "mass_matrix", "coriolis_matrix", "gravity",
               "forward_dynamics", "inverse_dynamics"]:
        row = {p: find(function=fn, path=p) for p in
               ("casadi_vm", "casadi_external", "ctypes", "ctypes_unchecked", "c_harness")}
        if not all(row.values()):
            continue
        c_s = row["c_harness"]["extra_info"]["c_ns_per_call"] * 1e-9
        m = {p: row[p]["stats"]["median"] for p in row if p != "c_harness"}
        lines.append(f"| {fn} | {row['ctypes']['extra_info']['sx_instructions']} | {_us(c_s)} | "
                     f"{_us(m['ctypes'])} | {_us(m['ctypes_unchecked'])} | "
                     f"{_us(m['casadi_external'])} | {_us(m['casadi_vm'])} | "
                     f"{m['casadi_vm'] / m['ctypes']:.1f}× | {_us(m['ctypes_unchecked'] - c_s)} |")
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
    # 2. scaling
    rows = sorted((b for b in bench if b["extra_info"].get("sections")),
                  key=lambda b: b["extra_info"]["sections"])
    if rows:
        lines += ["", "## 2. Scaling with the number of sections", "",
                  "| sections | FD SX instr. | FD C loop | M C loop | symbolic build | "
                  "compile | generated C |", "|---|---|---|---|---|---|---|"]
        for b in rows:
            e = b["extra_info"]
            lines.append(f"| {e['sections']} | {e['fd_instructions']} | {e['fd_ns'] / 1e3:.2f} µs"
                         f" | {e['m_ns'] / 1e3:.2f} µs | {e['symbolic_s']:.2f} s | "
                         f"{e['build_s']:.1f} s | {e['code_bytes'] / 1e6:.2f} MB |")
        if len(rows) >= 2:
            import math
            a, z = rows[0]["extra_info"], rows[-1]["extra_info"]
            slope = math.log(z["fd_ns"] / a["fd_ns"]) / math.log(z["sections"] / a["sections"])
            lines += ["", f"Per-call cost of the forward dynamics grows as n^{slope:.2f} from "
                      f"{a['sections']} to {z['sections']} sections (target: no faster than n²)."]
    # 3. experiments
    lines += ["", "## 3. End-to-end experiments at 1e-4 m tip accuracy", "",
              "Accuracy: max tip-position error over the run against CVODES at 1e-10, "
              "asserted by each benchmark. CVODES uses the loosest tolerance decade that reaches "
              "it; scipy's solve_ivp gets the compiled right-hand side and Jacobian through "
              "ctypes.", "",
              "Ratio: the method's median over ours (above 1: ours is faster).", "",
              "| experiment | method | settings | tip error | median | ratio to ours |",
              "|---|---|---|---|---|---|"]
    for exp in ("A", "B"):
        ours = find(experiment=exp, method="ours_sdirk3")
        if not ours:
            continue
        for meth in ("ours_sdirk3", "cvodes", "cvodes_jit", "solve_ivp_BDF",
                     "solve_ivp_Radau", "solve_ivp_LSODA", "python_loop_sdirk3"):
            b = find(experiment=exp, method=meth)
            if b and b["extra_info"].get("sampled"):
                continue
            if not b:
                continue
            e = b["extra_info"]
            sett = ", ".join(f"{k} = {e[k]}" for k in ("dt", "newton_iters", "tol") if k in e)
            lines.append(f"| {exp} | {meth} | {sett} | {e['tip_error_m']:.1e} m | "
                         f"{_ms(b['stats']['median'])} | "
                         f"{b['stats']['median'] / ours['stats']['median']:.1f}× |")
    # 3b. sampled-data control
    lines += sampled_table(bench)
    # 4. build
    fresh, cached = find(kind="fresh"), find(kind="cached")
    if fresh and cached:
        lines += ["", "## 4. Building the default robot's library", "",
                  "| build | median |", "|---|---|",
                  f"| fresh: compile the 16 generated files in parallel on {os.cpu_count()} cores, "
                  f"link (generation not included) | "
                  f"{fresh['stats']['median']:.2f} s |",
                  f"| cached | {_ms(cached['stats']['median'])} |"]
    lines += [part for f in HAND_SECTIONS if f.exists() for part in ("", f.read_text().strip())]
    lines += ["", "## Notes", "", NOTES]
    return "\n".join(lines) + "\n"


def sampled_table(bench: list) -> list[str]:
    """Target 3: our sampled-data loop against CVODES restarted at every control tick."""
    rows = [b for b in bench if b["extra_info"].get("sampled")]
    if not rows:
        return []
    lines = ["", "## 3b. Sampled-data control at 1 kHz (zero-order hold), 1e-4 m tip accuracy",
             "", "`benchmarks/test_bench_sampled.py` (`-m slow`). The controller runs every "
             "1 ms, its torque held and its state advanced by forward Euler at the ticks. "
             "CVODES with `jit` is restarted at every tick (a discrete controller with a "
             "variable-step solver); accuracy: max tip error against the same sampled-data "
             "loop with CVODES at 1e-9, asserted by each benchmark. Ratio: the row's median "
             "over ours (CVODES is timed at two tolerance decades: a restarted CVODES is "
             "not faster at the looser one).", "",
             "| experiment | controller | method | settings | tip error | median | "
             "ratio to ours |", "|---|---|---|---|---|---|---|"]
    keys = sorted({(b["extra_info"]["experiment"], b["extra_info"]["controller"]) for b in rows})
    for exp, ctrl in keys:
        mine = [b for b in rows if b["extra_info"]["experiment"] == exp
                and b["extra_info"]["controller"] == ctrl]
        ours = next((b for b in mine if b["extra_info"]["method"] == "ours_sdirk3"), None)
        for b in sorted(mine, key=lambda b: (not b["extra_info"]["method"].startswith("ours"),
                                             b["extra_info"].get("tol", 0))):
            e = b["extra_info"]
            sett = ", ".join(f"{k} = {e[k]}" for k in ("dt", "newton_iters", "tol") if k in e)
            ratio = (f"{b['stats']['median'] / ours['stats']['median']:.1f}×" if ours else "")
            lines.append(f"| {exp} | {ctrl} | {e['method']} | {sett} | "
                         f"{e['tip_error_m']:.1e} m | {_ms(b['stats']['median'])} | {ratio} |")
    return lines


NOTES = """- **Forward dynamics in C (target 1.5 µs).** callgrind on the C loop counted about 17k
  machine instructions per call before the rotary-inertia fix (19.3k after it, see the
  forward dynamics cost section): the generated arithmetic (Jacobians of 22 sample points —
  6 Gauss points and 5 disks per section — and their second directional derivatives for
  C qd) and one `sincos` per point. Three changes, each measured side by side, brought it from
  2.8 µs: one `sincos` of u/2 per point instead of separate sine and cosine calls; a shorter
  series branch (|u| < 0.2, 6 terms); and letting GCC inline CasADi's helper functions
  (`-fno-semantic-interposition -finline-small-functions`: at -O1 in position-independent
  code GCC called `casadi_sq` and `casadi_fabs` ~60 times per evaluation; −15 %). -O2, -O3
  and -march=native change it by less than the noise at up to 2.5× the compile time. The
  figure above sits close to the target, so a noisy run can land on either side of it.
- **Python path (target ≤ 2 µs added):** the unchecked ctypes path copies inputs into
  preallocated buffers (0.2 µs each) and returns views; ctypes itself costs ~0.6 µs. The
  checked path also validates sizes and finiteness (a few µs).
- **End-to-end at 1e-4 m: mixed, and below target.** CVODES and scipy's solvers are adaptive:
  at this loose accuracy they take a few hundred steps where the fixed step takes 2000, and
  their per-step price is small once the right-hand side is compiled (scipy's LSODA with our
  compiled callbacks is the fastest in B). The compiled fixed-step loop beats CasADi's
  CVODES in experiment A only where CVODES evaluates on the virtual machine; the targets (2×
  faster than CVODES, 50× faster than solve_ivp) are not met. What bounds ours: about 15 µs
  per SDIRK3 step, which by instruction count is the closed-loop Jacobian (≈ 42k SX
  instructions, rebuilt every step) and three stage evaluations (≈ 12k each). Reusing
  the Newton matrix over several steps, as CVODES does, was tried and dropped: in A at
  dt = 0.05 s, two steps per matrix cost 40 % less but missed the accuracy (2.1e-4 m), and at
  dt = 0.025 s with four steps per matrix the run was slower than the baseline: the closed
  loop's stiff modes change too fast along the path for a stale matrix and one Newton
  iteration. The fixed step also cannot stretch over the smooth stretches between contacts.
- **Scaling (target: no faster than n²).** Summing J_k^T J_k point by point is O(n³): a
  point of section i has 2i nonzero Jacobian columns. From three sections on, M, C qd and G
  use the composite formulation instead (everything beyond a joint's section moves rigidly
  with its twist, so the distal points enter through their moments, as in the
  composite-rigid-body and recursive Newton–Euler algorithms): 4.7× faster at eight
  sections. Two sections keep the point-by-point sums, which are 5–15 % faster there.
- **For one-off runs at loose accuracy, use CVODES with `jit`** (CasADi compiles its
  right-hand side): it is the fastest here, 4–12× faster than our fixed step.
- What the fixed-step loop is for: a deterministic cost per simulated second (real-time and
  hardware-in-the-loop use, sampled-data control), and sweeps whose steps are fixed by the
  control rate; there, 5e-3 s steps stay stable where explicit RK4 needs 8e-5 s.
- Instruction counts: `valgrind --tool=callgrind codegen/examples/bench LIB contirobot forward_dynamics 2000`."""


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
