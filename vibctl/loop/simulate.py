"""Closed-loop simulation of a mill model under a scenario, a controller and an estimator.

The controller runs at a fixed sample time (default 1 ms); between samples the
plant is integrated by compiled CasADi RK4 substeps (``n_sub`` per sample, inputs
held).  Controllers that apply no trim (``none``, ``pi``) without an estimator run
as one CasADi ``mapaccum`` call over the whole record.

The simulator knows controllers and estimators only through their small
interfaces (:mod:`vibctl.loop.contracts`, :class:`Estimator`).

``conditions="field"`` (docs/field-conditions.md) gives them what a drive has: delayed
readings (:mod:`vibctl.loop.sensors`), one sample of computation delay, the detected
schedule (:mod:`vibctl.loop.events`) and the basic automation run discretely on the
readings (:mod:`vibctl.loop.automation`); ``plant_overrides`` make the plant differ from
the design model and ``faults`` (:mod:`vibctl.loop.faults`) inject sensor and actuator
faults.
"""
from __future__ import annotations

import functools
import threading
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from vibctl.loop.automation import BasicAutomation, load_feedforward
from vibctl.native.build import BufferedCall, compiled
from vibctl.loop.contracts import Context, Observation
from vibctl.loop.events import EventDetector
from vibctl.loop.faults import FaultInjector, parse_faults
from vibctl.plant.model import MillModel, build_model
from vibctl.plant.params import ParameterError, apply_overrides
from vibctl.loop.scenarios import Scenario
from vibctl.loop.sensors import SensorModel, Sensors, measurement_names, sensor_model
from vibctl.loop.stepping import BLOCK, block_function, run_blocks, compiled_step, evaluate_outputs  # noqa: F401 (re-exported)
from vibctl.plant.trim import Trim, trim

__all__ = ["SensorModel", "Sensors", "Estimator", "SimResult", "simulate", "check_run_args", "measurement_names",
           "evaluate_outputs", "slack_events", "plant_model", "CONDITIONS", "STATUS_SEVERITY"]

CONDITIONS = ("ideal", "field")
# worst first: the status of a run names the worst event that happened
STATUS_SEVERITY = ("non_finite_state", "strip_slack", "controller_failure", "estimator_restart", "solver_fallback")
OVERRUN_SKIP = 10  # the first samples (code loading, caches) do not count as overruns


_BLAS = {"controller": None, "depth": 0, "limit": None, "lock": threading.Lock()}


def _one_blas_thread(fn):
    """Run ``fn`` with the BLAS libraries (numpy's and scipy's OpenBLAS) on one thread.

    A closed-loop run's matrices are small; a multi-threaded BLAS call in its set-up leaves the
    library's worker threads busy-waiting for a while, and on a two-core machine under load they
    took the core from the first ~100 samples of the timed loop (4 ms preemptions).  The limit
    holds while any run is inside (nested and concurrent calls share one), the caller's thread
    counts are restored after; without ``threadpoolctl`` the run is unchanged.
    """

    @functools.wraps(fn)
    def run(*args, **kw):
        b = _BLAS
        with b["lock"]:
            if b["depth"] == 0:
                try:
                    if b["controller"] is None:
                        import scipy.linalg  # noqa: F401  (loads scipy's BLAS, so that it is limited too)
                        from threadpoolctl import ThreadpoolController

                        b["controller"] = ThreadpoolController()
                    b["limit"] = b["controller"].limit(limits=1, user_api="blas")
                except ImportError:  # pragma: no cover - threadpoolctl is a dependency
                    b["limit"] = None
            b["depth"] += 1
        try:
            return fn(*args, **kw)
        finally:
            with b["lock"]:
                b["depth"] -= 1
                if b["depth"] == 0 and b["limit"] is not None:
                    b["limit"].restore_original_limits()
                    b["limit"] = None

    return run


