"""Native code called without Python overhead: CasADi-generated libraries and HPIPM, through ``ctypes``.

:func:`ctypes_library` builds (through :func:`vibctl.native.build.native_library`, the one
builder) the C that CasADi generates for a function, with 64-bit integers and flags
tuned to this CPU; :class:`NativeFunction` calls such a library on preallocated
float64 buffers (a few microseconds per call instead of CasADi's ~15 us Python call
overhead), falling back to the CasADi function itself where no library could be built.
:class:`HpipmQP` binds HPIPM's OCP-structured QP interior-point solver, the library
shipped with CasADi, the same way.  Together with :mod:`vibctl.native.build` this module is
the one place that builds and loads native code.
"""
from __future__ import annotations

import ctypes
import functools
import os
from pathlib import Path

import casadi as ca
import numpy as np

from vibctl.native.build import loaded_library, native_flags, native_library

__all__ = ["ctypes_library", "NativeFunction", "HpipmQP", "HPIPM_MODES"]

_CASADI_DIR = os.path.dirname(ca.__file__)


def ctypes_library(f: ca.Function, prefix: str = "", also: tuple = (), extra_source: str = "") -> Path | None:
    """Shared library of ``f`` for :class:`NativeFunction`: CPU-tuned flags, 64-bit CasADi integers.

    :func:`vibctl.native.build.native_library` with :func:`vibctl.native.build.native_flags` and
    ``casadi_int = long long int`` (the integer type :class:`NativeFunction` passes);
    ``prefix`` goes in front of the cached file's name; ``also`` and ``extra_source``: further
    functions generated into the same source and C appended to it (see
    :func:`~vibctl.native.build.native_library`).  ``None`` where no library can
    be built (no compiler, ``VIBCTL_NO_CODEGEN``, a failed build).
    """
    return native_library(f, native_flags(), codegen_options={"casadi_int": "long long int"}, prefix=prefix,
                          extra_source=extra_source, also=tuple(also))


_c_dbl_p = ctypes.POINTER(ctypes.c_double)


def _ptr(a: np.ndarray, offset: int = 0):
    return ctypes.cast(a.ctypes.data + 8 * offset, _c_dbl_p)


_SHAPES: dict = {}  # per process: id of a CasADi function -> (the function, its inputs' and outputs' sizes)
_ENTRIES: dict = {}  # per process: (library path, function name) -> (library, entry point, incref, work sizes)


def _shape_of(f: ca.Function) -> tuple:
    """The sizes of ``f``'s inputs and outputs, its inputs checked dense (once per function and process)."""
    hit = _SHAPES.get(id(f))
    if hit is not None and hit[0] is f:
        return hit[1]
    for i in range(f.n_in()):
        if not f.sparsity_in(i).is_dense():
            raise ValueError(f"{f.name()}: input {i} must be dense")
    shape = (tuple(f.nnz_in(i) for i in range(f.n_in())), tuple(f.nnz_out(i) for i in range(f.n_out())))
    if len(_SHAPES) >= 512:
        _SHAPES.pop(next(iter(_SHAPES)))
    _SHAPES[id(f)] = (f, shape)
    return shape


def _entry_of(lib: str, name: str) -> tuple:
    """The loaded library ``lib``, the entry point of function ``name`` in it, its ``incref`` and its work
    sizes ``(n_arg, n_res, n_iw, n_w)`` (each at least 1): loaded and asked once per process."""
    key = (lib, name)
    hit = _ENTRIES.get(key)
    if hit is None:
        handle = loaded_library(lib)
        ll = ctypes.c_longlong
        sz = [ll(), ll(), ll(), ll()]
        getattr(handle, f"{name}_work")(*[ctypes.byref(v) for v in sz])
        fn = getattr(handle, name)
        fn.restype = ctypes.c_int
        hit = (handle, fn, getattr(handle, f"{name}_incref"), tuple(max(int(v.value), 1) for v in sz))
        if len(_ENTRIES) >= 512:
            _ENTRIES.pop(next(iter(_ENTRIES)))
        _ENTRIES[key] = hit
    return hit


