"""Compile an exported controller and run it from Python (ctypes).

:func:`compile_check` compiles every ``.c`` in the folder with
``-std=c99 -Wall -Wextra -Werror``; :func:`load` builds a shared library of the
exported ``NAME.c`` plus a small timing harness (generated in the cache folder, never
in the export folder) and returns an :class:`ExportedController`, a controller with
the :class:`~vibctl.loop.contracts.Controller` interface that
:func:`vibctl.loop.simulate.simulate` runs like any other.
"""
from __future__ import annotations

import ctypes
import hashlib
import json
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from vibctl.export.c_text import BITE_SOURCES
from vibctl.export.templating import fill
from vibctl.native.build import cache_dir, cflags, have_compiler, publish, verified
from vibctl.plant.params import ParameterError

__all__ = ["CFLAGS", "compile_check", "build_library", "load", "ExportedController", "ExportError"]

STRICT_CFLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror")
"""The strictness flags of every build of an export (a warning is an error)."""
CFLAGS = STRICT_CFLAGS + ("-O1",)
"""Default flags of the check: :data:`STRICT_CFLAGS` and ``cflags("export")``
(:func:`vibctl.native.build.cflags`; ``$VIBCTL_CFLAGS`` replaces the ``-O1``).  ``-O1``: the
generated code is long straight-line arithmetic; ``-O2`` compiles it about six times slower
(nearly two minutes for ``lqr-drive+ekf`` on ``csp-f2-f4``) for the same step time (15.6 vs
14.9 us best case, measured here)."""


class ExportError(ParameterError):
    """An export folder that cannot be compiled or loaded."""


def _cc() -> str:
    return os.environ.get("CC", "gcc")


def _meta(folder: Path) -> dict:
    try:
        return json.loads((folder / "export.json").read_text())
    except (OSError, ValueError):
        raise ExportError(f"{str(folder)!r} is not an export folder (no readable export.json)") from None


def _compile(src: Path, obj: Path, extra=(), opt=None) -> None:
    flags = _flags(opt)
    r = subprocess.run([_cc(), *flags, *extra, "-c", str(src), "-o", str(obj)], capture_output=True, text=True)
    if r.returncode != 0:
        first = next((ln for ln in r.stderr.splitlines() if "error" in ln), r.stderr.strip()[:200])
        raise ExportError(f"{src.name} does not compile with {' '.join(flags)}: {first}")


def _flags(opt) -> tuple[str, ...]:
    """:data:`STRICT_CFLAGS` and ``opt`` (a tuple of optimization flags), by default ``cflags("export")``."""
    return STRICT_CFLAGS + (cflags("export") if opt is None else tuple(opt))


def _object(src: Path, opt=None) -> Path:
    """``src`` compiled with :data:`CFLAGS` (or ``opt``, see :func:`_flags`) and ``-fPIC``, cached by the
    hash of the folder's sources and the flags, with the integrity record of the native libraries (a
    damaged copy, e.g. truncated, is rebuilt: :func:`vibctl.native.build.verified`)."""
    h = hashlib.sha1(" ".join(_flags(opt)).encode())
    for f in sorted(src.parent.glob("*.[ch]")):
        h.update(f.name.encode() + f.read_bytes())
    obj = cache_dir() / f"export_{src.stem}_{h.hexdigest()[:16]}.o"
    if not (obj.exists() and verified(obj)):
        with tempfile.TemporaryDirectory() as tmp:
            o = Path(tmp) / obj.name
            _compile(src, o, ("-fPIC",), opt)
            publish(o, obj)
    return obj


def compile_check(folder) -> list[str]:
    """Compile every ``.c`` in ``folder`` with :data:`CFLAGS` (objects go to the cache folder).

    Returns the compiled file names; raises :class:`ExportError` with the compiler's
    first diagnostic line if one fails (a warning is an error).
    """
    folder = Path(folder)
    if not have_compiler():
        raise ExportError(f"no C compiler ({_cc()}) found")
    files = sorted(folder.glob("*.c"))
    for f in files:
        _object(f)
    return [f.name for f in files]


COUNTERS = ("restarts", "missing_samples", "fallbacks", "switches", "saturated_samples", "rejected", "integrals_held")


def _counter_names(meta) -> tuple[str, ...]:
    return tuple(meta.get("counters", COUNTERS))


def _harness(meta) -> str:
    cn = meta["name"]
    names = _counter_names(meta)
    lines = [f"  out[{i}] = " + ("0" if (n == "rejected" and not meta["estimator"]) else f"s->{n}") + ";"
             for i, n in enumerate(names)]
    call = fill("harness_split.c.in" if meta.get("split_api") else "harness_step.c.in", cn=cn)
    text = fill("harness.c.in", cn=cn, call=call, counters="\n".join(lines)) + "\n"
    if meta.get("split_api"):  # the NMPC: a step's work repeated from a copy of the state (ExportedController.work_reps)
        text += fill("harness_repeat.c.in", cn=cn, nu=meta["nu"]) + "\n"
    return text


