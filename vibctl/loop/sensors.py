"""What a drive measures: the sensor model and the seeded sensor readings of one run.

:class:`SensorModel` holds the noise levels, encoder resolution, torque gain error
and measurement delay; :class:`Sensors` turns the true plant state into readings
once per sample.  Under ``conditions="field"`` the default is one sample of
measurement delay (:func:`sensor_model`).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from vibctl.plant.model import MillModel
from vibctl.plant.params import ParameterError

__all__ = ["SensorModel", "Sensors", "measurement_names", "sensor_model", "FIELD_DELAY_STEPS", "HMD_LAG_S",
           "HMD_LAG_RANGE_S"]

FIELD_DELAY_STEPS = 1  # samples of measurement delay under conditions="field" (docs/field-conditions.md)
HMD_LAG_S = 0.010  # s: nominal hot-metal-detector lag (what the event detection back-dates by)
HMD_LAG_RANGE_S = (0.005, 0.020)  # s: the lag an optical hot-metal detector shows per event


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
    * ``delay_steps`` whole samples of measurement delay;
    * a strain gauge on each stand's spindle (recorded by the data acquisition, not read by the
      estimator or the controller): the shaft torque plus white noise ``gauge_noise`` (N m),
      undelayed, from its own random stream (:meth:`Sensors.gauge`);
    * the hot-metal detectors of the event detection (:mod:`vibctl.loop.events`): each
      switching of a detector is delivered after a lag drawn uniformly in
      ``[hmd_lag_min_s, hmd_lag_max_s]`` (s, within [0.005, 0.020]) from the run's seeded
      generator, per event; equal bounds give a fixed lag.  Default: the nominal
      :data:`HMD_LAG_S` (10 ms); under ``conditions="field"`` :data:`HMD_LAG_RANGE_S` (5-20 ms).
    """

    omega_noise: float = 2e-3
    encoder_counts: int = 2**20
    torque_noise: float = 1e4
    tension_noise: float = 0.01
    angle_noise: float = 1e-3
    delay_steps: int = 0
    torque_gain_error: float = 0.0
    gauge_noise: float = 2e4
    hmd_lag_min_s: float = HMD_LAG_S
    hmd_lag_max_s: float = HMD_LAG_S

    def __post_init__(self):
        for n in ("omega_noise", "torque_noise", "tension_noise", "angle_noise", "gauge_noise"):
            v = getattr(self, n)
            if not (np.isfinite(v) and v >= 0):
                raise ParameterError(f"sensor {n}={v!r} must be finite and >= 0")
        if not (isinstance(self.encoder_counts, int) and self.encoder_counts >= 0):
            raise ParameterError(f"sensor encoder_counts={self.encoder_counts!r} must be an integer >= 0 (0: no quantization)")
        if not (np.isfinite(self.torque_gain_error) and abs(self.torque_gain_error) <= 0.2):
            raise ParameterError(f"sensor torque_gain_error={self.torque_gain_error!r} must be in [-0.2, 0.2]")
        if not (isinstance(self.delay_steps, int) and 0 <= self.delay_steps <= 100):
            raise ParameterError(f"sensor delay_steps={self.delay_steps!r} must be an integer in [0, 100]")
        lo, hi = HMD_LAG_RANGE_S
        for n in ("hmd_lag_min_s", "hmd_lag_max_s"):
            v = getattr(self, n)
            if not (np.isfinite(v) and lo <= v <= hi):
                raise ParameterError(f"sensor {n}={v!r} out of range; valid [{lo:g}, {hi:g}] s")
        if self.hmd_lag_min_s > self.hmd_lag_max_s:
            raise ParameterError(f"sensor hmd_lag_min_s={self.hmd_lag_min_s!r} must be <= "
                                 f"hmd_lag_max_s={self.hmd_lag_max_s!r} (s)")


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
        self.sensor_model = sensors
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
        self._i_speed = np.flatnonzero(self.is_speed)  # the speed readings' positions (the same entries)
        self.gain = np.where([k == "motor_torque" for k in kinds], 1.0 + sensors.torque_gain_error, 1.0)
        self.q_angle = 2 * np.pi / sensors.encoder_counts if sensors.encoder_counts else 0.0
        self.angle = None  # true encoder angles (rad), integrated from the motor speeds
        self.angle_q_prev = None
        self.rng = rng
        self.buf: list[np.ndarray] = []
        self.delay = sensors.delay_steps
        self.gauge_noise = sensors.gauge_noise

    def _quantize(self, a):
        return np.floor(a / self.q_angle) * self.q_angle if self.q_angle else a

    def __call__(self, x: np.ndarray) -> np.ndarray:
        y = x[self.idx] * self.gain
        if self.q_angle:
            w = y[self._i_speed]
            if self.angle is None:  # start with a random sub-count phase
                self.angle = self.rng.uniform(0.0, self.q_angle, w.size) - w * self.dt
                self.angle_q_prev = self._quantize(self.angle)
            self.angle = self.angle + w * self.dt
            aq = self._quantize(self.angle)
            y[self._i_speed] = (aq - self.angle_q_prev) / self.dt  # backward difference of counts
            self.angle_q_prev = aq
        y = y + self.std * self.rng.standard_normal(y.size)
        self.buf.append(y)
        if len(self.buf) > self.delay + 1:
            self.buf.pop(0)
        return self.buf[0]

    def gauge(self, shaft_torque: np.ndarray, rng) -> np.ndarray:
        """Strain-gauge readings of one stand's shaft torque per sample (N m): ``shaft_torque`` plus
        white noise ``gauge_noise`` drawn from ``rng`` (a stream of its own, so that the readings
        above draw the same noise with or without the gauge)."""
        return shaft_torque + self.gauge_noise * rng.standard_normal(np.shape(shaft_torque))


