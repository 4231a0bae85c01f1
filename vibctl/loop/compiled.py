"""The closed loop compiled: one CasADi function per sample, ``mapaccum`` over chunks, Python between them.

One sample ``k`` of a chunk, every box compiled (the chunk's C library, or CasADi's virtual machine); a chunk
is up to :data:`CHUNK` such samples in one call, and Python decides only between chunks::

    S_k  loop state: plant x_k, command that acted, encoders, delay line, held faults,
      |  automation, filter's and controller's states
      v
    +-----------+  readings of x_k (the run's seeded noise, encoder counts), the delay line,
    | loop_pre  |  the sensor faults
    +-----------+
      | y_k
      v
    +-----------+  the estimator's native sample                 restart -----------> stop
    |  filter   |
    +-----------+
      | x^_k, d_k
      v
    +-----------+  the controller's program on p_k (field: the     event ------------> decide
    | loop_post |  schedule detected ahead), the injection, the    command not finite -> stop
    |           |  actuators' range, the basic automation, the
    +-----------+  actuation's delay
      | u_k (field: the command and the automation's torque of sample k - 1)
      v
    +-----------+  the plant's native RK4 substeps on p_plant_k    x not finite -----> end
    |plant step |
    +-----------+
      v
    S_(k+1), and the sample's outputs: y_k, x^_k, the command and its flags; under field conditions the
    automation's torque, the plant input and the load cells' forces at x_k (for the detection)

Between chunks Python cuts the chunk after the first sample marked so: ``decide`` the gain scheduling's
decision in Python, the sample run again with it; ``stop`` the case on the per-sample loop
(:class:`CompiledLoopStop`), as is a strip tearing in the kept samples.  Under field conditions Python
runs the event detection over the chunk's readings and forces and cuts the chunk at the first sample
whose detected schedule is not the one run; a chunk ends where the detection is known to act and where
an actuator fault starts or stops.

A controller whose sample needs Python (:func:`split_reason`) runs on the split loop instead
(:mod:`vibctl.loop.split`, ``solver["loop_chunk"]`` :data:`SPLIT`: the same sample cut where the command
enters, the controller called from Python every sample, the records the per-sample loop's bit for bit).
The parts both loops build their sample from are in :mod:`vibctl.loop.sample_parts`.

In this module, in reading order: :func:`run_compiled` (the loop over chunks and Python's decisions
between them), ``_loop_function`` (one sample as the four calls drawn above, from
:func:`~vibctl.loop.sample_parts.pre_post`), ``_c_chunk``, ``_native_parts`` and ``_CChunk`` (the C chunk:
the sample's numbers lifted to one input vector, one library per mill structure and design shape),
``_chunk_function`` and ``_VMChunk`` (the VM chunk), :func:`chunk_path` (which of the two runs).

:func:`run_compiled` is the simulator's compiled path (``loop="compiled"``, and ``"auto"`` where it
applies): one sample of the loop of :func:`vibctl.loop.simulate.simulate`'s drawing -- sensors
(the run's seeded noise drawn before the run, in the order the per-sample sensors draw it; the
encoders' count quantization; the measurement delay as a line of the last readings), estimator,
controller, the scenario's injection, the actuators' range and the plant's RK4 substeps -- is one
CasADi function

    ``(S_k, noise_k, p_k, t_k, lo_k, hi_k, inj_k, skip_k, flags_k, p_(k-1), t_(k-1), p_plant_k, active_k,
    ff_k) -> (S_(k+1), outputs_k)``

of the loop state ``S`` (plant state, the command that acted, the encoders' angles, the readings'
delay line, the estimator's and the controller's state vectors; ``p_k`` the schedule the estimator
and the controller see, ``p_plant_k`` the plant's, ``active_k`` the sensor faults acting, ``ff_k``
the plant's load feedforward the basic automation replaces), and a chunk of up to :data:`CHUNK`
samples is one call from Python.  The sample is four calls: an SX function before the
filter (readings, delay line, faults), the filter's native sample, an SX function after it
(controller, command, automation, actuation) and the plant's native step.  The heavy parts are the
per-sample loop's own native code: the plant's step of its mill structure
(:func:`vibctl.loop.stepping.structure_function`, the plant's numbers an input: one library per
structure) and the filter's one-call sample.

Two chunks run that sample (:func:`chunk_path`).  The C chunk (the default where a C compiler
exists): the two SX functions with their numbers lifted to an input (:mod:`vibctl.native.lifting`:
the sensors' gains, the controller's gains and matrices, the automation's numbers) compiled with the
sample's wiring and a C loop over the chunk's samples into one library
(:mod:`vibctl.native.chunk`, ``cflags("exact")``: no fused multiply-adds, so each operation is the
virtual machine's), calling the filter's and the plant's libraries through pointers; the loop stops
after the first sample where Python decides.  Every number (the plant's, the filter's design data,
the controller's) is one input vector, so the library is one per mill structure and design shape:
a study over drawn plants compiles it once, and builds the chunk's functions once: a plant of
the same structure (the same step function) reuses them with its own numbers written into the vector.  The VM chunk (``VIBCTL_CHUNK=vm``, no compiler,
``VIBCTL_NO_CODEGEN``, or a sample that cannot be lifted): CasADi's virtual machine runs the
sample's ``mapaccum`` over :data:`CHUNK` samples, nothing new compiled.  The two give the same
records bit for bit; ``solver["loop_chunk"]`` names the one that ran and ``loop_chunk_reason`` why
not C (:func:`compile_seconds`: the wall time of building the chunk functions and libraries).

Under field conditions the sample also holds the basic automation
(:class:`~vibctl.loop.automation.AutomationProgram`) and the actuation's one sample of computation
delay (the command and the automation's torque of sample ``k`` act over ``k + 1``), and the
controller's program reads the readings and the automation's torque (the LQR's drive-limit logic).
The event detection stays Python: a chunk runs on the schedule the detection would give if it saw
nothing new (its ramps running on, :meth:`~vibctl.loop.events.EventDetector.schedule_ahead`) and ends
at the first sample where the detection is known to act before it reads it
(:meth:`~vibctl.loop.conditions.FieldConditions.next_known`: a hot-metal detector switching on the
true strip, a detector's delivery due, a tail's set-up transit ending), so few computed samples are
cut off; after
the chunk the detection itself reads the chunk's readings and load cells (their forces one mapped
output call): the samples on which it sees nothing in bulk
(:meth:`~vibctl.loop.conditions.FieldConditions.detect_quiet`), the others one by one
(:meth:`~vibctl.loop.conditions.FieldConditions.detect`); at the first sample whose detected
schedule differs from the one run the samples before are kept and the chunk starts again there with
the schedule detected.  The records are the per-sample loop's to rounding, and bit for bit where the
controller's program is ``bitwise`` (its Python sample computes the same doubles): the baselines'
sample (no sums) and the LQR designs' (:class:`~vibctl.controllers.lqr_program.LQRSampleProgram`: the
per-sample controller calls the same CasADi function, so the gain law is summed in one order on both
loops).  A program without ``bitwise`` may round otherwise than its Python sample; on readings whose
encoder counts are quantized such a difference crosses a count once in a while and the two records
part, so ``loop="auto"`` keeps its field runs on the per-sample loop (:data:`FIELD_COUNTS_REASON`;
``encoder_counts=0`` leaves no count to cross).

The controller and the estimator offer their sample through ``compiled_sample`` (the optional
part of the interfaces, :mod:`vibctl.loop.contracts`): a program object with the CasADi
``function``, its ``state()`` vector and what Python decides.  A chunk ends at the first sample
where Python decides: a new strip configuration of the gain scheduling (``event`` of the
controller's program: its ``decide`` runs in Python, the samples before are kept and the sample
is run again with ``skip``), or what this path does not follow (an estimator restart, a
controller failure): the run then raises :class:`CompiledLoopStop` naming the sample, and the
simulator runs the case on the per-sample loop (never a record that mixes the two).

The sensor faults act on the delivered readings inside the chunk
(:meth:`~vibctl.loop.faults.FaultInjector.apply_compiled`, a ``stuck`` reading's held value a state of
the loop); the actuator faults change the plant between chunks (a chunk ends where a faulted plant
starts or stops).  :func:`unsupported` names why a run cannot take this path (None where it can): a
plant with states the design model lacks, an estimator without a compiled sample (a controller
without one takes the split loop).
"""
from __future__ import annotations

