"""Code generation (pure) and compilation (a separate step) of CasADi functions to C.

``generate`` turns functions into C text and a documented header; it writes
nothing.  ``build`` writes the sources, compiles one translation unit per
function in parallel and links a shared library, cached by a hash of
everything that determines the output::

    DIR/include/<name>.h   DIR/lib/lib<name>.so   DIR/src/<name>_<function>.c

plus ``DIR/lib/lib<name>-<sha16>.so``, the same library under a name made of
its SHA-256: the file :mod:`contirobot_casadi.compiled` loads, so that a
library rebuilt in place is never mistaken for the one loaded before.
Builds without ``out_dir`` go to the cache folder, :func:`cache_dir`.

Exported symbols follow CasADi's calling convention
(``int <name>_<function>(const double** arg, double** res, long long* iw,
double* w, int mem)`` plus ``_n_in``, ``_name_in``, ``_sparsity_in``,
``_work`` ...).  All inputs and outputs are dense, column-major.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import errno
import fcntl
import functools
import hashlib
import json
import os
import re
import secrets
import shutil
import stat
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import casadi as ca

#: What each model function computes, for the generated header.
DESCRIPTIONS = {
    "fk": "section end points X = [X_1; ...; X_n] [m]",
    "jacobian": "task Jacobian J = dX/dq [m/rad]",
    "jacobian_dot": "Jdot = sum_k dJ/dq_k qd_k",
    "ik": "inverse kinematics: q (theta_i >= 0) and per-section chord residual [m] (0 = reachable)",
    "tendon_lengths": "tendon and rod lengths along their paths, in the robot's tendon order [m]",
    "tendon_jacobian": "tendon Jacobian dL/dq [m/rad]",
    "tendon_to_tau": "generalised forces tau = -(dL/dq)^T f_tendon of tendon tensions [N m]",
    "tendon_lengths_xi": "tendon and rod lengths as functions of xi [m]",
    "tendon_jacobian_xi": "tendon Jacobian dL/dxi [m/rad]",
    "tendon_to_tau_xi": "generalised forces of xi, -(dL/dxi)^T f_tendon [N m]",
    "backbone": "point at arc-length fraction sigma_i of every section [m]",
    "mass_matrix": "generalised inertia M(q)",
    "coriolis_matrix": "Christoffel Coriolis matrix C(q, qd)",
    "coriolis": "Coriolis and centrifugal vector C(q, qd) qd",
    "gravity": "G(q) = dPE/dq: gravity and backbone elasticity [N m]",
    "kinetic_energy": "kinetic energy [J]",
    "potential_energy": "potential energy, elastic plus gravitational [J]",
    "forward_dynamics": "qdd = M^-1 (tau - C qd - G - D qd - J^T f_ext) [rad/s^2]",
    "inverse_dynamics": "tau = M qdd + C qd + G + D qd + J^T f_ext [N m]",
    "bias_xi": "h = C xid + G + D xid + J^T f_ext in xi, the inverse dynamics at xidd = 0 [N m]",
    "statics": "static equilibrium q [rad] for tensions f_tendon [N], tip force F_tip [N] and "
               "moment M_tip [N m] (applied to the tip, base frame) from the guess q0; "
               "accept q where max|residual| <= 1e-9 scale [N m] (Newton reports no failure)",
    "statics_residual": "static balance dV/dxi + (dL/dxi)^T f - J^T F_tip - J_w^T M_tip [N m] "
                        "at q, and its scale (largest term) [N m]",
    "default_params": "the default runtime parameter vector p of the robot the library was built for",
}

#: Compiler flags.  Measured side by side on the default robot's library:
#: -O2 and -O3 took 1.5x and 2.5x the compile time of -O1 for forward
#: dynamics within 5 % of its run time, so -O1.  The generated code is clean
#: under strict warnings; only CasADi's fixed calling convention leaves
#: parameters unused.
DEFAULT_CFLAGS = ("-O1", "-fPIC", "-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror",
                  "-Wno-unused-parameter")
#: Added for GCC: at -O1 in position-independent code it calls CasADi's small
#: helpers (casadi_sq, casadi_fabs: ~60 calls per forward dynamics) instead of
#: inlining them; allowing it makes the forward dynamics 15 % faster at the same
#: compile time.  Clang inlines them at -O1 already (and rejects the second flag).
GCC_CFLAGS = ("-fno-semantic-interposition", "-finline-small-functions")


def default_cflags(cc: str) -> tuple[str, ...]:
    """:data:`DEFAULT_CFLAGS`, plus :data:`GCC_CFLAGS` when ``cc`` is GCC."""
    return DEFAULT_CFLAGS + (GCC_CFLAGS if compiler_family(cc) == "gcc" else ())


@functools.lru_cache(maxsize=None)
def compiler_family(cc: str) -> str:
    """``"clang"``, ``"gcc"`` or ``"other"``, from the compiler's predefined macros."""
    try:
        out = subprocess.run([cc, "-dM", "-E", "-x", "c", os.devnull], capture_output=True,
                             text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return "other"
    if "__clang__" in out:  # clang defines __GNUC__ too
        return "clang"
    return "gcc" if "__GNUC__" in out else "other"


@dataclass(frozen=True)
class GeneratedCode:
    """C sources and header of a library, as text.

    Attributes
    ----------
    name : str
        Library name: symbols are ``<name>_<function>``, the file ``lib<name>.so``.
    sources : Mapping[str, str]
        File name -> C source, one translation unit per function.
    header : str
        The documented header ``<name>.h``.
    signatures : Mapping[str, dict]
        Per function (short name): input and output names and shapes.
    digest : str
        SHA-256 of the sources, header and CasADi version.
    """

    name: str
    sources: Mapping[str, str] = field(repr=False)
    header: str = field(repr=False)
    signatures: Mapping[str, dict] = field(repr=False)
    digest: str = ""


def _signature(f: ca.Function) -> dict:
    return {"inputs": [(f.name_in(i), list(f.size_in(i))) for i in range(f.n_in())],
            "outputs": [(f.name_out(i), list(f.size_out(i))) for i in range(f.n_out())]}


def _rewrap(f: ca.Function, name: str) -> ca.Function:
    """``f`` renamed, every output densified: C callers get plain column-major arrays."""
    if f.is_a("SXFunction"):
        args = f.sx_in()
    else:
        args = f.mx_in()
    outs = f.call(args)
    outs = [ca.densify(o) for o in outs]
    return ca.Function(name, args, outs, f.name_in(), f.name_out())


def _prototypes(sym: str) -> str:
    return f"""int {sym}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);
int {sym}_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w);
casadi_int {sym}_n_in(void);
casadi_int {sym}_n_out(void);
const char* {sym}_name_in(casadi_int i);
const char* {sym}_name_out(casadi_int i);
const casadi_int* {sym}_sparsity_in(casadi_int i);
const casadi_int* {sym}_sparsity_out(casadi_int i);
int {sym}_checkout(void);
void {sym}_release(int mem);
void {sym}_incref(void);
void {sym}_decref(void);
"""


def generate(functions: Mapping[str, ca.Function] | Iterable[ca.Function], name: str,
             title: str = "", descriptions: Mapping[str, str] | None = None) -> GeneratedCode:
    """Generate C for ``functions`` as library ``name`` (pure: nothing is written).

    Parameters
    ----------
    functions : mapping name -> Function, or iterable of Functions
        Each becomes ``<name>_<function name>`` in its own translation unit.
    name : str
        Library and symbol prefix (a C identifier).
    title : str
        One line for the header's comment (what the library is).
    descriptions : mapping, optional
        Per function, one line for the header (default :data:`DESCRIPTIONS`).
    """
    if not name.isidentifier():
        raise ValueError(f"name must be a C identifier, got {name!r}")
    fmap = dict(functions) if isinstance(functions, Mapping) else \
        {f.name(): f for f in functions}
    descriptions = DESCRIPTIONS if descriptions is None else descriptions
    sources, sigs, decls = {}, {}, []
    opts = {"with_header": False, "casadi_real": "double", "casadi_int": "long long int",
            "verbose": False}
    for short in sorted(fmap):
        sym = f"{name}_{short}"
        f = _rewrap(fmap[short], sym)
        cg = ca.CodeGenerator(f"{sym}.c", opts)
        cg.add(f)
        sources[f"{sym}.c"] = cg.dump()
        sig = _signature(f)
        sigs[short] = sig
        ins = ", ".join(f"{n} [{r}x{c}]" for n, (r, c) in sig["inputs"]) or "none"
        outs = ", ".join(f"{n} [{r}x{c}]" for n, (r, c) in sig["outputs"])
        desc = descriptions.get(short, short)
        decls.append(f"/* {sym}: {desc}\n *   inputs:  {ins}\n *   outputs: {outs}\n */\n"
                     + _prototypes(sym))
    guard = f"{name.upper()}_H"
    header = f"""/* {name}.h -- {title or 'generated by contirobot_casadi'}
 *
 * Generated by contirobot_casadi with CasADi {ca.__version__}; do not edit.
 *
 * Every function follows CasADi's C calling convention:
 *   - query the work sizes once with <f>_work(&n_arg, &n_res, &n_iw, &n_w);
 *   - pass arg[i] = pointer to input i, res[j] = pointer to output j
 *     (dense, column-major; a NULL output is skipped), iw and w = work arrays
 *     of those sizes, mem = 0;
 *   - the return value is 0 on success.
 * <f>_name_in(i) gives the name of input i (q, qd, tau, f_ext, p, ...), so
 * the order is discoverable at run time.  The functions are reentrant given
 * separate work arrays.
 */
#ifndef {guard}
#define {guard}

#ifdef __cplusplus
extern "C" {{
#endif

#ifndef casadi_real
#define casadi_real double
#endif
#ifndef casadi_int
#define casadi_int long long int
#endif

{chr(10).join(decls)}
#ifdef __cplusplus
}} /* extern "C" */
#endif

#endif /* {guard} */
"""
    return GeneratedCode(name=name, sources=sources, header=header, signatures=sigs,
                         digest=code_digest(header, sources, ca.__version__))


def code_digest(header: str, sources: Mapping[str, str], prefix: str = "") -> str:
    """SHA-256 of ``prefix``, the header and every source (by file name): a library's identity."""
    h = hashlib.sha256()
    h.update(prefix.encode())
    h.update(header.encode())
    for fname in sorted(sources):
        h.update(fname.encode())
        h.update(sources[fname].encode())
    return h.hexdigest()


@functools.lru_cache(maxsize=None)
def package_source_digest() -> str:
    """SHA-256 of this package's own sources: every ``.py`` and ``runtime/*.c``/``*.h``.

    Every expression and every line of generated C is a function of this code (the
    model, loop, integrators, drivers, embedded); in a key (the model's
    :attr:`~contirobot_casadi.model.Model.fingerprint`, the compiled loop's index), an
    edited or upgraded package misses and builds again.  Here, beside the build cache,
    because both the model and the compiled loop read it and codegen imports neither.
    Computed once per process (a few milliseconds).
    """
    root = Path(__file__).resolve().parent
    files = [*root.rglob("*.py"), *(root / "runtime").glob("*.c"),
             *(root / "runtime").glob("*.h")]
    h = hashlib.sha256()
    for f in sorted(f for f in files if f.is_file()):
        data = f.read_bytes()
        h.update(f"{f.relative_to(root).as_posix()}\0{len(data)}\0".encode())
        h.update(data)
    return h.hexdigest()


def generate_model(model, name: str = "contirobot") -> GeneratedCode:  # noqa: ANN001 - Model
    """Generate the C library of every function of a :class:`~contirobot_casadi.model.Model`."""
    title = (f"PCC continuum robot model, {model.n_sections} section(s), disks "
             f"{list(model.robot.disks)}, {model.n_quad} quadrature points per section; "
             f"q is {model.nq}x1, X is {model.nx}x1, p is {model.np}x1")
    return generate(model.functions, name, title)


# --------------------------------------------------------------------------- build
class CompilerNotFound(RuntimeError):
    """No C compiler on this machine (set CC or install gcc/clang)."""


def find_compiler() -> str:
    """The C compiler to use: ``$CC``, else ``cc``, ``gcc`` or ``clang`` on PATH."""
    env = os.environ.get("CC")
    candidates = [env] if env else ["cc", "gcc", "clang"]
    for c in candidates:
        path = shutil.which(c) if c else None
        if path:
            return path
    raise CompilerNotFound(
        "no C compiler found (looked for " + (f"CC={env!r}" if env else "cc, gcc, clang")
        + "); install gcc or clang, or set CC")


@functools.lru_cache(maxsize=None)
def _compiler_id(cc: str) -> str:
    try:
        out = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30)
        return (out.stdout.splitlines() or [cc])[0]
    except (OSError, subprocess.SubprocessError):
        return cc


