"""Running a compiled closed loop: :func:`simulate`.

How to integrate is :class:`~contirobot_casadi.options.SimOptions`;
:func:`~contirobot_casadi.compiled_loop.compile_loop` generates and builds the loop's
C library (:mod:`contirobot_casadi.embedded`: the loop step and a C driver calling
it); both are re-exported here, the names most callers import.  :func:`simulate`
calls the driver in chunks of thousands of steps (one C call each), checks each
chunk for divergence and returns a :class:`SimResult`.  The symbolic loop is
:mod:`contirobot_casadi.loop`; the CVODES reference is :mod:`contirobot_casadi.cvodes`.
The step size, the log interval, the control rate and the chunk length are run-time
inputs of the driver: one build per loop structure and integrator serves them all.
"""

from __future__ import annotations

import sys
import time
import warnings

import numpy as np

from . import embedded
from .allocation import TensionAllocation
from .compiled_loop import (LIBRARY_NAME, CompiledLoop, actuated, build_announced, chunk_function,
                            compile_loop, library_key)
from .cvodes import cvodes_integrators, reference_solution, run_integrators, switch_segments
from .drivers import AdaptiveSettings
from .loop import ClosedLoop, Reference, build_loop
from .model import as_vector
from .options import SimOptions
from .results import SimResult, SimulationDiverged, result_from_log


def _progress(label: str, frac: float, t0: float, stream=sys.stderr) -> None:  # noqa: ANN001
    """A bar redrawn in place on a terminal; elsewhere (logs, CI) one line at the end."""
    if not (hasattr(stream, "isatty") and stream.isatty()) and frac < 1:
        return
    width = 30
    done = int(width * frac)
    el = time.perf_counter() - t0
    stream.write(f"\r{label} [{'#' * done}{'.' * (width - done)}] {100 * frac:5.1f}% {el:6.1f} s")
    if frac >= 1:
        stream.write("\n")
    stream.flush()


#: The most integrator steps one :func:`simulate` call takes (about an hour of
#: compute at ~15 us a step): a longer run is almost surely a unit mistake.
MAX_STEPS = 10 ** 8

#: What :func:`simulate` may log besides the states (its ``outputs``).
OUTPUTS = ("all", "task")

#: Default ``rate_bound`` of :func:`simulate` [rad/s]: a section whose curvature vector
#: ``xi_i = theta_i (cos Phi_i, sin Phi_i)`` changes faster than this counts as
#: diverged.  (docs/MODEL.md, "Divergence": the measured margins)
RATE_BOUND = 2e3


