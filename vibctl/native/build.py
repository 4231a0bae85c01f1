"""Compile CasADi functions to native code with the system C compiler, cached on disk.

:func:`compiled` generates C for a ``casadi.Function``, hashes the source, builds a
shared library once per source (``gcc -O2``) in the cache folder and loads it back
with ``casadi.external``.  A second process (or test) with the same function gets
the library from the cache in milliseconds.  The optimization flags of every native build come
from :func:`cflags` (``$VIBCTL_CFLAGS`` replaces them all).  Without a C compiler the original
(interpreted) function is returned, so nothing breaks, only slower.

The cache folder is ``$VIBCTL_CACHE`` or ``~/.cache/vibctl``.  Every library is
published with a ``.sha256`` record (size and SHA-256); an entry that does not match
its record (truncated, corrupt, or from an interrupted copy) is rebuilt instead of
loaded, and an unwritable default cache folder means the uncompiled functions are used
(a ``VIBCTL_CACHE`` that is empty, a file or not writable is an error naming it).

This module and :mod:`vibctl.native.calls` are the one place that builds and loads native
code: here the C is generated and compiled (:func:`native_library`, with the flags of
:func:`cflags`; :func:`native_flags` for code tuned to this CPU); :mod:`vibctl.native.calls` calls such
libraries, and the HPIPM solver shipped with CasADi, through ``ctypes``.
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shlex
import shutil
import subprocess
import tempfile
from pathlib import Path
import platform

import casadi as ca
import numpy as np

from vibctl.plant.params import ParameterError

__all__ = ["compiled", "native_library", "loaded_library", "native_flags", "cflags", "CFLAGS_ENV", "CFlagsError", "cache_dir",
           "have_compiler", "verified", "publish", "BufferedCall", "build_count", "library_of"]

CFLAGS_ENV = "VIBCTL_CFLAGS"
"""The environment variable whose flags replace the optimization flags of every native build."""

_DEFAULT_FLAGS = {
    "default": ("-O2",),        # simulation steps, the EKF's step (compiled)
    "tuned": ("-O3", "-march=native"),  # code tuned to this CPU: NMPC functions, the field EKF's sample
    "export": ("-O1",),         # the export check's build of an exported controller (see vibctl.export.runtime)
    "dompc": ("-O1",),          # do-mpc's NLP in the benchmark (do-mpc compile_nlp's own command)
}
# the field EKF's sample must compute what CasADi's virtual machine computes, bit for bit, whatever the
# optimization flags (last: they win): no contraction into fused multiply-adds, and no vectorization of
# straight-line code (gcc 12's -O3 -march=native made one of the filter's 390 Jacobian entries differ in
# its last bit from the VM's on 5 of 60 drawn states); loops stay vectorized (elementwise: exact)
_EXACT = ("-ffp-contract=off", "-fno-tree-slp-vectorize")
# flags that change what the build produces (not how well it is optimized), or drop IEEE NaN / Inf
# semantics the generated code tests with isfinite
_REFUSED = ("-o", "-c", "-S", "-E", "-x", "-shared", "-Ofast", "-ffast-math", "-ffinite-math-only")


class CFlagsError(ParameterError):
    """``$VIBCTL_CFLAGS`` is not a set of compiler flags the native builds can use."""


_BUILDS = [0]  # libraries this process compiled (a cache hit is not a build)


def build_count() -> int:
    """How many shared libraries :func:`native_library` compiled in this process (cache hits excluded)."""
    return _BUILDS[0]


def cache_dir() -> Path:
    """The native-code cache folder (created, absolute); raises ``OSError`` if the default one
    cannot be created, and a :class:`~vibctl.plant.params.ParameterError` naming ``VIBCTL_CACHE``
    if that is set but empty, not a folder, or not a writable one."""
    raw = os.environ.get("VIBCTL_CACHE")
    if raw is None:
        d = Path.home() / ".cache" / "vibctl"
        d.mkdir(parents=True, exist_ok=True)
        return d
    from vibctl.plant.params import ParameterError  # deferred: no import cycle through vibctl.plant

    valid = "valid: a writable folder, or unset for ~/.cache/vibctl"
    if not raw.strip():
        raise ParameterError(f"VIBCTL_CACHE is set but empty; {valid}")
    d = Path(raw).expanduser()
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        what = "is not a folder" if d.exists() else \
            f"cannot be created ({e.strerror or e})"
        raise ParameterError(f"VIBCTL_CACHE={raw} {what}; {valid}") from None
    if not os.access(d, os.W_OK | os.X_OK):
        raise ParameterError(f"VIBCTL_CACHE={raw} is not writable; {valid}")
    return d.resolve()


def _writable_cache() -> Path | None:
    try:
        d = cache_dir()
    except OSError:
        return None
    return d if os.access(d, os.W_OK | os.X_OK) else None


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return f"{path.stat().st_size} {h.hexdigest()}"


def verified(lib: Path) -> bool:
    """Whether cached library ``lib`` matches its recorded size and SHA-256."""
    rec = lib.with_name(lib.name + ".sha256")
    try:
        return rec.read_text().strip() == _digest(lib)
    except OSError:
        return False


def _publish(src: Path, lib: Path) -> None:
    """Copy ``src`` into the cache as ``lib`` with its record, each replaced atomically."""
    d = lib.parent
    fd, part = tempfile.mkstemp(dir=d, suffix=".part")
    os.close(fd)
    try:
        shutil.copyfile(src, part)
        os.replace(part, lib)
    finally:
        if os.path.exists(part):
            os.unlink(part)
    fd, part = tempfile.mkstemp(dir=d, suffix=".part")
    with os.fdopen(fd, "w") as fh:
        fh.write(_digest(lib) + "\n")
    os.replace(part, lib.with_name(lib.name + ".sha256"))


def publish(src: Path, lib: Path) -> None:
    """Copy the built file ``src`` into the cache as ``lib`` with its size and SHA-256 record (both
    replaced atomically), so that :func:`verified` finds a damaged copy later (e.g. a truncated one)."""
    _publish(Path(src), Path(lib))


def have_compiler() -> bool:
    return shutil.which(os.environ.get("CC", "gcc")) is not None


def _cpu_signature() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            lines = [ln for ln in fh if ln.startswith(("model name", "flags"))][:2]
        return "".join(lines)
    except OSError:  # pragma: no cover
        return platform.processor()


def _cpu_define(flags: tuple[str, ...]) -> tuple[str, ...]:
    """``flags`` plus, for code tied to this CPU (``-march=native``, ``-mcpu=native``, ``-mtune=native``),
    a define carrying a hash of the CPU's model and flags: it goes into the cache key of :func:`native_library`."""
    if not any(f in ("-march=native", "-mcpu=native", "-mtune=native") for f in flags):
        return flags
    sig = hashlib.sha1(_cpu_signature().encode()).hexdigest()[:8]
    return flags + (f"-DVIBCTL_CPU_{sig}",)


