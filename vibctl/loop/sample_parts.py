"""The parts both compiled loops build one sample from.

The chunked loop (:mod:`vibctl.loop.compiled`) and the split loop (:mod:`vibctl.loop.split`) run the same
sample: :class:`SampleSpec` (what the sample is built from besides the controller's program), :func:`pre_post`
(the sample's SX functions before the filter and after it), :func:`plant_step` (the plant's native step),
:func:`detection_outputs` (the plant's outputs as the event detection evaluates them for its load cells),
:func:`start_state` (the loop state at sample 0), and the run's inputs laid out before the loop:
:func:`sensor_noise`, :func:`actuator_rows`, :func:`fault_segments`.  :class:`CompiledLoopStop` is what
either loop raises at a sample it does not follow; :data:`CHUNK_FUNCTIONS` and :data:`BUILD_TIMES` the
process's built functions and the time spent building them (:func:`vibctl.loop.compiled.compile_seconds`).
"""
from __future__ import annotations

import hashlib

import casadi as ca
import numpy as np

from vibctl.loop.stepping import compiled_step, per_plant_code, structure_function

__all__ = ["CHUNK", "CHUNK_CACHE", "BUILD_TIMES", "CHUNK_FUNCTIONS", "CompiledLoopStop", "SampleSpec", "pre_post",
           "plant_step", "detection_outputs", "start_state", "sensor_noise", "actuator_rows", "fault_segments"]


CHUNK = 250  # samples per compiled call (the VM chunk)
BUILD_TIMES = {"compile_s": 0.0}  # per process: the wall time spent building the compiled loops' functions, s
CHUNK_FUNCTIONS: dict = {}  # per process: the chunk functions by what they compute (oldest dropped first)
CHUNK_CACHE = 32
_READINGS: dict = {}  # per process: the sensors' reading functions by their numbers (oldest dropped first)


class CompiledLoopStop(RuntimeError):
    """The compiled path stopped at a sample it does not follow (``sample``, ``reason``): the case runs
    on the per-sample loop."""

    def __init__(self, sample: int, reason: str, clean: bool = False):
        super().__init__(f"sample {sample}: {reason}")
        self.sample, self.reason = int(sample), reason
        self.clean = bool(clean)  # raised before any sample (nothing of the run consumed): go on per sample


def sensor_noise(sensors, n: int):
    """The noise the run's sensors would draw over ``n`` samples, in their order: the encoders' start
    phase (uniform in one count) and a standard normal per reading and sample ``(n, ny)``."""
    rng = sensors.rng
    nw = int(np.sum(sensors.is_speed))
    phase = rng.uniform(0.0, sensors.q_angle, nw) if sensors.q_angle else np.zeros(0)
    return phase, rng.standard_normal((n, len(sensors.names)))


def _sensor_function(sensors, nx: int, dt: float) -> ca.Function:
    """``(x, angle, aq_prev, noise) -> (y, angle_next, aq)``: :class:`~vibctl.loop.sensors.Sensors`'s
    readings of one sample, operation for operation (gain, the encoders' counts differenced, noise)."""
    ny = len(sensors.names)
    isp = np.flatnonzero(sensors.is_speed)
    nw = isp.size if sensors.q_angle else 0
    x, angle, aq_prev, noise = ca.SX.sym("x", nx), ca.SX.sym("angle", nw), ca.SX.sym("aq", nw), ca.SX.sym("n", ny)
    y = x[[int(i) for i in sensors.idx]] * ca.DM(sensors.gain)
    angle_n, aq = angle, aq_prev
    if nw:
        w = y[[int(i) for i in isp]]
        angle_n = angle + w * dt
        q = sensors.q_angle
        aq = ca.floor(angle_n / q) * q
        ys = (aq - aq_prev) / dt
        for j, i in enumerate(isp):
            y[int(i)] = ys[j]
    y = y + ca.DM(sensors.std) * noise
    return ca.Function("loop_sensors", [x, angle, aq_prev, noise], [y, angle_n, aq])


def _command_function(nu: int) -> ca.Function:
    """``(u, inj, lo, hi) -> (u_sent, bad, clipped)``: the injection added, the actuators' range; ``bad``
    where the controller's command is not finite (the per-sample loop then holds the last good one)."""
    u, inj, lo, hi = (ca.SX.sym(n, nu) for n in ("u", "inj", "lo", "hi"))
    bad = ca.sum1(ca.fabs(u) < np.inf) < nu  # (u - u == 0 would be simplified to 1)
    v = u + inj
    clipped = ca.sum1((v < lo) + (v > hi)) > 0
    return ca.Function("loop_command", [u, inj, lo, hi], [ca.fmin(ca.fmax(v, lo), hi), bad, clipped])


