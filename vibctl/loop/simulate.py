"""Closed-loop simulation of a mill model under a scenario, a controller and an estimator.

The controller runs at a fixed sample time (default 1 ms); between samples the
plant is integrated by compiled CasADi RK4 substeps (``n_sub`` per sample, inputs
held).  Controllers that apply no trim (``none``, ``pi``) without an estimator run
as compiled CasADi ``mapaccum`` blocks over the whole record (ideal conditions, no
actuator fault: :func:`vibctl.loop.stepping.run_blocks`).  The plant's compiled functions take
its numbers as an input: every plant of a mill structure (a study's drawn, varied or faulted
plants, the design model itself) runs one native library (:mod:`vibctl.loop.stepping`).

The simulator knows controllers and estimators only through their small
interfaces (:mod:`vibctl.loop.contracts`: :class:`~vibctl.loop.contracts.Controller`,
:class:`~vibctl.loop.contracts.Estimator`).

``conditions="field"`` (docs/field-conditions.md) gives them what a drive has: delayed
readings (:mod:`vibctl.loop.sensors`), one sample of computation delay, the detected
schedule (:mod:`vibctl.loop.events`) and the basic automation run discretely on the
readings (:mod:`vibctl.loop.automation`); ``plant_overrides`` make the plant differ from
the design model and ``faults`` (:mod:`vibctl.loop.faults`) inject sensor and actuator
faults.  The conditions object (:mod:`vibctl.loop.conditions`: ``IdealConditions``,
``FieldConditions``) holds what differs: the boxes marked ``*`` below.

One sample ``k`` of the loop (:func:`_run_samples`)::

    plant state x_k
        |
        v
    sensors* -----> faults* -----> detection* ---------------+   cond.observe(k, x_k)
    (noise, gain,   (sensor        (field: load cells and    |   -> y_k, p_k, T_a(k-1)
     encoder,        faults:        HMDs give p_k; ideal:    |
     delay)          spike, ...)    the true schedule)       v
                                                         estimator    update(y_k, u_(k-1), p_k, t_k,
                                                             |               torque_automation=T_a(k-1))
                                                             |        -> x_hat, d_hat (ideal without
                                                             v           estimator: the true state)
                                                         controller   u_k = controller(Observation)
                                                             |        + the scenario's injection,
                                                             |        clipped to the actuators' range
                                                             |
                                                             v
    plant <------- delay* <------- automation* <-------------+   cond.actuate(k, x_k, y_k, p_k, u_k)
    (RK4, n_sub    (field: u_k,    (field: speed PI, load        -> u_(k-1) (ideal: u_k) and the
     substeps;      T_a(k) held;    feedforward, looper PI          plant input u_(k-1) + T_a(k-1)
     actuator       u_(k-1),        on y_k, p_k, u_k -> T_a(k);     on the torque trims
     faults: lag,   T_a(k-1) act)   ideal: in the plant)
     torque_limit)
        |
        v
    x_(k+1)

The same sample runs compiled (``loop="auto"``, the default, where the run supports it;
:mod:`vibctl.loop.compiled`): sensors (delay line included) -> faults -> estimator -> controller
-> range -> (field: automation, computation delay) -> plant is one CasADi function of the loop
state and the sample's inputs (the run's noise drawn before the run, ``p_k``, ``t_k``, the
injection, the faults' flags), ``mapaccum``-ed over chunks of samples; Python runs only between
chunks, where the gain scheduling decides a new strip configuration (``decide``: the chunk ends
there, the sample runs again with the decision made) and, under field conditions, the event
detection reads the chunk's readings (the chunk ran on the schedule detected ahead; where the
detection gives another one, the chunk is cut there)::

    [S_k, inputs_k ... S_(k+249), inputs_(k+249)] --(one compiled call)--> x, u, y, x_hat per sample
            ^                                                                   |
            +-- Python: detection / an event at sample j? decide, S_j, go on from j <--+

``T_a`` is the basic automation's torque reference per stand (N m); the plant's own speed
PI and load feedforward are opened under field conditions, and the automation's torque
reaches the estimator and the controller as an argument
(:attr:`~vibctl.loop.contracts.Observation.torque_automation`).
"""
from __future__ import annotations