def toolchain(cflags: Sequence[str] | None = None) -> tuple[str, tuple[str, ...], str]:
    """``(compiler, flags, compiler identity)`` that :func:`build` uses with ``cflags``.

    The identity (the first line of ``cc --version``) and the flags are what a build's key
    holds besides the sources: a caller that indexes builds keys them the same way.

    Raises
    ------
    CompilerNotFound
        If no C compiler is available.
    """
    cc = find_compiler()
    return cc, default_cflags(cc) if cflags is None else tuple(cflags), _compiler_id(cc)


class BuildFolderError(RuntimeError):
    """A build folder that cannot be used: not writable without a valid build, or unsafe."""


@dataclass(frozen=True)
class BuildResult:
    """Where a built library is and what building it cost.

    Attributes
    ----------
    out_dir, library, header : Path
        The build folder, ``lib/lib<name>.so`` and ``include/<name>.h``.
    cached : bool
        True if an up-to-date build was found and nothing was compiled.
    seconds : float
        Wall time of :func:`build` [s].
    key : str
        The cache key (sources, compiler, flags).
    sha256 : str
        SHA-256 of the library that was built (as in ``manifest.json``).
    """

    out_dir: Path
    library: Path
    header: Path
    cached: bool
    seconds: float
    key: str
    sha256: str = ""

    @property
    def versioned_library(self) -> Path:
        """``lib/lib<name>-<sha16>.so``: the library under a name fixed by its content."""
        return versioned_name(self.library, self.sha256)


