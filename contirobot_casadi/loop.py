"""The closed loop as one symbolic system: robot, controller, environment and reference.

A :class:`ClosedLoop` is built once per structure (:func:`build_loop`); gains,
wall positions and stiffnesses, the reference and the robot's physical
parameters are its runtime parameter vector ``P``, so none of them needs a
rebuild.  :mod:`contirobot_casadi.simulation` compiles and steps it.

The loop integrates the robot in the regular coordinates ``xi`` (docs/MODEL.md), where
the dynamics are analytic at the straight pose: its state is ``s = [xi; xid; z]``.
:meth:`ClosedLoop.initial_state` takes the paper's ``(q0, qd0)``, and
:meth:`ClosedLoop.to_paper` converts logged states and torques back.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import threading
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Callable, Mapping, Sequence

import casadi as ca
import numpy as np

from .allocation import TensionAllocation, n_tendons, tendon_groups, tendon_matrix
from .controllers import ControlContext, Controller
from .dynamics import cholesky_solve
from .environment import Environment
from .integrators import cheapest
from .model import LazyFunctions, Model, as_vector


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
        Built at the first lookup (:class:`~contirobot_casadi.model.LazyFunctions`: once
        per loop structure and process, thread-safe; a run whose compiled library is in
        the cache's index never builds them).
        ``rhs(t, s, u, P)`` (continuous closed loop, ``u`` an unused scalar),
        ``plant(t, s_plant, u, P)``, ``control(t, s, P) -> (u, zdot)`` and
        ``outputs(t, s, P) -> (x, x_d, f_ext, tau)``; ``implicit(t, s, u, P, a)`` and
        ``plant_implicit(t, s_plant, u, P, a)``, the second-order form of ``rhs`` and
        ``plant`` for an acceleration ``a``: ``[M a + bias - tau; zdot]``, zero in its
        first ``n_q`` rows where ``a`` is the forward dynamics' acceleration (``zdot``
        only in ``implicit``).  ``s = [xi; xid; z]`` and ``tau``
        is the generalised force of ``xi`` (:meth:`to_paper` maps it to ``q``).  The
        held input ``u`` is ``tau`` (nq,), or with tendon actuation the tensions
        ``f`` (nt,) [N], which the plant applies as ``B(xi) f``; then ``outputs``
        also gives ``f`` and the commanded ``tau_c``, and ``tau`` is the applied
        ``B f``.
    allocation : TensionAllocation or None
        None: the controller's generalised force acts on the robot directly
        (``SimOptions.actuation = "torque"``); else tendon actuation, whose bounds
        are the last ``2 nt`` entries of ``P``.
    """

    model: Model
    controller: Controller
    environment: Environment
    reference: Reference
    functions: Mapping[str, ca.Function] = field(repr=False)
    allocation: TensionAllocation | None = None

    @property
    def ns(self) -> int:
        """State size: q, qd and the controller state."""
        return 2 * self.model.nq + self.controller.n_states

    @property
    def actuation(self) -> str:
        """``"torque"`` or ``"tendons"``."""
        return "torque" if self.allocation is None else "tendons"

    @property
    def n_tendons(self) -> int:
        """Tensions logged per sample: nt with tendon actuation, else 0."""
        return 0 if self.allocation is None else n_tendons(self.model)

    @property
    def n_params(self) -> int:
        """Size of ``P`` (:meth:`param_vector`), from the structure alone."""
        return int(sum(param_sizes(self.model, self.environment,
                                   controller_gains(self.controller, self.model.nx),
                                   self.n_tendons)))

    @property
    def n_outputs(self) -> int:
        """Rows of ``outputs``: ``(x, x_d, f_ext, tau[, f, tau_c])``."""
        nt = self.n_tendons
        return 3 * self.model.nx + self.model.nq + (nt + self.model.nq if nt else 0)

    @property
    def gain_names(self) -> list[str]:
        return list(self.controller.gains(self.model.nx))

    def param_vector(self) -> np.ndarray:
        """``P = [p, environment, reference, gains(, f_min, f_max)]`` at the loop's own values."""
        gains = controller_gains(self.controller, self.model.nx)
        bounds = [] if self.allocation is None else [self.allocation.param_vector(self.model)]
        return np.concatenate([self.model.p, self.environment.param_vector(),
                               self.reference.param_vector(),
                               *[gains[k].ravel() for k in gains], *bounds])

    def initial_state(self, q0: Sequence[float], qd0: Sequence[float] | None = None) -> np.ndarray:
        """``s0 = [xi0; xid0; z0]`` from the paper's configuration ``q0`` [rad] and rate ``qd0``.

        Memoised by the loop (frozen: its model's functions and ``p``, its controller) and
        the value of ``q0`` and ``qd0`` when :func:`value_key` vouches for them (tuples of
        numbers, as an experiment's ``q0``); each call gets its own array.
        """
        key = value_key((q0, qd0))
        if key is None:
            return self._initial_state(q0, qd0)
        return memoised(_INITIAL_STATES, (id(self), key),  # type: ignore[union-attr]
                        lambda: self._initial_state(q0, qd0), owner=self).copy()

    def _initial_state(self, q0: Sequence[float], qd0: Sequence[float] | None) -> np.ndarray:
        """:meth:`initial_state` without the memo."""
        q = as_vector("q0", q0, self.model.nq)
        qd = np.zeros(self.model.nq) if qd0 is None else as_vector("qd0", qd0, self.model.nq)
        xi, xid = _xi_from_q(self.model, q, qd)
        return np.concatenate([xi, xid, self.controller.initial_state()])

    def to_paper(self, states: np.ndarray, outputs: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray | None]:
        """Logged rows ``[xi; xid; z]`` (N, ns) as ``[q; qd; z]``, and ``tau`` in the outputs.

        ``q`` is continuous in time: the first row has ``theta_i >= 0`` (a section straight
        from the start takes the previous section's plane, ``phi_i = 0``); after it, each
        section keeps the bending plane ``Phi_i`` (mod pi) closest to the previous row's,
        so a section that swings through straight in one plane changes the sign of
        ``theta_i``, as an integration in ``(theta, phi)`` would.  While a section is
        exactly straight it keeps its last plane, with ``phid_i = 0`` relative to it.
        ``outputs`` (N, :attr:`n_outputs`), rows ``(x, x_d, f_ext, tau[, f, tau_c])``,
        gets ``tau_q = (dxi/dq)^T tau_xi`` at that ``q`` (``tau_Phi_i = theta_i e_t . tau_xi``),
        for ``tau`` and the commanded ``tau_c``.
        """
        nq = self.model.nq
        # (read only: no copy of the caller's array)
        s = np.atleast_2d(np.asarray(states, dtype=float))
        # Sections along axis 0 and time along axis 1: each elementwise operation then runs
        # over contiguous rows (on (N, 2) column views numpy is ~10x slower).
        w = s[:, :2 * nq].T.copy()
        x, y, xd, yd = w[0:nq:2], w[1:nq:2], w[nq:2 * nq:2], w[nq + 1:2 * nq:2]
        straight = (x == 0) & (y == 0)
        any_straight = bool(straight.any())
        # the line of the bending plane, mod pi, carried over straight rows, then unwrapped
        line = np.arctan2(y, x)
        if any_straight:
            line[straight] = np.nan
        big_phi = _carried_planes(line)
        c, sn = np.cos(big_phi), np.sin(big_phi)
        theta = c * x
        theta += sn * y
        thetad = c * xd
        thetad += sn * yd
        # (c yd - sn xd is -sn xd + c yd bit for bit: IEEE addition commutes, -(a b) = (-a) b)
        tang = c * yd
        tang -= sn * xd
        if any_straight:  # a straight section turns with the previous one: phid_i = 0
            big_phid = _from_previous(tang / np.where(straight, 1.0, theta), straight, axis=0)
        else:
            big_phid = tang / theta
        out = np.empty((s.shape[1], len(s)))
        out[0:nq:2], out[nq:2 * nq:2] = theta, thetad
        # phi_i = Phi_i - Phi_{i-1} (Phi_0 = 0), likewise the rates
        out[1], out[3:nq:2] = big_phi[0], big_phi[1:] - big_phi[:-1]
        out[nq + 1], out[nq + 3:2 * nq:2] = big_phid[0], big_phid[1:] - big_phid[:-1]
        out[2 * nq:] = s[:, 2 * nq:].T
        out_s = np.ascontiguousarray(out.T)
        if outputs is None:
            return out_s, None
        y_out = np.array(outputs, dtype=float, ndmin=2)  # (a copy)
        nx, nt = self.model.nx, self.n_tendons
        starts = [3 * nx] + ([3 * nx + nq + nt] if nt else [])  # tau, and tau_c
        for a in starts:
            tau = y_out[:, a:a + nq].T.copy()
            t_theta = c * tau[0::2] + sn * tau[1::2]
            t_big_phi = theta * (-sn * tau[0::2] + c * tau[1::2])
            y_out[:, a:a + nq:2] = t_theta.T
            # tau_phi_j: the sum over sections i >= j, from the last one down (as a
            # reversed cumsum adds)
            for j in range(len(t_big_phi) - 2, -1, -1):
                t_big_phi[j] = t_big_phi[j + 1] + t_big_phi[j]
            y_out[:, a + 1:a + nq:2] = t_big_phi.T
        return out_s, y_out

    @property
    def code_classes(self) -> tuple[type, ...]:
        """The classes whose methods write this loop's expressions besides the model's
        (:func:`code_classes`)."""
        return code_classes(self.controller, self.environment, self.allocation)

    @property
    def package_code(self) -> bool:
        """Whether every class of :attr:`code_classes` is this package's own, so that the
        package's sources (``codegen.package_source_digest``) identify the code that built
        the expressions.  A controller or environment class of the user's is identified by
        its class object within a process only; its compiled library is found by the
        generated code's digest, never by a key (``compiled_loop.index_key``): an edited law
        must not run a library built from the old one."""
        return all(c.__module__ == _PACKAGE or c.__module__.startswith(_PACKAGE + ".")
                   for c in self.code_classes)

    def structure_digest(self) -> str:
        """Hash of what the generated code depends on (not the runtime values)."""
        h = hashlib.sha256()
        h.update(self.model.fingerprint.encode())
        h.update(repr(_structure(self.controller, self.environment, self.model.nx)).encode())
        if self.allocation is not None:  # torque loops keep the digest they always had
            h.update(repr(("tendons", self.allocation.sweeps)).encode())
        return h.hexdigest()


