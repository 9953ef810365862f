"""Tension allocation: realising a commanded generalised force by tendon tensions.

A controller returns the generalised force ``tau_c`` (nq,) of the regular
coordinates ``xi``; a tendon-driven robot can only apply tensions ``f`` (nt,)
[N], which act on it as ``tau = B(xi) f`` with ``B = -(dL/dxi)^T`` (nq, nt),
``L(xi)`` the tendon lengths [m].  :class:`TensionAllocation` chooses ``f``
(docs/MODEL.md, "Tension allocation"):

1. ``f_alloc = f0 + sum_k alpha_k z_k``: the minimum-norm solution
   ``f0 = B^+ tau_c`` of ``B f = tau_c`` plus null-space pretension.  The
   tendons spanning the same sections form a group ``k`` (:func:`tendon_groups`);
   ``z_k = N 1_k`` is the null-space part of its indicator (``N = I - B^+ B``;
   for the paper's rods ``z_k = 1_k`` exactly), and ``alpha_k >= 0`` is the
   smallest lift bringing every liftable tendon of the group to ``f_min``
   (a few Gauss-Seidel sweeps over the groups, which couple only through
   routing).  A closed-form CasADi expression, continuous in ``xi`` and
   ``tau_c``; every term but ``f0`` is in the null space, so
   ``B f_alloc = tau_c`` exactly, and ``f_alloc = f0`` when ``f0`` is already
   above ``f_min``.
2. ``f = clip(f_alloc, f_min, f_max)``: what the actuators apply.  When the bounds
   and ``B f = tau_c`` cannot both hold (a tight ``f_max``, a command that
   needs a tendon to push), the robot gets ``B f``, not ``tau_c``: saturation
   shows in the result.

The bounds are runtime parameters of the closed loop (entries of ``P``, no
rebuild); only the sweep count is structure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import casadi as ca
import numpy as np

from .dynamics import cholesky_solve

#: Default lower bound of a pull-only tendon [N]: a small pretension that keeps
#: the cables taut (a rod's default lower bound is -inf: it pushes too).
DEFAULT_PRETENSION = 0.1
#: Default Gauss-Seidel sweeps of the pretension lift (see :meth:`TensionAllocation.law`).
DEFAULT_SWEEPS = 6
#: The two actuation modes of a closed loop (:attr:`SimOptions.actuation`).
ACTUATIONS = ("torque", "tendons")

Bound = float | Sequence[float] | None


def _bound(name: str, value: Bound) -> float | tuple[float, ...] | None:
    """``value`` as None, a float or a tuple of floats; NaN and non-numbers rejected."""
    if value is None:
        return None
    if isinstance(value, (bool, np.bool_, str, bytes)):
        raise ValueError(f"TensionAllocation.{name} must be a number [N] or one per tendon, "
                         f"got {value!r}")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"TensionAllocation.{name} must be a number [N] or one per tendon, "
                         f"got {value!r}") from None
    if arr.ndim > 1 or arr.size == 0:
        raise ValueError(f"TensionAllocation.{name} must be a number [N] or a list of one per "
                         f"tendon, got shape {arr.shape}")
    if np.any(np.isnan(arr)):
        raise ValueError(f"TensionAllocation.{name} must not be NaN, got {arr.tolist()}")
    return float(arr) if arr.ndim == 0 else tuple(arr.tolist())


@dataclass(frozen=True)
class TensionAllocation:
    """How commanded generalised forces become tendon tensions (module docstring).

    Parameters
    ----------
    f_min : float or sequence (nt,) or None
        Lower bound of each tension [N], in the robot's tendon order.  None
        (default): :data:`DEFAULT_PRETENSION` for a pull-only tendon, ``-inf``
        for a push-pull rod.  A pull-only tendon needs ``f_min >= 0``.
    f_max : float or sequence (nt,) or None
        Upper bound [N]; None (default): ``+inf``, no limit.
    sweeps : int
        Gauss-Seidel sweeps over the tendon groups (structure: compiled into the
        loop); one is exact when the groups' lifts are independent (the paper's rods).
    """

    f_min: float | tuple[float, ...] | None = None
    f_max: float | tuple[float, ...] | None = None
    sweeps: int = DEFAULT_SWEEPS

    def __post_init__(self) -> None:
        object.__setattr__(self, "f_min", _bound("f_min", self.f_min))
        object.__setattr__(self, "f_max", _bound("f_max", self.f_max))
        it = self.sweeps
        if isinstance(it, (bool, np.bool_)) or not isinstance(it, (int, np.integer)) \
                or not 1 <= it <= 50:
            raise ValueError(f"TensionAllocation.sweeps must be a whole number from 1 to 50, "
                             f"got {it!r}")
        object.__setattr__(self, "sweeps", int(it))
        lo, hi = self.f_min, self.f_max
        if isinstance(lo, float) and lo == math.inf:
            raise ValueError("TensionAllocation.f_min must be < inf, got inf")
        if isinstance(hi, float) and hi == -math.inf:
            raise ValueError("TensionAllocation.f_max must be > -inf, got -inf")
        if isinstance(lo, float) and isinstance(hi, float) and lo > hi:
            raise ValueError(f"TensionAllocation.f_min = {lo:g} N is above "
                             f"TensionAllocation.f_max = {hi:g} N")

    # ------------------------------------------------------------------ bounds
    def bounds(self, model) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001 - Model
        """Per-tendon bounds ``(f_min (nt,), f_max (nt,))`` [N] for ``model``'s tendons.

        Raises
        ------
        ValueError
            On a bound list of the wrong length, ``f_min > f_max`` for some
            tendon, or a negative ``f_min`` on a pull-only tendon.
        """
        nt = n_tendons(model)
        kinds = tendon_kinds(model)
        lo = np.array([DEFAULT_PRETENSION if k == "tendon" else -math.inf for k in kinds]) \
            if self.f_min is None else self._per_tendon("f_min", self.f_min, nt)
        hi = np.full(nt, math.inf) if self.f_max is None else \
            self._per_tendon("f_max", self.f_max, nt)
        for k in range(nt):
            if lo[k] == math.inf:
                raise ValueError(f"TensionAllocation.f_min[{k}] must be < inf, got inf")
            if hi[k] == -math.inf:
                raise ValueError(f"TensionAllocation.f_max[{k}] must be > -inf, got -inf")
            if lo[k] > hi[k]:
                raise ValueError(f"TensionAllocation.f_min[{k}] = {lo[k]:g} N is above "
                                 f"TensionAllocation.f_max[{k}] = {hi[k]:g} N (tendon {k + 1})")
            if kinds[k] == "tendon" and lo[k] < 0:
                raise ValueError(f"TensionAllocation.f_min: tendon {k + 1} can only pull, so "
                                 f"its f_min must be >= 0 N, got {lo[k]:g} N")
        return lo, hi

    @staticmethod
    def _per_tendon(name: str, value: float | tuple[float, ...], nt: int) -> np.ndarray:
        if isinstance(value, float):
            return np.full(nt, value)
        if len(value) != nt:
            raise ValueError(f"TensionAllocation.{name} must have one entry per tendon ({nt}), "
                             f"got {len(value)}")
        return np.array(value, dtype=float)

    def param_vector(self, model) -> np.ndarray:  # noqa: ANN001 - Model
        """``[f_min; f_max]`` (2 nt,) [N]: the allocation's entries of the loop's ``P``."""
        lo, hi = self.bounds(model)
        return np.concatenate([lo, hi])

    # ------------------------------------------------------------------ the law
    def law(self, b: ca.SX, tau: ca.SX, f_min: ca.SX, f_max: ca.SX,
            groups: Sequence[Sequence[int]]) -> tuple[ca.SX, ca.SX]:
        """Tensions for the commanded ``tau``: ``(f_alloc, f)``, both (nt,) [N].

        Parameters
        ----------
        b : SX (nq, nt)
            ``B = -(dL/dxi)^T`` [m] at the current configuration (full row rank).
        tau : SX (nq,)
            Commanded generalised force of ``xi`` [N m].
        f_min, f_max : SX (nt,)
            Bounds [N] (``-inf`` / ``+inf`` allowed).
        groups : sequence of index lists
            Tendons lifted together (:func:`tendon_groups`: those spanning the same
            sections).

        Returns
        -------
        f_alloc : SX (nt,)
            ``f0 + sum_k alpha_k z_k``: satisfies ``B f_alloc = tau`` exactly.
        f : SX (nt,)
            ``clip(f_alloc, f_min, f_max)``: what the actuators apply.
        """
        nq, nt = b.shape
        bbt = ca.mtimes(b, b.T)
        # B^+ = B^T (B B^T)^-1 column by column: the minimum-norm solution f0 = B^+ tau
        # and the projector onto the null space, N = I - B^+ B.
        bpinv = ca.horzcat(*[ca.mtimes(b.T, cholesky_solve(bbt, ca.SX.eye(nq)[:, k]))
                             for k in range(nq)])
        null = ca.SX.eye(nt) - ca.mtimes(bpinv, b)
        f = ca.mtimes(bpinv, tau)
        # One lifting direction per group: the null-space part of its indicator (for
        # the paper's rods exactly the indicator: equal tensions in a section's three
        # rods do nothing).  A tendon whose entry is not positive cannot be lifted.
        lifts = []
        for g in groups:
            z = ca.mtimes(null, ca.DM([1.0 if j in g else 0.0 for j in range(nt)]))
            ok = [z[j] > _LIFTABLE for j in g]
            lifts.append((g, z, ok, ca.SX(0)))
        for _ in range(self.sweeps):
            # Gauss-Seidel over the groups: the smallest alpha_k >= 0 that brings each
            # liftable tendon of the group to f_min, given the others' lifts.
            for i, (g, z, ok, alpha) in enumerate(lifts):
                need = [ca.if_else(c, (f_min[j] - f[j]) / ca.if_else(c, z[j], 1.0), -ca.inf)
                        for j, c in zip(g, ok)]
                new = ca.fmax(0.0, alpha + _max(need))
                f = f + (new - alpha) * z
                lifts[i] = (g, z, ok, new)
        return f, ca.fmin(ca.fmax(f, f_min), f_max)


#: A lifting direction's entry below this is treated as zero (the tendon cannot be
#: lifted within the null space); entries are O(1) (projections of 0/1 vectors).
_LIFTABLE = 1e-6


def _max(values: Sequence[ca.SX]) -> ca.SX:
    out = values[0]
    for v in values[1:]:
        out = ca.fmax(out, v)
    return out


def tendon_groups(model) -> list[list[int]]:  # noqa: ANN001 - Model
    """Indices of the tendons that run through the same sections, one list per span.

    The tendons ending at one section (the paper's three rods of a section, or a
    tendon-driven robot's three tendons ending there) are lifted together: equal
    tensions in them bend nothing, so pretension lives in their span.
    """
    tendons = getattr(model.robot, "tendons", None)
    nt = n_tendons(model)
    if tendons is None or len(tendons) != nt:
        return [list(range(k, min(k + 3, nt))) for k in range(0, nt, 3)]
    spans: dict = {}
    for j, t in enumerate(tendons):
        spans.setdefault((t.start_section, t.end_section), []).append(j)
    return list(spans.values())


def n_tendons(model) -> int:  # noqa: ANN001 - Model
    """Number of tendons (and rods) of ``model``: the size of its tendon lengths."""
    return int(model.functions["tendon_lengths_xi"].size1_out(0))


def tendon_kinds(model) -> tuple[str, ...]:  # noqa: ANN001 - Model
    """``"tendon"`` (pulls only) or ``"rod"`` (pushes too) per tendon of ``model``."""
    nt = n_tendons(model)
    tendons = getattr(model.robot, "tendons", None)
    if tendons is None:  # a robot without a tendon list: the paper's push-pull rods
        return ("rod",) * nt
    if len(tendons) != nt:
        raise ValueError(f"the model has {nt} tendon lengths but its robot lists "
                         f"{len(tendons)} tendons")
    return tuple(t.kind for t in tendons)


def tendon_matrix(model, xi: ca.SX, p: ca.SX) -> ca.SX:  # noqa: ANN001 - Model
    """``B(xi) = -(dL/dxi)^T`` (nq, nt) [m]: tensions [N] to generalised forces of ``xi``."""
    lengths = model.functions["tendon_lengths_xi"](xi, p)
    return -ca.jacobian(lengths, xi).T


__all__ = ["ACTUATIONS", "DEFAULT_SWEEPS", "DEFAULT_PRETENSION", "TensionAllocation",
           "n_tendons", "tendon_groups", "tendon_kinds", "tendon_matrix"]