def _check_bound(name: str, value: object) -> float:
    """``value`` as a float > 0 (``inf``: no bound), else a ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not value > 0:  # (nan > 0 is False)
        raise ValueError(f"{name} must be a number > 0 (inf: no bound), got {value!r}")
    return float(value)


def _all_within(ts_log: np.ndarray, y_log: np.ndarray, nq: int, state_bound: float,
                rate_bound: float) -> bool:
    """True only if no row of ``ts_log`` / ``y_log`` fails :func:`_first_divergence`'s tests.

    A sufficient test (False sends the caller to the row-by-row one), by the maximum and
    minimum of each whole array (contiguous: a column slice reduces several times slower):
    every entry finite, the largest magnitude ``m`` in ``ts_log`` within ``state_bound``
    (the time column included: only stricter), and the rates within ``rate_bound`` --
    cheaply so when ``1.5 m <= rate_bound``, since ``|xid_i| <= sqrt(2) m`` (hypot is
    correctly rounded to 1 ulp: far inside the margin), else by the rates themselves.
    NaN propagates into a maximum and a minimum and fails every comparison.
    """
    hi, lo = float(ts_log.max()), float(ts_log.min())
    if not (-np.inf < lo and hi < np.inf):
        return False
    if y_log.size and not (-np.inf < float(y_log.min()) and float(y_log.max()) < np.inf):
        return False
    m = max(hi, -lo)
    if not m <= state_bound:
        return False
    if 1.5 * m <= rate_bound:
        return True
    xid = ts_log[:, 1 + nq:1 + 2 * nq]
    return bool(np.hypot(xid[:, 0::2], xid[:, 1::2]).max(initial=0.0) <= rate_bound)


def _check_outputs(name: str, value: object) -> str:
    """``value`` if it is one of :data:`OUTPUTS`, else a ValueError naming ``name``."""
    if value not in OUTPUTS:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, OUTPUTS))}, got "
                         f"{value!r}")
    return value  # type: ignore[return-value]


def _first_divergence(ts_log: np.ndarray, y_log: np.ndarray, nq: int, state_bound: float,
                      rate_bound: float) -> tuple[int, str, str] | None:
    """The first logged sample that counts as diverged: ``(index, bound, what)``, or None.

    ``ts_log`` (n, 1 + ns) rows ``[t; xi; xid; z]``, ``y_log`` (n, ny) the outputs.
    ``bound`` is ``"non-finite"`` or the bounds crossed (``"rate_bound"``,
    ``"state_bound"`` or both, joined by "and"); ``what`` says by what, and when.  A
    section's rate is ``|xid_i|`` [rad/s], the 2-norm of the rates of its two regular
    coordinates, ``sqrt(thetad_i^2 + (theta_i Phid_i)^2)``: the same in every bending
    plane, unlike an entry of the paper's ``qd`` (``phid_i`` is unbounded near straight).
    """
    if len(ts_log) and _all_within(ts_log, y_log, nq, state_bound, rate_bound):
        return None  # the usual chunk: one pass of whole-array reductions
    finite = np.isfinite(ts_log).all(axis=1) & np.isfinite(y_log).all(axis=1)
    with np.errstate(invalid="ignore"):  # nan compares False: the finite check has it
        state = np.abs(ts_log[:, 1:]).max(axis=1, initial=0.0)
        xid = ts_log[:, 1 + nq:1 + 2 * nq]
        rates = np.hypot(xid[:, 0::2], xid[:, 1::2])
        bad = ~finite | (state > state_bound) | (rates.max(axis=1, initial=0.0) > rate_bound)
    if not bad.any():
        return None
    i = int(np.argmax(bad))
    t = f"at t = {ts_log[i, 0]:.6g} s"
    if not finite[i]:
        return i, "non-finite", f"the sample {t} is not finite"
    crossed, what = [], []
    if rates[i].max(initial=0.0) > rate_bound:
        j = int(np.argmax(rates[i]))
        crossed.append("rate_bound")
        what.append(f"section {j + 1} bent at |xid_{j + 1}| = {rates[i, j]:.3g} rad/s "
                    f"(> rate_bound = {rate_bound:g} rad/s)")
    if state[i] > state_bound:
        crossed.append("state_bound")
        what.append(f"a state entry reached {state[i]:.3g} (> state_bound = {state_bound:g})")
    return i, " and ".join(crossed), " and ".join(what) + f" {t}"


def simulate(cl: CompiledLoop, t_final: float, s0: np.ndarray, params: np.ndarray | None = None,
             *, progress: bool | str = False, state_bound: float = 1e6,
             rate_bound: float = RATE_BOUND, outputs: str = "all") -> SimResult:
    """Run a compiled loop from ``s0`` to ``t_final``.

    Parameters
    ----------
    cl : CompiledLoop
    t_final : float
        End time [s] (> 0), rounded up to a whole log sample.
    s0 : array (ns,)
        Initial state ``[q; qd; z]`` (:meth:`ClosedLoop.initial_state`).
    params : array, optional
        Runtime parameters ``P`` (default: the loop's own).
    progress : bool or str
        Print a progress bar to stderr (a string is its label).
    state_bound : float
        A state entry beyond this magnitude counts as divergence (the C drivers stop
        there too).
    rate_bound : float
        [rad/s] (> 0; ``inf``: none): a section whose bending rate ``|xid_i|`` (the
        2-norm of its regular coordinates' rates, ``sqrt(thetad_i^2 + (theta_i
        Phid_i)^2)``) exceeds this counts as divergence.  Unlike ``state_bound`` it
        does not depend on how much an integrator damps a runaway.  The default
        (:data:`RATE_BOUND`) is far above any physical run of the paper's robot and
        below any runaway seen (docs/MODEL.md, "Divergence").
    outputs : {"all", "task"}
        ``"all"``: every output at every sample.  ``"task"``: ``x``, ``x_d`` and
        ``f_ext`` only (what :func:`~contirobot_casadi.metrics.compute_metrics` reads
        with torque actuation); ``tau`` (and ``tensions``, ``tau_command``) are None.
        The torque is the controller's law evaluated again at every sample, as costly
        as a right-hand side: several times the states' cost on an adaptive run.  The
        compiled driver then logs the states only and the library's
        ``loop_task_outputs`` evaluates the rest after each chunk (the same values).

    Both bounds, and non-finite values, are checked at every log sample (after each
    compiled chunk, on every path: fixed-step, adaptive, compiled or not); the result
    ends at the last sample before the first that fails.

    A kept Newton matrix (``SimOptions.newton_reuse`` > 1) can make a step unstable that
    a fresh one keeps stable.  So with it a diverged chunk is not yet a divergence: as
    CVODES refreshes a stale Jacobian when its Newton iteration fails, the chunk is redone
    from its start state with a fresh matrix every step (``newton_reuse`` = 1, on the same
    library or virtual-machine function: no rebuild), its samples from the first attempt
    dropped, and the rest of the run steps with a fresh matrix too.  A RuntimeWarning
    (once per run) names the time, and ``result.meta["newton_reuse_fallback_s"]`` is the
    time [s] the fallback started from (None: no fallback; always None with
    ``newton_reuse`` = 1 or an adaptive method, whose driver keeps its own Jacobian).
    Only a divergence with a fresh matrix is raised.

    Raises
    ------
    SimulationDiverged
        With the time, the last finite state and the partial result; the message says
        which bound was crossed (``state_bound``, ``rate_bound`` or a non-finite value),
        and, after a fallback, that the fresh-matrix retry diverged too.
    ValueError
        For a bad ``t_final``, ``params``, ``s0``, ``rate_bound`` or ``outputs``.
    """
    if not (isinstance(t_final, (int, float)) and np.isfinite(t_final) and t_final > 0):
        raise ValueError(f"t_final must be > 0, got {t_final!r}")
    task = _check_outputs("outputs", outputs) == "task"
    rate_bound = _check_bound("rate_bound", rate_bound)
    if not cl.options.adaptive and t_final / cl.options.dt > MAX_STEPS:
        raise ValueError(f"t_final = {t_final!r} s is more than the {MAX_STEPS:.0e} steps a run "
                         f"may take: at most {MAX_STEPS * cl.options.dt:g} s at dt = "
                         f"{cl.options.dt:g} s")
    loop, opt = cl.loop, cl.options
    n_p = loop.n_params  # (from the structure: no second P built only to count it)
    prm = loop.param_vector() if params is None else np.asarray(params, dtype=float)
    if prm.size != n_p:
        raise ValueError(f"params must have {n_p} entries, got {prm.size}"
                         + ("" if loop.allocation is None else
                            " (the tendon-actuated loop's P ends with f_min and f_max)"))
    s0 = as_vector("s0", s0, loop.ns)
    n_logs = int(np.ceil(t_final / opt.log_dt - 1e-9))
    per_call = opt.samples_per_call
    n_chunks = int(np.ceil(n_logs / per_call))
    ts = np.concatenate([[0.0], s0])
    ts_rows, y_rows = [ts[None, :]], []
    # the first sample's outputs: with the first chunk's when the driver logs the states
    # only (one C call fewer), else on their own after the run
    y0 = None
    label = progress if isinstance(progress, str) else "simulating"
    t_start = time.perf_counter()
    failure = None
    too_small = None  # adaptive: (the time it stopped, why) when not diverged
    stats: dict[str, int] = {}
    if opt.adaptive:
        h_max = np.inf if opt.h_max is None else opt.h_max
        # The right-hand side jumps at the wall switch times: a step ends on each.
        breaks = sorted({ts_ for w in loop.environment.walls for ts_ in w.switch_times
                         if 0 < ts_ < n_logs * opt.log_dt})
        h = opt.dt
    fallback = None  # the time [s] a kept matrix's run fell back to a fresh one
    k = 0
    while k < n_chunks:
        n_k = min(per_call, n_logs - k * per_call)
        if opt.adaptive:
            # the step attempts left of the run's MAX_STEPS
            left = MAX_STEPS - sum(stats.get(k, 0) for k in ("accepted", "rejected",
                                                             "newton_failures"))
            settings = AdaptiveSettings(rtol=opt.rtol, atol=opt.atol, h_max=h_max,
                                        state_bound=state_bound,
                                        max_steps=float(max(left, 1)))
            ts_log, y_log, h, t_reached, st = cl.adaptive(
                ts, prm, opt.log_dt, k * per_call, n_k, h, settings, breaks, not task)
            for key, v in st.items():
                stats[key] = stats.get(key, 0) + v
            stopped = st["status"] in (2, 3)
        else:
            # (the argument only after a fallback: a run without one calls as ever)
            ts_log, y_log = cl.chunk(ts, prm, opt.dt, n_k, state_bound,
                                     **({} if fallback is None else {"newton_reuse": 1}),
                                     **({"outputs": False} if task else {}))
            stopped = False
        # (the virtual machine's chunk is always per_call samples: none past t_final)
        ts_log = np.asarray(ts_log).T[:n_k]
        if y_log is None and y0 is None:  # (k = 0: ts is the first sample)
            y_first = cl.outputs(np.vstack([ts[None, :], ts_log]), prm, True)
            y0, y_log = y_first[:1], y_first[1:]
        elif y_log is None:  # states only: the chunk's task outputs in one more C call
            y_log = cl.outputs(ts_log, prm, True)
        else:  # (the virtual machine's chunk computes every output: task's are the first)
            y_log = np.asarray(y_log).T[:n_k, :3 * loop.model.nx if task else None]
        crossed = _first_divergence(ts_log, y_log, loop.model.nq, state_bound, rate_bound)
        if crossed is not None and opt.split and fallback is None:
            # Perhaps the kept matrix, not the loop or the step: redo this chunk from its
            # start with a fresh matrix every step, its samples dropped.
            fallback = float(ts[0])
            warnings.warn(f"newton_reuse = {opt.newton_reuse} diverged ({crossed[1]}) at t = "
                          f"{ts_log[crossed[0], 0]:.6g} s; running on from t = {fallback:.6g}"
                          " s with a fresh Newton matrix every step (newton_reuse = 1)",
                          RuntimeWarning, stacklevel=2)
            continue
        if crossed is not None:
            failure = crossed[0]
            ts_rows.append(ts_log[:failure])
            y_rows.append(y_log[:failure])
            break
        if stopped:  # adaptive, not diverged: the step size or the step count gave out
            too_small = (t_reached, "step size too small" if st["status"] == 2 else
                         f"more than the {MAX_STEPS:.0e} steps a run may take")
            ts_rows.append(ts_log)
            y_rows.append(y_log)
            failure = ts_log.shape[0]
            break
        ts_rows.append(ts_log)
        y_rows.append(y_log)
        ts = ts_log[-1]
        if progress:
            _progress(label, (k + 1) / n_chunks, t_start)
        k += 1
    wall = time.perf_counter() - t_start
    if y0 is None:
        y0 = cl.outputs(ts_rows[0][0], prm, task)
    tsa = np.vstack(ts_rows)[: n_logs + 1]
    ya = np.vstack([y0, *y_rows])[: n_logs + 1]
    result = result_from_log(loop, tsa, ya, outputs)
    result.meta.update({"controller": loop.controller.kind, "method": opt.method,
                        "dt": opt.dt, "newton_iters": opt.newton_iters,
                        "newton_reuse": opt.newton_reuse, "newton_reuse_fallback_s": fallback,
                        "control_rate": opt.control_rate, "log_dt": opt.log_dt,
                        "wall_time_s": wall, "compiled": cl.build is not None,
                        "outputs": outputs,
                        "steps": int(round(result.t[-1] / opt.dt)),
                        "actuation": loop.actuation})
    if opt.adaptive:
        # dt is only the first step: the counts are the driver's own
        result.meta.update({"steps": stats.get("accepted", 0), "rtol": opt.rtol,
                            "atol": opt.atol, "h_max": opt.h_max,
                            "rejected_steps": stats.get("rejected", 0),
                            "newton_failures": stats.get("newton_failures", 0),
                            "rhs_calls": stats.get("rhs_calls", 0),
                            "jacobian_calls": stats.get("jacobian_calls", 0),
                            "factorizations": stats.get("factorizations", 0)})
    if loop.allocation is not None:
        nt = loop.n_tendons
        bounds = prm[prm.size - 2 * nt:]
        # JSON has no infinity: an absent bound is null
        result.meta.update({k: [None if not np.isfinite(v) else float(v) for v in b]
                            for k, b in (("f_min", bounds[:nt]), ("f_max", bounds[nt:]))})
    if failure is not None:
        if progress:
            sys.stderr.write("\n")
        # The loop integrates xi; say the state in the paper's (theta, phi), as documented.
        q_last, qd_last = result.q[-1], result.qd[-1]
        if too_small is not None:
            raise SimulationDiverged(
                f"simulation stopped: {too_small[1]} at t = {too_small[0]:.6g} s "
                f"({loop.controller.kind}, {opt.method}, rtol = {opt.rtol:g}, atol = "
                f"{opt.atol:g}); last sample at t = {result.t[-1]:.6g} s, q = "
                f"{np.array2string(q_last, precision=4)}; try looser rtol/atol",
                float(result.t[-1]), np.concatenate([q_last, qd_last, result.z[-1]]), result)
        _, bound, what = crossed
        raise SimulationDiverged(
            f"simulation diverged after t = {result.t[-1]:.6g} s ({loop.controller.kind}, "
            + (f"{opt.method}, rtol = {opt.rtol:g}" if opt.adaptive else
               f"{opt.method}, dt = {opt.dt:g} s") + f"; {bound}): {what}; last finite state q = "
            f"{np.array2string(q_last, precision=4)}, qd = "
            f"{np.array2string(qd_last, precision=4)}; "
            + ("try a smaller dt or the sdirk3 integrator" if opt.method == "rk4"
               else "try a tighter rtol" if opt.adaptive
               else f"the fresh-matrix retry (newton_reuse = 1 from t = {fallback:.6g} s, "
                    f"after newton_reuse = {opt.newton_reuse} diverged) also diverged: not "
                    "the kept matrix; try a smaller dt or more newton_iters" if opt.split
               else "try a smaller dt or more newton_iters")
            # no step size tames a closed loop that is itself unstable
            + ("; or the closed loop itself is unstable (gains, control rate)"
               if "rate_bound" in bound else ""), float(result.t[-1]),
            np.concatenate([q_last, qd_last, result.z[-1]]), result)
    return result


__all__ = ["Reference", "ClosedLoop", "build_loop", "SimOptions", "CompiledLoop", "actuated",
           "TensionAllocation",
           "chunk_function", "compile_loop", "library_key", "build_announced", "LIBRARY_NAME",
           "SimResult",
           "SimulationDiverged", "simulate", "RATE_BOUND", "OUTPUTS",
           "switch_segments", "cvodes_integrators", "run_integrators", "reference_solution"]