def detection_outputs(plant):
    """The plant's outputs as the per-sample event detection evaluates them for its load cells.

    The mill structure's compiled outputs ``(x, u, p, t, c) -> y`` and the plant's numbers ``c``
    (:func:`~vibctl.loop.stepping.structure_function` ``"y"``, the library the detection's
    :func:`~vibctl.loop.stepping.output_call` calls, so the same doubles), or ``(None, None)`` where the
    detection runs the plant's own outputs (``$VIBCTL_PER_PLANT_CODE``, or a structure whose outputs cannot
    take their numbers as an input).
    """
    if per_plant_code():
        return None, None
    return structure_function(plant, "y")


def _load_cell_function(plant, rows, lff_rows):
    """The plant's outputs as the per-sample detection evaluates them for its load cells
    (:func:`detection_outputs`: the same library, so the same doubles) and
    the rows of the forces: ``(function, constants, rows)``, or None where the chunk cannot compute them
    (the plant's own code, no structure function, or forces that read the plant input or the looper
    feedforward's schedule rows, which a chunk's sample holds otherwise than the detection)."""
    if rows is None:
        return None
    f, c = detection_outputs(plant)
    if f is None:
        return None
    rows = [int(r) for r in rows]
    key = ("load_cells_read_u_or_lff", tuple(rows), tuple(int(i) for i in lff_rows))
    if key not in plant.cache:  # the outputs' structure: once per plant and rows (~0.3 ms a run otherwise)
        reads_u = np.array(ca.DM(plant.y.jac_sparsity(0, 1), 1))[rows]  # structural dependence, 0/1
        reads_p = np.array(ca.DM(plant.y.jac_sparsity(0, 2), 1))[rows][:, [int(i) for i in lff_rows]]
        plant.cache[key] = bool(reads_u.any() or reads_p.any())
    if plant.cache[key]:
        return None
    return f, np.asarray(c, dtype=float), rows


def plant_step(plant, dt: float, n_sub: int):
    """The plant's compiled sample step as the per-sample loop calls it (:func:`~vibctl.loop.stepping.step_call`):
    ``(function, constants)``, constants None for the plant's own function."""
    if not per_plant_code():
        f, c = structure_function(plant, "step", dt, n_sub)
        if f is not None:
            return f, c
    return compiled_step(plant, dt, n_sub), None


class SampleSpec:
    """What one sample of the loop is built from besides the controller's program: the plant's step,
    the sensors (their delay), the faults on the readings, the estimator's program and, under field
    conditions, the basic automation's program and the actuation's rows."""

    def __init__(self, plant, dt, n_sub, sensors, faults, est_prog, auto_prog, act, force_rows=None):
        self.plant, self.dt, self.n_sub, self.sensors, self.faults = plant, float(dt), int(n_sub), sensors, faults
        self.est_prog, self.auto_prog, self.act = est_prog, auto_prog, act
        self.field = auto_prog is not None
        self.ny = len(sensors.names)
        self.nw = int(np.sum(sensors.is_speed)) if sensors.q_angle else 0
        self.delay = int(sensors.delay)
        self.nf = len(faults.sensor)
        self.nh = faults.compiled_state_size  # the stuck faults' held readings
        self.ns = len(plant.stands)
        self.na = auto_prog.function.nnz_in(0) if self.field else 0
        # field: the load cells' forces at each sample's start state, outputs of the sample (the detection
        # reads them after the chunk); None: the detection evaluates them itself
        self.forces = _load_cell_function(plant, force_rows, act["looper_ff_rows"]) if self.field else None
        self.nF = len(self.forces[2]) if self.forces is not None else 0
        self.F_set = None  # the event detection's set-up forces, N (the split loop's pre-filter)

    def readings(self) -> ca.Function:
        """``(x, angle, aq_prev, noise, active, held) -> (raw, y, angle_next, aq, held_next)``: the sensors'
        reading of the sample and that reading with the active faults applied (without faults on the
        readings built once per process and sensors' numbers)."""
        key = None
        if not self.nf:
            sn = self.sensors
            key = (self.plant.nx, float(self.dt), float(sn.q_angle or 0.0), self.nw,
                   *(np.asarray(v).tobytes() for v in (sn.idx, sn.gain, sn.std, sn.is_speed)))
            hit = _READINGS.get(key)
            if hit is not None:
                self.readings_key = hit[1]
                return hit[0]
        f = self._readings()
        self.readings_key = hashlib.sha1(f.serialize().encode()).hexdigest()  # what f computes
        if key is not None:
            if len(_READINGS) >= CHUNK_CACHE:
                _READINGS.pop(next(iter(_READINGS)))
            _READINGS[key] = (f, self.readings_key)
        return f

    def _readings(self) -> ca.Function:
        nx = self.plant.nx
        x, angle, aq, noise = ca.SX.sym("x", nx), ca.SX.sym("angle", self.nw), ca.SX.sym("aq", self.nw), \
            ca.SX.sym("n", self.ny)
        active, held = ca.SX.sym("active", self.nf), ca.SX.sym("held", self.nh)
        raw, angle_n, aq_n = _sensor_function(self.sensors, nx, self.dt)(x, angle, aq, noise)
        y, held_n = self.faults.apply_compiled(raw, active, held) if self.nf else (raw, held)
        return ca.Function("loop_readings", [x, angle, aq, noise, active, held], [raw, y, angle_n, aq_n, held_n])


