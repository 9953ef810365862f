"""Closed-loop simulation: robot + controller + environment, compiled and stepped in C.

A :class:`ClosedLoop` is the symbolic system (built once); :func:`compile_loop`
generates and builds its multi-step function; :func:`simulate` calls it in
chunks of thousands of steps (one C call each), checks each chunk for
divergence and returns a :class:`SimResult`.

Runtime parameters ``P`` of the compiled loop: robot ``p``, environment
(wall stiffnesses, positions, switch times), reference and controller gains,
so none of those needs a rebuild; the step size ``h`` is an input too.
"""

from __future__ import annotations

import csv
import ctypes
import hashlib
import json
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import casadi as ca
import numpy as np

from . import codegen
from .compiled import CompiledFunction
from .controllers import ControlContext, Controller
from .environment import Environment
from .integrators import METHODS, multistep, step_function
from .model import Model, as_vector


@dataclass(frozen=True)
class Reference:
    """Desired task-space path ``x_d(t) = X(q_start + q_rate t) + offset``.

    Parameters
    ----------
    q_start : array (2n,)
        Configuration of the path at t = 0 [rad].
    q_rate : array (2n,)
        Its rate [rad/s] (default zeros: a fixed target).
    offset : array (3n,)
        Added to the path [m] (default zeros); a nonzero offset puts the
        target off the robot's reachable set, as a compliance set-point
        behind a wall is.
    """

    q_start: tuple[float, ...]
    q_rate: tuple[float, ...] | None = None
    offset: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        qs = np.asarray(self.q_start, dtype=float).ravel()
        rate = np.zeros_like(qs) if self.q_rate is None else \
            np.asarray(self.q_rate, dtype=float).ravel()
        off = np.zeros(qs.size // 2 * 3) if self.offset is None else \
            np.asarray(self.offset, dtype=float).ravel()
        if rate.shape != qs.shape:
            raise ValueError(f"Reference.q_rate must have {qs.size} entries, got {rate.size}")
        if off.size != qs.size // 2 * 3:
            raise ValueError(f"Reference.offset must have {qs.size // 2 * 3} entries, "
                             f"got {off.size}")
        if not (np.all(np.isfinite(qs)) and np.all(np.isfinite(rate))
                and np.all(np.isfinite(off))):
            raise ValueError("Reference.q_start, q_rate and offset must be finite")
        object.__setattr__(self, "q_start", tuple(qs.tolist()))
        object.__setattr__(self, "q_rate", tuple(rate.tolist()))
        object.__setattr__(self, "offset", tuple(off.tolist()))

    def param_vector(self) -> np.ndarray:
        return np.array(self.q_start + self.q_rate + self.offset)


@dataclass(frozen=True)
class ClosedLoop:
    """Robot, controller, environment and reference as one symbolic system.

    Attributes
    ----------
    model : Model
    controller : Controller
    environment : Environment
    reference : Reference
    functions : Mapping[str, casadi.Function]
        ``rhs(t, s, u, P)`` (continuous closed loop, ``u`` an unused scalar),
        ``plant(t, s_plant, tau, P)``, ``control(t, s, P) -> (tau, zdot)`` and
        ``outputs(t, s, P) -> (x, x_d, f_ext, tau)``.  ``s = [q; qd; z]``.
    """

    model: Model
    controller: Controller
    environment: Environment
    reference: Reference
    functions: Mapping[str, ca.Function] = field(repr=False)

    @property
    def ns(self) -> int:
        """State size: q, qd and the controller state."""
        return 2 * self.model.nq + self.controller.n_states

    @property
    def gain_names(self) -> list[str]:
        return list(self.controller.gains(self.model.nx))

    def param_vector(self) -> np.ndarray:
        """``P = [p, environment, reference, gains]`` at the loop's own values."""
        gains = self.controller.gains(self.model.nx)
        return np.concatenate([self.model.p, self.environment.param_vector(),
                               self.reference.param_vector(),
                               *[gains[k].ravel() for k in gains]])

    def initial_state(self, q0: Sequence[float], qd0: Sequence[float] | None = None) -> np.ndarray:
        """``s0 = [q0; qd0; z0]``."""
        q = as_vector("q0", q0, self.model.nq)
        qd = np.zeros(self.model.nq) if qd0 is None else as_vector("qd0", qd0, self.model.nq)
        return np.concatenate([q, qd, self.controller.initial_state()])

    def structure_digest(self) -> str:
        """Hash of what the generated code depends on (not the runtime values)."""
        h = hashlib.sha256()
        h.update(self.model.fingerprint.encode())
        h.update(repr(_structure(self.controller, self.environment, self.model.nx)).encode())
        return h.hexdigest()


def _structure(controller: Controller, environment: Environment, nx: int) -> tuple:
    """What the symbolic loop depends on besides the model: not gains, positions or times."""
    inner = getattr(controller, "inner", None)
    return (type(controller).__name__, getattr(controller, "component", None),
            None if inner is None else _structure(inner, Environment(), nx),
            tuple((k, v.size) for k, v in controller.gains(nx).items()),
            tuple((w.component, len(w.positions), w.unilateral) for w in environment.walls))


#: Symbolic loops by (model, structure): gains and positions are runtime
#: parameters, so a loop is built once per structure (building one with cse
#: takes a quarter of a second).
_LOOPS: dict = {}


def build_loop(model: Model, controller: Controller, environment: Environment,
               reference: Reference) -> ClosedLoop:
    """Assemble the closed-loop functions symbolically (once).

    Raises
    ------
    ValueError
        On a wall on a component the robot does not have, a controller whose
        contact component has no wall, or gains of the wrong size.
    """
    if not isinstance(controller, Controller):
        raise ValueError(f"controller must be a Controller, got {controller!r}")
    n, nq, nx = model.n_sections, model.nq, model.nx
    environment.check(nx)
    if len(reference.q_start) != nq:
        raise ValueError(f"Reference.q_start must have {nq} entries for {n} section(s), "
                         f"got {len(reference.q_start)}")
    comp = getattr(controller, "component", None)
    if comp is not None and not 0 <= comp < nx:
        raise ValueError(f"{type(controller).__name__}.component = {comp}, but the task "
                         f"space has {nx} components (0..{nx - 1})")
    gains = controller.gains(nx)
    key = (id(model), model.fingerprint, _structure(controller, environment, nx))
    cached = _LOOPS.get(key)
    if cached is not None:
        return ClosedLoop(model=model, controller=controller, environment=environment,
                          reference=reference, functions=cached)
    nz = controller.n_states
    n_env = environment.n_params

    t = ca.SX.sym("t")
    s = ca.SX.sym("s", 2 * nq + nz)
    q, qd, z = s[:nq], s[nq:2 * nq], s[2 * nq:]
    sizes = [model.np, n_env, 2 * nq + nx] + [gains[k].size for k in gains]
    prm = ca.SX.sym("P", int(sum(sizes)))
    parts = ca.vertsplit(prm, list(np.concatenate([[0], np.cumsum(sizes)]).astype(int)))
    p, env_p, ref_p = parts[0], parts[1], parts[2]
    g_sym = dict(zip(gains, parts[3:]))

    f_fun = model.functions["fk"]
    q_path = ref_p[:nq] + ref_p[nq:2 * nq] * t
    x_d = f_fun(q_path, p) + ref_p[2 * nq:]
    x = f_fun(q, p)
    f_ext = environment.force(x, t, env_p)
    ctx = ControlContext(model=model, t=t, q=q, qd=qd, z=z, p=p, f_ext=f_ext,
                         walls=environment.symbolic(env_p, t), x_d=x_d)
    tau, zdot = controller.law(ctx, g_sym, x_d)
    if zdot.numel() != nz:
        raise ValueError(f"{type(controller).__name__}.law returned {zdot.numel()} state "
                         f"derivatives for {nz} states")
    fd = model.functions["forward_dynamics"]
    qdd = fd(q, qd, tau, f_ext, p)
    # The held input u of the continuous loop is an unused scalar: CasADi's code
    # generator mishandles zero-sized inputs inside fold/mapaccum.
    empty = ca.SX.sym("u", 1)
    tau_in = ca.SX.sym("tau", nq)
    sp = ca.SX.sym("s_plant", 2 * nq)
    x_p = f_fun(sp[:nq], p)
    f_p = environment.force(x_p, t, env_p)
    qdd_p = fd(sp[:nq], sp[nq:], tau_in, f_p, p)
    def fn(name, ins, outs, names_in, names_out):  # noqa: ANN001
        # cse merges what the controller and the dynamics both compute (G, J, M):
        # a quarter to a half fewer instructions.
        return ca.Function(name, ins, [ca.cse(o) for o in outs], names_in, names_out)

    fns = {
        "rhs": fn("rhs", [t, s, empty, prm], [ca.vertcat(qd, qdd, zdot)],
                  ["t", "s", "u", "P"], ["sdot"]),
        "plant": fn("plant", [t, sp, tau_in, prm], [ca.vertcat(sp[nq:], qdd_p)],
                    ["t", "s", "u", "P"], ["sdot"]),
        "control": fn("control", [t, s, prm], [tau, zdot], ["t", "s", "P"], ["tau", "zdot"]),
        "outputs": fn("outputs", [t, s, prm], [x, x_d, f_ext, tau], ["t", "s", "P"],
                      ["x", "x_d", "f_ext", "tau"]),
    }
    _LOOPS[key] = fns
    return ClosedLoop(model=model, controller=controller, environment=environment,
                      reference=reference, functions=fns)


# ---------------------------------------------------------------------------- options
@dataclass(frozen=True)
class SimOptions:
    """How to integrate.

    Parameters
    ----------
    dt : float
        Integrator step [s].
    method : str
        ``"sdirk3"`` (default, L-stable), ``"rk4"`` or ``"euler"``.
    newton_iters : int
        Newton iterations per implicit stage.
    log_dt : float
        Sampling interval of the result [s], a multiple of ``dt`` (and of the
        control period in sampled mode).
    control_rate : float or None
        None: continuous-time control.  A rate [Hz]: the controller is evaluated
        at ``1/control_rate`` ticks (a multiple of ``dt``) and its torque held in
        between (zero-order hold); its own state is updated by forward Euler at
        the ticks, as a real digital controller would.
    chunk : int
        Log samples per compiled call (a progress and divergence check each).
    """

    dt: float = 1e-3
    method: str = "sdirk3"
    newton_iters: int = 2
    log_dt: float = 1e-2
    control_rate: float | None = None
    chunk: int = 250

    def __post_init__(self) -> None:
        if not (isinstance(self.dt, (int, float)) and np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"SimOptions.dt must be > 0, got {self.dt!r}")
        if self.method not in METHODS:
            raise ValueError(f"SimOptions.method: unknown integrator {self.method!r}; "
                             f"choose one of {sorted(METHODS)}")
        if not (np.isfinite(self.log_dt) and self.log_dt > 0):
            raise ValueError(f"SimOptions.log_dt must be > 0, got {self.log_dt!r}")
        if self.control_rate is not None and not (np.isfinite(self.control_rate)
                                                  and self.control_rate > 0):
            raise ValueError(f"SimOptions.control_rate must be > 0 Hz, got {self.control_rate!r}")
        _ratio("log_dt", self.log_dt, self.tick)
        if self.control_rate is not None:
            _ratio("1/control_rate", 1.0 / self.control_rate, self.dt)
        if isinstance(self.chunk, bool) or not isinstance(self.chunk, int) or self.chunk < 1:
            raise ValueError(f"SimOptions.chunk must be an integer >= 1, got {self.chunk!r}")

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


# --------------------------------------------------------------------------- compiling
@dataclass(frozen=True)
class CompiledLoop:
    """A closed loop's compiled chunk function and how it was built."""

    loop: ClosedLoop
    options: SimOptions
    chunk: Callable[..., list[np.ndarray]]
    build: codegen.BuildResult | None


def chunk_function(loop: ClosedLoop, options: SimOptions) -> ca.Function:
    """``chunk(ts, P, h) -> (ts_log (1+ns, chunk), y_log (ny, chunk))``: many log samples.

    Each log sample advances ``ticks_per_log`` ticks; a tick is one integrator
    step (continuous control) or ``substeps`` plant steps with the torque held.
    """
    fns = loop.functions
    ns, nq = loop.ns, loop.model.nq
    prm = ca.MX.sym("P", fns["rhs"].sparsity_in(3))
    h = ca.MX.sym("h")
    ts = ca.MX.sym("ts", ns + 1)
    if options.control_rate is None:
        step = step_function(fns["rhs"], options.method, options.newton_iters)
        tick = step(ts, ca.MX(0.0), prm, h)
    else:
        plant = multistep(step_function(fns["plant"], options.method, options.newton_iters,
                                        "plant_step"), options.substeps, "plant_hold")
        tau, zdot = fns["control"](ts[0], ts[1:], prm)
        plant_ts = plant(ts[:1 + 2 * nq], tau, prm, h)
        tick = ca.vertcat(plant_ts, ts[1 + 2 * nq:] + options.substeps * h * zdot)
    tick_f = ca.Function("tick", [ts, ca.MX.sym("u", 1), prm, h],
                         [tick], ["ts", "u", "P", "h"], ["ts_next"])
    block = multistep(tick_f, options.ticks_per_log, "block")
    ts_b = ca.MX.sym("ts", ns + 1)
    nxt = block(ts_b, ca.MX(0.0), prm, h)
    outs = fns["outputs"](nxt[0], nxt[1:], prm)
    sample = ca.Function("sample", [ts_b, prm, h], [nxt, ca.vertcat(*outs)])
    acc = sample.mapaccum("acc", options.chunk)
    ts0 = ca.MX.sym("ts0", ns + 1)
    ts_log, y_log = acc(ts0, ca.repmat(prm, 1, options.chunk), ca.repmat(h, 1, options.chunk))
    return ca.Function("chunk", [ts0, prm, h], [ts_log, y_log], ["ts0", "P", "h"],
                       ["ts_log", "y_log"])


def compile_loop(loop: ClosedLoop, options: SimOptions = SimOptions(), *,
                 compiled: bool = True, build_dir: str | Path | None = None) -> CompiledLoop:
    """Generate and build (cached) the loop's chunk function.

    With ``compiled=False`` (or no C compiler) the chunk runs on CasADi's
    virtual machine: the same numbers, slower.
    """
    fn = chunk_function(loop, options)
    if compiled:
        name = f"contirobot_{loop.controller.kind}_{options.method}"
        try:
            code = codegen.generate({"chunk": fn}, name,
                                    f"closed loop, {loop.controller.kind}, {options.method}",
                                    {"chunk": "advance the closed loop by chunk log samples"})
            res = codegen.build(code, build_dir)
        except codegen.CompilerNotFound as exc:
            warnings.warn(f"{exc}; simulating on CasADi's virtual machine", RuntimeWarning,
                          stacklevel=2)
        else:
            direct = CompiledFunction(ctypes.CDLL(str(res.library)), f"{name}_chunk")
            return CompiledLoop(loop, options, direct, res)

    def vm(ts0, prm, h):  # noqa: ANN001
        return [np.array(o) for o in fn.call([ts0, prm, h])]

    return CompiledLoop(loop, options, vm, None)


# ----------------------------------------------------------------------------- results
@dataclass
class SimResult:
    """Time series of a closed-loop run, with metrics.

    Attributes
    ----------
    t : (N,) [s]
    q, qd : (N, 2n) [rad], [rad/s]
    z : (N, n_z) controller state
    x, x_d : (N, 3n) [m] task-space position and reference
    f_ext : (N, 3n) [N] force on the environment
    tau : (N, 2n) [N m] generalised control force (at the sample instants)
    metrics : dict
    meta : dict
        Controller, gains, integrator, timing.
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    z: np.ndarray
    x: np.ndarray
    x_d: np.ndarray
    f_ext: np.ndarray
    tau: np.ndarray
    metrics: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    SERIES = ("t", "q", "qd", "z", "x", "x_d", "f_ext", "tau")

    def save_npz(self, path: str | Path) -> Path:
        """Save the series, metrics and metadata to ``path`` (.npz)."""
        path = Path(path)
        np.savez_compressed(path, **{k: getattr(self, k) for k in self.SERIES},
                            metrics=json.dumps(self.metrics), meta=json.dumps(self.meta))
        return path

    @classmethod
    def load_npz(cls, path: str | Path) -> "SimResult":
        """Read a result written by :meth:`save_npz`."""
        with np.load(path) as d:
            return cls(**{k: d[k] for k in cls.SERIES}, metrics=json.loads(str(d["metrics"])),
                       meta=json.loads(str(d["meta"])))

    def save_csv(self, path: str | Path) -> Path:
        """One row per sample: t, q_i, qd_i, x_i, x_d_i, f_ext_i, tau_i."""
        path = Path(path)
        cols, data = ["t"], [self.t[:, None]]
        for name in ("q", "qd", "z", "x", "x_d", "f_ext", "tau"):
            arr = getattr(self, name)
            cols += [f"{name}_{i}" for i in range(arr.shape[1])]
            data.append(arr)
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            w.writerows(np.hstack(data).tolist())
        return path

    def plot(self, **kw):  # noqa: ANN003
        """Position and force against time (see :func:`contirobot_casadi.plotting.plot_result`)."""
        from .plotting import plot_result

        return plot_result(self, **kw)


class SimulationDiverged(RuntimeError):
    """A run produced non-finite or exploding states.

    Attributes
    ----------
    time : float
        Last time at which the state was finite [s].
    state : ndarray
        The last finite state ``[q; qd; z]``.
    partial : SimResult
        Everything computed up to that time.
    """

    def __init__(self, message: str, time: float, state: np.ndarray, partial: SimResult):
        super().__init__(message)
        self.time, self.state, self.partial = time, state, partial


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
    loop, opt = cl.loop, cl.options
    own = loop.param_vector()
    prm = own if params is None else np.asarray(params, dtype=float)
    if prm.size != own.size:
        raise ValueError(f"params must have {own.size} entries, got {prm.size}")
    s0 = as_vector("s0", s0, loop.ns)
    n_logs = int(np.ceil(t_final / opt.log_dt - 1e-9))
    n_chunks = int(np.ceil(n_logs / opt.chunk))
    ts = np.concatenate([[0.0], s0])
    y0 = np.concatenate([np.array(o).ravel() for o in
                         loop.functions["outputs"](0.0, s0, prm)])
    ts_rows, y_rows = [ts[None, :]], [y0[None, :]]
    label = progress if isinstance(progress, str) else "simulating"
    t_start = time.perf_counter()
    failure = None
    for k in range(n_chunks):
        ts_log, y_log = cl.chunk(ts, prm, opt.dt)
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
    result = _result(loop, tsa, ya)
    result.meta.update({"controller": loop.controller.kind, "method": opt.method,
                        "dt": opt.dt, "newton_iters": opt.newton_iters,
                        "control_rate": opt.control_rate, "log_dt": opt.log_dt,
                        "wall_time_s": wall, "compiled": cl.build is not None,
                        "steps": int(round(result.t[-1] / opt.dt))})
    if failure is not None:
        if progress:
            sys.stderr.write("\n")
        last = tsa[-1]
        raise SimulationDiverged(
            f"simulation diverged after t = {last[0]:.6g} s ({loop.controller.kind}, "
            f"{opt.method}, dt = {opt.dt:g} s): last finite state q = "
            f"{np.array2string(last[1:1 + loop.model.nq], precision=4)}, qd = "
            f"{np.array2string(last[1 + loop.model.nq:1 + 2 * loop.model.nq], precision=4)}; "
            + ("try a smaller dt or the sdirk3 integrator" if opt.method == "rk4"
               else "try a smaller dt or more newton_iters"), float(last[0]), last[1:], result)
    return result


def _result(loop: ClosedLoop, ts: np.ndarray, y: np.ndarray) -> SimResult:
    nq, nx = loop.model.nq, loop.model.nx
    s = ts[:, 1:]
    cuts = np.cumsum([nx, nx, nx])
    x, x_d, f_ext, tau = np.split(y, cuts, axis=1)
    return SimResult(t=ts[:, 0], q=s[:, :nq], qd=s[:, nq:2 * nq], z=s[:, 2 * nq:], x=x,
                     x_d=x_d, f_ext=f_ext, tau=tau)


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
    res = _result(loop, np.hstack([grid[:, None], sa]), y)
    res.meta.update({"controller": loop.controller.kind, "method": "cvodes", "tol": tol})
    return res


__all__ = ["Reference", "ClosedLoop", "build_loop", "SimOptions", "CompiledLoop",
           "chunk_function", "compile_loop", "SimResult", "SimulationDiverged", "simulate",
           "switch_segments", "cvodes_integrators", "run_integrators", "reference_solution"]
