"""Parameter sweeps of the paper's experiments on Dask distributed.

>>> from contirobot_casadi.sweep import Range, run_sweep
>>> table = run_sweep("B", "admittance", {"k_ai": Range(0.1, 4, 8),
...                   "wall.stiffness": Range(1e2, 1e6, 5, log=True)},
...                   out="out/sweep")                              # doctest: +SKIP

A sweep is a list of *points*, each a set of overrides of
:func:`~contirobot_casadi.experiments.run_experiment` (gains such as ``k_ai`` or
``inner.Kv``, ``wall.stiffness``, ``wall.position``, ``control_rate``, ``dt``,
``sections[1].youngs_modulus``, ...).  Every point is checked with
:func:`~contirobot_casadi.experiments.setup` before anything is submitted, so a
bad grid fails at once.  Points are sorted so that those sharing a compiled loop
are neighbours, cut into batches, and each batch is one Dask task: a worker
process compiles (or loads from the shared cache) a loop once and runs many
points on it (``experiments._COMPILED`` is per process).

Output folder ``out``:

``results.csv``
    One row per point: ``key`` (the point's values as JSON: what resume matches),
    ``experiment``, ``controller``, the swept values, ``status``
    (``ok | diverged | error``), ``message``, ``wall_s`` (run time of the point),
    every metric of :func:`~contirobot_casadi.metrics.compute_metrics` and
    ``tail_force_ptp_N`` (peak-to-peak force over the last 10 % of the run) and
    ``tail_force_osc_N`` (that range less the net change over it: zero for a
    force still approaching its end value monotonically, large for a sustained
    oscillation that never diverges).  The whole file is
    rewritten to a temporary file and moved over the old one with
    :func:`os.replace` after completed batches (at most once a second, and at
    the end), so it is never half-written; floats are written with ``repr``
    and read back bit for bit.
``sweep.json``
    What the sweep is (experiment, controller, robot, fixed settings).
    Re-running into the same folder with the same definition skips the points
    whose rows are ``ok`` or ``diverged`` (``error`` rows are retried): resume
    after a crash or Ctrl-C.  Another definition is refused, and so is a second
    sweep while one is writing the folder (``.lock``: host and pid of the writer).
``summary.md`` and ``fig_*.png``
    Counts, timing, the best points for the chosen metric, a heat map per pair
    of swept parameters (median over the others) and a line plot per parameter.

Not thread-safe: a process caches models and compiled loops in module globals
(:mod:`contirobot_casadi.experiments`); run one sweep at a time per process (the
workers are separate processes, each running one point at a time).

The engine: a ``LocalCluster`` of ``workers`` single-threaded processes (the
default, needs nothing running), or any Dask cluster: pass ``client=`` (a
``distributed.Client``) or, on the command line, ``--scheduler tcp://HOST:PORT``.
The workers of a remote cluster need this package (the same version) installed.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import itertools
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np

from .experiments import default_model, run_experiment, setup
from .experiments import experiment as _experiment
from .parameters import RobotParams, SectionParams
from .results import SimulationDiverged

#: Run settings that are not parameters of a point (they change how, not what, runs).
_NOT_SWEEPABLE = ("compiled", "progress", "build_dir", "model", "robot")
#: Columns every row has, before the swept values.
_HEAD = ("key", "experiment", "controller")
#: Columns every row has, after the swept values.
_STATUS = ("status", "message", "wall_s")
#: Fraction of the run over which ``tail_force_ptp_N`` is taken.
TAIL = 0.1


@dataclass(frozen=True)
class Range:
    """Values from ``lo`` to ``hi``: ``n`` evenly (or log-) spaced points in a full
    factorial sweep; uniform (log-uniform) samples in a random one.

    Parameters
    ----------
    lo, hi : float
        Ends of the range (``lo <= hi``; both > 0 when ``log``).
    n : int
        Number of grid values (>= 1; ``lo`` alone when 1).
    log : bool
        Logarithmic spacing.
    """

    lo: float
    hi: float
    n: int
    log: bool = False

    def __post_init__(self) -> None:
        for k in ("lo", "hi"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) \
                    or not math.isfinite(v):
                raise ValueError(f"Range.{k} must be a finite number, got {v!r}")
        if self.hi < self.lo:
            raise ValueError(f"Range is empty: hi = {self.hi!r} < lo = {self.lo!r}")
        if isinstance(self.n, bool) or not isinstance(self.n, (int, np.integer)) or self.n < 1:
            raise ValueError(f"Range.n must be an integer >= 1, got {self.n!r}")
        if self.log and self.lo <= 0:
            raise ValueError(f"a log Range needs lo > 0, got {self.lo!r}")

    def values(self) -> list[float]:
        if self.n == 1:
            return [float(self.lo)]
        v = np.geomspace(self.lo, self.hi, self.n) if self.log else \
            np.linspace(self.lo, self.hi, self.n)
        return [float(x) for x in v]

    def sample(self, rng: np.random.Generator) -> float:
        if self.log:
            return float(np.exp(rng.uniform(np.log(self.lo), np.log(self.hi))))
        return float(rng.uniform(self.lo, self.hi))


# ------------------------------------------------------------------ the grid
def parse_param(text: str) -> tuple[str, Range | list]:
    """``NAME=LO:HI:N[:log]`` or ``NAME=V1,V2,...`` -> ``(name, Range or list)``.

    List entries are numbers, ``none`` (e.g. continuous ``control_rate``) or
    words (e.g. ``method=sdirk3,rk4``).
    """
    if "=" not in text:
        raise ValueError(f"-p expects NAME=VALUES, got {text!r}")
    name, spec = (s.strip() for s in text.split("=", 1))
    if not name or not spec:
        raise ValueError(f"-p {text!r}: empty name or values")
    if ":" in spec:
        parts = spec.split(":")
        log = parts[-1] == "log"
        nums = parts[:-1] if log else parts
        if len(nums) != 3:
            raise ValueError(f"-p {name}: a range is LO:HI:N or LO:HI:N:log, got {spec!r}")
        try:
            lo, hi, n = float(nums[0]), float(nums[1]), int(nums[2])
        except ValueError:
            raise ValueError(f"-p {name}: {spec!r} is not LO:HI:N with numbers LO, HI and an "
                             "integer N") from None
        return name, Range(lo, hi, n, log)
    vals: list = []
    for v in spec.split(","):
        v = v.strip()
        if not v:
            raise ValueError(f"-p {name}: empty entry in {spec!r}")
        if v.lower() in ("none", "continuous"):
            vals.append(None)
            continue
        try:
            f = float(v)
        except ValueError:
            vals.append(v)
        else:
            vals.append(int(f) if name in ("newton_iters", "newton_reuse", "chunk")
                        and f.is_integer() else f)
    return name, vals


def _values(name: str, spec: object) -> list:
    if isinstance(spec, Range):
        return spec.values()
    if isinstance(spec, (str, bytes)) or not isinstance(spec, Sequence) and \
            not isinstance(spec, np.ndarray):
        raise ValueError(f"grid[{name!r}] must be a list of values or a Range, got {spec!r}")
    vals = list(spec)
    if not vals:
        raise ValueError(f"grid[{name!r}] is empty")
    return [v.item() if isinstance(v, np.generic) else v for v in vals]


def grid_points(grid: Mapping[str, object], mode: str = "full", n: int | None = None,
                seed: int = 0) -> list[dict]:
    """The points of ``grid``: a full factorial, or ``n`` seeded random ones.

    In ``"random"`` mode a :class:`Range` is sampled uniformly (log-uniformly)
    between its ends and a list is sampled from its entries.
    """
    if not isinstance(grid, Mapping) or not grid:
        raise ValueError("the grid is empty: give at least one NAME -> values")
    for name in grid:
        if not isinstance(name, str) or not name:
            raise ValueError(f"grid names must be non-empty strings, got {name!r}")
        if name in _NOT_SWEEPABLE:
            raise ValueError(f"{name!r} is a setting of the run, not a parameter to sweep"
                             + ("; give robot= to run_sweep (--robot FILE)" if name == "robot"
                                else ""))
    if mode == "full":
        if n is not None:
            raise ValueError("n is for mode='random'; a full factorial has every point")
        axes = [_values(k, v) for k, v in grid.items()]
        return [dict(zip(grid, combo)) for combo in itertools.product(*axes)]
    if mode == "random":
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"mode='random' needs n >= 1 points, got {n!r}")
        rng = np.random.default_rng(seed)
        choices = {k: (v if isinstance(v, Range) else _values(k, v)) for k, v in grid.items()}
        return [{k: (c.sample(rng) if isinstance(c, Range) else c[int(rng.integers(len(c)))])
                 for k, c in choices.items()} for _ in range(int(n))]
    raise ValueError(f"unknown sweep mode {mode!r}; choose 'full' or 'random'")


def point_key(experiment: str, controller: str, values: Mapping[str, object]) -> str:
    """The identity of a point: its experiment, controller and values as canonical JSON."""
    return json.dumps({"experiment": experiment, "controller": controller,
                       "values": {k: _jsonable(v) for k, v in values.items()}},
                      sort_keys=True, default=repr)


def _jsonable(v: object) -> object:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


# ------------------------------------------------------------------ robots
def load_robot(path: str | Path) -> RobotParams:
    """A robot from JSON: ``{"sections": [{field: value, ...}, ...], "gravity": [gx, gy, gz]}``.

    Section fields are those of :class:`~contirobot_casadi.parameters.SectionParams`
    (SI units); missing ones take their defaults.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise ValueError(f"--robot {path}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"--robot {path}: not JSON ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("sections"), list):
        raise ValueError(f"--robot {path}: expected {{\"sections\": [...], \"gravity\": [...]}}")
    known = {f.name for f in dataclasses.fields(SectionParams)}
    secs = []
    for i, s in enumerate(data["sections"]):
        bad = set(s) - known if isinstance(s, dict) else {"(not an object)"}
        if bad:
            raise ValueError(f"--robot {path}: sections[{i}] has unknown fields {sorted(bad)}; "
                             f"known: {sorted(known)}")
        secs.append(SectionParams(**s))
    kw = {"gravity": tuple(data["gravity"])} if "gravity" in data else {}
    return RobotParams(sections=tuple(secs), **kw)