class _NoKey(Exception):
    """An object :func:`value_key` cannot vouch for."""


#: Field names of the frozen dataclasses :func:`value_key` has seen.
_FIELD_NAMES: dict[type, tuple[str, ...]] = {}
#: Entries of each memo of this package's run set-up, at most (then it is emptied).
MEMO_SIZE = 256
#: ``{id(obj): (obj, key)}`` of the dataclass instances :func:`value_key` has keyed.
_KNOWN: dict[int, tuple[object, tuple]] = {}


def memoised(table: dict, key: object, compute: Callable[[], object], owner: object = None,
             size: int = MEMO_SIZE) -> object:
    """``table[key]``'s value, else ``compute()`` stored there (nothing stored if it raises).

    Entries are ``(owner, value)``: one whose owner is not ``owner`` (``is``) is
    recomputed, so a key holding an ``id`` is kept with its object, whose id is then not
    reused while the entry lives.  At most ``size`` entries, then emptied.  Dict reads and
    writes are atomic: threads at worst compute the same entry twice.
    """
    hit = table.get(key)
    if hit is None or hit[0] is not owner:
        hit = (owner, compute())
        if len(table) >= size:
            table.clear()
        table[key] = hit
    return hit[1]


def value_key(obj: object) -> tuple | None:
    """A hashable key of ``obj``'s value, or None if it cannot be trusted to stay one.

    Keys are equal only for objects of the same types holding the same values, bit for
    bit (floats by ``float.hex``: ``-0.0`` is not ``0.0``).  Accepted: None, bool, int,
    float, str, tuples of them, and this package's frozen dataclasses (controllers, walls,
    environments, references, tension allocations) whose fields are such.  Anything else
    -- lists, arrays, numpy scalars, other classes, whose values may change or compare
    loosely -- gives None: the caller then computes without a memo.
    """
    try:
        return _key(obj)
    except _NoKey:
        return None


