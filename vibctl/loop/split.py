"""The split loop: the controller's sample in Python, the rest of the sample compiled on each side of it.

A controller whose sample needs Python (no ``compiled_sample``, or one that returns None for the run: the
NMPC's active-set logic, a plain Python controller; :func:`vibctl.loop.compiled.split_reason`) runs here
on the compiled loop (``loop="compiled"``, or ``"auto"`` where it applies:
:func:`~vibctl.loop.compiled.run_compiled` calls :func:`run_split`; ``solver["loop_chunk"]`` :data:`SPLIT`).
One sample ``k``::

    S_k  loop state (the chunked loop's: plant x_k, command that acted, encoders,
      |  delay line, held faults, automation, filter's state)
      v
    +------------+  readings of x_k (the run's seeded noise,        compiled, CasADi's VM
    | head       |  encoder counts), the delay line, the sensor
    |            |  faults, the filter's native sample             filter restart -> stop
    +------------+
      | y_k, x^_k, d_k
      v
    +------------+  p_k: the detected schedule (_LazyDetection:     Python
    | controller |  singly where it may act, else its schedule
    |            |  ahead); u_k = controller(Observation(t_k,
    |            |  x^_k, y_k, p_k, d_k, ...))                     raises or not finite ->
    +------------+                                                 counted, last good u held
      | u_k
      v
    +------------+  the injection, the actuators' range, the        compiled, CasADi's VM
    | tail       |  basic automation, the actuation's delay, the
    |            |  plant's native RK4 step; field: the load
    |            |  cells' sides of their thresholds at x_(k+1)    x not finite -> end
    +------------+
      v
    S_(k+1)

    "stop": the case on the per-sample loop (CompiledLoopStop), as on a strip tearing
    (the spans checked every CHUNK samples)

The head and the tail are the chunked loop's own sample (:func:`~vibctl.loop.sample_parts.pre_post`, the same
SX functions and native libraries) cut where the command enters (:func:`_split_functions`), so the records
equal the per-sample loop's bit for bit; a failing controller is counted and its last good command held as
there; an estimator restart or a tearing strip runs the case on the per-sample loop.

The event detection runs one sample at a time only where it may act (:class:`_LazyDetection`: the known
points, a load cell near or across a threshold, a present span's tension low); the other samples take its
schedule ahead and are detected in bulk afterwards, as in the chunked loop.

In this module, in reading order: :func:`run_split` (the loop over samples), ``_split_functions`` (the head
and the tail, with ``_CommandInput`` standing in for the controller's program), ``_LazyDetection`` (the event
detection where it may act) and ``_load_cell_sides`` (the tail's pre-filter of the load cells' thresholds).
"""
from __future__ import annotations

import hashlib
import math
import time

import casadi as ca
import numpy as np

from vibctl import interrupts
from vibctl.loop.automation import AutomationProgram
from vibctl.loop.contracts import Observation
from vibctl.loop.events import BITE_FRACTION, BREAK_FRACTION, LOAD_CELL_NOISE, TAIL_FRACTION
from vibctl.loop.sample_parts import (BUILD_TIMES, CHUNK, CHUNK_CACHE, CHUNK_FUNCTIONS, CompiledLoopStop, SampleSpec,
                                      actuator_rows, detection_outputs, fault_segments, plant_step, pre_post,
                                      sensor_noise, start_state)
from vibctl.native.build import BufferedCall

__all__ = ["SPLIT", "SIDE_MARGIN", "run_split"]


SPLIT = "split"
"""``solver["loop_chunk"]`` of the split loop: per sample one compiled call up to the controller's command
and one after it, the controller called from Python between them."""