class NativeFunction:
    """Call a CasADi function with dense vector inputs and outputs through ``ctypes``.

    The inputs are copied into preallocated buffers (``inputs[i][:] = ...`` or
    :meth:`__call__`), the outputs land in preallocated arrays ``outputs``;
    without a native library the CasADi function itself is called.

    Parameters
    ----------
    f : the CasADi function (dense inputs).
    lib : its library from :func:`ctypes_library`, or ``None`` (call ``f`` itself).

    Examples
    --------
    >>> import casadi as ca
    >>> x = ca.SX.sym("x", 2)
    >>> g = NativeFunction(ca.Function("nf_sq", [x], [x * x]), None)
    >>> g([2.0, 3.0]).tolist()
    [4.0, 9.0]
    """

    def __init__(self, f: ca.Function, lib: Path | None):
        self.f = f
        n_in, n_out = _shape_of(f)
        self.inputs = [np.zeros(n) for n in n_in]
        self.outputs = [np.zeros(n) for n in n_out]
        self.native = lib is not None
        if not self.native:
            return
        self._lib, fn, incref, (n_arg, n_res, n_iw, n_w) = _entry_of(str(lib), f.name())
        self._iw = np.zeros(n_iw, dtype=np.int64)
        self._w = np.zeros(n_w)
        self._arg = (_c_dbl_p * n_arg)()
        self._res = (_c_dbl_p * n_res)()
        for i, a in enumerate(self.inputs):
            self._arg[i] = _ptr(a)
        for i, a in enumerate(self.outputs):
            self._res[i] = _ptr(a)
        incref()
        self._fn = fn
        # the arguments as ctypes objects made once (no argtypes: no conversion per call); the pointer
        # tables they point to are fixed, set_input / set_output change their entries
        self._args = (ctypes.c_void_p(ctypes.addressof(self._arg)), ctypes.c_void_p(ctypes.addressof(self._res)),
                      ctypes.c_void_p(self._iw.ctypes.data), ctypes.c_void_p(self._w.ctypes.data), ctypes.c_int(0))
        # the evaluation is the library's entry point bound to its arguments: an instance attribute
        # in front of the method :meth:`run`, one call and no Python frame per evaluation
        self.run = functools.partial(self._fn, *self._args)

    def set_input(self, i: int, buf: np.ndarray) -> None:
        """Make input ``i`` read from ``buf`` (float64, contiguous, right size): no copy per call."""
        self._bind(self.inputs, self._arg if self.native else None, i, buf)

    def set_output(self, i: int, buf: np.ndarray) -> None:
        """Make output ``i`` write into ``buf`` (float64, contiguous, right size) from now on."""
        self._bind(self.outputs, self._res if self.native else None, i, buf)

    @staticmethod
    def _bind(bufs, table, i, buf):
        if buf.size != bufs[i].size or buf.dtype != np.float64 or not buf.flags.c_contiguous:
            raise ValueError("buffer of the wrong size or type")
        bufs[i] = buf
        if table is not None:
            table[i] = _ptr(buf)

    def run(self) -> int:
        """Evaluate with the current input buffers; returns 0 on success.

        With a native library an instance's ``run`` is the library's entry point bound to the
        buffers (set in ``__init__``); this method is the CasADi function's call without one.
        """
        if self.native:  # pragma: no cover - shadowed by the bound entry point
            return self._fn(*self._args)
        try:
            out = self.f.call([ca.DM(a) for a in self.inputs])
        except RuntimeError:
            return 1
        for buf, o in zip(self.outputs, out):
            buf[:] = np.asarray(o).ravel()
        return 0

    def __call__(self, *inputs) -> np.ndarray:
        for buf, v in zip(self.inputs, inputs):
            buf[:] = v
        if self.run() != 0:
            for o in self.outputs:
                o[:] = np.nan
        return self.outputs[0]


def _hpipm_library():
    for name in ("libhpipm.so", "libhpipm.dylib", "hpipm.dll"):
        p = os.path.join(_CASADI_DIR, name)
        if os.path.exists(p):
            try:
                return ctypes.CDLL(p)
            except OSError:  # pragma: no cover
                return None
    return None  # pragma: no cover


HPIPM_MODES = {"speed_abs": 0, "speed": 1, "balance": 2, "robust": 3}


