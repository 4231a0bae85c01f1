"""Compile CasADi functions to native code with the system C compiler, cached on disk.

:func:`compiled` generates C for a ``casadi.Function``, hashes the source, builds a
shared library once per source (``gcc -O2``) in the cache folder and loads it back
with ``casadi.external``.  A second process (or test) with the same function gets
the library from the cache in milliseconds.  Without a C compiler the original
(interpreted) function is returned, so nothing breaks, only slower.

The cache folder is ``$VIBCTL_CACHE`` or ``~/.cache/vibctl``.  Every library is
published with a ``.sha256`` record (size and SHA-256); an entry that does not match
its record (truncated, corrupt, or from an interrupted copy) is rebuilt instead of
loaded, and an unwritable default cache folder means the uncompiled functions are used
(a ``VIBCTL_CACHE`` that is empty, a file or not writable is an error naming it).

This module and :mod:`vibctl.native.calls` are the one place that builds and loads native
code: here the C is generated and compiled (:func:`native_library`, with
:func:`native_flags` for code tuned to this CPU); :mod:`vibctl.native.calls` calls such
libraries, and the HPIPM solver shipped with CasADi, through ``ctypes``.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
import platform

import casadi as ca
import numpy as np

__all__ = ["compiled", "native_library", "native_flags", "cache_dir", "have_compiler", "verified", "BufferedCall"]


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


def have_compiler() -> bool:
    return shutil.which(os.environ.get("CC", "gcc")) is not None


def _cpu_signature() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            lines = [ln for ln in fh if ln.startswith(("model name", "flags"))][:2]
        return "".join(lines)
    except OSError:  # pragma: no cover
        return platform.processor()


def native_flags() -> tuple[str, ...]:
    """Compiler flags for code tuned to this CPU (``-O3 -march=native``).

    ``-march=native`` code is tied to the CPU it was built on: a define carrying a
    hash of the CPU's model and flags goes into the cache key of :func:`native_library`.
    """
    sig = hashlib.sha1(_cpu_signature().encode()).hexdigest()[:8]
    return ("-O3", "-march=native", f"-DVIBCTL_CPU_{sig}")


def native_library(f: ca.Function, flags: tuple[str, ...] = ("-O2",), codegen_options: dict | None = None,
                   prefix: str = "") -> Path | None:
    """Shared library of the C code CasADi generates for ``f``, built once with gcc and cached.

    The cache key is the hash of the generated source, the flags and the CasADi
    version; a library is published atomically (no half-written file in the cache).
    If ``flags`` contain ``-march=native`` and the build fails, it is retried
    without.  Returns ``None`` without a compiler, with ``VIBCTL_NO_CODEGEN`` set,
    or if the build fails.
    """
    if not have_compiler() or os.environ.get("VIBCTL_NO_CODEGEN"):
        return None
    try:
        cg = ca.CodeGenerator(f.name() + ".c", {"with_header": False, **(codegen_options or {})})
        cg.add(f)
        src = cg.dump()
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
        try:
            _publish(tmp_lib, lib)
        except OSError:  # e.g. the cache filled up or became read-only meanwhile
            return None
    return lib


def compiled(f: ca.Function, flags: tuple[str, ...] = ("-O2",)) -> ca.Function:
    """Native-code version of ``f`` with the same name, inputs and outputs.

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
    return f if lib is None else ca.external(f.name(), str(lib))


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