class Estimator(Protocol):
    """State estimator interface (e.g. :class:`vibctl.estimation.ekf.MillEKF`).

    ``reset(ctx, y_names)`` once; then each sample ``update(y, u_prev, p, t)``
    returns ``(x_hat, d_hat)``: the plant-state estimate and the estimated extra
    load torque per stand (N m, positive braking the roll; or ``None``).

    ``u_prev`` is the controller's command that acted on the plant during the last
    sample (under field conditions: the one computed a sample before that).  Under
    field conditions ``y`` is delayed by ``ctx.meas_delay_steps`` samples and may hold
    NaN (a missing reading), ``p`` is the detected schedule, and the basic automation's
    torque (``ctx.automation``, a deterministic function of the readings) adds to the
    torque trim.  An optional ``stats()`` may report ``restarts`` and
    ``rejected_measurements``.
    """

    name: str

    def reset(self, ctx: Context, y_names: tuple) -> None: ...

    def update(self, y: np.ndarray, u_prev: np.ndarray, p: np.ndarray, t: float): ...


@dataclass
class SimResult:
    """A run: sample times ``t`` (s) and named signals in SI units (``STAND.SIGNAL``)."""

    t: np.ndarray
    signals: dict
    preset: str
    scenario: Scenario
    controller: str
    status: str
    trim: Trim
    model: MillModel = field(repr=False)
    step_times_s: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    solver: dict = field(default_factory=dict)
    events: list = field(default_factory=list)
    wall_time_s: float = 0.0
    conditions: str = "ideal"
    overrides: dict = field(default_factory=dict)  # design-model parameter changes (``--set``), for the record
    plant_overrides: dict = field(default_factory=dict)
    sensors: SensorModel | None = None
    faults: tuple = ()
    detections: list = field(default_factory=list)  # field: detected events ``{"event", "signal", "t", "source"}``
    p_detected: np.ndarray | None = field(default=None, repr=False)  # field: detected schedule per sample
    design_model: MillModel | None = field(default=None, repr=False)
    sample_time_s: float | None = None  # the controller sample time (kept for runs cut to one sample)

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.signals[name]
        except KeyError:
            raise KeyError(f"no signal {name!r}; have {', '.join(sorted(self.signals))}") from None

    @property
    def dt(self) -> float:
        """Sample time in s."""
        if self.sample_time_s is not None:
            return float(self.sample_time_s)
        return float(self.t[1] - self.t[0])

    def to_dataframe(self):
        """All signals as a pandas DataFrame indexed by ``t`` (s)."""
        import pandas as pd  # deferred: pandas (~0.7 s) only for tables

        df = pd.DataFrame(self.signals)
        df.insert(0, "t", self.t)
        return df

    def plot(self, signals=("shaft_torque", "omega_L", "motor_torque"), stands=None, ax=None):
        """Plot per-stand signals (one axis per signal) and the gap tensions; returns the figure."""
        from vibctl.reports.plots import plot_result  # deferred: matplotlib; reports sit above the loop

        return plot_result(self, signals=signals, stands=stands, axes=ax)


def slack_events(model: MillModel, signals: dict, P: np.ndarray, t: np.ndarray) -> list[dict]:
    """Strip-slack events: tension of an established strip (one that reached half its set point
    since the gap filled, present >= 50 ms) at or below 0.1 % of the set point.

    Not while a strip end crosses the roll gap of either stand of the span (its load below 1,
    e.g. the tail's transit at tail-out): the emptying stand's spindle unwinds and overspeeds the
    roll, and the span's tension collapsing then is the strip's end, not a slack strip."""
    events = []
    k = np.arange(t.size)
    dt = float(t[1] - t[0]) if t.size > 1 else 1.0
    for g in model.mill.gaps:
        sig = signals[f"{g.name}.tension"]
        ends = ((P[model.schedule_index(f"{g.upstream}.load")] < 1.0 - 1e-9)
                | (P[model.schedule_index(f"{g.downstream}.load")] < 1.0 - 1e-9))
        pres = (P[model.schedule_index(f"{g.name}.present")] > 0.5) & ~ends
        gap_start = np.maximum.accumulate(np.where(pres, -1, k))  # last sample without strip
        run = np.where(pres, k - gap_start, 0)
        hit = np.maximum.accumulate(np.where(pres & (sig >= 0.5 * g.sigma_ref), k, -1))
        slack = pres & (hit > gap_start) & (run * dt >= 0.05) & (sig <= 1e-3 * g.sigma_ref)
        if slack.any():
            events.append({"event": "strip_slack", "gap": g.name, "t": float(t[np.argmax(slack)])})
    return events


def _zero_input(controller) -> bool:
    return bool(getattr(controller, "zero_input", False))