_MODELS: dict = {}


def _robot_overrides(robot: RobotParams | None) -> dict:
    """``robot=`` (same structure: p only, no rebuild) or ``model=`` (built once per process)."""
    if robot is None:
        return {}
    if not isinstance(robot, RobotParams):
        raise ValueError(f"robot must be a RobotParams, got {robot!r}")
    if robot.disks == default_model().robot.disks:
        return {"robot": robot}
    if robot not in _MODELS:
        from .model import build_model

        _MODELS[robot] = build_model(robot)
    return {"model": _MODELS[robot]}


# ------------------------------------------------------------------ one batch
@dataclass(frozen=True)
class Job:
    """One point: what to run and its identity."""

    key: str
    experiment: str
    controller: str
    values: Mapping[str, object]
    fixed: Mapping[str, object]
    robot: RobotParams | None = None


def run_point(job: Job) -> dict:
    """Run one point and return its row (never raises for a failing run)."""
    row: dict = {"key": job.key, "experiment": job.experiment, "controller": job.controller,
                 **{k: _jsonable(v) for k, v in job.values.items()}, "message": ""}
    t0 = time.perf_counter()
    # A row needs the metrics and f_ext: the torque is not logged (a large part of a run's
    # time), unless tendon actuation's tension metrics need it or the sweep asks for it.
    task = {} if "outputs" in job.fixed or "outputs" in job.values or \
        {job.fixed.get("actuation"), job.values.get("actuation")} & {"tendons"} \
        else {"outputs": "task"}
    try:
        res = run_experiment(job.experiment, job.controller, **job.fixed, **job.values,
                             **_robot_overrides(job.robot), **task)
    except SimulationDiverged as exc:
        row.update(status="diverged", message=str(exc).split(":")[0],
                   diverged_at_s=float(exc.time))
    except Exception as exc:  # noqa: BLE001 - a failing point is a row, never a crashed sweep
        row.update(status="error", message=f"{type(exc).__name__}: {exc}")
    else:
        row["status"] = "ok"
        row.update(res.metrics)
        f = res.f_ext[:, _experiment(job.experiment).force_component]
        tail = f[int(len(f) * (1 - TAIL)):]
        row["tail_force_ptp_N"] = float(np.ptp(tail)) if tail.size else None
        # what of that range is not a monotone drift: 0 for a force still approaching
        row["tail_force_osc_N"] = float(np.ptp(tail) - abs(tail[-1] - tail[0])) \
            if tail.size else None
    row["wall_s"] = time.perf_counter() - t0
    return row


