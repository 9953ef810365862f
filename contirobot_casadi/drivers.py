"""Calling a built closed-loop library's C drivers from Python (ctypes).

:mod:`contirobot_casadi.embedded` generates the drivers (``<name>_loop_run``, the fixed-step
chunk driver, and ``<name>_loop_run_adaptive``, the adaptive ESDIRK one, each with
``<name>_loop_outputs_log``); this module calls them: :class:`LoopRunner`,
:class:`AdaptiveRunner`, :class:`OutputsRunner` and the adaptive driver's options,
:class:`AdaptiveSettings`.  Every call allocates its own work arrays, so a runner may be
shared between threads.
"""

from __future__ import annotations

import ctypes
import dataclasses
from typing import Sequence

import numpy as np

#: The entries of the adaptive driver's ``opts`` array, in order.
ADAPTIVE_OPTS = ("rtol", "atol", "h_max", "state_bound", "kappa", "jac_age_max", "max_iters",
                 "predictor", "early_abort", "max_growth", "hold", "log_stops",
                 "newton_shrink", "max_steps")
#: The entries of its ``stats`` array: 0..5 are added to, ``status`` is set
#: (0 done, 1 diverged at the last sample written, 2 step size too small, 3 too many steps).
ADAPTIVE_STATS = ("accepted", "rejected", "newton_failures", "rhs_calls", "jacobian_calls",
                  "factorizations", "status")


_DPTR = ctypes.POINTER(ctypes.c_double)
_INT = ctypes.c_longlong
#: A ``double *`` argument given as the address of a numpy array (``a.ctypes.data``, an int;
#: None: NULL): half the cost of ``a.ctypes.data_as(_DPTR)``.  The caller keeps the array
#: alive (a local) for the call.
_ADDR = ctypes.c_void_p


def check_newton_reuse(newton_reuse: object, split: bool) -> int:
    """A run-time ``newton_reuse`` (steps per Newton matrix) as an int >= 1, else a
    ValueError naming it; above 1 only for a loop built with the split step."""
    if isinstance(newton_reuse, bool) or not isinstance(newton_reuse, (int, np.integer)) \
            or newton_reuse < 1:
        raise ValueError(f"newton_reuse must be an integer >= 1, got {newton_reuse!r}")
    if newton_reuse > 1 and not split:
        raise ValueError(f"newton_reuse = {newton_reuse} needs a loop built with the split "
                         "step (SimOptions.newton_reuse > 1)")
    return int(newton_reuse)


def _work_sizes(lib: ctypes.CDLL, symbol: str) -> tuple[int, int, int, int]:
    """``(n_arg, n_res, n_iw, n_w)`` of ``symbol`` (from ``<symbol>_work``), each >= 1."""
    sizes = [_INT() for _ in range(4)]
    getattr(lib, symbol + "_work")(*[ctypes.byref(s) for s in sizes])
    return tuple(max(int(s.value), 1) for s in sizes)  # type: ignore[return-value]


def _work_types(sizes: tuple[int, int, int, int]) -> tuple[type, type, type, int]:
    """The ctypes array types of the work arrays ``arg``, ``res``, ``iw`` and ``n_w``: fixed
    per runner, so made once; each call instantiates its own arrays of them."""
    n_arg, n_res, n_iw, n_w = sizes
    return _DPTR * n_arg, _DPTR * n_res, _INT * n_iw, n_w


class OutputsRunner:
    """``<name>_loop_outputs_log`` of a built loop library: the outputs of logged samples.

    Like the drivers it calls ``loop_outputs`` (every output) or ``loop_task_outputs``
    (``x, x_d, f_ext``: without the controller's torque, the one costly output) in C,
    for many samples in one call.  Every call allocates its own arrays: shareable
    between threads.

    Parameters
    ----------
    lib : ctypes.CDLL
    name : str
        The library's symbol prefix.
    ns, ny, nx : int
        State, output and task-space sizes.
    """

    def __init__(self, lib: ctypes.CDLL, name: str, ns: int, ny: int, nx: int) -> None:
        self.symbol = f"{name}_loop_outputs_log"
        fn = getattr(lib, self.symbol)
        fn.restype = ctypes.c_int
        fn.argtypes = [_INT, _ADDR, _ADDR, _INT, _ADDR, ctypes.POINTER(_DPTR),
                       ctypes.POINTER(_DPTR), ctypes.POINTER(_INT), _ADDR]
        self._fn = fn
        self._sizes = _work_sizes(lib, self.symbol)
        self._work = _work_types(self._sizes)
        n_out = getattr(lib, f"{name}_loop_outputs_n_out")
        n_out.restype = _INT
        sp = getattr(lib, f"{name}_loop_outputs_sparsity_out")
        sp.restype, sp.argtypes = ctypes.POINTER(_INT), [_INT]
        # each output is a dense column (its sparsity starts nrow, ncol): consecutive in y
        blocks = [int(sp(j)[0]) * int(sp(j)[1]) for j in range(int(n_out()))]
        if sum(blocks) != ny or blocks[:3] != [nx] * 3:
            raise RuntimeError(f"loop_outputs has blocks {blocks}, expected {ny} entries "
                               f"starting with x, x_d, f_ext of {nx}")
        self.ns, self.ny, self.nx = ns, ny, nx

    def __call__(self, ts_log: np.ndarray, params: np.ndarray, task: bool = False
                 ) -> np.ndarray:
        """The outputs at the rows ``[t; s]`` of ``ts_log`` (n, 1+ns): (n, ny), or with
        ``task`` (n, 3 nx), the rows ``[x; x_d; f_ext]``."""
        ts_log = np.ascontiguousarray(np.atleast_2d(ts_log), dtype=float)
        if ts_log.shape[1] != self.ns + 1:
            raise ValueError(f"ts_log must have {self.ns + 1} columns [t; s], got "
                             f"{ts_log.shape[1]}")
        params = np.ascontiguousarray(params, dtype=float)
        n = ts_log.shape[0]
        y = np.empty((n, 3 * self.nx if task else self.ny))
        arg_t, res_t, iw_t, n_w = self._work
        w = np.empty(n_w)
        rc = self._fn(n, ts_log.ctypes.data, params.ctypes.data, int(bool(task)), y.ctypes.data,
                      arg_t(), res_t(), iw_t(), w.ctypes.data)
        if rc:
            raise RuntimeError(f"{self.symbol} returned an error ({rc})")
        return y