def versioned_name(library: Path, sha256: str) -> Path:
    """``lib<name>.so`` -> ``lib<name>-<first 16 hex digits of sha256>.so``, same folder."""
    return library.with_name(f"{library.stem}-{sha256[:16]}{library.suffix}")


#: Build folders in the cache: ``<library name>-<16 hex digits of the key>``.
_BUILD_DIR_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*-[0-9a-f]{16}")


def cache_dir(override: str | os.PathLike | None = None) -> Path:
    """The compile cache folder (it need not exist yet).

    The first that is set: ``override`` (a ``--cache DIR`` option),
    ``$CONTIROBOT_CACHE``, ``$XDG_CACHE_HOME/contirobot_casadi`` (an absolute
    ``XDG_CACHE_HOME`` only, as the XDG specification says), else
    ``~/.cache/contirobot_casadi``.  ``~`` is expanded in the first two.
    """
    if override is not None and str(override) != "":
        return Path(override).expanduser()
    env = os.environ.get("CONTIROBOT_CACHE")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg and os.path.isabs(xdg):
        return Path(xdg) / "contirobot_casadi"
    return Path.home() / ".cache" / "contirobot_casadi"


def default_cache_dir() -> Path:
    """:func:`cache_dir` without an override (kept for existing callers)."""
    return cache_dir()


