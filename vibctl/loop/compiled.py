"""The closed loop compiled: one CasADi function per sample, ``mapaccum`` over chunks, Python between them.

:func:`run_compiled` is the simulator's compiled path (``loop="compiled"``, and ``"auto"`` where it
applies): one sample of the loop of :func:`vibctl.loop.simulate.simulate`'s drawing -- sensors
(the run's seeded noise drawn before the run, in the order the per-sample sensors draw it; the
encoders' count quantization), estimator, controller, the scenario's injection, the actuators'
range and the plant's RK4 substeps -- is one CasADi function

    ``(S_k, noise_k, p_k, t_k, lo_k, hi_k, inj_k, skip_k, flags_k, p_(k-1), t_(k-1)) -> (S_(k+1), outputs_k)``

of the loop state ``S`` (plant state, the command that acted, the encoders' angles, the
estimator's and the controller's state vectors), and its ``mapaccum`` over :data:`CHUNK` samples
is one call from Python.  The heavy parts are the per-sample loop's own native code: the plant's
step of its mill structure (:func:`vibctl.loop.stepping.structure_function`, the plant's numbers an
input: one library per structure) and the filter's one-call sample; CasADi's virtual machine runs
the rest (sensors, the controller's gain law, the command's range), so nothing new is compiled to
C and a study compiles nothing more than its per-sample runs would (:func:`compile_seconds`: the
wall time of building the chunk functions).

The controller and the estimator offer their sample through ``compiled_sample`` (the optional
part of the interfaces, :mod:`vibctl.loop.contracts`): a program object with the CasADi
``function``, its ``state()`` vector and what Python decides.  A chunk ends at the first sample
where Python decides: a new strip configuration of the gain scheduling (``event`` of the
controller's program: its ``decide`` runs in Python, the samples before are kept and the sample
is run again with ``skip``), or what this path does not follow (an estimator restart, a
controller failure): the run then raises :class:`CompiledLoopStop` naming the sample, and the
simulator runs the case on the per-sample loop (never a record that mixes the two).

:func:`unsupported` names why a run cannot take this path (None where it can): field conditions
(the event detection and the basic automation are Python), sensor and actuator faults, a
measurement delay under ideal conditions.
"""
from __future__ import annotations

import hashlib
import time

import casadi as ca
import numpy as np

from vibctl import interrupts
from vibctl.loop.stepping import compiled_step, per_plant_code, structure_function
from vibctl.native.build import BufferedCall

__all__ = ["CHUNK", "LOOPS", "CompiledLoopStop", "unsupported", "run_compiled", "compile_seconds"]

CHUNK = 250  # samples per compiled call
MAPACCUM_BASE = 4  # the chunk as nested mapaccums of 4 (a flat one of 250 takes ~0.1 s to build)
LOOPS = ("auto", "per_sample", "compiled")

_TIMES = {"compile_s": 0.0}
_CHUNKS: dict = {}  # per process: the chunk functions by what they compute (oldest dropped first)
CHUNK_CACHE = 32


class CompiledLoopStop(RuntimeError):
    """The compiled path stopped at a sample it does not follow (``sample``, ``reason``): the case runs
    on the per-sample loop."""

    def __init__(self, sample: int, reason: str, clean: bool = False):
        super().__init__(f"sample {sample}: {reason}")
        self.sample, self.reason = int(sample), reason
        self.clean = bool(clean)  # raised before any sample (nothing of the run consumed): go on per sample


def compile_seconds() -> float:
    """Wall time spent in this process building the compiled loops' functions and libraries, s."""
    return float(_TIMES["compile_s"])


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
    if conditions != "ideal":
        return "field conditions run on the per-sample loop (detection and automation not compiled)"
    if faults.sensor or faults.actuator:
        return "sensor and actuator faults run on the per-sample loop"
    if cond.plant.state_names != cond.model.state_names:
        return "a plant with states the design model does not have (drive-train options) runs on the per-sample loop"
    if sensors.delay:
        return "a measurement delay under ideal conditions runs on the per-sample loop"
    if not callable(getattr(controller, "compiled_sample", None)):
        return f"controller {getattr(controller, 'name', type(controller).__name__)} offers no compiled sample"
    if _defined_in(type(controller), "__call__") is not _defined_in(type(controller), "compiled_sample"):
        # a subclass that changes the Python sample (a probe, a test double) but inherits the compiled
        # one: the compiled sample would not be what the controller does
        return f"controller {type(controller).__name__} overrides its Python sample, not its compiled one"
    if estimator is not None and not callable(getattr(estimator, "compiled_sample", None)):
        return f"estimator {getattr(estimator, 'name', type(estimator).__name__)} offers no compiled sample"
    return None