def plant_model(model: MillModel, plant_overrides=None) -> MillModel:
    """The simulated plant: ``model`` itself, or the same mill with ``plant_overrides`` applied (cached).

    Parameters
    ----------
    model : the design model.
    plant_overrides : dict ``NAME -> value`` (names as for ``--set``, e.g. ``{"F3.K": 9.35e6}``) or None.

    Returns
    -------
    MillModel
    """
    if not plant_overrides:
        return model
    if not isinstance(plant_overrides, dict):
        raise ParameterError(f"plant_overrides={plant_overrides!r} must be a dict NAME -> value")
    key = ("plant", tuple(sorted((k, str(v)) for k, v in plant_overrides.items())))
    if key not in model.cache:
        model.cache[key] = build_model(apply_overrides(model.mill, plant_overrides))
    return model.cache[key]


def _number(name: str, v, unit: str = "") -> float:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a number{' in ' + unit if unit else ''}, got {type(v).__name__} {v!r}")
    return float(v)


def check_run_args(model, scenario, dt: float = 1e-3, n_sub: int = 4, duration: float | None = None,
                   seed: int = 0, x0=None, conditions: str = "ideal") -> None:
    """Check the arguments of :func:`simulate` before any work (types, ranges, ``x0`` length).

    Raises ``TypeError`` for a wrong type and
    :class:`~vibctl.plant.params.ParameterError` for a value out of range; both name the
    argument and what is expected.
    """
    if not isinstance(model, MillModel):
        raise TypeError(f"model must be a MillModel from vibctl.plant.model.build_model, got {type(model).__name__}")
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario must be a Scenario (vibctl.loop.scenarios.get_scenario or Scenario(...)), "
                        f"got {type(scenario).__name__} {scenario!r}")
    dt = _number("dt", dt, "s")
    if not (np.isfinite(dt) and 1e-4 <= dt <= 0.05):
        raise ParameterError(f"dt={dt!r} s out of range; valid [1e-4, 0.05] s")
    if not (isinstance(n_sub, (int, np.integer)) and not isinstance(n_sub, bool) and 1 <= n_sub <= 100):
        raise ParameterError(f"n_sub={n_sub!r} out of range; valid integer [1, 100]")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**63:
        raise ParameterError(f"seed={seed!r} must be an integer in [0, 2**63)")
    if duration is not None:
        duration = _number("duration", duration, "s")
        if not (np.isfinite(duration) and 0 < duration <= 600):
            raise ParameterError(f"duration={duration!r} s out of range; valid (0, 600] s")
        if duration < dt:
            raise ParameterError(f"duration={duration:g} s is shorter than one sample (dt={dt:g} s)")
    if conditions not in CONDITIONS:
        raise ParameterError(f"conditions={conditions!r} unknown; valid: {', '.join(CONDITIONS)}")
    if x0 is not None:
        try:
            x0 = np.asarray(x0, dtype=float)
        except (TypeError, ValueError):
            raise TypeError(f"x0 must be a vector of {model.nx} numbers (model.state_names), got {x0!r}") from None
        if x0.shape != (model.nx,):
            raise ParameterError(f"x0 has shape {x0.shape}; expected ({model.nx},): one value per model.state_names")
        if not np.all(np.isfinite(x0)):
            raise ParameterError("x0 must be finite")
    scenario.check_span(dt, duration)
    scenario.check(model)


def _stepper(plant: MillModel, dt: float, n_sub: int, faults: FaultInjector):
    """``(t, x, u, p) -> x_next`` on the plant, switching to the faulted plant while an actuator fault acts."""
    calls = {}

    def get(ov):
        if ov not in calls:
            m = plant if not ov else plant_model(plant, dict(ov))
            calls[ov] = BufferedCall(compiled_step(m, dt, n_sub))
        return calls[ov]

    def step(t, x, u, p):
        c = get(faults.actuator_overrides(plant.mill, t) if faults.actuator else ())
        a = c.args
        a[0][:] = x
        a[1][:] = u
        a[2][:] = p
        a[3][0] = t
        c()
        return c.res[0].copy()

    return step