@functools.lru_cache(maxsize=None)
def _env_flags(value: str, cc: str) -> tuple[str, ...]:
    """The flags of ``$VIBCTL_CFLAGS`` = ``value``, checked (once per value and compiler)."""
    def bad(why):
        return CFlagsError(f"{CFLAGS_ENV}={value!r}: {why}")

    try:
        flags = tuple(shlex.split(value))
    except ValueError as e:
        raise bad(f"cannot be split into flags ({e})") from None
    for f in flags:
        if not f.startswith("-") or f == "-":
            raise bad(f"{f!r} is not a compiler flag (flags start with '-')")
        if f in _REFUSED or (f.startswith("-o") and len(f) > 2):  # also -oFILE
            raise bad(f"{f} is not allowed (it changes what is built or drops NaN/Inf semantics); "
                      "set optimization and tuning flags only, e.g. '-O2' or '-O3 -march=native'")
    if shutil.which(cc) is not None:  # the compiler must take them (a build that fails would fall back silently)
        with tempfile.TemporaryDirectory() as tmp:
            src = Path(tmp) / "probe.c"
            src.write_text("double vibctl_probe(double x) { return 2.0 * x + 1.0; }\n")
            r = subprocess.run([cc, *flags, "-fPIC", "-c", str(src), "-o", str(Path(tmp) / "probe.o")],
                               capture_output=True, text=True)
        if r.returncode != 0:
            lines = r.stderr.strip().splitlines()
            first = next((ln for ln in lines if "error" in ln), lines[0] if lines else f"exit {r.returncode}")
            raise bad(f"{cc} rejects it: {first.strip()}")
    return flags