def _sensor_noise(sensors, n: int):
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
    """``(u, inj, lo, hi) -> (u_sent, bad, clipped)``: the injection added, the actuators' range."""
    u, inj, lo, hi = (ca.SX.sym(n, nu) for n in ("u", "inj", "lo", "hi"))
    bad = ca.sum1(u - u == 0) < nu  # a non-finite command: the per-sample loop holds the last good one
    v = u + inj
    clipped = ca.sum1((v < lo) + (v > hi)) > 0
    return ca.Function("loop_command", [u, inj, lo, hi], [ca.fmin(ca.fmax(v, lo), hi), bad, clipped])


def _plant_step(plant, dt: float, n_sub: int):
    """The plant's compiled sample step as the per-sample loop calls it (:func:`~vibctl.loop.stepping.step_call`):
    ``(function, constants)``, constants None for the plant's own function."""
    if not per_plant_code():
        f, c = structure_function(plant, "step", dt, n_sub)
        if f is not None:
            return f, c
    return compiled_step(plant, dt, n_sub), None


def _loop_function(plant, dt: float, n_sub: int, sensors, ctrl_prog, est_prog):
    """The loop's one-sample MX function (calling the plant's and the filter's native code) and the sizes
    of its state's parts."""
    nx, nu, np_ = plant.nx, plant.nu, plant.np_
    ny = len(sensors.names)
    nw = int(np.sum(sensors.is_speed)) if sensors.q_angle else 0
    fc = ctrl_prog.function
    ncs = fc.nnz_in(0)
    fe = est_prog.function if est_prog is not None else None
    nes = fe.nnz_in(0) if fe is not None else 0
    nflags = fe.nnz_in(6) if fe is not None else 0
    sizes = (nx, nu, nw, nw, nes, ncs)
    S = ca.MX.sym("S", sum(sizes))
    parts, k = [], 0
    for n in sizes:
        parts.append(S[k:k + n])
        k += n
    x, u_prev, angle, aq_prev, se, sc = parts
    noise, p, t = ca.MX.sym("noise", ny), ca.MX.sym("p", np_), ca.MX.sym("t")
    lo, hi, inj, skip = ca.MX.sym("lo", nu), ca.MX.sym("hi", nu), ca.MX.sym("inj", nu), ca.MX.sym("skip")
    flags, p_prev, t_prev = ca.MX.sym("flags", nflags), ca.MX.sym("p_prev", np_), ca.MX.sym("t_prev")
    y, angle_n, aq = _sensor_function(sensors, nx, dt)(x, angle, aq_prev, noise)
    se_n, event_e, rejected = se, ca.MX(0), ca.MX(0)
    if fe is not None:
        se_n, xz, info = fe(se, y, u_prev, p_prev, t_prev, ca.DM.zeros(fe.nnz_in(5)), flags, ca.DM(est_prog.params))
        event_e = (1 - (info[0] == 1) + (ca.sum1(xz - xz == 0) < xz.size1())) > 0
        rejected = info[1]
        xs, d = xz[:nx], xz[nx:nx + fc.nnz_in(2)]  # reading-bias states, if any, follow d
        nxz = fe.nnz_out(1)
    else:
        xz, xs, d, nxz = ca.MX(0, 1), x, ca.MX.zeros(fc.nnz_in(2)), 0
    sc_n, u, event_c, saturated = fc(sc, xs, d, p, skip)
    u, bad, clipped = _command_function(nu)(u, inj, lo, hi)
    fs, c = _plant_step(plant, dt, n_sub)
    x_n = fs(x, u, p, t) if c is None else fs(x, u, p, t, ca.DM(c))
    S_n = ca.vertcat(x_n, u, angle_n, aq, se_n, sc_n)
    outs = ca.vertcat(y, xz, u, event_c, event_e, bad, saturated, clipped, rejected)
    ins = [S, noise, p, t, lo, hi, inj, skip, flags, p_prev, t_prev]
    return ca.Function("loop_sample", ins, [ca.densify(S_n), ca.densify(outs)]), sizes, (ny, nxz)


def _chunk_function(f: ca.Function) -> ca.Function:
    """The ``mapaccum`` over :data:`CHUNK` samples of the loop's sample ``f``.  Its heavy parts (the
    plant's step, the filter's sample) are the per-sample loop's native code, called from CasADi's
    virtual machine; nothing is compiled here."""
    t0 = time.perf_counter()
    g = f.mapaccum("loop_chunk", CHUNK, [0], [0], {"base": MAPACCUM_BASE})
    _TIMES["compile_s"] += time.perf_counter() - t0
    return g


