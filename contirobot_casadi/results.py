"""The result of a closed-loop run: time series, metrics and metadata, saved and loaded."""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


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


def result_from_log(loop, ts: np.ndarray, y: np.ndarray) -> SimResult:  # noqa: ANN001 - ClosedLoop
    """A :class:`SimResult` from logged ``[t; s]`` rows ``ts`` and output rows ``y``."""
    nq, nx = loop.model.nq, loop.model.nx
    s, y = loop.to_paper(ts[:, 1:], y)  # the loop integrates xi; results are in (theta, phi)
    cuts = np.cumsum([nx, nx, nx])
    x, x_d, f_ext, tau = np.split(y, cuts, axis=1)
    return SimResult(t=ts[:, 0], q=s[:, :nq], qd=s[:, nq:2 * nq], z=s[:, 2 * nq:], x=x,
                     x_d=x_d, f_ext=f_ext, tau=tau)


__all__ = ["SimResult", "SimulationDiverged", "result_from_log"]
