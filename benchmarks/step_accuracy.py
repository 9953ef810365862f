"""Accuracy checks behind BENCHMARKS.md "Where the step's time goes".

    python benchmarks/step_accuracy.py runs [only=A|B] [KEY=VALUE ...]   e.g. newton_iters=1
                                                                          method=sdirk3_id
    python benchmarks/step_accuracy.py runs newton_reuse=1,2,4,8 [KEY=VALUE ...]
    python benchmarks/step_accuracy.py inverse

``runs``: every paper run (experiments.PAPER_RUNS; ``only=A``: experiment A's) with
the given overrides of run_experiment, against CVODES at 1e-10: max |dx| [m] and
max |dF| [N] over the log grid, as
tests/test_simulation.py::test_default_settings_match_tight_cvodes compares.

``inverse``: how accurately W^-1 = (I - c J)^-1 is formed at 300 random states of the
B admittance loop (c in {1e-4, 8.7e-3, 0.05} s): max |W^-1 W - I| per decade of
cond(W) for integrators.householder_inverse, CasADi's SX ``solve``, CasADi's
run-time ``qr`` solver (MX) and numpy (LAPACK LU with partial pivoting).
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's package

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402


def runs(overrides: dict, only: str | None = None) -> None:
    from contirobot_casadi.experiments import PAPER_RUNS, run_experiment, setup
    from contirobot_casadi.simulation import SimulationDiverged, reference_solution

    reuses = overrides.pop("newton_reuse", [None])
    for exp, ctrls in PAPER_RUNS.items():
        if only is not None and exp != only:
            continue
        for ctrl in ctrls:
            ref = None
            for k in reuses:
                kw = dict(overrides, **({} if k is None else {"newton_reuse": k}))
                try:
                    res = run_experiment(exp, ctrl, **kw)
                except SimulationDiverged as err:
                    print(f"{exp} {ctrl} {kw}: {err}", flush=True)
                    continue
                if ref is None:
                    e, loop, opt, _ = setup(exp, ctrl, **kw)
                    ref = reference_solution(loop, e.duration, loop.initial_state(e.q0),
                                             opt.log_dt, tol=1e-10)
                print(f"{exp} {ctrl} {kw}: max |dx| = {np.abs(ref.x - res.x).max():.2e} m, "
                      f"max |dF| = {np.abs(ref.f_ext - res.f_ext).max():.2e} N, "
                      f"{res.meta['wall_time_s']:.2f} s", flush=True)


def inverse() -> None:
    from contirobot_casadi.experiments import setup
    from contirobot_casadi.integrators import householder_inverse

    exp, loop, _, _ = setup("B", "admittance")
    rhs = loop.functions["rhs"]
    ns = rhs.size1_in(1)
    t, s, u, p = rhs.sx_in()
    c = ca.SX.sym("c")
    jac_sx = ca.jacobian(rhs(t, s, u, p), s)
    jac = ca.Function("J", [t, s, u, p], [jac_sx])
    w = ca.SX.eye(ns) - c * jac_sx
    inv = {"householder_inverse": ca.Function("h", [t, s, u, p, c], [householder_inverse(w)]),
           "SX solve": ca.Function("s", [t, s, u, p, c], [ca.solve(w, ca.SX.eye(ns))])}
    w_mx = ca.MX.sym("W", ns, ns)
    qr = ca.Function("q", [w_mx], [ca.solve(w_mx, ca.MX.eye(ns), "qr")])
    prm, s0 = loop.param_vector(), loop.initial_state(exp.q0)
    rng = np.random.default_rng(0)
    rows = []
    for _ in range(300):
        sk = s0 + rng.normal(scale=[0.5] * 4 + [5.0] * 4 + [0.01] * (ns - 8))
        tk = rng.uniform(0.0, 20.0)
        for ck in (1e-4, 0.0087, 0.05):
            wk = np.eye(ns) - ck * np.array(jac(tk, sk, 0, prm))
            errs = [np.abs(np.array(f(tk, sk, 0, prm, ck)) @ wk - np.eye(ns)).max()
                    for f in inv.values()]
            errs += [np.abs(np.array(qr(wk)) @ wk - np.eye(ns)).max(),
                     np.abs(np.linalg.inv(wk) @ wk - np.eye(ns)).max()]
            rows.append([np.linalg.cond(wk)] + errs)
    rows = np.array(rows)
    names = list(inv) + ["run-time qr", "numpy"]
    print("cond(W) decade   n    " + "  ".join(f"{n:>19s}" for n in names))
    for lo, hi in ((1, 1e3), (1e3, 1e6), (1e6, 1e9), (1e9, np.inf)):
        sel = (rows[:, 0] >= lo) & (rows[:, 0] < hi)
        if sel.any():
            print(f"[{lo:.0e}, {hi:.0e})  {sel.sum():4d}  "
                  + "  ".join(f"{rows[sel, k + 1].max():19.1e}" for k in range(len(names))))


if __name__ == "__main__":
    if len(sys.argv) < 2 or sys.argv[1] not in ("runs", "inverse"):
        sys.exit(__doc__)
    if sys.argv[1] == "inverse":
        inverse()
    else:
        kw: dict = {}
        for arg in sys.argv[2:]:
            k, v = arg.split("=", 1)
            kw[k] = (v if k in ("only", "method") else [int(x) for x in v.split(",")]
                     if k == "newton_reuse" else int(v) if v.isdigit() else float(v))
        only = kw.pop("only", None)
        runs(kw, only)
