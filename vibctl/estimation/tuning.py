"""The EKF's model and noise models: its tuning, prediction step and the covariances ``Q``, ``R``, ``P0``.

Role: everything :class:`~vibctl.estimation.ekf.MillEKF` needs to know about the plant before it
filters anything: :class:`EKFTuning` (the tuning values, validated), :func:`augmented_step` (the
compiled prediction of the augmented state ``z = [x; d]``, the equations in
:mod:`vibctl.estimation.ekf`), :func:`torque_bias_stands` (which readings get a bias state), and
the diagonal covariances built from the tuning and the sensor model: :func:`process_noise`,
:func:`initial_covariance`, :func:`measurement_noise`.  Start reading at :class:`EKFTuning`, then
:func:`process_noise`; :func:`nominal_torques` and :func:`expected_load_rate` are the scales the
values refer to.

**Measurement noise R** (diagonal, from the :class:`~vibctl.loop.simulate.SensorModel`):
motor speed ``omega_noise**2 + q**2 / 12`` with the encoder quantum
``q = 2 pi / (encoder_counts dt)`` (uniform rounding error; 2.64e-3 rad/s std
with the defaults); motor torque ``torque_noise**2`` (1e4 N m); tension
``(tension_noise sigma_ref)**2``; looper angle ``angle_noise**2``.  The filter takes the
motor-torque readings at ``torque_reading_scale`` times their noise, and a loaded stand's reading
while its front gap is empty at ``torque_reading_scale_no_front`` times (when set:
:func:`front_gap_flags`, :func:`reading_noise_at`).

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
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import casadi as ca
import numpy as np

from vibctl.native.build import compiled
from vibctl.estimation.ekf_numerics import augmented_step_function, bias_step_function
from vibctl.plant.model import MillModel, stand_tensions
from vibctl.plant.params import ParameterError
from vibctl.loop.sensors import SensorModel

__all__ = [
    "DT_REF",
    "EKFTuning",
    "augmented_step",
    "initial_covariance",
    "measurement_noise",
    "nominal_torques",
    "expected_load_rate",
    "front_gap_flags",
    "open_reading_noise",
    "open_readings",
    "reading_noise_at",
    "owner_signal",
    "process_noise",
    "torque_bias_stands",
]

DT_REF = 1e-3  # s: the sample time the per-sample tuning values refer to


@dataclass(frozen=True)
class EKFTuning:
    """Process noise and initial uncertainty of :class:`~vibctl.estimation.ekf.MillEKF` (see the module docstring).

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
    torque_reading_scale_no_front : the same multiple for the motor-torque reading of a stand that
        carries strip while its front gap holds none (the head not yet at the next stand), in
        (0, inf); ``None`` (default): ``torque_reading_scale`` in every configuration.  Without
        the front tension reading the filter sees the stand's roll only through its back gap and
        the drive (docs/output-feedback.md, "Before the head reaches the next stand").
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
    torque_reading_scale_no_front: float | None = None

    def __post_init__(self):
        for fld in fields(self):
            v = getattr(self, fld.name)
            if v is None and fld.name in ("motor_torque_noise", "load_rw", "torque_reading_scale_no_front"):
                continue
            try:
                ok = math.isfinite(float(v)) and float(v) >= 0
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise ParameterError(f"EKFTuning.{fld.name}={v!r} must be a finite number >= 0")
        for nm in ("torque_reading_scale", "torque_reading_scale_no_front"):
            v = getattr(self, nm)
            if v is not None and not v > 0:
                raise ParameterError(f"EKFTuning.{nm}={v!r} out of range; valid (0, inf)"
                                     + (" or None" if nm.endswith("no_front") else ""))