class LoopRunner:
    """The driver ``<name>_loop_run`` of a built library, called through ctypes.

    Every call allocates its own work and output arrays (a few kB, once per
    chunk of thousands of steps), so one runner may be called from several
    threads at once.

    Parameters
    ----------
    lib : ctypes.CDLL
    name : str
        The library's symbol prefix.
    ns, ny : int
        State and output sizes.
    split : bool
        The library has the split step and ``<name>_loop_run_reuse``
        (``SimOptions.newton_reuse > 1``), which the runner then calls.
    """

    def __init__(self, lib: ctypes.CDLL, name: str, ns: int, ny: int,
                 split: bool = False) -> None:
        self.symbol = f"{name}_loop_run" + ("_reuse" if split else "")
        self.split = split
        fn = getattr(lib, self.symbol)
        fn.restype = ctypes.c_int
        fn.argtypes = ([_ADDR, _ADDR, ctypes.c_double, _INT, _INT, _INT, ctypes.c_double]
                       + ([_INT] if split else [])
                       + [_ADDR, _ADDR, ctypes.POINTER(_DPTR), ctypes.POINTER(_DPTR),
                          ctypes.POINTER(_INT), _ADDR])
        self._fn = fn
        self._sizes = _work_sizes(lib, self.symbol)
        self._work = _work_types(self._sizes)
        self.ns, self.ny = ns, ny

    def __call__(self, ts0: np.ndarray, params: np.ndarray, h: float, substeps: int,
                 ticks_per_log: int, n_log: int, state_bound: float = np.inf,
                 newton_reuse: int = 1, outputs: bool = True
                 ) -> tuple[np.ndarray, np.ndarray | None]:
        """``(ts_log (1+ns, n), y_log (ny, n))``, ``n <= n_log`` (fewer: the last diverged).

        ``newton_reuse``: the steps (plant sub-steps) one Newton matrix serves, counted
        from this call's first step; > 1 needs a split library.  ``outputs=False``:
        states only (``loop_outputs`` is not called; ``y_log`` None).
        """
        newton_reuse = check_newton_reuse(newton_reuse, self.split)
        ts0 = np.ascontiguousarray(ts0, dtype=float)
        params = np.ascontiguousarray(params, dtype=float)
        ts_log = np.empty((n_log, self.ns + 1))
        y_log = np.empty((n_log, self.ny)) if outputs else None
        arg_t, res_t, iw_t, n_w = self._work
        w = np.empty(n_w)
        n = self._fn(ts0.ctypes.data, params.ctypes.data, float(h),
                     int(substeps), int(ticks_per_log), int(n_log), float(state_bound),
                     *([int(newton_reuse)] if self.split else []),
                     ts_log.ctypes.data, y_log.ctypes.data if outputs else None,
                     arg_t(), res_t(), iw_t(), w.ctypes.data)
        if n < 0:
            raise RuntimeError(f"{self.symbol} returned an error ({n})")
        return ts_log[:n].T, (y_log[:n].T if outputs else None)


