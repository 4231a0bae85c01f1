"""Closed-loop simulation of a mill model under a scenario, a controller and an estimator.

The controller runs at a fixed sample time (default 1 ms); between samples the
plant is integrated by compiled CasADi RK4 substeps (``n_sub`` per sample, inputs
held).  Controllers that apply no trim (``none``, ``pi``) without an estimator run
as one CasADi ``mapaccum`` call over the whole record.

The simulator knows controllers and estimators only through their small
interfaces (:mod:`vibctl.controllers.base`, :class:`Estimator`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from .codegen import BufferedCall, compiled
from .controllers.base import Context, Observation
from .model import MillModel
from .params import ParameterError
from .scenarios import Scenario
from .trim import Trim, trim

__all__ = ["SensorModel", "Sensors", "Estimator", "SimResult", "simulate", "check_run_args", "measurement_names",
           "evaluate_outputs", "slack_events"]


@dataclass(frozen=True)
class SensorModel:
    """What a real drive measures, and how well (seeded, documented noise).

    * motor speed from a sin/cos encoder interpolated to ``encoder_counts`` per
      revolution: the count of the (integrated) shaft angle differenced over one
      sample, a speed resolution of ``2 pi / (counts dt)`` (6.0e-3 rad/s at 2**20
      counts and 1 ms, error variance q^2/6), plus white noise ``omega_noise`` (rad/s);
    * motor torque from the measured current: white noise ``torque_noise`` (N m,
      0.25 % of a 4 MN m drive) and a relative gain error ``torque_gain_error``
      (flux / temperature error of the torque-from-current model; default 0);
    * gap tension from looper load cells: ``tension_noise`` relative to the set point;
    * looper angle from its encoder: ``angle_noise`` (rad);
    * ``delay_steps`` whole samples of measurement delay.
    """

    omega_noise: float = 2e-3
    encoder_counts: int = 2**20
    torque_noise: float = 1e4
    tension_noise: float = 0.01
    angle_noise: float = 1e-3
    delay_steps: int = 0
    torque_gain_error: float = 0.0

    def __post_init__(self):
        for n in ("omega_noise", "torque_noise", "tension_noise", "angle_noise"):
            v = getattr(self, n)
            if not (np.isfinite(v) and v >= 0):
                raise ParameterError(f"sensor {n}={v!r} must be finite and >= 0")
        if not (isinstance(self.encoder_counts, int) and self.encoder_counts >= 0):
            raise ParameterError(f"sensor encoder_counts={self.encoder_counts!r} must be an integer >= 0 (0: no quantization)")
        if not (np.isfinite(self.torque_gain_error) and abs(self.torque_gain_error) <= 0.2):
            raise ParameterError(f"sensor torque_gain_error={self.torque_gain_error!r} must be in [-0.2, 0.2]")
        if not (isinstance(self.delay_steps, int) and 0 <= self.delay_steps <= 100):
            raise ParameterError(f"sensor delay_steps={self.delay_steps!r} must be an integer in [0, 100]")


def measurement_names(model: MillModel) -> tuple[str, ...]:
    names = []
    for s in model.stands:
        names += [f"{s}.omega_M", f"{s}.motor_torque"]
    for g in model.mill.gaps:
        names.append(f"{g.name}.tension")
        if g.looper is not None:
            names.append(f"{g.name}.looper_angle")
    return tuple(names)


class Sensors:
    """The sensor readings of one run (stateful: encoder angle, delay line, seeded noise).

    Call it once per sample with the true state; it returns the readings named
    :attr:`names` (see :class:`SensorModel` for what each one models).
    """

    def __init__(self, model: MillModel, sensors: SensorModel, dt: float, rng):
        self.names = measurement_names(model)
        self.idx = np.array([model.index(n) for n in self.names])
        self.dt = dt
        std = []
        kinds = []
        for n in self.names:
            sig = n.split(".")[-1]
            kinds.append(sig)
            if sig == "omega_M":
                std.append(sensors.omega_noise)
            elif sig == "motor_torque":
                std.append(sensors.torque_noise)
            elif sig == "tension":
                std.append(sensors.tension_noise * model.mill.gap(n.split(".")[0]).sigma_ref)
            else:
                std.append(sensors.angle_noise)
        self.std = np.array(std)
        self.is_speed = np.array([k == "omega_M" for k in kinds])
        self.gain = np.where([k == "motor_torque" for k in kinds], 1.0 + sensors.torque_gain_error, 1.0)
        self.q_angle = 2 * np.pi / sensors.encoder_counts if sensors.encoder_counts else 0.0
        self.angle = None  # true encoder angles (rad), integrated from the motor speeds
        self.angle_q_prev = None
        self.rng = rng
        self.buf: list[np.ndarray] = []
        self.delay = sensors.delay_steps

    def _quantize(self, a):
        return np.floor(a / self.q_angle) * self.q_angle if self.q_angle else a

    def __call__(self, x: np.ndarray) -> np.ndarray:
        y = x[self.idx] * self.gain
        if self.q_angle:
            w = y[self.is_speed]
            if self.angle is None:  # start with a random sub-count phase
                self.angle = self.rng.uniform(0.0, self.q_angle, w.size) - w * self.dt
                self.angle_q_prev = self._quantize(self.angle)
            self.angle = self.angle + w * self.dt
            aq = self._quantize(self.angle)
            y[self.is_speed] = (aq - self.angle_q_prev) / self.dt  # backward difference of counts
            self.angle_q_prev = aq
        y = y + self.std * self.rng.standard_normal(y.size)
        self.buf.append(y)
        if len(self.buf) > self.delay + 1:
            self.buf.pop(0)
        return self.buf[0]


class Estimator(Protocol):
    """State estimator interface (e.g. :class:`vibctl.estimation.MillEKF`).

    ``reset(ctx, y_names)`` once; then each sample ``update(y, u_prev, p, t)``
    returns ``(x_hat, d_hat)``: the plant-state estimate and the estimated extra
    load torque per stand (N m, positive braking the roll; or ``None``).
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
        import pandas as pd

        df = pd.DataFrame(self.signals)
        df.insert(0, "t", self.t)
        return df

    def plot(self, signals=("shaft_torque", "omega_L", "motor_torque"), stands=None, ax=None):
        """Plot per-stand signals (one axis per signal) and the gap tensions; returns the figure."""
        from .plotting import plot_result

        return plot_result(self, signals=signals, stands=stands, axes=ax)


