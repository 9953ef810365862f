"""Force and position controllers as composable, symbolic control laws (docs/MODEL.md, "Environment and controllers").

A controller is a frozen dataclass of gains.  ``law(ctx, gains, x_ref)``
returns the generalised force ``tau`` (2n,) and the derivative of the
controller's own state (``n_states``,), as CasADi expressions of the
:class:`ControlContext` (robot state, sensed force, reference).  Gains become
runtime parameters of the compiled simulation, so changing a gain needs no
rebuild; they are diagonal (one value per task-space component), as in the
paper, given as a scalar or a vector.

The paper sets the reference velocity and acceleration to zero in every
controller (``xd_d = xdd_d = 0``); so do we.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import ClassVar, Mapping, Sequence

import casadi as ca
import numpy as np

from .dynamics import cholesky_solve
from .model import Model


@dataclass
class ControlContext:
    """Symbolic quantities a control law may use (computed once, on demand).

    The closed loop (:func:`contirobot_casadi.loop.build_loop`) integrates in the regular
    coordinates ``xi`` (``coordinates="regular"``): then ``q``, ``qd`` hold ``xi``,
    ``xid``, and ``J``, ``M``, ``C_qd``, ``G`` and the ``tau`` a law returns are those of
    ``xi``.  Task-space laws are the same in either coordinates.

    Attributes
    ----------
    model : Model
    t : SX
        Time [s].
    q, qd : SX (2n,)
        Configuration [rad] and its rate [rad/s], in :attr:`coordinates`.
    z : SX
        The controller's own state.
    p : SX
        Robot parameter vector.
    f_ext : SX (3n,)
        Sensed force the robot applies to the environment [N].
    walls : list of (component, k_e, x_e, unilateral)
        The environment's walls (symbolic ``k_e`` [N/m] and ``x_e(t)`` [m]).
    x_d : SX (3n,)
        Desired task-space position [m].
    coordinates : {"paper", "regular"}
        Whether ``q`` is the paper's ``(theta, phi)`` or the regular ``xi``.
    inverse_dynamics_form : {"euler_lagrange", "mass_matrix", "deferred"}
        How :meth:`inverse_dynamics` is written in the regular coordinates: the model's
        ``euler_lagrange_xi`` (never forms ``M``), or ``M a + C_qd + G``, which shares ``M``
        with a function that forms it anyway (the forward dynamics); the same values, and
        :func:`~contirobot_casadi.loop.build_loop` builds each loop function both ways and
        keeps the shorter.  ``"deferred"``: a fresh symbol ``w`` (2n,) stands for it, and
        :attr:`G` is a symbol too, so that the loop can see what the law adds to them and
        cancel ``C_qd + G``, or ``G``, against the plant's (``loop.build_loop``).  In the
        paper's coordinates it is always ``M a + C_qd + G``, and ``G`` is ``G``.
    inverse_dynamics_calls : list of (SX, SX)
        ``(w, a)`` of every call of :meth:`inverse_dynamics` so far, ``w`` its result.
    deferred : list of (str, SX, SX or None)
        The symbols the ``"deferred"`` form handed out, in order: ``("inverse_dynamics",
        w, a)`` for each call of :meth:`inverse_dynamics`, ``("gravity", g, None)`` for
        :attr:`G` (one symbol however often the law reads it).  Empty in the other forms.
    """

    model: Model
    t: ca.SX
    q: ca.SX
    qd: ca.SX
    z: ca.SX
    p: ca.SX
    f_ext: ca.SX
    walls: list
    x_d: ca.SX
    coordinates: str = "paper"
    inverse_dynamics_form: str = "euler_lagrange"
    inverse_dynamics_calls: list = field(default_factory=list, init=False)
    deferred: list = field(default_factory=list, init=False)

    def __post_init__(self) -> None:
        if self.coordinates not in ("paper", "regular"):
            raise ValueError(f"coordinates must be 'paper' or 'regular', got "
                             f"{self.coordinates!r}")
        if self.inverse_dynamics_form not in ("euler_lagrange", "mass_matrix", "deferred"):
            raise ValueError(f"inverse_dynamics_form must be 'euler_lagrange', "
                             f"'mass_matrix' or 'deferred', got "
                             f"{self.inverse_dynamics_form!r}")

    @property
    def used_inverse_dynamics(self) -> bool:
        """Whether the law has called :meth:`inverse_dynamics` (a loop whose law does not
        is built one way only)."""
        return bool(self.inverse_dynamics_calls)

    def _f(self, name: str, *args: ca.SX) -> ca.SX:
        if self.coordinates == "regular":
            name = f"{name}_xi"
        return self.model.functions[name](*args, self.p)

    @cached_property
    def x(self) -> ca.SX:
        """Task-space position X(q) [m]."""
        return self._f("fk", self.q)

    @cached_property
    def J(self) -> ca.SX:  # noqa: N802 - the usual symbol
        """Task Jacobian (3n, 2n)."""
        return self._f("jacobian", self.q)

    @cached_property
    def xdot(self) -> ca.SX:
        """Task-space velocity J qd [m/s]."""
        return ca.mtimes(self.J, self.qd)

    @cached_property
    def Jdot_qd(self) -> ca.SX:  # noqa: N802
        """Jdot qd (3n,) [m/s^2]."""
        return ca.mtimes(self._f("jacobian_dot", self.q, self.qd), self.qd)

    @cached_property
    def M(self) -> ca.SX:  # noqa: N802
        """Mass matrix (2n, 2n)."""
        return self._f("mass_matrix", self.q)

    @cached_property
    def C_qd(self) -> ca.SX:  # noqa: N802
        """Coriolis vector C qd (2n,)."""
        return self._f("coriolis", self.q, self.qd)

    @property
    def _defers(self) -> bool:
        return self.inverse_dynamics_form == "deferred" and self.coordinates == "regular"

    @cached_property
    def G(self) -> ca.SX:  # noqa: N802
        """Gravity and elasticity G(q) (2n,) (a symbol in the ``"deferred"`` form)."""
        if self._defers:
            g = ca.SX.sym("g", self.q.numel())
            self.deferred.append(("gravity", g, None))
            return g
        return self._f("gravity", self.q)

    def inverse_dynamics(self, a: ca.SX) -> ca.SX:
        """``M a + C_qd + G`` (2n,) [N m]: the generalised force that gives the
        acceleration ``a`` (2n,) [rad/s^2] in :attr:`coordinates`, without damping or
        contact force, written as :attr:`inverse_dynamics_form` says."""
        form = self.inverse_dynamics_form if self.coordinates == "regular" else "mass_matrix"
        if form == "euler_lagrange":
            out = self.model.functions["euler_lagrange_xi"](self.q, self.qd, a, self.p)
        elif form == "mass_matrix":
            out = ca.mtimes(self.M, a) + self.C_qd + self.G
        else:
            out = ca.SX.sym(f"w{len(self.inverse_dynamics_calls)}", self.q.numel())
            self.deferred.append(("inverse_dynamics", out, a))
        self.inverse_dynamics_calls.append((out, a))
        return out

    def wall(self, component: int) -> tuple[ca.SX, ca.SX]:
        """``(k_e, x_e)`` of the wall on ``component`` (``ValueError`` if none)."""
        for comp, k_e, x_e, _ in self.walls:
            if comp == component:
                return k_e, x_e
        raise ValueError(f"the controller needs a wall on component {component}, but the "
                         f"environment has walls on {[w[0] for w in self.walls]}")

    def pinv_solve(self, v: ca.SX, damping: ca.SX) -> ca.SX:
        """``J^+ v`` by damped least squares, ``(J^T J + lambda^2 I)^-1 J^T v``."""
        jtj = ca.mtimes(self.J.T, self.J) + damping ** 2 * ca.SX.eye(self.q.numel())
        return cholesky_solve(jtj, ca.mtimes(self.J.T, v))


def _diag_gain(name: str, value: object, n_task: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n_task, float(arr))
    elif arr.ndim == 2 and arr.shape == (n_task, n_task) and \
            np.count_nonzero(arr - np.diag(np.diag(arr))) == 0:
        arr = np.diag(arr).copy()
    if arr.shape != (n_task,):
        raise ValueError(f"gain {name} must be a scalar, a vector of {n_task} or a diagonal "
                         f"{n_task}x{n_task} matrix, got shape {np.shape(value)}")
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(f"gain {name} must be finite and >= 0, got {arr.tolist()}")
    return arr


@dataclass(frozen=True)
class Controller:
    """Base class: a control law with diagonal task-space gains.

    Subclasses name their gains in ``GAINS`` (task-space diagonal gains) and
    ``SCALARS`` (scalar parameters), those scalars that must not be negative in
    ``NONNEGATIVE`` (a negative feedback gain is positive feedback; a desired
    force may have either sign), and implement :meth:`law`.
    """

    kind: ClassVar[str] = "controller"
    GAINS: ClassVar[tuple[str, ...]] = ()
    SCALARS: ClassVar[tuple[str, ...]] = ()
    NONNEGATIVE: ClassVar[tuple[str, ...]] = ()

    @property
    def n_states(self) -> int:
        """Size of the controller's own state (integrated with the plant)."""
        return 0

    def initial_state(self) -> np.ndarray:
        """The controller state at t = 0."""
        return np.zeros(self.n_states)

    def gains(self, n_task: int) -> dict[str, np.ndarray]:
        """Runtime parameters, name -> array, validated for a task space of ``n_task``."""
        out = {g: _diag_gain(g, getattr(self, g), n_task) for g in self.GAINS}
        for s in self.SCALARS:
            v = np.asarray(getattr(self, s), dtype=float)
            if v.shape != () or not np.isfinite(v):
                raise ValueError(f"{type(self).__name__}.{s} must be a finite number, "
                                 f"got {getattr(self, s)!r}")
            if s in self.NONNEGATIVE and v < 0:
                raise ValueError(f"{type(self).__name__}.{s} must be >= 0, got "
                                 f"{getattr(self, s)!r}")
            out[s] = v.reshape(1)
        return out

    def law(self, ctx: ControlContext, g: Mapping[str, ca.SX], x_ref: ca.SX
            ) -> tuple[ca.SX, ca.SX]:
        """``(tau, zdot)`` for reference ``x_ref`` given symbolic gains ``g``."""
        raise NotImplementedError