@dataclasses.dataclass(frozen=True)
class AdaptiveSettings:
    """What the adaptive driver's ``opts`` carry (:data:`ADAPTIVE_OPTS`).

    ``kappa`` is the Newton stop (the estimated error left after an iteration, in
    the weighted norm whose 1 is the error tolerance), ``jac_age_max`` the accepted
    steps a Jacobian is kept at most, ``max_iters`` the Newton iterations per stage
    at most, ``predictor`` a stage's first iterate (0: the explicit part, 1: the
    previous stage's slope held, 2: the last two stages' slopes extrapolated in
    ``c``), ``early_abort`` 1 gives up a Newton solve as soon as its rate says it will
    not converge in ``max_iters``, ``max_growth`` bounds the step's growth factor, a
    factor within ``[1, hold]`` keeps the step (and its factorisation), and
    ``log_stops`` 1 ends a step on every log sample instead of interpolating, and a
    Newton failure with a fresh Jacobian multiplies the step by ``newton_shrink``;
    ``max_steps`` bounds the step attempts of one call (then ``status`` 3).
    The defaults are the measured best on the paper's four loops (BENCHMARKS.md,
    "Adaptive ESDIRK").
    """

    rtol: float = 1e-3
    atol: float = 1e-5
    h_max: float = np.inf
    state_bound: float = np.inf
    kappa: float = 0.1
    jac_age_max: int = 20
    max_iters: int = 5
    predictor: int = 2
    early_abort: int = 0
    max_growth: float = 3.0
    hold: float = 1.2
    log_stops: int = 0
    newton_shrink: float = 0.25
    max_steps: float = 1e8

    def vector(self) -> np.ndarray:
        return np.array([float(getattr(self, k)) for k in ADAPTIVE_OPTS])


class AdaptiveRunner:
    """The adaptive driver ``<name>_loop_run_adaptive`` of a built library, through ctypes.

    Like :class:`LoopRunner`, every call allocates its own work and output
    arrays, so one runner may be called from several threads at once.
    """

    def __init__(self, lib: ctypes.CDLL, name: str, ns: int, ny: int) -> None:
        self.symbol = f"{name}_loop_run_adaptive"
        fn = getattr(lib, self.symbol)
        fn.restype = ctypes.c_int
        fn.argtypes = [_ADDR, _ADDR, ctypes.c_double, _INT, _INT, _ADDR, _ADDR, _INT, _ADDR,
                       ctypes.POINTER(_INT), _ADDR, _ADDR, ctypes.POINTER(_DPTR),
                       ctypes.POINTER(_DPTR), ctypes.POINTER(_INT), _ADDR]
        self._fn = fn
        self._sizes = _work_sizes(lib, self.symbol)
        self._work = _work_types(self._sizes)
        self._stats_t = _INT * len(ADAPTIVE_STATS)
        self.ns, self.ny = ns, ny

    def __call__(self, ts0: np.ndarray, params: np.ndarray, log_dt: float, k0: int,
                 n_log: int, h: float, settings: AdaptiveSettings,
                 breaks: Sequence[float] = (), outputs: bool = True
                 ) -> tuple[np.ndarray, np.ndarray | None, float, float, dict[str, int]]:
        """Samples ``k0 + 1 .. k0 + n_log`` (times ``k * log_dt``) from ``ts0 = [t; s]``.

        Returns ``(ts_log (1+ns, n), y_log (ny, n), h_next, t_reached, stats)``, ``n <=
        n_log``; ``stats`` as :data:`ADAPTIVE_STATS` (``status`` 1: the last sample
        diverged, 2: the step size fell below 1e-12 (|t| + 1) at ``t_reached``).
        3: more than ``settings.max_steps`` step attempts.
        ``outputs=False``: states only (``loop_outputs`` is not called; ``y_log`` None).
        """
        ts0 = np.ascontiguousarray(ts0, dtype=float)
        params = np.ascontiguousarray(params, dtype=float)
        opts = settings.vector()
        brk = np.ascontiguousarray(np.asarray(breaks, dtype=float).ravel())
        brk_buf = brk if brk.size else np.zeros(1)
        h_io = np.array([float(h), 0.0])
        stats = self._stats_t()
        ts_log = np.empty((n_log, self.ns + 1))
        y_log = np.empty((n_log, self.ny)) if outputs else None
        arg_t, res_t, iw_t, n_w = self._work
        w = np.empty(n_w)
        n = self._fn(ts0.ctypes.data, params.ctypes.data, float(log_dt), int(k0), int(n_log),
                     opts.ctypes.data, brk_buf.ctypes.data, int(brk.size), h_io.ctypes.data,
                     stats, ts_log.ctypes.data, y_log.ctypes.data if outputs else None,
                     arg_t(), res_t(), iw_t(), w.ctypes.data)
        if n < 0:
            raise RuntimeError(f"{self.symbol} returned an error ({n})")
        info = {k: int(stats[i]) for i, k in enumerate(ADAPTIVE_STATS)}
        return (ts_log[:n].T, y_log[:n].T if outputs else None, float(h_io[0]), float(h_io[1]),
                info)


__all__ = ["ADAPTIVE_OPTS", "ADAPTIVE_STATS", "AdaptiveRunner", "AdaptiveSettings", "LoopRunner",
           "OutputsRunner", "check_newton_reuse"]