def front_gap_flags(model: MillModel, y_names, tuning: EKFTuning) -> tuple:
    """Per reading, the schedule indices ``(S.load, G.present)`` of a motor-torque reading of stand ``S``
    whose front gap ``G`` (the gap ``S`` feeds) exists, or ``None``: the readings whose variance
    changes while ``S`` carries strip and ``G`` holds none (``tuning.torque_reading_scale_no_front``;
    every entry ``None`` when that is ``None``).

    Examples
    --------
    >>> from vibctl.plant.presets import load_preset
    >>> from vibctl.plant.model import build_model
    >>> m = build_model(load_preset("csp-f2-f4"))
    >>> y = ("F3.omega_M", "F3.motor_torque", "F4.motor_torque")
    >>> f = front_gap_flags(m, y, EKFTuning(torque_reading_scale_no_front=1.0))
    >>> [None if v is None else tuple(m.schedule_names[i] for i in v) for v in f]
    [None, ('F3.load', 'F3-F4.present'), None]
    """
    out = []
    front = {g.upstream: g.name for g in model.mill.gaps}
    for n in y_names:
        owner, sig = owner_signal(n)
        if tuning.torque_reading_scale_no_front is None or sig != "motor_torque" or owner not in front:
            out.append(None)
        else:
            out.append((model.schedule_index(f"{owner}.load"), model.schedule_index(f"{front[owner]}.present")))
    return tuple(out)


def open_reading_noise(model: MillModel, y_names, tuning: EKFTuning, sensors: SensorModel | None = None,
                       dt: float = 1e-3) -> np.ndarray:
    """Diagonal measurement covariance of ``y_names`` while every stand's front gap is empty: ``R`` of
    :func:`measurement_noise` with the motor-torque readings of :func:`front_gap_flags` taken at
    ``tuning.torque_reading_scale_no_front`` times the sensor's noise (the others as in ``R``)."""
    R = measurement_noise(model, y_names, sensors, dt, tuning.torque_reading_scale)
    if tuning.torque_reading_scale_no_front is None:
        return R
    R1 = measurement_noise(model, y_names, sensors, dt, tuning.torque_reading_scale_no_front)
    pick = np.array([f is not None for f in front_gap_flags(model, y_names, tuning)], dtype=bool)
    return np.diag(np.where(pick, np.diag(R1), np.diag(R)))


def reading_noise_at(model: MillModel, y_names, tuning: EKFTuning, p, sensors: SensorModel | None = None,
                     dt: float = 1e-3) -> np.ndarray:
    """The measurement covariance of ``y_names`` under the strip configuration of schedule ``p``: a
    reading of :func:`front_gap_flags` takes :func:`open_reading_noise`'s variance where its stand is
    loaded and its front gap empty, every other reading :func:`measurement_noise`'s."""
    R = measurement_noise(model, y_names, sensors, dt, tuning.torque_reading_scale)
    flags = front_gap_flags(model, y_names, tuning)
    if all(f is None for f in flags):
        return R
    Ro = np.diag(open_reading_noise(model, y_names, tuning, sensors, dt))
    pick = np.array(open_readings(flags, np.asarray(p, dtype=float).ravel()), dtype=bool)
    return np.diag(np.where(pick, Ro, np.diag(R)))


def open_readings(flags, p) -> tuple:
    """Per reading of ``flags`` (:func:`front_gap_flags`), whether schedule ``p`` has its stand loaded and
    its front gap empty: the readings that take :func:`open_reading_noise`'s variance under ``p``."""
    return tuple(f is not None and p[f[0]] > 0.5 and p[f[1]] < 0.5 for f in flags)



def torque_bias_stands(model: MillModel, y_names, tuning: EKFTuning) -> tuple:
    """The stands whose motor-torque reading gets a bias state (in ``y_names`` order); none if
    ``tuning.torque_bias_rw`` is 0."""
    if not tuning.torque_bias_rw > 0:
        return ()
    out = []
    for n in y_names:
        owner, sig = owner_signal(n)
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


def owner_signal(name: str) -> tuple[str, str]:
    """``("F3", "motor_torque")`` of the reading or state name ``"F3.motor_torque"``: its owner
    (stand or gap) and signal."""
    owner, sig = name.split(".", 1)
    return owner, sig


def _state_stds(model: MillModel, stand_table, gap_table) -> list[float]:
    """Per-state standard deviations from per-signal rules; unknown signals get 1e-2 of the state scale."""
    std = []
    for i, n in enumerate(model.state_names):
        owner, sig = owner_signal(n)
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
        owner, sig = owner_signal(n)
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