class _CommandInput:
    """The split loop's stand-in for a controller's program: the command is the sample's input (held in
    the program's state ``s``, it passes through: ``(s, x, d, p, skip) -> (s, s, 0, 0)``)."""

    bitwise = True
    reading_rows = ()

    def __init__(self, nu: int, nx: int, np_: int):
        s, x, d, p, skip = ca.SX.sym("u", nu), ca.SX.sym("x", nx), ca.SX.sym("d", 0), ca.SX.sym("p", np_), \
            ca.SX.sym("skip")
        self.function = ca.Function("command_input", [s, x, d, p, skip], [s, s, ca.SX(0), ca.SX(0)])


def _split_functions(spec: SampleSpec, plant):
    """The chunked loop's sample (:mod:`vibctl.loop.compiled`) cut where the controller's command enters,
    for the split loop: ``(head, tail, sizes, nxz)``.

    ``head(S, noise, flags, p_prev, t_prev, active) -> (S_h, O_h)``: the readings, the delay line, the
    faults and the filter's sample (``O_h``: the readings as delivered, the filter's estimate and info);
    ``tail(S_h, O_h, u, p, t, lo, hi, inj, p_plant, ff) -> (S_next, O_t)``: the controller's command ``u``
    through the injection, the actuators' range, the automation and the actuation, and the plant's step
    (``O_t``: the command applied, the flags, under field conditions the automation's torque, the plant
    input and the automation's rejections; under field conditions the tail takes three more inputs,
    ``(z_next, p_next, t_next)``: the event detection's load-cell draws, the plant's true schedule and the
    time of the next sample, and ``O_t`` ends with the load cells' ``(code, near)`` there,
    :func:`_load_cell_sides`).  The loop state ``S`` is the chunked loop's; the same SX and native calls in
    the same order, so the two compute the same doubles."""
    nx, nu, np_ = plant.nx, plant.nu, plant.np_
    ny, nf, ns = spec.ny, spec.nf, spec.ns
    pre, post, sizes, nxz = pre_post(spec, plant, _CommandInput(nu, nx, np_))
    est_prog = spec.est_prog
    fe = est_prog.function if est_prog is not None else None
    nflags = fe.nnz_in(6) if fe is not None else 0
    ninfo = fe.nnz_out(2) if fe is not None else 0
    nf_ = ns if spec.field else 0

    def cut(S):
        parts, k = [], 0
        for n in sizes:
            parts.append(S[k:k + n])
            k += n
        return parts

    S = ca.MX.sym("S", sum(sizes))
    mx, mu_prev, mangle, maq, mbuf, mheld, ma, mu_next, mT_next, mT_acted, mse, msc = cut(S)
    m_noise, m_flags, m_p_prev, m_t_prev = ca.MX.sym("noise", ny), ca.MX.sym("flags", nflags), \
        ca.MX.sym("p_prev", np_), ca.MX.sym("t_prev")
    m_active = ca.MX.sym("active", nf)
    m_y, m_angle_n, m_aq, m_buf_n, m_held_n = pre(mx, mangle, maq, mbuf, m_noise, m_active, mheld)
    if fe is not None:
        applied = mT_acted if (spec.field and fe.nnz_in(5) == ns) else ca.DM.zeros(fe.nnz_in(5))
        m_se_n, m_xz, m_info = fe(mse, m_y, mu_prev, m_p_prev, m_t_prev, applied, m_flags, ca.DM(est_prog.params))
    else:
        m_se_n, m_xz, m_info = mse, ca.MX(0, 1), ca.MX(0, 1)
    S_h = ca.vertcat(mx, mu_prev, m_angle_n, m_aq, m_buf_n, m_held_n, ma, mu_next, mT_next, mT_acted, m_se_n, msc)
    head = ca.Function("loop_head", [S, m_noise, m_flags, m_p_prev, m_t_prev, m_active],
                       [ca.densify(S_h), ca.densify(ca.vertcat(m_y, m_xz, m_info))])
    S2 = ca.MX.sym("S", sum(sizes))
    mx, mu_prev, mangle, maq, mbuf, mheld, ma, mu_next, mT_next, mT_acted, mse, msc = cut(S2)
    O_h = ca.MX.sym("O", ny + nxz + ninfo)
    y, xz, info = O_h[:ny], O_h[ny:ny + nxz], O_h[ny + nxz:]
    m_u, m_p, m_t = ca.MX.sym("u", nu), ca.MX.sym("p", np_), ca.MX.sym("t")
    m_lo, m_hi, m_inj, m_p_plant = ca.MX.sym("lo", nu), ca.MX.sym("hi", nu), ca.MX.sym("inj", nu), \
        ca.MX.sym("p_plant", np_)
    m_ff = ca.MX.sym("ff_true", nf_)
    m_up, m_state, _, m_tail = post(mx, y, xz, info, mu_next, mT_next, mT_acted, ma, m_u, m_p, ca.MX(0), m_lo, m_hi,
                                    m_inj, m_ff)
    fs, c = plant_step(plant, spec.dt, spec.n_sub)
    x_n = fs(mx, m_up, m_p_plant, m_t) if c is None else fs(mx, m_up, m_p_plant, m_t, ca.DM(c))
    if spec.field:  # the state's order as _loop_function's
        na, st = spec.na, m_state
        S_n = ca.vertcat(x_n, st[:nu], mangle, maq, mbuf, mheld, st[nu:nu + na], st[nu + na:], mse, m_u)
    else:
        S_n = ca.vertcat(x_n, m_state, mangle, maq, mbuf, mheld, mse, m_u)
    ins = [S2, O_h, m_u, m_p, m_t, m_lo, m_hi, m_inj, m_p_plant, m_ff]
    if spec.field:  # the load cells' sides of their thresholds at the next sample (the detection's pre-filter)
        m_z, m_p_next, m_t_next = ca.MX.sym("z_next", ns), ca.MX.sym("p_next", np_), ca.MX.sym("t_next")
        code, near = _load_cell_sides(plant, spec.F_set, x_n, m_up, m_p_next, m_t_next, m_z)
        ins += [m_z, m_p_next, m_t_next]
        m_tail = ca.vertcat(m_tail, code, near)
    tail = ca.Function("loop_tail", ins, [ca.densify(S_n), ca.densify(m_tail)])
    return head, tail, sizes, nxz