import hashlib
import os
import threading
import time

import casadi as ca
import numpy as np

from vibctl import interrupts
from vibctl.loop.automation import AutomationProgram
from vibctl.loop.sample_parts import (BUILD_TIMES, CHUNK, CHUNK_CACHE, CHUNK_FUNCTIONS, CompiledLoopStop, SampleSpec,
                                      actuator_rows, fault_segments, plant_step, pre_post, sensor_noise, start_state)
from vibctl.loop.split import SPLIT, run_split
from vibctl.native.build import BufferedCall, have_compiler, library_of
from vibctl.native.chunk import NativeChunk, chunk_library
from vibctl.native.lifting import LiftError, lift, lifted_function
from vibctl.plant.params import ParameterError


__all__ = ["CHUNK", "CHUNK_C", "CHUNK_ENV", "LOOPS", "FIELD_COUNTS_REASON", "SPLIT", "CompiledLoopStop", "unsupported",
           "split_reason", "run_compiled", "chunk_path",
           "compile_seconds"]


CHUNK_C = 250  # at most, samples per call of the C chunk (it stops where Python decides)
MAPACCUM_BASE = 4  # the chunk as nested mapaccums of 4 (a flat one of 250 takes ~0.1 s to build)
LOOPS = ("auto", "per_sample", "compiled")


FIELD_COUNTS_REASON = ("field conditions with the encoders' counts quantized and a controller program not bitwise: "
                       "its compiled sample's rounding can cross a count and the records part; the per-sample loop "
                       "(loop='compiled' runs it compiled, encoder_counts=0 takes it by default)")


def compile_seconds() -> float:
    """Wall time spent in this process building the compiled loops' functions and libraries, s."""
    return float(BUILD_TIMES["compile_s"])


def _defined_in(cls, name: str):
    """The class of ``cls``'s method resolution order that defines ``name``."""
    return next((c for c in cls.__mro__ if name in vars(c)), None)


def unsupported(cond, controller, estimator, sensors, faults, conditions: str) -> str | None:
    """Why a run cannot take the compiled path (one phrase), or None where it can.

    Parameters
    ----------
    cond : the run's conditions object.
    controller, estimator : as for ``simulate``.
    sensors : the run's :class:`~vibctl.loop.sensors.Sensors`.
    faults : the run's :class:`~vibctl.loop.faults.FaultInjector`.
    conditions : ``"ideal"`` or ``"field"``.
    """
    reason = faults.compiled_reason()
    if reason is not None:
        return reason
    if cond.plant.state_names != cond.model.state_names:
        return "a plant with states the design model does not have (drive-train options) runs on the per-sample loop"
    if estimator is not None and not callable(getattr(estimator, "compiled_sample", None)):
        return f"estimator {getattr(estimator, 'name', type(estimator).__name__)} offers no compiled sample"
    return None  # a controller without a compiled sample runs on the split loop (split_reason)


def split_reason(controller) -> str | None:
    """Why ``controller``'s sample runs in Python on the split loop (:func:`run_compiled`), or None where it
    offers a compiled sample that is what it does (the chunked loop)."""
    if not callable(getattr(controller, "compiled_sample", None)):
        return f"controller {getattr(controller, 'name', type(controller).__name__)} offers no compiled sample"
    if _defined_in(type(controller), "__call__") is not _defined_in(type(controller), "compiled_sample"):
        # a subclass that changes the Python sample (a probe, a test double) but inherits the compiled
        # one: the compiled sample would not be what the controller does
        return f"controller {type(controller).__name__} overrides its Python sample, not its compiled one"
    return None