def run_compiled(cond, controller, estimator, ctx, X: np.ndarray, U_inj, actuator_range, dt: float, n_sub: int,
                 sensors, tear=None):
    """The sample loop of :func:`vibctl.loop.simulate.simulate` in compiled chunks, into ``X``.

    Parameters as for the simulator's per-sample loop; ``actuator_range`` the plant's
    :class:`~vibctl.loop.envelope.ActuatorRange`, ``sensors`` the run's
    :class:`~vibctl.loop.sensors.Sensors` (its generator is drawn as the per-sample loop would),
    ``tear`` the run's :meth:`vibctl.loop.faults.StripTear.first` (or None: no gap can tear).
    The controller is reset; the estimator (if any) is reset here.

    Returns
    -------
    ``(xhat_log, step_times, failures, first_error, clipped, figures)`` as the per-sample loop, with
    ``figures``: ``{"chunks", "python_samples", "compile_s"}``.

    Raises
    ------
    CompiledLoopStop : a sample this path does not follow (an estimator restart, a controller failure,
        a strip tearing), or a program not offered: the caller runs the case on the per-sample loop.
    """
    model, plant, t, P = ctx.model, cond.plant, cond.t, cond.P
    N = t.size - 1
    est_prog = None
    xhat_log = None
    if estimator is not None:
        estimator.reset(ctx, sensors.names)
        est_prog = estimator.compiled_sample(ctx)
        if est_prog is None:
            raise CompiledLoopStop(0, f"estimator {estimator.name} offers no compiled sample for this run (its "
                                      "reference path: the ideal default; native=True has one)", clean=True)
        xhat_log = np.full((model.nx, N + 1), np.nan)
    prog = controller.compiled_sample(ctx, estimate=estimator is not None)
    if prog is None:
        raise CompiledLoopStop(0, f"controller {controller.name} offers no compiled sample for this run", clean=True)
    phase, noise = _sensor_noise(sensors, N)
    # the actuators' range per sample: one call where the schedule changes, held in between
    lo_all, hi_all = np.empty((plant.nu, N)), np.empty((plant.nu, N))
    starts = np.concatenate([[0], 1 + np.flatnonzero(np.any(P[:, 1:N] != P[:, :N - 1], axis=0)), [N]])
    for j0, j1 in zip(starts[:-1], starts[1:]):
        lo_r, hi_r = actuator_range(P[:, j0])
        lo_all[:, j0:j1], hi_all[:, j0:j1] = lo_r[:, None], hi_r[:, None]
    inj_all = np.zeros((plant.nu, N)) if U_inj is None else U_inj[:, :N]
    P_prev = np.concatenate([np.zeros((P.shape[0], 1)), P[:, :N - 1]], axis=1)
    t_prev = np.concatenate([[0.0], t[:N - 1]])

    def rows(M):
        """Samples as rows (a chunk's columns are one contiguous slice), padded by the last sample."""
        R = np.ascontiguousarray(np.asarray(M, dtype=float).T)
        return np.concatenate([R, np.repeat(R[-1:], CHUNK, axis=0)]) if R.shape[0] else np.zeros((N + CHUNK, 0))

    seq = [rows(noise.T), rows(P[:, :N]), rows(t[None, :N]), rows(lo_all), rows(hi_all),
           rows(inj_all), None, None, rows(P_prev), rows(t_prev[None, :])]
    # the loop state at sample 0
    x0 = cond.x0
    nw_all = int(np.sum(sensors.is_speed)) if sensors.q_angle else 0
    if nw_all:
        w0 = (x0[sensors.idx] * sensors.gain)[sensors.is_speed]
        angle0 = phase - w0 * sensors.dt
        aq0 = np.floor(angle0 / sensors.q_angle) * sensors.q_angle
    else:
        angle0 = aq0 = np.zeros(0)
    es0 = est_prog.state() if est_prog is not None else np.zeros(0)
    state = np.concatenate([x0, np.zeros(plant.nu), angle0, aq0, es0, prog.state()])
    ny = len(sensors.names)
    cache = {}
    fs, c_plant = _plant_step(plant, dt, n_sub)
    # what the chunk function depends on besides the controller's sample: one key per value, so that
    # a run like an earlier one in this process (a benchmark's repeat, a study's nominal plant) builds nothing
    base_key = (id(fs), None if c_plant is None else hashlib.sha1(c_plant.tobytes()).hexdigest(), float(dt),
                int(n_sub), _sensor_function(sensors, plant.nx, dt).serialize(),
                None if est_prog is None else (est_prog.key, est_prog.params.tobytes()))

    def loop_call(p_):
        key = getattr(p_, "key", None) or hashlib.sha1(p_.function.serialize().encode()).hexdigest()
        if key not in cache:
            full = (base_key, key)
            hit = _CHUNKS.get(full)
            if hit is None:
                f, sizes, (_, nxz) = _loop_function(plant, dt, n_sub, sensors, p_, est_prog)
                hit = (_chunk_function(f), sizes, nxz)
                if len(_CHUNKS) >= CHUNK_CACHE:
                    _CHUNKS.pop(next(iter(_CHUNKS)))
                _CHUNKS[full] = hit
            # the function is shared, its buffers are this run's (concurrent runs of one process)
            cache[key] = (BufferedCall(hit[0]), None, *hit[1:])
        return (*cache[key], p_)

    call, consts, sizes, nxz, _ = loop_call(prog)
    offs = np.cumsum((0,) + sizes)
    skip = np.zeros(N)
    k0 = 0
    clipped = 0
    saturated = 0
    chunks = 0
    python_samples = 0
    step_times = []
    t_loop = time.perf_counter()
    while k0 < N:
        interrupts.check()
        call, consts, sizes, nxz, _ = loop_call(prog)
        n = min(CHUNK, N - k0)

        a = call.args
        a[0][:] = state
        skip_rows = np.concatenate([skip[k0:k0 + n], np.zeros(CHUNK - n)])
        for i, R in enumerate(seq, start=1):
            if i == 7:
                a[i][:] = skip_rows
            elif i == 8:
                if est_prog is not None:
                    a[i][:] = est_prog.flags(CHUNK).ravel()
            else:
                a[i][:] = R[k0:k0 + CHUNK].ravel()
        if consts is not None:
            a[11][:] = consts
        try:
            call()
        except RuntimeError as e:  # CasADi's evaluation failed: this case on the per-sample loop
            raise CompiledLoopStop(k0, f"the compiled chunk from sample {k0} failed ({str(e).splitlines()[0][:120]})") \
                from None
        chunks += 1
        Sx = call.res[0].reshape((-1, CHUNK), order="F")[:, :n]
        O = call.res[1].reshape((-1, CHUNK), order="F")[:, :n]
        iu = ny + nxz
        ev_c, ev_e, bad = O[iu + plant.nu], O[iu + plant.nu + 1], O[iu + plant.nu + 2]
        stop = np.flatnonzero((ev_c > 0) | (ev_e > 0) | (bad > 0))
        xn = Sx[:plant.nx]
        nonfinite = np.flatnonzero(~np.all(np.isfinite(xn), axis=0))
        k_stop = int(stop[0]) if stop.size else n
        k_nf = int(nonfinite[0]) if nonfinite.size else n
        keep = min(k_stop, k_nf + 1)  # a non-finite state is kept (the record is cut there)
        if keep:
            ks = slice(k0, k0 + keep)
            X[:, k0 + 1:k0 + 1 + keep] = xn[:, :keep]
            cond.Y[:, ks] = O[:ny, :keep]
            cond.n_read = k0 + keep
            cond.U[:, ks] = O[iu:iu + plant.nu, :keep]
            if xhat_log is not None:
                xhat_log[:, ks] = O[ny:ny + model.nx, :keep]
            clipped += int(np.sum(O[iu + plant.nu + 4, :keep] > 0))
            saturated += int(np.sum(O[iu + plant.nu + 3, :keep] > 0))
            new_state = Sx[:, keep - 1].copy()
            if est_prog is not None:
                est_prog.advance(new_state[offs[4]:offs[5]], keep, int(np.sum(O[iu + plant.nu + 5, :keep])),
                                 P[:, k0 + keep - 1], float(t[k0 + keep - 1]))
            state = new_state
        if tear is not None and keep:
            hit = tear(X, P, k0 + 1, k0 + 1 + keep)
            if hit is not None:  # the plant's schedule changes there: the case on the per-sample loop
                raise CompiledLoopStop(hit[0], "the strip tears (not followed by the compiled loop)")
        if k_nf < k_stop and k_nf < n:  # the plant left the finite numbers: the per-sample loop stops too
            k0 = N + 1
            break
        k0 += keep
        if k_stop < n:
            k = k0
            if bad[k_stop] > 0:
                raise CompiledLoopStop(k, "the controller's command was not finite")
            if ev_e[k_stop] > 0:
                raise CompiledLoopStop(k, "the estimator restarts (not followed by the compiled loop)")
            # the gain scheduling of sample k in Python, then the sample again with its decision made
            xs = O[ny:ny + model.nx, k_stop] if est_prog is not None else state[:plant.nx]
            prog = prog.decide(state[offs[5]:offs[6]], xs, P[:, k])
            call, consts, sizes, nxz, _ = loop_call(prog)
            state = np.concatenate([state[:offs[5]], prog.state()])
            offs = np.cumsum((0,) + sizes)
            skip[k] = 1.0
            python_samples += 1
    wall = time.perf_counter() - t_loop
    prog.finish(state[offs[5]:offs[6]], saturated)
    n_done = min(k0, N)
    step_times = [wall / max(n_done, 1)] * n_done
    if xhat_log is not None and N >= 1:
        xhat_log[:, N] = xhat_log[:, N - 1]
    cond.finish(N)
    figures = {"chunks": chunks, "python_samples": python_samples}
    return xhat_log, step_times, 0, None, clipped, figures
