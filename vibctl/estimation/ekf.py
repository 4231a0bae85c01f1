"""Shaft-torque estimation: an extended Kalman filter with load-torque disturbance states.

A real drive measures motor speed (encoder) and motor torque (from the current),
in a mill also gap tension and looper angle (:func:`vibctl.loop.simulate.measurement_names`);
shaft torque and roll speed are not measured.  :class:`MillEKF` estimates every
plant state of a :class:`~vibctl.plant.model.MillModel` plus one load-torque
disturbance ``d_S`` (N m) per stand, so that any state-feedback controller runs
on measurements: ``simulate(model, scenario, controller, estimator=MillEKF())``.

**Model.** The augmented state is ``z = [x; d]`` with the plant states ``x`` (in
``model.state_names`` order) and ``d = [d_S for S in model.stands]``.  The
disturbance enters each roll equation additively::

    J_L dw_L/dt = T_ML - (T_L + d) - C_L w_L        (f_aug = f + E d, E = -1/J_L in the w_L rows)
    d_{k+1}     = d_k + w_k                          (random walk)

``d`` is the extra load torque the model misses (true load torque = model load
torque + d), positive braking: the convention of ``Observation.d`` that the
LQR and NMPC feedforwards use (:mod:`vibctl.controllers.lqr`).  The prediction
model runs with the excitation switched OFF (schedule entry ``excitation``
forced to 0 inside the compiled function): the spindle-tooth modulation of the
rolling force and the tension ripple are unknown to a real drive and ``d``
absorbs them; the motor-torque ripple (motor side) is covered by process noise
on ``w_M``.  The prediction is ``n_sub`` classic RK4 substeps of ``f_aug`` over
one sample with the inputs and schedule held (as in the plant), tensions
clipped at zero (as in :meth:`MillModel.step_function`); its Jacobian
``F = d z_{k+1} / d z_k`` is CasADi's exact derivative of that discrete map.
Both come from one compiled function (:func:`vibctl.native.build.compiled`) called
through a zero-copy CasADi function buffer.  The measurements are states, so
``H`` is a 0/1 selection matrix.  One RK4 step per 1 ms sample is enough: 2 and
4 substeps change the shaft-torque estimate by < 1e-4 of its error.

**Torque-reading bias** (``EKFTuning.torque_bias_rw > 0``, off by default): one more state
``b_S`` (N m) per motor-torque reading, appended after ``d``; the reading is ``T_M + b`` and the
prediction holds ``b`` (a random walk).  A gain error ``g`` of the torque-from-current model
reads ``g T_M`` too much; without ``b`` the filter takes it for load.  ``b`` is told from ``d``
because the current loop ties ``T_M`` to the torque reference the filter knows; on csp-f2-f4 under
field conditions a +5 % gain error is estimated within 4 % of ``g T_M`` after 3 s
(docs/output-feedback.md "The torque reading's bias state").  The C export refuses it.

**Filter** (:class:`DriveEKF`, a filterpy ``ExtendedKalmanFilter``; textbook
symbols ``x, P, F, H, Q, R, K, S, y``)::

    predict:  x = phi(x, u, p, t),   F = dphi/dx,   P = F P F' + Q
    update:   S = H P H' + R,  K = P H' S^-1,  y = z - H x,  x = x + K y,
              P = (I - K H) P (I - K H)' + K R K'          (Joseph form)

``nis = y' S^-1 y`` is kept for consistency checks.  Measurements that are not
finite (sensor dropout) are left out of that sample's update.  Readings must
have shape ``(m,)`` or ``(m, 1)``: filterpy's generic update broadcasts a flat
``(m,)`` reading against the ``(m, 1)`` prediction into an ``(m, m)`` residual
and silently returns an ``(n, m)`` "state"; here the boundary reshapes, and a
wrong size raises :class:`~vibctl.plant.params.ParameterError`.

**Measurement noise R** (diagonal, from the :class:`~vibctl.loop.simulate.SensorModel`):
motor speed ``omega_noise**2 + q**2 / 12`` with the encoder quantum
``q = 2 pi / (encoder_counts dt)`` (uniform rounding error; 2.64e-3 rad/s std
with the defaults); motor torque ``torque_noise**2`` (1e4 N m); tension
``(tension_noise sigma_ref)**2``; looper angle ``angle_noise**2``.

**Process noise Q** (diagonal; standard deviations per 1 ms sample, scaled by
``dt / 1 ms`` in variance for other sample times; ``T_nom = P R mu(w_r)`` is the
stand's nominal rolling torque; fields of :class:`EKFTuning`):

* ``d``: ``max(load_rw_gain r_S 1 ms, load_rw_floor T_nom)``.  ``r_S``
  (:func:`expected_load_rate`) is the rms rate of change of the load torque the
  excitation-free model misses, from the stand's documented excitation (tooth
  modulation ``kappa``, tension ripples ``zeta_B``, ``zeta_F``); it matches the
  simulated one (1.32e-3 vs 1.33e-3 T_nom per ms on csp-f3, 1.68e-3 vs 1.69e-3
  on F3 of csp-f2-f4).  ``load_rw_gain = 20``: a random walk follows the
  17 Hz tooth lines only with a phase lag, and the lag decides whether a
  feedforward of ``d`` helps.  Lag of ``d_hat`` at 16.8 / 18.4 Hz on csp-f2-f4
  ``steady`` (``pi``), and F3 oscillation after ``tail-out`` under
  ``LQRDrive`` + EKF as a fraction of ``pi`` (LQRDrive of 2026-12-12; state
  feedback, which has no ``d``: 0.27; the EKF with its ``d`` withheld: 0.27):
  gain 1.5: 62 / 69 deg, 0.47 (the feedforward adds to the oscillation);
  gain 10: 32 / 37 deg, 0.31; gain 20: 25 / 29 deg, 0.27; gain 80: 14 / 20 deg,
  0.23.  20 is the smallest gain with a lag <= 30 deg (a feedforward then
  cancels about half of a line); its shaft-torque error stays well inside the
  2 % target (F3 of csp-f2-f4 / csp-f3: 0.40 % / 0.60 %; gain 1.5: 0.26 % /
  0.53 %; gain 80: 0.57 % / 1.0 %); the price is a wide-band ``d_hat`` (noise about 3 % of T_nom rms at
  gain 20, 9 % at gain 80: filter it to the band you use) and a conservative
  covariance of the load-side states (NEES below its chi-square band on the
  real plant, NIS inside).  Gain 1.5 is the value where the NEES is
  consistent on the real plant.  The floor ``1e-4 T_nom`` (about 0.1 T_nom/s
  of drift) serves stands without excitation data.
* ``w_M``: ``motor_torque_noise T_nom dt / J_M`` with the default
  ``max(xi / sqrt(2), 2e-3)``: the 1 % air-gap torque ripple at 300 Hz the
  model does not know (rms ``xi / sqrt(2)``, per sample 8.6e-4 rad/s of speed
  change on F3) as a white motor-side torque; the floor stands for
  unmodelled motor-side torques of stands without ripple data.
* ``w_L`` (1e-5 rad/s): only the within-sample change of the true load torque,
  ``dd/dt dt^2 / (2 J_L) < 1e-5`` rad/s; the load uncertainty is in ``d``.
* twist (1e-7 rad, about 1 N m of shaft torque): a kinematic integral of the
  speeds, exact up to the RK4 error.
* motor torque (1e-4 T_nom) and speed integrator (1e-5 T_nom): the current
  loop and the speed PI are modelled exactly (the PI is basic automation in the
  plant); the floors keep ``P`` positive definite.
* tension (1e-5 sigma_ref), looper angle / rate / integrator (1e-6 rad,
  1e-5 rad/s, 1e-6 m/s): mass flow and looper dynamics are exact once the
  roll speeds are known.

**Initial covariance P0** (standard deviations): twist 20 % of the nominal
twist ``T_nom / K``, roll speed 1 %, motor speed 0.1 %, motor torque 1 %, speed
integrator 2 % of ``T_nom``, ``d`` 5 % of ``T_nom``, tension 5 % of its set
point, looper angle and rate 0.02 rad (/s), looper integrator 0.01 m/s.

**Consistency** (:func:`consistency_runs`, 20 seeds, initial errors drawn from
``P0``): with the filter's own assumptions true (``truth="model"``, tuning
``load_rw_gain=1.5`` so that the truth's random walk stays physical) the
ensemble NEES and NIS lie in their two-sided 95 % chi-square bands at about
95 % of the samples, which checks the Jacobian, the Joseph update and the
noise bookkeeping; on the real plant the NIS stays in its band and the NEES
below the band's upper end (the filter is never overconfident); the
``load_rw_gain=1.5`` tuning puts the real-plant NEES inside the band too.
``vibctl.bench.ekf.ekf_study()`` prints every figure.

Examples
--------
>>> from vibctl.plant.presets import load_preset
>>> from vibctl.plant.model import build_model
>>> from vibctl.loop.scenarios import get_scenario
>>> from vibctl.controllers import SpeedPI
>>> from vibctl.loop.simulate import simulate
>>> m = build_model(load_preset("csp-f3"))
>>> r = simulate(m, get_scenario("steady"), SpeedPI(), estimator=MillEKF(), duration=0.5)
>>> err = r["F3.shaft_torque_est"][200:] - r["F3.shaft_torque"][200:]
>>> bool(np.sqrt(np.mean(err**2)) < 0.02 * np.mean(r["F3.shaft_torque"][200:]))
True
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields

import casadi as ca
import numpy as np
import scipy.stats
from filterpy.kalman import ExtendedKalmanFilter

from vibctl.native.build import compiled
from vibctl.loop.contracts import Context
from vibctl.estimation.ekf_numerics import (SampleLayout, augmented_rhs, augmented_step_function, bias_step_function,
                                            ekf_sample, lower_index)
from vibctl.plant.model import MillModel, stand_tensions
from vibctl.plant.params import ParameterError
from vibctl.loop.sensors import SensorModel
from vibctl.loop.sensors import Sensors
from vibctl.loop.stepping import compiled_step
from vibctl.plant.trim import trim as _trim, trim as solve_trim, TrimError
from vibctl.native.build import cflags, native_library
from vibctl.estimation.ekf_numerics import load_feedforward_function
from vibctl.loop.automation import load_feedforward
from vibctl.native.calls import NativeFunction

__all__ = [
    "EKFTuning",
    "DriveEKF",
    "MillEKF",
    "EKFSampleProgram",
    "EKFExportDescription",
    "augmented_rhs",
    "augmented_step",
    "augmented_step_function",
    "measurement_noise",
    "process_noise",
    "initial_covariance",
    "nominal_torques",
    "expected_load_rate",
    "torque_bias_stands",
    "ConsistencyResult",
    "consistency_runs",
]

DT_REF = 1e-3  # s: the sample time the per-sample tuning values refer to
GATE_MS_RATE = 0.02  # per sample: the innovation gate's running mean square (about 50 samples)
_ndarray = np.ndarray


@dataclass(frozen=True)
class EKFTuning:
    """Process noise and initial uncertainty of :class:`MillEKF` (see the module docstring).

    Values are standard deviations; the per-sample ones refer to a 1 ms sample.
    ``T_nom`` is a stand's nominal rolling torque (:func:`nominal_torques`).

    Parameters
    ----------
    load_rw : random-walk increment of ``d`` per sample / T_nom (1), the same for
        every stand; ``None`` (default) derives it per stand:
        ``max(load_rw_gain r_S 1 ms, load_rw_floor T_nom)`` with ``r_S`` from
        :func:`expected_load_rate`.
    load_rw_gain : multiple of the expected load-torque rate (1); 20 keeps the lag
        of ``d_hat`` at the tooth lines <= 30 deg, 1.5 makes the NEES consistent
        on the real plant (module docstring).
    load_rw_floor : floor of the derived increment / T_nom (1).
    motor_torque_noise : unmodelled motor-side torque rms / T_nom (1); ``None``
        uses ``max(xi / sqrt(2), motor_torque_floor)`` per stand.
    motor_torque_floor : floor of the default ``motor_torque_noise`` (1).
    roll_speed : roll-speed process noise per sample (rad/s).
    twist : twist process noise per sample (rad).
    actuator : motor-torque state noise per sample / T_nom (1).
    speed_int : speed-integrator noise per sample / T_nom (1).
    tension : tension noise per sample / sigma_ref (1).
    looper_angle, looper_rate, looper_int : per sample (rad, rad/s, m/s).
    p0_twist : initial twist std / nominal twist T_nom / K (1).
    p0_omega_M, p0_omega_L : initial speed std / speed set point (1).
    p0_motor_torque, p0_speed_int, p0_load : initial std / T_nom (1).
    p0_tension : initial std / sigma_ref (1).
    p0_looper_angle, p0_looper_rate, p0_looper_int : initial std (rad, rad/s, m/s).
    torque_reading_scale : multiple of the sensor's torque noise taken as the motor-torque
        readings' standard deviation (1), in (0, inf).
    torque_bias_rw : random-walk increment per sample / T_nom (1) of a bias state per
        motor-torque reading (``y = T_M + b``: a gain error ``g`` of the torque-from-current
        model reads ``g T_M`` too much, which the bias takes instead of ``d``); 0 (default)
        leaves the bias states out (:func:`torque_bias_stands`).
    p0_torque_bias : initial std of the bias / T_nom (1); 0.05 covers a 5 % gain error at
        nominal torque.
    """

    load_rw: float | None = None
    load_rw_gain: float = 20.0
    load_rw_floor: float = 1e-4
    motor_torque_noise: float | None = None
    motor_torque_floor: float = 2e-3
    roll_speed: float = 1e-5
    twist: float = 1e-7
    actuator: float = 1e-4
    speed_int: float = 1e-5
    tension: float = 1e-5
    looper_angle: float = 1e-6
    looper_rate: float = 1e-5
    looper_int: float = 1e-6
    p0_twist: float = 0.2
    p0_omega_M: float = 1e-3
    p0_omega_L: float = 0.01
    p0_motor_torque: float = 0.01
    p0_speed_int: float = 0.02
    p0_load: float = 0.05
    p0_tension: float = 0.05
    p0_looper_angle: float = 0.02
    p0_looper_rate: float = 0.02
    p0_looper_int: float = 0.01
    torque_reading_scale: float = 1.0
    torque_bias_rw: float = 0.0
    p0_torque_bias: float = 0.05

    def __post_init__(self):
        for fld in fields(self):
            v = getattr(self, fld.name)
            if v is None and fld.name in ("motor_torque_noise", "load_rw"):
                continue
            try:
                ok = math.isfinite(float(v)) and float(v) >= 0
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise ParameterError(f"EKFTuning.{fld.name}={v!r} must be a finite number >= 0")
        if not self.torque_reading_scale > 0:
            raise ParameterError(f"EKFTuning.torque_reading_scale={self.torque_reading_scale!r} out of range; "
                                 "valid (0, inf)")


# --------------------------------------------------------------------------- model
def torque_bias_stands(model: MillModel, y_names, tuning: EKFTuning) -> tuple:
    """The stands whose motor-torque reading gets a bias state (in ``y_names`` order); none if
    ``tuning.torque_bias_rw`` is 0."""
    if not tuning.torque_bias_rw > 0:
        return ()
    out = []
    for n in y_names:
        owner, sig = _kind(n)
        if sig == "motor_torque" and owner in model.stands:
            out.append(owner)
    return tuple(out)


def augmented_step(model: MillModel, dt: float, n_sub: int = 1, n_bias: int = 0) -> ca.Function:
    """EKF prediction ``(z, u, p, t) -> (z_next, F)`` with the excitation switched off (cached).

    ``z = [x; d]``; ``z_next`` is ``n_sub`` RK4 substeps of :func:`augmented_rhs`
    over ``dt`` (s) with ``u``, ``p`` held and ``d`` constant, tensions clipped at
    zero; ``F`` (dense, ``nz x nz``) its exact Jacobian with respect to ``z``.
    The schedule entry ``excitation`` of ``p`` is ignored (forced to 0).
    Compiled from :func:`augmented_step_function`; ``n_bias`` reading-bias states held
    constant are appended to ``z`` (:func:`~vibctl.estimation.ekf_numerics.bias_step_function`).
    """
    key = ("ekf_step", float(dt), int(n_sub)) + ((int(n_bias),) if n_bias else ())
    if key not in model.cache:
        model.cache[key] = compiled(bias_step_function(augmented_step_function(model, dt, n_sub), n_bias))
    return model.cache[key]


def nominal_torques(model: MillModel) -> dict[str, float]:
    """Nominal rolling torque ``T_nom = P R mu(w_r)`` per stand (N m), the scale of the tuning."""
    out = {}
    for s in model.mill.stands:
        w_r = model.nominal_schedule[model.schedule_index(f"{s.name}.omega_ref")] / s.gear_ratio
        mu = s.mu_a * math.exp(-s.mu_b * s.R * w_r + s.mu_c)
        out[s.name] = float(model.passes[s.name].P * s.R * mu)
    return out


def expected_load_rate(model: MillModel) -> dict[str, float]:
    """RMS rate of change (N m/s) of the load torque the excitation adds, per stand, from its parameters.

    The excitation-free prediction misses the spindle-tooth modulation
    ``kappa T_nom cos(w_r t) cos(z_a w_r t)`` (rms rate ``kappa T_nom z_a w_r / 2``)
    and the back / front tension ripples ``zeta_B``, ``zeta_F`` at ``omega_TB``,
    ``omega_TF`` (direct ``(T_B - T_F) R`` term and, outside paper mode, the
    ``K_q`` change of the rolling force: rms rate ``|dT_L/dsigma| sigma zeta omega / sqrt(2)``).
    The lines are independent, so the rates add in quadrature.

    Examples
    --------
    >>> from vibctl.plant.presets import load_preset
    >>> from vibctl.plant.model import build_model
    >>> m = build_model(load_preset("csp-f2-f4"))
    >>> r = expected_load_rate(m); T = nominal_torques(m)
    >>> {s: round(r[s] * 1e-3 / T[s], 5) for s in m.stands}     # per 1 ms, relative to T_nom
    {'F2': 0.0, 'F3': 0.0017, 'F4': 0.0}
    """
    tens = stand_tensions(model.mill)
    Tn = nominal_torques(model)
    kq = 0.0 if model.mill.paper_mode else 1.0
    out = {}
    for s in model.mill.stands:
        ps = model.passes[s.name]
        sb, sf = tens[s.name]
        w_r = model.nominal_schedule[model.schedule_index(f"{s.name}.omega_ref")] / s.gear_ratio
        mu = s.mu_a * math.exp(-s.mu_b * s.R * w_r + s.mu_c)
        arm = ps.torque_arm_force * s.R * mu  # N m per Pa of deformation-resistance change
        tooth = s.kappa * Tn[s.name] * s.z_a * w_r / 2
        back = abs(sb * s.B * s.H * s.R - kq * 0.7 * sb * arm) * s.zeta_B * s.omega_TB / math.sqrt(2)
        front = abs(sf * s.B * s.h * s.R + kq * 0.3 * sf * arm) * s.zeta_F * s.omega_TF / math.sqrt(2)
        out[s.name] = math.sqrt(tooth**2 + back**2 + front**2)
    return out


def _kind(name: str) -> tuple[str, str]:
    owner, sig = name.split(".", 1)
    return owner, sig


def _state_stds(model: MillModel, stand_table, gap_table) -> list[float]:
    """Per-state standard deviations from per-signal rules; unknown signals get 1e-2 of the state scale."""
    std = []
    for i, n in enumerate(model.state_names):
        owner, sig = _kind(n)
        if owner in model.stands:
            rule = stand_table.get(sig)
            v = None if rule is None else rule(model.mill.stand(owner))
        else:
            rule = gap_table.get(sig)
            v = None if rule is None else rule(model.mill.gap(owner))
        std.append(float(v) if v is not None else 1e-2 * float(model.state_scale[i]))
    return std


def process_noise(model: MillModel, tuning: EKFTuning, dt: float, y_names=None) -> np.ndarray:
    """Diagonal process-noise covariance ``Q`` of the augmented state (module docstring).

    Parameters
    ----------
    model : the plant.
    tuning : :class:`EKFTuning`.
    dt : sample time in s; the per-1 ms variances scale with ``dt / 1 ms``.
    y_names : the readings; given, the bias states of :func:`torque_bias_stands` follow ``d``
        (increment ``torque_bias_rw T_nom``).

    Returns
    -------
    ndarray, shape (nz, nz)
        ``Q`` in SI units squared (states in ``model.state_names`` order, then ``d``, then the
        biases; ``nz = nx + n_stands + n_bias``).
    """
    Tn = nominal_torques(model)

    def motor(s):
        rel = tuning.motor_torque_noise
        if rel is None:
            rel = max(s.xi / math.sqrt(2.0), tuning.motor_torque_floor)
        return rel * Tn[s.name] * DT_REF / s.J_M

    stand_table = {
        "twist": lambda s: tuning.twist,
        "omega_M": motor,
        "omega_L": lambda s: tuning.roll_speed,
        "motor_torque": lambda s: tuning.actuator * Tn[s.name],
        "speed_int": lambda s: tuning.speed_int * Tn[s.name],
    }
    gap_table = {
        "tension": lambda g: tuning.tension * g.sigma_ref,
        "looper_angle": lambda g: tuning.looper_angle,
        "looper_rate": lambda g: tuning.looper_rate,
        "looper_int": lambda g: tuning.looper_int,
    }
    std = _state_stds(model, stand_table, gap_table)
    if tuning.load_rw is None:
        rate = expected_load_rate(model)
        std += [max(tuning.load_rw_gain * rate[s] * DT_REF, tuning.load_rw_floor * Tn[s]) for s in model.stands]
    else:
        std += [tuning.load_rw * Tn[s] for s in model.stands]
    if y_names is not None:
        std += [tuning.torque_bias_rw * Tn[s] for s in torque_bias_stands(model, y_names, tuning)]
    return np.diag(np.square(std) * (dt / DT_REF))


def initial_covariance(model: MillModel, tuning: EKFTuning, y_names=None) -> np.ndarray:
    """Diagonal initial covariance ``P0`` of the augmented state (module docstring).

    Parameters
    ----------
    model : the plant.
    tuning : :class:`EKFTuning`.
    y_names : the readings; given, the bias states of :func:`torque_bias_stands` follow ``d``
        (std ``p0_torque_bias T_nom``).

    Returns
    -------
    ndarray, shape (nz, nz)
    """
    Tn = nominal_torques(model)

    def w_ref(s):
        return model.nominal_schedule[model.schedule_index(f"{s.name}.omega_ref")]

    stand_table = {
        "twist": lambda s: tuning.p0_twist * Tn[s.name] / s.K,
        "omega_M": lambda s: tuning.p0_omega_M * w_ref(s),
        "omega_L": lambda s: tuning.p0_omega_L * w_ref(s) / s.gear_ratio,
        "motor_torque": lambda s: tuning.p0_motor_torque * Tn[s.name],
        "speed_int": lambda s: tuning.p0_speed_int * Tn[s.name],
    }
    gap_table = {
        "tension": lambda g: tuning.p0_tension * g.sigma_ref,
        "looper_angle": lambda g: tuning.p0_looper_angle,
        "looper_rate": lambda g: tuning.p0_looper_rate,
        "looper_int": lambda g: tuning.p0_looper_int,
    }
    std = _state_stds(model, stand_table, gap_table) + [tuning.p0_load * Tn[s] for s in model.stands]
    if y_names is not None:
        std += [tuning.p0_torque_bias * Tn[s] for s in torque_bias_stands(model, y_names, tuning)]
    return np.diag(np.square(std))


def measurement_noise(model: MillModel, y_names, sensors: SensorModel | None = None,
                      dt: float = 1e-3, torque_scale: float = 1.0) -> np.ndarray:
    """Diagonal measurement covariance ``R`` of the readings ``y_names`` of a :class:`SensorModel`.

    Parameters
    ----------
    model : the plant.
    y_names : reading names (``S.omega_M``, ``S.motor_torque``, ``G.tension``, ``G.looper_angle``).
    sensors : the sensor model (default :class:`SensorModel()`).
    dt : sample time in s (sets the encoder quantum ``2 pi / (counts dt)``).
    torque_scale : multiple of ``torque_noise`` taken as the motor-torque readings' standard
        deviation (:attr:`EKFTuning.torque_reading_scale`), in (0, inf).

    Returns
    -------
    ndarray, shape (m, m)
        ``R`` in SI units squared; the encoder rounding counts as uniform noise ``q**2 / 12``.

    Examples
    --------
    >>> from vibctl.plant.presets import load_preset
    >>> from vibctl.plant.model import build_model
    >>> m = build_model(load_preset("csp-f3"))
    >>> R = measurement_noise(m, ("F3.omega_M", "F3.motor_torque"))
    >>> [f"{v:.2e}" for v in np.sqrt(np.diag(R))]       # rad/s, N m
    ['2.64e-03', '1.00e+04']
    """
    sensors = sensors or SensorModel()
    var = []
    for n in y_names:
        owner, sig = _kind(n)
        if sig == "omega_M":
            q = 2 * math.pi / (sensors.encoder_counts * dt) if sensors.encoder_counts else 0.0
            var.append(sensors.omega_noise**2 + q**2 / 12.0)
        elif sig == "motor_torque":
            var.append((torque_scale * sensors.torque_noise) ** 2)
        elif sig == "tension":
            var.append((sensors.tension_noise * model.mill.gap(owner).sigma_ref) ** 2)
        elif sig == "looper_angle":
            var.append(sensors.angle_noise**2)
        else:
            raise ParameterError(f"measurement {n!r} has no sensor model; valid signals: omega_M, motor_torque, "
                                 "tension, looper_angle")
    return np.diag(var)


# --------------------------------------------------------------------------- filter
def _column(v, n: int, what: str) -> np.ndarray:
    """``v`` as an ``(n, 1)`` float column; a flat ``(n,)`` is accepted, anything else is an error."""
    a = np.asarray(v, dtype=float)
    if a.shape == (n, 1):
        return a
    if a.shape == (n,):
        return a.reshape(n, 1)
    raise ParameterError(f"{what} has shape {a.shape}; expected ({n},) or ({n}, 1)")


class DriveEKF(ExtendedKalmanFilter):
    """filterpy ``ExtendedKalmanFilter`` with a compiled nonlinear prediction and a Joseph update.

    Parameters
    ----------
    step : CasADi function ``(z, u, p, t) -> (z_next, F)`` (e.g. :func:`augmented_step`).
    H : (dim_z, dim_x) measurement matrix (linear measurement ``h(x) = H x``).
    Q : (dim_x, dim_x) process-noise covariance per step.
    R : (dim_z, dim_z) measurement-noise covariance.
    x0 : (dim_x,) initial estimate.
    P0 : (dim_x, dim_x) initial covariance.

    Attributes
    ----------
    x, P, F, H, Q, R, K, S, SI, y, x_prior, P_prior, x_post, P_post : as in filterpy
        (``x`` is a ``(dim_x, 1)`` column).
    nis : float, normalised innovation squared ``y' S^-1 y`` of the last update.
    """

    def __init__(self, step: ca.Function, H, Q, R, x0, P0):
        H = np.asarray(H, dtype=float)
        dim_z, dim_x = H.shape
        super().__init__(dim_x, dim_z)
        if step.size1_in(0) != dim_x or step.size1_out(0) != dim_x:
            raise ParameterError(f"step function state size {step.size1_in(0)} does not match H ({dim_x} columns)")
        self.H = H
        self.Q = np.asarray(Q, dtype=float).reshape(dim_x, dim_x)
        self.R = np.asarray(R, dtype=float).reshape(dim_z, dim_z)
        self.x = _column(x0, dim_x, "x0").copy()
        self.P = np.asarray(P0, dtype=float).reshape(dim_x, dim_x).copy()
        self.nis = float("nan")
        self._step = step
        # zero-copy call of the compiled prediction: inputs/outputs live in these arrays
        self._nu, self._np = step.size1_in(1), step.size1_in(2)
        self._z_in = np.zeros(dim_x)
        self._u_in = np.zeros(self._nu)
        self._p_in = np.zeros(self._np)
        self._t_in = np.zeros(1)
        self._z_out = np.zeros(dim_x)
        self._F_out = np.zeros(dim_x * dim_x)
        self._buf, self._eval = step.buffer()
        for i, a in enumerate((self._z_in, self._u_in, self._p_in, self._t_in)):
            self._buf.set_arg(i, memoryview(a))
        self._buf.set_res(0, memoryview(self._z_out))
        self._buf.set_res(1, memoryview(self._F_out))

    @property
    def step(self) -> ca.Function:
        """The compiled prediction ``(z, u, p, t) -> (z_next, F)`` the filter was built with."""
        return self._step

    def predict(self, u=0, p=None, t: float = 0.0):
        """Prior ``x = phi(x, u, p, t)``, ``F = dphi/dx`` (exact), ``P = F P F' + Q``.

        ``u`` (dim_u,) held over the step, ``p`` (schedule) and ``t`` (s) as in the plant.
        """
        self._z_in[:] = self.x[:, 0]
        self._u_in[:] = u
        if p is None:
            raise ParameterError("DriveEKF.predict needs the schedule p")
        self._p_in[:] = p
        self._t_in[0] = t
        self._eval()
        self.x = self._z_out.reshape(-1, 1).copy()
        self.F = self._F_out.reshape(self.dim_x, self.dim_x, order="F").copy()
        self.P = self.F @ self.P @ self.F.T + self.Q
        self.x_prior = self.x
        self.P_prior = self.P

    def update(self, z, HJacobian=None, Hx=None, R=None, args=(), hx_args=(), residual=np.subtract):
        """Joseph-form update with ``z`` of shape ``(dim_z,)`` or ``(dim_z, 1)``.

        The measurement is linear (``H``) unless ``HJacobian`` and ``Hx`` are given
        (filterpy's signature).  Unlike filterpy's generic update, a flat ``z`` is
        reshaped to a column instead of broadcasting ``z - H x`` into a
        ``(dim_z, dim_z)`` matrix, and a wrong size raises
        :class:`~vibctl.plant.params.ParameterError`.
        """
        if z is None:
            self.x_post, self.P_post = self.x, self.P
            return
        z = _column(z, self.dim_z, "measurement z")
        H = self.H if HJacobian is None else np.asarray(HJacobian(self.x, *args), dtype=float)
        R = self.R if R is None else (np.eye(self.dim_z) * R if np.isscalar(R) else R)
        hx = H @ self.x if Hx is None else _column(Hx(self.x, *hx_args), self.dim_z, "Hx(x)")
        self._joseph(z, H, R, hx, residual)

    def _joseph(self, z, H, R, hx, residual=np.subtract):
        P = self.P
        PHT = P @ H.T
        self.S = H @ PHT + R
        self.SI = np.linalg.inv(self.S)
        self.K = PHT @ self.SI
        self.y = residual(z, hx)
        self.x = self.x + self.K @ self.y
        I_KH = self._I - self.K @ H
        P = I_KH @ P @ I_KH.T + self.K @ R @ self.K.T
        self.P = 0.5 * (P + P.T)
        self.nis = float((self.y.T @ self.SI @ self.y)[0, 0])
        self.z = z
        self.x_post, self.P_post = self.x, self.P
        self._log_likelihood = self._likelihood = self._mahalanobis = None

    def update_partial(self, z, mask):
        """Update with only the measurements where ``mask`` is True (the others are missing)."""
        z = _column(z, self.dim_z, "measurement z")
        mask = np.asarray(mask, dtype=bool).ravel()
        if not mask.any():
            self.x_post, self.P_post = self.x, self.P
            self.nis = float("nan")
            return
        H = self.H[mask]
        self._joseph(z[mask], H, self.R[np.ix_(mask, mask)], H @ self.x)


@functools.lru_cache(maxsize=64)
def _gate_threshold(alpha: float) -> float:
    """The innovation gate's threshold: the chi-square (1 degree of freedom) quantile ``1 - alpha``."""
    return float(scipy.stats.chi2.ppf(1.0 - alpha, 1))


def _frozen(a, dtype=None) -> np.ndarray:
    """A read-only copy of ``a`` (same values, bit for bit)."""
    out = np.array(a, dtype=dtype)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class EKFExportDescription:
    """A set-up :class:`MillEKF` as the C export generates it (:meth:`MillEKF.export_description`).

    ``nz = nx + n_stands`` is the size of the augmented state (plant states, then one
    load-torque disturbance per stand, N m); arrays are read-only copies.

    Attributes
    ----------
    dt : sample time in s.
    n_sub : RK4 substeps of the prediction per sample.
    y_names : the readings, in order (each a plant state).
    H : measurement matrix ``(ny, nz)`` (one 1 per row: the state read).
    Q : process-noise covariance per sample ``(nz, nz)`` (state units squared).
    R : measurement-noise covariance ``(ny, ny)`` (reading units squared).
    z0 : the augmented estimate the filter starts from at :meth:`MillEKF.reset`, ``(nz,)``.
    P0 : its covariance ``(nz, nz)``, also the covariance of a restart.
    bound : physical bound of the estimate's deviation from the trim per augmented state
        (state units; ``inf`` where unbounded), beyond which the filter restarts.
    delay : measurement delay in samples.
    iuT, ixI : plant-input indices of the stands' torque trims and state indices of their
        speed-PI integrals (the basic automation's torque enters the prediction there).
    i_sl : schedule index of the speed-loop flag (opened in the prediction under the basic
        automation).
    gate : chi-square threshold of the innovation gate on ``y_i^2 / S_ii`` (dimensionless),
        ``None`` without gating.
    gate_reset : consecutive rejections of one channel after which it is accepted again.
    stale_samples : equal consecutive readings taken for a frozen sensor (``None``: off).
    """

    dt: float
    n_sub: int
    y_names: tuple
    H: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    z0: np.ndarray
    P0: np.ndarray
    bound: np.ndarray
    delay: int
    iuT: np.ndarray
    ixI: np.ndarray
    i_sl: int
    gate: float | None
    gate_reset: int
    stale_samples: int | None


# s: the longest sample time the +ekf variants support (measured, docs/controllers.md "Sample
# time"): at 10 ms lqr-drive+ekf, lqr-combined+ekf and nmpc-drive+ekf slacken the strip
EKF_DT_MAX = 0.005


class MillEKF:
    """Output feedback for any state-feedback controller: the :class:`~vibctl.loop.contracts.Estimator` interface.

    Estimates the plant state and one load-torque disturbance per stand from the
    sensor readings (:func:`vibctl.loop.simulate.measurement_names`) with a
    :class:`DriveEKF` on the augmented model (module docstring).

    **Measurement delay.** The readings delivered at sample ``k`` were taken
    ``D = ctx.meas_delay_steps`` samples earlier (field conditions: ``D = 1``).
    The filter itself runs at the measurement time: it predicts ``x_{k-D|k-D-1}``
    with the input applied over that interval, corrects it with the reading, and
    the estimate handed out is forward-predicted (mean only, the same compiled
    model) through the ``D`` intervals since, with the inputs actually applied
    over them, to ``x_{k|k-D}``: the state at the time the next command is
    computed.  ``u_prev`` of :meth:`update` is the input applied to the plant
    over the last sample (under a computation delay, the command computed one
    sample earlier: the controller, not the estimator, owns that delay).

    **Basic automation.** Under field conditions the stands' speed PI runs
    discretely on the readings (``ctx.automation`` not None); the filter then predicts
    with the model's speed loop opened and the automation's torque reference that
    acted (the ``torque_automation`` argument of :meth:`update`) added to the
    torque-trim input, so the motor-torque reference of the prediction is the one
    the drive received.

    **Faults.** A non-finite reading (dropout) is left out of that sample's
    update, and so is a stale one (a stuck encoder repeats its last value: equal
    bit for bit on ``stale_samples`` consecutive samples).  Each remaining reading is gated on its normalized innovation
    ``y_i^2 / S_ii`` against the chi-square (1 dof) quantile ``1 - gate_alpha``
    (``gate_alpha = 1e-5``: 19.5, a 4.4 sigma outlier; a healthy filter rejects
    one reading in 1e5), where the innovation variance ``S_ii`` is replaced by the
    running mean square of the channel's accepted innovations when that is larger
    (about 50 samples; a model mismatch makes innovations persistently larger than
    predicted, which is no outlier); a rejected reading is counted
    (``rejected_measurements``) and not fed in.  A channel rejected on
    ``gate_reset`` consecutive samples is no outlier but a real change: the reading
    is then accepted.  A restart (estimate
    non-finite, or outside its physical bounds: a speed further from its set
    point than half of it plus the swing of a released twist of 3 torque units,
    a twist or load disturbance beyond 3 torque units; the unit is the largest of
    the stand's nominal rolling torque, trim shaft torque and rated torque ``T_M0``) resets
    the filter to the trim of the schedule it was given (the *detected*
    configuration under field conditions) with the initial covariance, and is
    counted (``estimator_restarts``).

    **One native call per sample.** Under field conditions the whole sample (the queue
    of held inputs through the delay, prediction with the exact Jacobian and covariance,
    stale check, gate, masked update, bound check and forward prediction) is
    :func:`vibctl.estimation.ekf_numerics.ekf_sample`, compiled once per model structure (the
    tuning, ``R``, bounds and gate are its data; no fused multiply-adds, so that it
    computes what CasADi's virtual machine computes, the fallback without a compiler)
    and called through ``ctypes``; Python keeps the queue count and the restart.  The update there is the sequence of scalar
    updates of the independent readings (the Joseph form for the optimal gain, one
    triangle), the C export's arithmetic; the reference path (``native=False``:
    :class:`DriveEKF`, numpy) agrees to rounding (``tests/test_estimation_native.py``).
    ``x``, ``P`` and ``nis`` read the native state; ``ekf`` then holds ``H``, ``Q``,
    ``R`` and the initial values, ``F`` is not formed.

    Parameters
    ----------
    tuning : :class:`EKFTuning` (process noise, initial covariance).
    sensors : :class:`~vibctl.loop.simulate.SensorModel` the noise covariance ``R`` is
        built from (default: the simulator's default sensors; ``ctx.sensors`` when
        the context has one).
    n_sub : RK4 substeps of the prediction per sample, integer in [1, 20].
    x0 : initial plant-state estimate ``(nx,)`` (default: the run's trim).
    d0 : initial disturbance estimate ``(n_stands,)`` in N m (default 0).
    name : estimator name (default ``"ekf"``).
    gate_alpha : false-rejection probability of the innovation gate per reading, in
        (0, 0.5); ``None`` turns gating off.
    gate_reset : consecutive rejections of one channel after which it is accepted again
        (integer >= 1).
    meas_delay_steps : measurement delay in samples, integer in [0, 100]; ``None``
        (default) takes ``ctx.meas_delay_steps`` (0 if the context has none).
    stale_samples : a reading equal bit for bit to the previous one on this many consecutive
        samples is a frozen sensor and left out (counted as rejected; integer >= 1, ``None``
        off).  Noisy readings never repeat exactly; a noise-free encoder at an exactly
        constant count rate would, and should set ``None``.
    native : run each sample as one compiled call (``True``), on the reference path
        (``False``), or ``None`` (default): compiled under field conditions
        (``ctx.conditions == "field"``), reference otherwise.  Without a native library
        (no C compiler, an unwritable cache) CasADi's virtual machine evaluates the same
        function, with the same result bit for bit; a full ``Q`` or ``R`` takes the
        reference path.

    Attributes
    ----------
    ekf : the :class:`DriveEKF` (``x, P, F, H, Q, R`` also readable here).
    state_names : names of the augmented state (``model.state_names`` then ``S.load_disturbance``).
    nis : normalised innovation squared of the last update.
    restarts : estimator restarts so far (see :meth:`stats`).
    rejected : readings rejected by the gate so far.

    Examples
    --------
    >>> from vibctl.plant.presets import load_preset
    >>> from vibctl.plant.model import build_model
    >>> from vibctl.plant.trim import trim
    >>> from vibctl.loop.contracts import Context
    >>> from vibctl.loop.sensors import measurement_names
    >>> m = build_model(load_preset("csp-f3")); tr = trim(m)
    >>> est = MillEKF()
    >>> est.reset(Context(m, tr, 1e-3), measurement_names(m))
    >>> x_hat, d_hat = est.update(tr.x[[1, 3]], tr.u, tr.p, 0.0)
    >>> x_hat.shape, d_hat.shape
    ((5,), (1,))
    >>> y = tr.x[[1, 3]] + [1000.0, 0.0]          # a 1000 rad/s speed spike
    >>> _ = est.update(y, tr.u, tr.p, 1e-3)
    >>> est.stats()["rejected_measurements"], est.stats()["estimator_restarts"]
    (1, 0)
    """

    DT_MAX = EKF_DT_MAX  # s: the longest sample time supported

    def __init__(self, tuning: EKFTuning | None = None, sensors: SensorModel | None = None, n_sub: int = 1,
                 x0=None, d0=None, name: str = "ekf", gate_alpha: float | None = 1e-5, gate_reset: int = 5,
                 meas_delay_steps: int | None = None, stale_samples: int | None = 2, native: bool | None = None):
        if not (isinstance(n_sub, int) and 1 <= n_sub <= 20):
            raise ParameterError(f"n_sub={n_sub!r} out of range; valid integer [1, 20]")
        if gate_alpha is not None and not (np.isfinite(gate_alpha) and 0 < gate_alpha < 0.5):
            raise ParameterError(f"gate_alpha={gate_alpha!r} out of range; valid (0, 0.5) or None")
        if not (isinstance(gate_reset, (int, np.integer)) and gate_reset >= 1):
            raise ParameterError(f"gate_reset={gate_reset!r} out of range; valid integer >= 1 samples")
        if meas_delay_steps is not None and not (isinstance(meas_delay_steps, (int, np.integer))
                                                 and 0 <= meas_delay_steps <= 100):
            raise ParameterError(f"meas_delay_steps={meas_delay_steps!r} out of range; valid integer [0, 100] or None")
        self.tuning = tuning or EKFTuning()
        self.sensors = sensors
        self.n_sub = n_sub
        self.x0 = None if x0 is None else np.asarray(x0, dtype=float).ravel()
        self.d0 = None if d0 is None else np.asarray(d0, dtype=float).ravel()
        self.name = name
        self.gate_alpha = gate_alpha
        self.gate_reset = int(gate_reset)
        self.meas_delay_steps = meas_delay_steps
        if stale_samples is not None and not (isinstance(stale_samples, (int, np.integer)) and stale_samples >= 1):
            raise ParameterError(f"stale_samples={stale_samples!r} out of range; valid integer >= 1 or None")
        self.stale_samples = stale_samples
        if native is not None and not isinstance(native, (bool, np.bool_)):
            raise ParameterError(f"native={native!r}; valid True, False or None (native under field conditions)")
        self.native = native
        self.ekf: DriveEKF | None = None
        self._nat = None

    # -- the textbook symbols, read through to the filter
    @property
    def x(self):
        """Augmented state estimate at the filter's time, ``(nz, 1)``."""
        nat = self._nat
        return self.ekf.x if nat is None else nat.state("z").reshape(-1, 1).copy()

    @property
    def P(self):
        """Its covariance ``(nz, nz)``."""
        nat = self._nat
        return self.ekf.P if nat is None else nat.state("P")[self._unpack]

    @property
    def nis(self):
        """Normalised innovation squared of the last update (NaN if no reading was used)."""
        nat = self._nat
        if nat is None:
            return self.ekf.nis
        return float(nat.info[2]) if nat.info[3] > 0 else float("nan")

    F = property(lambda self: self.ekf.F)
    H = property(lambda self: self.ekf.H)
    Q = property(lambda self: self.ekf.Q)
    R = property(lambda self: self.ekf.R)

    @property
    def is_native(self) -> bool:
        """Whether :meth:`update` runs the one-call sample (else the reference path)."""
        return self._nat is not None

    @property
    def is_compiled(self) -> bool:
        """Whether that sample runs as native code (else CasADi's virtual machine evaluates it)."""
        return self._nat is not None and self._nat.compiled

    @classmethod
    def check_dt(cls, dt: float) -> None:
        """Refuse a sample time ``dt`` (s) the filter does not support (ParameterError naming the range);
        the simulator's runs (:meth:`reset`) and the linear analyses of a ``+ekf`` design both check it."""
        if not 1e-4 <= float(dt) <= cls.DT_MAX:
            raise ParameterError(f"the EKF of a +ekf controller supports dt in [1e-4, {cls.DT_MAX:g}] s; got "
                                 f"dt={float(dt):g} s")

    def reset(self, ctx: Context, y_names) -> None:
        """Build the filter for ``ctx.model`` at ``ctx.dt`` and start it at the trim (or ``x0``)."""
        model = ctx.model
        self.model = model
        self.dt = float(ctx.dt)
        self.check_dt(self.dt)
        self.y_names = tuple(y_names)
        nx, ns = model.nx, len(model.stands)
        self.nx, self.ns = nx, ns
        for n in self.y_names:
            if n not in model.state_names:
                raise ParameterError(f"measurement {n!r} is not a state of preset {model.mill.name}; "
                                     f"valid: {', '.join(model.state_names)}")
        self.bias_stands = torque_bias_stands(model, self.y_names, self.tuning)
        nb = len(self.bias_stands)
        self.nb, self.nz = nb, nx + ns + nb
        self.state_names = (tuple(model.state_names) + tuple(f"{s}.load_disturbance" for s in model.stands)
                            + tuple(f"{s}.torque_bias" for s in self.bias_stands))
        H = np.zeros((len(self.y_names), self.nz))
        self._bias_index = [-1] * len(self.y_names)
        for i, n in enumerate(self.y_names):
            H[i, model.index(n)] = 1.0
            owner, sig = _kind(n)
            if sig == "motor_torque" and owner in self.bias_stands:
                j = nx + ns + self.bias_stands.index(owner)
                H[i, j] = 1.0
                self._bias_index[i] = j
        x0 = ctx.trim.x if self.x0 is None else self.x0
        d0 = np.zeros(ns) if self.d0 is None else self.d0
        if x0.shape != (nx,):
            raise ParameterError(f"x0 has shape {x0.shape}; expected ({nx},) states of preset {model.mill.name}")
        if d0.shape != (ns,):
            raise ParameterError(f"d0 has shape {d0.shape}; expected ({ns},), one per stand")
        sensors = self.sensors or getattr(ctx, "sensors", None) or SensorModel()
        D = self.meas_delay_steps
        self.delay = int(getattr(ctx, "meas_delay_steps", 0) or 0) if D is None else int(D)
        self._step_fn = augmented_step(model, self.dt, self.n_sub, nb)
        self.ekf = DriveEKF(
            self._step_fn, H,
            Q=process_noise(model, self.tuning, self.dt, self.y_names),
            R=measurement_noise(model, self.y_names, sensors, self.dt, self.tuning.torque_reading_scale),
            x0=np.concatenate([x0, d0, np.zeros(nb)]),
            P0=initial_covariance(model, self.tuning, self.y_names),
        )
        self._trim = ctx.trim
        self._trims = {}  # restart states per strip configuration
        self._P0 = self.ekf.P.copy()
        self._z0 = self.ekf.x[:, 0].copy()
        self._hist: list = []  # (u, p, t) of the intervals since the filter's time, oldest first
        self._p_prev = None
        self._t_prev = 0.0
        self._gate = _gate_threshold(self.gate_alpha) if self.gate_alpha else np.inf
        self._streak = np.zeros(len(self.y_names), dtype=int)
        self._same = np.zeros(len(self.y_names), dtype=int)
        self._y2 = np.diag(self.ekf.R).copy()  # running mean square of the accepted innovations
        self._z_last = np.full(len(self.y_names), np.nan)
        self._bounds_setup(model)
        self._pred = _Predictor(self._step_fn)
        # field conditions: the basic automation (discrete speed PI on the readings) replaces
        # the model's continuous speed loop; its torque reference that acted is given to update()
        self._with_automation = getattr(ctx, "automation", None) is not None
        self._iuT = np.array([model.input_index(f"{s}.torque_trim") for s in model.stands])
        self._ixI = np.array([model.index(f"{s}.speed_int") for s in model.stands])
        self._i_sl = model.schedule_index("speed_loop")
        self._ff_cache = {}
        self.restarts = 0
        self.rejected = 0
        use = self.native if self.native is not None else getattr(ctx, "conditions", "ideal") == "field"
        self._nat = self._native_setup(ctx) if use else None

    def export_description(self) -> EKFExportDescription:
        """The filter as the C export generates it (after :meth:`reset`): tuning, start, bounds,
        gate and the indices of the basic automation (see :class:`EKFExportDescription`).

        Raises
        ------
        ParameterError
            Before :meth:`reset`.
        """
        ekf = self.ekf
        if ekf is None:
            raise ParameterError("MillEKF.export_description called before reset(ctx, y_names)")
        if self.nb:
            raise ParameterError("the C export has no torque-reading bias states: export needs "
                                 f"EKFTuning.torque_bias_rw=0 (got {self.tuning.torque_bias_rw:g})")
        return EKFExportDescription(
            dt=self.dt, n_sub=self.n_sub, y_names=self.y_names, H=_frozen(ekf.H), Q=_frozen(ekf.Q),
            R=_frozen(ekf.R), z0=_frozen(self._z0), P0=_frozen(self._P0), bound=_frozen(self._bound),
            delay=self.delay, iuT=_frozen(self._iuT), ixI=_frozen(self._ixI), i_sl=self._i_sl,
            gate=self._gate if self.gate_alpha is not None else None, gate_reset=self.gate_reset,
            stale_samples=self.stale_samples)

    def _native_setup(self, ctx):
        """The compiled one-call sample (:func:`vibctl.estimation.ekf_numerics.ekf_sample`), or ``None`` without one."""
        model, ekf = self.model, self.ekf
        nz = self.nz
        h_index = [int(np.argmax(r)) for r in ekf.H]
        layout = SampleLayout(nz, model.nu, model.np_, len(self.y_names), self.delay)
        try:
            params = layout.params(ekf.Q, ekf.R, self._bound, self._ref(None), self._gate, self.gate_reset,
                                   self.stale_samples, GATE_MS_RATE)
        except ParameterError:  # a full Q or R: the reference path
            return None
        auto = self._with_automation
        # the compiled function depends on the model, the sample time and the structure only
        key = ("ekf_sample", self.dt, self.n_sub, self.delay, tuple(h_index), self.gate_alpha is not None,
               bool(self.stale_samples), auto, tuple(self._bias_index),
               # the set-up feedforward reads the state only in models without a setup_feedforward output
               tuple(self._trim.x) if auto and f"{model.stands[0]}.setup_feedforward" not in model.output_names
               else None)
        cache = model.cache
        if key not in cache:
            automation = None
            if auto:
                automation = {"ff": load_feedforward_function(model, self._trim.x, "mill_ekf_ffwd"),
                              "iuT": self._iuT, "ixI": self._ixI, "i_sl": self._i_sl}
            f = ekf_sample(bias_step_function(augmented_step_function(model, self.dt, self.n_sub), self.nb),
                           h_index, layout, gate=self.gate_alpha is not None, stale=bool(self.stale_samples),
                           automation=automation, name="mill_ekf_sample",
                           bias_index=self._bias_index if self.nb else None)
            # no contraction into fused multiply-adds ("exact": -ffp-contract=off): the library computes
            # what CasADi's virtual machine computes, bit for bit, so runs with and without compiled code agree
            lib = native_library(f, cflags("exact"),
                                 codegen_options={"casadi_int": "long long int"})
            cache[key] = (f, lib)
        f, lib = cache[key]
        nat = _NativeSample(f, lib, layout)  # lib None (no compiler, unwritable cache): CasADi's VM
        nat.params[:] = params
        st = nat.cur
        sl = layout.slices
        nq = layout.delay + 1
        st[sl["z"]] = ekf.x[:, 0]
        st[sl["P"]] = ekf.P.ravel(order="F")[lower_index(nz)]
        st[sl["U"]] = np.tile(self._trim.u, nq)
        st[sl["Pq"]] = np.tile(self._trim.p, nq)
        st[sl["y_last"]] = np.nan
        st[sl["y2"]] = np.diag(ekf.R)
        self._flag_table = [[layout.flags(n, new) for new in (False, True)] for n in range(layout.delay + 2)]
        self._nq = 0
        self._unpack = _unpack_index(nz)
        self._yshape = ((len(self.y_names),), (len(self.y_names), 1))
        self._ushape = ((model.nu,), (model.nu, 1))
        self._pshape = ((model.np_,), (model.np_, 1))
        self._flags_of = None  # 2 x queue count + new of the flags in nat.flags
        self._Tshape = self._iuT.shape
        self._out_x, self._out_d = slice(0, self.nx), slice(self.nx, self.nx + self.ns)
        return nat

    def _bounds_setup(self, model):
        """Physical bounds of the estimate deviation from the trim (see the class docstring)."""
        tr = self._trim
        T = nominal_torques(model)
        b = np.full(self.nz, np.inf)
        for s in model.stands:
            sp = model.mill.stand(s)
            # torque scale: the largest of the nominal rolling torque, the trim shaft torque
            # and the drive's rated torque
            T[s] = max(T[s], abs(tr.output(f"{s}.shaft_torque")), sp.T_M0)
            w = abs(tr.x[model.index(f"{s}.omega_L")]) or 1.0
            # half the set point plus the roll-speed swing of releasing 3 nominal torques of
            # twist (an emptied stand rings: F2 at tail-out swings by 15 rad/s about 2.3 rad/s)
            w0 = math.sqrt(sp.K * (sp.J_M + sp.J_L) / (sp.J_M * sp.J_L))
            dw = 0.5 * w + 3.0 * w0 * T[s] / sp.K
            b[model.index(f"{s}.omega_L")] = dw
            b[model.index(f"{s}.omega_M")] = dw * sp.gear_ratio
            b[model.index(f"{s}.twist")] = 3.0 * T[s] / sp.K
            b[self.nx + list(model.stands).index(s)] = 3.0 * T[s]
            if s in self.bias_stands:  # a reading bias beyond 3 torque units is no gain error
                b[self.nx + self.ns + self.bias_stands.index(s)] = 3.0 * T[s]
        self._bound = b

    def compiled_sample(self, ctx):
        """This filter's sample as CasADi (:class:`EKFSampleProgram`), right after :meth:`reset`.

        The program is the one-call sample (:func:`vibctl.estimation.ekf_numerics.ekf_sample`) the filter
        runs (``native``: under field conditions by default).  None on the reference path (ideal
        conditions by default, a full ``Q`` or ``R``): its numpy arithmetic is not the one-call
        sample's, and the two differ beyond rounding on a run's record."""
        if self.ekf is None:
            raise ParameterError("MillEKF.compiled_sample called before reset(ctx, y_names)")
        if self._nat is None:  # the reference path (numpy): its arithmetic is not the one-call sample's
            return None
        return EKFSampleProgram(self)

    def stats(self) -> dict:
        """``estimator_restarts`` (resets to a bounded state) and ``rejected_measurements`` (gated readings)."""
        return {"estimator_restarts": int(getattr(self, "restarts", 0)),
                "rejected_measurements": int(getattr(self, "rejected", 0))}

    def _restart(self, p):
        """Reset to the trim of schedule ``p`` (the configuration the estimator was told), P = P0."""
        key = p.tobytes()
        if key not in self._trims:
            try:
                self._trims[key] = solve_trim(self.model, p).x
            except (TrimError, ValueError, np.linalg.LinAlgError):
                self._trims[key] = self._trim.x
        z0 = np.concatenate([self._trims[key], np.zeros(self.nz - self.nx)])
        if self._nat is not None:
            self._nat.state("z")[:] = z0
            self._nat.state("P")[:] = self._P0.ravel(order="F")[lower_index(z0.size)]
            self._nat.state("streak")[:] = 0.0
            self._nq = 0
        else:
            self.ekf.x = z0.reshape(-1, 1)
            self.ekf.P = self._P0.copy()
        self._streak[:] = 0
        self.restarts += 1

    def _correct(self, z):
        """Gated, dropout-aware Joseph update with the readings ``z`` (column)."""
        ekf = self.ekf
        ok = np.isfinite(z[:, 0])
        if self.stale_samples:  # a reading repeated bit for bit is a frozen sensor, not news
            same = ok & (z[:, 0] == self._z_last)
            self._same = np.where(same, self._same + 1, 0)
            stale = self._same >= self.stale_samples
            self._z_last = np.where(ok, z[:, 0], self._z_last)
            self.rejected += int(stale.sum())
            ok &= ~stale
        if self.gate_alpha is not None and ok.any():
            y = z[:, 0] - (ekf.H @ ekf.x)[:, 0]
            s = np.einsum("ij,jk,ik->i", ekf.H, ekf.P, ekf.H) + np.diag(ekf.R)
            # the gate's scale: the predicted innovation variance, or the recent innovations'
            # mean square when larger (model mismatch makes innovations persistently larger
            # than predicted: that is no outlier and must not be gated away)
            scale = np.maximum(s, self._y2)
            with np.errstate(invalid="ignore", over="ignore"):
                bad = ok & ~(y * y <= self._gate * scale)
            lost = bad & (self._streak + 1 >= self.gate_reset)
            self._streak = np.where(bad, self._streak + 1, 0)
            bad &= ~lost  # rejected gate_reset times in a row: a real change, accepted
            self._streak[lost] = 0
            acc = ok & ~bad
            with np.errstate(invalid="ignore", over="ignore"):
                self._y2 = np.where(acc, self._y2 + GATE_MS_RATE * (y * y - self._y2), self._y2)
            self.rejected += int(bad.sum())
            ok &= ~bad
        if ok.all():
            ekf._joseph(z, ekf.H, ekf.R, ekf.H @ ekf.x)
        else:
            ekf.update_partial(np.where(ok[:, None], z, 0.0), ok)

    def update(self, y, u_prev, p, t: float, torque_automation=None):
        """One sample: predict the filter to the readings' time, correct, predict forward to ``t``.

        Parameters
        ----------
        y : readings delivered at ``t`` (taken ``meas_delay_steps`` samples earlier), in
            ``y_names`` order, shape ``(m,)`` (or ``(m, 1)``); NaN marks a missing reading.
        u_prev : plant input applied over the last sample, shape ``(nu,)``.
        p : schedule at ``t`` (the detected one under field conditions; the excitation
            entry is ignored), used for the prediction over the next sample.
        t : sample time in s.
        torque_automation : with the basic automation (field conditions, ``ctx.automation`` not
            None): its torque reference per stand in N m that acted with ``u_prev`` over the last
            sample, shape ``(n_stands,)``; read from the second update on.  None otherwise.

        Returns
        -------
        x_hat : (nx,) plant-state estimate at ``t``.
        d_hat : (n_stands,) extra load torque estimate in N m (positive braking).

        Raises
        ------
        ParameterError : a wrong shape, or ``torque_automation`` missing with the basic automation.
        """
        nat = self._nat
        if nat is None:
            return self._update_reference(y, u_prev, p, t, torque_automation)
        # the one-call sample, in this one Python frame; the bookkeeping (queue count, restarts) stays
        # here.  A float vector of the right length is copied into the sample's input buffer as it
        # is; anything else is converted (or refused) first by _flat
        if y.__class__ is not _ndarray or y.shape != self._yshape[0]:
            y = _flat(y, self._yshape, f"y (readings {', '.join(self.y_names)})")
        nat.y[...] = y  # (an Ellipsis index: numpy's shortest path of a full copy)
        new = self._p_prev is not None
        if new:
            if u_prev.__class__ is not _ndarray or u_prev.shape != self._ushape[0]:
                u_prev = _flat(u_prev, self._ushape, "u_prev")
            nat.u[...] = u_prev
            if self._with_automation:
                T = torque_automation
                nat.applied[...] = (T if T.__class__ is _ndarray and T.shape == self._Tshape
                                  else self._torque_automation(T))
        if p.__class__ is not _ndarray or p.shape != self._pshape[0]:
            p = _flat(p, self._pshape, "p")
        n = self._nq + new
        key = n + n + new
        if self._flags_of != key:  # (the same queue count as the last sample's: the same flags)
            nat.flags[...] = self._flag_table[n][new]
            self._flags_of = key
        # the library's entry point on the buffers holding the current state (ping-pong, see
        # _NativeSample), inlined: no Python frame of its own
        k = nat.k
        rc = nat.runs[k]()
        nat.k = k = 1 - k
        nat.cur = nat.buffers[k]
        fine, rejected, _, _ = nat.info.tolist()
        if rejected:
            self.rejected += int(rejected)
        self._nq = n - (n > self.delay)
        nat.p[...] = p
        nat.t[0] = t
        self._p_prev = nat.p
        self._t_prev = float(t)
        # non-finite or out of bounds (NaN fails every comparison), or a forward prediction through
        # the delay that left the model's domain (the posterior within bounds, the prediction not
        # finite).  The estimate's squares' sum is finite where every entry is (and below 1e154):
        # else the entries decide
        out = nat.x_est
        if rc != 0 or fine != 1.0 or not (math.isfinite(out.dot(out)) or bool(np.isfinite(out).all())):
            self._restart(nat.p.copy())
            out = nat.state("z")
        out = out.copy()  # one copy, handed out as two views (the estimate of the next sample is apart)
        return out[self._out_x], out[self._out_d]

    def _update_reference(self, y, u_prev, p, t, torque_automation=None):
        """:meth:`update` on the reference path (:class:`DriveEKF`, numpy)."""
        ekf = self.ekf
        if ekf is None:
            raise ParameterError("MillEKF.update called before reset(ctx, y_names)")
        z = _column(y, ekf.dim_z, f"y (readings {', '.join(self.y_names)})")
        if self._p_prev is not None:
            u = _column(u_prev, self.model.nu, "u_prev")[:, 0].copy()
            pp = self._p_prev
            if self._with_automation:  # the model's speed loop opened, the automation's torque as input
                pp = pp.copy()
                pp[self._i_sl] = 0.0
                u[self._iuT] += (self._torque_automation(torque_automation) - ekf.x[self._ixI, 0]
                                 - self._own_feedforward(pp))
            self._hist.append((u, pp, self._t_prev))
        if len(self._hist) > self.delay:  # the interval that ends at the readings' time
            u0, p0, t0 = self._hist.pop(0)
            ekf.predict(u0, p0, t0)
        self._correct(z)
        xz = ekf.x[:, 0]
        p_now = _column(p, self.model.np_, "p")[:, 0].copy()
        with np.errstate(invalid="ignore"):
            fine = (np.isfinite(xz).all() and bool(np.all(np.abs(xz - self._ref(p_now)) <= self._bound))
                    and bool(np.all(np.diag(ekf.P) >= 0)))  # False for a NaN covariance too
        if not fine:
            self._restart(p_now)
            self._hist.clear()
        self._p_prev = p_now
        self._t_prev = float(t)
        xz = ekf.x[:, 0]
        if self._hist:  # forward prediction through the measurement delay (mean only)
            xz = self._pred(xz, self._hist)
            if not np.isfinite(xz).all():  # the prediction left the model's domain: restart
                self._restart(p_now)
                self._hist.clear()
                xz = ekf.x[:, 0]
        return xz[: self.nx].copy(), xz[self.nx:self.nx + self.ns].copy()

    def _torque_automation(self, torque_automation) -> np.ndarray:
        """The basic automation's torque reference of an update (N m per stand) as an array, checked."""
        if torque_automation is None:
            raise ParameterError("MillEKF.update needs torque_automation (the basic automation's torque "
                                 "reference per stand, N m) when reset with ctx.automation")
        T = np.asarray(torque_automation, dtype=float)
        if T.shape != self._iuT.shape:
            raise ParameterError(f"torque_automation has shape {T.shape}; expected {self._iuT.shape} (one per stand)")
        return T

    def _own_feedforward(self, p):
        """The feedforward the prediction model adds to its torque reference under ``p`` (N m per stand)."""
        key = p.tobytes()
        v = self._ff_cache.get(key)
        if v is None:
            v = self._ff_cache[key] = load_feedforward(self.model, p, self._trim.x)
        return v

    def _ref(self, p):
        """Centre of the physical bounds: the trim (speeds), zero disturbance."""
        r = np.zeros(self.nz)
        r[: self.nx] = self._trim.x
        return r


def _flat(a, shapes: tuple, what: str) -> np.ndarray:
    """``a`` as a flat float vector of ``shapes[0] = (n,)``; a column ``shapes[1] = (n, 1)`` is accepted,
    anything else is the :class:`ParameterError` of :func:`_column` naming ``what``."""
    a = np.asarray(a, dtype=float)
    if a.shape != shapes[0]:
        if a.shape not in shapes:
            _column(a, shapes[0][0], what)  # raises
        a = a.reshape(-1)
    return a


def _unpack_index(n: int) -> np.ndarray:
    """``(n, n)`` positions into a lower-triangle vector (:func:`lower_index`) giving the full symmetric matrix."""
    k = np.empty(n * n, dtype=int)
    k[lower_index(n)] = np.arange(n * (n + 1) // 2)
    M = k.reshape(n, n, order="F")  # valid below the diagonal (column-major positions)
    i, j = np.indices((n, n))
    return np.where(i >= j, M, M.T)


class _NativeSample:
    """:func:`vibctl.estimation.ekf_numerics.ekf_sample` through ``ctypes``, state ping-ponged between two buffers.

    Two :class:`~vibctl.native.calls.NativeFunction` views of the one library read the state
    from one buffer and write it into the other, alternately: no copy of the state per
    sample.  ``cur`` is the buffer holding the current state, ``buffers[k]``; ``runs[k]``
    is the library's entry point reading it (and writing ``buffers[1 - k]``).  The sample's inputs
    (``y``, ``u``, ``p``, ``t``, ``applied``, ``flags``, ``params``) and outputs
    (``x_est``, ``info``) are shared.
    """

    def __init__(self, f: ca.Function, lib, layout: SampleLayout):
        self.layout = layout
        self._fa, self._fb = NativeFunction(f, lib), NativeFunction(f, lib)
        self._s = (np.zeros(layout.size), np.zeros(layout.size))
        self.y, self.u, self.p, self.t, self.applied, self.flags, self.params = self._fa.inputs[1:]
        self.x_est, self.info = self._fa.outputs[1:]
        for i, buf in enumerate((self.y, self.u, self.p, self.t, self.applied, self.flags, self.params), start=1):
            self._fb.set_input(i, buf)
        for i, buf in enumerate((self.x_est, self.info), start=1):
            self._fb.set_output(i, buf)
        self._fa.set_input(0, self._s[0])
        self._fa.set_output(0, self._s[1])
        self._fb.set_input(0, self._s[1])
        self._fb.set_output(0, self._s[0])
        self.buffers = self._s
        self.runs = (self._fa.run, self._fb.run)
        self.k = 0
        self.cur = self._s[0]
        self.function = f
        self.lib = lib
        self.compiled = self._fa.native

    def state(self, name: str) -> np.ndarray:
        """View of a part of the current state (:class:`SampleLayout` names)."""
        return self.cur[self.layout.slices[name]]

    def run(self) -> int:
        """One sample from the current state; returns the library's status (0: success).
        (:meth:`MillEKF.update` runs the same lines in its own frame.)"""
        k = self.k
        rc = self.runs[k]()
        self.k = k = 1 - k
        self.cur = self.buffers[k]
        return rc


class EKFSampleProgram:
    """One sample of a :class:`MillEKF` as a CasADi function (the compiled closed loop).

    ``function(s, y, u_new, p_new, t_new, applied, flags, params) -> (s_next, x_est, info)``: the
    filter's one-call sample (:func:`~vibctl.estimation.ekf_numerics.ekf_sample`), its native library
    where there is one (the per-sample path's, bit for bit), with ``params`` its design data and
    ``flags`` (:meth:`flags`) the queue's per sample.  ``p_new``, ``t_new`` are the schedule and time
    of the previous update (the interval that starts there), ``applied`` the basic automation's torque
    that acted (field; else one zero).  Where ``info[0]`` is not 1 or ``x_est`` is not finite Python
    would restart the filter: the caller stops there.  ``library`` is the native library ``function`` is
    loaded from (None: the function is the SX sample itself); ``sample`` is that SX function (what
    ``function`` computes, e.g. to count its operations).

    Parameters
    ----------
    ekf : the reset :class:`MillEKF` on its one-call sample.
    """

    def __init__(self, ekf: "MillEKF"):
        self.ekf = ekf
        nat = ekf._nat
        f = nat.function
        self.function = f if nat.lib is None else ca.external(f.name(), str(nat.lib))
        self.sample = f  # the sample's CasADi expressions (SX), which ``function`` computes
        self.library = nat.lib  # the native library of ``function`` (None: CasADi's VM runs it)
        self.key = (f.name(), str(nat.lib), id(f))  # what the function computes (one library per source)
        self.params = nat.params.copy()
        self.nx = ekf.nx

    def state(self) -> np.ndarray:
        """The filter's state vector (the one-call sample's ``s``)."""
        return self.ekf._nat.cur.copy()

    def flags(self, n: int) -> np.ndarray:
        """The queue flags of the next ``n`` updates, ``(n, n_flags)`` (no restart among them)."""
        e = self.ekf
        nq, new = e._nq, e._p_prev is not None
        out = np.empty((n, e._nat.layout.n_flags))
        for k in range(n):
            m = nq + new
            out[k] = e._flag_table[m][new]
            nq, new = m - (m > e.delay), True
            if nq == e.delay:  # the queue full: every later update has the flags of a full queue
                out[k + 1:] = e._flag_table[e.delay + 1][True]
                break
        return out

    def advance(self, s: np.ndarray, n: int, rejected: int, p_last: np.ndarray, t_last: float) -> None:
        """After ``n`` compiled updates: the state ``s``, the rejected readings, the last schedule and time."""
        if n <= 0:
            return
        e = self.ekf
        nat = e._nat
        m = e._nq + (e._p_prev is not None)
        nq = m - (m > e.delay)
        if n > 1:  # each later update queues one more reading, up to a full queue
            nq = min(nq + n - 1, e.delay) if nq <= e.delay else nq
        e._nq = nq
        nat.cur[:] = s
        e.rejected += int(rejected)
        nat.p[:] = p_last
        nat.t[0] = t_last
        e._p_prev = nat.p
        e._t_prev = float(t_last)


class _Predictor:
    """Mean-only multi-step prediction with the EKF's compiled model (zero-copy buffers)."""

    def __init__(self, step: ca.Function):
        self._buf, self._eval = step.buffer()
        n = step.size1_in(0)
        self.z = np.zeros(n)
        self.u = np.zeros(step.size1_in(1))
        self.p = np.zeros(step.size1_in(2))
        self.t = np.zeros(1)
        self.out = np.zeros(n)
        self._F = np.zeros(n * n)
        for i, a in enumerate((self.z, self.u, self.p, self.t)):
            self._buf.set_arg(i, memoryview(a))
        self._buf.set_res(0, memoryview(self.out))
        self._buf.set_res(1, memoryview(self._F))

    def __call__(self, z0, hist):
        self.z[:] = z0
        for u, p, t in hist:
            self.u[:] = u
            self.p[:] = p
            self.t[0] = t
            self._eval()
            self.z[:] = self.out
        return self.z.copy()


# --------------------------------------------------------------------------- consistency
@dataclass
class ConsistencyResult:
    """Seeded Monte Carlo runs of :class:`MillEKF` against the true plant state.

    ``nees[i, k]`` is ``e' P^-1 e`` of run ``i`` at sample ``t[k]`` for the
    augmented state restricted to ``states`` (``e`` = truth - estimate, the true
    ``d`` being the load torque the excitation-free model misses);
    ``nis[i, k]`` the normalised innovation squared (``nm`` measurements).
    ``shaft_err[i, k, j]`` the shaft-torque estimate error of stand ``j`` (N m).
    """

    t: np.ndarray
    nees: np.ndarray
    nis: np.ndarray
    states: tuple
    nm: int
    shaft_err: np.ndarray
    shaft_mean: np.ndarray

    @property
    def n_runs(self) -> int:
        return self.nees.shape[0]

    def chi2_band(self, dof: int, alpha: float = 0.05) -> tuple[float, float]:
        """Two-sided ``1 - alpha`` band of a mean of ``n_runs`` chi-square(dof) variables."""
        from scipy.stats import chi2  # deferred: scipy.stats takes ~1 s to import

        n = self.n_runs
        return chi2.ppf(alpha / 2, n * dof) / n, chi2.ppf(1 - alpha / 2, n * dof) / n


def consistency_runs(model: MillModel, scenario, seeds=range(20), duration: float = 0.5, dt: float = 1e-3,
                     n_sub: int = 4, sensors: SensorModel | None = None, estimator=None,
                     states=None, initial_error: bool = True, truth: str = "plant") -> ConsistencyResult:
    """NEES / NIS of the estimator over seeded runs of ``scenario`` under the PI baseline.

    ``truth="plant"``: the plant and its sensors are those of
    :func:`vibctl.loop.simulate.simulate` (same step, same seeded noise, excitation as
    the scenario says).  ``truth="model"``: the filter's own assumptions hold:
    the plant is the augmented model (:func:`augmented_step` with ``n_sub``
    substeps, excitation off) driven by process noise drawn from the filter's
    ``Q`` (so ``d`` is a true random walk), which checks the filter's
    implementation (Jacobian, Joseph update, noise bookkeeping) against the
    chi-square statistics.  The plant starts at the trim, the estimator
    (default ``MillEKF(sensors=sensors)``) at the trim plus an error drawn from its
    own initial covariance ``P0`` (seeded by the run's seed), as the NEES test
    presumes.

    Parameters
    ----------
    model, scenario : plant and scenario.
    seeds : sensor-noise seeds, one run each.
    duration : run length in s.
    dt, n_sub : sample time (s) and plant RK4 substeps.
    sensors : :class:`SensorModel` of the plant (and of the default estimator).
    estimator : a :class:`MillEKF` (reset before each run).
    states : names of the augmented states in the NEES (default all).
    initial_error : draw the estimator's initial error from ``N(0, P0)`` (else start it exact).
    truth : ``"plant"`` or ``"model"`` (see above).

    Returns
    -------
    ConsistencyResult
    """
    if truth not in ("plant", "model"):
        raise ParameterError(f"truth={truth!r}; valid: plant, model")
    if estimator is not None and estimator.tuning.torque_bias_rw > 0:
        raise ParameterError("consistency_runs has no truth for the torque-reading bias states; "
                             "valid: EKFTuning.torque_bias_rw=0")
    sensors = sensors or SensorModel()
    est = estimator if estimator is not None else MillEKF(sensors=sensors)
    t = scenario.times(dt, duration)
    N = t.size - 1
    P = scenario.schedule(model, t)
    P_off = P.copy()
    P_off[model.schedule_index("excitation")] = 0.0
    tr = _trim(model, P[:, 0])
    step = compiled_step(model, dt, n_sub) if truth == "plant" else augmented_step(model, dt, n_sub)
    ctx = Context(model=model, trim=tr, dt=dt)
    u = np.zeros(model.nu)
    ymap = model.y.map(N)
    iTL = [model.output_index(f"{s}.load_torque") for s in model.stands]
    iTS = [model.output_index(f"{s}.shaft_torque") for s in model.stands]
    names = None
    nees, nis, serr = [], [], []
    x0_user, d0_user = est.x0, est.d0
    for seed in seeds:
        meas = Sensors(model, sensors, dt, np.random.default_rng(seed))
        est.x0, est.d0 = None, None
        est.reset(ctx, meas.names)
        if initial_error:
            rng0 = np.random.default_rng([int(seed), 7])
            z0 = est.x[:, 0] + np.linalg.cholesky(est.P) @ rng0.standard_normal(est.P.shape[0])
            est.x0, est.d0 = z0[: model.nx], z0[model.nx:]
            est.reset(ctx, meas.names)
        if names is None:
            names = tuple(states) if states is not None else est.state_names
            sel = np.array([est.state_names.index(n) for n in names])
        X = np.empty((model.nx, N))
        Z = np.empty((len(est.state_names), N))
        Ps = np.empty((N, sel.size, sel.size))
        nis_k = np.empty(N)
        x = tr.x.copy()
        if truth == "model":
            zt = np.concatenate([x, np.zeros(len(model.stands))])
            Lq = np.sqrt(np.diag(est.Q))
            rng_w = np.random.default_rng([int(seed), 11])
            Dm = np.empty((len(model.stands), N))
        for k in range(N):
            y = meas(x)
            est.update(y, u, P[:, k], t[k])
            X[:, k] = x
            Z[:, k] = est.x[:, 0]
            Ps[k] = est.P[np.ix_(sel, sel)]
            nis_k[k] = est.nis
            if truth == "plant":
                x = np.asarray(step(x, u, P[:, k], t[k])).ravel()
            else:
                Dm[:, k] = zt[model.nx:]
                zt = np.asarray(step(zt, u, P[:, k], t[k])[0]).ravel() + Lq * rng_w.standard_normal(zt.size)
                x = zt[: model.nx]
        U = np.zeros((model.nu, N))
        Y_on = np.asarray(ymap(X, U, P[:, :N], t[:N]))
        if truth == "plant":
            Y_off = np.asarray(ymap(X, U, P_off[:, :N], t[:N]))
            D = Y_on[iTL] - Y_off[iTL]  # extra load torque the excitation-free model misses
        else:
            D = Dm
        Zt = np.vstack([X, D])
        e = (Zt - Z)[sel].T  # (N, n)
        nees.append(np.einsum("ki,ki->k", e, np.linalg.solve(Ps, e[..., None])[..., 0]))
        nis.append(nis_k)
        Yh = np.asarray(ymap(Z[: model.nx], U, P[:, :N], t[:N]))
        serr.append((Yh[iTS] - Y_on[iTS]).T)
        shaft_mean = Y_on[iTS].mean(axis=1)
    est.x0, est.d0 = x0_user, d0_user
    return ConsistencyResult(t=t[:N], nees=np.array(nees), nis=np.array(nis), states=names, nm=len(meas.names),
                             shaft_err=np.array(serr), shaft_mean=shaft_mean)