def _loop_function(spec: SampleSpec, plant, ctrl_prog, native: bool = False):
    """The loop's one-sample MX function on ``plant`` and the sizes of its state's parts: four calls, the
    sample's SX before the filter (readings, delay line, faults), the filter's native code, the SX after
    it (controller, command, automation, actuation) and the plant's native step.

    With ``native`` (the C chunk) the SX before and after the filter take their numbers as an input
    (:mod:`vibctl.native.lifting`), the filter's sample and the plant's step are their own libraries'
    functions (:func:`_native_parts`), and the function takes one more input, ``c``, all those numbers
    with the filter's design data and the plant's: returns ``(function, sizes, nxz, c, signature,
    externals)``, ``signature`` naming what the function computes but for ``c`` and ``externals`` the
    libraries it calls (:class:`~vibctl.native.lifting.LiftError` where a part cannot be compiled so).
    Without: ``(function, sizes, nxz, None, None, None)``."""
    nu, np_ = plant.nu, plant.np_
    ny, nf = spec.ny, spec.nf
    est_prog = spec.est_prog
    fe = est_prog.function if est_prog is not None else None
    nflags = fe.nnz_in(6) if fe is not None else 0
    nf_ = spec.ns if spec.field else 0
    ns = spec.ns
    pre, post, sizes, nxz = pre_post(spec, plant, ctrl_prog)
    if native:
        calls, c_vals, c_sig, externals = _native_parts(spec, plant, pre, post, fe, est_prog)
        m_c = ca.MX.sym("c", c_vals.size)
        pre, fe_call, post, fs_n, fy_n = (calls[i](m_c) if calls[i] is not None else None for i in range(5))
    else:
        fe_call = fe
    # the sample: the four calls
    S = ca.MX.sym("S", sum(sizes))
    parts, k = [], 0
    for n in sizes:
        parts.append(S[k:k + n])
        k += n
    mx, mu_prev, mangle, maq, mbuf, mheld, ma, mu_next, mT_next, mT_acted, mse, msc = parts
    m_noise, m_p, m_t = ca.MX.sym("noise", ny), ca.MX.sym("p", np_), ca.MX.sym("t")
    m_lo, m_hi, m_inj, m_skip = ca.MX.sym("lo", nu), ca.MX.sym("hi", nu), ca.MX.sym("inj", nu), ca.MX.sym("skip")
    m_flags, m_p_prev, m_t_prev = ca.MX.sym("flags", nflags), ca.MX.sym("p_prev", np_), ca.MX.sym("t_prev")
    m_p_plant, m_active = ca.MX.sym("p_plant", np_), ca.MX.sym("active", nf)
    m_ff_true = ca.MX.sym("ff_true", nf_)
    m_y, m_angle_n, m_aq, m_buf_n, m_held_n = pre(mx, mangle, maq, mbuf, m_noise, m_active, mheld)
    if fe is not None:
        applied = mT_acted if (spec.field and fe.nnz_in(5) == ns) else ca.DM.zeros(fe.nnz_in(5))
        m_se_n, m_xz, m_info = fe_call(mse, m_y, mu_prev, m_p_prev, m_t_prev, applied, m_flags,
                                       ca.DM(est_prog.params))
    else:
        m_se_n, m_xz, m_info = mse, ca.MX(0, 1), ca.MX(0, 1)
    m_up, m_state, m_sc_n, m_tail = post(mx, m_y, m_xz, m_info, mu_next, mT_next, mT_acted, ma, msc, m_p, m_skip, m_lo,
                                         m_hi, m_inj, m_ff_true)
    if native:
        x_n = fs_n(mx, m_up, m_p_plant, m_t)
    else:
        fs, c = plant_step(plant, spec.dt, spec.n_sub)
        x_n = fs(mx, m_up, m_p_plant, m_t) if c is None else fs(mx, m_up, m_p_plant, m_t, ca.DM(c))
    if spec.field:  # the state's order: x, u_prev, angle, aq, buf, held, a, u_next, T_next, T_acted, se, sc
        nu_, na = nu, spec.na
        st = m_state
        S_n = ca.vertcat(x_n, st[:nu_], m_angle_n, m_aq, m_buf_n, m_held_n, st[nu_:nu_ + na], st[nu_ + na:],
                         m_se_n, m_sc_n)
    else:
        S_n = ca.vertcat(x_n, m_state, m_angle_n, m_aq, m_buf_n, m_held_n, m_se_n, m_sc_n)
    m_forces = ca.MX(0, 1)
    if spec.forces is not None:  # the load cells' forces at the sample's start state (spec.plant's outputs)
        fy, c_y, rows_y = spec.forces
        y_all = fy_n(mx, mu_prev, m_p_plant, m_t) if native else fy(mx, mu_prev, m_p_plant, m_t, ca.DM(c_y))
        m_forces = y_all[rows_y]
    outs = ca.vertcat(m_y, m_xz, m_tail, m_forces)
    ins = [S, m_noise, m_p, m_t, m_lo, m_hi, m_inj, m_skip, m_flags, m_p_prev, m_t_prev, m_p_plant, m_active, m_ff_true]
    if native:
        f = ca.Function("loop_sample_c", ins + [m_c], [ca.densify(S_n), ca.densify(outs)])
        sig = hashlib.sha1(repr((c_sig, sizes, nxz, [f.nnz_in(i) for i in range(f.n_in())],
                                 [f.nnz_out(j) for j in range(f.n_out())], spec.field)).encode()).hexdigest()
        return f, sizes, nxz, c_vals, sig, externals
    return ca.Function("loop_sample", ins, [ca.densify(S_n), ca.densify(outs)]), sizes, nxz, None, None, None


