"""The result of a closed-loop run: time series, metrics and metadata, saved and loaded.

Every file is written atomically (:func:`atomic_path`): to a temporary file in
the same folder, then renamed over the target, so an interrupted save leaves
the previous file or none, never a truncated one that looks valid.
:class:`OutputFolder` adds a manifest, written last, that names the files of
one run: a folder whose manifest is missing or does not list a file holds
outputs of an unfinished or earlier run.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path next to ``path``, renamed to ``path`` if the block succeeds.

    The temporary name keeps ``path``'s suffix (numpy and matplotlib choose the
    format from it).  On any exception, ``KeyboardInterrupt`` included, the
    temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; a saved result is a normal file
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


class OutputFolder:
    """The files of one run in a folder, with a manifest written last.

    Opening removes the manifest of a previous run of the same name, so that
    until :meth:`finish` the folder is marked unfinished; each file is written
    atomically; :meth:`finish` writes ``<manifest>`` listing every file of this
    run (name, bytes, SHA-256) and a status.  Files of earlier runs that this
    run does not rewrite stay, unlisted.  Not thread-safe: one writer per folder.

    Parameters
    ----------
    folder : path
        Created if missing.
    manifest : str
        File name of the manifest (default ``manifest.json``; the command line
        uses ``<run>_manifest.json`` so that several runs can share a folder).
    """

    def __init__(self, folder: str | Path, manifest: str = "manifest.json"):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.manifest = self.folder / manifest
        self.files: list[str] = []
        with contextlib.suppress(FileNotFoundError):
            self.manifest.unlink()

    @contextlib.contextmanager
    def path(self, name: str) -> Iterator[Path]:
        """A temporary path for file ``name``; renamed into place and listed on success."""
        with atomic_path(self.folder / name) as tmp:
            yield tmp
        if name not in self.files:
            self.files.append(name)

    def write_text(self, name: str, text: str) -> Path:
        """Write a text file of this run atomically."""
        with self.path(name) as tmp:
            tmp.write_text(text, encoding="utf-8")
        return self.folder / name

    def finish(self, status: str = "complete", **info: object) -> Path:
        """Write the manifest (last): ``{"status", "files": {name: {bytes, sha256}}, **info}``."""
        listing = {n: {"bytes": (self.folder / n).stat().st_size,
                       "sha256": _sha256(self.folder / n)} for n in self.files}
        return write_text(self.manifest, json.dumps({"status": status, **info, "files": listing},
                                                    indent=2))


def read_manifest(folder: str | Path, manifest: str = "manifest.json") -> dict:
    """The manifest of a finished run, checked against the files it lists.

    Raises
    ------
    ValueError
        If the manifest is missing (the run did not finish) or a listed file
        is missing or differs from what the run wrote.
    """
    folder = Path(folder)
    try:
        info = json.loads((folder / manifest).read_text())
    except FileNotFoundError:
        raise ValueError(f"{folder}: no {manifest}; the run that wrote this folder did not "
                         "finish") from None
    for name, entry in info["files"].items():
        p = folder / name
        if not p.is_file() or p.stat().st_size != entry["bytes"] or _sha256(p) != entry["sha256"]:
            raise ValueError(f"{p}: missing or changed since the run wrote {manifest}")
    return info


def csv_columns(n_sections: int, n_z: int, controller: str = "", n_tendons: int = 0,
                tau: bool = True) -> list[str]:
    """Column names of :meth:`SimResult.save_csv`, with units.

    Section end points are ``x_i, y_i, z_i`` (section ``i``, 1-based), as in the
    figures; configuration ``theta_i, phi_i``.  With ``n_tendons`` > 0 (tendon
    actuation) the tensions ``f_k [N]`` (tendon ``k``, 1-based) and the commanded
    ``tau_c_theta_i``, ``tau_c_phi_i [N m]`` follow.  ``tau=False`` (a result of the
    task outputs only): no ``tau_*`` columns.
    """
    task = [f"{a}_{i}" for i in range(1, n_sections + 1) for a in "xyz"]
    joint = [f"{a}_{i}" for i in range(1, n_sections + 1) for a in ("theta", "phi")]
    z = _STATE_NAMES.get(controller, [])
    if len(z) != n_z:
        z = [f"state_{k} [-]" for k in range(1, n_z + 1)]
    return (["t [s]"] + [f"{j} [rad]" for j in joint] + [f"{j}_dot [rad/s]" for j in joint]
            + z + [f"{c} [m]" for c in task] + [f"{c}_desired [m]" for c in task]
            + [f"F_{c} [N]" for c in task] + [f"tau_{j} [N m]" for j in joint if tau]
            + ([f"f_{k} [N]" for k in range(1, n_tendons + 1)]
               + [f"tau_c_{j} [N m]" for j in joint] if n_tendons else []))


#: Names and units of the controllers' own states (:attr:`SimResult.z`).
_STATE_NAMES = {"admittance": ["int_e_F [N s]", "e_F_filtered [N]"]}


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
    tau : (N, 2n) [N m] or None
        Generalised control force acting on the robot (at the sample instants); with
        tendon actuation the realised ``B f``.  None from a run that logged the task
        outputs only (``simulate(..., outputs="task")``).
    tensions : (N, nt) [N] or None
        Tendon tensions (tendon actuation, ``SimOptions.actuation = "tendons"``).
    tau_command : (N, 2n) [N m] or None
        The controller's commanded generalised force (tendon actuation); it differs
        from ``tau`` while the tensions saturate.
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
    tau: np.ndarray | None
    metrics: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    tensions: np.ndarray | None = None
    tau_command: np.ndarray | None = None

    SERIES = ("t", "q", "qd", "z", "x", "x_d", "f_ext")
    #: Series a result may lack: ``tau`` (a run of the task outputs only) and those only
    #: tendon-actuated runs have.
    OPTIONAL = ("tau", "tensions", "tau_command")

    def save_npz(self, path: str | Path) -> Path:
        """Save the series, metrics and metadata to ``path`` (.npz), atomically."""
        path = Path(path)
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:  # a file: numpy adds no suffix
            extra = {k: getattr(self, k) for k in self.OPTIONAL if getattr(self, k) is not None}
            np.savez_compressed(fh, **{k: getattr(self, k) for k in self.SERIES}, **extra,
                                metrics=json.dumps(self.metrics), meta=json.dumps(self.meta))
        return path

    @classmethod
    def load_npz(cls, path: str | Path) -> "SimResult":
        """Read a result written by :meth:`save_npz`."""
        with np.load(path) as d:
            optional = {k: d[k] if k in d.files else None for k in cls.OPTIONAL}
            return cls(**{k: d[k] for k in cls.SERIES}, metrics=json.loads(str(d["metrics"])),
                       meta=json.loads(str(d["meta"])), **optional)

    def save_csv(self, path: str | Path) -> Path:
        """One row per sample, atomically; columns :func:`csv_columns` (names with units).

        ``t [s]``, ``theta_i [rad]``, ``phi_i [rad]``, their rates, the controller
        state, ``x_i y_i z_i [m]`` (end point of section ``i``), the same
        ``_desired``, the force on the environment ``F_x_i [N]`` ..., and
        ``tau_theta_i``, ``tau_phi_i [N m]`` (unless ``tau`` is None).
        """
        path = Path(path)
        nt = 0 if self.tensions is None else self.tensions.shape[1]
        cols = csv_columns(self.q.shape[1] // 2, self.z.shape[1],
                           str(self.meta.get("controller", "")), nt, self.tau is not None)
        extra = [self.tensions, self.tau_command] if nt else []
        data = np.hstack([self.t[:, None], self.q, self.qd, self.z, self.x, self.x_d,
                          self.f_ext, *([] if self.tau is None else [self.tau]), *extra])
        with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            w.writerows(data.tolist())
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


def result_from_log(loop, ts: np.ndarray, y: np.ndarray,  # noqa: ANN001 - ClosedLoop
                    outputs: str = "all") -> SimResult:
    """A :class:`SimResult` from logged ``[t; s]`` rows ``ts`` and output rows ``y``.

    ``outputs="task"``: ``y`` holds ``[x; x_d; f_ext]`` only, and the result's ``tau``
    (and ``tensions``, ``tau_command``) are None.
    """
    nq, nx = loop.model.nq, loop.model.nx
    if outputs == "task":
        s, _ = loop.to_paper(ts[:, 1:])
        x, x_d, f_ext = y[:, :nx], y[:, nx:2 * nx], y[:, 2 * nx:]  # (np.split's views)
        return SimResult(t=ts[:, 0], q=s[:, :nq], qd=s[:, nq:2 * nq], z=s[:, 2 * nq:], x=x,
                         x_d=x_d, f_ext=f_ext, tau=None)
    nt = getattr(loop, "n_tendons", 0)
    s, y = loop.to_paper(ts[:, 1:], y)  # the loop integrates xi; results are in (theta, phi)
    cuts = np.cumsum([nx, nx, nx] + ([nq, nt] if nt else []))
    x, x_d, f_ext, tau, *extra = np.split(y, cuts, axis=1)
    tensions, tau_c = extra if nt else (None, None)
    return SimResult(t=ts[:, 0], q=s[:, :nq], qd=s[:, nq:2 * nq], z=s[:, 2 * nq:], x=x,
                     x_d=x_d, f_ext=f_ext, tau=tau, tensions=tensions, tau_command=tau_c)


__all__ = ["SimResult", "SimulationDiverged", "result_from_log", "atomic_path", "write_text",
           "OutputFolder", "read_manifest", "csv_columns"]
