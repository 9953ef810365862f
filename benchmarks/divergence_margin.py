"""The bending rates of legitimate runs and of a runaway: the margin behind ``RATE_BOUND``.

    python benchmarks/divergence_margin.py runaway | paper | sections [N ...] [vm]
    python benchmarks/divergence_margin.py study A|B K[,K...] [fine] [c=CTRL[,CTRL...]]

Every run goes without the rate bound (``rate_bound = inf``; the state bound 1e6 stays)
and prints one line: its status, the largest bending rate ``max_i |xid_i|`` [rad/s] over
the logged samples (from the paper's coordinates, ``sqrt(thetad_i^2 + (theta_i
Phid_i)^2)``) and when, the largest ``|theta_i|`` [rad], and when the rate first
exceeded 1e2, 1e3 and 1e4 rad/s.

``runaway``
    Experiment B, admittance, held at 1 kHz, with rk4, sdirk3, sdirk3_id, sdirk2_id
    and euler at dt = 1e-4 s (0.1 s) and 1e-5 s (0.05 s).
``paper``
    The four paper runs with their defaults.
``study``
    The study's points (study.py) of one task at the given wall stiffnesses [N/m];
    ``fine`` logs every control period (every step when continuous); ``c=`` keeps
    those controllers only.
``sections``
    ``N`` uniform sections (default 6 8): compliance from 1 deg to a target of 20 deg
    per section, no wall, sdirk3 at dt = 1e-3 s, 3 s, logged every step.  ``vm``: on
    the CasADi virtual machine, 1 s (the 6-section library took 26 min to compile on a
    busy 2-core machine; the virtual machine's 8-section loop was built in 8.5 min).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

FIRST = (1e2, 1e3, 1e4)


def bending_rates(res) -> np.ndarray:  # noqa: ANN001 - SimResult
    """``max_i |xid_i|`` (N,) [rad/s] of each logged sample, from ``(theta, phi)``."""
    big_phid = np.cumsum(res.qd[:, 1::2], axis=1)
    return np.hypot(res.qd[:, 0::2], res.q[:, 0::2] * big_phid).max(axis=1)


def report(label: str, run) -> None:  # noqa: ANN001 - a callable returning a SimResult
    from contirobot_casadi.results import SimulationDiverged

    t0 = time.perf_counter()
    try:
        res, status = run(), "ok"
    except SimulationDiverged as exc:
        res, status = exc.partial, f"diverged after {exc.time:.4g} s"
    r = bending_rates(res)
    first = ", ".join(f"{b:.0e}: " + (f"{res.t[np.argmax(r > b)]:.4g} s" if (r > b).any()
                                       else "-") for b in FIRST)
    print(f"{label}: {status}; max rate {r.max():.3g} rad/s at {res.t[r.argmax()]:.4g} s, "
          f"max |theta| {np.abs(res.q[:, 0::2]).max():.3g} rad; first above {first} "
          f"({time.perf_counter() - t0:.0f} s)", flush=True)


def main(argv: list[str]) -> int:
    from contirobot_casadi.experiments import PAPER_RUNS, experiment, run_experiment

    inf = {"rate_bound": np.inf}
    what = argv[0] if argv else "paper"
    if what == "runaway":
        for dt, dur in ((1e-4, 0.1), (1e-5, 0.05)):
            for m in ("rk4", "sdirk3", "sdirk3_id", "sdirk2_id", "euler"):
                report(f"B admittance 1 kHz {m} dt = {dt:g} s", lambda: run_experiment(
                    "B", "admittance", method=m, dt=dt, control_rate=1000.0, duration=dur,
                    **inf))
    elif what == "paper":
        for e, cs in PAPER_RUNS.items():
            for c in cs:
                report(f"paper {e} {c}", lambda: run_experiment(e, c, **inf))
    elif what == "study":
        from contirobot_casadi.study import RATES, SAMPLED_DT, TASKS, gain_sets

        task, ks = argv[1], [float(k) for k in argv[2].split(",")]
        fine = "fine" in argv[3:]
        only = [a[2:].split(",") for a in argv[3:] if a.startswith("c=")]
        for c in (only[0] if only else TASKS[task]):
            for label, gains in gain_sets(task, c).items():
                for k in ks:
                    for rate in RATES:
                        kw = {**gains, "wall.stiffness": k, "control_rate": rate, **inf}
                        if rate is not None:
                            kw["dt"] = SAMPLED_DT
                        if fine:
                            kw["log_dt"] = (1.0 / rate if rate is not None
                                            else experiment(task).options.dt)
                        report(f"study {task} {c} {label} k_e = {k:g} N/m, rate = {rate}",
                               lambda: run_experiment(task, c, **kw))
    elif what == "sections":
        from contirobot_casadi import RobotParams, build_model
        from contirobot_casadi.controllers import Compliance
        from contirobot_casadi.environment import Environment
        from contirobot_casadi.simulation import (Reference, SimOptions, build_loop,
                                                  compile_loop, simulate)

        vm = "vm" in argv[1:]
        for n in [int(a) for a in argv[1:] if a != "vm"] or [6, 8]:
            q_ref = np.zeros(2 * n)
            q_ref[0::2] = np.radians(20.0)
            loop = build_loop(build_model(RobotParams.uniform(n)), Compliance(), Environment(),
                              Reference(q_start=tuple(q_ref)))
            s0 = loop.initial_state(np.radians(1.0) * np.ones(2 * n))
            cl = compile_loop(loop, SimOptions(dt=1e-3, log_dt=1e-3), compiled=not vm)
            report(f"{n} sections, compliance 1 -> 20 deg", lambda: simulate(
                cl, 1.0 if vm else 3.0, s0, **inf))
    else:
        print(__doc__)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
