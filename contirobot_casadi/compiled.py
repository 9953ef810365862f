"""The model backed by its compiled C library, with a direct ctypes call path.

CasADi's own ``Function`` call costs 15-40 us from Python whatever the
function, several times the compiled function itself.  :class:`CompiledFunction`
calls the library through ctypes with preallocated buffers instead; the
numpy methods of :class:`CompiledModel` (the same as :class:`Model`'s) use it.

Every object here may be shared between threads: the buffers are per thread,
and ctypes releases the GIL during the C call, so threads run the library in
parallel.  Libraries are loaded by content (:func:`load_build`): a library
rebuilt in the same place is loaded anew, not mistaken for the one loaded
before.
"""

from __future__ import annotations

import atexit
import ctypes
import hashlib
import math
import shutil
import tempfile
import threading
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType
from typing import Mapping

import casadi as ca
import numpy as np

from . import codegen
from .model import Model
from .parameters import RobotParams

_DPTR = ctypes.POINTER(ctypes.c_double)
_INT = ctypes.c_longlong

# ----------------------------------------------------------------- loading
_LOAD_LOCK = threading.Lock()
#: Loaded libraries by SHA-256: (the file loaded, its handle).  Never unloaded
#: (functions of a library may be in use anywhere).
_LOADED: dict[str, tuple[Path, ctypes.CDLL]] = {}
_PRIVATE_DIR: list[Path] = []


def _private_dir() -> Path:
    """A folder of this process for libraries it cannot name in a read-only build folder."""
    if not _PRIVATE_DIR:
        d = Path(tempfile.mkdtemp(prefix="contirobot-libs-"))
        atexit.register(shutil.rmtree, d, True)
        _PRIVATE_DIR.append(d)
    return _PRIVATE_DIR[0]


def _digest(path: Path) -> str | None:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def load_build(build: codegen.BuildResult) -> tuple[Path, ctypes.CDLL]:
    """Load the library ``build`` made, from a file named by its content.

    The system loader returns the library it already has for a path it has
    loaded (or for another name of the same file), so loading
    ``lib/lib<name>.so`` again after a rebuild in the same folder would run
    the old code.  The library is loaded from ``lib/lib<name>-<sha16>.so``
    instead (:func:`codegen.build` makes it; it is made here for an older
    build, or copied into a private temporary folder if the build folder is
    read-only), after checking that its SHA-256 is the one the build recorded.
    Loading the same library again returns the same handle (while its file exists).

    Returns
    -------
    path : Path
        The file loaded (give it to ``casadi.external`` too).
    handle : ctypes.CDLL

    Raises
    ------
    RuntimeError
        If the library on disk is no longer the one the build made (another
        build into the same folder since): build again.
    """
    with _LOAD_LOCK:
        sha = build.sha256 or _digest(build.library)
        if sha is None:
            raise RuntimeError(f"cannot read the library {build.library}")
        if sha in _LOADED and _LOADED[sha][0].is_file():  # (not if its folder was cleared:
            return _LOADED[sha]                          # casadi.external loads the path too)
        path = codegen.versioned_name(build.library, sha)
        if _digest(path) != sha:
            try:
                data = build.library.read_bytes()
            except OSError as exc:
                raise RuntimeError(f"cannot read the library {build.library}: "
                                   f"{exc.strerror}") from None
            if hashlib.sha256(data).hexdigest() != sha:
                raise RuntimeError(
                    f"{build.library} is no longer the library that was built (another build "
                    f"into {build.out_dir} since?): build it again")
            try:
                codegen._atomic_write(path, data, 0o777)
            except OSError:  # a read-only build folder
                path = _private_dir() / path.name
                codegen._atomic_write(path, data, 0o700)
        loaded = (path, ctypes.CDLL(str(path)))
        _LOADED[sha] = loaded
        return loaded