def build_library(folder, opt=None) -> Path:
    """Shared library of ``folder``'s controller plus the timing harness (cached by source hash and flags,
    with the integrity record of the native libraries: a damaged copy is rebuilt, never loaded);
    ``opt``: optimization flags instead of :data:`CFLAGS`' ``-O1`` (e.g. ``("-O3", "-march=native")``)."""
    folder = Path(folder)
    meta = _meta(folder)
    cn = meta["name"]
    if not have_compiler():
        raise ExportError(f"no C compiler ({_cc()}) found")
    src, hdr = folder / f"{cn}.c", folder / f"{cn}.h"
    if not (src.exists() and hdr.exists()):
        raise ExportError(f"{str(folder)!r} lacks {cn}.c / {cn}.h")
    harness = _harness(meta)
    obj = _object(src, opt)
    key = hashlib.sha1(obj.name.encode() + harness.encode()).hexdigest()[:16]
    lib = cache_dir() / f"export_{cn}_{key}.so"
    if lib.exists() and verified(lib):
        return lib
    with tempfile.TemporaryDirectory() as tmp:
        hs = Path(tmp) / f"{cn}_harness.c"
        hs.write_text(harness)
        out = Path(tmp) / lib.name
        r = subprocess.run([_cc(), *_flags(opt), "-fPIC", "-shared", f"-I{folder}", "-o", str(out), str(obj), str(hs), "-lm"],
                           capture_output=True, text=True)
        if r.returncode != 0:
            raise ExportError(f"building {cn} failed: {r.stderr.strip().splitlines()[0] if r.stderr else r.returncode}")
        publish(out, lib)
    return lib


_dp = ctypes.POINTER(ctypes.c_double)


