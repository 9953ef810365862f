"""Compiling and running a closed loop: integration options, the compiled chunk, :func:`simulate`.

:func:`compile_loop` generates and builds the loop's C library
(:mod:`contirobot_casadi.embedded`: the loop step and a C driver calling it);
:func:`simulate` calls the driver in chunks of thousands of steps (one C call
each), checks each chunk for divergence and returns a :class:`SimResult`.  The
symbolic loop is :mod:`contirobot_casadi.loop`; the CVODES reference is
:mod:`contirobot_casadi.cvodes`.  The step size, the log interval, the control
rate and the chunk length are run-time inputs of the driver: one build per
loop structure and integrator serves them all.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import casadi as ca
import numpy as np

from . import codegen, embedded
from .allocation import ACTUATIONS, TensionAllocation
from .compiled import load_build
from .drivers import AdaptiveRunner, AdaptiveSettings, LoopRunner
from .cvodes import cvodes_integrators, reference_solution, run_integrators, switch_segments
from .integrators import (ADAPTIVE, METHODS, REUSABLE, multistep, split_step_functions,
                          step_function)
from .loop import ClosedLoop, Reference, build_loop
from .model import as_vector
from .results import SimResult, SimulationDiverged, result_from_log


@dataclass(frozen=True)
class SimOptions:
    """How to integrate.

    ``method`` and ``newton_iters`` (and whether ``control_rate`` is None, and whether
    ``newton_reuse`` > 1) are compiled into the loop's library; ``dt``, ``log_dt``, the
    rate itself, ``newton_reuse``'s value and ``chunk`` are run-time inputs, so changing
    them never recompiles.

    Parameters
    ----------
    dt : float
        Integrator step [s]; with an adaptive method, its first step.
    method : str
        ``"sdirk3"`` (default, L-stable), ``"sdirk3_id"`` (the same method solved in
        the second-order, inverse-dynamics form: integrators.step_function),
        ``"sdirk2_id"`` (a 2-stage, order-2 L-stable SDIRK in that form), ``"rk4"``,
        ``"euler"``, or ``"esdirk3"``: adaptive, L-stable, order 3 with step-size
        control to ``rtol``/``atol`` in the compiled C driver, ending a step on every
        wall switch time (continuous control and a compiled loop only).
    newton_iters : int
        Newton iterations per implicit stage.
    newton_reuse : int
        Steps (plant sub-steps in sampled mode) one Newton matrix serves: the
        compiled driver evaluates ``W^-1`` every ``newton_reuse`` steps and keeps it
        in between (simplified Newton with a stale matrix).  1 (default): every step,
        the one-function step.  > 1 builds the split step (once, whether 2 or 8: the
        value is a run-time input) with ``sdirk3``, ``sdirk3_id``, ``sdirk2_id`` or
        ``euler``; it
        saves the matrix's cost but converges more slowly, so the error grows with it
        at few ``newton_iters``, and it can make a step unstable that a fresh matrix
        keeps stable (the compliance loop at dt = 5e-3 s, one iteration: six sections
        diverge at K >= 4, eight at K >= 2; two are stable at K = 8 up to dt = 0.5 s).  The driver also refreshes the matrix after a step that makes or
        breaks a wall contact (BENCHMARKS.md, third pass).
    log_dt : float
        Sampling interval of the result [s], a multiple of ``dt`` (and of the
        control period in sampled mode); any interval with an adaptive method, whose
        samples between two steps are cubic Hermite interpolants.
    control_rate : float or None
        None: continuous-time control.  A rate [Hz]: the controller is evaluated
        at ``1/control_rate`` ticks (a multiple of ``dt``) and its torque held in
        between (zero-order hold); its own state is updated by forward Euler at
        the ticks, as a real digital controller would.
    chunk : int
        Log samples per compiled call (a progress and divergence check each).
    actuation : {"torque", "tendons"}
        ``"torque"`` (default, the paper's setting): the controller's generalised
        force acts on the robot.  ``"tendons"``: it is realised by tendon tensions
        within bounds (:mod:`contirobot_casadi.allocation`), which the result logs
        (:attr:`SimResult.tensions`); compiled into the loop.
    allocation : TensionAllocation or None
        With ``"tendons"``: the tension bounds [N] (runtime entries of ``P``, no
        rebuild); None: :class:`TensionAllocation` defaults (a pretension of
        :data:`~contirobot_casadi.allocation.DEFAULT_PRETENSION` on pull-only
        tendons, rods unbounded, no ``f_max``).
    rtol, atol : float
        Adaptive methods only: relative and absolute error tolerance per step, on
        every state entry (radians, rad/s and the controller's states alike): the
        weighted RMS norm of the local error estimate with weights
        ``atol + rtol |s_i|`` is kept <= 1.  The defaults reach 1e-4 m tip accuracy
        (against CVODES at 1e-10) in all four of the paper's loops with a margin of 4
        or more (BENCHMARKS.md, "Adaptive ESDIRK"); the error is not proportional to
        them beyond that (contacts make and break inside steps).
    h_max : float or None
        Adaptive methods only: the largest step [s] (None: no limit).
    """

    dt: float = 1e-3
    method: str = "sdirk3"
    newton_iters: int = 2
    newton_reuse: int = 1
    log_dt: float = 1e-2
    control_rate: float | None = None
    chunk: int = 250
    actuation: str = "torque"
    allocation: TensionAllocation | None = None
    rtol: float = 1e-3
    atol: float = 1e-5
    h_max: float | None = None

    def __post_init__(self) -> None:
        # Messages name the field as ``SimOptions.<field>``; the command line
        # rewrites that to the flag that sets it.
        def real(name: str) -> None:
            # Any real number type, stored as float.  A float32 is read as the decimal
            # it prints as (np.float32(1e-3) -> 0.001), which is what its writer meant:
            # its exact binary value is a multiple of nothing.
            v = getattr(self, name)
            if isinstance(v, (bool, np.bool_)) or not isinstance(
                    v, (int, float, np.integer, np.floating)):
                raise ValueError(f"SimOptions.{name} must be a number, got {v!r}")
            x = float(str(v)) if isinstance(v, np.floating) and np.finfo(v.dtype).bits < 64 \
                else float(v)
            if not (np.isfinite(x) and x > 0):
                raise ValueError(f"SimOptions.{name} must be > 0 and finite, got {v!r}")
            object.__setattr__(self, name, x)

        def integer(name: str, top: int | None) -> None:
            v = getattr(self, name)
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) \
                    or v < 1 or (top is not None and v > top):
                raise ValueError(f"SimOptions.{name} must be a whole number "
                                 + (f"from 1 to {top}" if top else ">= 1") + f", got {v!r}")
            object.__setattr__(self, name, int(v))

        def whole(name: str, big: float, small_name: str, small: float,
                  fix: str | None = None) -> None:
            k = round(big / small)
            if k < 1 or abs(k * small - big) > 1e-9 * big:
                lo = max(1, int(np.floor(big / small)))
                raise ValueError(f"{name} = {big:g} s must be a whole multiple of {small_name} "
                                 f"= {small:g} s: " + (fix or (
                                     f"set {name} to {lo * small:g} or {(lo + 1) * small:g} s,"
                                     f" or {small_name} to a divisor of {big:g} s")))

        real("dt")
        real("log_dt")
        real("rtol")
        real("atol")
        if self.h_max is not None:
            real("h_max")
        if self.control_rate is not None:
            real("control_rate")
        # The compiled step unrolls the Newton iterations: code and compile time grow
        # with them.  Two converge at the default steps; 20 is far beyond any use.
        integer("newton_iters", 20)
        integer("newton_reuse", None)
        integer("chunk", None)
        if self.actuation not in ACTUATIONS:
            raise ValueError(f"SimOptions.actuation must be one of {list(ACTUATIONS)}, got "
                             f"{self.actuation!r}")
        if self.allocation is not None and not isinstance(self.allocation, TensionAllocation):
            raise ValueError(f"SimOptions.allocation must be a TensionAllocation or None, got "
                             f"{self.allocation!r}")
        if self.allocation is not None and self.actuation != "tendons":
            raise ValueError("SimOptions.allocation sets tension bounds, which need "
                             "SimOptions.actuation = 'tendons'")
        if self.method not in METHODS:
            raise ValueError(f"SimOptions.method: unknown integrator {self.method!r}; "
                             f"choose one of {sorted(METHODS)}")
        if self.newton_reuse > 1 and self.method not in REUSABLE:
            raise ValueError(f"SimOptions.newton_reuse = {self.newton_reuse}: method "
                             f"{self.method!r} has no Newton matrix to keep (use one of "
                             f"{sorted(REUSABLE)}, or 1)")
        if self.method in ADAPTIVE:
            if self.control_rate is not None:
                raise ValueError(f"SimOptions.control_rate: sampled-data control needs a "
                                 f"fixed-step method, not the adaptive {self.method!r}")
            if self.rtol >= 1:
                raise ValueError(f"SimOptions.rtol must be < 1, got {self.rtol!r}")
        elif self.control_rate is None:
            whole("SimOptions.log_dt", self.log_dt, "SimOptions.dt", self.dt)
        else:
            period = "the control period 1/SimOptions.control_rate"
            whole(period, 1.0 / self.control_rate, "SimOptions.dt", self.dt,
                  f"choose SimOptions.control_rate = 1/(k SimOptions.dt), e.g. "
                  f"{1 / (self.dt * max(1, np.ceil(1 / (self.control_rate * self.dt)))):g} Hz")
            whole("SimOptions.log_dt", self.log_dt, period, 1.0 / self.control_rate)

    @property
    def tension_allocation(self) -> TensionAllocation | None:
        """The allocation the loop runs with: None for torque actuation."""
        if self.actuation == "torque":
            return None
        return TensionAllocation() if self.allocation is None else self.allocation

    @property
    def adaptive(self) -> bool:
        """Whether the method controls its own step size (:data:`~.integrators.ADAPTIVE`)."""
        return self.method in ADAPTIVE

    @property
    def split(self) -> bool:
        """Whether the library has the split Newton step (``newton_reuse > 1``)."""
        return self.newton_reuse > 1

    @property
    def tick(self) -> float:
        """The period of one step of the compiled loop: dt, or the control period."""
        return self.dt if self.control_rate is None else 1.0 / self.control_rate

    @property
    def substeps(self) -> int:
        """Integrator steps per control tick (1 in continuous mode)."""
        return 1 if self.control_rate is None else _ratio("1/control_rate", self.tick, self.dt)

    @property
    def ticks_per_log(self) -> int:
        return _ratio("log_dt", self.log_dt, self.tick)


def _ratio(name: str, big: float, small: float) -> int:
    k = round(big / small)
    if k < 1 or abs(k * small - big) > 1e-9 * big:
        raise ValueError(f"{name} = {big!r} s must be a whole multiple of {small!r} s")
    return int(k)


@dataclass(frozen=True)
class CompiledLoop:
    """A closed loop's compiled chunk function and how it was built.

    ``chunk(ts0, P, h, n_log=None, state_bound=inf) -> (ts_log, y_log)``
    advances ``n_log`` log samples (default ``options.chunk``) from
    ``ts0 = [t; s]``; compiled, it stops after the first diverged sample.
    With an adaptive method ``chunk`` is None and ``adaptive`` the driver
    (:class:`~contirobot_casadi.drivers.AdaptiveRunner`); compiled with a fixed step,
    ``driver`` is the :class:`~contirobot_casadi.drivers.LoopRunner` ``chunk`` calls.
    """

    loop: ClosedLoop
    options: SimOptions
    chunk: Callable[..., list[np.ndarray]] | None
    build: codegen.BuildResult | None
    adaptive: AdaptiveRunner | None = None
    driver: LoopRunner | None = None


def chunk_function(loop: ClosedLoop, options: SimOptions) -> ca.Function:
    """``chunk(ts, P, h) -> (ts_log (1+ns, chunk), y_log (ny, chunk))``: many log samples.

    Each log sample advances ``ticks_per_log`` ticks; a tick is one integrator
    step (continuous control) or ``substeps`` plant steps with the torque held.
    This CasADi formulation (fold and mapaccum, counts fixed) runs on the
    virtual machine; the compiled loop runs the C driver of
    :mod:`contirobot_casadi.embedded` instead, whose counts are run-time inputs.
    With ``newton_reuse > 1`` the Newton matrix and its age ride along with the
    state, refreshed on the chunk's first step and every ``newton_reuse`` steps
    (plant sub-steps) after it, as the driver does in each call.
    """
    if options.split:
        return _split_chunk_function(loop, options)
    fns = loop.functions
    ns, nq = loop.ns, loop.model.nq
    prm = ca.MX.sym("P", fns["rhs"].sparsity_in(3))
    h = ca.MX.sym("h")
    ts = ca.MX.sym("ts", ns + 1)
    if options.control_rate is None:
        step = step_function(fns["rhs"], options.method, options.newton_iters,
                             implicit=fns["implicit"])
        tick = step(ts, ca.MX(0.0), prm, h)
    else:
        plant = multistep(step_function(fns["plant"], options.method, options.newton_iters,
                                        "plant_step", implicit=fns["plant_implicit"]),
                          options.substeps, "plant_hold")
        tau, zdot = fns["control"](ts[0], ts[1:], prm)
        plant_ts = plant(ts[:1 + 2 * nq], tau, prm, h)
        tick = ca.vertcat(plant_ts, ts[1 + 2 * nq:] + options.substeps * h * zdot)
    tick_f = ca.Function("tick", [ts, ca.MX.sym("u", 1), prm, h],
                         [tick], ["ts", "u", "P", "h"], ["ts_next"])
    return _chunk_of_ticks(loop, options, tick_f, ns + 1)


def _chunk_of_ticks(loop: ClosedLoop, options: SimOptions, tick_f: ca.Function,
                    n_carry: int) -> ca.Function:
    """The chunk of :func:`chunk_function` from one tick on a carried vector whose first
    ``1 + ns`` entries are ``[t; s]`` (the rest: what else a tick hands to the next)."""
    ns = loop.ns
    prm = ca.MX.sym("P", loop.functions["rhs"].sparsity_in(3))
    h = ca.MX.sym("h")
    block = multistep(tick_f, options.ticks_per_log, "block")
    ts_b = ca.MX.sym("ts", n_carry)
    nxt = block(ts_b, ca.MX(0.0), prm, h)
    outs = loop.functions["outputs"](nxt[0], nxt[1:1 + ns], prm)
    sample = ca.Function("sample", [ts_b, prm, h], [nxt, ca.vertcat(*outs)])
    acc = sample.mapaccum("acc", options.chunk)
    ts0 = ca.MX.sym("ts0", ns + 1)
    start = ca.vertcat(ts0, ca.MX.zeros(n_carry - ns - 1))  # age 0: a fresh matrix first
    ts_log, y_log = acc(start, ca.repmat(prm, 1, options.chunk),
                        ca.repmat(h, 1, options.chunk))
    return ca.Function("chunk", [ts0, prm, h], [ts_log[:ns + 1, :], y_log],
                       ["ts0", "P", "h"], ["ts_log", "y_log"])


def _split_chunk_function(loop: ClosedLoop, options: SimOptions) -> ca.Function:
    """:func:`chunk_function` with the Newton matrix kept over ``newton_reuse`` steps, as
    ``runtime/loop_reuse.c`` keeps it: the carried vector is ``[t; s; vec(W^-1); contact;
    age]``, the matrix and the contact code at its point evaluated (a conditional, so only
    then) when ``age`` is 0; ``age`` counts steps modulo ``newton_reuse`` and is set to 0
    by a step that ends in another contact state (:func:`embedded.contact_code`)."""
    fns = loop.functions
    ns, nq = loop.ns, loop.model.nq
    sampled = options.control_rate is not None
    rhs, implicit = (fns["plant"], fns["plant_implicit"]) if sampled else \
        (fns["rhs"], fns["implicit"])
    newton, stages = split_step_functions(rhs, options.method, options.newton_iters,
                                          implicit=implicit)
    contact = embedded.contact_code(loop)
    n_w = newton.numel_out(0)
    n = rhs.size1_in(1)  # the stepped state: s, or the plant's [xi; xid]
    prm, h = ca.MX.sym("P", rhs.sparsity_in(3)), ca.MX.sym("h")
    u = ca.MX.sym("u", rhs.sparsity_in(2))
    c = ca.MX.sym("c", n + 1 + n_w + 2)  # [t; x; vec(W^-1); contact; age]
    ts, kept, age = c[:n + 1], c[n + 1:n + 1 + n_w + 1], c[-1]
    fresh = ca.vertcat(ca.vec(newton(ts, u, prm, h)), contact(ts[0], ts[1:1 + nq], prm))
    kept = ca.if_else(age == 0, fresh, kept, True)
    nxt = stages(ts, u, prm, h, ca.reshape(kept[:n_w], newton.size_out(0)))
    changed = contact(nxt[0], nxt[1:1 + nq], prm) != kept[n_w]
    age_next = ca.if_else(changed, 0.0, ca.fmod(age + 1, options.newton_reuse))
    sub = ca.Function("substep", [c, u, prm, h], [ca.vertcat(nxt, kept, age_next)])
    carry = ca.MX.sym("carry", ns + 1 + n_w + 2)
    cts, rest = carry[:ns + 1], carry[ns + 1:]
    if sampled:
        tau, zdot = fns["control"](cts[0], cts[1:], prm)
        plant = multistep(sub, options.substeps, "plant_hold")
        out = plant(ca.vertcat(cts[:1 + 2 * nq], rest), tau, prm, h)
        tick = ca.vertcat(out[:1 + 2 * nq], cts[1 + 2 * nq:] + options.substeps * h * zdot,
                          out[1 + 2 * nq:])
    else:
        tick = sub(carry, ca.MX(0.0), prm, h)
    tick_f = ca.Function("tick", [carry, ca.MX.sym("u", 1), prm, h], [tick],
                         ["ts", "u", "P", "h"], ["ts_next"])
    return _chunk_of_ticks(loop, options, tick_f, ns + 1 + n_w + 2)


#: Loop libraries by structure: (loop structure, method, Newton iterations,
#: sampled or continuous control, split Newton step or not, build folder).  dt,
#: log_dt, control_rate, chunk and newton_reuse itself are run-time inputs of the
#: driver, so they are not in the key.
_LIBRARIES: dict = {}
_LIBRARIES_LOCK = threading.Lock()
#: Symbol prefix of the loop libraries: the names a C caller of ``contirobot
#: build`` sees (contirobot_loop_step, ...), so both run the same code.
LIBRARY_NAME = "contirobot"


def actuated(loop: ClosedLoop, options: SimOptions) -> ClosedLoop:
    """``loop`` with the actuation of ``options`` (rebuilt only if it differs; cached)."""
    alloc = options.tension_allocation
    if loop.allocation == alloc:
        return loop
    return build_loop(loop.model, loop.controller, loop.environment, loop.reference, alloc)


def library_key(loop: ClosedLoop, options: SimOptions) -> tuple:
    """What a compiled loop depends on: structure and integrator, not dt or gains."""
    return (loop.structure_digest(), options.method, options.newton_iters,
            options.control_rate is not None, options.split)


def _looks_built(out: Path, name: str) -> bool:
    """A complete build is in ``out`` (its manifest's checksum matches the library)."""
    try:
        info = json.loads((out / "manifest.json").read_text())
        lib = out / "lib" / f"lib{name}.so"
        return hashlib.sha256(lib.read_bytes()).hexdigest() == info.get("sha256")
    except (OSError, ValueError):
        return False


def build_announced(code: codegen.GeneratedCode, out_dir: Path, what: str, *,
                    announce: bool = True, stream=None, **build_options: object  # noqa: ANN001
                    ) -> codegen.BuildResult:
    """:func:`codegen.build`, saying on ``stream`` (stderr) first if it will compile.

    A fresh compile of a closed loop takes 10-40 s; a cached build is a few
    milliseconds and says nothing.
    """
    if announce and (build_options.get("force") or not _looks_built(out_dir, code.name)):
        stream = sys.stderr if stream is None else stream
        stream.write(f"compiling {what} (once; cached in {out_dir})\n")
        stream.flush()
    return codegen.build(code, out_dir, **build_options)


def compile_loop(loop: ClosedLoop, options: SimOptions = SimOptions(), *,
                 compiled: bool = True, build_dir: str | Path | None = None,
                 announce: bool | str = False) -> CompiledLoop:
    """Build (cached) the loop's C library and return its chunk runner.

    One library serves every ``dt``, ``log_dt``, ``control_rate`` and
    ``chunk`` (and every gain, wall and reference): only the structure
    (:func:`library_key`) is compiled, once per process and machine.  With
    ``compiled=False`` (or no C compiler) the chunk runs on CasADi's virtual
    machine: the same numbers, slower.  ``announce`` prints one line on stderr
    before a compile (a string names the loop in it, e.g. ``"impedance/A"``).
    The loop is given the actuation of ``options`` (:func:`actuated`): the
    returned ``CompiledLoop.loop`` is the one whose ``P`` :func:`simulate` takes.
    """
    loop = actuated(loop, options)
    if options.adaptive and not compiled:
        raise ValueError(f"SimOptions.method {options.method!r} runs only in the compiled "
                         "loop's C driver: compiled=False is not available with it")
    if compiled:
        key = library_key(loop, options) + (None if build_dir is None else str(build_dir),)
        with _LIBRARIES_LOCK:
            entry = _LIBRARIES.get(key)
            if entry is not None:  # built earlier in this process: nothing built now
                entry = (entry[0], dataclasses.replace(entry[1], cached=True, seconds=0.0))
            else:
                try:
                    entry = _build_library(loop, options, build_dir, announce)
                except codegen.CompilerNotFound as exc:
                    if options.adaptive:
                        raise ValueError(f"SimOptions.method {options.method!r} needs a C "
                                         f"compiler: {exc}") from None
                    warnings.warn(f"{exc}; simulating on CasADi's virtual machine",
                                  RuntimeWarning, stacklevel=2)
                else:
                    _LIBRARIES[key] = entry
        if entry is not None:
            runner, res = entry
            if isinstance(runner, AdaptiveRunner):
                return CompiledLoop(loop, options, None, res, runner)
            return CompiledLoop(loop, options, _driver_chunk(runner, options), res,
                                driver=runner)
    fn = chunk_function(loop, options)

    def vm(ts0, prm, h, n_log=None, state_bound=np.inf):  # noqa: ANN001
        return [np.array(o) for o in fn.call([ts0, prm, h])]

    return CompiledLoop(loop, options, vm, None)


def _build_library(loop: ClosedLoop, options: SimOptions, build_dir: str | Path | None,
                   announce: bool | str) -> tuple[LoopRunner, codegen.BuildResult]:
    sampled = options.control_rate is not None
    code = embedded.generate(LIBRARY_NAME, loop=loop, method=options.method,
                             newton_iters=options.newton_iters, sampled=sampled,
                             split=options.split)
    out = Path(build_dir) if build_dir is not None else \
        codegen.default_cache_dir() / f"loop_{loop.controller.kind}-{code.digest[:16]}"
    if isinstance(announce, str):
        label = announce
    else:
        walls = ",".join(str(w.component) for w in loop.environment.walls) or "none"
        label = f"{loop.controller.kind}/walls on {walls}"
    what = (f"the closed loop for {label} ({options.method}"
            f"{', sampled-data' if sampled else ''}{', split Newton' if options.split else ''})")
    res = build_announced(code, out, what, announce=bool(announce))
    lib = load_build(res)[1]
    if options.adaptive:
        runner = AdaptiveRunner(lib, LIBRARY_NAME, loop.ns, loop.n_outputs)
    else:
        runner = LoopRunner(lib, LIBRARY_NAME, loop.ns, loop.n_outputs, split=options.split)
    return runner, res


def _driver_chunk(runner: LoopRunner, options: SimOptions) -> Callable[..., list[np.ndarray]]:
    substeps, per_log, reuse = options.substeps, options.ticks_per_log, options.newton_reuse

    def chunk(ts0, prm, h, n_log=None, state_bound=np.inf):  # noqa: ANN001
        n = options.chunk if n_log is None else n_log
        return list(runner(ts0, prm, h, substeps, per_log, n, state_bound, reuse))

    return chunk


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


def simulate(cl: CompiledLoop, t_final: float, s0: np.ndarray, params: np.ndarray | None = None,
             *, progress: bool | str = False, state_bound: float = 1e6) -> SimResult:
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
        A state entry beyond this magnitude counts as divergence.

    Raises
    ------
    SimulationDiverged
        With the time, the last finite state and the partial result.
    """
    if not (isinstance(t_final, (int, float)) and np.isfinite(t_final) and t_final > 0):
        raise ValueError(f"t_final must be > 0, got {t_final!r}")
    if not cl.options.adaptive and t_final / cl.options.dt > MAX_STEPS:
        raise ValueError(f"t_final = {t_final!r} s is more than the {MAX_STEPS:.0e} steps a run "
                         f"may take: at most {MAX_STEPS * cl.options.dt:g} s at dt = "
                         f"{cl.options.dt:g} s")
    loop, opt = cl.loop, cl.options
    own = loop.param_vector()
    prm = own if params is None else np.asarray(params, dtype=float)
    if prm.size != own.size:
        raise ValueError(f"params must have {own.size} entries, got {prm.size}"
                         + ("" if loop.allocation is None else
                            " (the tendon-actuated loop's P ends with f_min and f_max)"))
    s0 = as_vector("s0", s0, loop.ns)
    n_logs = int(np.ceil(t_final / opt.log_dt - 1e-9))
    n_chunks = int(np.ceil(n_logs / opt.chunk))
    ts = np.concatenate([[0.0], s0])
    if cl.adaptive is not None:  # compiled: ~1 % of the virtual machine's call
        y0 = cl.adaptive.outputs(0.0, s0, prm)
    else:
        y0 = np.concatenate([np.array(o).ravel() for o in
                             loop.functions["outputs"](0.0, s0, prm)])
    ts_rows, y_rows = [ts[None, :]], [y0[None, :]]
    label = progress if isinstance(progress, str) else "simulating"
    t_start = time.perf_counter()
    failure = None
    too_small = None  # adaptive: (the time it stopped, why) when not diverged
    stats: dict[str, int] = {}
    if opt.adaptive:
        settings = AdaptiveSettings(rtol=opt.rtol, atol=opt.atol,
                                    h_max=np.inf if opt.h_max is None else opt.h_max,
                                    state_bound=state_bound)
        # The right-hand side jumps at the wall switch times: a step ends on each.
        breaks = sorted({ts_ for w in loop.environment.walls for ts_ in w.switch_times
                         if 0 < ts_ < n_logs * opt.log_dt})
        h = opt.dt
    for k in range(n_chunks):
        n_k = min(opt.chunk, n_logs - k * opt.chunk)
        if opt.adaptive:
            # the step attempts left of the run's MAX_STEPS
            left = MAX_STEPS - sum(stats.get(k, 0) for k in ("accepted", "rejected",
                                                             "newton_failures"))
            ts_log, y_log, h, t_reached, st = cl.adaptive(
                ts, prm, opt.log_dt, k * opt.chunk, n_k, h,
                dataclasses.replace(settings, max_steps=float(max(left, 1))), breaks)
            for key, v in st.items():
                stats[key] = stats.get(key, 0) + v
            if st["status"] in (2, 3):
                too_small = (t_reached, "step size too small" if st["status"] == 2 else
                             f"more than the {MAX_STEPS:.0e} steps a run may take")
                ts_rows.append(ts_log.T)
                y_rows.append(y_log.T)
                failure = ts_log.shape[1]
                break
        else:
            ts_log, y_log = cl.chunk(ts, prm, opt.dt, n_k, state_bound)
        ts_log, y_log = np.asarray(ts_log).T, np.asarray(y_log).T
        bad = ~np.isfinite(ts_log).all(axis=1) | (np.abs(ts_log[:, 1:]).max(axis=1) > state_bound) \
            | ~np.isfinite(y_log).all(axis=1)
        if bad.any():
            first = int(np.argmax(bad))
            ts_rows.append(ts_log[:first])
            y_rows.append(y_log[:first])
            failure = first
            break
        ts_rows.append(ts_log)
        y_rows.append(y_log)
        ts = ts_log[-1]
        if progress:
            _progress(label, (k + 1) / n_chunks, t_start)
    wall = time.perf_counter() - t_start
    tsa = np.vstack(ts_rows)[: n_logs + 1]
    ya = np.vstack(y_rows)[: n_logs + 1]
    result = result_from_log(loop, tsa, ya)
    result.meta.update({"controller": loop.controller.kind, "method": opt.method,
                        "dt": opt.dt, "newton_iters": opt.newton_iters,
                        "newton_reuse": opt.newton_reuse,
                        "control_rate": opt.control_rate, "log_dt": opt.log_dt,
                        "wall_time_s": wall, "compiled": cl.build is not None,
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
        raise SimulationDiverged(
            f"simulation diverged after t = {result.t[-1]:.6g} s ({loop.controller.kind}, "
            + (f"{opt.method}, rtol = {opt.rtol:g}): " if opt.adaptive else
               f"{opt.method}, dt = {opt.dt:g} s): ") + "last finite state q = "
            f"{np.array2string(q_last, precision=4)}, qd = "
            f"{np.array2string(qd_last, precision=4)}; "
            + ("try a smaller dt or the sdirk3 integrator" if opt.method == "rk4"
               else "try a tighter rtol" if opt.adaptive
               else "try newton_reuse = 1, a smaller dt or more newton_iters" if opt.split
               else "try a smaller dt or more newton_iters"), float(result.t[-1]),
            np.concatenate([q_last, qd_last, result.z[-1]]), result)
    return result


__all__ = ["Reference", "ClosedLoop", "build_loop", "SimOptions", "CompiledLoop", "actuated",
           "TensionAllocation",
           "chunk_function", "compile_loop", "library_key", "build_announced", "SimResult",
           "SimulationDiverged", "simulate",
           "switch_segments", "cvodes_integrators", "run_integrators", "reference_solution"]