def _native_parts(spec: SampleSpec, plant, pre, post, fe, est_prog):
    """The sample's four calls with their numbers as an input, for the C chunk.

    The SX before and after the filter with their numbers as an input (:mod:`vibctl.native.lifting`,
    compiled into the chunk's library), the filter's sample and the plant's step the per-sample loop's own
    libraries (their numbers, the filter's design data and the plant's, inputs already).  Returns
    ``(calls, c, signature, externals)``: ``calls[i](m_c)`` the i-th call (readings, filter, controller,
    plant step) as a function of the MX inputs it had, reading its numbers from the slice of ``m_c``
    (the function's input ``c``) that holds them; ``c`` those numbers; ``signature`` what the calls
    compute but for ``c``; ``externals`` ``[(name, library)]`` of the filter, the step and (with the load
    cells' forces, ``spec.forces``) the plant's outputs, whose numbers then follow the step's in ``c``."""
    lp, lq = lift(pre), lift(post)
    g_pre, g_post = lifted_function(lp), lifted_function(lq)
    externals = []
    sig_fe = None
    c_par = np.zeros(0)
    if fe is not None:
        lib = getattr(est_prog, "library", None)
        if lib is None:
            raise LiftError("the filter's sample has no native library")
        externals.append((fe.name(), lib))
        c_par = np.asarray(est_prog.params, dtype=float)
        sig_fe = (fe.name(), str(lib))
    fs, c_step = plant_step(plant, spec.dt, spec.n_sub)
    lib = library_of(fs)
    if lib is None:
        raise LiftError("the plant's step has no native library")
    externals.append((fs.name(), lib))
    c_step = np.zeros(0) if c_step is None else np.asarray(c_step, dtype=float)
    fy = c_y = None
    if spec.forces is not None:
        fy, c_y = spec.forces[0], spec.forces[1]
        lib = library_of(fy)
        if lib is None:
            raise LiftError("the plant's outputs have no native library")
        externals.append((fy.name(), lib))
    pieces = [lp.constants, c_par, lq.constants, c_step] + ([c_y] if fy is not None else [])
    offs = np.cumsum([0] + [v.size for v in pieces])

    def part(j):
        return lambda m_c: m_c[int(offs[j]):int(offs[j + 1])]

    c_pre, c_p, c_post, c_s = (part(j) for j in range(4))
    with_c = c_step.size > 0
    calls = (lambda m_c: (lambda *a: g_pre(*a, c_pre(m_c))),
             lambda m_c: (lambda *a: fe(*a[:-1], c_p(m_c))),  # the design data an input, not a constant
             lambda m_c: (lambda *a: g_post(*a, c_post(m_c))),
             lambda m_c: (lambda *a: fs(*a, c_s(m_c)) if with_c else fs(*a)),
             (lambda m_c: (lambda *a: fy(*a, part(4)(m_c)))) if fy is not None else None)
    # the libraries' names and sizes are what the chunk's source holds of them (their code is called)
    sizes_ext = [(fn.name(), [fn.nnz_in(i) for i in range(fn.n_in())], [fn.nnz_out(i) for i in range(fn.n_out())],
                  fn.sz_arg(), fn.sz_res(), fn.sz_iw(), fn.sz_w())
                 for fn in ([fe] if fe is not None else []) + [fs] + ([fy] if fy is not None else [])]
    sig = (lp.signature, lq.signature, sig_fe is not None, sizes_ext, tuple(v.size for v in pieces))
    return calls, np.concatenate(pieces), sig, externals


def _chunk_function(f: ca.Function) -> ca.Function:
    """The VM chunk: the ``mapaccum`` over :data:`CHUNK` samples of the loop's sample ``f``.  Its heavy
    parts (the plant's step, the filter's sample) are the per-sample loop's native code, called from
    CasADi's virtual machine; nothing is compiled here."""
    t0 = time.perf_counter()
    g = f.mapaccum("loop_chunk", CHUNK, [0], [0], {"base": MAPACCUM_BASE})
    BUILD_TIMES["compile_s"] += time.perf_counter() - t0
    return g


class _VMChunk:
    """The chunk in CasADi's virtual machine: the ``mapaccum`` of :data:`CHUNK` samples on bound buffers."""

    kind = "vm"
    length = CHUNK

    def __init__(self, f: ca.Function):
        self.call = BufferedCall(f)

    def bind_fixed(self, fixed: dict) -> None:
        """The per-sample inputs, a row per sample of the run and past it (``{input: (samples + CHUNK, nnz)}``;
        those known chunk by chunk written into in place before each call)."""
        self.fixed = fixed

    def run(self, k0: int, n: int, state: np.ndarray):
        """Samples ``k0 .. k0 + n - 1`` from ``state``, the other inputs the rows ``k0 ..`` of those bound
        (:meth:`bind_fixed`): ``(states, outputs, n)``, a column per sample."""
        a = self.call.args
        a[0][:] = state
        for i, R in self.fixed.items():
            a[i][:] = R[k0:k0 + CHUNK].ravel()
        self.call()
        Sx = self.call.res[0].reshape((-1, CHUNK), order="F")[:, :n]
        O = self.call.res[1].reshape((-1, CHUNK), order="F")[:, :n]
        return Sx, O, n


class _CChunk:
    """The chunk compiled to C (:class:`~vibctl.native.chunk.NativeChunk`): up to :data:`CHUNK_C` samples, the
    loop stopping after the first sample where Python decides or the plant's state is not finite; the
    numbers of the plant, the filter and the controller an input."""

    kind = "c"

    def __init__(self, f: ca.Function, lib, c: np.ndarray, externals):
        self.length = CHUNK_C  # read at each run (a setting of the module)
        self.f = f
        self.chunk = NativeChunk(f, lib, CHUNK_C, externals)
        self.use_numbers(c)

    def use_numbers(self, c: np.ndarray) -> None:
        """The numbers of the plant, the filter and the controller (the function's last input) this run reads."""
        self.c = np.ascontiguousarray(c, dtype=float)
        self.chunk.bind(self.f.n_in() - 1, self.c, per_sample=False)

    def bind_fixed(self, fixed: dict) -> None:
        for i, R in fixed.items():
            self.chunk.bind(i, R)
        self.bound = tuple(fixed)

    def release(self) -> None:
        """Let go of the run's arrays (the runner kept for a later run, which binds its own)."""
        for i in getattr(self, "bound", ()):
            self.chunk.bind(i, np.zeros((0, max(self.chunk.nnz[i], 1))))
        self.bound = ()

    def run(self, k0: int, n: int, state: np.ndarray):
        ch = self.chunk
        ch.bind(0, state, per_sample=False)
        done = ch(k0, n)
        return ch.S[:done].T, ch.O[:done].T, done


_C_RUNNERS: dict = {}  # per process: a C chunk (its function, library, externals) -> its runners not in use
_C_RUNNERS_KEPT = 2  # per C chunk: runners kept for the next runs (one per run at a time; ~0.5 MB each)
_C_RUNNERS_LOCK = threading.Lock()  # the runs of a process may run at once (threads): one taker per runner