SIDE_MARGIN = 1e-6
"""The split loop's pre-filter of the event detection: a load cell's force within this fraction of its set-up
force of a threshold counts as crossing it (the forces the pre-filter computes may round otherwise than the
detection's own; any such sample is detected one by one)."""


def _load_cell_sides(plant, F_set, x, u_last, p, t, z):
    """MX ``(code, near)`` of the load cells at the plant state ``x`` driven by ``u_last`` on the schedule ``p``
    at time ``t`` with the detection's standard normal draws ``z`` (one per stand): ``code`` the side of each
    stand's noisy force to its head and its tail threshold (:mod:`vibctl.loop.events`: ``BITE_FRACTION``,
    ``TAIL_FRACTION`` of the detection's set-up force ``F_set``, N), one number for all stands, and ``near`` 1 where a force lies within
    :data:`SIDE_MARGIN` of the set-up force of a threshold.  Between two samples of the same ``code``, neither
    ``near``, no load cell crosses a threshold.  The forces are the plant's outputs as the detection evaluates
    them (:func:`~vibctl.loop.sample_parts.detection_outputs`, as the chunk's; ``plant.y`` where the detection
    runs the plant's own code)."""
    fy, cy = detection_outputs(plant)
    yv = plant.y(x, u_last, p, t) if fy is None else fy(x, u_last, p, t, ca.DM(cy))
    scale = LOAD_CELL_NOISE * F_set
    code, near = ca.MX(0), ca.MX(0)
    for i, s in enumerate(plant.stands):
        f = yv[plant.output_index(f"{s}.rolling_force")] + float(scale[i]) * z[i]
        bite, tail, m = BITE_FRACTION * F_set[i], TAIL_FRACTION * F_set[i], SIDE_MARGIN * F_set[i]
        code = code + float(4 ** i) * (2 * (f > bite) + (f < tail))
        near = near + (ca.fabs(f - bite) <= m) + (ca.fabs(f - tail) <= m)
    return code, near > 0