def run_batch(jobs: Sequence[Job]) -> list[dict]:
    """The task a Dask worker runs: the rows of a batch of points."""
    return [run_point(j) for j in jobs]


# ------------------------------------------------------------------ results files
def _cell(v: object) -> object:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return v


def _parse_cell(s: str) -> object:
    if s == "":
        return None
    try:
        return float(s)
    except ValueError:
        pass
    if s[:1] in "[{":
        with contextlib.suppress(json.JSONDecodeError):
            return json.loads(s)
    return s


def write_csv(path: Path, rows: Sequence[Mapping], columns: Sequence[str]) -> None:
    """Write ``rows`` to ``path`` atomically (temporary file, then :func:`os.replace`)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(columns)
        for r in rows:
            w.writerow([_cell(r.get(c)) for c in columns])
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def read_csv(path: Path) -> list[dict]:
    """Rows of a ``results.csv``; the swept values come back from the row's key."""
    rows = []
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            key = r["key"]
            row = {k: (v if k in ("key", "experiment", "controller", "status", "message")
                       else _parse_cell(v)) for k, v in r.items()}
            row.update(json.loads(key)["values"])
            rows.append(row)
    return rows


def _columns(rows: Iterable[Mapping], names: Sequence[str]) -> list[str]:
    cols = [*_HEAD, *names, *_STATUS]
    seen = set(cols)
    for r in rows:
        for k in r:
            if k not in seen:
                seen.add(k)
                cols.append(k)
    return cols


