"""A CasADi sample function run over many samples by one C call: the loop itself compiled.

``f(S, a_1, ..., a_m) -> (S_next, O)`` is one sample of a recurrence (the state ``S``, the
sample's inputs ``a_i``, its outputs ``O``).  :func:`chunk_library` builds one shared library with
the C that CasADi generates for ``f`` (and every function it calls) and, appended to it, a loop
``<name>_chunk(base, stride, n, S_out, O_out)`` that evaluates ``n`` samples, feeding each sample's
``S_next`` to the next and reading input ``i`` of sample ``k`` at ``base[i] + k * stride[i]``
(stride 0: the same vector every sample, e.g. a plant's numbers); the states and outputs land
sample after sample in ``S_out`` and ``O_out``.  The loop stops after the first sample whose
output rows ``stop_rows`` hold a value > 0, or whose first ``n_finite`` state rows are not all
finite (the sample itself is computed and written), and returns the number of samples done
(``-(k + 1)`` where ``f``'s evaluation failed at sample ``k``).

The library is :func:`vibctl.native.build.native_library`'s (one builder, cached on disk by the
hash of its source and flags), built with ``cflags("exact")``: no contraction into fused
multiply-adds and IEEE semantics, so each operation computes what CasADi's virtual machine
computes.  :class:`NativeChunk` calls it through ``ctypes`` on bound numpy arrays (no copy of
an input per call).
"""
from __future__ import annotations

import ctypes
from pathlib import Path

import casadi as ca
import numpy as np

from vibctl.native.build import cflags, loaded_library, native_library

__all__ = ["chunk_source", "chunk_library", "NativeChunk"]


def _forwarders(externals) -> tuple[str, str]:
    """C definitions of the external functions ``f`` calls, forwarding to pointers of this thread (set by the
    chunk's call from its table ``ext``: five pointers per function), and the statements setting them."""
    defs, sets = ["typedef int (*vibctl_eval_t)(const casadi_real**, casadi_real**, casadi_int*, casadi_real*, int);",
                  "typedef int (*vibctl_int_t)(void);", "typedef void (*vibctl_void_t)(void);",
                  "typedef void (*vibctl_mem_t)(int);"], []
    hid = '__attribute__((visibility("hidden")))'
    for j, e in enumerate(externals):
        v = f"vibctl_x{j}"
        defs += [f"static __thread vibctl_eval_t {v}_eval;", f"static __thread vibctl_int_t {v}_checkout;",
                 f"static __thread vibctl_mem_t {v}_release;", f"static __thread vibctl_void_t {v}_incref;",
                 f"static __thread vibctl_void_t {v}_decref;",
                 f"{hid} int {e}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, "
                 f"int mem) {{ return {v}_eval(arg, res, iw, w, mem); }}",
                 f"{hid} int {e}_checkout(void) {{ return {v}_checkout ? {v}_checkout() : 0; }}",
                 f"{hid} void {e}_release(int mem) {{ if ({v}_release) {v}_release(mem); }}",
                 f"{hid} void {e}_incref(void) {{ if ({v}_incref) {v}_incref(); }}",
                 f"{hid} void {e}_decref(void) {{ if ({v}_decref) {v}_decref(); }}"]
        sets += [f"  {v}_eval = (vibctl_eval_t) ext[{5 * j}];", f"  {v}_checkout = (vibctl_int_t) ext[{5 * j + 1}];",
                 f"  {v}_release = (vibctl_mem_t) ext[{5 * j + 2}];", f"  {v}_incref = (vibctl_void_t) ext[{5 * j + 3}];",
                 f"  {v}_decref = (vibctl_void_t) ext[{5 * j + 4}];"]
    return "\n".join(defs), "\n".join(sets)