def _positive_scalar(owner: str, name: str, value: float) -> None:
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"{owner}.{name} must be > 0, got {value!r}")


@dataclass(frozen=True)
class Compliance(Controller):
    """Compliance (stiffness) control: PD plus gravity compensation (paper eq. 12).

    ``tau = J^T (K_p (x_ref - x) - K_v xdot) + G(q)``.

    Parameters
    ----------
    Kp : float or array (3n,)
        Task stiffness [N/m].
    Kv : float or array (3n,)
        Task damping [N s/m].
    """

    kind: ClassVar[str] = "compliance"
    GAINS: ClassVar[tuple[str, ...]] = ("Kp", "Kv")
    Kp: float | Sequence[float] = 40.0
    Kv: float | Sequence[float] = 100.0

    def law(self, ctx, g, x_ref):
        force = g["Kp"] * (x_ref - ctx.x) - g["Kv"] * ctx.xdot
        return ca.mtimes(ctx.J.T, force) + ctx.G, ca.SX.zeros(0)


@dataclass(frozen=True)
class Impedance(Controller):
    """Impedance control by inverse dynamics (paper eqs. 15-16).

    Target ``M_d e'' + D_d e' + K_d e = -F_e`` with ``e = x - x_ref``:
    ``a = M_d^-1 (-D_d xdot + K_d (x_ref - x) - F_e)``,
    ``gamma = J^+ (a - Jdot qd)``, ``tau = M gamma + C qd + G + J^T F_e``.

    Parameters
    ----------
    Kd : float or array (3n,)
        Target stiffness [N/m].
    Dd : float or array (3n,)
        Target damping [N s/m].
    Md : float or array (3n,)
        Target inertia [kg]; > 0.
    pinv_damping : float
        ``lambda`` of the damped pseudo-inverse [m]; small, it only matters
        at singular configurations (the straight pose).
    """

    kind: ClassVar[str] = "impedance"
    GAINS: ClassVar[tuple[str, ...]] = ("Kd", "Dd", "Md")
    SCALARS: ClassVar[tuple[str, ...]] = ("pinv_damping",)
    NONNEGATIVE: ClassVar[tuple[str, ...]] = ("pinv_damping",)
    Kd: float | Sequence[float] = 50.0
    Dd: float | Sequence[float] = 150.0
    Md: float | Sequence[float] = 10.0
    pinv_damping: float = 1e-6

    def gains(self, n_task):
        out = super().gains(n_task)
        if np.any(out["Md"] <= 0):
            raise ValueError(f"gain Md must be > 0, got {out['Md'].tolist()}")
        return out

    def reference(self, ctx: ControlContext, g: Mapping[str, ca.SX], x_ref: ca.SX) -> ca.SX:
        """The position the impedance is centred on (overridden by :class:`ImpedanceForce`)."""
        return x_ref

    def law(self, ctx, g, x_ref):
        x_ref = self.reference(ctx, g, x_ref)
        a = (-g["Dd"] * ctx.xdot + g["Kd"] * (x_ref - ctx.x) - ctx.f_ext) / g["Md"]
        gamma = ctx.pinv_solve(a - ctx.Jdot_qd, g["pinv_damping"])
        tau = ctx.inverse_dynamics(gamma) + ca.mtimes(ctx.J.T, ctx.f_ext)
        return tau, ca.SX.zeros(0)