class ExportedController:
    """The compiled C controller of an export folder, as a vibctl controller.

    ``__call__(obs)`` hands the schedule ``obs.p`` to ``NAME_set_schedule`` and the
    readings ``obs.y`` (state feedback: ``obs.x``) to ``NAME_step``; use it with
    ``estimator=None`` (an exported ``+ekf`` controller carries its own estimator).  An export with
    the head-bite feedforward (``meta["bite"]``) gets ``obs.t`` by ``NAME_set_clock`` first and each
    strip event of ``obs.events`` once by ``NAME_head_event`` (a ``head_track`` to a stand, the
    bite of the stand before it detected in the run).

    Attributes
    ----------
    name : controller name with ``(C)`` appended.
    meta : the folder's ``export.json``.
    cflags : the compiler flags of the loaded library.
    state_bytes : ``sizeof(NAME_state)``.
    step_ns : list of the C step times (ns, ``clock_gettime`` around ``NAME_step``, or around
        ``NAME_feedback`` + ``NAME_prepare`` of a split export).
    feedback_ns, prepare_ns : a split export's (``meta["split_api"]``) feedback and preparation times (ns).
    statuses : list of the step return codes.
    work_reps : with a split export, repeat each step this many times from a copy of the state
        before it (default 0: not) and record the least time in ``work_ns``: the step's work without
        the machine's interruptions (warm caches).
    """

    speed_loop = True
    measurement_only = True  # an exported +ekf controller reads readings only

    def __init__(self, folder, opt=None):
        folder = Path(folder)
        self.meta = _meta(folder)
        self.folder = folder
        self.cflags = " ".join(_flags(opt))
        cn = self.meta["name"]
        self._lib = ctypes.CDLL(str(build_library(folder, opt)))
        self._lib[f"{cn}_h_size"].restype = ctypes.c_size_t
        self.state_bytes = int(self._lib[f"{cn}_h_size"]())
        self._state = ctypes.create_string_buffer(self.state_bytes)
        self._init = self._lib[f"{cn}_init"]
        self._step = self._lib[f"{cn}_h_step"]
        self._step.restype = ctypes.c_int
        self._counters = self._lib[f"{cn}_h_counters"]
        self.name = self.meta["controller"] + "(C)"
        self._u = np.zeros(self.meta["nu"])
        self._ns = (ctypes.c_double * 3)()
        self.step_ns: list[float] = []
        self.feedback_ns: list[float] = []
        self.prepare_ns: list[float] = []
        self.statuses: list[int] = []
        self.work_reps = 0
        self.work_ns: list[float] = []
        self._sf = self.meta["estimator"] is None

    def reset(self, ctx) -> None:
        m = ctx.model
        if (m.nx, m.nu, m.np_) != (self.meta["nx"], self.meta["nu"], self.meta["np"]) or \
                list(m.input_names) != self.meta["u_names"]:
            raise ParameterError(f"export {self.meta['name']} was made for preset {self.meta['preset']}; "
                                 f"the run's model {m.mill.name} has other signals")
        if abs(ctx.dt - self.meta["dt"]) > 1e-12:
            raise ParameterError(f"dt={ctx.dt!r} s; the export runs at {self.meta['dt']!r} s")
        if self.meta["automation_inputs"] and getattr(ctx, "automation", None) is None:
            raise ParameterError(f"export {self.meta['name']} was made for field conditions (it reads the basic "
                                 "automation's torque); run it with conditions='field'")
        self._ctx = ctx
        self._init(self._state)
        self._events_seen = set()
        self.step_ns, self.statuses, self.feedback_ns, self.prepare_ns = [], [], [], []
        self.work_ns = []

    def step(self, y, p=None) -> np.ndarray:
        """One C step: readings ``y`` (and schedule ``p``) -> command (a new array)."""
        y = np.ascontiguousarray(y, dtype=float)
        if y.shape != (self.meta["ny"],):
            raise ParameterError(f"y has shape {y.shape}; expected ({self.meta['ny']},)")
        pp = None if p is None else np.ascontiguousarray(p, dtype=float)
        if self.work_reps:
            work = self._lib[f"{self.meta['name']}_h_work_ns"]
            work.restype = ctypes.c_double
            self.work_ns.append(float(work(self._state, y.ctypes.data_as(_dp),
                                           None if pp is None else pp.ctypes.data_as(_dp), int(self.work_reps))))
        st = self._step(self._state, y.ctypes.data_as(_dp), None if pp is None else pp.ctypes.data_as(_dp),
                        self._u.ctypes.data_as(_dp), self._ns)
        self.step_ns.append(self._ns[0])
        if self.meta.get("split_api"):
            self.feedback_ns.append(self._ns[1])
            self.prepare_ns.append(self._ns[2])
        self.statuses.append(int(st))
        return self._u.copy()

    def _bite_inputs(self, obs) -> None:
        """The head-bite feedforward's inputs of the sample: the clock, then each strip event not yet
        handed over (a head tracked to a stand, the bite of the stand before it detected in the run)."""
        self._lib[f"{self.meta['name']}_set_clock"](self._state, ctypes.c_double(float(obs.t)))
        names = list(self._ctx.model.mill.stand_names)
        event = self._lib[f"{self.meta['name']}_head_event"]
        for e in obs.events:
            if id(e) in self._events_seen:
                continue
            self._events_seen.add(id(e))
            src = e.get("source")
            if e.get("event") == "head_track" and e.get("stand") in names and src in BITE_SOURCES:
                k, in_run = names.index(e["stand"]), 0
            elif e.get("event") == "bite" and str(e.get("signal", "")).endswith(".load") \
                    and e["signal"][:-5] in names[:-1]:
                k, in_run = names.index(e["signal"][:-5]) + 1, 1
            else:
                continue
            code = BITE_SOURCES.index(src) if src in BITE_SOURCES else 1
            t = float(e["t"]) if src == "load_cell" else float(e["t_est"])
            event(self._state, int(k), int(code), int(in_run), ctypes.c_double(t))

    def __call__(self, obs) -> np.ndarray:
        if self.meta.get("bite"):
            self._bite_inputs(obs)
        if self._sf:
            return self.step(obs.x, obs.p)
        if self.meta["automation_inputs"]:  # + the torque the basic automation applied over the last sample
            return self.step(np.concatenate([obs.y, obs.torque_automation]), obs.p)
        return self.step(obs.y, obs.p)

    def counters(self) -> dict:
        names = _counter_names(self.meta)
        out = (ctypes.c_long * len(names))()
        self._counters(self._state, out)
        return dict(zip(names, map(int, out)))

    def stats(self) -> dict:
        c = self.counters()
        return {"failures": c.get("failures", 0), "fallbacks": c["fallbacks"], "estimator_restarts": c["restarts"],
                "rejected_measurements": c["rejected"], "saturated_samples": c.get("saturated_samples", c.get("clipped", 0)),
                "integrals_held": c.get("integrals_held", 0)}


def load(folder, opt=None) -> ExportedController:
    """The exported controller in ``folder`` compiled and loaded (see :class:`ExportedController`).

    ``opt``: optimization flags instead of :data:`CFLAGS`' ``-O1``, e.g. ``("-O3", "-march=native")``
    for code tuned to this CPU (the warning flags stay).

    Examples
    --------
    >>> import tempfile
    >>> from vibctl.plant.presets import load_preset
    >>> from vibctl.plant.model import build_model
    >>> from vibctl.loop.scenarios import get_scenario
    >>> from vibctl.loop.simulate import simulate
    >>> from vibctl.export import export_controller
    >>> m = build_model(load_preset("csp-f3")); d = tempfile.mkdtemp()
    >>> _ = export_controller(m, "lqr-drive", d, scenario="impact")
    >>> r = simulate(m, get_scenario("impact"), load(d), duration=0.2)   # doctest: +SKIP
    >>> r.status                                                          # doctest: +SKIP
    'ok'
    """
    return ExportedController(folder, opt)