@dataclass
class SweepTable:
    """The rows of a sweep (one dict per point, in the order of the points).

    Attributes
    ----------
    rows : list of dict
        ``key``, ``experiment``, ``controller``, the swept values, ``status``,
        ``message``, ``wall_s`` [s] and the metrics.
    names : list of str
        The swept parameters.
    out : Path or None
        The output folder.
    timing : dict
        ``wall_s`` (the whole sweep), ``workers``, ``points_run``, ``batches``.
    """

    rows: list[dict]
    names: list[str]
    out: Path | None = None
    timing: dict = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.rows)

    def __iter__(self) -> Iterator[dict]:
        return iter(self.rows)

    def __getitem__(self, i: int) -> dict:
        return self.rows[i]

    def column(self, name: str) -> np.ndarray:
        """One column as an array (``None`` -> nan for numeric columns)."""
        vals = [r.get(name) for r in self.rows]
        try:
            return np.array([np.nan if v is None else v for v in vals], dtype=float)
        except (TypeError, ValueError):
            return np.array(vals, dtype=object)

    def count(self, status: str) -> int:
        return sum(r["status"] == status for r in self.rows)


# ------------------------------------------------------------------ the engine
class _Progress:
    """Points done / failed / ETA on stderr: redrawn on a terminal, a line every 10 s elsewhere."""

    def __init__(self, total: int, skipped: int, enabled: bool,
                 stream=sys.stderr) -> None:  # noqa: ANN001
        self.total, self.skipped, self.enabled, self.stream = total, skipped, enabled, stream
        self.done = self.failed = 0
        self.t0 = self.last = time.perf_counter()
        self.tty = hasattr(stream, "isatty") and stream.isatty()

    def update(self, rows: Sequence[Mapping]) -> None:
        self.done += len(rows)
        self.failed += sum(r["status"] != "ok" for r in rows)
        now = time.perf_counter()
        final = self.done == self.total
        if not self.enabled or not (self.tty or final or now - self.last > 10):
            return
        self.last = now
        el = now - self.t0
        eta = el / self.done * (self.total - self.done) if self.done else float("nan")
        skip = f" ({self.skipped} done before)" if self.skipped else ""
        head = "\r" if self.tty else ""
        self.stream.write(f"{head}sweep: {self.done}/{self.total} points"
                          f"{skip}, {self.failed} failed, {el:.0f} s, ETA {eta:.0f} s  "
                          + ("\n" if final or not self.tty else ""))
        self.stream.flush()


@contextlib.contextmanager
def dask_client(client: Any = None, *, scheduler: str | None = None, workers: int = 2,
                timeout: float = 60.0) -> Iterator[Any]:
    """A ``distributed.Client``: the one given, one connected to ``scheduler``, or a
    ``LocalCluster`` of ``workers`` single-threaded processes started (and closed) here."""
    if client is not None:
        yield client
        return
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            c = Client(scheduler, timeout=timeout)
        except OSError as exc:
            raise ValueError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        with c:
            yield c
        return
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    # Random ports (scheduler and its HTTP server): several sweeps may share a machine.
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                      dashboard_address=":0", scheduler_port=0, silence_logs=40,
                      memory_limit=0) as cluster, Client(cluster, timeout=timeout) as c:
        yield c


@contextlib.contextmanager
def _folder_lock(out_dir: Path) -> Iterator[None]:
    """One sweep writes a folder at a time: ``.lock`` holds the writer's host and pid.

    A lock left by a process that no longer runs on this host (a crash, a kill)
    is taken over.
    """
    import socket

    path = out_dir / ".lock"
    me = f"{socket.gethostname()} {os.getpid()}"
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            host, _, pid = path.read_text().partition(" ")
            alive = True
            if host == socket.gethostname() and pid.strip().isdigit():
                try:
                    os.kill(int(pid), 0)
                except ProcessLookupError:
                    alive = False
                except PermissionError:
                    pass
            if alive:
                raise ValueError(f"another sweep (host {host}, pid {pid.strip()}) is writing "
                                 f"{out_dir}; wait for it or give another --out") from None
            path.unlink(missing_ok=True)  # stale: its writer is gone
            continue
        with os.fdopen(fd, "w") as fh:
            fh.write(me)
        break
    try:
        yield
    finally:
        path.unlink(missing_ok=True)


def _structure_order(job: Job) -> tuple:
    """Sort key putting points that share a compiled loop next to each other."""
    v = job.values
    return (job.experiment, job.controller, *(repr(v.get(k)) for k in
            ("method", "integrator", "dt", "control_rate", "newton_iters", "newton_reuse",
             "log_dt", "chunk", "component")))


def execute(jobs: Sequence[Job], names: Sequence[str], *, out: str | Path | None = None,
            definition: Mapping | None = None, client: Any = None, scheduler: str | None = None,
            workers: int = 2, batch: int | None = None, progress: bool = True,
            timeout: float | None = None) -> SweepTable:
    """Run ``jobs`` on Dask, write ``out/results.csv`` as batches finish, resume from it.

    ``definition`` is stored in ``out/sweep.json``; a folder holding another
    definition, or being written by another running sweep, is refused.
    ``timeout`` [s] bounds the whole run (then ``TimeoutError``; the rows so far
    are written).
    """
    out_dir = None if out is None else Path(out)
    if out_dir is None:
        return _execute(jobs, names, None, definition, client, scheduler, workers, batch,
                        progress, timeout)
    out_dir.mkdir(parents=True, exist_ok=True)
    with _folder_lock(out_dir):
        return _execute(jobs, names, out_dir, definition, client, scheduler, workers, batch,
                        progress, timeout)