def _tear_stop(tear, X: np.ndarray, P: np.ndarray, k_a: int, k_b: int) -> None:
    """Raise :class:`CompiledLoopStop` where a span tears at one of the states ``k_a .. k_b - 1``."""
    hit = tear(X, P, k_a, k_b)
    if hit is not None:  # the plant's schedule changes there: the case on the per-sample loop
        raise CompiledLoopStop(hit[0], "the strip tears (not followed by the compiled loop)")


class _LazyDetection:
    """The event detection of the split loop, one sample at a time only where it may act.

    The controller of sample ``k`` needs the schedule detected at ``k``.  Between two points where the
    detection is known to act (:meth:`~vibctl.loop.conditions.FieldConditions.next_known`, and a head's load
    ramp running out) it detects nothing new, and so gives its schedule ahead
    (:meth:`~vibctl.loop.conditions.FieldConditions.schedule_ahead`), as long as no load cell crosses a
    threshold and no present span's tension reading falls below the break threshold (the only counts that
    can end a span).  The tail of each sample computes the load cells' sides of their thresholds at the next
    state (:func:`_load_cell_sides`, with the detection's own noise draws, taken from a copy of its
    generator), and :meth:`detect` reads them with the tension readings: a sample that passes gets the
    schedule ahead, the detection itself is run later over the samples so passed in bulk
    (:meth:`catch_up`: :meth:`~vibctl.loop.conditions.FieldConditions.detect_quiet` on their load cells'
    forces, as the compiled loop does); any other sample is detected one by one, after the catch-up.  A
    sample the bulk detection does not pass is detected singly and must give the schedule the controller
    got, else the run stops (:class:`CompiledLoopStop`: the case on the per-sample loop)."""

    WINDOW = 500  # samples ahead of the last detection the known points are looked for at once

    def __init__(self, cond, X: np.ndarray, N: int):
        det = cond.detector
        self.cond, self.det, self.X, self.N = cond, det, X, int(N)
        self.F_set = np.asarray(det.F_set, dtype=float)
        self.P = cond.P
        self.P_true = np.ascontiguousarray(cond.P.T)  # before the detection writes its looper rows: samples as rows
        self.i_lff = cond.actuation_constants()["looper_ff_rows"]
        self.d = int(det.delay)
        ns = self.F_set.size
        # the load cells' standard normal draws of samples 1 .. N - 1 (sample 0 was sensed at the set-up), from
        # a copy of the detection's generator (the detection draws its own)
        g = np.random.Generator(type(det.rng.bit_generator)())
        g.bit_generator.state = det.rng.bit_generator.state
        self.Z = np.zeros((N + 1, ns))
        if N > 1:
            self.Z[1:N] = g.standard_normal((N - 1, ns))
        self.codes, self.nears = [0.0] * (N + 1), [1.0] * (N + 1)
        names = list(cond.sensors.names)
        self.sig = [(names.index(f"{g_.name}.tension") if f"{g_.name}.tension" in names else -1,
                     BREAK_FRACTION * g_.sigma_ref) for g_ in det.gaps]
        self.zeros_u = np.zeros(cond.plant.nu)
        self.kd = 0  # the detection has run on the samples before kd
        self.k_end = 0  # the samples before k_end may take the schedule ahead
        self.s0, self.ahead, self.plant_ahead, self.pairs = 0, np.zeros((0, 0)), np.zeros((0, 0)), ()
        self.singly = 0
        self.flush = lambda k_to: None  # the loop's: its logs written up to sample k_to - 1

    def _window(self) -> None:
        """After a detection at the sample before ``kd``: where it is next known to act, its schedule ahead until
        then and the present spans' tension readings."""
        cond, det, kd = self.cond, self.det, self.kd
        k1 = min(self.N, kd + self.WINDOW)
        k_end = cond.next_known(kd, k1) if k1 > kd else kd
        if k_end > kd:
            tt = cond.t[kd:k_end]
            for i in np.flatnonzero(det.dir > 0).tolist():  # a head's load ramp running out (advance_quiet's test)
                ended = np.minimum(1.0, det.lam0[i] + (tt - det.t_edge[i]) / det.T_bite[i]) >= 1.0
                if ended.any():
                    k_end = min(k_end, kd + int(np.argmax(ended)))
        self.k_end, self.s0 = k_end, kd
        if k_end > kd:
            self.ahead = np.ascontiguousarray(cond.schedule_ahead(kd, k_end).T)
            # the plant's schedule of those samples: the looper feedforward of the sample before's detection
            self.plant_ahead = self.P_true[kd:k_end].copy()
            self.plant_ahead[0, self.i_lff] = cond.P_seen[self.i_lff, kd - 1]
            self.plant_ahead[1:, self.i_lff] = self.ahead[:-1, self.i_lff]
        self.pairs = tuple((i, b) for j, (i, b) in enumerate(self.sig) if det.present[j] and i >= 0)

    def catch_up(self, k_to: int) -> None:
        """The detection run on the samples ``kd .. k_to - 1`` that took the schedule ahead."""
        kd, cond, X = self.kd, self.cond, self.X
        if kd >= k_to:
            return
        self.flush(k_to)
        F = cond.load_cell_forces(X[:, kd:k_to], cond.U_plant[:, kd - 1:k_to - 1], kd)
        given = self.ahead[kd - self.s0:k_to - self.s0].T  # the samples since kd are of the last window
        m = cond.detect_quiet(kd, F, cond.Y[:, kd:k_to], ahead=given)
        for j in range(kd + m, k_to):
            p_j = cond.detect(j, X[:, j], cond.Y[:, j], cond.U_plant[:, j - 1], forces=F[:, j - kd])
            self.singly += 1
            if not np.array_equal(p_j, given[:, j - kd]):
                raise CompiledLoopStop(j, "the event detection acted where the split loop took its schedule ahead")
        self.kd = k_to

    def detect(self, k: int, y: np.ndarray):
        """The schedule detected at sample ``k`` (the readings ``y`` as delivered) and the plant's schedule of the
        sample (its looper feedforward switched on the detected schedule one sample late): ``(p, p_plant)``, both
        views of this object's arrays (read, not changed; the detected schedule is logged by the detection itself
        when it runs on the sample)."""
        d = self.d
        if k < self.k_end and k >= d + 2:
            c, nr = self.codes, self.nears
            quiet = c[k - d] == c[k - d - 1] and not (nr[k - d] or nr[k - d - 1])
            if quiet:
                for i, b in self.pairs:
                    if y[i] < b:
                        quiet = False
                        break
            if quiet:
                return self.ahead[k - self.s0], self.plant_ahead[k - self.s0]
        self.catch_up(k)
        self.flush(k)
        cond = self.cond
        p = cond.detect(k, self.X[:, k], y, cond.U_plant[:, k - 1] if k else self.zeros_u)
        self.singly += 1
        self.kd = k + 1
        self._window()
        return p, self.P[:, k]