# ----------------------------------------------------------------- calling
class _Workspace:
    """One thread's buffers for one function: inputs, outputs and CasADi's work arrays."""

    __slots__ = ("inbuf", "ins", "outbuf", "views", "spec", "call_args")

    def __init__(self, f: "CompiledFunction") -> None:
        # One contiguous buffer for all inputs and one for all outputs: a single
        # finiteness check and a single copy per call instead of one per argument.
        sizes = f._sizes
        self.inbuf = np.zeros(max(sum(sizes), 1))
        offs = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        self.ins = [self.inbuf[offs[i]:offs[i + 1]] for i in range(len(sizes))]
        out_sizes = [r * c for r, c in f.shapes_out]
        self.outbuf = np.zeros(max(sum(out_sizes), 1))
        out_offs = np.concatenate([[0], np.cumsum(out_sizes)]).astype(int)
        out = [self.outbuf[out_offs[i]:out_offs[i + 1]] for i in range(len(out_sizes))]
        # The outputs as the caller sees them: views of the buffer, column-major.
        self.views = [o.reshape(shape, order="F") for o, shape in zip(out, f.shapes_out)]
        n_arg, n_res, n_iw, n_w = f._work
        arg = (_DPTR * max(n_arg, 1))()
        res = (_DPTR * max(n_res, 1))()
        for i, buf in enumerate(self.ins):
            arg[i] = buf.ctypes.data_as(_DPTR)
        for i, buf in enumerate(out):
            res[i] = buf.ctypes.data_as(_DPTR)
        iw = (_INT * max(n_iw, 1))()
        w = (ctypes.c_double * max(n_w, 1))()
        self.spec = list(zip(self.ins, sizes, f.names_in))
        self.call_args = (arg, res, iw, w, 0)