def _cache_builds(directory: Path) -> list[Path]:
    """The build folders in a cache folder: named like builds and holding a manifest or lock.

    Anything else there (the cache may be pointed at a folder that holds
    other files) is never counted nor removed.
    """
    try:
        entries = list(os.scandir(directory))
    except FileNotFoundError:
        return []
    return sorted(Path(e.path) for e in entries
                  if e.is_dir(follow_symlinks=False) and _BUILD_DIR_RE.fullmatch(e.name)
                  and (os.path.lexists(os.path.join(e.path, "manifest.json"))
                       or os.path.lexists(os.path.join(e.path, ".lock"))))


def _tree_bytes(folder: Path, seen: set | None = None) -> int:
    """Bytes of the regular files under ``folder``, each inode once, no symlink followed."""
    seen = set() if seen is None else seen
    total = 0
    for root, dirs, files in os.walk(folder):
        for f in files:
            try:
                st = os.lstat(os.path.join(root, f))
            except OSError:
                continue
            if stat.S_ISREG(st.st_mode) and (st.st_dev, st.st_ino) not in seen:
                seen.add((st.st_dev, st.st_ino))
                total += st.st_size
    return total


def cache_usage(directory: str | os.PathLike | None = None) -> tuple[int, int]:
    """``(number of builds, bytes)`` in the cache folder (default :func:`cache_dir`).

    Only build folders (``<name>-<16 hex>`` with a manifest or a lock) count;
    a hard-linked file counts once.
    """
    seen: set = set()
    builds = _cache_builds(cache_dir(directory))
    return len(builds), sum(_tree_bytes(b, seen) for b in builds)