import functools
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from vibctl import interrupts
from vibctl.loop.automation import load_feedforward
from vibctl.loop.compiled import LOOPS, CompiledLoopStop, run_compiled, unsupported
from vibctl.loop.conditions import CONDITION_TYPES, IdealConditions
from vibctl.loop.contracts import Context, Estimator, Observation
from vibctl.loop.faults import Fault, FaultInjector, StripTear, parse_faults
from vibctl.plant.model import MillModel, build_model, model_family
from vibctl.plant.params import ParameterError, apply_overrides
from vibctl.loop.scenarios import Scenario
from vibctl.loop.sensors import SensorModel, Sensors, measurement_names, sensor_model
from vibctl.loop.envelope import ActuatorRange, envelope_events, oscillation_events, span_threaded
from vibctl.loop.stepping import BLOCK, block_function, run_blocks, compiled_step, evaluate_outputs  # noqa: F401 (re-exported)
from vibctl.loop.stepping import check_step_resolves, step_call
from vibctl.plant.trim import Trim

__all__ = ["SensorModel", "Sensors", "Estimator", "SimResult", "simulate", "setup_torque_steps", "check_run_args", "measurement_names",
           "evaluate_outputs", "slack_events", "plant_model", "PLANT_CACHE", "CONDITIONS", "STATUS_SEVERITY", "LOOPS"]

CONDITIONS = tuple(CONDITION_TYPES)  # ("ideal", "field")
# worst first: the status of a run names the worst event that happened
# (a strip break, a fault of the mill, ranks below what a design does about it: the run names the
# harm a design let happen over the break itself)
STATUS_SEVERITY = ("non_finite_state", "roll_reversed", "strip_slack", "tension_out_of_band", "speed_off",
                   "oscillation_growing", "torque_saturated", "command_clipped", "controller_failure", "strip_break", "estimator_restart",
                   "solver_fallback")
# plants with other values kept per design model (plant_model): a drawn plant's model is about 1.4 MB
PLANT_CACHE = 16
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
    readings: dict | None = field(default=None, repr=False)  # as delivered, and the gauges (conditions.readings)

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
        pres, gap_start = span_threaded(model, P, g)
        run = np.where(pres, k - gap_start, 0)
        hit = np.maximum.accumulate(np.where(pres & (sig >= 0.5 * g.sigma_ref), k, -1))
        slack = pres & (hit > gap_start) & (run * dt >= 0.05) & (sig <= 1e-3 * g.sigma_ref)
        if slack.any():
            events.append({"event": "strip_slack", "gap": g.name, "t": float(t[np.argmax(slack)])})
    return events


def _zero_input(controller) -> bool:
    return bool(getattr(controller, "zero_input", False))