def _execute(jobs: Sequence[Job], names: Sequence[str], out_dir: Path | None,
             definition: Mapping | None, client: Any, scheduler: str | None, workers: int,
             batch: int | None, progress: bool, timeout: float | None) -> SweepTable:
    previous: dict[str, dict] = {}
    done: dict[str, dict] = {}
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        meta_path = out_dir / "sweep.json"
        meta = json.dumps(_jsonable(dict(definition or {})), sort_keys=True, indent=1,
                          default=repr)
        if meta_path.exists() and meta_path.read_text() != meta:
            raise ValueError(f"{out_dir} holds another sweep (its sweep.json differs); give "
                             "a new --out or remove that folder")
        tmp = meta_path.with_name(".sweep.json.tmp")
        tmp.write_text(meta)
        os.replace(tmp, meta_path)
        if (out_dir / "results.csv").exists():
            previous = {r["key"]: r for r in read_csv(out_dir / "results.csv")}
            done = {k: r for k, r in previous.items() if r["status"] in ("ok", "diverged")}
    todo = [j for j in jobs if j.key not in done]
    todo.sort(key=_structure_order)
    # rows of points outside this grid (an earlier, other grid) stay in the file
    rows: dict[str, dict] = dict(previous)
    t0 = time.perf_counter()
    timing = {"points": len(jobs), "points_run": len(todo), "skipped": len(jobs) - len(todo)}
    if todo:
        with dask_client(client, scheduler=scheduler, workers=workers) as c:
            from distributed import as_completed

            n_workers = max(1, len(c.scheduler_info().get("workers", {})) or workers)
            size = batch or max(1, min(32, math.ceil(len(todo) / (8 * n_workers))))
            if isinstance(size, bool) or not isinstance(size, int) or size < 1:
                raise ValueError(f"batch must be an integer >= 1, got {batch!r}")
            batches = [todo[i:i + size] for i in range(0, len(todo), size)]
            timing.update(workers=n_workers, batches=len(batches), batch=size)
            bar = _Progress(len(todo), len(done), progress)
            futures = {c.submit(run_batch, b, pure=False): b for b in batches}
            last_write = 0.0
            try:
                for fut in as_completed(list(futures), timeout=timeout):
                    if fut.status == "error":  # the worker died, not the point
                        exc = fut.exception()
                        new = [{"key": j.key, "experiment": j.experiment,
                                "controller": j.controller, **j.values, "status": "error",
                                "message": f"task failed: {type(exc).__name__}: {exc}",
                                "wall_s": None} for j in futures[fut]]
                    else:
                        new = fut.result()
                    for r in new:
                        rows[r["key"]] = r
                    bar.update(new)
                    if out_dir is not None and time.perf_counter() - last_write > 1.0:
                        _save(out_dir, jobs, rows, names)
                        last_write = time.perf_counter()
            finally:
                c.cancel(list(futures))
                if out_dir is not None:
                    _save(out_dir, jobs, rows, names)
    timing["wall_s"] = time.perf_counter() - t0
    ordered = [rows[j.key] for j in jobs if j.key in rows]
    return SweepTable(ordered, list(names), out_dir, timing)


def _save(out_dir: Path, jobs: Sequence[Job], rows: Mapping[str, dict],
          names: Sequence[str]) -> None:
    """This sweep's rows in grid order, then any rows of other grids the file held."""
    keys = {j.key for j in jobs}
    ordered = [rows[j.key] for j in jobs if j.key in rows] + \
        [r for k, r in rows.items() if k not in keys]
    write_csv(out_dir / "results.csv", ordered, _columns(ordered, names))


def make_jobs(experiment: str, controller: str, points: Sequence[Mapping[str, object]],
              fixed: Mapping[str, object] | None = None, robot: RobotParams | None = None
              ) -> list[Job]:
    """Jobs for ``points``, each checked with :func:`setup` now (a bad point fails here)."""
    fixed = dict(fixed or {})
    extra = _robot_overrides(robot)
    jobs, keys = [], set()
    for i, values in enumerate(points):
        try:
            setup(experiment, controller, **fixed, **values, **extra)
        except ValueError as exc:
            raise ValueError(f"sweep point {i} {dict(values)}: {exc}") from None
        key = point_key(experiment, controller, values)
        if key in keys:
            continue  # a random sweep may draw a list value twice
        keys.add(key)
        jobs.append(Job(key, experiment, controller, dict(values), fixed, robot))
    return jobs