def chunk_source(f: ca.Function, stop_rows, n_finite: int, externals=()) -> str:
    """The C loop over samples of ``f`` (appended to CasADi's source of ``f``; see the module docstring).

    ``externals``: the names of the external functions (``casadi.external``) ``f`` calls; the library
    defines them as calls through pointers the chunk's caller hands over (:class:`NativeChunk`: the
    functions of the libraries they were loaded from), so it is the same for every library of those
    names and sizes."""
    name = f.name()
    n_in = f.n_in()
    if f.n_out() != 2 or f.nnz_in(0) != f.nnz_out(0):
        raise ValueError(f"{name}: a chunk needs f(S, ...) -> (S_next, O) with S_next the size of S")
    stop = [int(r) for r in stop_rows]
    if any(not 0 <= r < f.nnz_out(1) for r in stop) or not 0 <= int(n_finite) <= f.nnz_out(0):
        raise ValueError(f"{name}: stop rows within 0..{f.nnz_out(1) - 1}, n_finite within 0..{f.nnz_out(0)}")
    ns, no = f.nnz_out(0), f.nnz_out(1)
    stops = " || ".join(f"o[{r}] > 0" for r in stop) or "0"
    defs, sets = _forwarders(externals)
    return f"""
/* vibctl.native.chunk: {name} over n samples in one call */
#include <math.h>
#include <stdlib.h>

{defs}

CASADI_SYMBOL_EXPORT long long {name}_chunk(const casadi_real** base, const long long* stride, long long n,
                                         casadi_real* S, casadi_real* O, void* const* ext) {{
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  const casadi_real** arg;
  casadi_real** res;
  casadi_int* iw;
  casadi_real* w;
  long long k, i, done = n;
{sets}
  (void) ext;
  {name}_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  if (sz_arg < {n_in}) sz_arg = {n_in};
  if (sz_res < 2) sz_res = 2;
  arg = (const casadi_real**) malloc(sizeof(casadi_real*) * (size_t) sz_arg);
  res = (casadi_real**) malloc(sizeof(casadi_real*) * (size_t) sz_res);
  iw = (casadi_int*) malloc(sizeof(casadi_int) * (size_t) (sz_iw + 1));
  w = (casadi_real*) malloc(sizeof(casadi_real) * (size_t) (sz_w + 1));
  if (!arg || !res || !iw || !w) {{
    free((void*) arg); free(res); free(iw); free(w);
    return -1;
  }}
  for (k = 0; k < n; ++k) {{
    const casadi_real* o;
    const casadi_real* s;
    arg[0] = k ? S + (k - 1) * {ns} : base[0];
    for (i = 1; i < {n_in}; ++i) arg[i] = base[i] + k * stride[i];
    res[0] = S + k * {ns};
    res[1] = O + k * {no};
    if ({name}(arg, res, iw, w, 0)) {{
      done = -k - 1;
      break;
    }}
    o = res[1];
    s = res[0];
    if ({stops}) {{
      done = k + 1;
      break;
    }}
    for (i = 0; i < {int(n_finite)}; ++i) {{
      if (!isfinite(s[i])) break;
    }}
    if (i < {int(n_finite)}) {{
      done = k + 1;
      break;
    }}
  }}
  free((void*) arg); free(res); free(iw); free(w);
  return done;
}}
"""


def chunk_library(f: ca.Function, stop_rows, n_finite: int, externals=()) -> Path | None:
    """The shared library of ``f`` with its loop over samples (:func:`chunk_source`), cached on disk.

    Built with :func:`~vibctl.native.build.cflags` ``("exact")`` and 64-bit CasADi integers.  None
    without a compiler, with ``VIBCTL_NO_CODEGEN`` set, or where the build fails.
    """
    for i in range(f.n_in()):
        if not f.sparsity_in(i).is_dense():
            raise ValueError(f"{f.name()}: input {i} must be dense")
    return native_library(f, cflags("exact"), codegen_options={"casadi_int": "long long int"},
                          extra_source=chunk_source(f, stop_rows, n_finite, externals))


_ENTRIES: dict = {}  # per process: (library path, function name) -> the entry points of a chunk's table


def _entries(name: str, path) -> tuple:
    """The five entry points of the external function ``name`` in the library at ``path`` (see
    :func:`chunk_source`; None for the optional ones it lacks), looked up once per process."""
    key = (str(path), name)
    hit = _ENTRIES.get(key)
    if hit is None:
        dll, out = loaded_library(path), []
        for suffix in ("", "_checkout", "_release", "_incref", "_decref"):
            try:
                out.append(ctypes.cast(getattr(dll, name + suffix), ctypes.c_void_p).value)
            except AttributeError:
                if not suffix:
                    raise ValueError(f"{_path_name(dll)} has no function {name}") from None
                out.append(None)
        hit = _ENTRIES[key] = tuple(out)
    return hit


def _path_name(dll) -> str:
    """The file a ``ctypes`` library was loaded from."""
    return str(getattr(dll, "_name", dll))