def clear_cache(directory: str | os.PathLike | None = None) -> int:
    """Remove every build from the cache folder (default :func:`cache_dir`); bytes freed.

    Only build folders are removed (see :func:`cache_usage`), each while
    holding its lock, so a build in progress in another process is skipped
    rather than broken.  Libraries already loaded by running processes keep
    working (the system keeps a removed file's data while it is mapped).

    Raises
    ------
    BuildFolderError
        If a build folder cannot be removed (a read-only cache).
    """
    freed = 0
    for b in _cache_builds(cache_dir(directory)):
        size = _tree_bytes(b)
        try:
            fd: int | None = _open_lock(b, create=False)
        except (OSError, BuildFolderError):
            fd = None  # no lock, or an unusable one (symlinked): removed with the folder
        try:
            if fd is not None:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    continue  # being built right now
            try:
                shutil.rmtree(b)
            except OSError as exc:
                raise BuildFolderError(f"cannot remove the cached build {b}: {exc.strerror}") \
                    from None
            freed += size
        finally:
            if fd is not None:
                os.close(fd)
    return freed


def _sha256_file(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _create_private(folder: Path, name: str, mode: int = 0o666) -> tuple[int, Path]:
    """A new file in ``folder``, opened for writing, with ``mode`` as the umask allows.

    Unlike ``tempfile.mkstemp`` (always 0600) the umask decides the permissions, as
    for any file the user creates; ``O_EXCL | O_NOFOLLOW`` never reuses a planted file.
    """
    while True:
        tmp = folder / f".{name}.{secrets.token_hex(6)}.tmp"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW
                         | os.O_CLOEXEC, mode)
        except FileExistsError:
            continue
        return fd, tmp


def _atomic_write(path: Path, data: str | bytes, mode: int = 0o666) -> None:
    """Write ``path`` through a temporary file and a rename: never seen half written."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _create_private(path.parent, path.name, mode)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data.encode() if isinstance(data, str) else data)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _link_versioned(lib: Path, sha256: str) -> Path:
    """Make ``lib<name>-<sha16>.so`` (a hard link, else a copy) and drop older ones."""
    target = versioned_name(lib, sha256)
    tmp = lib.parent / f".{target.name}.{secrets.token_hex(6)}.tmp"
    try:
        os.link(lib, tmp)
    except OSError:  # no hard links on this file system
        shutil.copyfile(lib, tmp)
    os.replace(tmp, target)
    # Older builds' versioned files: processes that loaded them keep their mapping.
    for old in lib.parent.glob(f"{lib.stem}-*{lib.suffix}"):
        if old != target and re.fullmatch(rf"{re.escape(lib.stem)}-[0-9a-f]{{16}}",
                                          old.stem):
            with contextlib.suppress(OSError):
                old.unlink()
    return target


def _manifest(out: Path) -> dict:
    try:
        return json.loads((out / "manifest.json").read_text())
    except (OSError, ValueError):
        return {}


def _cache_valid(out: Path, name: str, key: str) -> str | None:
    """The library's SHA-256 if ``out`` holds an intact build of ``key``, else None."""
    info = _manifest(out)
    lib = out / "lib" / f"lib{name}.so"
    try:
        ok = info.get("key") == key and lib.is_file() and _sha256_file(lib) == info.get("sha256")
    except OSError:
        return None
    return info["sha256"] if ok else None


def _open_lock(out: Path, create: bool = True) -> int:
    """The lock file's descriptor, never through a symbolic link (``O_NOFOLLOW``)."""
    flags = os.O_RDWR | os.O_NOFOLLOW | os.O_CLOEXEC | (os.O_CREAT if create else 0)
    try:
        return os.open(out / ".lock", flags, 0o666)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise BuildFolderError(f"{out / '.lock'} is a symbolic link; refusing to follow "
                                   "it (remove it)") from None
        raise


