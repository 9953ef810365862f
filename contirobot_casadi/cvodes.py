"""The closed loop integrated by CVODES: the adaptive reference the fixed-step loops are checked against."""

from __future__ import annotations

import casadi as ca
import numpy as np

from .loop import ClosedLoop
from .results import SimResult, result_from_log


def switch_segments(loop: ClosedLoop, t_final: float, log_dt: float
                    ) -> tuple[np.ndarray, list[tuple[float, float, np.ndarray]]]:
    """The log grid ``0, log_dt, ...`` up to ``t_final``, cut at every wall switch time.

    Returns the grid and, per interval ``(a, b)`` between switches, the grid points
    in ``(a, b]``: an adaptive integrator restarts at each ``a``, where the
    right-hand side jumps.
    """
    n_logs = int(np.ceil(t_final / log_dt - 1e-9))
    grid = np.arange(n_logs + 1) * log_dt
    switches = sorted({ts for w in loop.environment.walls for ts in w.switch_times
                       if 0 < ts < grid[-1]})
    bounds = [0.0, *switches, grid[-1]]
    segments = [(a, b, grid[(grid > a + 1e-12) & (grid <= b + 1e-12)])
                for a, b in zip(bounds[:-1], bounds[1:])]
    return grid, [seg for seg in segments if seg[2].size]


def cvodes_integrators(loop: ClosedLoop, t_final: float, log_dt: float, tol: float, *,
                       jit: bool = False) -> tuple[np.ndarray, list[ca.Function]]:
    """CVODES on the loop's right-hand side, one integrator per :func:`switch_segments` interval.

    ``jit=True`` has CasADi compile the right-hand side and its Jacobian to C
    first (seconds to build, much faster to run).  Call them in order, each
    from the last state of the previous one (:func:`run_integrators`).
    """
    rhs = loop.functions["rhs"]
    t, s = ca.SX.sym("t"), ca.SX.sym("s", loop.ns)
    p_sym = ca.SX.sym("P", rhs.size1_in(3))
    dae = {"x": s, "t": t, "p": p_sym, "ode": rhs(t, s, 0.0, p_sym)}
    opts = {"abstol": tol, "reltol": tol, "max_num_steps": 10 ** 7}
    if jit:
        opts.update(jit=True, compiler="shell", jit_options={"flags": ["-O1"]})
    grid, segments = switch_segments(loop, t_final, log_dt)
    return grid, [ca.integrator(f"seg{k}", "cvodes", dae, a, list(ts), opts)
                  for k, (a, _, ts) in enumerate(segments)]


def run_integrators(integrators: list[ca.Function], s0: np.ndarray, params: np.ndarray
                    ) -> np.ndarray:
    """States on the log grid (N, ns), ``s0`` first, from :func:`cvodes_integrators`."""
    states, x = [np.asarray(s0, dtype=float)], np.asarray(s0, dtype=float)
    for integ in integrators:
        xs = np.array(integ(x0=x, p=params)["xf"]).T
        states.extend(xs)
        x = xs[-1]
    return np.vstack(states)


def reference_solution(loop: ClosedLoop, t_final: float, s0: np.ndarray, log_dt: float,
                       tol: float = 1e-10, params: np.ndarray | None = None) -> SimResult:
    """The same closed loop integrated by CVODES (BDF, adaptive) at tolerance ``tol``.

    The yardstick for the fixed-step integrators; slow, meant for tests and
    benchmarks.  Integration restarts at every wall switch time, where the
    right-hand side jumps.
    """
    prm = loop.param_vector() if params is None else np.asarray(params, dtype=float)
    grid, integrators = cvodes_integrators(loop, t_final, log_dt, tol)
    sa = run_integrators(integrators, s0, prm)
    out = loop.functions["outputs"].map(sa.shape[0])
    y = np.vstack([np.array(o) for o in out(grid[None, :], sa.T, np.tile(prm[:, None],
                                                                         (1, sa.shape[0])))]).T
    res = result_from_log(loop, np.hstack([grid[:, None], sa]), y)
    res.meta.update({"controller": loop.controller.kind, "method": "cvodes", "tol": tol})
    return res


__all__ = ["switch_segments", "cvodes_integrators", "run_integrators", "reference_solution"]