def cflags(kind: str = "default") -> tuple[str, ...]:
    """The optimization and tuning flags of a native build of CasADi functions, one source for all.

    ``kind`` names the build:

    ``"default"``
        ``-O2``: :func:`compiled` and :func:`native_library` unless told otherwise (the
        simulation's plant step, the EKF's step).
    ``"tuned"``
        ``-O3 -march=native`` (:func:`native_flags`): code tuned to this CPU (the NMPC's functions,
        the export check's ``cpu_tuned`` timing).
    ``"exact"``
        ``"tuned"`` followed by ``-ffp-contract=off -fno-tree-slp-vectorize``: the field EKF's one-call
        sample and the compiled loop's chunk, which must compute what CasADi's virtual machine
        computes, bit for bit (no fused multiply-adds, no vectorized straight-line code).
    ``"export"``
        ``-O1``: the export check's build of an exported controller (:mod:`vibctl.export.runtime`
        adds its ``-std=c99 -Wall -Wextra -Werror``).
    ``"dompc"``
        ``-O1``: do-mpc's NLP in the benchmark (the command of do-mpc's ``compile_nlp``).

    The environment variable ``VIBCTL_CFLAGS`` (e.g. ``"-O2"`` or ``"-O3 -march=native
    -ffp-contract=fast"``), when set and not blank, replaces these flags for every kind; the
    export's strictness flags and the ``"exact"`` build's ``-ffp-contract=off`` stay (the latter
    last, so it wins).  The flags are part of every build's cache key, so a different set never
    reuses a library built with another; with ``-march=native`` (``-mcpu``, ``-mtune``) a define
    naming this CPU joins them, as for ``"tuned"``.  A value that is not a list of flags, names a
    flag that changes what is built (``-o``, ``-c``, ``-shared``, ...) or drops NaN / Inf semantics
    (``-Ofast``, ``-ffast-math``, ``-ffinite-math-only``), or that the compiler (``$CC``, default
    ``gcc``) rejects raises :class:`CFlagsError`, one line naming ``VIBCTL_CFLAGS``.

    Examples
    --------
    >>> cflags("exact")[-2:]
    ('-ffp-contract=off', '-fno-tree-slp-vectorize')
    """
    if kind not in _DEFAULT_FLAGS and kind != "exact":
        raise ValueError(f"kind={kind!r}; valid: {', '.join([*_DEFAULT_FLAGS, 'exact'])}")
    value = os.environ.get(CFLAGS_ENV, "")
    if value.strip():
        base = _cpu_define(_env_flags(value, os.environ.get("CC", "gcc")))
    else:
        base = _cpu_define(_DEFAULT_FLAGS["tuned" if kind == "exact" else kind])
    return base + _EXACT if kind == "exact" else base


def native_flags() -> tuple[str, ...]:
    """Compiler flags for code tuned to this CPU: ``cflags("tuned")`` (``-O3 -march=native``, or
    ``$VIBCTL_CFLAGS``).

    ``-march=native`` code is tied to the CPU it was built on: a define carrying a
    hash of the CPU's model and flags goes into the cache key of :func:`native_library`.
    """
    return cflags("tuned")