def build(code: GeneratedCode, out_dir: str | os.PathLike | None = None, *,
          cflags: Sequence[str] | None = None, jobs: int | None = None,
          force: bool = False) -> BuildResult:
    """Write ``code`` under ``out_dir`` and compile it to ``lib/lib<name>.so``.

    Parameters
    ----------
    code : GeneratedCode
        From :func:`generate`.
    out_dir : path, optional
        Build folder (default: ``<cache dir>/<name>-<key16>``, :func:`cache_dir`).
    cflags : sequence of str, optional
        Compiler flags for every translation unit (default :func:`default_cflags`).
    jobs : int, optional
        Parallel compiler processes (default: the number of cores).
    force : bool
        Rebuild even if an up-to-date build is there.

    Notes
    -----
    The build is cached by a hash of the sources, the CasADi version, the
    compiler and the flags; a second call is near-instant.  A build folder is
    locked while it is built (``.lock``, opened without following a symbolic
    link), objects are compiled in a private temporary folder and every file
    is moved into place atomically, so concurrent builds of the same library
    do not corrupt each other.  A manifest with the library's SHA-256 detects
    a broken or stale cache, which is rebuilt.  An intact build is found
    without taking the lock, so a read-only cache that holds it works.  The
    files get the permissions the umask allows (``0666 & ~umask``, the
    library ``0777 & ~umask``), as any file the user creates.

    Raises
    ------
    CompilerNotFound
        If no C compiler is available.
    RuntimeError
        If compilation fails (with the compiler's message).
    BuildFolderError
        If the folder holds no valid build and cannot be written, or its lock
        file is a symbolic link.
    """
    t0 = time.perf_counter()
    cc, cflags, cc_id = toolchain(cflags)
    h = hashlib.sha256()
    for part in (code.digest, cc_id, " ".join(cflags)):
        h.update(part.encode())
        h.update(b"\0")
    key = h.hexdigest()
    out = Path(out_dir).expanduser() if out_dir is not None else \
        cache_dir() / f"{code.name}-{key[:16]}"
    lib = out / "lib" / f"lib{code.name}.so"
    header = out / "include" / f"{code.name}.h"
    if not force:  # an intact build needs no lock (and no write access)
        sha = _cache_valid(out, code.name, key)
        if sha is not None:
            return BuildResult(out, lib, header, True, time.perf_counter() - t0, key, sha)

    def not_writable(exc: OSError) -> BuildFolderError:
        return BuildFolderError(
            f"cannot build {code.name} in {out}: {exc.strerror or exc}; it holds no valid "
            "build of this library, so it must be writable (choose another build folder, "
            "or set CONTIROBOT_CACHE to a writable one)")

    try:
        out.mkdir(parents=True, exist_ok=True)
        lock = _open_lock(out)
    except BuildFolderError:
        raise
    except OSError as exc:
        raise not_writable(exc) from None
    try:
        fcntl.flock(lock, fcntl.LOCK_EX)
        sha = None if force else _cache_valid(out, code.name, key)  # built meanwhile?
        if sha is not None:
            return BuildResult(out, lib, header, True, time.perf_counter() - t0, key, sha)
        try:
            for fname, text in code.sources.items():
                _atomic_write(out / "src" / fname, text)
            _atomic_write(header, code.header)
        except OSError as exc:  # before anything is compiled
            if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
                raise not_writable(exc) from None
            raise
        with tempfile.TemporaryDirectory(dir=out, prefix=".build-") as tmp:
            tmpd = Path(tmp)

            def compile_one(fname: str) -> Path:
                obj = tmpd / (fname[:-2] + ".o")
                cmd = [cc, *cflags, "-c", str(out / "src" / fname), "-o", str(obj)]
                r = subprocess.run(cmd, capture_output=True, text=True)
                if r.returncode != 0:
                    raise RuntimeError(f"compiling {fname} failed:\n{' '.join(cmd)}\n{r.stderr}")
                return obj

            workers = jobs or os.cpu_count() or 1
            # Largest sources first, so the longest compile starts at once.
            order = sorted(code.sources, key=lambda f: -len(code.sources[f]))
            with concurrent.futures.ThreadPoolExecutor(max_workers=workers) as pool:
                objs = list(pool.map(compile_one, order))
            tmp_lib = tmpd / lib.name
            cmd = [cc, "-shared", *[str(o) for o in objs], "-o", str(tmp_lib), "-lm"]
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode != 0:
                raise RuntimeError(f"linking {lib.name} failed:\n{' '.join(cmd)}\n{r.stderr}")
            sha = _sha256_file(tmp_lib)
            lib.parent.mkdir(parents=True, exist_ok=True)
            os.replace(tmp_lib, lib)
        _link_versioned(lib, sha)
        manifest = {"key": key, "sha256": sha, "name": code.name,
                    "casadi": ca.__version__, "compiler": cc_id,
                    "cflags": list(cflags), "functions": dict(code.signatures)}
        _atomic_write(out / "manifest.json", json.dumps(manifest, indent=1))
    finally:
        os.close(lock)  # releases the lock
    return BuildResult(out, lib, header, False, time.perf_counter() - t0, key, sha)