class CompiledFunction:
    """One generated function called directly through ctypes.

    Buffers are allocated once per thread; a call copies the inputs in, runs
    the C function and returns copies of the outputs.  One instance may be
    called from several threads at once: each thread has its own buffers
    (made at its first call), and the C code keeps no state.

    Parameters
    ----------
    lib : ctypes.CDLL
        The loaded library (:func:`load_build`).
    symbol : str
        Exported name, e.g. ``"contirobot_forward_dynamics"``.
    check_outputs : bool
        Whether a call raises on a non-finite output (see :meth:`__call__`);
        off for a caller that handles them itself (a simulation detecting
        divergence).
    """

    def __init__(self, lib: ctypes.CDLL, symbol: str, *, check_outputs: bool = True) -> None:
        self.symbol = symbol
        try:
            fn = getattr(lib, symbol)
        except AttributeError:
            raise ValueError(f"the library has no function {symbol!r}") from None
        fn.restype = ctypes.c_int
        # No argtypes: the only arguments ever passed are the workspace's own
        # (arg, res, iw, w, 0), which ctypes passes as the pointers and int the
        # C function takes; converting them through argtypes cost ~1.3 us a call
        # (measured: 2.0 vs 0.7 us for the bare call of contirobot_fk).
        fn.argtypes = None
        self._fn = fn
        sizes = [_INT() for _ in range(4)]
        getattr(lib, symbol + "_work")(*[ctypes.byref(s) for s in sizes])
        self._work = tuple(s.value for s in sizes)
        n_in = getattr(lib, symbol + "_n_in")
        n_in.restype = _INT
        n_out = getattr(lib, symbol + "_n_out")
        n_out.restype = _INT
        name_in = getattr(lib, symbol + "_name_in")
        name_in.restype, name_in.argtypes = ctypes.c_char_p, [_INT]
        name_out = getattr(lib, symbol + "_name_out")
        name_out.restype, name_out.argtypes = ctypes.c_char_p, [_INT]
        sp_in = getattr(lib, symbol + "_sparsity_in")
        sp_out = getattr(lib, symbol + "_sparsity_out")
        for sp in (sp_in, sp_out):
            sp.restype, sp.argtypes = ctypes.POINTER(_INT), [_INT]

        def shape(sp_fn, i: int) -> tuple[int, int]:
            s = sp_fn(i)
            return int(s[0]), int(s[1])

        self.names_in = [name_in(i).decode() for i in range(n_in())]
        self.names_out = [name_out(i).decode() for i in range(n_out())]
        self.shapes_in = [shape(sp_in, i) for i in range(len(self.names_in))]
        self.shapes_out = [shape(sp_out, i) for i in range(len(self.names_out))]
        self._sizes = [r * c for r, c in self.shapes_in]
        self._n_in = len(self._sizes)
        self.check_outputs = bool(check_outputs)
        # x @ zeros is 0 for finite x and NaN otherwise: one finiteness test
        # at a third less than np.isfinite(x).all() costs.
        self._zin = np.zeros(max(sum(self._sizes), 1))
        self._zout = np.zeros(max(sum(r * c for r, c in self.shapes_out), 1))
        self._local = threading.local()
        self._local.ws = _Workspace(self)

    def _workspace(self) -> _Workspace:
        """This thread's buffers, made at its first call."""
        try:
            return self._local.ws
        except AttributeError:
            ws = self._local.ws = _Workspace(self)
            return ws

    def _wrong_count(self, n: int) -> ValueError:
        return ValueError(f"{self.symbol} takes {self._n_in} inputs "
                          f"({', '.join(self.names_in)}), got {n}")

    def _not_finite(self, ws: _Workspace) -> ValueError:
        """The error for a non-finite output of finite inputs, naming their magnitudes."""
        bad = next(n for n, v in zip(self.names_out, ws.views) if not np.isfinite(v).all())
        mags = ", ".join(f"{n} {float(np.max(np.abs(v), initial=0.0)):.3g}"
                         for n, v in zip(self.names_in, ws.ins))
        return ValueError(
            f"{self.symbol}: output {bad} is not finite although every input is (largest "
            f"input magnitudes: {mags}): the inputs are too large for the model in "
            "floating point")

    def __call__(self, *args: object) -> list[np.ndarray]:
        """Evaluate; inputs in declaration order, outputs as arrays of their shapes.

        Raises
        ------
        ValueError
            On a wrong number of inputs, a wrong size or a non-finite entry;
            and (with ``check_outputs``) on a non-finite output, which finite
            but huge inputs give (``1e300``: the model overflows): the message
            names the function, the output and the inputs' magnitudes.
        """
        if len(args) != self._n_in:
            raise self._wrong_count(len(args))
        try:
            ws = self._local.ws
        except AttributeError:
            ws = self._workspace()
        for (view, size, name), a in zip(ws.spec, args):
            if type(a) is not np.ndarray:
                a = np.asarray(a, dtype=float)
            if a.size != size:
                raise ValueError(f"{self.symbol}: input {name} must have {size} entries, "
                                 f"got {a.size}")
            view[:] = a if a.ndim == 1 else a.reshape(-1, order="F")
        if math.isnan(ws.inbuf @ self._zin):
            bad = [n for (v, _, n) in ws.spec if not np.isfinite(v).all()]
            raise ValueError(f"{self.symbol}: input {bad[0]} has non-finite entries")
        if self._fn(*ws.call_args) != 0:
            raise RuntimeError(f"{self.symbol} returned an error")
        if self.check_outputs and math.isnan(ws.outbuf @ self._zout):
            raise self._not_finite(ws)
        return [v.copy() for v in ws.views]

    def call_unchecked(self, *args: np.ndarray) -> list[np.ndarray]:
        """The hot-loop path: only the number of inputs is checked, the outputs are not copied.

        The caller guarantees finite float arrays (or scalars) of the right
        sizes.  The returned arrays are views of this thread's buffers,
        overwritten by its next call: copy what you keep.  (Copying an input
        costs ~0.2 us; taking a numpy array's address from Python costs more,
        so inputs are copied.)

        Raises
        ------
        ValueError
            On a wrong number of inputs (the missing ones would silently keep
            the previous call's values).
        """
        if len(args) != self._n_in:
            raise self._wrong_count(len(args))
        try:
            ws = self._local.ws
        except AttributeError:
            ws = self._workspace()
        for view, a in zip(ws.ins, args):
            view[:] = a
        if self._fn(*ws.call_args) != 0:
            raise RuntimeError(f"{self.symbol} returned an error")
        return ws.views

    def _call_valid(self, *args: np.ndarray) -> list[np.ndarray]:
        """For callers that validated the inputs: outputs checked and copied."""
        outs = self.call_unchecked(*args)
        if self.check_outputs and math.isnan(self._local.ws.outbuf @ self._zout):
            raise self._not_finite(self._local.ws)
        return [o.copy() for o in outs]


