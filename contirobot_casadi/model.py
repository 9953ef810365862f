"""The symbolic model: every expression built once, as named ``casadi.Function`` objects.

>>> from contirobot_casadi import RobotParams, build_model
>>> model = build_model(RobotParams.paper())
>>> model.fk([0.1, 0.0, 0.2, 0.0]).shape
(6,)

A :class:`Model` is data: integrators, controllers and code generation are
functions of it and never change it.  Its functions take the physical
parameters as the runtime vector ``p`` (:meth:`RobotParams.to_vector`); the
numpy methods evaluate them at the model's own robot.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass, field
from functools import cached_property
import threading
from typing import Callable, Iterator, Mapping, Sequence

import casadi as ca
import numpy as np

from . import codegen
from . import dynamics as dyn
from . import kinematics as kin
from . import tendons as tdn
from .parameters import RobotParams, SectionParams, SymbolicParams, n_params

#: Gauss-Legendre points per section: the smallest order whose successor changes
#: M and G of the default robot by < 1e-9 relative (tests/test_dynamics.py shows it).
DEFAULT_N_QUAD = 6

#: Tolerance on the IK chord residual, relative to the section length.
IK_TOLERANCE = 1e-9


def as_vector(name: str, value: object, size: int) -> np.ndarray:
    """``value`` as a finite float vector of ``size`` entries, or a ``ValueError`` naming it."""
    if type(value) is np.ndarray and value.dtype == np.float64 and value.shape == (size,) \
            and np.isfinite(value).all():
        return value  # the common case, checked cheaply
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a vector of {size} numbers, got {value!r}") from None
    if arr.ndim > 1 and arr.squeeze().ndim <= 1:
        arr = arr.reshape(-1)
    if arr.ndim != 1 or arr.size != size:
        raise ValueError(f"{name} must have shape ({size},), got shape {np.shape(value)}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr))[0])
        raise ValueError(f"{name}[{bad}] is not finite ({arr[bad]!r})")
    return arr


#: Layout of :attr:`Model.fingerprint`'s hashed tuple; a new layout changes every key.
_FINGERPRINT_VERSION = 1
#: Fields of the robot that enter ``p`` (:meth:`RobotParams.to_vector`,
#: :func:`~contirobot_casadi.parameters.param_names`): blanked in :func:`expression_inputs`.
_RUNTIME_FIELDS: dict[type, frozenset[str]] = {
    SectionParams: frozenset(SectionParams.RUNTIME_FIELDS),
    RobotParams: frozenset({"gravity"}),
}


def expression_inputs(robot: RobotParams) -> tuple:
    """The robot as the model's expressions see it: every field but the runtime ones.

    A nested tuple of ``(field, value)`` pairs of ``robot`` and of each of its
    sections and tendons, the fields of ``p`` (:data:`SectionParams.RUNTIME_FIELDS`,
    ``gravity``) left out and every other field kept, so a field added later is
    keyed until it is declared runtime.  The paper's rods (:attr:`RobotParams.
    has_paper_rods`) stand as ``"paper_rods"``: their angles ``-j beta`` follow the
    runtime ``tendon_spacing`` there, and the rest of each rod is fixed by the
    section it belongs to; any other tendon's angle and radius are constants of the
    expressions and are kept.
    """
    def value(obj: object) -> object:
        if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
            blank = _RUNTIME_FIELDS.get(type(obj), frozenset())
            return (type(obj).__name__,) + tuple(
                (f.name, value(getattr(obj, f.name))) for f in dataclasses.fields(obj)
                if f.name not in blank)
        if isinstance(obj, (tuple, list)):
            return tuple(value(v) for v in obj)
        if obj is None or isinstance(obj, (bool, np.bool_, str)):
            return obj if not isinstance(obj, np.bool_) else bool(obj)
        if isinstance(obj, (int, np.integer)):
            return int(obj)  # numpy's own ints (n_disks may be one) key as Python's
        if isinstance(obj, (float, np.floating)):
            return float(obj)  # repr of a float is exact (round-trips)
        raise TypeError(f"expression_inputs cannot key a {type(obj).__name__}: {obj!r}")

    keyed = value(robot)
    if robot.has_paper_rods:
        keyed = tuple(("tendons", "paper_rods") if isinstance(kv, tuple) and kv[0] == "tendons"
                      else kv for kv in keyed)
    return keyed


@dataclass(frozen=True)
class Model:
    """The symbolic PCC model of one robot structure.

    Attributes
    ----------
    robot : RobotParams
        The robot as modelled, whose parameters the numpy methods use (and
        ``default_params`` returns).  Built with ``subdivisions = k``, it is the
        physical robot's :meth:`RobotParams.subdivided` ``(k)``: ``k n`` sections, so
        ``q`` has ``2 k n`` entries, ``p`` those of ``k n`` sections and ``X`` the end
        points of all ``k n`` sub-sections; the tendons are the physical ones.
    n_quad : int
        Gauss-Legendre points per (sub-)section (structural).
    functions : Mapping[str, casadi.Function]
        Named functions, each group built on first use (:class:`LazyFunctions`); inputs are named ``q``, ``qd``, ``qdd``, ``tau``,
        ``f_ext``, ``x``, ``f_tendon``, ``sigma``, ``p``.
    subdivisions : int
        Constant-curvature sections per physical section (default 1).
    """

    robot: RobotParams
    n_quad: int
    functions: Mapping[str, ca.Function] = field(repr=False)
    subdivisions: int = 1

    @property
    def n_sections(self) -> int:
        """Number of sections ``n``."""
        return self.robot.n_sections

    @property
    def nq(self) -> int:
        """Configuration size ``2n``."""
        return 2 * self.n_sections

    @property
    def nx(self) -> int:
        """Task-space size ``3n``."""
        return 3 * self.n_sections

    @property
    def np(self) -> int:
        """Runtime parameter vector size."""
        return n_params(self.n_sections)

    @cached_property
    def p(self) -> np.ndarray:
        """The robot's runtime parameter vector (read-only)."""
        p = self.robot.to_vector()
        p.flags.writeable = False
        return p

    @property
    def n_tendons(self) -> int:
        """Number of tendons and rods ``nt`` (the length of ``f_tendon``)."""
        return self.robot.n_tendons

    @property
    def structure(self) -> dict:
        """What fixes the generated code: sections, disks per section, quadrature order
        (and, not in :attr:`structure_id`, the backbone counts and the tendons)."""
        return {"n_sections": self.n_sections, "disks": list(self.robot.disks),
                "n_quad": self.n_quad, "backbones": list(self.robot.backbone_counts),
                "n_tendons": self.n_tendons}

    @property
    def structure_id(self) -> str:
        """Short stable identity of :attr:`structure`, e.g. ``"n2_d5-5_q5"``."""
        s = self.structure
        return f"n{s['n_sections']}_d{'-'.join(map(str, s['disks']))}_q{s['n_quad']}"

    @cached_property
    def fingerprint(self) -> str:
        """Hash of what determines the expressions of all functions, built without them.

        Two models of equal fingerprint have the same expressions, so a compiled loop
        library keyed by it (:meth:`ClosedLoop.structure_digest`) serves both, their
        physical values passed at run time in ``p``.  Hashed: this package's sources
        (:func:`codegen.package_source_digest`: the code that builds the expressions),
        CasADi's version, ``n_quad``, ``subdivisions`` and the modelled robot
        (:func:`expression_inputs`): every field but those that enter ``p``.  A field
        kept that does not shape the expressions (the robot's ``name``) costs at most a
        recompile; a runtime field kept would cost one per parameter value.  Building
        every function to hash it took seconds (the dynamics); this takes microseconds.
        """
        parts = (_FINGERPRINT_VERSION, codegen.package_source_digest(), ca.__version__,
                 self.n_quad, self.subdivisions, expression_inputs(self.robot))
        return hashlib.sha256(repr(parts).encode()).hexdigest()

    # ----------------------------------------------------------------- numpy API
    def _call(self, name: str, *args: np.ndarray) -> list[np.ndarray]:
        out = self.functions[name](*args, self.p)
        outs = out if isinstance(out, (tuple, list)) else [out]
        return [np.array(o) for o in outs]

    def _q(self, q: object) -> np.ndarray:
        return as_vector("q", q, self.nq)

    def _qd(self, qd: object) -> np.ndarray:
        return as_vector("qd", qd, self.nq)

    def _f(self, f_ext: object) -> np.ndarray:
        return np.zeros(self.nx) if f_ext is None else as_vector("f_ext", f_ext, self.nx)

    def fk(self, q: Sequence[float]) -> np.ndarray:
        """Section end points ``X`` (3n,) [m] at configuration ``q`` (2n,) [rad]."""
        return self._call("fk", self._q(q))[0].ravel()

    def jacobian(self, q: Sequence[float]) -> np.ndarray:
        """``J = dX/dq`` (3n, 2n) [m/rad]."""
        return self._call("jacobian", self._q(q))[0]

    def jacobian_dot(self, q: Sequence[float], qd: Sequence[float]) -> np.ndarray:
        """``Jdot = sum_k dJ/dq_k qd_k`` (3n, 2n) [m/(rad s)]."""
        return self._call("jacobian_dot", self._q(q), self._qd(qd))[0]

    def ik_residual(self, x: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """Configuration (2n,) and per-section chord residual (n,) [m] for end points ``x`` (3n,)."""
        q, res = self._call("ik", as_vector("x", x, self.nx))
        return q.ravel(), res.ravel()

    def ik(self, x: Sequence[float], tol: float = IK_TOLERANCE) -> np.ndarray:
        """Inverse kinematics: ``q`` (2n,) with ``theta_i >= 0`` whose end points are ``x``.

        ``theta_i`` is in ``[0, 2 pi]`` and ``phi_i`` in ``(-pi, pi]`` (0 where
        ``theta_i = 0``), so ``ik(fk(q))`` returns ``q`` for every such ``q``.
        A section bent beyond a full turn (``theta > 2 pi``) crosses itself;
        no ``theta`` of the range reaches its end point, and ik raises an
        error that says so (and names the ``theta``) rather than returning
        ``theta mod 2 pi``, whose end point is elsewhere.

        Parameters
        ----------
        x : array (3n,)
            Section end points [m].
        tol : float
            Reachability tolerance on each section's chord residual, relative
            to the section's length (finite, > 0).

        Raises
        ------
        ValueError
            If ``tol`` is not a finite number > 0, or a section's end point is
            not reachable by an inextensible section with ``theta`` in
            ``[0, 2 pi]`` (chord residual above ``tol`` times its length).
        """
        if isinstance(tol, (bool, np.bool_)) \
                or not isinstance(tol, (int, float, np.integer, np.floating)) \
                or not (math.isfinite(tol) and tol > 0):
            raise ValueError(f"tol must be a finite number > 0, got {tol!r}")
        tol_f = float(tol)
        q, res = self.ik_residual(x)
        for i, r in enumerate(res):
            length = self.robot.sections[i].length
            if abs(r) > tol_f * length:
                turned = _theta_beyond_full_turn(q[2 * i], r, length, tol_f)
                if turned is not None:
                    raise ValueError(
                        f"x is reachable only with section {i} bent beyond a full turn "
                        f"(theta = {turned:.6g} rad > 2 pi, where the section crosses itself); "
                        "ik solves for theta in [0, 2 pi]")
                raise ValueError(
                    f"x is not reachable: section {i} end point is {r:+.3e} m off the chord "
                    f"that an inextensible {length} m section can have (theta = "
                    f"{math.degrees(q[2 * i]):.3f} deg)")
        return q

    def tendon_lengths(self, q: Sequence[float]) -> np.ndarray:
        """Lengths ``L`` (nt,) [m] of the robot's tendons and rods along their paths, in
        the robot's tendon order (the paper's robot: ``L_ij``, section-major)."""
        return self._call("tendon_lengths", self._q(q))[0].ravel()

    def tendon_jacobian(self, q: Sequence[float]) -> np.ndarray:
        """``dL/dq`` (nt, 2n) [m/rad]."""
        return self._call("tendon_jacobian", self._q(q))[0].reshape(self.n_tendons, self.nq)

    def tendon_to_tau(self, q: Sequence[float], f_tendon: Sequence[float]) -> np.ndarray:
        """Generalised forces ``tau = -(dL/dq)^T f`` (2n,) [N m] from tendon tensions
        ``f`` (nt,) [N] (positive pulls)."""
        f = as_vector("f_tendon", f_tendon, self.n_tendons)
        return self._call("tendon_to_tau", self._q(q), f)[0].ravel()

    def statics(self, tensions: Sequence[float], tip_force: Sequence[float] = (0.0, 0.0, 0.0),
                tip_moment: Sequence[float] = (0.0, 0.0, 0.0),
                q0: Sequence[float] | None = None) -> np.ndarray:
        """Static equilibrium ``q`` (2n,) [rad] under tendon tensions and a tip wrench.

        ``tensions`` (n_t,) [N] in the robot's tendon order; ``tip_force`` [N] and
        ``tip_moment`` [N m] (3,) applied to the tip by the environment, base
        frame; ``q0`` the initial guess (default straight).  Solved in ``xi``
        (:func:`contirobot_casadi.statics.solve_statics`, which also gives the tip
        position and tendon lengths); raises ``ValueError`` for a malformed input
        and ``StaticsNotConverged`` (a ``ValueError``, with the residual norm) when
        no equilibrium is found.
        """
        from .statics import solve_statics

        return solve_statics(self, tensions, tip_force, tip_moment, q0).q

    def backbone_points(self, q: Sequence[float], n_points: int = 20) -> np.ndarray:
        """Points along the backbone, base to tip, for drawing: (n * (n_points - 1) + 1, 3) [m].

        Each section is sampled at ``n_points`` equally spaced arc lengths,
        the shared end points counted once; the first row is the base (origin).
        """
        if isinstance(n_points, bool) or not isinstance(n_points, (int, np.integer)) \
                or n_points < 2:
            raise ValueError(f"n_points must be an integer >= 2, got {n_points!r}")
        sig = np.linspace(0.0, 1.0, int(n_points))
        fmap = self.functions["backbone"].map(int(n_points))
        pts = np.array(fmap(self._q(q), np.tile(sig, (self.n_sections, 1)), self.p))
        # pts is (3n, n_points): section i in rows 3i..3i+2.
        rows = [np.zeros((1, 3))]
        for i in range(self.n_sections):
            rows.append(pts[3 * i:3 * i + 3, 1:].T)
        return np.vstack(rows)

    def mass_matrix(self, q: Sequence[float]) -> np.ndarray:
        """Generalised inertia ``M(q)`` (2n, 2n)."""
        return self._call("mass_matrix", self._q(q))[0]

    def coriolis_matrix(self, q: Sequence[float], qd: Sequence[float]) -> np.ndarray:
        """Christoffel Coriolis matrix ``C(q, qd)`` (2n, 2n)."""
        return self._call("coriolis_matrix", self._q(q), self._qd(qd))[0]

    def gravity(self, q: Sequence[float]) -> np.ndarray:
        """``G(q) = dPE/dq`` (2n,) [N m]: gravity and backbone elasticity."""
        return self._call("gravity", self._q(q))[0].ravel()

    def kinetic_energy(self, q: Sequence[float], qd: Sequence[float]) -> float:
        """Kinetic energy [J]."""
        return self._call("kinetic_energy", self._q(q), self._qd(qd))[0].item()

    def potential_energy(self, q: Sequence[float]) -> float:
        """Potential energy [J] (elastic plus gravitational; zero-point at the base)."""
        return self._call("potential_energy", self._q(q))[0].item()

    def forward_dynamics(self, q: Sequence[float], qd: Sequence[float], tau: Sequence[float],
                         f_ext: Sequence[float] | None = None) -> np.ndarray:
        """``qdd = M^-1 (tau - C qd - G - D qd - J^T f_ext)`` (2n,) [rad/s^2].

        ``f_ext`` (3n,) [N] is the force each section end applies to the environment.
        """
        return self._call("forward_dynamics", self._q(q), self._qd(qd),
                          as_vector("tau", tau, self.nq), self._f(f_ext))[0].ravel()

    def inverse_dynamics(self, q: Sequence[float], qd: Sequence[float], qdd: Sequence[float],
                         f_ext: Sequence[float] | None = None) -> np.ndarray:
        """``tau = M qdd + C qd + G + D qd + J^T f_ext`` (2n,) [N m]."""
        return self._call("inverse_dynamics", self._q(q), self._qd(qd),
                          as_vector("qdd", qdd, self.nq), self._f(f_ext))[0].ravel()


def _theta_beyond_full_turn(t: float, residual: float, length: float, tol: float
                            ) -> float | None:
    """The bending ``theta > 2 pi`` that reaches a section end point ik could not, if any.

    ik's ``t = theta mod 2 pi`` keeps the chord's direction, and an arc of
    bending ``theta`` has chord ``2 L |sin(theta / 2)| / theta = 2 L sin(t / 2) / theta``,
    so the chord length ``c`` fixes ``theta = 2 L sin(t / 2) / c``; it must be
    ``t + 2 pi k`` for a whole ``k >= 1``.
    """
    half = 0.5 * t
    c = residual + length * (math.sin(half) / half if half else 1.0)
    if c <= 0 or math.sin(half) <= 0:
        return None
    k = round((2 * length * math.sin(half) / c - t) / (2 * math.pi))
    if k < 1:
        return None
    theta = t + 2 * math.pi * k
    return theta if abs(2 * length * math.sin(half) / theta - c) <= tol * length else None


def _function(name: str, inputs: dict[str, ca.SX], outputs: dict[str, ca.SX]) -> ca.Function:
    """A Function with named inputs/outputs, outputs common-subexpression-eliminated."""
    outs = [ca.cse(o) for o in outputs.values()]
    return ca.Function(name, list(inputs.values()), outs, list(inputs), list(outputs))


def bending_energy_weights(pv: SymbolicParams) -> ca.SX:
    """Per entry of ``xi`` (2n,), ``n_b E I_a / (2 L)``: ``V_bend = sum w xi^2`` [J/rad^2]."""
    out = []
    for i in range(pv.n_sections):
        sec = pv.section(i)
        k = sec.backbone_count * sec.youngs_modulus * sec.backbone_second_moment \
            / (2.0 * sec.length)
        out += [k, k]
    return ca.vertcat(*out)


def _forward_dynamics_q(q: ca.SX, qd: ca.SX, tau: ca.SX, f_ext: ca.SX, p: ca.SX,
                        fd_xi: ca.Function) -> ca.SX:
    """``qdd`` (2n,) of the paper's coordinates, computed through ``xi`` (docs/MODEL.md).

    Per section, with ``Phi_i = sum_{k<=i} phi_k``, ``e_r = (cos Phi_i, sin Phi_i)`` and
    ``e_t = (-sin Phi_i, cos Phi_i)``: ``tau`` maps to ``(tau_theta, tau_Phi)``
    (``tau_Phi_i = tau_phi_i - tau_phi_{i+1}``) and to
    ``tau_xi = e_r tau_theta + e_t tau_Phi / theta``; then ``xidd = FD_xi`` and
    ``thetadd = e_r . xidd + theta Phid^2``, ``Phidd = (e_t . xidd - 2 thetad Phid)/theta``.
    On a straight section (``theta_i = 0`` exactly) ``tau_Phi_i`` does no work and is
    ignored, ``phidd_i = 0`` by convention (``Phidd_i = Phidd_{i-1}``), and ``thetadd_i``
    is the limit ``theta_i -> 0`` at fixed ``Phi_i``.
    """
    n = q.numel() // 2
    xi_q = kin.xi_from_q(q)
    xid_q = ca.mtimes(ca.jacobian(xi_q, q), qd)
    big_phi, big_phid = [], []
    acc, accd = ca.SX(0), ca.SX(0)
    for i in range(n):
        acc, accd = acc + q[2 * i + 1], accd + qd[2 * i + 1]
        big_phi.append(acc)
        big_phid.append(accd)
    geo = []
    tau_xi = []
    for i in range(n):
        theta = q[2 * i]
        straight = theta == 0
        t_safe = ca.if_else(straight, 1.0, theta)
        c, s = ca.cos(big_phi[i]), ca.sin(big_phi[i])
        tau_big_phi = tau[2 * i + 1] - (tau[2 * i + 3] if i + 1 < n else 0.0)
        tang = ca.if_else(straight, 0.0, tau_big_phi / t_safe)
        tau_xi += [c * tau[2 * i] - s * tang, s * tau[2 * i] + c * tang]
        geo.append((theta, straight, t_safe, c, s))
    xidd = fd_xi(xi_q, xid_q, ca.vertcat(*tau_xi), f_ext, p)
    out, prev = [], ca.SX(0)
    for i, (theta, straight, t_safe, c, s) in enumerate(geo):
        ax, ay = xidd[2 * i], xidd[2 * i + 1]
        thdd = c * ax + s * ay + theta * big_phid[i] ** 2
        phidd_abs = ca.if_else(straight, prev,
                               (-s * ax + c * ay - 2.0 * qd[2 * i] * big_phid[i]) / t_safe)
        out += [thdd, phidd_abs - prev]
        prev = phidd_abs
    return ca.vertcat(*out)


class LazyFunctions(Mapping):
    """The model's named functions, each group built on first use.

    Building the dynamics of a many-section robot takes a minute (the Coriolis
    terms dominate), while its kinematics, tendon lengths and potential energy
    take well under a second; a statics or kinematics user should not wait for
    the dynamics.  The names of every group are known up front, so iterating,
    ``len`` and ``in`` never build anything; looking a function up builds its
    group (once, under a lock: thread-safe).

    Parameters
    ----------
    groups : mapping of str to (tuple of str, callable)
        Per group, the names of its functions and a builder returning the list
        of those ``casadi.Function`` objects.
    """

    def __init__(self, groups: Mapping[str, tuple[tuple[str, ...], Callable[[], list]]]) -> None:
        self._groups = dict(groups)
        self._group_of = {name: g for g, (names, _) in self._groups.items() for name in names}
        self._built: dict[str, ca.Function] = {}
        # Re-entrant: a group may be built from others (statics reads the kinematics).
        self._lock = threading.RLock()

    def __getitem__(self, name: str) -> ca.Function:
        try:
            return self._built[name]
        except KeyError:
            pass
        group = self._group_of[name]  # KeyError for an unknown name, as a dict
        with self._lock:
            if name not in self._built:
                self._build(group)
        return self._built[name]

    def _build(self, group: str) -> None:
        names, builder = self._groups[group]
        made = {f.name(): f for f in builder()}
        if set(made) != set(names):
            raise RuntimeError(f"function group {group!r} built {sorted(made)}, "
                               f"declared {sorted(names)}")
        self._built.update(made)
        self._groups[group] = (names, None)  # built: what the builder holds can go

    def __iter__(self) -> Iterator[str]:
        return iter(self._group_of)

    def __len__(self) -> int:
        return len(self._group_of)

    def __contains__(self, name: object) -> bool:
        return name in self._group_of

    def built_groups(self) -> list[str]:
        """The groups built so far (for tests and progress messages)."""
        return [g for g, (names, _) in self._groups.items() if names[0] in self._built]

    def __repr__(self) -> str:
        return f"LazyFunctions({len(self)} functions, built: {self.built_groups()})"


class _Expressions:
    """The symbols and intermediate expressions of one robot structure, each built on demand.

    The pattern of :class:`controllers.ControlContext`: a group of functions reads
    what it needs, and nothing else is computed.
    """

    def __init__(self, robot: RobotParams, n_quad: int) -> None:
        n = robot.n_sections
        self.robot, self.n = robot, n
        nq, nx = 2 * n, 3 * n
        self.q = ca.SX.sym("q", nq)
        self.qd = ca.SX.sym("qd", nq)
        self.qdd = ca.SX.sym("qdd", nq)
        self.tau = ca.SX.sym("tau", nq)
        self.f_ext = ca.SX.sym("f_ext", nx)
        self.x = ca.SX.sym("x", nx)
        self.sigma = ca.SX.sym("sigma", n)
        self.p = ca.SX.sym("p", n_params(n))
        self.pv = SymbolicParams(self.p, n, robot.backbone_counts)
        self.samples = dyn.ArcSamples.build(robot.disks, int(n_quad))
        # The dynamics are built in the regular coordinates xi, where they are analytic at
        # the straight pose, and mapped to the paper's q through xi(q) (docs/MODEL.md).
        self.xi = ca.SX.sym("xi", nq)
        self.xid = ca.SX.sym("xid", nq)
        self.xidd = ca.SX.sym("xidd", nq)

    # ------------------------------------------------------------ kinematics
    @cached_property
    def xk(self) -> ca.SX:
        return kin.forward_kinematics(self.q, self.pv)

    @cached_property
    def jac(self) -> ca.SX:
        return ca.jacobian(self.xk, self.q)

    @cached_property
    def x_xi(self) -> ca.SX:
        return kin.xi_forward_kinematics(self.xi, self.pv)

    @cached_property
    def jac_xi(self) -> ca.SX:
        return ca.jacobian(self.x_xi, self.xi)

    @cached_property
    def xi_q(self) -> ca.SX:
        return kin.xi_from_q(self.q)

    @cached_property
    def a_q(self) -> ca.SX:
        """``A = dxi/dq`` (2n, 2n)."""
        return ca.jacobian(self.xi_q, self.q)

    @cached_property
    def xid_q(self) -> ca.SX:
        return ca.mtimes(self.a_q, self.qd)

    # ------------------------------------------------------------ energy, inertia
    @cached_property
    def lumped(self) -> dyn.LumpedInertia:
        # The rods' sliding inertia (tendons are massless); the paper's rods as before.
        robot = self.robot
        slides = None if robot.has_paper_rods else tdn.rod_slides(
            robot, self.pv, tdn.xi_tendon_lengths(self.xi, self.pv, robot))
        return dyn.lumped_inertia(self.xi, self.pv, self.samples, slides)

    @cached_property
    def pe_xi(self) -> ca.SX:
        lumped, pv = self.lumped, self.pv
        return ca.dot(bending_energy_weights(pv), self.xi * self.xi) - lumped.chain.finalize(
            sum((m_k * ca.dot(pv.gravity, y) for m_k, y in lumped.gravity_points), ca.SX(0)))

    @cached_property
    def rotational(self) -> tuple[ca.SX, ca.SX]:
        return dyn.rotational_terms(self.xi, self.xid, self.pv, self.samples, self.lumped)

    @cached_property
    def m_xi(self) -> ca.SX:
        return dyn.mass_matrix(self.xi, self.lumped) + self.rotational[0]

    @cached_property
    def c_qd_xi(self) -> ca.SX:
        return dyn.coriolis_vector(self.xi, self.xid, self.lumped) + self.rotational[1]

    @cached_property
    def c_xi(self) -> ca.SX:
        return dyn.coriolis_matrix(self.xi, self.xid, self.lumped) \
            + dyn.rotational_coriolis_matrix(self.xi, self.xid, self.rotational[0])

    @cached_property
    def g_xi(self) -> ca.SX:
        return dyn.gravity_vector(self.xi, self.pv, self.lumped)

    @cached_property
    def dissipative_xi(self) -> ca.SX:
        """``D xid + J^T f_ext`` in xi (2n,): damping and the contact force."""
        return ca.mtimes(dyn.damping_matrix_xi(self.xi, self.pv), self.xid) \
            + ca.mtimes(self.jac_xi.T, self.f_ext)

    @cached_property
    def bias_xi(self) -> ca.SX:
        """``C xid + G + D xid + J^T f_ext`` in xi (2n,)."""
        return self.c_qd_xi + self.g_xi + self.dissipative_xi

    @cached_property
    def euler_lagrange_xi(self) -> ca.SX:
        """``M xidd + C xid + G`` in xi (2n,) without forming ``M``
        (:func:`dynamics.euler_lagrange`): 15 % fewer instructions than the product with
        ``M`` at two sections, O(n).  What a computed-torque law needs (no damping, no
        contact force)."""
        return dyn.euler_lagrange(self.xi, self.xid, self.xidd, self.pv, self.samples,
                                  self.lumped)

    @cached_property
    def inertial_xi(self) -> ca.SX:
        """``M xidd + C xid`` in xi (2n,) without forming ``M``: :attr:`euler_lagrange_xi`
        without gravity and elasticity ``G`` (:func:`dynamics.euler_lagrange`,
        ``potential=False``)."""
        return dyn.euler_lagrange(self.xi, self.xid, self.xidd, self.pv, self.samples,
                                  self.lumped, potential=False)

    @cached_property
    def inverse_dynamics_xi(self) -> ca.SX:
        """``M xidd + bias`` in xi (2n,): :attr:`euler_lagrange_xi` plus the dissipative terms."""
        return self.euler_lagrange_xi + self.dissipative_xi

    # ------------------------------------------------------------ function groups
    def kinematics_functions(self) -> list[ca.Function]:
        q, qd, p, pv, xi, xid, n = self.q, self.qd, self.p, self.pv, self.xi, self.xid, self.n
        q_ik, res_ik = kin.inverse_kinematics(self.x, pv)
        frames = kin.section_frames(q, pv)
        backbone = ca.vertcat(*[kin.point_on_section(q, pv, i, self.sigma[i]
                                                     * pv.section(i).length, frames)
                                for i in range(n)])
        q_of_xi, qd_of_xi = kin.q_from_xi(xi, xid)
        return [
            _function("fk", {"q": q, "p": p}, {"x": self.xk}),
            _function("jacobian", {"q": q, "p": p}, {"J": self.jac}),
            _function("jacobian_dot", {"q": q, "qd": qd, "p": p},
                      {"Jdot": ca.jtimes(self.jac, q, qd)}),
            _function("ik", {"x": self.x, "p": p}, {"q": q_ik, "residual": res_ik}),
            _function("backbone", {"q": q, "sigma": self.sigma, "p": p}, {"points": backbone}),
            # The regular coordinates: conversions, kinematics in xi.
            _function("xi_from_q", {"q": q, "qd": qd, "p": p},
                      {"xi": self.xi_q, "xid": self.xid_q}),
            _function("q_from_xi", {"xi": xi, "xid": xid, "p": p},
                      {"q": q_of_xi, "qd": qd_of_xi}),
            _function("xi_jacobian", {"q": q, "p": p}, {"A": self.a_q}),
            _function("fk_xi", {"xi": xi, "p": p}, {"x": self.x_xi}),
            _function("jacobian_xi", {"xi": xi, "p": p}, {"J": self.jac_xi}),
            _function("jacobian_dot_xi", {"xi": xi, "xid": xid, "p": p},
                      {"Jdot": ca.jtimes(self.jac_xi, xi, xid)}),
            ca.Function("default_params", [], [ca.DM(self.robot.to_vector())], [], ["p"]),
        ]

    def tendon_functions(self) -> list[ca.Function]:
        """Tendon lengths, their Jacobian and ``tendon_to_tau``, in q and xi (tendons.py)."""
        return tdn.tendon_functions(self.robot, self.pv, self.q, self.xi, self.p)

    def energy_functions(self) -> list[ca.Function]:
        """The potential energy: all that statics needs besides kinematics and tendons."""
        return [
            _function("potential_energy", {"q": self.q, "p": self.p},
                      {"V": dyn.potential_energy(self.q, self.pv, self.samples)}),
            _function("potential_energy_xi", {"xi": self.xi, "p": self.p}, {"V": self.pe_xi}),
        ]

    def dynamics_functions(self) -> list[ca.Function]:
        q, qd, qdd, tau, f_ext, p = self.q, self.qd, self.qdd, self.tau, self.f_ext, self.p
        xi, xid, xidd, pv = self.xi, self.xid, self.xidd, self.pv
        m_xi, c_qd_xi, c_xi, g_xi, bias_xi = self.m_xi, self.c_qd_xi, self.c_xi, self.g_xi, \
            self.bias_xi
        # q -> xi and the paper's functions by composition: M = A^T M_xi A, A = dxi/dq, ...
        xi_q, a_q, xid_q = self.xi_q, self.a_q, self.xid_q
        m_at = ca.Function("m_xi", [xi, p], [m_xi])(xi_q, p)
        m = ca.mtimes([a_q.T, m_at, a_q])
        c_qd = ca.mtimes(a_q.T, ca.Function("cqd_xi", [xi, xid, p], [c_qd_xi])(xi_q, xid_q, p)
                         + ca.mtimes(m_at, dyn._velocity_product(xi_q, q, qd)))
        c = ca.mtimes(a_q.T, ca.mtimes(ca.Function("c_xi", [xi, xid, p], [c_xi])(xi_q, xid_q, p),
                                       a_q) + ca.mtimes(m_at, ca.jtimes(a_q, q, qd)))
        g = ca.mtimes(a_q.T, ca.Function("g_xi", [xi, p], [g_xi])(xi_q, p))
        robot = self.robot
        ke = dyn.kinetic_energy(q, qd, pv, self.samples, None if robot.has_paper_rods else
                                tdn.rod_slides(robot, pv, tdn.xi_tendon_lengths(
                                    self.xi_q, pv, robot)))
        d_qd = ca.mtimes(dyn.damping_matrix(q, pv), qd)
        bias = c_qd + g + d_qd + ca.mtimes(self.jac.T, f_ext)
        fd_xi = dyn.cholesky_solve(m_xi, tau - bias_xi)
        fd_xi_fun = ca.Function("fd_xi", [xi, xid, tau, f_ext, p], [fd_xi])
        qdd_fd = _forward_dynamics_q(q, qd, tau, f_ext, p, fd_xi_fun)
        return [
            _function("mass_matrix", {"q": q, "p": p}, {"M": m}),
            _function("coriolis_matrix", {"q": q, "qd": qd, "p": p}, {"C": c}),
            _function("coriolis", {"q": q, "qd": qd, "p": p}, {"C_qd": c_qd}),
            _function("gravity", {"q": q, "p": p}, {"G": g}),
            _function("kinetic_energy", {"q": q, "qd": qd, "p": p}, {"T": ke}),
            _function("forward_dynamics",
                      {"q": q, "qd": qd, "tau": tau, "f_ext": f_ext, "p": p}, {"qdd": qdd_fd}),
            _function("inverse_dynamics",
                      {"q": q, "qd": qd, "qdd": qdd, "f_ext": f_ext, "p": p},
                      {"tau": ca.mtimes(m, qdd) + bias}),
            _function("mass_matrix_xi", {"xi": xi, "p": p}, {"M": m_xi}),
            _function("coriolis_matrix_xi", {"xi": xi, "xid": xid, "p": p}, {"C": c_xi}),
            _function("coriolis_xi", {"xi": xi, "xid": xid, "p": p}, {"C_qd": c_qd_xi}),
            _function("gravity_xi", {"xi": xi, "p": p}, {"G": g_xi}),
            _function("kinetic_energy_xi", {"xi": xi, "xid": xid, "p": p},
                      {"T": dyn.kinetic_energy_xi(xi, xid, pv, self.samples, self.lumped)}),
            _function("forward_dynamics_xi",
                      {"xi": xi, "xid": xid, "tau": tau, "f_ext": f_ext, "p": p},
                      {"xidd": fd_xi}),
            _function("bias_xi", {"xi": xi, "xid": xid, "f_ext": f_ext, "p": p},
                      {"h": bias_xi}),
            _function("dissipative_xi", {"xi": xi, "xid": xid, "f_ext": f_ext, "p": p},
                      {"h_d": self.dissipative_xi}),
            _function("euler_lagrange_xi", {"xi": xi, "xid": xid, "xidd": xidd, "p": p},
                      {"tau": self.euler_lagrange_xi}),
            _function("inverse_dynamics_xi",
                      {"xi": xi, "xid": xid, "xidd": xidd, "f_ext": f_ext, "p": p},
                      {"tau": self.inverse_dynamics_xi}),
            _function("inertial_xi", {"xi": xi, "xid": xid, "xidd": xidd, "p": p},
                      {"tau": self.inertial_xi}),
        ]


#: The model's function groups and their names, in the order of the C library.
FUNCTION_GROUPS: dict[str, tuple[str, ...]] = {
    "kinematics": ("fk", "jacobian", "jacobian_dot", "ik", "backbone", "xi_from_q",
                   "q_from_xi", "xi_jacobian", "fk_xi", "jacobian_xi", "jacobian_dot_xi",
                   "default_params"),
    "tendons": ("tendon_lengths", "tendon_jacobian", "tendon_to_tau", "tendon_lengths_xi",
                "tendon_jacobian_xi", "tendon_to_tau_xi"),
    "energy": ("potential_energy", "potential_energy_xi"),
    "dynamics": ("mass_matrix", "coriolis_matrix", "coriolis", "gravity", "kinetic_energy",
                 "forward_dynamics", "inverse_dynamics", "mass_matrix_xi",
                 "coriolis_matrix_xi", "coriolis_xi", "gravity_xi", "kinetic_energy_xi",
                 "forward_dynamics_xi", "bias_xi", "dissipative_xi", "euler_lagrange_xi",
                 "inverse_dynamics_xi", "inertial_xi"),
    # Built from the kinematics, tendon and energy groups (statics.py), not the dynamics.
    "statics": ("statics", "statics_residual"),
}


def build_model(robot: RobotParams | None = None, n_quad: int = DEFAULT_N_QUAD,
                subdivisions: int = 1) -> Model:
    """The symbolic model of the robot's structure; each group of functions is built once,
    on first use (:class:`LazyFunctions`).

    Kinematics, tendon lengths and the potential energy are ready in well under a
    second even for many sections; the dynamics (mass matrix, Coriolis terms,
    forward and inverse dynamics) are built when first asked for (seconds for two
    sections, a minute for eight).

    Parameters
    ----------
    robot : RobotParams, optional
        The robot (default :meth:`RobotParams.paper`).  Its sections, disks,
        backbone counts and tendons fix the structure; its physical values become
        the default ``p`` of the numpy methods.
    n_quad : int
        Gauss-Legendre points per (sub-)section (>= 2).
    subdivisions : int
        ``k >= 1`` constant-curvature sections per physical section
        (:meth:`RobotParams.subdivided`; disks and tendons stay where they are).
        The model's ``robot``, ``q`` and ``p`` are then those of the ``k n``
        sub-sections (:class:`Model`).

    Returns
    -------
    Model

    Raises
    ------
    ValueError
        For an invalid argument, or ``subdivisions`` that do not divide a
        section's ``n_disks``.
    """
    robot = RobotParams.paper() if robot is None else robot
    if not isinstance(robot, RobotParams):
        raise ValueError(f"robot must be a RobotParams, got {robot!r}")
    if isinstance(n_quad, bool) or not isinstance(n_quad, (int, np.integer)) or n_quad < 2:
        raise ValueError(f"n_quad must be an integer >= 2, got {n_quad!r}")
    robot = robot.subdivided(subdivisions)
    ex = _Expressions(robot, int(n_quad))
    built: list[Model] = []  # the statics are functions of the model's other groups

    def statics() -> list[ca.Function]:
        from .statics import statics_functions

        return list(statics_functions(built[0]).values())

    builders = {"kinematics": ex.kinematics_functions, "energy": ex.energy_functions,
                "dynamics": ex.dynamics_functions, "tendons": ex.tendon_functions,
                "statics": statics}
    functions = LazyFunctions({g: (names, builders[g]) for g, names in FUNCTION_GROUPS.items()})
    built.append(Model(robot=robot, n_quad=int(n_quad), functions=functions,
                       subdivisions=int(subdivisions)))
    return built[0]