def run_sweep(experiment: str, controller: str, grid: Mapping[str, object], *,
              robot: RobotParams | None = None, client: Any = None, out: str | Path | None = None,
              mode: str = "full", n: int | None = None, seed: int = 0,
              fixed: Mapping[str, object] | None = None, workers: int = 2,
              scheduler: str | None = None, batch: int | None = None,
              metric: str = "settling_time_s", progress: bool = True,
              timeout: float | None = None) -> SweepTable:
    """Run ``experiment`` with ``controller`` at every point of ``grid``.

    Parameters
    ----------
    experiment : {"A", "B"}
    controller : str
        ``compliance``, ``impedance``, ``impedance_force``, ``admittance`` or ``position``.
    grid : Mapping[str, list or Range]
        Override name -> values (see :func:`~contirobot_casadi.experiments.run_experiment`).
    robot : RobotParams, optional
        The robot (default: the paper's).  Of the default structure it is a
        runtime parameter vector; of another it is built once per worker.
    client : distributed.Client, optional
        Run on this cluster; default a ``LocalCluster`` of ``workers`` processes
        (or the cluster at ``scheduler``, ``"tcp://HOST:PORT"``).
    out : path, optional
        Output folder: results.csv (resumed from), sweep.json, summary.md, figures.
    mode, n, seed
        ``"full"`` factorial, or ``"random"`` with ``n`` points drawn with ``seed``.
    fixed : Mapping, optional
        Overrides for every point that are not swept (e.g. ``duration``).
    batch : int, optional
        Points per Dask task (default: about eight tasks per worker, at most 32
        points each: few enough that scheduling costs nothing against runs of
        0.1 s and more, enough that uneven points even out).
    metric : str
        The metric of the summary and figures.
    timeout : float, optional
        Bound on the whole run [s].

    Returns
    -------
    SweepTable
        One row per point, in the order of the grid.

    Raises
    ------
    ValueError
        For a bad grid (unknown name, empty range, wrong type), before anything runs.
    """
    for k in fixed or {}:
        if k in grid:
            raise ValueError(f"{k!r} is both swept and fixed")
    points = grid_points(grid, mode, n, seed)
    jobs = make_jobs(experiment, controller, points, fixed, robot)
    definition = {"experiment": experiment, "controller": controller,
                  "fixed": {k: _jsonable(v) for k, v in (fixed or {}).items()},
                  "robot": None if robot is None else {"disks": list(robot.disks),
                                                       "p": robot.to_vector().tolist()}}
    table = execute(jobs, list(grid), out=out, definition=definition, client=client,
                    scheduler=scheduler, workers=workers, batch=batch, progress=progress,
                    timeout=timeout)
    if table.out is not None:
        write_summary(table, metric, title=f"Sweep: experiment {experiment}, {controller}")
    return table


# ------------------------------------------------------------------ summary and figures
def _label(v: object) -> str:
    if v is None:
        return "none"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _best(rows: Sequence[Mapping], metric: str, k: int = 10) -> list[Mapping]:
    ok = [r for r in rows if r["status"] == "ok" and isinstance(r.get(metric), (int, float))]
    return sorted(ok, key=lambda r: abs(r[metric]))[:k]


def write_summary(table: SweepTable, metric: str, title: str = "Sweep") -> Path:
    """``summary.md`` and the figures of ``table`` in ``table.out``; returns the summary's path."""
    out = table.out
    if out is None:
        raise ValueError("write_summary needs a table with an output folder")
    rows, names = table.rows, table.names
    tm = table.timing
    figs = plot_sweep(table, metric)
    lines = [f"# {title}", "",
             f"{len(rows)} points: {table.count('ok')} ok, {table.count('diverged')} diverged, "
             f"{table.count('error')} error.  Swept: {', '.join(f'`{n}`' for n in names)}.", ""]
    run_s = sum(r["wall_s"] or 0.0 for r in rows if r.get("wall_s") is not None)
    if tm.get("points_run"):
        eff = run_s / (tm["wall_s"] * tm["workers"]) if tm.get("wall_s") else float("nan")
        lines += [f"This run: {tm['points_run']} points ({tm['skipped']} already done) in "
                  f"{tm['wall_s']:.1f} s on {tm['workers']} worker(s), {tm['batches']} tasks "
                  f"of up to {tm['batch']} points; the points themselves took {run_s:.1f} s, "
                  f"so the workers were busy running points {100 * eff:.0f} % of the time "
                  "(the rest: start-up, compiling or loading loops, scheduling).", ""]
    best = _best(rows, metric)
    lines += [f"## Best points by |{metric}|", ""]
    if best:
        cols = list(dict.fromkeys([*names, metric, "settling_time_s", "overshoot_pct",
                                   "final_force_N"]))
        lines += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for r in best:
            lines.append("| " + " | ".join(_label(r.get(c)) for c in cols) + " |")
    else:
        lines.append(f"No ok point has a value of `{metric}`.")
    failed = [r for r in rows if r["status"] != "ok"]
    if failed:
        lines += ["", "## Diverged and failed points", ""]
        for r in failed[:20]:
            lines.append(f"- {', '.join(f'{n} = {_label(r.get(n))}' for n in names)}: "
                         f"{r['status']}: {r['message']}")
        if len(failed) > 20:
            lines.append(f"- ... and {len(failed) - 20} more (results.csv)")
    if figs:
        lines += ["", "## Figures", ""] + [f"![{p.stem}]({p.name})" for p in figs]
    path = out / "summary.md"
    tmp = path.with_name(".summary.md.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)
    return path


def _axis(vals: Sequence) -> tuple[list, bool]:
    """Distinct values of a column, sorted, and whether they are numbers."""
    uniq = list(dict.fromkeys(_label(v) if isinstance(v, (list, dict)) else v for v in vals))
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in uniq)
    return (sorted(uniq) if numeric else uniq), numeric