@dataclass(frozen=True)
class ImpedanceForce(Impedance):
    """Explicit impedance force control (paper eq. 17).

    The impedance controller with the contact component ``c`` of the reference
    set to ``x_e + F_d / k_eq``, ``k_eq = k_d k_e / (k_d + k_e)`` (``k_d = Kd[c]``,
    ``k_e`` and ``x_e`` from the environment's wall on ``c``): at rest it
    presses with ``F_d`` without a force integrator.

    Parameters
    ----------
    force : float
        Desired force ``F_d`` [N].
    component : int
        Contact component of ``X`` (0-based; 3 = the tip's x for two sections).
    """

    kind: ClassVar[str] = "impedance_force"
    SCALARS: ClassVar[tuple[str, ...]] = ("pinv_damping", "force")
    NONNEGATIVE: ClassVar[tuple[str, ...]] = ("pinv_damping",)
    Kd: float | Sequence[float] = (0.2, 0.2, 0.2, 100.0, 0.2, 0.2)
    Dd: float | Sequence[float] = 50.0
    Md: float | Sequence[float] = 0.1
    force: float = 0.5
    component: int = 3

    def reference(self, ctx, g, x_ref):
        c = self.component
        k_e, x_e = ctx.wall(c)
        k_d = g["Kd"][c]
        k_eq = k_d * k_e / (k_d + k_e)
        out = ca.SX(x_ref)
        out[c] = x_e + g["force"] / k_eq
        return out