def run_split(cond, controller, est_prog, ctx, X, U_inj, actuator_range, dt, n_sub, sensors, tear, faults,
               plant_for, xhat_log, why: str, t_start: float, build0: float):
    """The loop of a controller whose sample needs Python (:func:`~vibctl.loop.compiled.run_compiled`
    without a controller program).

    Each sample is two compiled calls (:func:`_split_functions`), the controller's Python call between
    them: the head (sensors with the run's seeded noise, the encoders' counts, the delay line, the sensor
    faults, the filter's sample), then in Python the detected schedule of the sample (field,
    :class:`_LazyDetection`) and the controller on the :class:`~vibctl.loop.contracts.Observation` the
    per-sample loop gives it, then the tail (injection, actuators' range, basic automation, actuation
    delay, the plant's step, the load cells' sides at the next state).  A failing
    controller is counted and its last good command held, as on the per-sample loop; an estimator restart
    or a tearing strip raises :class:`CompiledLoopStop` (the case then runs on the per-sample loop).
    Returns what :func:`~vibctl.loop.compiled.run_compiled` returns, ``figures["chunk"]`` :data:`SPLIT`."""
    model, plant, t, P = ctx.model, cond.plant, cond.t, cond.P
    N = t.size - 1
    field = cond.automation is not None
    auto_prog = act = None
    if field:
        auto_prog, act = AutomationProgram(cond.automation), cond.actuation_constants()
    spec = SampleSpec(plant, dt, n_sub, sensors, faults, est_prog, auto_prog, act)
    phase, noise = sensor_noise(sensors, N)
    lo_all, hi_all = actuator_rows(actuator_range, P, plant.nu, N)
    lo_all, hi_all = np.ascontiguousarray(lo_all.T), np.ascontiguousarray(hi_all.T)  # samples as rows
    inj_all = np.zeros((N, plant.nu)) if U_inj is None else np.ascontiguousarray(U_inj[:, :N].T)
    active_all = np.ascontiguousarray(faults.sensor_active(t[:N]).T) if spec.nf else np.zeros((N, 0))
    flags = est_prog.flags(N) if est_prog is not None else np.zeros((N, 0))
    ff_all = np.ascontiguousarray(act["feedforward"][:, :N].T) if field else np.zeros((N, 0))
    rf = spec.readings()
    es0 = est_prog.state() if est_prog is not None else np.zeros(0)
    state, _ = start_state(spec, cond, rf, phase, noise[0], active_all[0], es0, np.zeros(plant.nu))
    if field:
        lazy = _LazyDetection(cond, X, N)
        spec.F_set = lazy.F_set
    base_key = (SPLIT, float(dt), int(n_sub), spec.readings_key, spec.delay, field,
                None if spec.F_set is None else spec.F_set.tobytes(),
                None if est_prog is None else (est_prog.key, est_prog.params.tobytes()),
                None if auto_prog is None else (auto_prog.key,
                                                *(np.asarray(act[k]).tobytes() for k in
                                                  ("torque_inputs", "speed_integrals"))))
    segments = fault_segments(faults, plant, t, N)
    made = {}

    def calls(ov):
        """The head's and the tail's buffered calls on the plant under the actuator faults ``ov``."""
        if ov not in made:
            pl = plant if not ov else plant_for(ov)
            fs, c_plant = plant_step(pl, dt, n_sub)
            key = base_key + (id(fs), None if c_plant is None else hashlib.sha1(c_plant.tobytes()).hexdigest())
            hit = CHUNK_FUNCTIONS.get(key)
            if hit is None or hit[0] is not fs:
                t0 = time.perf_counter()
                hit = (fs, *_split_functions(spec, pl))
                BUILD_TIMES["compile_s"] += time.perf_counter() - t0
                if len(CHUNK_FUNCTIONS) >= CHUNK_CACHE:
                    CHUNK_FUNCTIONS.pop(next(iter(CHUNK_FUNCTIONS)))
                CHUNK_FUNCTIONS[key] = hit
            made[ov] = (BufferedCall(hit[1]), BufferedCall(hit[2]), hit[3], hit[4])
        return made[ov]

    head, tail, sizes, nxz = calls(segments[0][2])
    offs = np.cumsum((0,) + sizes)
    i_se, i_a, i_Ta = slice(offs[10], offs[11]), slice(offs[6], offs[7]), slice(offs[9], offs[10])
    nx, nu, ns, ny, nxm = plant.nx, plant.nu, spec.ns, spec.ny, model.nx
    y_names = sensors.names
    p_prev, t_prev = np.zeros(P.shape[0]), 0.0
    u_good = (np.zeros(nu), np.zeros(nu), np.zeros(nu))  # the last good command and its range
    step_times = []
    failures, first_error, clipped, rejected, rejected_auto = 0, None, 0, 0, 0
    secs = dict.fromkeys(("setup", "build", "chunks", "detect", "controller", "record"), 0.0)
    secs["setup"] = time.perf_counter() - t_start - (BUILD_TIMES["compile_s"] - build0)
    secs["build"] = BUILD_TIMES["compile_s"] - build0
    t_loop = time.perf_counter()
    seg, n_done = 0, 0
    k_tear = 1  # the first state not yet checked for a tearing strip (checked in blocks: a tear reruns the case)
    ha = head.args
    pc = time.perf_counter
    i_side = nu + 7 + ns + nu + 1  # the tail's rows of the load cells' sides (field)
    src = state
    new_obs = object.__new__
    Oh_rows = np.zeros((N, head.f.nnz_out(1)))
    Ot_rows = np.zeros((N, tail.f.nnz_out(1)))
    flushed = [0, 0, 0, 0]  # the samples written into the logs; the counts of the rows: clipped, rejected (filter,
    # automation)

    def flush(k_to: int) -> None:
        """The logs of the samples since the last flush up to ``k_to - 1`` from the record's rows."""
        k0 = flushed[0]
        if k_to <= k0:
            return
        ks = slice(k0, k_to)
        Oh, Ot = Oh_rows[ks], Ot_rows[ks]
        cond.Y[:, ks], cond.n_read = Oh[:, :ny].T, k_to
        if est_prog is not None:
            xhat_log[:, ks] = Oh[:, ny:ny + nxm].T
            flushed[2] += int(np.sum(Oh[:, ny + nxz + 1]))
        cond.U[:, ks] = Ot[:, :nu].T
        flushed[1] += int(np.sum(Ot[:, nu + 4] > 0))
        if field:
            cond.T_auto[:, ks] = Ot[:, nu + 7:nu + 7 + ns].T
            cond.U_plant[:, ks] = Ot[:, nu + 7 + ns:nu + 7 + ns + nu].T
            flushed[3] += int(np.sum(Ot[:, nu + 7 + ns + nu]))
        flushed[0] = k_to

    if field:
        lazy.flush = flush
    for k in range(N):
        interrupts.check()
        if segments[seg][1] <= k:
            while segments[seg][1] <= k:
                seg += 1
            b0 = BUILD_TIMES["compile_s"]
            head, tail, _, _ = calls(segments[seg][2])
            ha = head.args
            secs["build"] += BUILD_TIMES["compile_s"] - b0
        c0 = pc()
        ha[0][:] = src
        ha[1][:] = noise[k]
        ha[2][:] = flags[k]
        ha[3][:] = p_prev
        ha[4][0] = t_prev
        ha[5][:] = active_all[k]
        head()
        S_h, O_h = head.res
        Oh_rows[k] = O_h  # the record's rows (written into the logs in blocks, flush)
        y = O_h[:ny].copy()
        d = None
        if est_prog is not None:
            xz, info = O_h[ny:ny + nxz], O_h[ny + nxz:]
            if info[0] != 1.0 or not (math.isfinite(xz.sum()) or np.isfinite(xz).all()):
                raise CompiledLoopStop(k, "the estimator restarts (not followed by the compiled loop)")
            xs, d = xz[:nxm].copy(), xz[nxm:nxm + ns].copy()
        else:
            xs = cond.state_seen(X[:, k])
        c1 = pc()
        if field:
            p, p_plant = lazy.detect(k, y)
            T_acted = S_h[i_Ta].copy()
        else:
            p, T_acted, p_plant = P[:, k], None, P[:, k]
        c2 = pc()
        obs = new_obs(Observation)  # Observation(t=..., ...) without the frozen dataclass's per-field set-up
        obs.__dict__.update(t=t[k], x=xs, y=y, y_names=y_names, p=p.copy() if field else p, d=d,
                            torque_automation=T_acted, events=cond.events_known(k))
        try:
            u = np.array(controller(obs), dtype=float).ravel()
            # (finite numbers whose sum overflows: the element-wise check decides)
            bad = u.shape != (nu,) or not (math.isfinite(u.sum()) or np.isfinite(u).all())
        except Exception as e:  # a failing controller: counted, the last good command held
            bad, first_error = True, first_error or f"{type(e).__name__}: {e}"
        c3 = pc()
        step_times.append(c3 - c0 - (c2 - c1))  # the filter (in the head) and the controller, as per sample
        lo, hi = lo_all[k], hi_all[k]
        if bad:  # the last good command, clipped to its sample's range
            failures += 1
            u = np.minimum(np.maximum(u_good[0], u_good[1]), u_good[2])
        u_good = (u, lo, hi)  # (clipped when a failure holds it)
        ta = tail.args
        ta[0][:] = S_h
        ta[1][:] = O_h
        ta[2][:] = u
        ta[3][:] = p
        ta[4][0] = t[k]
        ta[5][:] = lo
        ta[6][:] = hi
        ta[7][:] = inj_all[k]
        ta[8][:] = p_plant
        ta[9][:] = ff_all[k]
        if field:
            ta[10][:] = lazy.Z[k + 1]
            ta[11][:] = lazy.P_true[k + 1]
            ta[12][0] = t[k + 1]
        tail()
        S_n, O = tail.res
        c4 = pc()
        if field:
            lazy.codes[k + 1], lazy.nears[k + 1] = O[i_side], O[i_side + 1]
        x = S_n[:nx]
        X[:, k + 1] = x
        Ot_rows[k] = O
        src = S_n  # the next head's state (the tail's result, unchanged until the next tail)
        p_prev, t_prev = p, float(t[k])  # the schedule the filter and the controller saw
        n_done = k + 1
        secs["chunks"] += (c1 - c0) + (c4 - c3)
        secs["detect"] += c2 - c1
        secs["controller"] += c3 - c2
        if not (math.isfinite(x.sum()) or np.isfinite(x).all()):
            break
        if tear is not None and k + 2 - k_tear >= CHUNK:  # the spans' strength over the last CHUNK states
            if field:  # the plant's schedule as detected so far
                c5 = pc()
                lazy.catch_up(k + 1)
                secs["detect"] += pc() - c5
            _tear_stop(tear, X, P, k_tear, k + 2)
            k_tear = k + 2
    flush(n_done)
    state = src.copy()
    clipped, rejected, rejected_auto = flushed[1], flushed[2], flushed[3]
    if field:
        c5 = pc()
        lazy.catch_up(n_done)
        secs["detect"] += pc() - c5
    if tear is not None and n_done + 1 > k_tear:
        _tear_stop(tear, X, P, k_tear, n_done + 1)
    wall = time.perf_counter() - t_loop
    secs["record"] = max(wall - secs["chunks"] - secs["detect"] - secs["controller"], 0.0)
    if est_prog is not None and n_done:
        est_prog.advance(state[i_se], n_done, rejected, cond.P_seen[:, n_done - 1] if field else P[:, n_done - 1],
                         float(t[n_done - 1]))
    if auto_prog is not None:
        auto_prog.finish(state[i_a], rejected_auto)
    if xhat_log is not None and N >= 1:
        xhat_log[:, N] = xhat_log[:, N - 1]
    cond.finish(N)
    figures = {"chunks": 2 * n_done, "samples_computed": n_done, "python_samples": n_done, "chunk": SPLIT,
               "chunk_reason": why, **{f"{k}_s": round(v, 6) for k, v in secs.items()}}
    if field:
        figures["detected_singly"] = lazy.singly
    return xhat_log, step_times, failures, first_error, clipped, figures