class NativeChunk:
    """Run a :func:`chunk_library` over up to ``capacity`` samples per call, on bound numpy arrays.

    Parameters
    ----------
    f : the sample function the library was built from.
    lib : its library (:func:`chunk_library`).
    capacity : the most samples one call runs (the size of :attr:`S` and :attr:`O`).
    externals : ``[(name, library path)]``: where the external functions ``f`` calls are (the names given
        to :func:`chunk_library`, in that order).

    Attributes
    ----------
    S, O : ``(capacity, nnz)`` float64 arrays: the states after each sample and the outputs of each
        sample of the last call (row ``k``: sample ``k`` of the call).
    """

    def __init__(self, f: ca.Function, lib: Path, capacity: int, externals=()):
        self.f = f
        self.capacity = int(capacity)
        self.n_in = f.n_in()
        self.nnz = [int(f.nnz_in(i)) for i in range(self.n_in)]
        self.S = np.zeros((self.capacity, f.nnz_out(0)))
        self.O = np.zeros((self.capacity, f.nnz_out(1)))
        fn = getattr(loaded_library(lib), f.name() + "_chunk")
        fn.restype = ctypes.c_longlong
        fn.argtypes = [ctypes.c_void_p] * 2 + [ctypes.c_longlong] + [ctypes.c_void_p] * 3
        self._fn = fn
        # the external functions' entry points, five per function (see chunk_source)
        self._libs = [loaded_library(path) for _, path in externals]  # held: the entry points stay valid
        self._ext = (ctypes.c_void_p * max(5 * len(self._libs), 1))()
        for j, (name, path) in enumerate(externals):
            self._ext[5 * j:5 * j + 5] = _entries(name, path)
        self._base = (ctypes.c_void_p * self.n_in)()
        self._stride = np.zeros(self.n_in, dtype=np.int64)
        self._arrays: list = [None] * self.n_in
        self._rows = np.zeros(self.n_in, dtype=np.int64)  # samples each bound array holds (-1: a fixed vector)
        self._origin = np.zeros(self.n_in, dtype=np.int64)
        self._dummy = np.zeros(1)
        for i in range(self.n_in):
            if self.nnz[i] == 0:
                self.bind(i, self._dummy[:0], per_sample=False)

    def bind(self, i: int, a: np.ndarray, per_sample: bool = True, origin: int = 0) -> None:
        """Input ``i`` read from ``a`` (float64, C-contiguous): a row per sample (``per_sample``,
        ``(samples, nnz)`` or flat; its first row that of sample ``origin``), else one vector for every
        sample.  ``a`` is not copied: later writes into it are what the next call reads."""
        if a.dtype != np.float64 or not a.flags.c_contiguous:
            raise ValueError(f"input {i}: a C-contiguous float64 array is needed")
        nz = self.nnz[i]
        if per_sample and nz:
            if a.size % nz:
                raise ValueError(f"input {i}: {a.size} values are no whole number of rows of {nz}")
            self._rows[i] = a.size // nz
        else:
            if a.size != nz:
                raise ValueError(f"input {i}: {a.size} values, expected {nz}")
            self._rows[i] = -1
        self._arrays[i] = a
        self._origin[i] = int(origin)
        self._stride[i] = nz if (per_sample and nz) else 0
        self._base[i] = a.ctypes.data if a.size else self._dummy.ctypes.data

    def __call__(self, k0: int, n: int) -> int:
        """Samples ``k0 .. k0 + n - 1`` of the bound rows (the state: input 0, a fixed vector); the number
        of samples done (fewer where the loop stopped).  Raises ``RuntimeError`` where the sample's
        evaluation failed and ``ValueError`` where a bound array has too few rows."""
        n = int(n)
        if not 0 < n <= self.capacity:
            raise ValueError(f"n={n}: valid 1..{self.capacity}")
        if any(a is None for a in self._arrays):
            raise ValueError("every input must be bound before a call")
        base = (ctypes.c_void_p * self.n_in)()
        for i in range(self.n_in):
            r = int(self._rows[i])
            if r >= 0:
                k = k0 - int(self._origin[i])
                if k < 0 or k + n > r:
                    raise ValueError(f"input {i}: samples {k0}..{k0 + n - 1} asked, {int(self._origin[i])}.."
                                     f"{int(self._origin[i]) + r - 1} bound")
                base[i] = self._base[i] + 8 * k * int(self._stride[i])
            else:
                base[i] = self._base[i]
        done = int(self._fn(base, self._stride.ctypes.data, n, self.S.ctypes.data, self.O.ctypes.data, self._ext))
        if done < 0:
            raise RuntimeError(f"{self.f.name()}: the evaluation failed at sample {k0 - done - 1}")
        return done
