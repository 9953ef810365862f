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


#: One look per controller in every figure: colour, line style, width, drawing order.
#: Compliance and impedance nearly coincide in experiment A's position plot, so
#: compliance is a wide solid line and impedance a dashed one drawn over it.
STYLES = {
    "compliance": dict(color="tab:blue", ls="-", lw=2.6, zorder=2),
    "impedance": dict(color="tab:orange", ls=(0, (4, 2)), lw=1.6, zorder=3),
    "impedance_force": dict(color="tab:green", ls="-", lw=2.0, zorder=3),
    "admittance": dict(color="tab:purple", ls=(0, (4, 2)), lw=1.8, zorder=2),
    "position": dict(color="tab:brown", ls="-.", lw=1.4, zorder=1),
}
#: Colours of successive walls in the 3-D view.
WALL_COLORS = ("tab:red", "tab:cyan", "tab:olive", "tab:pink")


def controller_style(name: str) -> dict:
    """Matplotlib line keywords of controller ``name`` (its label is the name itself)."""
    return dict(STYLES.get(name, {}), label=name)


def experiment_title(exp) -> str:  # noqa: ANN001 - Experiment
    """``"Experiment B: force tracking\\nwall on x_2 at 30.1 mm; F_d = 0.5 N on x_2"``.

    Two lines, in the units of the axes (mm, N).
    """
    head = f"Experiment {exp.name}: {exp.description.split(':')[0]}"
    walls = []
    for w in exp.walls:
        pos = " then ".join(f"{1e3 * x:.1f}" for x in w.positions)
        walls.append(f"{component_label(w.component)} at {pos} mm")
    switch = sorted({t for w in exp.walls for t in w.switch_times})
    text = f"{head}\nwall{'s' * (len(walls) > 1)} on " + ", ".join(walls)
    if switch:
        text += " (moved at " + ", ".join(f"{t:g}" for t in switch) + " s)"
    if exp.force_target is not None:
        text += f"; F_d = {exp.force_target:g} N on {component_label(exp.force_component)}"
    return text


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
    Wall positions are dotted black lines.  With a desired force (experiment
    B) the force figure has a second panel zoomed on ``0.9 F_d .. 1.04 F_d`` that shows
    the overshoot, the 2 % settling band and each controller's settling time.
    """
    comps = [w.component for w in exp.walls]
    zoom = what == "force" and exp.force_target is not None
    n = len(comps) + zoom
    fig, axes = _figure(n, 1, sharex=True, figsize=(7.5, 2.7 * n + 0.7), squeeze=False,
                        gridspec_kw={"height_ratios": [1] * len(comps) + [1.2] * zoom})
    for ax, c in zip(axes[:, 0], comps):
        wall = next(w for w in exp.walls if w.component == c)
        first = next(iter(results.values()))
        if what == "position":
            ax.plot(first.t, 1e3 * first.x_d[:, c], color="0.45", ls="-.", lw=1.2,
                    label="desired", zorder=1)
            ax.plot(first.t, [1e3 * wall.position_at(t) for t in first.t], ":", color="k",
                    lw=1.4, label="wall", zorder=1)
        for name, res in results.items():
            y = 1e3 * res.x[:, c] if what == "position" else res.f_ext[:, c]
            ax.plot(res.t, y, **controller_style(name))
        if what == "force" and exp.force_target is not None and c == exp.force_component:
            ax.axhline(exp.force_target, ls="--", color="0.45", lw=1, label="desired force")
        ax.set_ylabel(f"{component_label(c)} [mm]" if what == "position"
                      else f"force on {component_label(c)} [N]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    if zoom:
        _force_zoom(axes[-1, 0], results, exp)
    axes[-1, 0].set_xlabel("time [s]")
    axes[0, 0].set_title(experiment_title(exp), fontsize=9)
    fig.tight_layout()
    return fig


def _force_zoom(ax, results: Mapping[str, object], exp) -> None:  # noqa: ANN001
    """The force near ``F_d``: 2 % band, overshoot and settling times visible."""
    from .metrics import SETTLING_BAND, settling_time

    fd, c = exp.force_target, exp.force_component
    ax.axhspan((1 - SETTLING_BAND) * fd, (1 + SETTLING_BAND) * fd, color="0.5", alpha=0.18,
               label=f"{100 * SETTLING_BAND:g} % band")
    ax.axhline(fd, ls="--", color="0.45", lw=1, label=f"F_d = {fd:g} N")
    for name, res in results.items():
        style = controller_style(name)
        f = res.f_ext[:, c]
        ts = settling_time(res.t, f, fd)
        if ts is None:
            style["label"] = f"{name}: not settled by {res.t[-1]:g} s"
        ax.plot(res.t, f, **style)
        peak = float(f.max())
        if ts is not None:
            ax.axvline(ts, color=style.get("color"), ls=":", lw=1.2,
                       label=f"{name} settles at {ts:.3g} s")
        if peak > fd:
            ax.annotate(f"{name} peak {peak:.4g} N (+{100 * (peak - fd) / fd:.2g} %)",
                        xy=(res.t[int(f.argmax())], peak), xytext=(12, 10),
                        textcoords="offset points", fontsize=7, color=style.get("color"),
                        arrowprops=dict(arrowstyle="-", color=style.get("color"), lw=0.8))
    ax.set_ylim(0.9 * fd, 1.04 * fd)
    ax.set_ylabel(f"force on {component_label(c)} [N]")
    ax.set_title(f"zoom on F_d: {100 * SETTLING_BAND:g} % settling band and overshoot",
                 fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower center")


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

        fig = plt.figure(figsize=(8.5, 6))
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
    from matplotlib.patches import Patch
    from matplotlib.ticker import MaxNLocator

    handles = []
    for k, item in enumerate(walls):
        wall, t = item if isinstance(item, tuple) else (item, 0.0)
        axis = wall.component % 3
        v = 1e3 * wall.position_at(t)
        other = [a for a in range(3) if a != axis]
        g1, g2 = np.meshgrid(np.linspace(lo[other[0]], hi[other[0]], 2),
                             np.linspace(lo[other[1]], hi[other[1]], 2))
        grid = [None, None, None]
        grid[axis] = np.full_like(g1, v)
        grid[other[0]], grid[other[1]] = g1, g2
        color = WALL_COLORS[k % len(WALL_COLORS)]
        ax.plot_surface(*grid, alpha=0.18, color=color, edgecolor=color, linewidth=0.8)
        handles.append(Patch(facecolor=color, alpha=0.35, edgecolor=color,
                             label=f"wall on {component_label(wall.component)}: "
                             f"{_COMPONENT[axis]} = {v:.1f} mm"))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(hi - lo)  # equal scales: the robot's true shape
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_zlabel("z [mm]", labelpad=8)
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):  # equal scales leave x narrow: few ticks
        axis.set_major_locator(MaxNLocator(4))
    if labels or handles:  # beside the (narrow) box, not over the robot
        fig.legend(handles=ax.get_legend_handles_labels()[0] + handles, fontsize=8,
                   loc="center right", frameon=False)
    return fig
