"""The model backed by its compiled C library, with a direct ctypes call path.

CasADi's own ``Function`` call costs 15-40 us from Python whatever the
function, several times the compiled function itself.  :class:`CompiledFunction`
calls the library through ctypes with preallocated buffers instead; the
numpy methods of :class:`CompiledModel` (the same as :class:`Model`'s) use it.
"""

from __future__ import annotations

import ctypes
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


class CompiledFunction:
    """One generated function called directly through ctypes.

    Buffers are allocated once; a call copies the inputs in, runs the C
    function and returns copies of the outputs, so it is safe to keep the
    results but not to call one instance from several threads at once.

    Parameters
    ----------
    lib : ctypes.CDLL
        The loaded library.
    symbol : str
        Exported name, e.g. ``"contirobot_forward_dynamics"``.
    """

    def __init__(self, lib: ctypes.CDLL, symbol: str) -> None:
        self.symbol = symbol
        try:
            fn = getattr(lib, symbol)
        except AttributeError:
            raise ValueError(f"the library has no function {symbol!r}") from None
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.POINTER(_DPTR), ctypes.POINTER(_DPTR), ctypes.POINTER(_INT),
                       _DPTR, ctypes.c_int]
        self._fn = fn
        sizes = [_INT() for _ in range(4)]
        getattr(lib, symbol + "_work")(*[ctypes.byref(s) for s in sizes])
        n_arg, n_res, n_iw, n_w = (s.value for s in sizes)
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
        # One contiguous buffer for all inputs and one for all outputs: a single
        # finiteness check and a single copy per call instead of one per argument.
        self._sizes = [r * c for r, c in self.shapes_in]
        self._inbuf = np.zeros(max(sum(self._sizes), 1))
        offs = np.concatenate([[0], np.cumsum(self._sizes)]).astype(int)
        self._in = [self._inbuf[offs[i]:offs[i + 1]] for i in range(len(self._sizes))]
        out_sizes = [r * c for r, c in self.shapes_out]
        self._outbuf = np.zeros(max(sum(out_sizes), 1))
        out_offs = np.concatenate([[0], np.cumsum(out_sizes)]).astype(int)
        out = [self._outbuf[out_offs[i]:out_offs[i + 1]] for i in range(len(out_sizes))]
        # The outputs as the caller sees them: views of the buffer, column-major.
        self._views = [o.reshape(shape, order="F") for o, shape in zip(out, self.shapes_out)]
        self._arg = (_DPTR * max(n_arg, 1))()
        self._res = (_DPTR * max(n_res, 1))()
        for i, buf in enumerate(self._in):
            self._arg[i] = buf.ctypes.data_as(_DPTR)
        for i, buf in enumerate(out):
            self._res[i] = buf.ctypes.data_as(_DPTR)
        self._iw = (_INT * max(n_iw, 1))()
        self._w = (ctypes.c_double * max(n_w, 1))()
        self._n_in = len(self._sizes)
        self._spec = list(zip(self._in, self._sizes, self.names_in))
        self._call_args = (self._arg, self._res, self._iw, self._w, 0)

    def __call__(self, *args: object) -> list[np.ndarray]:
        """Evaluate; inputs in declaration order, outputs as arrays of their shapes.

        Raises
        ------
        ValueError
            On a wrong number of inputs, a wrong size or a non-finite entry.
        """
        if len(args) != self._n_in:
            raise ValueError(f"{self.symbol} takes {self._n_in} inputs "
                             f"({', '.join(self.names_in)}), got {len(args)}")
        for (view, size, name), a in zip(self._spec, args):
            if type(a) is not np.ndarray:
                a = np.asarray(a, dtype=float)
            if a.size != size:
                raise ValueError(f"{self.symbol}: input {name} must have {size} entries, "
                                 f"got {a.size}")
            view[:] = a if a.ndim == 1 else a.reshape(-1, order="F")
        if not np.isfinite(self._inbuf).all():
            bad = [n for (v, _, n) in self._spec if not np.isfinite(v).all()]
            raise ValueError(f"{self.symbol}: input {bad[0]} has non-finite entries")
        if self._fn(*self._call_args) != 0:
            raise RuntimeError(f"{self.symbol} returned an error")
        return [v.copy() for v in self._views]

    def call_unchecked(self, *args: np.ndarray) -> list[np.ndarray]:
        """The hot-loop path: no checks, and the outputs are not copied.

        The caller guarantees float arrays (or scalars) of the right sizes.
        The returned arrays are views of internal buffers, overwritten by the
        next call: copy what you keep.  (Copying an input costs ~0.2 us; taking
        a numpy array's address from Python costs more, so inputs are copied.)
        """
        for view, a in zip(self._in, args):
            view[:] = a
        if self._fn(*self._call_args) != 0:
            raise RuntimeError(f"{self.symbol} returned an error")
        return self._views


@dataclass(frozen=True)
class CompiledModel(Model):
    """A :class:`Model` whose numpy methods run the compiled library.

    ``functions`` are ``casadi.external`` functions of the library (usable in
    CasADi expressions and ``map``); the numpy methods call the library
    directly.  Without a compiler it falls back to CasADi's virtual machine
    (``library is None``), with a warning.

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
            return super()._call(name, *args)
        # The methods validated the arguments; copy the outputs out of the buffers.
        return [o.copy() for o in direct.call_unchecked(*args, self.p)]

    def with_robot(self, robot: RobotParams) -> "CompiledModel":
        """The same library evaluated at another robot's parameters (no rebuild).

        Raises
        ------
        ValueError
            If ``robot`` has another structure (sections or disks), which needs a rebuild.
        """
        if not isinstance(robot, RobotParams):
            raise ValueError(f"robot must be a RobotParams, got {robot!r}")
        if robot.disks != self.robot.disks:
            raise ValueError(f"robot structure {list(robot.disks)} (disks per section) differs "
                             f"from the library's {list(self.robot.disks)}: build a new model")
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
    """``casadi.external`` and direct callers for ``names`` in a built library."""
    lib = ctypes.CDLL(str(build.library))
    ext = {n: ca.external(f"{prefix}_{n}", str(build.library)) for n in names}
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