@dataclass(frozen=True)
class PositionControl(Controller):
    """Pure position control (the paper's baseline): inverse dynamics without force feedback.

    ``a = K_p (x_ref - x) - K_v xdot``, ``gamma = J^+ (a - Jdot qd)``,
    ``tau = M gamma + C qd + G``.

    Parameters
    ----------
    Kp : float or array (3n,)
        Task acceleration per unit position error [1/s^2].
    Kv : float or array (3n,)
        Task acceleration per unit velocity [1/s].
    pinv_damping : float
        ``lambda`` of the damped pseudo-inverse [m], as in :class:`Impedance`.
    """

    kind: ClassVar[str] = "position"
    GAINS: ClassVar[tuple[str, ...]] = ("Kp", "Kv")
    SCALARS: ClassVar[tuple[str, ...]] = ("pinv_damping",)
    NONNEGATIVE: ClassVar[tuple[str, ...]] = ("pinv_damping",)
    Kp: float | Sequence[float] = 100.0
    Kv: float | Sequence[float] = 20.0
    pinv_damping: float = 1e-6

    def law(self, ctx, g, x_ref):
        a = g["Kp"] * (x_ref - ctx.x) - g["Kv"] * ctx.xdot
        gamma = ctx.pinv_solve(a - ctx.Jdot_qd, g["pinv_damping"])
        return ctx.inverse_dynamics(gamma), ca.SX.zeros(0)


