"""The environment: unilateral linear springs ("walls") on task-space components.

For a wall on component ``c`` of ``X`` at position ``x_e`` with stiffness
``k_e``, the force the robot applies to it is ``F_c = k_e max(0, X_c - x_e)``
(or ``k_e (X_c - x_e)`` for a bilateral spring).  ``F_e`` is what a force
sensor reads and what the force controllers feed back.  A wall's position may
switch at given times (the paper's experiment A).

Positions, switch times and stiffnesses are runtime parameters of the compiled
simulation; which components carry walls, and how many positions each has, is
structure.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .parameters import _check_real


@dataclass(frozen=True)
class Wall:
    """A spring wall on one task-space component.

    Parameters
    ----------
    component : int
        Index into ``X = [x_1, y_1, z_1, x_2, ...]`` (0-based): 3 is the tip's x
        for two sections.
    positions : tuple of float
        Wall position ``x_e`` [m] in each time segment; one entry for a fixed wall.
    switch_times : tuple of float
        Times [s] at which the wall moves to the next position (increasing,
        ``len(positions) - 1`` of them).
    stiffness : float
        ``k_e`` [N/m] (> 0).
    unilateral : bool
        True: pushes only, ``k_e max(0, X_c - x_e)``; False: a linear spring.
    """

    component: int
    positions: tuple[float, ...]
    switch_times: tuple[float, ...] = ()
    stiffness: float = 1e4
    unilateral: bool = True

    def __post_init__(self) -> None:
        c = self.component
        if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or c < 0:
            raise ValueError(f"Wall.component must be an integer >= 0, got {c!r}")
        pos = tuple(self.positions) if np.ndim(self.positions) else (self.positions,)
        if len(pos) == 0:
            raise ValueError("Wall.positions is empty: give at least one position")
        pos = tuple(_check_real("Wall", f"positions[{i}]", v) for i, v in enumerate(pos))
        sw = tuple(_check_real("Wall", f"switch_times[{i}]", v)
                   for i, v in enumerate(self.switch_times))
        if len(sw) != len(pos) - 1:
            raise ValueError(f"Wall.switch_times must have len(positions) - 1 = {len(pos) - 1} "
                             f"entries, got {len(sw)}")
        if any(b <= a for a, b in zip(sw, sw[1:])):
            raise ValueError(f"Wall.switch_times must be increasing, got {sw}")
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "switch_times", sw)
        _check_real("Wall", "stiffness", self.stiffness, positive=True)

    def position_at(self, t: float) -> float:
        """Wall position [m] at time ``t`` [s]."""
        k = int(np.searchsorted(np.asarray(self.switch_times), t, side="right"))
        return self.positions[k]


@dataclass(frozen=True)
class Environment:
    """A set of walls (possibly none: free motion).

    Parameters
    ----------
    walls : tuple of Wall
        At most one wall per component.
    """

    walls: tuple[Wall, ...] = ()

    def __post_init__(self) -> None:
        walls = tuple(self.walls)
        for i, w in enumerate(walls):
            if not isinstance(w, Wall):
                raise ValueError(f"Environment.walls[{i}] must be a Wall, got {w!r}")
        comps = [w.component for w in walls]
        if len(set(comps)) != len(comps):
            raise ValueError(f"Environment has two walls on one component: {comps}")
        object.__setattr__(self, "walls", walls)

    def check(self, n_task: int) -> None:
        """Raise a ``ValueError`` if a wall is on a component the robot does not have."""
        for w in self.walls:
            if w.component >= n_task:
                raise ValueError(f"wall on component {w.component}, but the task space has "
                                 f"{n_task} components (0..{n_task - 1})")

    def wall_on(self, component: int) -> Wall:
        """The wall on ``component`` (``ValueError`` if there is none)."""
        for w in self.walls:
            if w.component == component:
                return w
        raise ValueError(f"no wall on component {component}; walls are on "
                         f"{[w.component for w in self.walls]}")

    # ------------------------------------------------------------ runtime params
    def param_vector(self) -> np.ndarray:
        """Runtime parameters: per wall, stiffness, positions, switch times."""
        vals: list[float] = []
        for w in self.walls:
            vals += [w.stiffness, *w.positions, *w.switch_times]
        return np.array(vals, dtype=float)

    @property
    def n_params(self) -> int:
        """Length of :meth:`param_vector`."""
        return sum(2 * len(w.positions) for w in self.walls)

    def symbolic(self, prm: ca.SX, t: ca.SX) -> list[tuple[int, ca.SX, ca.SX, bool]]:
        """Per wall: ``(component, k_e, x_e(t), unilateral)`` from the parameter vector ``prm``."""
        out, k = [], 0
        for w in self.walls:
            npos = len(w.positions)
            k_e = prm[k]
            pos = prm[k + 1:k + 1 + npos]
            sw = prm[k + 1 + npos:k + 2 * npos]
            x_e = pos[0]
            for j in range(npos - 1):  # step to the next position at each switch time
                x_e = ca.if_else(t >= sw[j], pos[j + 1], x_e)
            out.append((w.component, k_e, x_e, w.unilateral))
            k += 2 * npos
        return out

    def force(self, x: ca.SX, t: ca.SX, prm: ca.SX) -> ca.SX:
        """Force ``F_e`` (len(x),) [N] the robot applies to the walls at task point ``x``."""
        f = ca.SX.zeros(x.numel())
        for comp, k_e, x_e, uni in self.symbolic(prm, t):
            pen = x[comp] - x_e
            f[comp] = k_e * (ca.fmax(pen, 0.0) if uni else pen)
        return f

    def force_numeric(self, x: np.ndarray, t: float) -> np.ndarray:
        """:meth:`force` in numpy, for post-processing."""
        f = np.zeros(len(x))
        for w in self.walls:
            pen = x[w.component] - w.position_at(t)
            f[w.component] = w.stiffness * (max(pen, 0.0) if w.unilateral else pen)
        return f