@dataclass(frozen=True)
class CompiledModel(Model):
    """A :class:`Model` whose numpy methods run the compiled library.

    ``functions`` are ``casadi.external`` functions of the library (usable in
    CasADi expressions and ``map``); the numpy methods call the library
    directly.  Without a compiler it falls back to CasADi's virtual machine
    (``library is None``), with a warning.

    Thread-safe: one instance may be shared by any number of threads (each
    has its own buffers, :class:`CompiledFunction`).  A numpy method raises a
    ``ValueError`` on a non-finite result of finite inputs (inputs too large
    for the model in floating point, e.g. ``qd = 1e300``) rather than
    returning NaN.

    Attributes
    ----------
    build : codegen.BuildResult or None
        Where the library is; ``None`` on the virtual-machine fallback.
    """

    build: codegen.BuildResult | None = None
    _direct: Mapping[str, CompiledFunction] = field(default_factory=dict, repr=False)

    @property
    def library(self) -> Path | None:
        """Path of the shared library (``None`` on the fallback)."""
        return None if self.build is None else self.build.library

    def _call(self, name: str, *args: np.ndarray) -> list[np.ndarray]:
        direct = self._direct.get(name)
        if direct is None:
            outs = super()._call(name, *args)
            if not all(np.isfinite(o).all() for o in outs):
                raise ValueError(f"{name}: a result is not finite although every input is "
                                 "(the inputs are too large for the model in floating point)")
            return outs
        # The methods validated the arguments; copy the outputs out of the buffers.
        return direct._call_valid(*args, self.p)

    def with_robot(self, robot: RobotParams) -> "CompiledModel":
        """The same library evaluated at another robot's parameters (no rebuild).

        Raises
        ------
        ValueError
            If ``robot`` has another structure (sections, disks, backbone counts, tendons),
            which needs a rebuild.
        """
        if not isinstance(robot, RobotParams):
            raise ValueError(f"robot must be a RobotParams, got {robot!r}")
        if robot.disks != self.robot.disks:
            raise ValueError(f"robot structure {list(robot.disks)} (disks per section) differs "
                             f"from the library's {list(self.robot.disks)}: build a new model")
        if robot.backbone_counts != self.robot.backbone_counts \
                or robot.tendons != self.robot.tendons:
            raise ValueError("robot structure (backbone counts or tendons) differs from the "
                             "library's: build a new model")
        return replace(self, robot=robot)

    def default_params(self) -> np.ndarray:
        """The parameter vector the library was built with (``<name>_default_params``)."""
        return self._call_raw("default_params").ravel()

    def _call_raw(self, name: str) -> np.ndarray:
        direct = self._direct.get(name)
        out = direct() if direct is not None else [np.array(self.functions[name]())]
        return np.asarray(out[0])


def load_library(build: codegen.BuildResult, names: list[str], prefix: str
                 ) -> tuple[dict[str, ca.Function], dict[str, CompiledFunction]]:
    """``casadi.external`` and direct callers for ``names`` in a built library.

    Both use the file :func:`load_build` loaded, the library that was built.
    """
    path, lib = load_build(build)
    ext = {n: ca.external(f"{prefix}_{n}", str(path)) for n in names}
    direct = {n: CompiledFunction(lib, f"{prefix}_{n}") for n in names}
    return ext, direct


def compile_model(model: Model, build_dir: str | Path | None = None, *,
                  name: str = "contirobot", **build_options: object) -> CompiledModel:
    """Generate, build (cached) and load the model's C library.

    Parameters
    ----------
    model : Model
        From :func:`~contirobot_casadi.model.build_model`.
    build_dir : path, optional
        Build folder; default a cache folder keyed by the build's hash.
    name : str
        Library name and symbol prefix.
    **build_options
        Passed to :func:`codegen.build` (``cflags``, ``jobs``, ``force``).

    Returns
    -------
    CompiledModel
        With the same methods as ``model``.  Without a C compiler: a model
        running on CasADi's virtual machine, and a ``RuntimeWarning`` saying so.
    """
    if isinstance(model, CompiledModel):
        return model
    try:
        result = codegen.build(codegen.generate_model(model, name), build_dir, **build_options)
    except codegen.CompilerNotFound as exc:
        warnings.warn(f"{exc}; the model runs on CasADi's virtual machine instead "
                      "(slower, same results)", RuntimeWarning, stacklevel=2)
        return CompiledModel(robot=model.robot, n_quad=model.n_quad, functions=model.functions)
    names = sorted(model.functions)
    ext, direct = load_library(result, names, name)
    return CompiledModel(robot=model.robot, n_quad=model.n_quad,
                         functions=MappingProxyType(ext), build=result,
                         _direct=MappingProxyType(direct))