@dataclass(frozen=True)
class Admittance(Controller):
    """Admittance control (paper eq. 18): a PID force loop around an inner position loop.

    ``e_F = F_d - F_e[c]``; ``x_c = k_ap e_F + k_ai int e_F dt + k_ad de_F/dt`` (the
    derivative through a first-order filter of time constant ``filter_time``);
    the inner controller tracks ``x_ref + x_c`` along component ``c``.  The
    controller state is ``[int e_F dt, filtered e_F]``, integrated with the plant.

    Parameters
    ----------
    k_ap : float
        Proportional gain of the force PID [m/N].
    k_ai : float
        Integral gain of the force PID [m/(N s)].
    k_ad : float
        Derivative gain of the force PID [m s/N].
    force : float
        Desired force ``F_d`` [N].
    component : int
        Contact component of ``X``.
    filter_time : float
        Time constant of the derivative filter [s].
    inner : Controller
        The position loop (default: compliance with ``K_p = I``, ``K_v = 8 I``,
        our reading of the paper).
    """

    kind: ClassVar[str] = "admittance"
    SCALARS: ClassVar[tuple[str, ...]] = ("k_ap", "k_ai", "k_ad", "force", "filter_time")
    NONNEGATIVE: ClassVar[tuple[str, ...]] = ("k_ap", "k_ai", "k_ad")
    k_ap: float = 0.9
    k_ai: float = 0.2
    k_ad: float = 1e-5
    force: float = 0.5
    component: int = 3
    filter_time: float = 1e-2
    inner: Controller = field(default_factory=lambda: Compliance(Kp=1.0, Kv=8.0))

    def __post_init__(self) -> None:
        _positive_scalar("Admittance", "filter_time", self.filter_time)
        if self.inner.n_states:
            raise ValueError("Admittance.inner must be a stateless position controller")

    @property
    def n_states(self) -> int:
        return 2

    def initial_state(self) -> np.ndarray:
        # No contact at t = 0: e_F = F_d, so start the filter there (no derivative kick).
        return np.array([0.0, float(self.force)])

    def gains(self, n_task):
        out = super().gains(n_task)
        out.update({f"inner.{k}": v for k, v in self.inner.gains(n_task).items()})
        return out

    def law(self, ctx, g, x_ref):
        c = self.component
        e = g["force"] - ctx.f_ext[c]
        integral, filtered = ctx.z[0], ctx.z[1]
        de = (e - filtered) / g["filter_time"]
        x_c = g["k_ap"] * e + g["k_ai"] * integral + g["k_ad"] * de
        ref = ca.SX(x_ref)
        ref[c] = ref[c] + x_c
        inner_g = {k[len("inner."):]: v for k, v in g.items() if k.startswith("inner.")}
        tau, _ = self.inner.law(ctx, inner_g, ref)
        return tau, ca.vertcat(e, de)


#: Controllers by name, as the command line and ``run_experiment`` know them.
CONTROLLERS: dict[str, type[Controller]] = {
    c.kind: c for c in (Compliance, Impedance, ImpedanceForce, Admittance, PositionControl)}