def pre_post(spec: SampleSpec, plant, ctrl_prog):
    """The sample's SX before the filter (``loop_pre``: readings, delay line, faults) and after it
    (``loop_post``: controller, command, automation, actuation) with the sizes of the loop state's parts:
    ``(pre, post, sizes, nxz)``."""
    nx, nu, np_ = plant.nx, plant.nu, plant.np_
    ny, nw, ns, d, nf = spec.ny, spec.nw, spec.ns, spec.delay, spec.nf
    fc = ctrl_prog.function
    ncs = fc.nnz_in(0)
    est_prog = spec.est_prog
    fe = est_prog.function if est_prog is not None else None
    nes = fe.nnz_in(0) if fe is not None else 0
    nxz = fe.nnz_out(1) if fe is not None else 0
    nf_ = ns if spec.field else 0
    sizes = (nx, nu, nw, nw, d * ny, spec.nh, spec.na, nu if spec.field else 0, nf_, nf_, nes, ncs)
    # before the filter
    x, angle, aq_prev, buf = ca.SX.sym("x", nx), ca.SX.sym("angle", nw), ca.SX.sym("aq", nw), ca.SX.sym("buf", d * ny)
    noise, active, held = ca.SX.sym("noise", ny), ca.SX.sym("active", nf), ca.SX.sym("held", spec.nh)
    raw, _, angle_n, aq, _ = spec.readings()(x, angle, aq_prev, noise, ca.DM.zeros(nf), ca.DM.zeros(spec.nh))
    if d:  # the delay line: the reading taken d samples ago (the first one until then)
        y_del, buf_n = buf[:ny], ca.vertcat(buf[ny:], raw)
    else:
        y_del, buf_n = raw, buf
    y, held_n = spec.faults.apply_compiled(y_del, active, held) if nf else (y_del, held)
    pre = ca.Function("loop_pre", [x, angle, aq_prev, buf, noise, active, held], [y, angle_n, aq, buf_n, held_n])
    # after the filter
    ys, xz, info = ca.SX.sym("y", ny), ca.SX.sym("xz", nxz), ca.SX.sym("info", fe.nnz_out(2) if fe is not None else 0)
    u_prev, a_s, u_next, T_next, T_acted, sc = (ca.SX.sym(n, k) for n, k in (
        ("u_prev", nu), ("a", spec.na), ("u_next", nu if spec.field else 0), ("T_next", nf_), ("T_acted", nf_),
        ("sc", ncs)))
    p, skip, lo, hi, inj, ff_true = (ca.SX.sym(n, k) for n, k in (("p", np_), ("skip", 1), ("lo", nu), ("hi", nu),
                                                                 ("inj", nu), ("ff_true", nf_)))
    event_e, rejected = ca.SX(0), ca.SX(0)
    if fe is not None:
        event_e = (1 - (info[0] == 1) + (ca.sum1(ca.fabs(xz) < np.inf) < nxz)) > 0
        rejected = info[1]
        xs, dd = xz[:nx], xz[nx:nx + fc.nnz_in(2)]  # reading-bias states, if any, follow d
    else:
        xs, dd = x, ca.SX.zeros(fc.nnz_in(2))
    held = ca.SX(0)
    if fc.n_in() == 7:  # a field sample: the readings and the automation's torque that acted
        rows = [int(i) for i in getattr(ctrl_prog, "reading_rows", ())]
        sc_n, u, event_c, saturated, held = fc(sc, xs, dd, p, skip, ys[rows] if rows else ca.SX(0, 1), T_acted)
    else:
        sc_n, u, event_c, saturated = fc(sc, xs, dd, p, skip)
    u, bad, clipped = _command_function(nu)(u, inj, lo, hi)
    flags_out = [event_c, event_e, bad, saturated, clipped, rejected, held]
    if spec.field:  # FieldConditions.actuate: the command and the automation's torque one sample late
        a_n, T_cmd, rej_a = spec.auto_prog.function(a_s, ys, p, u)
        iuT, ixI = spec.act["torque_inputs"], spec.act["speed_integrals"]
        add = T_next - x[[int(i) for i in ixI]] - ff_true
        up = ca.vertcat(*[u_next[i] for i in range(nu)])
        for j, i in enumerate(iuT):
            up[int(i)] = up[int(i)] + add[j]
        state_n = [u_next, a_n, u, T_cmd, T_next]
        tail = ca.vertcat(u_next, *flags_out, T_next, up, rej_a)
    else:
        up = u
        state_n = [u]
        tail = ca.vertcat(u, *flags_out)
    post = ca.Function("loop_post", [x, ys, xz, info, u_next, T_next, T_acted, a_s, sc, p, skip, lo, hi, inj, ff_true],
                       [up, ca.vertcat(*state_n), sc_n, tail])
    return pre, post, sizes, nxz