class HpipmQP:
    """HPIPM's OCP-structured QP interior-point solver (the library shipped with CasADi), via ``ctypes``.

    Stage ``k`` has ``nx[k]`` states and ``nu[k]`` controls; the initial state is
    fixed by a box, the controls have boxes (``nbu`` of them, the first ones),
    ``ng[k]`` general constraints.  The QP data are read from one float64 buffer
    whose per-stage layout is given by ``layout`` (offsets of every field, one per stage), so a new QP is one :meth:`load` (``d_ocp_qp_set_all``) and a solve is one
    :meth:`solve` from the initial-state step.

    Parameters
    ----------
    N, nx, nu, nbu, ng : dimensions (``nx`` is the same at every stage).
    data : the QP data buffer; ``layout`` maps field names (``A B b Q S R q r C D lg ug lbu ubu``)
        to their offsets in ``data``, one per stage.
    lg_mask, ug_mask, ubu_mask : 0 where a bound is absent (one-sided rows, slacks).
    mode : HPIPM mode (``speed_abs``, ``speed``, ``balance``, ``robust``).
    iter_max : interior-point iteration limit (0 forces a failure: used in tests).
    tol : stationarity / equality / inequality / complementarity tolerances.
    mu0 : initial barrier parameter (None: the mode's default); a value at the scale of the
        problem's complementarity saves iterations.
    """

    def __init__(self, N: int, nx: int, nu: int, nbu: int, ng: int, data: np.ndarray, layout: dict,
                 lg_mask: np.ndarray, ug_mask: np.ndarray, ubu_mask: np.ndarray, mode: str = "speed",
                 iter_max: int = 30, tol: float = 1e-8, mu0: float | None = None):
        lib = _hpipm_library()
        if lib is None:  # pragma: no cover
            raise RuntimeError("HPIPM library not found next to CasADi")
        self.lib = lib
        for fn in ("d_ocp_qp_dim_strsize", "d_ocp_qp_dim_memsize", "d_ocp_qp_strsize", "d_ocp_qp_memsize",
                   "d_ocp_qp_sol_strsize", "d_ocp_qp_sol_memsize", "d_ocp_qp_ipm_arg_strsize",
                   "d_ocp_qp_ipm_arg_memsize", "d_ocp_qp_ipm_ws_strsize", "d_ocp_qp_ipm_ws_memsize"):
            getattr(lib, fn).restype = ctypes.c_size_t
        self.N, self.nx, self.nu = N, nx, nu
        self._keep = []  # keep every buffer handed to C alive

        def buf(nbytes):
            b = np.zeros(int(nbytes) + 128, dtype=np.uint8)
            self._keep.append(b)
            addr = b.ctypes.data
            return ctypes.c_void_p(addr + (-addr) % 64)  # 64-byte aligned

        def ivec(vals):
            a = np.ascontiguousarray(vals, dtype=np.int32)
            self._keep.append(a)
            return a.ctypes.data_as(ctypes.POINTER(ctypes.c_int))

        self.dim = buf(lib.d_ocp_qp_dim_strsize())
        lib.d_ocp_qp_dim_create(N, self.dim, buf(lib.d_ocp_qp_dim_memsize(N)))
        nxv = [nx] * (N + 1)
        nuv = [nu] * N + [0]
        nbxv = [nx] + [0] * N
        nbuv = [nbu] * N + [0]
        ngv = [ng] * N + [0]
        lib.d_ocp_qp_dim_set_all(ivec(nxv), ivec(nuv), ivec(nbxv), ivec(nbuv), ivec(ngv), ivec([0] * (N + 1)),
                                 self.dim)
        self.qp = buf(lib.d_ocp_qp_strsize())
        lib.d_ocp_qp_create(self.dim, self.qp, buf(lib.d_ocp_qp_memsize(self.dim)))
        self.sol = buf(lib.d_ocp_qp_sol_strsize())
        lib.d_ocp_qp_sol_create(self.dim, self.sol, buf(lib.d_ocp_qp_sol_memsize(self.dim)))
        self.arg = buf(lib.d_ocp_qp_ipm_arg_strsize())
        lib.d_ocp_qp_ipm_arg_create(self.dim, self.arg, buf(lib.d_ocp_qp_ipm_arg_memsize(self.dim)))
        lib.d_ocp_qp_ipm_arg_set_default(HPIPM_MODES[mode], self.arg)
        it = ctypes.c_int(int(iter_max))
        lib.d_ocp_qp_ipm_arg_set_iter_max(ctypes.byref(it), self.arg)
        t = ctypes.c_double(float(tol))
        for fn in ("stat", "eq", "ineq", "comp"):
            getattr(lib, f"d_ocp_qp_ipm_arg_set_tol_{fn}")(ctypes.byref(t), self.arg)
        if mu0 is not None:
            lib.d_ocp_qp_ipm_arg_set_mu0(ctypes.byref(ctypes.c_double(float(mu0))), self.arg)
        self.ws = buf(lib.d_ocp_qp_ipm_ws_strsize())
        lib.d_ocp_qp_ipm_ws_create(self.dim, self.arg, self.ws, buf(lib.d_ocp_qp_ipm_ws_memsize(self.dim, self.arg)))

        # pointer tables into the data buffer (fixed: the buffer is reused every sample)
        self.data = data
        scratch = np.zeros(max(nx, nu, ng, 1) * 4)
        self._keep += [data, scratch]

        def table(field, n):
            tab = (_c_dbl_p * (N + 1))()
            offsets = layout[field]
            for k in range(n):
                tab[k] = _ptr(data, int(offsets[k]))
            for k in range(n, N + 1):
                tab[k] = _ptr(scratch)
            self._keep.append(tab)
            return tab

        self.x0 = np.zeros(nx)
        self._keep.append(self.x0)
        idx_u = np.arange(nbu, dtype=np.int32)
        idx_x = np.arange(nx, dtype=np.int32)
        self._keep += [idx_u, idx_x]
        iptr = ctypes.POINTER(ctypes.c_int)
        idxbu = (iptr * (N + 1))(*([idx_u.ctypes.data_as(iptr)] * (N + 1)))
        idxbx = (iptr * (N + 1))(*([idx_x.ctypes.data_as(iptr)] * (N + 1)))
        lbx = (_c_dbl_p * (N + 1))(*([_ptr(self.x0)] * (N + 1)))
        nulls = (_c_dbl_p * (N + 1))()
        inulls = (iptr * (N + 1))()
        self._keep += [idxbu, idxbx, lbx, nulls, inulls]
        self._set_all_args = (
            table("A", N), table("B", N), table("b", N), table("Q", N + 1), table("S", N), table("R", N),
            table("q", N + 1), table("r", N), idxbx, lbx, lbx, idxbu, table("lbu", N), table("ubu", N),
            table("C", N), table("D", N), table("lg", N), table("ug", N), nulls, nulls, nulls, nulls, inulls,
            None, nulls, nulls, self.qp)
        # solution tables: dw in the layout of w = [x_0, u_0, x_1, ..., x_N]
        self.dw = np.zeros(N * (nx + nu) + nx)
        self._keep.append(self.dw)
        ut = (_c_dbl_p * (N + 1))(*[_ptr(self.dw, k * (nx + nu) + nx) for k in range(N)], _ptr(scratch))
        xt = (_c_dbl_p * (N + 1))(*[_ptr(self.dw, k * (nx + nu)) for k in range(N + 1)])
        sc = (_c_dbl_p * (N + 1))(*([_ptr(scratch)] * (N + 1)))
        big = np.zeros(2 * (nx + nu + ng) + 8)
        bt = (_c_dbl_p * (N + 1))(*([_ptr(big)] * (N + 1)))
        self._keep += [ut, xt, sc, big, bt]
        self._get_all_args = (self.sol, ut, xt, sc, sc, bt, bt, bt, bt, bt, sc, sc)
        self.load()
        # masks are not touched by set_all: set once
        for k in range(N):
            for fn, m in (("lg", lg_mask), ("ug", ug_mask), ("ubu", ubu_mask)):
                mm = np.ascontiguousarray(m, dtype=float)
                self._keep.append(mm)
                if mm.size:
                    getattr(lib, f"d_ocp_qp_set_{fn}_mask")(k, _ptr(mm), self.qp)
        self._status = ctypes.c_int()
        self._iter = ctypes.c_int()
        self._status_ref = ctypes.byref(self._status)
        self._iter_ref = ctypes.byref(self._iter)
        self._x0p = _ptr(self.x0)
        self._u0 = np.zeros(nu)
        self._u0p = _ptr(self._u0)

    def load(self) -> None:
        """Read the QP data from the data buffer (its current values)."""
        self.lib.d_ocp_qp_set_all(*self._set_all_args)

    def solve(self, dx0: np.ndarray) -> int:
        """Solve with the initial-state step ``dx0``; HPIPM status (0: success)."""
        self.x0[:] = dx0
        lib = self.lib
        lib.d_ocp_qp_set_lbx(0, self._x0p, self.qp)
        lib.d_ocp_qp_set_ubx(0, self._x0p, self.qp)
        lib.d_ocp_qp_ipm_solve(self.qp, self.sol, self.arg, self.ws)
        lib.d_ocp_qp_ipm_get_status(self.ws, self._status_ref)
        return self._status.value

    def u0(self) -> np.ndarray:
        """First control step of the last solution."""
        self.lib.d_ocp_qp_sol_get_u(0, self.sol, self._u0p)
        return self._u0

    def step(self) -> np.ndarray:
        """The whole primal step ``dw`` of the last solution (layout of ``w``)."""
        self.lib.d_ocp_qp_sol_get_all(*self._get_all_args)
        return self.dw

    @property
    def iterations(self) -> int:
        self.lib.d_ocp_qp_ipm_get_iter(self.ws, self._iter_ref)
        return self._iter.value