@_one_blas_thread
def simulate(model: MillModel, scenario: Scenario, controller, estimator=None, *, dt: float = 1e-3,
             n_sub: int = 4, duration: float | None = None, seed: int = 0, sensors=None,
             x0: np.ndarray | None = None, conditions: str = "ideal", plant_overrides: dict | None = None,
             faults=()) -> SimResult:
    """Run ``controller`` (and ``estimator``) on the plant through ``scenario``.

    Parameters
    ----------
    model : the design model from :func:`vibctl.plant.model.build_model` (what the controller and
        estimator are designed on and get in their :class:`~vibctl.loop.contracts.Context`).
    scenario : from :func:`vibctl.loop.scenarios.get_scenario`.
    controller : object with the :class:`~vibctl.loop.contracts.Controller` interface.
    estimator : optional :class:`Estimator`; the controller then sees its estimate.
    dt : controller sample time in s, in [1e-4, 0.05].
    n_sub : RK4 substeps per sample, in [1, 100].
    duration : run length in s (default: the scenario's), in (0, 600].
    seed : sensor-noise seed.
    sensors : :class:`SensorModel`, or a dict of its fields changed from the defaults of
        ``conditions`` (see :func:`vibctl.loop.sensors.sensor_model`), or None (the defaults).
    x0 : initial plant state (default: the plant's trim at the scenario's first sample).
    conditions : ``"ideal"`` (true state and schedule, no delays) or ``"field"`` (see
        docs/field-conditions.md: readings only, 1 sample of measurement and of computation delay, the
        detected schedule, the discrete basic automation of :mod:`vibctl.loop.automation`).
    plant_overrides : dict ``NAME -> value``: the plant is the same preset with these values
        changed (model mismatch; ``model`` stays the design model).
    faults : fault specs ``KIND:SIGNAL@T0[+DURATION][=VALUE]`` or :class:`vibctl.loop.faults.Fault`
        objects (times on the scenario clock).

    Returns
    -------
    SimResult
        ``solver`` holds ``step_time_ms_median/p95/p99/max`` (estimator + controller per
        sample), ``overruns``, ``failures``, ``fallbacks``, ``estimator_restarts``,
        ``rejected_measurements`` and ``faults``; ``status`` names the worst event
        (:data:`STATUS_SEVERITY`) or is ``"ok"``.

    Raises
    ------
    ParameterError : a bad argument, or a state-feedback controller under ``field``.

    Notes
    -----
    The run holds the BLAS libraries to one thread (restored after): their worker threads,
    left busy-waiting by a multi-threaded call in the set-up, would otherwise compete with the
    timed sample loop for the cores.
    """
    check_run_args(model, scenario, dt=dt, n_sub=n_sub, duration=duration, seed=seed, x0=x0, conditions=conditions)
    if isinstance(controller, str) or not all(hasattr(controller, a) for a in ("reset", "speed_loop", "__call__")):
        raise TypeError(f"controller must be a controller object (name, speed_loop, reset, __call__), got "
                        f"{type(controller).__name__} {controller!r}; for a name use "
                        "vibctl.registry.make_controller(name)")
    field_ = conditions == "field"
    if field_ and estimator is None and not getattr(controller, "measurement_only", False):
        name = getattr(controller, "name", type(controller).__name__)
        raise ParameterError(f"{name} reads the true state; under --conditions field use {name}+ekf "
                             "(or a measurement-only controller: none, pi)")
    fault_list = parse_faults(faults)
    sm = sensor_model(conditions, sensors)
    plant = plant_model(model, plant_overrides)
    t = scenario.times(dt, duration)
    N = t.size - 1
    P = scenario.schedule(plant, t)
    i_sl = plant.schedule_index("speed_loop")
    if not controller.speed_loop or field_:
        P[i_sl] = 0.0
    rng = np.random.default_rng(seed)
    meas = Sensors(plant, sm, dt, rng)
    inj = FaultInjector(fault_list, plant, meas.names, t)
    same = not field_ and plant is model  # the design model's trim is the plant's
    tr_plant = trim(plant, P[:, 0]) if (x0 is None or same) else None
    x = tr_plant.x.copy() if x0 is None else np.asarray(x0, dtype=float).copy()
    det = auto = None
    P_obs = P
    if field_:
        det = EventDetector(model, dt, delay_steps=sm.delay_steps, rng=np.random.default_rng([seed, 1]))
        i_force = [plant.output_index(f"{s}.rolling_force") for s in plant.stands]
        i_ref = [plant.schedule_index(f"{s}.omega_ref") for s in plant.stands]
        y_call = BufferedCall(compiled(plant.y))
        P_obs = np.zeros((model.np_, N + 1))
    # the design model's view of the initial configuration (field: detected from the first readings)
    if field_:
        y_call.args[0][:], y_call.args[1][:], y_call.args[2][:], y_call.args[3][0] = x, 0.0, P[:, 0], t[0]
        y_call()
        det.sense(y_call.res[0][i_force], P[:, 0])
        det0 = EventDetector(model, dt, delay_steps=sm.delay_steps, rng=np.random.default_rng([seed, 2]))
        det0.sense(y_call.res[0][i_force], P[:, 0])
        p_ctx = det0.update(t[0], x[meas.idx], meas.names, P[i_ref, 0], float(controller.speed_loop))
    else:
        p_ctx = scenario.schedule(model, t[:1])[:, 0] if plant is not model else P[:, 0]
        if plant is not model and not controller.speed_loop:
            p_ctx[i_sl] = 0.0
    tr = tr_plant if same else trim(model, p_ctx)
    if field_:
        auto = BasicAutomation(model, tr, dt, meas.names, speed_loop=controller.speed_loop)
        ff_true = load_feedforward(plant, P, x)  # the plant's built-in feedforward, replaced by the automation's
        iuT = np.array([plant.input_index(f"{s}.torque_trim") for s in plant.stands])
        ixI = np.array([plant.index(f"{s}.speed_int") for s in plant.stands])
        det_first = True
    ctx = Context(model=model, trim=tr, dt=dt, conditions=conditions, meas_delay_steps=sm.delay_steps,
                  comp_delay_steps=1 if field_ else 0, sensors=sm, automation=auto)
    controller.reset(ctx)
    step = _stepper(plant, dt, n_sub, inj)
    X = np.full((plant.nx, N + 1), np.nan)
    U = np.zeros((plant.nu, N + 1))  # the controller's command as applied (after the computation delay)
    U_plant = U if not field_ else np.zeros((plant.nu, N + 1))  # + the discrete automation
    T_auto_log = np.zeros((len(plant.stands), N + 1)) if field_ else None
    X[:, 0] = x
    step_times = []
    failures = 0
    first_error = None
    t_wall = time.perf_counter()
    xhat_log = None
    nan_x = np.full(model.nx, np.nan)
    if _zero_input(controller) and estimator is None and not field_ and not inj.actuator:
        run_blocks(plant, dt, n_sub, x, P, t, X)
    else:
        if estimator is not None:
            estimator.reset(ctx, meas.names)
            xhat_log = np.full((model.nx, N + 1), np.nan)
        u_prev = np.zeros(model.nu)  # the controller command applied during the last sample
        u_good = np.zeros(model.nu)
        u_next = np.zeros(model.nu)  # field: computed now, applied next sample
        T_next = auto.torque_reference_trim.copy() if field_ else None
        for k in range(N):
            y = inj.apply(meas(x), t[k])
            if field_:
                if not det_first:
                    y_call.args[0][:], y_call.args[1][:] = x, U_plant[:, k - 1]
                    y_call.args[2][:], y_call.args[3][0] = P[:, k], t[k]
                    y_call()
                    det.sense(y_call.res[0][i_force], P[:, k])
                det_first = False
                p_k = det.update(t[k], y, meas.names, P[i_ref, k], float(controller.speed_loop))
                P_obs[:, k] = p_k
                auto.applied = T_auto_log[:, k - 1] if k else auto.torque_reference_trim
            else:
                p_k = P[:, k]
            c0 = time.perf_counter()
            d = None
            if estimator is not None:
                xs, d = estimator.update(y, u_prev, p_k, t[k])
                xhat_log[:, k] = xs
            else:
                xs = nan_x if field_ else x
            obs = Observation(t=t[k], x=xs, y=y, y_names=meas.names, p=p_k, d=d)
            try:
                u = np.array(controller(obs), dtype=float).ravel()  # a copy: held over the delay
                bad = u.shape != (model.nu,) or not np.all(np.isfinite(u))
            except Exception as e:  # a failing controller: counted, the last good command held
                bad, first_error = True, first_error or f"{type(e).__name__}: {e}"
            step_times.append(time.perf_counter() - c0)
            if bad:
                failures += 1
                u = u_good.copy()
            u_good = u
            if field_:
                T_cmd = auto(y, p_k, u)
                U[:, k], u_next = u_next, u
                T_auto_log[:, k], T_next = T_next, T_cmd
                up = U[:, k].copy()
                up[iuT] += T_auto_log[:, k] - x[ixI] - ff_true[:, k]  # plant PI opened, its feedforward replaced
                U_plant[:, k] = up
            else:
                U[:, k] = u
            x = step(t[k], x, U_plant[:, k], P[:, k])
            X[:, k + 1] = x
            u_prev = U[:, k]
            if not np.all(np.isfinite(x)):
                break
        if xhat_log is not None:
            xhat_log[:, N] = xhat_log[:, N - 1]
        if field_:
            P_obs[:, N] = P_obs[:, N - 1]
            T_auto_log[:, N] = T_auto_log[:, N - 1]
    wall = time.perf_counter() - t_wall
    finite = np.all(np.isfinite(X), axis=0)
    status_events = []
    if not finite.all():
        last = max(int(np.argmin(finite)), 1)
        status_events.append("non_finite_state")
        X, U, U_plant, P, t = X[:, :last], U[:, :last], U_plant[:, :last], P[:, :last], t[:last]
        if xhat_log is not None:
            xhat_log = xhat_log[:, :last]
        if field_:
            P_obs, T_auto_log = P_obs[:, :last], T_auto_log[:, :last]
    for A in {id(U): U, id(U_plant): U_plant}.values():
        A[:, -1] = A[:, -2] if A.shape[1] > 1 else A[:, -1]
    Y = evaluate_outputs(plant, X, U_plant, P, t)
    signals = {n: Y[i] for i, n in enumerate(plant.output_names)}
    for i, n in enumerate(plant.input_names):
        signals[n] = U[i]
    if field_:
        for i, s in enumerate(plant.stands):
            signals[f"{s}.automation_torque"] = T_auto_log[i]
    if xhat_log is not None:
        Yh = evaluate_outputs(model, xhat_log, U, P_obs if field_ else P, t)
        for s in model.stands:
            signals[f"{s}.shaft_torque_est"] = Yh[model.output_index(f"{s}.shaft_torque")]
    events = slack_events(plant, signals, P, t)
    if events:
        status_events.append("strip_slack")
    stats = dict(getattr(controller, "stats", lambda: {})())
    est_stats = dict(getattr(estimator, "stats", lambda: {})()) if estimator is not None else {}
    sim_failures = failures  # non-finite / wrong-shape commands and exceptions seen by the simulator
    failures += int(stats.get("failures", 0))  # + the controller's own (handled) solver failures
    fallbacks = int(stats.get("fallbacks", 0))
    restarts = int(est_stats.get("restarts", est_stats.get("estimator_restarts", 0)))
    rejected = int(est_stats.get("rejected_measurements", est_stats.get("rejected", 0)))
    if sim_failures:
        status_events.append("controller_failure")
    if restarts:
        status_events.append("estimator_restart")
    if fallbacks:
        status_events.append("solver_fallback")
    status = min(status_events, key=STATUS_SEVERITY.index) if status_events else "ok"
    st = np.asarray(step_times) * 1e3
    q = (lambda v: float(np.percentile(st, v)) if st.size else 0.0)
    solver = {
        "step_time_ms_median": q(50),
        "step_time_ms_p95": q(95),
        "step_time_ms_p99": q(99),
        "step_time_ms_max": float(st.max()) if st.size else 0.0,
        "overruns": int(np.sum(st[OVERRUN_SKIP:] > dt * 1e3)),
        "failures": failures,
        "controller_failures": sim_failures,
        "fallbacks": fallbacks,
        "estimator_restarts": restarts,
        "rejected_measurements": rejected,
        "faults": [str(f) for f in fault_list],
    }
    if first_error:
        solver["controller_error"] = first_error
    if auto is not None:
        solver["automation_rejected"] = auto.rejected
    solver.update({k: v for k, v in stats.items() if k not in solver})
    return SimResult(t=t, signals=signals, preset=plant.mill.name, scenario=scenario, controller=controller.name,
                     status=status, trim=tr, model=plant, step_times_s=np.asarray(step_times), solver=solver,
                     events=events, wall_time_s=wall, conditions=conditions, plant_overrides=dict(plant_overrides or {}),
                     sensors=sm, faults=tuple(str(f) for f in fault_list),
                     detections=list(det.events) if det else [], p_detected=P_obs if field_ else None,
                     design_model=model, sample_time_s=float(dt))