def sensor_model(conditions: str = "ideal", sensors=None) -> SensorModel:
    """The :class:`SensorModel` of a run.

    Parameters
    ----------
    conditions : ``"ideal"`` (default: no measurement delay) or ``"field"``
        (``FIELD_DELAY_STEPS`` = 1 sample of measurement delay, hot-metal-detector lags drawn in
        :data:`HMD_LAG_RANGE_S` by default).
    sensors : None (the defaults of ``conditions``), a :class:`SensorModel` (used as
        given), or a dict ``NAME -> value`` of :class:`SensorModel` fields changed from
        the defaults of ``conditions`` (values may be strings, as from ``--sensor``).

    Returns
    -------
    SensorModel

    Examples
    --------
    >>> sensor_model("field").delay_steps
    1
    >>> sensor_model("field", {"omega_noise": "0.01"}).omega_noise
    0.01
    """
    if isinstance(sensors, SensorModel):
        return sensors
    if conditions == "field":
        base = SensorModel(delay_steps=FIELD_DELAY_STEPS, hmd_lag_min_s=HMD_LAG_RANGE_S[0],
                           hmd_lag_max_s=HMD_LAG_RANGE_S[1])
    else:
        base = SensorModel()
    if sensors is None:
        return base
    if not isinstance(sensors, dict):
        raise ParameterError(f"sensors={sensors!r} must be a SensorModel or a dict NAME -> value")
    fields = {f.name: f for f in dataclasses.fields(SensorModel)}
    kw = {}
    for k, v in sensors.items():
        if k not in fields:
            raise ParameterError(f"unknown sensor field {k!r}; valid: {', '.join(fields)}")
        try:
            num = float(v)
        except (TypeError, ValueError):
            raise ParameterError(f"sensor {k}={v!r} is not a number") from None
        if fields[k].type in ("int", int):
            if num != int(num):
                raise ParameterError(f"sensor {k}={v!r} must be an integer")
            num = int(num)
        kw[k] = num
    return dataclasses.replace(base, **kw)