def _key(obj: object) -> tuple:
    t = type(obj)
    if t is float:
        return (float, obj.hex())  # type: ignore[attr-defined]
    if t is tuple:
        return (tuple, *[_key(v) for v in obj])  # type: ignore[attr-defined]
    if obj is None or t in (bool, int, str):
        return (t, obj)
    # An instance with a key is immutable down to its leaves (frozen fields, tuples,
    # atoms): its key is kept by identity, with the instance.
    return memoised(_KNOWN, id(obj), lambda: _dataclass_key(obj), owner=obj)  # type: ignore


def _dataclass_key(obj: object) -> tuple:
    t = type(obj)
    names = _FIELD_NAMES.get(t)
    if names is None:
        params = getattr(t, "__dataclass_params__", None)
        if params is None or not params.frozen or \
                not t.__module__.startswith(f"{__package__}."):
            raise _NoKey
        names = _FIELD_NAMES.setdefault(t, tuple(f.name for f in dataclasses.fields(t)))
    return (t, *[_key(getattr(obj, n)) for n in names])


#: :meth:`ClosedLoop.initial_state` by (id of the loop, value of q0 and qd0), the loop the
#: entry's owner (:func:`memoised`).
_INITIAL_STATES: dict = {}

#: ``controller.gains(n_task)`` by (:func:`value_key` of the controller, n_task)
#: (:func:`memoised`).
_GAINS: dict = {}


def controller_gains(controller: Controller, n_task: int) -> Mapping[str, np.ndarray]:
    """``controller.gains(n_task)``, memoised by the controller's value.

    A memoised result is shared: a read-only mapping of read-only arrays.  A controller
    :func:`value_key` does not accept is asked each time (a fresh dict).  Invalid gains
    raise the controller's own ValueError every time (failures are not stored).
    """
    key = value_key(controller)
    if key is None or type(n_task) is not int:
        return controller.gains(n_task)

    def shared() -> Mapping[str, np.ndarray]:
        gains = controller.gains(n_task)
        for v in gains.values():
            v.flags.writeable = False  # (fresh arrays: the fields are not arrays)
        return MappingProxyType(gains)

    return memoised(_GAINS, (key, n_task), shared)  # type: ignore[return-value]


