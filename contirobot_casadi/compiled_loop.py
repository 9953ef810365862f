"""A closed loop compiled: its C library, built once per structure, and the chunk calling it.

:func:`compile_loop` generates the loop's functions and C driver
(:mod:`contirobot_casadi.embedded`), builds them through the compile cache
(:mod:`contirobot_casadi.codegen`) and loads them (:mod:`contirobot_casadi.drivers`);
:class:`CompiledLoop` holds the chunk function :func:`~contirobot_casadi.simulation.simulate`
calls.  Without a compiler (or with ``compiled=False``) the same chunk runs on
CasADi's virtual machine.

A process that finds its library in the cache does not generate C again: a small index
entry per library key (:func:`index_key`) names the build folder, checked against that
folder's manifest before it is loaded; anything else (no entry, a damaged or rebuilt
folder) generates and builds as the first process did, then writes the entry.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import casadi as ca
import numpy as np

from . import codegen, embedded
from .compiled import load_build
from .drivers import AdaptiveRunner, LoopRunner, OutputsRunner, check_newton_reuse
from .integrators import multistep, split_step_functions, step_function
from .loop import ClosedLoop, build_loop
from .options import SimOptions


@dataclass(frozen=True)
class CompiledLoop:
    """A closed loop's compiled chunk function and how it was built.

    ``chunk(ts0, P, h, n_log=None, state_bound=inf, newton_reuse=None, outputs=True) ->
    (ts_log, y_log)`` advances ``n_log`` log samples (default
    ``options.samples_per_call``) from ``ts0 = [t; s]``; compiled, it stops after the
    first diverged sample, and with ``outputs=False`` logs the states only (``y_log``
    None; the virtual machine's chunk computes them anyway).
    ``newton_reuse`` (None: ``options.newton_reuse``) is the steps one Newton matrix
    serves in this call; with the split step (``options.newton_reuse > 1``) any value
    >= 1 runs on the same library or virtual-machine function (1: a fresh matrix every
    step, what :func:`~contirobot_casadi.simulation.simulate` falls back to).
    With an adaptive method ``chunk`` is None and ``adaptive`` the driver
    (:class:`~contirobot_casadi.drivers.AdaptiveRunner`); compiled with a fixed step,
    ``driver`` is the :class:`~contirobot_casadi.drivers.LoopRunner` ``chunk`` calls.
    ``outputs(ts_rows (n, 1+ns), P, task=False) -> (n, ny)`` evaluates the loop's
    outputs at logged rows ``[t; s]`` (compiled: the library's ``loop_outputs_log``);
    ``task=True``: ``(n, 3 nx)``, only ``[x; x_d; f_ext]``, without the torque.
    """

    loop: ClosedLoop
    options: SimOptions
    chunk: Callable[..., list[np.ndarray]] | None
    build: codegen.BuildResult | None
    adaptive: AdaptiveRunner | None = None
    driver: LoopRunner | None = None
    outputs: Callable[..., np.ndarray] | None = None


def chunk_function(loop: ClosedLoop, options: SimOptions, *,
                   reuse_input: bool = False) -> ca.Function:
    """``chunk(ts, P, h) -> (ts_log (1+ns, chunk), y_log (ny, chunk))``: many log samples.

    Each log sample advances ``ticks_per_log`` ticks; a tick is one integrator
    step (continuous control) or ``substeps`` plant steps with the torque held.
    This CasADi formulation (fold and mapaccum, counts fixed) runs on the
    virtual machine; the compiled loop runs the C driver of
    :mod:`contirobot_casadi.embedded` instead, whose counts are run-time inputs.
    With ``newton_reuse > 1`` the Newton matrix and its age ride along with the
    state, refreshed on the chunk's first step and every ``newton_reuse`` steps
    (plant sub-steps) after it, as the driver does in each call.  ``reuse_input``
    (split step only): ``newton_reuse`` is a fourth input, ``chunk(ts, P, h,
    newton_reuse)``, instead of ``options.newton_reuse`` built in (one function for
    every K, as the driver's argument).
    """
    if options.split:
        return _split_chunk_function(loop, options, reuse_input)
    fns = loop.functions
    ns, nq = loop.ns, loop.model.nq
    prm = ca.MX.sym("P", fns["rhs"].sparsity_in(3))
    h = ca.MX.sym("h")
    ts = ca.MX.sym("ts", ns + 1)
    if options.control_rate is None:
        step = step_function(fns["rhs"], options.method, options.newton_iters,
                             implicit=fns["implicit"])
        tick = step(ts, ca.MX(0.0), prm, h)
    else:
        plant = multistep(step_function(fns["plant"], options.method, options.newton_iters,
                                        "plant_step", implicit=fns["plant_implicit"]),
                          options.substeps, "plant_hold")
        tau, zdot = fns["control"](ts[0], ts[1:], prm)
        plant_ts = plant(ts[:1 + 2 * nq], tau, prm, h)
        tick = ca.vertcat(plant_ts, ts[1 + 2 * nq:] + options.substeps * h * zdot)
    tick_f = ca.Function("tick", [ts, ca.MX.sym("u", 1), prm, h],
                         [tick], ["ts", "u", "P", "h"], ["ts_next"])
    return _chunk_of_ticks(loop, options, tick_f, ns + 1)


def _chunk_of_ticks(loop: ClosedLoop, options: SimOptions, tick_f: ca.Function,
                    n_carry: int, reuse: bool = False) -> ca.Function:
    """The chunk of :func:`chunk_function` from one tick on a carried vector whose first
    ``1 + ns`` entries are ``[t; s]`` (the rest: what else a tick hands to the next).
    ``reuse``: the carry's last entry is ``newton_reuse``, the chunk's fourth input."""
    ns = loop.ns
    prm = ca.MX.sym("P", loop.functions["rhs"].sparsity_in(3))
    h = ca.MX.sym("h")
    block = multistep(tick_f, options.ticks_per_log, "block")
    ts_b = ca.MX.sym("ts", n_carry)
    nxt = block(ts_b, ca.MX(0.0), prm, h)
    outs = loop.functions["outputs"](nxt[0], nxt[1:1 + ns], prm)
    sample = ca.Function("sample", [ts_b, prm, h], [nxt, ca.vertcat(*outs)])
    acc = sample.mapaccum("acc", options.samples_per_call)
    ts0 = ca.MX.sym("ts0", ns + 1)
    k = ca.MX.sym("newton_reuse")
    # age 0: a fresh matrix first
    start = ca.vertcat(ts0, ca.MX.zeros(n_carry - ns - 1 - reuse), *([k] if reuse else []))
    ts_log, y_log = acc(start, ca.repmat(prm, 1, options.samples_per_call),
                        ca.repmat(h, 1, options.samples_per_call))
    return ca.Function("chunk", [ts0, prm, h, *([k] if reuse else [])],
                       [ts_log[:ns + 1, :], y_log],
                       ["ts0", "P", "h", *(["newton_reuse"] if reuse else [])],
                       ["ts_log", "y_log"])


def _split_chunk_function(loop: ClosedLoop, options: SimOptions,
                          reuse_input: bool = False) -> ca.Function:
    """:func:`chunk_function` with the Newton matrix kept over ``newton_reuse`` steps, as
    ``runtime/loop_reuse.c`` keeps it: the carried vector is ``[t; s; vec(W^-1); contact;
    age; newton_reuse]``, the matrix and the contact code at its point evaluated (a
    conditional, so only then) when ``age`` is 0; ``age`` counts steps modulo
    ``newton_reuse`` and is set to 0 by a step that ends in another contact state
    (:func:`embedded.contact_code`).  ``newton_reuse`` rides along unchanged: the chunk's
    fourth input with ``reuse_input``, else ``options.newton_reuse`` put in."""
    fns = loop.functions
    ns, nq = loop.ns, loop.model.nq
    sampled = options.control_rate is not None
    rhs, implicit = (fns["plant"], fns["plant_implicit"]) if sampled else \
        (fns["rhs"], fns["implicit"])
    newton, stages = split_step_functions(rhs, options.method, options.newton_iters,
                                          implicit=implicit)
    contact = embedded.contact_code(loop)
    n_w = newton.numel_out(0)
    n = rhs.size1_in(1)  # the stepped state: s, or the plant's [xi; xid]
    prm, h = ca.MX.sym("P", rhs.sparsity_in(3)), ca.MX.sym("h")
    u = ca.MX.sym("u", rhs.sparsity_in(2))
    c = ca.MX.sym("c", n + 1 + n_w + 3)  # [t; x; vec(W^-1); contact; age; newton_reuse]
    ts, kept, age, k_reuse = c[:n + 1], c[n + 1:n + 1 + n_w + 1], c[-2], c[-1]
    fresh = ca.vertcat(ca.vec(newton(ts, u, prm, h)), contact(ts[0], ts[1:1 + nq], prm))
    kept = ca.if_else(age == 0, fresh, kept, True)
    nxt = stages(ts, u, prm, h, ca.reshape(kept[:n_w], newton.size_out(0)))
    changed = contact(nxt[0], nxt[1:1 + nq], prm) != kept[n_w]
    age_next = ca.if_else(changed, 0.0, ca.fmod(age + 1, k_reuse))
    sub = ca.Function("substep", [c, u, prm, h], [ca.vertcat(nxt, kept, age_next, k_reuse)])
    carry = ca.MX.sym("carry", ns + 1 + n_w + 3)
    cts, rest = carry[:ns + 1], carry[ns + 1:]
    if sampled:
        tau, zdot = fns["control"](cts[0], cts[1:], prm)
        plant = multistep(sub, options.substeps, "plant_hold")
        out = plant(ca.vertcat(cts[:1 + 2 * nq], rest), tau, prm, h)
        tick = ca.vertcat(out[:1 + 2 * nq], cts[1 + 2 * nq:] + options.substeps * h * zdot,
                          out[1 + 2 * nq:])
    else:
        tick = sub(carry, ca.MX(0.0), prm, h)
    tick_f = ca.Function("tick", [carry, ca.MX.sym("u", 1), prm, h], [tick],
                         ["ts", "u", "P", "h"], ["ts_next"])
    chunk = _chunk_of_ticks(loop, options, tick_f, ns + 1 + n_w + 3, reuse=True)
    if reuse_input:
        return chunk
    ts0, prm0, h0 = (ca.MX.sym(chunk.name_in(i), chunk.sparsity_in(i)) for i in range(3))
    return ca.Function("chunk", [ts0, prm0, h0],
                       chunk(ts0, prm0, h0, float(options.newton_reuse)),
                       ["ts0", "P", "h"], ["ts_log", "y_log"])


#: Loop libraries by structure: (loop structure, method, Newton iterations,
#: sampled or continuous control, split Newton step or not, build folder).  dt,
#: log_dt, control_rate, chunk and newton_reuse itself are run-time inputs of the
#: driver, so they are not in the key.
_LIBRARIES: dict = {}
_LIBRARIES_LOCK = threading.Lock()
#: Symbol prefix of the loop libraries: the names a C caller of ``contirobot
#: build`` sees (contirobot_loop_step, ...), so both run the same code.
LIBRARY_NAME = "contirobot"


def actuated(loop: ClosedLoop, options: SimOptions) -> ClosedLoop:
    """``loop`` with the actuation of ``options`` (rebuilt only if it differs; cached)."""
    alloc = options.tension_allocation
    if loop.allocation == alloc:
        return loop
    return build_loop(loop.model, loop.controller, loop.environment, loop.reference, alloc)


def library_key(loop: ClosedLoop, options: SimOptions) -> tuple:
    """What a compiled loop depends on: structure and integrator, not dt or gains."""
    return (loop.structure_digest(), options.method, options.newton_iters,
            options.control_rate is not None, options.split, loop.code_classes)


#: Folder of the library index, beside the builds it names (the cache folder, or an
#: explicit build folder): one ``<index_key>.json`` per library.
INDEX_DIR = "loop_index"
#: Layout of an index entry; an entry of another version is a miss.
_INDEX_VERSION = 1


def index_key(loop: ClosedLoop, options: SimOptions, explicit: bool = False) -> str:
    """The key of a loop library's index entry: everything its build depends on.

    :func:`library_key` (structure, model fingerprint, integrator), the library name,
    this package's sources (:func:`codegen.package_source_digest`), CasADi's version and the
    compiler and flags :func:`codegen.build` would use (:func:`codegen.toolchain`);
    ``explicit``: the entry of a build folder given by the caller, not the cache's.

    Raises
    ------
    codegen.CompilerNotFound
        If no C compiler is available (nothing can be built or indexed).
    """
    _, cflags, cc_id = codegen.toolchain()
    parts = (_INDEX_VERSION, library_key(loop, options), LIBRARY_NAME,
             codegen.package_source_digest(), ca.__version__, cc_id, cflags, explicit)
    return hashlib.sha256(repr(parts).encode()).hexdigest()


def _index_file(base: Path, key: str) -> Path:
    return base / INDEX_DIR / f"{key}.json"


def _indexed_build(base: Path, key: str, build_dir: Path | None) -> codegen.BuildResult | None:
    """The build the index entry ``key`` in ``base`` names, if it is provably still there.

    The entry holds the build folder (in the cache: its name; an explicit build folder is
    ``base`` itself), the build's key (:func:`codegen.build`: the sources' digest, the
    compiler and flags) and the library's SHA-256.  A hit needs the folder's manifest to
    hold that key and SHA-256 and the library to match it (:func:`_looks_built`): a folder
    rebuilt since, for another loop or compiler, or a damaged one, is a miss.  Any
    unreadable or malformed entry or manifest is a miss too (None).
    """
    t0 = time.perf_counter()
    try:
        entry = json.loads(_index_file(base, key).read_text())
        if entry.get("version") != _INDEX_VERSION or entry.get("key") != key:
            return None
        build_key, sha, folder = entry["build_key"], entry["sha256"], entry["folder"]
        if build_dir is not None:
            out = build_dir
        elif isinstance(folder, str) and codegen._BUILD_DIR_RE.fullmatch(folder):
            out = base / folder  # a plain folder name: nothing outside the cache
        else:
            return None
        manifest = json.loads((out / "manifest.json").read_text())
        if (not isinstance(build_key, str) or not isinstance(sha, str) or not sha
                or manifest.get("key") != build_key or manifest.get("sha256") != sha
                or not _looks_built(out, LIBRARY_NAME)):
            return None
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    return codegen.BuildResult(out, out / "lib" / f"lib{LIBRARY_NAME}.so",
                               out / "include" / f"{LIBRARY_NAME}.h", True,
                               time.perf_counter() - t0, build_key, sha)


def _write_index(base: Path, key: str, res: codegen.BuildResult) -> None:
    """Record ``res`` as the build of ``key``: one small file, written through a temporary
    file and a rename (:func:`codegen._atomic_write`), so a concurrent reader sees the old
    entry or the new one, never half of one.  A cache that cannot be written keeps no
    entry (the next process generates again, as without an index)."""
    entry = {"version": _INDEX_VERSION, "key": key, "folder": res.out_dir.name,
             "build_key": res.key, "sha256": res.sha256}
    try:
        codegen._atomic_write(_index_file(base, key), json.dumps(entry, indent=1))
    except OSError:
        pass


def _looks_built(out: Path, name: str) -> bool:
    """A complete build is in ``out`` (its manifest's checksum matches the library)."""
    try:
        info = json.loads((out / "manifest.json").read_text())
        lib = out / "lib" / f"lib{name}.so"
        return hashlib.sha256(lib.read_bytes()).hexdigest() == info.get("sha256")
    except (OSError, ValueError):
        return False


def build_announced(code: codegen.GeneratedCode, out_dir: Path, what: str, *,
                    announce: bool = True, stream=None, **build_options: object  # noqa: ANN001
                    ) -> codegen.BuildResult:
    """:func:`codegen.build`, saying on ``stream`` (stderr) first if it will compile.

    A fresh compile of a closed loop takes 10-40 s; a cached build is a few
    milliseconds and says nothing.
    """
    if announce and (build_options.get("force") or not _looks_built(out_dir, code.name)):
        stream = sys.stderr if stream is None else stream
        stream.write(f"compiling {what} (once; cached in {out_dir})\n")
        stream.flush()
    return codegen.build(code, out_dir, **build_options)


def compile_loop(loop: ClosedLoop, options: SimOptions = SimOptions(), *,
                 compiled: bool = True, build_dir: str | Path | None = None,
                 announce: bool | str = False) -> CompiledLoop:
    """Build (cached) the loop's C library and return its chunk runner.

    One library serves every ``dt``, ``log_dt``, ``control_rate`` and
    ``chunk`` (and every gain, wall and reference): only the structure
    (:func:`library_key`) is compiled, once per process and machine; a later process
    finds the build through the cache's index (:func:`index_key`) without generating C
    (with ``build_dir``: the index in that folder, a hit only if the folder still holds
    the very build the entry names).  With
    ``compiled=False`` (or no C compiler) the chunk runs on CasADi's virtual
    machine: the same numbers, slower.  ``announce`` prints one line on stderr
    before a compile (a string names the loop in it, e.g. ``"impedance/A"``).
    The loop is given the actuation of ``options`` (:func:`actuated`): the
    returned ``CompiledLoop.loop`` is the one whose ``P`` :func:`simulate` takes.
    """
    loop = actuated(loop, options)
    if options.adaptive and not compiled:
        raise ValueError(f"SimOptions.method {options.method!r} runs only in the compiled "
                         "loop's C driver: compiled=False is not available with it")
    if compiled:
        key = library_key(loop, options) + (None if build_dir is None else str(build_dir),)
        with _LIBRARIES_LOCK:
            entry = _LIBRARIES.get(key)
            if entry is not None:  # built earlier in this process: nothing built now
                entry = (*entry[:2], dataclasses.replace(entry[2], cached=True, seconds=0.0))
            else:
                try:
                    entry = _build_library(loop, options, build_dir, announce)
                except codegen.CompilerNotFound as exc:
                    if options.adaptive:
                        raise ValueError(f"SimOptions.method {options.method!r} needs a C "
                                         f"compiler: {exc}") from None
                    warnings.warn(f"{exc}; simulating on CasADi's virtual machine",
                                  RuntimeWarning, stacklevel=2)
                else:
                    _LIBRARIES[key] = entry
        if entry is not None:
            runner, outputs, res = entry
            if isinstance(runner, AdaptiveRunner):
                return CompiledLoop(loop, options, None, res, runner, outputs=outputs)
            return CompiledLoop(loop, options, _driver_chunk(runner, options), res,
                                driver=runner, outputs=outputs)
    fn = chunk_function(loop, options, reuse_input=True)

    def vm(ts0, prm, h, n_log=None, state_bound=np.inf, newton_reuse=None,  # noqa: ANN001
           outputs=True):  # noqa: ANN001 - the outputs come with the samples here
        k = check_newton_reuse(options.newton_reuse if newton_reuse is None else newton_reuse,
                               options.split)
        return [np.array(o) for o in fn.call([ts0, prm, h, *([k] if options.split else [])])]

    return CompiledLoop(loop, options, vm, None, outputs=vm_outputs(loop))


def vm_outputs(loop: ClosedLoop) -> Callable[..., np.ndarray]:
    """``outputs(ts_rows (n, 1+ns), P, task=False) -> (n, ny | 3 nx)`` on CasADi's virtual
    machine: :attr:`CompiledLoop.outputs` without a library."""
    fns = {False: loop.functions["outputs"], True: embedded.task_outputs(loop)}

    def outputs(ts_rows, prm, task=False):  # noqa: ANN001
        ts_rows = np.atleast_2d(np.asarray(ts_rows, dtype=float))
        if not ts_rows.shape[0]:
            return np.empty((0, 3 * loop.model.nx if task else loop.n_outputs))
        # map: one call over the rows as columns (P, one column, is broadcast)
        out = fns[bool(task)].map(ts_rows.shape[0])(ts_rows[:, 0], ts_rows[:, 1:].T, prm)
        return np.vstack([np.array(o) for o in out]).T

    return outputs


def _build_library(loop: ClosedLoop, options: SimOptions, build_dir: str | Path | None,
                   announce: bool | str
                   ) -> tuple[LoopRunner | AdaptiveRunner, OutputsRunner, codegen.BuildResult]:
    sampled = options.control_rate is not None
    explicit = None if build_dir is None else Path(build_dir).expanduser()
    base = codegen.default_cache_dir() if explicit is None else explicit
    # A law or environment of the user's code is not in the package's sources: only the
    # generated code's digest identifies its library (ClosedLoop.package_code).
    key = index_key(loop, options, explicit is not None) if loop.package_code else None
    res = None if key is None else _indexed_build(base, key, explicit)
    lib = None
    if res is not None:  # built by an earlier process: no C generated, nothing compiled
        try:
            lib = load_build(res)[1]
        except (RuntimeError, OSError):  # replaced since it was checked: build as below
            res = None
    if res is None:
        code = embedded.generate(LIBRARY_NAME, loop=loop, method=options.method,
                                 newton_iters=options.newton_iters, sampled=sampled,
                                 split=options.split)
        out = explicit if explicit is not None else \
            base / f"loop_{loop.controller.kind}-{code.digest[:16]}"
        if isinstance(announce, str):
            label = announce
        else:
            walls = ",".join(str(w.component) for w in loop.environment.walls) or "none"
            label = f"{loop.controller.kind}/walls on {walls}"
        what = (f"the closed loop for {label} ({options.method}"
                f"{', sampled-data' if sampled else ''}"
                f"{', split Newton' if options.split else ''})")
        res = build_announced(code, out, what, announce=bool(announce))
        lib = load_build(res)[1]
        if key is not None:
            _write_index(base, key, res)
    if options.adaptive:
        runner = AdaptiveRunner(lib, LIBRARY_NAME, loop.ns, loop.n_outputs)
    else:
        runner = LoopRunner(lib, LIBRARY_NAME, loop.ns, loop.n_outputs, split=options.split)
    return runner, OutputsRunner(lib, LIBRARY_NAME, loop.ns, loop.n_outputs, loop.model.nx), res


def _driver_chunk(runner: LoopRunner, options: SimOptions) -> Callable[..., list[np.ndarray]]:
    substeps, per_log = options.substeps, options.ticks_per_log

    def chunk(ts0, prm, h, n_log=None, state_bound=np.inf, newton_reuse=None,  # noqa: ANN001
              outputs=True):  # noqa: ANN001
        n = options.samples_per_call if n_log is None else n_log
        k = options.newton_reuse if newton_reuse is None else newton_reuse
        return list(runner(ts0, prm, h, substeps, per_log, n, state_bound, k,  # checks k
                           outputs))

    return chunk
