"""How to integrate a closed loop: :class:`SimOptions`.

The integrator, its Newton iterations and whether control is sampled are compiled
into a loop's library (:mod:`contirobot_casadi.compiled_loop`); the step size, the
log interval, the control rate, ``newton_reuse``'s value and the chunk length are
run-time inputs of its driver.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .allocation import ACTUATIONS, TensionAllocation
from .integrators import ADAPTIVE, METHODS, REUSABLE


#: Log samples per compiled call by default with a fixed step: a progress update and a
#: divergence check (and, with a kept Newton matrix, the stretch a fallback redoes) each.
FIXED_CHUNK = 250
#: The same with an adaptive method, larger: each call restarts the driver (a fresh
#: Jacobian, factorisation and first step).  On B impedance_force at rtol 1e-1 (22 steps
#: for 1000 samples) four calls of 250 took 1.6x the time of one of 1000 (BENCHMARKS.md,
#: "Adaptive ESDIRK", fifth pass).
ADAPTIVE_CHUNK = 5000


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
        keeps stable (the compliance loop at dt = 5e-3 s, one iteration, sdirk3_id: six
        sections diverge at K >= 4, eight at K >= 2; sdirk2_id: six run at K <= 8, eight
        diverge at K = 2 and 8; two are stable at K = 8 up to dt = 0.5 s).
        So :func:`~contirobot_casadi.simulation.simulate` does not report such a run
        diverged: it redoes the diverged chunk from its start with a fresh matrix every
        step (K = 1 on the same library, no rebuild) and runs the rest so, with a
        RuntimeWarning and the time in ``meta["newton_reuse_fallback_s"]``; only a
        divergence with a fresh matrix too is raised.  The driver also refreshes the
        matrix after a step that makes or breaks a wall contact (BENCHMARKS.md, third
        pass).
    log_dt : float
        Sampling interval of the result [s], a multiple of ``dt`` (and of the
        control period in sampled mode); any interval with an adaptive method, whose
        samples between two steps are cubic Hermite interpolants.
    control_rate : float or None
        None: continuous-time control.  A rate [Hz]: the controller is evaluated
        at ``1/control_rate`` ticks (a multiple of ``dt``) and its torque held in
        between (zero-order hold); its own state is updated by forward Euler at
        the ticks, as a real digital controller would.
    chunk : int or None
        Log samples per compiled call (a progress and divergence check each); None
        (default): :data:`FIXED_CHUNK` with a fixed step, :data:`ADAPTIVE_CHUNK` with
        an adaptive method, whose driver starts every call with a fresh Jacobian and
        factorisation (:attr:`samples_per_call` is the value in use).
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
    chunk: int | None = None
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
        if self.chunk is not None:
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
    def samples_per_call(self) -> int:
        """Log samples per compiled call: ``chunk``, or the method's default."""
        if self.chunk is not None:
            return self.chunk
        return ADAPTIVE_CHUNK if self.adaptive else FIXED_CHUNK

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