def start_state(spec: SampleSpec, cond, rf: ca.Function, phase, noise0, active0, es0, sc0) -> tuple:
    """The loop state at sample 0 and the first delivered reading: ``(state, y0)``."""
    sensors, plant = spec.sensors, spec.plant
    x0 = cond.x0
    if spec.nw:
        w0 = (x0[sensors.idx] * sensors.gain)[sensors.is_speed]
        angle0 = phase - w0 * sensors.dt
        aq0 = np.floor(angle0 / sensors.q_angle) * sensors.q_angle
    else:
        angle0 = aq0 = np.zeros(0)
    raw0, y0 = (np.asarray(v, dtype=float).ravel() for v in rf(x0, angle0, aq0, noise0, active0,
                                                                  np.zeros(spec.nh))[:2])
    parts0 = [x0, np.zeros(plant.nu), angle0, aq0, np.tile(raw0, spec.delay), np.zeros(spec.nh)]
    if spec.field:
        T0 = spec.act["torque_start"]
        parts0 += [spec.auto_prog.state(), np.zeros(plant.nu), T0, T0]
    return np.concatenate(parts0 + [es0, sc0]), y0


def actuator_rows(actuator_range, P: np.ndarray, nu: int, N: int):
    """The actuators' range per sample ``(lo, hi)``, ``(nu, N)`` each: every sample at once where the range
    offers it (:meth:`~vibctl.loop.envelope.ActuatorRange.rows`), else one call where the schedule changes."""
    if callable(getattr(actuator_range, "rows", None)):
        return actuator_range.rows(P[:, :N])
    lo_all, hi_all = np.empty((nu, N)), np.empty((nu, N))
    starts = np.concatenate([[0], 1 + np.flatnonzero(np.any(P[:, 1:N] != P[:, :N - 1], axis=0)), [N]])
    for j0, j1 in zip(starts[:-1], starts[1:]):
        lo_r, hi_r = actuator_range(P[:, j0])
        lo_all[:, j0:j1], hi_all[:, j0:j1] = lo_r[:, None], hi_r[:, None]
    return lo_all, hi_all


def fault_segments(faults, plant, t: np.ndarray, N: int) -> list:
    """The samples ``[k_a, k_b)`` over which the actuator faults' plant changes stay the same, with them:
    ``[(k_a, k_b, overrides)]`` covering ``0 .. N``."""
    if not faults.actuator:
        return [(0, N, ())]
    ov = [faults.actuator_overrides(plant.mill, float(t[k])) for k in range(N)]
    out, ka = [], 0
    for k in range(1, N + 1):
        if k == N or ov[k] != ov[ka]:
            out.append((ka, k, ov[ka]))
            ka = k
    return out