def plant_model(model: MillModel, plant_overrides=None) -> MillModel:
    """The simulated plant: ``model`` itself, or the same mill with ``plant_overrides`` applied (cached:
    the last :data:`PLANT_CACHE` plants of ``model``, so that a study of 10^4 drawn plants holds a few).
    A plant whose overrides a :func:`~vibctl.plant.model.model_family` of ``model`` takes is made from its
    equations (what :func:`~vibctl.plant.model.build_model` gives, bit for bit, in a tenth of its time).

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
    cache = model.cache
    if key not in cache:
        order = cache.setdefault("plant_order", [])  # the plants cached on this model, oldest first
        while len(order) >= PLANT_CACHE:
            cache.pop(order.pop(0), None)
        # a drawn plant of a study: made from the family's equations (model_family: as build_model, bit
        # for bit, without running the equations' code again), else built
        fam = model_family(model, plant_overrides)
        plant = fam.plant(plant_overrides) if fam is not None else None
        cache[key] = plant if plant is not None else build_model(apply_overrides(model.mill, plant_overrides))
        order.append(key)
    return cache[key]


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
            calls[ov] = step_call(m, dt, n_sub)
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


def setup_torque_steps(model: MillModel, plant: MillModel, scenario: Scenario, controller, P: np.ndarray,
                       x_ref: np.ndarray) -> np.ndarray | None:
    """The torque trims (N m) that re-set an open loop's motor torque per strip configuration, or None.

    For a scenario with ``setup_torque`` run by a controller without the speed loops (``none``): per
    stand and sample, the set-up rolling torque of the sample's strip configuration less that of the
    first sample's (the trim's), :func:`~vibctl.loop.automation.load_feedforward` of the design model
    ``model`` with the basic automation on.  Added to the command like an injection, it makes the
    constant motor torque of each configuration its own steady torque at the set speed.

    Parameters
    ----------
    model : the design model (its set-up values).
    plant : the plant run (its input layout).
    scenario, controller : the run's.
    P : the plant's schedule per sample, shape ``(np, N + 1)``.
    x_ref : a state vector (the feedforward does not depend on it).

    Returns
    -------
    numpy.ndarray of shape ``(plant.nu, N + 1)``, or None (no ``setup_torque``, or speed loops closed).
    """
    if not scenario.setup_torque or controller.speed_loop:
        return None
    ff = load_feedforward(model, P, x_ref, automation_on=True)
    U = np.zeros((plant.nu, P.shape[1]))
    for i, s in enumerate(model.stands):
        U[plant.input_index(f"{s}.torque_trim")] = ff[i] - ff[i, 0]
    return U


@_one_blas_thread
def simulate(model: MillModel, scenario: Scenario, controller, estimator=None, *, dt: float = 1e-3,
             n_sub: int = 4, duration: float | None = None, seed: int = 0, sensors=None,
             x0: np.ndarray | None = None, conditions: str = "ideal", plant_overrides: dict | None = None,
             faults=(), loop: str = "auto") -> SimResult:
    """Run ``controller`` (and ``estimator``) on the plant through ``scenario``.

    Parameters
    ----------
    model : the design model from :func:`vibctl.plant.model.build_model` (what the controller and
        estimator are designed on and get in their :class:`~vibctl.loop.contracts.Context`).
    scenario : from :func:`vibctl.loop.scenarios.get_scenario`.
    controller : object with the :class:`~vibctl.loop.contracts.Controller` interface.
    estimator : optional :class:`~vibctl.loop.contracts.Estimator`; the controller then sees its estimate.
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
    loop : ``"auto"`` (default: the compiled loop where the run supports it, else the per-sample
        loop), ``"per_sample"`` (one Python iteration per sample) or ``"compiled"`` (the compiled
        loop of :mod:`vibctl.loop.compiled`; a run it does not support is refused).  Either loop
        gives the same record (to rounding); ``solver["loop"]`` names the one used (``"blocks"``,
        ``"compiled"``, ``"per_sample"``) and ``solver["loop_reason"]`` why not the compiled one.

    Returns
    -------
    SimResult
        ``solver`` holds ``step_time_ms_median/p95/p99/max`` (estimator + controller per
        sample), ``overruns``, ``failures``, ``fallbacks``, ``estimator_restarts``,
        ``rejected_measurements``, ``clipped_commands`` and ``faults``; ``status`` names the worst
        event (:data:`STATUS_SEVERITY`) or is ``"ok"``: a non-finite state, the operating-envelope
        checks of :mod:`vibctl.loop.envelope` (a roll turning backwards, a loaded stand off its
        speed, a tension out of its band, a drive held at its torque limit), a slack strip, commands
        beyond the actuators' range (clipped), controller failures, estimator restarts, solver
        fallbacks.  ``events`` lists each with the time it first happened.

    Raises
    ------
    ParameterError : a bad argument, a state-feedback controller under ``field``, or a plant whose fastest
        mode the RK4 substep ``dt / n_sub`` cannot follow (checked once the state went non-finite:
        :func:`vibctl.loop.stepping.check_step_resolves`).

    Notes
    -----
    A scenario's :class:`~vibctl.loop.scenarios.Injection` is added to the controller's command
    every sample before the actuator range and the actuation; the result's input signals
    (``S.torque_trim``, ...) are the commands sent, the injection included.  A run with an
    injection steps sample by sample (no compiled blocks).  A scenario with ``setup_torque`` run
    with the speed loops open adds :func:`setup_torque_steps` the same way.

    The run holds the BLAS libraries to one thread (restored after): their worker threads,
    left busy-waiting by a multi-threaded call in the set-up, would otherwise compete with the
    timed sample loop for the cores.
    """
    check_run_args(model, scenario, dt=dt, n_sub=n_sub, duration=duration, seed=seed, x0=x0, conditions=conditions)
    _check_controller(controller, estimator, conditions)
    fault_list = parse_faults(faults)
    sm = sensor_model(conditions, sensors)
    plant = plant_model(model, plant_overrides)
    t = scenario.times(dt, duration)
    P = scenario.schedule(plant, t)
    meas = Sensors(plant, sm, dt, np.random.default_rng(seed))
    inj = FaultInjector(fault_list, plant, meas.names, t)
    inj.break_strip(plant, P, t)  # a strip break is the plant's schedule: its gap without strip from T0
    tear = StripTear(plant, t)  # a span pulled beyond its strength parts as under a break (checked per sample)
    cond = CONDITION_TYPES[conditions](model, plant, scenario, controller, t, P, meas, inj, seed, x0)
    ctx = Context(model=model, trim=cond.trim, dt=dt, conditions=conditions, meas_delay_steps=sm.delay_steps,
                  comp_delay_steps=cond.comp_delay_steps, sensors=sm, automation=cond.automation)
    controller.reset(ctx)
    step = _stepper(plant, dt, n_sub, inj)
    X = np.full((plant.nx, t.size), np.nan)
    X[:, 0] = cond.x0
    t_wall = time.perf_counter()
    U_inj = None if scenario.injection is None else scenario.injection.matrix(plant, t)
    U_setup = setup_torque_steps(model, plant, scenario, controller, P, cond.trim.x)
    if U_setup is not None:
        U_inj = U_setup if U_inj is None else U_inj + U_setup
    if loop not in LOOPS:
        raise ParameterError(f"loop={loop!r} unknown; valid: {', '.join(LOOPS)}")
    loop_used, loop_reason, loop_figures = "per_sample", None, {}
    if loop != "per_sample" and not (_zero_input(controller) and estimator is None and cond.blocks_allowed()
                                     and U_inj is None):
        loop_reason = unsupported(cond, controller, estimator, meas, inj, conditions)
        if loop_reason is not None and loop == "compiled":
            raise ParameterError(f"loop='compiled' not available for this run: {loop_reason}; use loop='auto'")
    elif loop == "per_sample":
        loop_reason = "loop=per_sample"
    if loop != "per_sample" and _zero_input(controller) and estimator is None and cond.blocks_allowed() \
            and U_inj is None:
        loop_used = "blocks"
        run_blocks(plant, dt, n_sub, cond.x0, P, t, X)
        k_tear = tear.check(X, P, 1, t.size) if tear.any else None
        while k_tear is not None:  # the blocks again from the tear, the strip parted from there on
            run_blocks(plant, dt, n_sub, X[:, k_tear].copy(), P[:, k_tear:], t[k_tear:], X[:, k_tear:])
            k_tear = tear.check(X, P, k_tear + 1, t.size)
        t_read = time.perf_counter()
        cond.observe_states(X)  # the readings the sample loop would have delivered (not in the wall time)
        t_wall += time.perf_counter() - t_read
        interrupts.check()  # a Ctrl-C swallowed inside the compiled blocks
        xhat_log, step_times, failures, first_error, clipped = None, [], 0, None, 0
    else:
        compiled_run = None
        if loop != "per_sample" and loop_reason is None:
            try:
                compiled_run = run_compiled(cond, controller, estimator, ctx, X, U_inj, ActuatorRange(plant), dt,
                                            n_sub, meas, tear=tear.first if tear.any else None, faults=inj,
                                            plant_for=lambda ov: plant_model(plant, dict(ov)), exact_only=loop == "auto")
                loop_used = "compiled"
            except CompiledLoopStop as e:
                if not e.clean:  # the case again on the per-sample loop: never a half-compiled record
                    r = simulate(model, scenario, controller, estimator, dt=dt, n_sub=n_sub, duration=duration,
                                 seed=seed, sensors=sensors, x0=x0, conditions=conditions,
                                 plant_overrides=plant_overrides, faults=faults, loop="per_sample")
                    r.solver["loop_reason"] = f"the compiled loop stopped at sample {e.sample}: {e.reason}"
                    return r
                loop_reason = e.reason  # before any sample: the per-sample loop goes on from here
                if loop == "compiled":
                    raise ParameterError(f"loop='compiled' not available for this run: {e.reason}; "
                                         "use loop='auto'") from None
        if compiled_run is not None:
            xhat_log, step_times, failures, first_error, clipped, loop_figures = compiled_run
        else:
            xhat_log, step_times, failures, first_error, clipped = _run_samples(cond, controller, estimator, ctx,
                                                                                step, X, U_inj, tear)
    wall = time.perf_counter() - t_wall
    # the record: cut at a non-finite state, the outputs evaluated, what the conditions logged
    status_events = []
    finite = np.all(np.isfinite(X), axis=0)
    if not finite.all():
        check_step_resolves(plant, P[:, 0], dt, n_sub)  # an integrator step too long for the plant: refused
        last = max(int(np.argmin(finite)), 1)
        status_events.append("non_finite_state")
        X, P, t = X[:, :last], P[:, :last], t[:last]
        cond.truncate(last)
        if xhat_log is not None:
            xhat_log = xhat_log[:, :last]
    cond.hold_last_input()
    Y = evaluate_outputs(plant, X, cond.U_plant, P, t)
    signals = {n: Y[i] for i, n in enumerate(plant.output_names)}
    for i, n in enumerate(plant.input_names):
        signals[n] = cond.U[i]
    cond.log_signals(signals)
    if xhat_log is not None:
        Yh = evaluate_outputs(model, xhat_log, cond.U, cond.P_seen, t)
        for s in model.stands:
            signals[f"{s}.shaft_torque_est"] = Yh[model.output_index(f"{s}.shaft_torque")]
    events = slack_events(plant, signals, P, t)
    if events:
        status_events.append("strip_slack")
    envelope = envelope_events(plant, cond.trim, signals, P, t)  # the operating envelope (vibctl.loop.envelope)
    events += envelope
    status_events += [e["event"] for e in envelope]
    growing = oscillation_events(plant, signals, t)  # a shaft-torque oscillation growing over the run
    events += growing
    status_events += [e["event"] for e in growing[:1]]
    if clipped:
        status_events.append("command_clipped")
    parted = [*((f, "fault", {}) for f in inj.breaks),
              *((Fault("break", e.stand, float(e.t)), "scenario", {}) for e in scenario.events
                if e.kind == "strip_break"),
              *((Fault("break", g, float(t[k])), "strip_tear", {"sigma_Pa": sig, "sigma_tear_Pa": lim})
                for g, k, sig, lim in tear.tears if k < t.size)]
    breaks = _break_events(parted, cond.record()["detections"], t if cond.name == "ideal" else None)
    if breaks:
        events += breaks
        status_events.append("strip_break")
    status, solver = _summary(status_events, controller, estimator, step_times, failures, first_error, dt,
                              fault_list, {**cond.solver_figures(), "clipped_commands": clipped, "loop": loop_used,
                                           "loop_reason": loop_reason,
                                           **{f"loop_{k}": v for k, v in loop_figures.items()}})
    return SimResult(t=t, signals=signals, preset=plant.mill.name, scenario=scenario, controller=controller.name,
                     status=status, trim=cond.trim, model=plant, step_times_s=np.asarray(step_times), solver=solver,
                     events=events, wall_time_s=wall, conditions=conditions, plant_overrides=dict(plant_overrides or {}),
                     sensors=sm, faults=tuple(str(f) for f in fault_list), **cond.record(),
                     design_model=model, sample_time_s=float(dt), readings=cond.readings(signals))


def _break_events(parted, detections: list, t_true=None) -> list[dict]:
    """``strip_break`` events of the run: per strip break (``parted``: ``(fault, cause, extra)`` of the
    ``break`` faults, the scenario's ``strip_break`` events and the tears, each as a
    :class:`~vibctl.loop.faults.Fault`; ``cause`` ``"fault"``, ``"scenario"`` or ``"strip_tear"``, ``extra``
    the tear's ``sigma_Pa`` and ``sigma_tear_Pa``) ``{"event", "gap", "t", "cause", "t_detected",
    "t_est", "detected_as", **extra}`` (s; the break's time, the detection's first ``strip_break`` or
    ``gap_lost`` of that gap at or after it, its estimated event time and which of the two; None
    where the detection gave none).  ``t_true``: the run's sample times under ideal conditions, where
    the controllers see the true schedule (detected at the break's first sample, as ``schedule``)."""
    out = []
    for f, cause, extra in sorted(parted, key=lambda c: c[0].t0):
        if t_true is not None:
            k = int(np.searchsorted(t_true, f.t0 - 1e-9 * max(1.0, abs(f.t0))))
            tk = float(t_true[min(k, t_true.size - 1)])
            out.append({"event": "strip_break", "gap": f.signal, "t": float(f.t0), "cause": cause, "t_detected": tk,
                        "t_est": tk, "detected_as": "schedule", **extra})
            continue
        det = [e for e in detections if e["signal"] == f"{f.signal}.present" and e["t"] >= f.t0 - 1e-9
               and e["event"] in ("strip_break", "gap_lost")]
        first = min(det, key=lambda e: (e["t"], e["event"] != "strip_break")) if det else None
        out.append({"event": "strip_break", "gap": f.signal, "t": float(f.t0), "cause": cause,
                    "t_detected": None if first is None else first["t"],
                    "t_est": None if first is None else first["t_est"],
                    "detected_as": None if first is None else first["event"], **extra})
    return out


def _check_controller(controller, estimator, conditions: str) -> None:
    """A controller object (not a name), an estimator object or None, and a controller that reads no state when
    run without an estimator under field."""
    if isinstance(controller, str) or not all(hasattr(controller, a) for a in ("reset", "speed_loop", "__call__")):
        raise TypeError(f"controller must be a controller object with the Controller interface of "
                        f"vibctl.loop.contracts (name, speed_loop, reset, __call__), got "
                        f"{type(controller).__name__} {controller!r}; for a name use "
                        "vibctl.registry.make_controller(name)")
    if estimator is not None and (isinstance(estimator, str)
                                  or not all(callable(getattr(estimator, a, None)) for a in ("reset", "update"))):
        raise TypeError(f"estimator must be None or an object with the Estimator interface of vibctl.loop.contracts "
                        f"(reset, update), got {type(estimator).__name__} {estimator!r}; e.g. the second item of "
                        "vibctl.registry.make_controller('lqr-drive+ekf')")
    if conditions == "field" and estimator is None and not getattr(controller, "measurement_only", False):
        name = getattr(controller, "name", type(controller).__name__)
        raise ParameterError(f"{name} reads the true state; under --conditions field use {name}+ekf "
                             "(or a measurement-only controller: none, pi)")


def _run_samples(cond: IdealConditions, controller, estimator, ctx: Context, step, X: np.ndarray,
                 U_inj: np.ndarray | None = None, tear: StripTear | None = None):
    """The sample loop (the module docstring's diagram), into ``X``; stops after a non-finite state.

    Parameters
    ----------
    cond : the run's :class:`~vibctl.loop.conditions.IdealConditions` or
        :class:`~vibctl.loop.conditions.FieldConditions` (observation, actuation, their logs).
    controller, estimator : as for :func:`simulate` (``estimator`` may be None).
    ctx : the run's :class:`~vibctl.loop.contracts.Context`.
    step : ``(t, x, u, p) -> x_next``, the plant over one sample (:func:`_stepper`).
    X : plant state per sample, ``(nx, N + 1)``, column 0 set.
    U_inj : the scenario's injection per input and sample ``(nu, N + 1)``
        (:class:`~vibctl.loop.scenarios.Injection`), added to the controller's command before the
        actuator range and the actuation (None: none).

    Returns
    -------
    xhat_log : the estimator's state estimate per sample ``(nx, N + 1)``, or None without one.
    step_times : estimator + controller wall time per sample, s.
    failures : samples whose command was non-finite, of the wrong shape, or raised.
    first_error : the first exception a controller raised (``"Type: message"``), or None.
    clipped : samples whose command was beyond the actuators' range (:class:`~vibctl.loop.envelope.ActuatorRange`)
        and was clipped to it.
    tear : the run's :class:`~vibctl.loop.faults.StripTear` (checked on each new state; None: never).
    """
    model, t, P = ctx.model, cond.t, cond.P
    N = t.size - 1
    xhat_log = None
    if estimator is not None:
        estimator.reset(ctx, cond.sensors.names)
        xhat_log = np.full((model.nx, N + 1), np.nan)
    y_names = cond.sensors.names
    u_prev = np.zeros(model.nu)  # the controller command applied during the last sample
    u_good = np.zeros(model.nu)
    step_times = []
    failures, first_error, clipped = 0, None, 0
    actuator_range = ActuatorRange(cond.plant)
    x = cond.x0
    for k in range(N):
        interrupts.check()  # a Ctrl-C swallowed by CasADi or by a controller's failure count ends the run
        y, p, T_acted = cond.observe(k, x)  # sensors -> faults -> detection
        t_k, p_true = t[k], P[:, k]
        c0 = time.perf_counter()
        d = None
        if estimator is not None:
            xs, d = estimator.update(y, u_prev, p, t_k, torque_automation=T_acted)
            xhat_log[:, k] = xs
        else:
            xs = cond.state_seen(x)
        obs = Observation(t=t_k, x=xs, y=y, y_names=y_names, p=p, d=d, torque_automation=T_acted,
                          events=cond.events_known(k))
        try:
            u = np.array(controller(obs), dtype=float).ravel()  # a copy: held over the delay
            bad = u.shape != (model.nu,) or not np.isfinite(u).all()
        except Exception as e:  # a failing controller: counted, the last good command held
            bad, first_error = True, first_error or f"{type(e).__name__}: {e}"
        step_times.append(time.perf_counter() - c0)
        if bad:
            failures += 1
            u = u_good.copy()
        lo, hi = actuator_range(p_true)
        if U_inj is not None:  # the command sent: the controller's plus the injection
            u_ctrl, u = u, u + U_inj[:, k]
        if ((u < lo) | (u > hi)).any():  # beyond the actuator: clipped and counted
            clipped += 1
            u = np.clip(u, lo, hi)
        u_good = u if U_inj is None else np.clip(u_ctrl, lo, hi)  # a failure holds the controller's own
        u_prev, u_plant = cond.actuate(k, x, y, p, u)  # delay -> automation
        x = step(t_k, x, u_plant, p_true)  # the plant over the sample
        X[:, k + 1] = x
        if not np.isfinite(x).all():
            break
        if tear is not None and tear.any:
            tear.check(X, P, k + 1)  # a span above its strength parts from sample k + 1 on
    if xhat_log is not None:
        xhat_log[:, N] = xhat_log[:, N - 1]
    cond.finish(N)
    return xhat_log, step_times, failures, first_error, clipped


def _summary(status_events: list, controller, estimator, step_times, sim_failures: int, first_error, dt: float,
             fault_list, figures: dict) -> tuple[str, dict]:
    """The run's status and solver figures (see :func:`simulate`'s Returns).

    Parameters
    ----------
    status_events : events the record showed (``non_finite_state``, ``strip_slack``, the envelope's
        checks of :mod:`vibctl.loop.envelope`, ``command_clipped``).
    controller, estimator : the run's (their optional ``stats()``).
    step_times : estimator + controller wall time per sample, s.
    sim_failures : commands the simulator rejected (non-finite, wrong shape, raised).
    first_error : the first exception a controller raised, or None.
    dt : sample time, s (an overrun is a step longer).
    fault_list : the injected faults.
    figures : the conditions' own figures (:meth:`~vibctl.loop.conditions.IdealConditions.solver_figures`).

    Returns
    -------
    status : the worst event (:data:`STATUS_SEVERITY`) or ``"ok"``.
    solver : dict of figures.
    """
    stats = dict(getattr(controller, "stats", lambda: {})())
    est_stats = dict(getattr(estimator, "stats", lambda: {})()) if estimator is not None else {}
    failures = sim_failures + int(stats.get("failures", 0))  # + the controller's own (handled) solver failures
    fallbacks = int(stats.get("fallbacks", 0))
    restarts = int(est_stats.get("restarts", est_stats.get("estimator_restarts", 0)))
    rejected = int(est_stats.get("rejected_measurements", est_stats.get("rejected", 0)))
    status_events = list(status_events)
    if sim_failures:
        status_events.append("controller_failure")
    if restarts:
        status_events.append("estimator_restart")
    if fallbacks:
        status_events.append("solver_fallback")
    status = min(status_events, key=STATUS_SEVERITY.index) if status_events else "ok"
    st = np.asarray(step_times) * 1e3
    q50, q95, q99 = (float(v) for v in np.percentile(st, (50, 95, 99))) if st.size else (0.0, 0.0, 0.0)  # one sort
    solver = {
        "step_time_ms_median": q50,
        "step_time_ms_p95": q95,
        "step_time_ms_p99": q99,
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
    solver.update(figures)
    solver.update({k: v for k, v in stats.items() if k not in solver})
    return status, solver