def native_library(f: ca.Function, flags: tuple[str, ...] | None = None, codegen_options: dict | None = None,
                   prefix: str = "", extra_source: str = "", also: tuple = ()) -> Path | None:
    """Shared library of the C code CasADi generates for ``f``, built once with gcc and cached.

    ``flags``: the optimization flags, default ``cflags("default")`` (``-O2`` or ``$VIBCTL_CFLAGS``).
    ``extra_source``: C appended to CasADi's source (functions of the library's own that call ``f``,
    e.g. :mod:`vibctl.native.chunk`'s loop over samples); it is part of the source hashed.
    ``also``: further CasADi functions generated into the same source (each exported under its
    name), for an ``extra_source`` that calls them.
    The cache key is the hash of the generated source, the flags and the CasADi
    version; a library is published atomically (no half-written file in the cache).
    If ``flags`` contain ``-march=native`` and the build fails, it is retried
    without.  Returns ``None`` without a compiler, with ``VIBCTL_NO_CODEGEN`` set,
    or if the build fails.
    """
    if not have_compiler() or os.environ.get("VIBCTL_NO_CODEGEN"):
        return None
    if flags is None:
        flags = cflags("default")
    try:
        cg = ca.CodeGenerator(f.name() + ".c", {"with_header": False, **(codegen_options or {})})
        cg.add(f)
        for g in also:
            cg.add(g)
        src = cg.dump() + extra_source
    except Exception:  # noqa: BLE001 - a function CasADi cannot generate stays interpreted
        return None
    key = hashlib.sha1((src + " ".join(flags) + ca.__version__).encode()).hexdigest()[:16]
    cache = _writable_cache()
    if cache is None:  # unwritable cache: the caller keeps the uncompiled function
        return None
    lib = cache / f"{prefix}{f.name()}_{key}.so"
    if lib.exists() and verified(lib):
        return lib
    cc = os.environ.get("CC", "gcc")
    with tempfile.TemporaryDirectory() as tmp:
        c_file = Path(tmp) / f"{f.name()}.c"
        c_file.write_text(src)
        tmp_lib = Path(tmp) / lib.name

        def build(fl):
            return subprocess.run([cc, *fl, "-shared", "-fPIC", "-o", str(tmp_lib), str(c_file), "-lm"],
                                  capture_output=True, text=True).returncode == 0

        ok = build(flags) or ("-march=native" in flags and build(tuple(x for x in flags if x != "-march=native")))
        if not ok:
            return None
        _BUILDS[0] += 1
        try:
            _publish(tmp_lib, lib)
        except OSError:  # e.g. the cache filled up or became read-only meanwhile
            return None
    return lib


_LOADED: dict = {}  # per process: library path -> its ctypes handle


def loaded_library(path) -> ctypes.CDLL:
    """The ``ctypes`` handle of the shared library at ``path``, loaded once per process (dlopen would
    share the library anyway; this spares the handle and its symbol lookups)."""
    key = str(path)
    dll = _LOADED.get(key)
    if dll is None:
        dll = _LOADED[key] = ctypes.CDLL(key)
    return dll


def compiled(f: ca.Function, flags: tuple[str, ...] | None = None) -> ca.Function:
    """Native-code version of ``f`` with the same name, inputs and outputs (``flags``: see :func:`native_library`).

    Falls back to ``f`` itself (interpreted) where no library can be built.

    Examples
    --------
    >>> import casadi as ca
    >>> x = ca.SX.sym("x")
    >>> g = compiled(ca.Function("sq", [x], [x ** 2], ["x"], ["y"]))
    >>> float(g(3.0))
    9.0
    """
    lib = native_library(f, flags)
    if lib is None:
        return f
    g = ca.external(f.name(), str(lib))
    if len(_LIBRARY_OF) >= 256:
        _LIBRARY_OF.pop(next(iter(_LIBRARY_OF)))
    _LIBRARY_OF[id(g)] = (g, lib)
    return g


_LIBRARY_OF: dict = {}  # per process: id of a function compiled() returned -> (function, its library)


def library_of(f: ca.Function) -> Path | None:
    """The library :func:`compiled` loaded ``f`` from (None: ``f`` is not such a function, or is an older one)."""
    hit = _LIBRARY_OF.get(id(f))
    return hit[1] if hit is not None and hit[0] is f else None


class BufferedCall:
    """Call a (compiled) CasADi function on preallocated numpy vectors, without conversions.

    ``casadi.Function.__call__`` converts every numpy argument to a ``DM`` and the
    result back (about 45 us per call for the 23-state plant step);
    :meth:`casadi.Function.buffer` evaluates on bound memory instead (about 4 us).

    Parameters
    ----------
    f : casadi.Function with dense inputs and outputs.

    Attributes
    ----------
    args, res : lists of float64 numpy vectors bound to the inputs / outputs (a
        matrix flattened column-major, ``a.ravel(order="F")``); write into
        ``args[i][:]``, call, read ``res[j]`` (copy it if you keep it).
    """

    def __init__(self, f: ca.Function):
        self.f = f
        self.args = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self.res = [np.zeros(f.nnz_out(j)) for j in range(f.n_out())]
        self._buf, self._eval = f.buffer()
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, memoryview(a))
        for j, r in enumerate(self.res):
            self._buf.set_res(j, memoryview(r))

    def __call__(self) -> None:
        self._eval()