def _c_runner(f: ca.Function, lib, c: np.ndarray, externals) -> _CChunk:
    """A :class:`_CChunk` of ``f`` reading the numbers ``c``: one an earlier run of this process gave back
    (:func:`_give_back`; setting up a chunk's entry points and buffers takes ~0.2 ms, a tenth of a tail-out's
    Python), else a new one.  A run binds every input of its runner before its first call."""
    key = (id(f), str(lib), tuple((name, str(path)) for name, path in externals), CHUNK_C)  # (its capacity)
    with _C_RUNNERS_LOCK:
        entry = _C_RUNNERS.get(key)
        runner = entry[1].pop() if entry is not None and entry[0] is f and entry[1] else None
    if runner is None:
        runner = _CChunk(f, lib, c, externals)
        runner.pool_key = key
    else:
        runner.use_numbers(c)
    return runner


def _give_back(runners) -> None:
    """The C runners of a finished run, kept for the next runs (:func:`_c_runner`)."""
    with _C_RUNNERS_LOCK:
        for r in runners:
            key = getattr(r, "pool_key", None)
            if key is None:
                continue  # a VM chunk: made per run
            entry = _C_RUNNERS.get(key)
            if entry is None or entry[0] is not r.f:  # (the id of a function dropped since: a new entry)
                if len(_C_RUNNERS) >= CHUNK_CACHE:
                    _C_RUNNERS.pop(next(iter(_C_RUNNERS)))
                entry = _C_RUNNERS[key] = (r.f, [])
            if len(entry[1]) < _C_RUNNERS_KEPT:
                r.release()
                entry[1].append(r)


CHUNK_ENV = "VIBCTL_CHUNK"
"""The environment variable choosing the compiled loop's chunk: ``c`` (default where a C compiler exists) or
``vm`` (CasADi's virtual machine)."""


def chunk_path() -> tuple[str, str | None]:
    """The chunk the compiled loop runs: ``("c", None)``, or ``("vm", why not C)``.

    The C chunk (the whole sample compiled, :mod:`vibctl.native.chunk`) by default where a C compiler
    exists; ``$VIBCTL_CHUNK=vm`` asks for CasADi's virtual machine, as does ``VIBCTL_NO_CODEGEN``.  A
    run falls back to the VM chunk, naming why, where its sample cannot be compiled whole.
    """
    raw = os.environ.get(CHUNK_ENV, "").strip().lower()
    if raw not in ("", "c", "vm"):
        raise ParameterError(f"{CHUNK_ENV}={os.environ[CHUNK_ENV]!r}; valid: c, vm, or unset (c where a compiler "
                             "exists)")
    if raw == "vm":
        return "vm", f"{CHUNK_ENV}=vm"
    if os.environ.get("VIBCTL_NO_CODEGEN"):
        return "vm", "VIBCTL_NO_CODEGEN is set"
    if not have_compiler():
        return "vm", "no C compiler"
    return "c", None


_C_LIBS: dict = {}  # per process: the C chunk's signature -> (sample function, library)


def _c_chunk(spec: SampleSpec, plant, ctrl_prog):
    """The C chunk's entry ``("c", function, sizes, nxz, library, c, externals)`` and None, or ``(None, why
    not)``: its library built once per signature and process (on disk once per source)."""
    try:
        f, sizes, nxz, c, sig, externals = _loop_function(spec, plant, ctrl_prog, native=True)
    except LiftError as e:
        return None, f"the sample cannot be compiled whole ({str(e)[:120]})"
    hit = _C_LIBS.get(sig)
    if hit is None:
        iu = spec.ny + nxz
        lib = chunk_library(f, (iu + plant.nu, iu + plant.nu + 1, iu + plant.nu + 2), plant.nx,
                            [name for name, _ in externals])
        if lib is None:
            return None, "the C chunk's library could not be built"
        if len(_C_LIBS) >= CHUNK_CACHE:
            _C_LIBS.pop(next(iter(_C_LIBS)))
        hit = _C_LIBS[sig] = (f, lib)
    return ("c", hit[0], sizes, nxz, hit[1], c, externals), None


def _with_plant(hit: tuple, c_plant: np.ndarray) -> tuple:
    """A C chunk's entry with another plant's numbers (of the same structure) in its vector ``c``: the
    plant's step (and the outputs giving the load cells' forces) read the last ``c_plant.size`` numbers of
    ``c`` (:func:`_native_parts`)."""
    c = np.array(hit[5], dtype=float)
    c[c.size - c_plant.size:] = c_plant
    return hit[:5] + (c,) + hit[6:]