#: Per thread, ``{id(function): (function, (buffer, evaluate, inputs, outputs))}``: CasADi's
#: buffered call of ``xi_from_q`` (the same virtual machine, ~10x less call overhead) with
#: its input and output arrays bound once (binding an array is most of a call's cost).  A
#: buffer holds the pointers of one call, so each thread has its own; the function is kept
#: with it (its id is not reused while the entry lives).
_XI_BUFFERS = threading.local()


def _bound_buffer(fn: ca.Function) -> tuple:
    """``(buffer, evaluate, inputs, outputs)``: ``fn``'s buffered call, bound to arrays of
    its sizes; a call writes the inputs, evaluates and reads the outputs."""
    buf, evaluate = fn.buffer()
    ins = [np.zeros(fn.nnz_in(k)) for k in range(fn.n_in())]
    outs = [np.zeros(fn.nnz_out(k)) for k in range(fn.n_out())]
    for k, a in enumerate(ins):
        buf.set_arg(k, memoryview(a))
    for k, o in enumerate(outs):
        buf.set_res(k, memoryview(o))
    return buf, evaluate, ins, outs  # (the buffer too: it holds the pointers)


def _xi_from_q(model: Model, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(xi, xid)`` (nq,), (nq,) of the model's ``xi_from_q`` at ``(q, qd)`` [rad], [rad/s]."""
    fn = model.functions["xi_from_q"]
    if not hasattr(fn, "buffer"):  # (CasADi before 3.6)
        xi, xid = fn(q, qd, model.p)
        return np.array(xi).ravel(), np.array(xid).ravel()
    table = getattr(_XI_BUFFERS, "table", None)
    if table is None:
        table = _XI_BUFFERS.table = {}
    _, evaluate, ins, outs = memoised(table, id(fn), lambda: _bound_buffer(fn), owner=fn,
                                      size=16)  # type: ignore[misc]
    for a, v in zip(ins, (q, qd, model.p)):
        np.copyto(a, v)  # (same shapes: q and qd checked by the caller)
    evaluate()
    return outs[0].copy(), outs[1].copy()  # (the bound arrays are the next call's)


def _from_previous(values: np.ndarray, gap: np.ndarray, axis: int,
                   fill: float | np.ndarray = 0.0) -> np.ndarray:
    """``values`` with each ``gap`` entry replaced by the nearest non-gap entry before it
    along ``axis``, ``fill`` (broadcast) where there is none: a pure selection."""
    shape = [1] * values.ndim
    shape[axis] = values.shape[axis]
    pos = np.arange(values.shape[axis]).reshape(shape)
    idx = np.maximum.accumulate(np.where(gap, -1, pos), axis=axis)
    picked = np.take_along_axis(values, np.maximum(idx, 0), axis=axis)
    return np.where(idx < 0, fill, picked)


def _carried_planes(line: np.ndarray) -> np.ndarray:
    """The bending-plane angles ``Phi`` (n, N) of :meth:`ClosedLoop.to_paper`.

    ``line`` (n, N), section by sample, is each section's plane angle mod pi [rad], NaN
    where none is defined (straight).  A NaN sample keeps the section's last angle; a
    section NaN from the first sample takes the previous section's first angle (0 for the
    first section); each section's row is then unwrapped with period pi from that seed.
    All sections at once, with the same selections and the same ``np.unwrap`` arithmetic
    as one section at a time.
    """
    gap = np.isnan(line)
    if not gap.any():
        # No gap: the seed is each section's first angle, a zero first step, so the row
        # is np.unwrap's of ``line`` itself, its first angle through the "+ 0" too
        # (-0.0 -> 0.0); without a jump, ``line + 0.0`` (_unwrap_pi's own shortcut).
        up = _unwrap_pi(line)
        up[:, :1] += 0.0
        return up
    first = line[:, 0]
    if gap[:, 0].any():
        # the previous section's first angle went through np.unwrap's "+ 0" (-0.0 -> 0.0)
        carried = _from_previous(first + 0.0, gap[:, 0], axis=0)
        seed = np.where(gap[:, 0], carried, first)
    else:
        seed = first
    # (a section NaN from the start holds its seed until its first angle)
    body = _from_previous(line, gap, axis=1, fill=seed[:, None])
    return _unwrap_pi(np.hstack([seed[:, None], body]))[:, 1:]


def _unwrap_pi(p: np.ndarray) -> np.ndarray:
    """``np.unwrap(p, period=np.pi, axis=1)`` (numpy 1.21+), value for value, faster.

    numpy's correction is zero wherever ``|dd| < pi/2`` (``dd`` the step between samples),
    which is nearly everywhere: the remainder, its costliest operation, is taken only at
    the other steps, with numpy's own expressions.
    """
    period = np.pi
    high = period / 2
    low = -high
    dd = p[:, 1:] - p[:, :-1]  # (np.diff's own arithmetic)
    # The usual row has no jump: one reduction says so (a NaN step propagates to the
    # maximum and fails the test, as it counts as a jump in numpy's)
    if dd.size == 0 or np.abs(dd).max() < high:
        up = np.empty_like(p, dtype=float)
        up[:, :1] = p[:, :1]
        np.add(p[:, 1:], 0.0, out=up[:, 1:])  # numpy adds the zero corrections: -0.0 -> 0.0
        return up
    jump = ~(np.abs(dd) < high)  # (NaN steps too, as numpy's)
    d = dd[jump]
    ddmod = np.mod(d - low, period) + low
    np.copyto(ddmod, high, where=(ddmod == low) & (d > 0))
    correct = np.zeros_like(dd)
    correct[jump] = ddmod - d
    up = np.array(p, dtype=float)
    up[:, 1:] = p[:, 1:] + correct.cumsum(axis=1)
    return up


_PACKAGE = __name__.split(".")[0]


def code_classes(controller: Controller, environment: Environment,
                 allocation: TensionAllocation | None = None) -> tuple[type, ...]:
    """The classes whose methods write a loop's expressions besides the model's: the
    controller's and those of the controllers inside it (``inner``), the environment's and
    the tension allocation's.  In-process memos of loops and libraries are keyed by these
    class objects, so a class defined again (an edited law in a notebook) is built again."""
    classes, c = [], controller
    while c is not None:
        classes.append(type(c))
        c = getattr(c, "inner", None)
    classes.append(type(environment))
    if allocation is not None:
        classes.append(type(allocation))
    return tuple(classes)


def _structure(controller: Controller, environment: Environment, nx: int) -> tuple:
    """What the symbolic loop depends on besides the model: not gains, positions or times."""
    inner = getattr(controller, "inner", None)
    return (type(controller).__name__, getattr(controller, "component", None),
            None if inner is None else _structure(inner, Environment(), nx),
            tuple((k, v.size) for k, v in controller_gains(controller, nx).items()),
            tuple((w.component, len(w.positions), w.unilateral) for w in environment.walls))


def param_sizes(model: Model, environment: Environment, gains: Mapping[str, np.ndarray],
                n_tendons: int) -> list[int]:
    """Sizes of the blocks of ``P``: ``p``, the environment, the reference (``2 nq + nx``),
    each gain(, ``f_min`` and ``f_max`` with tendon actuation)."""
    return [model.np, environment.n_params, 2 * model.nq + model.nx] \
        + [gains[k].size for k in gains] + ([2 * n_tendons] if n_tendons else [])


#: Symbolic loops by (model, structure): gains and positions are runtime
#: parameters, so a loop's functions are built once per structure (with the model's
#: dynamics and cse, seconds), and only when first used.
_LOOPS: dict = {}
_LOOPS_LOCK = threading.Lock()

#: The names of :attr:`ClosedLoop.functions`.
LOOP_FUNCTIONS = ("rhs", "plant", "implicit", "plant_implicit", "control", "outputs")

#: ``(rows, cols)`` of each model quantity a law reads through its context, from (nq, nx).
_PROBE_SHAPES = {"fk": lambda nq, nx: (nx, 1), "jacobian": lambda nq, nx: (nx, nq),
                 "jacobian_dot": lambda nq, nx: (nx, nq), "mass_matrix": lambda nq, nx: (nq, nq),
                 "coriolis": lambda nq, nx: (nq, 1), "gravity": lambda nq, nx: (nq, 1)}


@dataclass
class _ProbeContext(ControlContext):
    """A law's context whose model quantities are free symbols of their shapes: the law
    evaluated in it shows its structure (the walls it needs, its state count) at the cost
    of a few SX operations, without building the model.  A quantity it does not know (a
    law reading ``ctx.model.functions`` itself) is the model's own."""

    def _f(self, name: str, *args: ca.SX) -> ca.SX:
        shape = _PROBE_SHAPES.get(name)
        if shape is None:
            return super()._f(name, *args)
        return ca.SX.sym(f"probe_{name}", *shape(self.q.numel(), self.model.nx))


def _probe_law(model: Model, controller: Controller, environment: Environment,
               gains: Mapping[str, np.ndarray]) -> None:
    """Evaluate ``controller.law`` in a :class:`_ProbeContext`; raises what the law raises
    (e.g. a wall it needs is missing) and ``ValueError`` if its ``tau`` is not (nq, 1) or
    its state count is not ``controller.n_states``."""
    nq, nx, nz = model.nq, model.nx, controller.n_states
    t = ca.SX.sym("t")
    env_p = ca.SX.sym("env", environment.n_params)
    ctx = _ProbeContext(model=model, t=t, q=ca.SX.sym("xi", nq), qd=ca.SX.sym("xid", nq),
                        z=ca.SX.sym("z", nz), p=ca.SX.sym("p", model.np),
                        f_ext=ca.SX.sym("f_ext", nx), walls=environment.symbolic(env_p, t),
                        x_d=ca.SX.sym("x_d", nx), coordinates="regular",
                        inverse_dynamics_form="deferred")
    g_sym = {k: ca.SX.sym(k, v.size) for k, v in gains.items()}
    tau, zdot = controller.law(ctx, g_sym, ctx.x_d)
    if tau.shape != (nq, 1):
        raise ValueError(f"{type(controller).__name__}.law returned tau of shape "
                         f"{tau.shape}, not ({nq}, 1): one generalised force per "
                         "coordinate")
    _check_state_count(controller, zdot, nz)


def _check_state_count(controller: Controller, zdot: ca.SX, nz: int) -> None:
    if zdot.numel() != nz:
        raise ValueError(f"{type(controller).__name__}.law returned {zdot.numel()} "
                         f"state derivatives for {nz} states")


def inverse_dynamics_forms(model: Model, xi: ca.SX, xid: ca.SX, xidd: ca.SX, f_ext: ca.SX,
                           p: ca.SX) -> list[ca.SX]:
    """``M(xi) xidd + bias(xi, xid, f_ext)`` (2n,) [N m], written two ways.

    The model's ``inverse_dynamics_xi`` never forms ``M`` (the Euler-Lagrange operator,
    15 % shorter on its own); ``M xidd + bias_xi`` shares ``M``, ``C xid`` and ``G`` with a
    computed-torque law written with ``M`` (:class:`ControlContext`, tendon actuation:
    with torque actuation :func:`build_loop` cancels them instead).  Which is shorter
    depends on the rest of the function: build the function both ways and keep the
    shorter (:func:`integrators.cheapest`).
    """
    fns = model.functions
    return [fns["inverse_dynamics_xi"](xi, xid, xidd, f_ext, p),
            ca.mtimes(fns["mass_matrix_xi"](xi, p), xidd) + fns["bias_xi"](xi, xid, f_ext, p)]


def _split_law(tau: ca.SX, zdot: ca.SX, ctx: ControlContext
               ) -> tuple[str, ca.SX | None, ca.SX] | None:
    """``(kind, gamma, rest)`` where the law is ``tau = ID(gamma) + rest`` or
    ``tau = G + rest``, else None.

    ``tau``, ``zdot`` are the law evaluated in ``ctx``, whose ``inverse_dynamics_form`` is
    ``"deferred"``: the inverse dynamics ``ID(gamma) = M gamma + C xid + G`` is a symbol
    ``w``, and so is ``G`` (``ControlContext.deferred``).  Where the law took one such
    symbol once and its ``tau`` is ``w + rest`` (checked: the Jacobian of ``tau`` in ``w``
    is the constant identity, and neither ``zdot`` nor ``gamma`` depend on ``w``), the
    loop's residual ``M a + C xid + G + D xid + J^T f_ext - tau`` is exactly
    ``M (a - gamma) + D xid + J^T f_ext - rest`` (``kind = "inverse_dynamics"``: ``C xid
    + G`` cancel) or ``M a + C xid + D xid + J^T f_ext - rest`` (``kind = "gravity"``,
    ``gamma`` None: ``G`` cancels), and what cancels is never computed.  Anything else
    (two symbols, ``G`` counted twice or scaled, ``w`` in ``zdot`` or inside ``rest``)
    gives None.  Exact because the law's model is the plant's (``ctx`` has the loop's
    own ``model`` and ``p``); a controller with a model of its own (a parameter
    estimate) must not be split so.
    """
    if len(ctx.deferred) != 1:
        return None
    (kind, w, gamma), nq = ctx.deferred[0], tau.numel()
    jac = ca.jacobian(tau, w)
    if not (jac.is_constant() and np.array_equal(np.array(ca.DM(jac)), np.eye(nq))) \
            or ca.depends_on(zdot, w) or (gamma is not None and ca.depends_on(gamma, w)):
        return None
    return kind, gamma, ca.substitute(tau, w, ca.SX.zeros(nq))


def build_loop(model: Model, controller: Controller, environment: Environment,
               reference: Reference, allocation: TensionAllocation | None = None
               ) -> ClosedLoop:
    """The closed loop of ``model``, ``controller``, ``environment`` and ``reference``.

    Its functions are assembled symbolically once per structure, at their first use
    (:attr:`ClosedLoop.functions`); the controller's law is checked at once, on symbols,
    so that its errors are raised here.

    ``allocation`` None: the controller's generalised force acts on the robot
    (torque actuation, the paper's setting); a :class:`TensionAllocation`: it is
    realised by tendon tensions within bounds (docs/MODEL.md, "Tension
    allocation"), whose values are the last ``2 nt`` entries of ``P``.

    Raises
    ------
    ValueError
        On a wall on a component the robot does not have, a controller whose
        contact component has no wall, gains of the wrong size, tension bounds
        that do not fit the robot's tendons, or a law whose state count is not the
        controller's ``n_states``.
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
    gains = controller_gains(controller, nx)
    if allocation is not None and not isinstance(allocation, TensionAllocation):
        raise ValueError(f"allocation must be a TensionAllocation or None, got {allocation!r}")
    if allocation is not None:
        allocation.bounds(model)  # the bounds fit the tendons: checked before building
    key = (id(model), model.fingerprint, _structure(controller, environment, nx),
           code_classes(controller, environment, allocation),
           None if allocation is None else allocation.sweeps)
    with _LOOPS_LOCK:
        fns = _LOOPS.get(key)
    if fns is None:
        # The law's structure is checked now, on symbols (no model built): a missing wall
        # or a wrong state count is build_loop's error, as it always was.  The functions
        # themselves, most of a loop's set-up, are built at their first use
        # (LazyFunctions: once, under a lock), which a run whose library is already in
        # the cache's index never makes.
        fns = LazyFunctions({"loop": (LOOP_FUNCTIONS, functools.partial(
            _assemble, model, controller, environment, allocation, gains))})
        try:
            _probe_law(model, controller, environment, gains)
        except ValueError:  # the context's or the probe's own refusal: definitive
            raise
        except Exception:
            # Free symbols can fail a law that the model's quantities pass (one that
            # wraps ctx.J in a Function of q): then the real build decides, now, and
            # raises its own error if it has one.
            fns["rhs"]
        with _LOOPS_LOCK:  # one holder per structure, whichever thread got here first
            fns = _LOOPS.setdefault(key, fns)
    return ClosedLoop(model=model, controller=controller, environment=environment,
                      reference=reference, functions=fns, allocation=allocation)


def _assemble(model: Model, controller: Controller, environment: Environment,
              allocation: TensionAllocation | None, gains: Mapping[str, np.ndarray]
              ) -> list[ca.Function]:
    """The functions of :attr:`ClosedLoop.functions` (:data:`LOOP_FUNCTIONS`), built."""
    nq, nx = model.nq, model.nx
    nt = 0 if allocation is None else n_tendons(model)
    nz = controller.n_states

    t = ca.SX.sym("t")
    s = ca.SX.sym("s", 2 * nq + nz)
    xi, xid, z = s[:nq], s[nq:2 * nq], s[2 * nq:]
    sizes = param_sizes(model, environment, gains, nt)
    prm = ca.SX.sym("P", int(sum(sizes)))
    parts = ca.vertsplit(prm, list(np.concatenate([[0], np.cumsum(sizes)]).astype(int)))
    p, env_p, ref_p = parts[0], parts[1], parts[2]
    g_sym = dict(zip(gains, parts[3:3 + len(gains)]))

    f_fun = model.functions["fk_xi"]
    q_path = ref_p[:nq] + ref_p[nq:2 * nq] * t
    x_d = model.functions["fk"](q_path, p) + ref_p[2 * nq:]
    x = f_fun(xi, p)
    f_ext = environment.force(x, t, env_p)
    walls = environment.symbolic(env_p, t)

    def law(form: str) -> tuple[ca.SX, ca.SX, ControlContext]:
        ctx = ControlContext(model=model, t=t, q=xi, qd=xid, z=z, p=p, f_ext=f_ext,
                             walls=walls, x_d=x_d, coordinates="regular",
                             inverse_dynamics_form=form)
        tau, zdot = controller.law(ctx, g_sym, x_d)
        _check_state_count(controller, zdot, nz)
        return tau, zdot, ctx

    # A computed-torque law's M gamma + C xid + G (ControlContext.inverse_dynamics) is
    # written without M (the model's euler_lagrange_xi): control and outputs form M nowhere
    # else.  rhs and implicit form M anyway (the forward dynamics' Cholesky, the residual's
    # M a): with torque actuation C xid + G cancel there exactly, as a compliance law's G
    # does (_split_law); else (the allocation's clipping between tau and the plant) M
    # gamma, sharing M, is one more candidate for the shortest (cheapest); a law without
    # inverse dynamics has no such candidate.
    tau, zdot, ctx = law("euler_lagrange")
    uses_id = ctx.used_inverse_dynamics
    split = _split_law(*law("deferred")) if allocation is None else None
    laws = [(tau, zdot)] + ([law("mass_matrix")[:2]] if uses_id and split is None else [])
    fd = model.functions["forward_dynamics_xi"]
    sp = ca.SX.sym("s_plant", 2 * nq)
    if allocation is None:
        u_in = ca.SX.sym("tau", nq)
        tau_p = u_in
    else:
        # Where the controller's tau meets the plant: tensions f within the bounds
        # realise it, and the robot gets B(xi) f.  Sampled control holds f (the
        # actuators hold tensions), so the held force follows B(xi) between ticks.
        f_lo, f_hi = parts[-1][:nt], parts[-1][nt:]
        b_mat = tendon_matrix(model, xi, p)
        u_in = ca.SX.sym("f", nt)
        tau_p = ca.mtimes(tendon_matrix(model, sp[:nq], p), u_in)

    def applied(tau: ca.SX) -> tuple[ca.SX, ca.SX, list[ca.SX]]:
        """``(tau applied, held input, extra outputs)`` of the controller's ``tau``."""
        if allocation is None:
            return tau, tau, []
        _, f_t = allocation.law(b_mat, tau, f_lo, f_hi, tendon_groups(model))
        return ca.mtimes(b_mat, f_t), f_t, [f_t, tau]

    forms = [applied(tau_k) for tau_k, _ in laws]
    tau_app, held, extra = forms[0]
    # The same loop in second-order (inverse-dynamics) form, for implicit steps that solve
    # for the acceleration a without M^-1 (integrators, "sdirk3_id"): r = M a + bias - tau.
    acc = ca.SX.sym("a", nq)
    if split is None:
        xidds = [fd(xi, xid, f[0], f_ext, p) for f in forms]
        residuals = [r - f[0] for f in forms
                     for r in inverse_dynamics_forms(model, xi, xid, acc, f_ext, p)]
    else:
        kind, gamma, rest = split
        mf = model.functions
        m_xi = mf["mass_matrix_xi"](xi, p)
        diss = mf["dissipative_xi"](xi, xid, f_ext, p)
        if kind == "inverse_dynamics":
            xidds = [gamma + cholesky_solve(m_xi, rest - diss)]
            residuals = [ca.mtimes(m_xi, acc - gamma) + diss - rest]
        else:  # G cancelled: C xid remains, as the model's coriolis or the kinetic operator
            c_qd = [mf["coriolis_xi"](xi, xid, p),
                    mf["inertial_xi"](xi, xid, ca.SX.zeros(nq), p)]
            xidds = [cholesky_solve(m_xi, rest - c - diss) for c in c_qd]
            residuals = [ca.mtimes(m_xi, acc) + c_qd[0] + diss - rest,
                         mf["inertial_xi"](xi, xid, acc, p) + diss - rest]
    # The held input u of the continuous loop is an unused scalar: CasADi's code
    # generator mishandles zero-sized inputs inside fold/mapaccum.
    empty = ca.SX.sym("u", 1)
    x_p = f_fun(sp[:nq], p)
    f_p = environment.force(x_p, t, env_p)
    qdd_p = fd(sp[:nq], sp[nq:], tau_p, f_p, p)

    def fn(name, ins, outs, names_in, names_out):  # noqa: ANN001
        # cse merges what the controller and the dynamics both compute (G, J, M):
        # a quarter to a half fewer instructions.
        return ca.Function(name, ins, [ca.cse(o) for o in outs], names_in, names_out)

    def shortest(name, ins, candidates, names_in, names_out):  # noqa: ANN001
        return cheapest([fn(name, ins, [r], names_in, names_out) for r in candidates])

    fns = {
        "rhs": shortest("rhs", [t, s, empty, prm], [ca.vertcat(xid, a, zdot) for a in xidds],
                        ["t", "s", "u", "P"], ["sdot"]),
        "plant": fn("plant", [t, sp, u_in, prm], [ca.vertcat(sp[nq:], qdd_p)],
                    ["t", "s", "u", "P"], ["sdot"]),
        "implicit": shortest("implicit", [t, s, empty, prm, acc],
                             [ca.vertcat(r, zdot) for r in residuals],
                             ["t", "s", "u", "P", "a"], ["r"]),
        "plant_implicit": shortest("plant_implicit", [t, sp, u_in, prm, acc],
                                   [r - tau_p for r in inverse_dynamics_forms(
                                       model, sp[:nq], sp[nq:], acc, f_p, p)],
                                   ["t", "s", "u", "P", "a"], ["r"]),
        "control": fn("control", [t, s, prm], [held, zdot], ["t", "s", "P"],
                      ["tau" if allocation is None else "f", "zdot"]),
        "outputs": fn("outputs", [t, s, prm], [x, x_d, f_ext, tau_app, *extra],
                      ["t", "s", "P"],
                      ["x", "x_d", "f_ext", "tau"] + (["f", "tau_c"] if extra else [])),
    }
    return [fns[name] for name in LOOP_FUNCTIONS]


__all__ = ["Reference", "ClosedLoop", "build_loop", "inverse_dynamics_forms"]