BLOCK = 200  # samples per compiled block of the open-loop path


def compiled_step(model: MillModel, dt: float, n_sub: int):
    """The model's sample step compiled to native code (cached per model)."""
    key = ("step_c", float(dt), int(n_sub))
    if key not in model._cache:
        model._cache[key] = compiled(model.step_function(dt, n_sub))
    return model._cache[key]


def _block_function(model: MillModel, dt: float, n_sub: int):
    key = ("block_c", float(dt), int(n_sub))
    if key not in model._cache:
        model._cache[key] = compiled(model.step_function(dt, n_sub).mapaccum("sim_block", BLOCK))
    return model._cache[key]


def _output_block(model: MillModel):
    key = ("ymap_c", BLOCK)
    if key not in model._cache:
        model._cache[key] = BufferedCall(compiled(model.y.map(BLOCK)))
    return model._cache[key]


def _pad(M: np.ndarray, n: int) -> np.ndarray:
    """Columns of ``M`` padded to ``n`` by repeating the last one."""
    return M if M.shape[1] == n else np.concatenate([M, np.repeat(M[:, -1:], n - M.shape[1], axis=1)], axis=1)


def _run_blocks(model: MillModel, dt: float, n_sub: int, x0, P, t, X) -> None:
    """Zero-input run: compiled blocks of ``BLOCK`` samples on bound buffers, into ``X``."""
    N = t.size - 1
    call = model._cache.get(("block_buf", dt, n_sub))
    if call is None:
        call = model._cache[("block_buf", dt, n_sub)] = BufferedCall(_block_function(model, dt, n_sub))
    nb = -(-N // BLOCK)
    Ppad = _pad(P[:, :N], nb * BLOCK)
    tpad = t[0] + dt * np.arange(nb * BLOCK)
    xa, ua, pa, ta = call.args
    xo = call.res[0].reshape((model.nx, BLOCK), order="F")
    ua[:] = 0.0
    xa[:] = x0
    for b in range(nb):
        sl = slice(b * BLOCK, (b + 1) * BLOCK)
        pa[:] = Ppad[:, sl].ravel(order="F")
        ta[:] = tpad[sl]
        call()
        n_keep = min(BLOCK, N - b * BLOCK)
        X[:, 1 + b * BLOCK: 1 + b * BLOCK + n_keep] = xo[:, :n_keep]
        xa[:] = xo[:, -1]
        if not np.all(np.isfinite(xa)):
            X[:, 1 + b * BLOCK + n_keep:] = np.nan
            break


def evaluate_outputs(model: MillModel, X, U, P, t) -> np.ndarray:
    """The model's named outputs at every sample (compiled, in blocks), shape ``(n_y, len(t))``."""
    call = _output_block(model)
    n = t.size
    nb = -(-n // BLOCK)
    Y = np.empty((len(model.output_names), nb * BLOCK))
    Xp, Up, Pp = _pad(X, nb * BLOCK), _pad(U, nb * BLOCK), _pad(P, nb * BLOCK)
    tp = np.concatenate([t, np.full(nb * BLOCK - n, t[-1])])
    yo = call.res[0].reshape((len(model.output_names), BLOCK), order="F")
    for b in range(nb):
        sl = slice(b * BLOCK, (b + 1) * BLOCK)
        call.args[0][:] = Xp[:, sl].ravel(order="F")
        call.args[1][:] = Up[:, sl].ravel(order="F")
        call.args[2][:] = Pp[:, sl].ravel(order="F")
        call.args[3][:] = tp[sl]
        call()
        Y[:, sl] = yo
    return Y[:, :n]


def slack_events(model: MillModel, signals: dict, P: np.ndarray, t: np.ndarray) -> list[dict]:
    """Strip-slack events: tension of an established strip (one that reached half its set point
    since the gap filled, present >= 50 ms) at or below 0.1 % of the set point."""
    events = []
    k = np.arange(t.size)
    dt = float(t[1] - t[0]) if t.size > 1 else 1.0
    for g in model.mill.gaps:
        sig = signals[f"{g.name}.tension"]
        pres = P[model.schedule_index(f"{g.name}.present")] > 0.5
        gap_start = np.maximum.accumulate(np.where(pres, -1, k))  # last sample without strip
        run = np.where(pres, k - gap_start, 0)
        hit = np.maximum.accumulate(np.where(pres & (sig >= 0.5 * g.sigma_ref), k, -1))
        slack = pres & (hit > gap_start) & (run * dt >= 0.05) & (sig <= 1e-3 * g.sigma_ref)
        if slack.any():
            events.append({"event": "strip_slack", "gap": g.name, "t": float(t[np.argmax(slack)])})
    return events


def _zero_input(controller) -> bool:
    return bool(getattr(controller, "zero_input", False))


def _number(name: str, v, unit: str = "") -> float:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a number{' in ' + unit if unit else ''}, got {type(v).__name__} {v!r}")
    return float(v)


def check_run_args(model, scenario, dt: float = 1e-3, n_sub: int = 4, duration: float | None = None,
                   seed: int = 0, x0=None) -> None:
    """Check the arguments of :func:`simulate` before any work (types, ranges, ``x0`` length).

    Raises ``TypeError`` for a wrong type and
    :class:`~vibctl.params.ParameterError` for a value out of range; both name the
    argument and what is expected.
    """
    if not isinstance(model, MillModel):
        raise TypeError(f"model must be a MillModel from vibctl.model.build_model, got {type(model).__name__}")
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario must be a Scenario (vibctl.scenarios.get_scenario or Scenario(...)), "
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
    if x0 is not None:
        try:
            x0 = np.asarray(x0, dtype=float)
        except (TypeError, ValueError):
            raise TypeError(f"x0 must be a vector of {model.nx} numbers (model.state_names), got {x0!r}") from None
        if x0.shape != (model.nx,):
            raise ParameterError(f"x0 has shape {x0.shape}; expected ({model.nx},): one value per model.state_names")
        if not np.all(np.isfinite(x0)):
            raise ParameterError("x0 must be finite")
    scenario.check(model)


def simulate(model: MillModel, scenario: Scenario, controller, estimator=None, dt: float = 1e-3,
             n_sub: int = 4, duration: float | None = None, seed: int = 0,
             sensors: SensorModel | None = None, x0: np.ndarray | None = None) -> SimResult:
    """Run ``controller`` (and ``estimator``) on ``model`` through ``scenario``.

    Parameters
    ----------
    model : plant from :func:`vibctl.model.build_model`.
    scenario : from :func:`vibctl.scenarios.get_scenario`.
    controller : object with the :class:`~vibctl.controllers.base.Controller` interface.
    estimator : optional :class:`Estimator`; the controller then sees its estimate.
    dt : controller sample time in s, in [1e-4, 0.05].
    n_sub : RK4 substeps per sample, in [1, 100].
    duration : run length in s (default: the scenario's), in (0, 600].
    seed : sensor-noise seed.
    sensors : :class:`SensorModel` (default noise levels).
    x0 : initial state (default: the trim of the scenario's first sample).

    Returns
    -------
    SimResult
    """
    check_run_args(model, scenario, dt=dt, n_sub=n_sub, duration=duration, seed=seed, x0=x0)
    if isinstance(controller, str) or not all(hasattr(controller, a) for a in ("reset", "speed_loop", "__call__")):
        raise TypeError(f"controller must be a controller object (name, speed_loop, reset, __call__), got "
                        f"{type(controller).__name__} {controller!r}; for a name use "
                        "vibctl.registry.make_controller(name)")
    sensors = sensors or SensorModel()
    t = scenario.times(dt, duration)
    N = t.size - 1
    P = scenario.schedule(model, t)
    if not controller.speed_loop:
        P[model.schedule_index("speed_loop")] = 0.0
    tr = trim(model, P[:, 0])
    x = tr.x.copy() if x0 is None else np.asarray(x0, dtype=float).copy()
    ctx = Context(model=model, trim=tr, dt=dt)
    controller.reset(ctx)
    step = BufferedCall(compiled_step(model, dt, n_sub))
    sa = step.args
    rng = np.random.default_rng(seed)
    meas = Sensors(model, sensors, dt, rng)
    X = np.full((model.nx, N + 1), np.nan)
    U = np.zeros((model.nu, N + 1))
    X[:, 0] = x
    step_times = []
    failures = 0
    status = "ok"
    t_wall = time.perf_counter()
    xhat_log = None
    if _zero_input(controller) and estimator is None:
        _run_blocks(model, dt, n_sub, x, P, t, X)
    else:
        if estimator is not None:
            estimator.reset(ctx, meas.names)
            xhat_log = np.full((model.nx, N + 1), np.nan)
        u_prev = np.zeros(model.nu)
        for k in range(N):
            y = meas(x)
            d = None
            if estimator is not None:
                xh, d = estimator.update(y, u_prev, P[:, k], t[k])
                xhat_log[:, k] = xh
                xs = xh
            else:
                xs = x
            obs = Observation(t=t[k], x=xs, y=y, y_names=meas.names, p=P[:, k], d=d)
            c0 = time.perf_counter()
            u = np.asarray(controller(obs), dtype=float).ravel()
            step_times.append(time.perf_counter() - c0)
            if u.shape != (model.nu,) or not np.all(np.isfinite(u)):
                failures += 1
                u = np.zeros(model.nu)
            U[:, k] = u
            sa[0][:] = x
            sa[1][:] = u
            sa[2][:] = P[:, k]
            sa[3][0] = t[k]
            step()
            x = step.res[0].copy()
            X[:, k + 1] = x
            u_prev = u
            if not np.all(np.isfinite(x)):
                break
        if xhat_log is not None:
            xhat_log[:, N] = xhat_log[:, N - 1]
    wall = time.perf_counter() - t_wall
    finite = np.all(np.isfinite(X), axis=0)
    if not finite.all():
        last = max(int(np.argmin(finite)), 1)
        status = "non_finite_state"
        X, U, P, t = X[:, :last], U[:, :last], P[:, :last], t[:last]
        if xhat_log is not None:
            xhat_log = xhat_log[:, :last]
    U[:, -1] = U[:, -2] if U.shape[1] > 1 else U[:, -1]
    Y = evaluate_outputs(model, X, U, P, t)
    signals = {n: Y[i] for i, n in enumerate(model.output_names)}
    for i, n in enumerate(model.input_names):
        signals[n] = U[i]
    if xhat_log is not None:
        Yh = evaluate_outputs(model, xhat_log, U, P, t)
        for s in model.stands:
            i = model.output_index(f"{s}.shaft_torque")
            signals[f"{s}.shaft_torque_est"] = Yh[i]
    events = slack_events(model, signals, P, t)
    if status == "ok" and events:
        status = "strip_slack"
    stats = dict(getattr(controller, "stats", lambda: {})())
    failures += int(stats.get("failures", 0))
    fallbacks = int(stats.get("fallbacks", 0))
    if status == "ok" and fallbacks:
        status = "solver_fallback"
    st = np.asarray(step_times) * 1e3
    solver = {
        "step_time_ms_median": float(np.median(st)) if st.size else 0.0,
        "step_time_ms_p95": float(np.percentile(st, 95)) if st.size else 0.0,
        "step_time_ms_max": float(st.max()) if st.size else 0.0,
        "failures": failures,
        "fallbacks": fallbacks,
    }
    solver.update({k: v for k, v in stats.items() if k not in ("failures", "fallbacks")})
    return SimResult(t=t, signals=signals, preset=model.mill.name, scenario=scenario, controller=controller.name,
                     status=status, trim=tr, model=model, step_times_s=np.asarray(step_times), solver=solver,
                     events=events, wall_time_s=wall, sample_time_s=float(dt))