def run_compiled(cond, controller, estimator, ctx, X: np.ndarray, U_inj, actuator_range, dt: float, n_sub: int,
                 sensors, tear=None, faults=None, plant_for=None, exact_only: bool = False):
    """The sample loop of :func:`vibctl.loop.simulate.simulate` in compiled chunks, into ``X``.

    Parameters as for the simulator's per-sample loop; ``actuator_range`` the plant's
    :class:`~vibctl.loop.envelope.ActuatorRange`, ``sensors`` the run's
    :class:`~vibctl.loop.sensors.Sensors` (its generator is drawn as the per-sample loop would),
    ``tear`` the run's :meth:`vibctl.loop.faults.StripTear.first` (or None: no gap can tear),
    ``faults`` the run's :class:`~vibctl.loop.faults.FaultInjector` (None: the conditions'),
    ``plant_for`` ``overrides -> plant`` (the plant under active actuator faults; None: none),
    ``exact_only`` (``loop="auto"``): refuse a field run whose record may differ from the per-sample
    loop's beyond rounding (:data:`FIELD_COUNTS_REASON`).
    The controller is reset; the estimator (if any) is reset here.  A controller without a compiled sample
    for the run (:func:`split_reason`) runs on the split loop (:data:`SPLIT`, the module docstring).

    Under field conditions a chunk runs on the detected schedule the event detection would give if it
    saw nothing new (:meth:`~vibctl.loop.conditions.FieldConditions.schedule_ahead`); after the chunk the
    detection itself runs on the chunk's readings and load cells, sample by sample, and at the first
    sample where it gives another schedule the chunk is cut there and the loop goes on from that sample
    with the schedule detected.

    Returns
    -------
    ``(xhat_log, step_times, failures, first_error, clipped, figures)`` as the per-sample loop, with
    ``figures``: ``{"chunks", "samples_computed", "python_samples", "chunk", "chunk_reason"}`` (the samples
    the chunks computed, kept or cut off; the chunk that ran, ``"c"``, ``"vm"`` or :data:`SPLIT`, and why not C; see
    :func:`chunk_path`).

    Raises
    ------
    ParameterError : ``$VIBCTL_CHUNK`` out of range (before any sample).
    CompiledLoopStop : a sample this path does not follow (an estimator restart, a controller failure,
        a strip tearing), or an estimator's program not offered: the caller runs the case on the per-sample
        loop.
    """
    t_start, build0 = time.perf_counter(), BUILD_TIMES["compile_s"]
    path = list(chunk_path())  # the C chunk, or the VM chunk and why (a bad setting: before any work)
    model, plant, t, P = ctx.model, cond.plant, cond.t, cond.P
    faults = cond.faults if faults is None else faults
    N = t.size - 1
    field = cond.automation is not None
    est_prog = None
    xhat_log = None
    if estimator is not None:
        estimator.reset(ctx, sensors.names)
        est_prog = estimator.compiled_sample(ctx)
        if est_prog is None:
            raise CompiledLoopStop(0, f"estimator {estimator.name} offers no compiled sample for this run (its "
                                      "reference path: the ideal default; native=True has one)", clean=True)
        xhat_log = np.full((model.nx, N + 1), np.nan)
    why = split_reason(controller)
    prog = controller.compiled_sample(ctx, estimate=estimator is not None) if why is None else None
    if prog is None:  # the controller's sample in Python, the rest of the sample compiled on each side of it
        why = why or f"controller {controller.name} offers no compiled sample for this run"
        return run_split(cond, controller, est_prog, ctx, X, U_inj, actuator_range, dt, n_sub, sensors, tear,
                          faults, plant_for, xhat_log, why, t_start, build0)
    if exact_only and field and sensors.q_angle and not getattr(prog, "bitwise", False):
        raise CompiledLoopStop(0, FIELD_COUNTS_REASON, clean=True)
    auto_prog = act = None
    if field:
        auto_prog, act = AutomationProgram(cond.automation), cond.actuation_constants()
    spec = SampleSpec(plant, dt, n_sub, sensors, faults, est_prog, auto_prog, act,
                 cond.load_cell_outputs() if field else None)
    phase, noise = sensor_noise(sensors, N)
    # the actuators' range per sample (every sample at once)
    lo_all, hi_all = actuator_rows(actuator_range, P, plant.nu, N)
    inj_all = np.zeros((plant.nu, N)) if U_inj is None else U_inj[:, :N]
    active_all = faults.sensor_active(t[:N]) if spec.nf else np.zeros((0, N))
    t_prev = np.concatenate([[0.0], t[:N - 1]])
    ny = spec.ny

    def rows(M):
        """Samples as rows (a chunk's columns are one contiguous slice), padded by the last sample."""
        R = np.ascontiguousarray(np.asarray(M, dtype=float).T)
        return np.concatenate([R, np.repeat(R[-1:], CHUNK, axis=0)]) if R.shape[0] else np.zeros((N + CHUNK, 0))

    fixed = {1: rows(noise.T), 3: rows(t[None, :N]), 4: rows(lo_all), 5: rows(hi_all), 6: rows(inj_all),
             10: rows(t_prev[None, :]), 12: rows(active_all)}
    # the inputs known only chunk by chunk (skip, the filter's flags; field: the schedules) are rows of
    # this run's arrays too, bound once like the others; each chunk writes its rows k0 .. k0 + L - 1 in place
    # before its call (what a cut chunk wrote is written again by the next one)
    n_rows = N + max(CHUNK, CHUNK_C)
    nfl = est_prog.function.nnz_in(6) if est_prog is not None else 0
    skip_rows, flag_rows = np.zeros((n_rows, 1)), np.zeros((n_rows, nfl))
    fixed.update({7: skip_rows, 8: flag_rows})
    if not field:
        P_prev = np.concatenate([np.zeros((P.shape[0], 1)), P[:, :N - 1]], axis=1)
        fixed.update({2: rows(P[:, :N]), 9: rows(P_prev), 11: rows(P[:, :N])})
    else:
        fixed[13] = rows(act["feedforward"][:, :N])
        # the detected schedule, the one before it and the plant's, a row per sample
        Pd_rows, Pprev_rows, Pplant_rows = (np.zeros((n_rows, P.shape[0])) for _ in range(3))
        fixed.update({2: Pd_rows, 9: Pprev_rows, 11: Pplant_rows})
    # the loop state at sample 0
    x0 = cond.x0
    rf = spec.readings()
    es0 = est_prog.state() if est_prog is not None else np.zeros(0)
    state, y0 = start_state(spec, cond, rf, phase, noise[0], active_all[:, 0], es0, prog.state())
    kd = 0  # field: the samples before kd are detected (cond.P_seen), the later ones ahead
    if field:
        cond.detect(0, x0, y0, np.zeros(plant.nu))  # the first detection (no load cells: read at the set-up)
        kd = 1
        i_lff = act["looper_ff_rows"]
    cache = {}
    segments = fault_segments(faults, plant, t, N)
    seg_plants = {ov: (plant if not ov else plant_for(ov)) for _, _, ov in segments}
    # what the chunk function depends on besides the controller's sample and the plant: one key per value,
    # so that a run like an earlier one in this process (a benchmark's repeat, a study's nominal plant)
    # builds nothing
    base_key = (float(dt), int(n_sub), spec.readings_key, spec.delay, field,
                None if est_prog is None else (est_prog.key, est_prog.params.tobytes()),
                None if auto_prog is None else (auto_prog.key,
                                                *(np.asarray(act[k]).tobytes() for k in
                                                  ("torque_inputs", "speed_integrals"))),
                None if spec.forces is None else (id(spec.forces[0]), tuple(spec.forces[2])))
    # the numbers of the load cells' outputs: an input of the C chunk (written per run), constants of the VM's
    ykey = None if spec.forces is None else hashlib.sha1(spec.forces[1].tobytes()).hexdigest()

    seen = {}  # (program, overrides) -> their entry of cache (no hashing per chunk)

    def loop_call(p_, ov):
        hit = seen.get((id(p_), ov))
        if hit is not None and hit[0] is p_:
            return hit[1]
        out = _loop_call(p_, ov)
        seen[(id(p_), ov)] = (p_, out)
        return out

    def _loop_call(p_, ov):
        key = getattr(p_, "key", None) or hashlib.sha1(p_.function.serialize().encode()).hexdigest()
        pl = seg_plants[ov]
        fs, c_plant = plant_step(pl, dt, n_sub)
        pkey = (id(fs), None if c_plant is None else hashlib.sha1(c_plant.tobytes()).hexdigest())
        if (key, pkey) not in cache:
            # the C chunk takes the plant's numbers as an input (the last part of its vector c): one entry per
            # mill structure (the step function, the size of its numbers), the plant's numbers written into
            # a copy of c; the VM chunk holds them as constants: one entry per plant
            skey = (id(fs), c_plant.size) if c_plant is not None else pkey
            full = (base_key, skey if path[0] == "c" else (pkey, ykey), key)
            hit = CHUNK_FUNCTIONS.get(full + (path[0],))
            if hit is None:
                t0 = time.perf_counter()
                if path[0] == "c":
                    hit, why = _c_chunk(spec, pl, p_)
                    if hit is None:  # this design or plant cannot be compiled whole: the VM chunk, said why
                        path[0], path[1] = "vm", why
                        full = (base_key, (pkey, ykey), key)
                if hit is None:
                    f, sizes, nxz = _loop_function(spec, pl, p_)[:3]
                    hit = ("vm", _chunk_function(f), sizes, nxz, None, None, None)
                BUILD_TIMES["compile_s"] += time.perf_counter() - t0
                if len(CHUNK_FUNCTIONS) >= CHUNK_CACHE:
                    CHUNK_FUNCTIONS.pop(next(iter(CHUNK_FUNCTIONS)))
                CHUNK_FUNCTIONS[full + (hit[0],)] = hit
            elif hit[0] == "c" and (c_plant is not None or spec.forces is not None):
                hit = _with_plant(hit, np.concatenate(([] if c_plant is None else [c_plant])
                                                      + ([] if spec.forces is None else [spec.forces[1]])))
            # the function is shared, its buffers are this run's (concurrent runs of one process)
            kind, f, sizes, nxz, lib, c, externals = hit
            runner = _c_runner(f, lib, c, externals) if kind == "c" else _VMChunk(f)
            runner.bind_fixed(fixed)
            cache[(key, pkey)] = (runner, sizes, nxz)
        return cache[(key, pkey)]

    seg = 0
    call, sizes, nxz = loop_call(prog, segments[0][2])
    offs = np.cumsum((0,) + sizes)
    i_se, i_sc, i_a = (offs[10], offs[11]), (offs[11], offs[12]), (offs[6], offs[7])
    skip = np.zeros(N)
    k0 = 0
    counts = {"clipped": 0, "saturated": 0, "held": 0, "rejected_auto": 0}
    chunks = 0
    computed = 0  # samples the chunks computed (the kept ones and those a cut dropped)
    python_samples = 0
    iu = ny + nxz
    nu, ns = plant.nu, spec.ns
    t_loop = time.perf_counter()
    # where the run's time goes (s): set-up, building functions and libraries, each chunk's inputs, the
    # chunks' calls, the event detection, the record's assembly, Python's decisions (gain scheduling)
    secs = dict.fromkeys(("setup", "build", "inputs", "chunks", "detect", "record", "decide"), 0.0)
    mark = [t_start, build0]

    def lap(part):
        """The time since the last lap to ``part``, what was spent building functions to ``build``."""
        now, b = time.perf_counter(), BUILD_TIMES["compile_s"]
        secs[part] += (now - mark[0]) - (b - mark[1])
        secs["build"] += b - mark[1]
        mark[0], mark[1] = now, b

    lap("setup")
    while k0 < N:
        interrupts.check()
        while segments[seg][1] <= k0:
            seg += 1
        call, sizes, nxz = loop_call(prog, segments[seg][2])
        L = call.length
        n = min(L, N - k0, segments[seg][1] - k0)
        if field and kd < k0 + n:  # end the chunk at the first sample where the detection is known to act
            n = min(n, cond.next_known(kd, k0 + n) - k0 + 1)
        # this chunk's rows k0 .. k0 + L - 1 of the inputs bound as rows of the run (the samples past n padded)
        skip_rows[k0:k0 + n, 0] = skip[k0:k0 + n]
        skip_rows[k0 + n:k0 + L] = 0.0
        if est_prog is not None:
            fl = est_prog.flags(n)
            flag_rows[k0:k0 + n] = fl
            flag_rows[k0 + n:k0 + L] = fl[-1]
        if field:  # the detected schedule: as detected before kd, ahead from there (views: (np, L), a column
            # per sample, written into the rows bound)
            kb = min(k0 + L, N)
            Pd, Pprev, Pplant = Pd_rows[k0:k0 + L].T, Pprev_rows[k0:k0 + L].T, Pplant_rows[k0:k0 + L].T
            Pd[:, :kd - k0] = cond.P_seen[:, k0:kd]
            if kb > kd:
                Pd[:, kd - k0:kb - k0] = cond.schedule_ahead(kd, kb)
            Pd[:, kb - k0:] = Pd[:, kb - k0 - 1:kb - k0]
            Pprev[:, 0] = cond.P_seen[:, k0 - 1] if k0 else 0.0
            Pprev[:, 1:] = Pd[:, :-1]
            kp = min(k0 + L, P.shape[1])  # the plant's schedule: its own columns (to N), the last one repeated
            Pplant[:, :kp - k0] = P[:, k0:kp]
            Pplant[:, kp - k0:] = P[:, kp - 1:kp]
            Pplant[i_lff, kd - k0:] = Pprev[i_lff, kd - k0:]
        lap("inputs")
        try:
            Sx, O, n = call.run(k0, n, state)
        except RuntimeError as e:  # the evaluation failed: this case on the per-sample loop
            raise CompiledLoopStop(k0, f"the compiled chunk from sample {k0} failed ({str(e).splitlines()[0][:120]})") \
                from None
        chunks += 1
        computed += n
        lap("chunks")
        ev_c, ev_e, bad = O[iu + nu], O[iu + nu + 1], O[iu + nu + 2]
        stop = np.flatnonzero((ev_c > 0) | (ev_e > 0) | (bad > 0))
        xn = Sx[:plant.nx]
        nonfinite = np.flatnonzero(~np.all(np.isfinite(xn), axis=0))
        k_stop = int(stop[0]) if stop.size else n
        k_nf = int(nonfinite[0]) if nonfinite.size else n
        keep = min(k_stop, k_nf + 1)  # a non-finite state is kept (the record is cut there)
        ends = k_nf < k_stop and k_nf < n  # the plant left the finite numbers: the per-sample loop stops too
        if field:
            # the event detection on the chunk's samples, up to the last one whose readings and load cells
            # come from kept samples; cut at the first whose detected schedule is not the one ahead
            last = k0 + (keep - 1 if (ends or keep == n) else keep)
            ks = slice(k0, k0 + n)
            X[:, k0 + 1:k0 + 1 + n] = xn
            cond.Y[:, ks] = O[:ny]
            cond.U_plant[:, ks] = O[iu + nu + 7 + ns:iu + nu + 7 + ns + nu]
            kf = kd
            if last < kd:
                F = None
            elif spec.forces is not None and kd >= k0:  # the chunk's own: the forces at each sample's start
                F = O[-spec.nF:, kd - k0:last + 1 - k0]
            else:
                F = cond.load_cell_forces(X[:, kd:last + 1], cond.U_plant[:, kd - 1:last], kd)
            k = kd
            fresh = True  # the detection unchanged since its schedule ahead was run (Pd from kd on)
            while k <= last:
                # the samples the detection passes without a change, while its schedule ahead is the one run
                if fresh:
                    q = last + 1 - k
                else:
                    same = np.all(cond.schedule_ahead(k, last + 1) == Pd[:, k - k0:last + 1 - k0], axis=0)
                    q = int(np.argmin(same)) if not same.all() else last + 1 - k
                k += cond.detect_quiet(k, F[:, k - kf:k - kf + q], cond.Y[:, k:k + q],
                                       ahead=Pd[:, k - k0:k - k0 + q]) if q else 0
                fresh = False
                kd = k
                if k > last:
                    break
                p_k = cond.detect(k, X[:, k], cond.Y[:, k], cond.U_plant[:, k - 1], forces=F[:, k - kf])
                kd = k + 1
                if not np.array_equal(p_k, Pd[:, k - k0]):
                    if k - k0 < keep:
                        keep, ends = k - k0, False
                    break
                k += 1
            lap("detect")
        if keep:
            ks = slice(k0, k0 + keep)
            if not field:  # (field: the states, readings and plant inputs of all n samples are written above)
                X[:, k0 + 1:k0 + 1 + keep] = xn[:, :keep]
                cond.Y[:, ks] = O[:ny, :keep]
            cond.n_read = k0 + keep
            cond.U[:, ks] = O[iu:iu + nu, :keep]
            if field:
                cond.T_auto[:, ks] = O[iu + nu + 7:iu + nu + 7 + ns, :keep]
                counts["rejected_auto"] += int(O[iu + nu + 7 + ns + nu, :keep].sum())
            if xhat_log is not None:
                xhat_log[:, ks] = O[ny:ny + model.nx, :keep]
            counts["clipped"] += int(np.count_nonzero(O[iu + nu + 4, :keep] > 0))
            counts["saturated"] += int(np.count_nonzero(O[iu + nu + 3, :keep] > 0))
            counts["held"] += int(np.count_nonzero(O[iu + nu + 6, :keep] > 0))
            new_state = Sx[:, keep - 1].copy()
            if est_prog is not None:
                p_last = cond.P_seen[:, k0 + keep - 1] if field else P[:, k0 + keep - 1]
                est_prog.advance(new_state[i_se[0]:i_se[1]], keep, int(O[iu + nu + 5, :keep].sum()),
                                 p_last, float(t[k0 + keep - 1]))
            state = new_state
        if tear is not None and keep:
            hit = tear(X, P, k0 + 1, k0 + 1 + keep)
            if hit is not None:  # the plant's schedule changes there: the case on the per-sample loop
                raise CompiledLoopStop(hit[0], "the strip tears (not followed by the compiled loop)")
        lap("record")
        if ends:
            k0 = N + 1
            break
        k_cut = keep  # where this chunk's kept samples end
        k0 += keep
        if k_cut == k_stop and k_stop < n:
            k = k0
            if bad[k_stop] > 0:
                raise CompiledLoopStop(k, "the controller's command was not finite")
            if ev_e[k_stop] > 0:
                raise CompiledLoopStop(k, "the estimator restarts (not followed by the compiled loop)")
            # the gain scheduling of sample k in Python, then the sample again with its decision made
            xs = O[ny:ny + model.nx, k_stop] if est_prog is not None else state[:plant.nx]
            prog = prog.decide(state[i_sc[0]:i_sc[1]], xs, cond.P_seen[:, k] if field else P[:, k])
            call, sizes, nxz = loop_call(prog, segments[seg][2])
            state = np.concatenate([state[:i_sc[0]], prog.state()])
            offs = np.cumsum((0,) + sizes)
            i_sc = (offs[11], offs[12])
            skip[k] = 1.0
            python_samples += 1
            lap("decide")
    wall = time.perf_counter() - t_loop
    _give_back(v[0] for v in cache.values())  # (a run that raised leaves its runners to the collector)
    _finish(prog, state[i_sc[0]:i_sc[1]], counts)
    if auto_prog is not None:
        auto_prog.finish(state[i_a[0]:i_a[1]], counts["rejected_auto"])
    n_done = min(k0, N)
    step_times = [wall / max(n_done, 1)] * n_done
    if xhat_log is not None and N >= 1:
        xhat_log[:, N] = xhat_log[:, N - 1]
    cond.finish(N)
    figures = {"chunks": chunks, "samples_computed": computed, "python_samples": python_samples, "chunk": path[0],
               "chunk_reason": path[1],
               **{f"{k}_s": round(v, 6) for k, v in secs.items()}}
    return xhat_log, step_times, 0, None, counts["clipped"], figures


def _finish(prog, s, counts) -> None:
    """The controller's program written back (its held-integral count where it takes one)."""
    if counts["held"]:
        prog.finish(s, counts["saturated"], counts["held"])
    else:
        prog.finish(s, counts["saturated"])