def plot_sweep(table: SweepTable, metric: str) -> list[Path]:
    """Heat maps per pair and line plots per swept parameter of ``metric``; the PNG paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out, rows = table.out, table.rows
    names = [n for n in table.names if len(_axis([r.get(n) for r in rows])[0]) > 1]
    paths = []

    def value(r: Mapping) -> float:
        v = r.get(metric)
        return float(v) if r["status"] == "ok" and isinstance(v, (int, float)) else np.nan

    for n in names:
        ax_vals, numeric = _axis([r.get(n) for r in rows])
        fig, ax = plt.subplots(figsize=(5.5, 3.6))
        groups = {v: [value(r) for r in rows if r.get(n) == v] for v in ax_vals}
        xs = ax_vals if numeric else list(range(len(ax_vals)))
        med = [np.nanmedian(g) if np.isfinite(g).any() else np.nan for g in groups.values()]
        for i, (x, g) in enumerate(zip(xs, groups.values())):
            ax.plot([x] * len(g), g, ".", color="0.6", ms=4, label=None if i else "each point")
        ax.plot(xs, med, "o-", color="C0", label="median over the other parameters")
        bad = [x for x, g in zip(xs, groups.values()) if not np.isfinite(g).any()]
        if bad:
            ax.plot(bad, [np.nanmin(med) if np.isfinite(med).any() else 0] * len(bad), "x",
                    color="C3", label="no value (diverged, not settled or undefined)")
        if numeric and min(ax_vals) > 0 and max(ax_vals) / min(ax_vals) > 100:
            ax.set_xscale("log")
        if not numeric:
            ax.set_xticks(xs, [_label(v) for v in ax_vals])
        ax.set_xlabel(n)
        ax.set_ylabel(metric)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        p = out / f"fig_{metric}_{_safe(n)}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    for a, b in itertools.combinations(names, 2):
        av, _ = _axis([r.get(a) for r in rows])
        bv, _ = _axis([r.get(b) for r in rows])
        fig, ax = plt.subplots(figsize=(6, 4.5))
        if len(av) * len(bv) > 4 * len(rows):  # random sampling: no grid, a scatter
            x = [r.get(a) for r in rows]
            y = [r.get(b) for r in rows]
            sc = ax.scatter(x, y, c=[value(r) for r in rows], cmap="viridis", s=25)
            fail = [r for r in rows if not np.isfinite(value(r))]
            ax.scatter([r.get(a) for r in fail], [r.get(b) for r in fail], marker="x",
                       color="C3", label="no value")
            fig.colorbar(sc, ax=ax, label=metric)
            ax.set_xlabel(a)
            ax.set_ylabel(b)
        else:
            grid = np.full((len(bv), len(av)), np.nan)
            for i, vb in enumerate(bv):
                for j, va in enumerate(av):
                    g = [value(r) for r in rows if r.get(a) == va and r.get(b) == vb]
                    if g and np.isfinite(g).any():
                        grid[i, j] = np.nanmedian(g)
            ax.set_facecolor("0.85")
            im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
            lo, hi = np.nanmin(grid) if np.isfinite(grid).any() else 0.0, np.nanmax(grid) \
                if np.isfinite(grid).any() else 1.0
            for i in range(len(bv)):
                for j in range(len(av)):
                    v = grid[i, j]
                    txt = "x" if not np.isfinite(v) else f"{v:.3g}"
                    # dark text on the light (high) end of viridis
                    light = np.isfinite(v) and hi > lo and (v - lo) / (hi - lo) > 0.6
                    ax.text(j, i, txt, ha="center", va="center", fontsize=7,
                            color="C3" if txt == "x" else "k" if light else "w")
            ax.set_xticks(range(len(av)), [_label(v) for v in av], fontsize=7)
            ax.set_yticks(range(len(bv)), [_label(v) for v in bv], fontsize=7)
            ax.set_xlabel(a)
            ax.set_ylabel(b)
            fig.colorbar(im, ax=ax, label=metric)
        others = [n for n in names if n not in (a, b)]
        ax.set_title(f"{metric}" + (f" (median over {', '.join(others)})" if others else "")
                     + "\nx: no value (diverged, not settled, or undefined)", fontsize=8)
        fig.tight_layout()
        p = out / f"fig_{metric}_{_safe(a)}_vs_{_safe(b)}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "_-" else "_" for c in name).strip("_")


# ------------------------------------------------------------------ command line
def cmd_sweep(args: argparse.Namespace) -> int:
    grid: dict = {}
    for text in args.param:
        name, values = parse_param(text)
        if name in grid:
            raise ValueError(f"-p {name} given twice")
        grid[name] = values
    fixed = {}
    if args.duration is not None:
        fixed["duration"] = args.duration
    robot = None if args.robot is None else load_robot(args.robot)
    if args.workers is not None and args.scheduler is not None:
        raise ValueError("give --workers (a local cluster) or --scheduler, not both")
    try:
        table = run_sweep(args.experiment, args.controller, grid, robot=robot, out=args.out,
                          mode=args.mode, n=args.n, seed=args.seed, fixed=fixed,
                          workers=args.workers or 2, scheduler=args.scheduler,
                          batch=args.batch, metric=args.metric, progress=not args.quiet)
    except KeyboardInterrupt:
        return interrupted(args.out)
    tm = table.timing
    print(f"{len(table)} points: {table.count('ok')} ok, {table.count('diverged')} diverged, "
          f"{table.count('error')} error ({tm.get('points_run', 0)} run in "
          f"{tm['wall_s']:.1f} s); see {args.out / 'summary.md'}")
    return 0


def interrupted(out: Path) -> int:
    """Ctrl-C: say where the finished points are and how to resume (exit code 130)."""
    print(f"\ncontirobot: interrupted; the finished points are in {out / 'results.csv'}: run "
          "the same command again to resume", file=sys.stderr)
    return 130


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Add ``contirobot sweep`` to the command line."""
    p = subparsers.add_parser(
        "sweep", help="run a parameter sweep of one experiment and controller on Dask",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run experiment A or B with one controller at every point of a grid of "
        "overrides, in parallel on Dask distributed: a local cluster of --workers processes, "
        "or an existing cluster (--scheduler). Writes OUT/results.csv (one row per point, "
        "resumed from if it exists), OUT/summary.md and figures.",
        epilog="""parameters (-p NAME=VALUES, repeatable):
  LO:HI:N        N evenly spaced values          -p k_ai=0.1:4:8
  LO:HI:N:log    N log-spaced values             -p wall.stiffness=1e2:1e6:5:log
  V1,V2,...      a list (none = continuous)      -p control_rate=none,5000,1000 -p dt=1e-4
Names: controller gains (k_ai, Kd, inner.Kv, ...), wall.stiffness, wall.position,
dt, control_rate, method, newton_iters, newton_reuse, duration,
sections[i].<field> and gravity[k] (the robot's runtime parameters).

examples:
  contirobot sweep -e B -c admittance -p k_ai=0.1:4:8 -p k_ap=0.5,0.9 --out out/sweep
  contirobot sweep -e B -c impedance_force -p wall.stiffness=1e2:1e6:5:log \\
      --scheduler tcp://10.0.0.5:8786 --out out/k_e""")
    p.add_argument("--experiment", "-e", choices=["A", "B"], default="B")
    p.add_argument("--controller", "-c", default="admittance",
                   help="compliance, impedance, impedance_force, admittance or position "
                   "(default: %(default)s)")
    p.add_argument("--param", "-p", action="append", default=[], metavar="NAME=VALUES",
                   help="a swept parameter (repeatable; see below)")
    p.add_argument("--duration", type=float, help="simulated time of every point [s]")
    p.add_argument("--robot", type=Path, help="robot JSON: {\"sections\": [{...}], "
                   "\"gravity\": [...]} (default: the paper's robot)")
    p.add_argument("--mode", choices=["full", "random"], default="full",
                   help="full factorial, or --n random points (default: %(default)s)")
    p.add_argument("--n", type=int, help="number of random points")
    p.add_argument("--seed", type=int, default=0, help="seed of the random points")
    p.add_argument("--workers", type=int, help="local worker processes (default: 2)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run on this existing Dask cluster instead")
    p.add_argument("--batch", type=int, help="points per task (default: about eight tasks "
                   "per worker, at most 32)")
    p.add_argument("--metric", default="settling_time_s",
                   help="metric of the summary and figures (default: %(default)s)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=cmd_sweep)


__all__ = ["Range", "parse_param", "grid_points", "point_key", "load_robot", "Job",
           "run_point", "run_batch", "SweepTable", "dask_client", "execute", "make_jobs",
           "run_sweep", "write_summary", "plot_sweep", "write_csv", "read_csv", "add_parser"]
