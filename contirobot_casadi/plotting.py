"""Figures: time series like the paper's Figs. 3-6, and 3-D views of the robot.

Every axis is labelled with its unit.  Functions return the matplotlib
``Figure``; nothing is shown or saved unless asked.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

_COMPONENT = ["x", "y", "z"]


def component_label(c: int) -> str:
    """``"x_2"`` for component 3: axis name and section number (1-based)."""
    return f"{_COMPONENT[c % 3]}_{c // 3 + 1}"


def _figure(nrows: int = 1, ncols: int = 1, **kw):  # noqa: ANN003
    import matplotlib.pyplot as plt

    return plt.subplots(nrows, ncols, **kw)


def plot_result(res, components: Sequence[int] | None = None, title: str = ""):  # noqa: ANN001
    """Position of the contact components (with reference) and force, against time.

    Parameters
    ----------
    res : SimResult
    components : sequence of int, optional
        Task-space components to show (default: those with a force).
    """
    if components is None:
        components = [c for c in range(res.f_ext.shape[1]) if np.any(res.f_ext[:, c] != 0)] \
            or [res.x.shape[1] - 3]
    fig, (ax_x, ax_f) = _figure(2, 1, sharex=True, figsize=(7, 5.5))
    for c in components:
        lab = component_label(c)
        (line,) = ax_x.plot(res.t, 1e3 * res.x[:, c], label=f"{lab}")
        ax_x.plot(res.t, 1e3 * res.x_d[:, c], "--", color=line.get_color(),
                  label=f"{lab} desired")
        ax_f.plot(res.t, res.f_ext[:, c], color=line.get_color(), label=f"F on {lab}")
    ax_x.set_ylabel("position [mm]")
    ax_f.set_ylabel("contact force [N]")
    ax_f.set_xlabel("time [s]")
    ax_x.legend(fontsize=8)
    ax_f.legend(fontsize=8)
    ax_x.set_title(title or f"{res.meta.get('controller', '')}")
    for ax in (ax_x, ax_f):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def plot_comparison(results: Mapping[str, object], exp, what: str = "position"):  # noqa: ANN001
    """One experiment, several controllers: position or force of the walled components.

    The paper's Figs. 3 and 5 (``what="position"``) and 4 and 6 (``"force"``).
    Wall positions are drawn as dotted black lines; for B the force target too.
    """
    comps = [w.component for w in exp.walls]
    fig, axes = _figure(len(comps), 1, sharex=True, figsize=(7, 2.6 * len(comps) + 0.6),
                        squeeze=False)
    for ax, c in zip(axes[:, 0], comps):
        wall = next(w for w in exp.walls if w.component == c)
        ref_drawn = False
        for name, res in results.items():
            if what == "position":
                ax.plot(res.t, 1e3 * res.x[:, c], label=name)
                if not ref_drawn:
                    ax.plot(res.t, 1e3 * res.x_d[:, c], "--", color="gray", label="desired")
                    ax.plot(res.t, [1e3 * wall.position_at(t) for t in res.t], ":", color="k",
                            label="wall")
                    ref_drawn = True
            else:
                ax.plot(res.t, res.f_ext[:, c], label=name)
        if what == "force" and exp.force_target is not None and c == exp.force_component:
            ax.axhline(exp.force_target, ls="--", color="gray", label="desired force")
            ax.axhspan(0.98 * exp.force_target, 1.02 * exp.force_target, color="gray",
                       alpha=0.15, label="2 % band")
        ax.set_ylabel(f"{component_label(c)} [mm]" if what == "position"
                      else f"force on {component_label(c)} [N]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[-1, 0].set_xlabel("time [s]")
    axes[0, 0].set_title(f"Experiment {exp.name}: {exp.description}", fontsize=10)
    fig.tight_layout()
    return fig


def plot_robot(model, configs: Sequence[Sequence[float]], walls: Sequence = (),  # noqa: ANN001
               labels: Sequence[str] | None = None, ax=None, n_points: int = 25):  # noqa: ANN001
    """3-D view of the backbone at several configurations, with walls as planes.

    Parameters
    ----------
    model : Model
    configs : sequence of q (2n,)
    walls : sequence of (Wall, time) or Wall
        Each wall's plane ``X_c = x_e`` is drawn (x, y or z planes).
    """
    if ax is None:
        import matplotlib.pyplot as plt

        fig = plt.figure(figsize=(6.5, 6))
        ax = fig.add_subplot(projection="3d")
    else:
        fig = ax.figure
    allpts = []
    for k, q in enumerate(configs):
        pts = 1e3 * model.backbone_points(q, n_points)
        allpts.append(pts)
        lab = labels[k] if labels else None
        (line,) = ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], lw=2.5, label=lab)
        ends = 1e3 * model.fk(q).reshape(-1, 3)
        ax.scatter(ends[:, 0], ends[:, 1], ends[:, 2], color=line.get_color(), s=18)
    allpts = np.vstack(allpts + [np.zeros((1, 3))])
    lo, hi = allpts.min(axis=0) - 5, allpts.max(axis=0) + 5
    for item in walls:
        wall, t = item if isinstance(item, tuple) else (item, 0.0)
        axis = wall.component % 3
        v = 1e3 * wall.position_at(t)
        other = [a for a in range(3) if a != axis]
        g1, g2 = np.meshgrid(np.linspace(lo[other[0]], hi[other[0]], 2),
                             np.linspace(lo[other[1]], hi[other[1]], 2))
        grid = [None, None, None]
        grid[axis] = np.full_like(g1, v)
        grid[other[0]], grid[other[1]] = g1, g2
        ax.plot_surface(*grid, alpha=0.15, color="tab:red")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(hi - lo)  # equal scales: the robot's true shape
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_zlabel("z [mm]")
    if labels:
        ax.legend(fontsize=8)
    return fig
